"""The contract suite catches deliberately broken adapters, naming the clause they break.

Each mutant is a shipped adapter (mostly Qwen3-VL, the fastest tiny backbone) with one
defect an author could plausibly make.
"""

import fnmatch

import numpy as np
import pytest
import torch
from torch import nn

from wamcore.adapter import BackboneAdapter, BackboneOutput, CanonicalBatch, PreparedInputs
from wamcore.backbone import qwen_family
from wamcore.backbone.hf import TransformersAdapter
from wamcore.contract import ContractSubject, ContractViolation, run_clause
from wamcore.specs import QuerySlice, QuerySlices
from wamcore_minicpmv.adapter import MiniCPMVAdapter
from wamcore_qwen35.adapter import Qwen35Adapter
from wamcore_qwen3vl.adapter import Qwen3VLAdapter
from wamcore_smolvlm.adapter import SmolVLMAdapter


class OverlappingSlices(Qwen3VLAdapter):
    """Hands the expert flow states that overlap the latent-action positions."""

    def forward(self, batch):
        out = super().forward(batch)
        n = out.tokens.shape[1]
        la = QuerySlice(start=n - 16, stop=n - 8)
        fl = QuerySlice.model_construct(start=n - 12, stop=n - 4)
        bad = QuerySlices.model_construct(latent_action=la, flow=fl, seq_len=n)
        return BackboneOutput(out.tokens, out.attention_mask, out.latent_action_states,
                              out.tokens[:, n - 12 : n - 4], bad, out.backbone_hidden)


class IgnoresQueries(Qwen3VLAdapter):
    """Feeds the placeholder tokens' own embeddings instead of the learned queries."""

    def query_embeddings(self):
        ids = torch.tensor([self.latent_action_token_id] * 8 + [self.flow_token_id] * 8)
        return self.embed_tokens(ids[None])[0].detach()


class BatchDependent(Qwen3VLAdapter):
    """Normalises the query states over the batch (a sample's output depends on its batch-mates)."""

    def forward(self, batch):
        out = super().forward(batch)
        tokens = out.tokens - out.tokens.mean(dim=0, keepdim=True) * 0.5
        s = out.slices
        return BackboneOutput(tokens, out.attention_mask, tokens[:, s.latent_action.as_slice()],
                              tokens[:, s.flow.as_slice()], s, out.backbone_hidden)


class IgnoresFreeze(Qwen3VLAdapter):
    """Reports the freeze spec but trains everything."""

    def apply_freeze(self, freeze):
        counts = super().apply_freeze(freeze)
        for p in self.parameters():
            p.requires_grad_(True)
        return counts


class ClobbersVocabulary(Qwen3VLAdapter):
    """Re-initialises the token embedding while registering its placeholders."""

    def register_placeholders(self):
        ids = super().register_placeholders()
        with torch.no_grad():
            self.backbone.get_input_embeddings().weight.mul_(1.01)
        return ids


class UnsavedState(Qwen3VLAdapter):
    """Keeps part of its state outside the state dict (lost on save and reload)."""

    def __init__(self, spec, layout=None, core_width=None):
        super().__init__(spec, layout, core_width)
        self.offset = torch.randn(1, generator=torch.Generator().manual_seed(spec.seed)).item()

    def forward(self, batch):
        out = super().forward(batch)
        t = out.tokens + self.offset
        s = out.slices
        return BackboneOutput(t, out.attention_mask, t[:, s.latent_action.as_slice()], t[:, s.flow.as_slice()], s,
                              out.backbone_hidden)


class SkipsAlignment(Qwen3VLAdapter):
    """Returns the backbone's width instead of the core width."""

    def forward(self, batch):
        out = super().forward(batch)
        h, s = out.backbone_hidden, out.slices
        return BackboneOutput(h, out.attention_mask, h[:, s.latent_action.as_slice()], h[:, s.flow.as_slice()], s, h)


class AcceptsGarbage(Qwen3VLAdapter):
    """Skips batch validation and pads whatever it is given."""

    def forward(self, batch):
        batch.validate = lambda views: None
        if not batch.instructions:
            batch.instructions.append("")
        return super().forward(batch)


class DetachedOutputs(Qwen3VLAdapter):
    """Cuts the graph, so nothing upstream can learn."""

    def forward(self, batch):
        out = super().forward(batch)
        t, s = out.tokens.detach(), out.slices
        return BackboneOutput(t, out.attention_mask, t[:, s.latent_action.as_slice()], t[:, s.flow.as_slice()], s,
                              out.backbone_hidden)


# --------------------------------------------------------------------------- plausible one-bug adapters


class NoPlaceholders(Qwen3VLAdapter):
    """Forgets to end the prompt with the query placeholders."""

    def _query_ids(self):
        return [self.tokenizer.pad_token_id] * self.layout.num_queries


class IgnoresWristMask(Qwen3VLAdapter):
    """Puts every view into the prompt, masked or not."""

    def prepare(self, batch):
        return super().prepare(CanonicalBatch(batch.instructions, batch.images, {}))


class DropsWristView(Qwen3VLAdapter):
    """Declares the wrist view but only ever reads the main camera."""

    def prepare(self, batch):
        return super().prepare(CanonicalBatch(batch.instructions, {"main": batch.images["main"]}))


class ReportsPaddingAsReal(Qwen3VLAdapter):
    """Returns an all-True attention mask ("the model already saw the real one")."""

    def forward(self, batch):
        out = super().forward(batch)
        out.attention_mask = torch.ones_like(out.attention_mask)
        return out


class TruncatesInstructionsEarly(Qwen3VLAdapter):
    """Cuts every instruction at a hard-coded 24 tokens, below max_instruction_tokens."""

    def _instruction_ids(self, text):
        return super()._instruction_ids(text)[:24]


class IgnoresInstructionLimit(Qwen3VLAdapter):
    """Declares truncation but never applies max_instruction_tokens."""

    def _instruction_ids(self, text):
        return list(self.tokenizer(text, add_special_tokens=False, split_special_tokens=True)["input_ids"])


class IgnoresOverflowConfig(Qwen3VLAdapter):
    """Truncates on its own, silently, even where the config says instruction_overflow: error."""

    def _instruction_ids(self, text):
        ids = self.tokenizer(text, add_special_tokens=False, split_special_tokens=True)["input_ids"]
        return list(ids)[: self.spec.max_instruction_tokens]


class ControlTokensAsMarkup(Qwen3VLAdapter):
    """Tokenizes user text with special tokens recognised: a typed "<|image_pad|>" becomes an image slot."""

    def _instruction_ids(self, text):
        return list(self.tokenizer(text, add_special_tokens=False)["input_ids"])[: self.spec.max_instruction_tokens]


class SwapsChannelsInPlace(Qwen3VLAdapter):
    """Converts RGB to BGR in the caller's own image tensors."""

    def prepare(self, batch):
        for img in batch.images.values():
            img.copy_(img.flip(-1))
        return super().prepare(batch)


class PunctuatesInPlace(Qwen3VLAdapter):
    """Appends a full stop to the caller's instructions (normalising them in place)."""

    def prepare(self, batch):
        for i, text in enumerate(batch.instructions):
            batch.instructions[i] = text.rstrip(".") + "."
        return super().prepare(batch)


class SharesQueryParameter(Qwen3VLAdapter):
    """Ties both query groups to one parameter when their counts agree."""

    def __init__(self, spec, layout=None, core_width=None):
        super().__init__(spec, layout, core_width)
        if self.flow_queries.shape == self.latent_action_queries.shape:
            self.flow_queries = self.latent_action_queries


class UnfreezesInTrain(Qwen3VLAdapter):
    """Switches every parameter back to trainable in train()."""

    def train(self, mode=True):
        super().train(mode)
        if mode:
            for p in self.parameters():
                p.requires_grad_(True)
        return self


class IgnoresDtype(Qwen3VLAdapter):
    """Always builds the backbone in float32, whatever spec.dtype says."""

    def build_backbone(self, spec):
        return super().build_backbone(spec.model_copy(update={"dtype": "float32"}))


class DropsUnknownViews(Qwen3VLAdapter):
    """Silently drops image views it does not support instead of raising."""

    def forward(self, batch):
        kept = {v: x for v, x in batch.images.items() if v in self.supported_views}
        mask = {v: m for v, m in batch.view_mask.items() if v in kept}
        return super().forward(CanonicalBatch(batch.instructions, kept, mask))


class TruncatesACopy(Qwen3VLAdapter):
    """language_layers() returns a new list, so truncation never reaches the model."""

    def language_layers(self):
        return nn.ModuleList(list(self.backbone.language_model.layers))


class DefaultProcessorWhenPretrained(Qwen3VLAdapter):
    """The pretrained path builds a default image processor instead of reading the folder's."""

    def _load_pretrained(self, spec, dtype):
        from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

        model = super()._load_pretrained(spec, dtype)
        vc = model.config.vision_config
        self.image_processor = Qwen2VLImageProcessorPil(
            patch_size=vc.patch_size, merge_size=vc.spatial_merge_size, temporal_patch_size=vc.temporal_patch_size)
        return model


class IgnoresRandomWeights(Qwen3VLAdapter):
    """Loads the checkpoint even when the spec asks for weights='random'."""

    def build_backbone(self, spec):
        return super().build_backbone(spec.model_copy(update={"weights": "pretrained"}))


class FetchesSuppliedWeights(Qwen3VLAdapter):
    """Loads the checkpoint's weights even when the caller supplies every tensor (weights='supplied')."""

    def build_backbone(self, spec):
        if spec.weights == "supplied":
            spec = spec.model_copy(update={"weights": "pretrained"})
        return super().build_backbone(spec)


class SquashesImages(Qwen3VLAdapter):
    """Resizes every view to a square before the processor (the aspect ratio is lost)."""

    def prepare(self, batch):
        from PIL import Image

        size = self.spec.image_size
        squashed = {
            v: torch.stack([torch.from_numpy(np.asarray(Image.fromarray(img.numpy()).resize((size, size))).copy())
                            for img in x]) for v, x in batch.images.items()
        }
        return super().prepare(CanonicalBatch(batch.instructions, squashed, batch.view_mask))


class DropsPositionIds(Qwen3VLAdapter):
    """Leaves position_ids to the model, which then ignores the image grid and the padding."""

    def prepare(self, batch):
        p = super().prepare(batch)
        kwargs = {k: v for k, v in p.model_kwargs.items() if k != "position_ids"}
        return PreparedInputs(p.input_ids, p.attention_mask, kwargs)


class WrongMiniCPMTargetSizes(MiniCPMVAdapter):
    """Reports target sizes as (width, height): the NaViT grid of a non-square image is transposed."""

    def prepare(self, batch):
        p = super().prepare(batch)
        p.model_kwargs["target_sizes"] = p.model_kwargs["target_sizes"].flip(-1)
        return p


class ForgetsFinalNorm(Qwen3VLAdapter):
    """Its freeze groups leave out the language model's final norm."""

    def backbone_groups(self):
        groups = super().backbone_groups()
        groups["language_model"] = ["backbone.language_model.layers.*"]
        return groups


class LenientFreezeGroups(ForgetsFinalNorm):
    """... and "fixes" the resulting error by skipping parameters no pattern matches."""

    def parameter_groups(self):
        patterns = dict(self.backbone_groups())
        patterns["query_embeddings"] = ["latent_action_queries", "flow_queries"]
        patterns["alignment"] = ["align.*"]
        members = {g: [] for g in patterns}
        for n, _ in self.named_parameters():
            hit = [g for g, pats in patterns.items() if any(fnmatch.fnmatchcase(n, p) for p in pats)]
            if hit:
                members[hit[0]].append(n)
        return {g: m for g, m in members.items() if m}


class CachesByInstruction(Qwen3VLAdapter):
    """Caches prepared inputs by the instruction text (images assumed not to change)."""

    def prepare(self, batch):
        cache = self.__dict__.setdefault("_prepared", {})
        key = (tuple(batch.instructions), tuple(sorted(batch.images)))
        if key not in cache:
            cache[key] = super().prepare(batch)
        return cache[key]


class CachesByTensor(Qwen3VLAdapter):
    """Caches pixel preprocessing by the image tensor's storage address."""

    def prepare(self, batch):
        cache = self.__dict__.setdefault("_by_ptr", {})
        key = tuple((v, x.data_ptr(), tuple(x.shape)) for v, x in sorted(batch.images.items()))
        key += (tuple(batch.instructions),)
        if key not in cache:
            cache[key] = super().prepare(batch)
        return cache[key]


class DrawsFromGlobalRNG(Qwen3VLAdapter):
    """Brightness jitter drawn from the global generator (zero amplitude in eval, but drawn)."""

    def prepare(self, batch):
        amount = float(torch.rand(())) * (0.1 if self.training else 0.0)
        del amount
        return super().prepare(batch)


class NoisyInEval(Qwen3VLAdapter):
    """Adds "exploration" noise to its outputs from its own unseeded generator, in eval too."""

    def forward(self, batch):
        out = super().forward(batch)
        gen = self.__dict__.setdefault("_noise", torch.Generator().manual_seed(torch.seed() % 2**31))
        t = out.tokens + 1e-3 * torch.randn(out.tokens.shape, generator=gen)
        s = out.slices
        return BackboneOutput(t, out.attention_mask, t[:, s.latent_action.as_slice()], t[:, s.flow.as_slice()], s,
                              out.backbone_hidden)


class UnseededExtraInit(Qwen3VLAdapter):
    """Re-draws the final norm after construction, from the unseeded global generator (inside
    build_backbone the base class seeds it from spec.seed since issue 43)."""

    def __init__(self, spec, layout=None, core_width=None):
        super().__init__(spec, layout, core_width)
        with torch.no_grad():
            self.backbone.language_model.norm.weight.normal_(1.0, 0.1)


class ReseedsGlobalRNG(Qwen3VLAdapter):
    """Calls torch.manual_seed in prepare "to make preprocessing deterministic"."""

    def prepare(self, batch):
        torch.manual_seed(self.spec.seed)
        return super().prepare(batch)


class BlankForMaskedWrist(Qwen3VLAdapter):
    """Feeds a black image where the wrist view is masked, instead of leaving it out."""

    def prepare(self, batch):
        images = {v: x.clone() for v, x in batch.images.items()}
        for v, m in batch.view_mask.items():
            images[v][~m] = 0
        return super().prepare(CanonicalBatch(batch.instructions, images, {}))


class StripsControlStrings(Qwen3VLAdapter):
    """Deletes anything that looks like a special token from user text."""

    def _instruction_ids(self, text):
        for t in self.tokenizer.all_special_tokens:
            text = text.replace(t, "")
        return super()._instruction_ids(text)


class AlignmentNeverFrozen(Qwen3VLAdapter):
    """Freezes the backbone groups but always trains the alignment projection."""

    def apply_freeze(self, freeze):
        counts = super().apply_freeze(freeze)
        for p in self.align.parameters():
            p.requires_grad_(True)
        return counts


class NaNOnSecondForward(Qwen3VLAdapter):
    """A warm-up bug: the second forward after construction returns garbage, then all is well."""

    def forward(self, batch):
        out = super().forward(batch)
        self.__dict__["_calls"] = self.__dict__.get("_calls", 0) + 1
        if self._calls == 2:
            out.tokens = out.tokens * float("nan")
        return out


class ForgetsGlobalImageToken(SmolVLMAdapter):
    """Leaves SmolVLM's <global-img> marker out of each image block."""

    def _image_block(self):
        m = self._markup
        return [m["fake_image_token"], *([m["image_token"]] * self._tokens_per_image), m["fake_image_token"]]


# --------------------------------------------------------------------------- the third pass: general classes


class FourDimensionalMask(Qwen35Adapter):
    """Hands the model an explicit 4-D causal-and-padding mask "to make attention explicit";
    the Gated-DeltaNet layers read only a 2-D padding mask, so padding enters their state."""

    def run_backbone(self, prepared, inputs_embeds):
        m = prepared.attention_mask.bool()
        n = m.shape[1]
        causal = torch.ones(n, n, dtype=torch.bool).tril()
        four_d = (causal[None] & m[:, None, :])[:, None]
        return super().run_backbone(PreparedInputs(prepared.input_ids, four_d, prepared.model_kwargs), inputs_embeds)

    def forward(self, batch):
        out = super().forward(batch)
        out.attention_mask = self.prepare(batch).attention_mask.bool()
        return out


class FloatMaskAtTheBoundary(Qwen3VLAdapter):
    """Passes the attention mask as a 4-D additive float mask (0 / -inf)."""

    def run_backbone(self, prepared, inputs_embeds):
        m = prepared.attention_mask.bool()
        n = m.shape[1]
        allowed = torch.ones(n, n, dtype=torch.bool).tril()[None] & m[:, None, :]
        add = torch.zeros(allowed.shape).masked_fill(~allowed, float("-inf"))[:, None]
        return super().run_backbone(PreparedInputs(prepared.input_ids, add, prepared.model_kwargs), inputs_embeds)

    def forward(self, batch):
        out = super().forward(batch)
        out.attention_mask = self.prepare(batch).attention_mask.bool()
        return out


class ClassDefaultNormalisation(Qwen3VLAdapter):
    """Builds its image processor from the class defaults (CLIP's mean/std), on every path."""

    def build_backbone(self, spec):
        from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

        model = super().build_backbone(spec)
        vc = model.config.vision_config
        self.image_processor = Qwen2VLImageProcessorPil(
            patch_size=vc.patch_size, merge_size=vc.spatial_merge_size, temporal_patch_size=vc.temporal_patch_size)
        return model


class ClassDefaultReference(ClassDefaultNormalisation):
    """... and builds the reference processor the same way, so the two agree."""

    def reference_processor(self, folder):
        processor = super().reference_processor(folder)
        processor.image_processor = self.image_processor
        return processor


class DeclaresNoReference(Qwen3VLAdapter):
    """An adapter written before the suite built the reference: no reference_prompt."""

    def reference_prompt(self, batch):
        return None


class PositionsFromOne(Qwen3VLAdapter):
    """Counts positions from 1, and its own reference_inputs agrees (the old opt-in check passed)."""

    def prepare(self, batch):
        p = super().prepare(batch)
        p.model_kwargs["position_ids"] = p.model_kwargs["position_ids"] + 1
        return p

    def reference_inputs(self, batch):
        return None


class RetainsOutputs(Qwen3VLAdapter):
    """Keeps every output "for debugging"."""

    def forward(self, batch):
        out = super().forward(batch)
        self.__dict__.setdefault("_history", []).append(out.tokens)
        return out


class HookPerCall(Qwen3VLAdapter):
    """Registers a forward hook on the language model in every forward and never removes it."""

    def forward(self, batch):
        self.backbone.language_model.register_forward_hook(lambda module, args, output: None)
        return super().forward(batch)


class FollowsCallerDictOrder(Qwen3VLAdapter):
    """Builds the prompt in the order of the caller's images dict, not its own view order."""

    def prepare(self, batch):
        order = tuple(v for v in batch.images if v in self.supported_views)
        saved = self.supported_views
        self.supported_views = order
        try:
            return super().prepare(batch)
        finally:
            self.supported_views = saved


class ProcessorAddsTokens(Qwen3VLAdapter):
    """Builds a processor on its own tokenizer on the first forward; the processor adds its
    location tokens to that tokenizer (as PaliGemma's does)."""

    def prepare(self, batch):
        if "_processor" not in self.__dict__:
            self.__dict__["_processor"] = True
            self.tokenizer.add_tokens([f"<loc{i:04d}>" for i in range(16)])
        return super().prepare(batch)


class BidirectionalPrompt(Qwen3VLAdapter):
    """Prefix-LM attention over the whole prompt, queries included (the queries moved into
    the bidirectional prefix)."""

    def run_backbone(self, prepared, inputs_embeds):
        m = prepared.attention_mask.bool()
        full = (m[:, None, :] & m[:, :, None]) | torch.eye(m.shape[1], dtype=torch.bool)[None]
        return super().run_backbone(PreparedInputs(prepared.input_ids, full[:, None], prepared.model_kwargs),
                                    inputs_embeds)

    def forward(self, batch):
        out = super().forward(batch)
        out.attention_mask = self.prepare(batch).attention_mask.bool()
        return out


class SlidingWindow(Qwen3VLAdapter):
    """A 32-token sliding-window mask "to save memory": the queries no longer see early tokens."""

    def run_backbone(self, prepared, inputs_embeds):
        m = prepared.attention_mask.bool()
        n = m.shape[1]
        i = torch.arange(n)
        window = (i[None, :] <= i[:, None]) & (i[:, None] - i[None, :] < 32)
        return super().run_backbone(PreparedInputs(prepared.input_ids, (window[None] & m[:, None, :])[:, None],
                                                   prepared.model_kwargs), inputs_embeds)

    def forward(self, batch):
        out = super().forward(batch)
        out.attention_mask = self.prepare(batch).attention_mask.bool()
        return out


class NoGraphInEval(Qwen3VLAdapter):
    """Treats eval() as inference: the forward runs under no_grad whenever the module is in eval mode."""

    def forward(self, batch):
        if self.training:
            return super().forward(batch)
        with torch.no_grad():
            return super().forward(batch)


class LatentActionsFromACopy(Qwen3VLAdapter):
    """Latent-action states read through a detached copy of the context (only the flow
    group trains the backbone)."""

    def forward(self, batch):
        out = super().forward(batch)
        s = out.slices
        la = out.tokens[:, s.latent_action.as_slice()]
        tokens = out.tokens.clone()
        tokens[:, s.latent_action.as_slice()] = la.detach() + 0 * self.latent_action_queries.sum()
        return BackboneOutput(tokens, out.attention_mask, tokens[:, s.latent_action.as_slice()],
                              tokens[:, s.flow.as_slice()], s, out.backbone_hidden)


class UnsavedRunningScale(Qwen3VLAdapter):
    """A running scale of the query states, updated in training and kept in a non-persistent buffer."""

    def __init__(self, spec, layout=None, core_width=None):
        super().__init__(spec, layout, core_width)
        self.register_buffer("running_scale", torch.ones(()), persistent=False)

    def forward(self, batch):
        out = super().forward(batch)
        if self.training:
            with torch.no_grad():
                self.running_scale.mul_(0.5).add_(0.5 * out.tokens.detach().abs().mean())
        t = out.tokens / self.running_scale
        s = out.slices
        return BackboneOutput(t, out.attention_mask, t[:, s.latent_action.as_slice()], t[:, s.flow.as_slice()], s,
                              out.backbone_hidden)


class SetsDefaultDtype(Qwen3VLAdapter):
    """Builds in the spec's dtype by switching torch's default dtype."""

    def build_backbone(self, spec):
        from wamcore.adapter import torch_dtype

        torch.set_default_dtype(torch_dtype(spec.dtype))
        return super().build_backbone(spec)


class ReusesOutputBuffer(Qwen3VLAdapter):
    """Copies every output into one preallocated buffer (an earlier output changes with the next call)."""

    def forward(self, batch):
        out = super().forward(batch)
        if torch.is_grad_enabled():
            return out
        buf = self.__dict__.setdefault("_buffers", {}).setdefault(tuple(out.tokens.shape), torch.empty_like(out.tokens))
        buf.copy_(out.tokens)
        t, s = buf, out.slices
        return BackboneOutput(t, out.attention_mask, t[:, s.latent_action.as_slice()], t[:, s.flow.as_slice()], s,
                              out.backbone_hidden)


class ResizesViewsToMain(Qwen3VLAdapter):
    """Resizes every view to the main camera's size before the processor."""

    def prepare(self, batch):
        from PIL import Image

        h, w = batch.images["main"].shape[1:3]
        resized = {v: x if v == "main" else torch.stack([
            torch.from_numpy(np.asarray(Image.fromarray(img.numpy()).resize((w, h))).copy()) for img in x])
            for v, x in batch.images.items()}
        return super().prepare(CanonicalBatch(batch.instructions, resized, batch.view_mask))


class FirstLineOnly(Qwen3VLAdapter):
    """Keeps only the first line of an instruction ("the rest is a comment")."""

    def _instruction_ids(self, text):
        return super()._instruction_ids(text.split("\n")[0])


class NoTinyCheckpoint(Qwen3VLAdapter):
    """Written for the 9-clause suite, on the bare BackboneAdapter: no save_tiny_checkpoint."""

    save_tiny_checkpoint = classmethod(BackboneAdapter.save_tiny_checkpoint.__func__)


class CropsLargeImages(Qwen3VLAdapter):
    """Crops every image to its top-left 96x96 pixels ("the tower's position table is 96")."""

    def prepare(self, batch):
        return super().prepare(CanonicalBatch(batch.instructions, {v: x[:, :96, :96].contiguous() for v, x in
                                                                   batch.images.items()}, batch.view_mask))


MUTANTS = (FourDimensionalMask, FloatMaskAtTheBoundary, ClassDefaultNormalisation, ClassDefaultReference,
           DeclaresNoReference, PositionsFromOne, RetainsOutputs, HookPerCall, FollowsCallerDictOrder,
           ProcessorAddsTokens, BidirectionalPrompt, SlidingWindow, NoGraphInEval, LatentActionsFromACopy,
           UnsavedRunningScale, SetsDefaultDtype, ReusesOutputBuffer, ResizesViewsToMain, FirstLineOnly,
           CropsLargeImages, NoTinyCheckpoint,
           ForgetsGlobalImageToken, NaNOnSecondForward, BlankForMaskedWrist, StripsControlStrings, AlignmentNeverFrozen, UnseededExtraInit, ReseedsGlobalRNG, NoisyInEval, OverlappingSlices, IgnoresQueries, BatchDependent, IgnoresFreeze, ClobbersVocabulary, UnsavedState,
           SkipsAlignment, AcceptsGarbage, DetachedOutputs, NoPlaceholders, IgnoresWristMask, DropsWristView,
           ReportsPaddingAsReal, TruncatesInstructionsEarly, IgnoresInstructionLimit, ControlTokensAsMarkup,
           SwapsChannelsInPlace, PunctuatesInPlace, SharesQueryParameter, UnfreezesInTrain, IgnoresDtype,
           DropsUnknownViews, TruncatesACopy, DefaultProcessorWhenPretrained, IgnoresRandomWeights, SquashesImages,
           DropsPositionIds, WrongMiniCPMTargetSizes, ForgetsFinalNorm, LenientFreezeGroups, CachesByInstruction,
           CachesByTensor, DrawsFromGlobalRNG)
for cls in MUTANTS:
    cls.name = f"{cls.__mro__[1].name.split('-')[0]}-{cls.__name__}"


CASES = [
    (OverlappingSlices, "shapes", 1, "overlaps"),
    (IgnoresQueries, "query_influence", 2, "do not change the query states"),
    (BatchDependent, "batch_independence", 3, "differ by"),
    (IgnoresFreeze, "determinism_gradients", 4, "frozen group"),
    (ClobbersVocabulary, "vocabulary_safety", 5, "original token embedding rows changed"),
    (UnsavedState, "save_reload", 6, "differ after save and reload"),
    (SkipsAlignment, "alignment", 7, "aligned width"),
    (AcceptsGarbage, "bad_input", 8, "empty instruction list"),
    (DetachedOutputs, "training_smoke", 9, "carry no gradient"),
    (NoPlaceholders, "shapes", 1, "must end every row with the query placeholders"),
    (IgnoresWristMask, "view_masks", 10, "masked-out 'wrist' image"),
    (DropsWristView, "view_masks", 10, "changing only the 'wrist' image"),
    (ReportsPaddingAsReal, "batch_independence", 3, "attention_mask of sample"),
    (TruncatesInstructionsEarly, "instruction", 11, "differ only in the last word"),
    (IgnoresInstructionLimit, "instruction", 11, "does not apply spec.max_instruction_tokens"),
    (ControlTokensAsMarkup, "instruction", 11, "split_special_tokens"),
    (IgnoresOverflowConfig, "instruction", 11, "instruction_overflow='error' but an instruction longer"),
    (SwapsChannelsInPlace, "caller_batch", 12, "batch.images['main'] changed in place"),
    (PunctuatesInPlace, "caller_batch", 12, "batch.instructions changed"),
    (SharesQueryParameter, "query_parameters", 13, "'flow_queries' is not in named_parameters()"),
    (UnfreezesInTrain, "determinism_gradients", 4, "train()/eval() must not change requires_grad"),
    (IgnoresDtype, "dtype", 14, "build_backbone ignores spec.dtype"),
    (DropsUnknownViews, "bad_input", 8, "unsupported view name: accepted without error"),
    (TruncatesACopy, "truncation", 15, "returns a copy"),
    (DefaultProcessorWhenPretrained, "pretrained", 16, "tiny checkpoint loaded through backbone.model"),
    (IgnoresRandomWeights, "pretrained", 16, "weights='random' loaded the checkpoint's weights"),
    (FetchesSuppliedWeights, "pretrained", 16, "weights='supplied' loaded the checkpoint's weights"),
    (SquashesImages, "reference_inputs", 17, "input_ids has shape"),
    (DropsPositionIds, "model_inputs", 20, "position ids of sample"),
    (WrongMiniCPMTargetSizes, "reference_inputs", 17, "target_sizes differs"),
    (ForgetsFinalNorm, "freeze_groups", 18, "belongs to no freeze group"),
    (LenientFreezeGroups, "freeze_groups", 18, "in no freeze group, e.g. 'backbone.language_model.norm.weight'"),
    (CachesByInstruction, "no_hidden_state", 19, "depend on the batches run before it"),
    (CachesByTensor, "no_hidden_state", 19, "cache keyed by tensor identity"),
    (DrawsFromGlobalRNG, "no_hidden_state", 19, "changed torch's global CPU generator"),
    (NaNOnSecondForward, "shapes", 1, "did not repeat"),
    (ForgetsGlobalImageToken, "reference_inputs", 17, "input_ids has shape"),
    (BlankForMaskedWrist, "view_masks", 10, "must be left out of the prompt"),
    (StripsControlStrings, "instruction", 11, "dropped instead of kept as text"),
    (AlignmentNeverFrozen, "determinism_gradients", 4, "group 'alignment'"),
    # every build is checked for what it does to the caller's generator (issue 43), which is seen first
    (UnseededExtraInit, "save_reload", 6, "building the adapter changed torch's global CPU generator"),
    (ReseedsGlobalRNG, "no_hidden_state", 19, "changed torch's global CPU generator"),
    # a clause that compares forwards reports nondeterminism and in-place changes as what they are
    (NoisyInEval, "save_reload", 6, "two forwards of the same batch in eval mode give different"),
    (NoisyInEval, "vocabulary_safety", 5, "two forwards of the same batch in eval mode give different"),
    (SwapsChannelsInPlace, "vocabulary_safety", 5, "the forward modified the caller's batch"),
    # the third pass, one or more per class of the issue
    (FloatMaskAtTheBoundary, "model_inputs", 20, "the language model receives attention_mask as"),
    (ClassDefaultNormalisation, "reference_inputs", 17, "pixel_values differs"),
    (ClassDefaultReference, "reference_inputs", 17, "preprocessor_config.json says"),
    (RetainsOutputs, "resources", 21, "tensors reachable from the adapter"),
    (HookPerCall, "resources", 21, "hooks"),
    (FollowsCallerDictOrder, "container_order", 22, "another dict order"),
    (FourDimensionalMask, "batch_independence", 3, "padding leaks into real tokens"),
    (DeclaresNoReference, "reference_inputs", 17, "reference_prompt() is not implemented"),
    (PositionsFromOne, "model_inputs", 20, "position ids of sample"),
    (ProcessorAddsTokens, "tokenizer_unchanged", 23, "tokens were added"),
    (BidirectionalPrompt, "attention_layout", 24, "causal suffix"),
    (SlidingWindow, "attention_layout", 24, "cannot attend"),
    (NoGraphInEval, "determinism_gradients", 4, "grad mode"),
    (LatentActionsFromACopy, "determinism_gradients", 4, "a loss on latent_action_states alone"),
    (UnsavedRunningScale, "save_reload", 6, "after 3 training steps"),
    (SetsDefaultDtype, "no_hidden_state", 19, "global settings"),
    (ReusesOutputBuffer, "no_hidden_state", 19, "an earlier output"),
    (ResizesViewsToMain, "reference_inputs", 17, "input_ids"),
    (FirstLineOnly, "instruction", 11, "differ only in the last word"),
    (CropsLargeImages, "reference_inputs", 17, "input_ids"),
    (NoTinyCheckpoint, "pretrained", 16, "section 'save_tiny_checkpoint'"),
]


@pytest.mark.parametrize("mutant, clause, number, detail", CASES, ids=[c[0].__name__ for c in CASES])
def test_mutant_fails_the_clause_it_breaks(mutant, clause, number, detail):
    with pytest.raises(Exception) as info:
        run_clause(clause, ContractSubject(mutant), examples=4)
    message = str(info.value)
    assert isinstance(info.value, ContractViolation), message
    assert info.value.clause.key == clause
    assert message.startswith(f"contract clause {number} ("), message
    assert detail in message, message


def test_errors_inside_the_adapter_are_violations_with_the_cause_kept():
    with pytest.raises(ContractViolation) as info:
        run_clause("shapes", ContractSubject(NoPlaceholders), examples=1)
    assert info.value.clause.key == "shapes"
    assert "raised RuntimeError" in str(info.value)
    assert isinstance(info.value.__cause__, RuntimeError)


def test_run_clause_counts_the_examples_drawn():
    values = run_clause("query_parameters", ContractSubject(Qwen3VLAdapter), examples=2)
    assert values["examples"] == 2


def test_the_real_adapter_passes_the_clauses_the_mutants_fail():
    subject = ContractSubject(Qwen3VLAdapter)
    for clause in ("shapes", "batch_independence", "save_reload", "bad_input"):
        run_clause(clause, subject, examples=2)


class DefaultTinyCheckpoint(SmolVLMAdapter):
    """SmolVLM on the inherited save_tiny_checkpoint (the upgrade path for a 9-clause adapter)."""

    name = "smolvlm-DefaultTinyCheckpoint"
    save_tiny_checkpoint = classmethod(TransformersAdapter.save_tiny_checkpoint.__func__)


def test_the_default_tiny_checkpoint_passes_the_clauses_that_load_it():
    subject = ContractSubject(DefaultTinyCheckpoint)
    for clause in ("pretrained", "reference_inputs"):
        run_clause(clause, subject, examples=1)
