"""MiniCPM-V 4.6 backbone adapter (transformers ``minicpmv4_6``, text tower ``qwen3_5_text``).

What differs from the Qwen adapters:

* images are NaViT-packed: one ``pixel_values`` (1, C, P, sum(h*w*P)) for the whole batch
  plus ``target_sizes`` (num_images, 2) in patches; there is no ``image_grid_thw``;
* the prompt marks each image with MiniCPM-V's own markup,
  ``<image_id>k</image_id><image>`` + n x ``<|image_pad|>`` + ``</image>``, inside a ChatML turn;
* the vocabulary has no unused rows, so the two query placeholders get new rows. The
  checkpoint's rows become a buffer: no optimiser, weight decay or freeze rule can change
  them (a gradient hook alone would not stop AdamW's decoupled weight decay).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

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

# MiniCPM-V 4.6 markup, used when a tokenizer does not name its own
_MARKUP_DEFAULTS = {
    "image_token": "<|image_pad|>",
    "image_start_token": "<image>",
    "image_end_token": "</image>",
    "image_id_start_token": "<image_id>",
    "image_id_end_token": "</image_id>",
}


class PlaceholderEmbedding(nn.Module):
    """The token embedding after placeholder registration: one frozen buffer holding the
    checkpoint's rows, bitwise unchanged, then zero rows for the appended placeholder tokens.

    MiniCPM-V's vocabulary has no unused rows, so the table must grow. A buffer (under the
    native state-dict key ``...embed_tokens.weight``) keeps the original rows out of every
    optimiser, weight decay included; the appended rows need no training because the base
    adapter overwrites placeholder positions with the learned queries.
    """

    def __init__(self, original: nn.Embedding, num_new: int):
        super().__init__()
        weight = original.weight.detach()
        extra = torch.zeros(num_new, weight.shape[1], dtype=weight.dtype, device=weight.device)
        self.register_buffer("weight", torch.cat([weight, extra], dim=0), persistent=True)
        self.num_original = int(weight.shape[0])
        self.embedding_dim = int(weight.shape[1])
        self.padding_idx = original.padding_idx

    @property
    def num_embeddings(self) -> int:
        return int(self.weight.shape[0])

    def forward(self, input_ids: torch.Tensor) -> torch.Tensor:
        return F.embedding(input_ids, self.weight)

    def extra_repr(self) -> str:
        return f"{self.num_original} checkpoint + {self.num_embeddings - self.num_original} placeholder rows (frozen), " \
               f"dim {self.embedding_dim}"


class MiniCPMVAdapter(TransformersAdapter):
    name = "minicpmv"
    backbone_class = "MiniCPMV4_6Model"
    default_model = "openbmb/MiniCPM-V-4.6"
    default_hidden_size = 1024
    supported_views = (MAIN_VIEW, WRIST_VIEW)

    # ------------------------------------------------------------------ build

    @classmethod
    def save_tiny_checkpoint(cls, folder: str, hidden_size: int = 32, seed: int = 0) -> str:
        from wamcore_minicpmv.tiny import save_tiny_checkpoint

        return str(save_tiny_checkpoint(folder, hidden_size, seed))

    def build_backbone(self, spec: BackboneSpec) -> nn.Module:
        from transformers import AutoImageProcessor, AutoTokenizer, MiniCPMV4_6Model

        dtype = torch_dtype(spec.dtype)
        if spec.preset == "tiny":
            from wamcore_minicpmv.tiny import build_tiny_model, tiny_image_processor, tiny_tokenizer

            model = build_tiny_model(
                spec.preset_hidden_size or 32, spec.seed, attn_implementation=spec.attn_implementation, dtype=dtype
            )
            self.tokenizer = tiny_tokenizer()
            self.image_processor = tiny_image_processor(spec.image_size)
        elif spec.preset is not None:
            raise SpecError(f"backbone.preset={spec.preset!r}: the minicpmv adapter knows only 'tiny'")
        elif spec.weights == "random":
            model = self._build_random(spec, dtype)
        else:
            common = dict(revision=spec.revision, trust_remote_code=spec.trust_remote_code)
            # a ForConditionalGeneration checkpoint loads into the base class (the
            # ``model.`` prefix is stripped by from_pretrained; lm_head is dropped)
            if spec.weights == "supplied":  # the caller loads every tensor: build from the config, fetch no weights
                from transformers import AutoConfig

                model = MiniCPMV4_6Model._from_config(AutoConfig.from_pretrained(spec.model, **common), dtype=dtype,
                                                      attn_implementation=spec.attn_implementation)
            else:
                model = MiniCPMV4_6Model.from_pretrained(
                    spec.model, dtype=dtype, attn_implementation=spec.attn_implementation, **common
                )
            self.tokenizer = AutoTokenizer.from_pretrained(spec.model, **common)
            # the PIL backend works without torchvision (which does not import beside CPU torch here)
            self.image_processor = AutoImageProcessor.from_pretrained(spec.model, backend="pil", **common)
        model.eval()
        lm = model.language_model
        if lm.config is not model.config.text_config:
            raise RuntimeError("minicpmv: language model config is not the text_config object (truncation would desync)")
        self._markup = self._resolve_markup(model)
        return model

    def _build_random(self, spec: BackboneSpec, dtype: torch.dtype) -> nn.Module:
        """``model``'s architecture from its config alone, random weights seeded by
        ``spec.seed`` (benchmarks, parameter accounting; works under ``torch.device("meta")``).

        No hub vocabulary is reachable, so the prompt comes from the tiny byte-level
        tokenizer. The embedding keeps the config's full ``vocab_size`` (real parameter count
        and compute); the config's image/video token ids are pointed at the tokenizer's ids,
        because the model scatters image features at those ids.
        """
        from pathlib import Path

        from transformers import AutoConfig, AutoImageProcessor, MiniCPMV4_6Model

        from wamcore_minicpmv.tiny import tiny_tokenizer

        common = dict(revision=spec.revision, trust_remote_code=spec.trust_remote_code)
        config = AutoConfig.from_pretrained(spec.model, **common)
        if config.model_type != "minicpmv4_6":
            raise SpecError(f"backbone.model={spec.model!r} is a {config.model_type!r} model; the minicpmv adapter "
                            f"expects model_type 'minicpmv4_6'")
        self.tokenizer = tiny_tokenizer()
        if len(self.tokenizer) > config.text_config.vocab_size:
            raise SpecError(f"{spec.model}: vocab_size {config.text_config.vocab_size} is smaller than the "
                            f"byte-level tokenizer ({len(self.tokenizer)} tokens)")
        config.image_token_id = int(self.tokenizer.convert_tokens_to_ids(self.tokenizer.image_token))
        config.video_token_id = int(self.tokenizer.convert_tokens_to_ids(self.tokenizer.video_token))
        config.text_config.pad_token_id = self.tokenizer.pad_token_id
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(spec.seed)
            model = MiniCPMV4_6Model._from_config(config, dtype=dtype, attn_implementation=spec.attn_implementation)
        if (Path(spec.model) / "preprocessor_config.json").is_file():
            self.image_processor = AutoImageProcessor.from_pretrained(spec.model, backend="pil", **common)
        else:
            from transformers.models.minicpmv4_6 import MiniCPMV4_6ImageProcessorPil

            self.image_processor = MiniCPMV4_6ImageProcessorPil(
                patch_size=config.vision_config.patch_size, scale_resolution=spec.image_size, slice_mode=False,
                use_image_id=True,
            )
        return model

    def _resolve_markup(self, model: nn.Module) -> dict[str, int]:
        ids: dict[str, int] = {}
        unk = self.tokenizer.unk_token_id
        for attr, default in _MARKUP_DEFAULTS.items():
            text = getattr(self.tokenizer, attr, None) or default
            tid = self.tokenizer.convert_tokens_to_ids(text)
            if tid is None or (unk is not None and tid == unk and text != self.tokenizer.unk_token):
                raise SpecError(f"minicpmv: tokenizer has no token {text!r} ({attr})")
            ids[attr] = int(tid)
        cfg_image = model.config.image_token_id
        if cfg_image is None or cfg_image != ids["image_token"]:
            raise SpecError(
                f"minicpmv: config.image_token_id={cfg_image} but the tokenizer's image token "
                f"{getattr(self.tokenizer, 'image_token', None)!r} has id {ids['image_token']}"
            )
        for t in ("<|im_start|>", "<|im_end|>"):
            tid = self.tokenizer.convert_tokens_to_ids(t)
            if tid is None or (unk is not None and tid == unk):
                raise SpecError(f"minicpmv: tokenizer has no ChatML token {t!r}")
            ids[t] = int(tid)
        pad = self.tokenizer.pad_token_id
        if pad is None:
            pad = self.tokenizer.eos_token_id
        if pad is None:
            raise SpecError("minicpmv: tokenizer has neither pad_token nor eos_token for left padding")
        ids["pad"] = int(pad)
        return ids

    def register_placeholders(self) -> tuple[int, int]:
        lm = self.backbone.language_model
        emb = lm.get_input_embeddings()
        if isinstance(emb, PlaceholderEmbedding):
            raise RuntimeError("minicpmv: placeholders registered twice")
        self._original_rows = int(emb.weight.shape[0])
        self.tokenizer.add_special_tokens(
            {"additional_special_tokens": [self.latent_action_token, self.flow_token]},
            replace_extra_special_tokens=False,
        )
        la = int(self.tokenizer.convert_tokens_to_ids(self.latent_action_token))
        fl = int(self.tokenizer.convert_tokens_to_ids(self.flow_token))
        if la == fl:
            raise RuntimeError("minicpmv: the two placeholder tokens got the same id")
        # grow past every id the tokenizer can emit; a tokenizer shorter than the table
        # puts placeholders on rows it never produces, so nothing grows then
        num_new = max(0, max(la, fl, len(self.tokenizer) - 1) + 1 - self._original_rows)
        lm.set_input_embeddings(PlaceholderEmbedding(emb, num_new))
        return la, fl

    def original_vocab_size(self) -> int:
        return self._original_rows

    # ------------------------------------------------------------------ inputs

    @property
    def _device(self) -> torch.device:
        return self.latent_action_queries.device

    def _text_ids(self, text: str) -> list[int]:
        return list(self.tokenizer.encode(text, add_special_tokens=False))

    def _image_block(self, local_index: int, num_tokens: int) -> list[int]:
        m = self._markup
        return [
            m["image_id_start_token"],
            *self._text_ids(str(local_index)),
            m["image_id_end_token"],
            m["image_start_token"],
            *([m["image_token"]] * num_tokens),
            m["image_end_token"],
            *self._text_ids("\n"),
        ]

    def _token_divisor(self) -> int:
        # the ViT insert merger and the MLP merger each merge 2x2 patches ("16x"); "4x" skips one
        return 4 if self.backbone.config.downsample_mode == "4x" else 16

    def prepare(self, batch: CanonicalBatch) -> PreparedInputs:
        m = self._markup
        per_sample = [images_for_sample(batch, i, self.supported_views) for i in range(batch.batch_size)]
        flat = [img.detach().cpu().numpy() for sample in per_sample for _, img in sample]
        vision_cfg = self.backbone.config.vision_config
        processed = self.image_processor(
            flat,
            scale_resolution=self.spec.image_size,
            patch_size=vision_cfg.patch_size,
            slice_mode=False,
            downsample_mode=self.backbone.config.downsample_mode,
            input_data_format="channels_last",
            return_tensors="pt",
        )
        target_sizes = processed["target_sizes"].to(torch.int32)
        tokens_per_image = (target_sizes[:, 0] * target_sizes[:, 1] // self._token_divisor()).tolist()
        queries = self._query_ids()
        rows: list[list[int]] = []
        k = 0
        for i, sample in enumerate(per_sample):
            row = [m["<|im_start|>"], *self._text_ids("user\n")]
            for local, _ in enumerate(sample):
                row += self._image_block(local, int(tokens_per_image[k]))
                k += 1
            row += self._instruction_ids(batch.instructions[i])
            row += [m["<|im_end|>"], *self._text_ids("\n"), m["<|im_start|>"], *self._text_ids("assistant\n")]
            rows.append(row + queries)
        ids, mask = left_pad(rows, m["pad"])
        # positions counted from each row's first real token, as generate() numbers a
        # left-padded row (without them the text tower counts the padding too)
        position_ids = (mask.cumsum(-1) - 1).clamp(min=0)
        dev = self._device
        pixel_values = processed["pixel_values"].to(device=dev, dtype=self.backbone.vision_tower.dtype)
        return PreparedInputs(
            input_ids=ids.to(dev),
            attention_mask=mask.to(dev),
            model_kwargs={"pixel_values": pixel_values, "target_sizes": target_sizes.to(dev),
                          "position_ids": position_ids.to(dev)},
        )

    def reference_processor(self, folder: str):
        """transformers' ``MiniCPMV4_6Processor`` from the folder's files; its constructor
        reads two video settings, given by a stand-in (this reference has no videos)."""
        import types

        from transformers import AutoImageProcessor

        from wamcore.backbone.hf import load_reference_processor

        mode = AutoImageProcessor.from_pretrained(folder, backend="pil").downsample_mode
        return load_reference_processor(folder, video_processor=types.SimpleNamespace(slice_mode=False,
                                                                                      downsample_mode=mode))

    def reference_prompt(self, batch: CanonicalBatch) -> ReferencePrompt:
        """The same prompt for ``MiniCPMV4_6Processor``: its image token once per present
        view (the processor expands it into the image-id markup), the images flat."""
        image_token = getattr(self.tokenizer, "image_token", None) or _MARKUP_DEFAULTS["image_token"]
        queries = self._query_text()
        texts, images = [], []
        for i in range(batch.batch_size):
            sample = images_for_sample(batch, i, self.supported_views)
            images += [img.detach().cpu().numpy().copy() for _, img in sample]
            texts.append(f"<|im_start|>user\n{(image_token + chr(10)) * len(sample)}"
                         f"{batch.instructions[i]}<|im_end|>\n<|im_start|>assistant\n{queries}")
        kwargs = dict(scale_resolution=self.spec.image_size, patch_size=self.backbone.config.vision_config.patch_size,
                      slice_mode=False, downsample_mode=self.backbone.config.downsample_mode)
        return ReferencePrompt(texts, images, {"images_kwargs": kwargs})

    def embed_tokens(self, input_ids: torch.Tensor) -> torch.Tensor:
        return self.backbone.get_input_embeddings()(input_ids)

    def run_backbone(self, prepared: PreparedInputs, inputs_embeds: torch.Tensor) -> torch.Tensor:
        # input_ids go along only to locate the image-token rows (the public forward takes
        # both and scatters the image features into inputs_embeds there); the language
        # model itself reads inputs_embeds, so the injected queries are what it sees
        out = self.backbone(
            input_ids=prepared.input_ids,
            inputs_embeds=inputs_embeds,
            attention_mask=prepared.attention_mask,
            use_cache=False,
            **prepared.model_kwargs,
        )
        return out.last_hidden_state

    # ------------------------------------------------------------------ structure

    def backbone_groups(self) -> dict[str, list[str]]:
        lm_children = [n for n, _ in self.backbone.language_model.named_children() if n != "embed_tokens"]
        return {
            # the ViT window-attention merger sits between encoder layers, so it is tower
            "vision_tower": ["backbone.vision_tower.*"],
            "vision_merger": ["backbone.merger.*"],
            "language_model": [f"backbone.language_model.{c}.*" for c in lm_children],
            # no "token_embeddings" group: the grown table is a frozen buffer (PlaceholderEmbedding)
        }

    def language_layers(self) -> nn.ModuleList:
        return self.backbone.language_model.layers

    def text_config(self) -> Any:
        return self.backbone.config.text_config
