"""Helpers of the export tests: tiny stage-2 checkpoints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from wamcore.data.normalize import Normalizer, NormStats
from wamcore.policy.model import WorldActionPolicy
from wamcore.train.checkpoint import save_checkpoint

ADAPTERS = ("qwen35", "qwen3vl", "minicpmv")


def _stats(n: int, seed: int) -> NormStats:
    rng = np.random.default_rng(seed)
    mean = rng.normal(size=n).astype(np.float32)
    std = (rng.random(n) + 0.5).astype(np.float32)
    lo, hi = mean - 2 * std, mean + 2 * std
    return NormStats(mean=mean, std=std, min=lo, max=hi, q01=lo, q10=lo, q50=mean, q90=hi, q99=hi, count=100)


def make_normalizer() -> Normalizer:
    return Normalizer("mean_std", {"action": _stats(7, 1), "observation.state": _stats(8, 2)})


def perturb(policy: torch.nn.Module, seed: int = 0) -> None:
    """Move every tensor off its initial value, as training would (zero-initialised
    AdaLN layers would otherwise make the decoder an identity and hide mistakes)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for _, t in policy.state_dict(keep_vars=True).items():
            if t.is_floating_point():
                t.add_(torch.randn(t.shape, generator=gen).to(t.dtype) * 0.02)


def write_checkpoint(folder: Path, policy: WorldActionPolicy) -> Path:
    norm = make_normalizer()
    policy.normalizer = norm
    return save_checkpoint(folder, kind="stage2", step=7, model=policy,
                           configs={"policy": policy.config.model_dump(mode="json")}, normalization=norm.to_json())
