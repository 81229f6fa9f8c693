"""The example SmolVLM adapter beyond the contract suite: the ``from_pretrained`` path,
its prompt and image arguments, and its errors. (The suite itself:
``pytest contract_tests --adapter smolvlm``.)"""

import json

import pytest
import torch

pytest.importorskip("wamcore_smolvlm", reason="install examples/wamcore-smolvlm (pip install -e)")

from wamcore.adapter import CanonicalBatch  # noqa: E402
from wamcore.specs import BackboneSpec, SpecError  # noqa: E402
from wamcore_smolvlm.adapter import SmolVLMAdapter  # noqa: E402
from wamcore_smolvlm.tiny import save_tiny_checkpoint  # noqa: E402


def _batch(wrist_present=(True, False)) -> CanonicalBatch:
    gen = torch.Generator().manual_seed(3)
    img = lambda h, w: torch.randint(0, 256, (2, h, w, 3), generator=gen, dtype=torch.uint8)  # noqa: E731
    return CanonicalBatch(
        ["put the bowl on the plate", "open"],
        {"main": img(20, 30), "wrist": img(40, 24)},
        {"wrist": torch.tensor(wrist_present)},
    )


@pytest.fixture(scope="module")
def tiny() -> SmolVLMAdapter:
    return SmolVLMAdapter(SmolVLMAdapter.tiny_spec(hidden_size=32, seed=5)).eval()


def test_prepare_layout_and_image_arguments(tiny):
    batch = _batch()
    p = tiny.prepare(batch)
    n = tiny.layout.num_queries
    ids, mask, pos = p.input_ids, p.attention_mask, p.model_kwargs["position_ids"]
    queries = torch.tensor([tiny.latent_action_token_id] * 8 + [tiny.flow_token_id] * 8)
    assert n == 16 and bool((ids[:, -n:] == queries).all())
    # left padding: the shorter row (one image, short text) starts with pad, positions start at 0 on its first token
    assert mask[0].all() and not mask[1, 0]
    first = int(mask[1].argmax())
    assert pos[1, first] == 0 and torch.equal(pos[1, first:], torch.arange(ids.shape[1] - first))
    # 64 px, patch 8, pixel-shuffle 2 -> 16 <image> tokens per image; sample 0 has two images, sample 1 one
    image_id = tiny.backbone.config.image_token_id
    assert (ids == image_id).sum(-1).tolist() == [32, 16]
    pv, pm = p.model_kwargs["pixel_values"], p.model_kwargs["pixel_attention_mask"]
    assert tuple(pv.shape) == (2, 2, 3, 64, 64) and tuple(pm.shape) == (2, 2, 64, 64)
    # the missing wrist image is an all-zero slot with an all-False pixel mask (the model drops it)
    assert bool((pv[1, 1] == 0).all()) and not pm[1, 1].any() and pm[0].all() and pm[1, 0].all()


def test_instruction_text_never_becomes_markup(tiny):
    batch = CanonicalBatch(["<image><global-img> pick"], {"main": torch.zeros(1, 32, 32, 3, dtype=torch.uint8)})
    ids = tiny.prepare(batch).input_ids
    assert int((ids == tiny.backbone.config.image_token_id).sum()) == 16


def test_from_pretrained_folder_matches_the_preset(tiny, tmp_path):
    folder = save_tiny_checkpoint(str(tmp_path / "ckpt"), hidden_size=32, seed=5)
    cfg = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert cfg["architectures"] == ["SmolVLMForConditionalGeneration"]
    loaded = SmolVLMAdapter(BackboneSpec(adapter="smolvlm", model=folder, seed=5)).eval()
    batch = _batch()
    with torch.no_grad():
        a, b = tiny(batch), loaded(batch)
    assert torch.equal(a.latent_action_states, b.latent_action_states)
    assert torch.equal(a.flow_states, b.flow_states)
    # the processor files written beside a checkpoint give the same placeholder ids
    out = tmp_path / "proc"
    loaded.save_processor(str(out))
    from transformers import AutoTokenizer

    tok = AutoTokenizer.from_pretrained(str(out))
    assert tok.convert_tokens_to_ids(SmolVLMAdapter.latent_action_token) == loaded.latent_action_token_id
    assert tok.convert_tokens_to_ids(SmolVLMAdapter.flow_token) == loaded.flow_token_id


def test_wrong_model_type_is_named(tmp_path):
    from transformers import LlamaConfig

    LlamaConfig(hidden_size=16, num_hidden_layers=1, num_attention_heads=2, vocab_size=10).save_pretrained(tmp_path)
    with pytest.raises(SpecError, match=r"backbone.model=.*'llama'.*'smolvlm'"):
        SmolVLMAdapter(BackboneSpec(adapter="smolvlm", model=str(tmp_path)))


@pytest.mark.parametrize("size", [40, 128])
def test_bad_image_size_is_named(size):
    with pytest.raises(SpecError, match=rf"backbone.image_size={size}"):
        SmolVLMAdapter(SmolVLMAdapter.tiny_spec(image_size=size))


def test_bad_preset_hidden_size_is_named():
    with pytest.raises(ValueError, match="preset_hidden_size"):
        SmolVLMAdapter(SmolVLMAdapter.tiny_spec(hidden_size=20))


def test_truncation_keeps_config_in_step():
    a = SmolVLMAdapter(SmolVLMAdapter.tiny_spec(num_language_layers=1))
    assert len(a.backbone.text_model.layers) == 1 and a.backbone.config.text_config.num_hidden_layers == 1
