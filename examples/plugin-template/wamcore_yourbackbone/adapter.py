"""yourbackbone behind the wamcore adapter interface."""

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


class YourBackboneAdapter(TransformersAdapter):
    name = "yourbackbone"
    backbone_class = "TODO"  # the transformers class build_backbone returns
    default_model = "TODO"  # a hub id
    default_hidden_size = 0  # TODO: the text width of default_model
    supported_views = (MAIN_VIEW, WRIST_VIEW)

    # ------------------------------------------------------------------ build (backbone-specific)

    def build_backbone(self, spec: BackboneSpec) -> nn.Module:
        if spec.weights == "random":
            # the architecture of spec.model from its config alone, weights drawn from spec.seed
            # (benchmarks, parameter accounting); the contract checks that it builds
            raise NotImplementedError("TODO: build_backbone for backbone.weights='random'")
        if spec.weights == "supplied":
            # the architecture from spec.model's config, its own tokenizer and processor, and no
            # weights fetched: an export or checkpoint loads every tensor (the contract checks it)
            raise NotImplementedError("TODO: build_backbone for backbone.weights='supplied'")
        raise NotImplementedError("TODO: build_backbone")

    @classmethod
    def save_tiny_checkpoint(cls, folder: str, hidden_size: int = 32, seed: int = 0) -> str:
        """A hub-like folder of the tiny preset; the contract loads it back through
        ``backbone.model`` and loads the reference processor from it. The inherited default
        saves the tiny preset's base model, tokenizer and image processor; write the
        ForConditionalGeneration class instead if that is what hub checkpoints hold."""
        return super().save_tiny_checkpoint(folder, hidden_size, seed)

    # ------------------------------------------------------------------ inputs
    # TransformersAdapter gives register_placeholders, original_vocab_size, device,
    # _instruction_ids (no special tokens added, control strings kept as text, truncated to
    # max_instruction_tokens), _query_ids, _query_text (the placeholders as text, for
    # reference_prompt), embed_tokens and save_processor; override where yours differs

    def prepare(self, batch: CanonicalBatch) -> PreparedInputs:
        # left-padded rows ending with self._query_ids(); model_kwargs: EVERY keyword argument
        # the model's forward needs on every call (image arguments, position_ids as the
        # model counts them, token_type_ids or other mask inputs), not only the image ones
        raise NotImplementedError("TODO: prepare")

    def run_backbone(self, prepared: PreparedInputs, inputs_embeds: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError("TODO: run_backbone")

    def reference_processor(self, folder: str):
        # the backbone's own transformers processor, loaded from the checkpoint folder; the
        # default reads the processor class of the folder's model_type and the folder's
        # tokenizer and image processor. Override only to pass constructor arguments.
        return super().reference_processor(folder)

    def reference_prompt(self, batch: CanonicalBatch) -> ReferencePrompt:
        # the same prompt as prepare() for that processor: one processor image placeholder
        # per present view, self._query_text() at the end, the images, processor kwargs.
        # A backbone with no transformers processor sets the class attribute
        # no_reference = "why" instead (the contract records the reason).
        raise NotImplementedError("TODO: reference_prompt")

    # ------------------------------------------------------------------ structure (backbone-specific)

    def backbone_groups(self) -> dict[str, list[str]]:
        raise NotImplementedError("TODO: backbone_groups")

    def language_layers(self) -> nn.ModuleList:
        raise NotImplementedError("TODO: language_layers")

    def text_config(self) -> Any:
        raise NotImplementedError("TODO: text_config")
