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
        """A hub-like folder of the tiny preset written with the model class's own
        ``save_pretrained``; the contract loads it back through ``backbone.model``."""
        raise NotImplementedError("TODO: save_tiny_checkpoint")

    # ------------------------------------------------------------------ inputs
    # TransformersAdapter gives register_placeholders, original_vocab_size, device,
    # _instruction_ids, _query_ids, embed_tokens and save_processor; override where yours differs

    def prepare(self, batch: CanonicalBatch) -> PreparedInputs:
        raise NotImplementedError("TODO: prepare")

    def run_backbone(self, prepared: PreparedInputs, inputs_embeds: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError("TODO: run_backbone")

    def reference_inputs(self, batch: CanonicalBatch) -> dict[str, torch.Tensor] | None:
        # optional: the same prompt through the backbone's own transformers processor; the
        # contract then compares prepare(batch) against it (None: no reference runs here)
        return None

    # ------------------------------------------------------------------ structure (backbone-specific)

    def backbone_groups(self) -> dict[str, list[str]]:
        raise NotImplementedError("TODO: backbone_groups")

    def language_layers(self) -> nn.ModuleList:
        raise NotImplementedError("TODO: language_layers")

    def text_config(self) -> Any:
        raise NotImplementedError("TODO: text_config")
