"""SmolVLM (transformers ``smolvlm``: SigLIP vision tower, pixel-shuffle connector, Llama
text tower) behind the wamcore adapter interface.

How its conventions differ from the Qwen family, and what the adapter does about it:

* images are batch-major: ``pixel_values`` is (B, max_images, 3, S, S) plus a
  ``pixel_attention_mask``; a sample with fewer images (a masked wrist view) gets all-zero
  padding slots, which the model drops. There is no image grid: every image becomes a
  fixed ``(S / (patch * scale_factor))**2`` tokens.
* the prompt is ``<|im_start|>User:`` + per image ``<fake_token_around_image><global-img>
  <image>*n<fake_token_around_image>`` + instruction + ``<end_of_utterance>\\nAssistant:``;
* the text tower uses plain 1-D RoPE; given only ``inputs_embeds`` it numbers positions
  0..L-1 including the left padding. RoPE is relative, so the states barely change, but
  the adapter passes ``position_ids`` counted from each row's first real token, as
  ``generate`` does, so a row's positions never depend on its batch's padding;
* the forward takes ``inputs_embeds`` or ``input_ids``, never both, and then finds image
  positions by comparing rows to the ``<image>`` embedding (checked before each forward).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from wamcore.adapter import (
    MAIN_VIEW,
    WRIST_VIEW,
    CanonicalBatch,
    PreparedInputs,
    ReferencePrompt,
    images_for_sample,
    left_pad,
    torch_dtype,
)
from wamcore.backbone.hf import TransformersAdapter
from wamcore.specs import BackboneSpec, SpecError

#: tokenizer attribute -> SmolVLM's default text for it (as the SmolVLM processor resolves them)
MARKUP = {
    "image_token": "<image>",
    "fake_image_token": "<fake_token_around_image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
}
IM_START = "<|im_start|>"

#: freeze groups: parameter-name patterns relative to the adapter
GROUPS = {
    "vision_tower": ["backbone.vision_model.*"],
    "connector": ["backbone.connector.*"],
    "token_embeddings": ["backbone.text_model.embed_tokens.*"],
    "language_model": ["backbone.text_model.layers.*", "backbone.text_model.norm.*"],
}


class SmolVLMAdapter(TransformersAdapter):
    name = "smolvlm"
    backbone_class = "SmolVLMModel"
    default_model = "HuggingFaceTB/SmolVLM-256M-Instruct"
    default_hidden_size = 576
    supported_views = (MAIN_VIEW, WRIST_VIEW)

    # ------------------------------------------------------------------ build

    def build_backbone(self, spec: BackboneSpec) -> nn.Module:
        dtype = torch_dtype(spec.dtype)
        if spec.preset == "tiny":
            from wamcore_smolvlm.tiny import build_tiny_model, tiny_image_processor, tiny_tokenizer

            model = build_tiny_model(spec.preset_hidden_size or 32, spec.seed, spec.attn_implementation).to(dtype)
            self.tokenizer = tiny_tokenizer()
            self.image_processor = tiny_image_processor()
        elif spec.preset is not None:
            raise SpecError(f"backbone.preset={spec.preset!r}: the smolvlm adapter knows only 'tiny'")
        elif spec.weights == "random":
            model = self._build_random(spec, dtype)
        else:
            model = self._load_pretrained(spec, dtype)
        self.tokenizer.padding_side = "left"
        if model.text_model.config is not model.config.text_config:
            raise RuntimeError("smolvlm: the text tower's config is not config.text_config (truncation would desync)")
        self._markup = self._resolve_markup(model, spec)
        self._tokens_per_image = self._check_image_size(model, spec)
        return model

    @classmethod
    def save_tiny_checkpoint(cls, folder: str, hidden_size: int = 32, seed: int = 0) -> str:
        from wamcore_smolvlm.tiny import save_tiny_checkpoint

        return save_tiny_checkpoint(folder, hidden_size, seed)

    def _checked_config(self, spec: BackboneSpec):
        from transformers import AutoConfig

        common = dict(revision=spec.revision, trust_remote_code=spec.trust_remote_code)
        config = AutoConfig.from_pretrained(spec.model, **common)
        if config.model_type != "smolvlm":
            raise SpecError(
                f"backbone.model={spec.model!r} is a {config.model_type!r} model; the smolvlm adapter expects "
                f"model_type 'smolvlm'"
            )
        return config

    def _build_random(self, spec: BackboneSpec, dtype: torch.dtype) -> nn.Module:
        """``model``'s architecture from its config alone, random weights seeded by
        ``spec.seed`` (benchmarks, parameter accounting). No hub vocabulary is reachable, so
        the prompt comes from the tiny byte-level tokenizer; the embedding keeps the config's
        ``vocab_size`` and the config's image token id is pointed at the tokenizer's."""
        from pathlib import Path

        from transformers import SmolVLMModel
        from transformers.models.smolvlm.image_processing_pil_smolvlm import SmolVLMImageProcessorPil

        from wamcore_smolvlm.tiny import tiny_image_processor, tiny_tokenizer

        config = self._checked_config(spec)
        self.tokenizer = tiny_tokenizer()
        if len(self.tokenizer) > config.text_config.vocab_size:
            raise SpecError(f"{spec.model}: vocab_size {config.text_config.vocab_size} is smaller than the "
                            f"byte-level tokenizer ({len(self.tokenizer)} tokens)")
        config.image_token_id = int(self.tokenizer.convert_tokens_to_ids(MARKUP["image_token"]))
        config.text_config.pad_token_id = self.tokenizer.pad_token_id
        config._attn_implementation = spec.attn_implementation
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(spec.seed)
            model = SmolVLMModel(config).to(dtype)
        if (Path(spec.model) / "preprocessor_config.json").is_file():
            self.image_processor = SmolVLMImageProcessorPil.from_pretrained(spec.model, revision=spec.revision)
        else:
            self.image_processor = tiny_image_processor()
        return model

    def _load_pretrained(self, spec: BackboneSpec, dtype: torch.dtype) -> nn.Module:
        from transformers import AutoTokenizer, SmolVLMModel
        from transformers.models.smolvlm.image_processing_pil_smolvlm import SmolVLMImageProcessorPil

        common = dict(revision=spec.revision, trust_remote_code=spec.trust_remote_code)
        config = self._checked_config(spec)
        # a ForConditionalGeneration checkpoint loads into the base model (lm_head is dropped)
        if spec.weights == "supplied":  # the caller loads every tensor: build from the config, fetch no weights
            model = SmolVLMModel._from_config(config, dtype=dtype, attn_implementation=spec.attn_implementation)
        else:
            model = SmolVLMModel.from_pretrained(
                spec.model, config=config, dtype=dtype, attn_implementation=spec.attn_implementation, **common
            )
        self.tokenizer = AutoTokenizer.from_pretrained(spec.model, **common)
        # the PIL image processor: the default one needs torchvision
        self.image_processor = SmolVLMImageProcessorPil.from_pretrained(spec.model, revision=spec.revision)
        return model

    def _resolve_markup(self, model: nn.Module, spec: BackboneSpec) -> dict[str, int]:
        tok = self.tokenizer
        ids: dict[str, int] = {}
        for attr, default in {**MARKUP, "im_start": IM_START}.items():
            text = getattr(tok, attr, None) or default
            tid = tok.convert_tokens_to_ids(text)
            if tid is None or tid == tok.unk_token_id or tok.convert_ids_to_tokens(tid) != text:
                raise SpecError(f"{spec.source}: the tokenizer has no {text!r} token, which the SmolVLM prompt needs")
            ids[attr] = int(tid)
        if model.config.image_token_id != ids["image_token"]:
            raise SpecError(
                f"{spec.source}: config image_token_id={model.config.image_token_id} but the tokenizer's "
                f"image token has id {ids['image_token']}"
            )
        pad = tok.pad_token_id if tok.pad_token_id is not None else tok.eos_token_id
        if pad is None:
            raise SpecError(f"{spec.source}: the tokenizer has neither a pad nor an eos token to left-pad with")
        ids["pad"] = int(pad)
        return ids

    def _check_image_size(self, model: nn.Module, spec: BackboneSpec) -> int:
        """Tokens per image for ``spec.image_size``; the image must tile into whole
        pixel-shuffle cells and fit the vision tower's position table."""
        vc = model.config.vision_config
        cell = vc.patch_size * model.config.scale_factor
        if spec.image_size % cell or spec.image_size > vc.image_size:
            raise SpecError(
                f"backbone.image_size={spec.image_size} must be a multiple of patch_size*scale_factor={cell} "
                f"and at most the vision tower's image_size {vc.image_size}"
            )
        return (spec.image_size // cell) ** 2

    # ------------------------------------------------------------------ inputs
    # (placeholders, device, instruction and query ids, embed_tokens, save_processor: TransformersAdapter)

    def _text_ids(self, text: str) -> list[int]:
        return list(self.tokenizer(text, add_special_tokens=False)["input_ids"])

    def _image_block(self) -> list[int]:
        m = self._markup
        fake = m["fake_image_token"]
        return [fake, m["global_image_token"], *([m["image_token"]] * self._tokens_per_image), fake]

    def prepare(self, batch: CanonicalBatch) -> PreparedInputs:
        per_sample = [images_for_sample(batch, i, self.supported_views) for i in range(batch.batch_size)]
        size = self.spec.image_size
        # one global image per view, no tiling; the processor pads samples with fewer images
        # with all-zero slots (pixel_attention_mask 0) that the model drops
        pixels = self.image_processor(
            images=[[np.ascontiguousarray(img.detach().cpu().numpy()) for _, img in sample] for sample in per_sample],
            do_image_splitting=False,
            max_image_size={"longest_edge": size},
            input_data_format="channels_last",
            return_tensors="pt",
        )
        user = [self._markup["im_start"], *self._text_ids("User:")]
        tail = [self._markup["end_of_utterance_token"], *self._text_ids("\nAssistant:"), *self._query_ids()]
        rows = []
        for i, sample in enumerate(per_sample):
            images = [t for _ in sample for t in self._image_block()]
            rows.append(user + images + self._instruction_ids(batch.instructions[i]) + tail)
        input_ids, attention_mask = left_pad(rows, self._markup["pad"])
        # positions counted from each row's first real token, as generate() numbers them
        position_ids = (attention_mask.cumsum(-1) - 1).clamp(min=0)
        dev = self.device
        return PreparedInputs(
            input_ids=input_ids.to(dev),
            attention_mask=attention_mask.to(dev),
            model_kwargs={
                "pixel_values": pixels["pixel_values"].to(dev, torch_dtype(self.spec.dtype)),
                "pixel_attention_mask": pixels["pixel_attention_mask"].to(dev, torch.bool),
                "position_ids": position_ids.to(dev),
            },
        )

    def reference_processor(self, folder: str):
        """transformers' ``SmolVLMProcessor`` from the folder's files, with this spec's
        tokens per image. Its constructor asks for ``num2words``, which only its video
        prompts use; for images alone a stand-in is set while it is built."""
        from transformers.models.smolvlm import processing_smolvlm

        from wamcore.backbone.hf import load_reference_processor

        saved = processing_smolvlm.num2words
        processing_smolvlm.num2words = processing_smolvlm.num2words or str
        try:
            return load_reference_processor(folder, image_seq_len=self._tokens_per_image)
        finally:
            processing_smolvlm.num2words = saved

    def reference_prompt(self, batch: CanonicalBatch) -> ReferencePrompt:
        """The same prompt for ``SmolVLMProcessor``: one ``<image>`` per present view (the
        processor expands it), the images as one list per sample, no tiling."""
        queries = self._query_text()
        texts, images = [], []
        for i in range(batch.batch_size):
            sample = images_for_sample(batch, i, self.supported_views)
            images.append([img.detach().cpu().numpy().copy() for _, img in sample])
            texts.append(f"{IM_START}User:{MARKUP['image_token'] * len(sample)}{batch.instructions[i]}"
                         f"{MARKUP['end_of_utterance_token']}\nAssistant:{queries}")
        kwargs = dict(do_image_splitting=False, max_image_size={"longest_edge": self.spec.image_size})
        return ReferencePrompt(text=texts, images=images, kwargs={"images_kwargs": kwargs})

    def run_backbone(self, prepared: PreparedInputs, inputs_embeds: torch.Tensor) -> torch.Tensor:
        ids = prepared.input_ids.to(self.device)
        self._check_image_rows(ids, inputs_embeds)
        out = self.backbone(
            inputs_embeds=inputs_embeds,
            attention_mask=prepared.attention_mask.to(self.device),
            use_cache=False,
            **prepared.model_kwargs,
        )
        return out.last_hidden_state

    def _check_image_rows(self, ids: torch.Tensor, embeds: torch.Tensor) -> None:
        """The model finds image positions by comparing rows of ``inputs_embeds`` to the
        ``<image>`` embedding; make sure that finds exactly the image tokens."""
        image_id = self._markup["image_token"]
        # the embedding module's output, not the raw row (models may scale their embeddings)
        ref = self.embed_tokens(torch.tensor([[image_id]]))[0, 0].to(embeds.dtype)
        if not torch.equal((embeds == ref).all(-1), ids == image_id):
            raise RuntimeError(
                "smolvlm: rows of inputs_embeds equal to the <image> embedding do not match the image token "
                "positions (another token shares that embedding row); image features would be misplaced"
            )

    # ------------------------------------------------------------------ structure

    def backbone_groups(self) -> dict[str, list[str]]:
        return {g: list(p) for g, p in GROUPS.items()}

    def language_layers(self) -> nn.ModuleList:
        return self.backbone.text_model.layers

    def text_config(self) -> Any:
        return self.backbone.text_model.config
