"""An exponential moving average of the trainable weights (``train.ema``).

Behaviour cloning from scratch is evaluated on an EMA copy in every published recipe: the
raw weights of the last step carry the noise of the last few batches. The average is kept in
fp32 (from the fp32 masters of low-precision parameters), updated after every optimiser
step, and saved beside the raw weights as a complete state dict (``ema.safetensors``: the
model's state with every trainable tensor replaced by its average, aliases included), so any
loader can take either file as it is.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

import torch
from torch import nn

from wamcore.train.checkpoint import CheckpointError, read_tensors


def decay_at(decay: float, updates: int, warmup: bool) -> float:
    """The decay of update number ``updates`` (0-based): with ``warmup``, min(decay, (1 + n) / (10 + n)),
    so the first steps' random weights do not linger in the average."""
    return min(decay, (1.0 + updates) / (10.0 + updates)) if warmup else decay


class WeightAverage:
    """The EMA of ``params`` (name -> parameter); ``sources`` gives the fp32 tensor each is
    averaged from (a low-precision parameter's master), default the parameter itself."""

    def __init__(self, params: dict[str, nn.Parameter], decay: float, warmup: bool = True,
                 sources: dict[str, torch.Tensor] | None = None):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"train.ema.decay={decay}: expected a number in (0, 1)")
        self.decay, self.warmup = decay, warmup
        self.params = params
        self.sources = {n: (sources or {}).get(n, p) for n, p in params.items()}
        self.average = {n: s.detach().float().clone() for n, s in self.sources.items()}

    @torch.no_grad()
    def update(self, updates: int) -> float:
        d = decay_at(self.decay, updates, self.warmup)
        for n, avg in self.average.items():
            avg.mul_(d).add_(self.sources[n].detach().float(), alpha=1.0 - d)
        return d

    @contextmanager
    def swapped_in(self):
        """The model holds the averaged weights inside the block, its own ones again after."""
        saved = {n: p.detach().clone() for n, p in self.params.items()}
        try:
            with torch.no_grad():
                for n, p in self.params.items():
                    p.copy_(self.average[n].to(p.dtype))
            yield
        finally:
            with torch.no_grad():
                for n, p in self.params.items():
                    p.copy_(saved[n])

    def load(self, path: Path, masters: Path | None = None) -> None:
        """Resume the average from a checkpoint's ``ema.safetensors`` and, for low-precision
        parameters, its fp32 averages in ``masters`` (``ema_masters.safetensors``)."""
        saved = read_tensors(path)
        if masters is not None:
            saved.update(read_tensors(masters))
        missing = sorted(set(self.average) - set(saved))
        if missing:
            raise CheckpointError(f"{path}: no average of the trainable parameters {missing[:5]}"
                                  f"{' ...' if len(missing) > 5 else ''} ({len(missing)})")
        for n, avg in self.average.items():
            if tuple(saved[n].shape) != tuple(avg.shape):
                raise CheckpointError(f"{path}: key {n!r} has shape {tuple(saved[n].shape)}, "
                                      f"expected {tuple(avg.shape)}")
            avg.copy_(saved[n].float())
