"""The frozen DINOv3 patch encoder h = f_psi(o).

Features are the second-to-last hidden state of the ViT (by default), patch tokens only
(CLS and register tokens dropped), normalised by a LayerNorm without affine parameters.
The encoder is never trained: no parameter requires grad, it stays in eval mode and its
forward runs without autograd.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Literal

import torch
import torch.nn.functional as F
from pydantic import Field, PositiveInt, model_validator
from torch import nn

from wamcore.io import atomic_folder
from wamcore.specs import DType, SpecError, StrictModel, check_one_source

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}

# The tiny preset: the transformers test-suite sizes of DINOv3 ViT (image size is ours).
TINY_PATCH = 2
TINY_HIDDEN = 32
TINY_LAYERS = 2
TINY_HEADS = 4
TINY_INTERMEDIATE = 37
TINY_REGISTERS = 2
TINY_IMAGE_SIZE = 16


class VisionEncoderSpec(StrictModel):
    """Which DINOv3 and how images become features.

    Exactly one of ``model`` (hub id or local folder) and ``preset`` is set. Fields left
    ``None`` are resolved at build time (preprocessor config of the model, else ImageNet
    statistics and 224 px; tiny: 16 px) and the resolved values are part of the encoder
    fingerprint.
    """

    model: str | None = None
    revision: str | None = None
    preset: Literal["tiny"] | None = None
    preset_hidden_size: PositiveInt | None = None
    #: the tiny preset's patch size (default 2): 4 at 48 px sees twice the resolution of 2 at 24 px
    #: for the same 144 tokens
    preset_patch_size: PositiveInt | None = None
    #: "random": the architecture of ``model``'s config with random weights (benchmarks, accounting);
    #: "supplied": the same build, for a caller that loads every tensor (an export, a checkpoint)
    weights: Literal["pretrained", "random", "supplied"] = "pretrained"
    seed: int = 0
    image_size: PositiveInt | None = None
    image_mean: tuple[float, float, float] | None = None
    image_std: tuple[float, float, float] | None = None
    #: which entry of ``hidden_states`` (embeddings, layer 1, ..., layer L) is the feature
    feature_layer: int = -2
    dtype: DType = "float32"
    attn_implementation: Literal["eager", "sdpa"] = "sdpa"
    norm_eps: float = Field(default=1e-5, gt=0)  # F.layer_norm default

    @model_validator(mode="after")
    def _one_source(self) -> "VisionEncoderSpec":
        check_one_source(self, "vision")
        if self.preset_patch_size is not None and self.preset is None:
            raise ValueError("vision.preset_patch_size only applies to a preset")
        if self.preset_hidden_size is not None and self.preset_hidden_size % TINY_HEADS:
            raise ValueError(f"vision.preset_hidden_size must be divisible by {TINY_HEADS} heads")
        if self.image_std is not None and any(s <= 0 for s in self.image_std):
            raise ValueError(f"vision.image_std must be positive, got {self.image_std}")
        return self


def _tiny_config(hidden_size: int, image_size: int, patch_size: int = TINY_PATCH):
    from transformers import DINOv3ViTConfig

    return DINOv3ViTConfig(
        image_size=image_size,
        patch_size=patch_size,
        hidden_size=hidden_size,
        num_hidden_layers=TINY_LAYERS,
        num_attention_heads=TINY_HEADS,
        intermediate_size=TINY_INTERMEDIATE,
        num_register_tokens=TINY_REGISTERS,
    )


def _read_preprocessor(model: str, revision: str | None) -> dict:
    """The model's preprocessor config, or {} when it has none."""
    folder = Path(model)
    if folder.is_dir():
        path = folder / "preprocessor_config.json"
        if not path.is_file():
            return {}
    else:
        from transformers.utils import cached_file

        found = cached_file(model, "preprocessor_config.json", revision=revision,
                            _raise_exceptions_for_missing_entries=False)
        if found is None:
            return {}
        path = Path(found)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise SpecError(f"{path}: not valid JSON ({exc})") from exc


class FrozenDINOv3(nn.Module):
    """uint8 images (B, H, W, 3) -> patch features h (B, K, d_v), float32."""

    def __init__(self, spec: VisionEncoderSpec):
        super().__init__()
        from transformers import DINOv3ViTModel

        self.spec = spec
        dtype = _DTYPES[spec.dtype]
        if spec.preset == "tiny":
            image_size = spec.image_size or TINY_IMAGE_SIZE
            config = _tiny_config(spec.preset_hidden_size or TINY_HIDDEN, image_size, spec.preset_patch_size or TINY_PATCH)
            config._attn_implementation = spec.attn_implementation
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(spec.seed)
                self.model = DINOv3ViTModel(config).to(dtype)
            pre = {}
        elif spec.weights in ("random", "supplied"):
            from transformers import AutoConfig

            config = AutoConfig.from_pretrained(spec.model, revision=spec.revision)
            config._attn_implementation = spec.attn_implementation
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(spec.seed)
                self.model = DINOv3ViTModel(config).to(dtype)
        else:
            self.model = DINOv3ViTModel.from_pretrained(
                spec.model, revision=spec.revision, dtype=dtype, attn_implementation=spec.attn_implementation
            )
        if spec.preset != "tiny":
            if self.model.config.model_type != "dinov3_vit":
                raise SpecError(f"vision.model {spec.model!r} is a {self.model.config.model_type!r}, not dinov3_vit")
            pre = _read_preprocessor(spec.model, spec.revision)
            size = pre.get("size") or {}
            image_size = spec.image_size or size.get("height") or size.get("shortest_edge") or 224
        config = self.model.config
        if image_size % config.patch_size:
            raise SpecError(
                f"vision.image_size {image_size} is not divisible by the patch size {config.patch_size}"
            )
        n_layers = config.num_hidden_layers
        if not -(n_layers + 1) <= spec.feature_layer <= n_layers:
            raise SpecError(
                f"vision.feature_layer {spec.feature_layer} is outside hidden_states of length {n_layers + 1}"
            )
        self.image_size = int(image_size)
        mean = spec.image_mean or tuple(pre.get("image_mean", IMAGENET_MEAN))
        std = spec.image_std or tuple(pre.get("image_std", IMAGENET_STD))
        if len(mean) != 3 or len(std) != 3:
            raise SpecError(f"image_mean/image_std must have 3 channels, got {mean} / {std}")
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        self.num_prefix_tokens = 1 + int(config.num_register_tokens)
        self.model.requires_grad_(False)
        super().train(False)

    # never trained: eval mode regardless of what the caller asks
    def train(self, mode: bool = True) -> "FrozenDINOv3":
        return super().train(False)

    @property
    def num_tokens(self) -> int:
        return (self.image_size // self.model.config.patch_size) ** 2

    @property
    def feature_dim(self) -> int:
        return int(self.model.config.hidden_size)

    @property
    def resolved(self) -> dict:
        """Everything that decides the features besides the weights."""
        return {
            "spec": self.spec.model_dump(mode="json"),
            "image_size": self.image_size,
            "image_mean": [round(float(x), 8) for x in self.mean.flatten()],
            "image_std": [round(float(x), 8) for x in self.std.flatten()],
            "num_prefix_tokens": self.num_prefix_tokens,
        }

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (B, H, W, 3) -> normalised float pixels (B, 3, S, S) in the model dtype."""
        if not isinstance(images, torch.Tensor) or images.dtype != torch.uint8:
            raise ValueError(f"images must be a uint8 tensor, got {getattr(images, 'dtype', type(images))}")
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"images must have shape (B, H, W, 3), got {tuple(images.shape)}")
        x = images.to(self.mean.device).permute(0, 3, 1, 2).float().div_(255.0)
        if x.shape[-2:] != (self.image_size, self.image_size):
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear",
                              align_corners=False, antialias=True)
        x = (x - self.mean) / self.std
        return x.to(self.model.dtype)

    @torch.no_grad()
    def forward(self, images: torch.Tensor) -> torch.Tensor:
        pixels = self.preprocess(images)
        out = self.model(pixel_values=pixels, output_hidden_states=True)
        hidden = out.hidden_states[self.spec.feature_layer][:, self.num_prefix_tokens:]
        hidden = hidden.float()
        return F.layer_norm(hidden, (hidden.shape[-1],), eps=self.spec.norm_eps)

    def weights_digest(self) -> str:
        """sha256 over parameter and buffer names, dtypes, shapes and bytes."""
        h = hashlib.sha256()
        for name, t in sorted(self.model.state_dict().items()):
            t = t.detach().to("cpu").contiguous()
            h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
        return h.hexdigest()


def encoder_fingerprint(encoder: FrozenDINOv3) -> str:
    """Hash of the resolved encoder spec and its weights; keys the feature cache."""
    h = hashlib.sha256()
    h.update(json.dumps(encoder.resolved, sort_keys=True).encode())
    h.update(encoder.weights_digest().encode())
    return h.hexdigest()[:32]


def save_tiny_checkpoint(
    folder: str | os.PathLike,
    *,
    hidden_size: int = TINY_HIDDEN,
    image_size: int = TINY_IMAGE_SIZE,
    seed: int = 0,
    image_mean: tuple[float, float, float] = IMAGENET_MEAN,
    image_std: tuple[float, float, float] = IMAGENET_STD,
) -> Path:
    """Write a tiny random DINOv3 (config, safetensors, preprocessor config) loadable with
    ``VisionEncoderSpec(model=folder)``. The folder is written whole, then renamed into place."""
    from transformers import DINOv3ViTModel

    folder = Path(folder)
    with atomic_folder(folder) as tmp:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = DINOv3ViTModel(_tiny_config(hidden_size, image_size))
        model.save_pretrained(tmp, safe_serialization=True)
        pre = {
            "image_processor_type": "DINOv3ViTImageProcessorFast",
            "do_resize": True, "do_rescale": True, "do_normalize": True,
            "rescale_factor": 1 / 255, "resample": 2,
            "image_mean": list(image_mean), "image_std": list(image_std),
            "size": {"height": image_size, "width": image_size},
        }
        (tmp / "preprocessor_config.json").write_text(json.dumps(pre, indent=2))
    return folder
