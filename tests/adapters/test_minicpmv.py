"""MiniCPM-V 4.6 adapter: real transformers classes at tiny sizes, random weights."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import pytest
import torch
import transformers

from wamcore.adapter import CanonicalBatch
from wamcore.plugins import get_adapter_class
from wamcore.specs import BackboneSpec, FreezeSpec, QueryLayout, SpecError

from transformers import MiniCPMV4_6Model
from wamcore_minicpmv.adapter import MiniCPMVAdapter, PlaceholderEmbedding
from wamcore_minicpmv.tiny import build_tiny_model, save_tiny_checkpoint, tiny_tokenizer


def _images(b: int, seed: int, h: int = 64, w: int = 64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, h, w, 3), generator=g, dtype=torch.uint8)


def _batch(instructions, wrist_mask=None, seed=0) -> CanonicalBatch:
    b = len(instructions)
    images = {"main": _images(b, seed), "wrist": _images(b, seed + 1)}
    mask = {} if wrist_mask is None else {"wrist": torch.tensor(wrist_mask)}
    return CanonicalBatch(list(instructions), images, mask)


@pytest.fixture(scope="module")
def adapter() -> MiniCPMVAdapter:
    return MiniCPMVAdapter(MiniCPMVAdapter.tiny_spec()).eval()


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return save_tiny_checkpoint(tmp_path_factory.mktemp("hub") / "MiniCPM-V-tiny")


def test_plugin_registers_the_adapter():
    cls = get_adapter_class("minicpmv")
    assert cls is MiniCPMVAdapter
    d = cls.describe()
    assert d["backbone_class"] == "MiniCPMV4_6Model" and d["hidden_size"] == 1024
    assert d["default_model"] == "openbmb/MiniCPM-V-4.6" and d["views"] == ["main", "wrist"]


def test_forward_shapes_dtypes_and_slices(adapter):
    batch = _batch(["pick up the bowl", "open the top drawer"])
    with torch.no_grad():
        out = adapter(batch)
    b, seq = out.tokens.shape[:2]
    assert (b, out.tokens.shape[2]) == (2, 32) and out.tokens.dtype == torch.float32
    assert out.latent_action_states.shape == (2, 8, 32) and out.flow_states.shape == (2, 8, 32)
    assert (out.slices.latent_action.start, out.slices.flow.stop) == (seq - 16, seq)
    assert out.attention_mask.dtype == torch.bool and out.attention_mask[:, -16:].all()
    assert torch.equal(out.latent_action_states, out.tokens[:, seq - 16 : seq - 8])
    assert torch.isfinite(out.tokens).all()


def test_prompt_uses_minicpm_markup_and_navit_packing(adapter):
    batch = _batch(["stack the blocks"], wrist_mask=[True])
    p = adapter.prepare(batch)
    assert set(p.model_kwargs) == {"pixel_values", "target_sizes", "position_ids"}  # no image_grid_thw
    pv, ts = p.model_kwargs["pixel_values"], p.model_kwargs["target_sizes"]
    # two 64x64 images, patch 8: 8x8 patches each, packed along the last axis
    assert pv.shape == (1, 3, 8, 2 * 8 * 8 * 8) and ts.tolist() == [[8, 8], [8, 8]]
    text = adapter.tokenizer.decode(p.input_ids[0])
    block = "<image>" + "<|image_pad|>" * 4 + "</image>"  # 8x8 patches / 16 (two 2x2 merges)
    assert text.startswith("<|im_start|>user\n<image_id>0</image_id>" + block + "\n<image_id>1</image_id>" + block)
    assert "stack the blocks<|im_end|>\n<|im_start|>assistant\n" in text
    assert text.endswith("<|wam_latent_action|>" * 8 + "<|wam_flow|>" * 8)
    assert int((p.input_ids == adapter.backbone.config.image_token_id).sum()) == 8


def test_positions_count_from_each_rows_first_real_token(adapter):
    # as generate() numbers a left-padded row; the text tower alone would count the padding
    p = adapter.prepare(_batch(["stack the blocks", "open"], wrist_mask=[True, False]))
    mask, pos = p.attention_mask, p.model_kwargs["position_ids"]
    assert not mask[1, 0] and mask[0].all()
    for row in range(2):
        real = mask[row].bool()
        assert pos[row][real].tolist() == list(range(int(real.sum())))


def test_flow_first_order():
    a = MiniCPMVAdapter(MiniCPMVAdapter.tiny_spec(), layout=QueryLayout(num_latent_action=3, num_flow=5, order="flow_first"))
    ids = a.prepare(_batch(["x"])).input_ids[0]
    assert ids[-8:-3].tolist() == [a.flow_token_id] * 5 and ids[-3:].tolist() == [a.latent_action_token_id] * 3
    with torch.no_grad():
        out = a(_batch(["x"]))
    assert out.flow_states.shape == (1, 5, 32) and out.latent_action_states.shape == (1, 3, 32)


def test_injected_queries_change_only_the_query_states(adapter):
    batch = _batch(["put the mug on the plate", "turn on the stove"])
    with torch.no_grad():
        learned = adapter(batch).backbone_hidden
        saved = (adapter.latent_action_queries.clone(), adapter.flow_queries.clone())
        try:
            adapter.latent_action_queries.zero_()
            adapter.flow_queries.zero_()
            zeroed = adapter(batch).backbone_hidden
        finally:
            adapter.latent_action_queries.copy_(saved[0])
            adapter.flow_queries.copy_(saved[1])
    n = adapter.layout.num_queries
    assert (learned[:, -n:] - zeroed[:, -n:]).abs().mean() > 1e-3
    # causal: the prompt positions cannot see the queries
    assert torch.equal(learned[:, :-n], zeroed[:, :-n])


def test_from_pretrained_round_trip_is_identical(adapter, checkpoint):
    files = {p.name for p in checkpoint.iterdir()}
    assert {"config.json", "model.safetensors", "tokenizer.json", "preprocessor_config.json"} <= files
    assert json.loads((checkpoint / "config.json").read_text())["architectures"] == ["MiniCPMV4_6ForConditionalGeneration"]
    loaded = MiniCPMVAdapter(BackboneSpec(adapter="minicpmv", model=str(checkpoint)))
    batch = _batch(["close the microwave", "a"], wrist_mask=[True, False])
    with torch.no_grad():
        ref, got = adapter(batch), loaded(batch)
    assert torch.equal(ref.tokens, got.tokens)


def test_generation_checkpoint_loads_into_base_class(checkpoint):
    model, info = MiniCPMV4_6Model.from_pretrained(str(checkpoint), output_loading_info=True)
    assert not info["missing_keys"] and not info["mismatched_keys"]
    head = build_tiny_model(generation_head=True)
    ref = head.model.state_dict()
    got = model.state_dict()
    assert set(got) == set(ref)
    assert all(torch.equal(got[k], ref[k]) for k in ref)


def test_batch_independence_with_left_padding_and_masked_wrist(adapter):
    alone = _batch(["lift the pan"], wrist_mask=[False], seed=3)
    other = _batch(["open the cabinet door, then put the black bowl inside it and close it"], wrist_mask=[True], seed=7)
    both = CanonicalBatch(
        alone.instructions + other.instructions,
        {v: torch.cat([alone.images[v], other.images[v]]) for v in ("main", "wrist")},
        {"wrist": torch.tensor([False, True])},
    )
    p = adapter.prepare(both)
    image_id = adapter.backbone.config.image_token_id
    assert (p.input_ids[0] == image_id).sum() == 4 and (p.input_ids[1] == image_id).sum() == 8
    assert p.attention_mask[0, 0] == 0 and p.attention_mask[1].all()  # the short row is left-padded
    with torch.no_grad():
        o1, o2 = adapter(alone), adapter(both)
    assert (o1.latent_action_states[0] - o2.latent_action_states[0]).abs().max() < 1e-4
    assert (o1.flow_states[0] - o2.flow_states[0]).abs().max() < 1e-4


def test_instruction_truncation():
    a = MiniCPMVAdapter(MiniCPMVAdapter.tiny_spec(max_instruction_tokens=4))
    long = a.prepare(_batch(["abcdefghij"])).input_ids
    short = a.prepare(_batch(["abcd"])).input_ids
    assert torch.equal(long, short)  # ASCII is one token per byte here
    assert "abcd<|im_end|>" in a.tokenizer.decode(long[0])


def test_vocab_resize_keeps_original_rows_bitwise(adapter):
    vocab = len(tiny_tokenizer())
    assert adapter.original_vocab_size() == vocab == adapter.text_config().vocab_size
    assert (adapter.latent_action_token_id, adapter.flow_token_id) == (vocab, vocab + 1)
    emb = adapter.backbone.get_input_embeddings()
    assert isinstance(emb, PlaceholderEmbedding) and emb.num_embeddings == vocab + 2
    fresh = build_tiny_model().get_input_embeddings().weight
    assert torch.equal(emb.weight[:vocab], fresh)
    assert not list(emb.parameters())  # the whole table is a frozen buffer
    ids = torch.tensor([[0, 5, vocab - 1, vocab, vocab + 1]])
    rows = emb(ids)[0]
    assert torch.equal(rows[:3], fresh[[0, 5, vocab - 1]])
    assert torch.equal(rows[3:], torch.zeros(2, emb.embedding_dim))


def test_original_rows_unchanged_after_optimiser_step():
    a = MiniCPMVAdapter(MiniCPMVAdapter.tiny_spec())
    counts = a.apply_freeze(FreezeSpec())
    assert "token_embeddings" not in counts  # nothing of the vocabulary is trainable
    emb = a.backbone.get_input_embeddings()
    before = emb.weight.clone()
    query_before = a.flow_queries.detach().clone()
    opt = torch.optim.AdamW([p for p in a.parameters() if p.requires_grad], lr=1e-2, weight_decay=0.1)
    out = a(_batch(["pick up the book", "b"]))
    loss = out.tokens.pow(2).mean()
    loss.backward()
    opt.step()
    assert torch.equal(emb.weight, before)
    assert not torch.equal(a.flow_queries.detach(), query_before)  # the step did update something


def test_every_parameter_in_exactly_one_group(adapter):
    groups = adapter.parameter_groups()
    assert {"vision_tower", "vision_merger", "language_model", "query_embeddings"} <= set(groups)
    names = [n for ns in groups.values() for n in ns]
    assert sorted(names) == sorted(n for n, _ in adapter.named_parameters())
    assert any(".vit_merger." in n for n in groups["vision_tower"])
    assert all(n.startswith("backbone.merger.") for n in groups["vision_merger"])
    assert "token_embeddings" not in groups


def test_freeze_vision_tower_sets_requires_grad():
    a = MiniCPMVAdapter(MiniCPMVAdapter.tiny_spec())
    a.apply_freeze(FreezeSpec(groups={"vision_tower": "frozen"}))
    params = dict(a.named_parameters())
    assert not any(params[n].requires_grad for n in a.parameter_groups()["vision_tower"])
    assert all(params[n].requires_grad for n in a.parameter_groups()["language_model"])


@pytest.mark.parametrize("hidden", [16, 48, 96])
def test_any_reasonable_hidden_size_and_alignment(hidden):
    a = MiniCPMVAdapter(MiniCPMVAdapter.tiny_spec(hidden), core_width=40)
    assert a.backbone_hidden_size() == hidden and a.alignment.projection == "linear"
    with torch.no_grad():
        out = a(_batch(["go"]))
    assert out.tokens.shape[-1] == 40 and out.backbone_hidden.shape[-1] == hidden
    assert out.flow_states.shape == (1, 8, 40)


def test_identity_alignment_refuses_other_width():
    with pytest.raises(SpecError, match="alignment"):
        MiniCPMVAdapter(MiniCPMVAdapter.tiny_spec(alignment="identity"), core_width=64)


def test_truncation_and_bfloat16():
    a = MiniCPMVAdapter(MiniCPMVAdapter.tiny_spec(num_language_layers=1, dtype="bfloat16"))
    assert len(a.language_layers()) == 1 and a.text_config().layer_types == ["linear_attention"]
    with torch.no_grad():
        out = a(_batch(["go"]))
    assert out.tokens.dtype == torch.bfloat16 and torch.isfinite(out.tokens.float()).all()


def test_non_square_camera_is_resized(adapter):
    batch = CanonicalBatch(["x"], {"main": _images(1, 0, 48, 80)})
    p = adapter.prepare(batch)
    h, w = p.model_kwargs["target_sizes"][0].tolist()
    assert h % 4 == 0 and w % 4 == 0 and w > h  # aspect kept, grid divisible by the 2x2x2 merges
    with torch.no_grad():
        assert adapter(batch).tokens.shape[0] == 1


def test_tiny_preset_is_deterministic_and_seeded():
    a, b = MiniCPMVAdapter(MiniCPMVAdapter.tiny_spec()), MiniCPMVAdapter(MiniCPMVAdapter.tiny_spec())
    c = MiniCPMVAdapter(MiniCPMVAdapter.tiny_spec(seed=1))
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not torch.equal(sa["backbone.merger.mlp.0.linear_2.weight"], sc["backbone.merger.mlp.0.linear_2.weight"])


def test_save_processor_round_trip(adapter, tmp_path):
    adapter.save_processor(str(tmp_path))
    tok = transformers.AutoTokenizer.from_pretrained(str(tmp_path))
    assert tok.convert_tokens_to_ids(adapter.flow_token) == adapter.flow_token_id
    assert tok.image_token == "<|image_pad|>"
    ip = transformers.AutoImageProcessor.from_pretrained(str(tmp_path))
    assert type(ip).__name__ == "MiniCPMV4_6ImageProcessorPil"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_bad_specs_are_named():
    with pytest.raises(SpecError, match="adapter"):
        MiniCPMVAdapter(BackboneSpec(adapter="qwen35", preset="tiny"))
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "f").write_text("x")
        with pytest.raises(FileExistsError, match="not empty"):
            save_tiny_checkpoint(d)
    a = MiniCPMVAdapter(MiniCPMVAdapter.tiny_spec())
    a.backbone.config.image_token_id = 4  # the video token: a config that disagrees with its tokenizer
    with pytest.raises(SpecError, match="image_token_id=4"):
        a._resolve_markup(a.backbone)
