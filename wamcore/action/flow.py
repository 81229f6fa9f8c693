"""Flow matching on straight paths between Gaussian noise and normalised action chunks.

Convention ``t0`` (paper): a_tau = (1 - tau) a0 + tau a1, a0 ~ N(0, I) noise, a1 data,
target u = a1 - a0, integrate tau from 0 to 1. Convention ``t1`` mirrors it:
a_t = (1 - t) a1 + t a0, target u = a0 - a1, integrate t from 1 to 0.
"""

from __future__ import annotations

from typing import Callable, Literal

import torch

NoiseAt = Literal["t0", "t1"]


def _check(noise_at: str) -> None:
    if noise_at not in ("t0", "t1"):
        raise ValueError(f"noise_at must be 't0' or 't1', got {noise_at!r}")


def _bcast(t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return t.to(like.dtype).view(-1, *([1] * (like.ndim - 1)))


def interpolate(noise: torch.Tensor, data: torch.Tensor, t: torch.Tensor, noise_at: NoiseAt) -> torch.Tensor:
    """The point at flow time t (B,) on the straight path from noise to data."""
    _check(noise_at)
    t = _bcast(t, data)
    if noise_at == "t0":
        return (1 - t) * noise + t * data
    return (1 - t) * data + t * noise


def target_velocity(noise: torch.Tensor, data: torch.Tensor, noise_at: NoiseAt) -> torch.Tensor:
    """d x_t / d t along the straight path."""
    _check(noise_at)
    return data - noise if noise_at == "t0" else noise - data


def sample_time(
    batch: int,
    noise_at: NoiseAt,
    sampling: Literal["uniform", "beta"] = "uniform",
    alpha: float = 1.5,
    beta: float = 1.0,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Training flow times (B,), float32. ``beta`` draws the noise level sigma ~ Beta(alpha, beta)
    (sigma = 1 at the noise end) and maps it to the convention's time."""
    _check(noise_at)
    u = torch.rand(batch, generator=generator, device=device)
    if sampling == "uniform":
        sigma = u
    elif sampling == "beta":
        # Beta = X / (X + Y) with gamma draws from the caller's generator (torch's Beta takes none)
        x = _gamma(alpha, batch, generator, device)
        y = _gamma(beta, batch, generator, device)
        sigma = x / (x + y)
    else:
        raise ValueError(f"time sampling must be 'uniform' or 'beta', got {sampling!r}")
    return sigma if noise_at == "t1" else 1 - sigma


def _gamma(shape: float, n: int, generator, device) -> torch.Tensor:
    """Gamma(shape, 1) samples from the given generator (Marsaglia-Tsang, with boost for shape < 1)."""
    boost = shape < 1
    a = shape + 1 if boost else shape
    d = a - 1 / 3
    c = 1 / (9 * d) ** 0.5
    out = torch.empty(n, device=device)
    filled = torch.zeros(n, dtype=torch.bool, device=device)
    while not bool(filled.all()):
        x = torch.randn(n, generator=generator, device=device)
        u = torch.rand(n, generator=generator, device=device)
        v = (1 + c * x) ** 3
        ok = (v > 0) & (torch.log(u.clamp_min(1e-12)) < 0.5 * x**2 + d - d * v + d * torch.log(v.clamp_min(1e-12)))
        take = ok & ~filled
        out[take] = (d * v)[take]
        filled |= take
    if boost:
        u = torch.rand(n, generator=generator, device=device)
        out = out * u.clamp_min(1e-12) ** (1 / shape)
    return out


def time_grid(steps: int, noise_at: NoiseAt, device: torch.device | str | None = None) -> torch.Tensor:
    """steps + 1 times from the noise end to the data end, float32."""
    _check(noise_at)
    if steps < 1:
        raise ValueError(f"integration steps must be >= 1, got {steps}")
    grid = torch.linspace(0.0, 1.0, steps + 1, device=device)
    return grid if noise_at == "t0" else grid.flip(0)


def euler_integrate(
    velocity: Callable[[torch.Tensor, torch.Tensor, int], torch.Tensor],
    noise: torch.Tensor,
    grid: torch.Tensor,
) -> torch.Tensor:
    """x_{k+1} = x_k + (t_{k+1} - t_k) v(x_k, t_k). ``velocity(x, t (B,), k)``; x stays in noise's dtype."""
    x = noise
    b = noise.shape[0]
    for k in range(grid.numel() - 1):
        t = grid[k].expand(b)
        v = velocity(x, t, k)
        x = x + (grid[k + 1] - grid[k]).to(x.dtype) * v.to(x.dtype)
    return x
