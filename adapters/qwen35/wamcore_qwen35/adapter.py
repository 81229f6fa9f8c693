"""Qwen3.5 (hybrid Gated-DeltaNet + full attention) behind the wamcore adapter interface."""

from __future__ import annotations

from wamcore.backbone.qwen_family import QwenFamilyAdapter


class Qwen35Adapter(QwenFamilyAdapter):
    name = "qwen35"
    backbone_class = "Qwen3_5Model"
    conditional_class = "Qwen3_5ForConditionalGeneration"
    model_type = "qwen3_5"
    default_model = "Qwen/Qwen3.5-0.8B"
    default_hidden_size = 1024
    supported_views = ("main", "wrist")
    # Qwen3_5Model.forward takes ids beside inputs_embeds: the image mask then comes from ids
    forward_takes_ids_with_embeds = True

    @classmethod
    def tiny_config(cls, hidden_size: int = 32, seed: int = 0):
        from wamcore_qwen35.tiny import tiny_config

        return tiny_config(hidden_size, seed)
