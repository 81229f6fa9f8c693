"""What the Qwen-family adapters (Qwen3-VL, Qwen3.5) share.

Both models take the same inputs: a chat prompt with ``<|vision_start|> <|image_pad|>*N
<|vision_end|>`` image blocks, ``pixel_values`` / ``image_grid_thw`` from
``Qwen2VLImageProcessor`` and multimodal RoPE positions (``get_rope_index``). The prompt is
built here directly (no chat-template engine, no combined processor, which needs
torchvision), so the placeholder positions are under our control.

The adapter passes ``position_ids`` itself: with only ``inputs_embeds`` the models cannot
derive M-RoPE positions (they fall back to cached ``rope_deltas`` or plain 1-D positions,
which would ignore the image grid and left padding).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, ClassVar, Sequence

import numpy as np
import torch
from torch import nn

from wamcore.adapter import (
    CanonicalBatch,
    PreparedInputs,
    ReferencePrompt,
    images_for_sample,
    left_pad,
    torch_dtype,
)
from wamcore.backbone.hf import TransformersAdapter, init_seeded
from wamcore.io import atomic_folder
from wamcore.specs import BackboneSpec, SpecError

#: Qwen special tokens the tiny tokenizer carries (the real vocabularies have them too)
QWEN_SPECIAL_TOKENS = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|vision_pad|>",
    "<|image_pad|>",
    "<|video_pad|>",
)
QWEN_PAD_TOKEN = "<|endoftext|>"
#: unused embedding rows of the tiny vocabulary, like the real checkpoints have
TINY_UNUSED_ROWS = 8
#: image mean / std of the real Qwen3-VL and Qwen3.5 preprocessor configs
QWEN_IMAGE_MEAN = (0.5, 0.5, 0.5)
QWEN_IMAGE_STD = (0.5, 0.5, 0.5)
#: Gated-DeltaNet sizes of the tiny Qwen3.5 text tower (Qwen3.5's, and MiniCPM-V 4.6's text tower)
TINY_LINEAR_ATTENTION = {
    "attn_output_gate": True,
    "linear_conv_kernel_dim": 2,
    "linear_key_head_dim": 16,
    "linear_value_head_dim": 16,
    "linear_num_key_heads": 4,
    "linear_num_value_heads": 8,
}


# --------------------------------------------------------------------------- tiny configs


#: the Qwen3-VL chat template's rendering of user turns of images and text (no system turn),
#: as the hub checkpoints' chat_template gives it; the tiny checkpoint carries it, so the
#: contract can build the reference prompt from the checkpoint's files
QWEN_CHAT_TEMPLATE = (
    r"{% for message in messages %}{{ '<|im_start|>' + message.role + '\n' }}"
    r"{% if message.content is string %}{{ message.content }}{% else %}{% for c in message.content %}"
    r"{% if c.type == 'image' %}{{ '<|vision_start|><|image_pad|><|vision_end|>' }}"
    r"{% elif c.type == 'text' %}{{ c.text }}{% endif %}{% endfor %}{% endif %}{{ '<|im_end|>\n' }}{% endfor %}"
    r"{% if add_generation_prompt %}{{ '<|im_start|>assistant\n' }}{% endif %}"
)


def tiny_tokenizer():
    """Byte-level tokenizer with the Qwen special tokens (``<|endoftext|>`` pads, as in Qwen)
    and the chat template's rendering of image-and-text user turns."""
    from wamcore.backbone.tokenizer import build_byte_tokenizer

    tok = build_byte_tokenizer(QWEN_SPECIAL_TOKENS, pad_token=QWEN_PAD_TOKEN)
    tok.chat_template = QWEN_CHAT_TEMPLATE
    return tok


def tiny_vocab_size(tokenizer) -> int:
    return len(tokenizer) + TINY_UNUSED_ROWS


def mrope_section(rotary_half: int) -> list[int]:
    """Split ``rotary_half`` frequency slots over (T, H, W); interleaved M-RoPE gives H and W
    every third slot, so each gets at most a third."""
    if rotary_half < 3:
        raise SpecError(f"M-RoPE needs at least 3 rotary frequency slots, got {rotary_half}")
    hw = rotary_half // 3
    return [rotary_half - 2 * hw, hw, hw]


@dataclass(frozen=True)
class TinyTextDims:
    hidden_size: int
    num_attention_heads: int
    num_key_value_heads: int
    head_dim: int
    mrope_section: list[int]


def tiny_text_dims(hidden_size: int, partial_rotary_factor: float = 1.0, min_head_dim: int = 8) -> TinyTextDims:
    """Head layout for a tiny text tower of width ``hidden_size`` (a multiple of 8, >= 16):
    4 query heads, 2 key/value heads, head_dim = hidden/4 but at least ``min_head_dim``."""
    if not isinstance(hidden_size, int) or hidden_size < 16 or hidden_size % 8:
        raise SpecError(
            f"backbone.preset_hidden_size must be a multiple of 8 and at least 16, got {hidden_size!r}"
        )
    heads, kv = 4, 2
    head_dim = max(min_head_dim, hidden_size // heads)
    rotary = int(head_dim * partial_rotary_factor)
    return TinyTextDims(hidden_size, heads, kv, head_dim, mrope_section(rotary // 2))


def tiny_vision_config(out_hidden_size: int) -> dict[str, Any]:
    """Tiny vision tower (sizes of the transformers test suite); its merger emits the text width."""
    return dict(
        depth=2,
        hidden_size=32,
        intermediate_size=37,
        num_heads=4,
        in_channels=3,
        patch_size=16,
        spatial_merge_size=1,
        temporal_patch_size=2,
        out_hidden_size=out_hidden_size,
        num_position_embeddings=16,
    )


def special_token_ids(tokenizer) -> dict[str, int]:
    """Ids of the image / video / vision start / vision end tokens, for the model config."""
    ids = {
        "image_token_id": "<|image_pad|>",
        "video_token_id": "<|video_pad|>",
        "vision_start_token_id": "<|vision_start|>",
        "vision_end_token_id": "<|vision_end|>",
    }
    return {k: _token_id(tokenizer, t) for k, t in ids.items()}


def _token_id(tokenizer, token: str) -> int:
    tid = tokenizer.convert_tokens_to_ids(token)
    if tid is None or tid == tokenizer.unk_token_id or tokenizer.convert_ids_to_tokens(tid) != token:
        raise SpecError(f"the tokenizer has no {token!r} token, which the Qwen prompt needs")
    return int(tid)


def build_image_processor(patch_size: int, merge_size: int, temporal_patch_size: int):
    """The real ``Qwen2VLImageProcessor`` (PIL backend; no torchvision)."""
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    return Qwen2VLImageProcessorPil(
        patch_size=patch_size,
        merge_size=merge_size,
        temporal_patch_size=temporal_patch_size,
        image_mean=list(QWEN_IMAGE_MEAN),
        image_std=list(QWEN_IMAGE_STD),
    )


def write_hub_folder(folder: str, model, tokenizer, image_processor) -> str:
    """Write model weights (safetensors), tokenizer and preprocessor config into ``folder``
    through a temporary sibling folder renamed into place (the folder appears complete or not
    at all). ``folder`` must not exist or be empty."""
    folder = os.path.abspath(folder)
    if os.path.exists(folder) and (not os.path.isdir(folder) or os.listdir(folder)):
        raise FileExistsError(f"checkpoint folder {folder} exists and is not empty")
    with atomic_folder(folder, overwrite=True) as tmp:  # overwrite: only an empty folder gets here
        model.save_pretrained(tmp, safe_serialization=True)
        tokenizer.save_pretrained(tmp)
        image_processor.save_pretrained(tmp)
    return folder


# --------------------------------------------------------------------------- images


def image_arrays(images: Sequence[torch.Tensor]) -> list[np.ndarray]:
    """(H, W, 3) uint8 tensors -> numpy arrays (copies: the caller's tensors are never touched)."""
    return [np.array(img.detach().to("cpu").numpy(), copy=True) for img in images]


def image_size_kwargs(image_size: int) -> dict[str, Any]:
    """The processor's pixel budget pinned to ``image_size**2`` (min = max), so the spec, not
    the processor's default budget, sets the grid. The processor keeps the aspect ratio
    (Qwen's ``smart_resize``): a non-square image gets a non-square grid."""
    pixels = image_size * image_size
    return {"size": {"shortest_edge": pixels, "longest_edge": pixels}}


def preprocess_images(image_processor, images: Sequence[torch.Tensor], image_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Run the Qwen image processor on the images, in order, at ``image_size**2`` pixels each
    (aspect ratio kept, sides rounded to the patch grid)."""
    out = image_processor(images=image_arrays(images), **image_size_kwargs(image_size), return_tensors="pt")
    return out["pixel_values"], out["image_grid_thw"].long()


def reference_processor(image_processor, tokenizer):
    """transformers' own ``Qwen3VLProcessor`` (the processor of both Qwen3-VL and Qwen3.5
    checkpoints) for images and text only. Its constructor looks up the video-processor
    class, which needs torchvision; with no video processor given, that lookup is skipped."""
    from transformers import Qwen3VLProcessor

    class ImageTextProcessor(Qwen3VLProcessor):
        def check_argument_for_proper_class(self, attribute_name, arg):
            if arg is None:
                return None
            return super().check_argument_for_proper_class(attribute_name, arg)

    return ImageTextProcessor(image_processor=image_processor, tokenizer=tokenizer, video_processor=None)


# --------------------------------------------------------------------------- prompt


@dataclass(frozen=True)
class QwenPromptTokens:
    im_start: int
    im_end: int
    vision_start: int
    vision_end: int
    image_pad: int
    pad: int
    user: tuple[int, ...]
    newline: tuple[int, ...]
    assistant: tuple[int, ...]

    @classmethod
    def from_tokenizer(cls, tokenizer) -> "QwenPromptTokens":
        def enc(text: str) -> tuple[int, ...]:
            return tuple(tokenizer.encode(text, add_special_tokens=False))

        if tokenizer.pad_token_id is None:
            raise SpecError("the tokenizer has no pad token; the Qwen adapters left-pad with it")
        return cls(
            im_start=_token_id(tokenizer, "<|im_start|>"),
            im_end=_token_id(tokenizer, "<|im_end|>"),
            vision_start=_token_id(tokenizer, "<|vision_start|>"),
            vision_end=_token_id(tokenizer, "<|vision_end|>"),
            image_pad=_token_id(tokenizer, "<|image_pad|>"),
            pad=int(tokenizer.pad_token_id),
            user=enc("user\n"),
            newline=enc("\n"),
            assistant=enc("assistant\n"),
        )


def build_prompt_row(
    tokens: QwenPromptTokens,
    instruction_ids: Sequence[int],
    image_token_counts: Sequence[int],
    query_ids: Sequence[int],
) -> tuple[list[int], list[int]]:
    """One sample: ``<|im_start|>user\\n [image blocks] instruction <|im_end|>\\n
    <|im_start|>assistant\\n [queries]``. Returns token ids and mm_token_type_ids
    (1 at image tokens, 0 elsewhere)."""
    ids: list[int] = [tokens.im_start, *tokens.user]
    types: list[int] = [0] * len(ids)
    for n in image_token_counts:
        ids += [tokens.vision_start, *([tokens.image_pad] * n), tokens.vision_end]
        types += [0, *([1] * n), 0]
    tail = [*instruction_ids, tokens.im_end, *tokens.newline, tokens.im_start, *tokens.assistant, *query_ids]
    ids += tail
    types += [0] * len(tail)
    return ids, types


# --------------------------------------------------------------------------- adapter

#: freeze groups over parameter names relative to the adapter (same module tree in both models)
QWEN_BACKBONE_GROUPS: dict[str, tuple[str, ...]] = {
    "vision_tower": ("backbone.visual.patch_embed.*", "backbone.visual.pos_embed.*", "backbone.visual.blocks.*"),
    # the merger into the text width, and Qwen3-VL's DeepStack mergers
    "vision_merger": ("backbone.visual.merger.*", "backbone.visual.deepstack_merger_list.*"),
    "token_embeddings": ("backbone.language_model.embed_tokens.*",),
    "language_model": ("backbone.language_model.layers.*", "backbone.language_model.norm.*"),
}


class QwenFamilyAdapter(TransformersAdapter):
    """The adapter duties for Qwen3-VL and Qwen3.5; a subclass names the classes and the
    tiny config.

    ``backbone.image_size`` is a pixel budget: each view (any size, any aspect ratio) is
    resized by the Qwen processor to about ``image_size**2`` pixels with its aspect ratio
    kept, sides rounded to ``patch_size * spatial_merge_size`` (so a non-square image gets a
    non-square grid, exactly as the model's own processor does)."""

    model_type: ClassVar[str]
    #: the ForConditionalGeneration class name (checkpoints are saved with it)
    conditional_class: ClassVar[str]
    #: whether the model's forward accepts ``input_ids`` together with ``inputs_embeds``
    #: (then the image placeholder mask comes from ids instead of embedding equality)
    forward_takes_ids_with_embeds: ClassVar[bool] = False

    # -- subclass hooks

    @classmethod
    def tiny_config(cls, hidden_size: int = 32, seed: int = 0):
        raise NotImplementedError

    @classmethod
    def model_cls(cls):
        import transformers

        return getattr(transformers, cls.backbone_class)

    @classmethod
    def conditional_cls(cls):
        import transformers

        return getattr(transformers, cls.conditional_class)

    # -- build

    @classmethod
    def build_tiny_model(cls, hidden_size: int = 32, seed: int = 0, attn_implementation: str = "sdpa"):
        """The base model from the tiny config, weights drawn from ``seed`` (float32)."""
        from transformers import AutoModel

        config = cls.tiny_config(hidden_size, seed)
        model = init_seeded(lambda: AutoModel.from_config(config, attn_implementation=attn_implementation), seed)
        if type(model).__name__ != cls.backbone_class:
            raise RuntimeError(f"{cls.name}: tiny config built {type(model).__name__}, expected {cls.backbone_class}")
        return model

    @classmethod
    def save_tiny_checkpoint(cls, folder: str, hidden_size: int = 32, seed: int = 0) -> str:
        """A hub-like folder (ForConditionalGeneration weights, tokenizer, preprocessor
        config) whose base model equals the tiny preset with the same size and seed."""
        base = cls.build_tiny_model(hidden_size, seed)
        full = init_seeded(lambda: cls.conditional_cls()(cls.tiny_config(hidden_size, seed)), seed)
        full.model.load_state_dict(base.state_dict())
        vc = full.config.vision_config
        return write_hub_folder(
            folder,
            full,
            tiny_tokenizer(),
            build_image_processor(vc.patch_size, vc.spatial_merge_size, vc.temporal_patch_size),
        )

    def build_backbone(self, spec: BackboneSpec) -> nn.Module:
        dtype = torch_dtype(spec.dtype)
        if spec.preset == "tiny":
            model = self.build_tiny_model(spec.preset_hidden_size or 32, spec.seed, spec.attn_implementation)
            model = model.to(dtype)
            self.tokenizer = tiny_tokenizer()
            vc = model.config.vision_config
            self.image_processor = build_image_processor(vc.patch_size, vc.spatial_merge_size, vc.temporal_patch_size)
        elif spec.weights == "random":
            model = self._build_random(spec, dtype)
        else:
            model = self._load_pretrained(spec, dtype)
        self._check_consistency(model, spec)
        self.prompt_tokens = QwenPromptTokens.from_tokenizer(self.tokenizer)
        return model

    def _build_random(self, spec: BackboneSpec, dtype: torch.dtype):
        """``model``'s architecture from its config alone, random weights seeded by
        ``spec.seed`` (benchmarks, parameter accounting; works under ``torch.device("meta")``).

        No hub vocabulary is reachable, so the prompt comes from the tiny byte-level
        tokenizer. The embedding keeps the config's full ``vocab_size`` (so parameter counts
        and compute match the real model); the config's special-token ids are pointed at the
        tokenizer's ids, because the model locates image tokens by those ids.
        """
        import json
        from pathlib import Path

        from transformers import AutoModel
        from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

        common = dict(revision=spec.revision, trust_remote_code=spec.trust_remote_code)
        config = self._checked_config(spec, common)
        self.tokenizer = tiny_tokenizer()
        if len(self.tokenizer) > config.text_config.vocab_size:
            raise SpecError(f"{spec.model}: vocab_size {config.text_config.vocab_size} is smaller than the "
                            f"byte-level tokenizer ({len(self.tokenizer)} tokens)")
        for key, tid in special_token_ids(self.tokenizer).items():
            setattr(config, key, tid)
        config.text_config.pad_token_id = self.tokenizer.pad_token_id
        model = init_seeded(
            lambda: AutoModel.from_config(config, dtype=dtype, attn_implementation=spec.attn_implementation),
            spec.seed,
        )
        if type(model).__name__ != self.backbone_class:
            raise SpecError(f"{spec.model}: config builds {type(model).__name__}, expected {self.backbone_class}")
        pre = Path(spec.model) / "preprocessor_config.json"
        if pre.is_file():
            try:
                json.loads(pre.read_text())
            except json.JSONDecodeError as exc:
                raise SpecError(f"{pre}: not valid JSON ({exc})") from exc
            self.image_processor = Qwen2VLImageProcessorPil.from_pretrained(str(pre.parent))
        else:
            vc = config.vision_config
            self.image_processor = build_image_processor(vc.patch_size, vc.spatial_merge_size, vc.temporal_patch_size)
        return model

    def _checked_config(self, spec: BackboneSpec, common: dict):
        """The config of ``spec.model``; an error naming the field when it is another model type."""
        from transformers import AutoConfig

        config = AutoConfig.from_pretrained(spec.model, **common)
        if config.model_type != self.model_type:
            raise SpecError(
                f"backbone.model={spec.model!r} is a {config.model_type!r} model; the {self.name!r} adapter "
                f"expects model_type {self.model_type!r}"
            )
        return config

    def _load_pretrained(self, spec: BackboneSpec, dtype: torch.dtype):
        from transformers import AutoTokenizer
        from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

        common = dict(revision=spec.revision, trust_remote_code=spec.trust_remote_code)
        config = self._checked_config(spec, common)
        if spec.weights == "supplied":  # the caller loads every tensor: build from the config, fetch no weights
            model = self.model_cls()._from_config(config, dtype=dtype, attn_implementation=spec.attn_implementation)
        else:
            model = self.model_cls().from_pretrained(
                spec.model, config=config, dtype=dtype, attn_implementation=spec.attn_implementation, **common
            )
        self.tokenizer = AutoTokenizer.from_pretrained(spec.model, **common)
        self.tokenizer.padding_side = "left"
        self.image_processor = Qwen2VLImageProcessorPil.from_pretrained(spec.model, revision=spec.revision)
        return model

    def _check_consistency(self, model, spec: BackboneSpec) -> None:
        vc = model.config.vision_config
        ip = self.image_processor
        for field, want in (
            ("patch_size", vc.patch_size),
            ("merge_size", vc.spatial_merge_size),
            ("temporal_patch_size", vc.temporal_patch_size),
        ):
            if getattr(ip, field) != want:
                raise SpecError(
                    f"{spec.source}: preprocessor_config.json has {field}={getattr(ip, field)} but the vision "
                    f"config says {want}"
                )
        factor = vc.patch_size * vc.spatial_merge_size
        if spec.image_size % factor:
            raise SpecError(
                f"backbone.image_size={spec.image_size} must be a multiple of patch_size*spatial_merge_size="
                f"{factor} for {self.name}"
            )
        text = model.config.text_config
        if vc.out_hidden_size != text.hidden_size:
            raise SpecError(
                f"{spec.source}: vision out_hidden_size {vc.out_hidden_size} differs from the text hidden size "
                f"{text.hidden_size}"
            )
        ids = special_token_ids(self.tokenizer)
        for key, tid in ids.items():
            if getattr(model.config, key) != tid:
                raise SpecError(
                    f"{spec.source}: config {key}={getattr(model.config, key)} but the tokenizer gives {tid}"
                )

    # -- inputs (placeholders, ids, the token embedding, save_processor: TransformersAdapter)

    def prepare(self, batch: CanonicalBatch) -> PreparedInputs:
        per_sample = [images_for_sample(batch, i, self.supported_views) for i in range(batch.batch_size)]
        flat = [img for sample in per_sample for _, img in sample]
        pixel_values, grid = preprocess_images(self.image_processor, flat, self.spec.image_size)
        merge = self.backbone.config.vision_config.spatial_merge_size
        counts = (grid.prod(-1) // (merge * merge)).tolist()
        rows, type_rows, k = [], [], 0
        query_ids = self._query_ids()
        for i, sample in enumerate(per_sample):
            n = len(sample)
            ids, types = build_prompt_row(
                self.prompt_tokens, self._instruction_ids(batch.instructions[i]), counts[k : k + n], query_ids
            )
            k += n
            rows.append(ids)
            type_rows.append(types)
        input_ids, attention_mask = left_pad(rows, self.prompt_tokens.pad)
        mm_token_type_ids, _ = left_pad(type_rows, 0)
        dev = self.device
        input_ids, attention_mask = input_ids.to(dev), attention_mask.to(dev)
        grid = grid.to(dev)
        position_ids, _ = self.backbone.get_rope_index(
            input_ids, mm_token_type_ids=mm_token_type_ids.to(dev), image_grid_thw=grid, attention_mask=attention_mask
        )
        return PreparedInputs(
            input_ids=input_ids,
            attention_mask=attention_mask,
            model_kwargs={
                "pixel_values": pixel_values.to(dev),
                "image_grid_thw": grid,
                "position_ids": position_ids,
            },
        )

    def run_backbone(self, prepared: PreparedInputs, inputs_embeds: torch.Tensor) -> torch.Tensor:
        ids = prepared.input_ids.to(self.device)
        kwargs = dict(prepared.model_kwargs)
        if self.forward_takes_ids_with_embeds:
            kwargs["input_ids"] = ids
        else:
            self._check_image_rows(ids, inputs_embeds)
        out = self.backbone(
            inputs_embeds=inputs_embeds,
            attention_mask=prepared.attention_mask.to(self.device),
            use_cache=False,
            return_dict=True,
            **kwargs,
        )
        return out.last_hidden_state

    def _check_image_rows(self, ids: torch.Tensor, embeds: torch.Tensor) -> None:
        """Without ids the model finds image positions by comparing each row to the
        ``<|image_pad|>`` embedding; make sure that finds exactly the image tokens."""
        # the embedding module's output, not the raw row (models may scale their embeddings)
        image_pad = torch.tensor([[self.prompt_tokens.image_pad]], device=embeds.device)
        ref = self.embed_tokens(image_pad)[0, 0].to(embeds.dtype)
        found = (embeds == ref).all(-1)
        if not torch.equal(found, ids == self.prompt_tokens.image_pad):
            raise RuntimeError(
                f"{self.name}: rows of inputs_embeds equal to the <|image_pad|> embedding do not match the image "
                f"token positions (another token shares that embedding row); image features would be misplaced"
            )

    def reference_prompt(self, batch: CanonicalBatch) -> ReferencePrompt:
        """The same prompt for transformers' ``Qwen3VLProcessor`` (the processor of both
        Qwen3-VL and Qwen3.5 checkpoints): one image block per present view, the images
        flat, the pixel budget pinned as in ``prepare``."""
        image_block = "<|vision_start|><|image_pad|><|vision_end|>"
        queries = self._query_text()
        texts, images = [], []
        for i in range(batch.batch_size):
            sample = images_for_sample(batch, i, self.supported_views)
            images += [img for _, img in sample]
            texts.append(f"<|im_start|>user\n{image_block * len(sample)}{batch.instructions[i]}<|im_end|>\n"
                         f"<|im_start|>assistant\n{queries}")
        return ReferencePrompt(texts, image_arrays(images),
                               {"images_kwargs": image_size_kwargs(self.spec.image_size)})

    # -- structure

    def backbone_groups(self) -> dict[str, list[str]]:
        return {g: list(p) for g, p in QWEN_BACKBONE_GROUPS.items()}

    def language_layers(self) -> nn.ModuleList:
        return self.backbone.language_model.layers

    def text_config(self) -> Any:
        # the same object as backbone.config.text_config (checked in the tests)
        return self.backbone.language_model.config



def tiny_text_config_common(dims: TinyTextDims, vocab_size: int, partial_rotary_factor: float | None) -> dict[str, Any]:
    rope: dict[str, Any] = {
        "rope_type": "default",
        "rope_theta": 10000.0,
        "mrope_interleaved": True,
        "mrope_section": list(dims.mrope_section),
    }
    if partial_rotary_factor is not None:
        rope["partial_rotary_factor"] = partial_rotary_factor
    return dict(
        vocab_size=vocab_size,
        hidden_size=dims.hidden_size,
        intermediate_size=37,
        num_hidden_layers=2,
        num_attention_heads=dims.num_attention_heads,
        num_key_value_heads=dims.num_key_value_heads,
        head_dim=dims.head_dim,
        max_position_embeddings=1024,
        rope_parameters=rope,
        tie_word_embeddings=True,
    )


__all__ = [
    "QWEN_BACKBONE_GROUPS",
    "QWEN_SPECIAL_TOKENS",
    "QwenFamilyAdapter",
    "QwenPromptTokens",
    "build_image_processor",
    "build_prompt_row",
    "mrope_section",
    "preprocess_images",
    "reference_processor",
    "tiny_text_dims",
    "tiny_tokenizer",
    "tiny_vision_config",
    "tiny_vocab_size",
]
