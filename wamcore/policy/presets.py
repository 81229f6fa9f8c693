"""Ready-made policy configs: ``tiny`` (tests, the demo), ``cpu`` (a policy trained in about an
hour on a 2-core CPU: the ``wamcore learn`` recipe) and ``paper`` (appendix A sizes)."""

from __future__ import annotations

from wamcore.policy.config import PolicyConfig

#: instruction tokens the tiny and cpu presets read: the longest instruction of the LIBERO suites
#: (libero_spatial, _object, _goal, _10, _90) is 88 byte-level tokens (libero_spatial task 4,
#: "pick up the black bowl in the top drawer of the wooden cabinet and place it on the plate");
#: a longer one (some LIBERO-PRO variants) is truncated with a warning (tests/learn)
LIBERO_INSTRUCTION_TOKENS = 96


def tiny_policy_config(adapter: str = "qwen35", **overrides) -> PolicyConfig:
    """Real classes at test sizes, random weights: runs on a laptop CPU in seconds."""
    data = {
        "name": f"tiny-{adapter}",
        "core_width": 32,
        "backbone": {"adapter": adapter, "preset": "tiny", "image_size": 32,
                     "max_instruction_tokens": LIBERO_INSTRUCTION_TOKENS},
        "vision": {"preset": "tiny", "image_size": 16},
        "world": {"feature_dim": 32, "num_tokens": 64, "width": 64, "depth": 2, "heads": 4, "teacher_depth": 1,
                  "state_hidden": 64},
        "mapper": {"heads": 4},
        "expert": {"hidden": 64, "layers": 4, "heads": 4, "time_embed_dim": 32},
        "action": {"horizon": 8, "control_rate_hz": 20.0, "chunk_duration_s": 0.4},
    }
    for k, v in overrides.items():
        data[k] = {**data[k], **v} if isinstance(v, dict) and isinstance(data.get(k), dict) else v
    return PolicyConfig.from_dict(data, source="preset:tiny")


def cpu_policy_config(adapter: str = "qwen3vl", **overrides) -> PolicyConfig:
    """Between ``tiny`` and ``paper``, sized for CPU training from a few dozen demonstrations.

    Backbone: the Qwen3-VL tiny preset (its forward is ~5x faster on CPU than Qwen3.5's
    reference Gated-DeltaNet kernels) at 128 wide and 64 px. Vision: the tiny DINOv3 (patch 2,
    random frozen weights) at 24 px, 144 tokens of 64, the expert's view of where things are.
    World decoder 128 x 3 blocks, DiT 128 x 4 layers, H = 16 (0.8 s at 20 Hz), 10 Euler steps;
    the eval spec executes 8 of the 16 actions before replanning. Cost grows with the token
    count in the world model and the expert's cross-attention: at 32 px (256 tokens), 4 decoder
    blocks and 6 DiT layers a stage-2 step took ~3x longer. ``benchmarks/learn_throughput.py``
    measures each stage at these sizes.
    """
    data = {
        "name": f"cpu-{adapter}",
        "core_width": 128,
        "backbone": {"adapter": adapter, "preset": "tiny", "preset_hidden_size": 128, "image_size": 64,
                     "max_instruction_tokens": LIBERO_INSTRUCTION_TOKENS},
        "vision": {"preset": "tiny", "preset_hidden_size": 64, "image_size": 24},
        "world": {"feature_dim": 64, "num_tokens": 144, "width": 128, "depth": 3, "heads": 4, "teacher_depth": 2,
                  "state_hidden": 128},
        "mapper": {"heads": 4},
        "expert": {"hidden": 128, "layers": 4, "heads": 4, "time_embed_dim": 64, "num_integration_steps": 10},
        "action": {"horizon": 16, "control_rate_hz": 20.0, "chunk_duration_s": 0.8},
    }
    for k, v in overrides.items():
        data[k] = {**data[k], **v} if isinstance(v, dict) and isinstance(data.get(k), dict) else v
    return PolicyConfig.from_dict(data, source="preset:cpu")


def paper_policy_config(adapter: str = "qwen35", model: str | None = None, **overrides) -> PolicyConfig:
    """Appendix A: 1024-D core, 8 + 8 queries, d_z 32, DiT 1024 x 16 layers x 16 heads, H = 50,
    10 steps; LaWAM's decoder (1024 x 12) on DINOv3 ViT-B/16 at 256 px (256 tokens of 768).
    Stage-1 teacher and state head at the sizes of LaWAM's released latent-action model:
    inverse-dynamics encoder 1024 x 24 layers (query read, then joint self-attention, MLP 4x),
    state predictor encode/decode at 1024, 32 embodiment-specific copies (data without
    embodiment ids uses copy 0). See results/accounting for the count against table 3.

    The paper's H = 50 over 1.2 s implies ~41.7 Hz; LIBERO data is 20 Hz, so the chunk here
    spans 2.5 s at the data rate.
    """
    from wamcore.configs import PAPER_VISION_MODEL
    from wamcore.plugins import get_adapter_class

    data = {
        "name": f"paper-{adapter}",
        "core_width": 1024,
        "backbone": {"adapter": adapter, "model": model or get_adapter_class(adapter).default_model, "dtype": "bfloat16",
                     "image_size": 224},
        "vision": {"model": PAPER_VISION_MODEL, "image_size": 256},
        "world": {"feature_dim": 768, "num_tokens": 256, "width": 1024, "depth": 12, "heads": 16,
                  "teacher_depth": 24, "teacher_joint_attention": True,
                  "state_layout": "encode_decode", "state_hidden": 1024, "num_state_categories": 32,
                  "default_state_category": 0},
        "mapper": {"heads": 16},
        "expert": {"hidden": 1024, "layers": 16, "heads": 16, "num_integration_steps": 10},
        "action": {"horizon": 50, "control_rate_hz": 20.0, "chunk_duration_s": 2.5},
    }
    for k, v in overrides.items():
        data[k] = {**data[k], **v} if isinstance(v, dict) and isinstance(data.get(k), dict) else v
    return PolicyConfig.from_dict(data, source="preset:paper")
