"""Qwen3-VL (DeepStack vision features) behind the wamcore adapter interface."""

from __future__ import annotations

from wamcore.backbone.qwen_family import QwenFamilyAdapter


class Qwen3VLAdapter(QwenFamilyAdapter):
    name = "qwen3vl"
    backbone_class = "Qwen3VLModel"
    conditional_class = "Qwen3VLForConditionalGeneration"
    model_type = "qwen3_vl"
    default_model = "Qwen/Qwen3-VL-2B-Instruct"
    default_hidden_size = 2048
    supported_views = ("main", "wrist")
    # Qwen3VLModel.forward rejects input_ids together with inputs_embeds; it then finds the
    # image rows by embedding equality, which run_backbone checks against the ids
    forward_takes_ids_with_embeds = False

    @classmethod
    def tiny_config(cls, hidden_size: int = 32, seed: int = 0):
        from wamcore_qwen3vl.tiny import tiny_config

        return tiny_config(hidden_size, seed)
