"""The fourth pass of the contract (issue 43): broken adapters in the classes the third pass
missed, each caught with its clause named, and the base class's alignment seeded.

Each mutant is a shipped adapter with one defect an author could plausibly make.
"""

import numpy as np
import pytest
import torch
from torch import nn

from wamcore.adapter import (
    ALIGN_SEED_OFFSET,
    BackboneAdapter,
    BackboneOutput,
    CanonicalBatch,
    PreparedInputs,
    ReferencePrompt,
    images_for_sample,
)
from wamcore.contract import ContractSubject, ContractViolation, run_clause
from wamcore_qwen3vl.adapter import Qwen3VLAdapter
from wamcore_smolvlm.adapter import SmolVLMAdapter


# --------------------------------------------------------------------------- global state, every build path


class GlobalRNGAlignment(Qwen3VLAdapter):
    """The base class before issue 43: the alignment nn.Linear drawn from torch's global generator."""

    @staticmethod
    def _seeded_linear(width_in, width_out, seed):
        return nn.Linear(width_in, width_out)


class SetsThreadsOnce(Qwen3VLAdapter):
    """Pins torch's thread count once, on its first forward under no_grad ("for latency")."""

    def forward(self, batch):
        if not torch.is_grad_enabled() and not self.__dict__.get("_pinned"):
            self.__dict__["_pinned"] = True
            torch.set_num_threads(1)
        return super().forward(batch)


class SeedsOnFolderBuild(Qwen3VLAdapter):
    """Seeds the global generator before growing the vocabulary, on the folder / hub path only."""

    def register_placeholders(self):
        if self.spec.preset is None:
            torch.manual_seed(self.spec.seed)
        return super().register_placeholders()


# --------------------------------------------------------------------------- the tokenizer it really uses


class TokenizerInAClosure(Qwen3VLAdapter):
    """Keeps its tokenizer only inside an encode function (no ``adapter.tokenizer``), and the
    processor it builds on the first prepare adds location tokens to it."""

    def __init__(self, spec, layout=None, core_width=None):
        super().__init__(spec, layout, core_width)
        tok = self.__dict__.pop("tokenizer")
        state = {"processor": False}

        def encode(text):
            if not state["processor"]:
                state["processor"] = True
                tok.add_tokens([f"<loc{i:04d}>" for i in range(16)])
            return list(tok(text, add_special_tokens=False, split_special_tokens=True)["input_ids"])

        self._encode = encode

    def _instruction_ids(self, text):
        return self.limit_instruction(self._encode(text), text)


# --------------------------------------------------------------------------- batches, threads and modes


class SortsByLength(Qwen3VLAdapter):
    """From a batch of four on, sorts the samples by instruction length (less padding) and
    undoes the sort with the permutation itself instead of its inverse."""

    def forward(self, batch):
        if batch.batch_size < 4:
            return super().forward(batch)
        order = sorted(range(batch.batch_size), key=lambda i: len(batch.instructions[i]))
        out = super().forward(batch.select(order))
        back = torch.tensor(order)  # the bug: argsort(order) would undo it
        t, s = out.tokens[back], out.slices
        return BackboneOutput(t, out.attention_mask[back], t[:, s.latent_action.as_slice()],
                              t[:, s.flow.as_slice()], s, out.backbone_hidden[back])


class KeepsPreparedOnSelf(Qwen3VLAdapter):
    """Keeps prepare()'s result on self and reads it back in run_backbone."""

    def prepare(self, batch):
        self.__dict__["_prepared"] = super().prepare(batch)
        return self._prepared

    def run_backbone(self, prepared, inputs_embeds):
        return super().run_backbone(self._prepared, inputs_embeds)


class SkipsMaskInTrain(Qwen3VLAdapter):
    """Leaves the padding mask out in train mode ("training batches are packed")."""

    def run_backbone(self, prepared, inputs_embeds):
        if self.training:
            prepared = PreparedInputs(prepared.input_ids, torch.ones_like(prepared.attention_mask),
                                      prepared.model_kwargs)
        return super().run_backbone(prepared, inputs_embeds)


class ViewsInCompletionOrder(Qwen3VLAdapter):
    """Preprocesses the views in a thread pool and lays them out in the order they finish
    ("whichever camera is ready first")."""

    def prepare(self, batch):
        from concurrent.futures import ThreadPoolExecutor, as_completed

        from wamcore.backbone.qwen_family import image_arrays, image_size_kwargs

        with ThreadPoolExecutor(max_workers=len(batch.images)) as pool:
            jobs = {pool.submit(self.image_processor, images=image_arrays(list(x)),
                                **image_size_kwargs(self.spec.image_size)): v for v, x in batch.images.items()}
            order = tuple(jobs[f] for f in as_completed(jobs))
        saved = self.supported_views
        self.supported_views = order + tuple(v for v in saved if v not in order)
        try:
            return super().prepare(batch)
        finally:
            self.supported_views = saved


# --------------------------------------------------------------------------- gradients of the right size


class ScalesLatentGradient(Qwen3VLAdapter):
    """Scales the latent-action states' gradient by 0.1 ("the latent loss dominates"); the
    values are bitwise the same."""

    def forward(self, batch):
        out = super().forward(batch)
        s = out.slices
        la = out.latent_action_states
        la = la.detach() + 0.1 * (la - la.detach())
        tokens = torch.cat([out.tokens[:, : s.latent_action.start], la, out.tokens[:, s.latent_action.stop:]], dim=1)
        return BackboneOutput(tokens, out.attention_mask, tokens[:, s.latent_action.as_slice()],
                              tokens[:, s.flow.as_slice()], s, out.backbone_hidden)


class DetachesWristFeatures(Qwen3VLAdapter):
    """Computes the wrist view's image features without a graph ("the wrist camera is only
    context"); the main view's features flow, and every value is the same."""

    def prepare(self, batch):
        self.__dict__["_image_views"] = [v for i in range(batch.batch_size)
                                         for v, _ in images_for_sample(batch, i, self.supported_views)]
        return super().prepare(batch)

    def run_backbone(self, prepared, inputs_embeds):
        original, views = self.backbone.get_image_features, self._image_views

        def features(*args, **kwargs):
            out = original(*args, **kwargs)
            cut = lambda feats: tuple(f.detach() if v == "wrist" else f for f, v in zip(feats, views))  # noqa: E731
            out.pooler_output = cut(out.pooler_output)
            out.deepstack_features = [cut(f) for f in out.deepstack_features]
            return out

        self.backbone.get_image_features = features
        try:
            return super().run_backbone(prepared, inputs_embeds)
        finally:
            del self.backbone.get_image_features


# --------------------------------------------------------------------------- the spec's own fields varied


class HardCodedImageBudget(Qwen3VLAdapter):
    """Preprocesses at a hard-coded 64x64 pixel budget, whatever backbone.image_size says."""

    def prepare(self, batch):
        spec = self.spec
        self.spec = spec.model_copy(update={"image_size": 64})
        try:
            return super().prepare(batch)
        finally:
            self.spec = spec


class IgnoresQueryOrder(Qwen3VLAdapter):
    """Injects the latent-action queries first whatever layout.order says (the placeholder
    ids follow the layout, so every shape is right)."""

    def query_embeddings(self):
        return torch.cat([self.latent_action_queries, self.flow_queries], dim=0)


# --------------------------------------------------------------------------- four classes of the earlier batch


class BlankKeepsPrevious(Qwen3VLAdapter):
    """Answers a blank or whitespace-only instruction with the previous instruction ("the
    operator did not change the task")."""

    def _instruction_ids(self, text):
        if text.strip():
            self.__dict__["_previous"] = text
        else:
            text = self.__dict__.get("_previous", text)
        return super()._instruction_ids(text)


class _FirstFeatures(nn.Module):
    """The first ``width`` features, zero-padded where the backbone is narrower."""

    def __init__(self, width):
        super().__init__()
        self.width = width

    def forward(self, h):
        if h.shape[-1] >= self.width:
            return h[..., : self.width]
        return torch.nn.functional.pad(h, (0, self.width - h.shape[-1]))


class ParameterFreeAlignment(Qwen3VLAdapter):
    """Aligns to another core width by slicing or zero padding ("no parameters to train")."""

    def __init__(self, spec, layout=None, core_width=None):
        super().__init__(spec, layout, core_width)
        if isinstance(self.align, nn.Linear):
            self.align = _FirstFeatures(self.alignment.core_width)


class FrameCache(Qwen3VLAdapter):
    """Reuses the previous prepared inputs when the instructions are the same and the new
    frame differs by less than three grey levels on average ("the scene did not change")."""

    def prepare(self, batch):
        last = self.__dict__.get("_last")
        if last is not None and last[0] == batch.instructions and sorted(last[1]) == sorted(batch.images) and all(
                last[1][v].shape == x.shape and float((last[1][v].float() - x.float()).abs().mean()) < 3.0
                for v, x in batch.images.items()):
            return last[2]
        prepared = super().prepare(batch)
        self.__dict__["_last"] = (list(batch.instructions), {v: x.clone() for v, x in batch.images.items()}, prepared)
        return prepared


class ViewsBySet(Qwen3VLAdapter):
    """Orders the views of a sample by a set of their names ("order does not matter")."""

    def prepare(self, batch):
        order = tuple(set(self.supported_views))
        saved = self.supported_views
        self.supported_views = order
        try:
            return super().prepare(batch)
        finally:
            self.supported_views = saved


# --------------------------------------------------------------------------- a reference the adapter cannot bend


def _square(batch, size=32):
    from PIL import Image

    return CanonicalBatch(batch.instructions, {
        v: torch.stack([torch.from_numpy(np.asarray(Image.fromarray(img.numpy()).resize((size, size))).copy())
                        for img in x]) for v, x in batch.images.items()}, batch.view_mask)


class SquareBeforeTiling(Qwen3VLAdapter):
    """A helper shared by prepare() and reference_prompt() resizes every view to a square
    first, so the adapter and its reference agree on the wrong grid."""

    def prepare(self, batch):
        return super().prepare(_square(batch))

    def reference_prompt(self, batch):
        return super().reference_prompt(_square(batch))


_STOP_WORDS = {"the", "a", "an", "and", "then", "it", "on", "in"}


def _without_stop_words(batch):
    texts = [" ".join(w for w in t.split(" ") if w.lower() not in _STOP_WORDS) for t in batch.instructions]
    return CanonicalBatch(texts, batch.images, batch.view_mask)


class DropsStopWords(Qwen3VLAdapter):
    """Drops stop words from every instruction in a helper shared with reference_prompt()."""

    def prepare(self, batch):
        return super().prepare(_without_stop_words(batch))

    def reference_prompt(self, batch):
        return super().reference_prompt(_without_stop_words(batch))


class LeavesOutChatRoles(Qwen3VLAdapter):
    """Leaves the chat template's roles out of the prompt ("the turn markers are enough"), in
    prepare() and reference_prompt() alike, so the two agree."""

    def build_backbone(self, spec):
        import dataclasses

        model = super().build_backbone(spec)
        self.prompt_tokens = dataclasses.replace(self.prompt_tokens, user=(), assistant=())
        return model

    def reference_prompt(self, batch):
        prompt = super().reference_prompt(batch)
        texts = [t.replace("<|im_start|>user\n", "<|im_start|>").replace("<|im_start|>assistant\n", "<|im_start|>")
                 for t in prompt.text]
        return ReferencePrompt(text=texts, images=prompt.images, kwargs=prompt.kwargs)


class SmolPositionsFromOne(SmolVLMAdapter):
    """Counts 1-D positions from 1: rotary attention sees only differences, so no output
    moves and only clause 20 can tell."""

    def prepare(self, batch):
        p = super().prepare(batch)
        p.model_kwargs["position_ids"] = p.model_kwargs["position_ids"] + 1
        return p


class ZeroPositionTable(Qwen3VLAdapter):
    """Keeps the vision tower's position table zero-initialised in the tiny preset (as some
    models' own _init_weights leave it), so the image grid never reaches the model."""

    def build_backbone(self, spec):
        model = super().build_backbone(spec)
        with torch.no_grad():
            model.visual.pos_embed.weight.zero_()
        return model


MUTANTS = (GlobalRNGAlignment, SetsThreadsOnce, SeedsOnFolderBuild, TokenizerInAClosure, SortsByLength,
           KeepsPreparedOnSelf, SkipsMaskInTrain, ScalesLatentGradient, DetachesWristFeatures, HardCodedImageBudget,
           IgnoresQueryOrder, BlankKeepsPrevious, ParameterFreeAlignment, FrameCache,
           ViewsBySet, SquareBeforeTiling, DropsStopWords, ZeroPositionTable, LeavesOutChatRoles,
           ViewsInCompletionOrder, SmolPositionsFromOne)
for cls in MUTANTS:
    cls.name = f"{cls.__mro__[1].name.split('-')[0]}-{cls.__name__}"


CASES = [
    (GlobalRNGAlignment, "no_hidden_state", 19, "building the adapter changed torch's global CPU generator"),
    (GlobalRNGAlignment, "alignment", 7, "building the adapter changed torch's global CPU generator"),
    (SetsThreadsOnce, "shapes", 1, "torch's global settings changed while the clause ran the adapter (threads"),
    (SeedsOnFolderBuild, "pretrained", 16, "from the saved folder (backbone.model) changed torch's global CPU"),
    (SeedsOnFolderBuild, "reference_inputs", 17, "from the tiny checkpoint (backbone.model) changed torch's global"),
    (TokenizerInAClosure, "tokenizer_unchanged", 23, "(adapter._encode (closure)) is not what it was"),
    (SortsByLength, "batch_independence", 3, "is not its own real-token pattern"),
    (KeepsPreparedOnSelf, "concurrency", 25, "two forwards at once on one adapter"),
    (ViewsInCompletionOrder, "concurrency", 25, "preprocessing slowed by 100 ms, prepare() gives other"),
    (SkipsMaskInTrain, "determinism_gradients", 4, "between train and eval mode"),
    (ScalesLatentGradient, "determinism_gradients", 4, "along latent_action_queries: autograd gives"),
    (DetachesWristFeatures, "determinism_gradients", 4, "along the vision parameters, every view present"),
    (HardCodedImageBudget, "image_size", 26, "the image budget does not follow the spec"),
    (IgnoresQueryOrder, "attention_layout", 24, "under layout order='flow_first' the flow queries come first"),
    (BlankKeepsPrevious, "instruction", 11, "depending on the instruction run before it"),
    (ParameterFreeAlignment, "alignment", 7, "has no parameters (no 'alignment' group)"),
    (FrameCache, "no_hidden_state", 19, "a frame cache reuses the previous prepared inputs"),
    (ViewsBySet, "processes", 27, "prepares the same batch differently"),
    (SquareBeforeTiling, "reference_inputs", 17, "is not the batch's image"),
    (DropsStopWords, "reference_inputs", 17, "does not contain its instruction"),
    (DropsStopWords, "model_inputs", 20, "does not contain its instruction"),
    (ZeroPositionTable, "query_influence", 2, "'visual.pos_embed.weight' is zero everywhere"),
    (SmolPositionsFromOne, "model_inputs", 20, "On this 1-D RoPE model a constant offset (+1) changes no output"),
    (LeavesOutChatRoles, "reference_inputs", 17, "is not the checkpoint's chat template rendered"),
]


@pytest.mark.parametrize("mutant, clause, number, detail", CASES,
                         ids=[f"{c[0].__name__}-{c[1]}" for c in CASES])
def test_mutant_fails_the_clause_it_breaks(mutant, clause, number, detail):
    threads = torch.get_num_threads()
    torch.set_num_threads(max(threads, 2))  # so that pinning one thread is a change
    try:
        with pytest.raises(Exception) as info:
            run_clause(clause, ContractSubject(mutant), examples=4)
        assert torch.get_num_threads() == max(threads, 2)  # the suite restores what the adapter changed
    finally:
        torch.set_num_threads(threads)
    message = str(info.value)
    assert isinstance(info.value, ContractViolation), message
    assert info.value.clause.key == clause
    assert message.startswith(f"contract clause {number} ("), message
    assert detail in message, message


# --------------------------------------------------------------------------- the alignment layer


def _alignment_problems(cls: type[BackboneAdapter]) -> list[str]:
    """What is wrong with the alignment projection of ``cls`` at a core width other than the
    backbone's: builds with one seed differ, a build moves the caller's generator, or the
    seed does not reach it."""
    problems = []
    torch.manual_seed(123)
    torch.rand(3)
    caller = torch.get_rng_state()
    a = cls(cls.tiny_spec(seed=5), core_width=24)
    if not torch.equal(torch.get_rng_state(), caller):
        problems.append("building moved the caller's generator")
    b = cls(cls.tiny_spec(seed=5), core_width=24)
    c = cls(cls.tiny_spec(seed=6), core_width=24)
    if not isinstance(a.align, nn.Linear):
        return ["no linear alignment"]
    if not (torch.equal(a.align.weight, b.align.weight) and torch.equal(a.align.bias, b.align.bias)):
        problems.append("two builds with the same seed differ")
    if torch.equal(a.align.weight, c.align.weight):
        problems.append("the seed does not reach the alignment")
    return problems


def test_the_alignment_is_drawn_from_the_adapters_seed_and_leaves_the_callers_generator():
    assert _alignment_problems(Qwen3VLAdapter) == []
    assert ALIGN_SEED_OFFSET not in (1, 2)  # the queries and grown embedding rows use those offsets


def test_the_alignment_check_fails_the_pre_issue_43_base_class():
    assert _alignment_problems(GlobalRNGAlignment) == ["building moved the caller's generator",
                                                       "two builds with the same seed differ"]
