"""Latent mapper M_rho: one learned query cross-attending to the latent-action query states."""

from __future__ import annotations

import torch
from pydantic import PositiveInt, model_validator
from torch import nn

from wamcore.specs import StrictModel
from wamcore.world.layers import MLP, CrossAttention


class LatentMapperSpec(StrictModel):
    core_width: PositiveInt
    latent_dim: PositiveInt = 32
    width: PositiveInt | None = None  # None: the core width
    heads: PositiveInt = 8
    depth: PositiveInt = 1

    @model_validator(mode="after")
    def _divisible(self) -> "LatentMapperSpec":
        if self.resolved_width % self.heads:
            raise ValueError(f"mapper width {self.resolved_width} is not divisible by mapper.heads {self.heads}")
        return self

    @property
    def resolved_width(self) -> int:
        return self.width or self.core_width


class LatentMapper(nn.Module):
    """(B, N_la, D_core) latent-action states -> z_hat (B, d_z)."""

    def __init__(self, spec: LatentMapperSpec):
        super().__init__()
        self.spec = spec
        w = spec.resolved_width
        self.memory_proj = nn.Linear(spec.core_width, w) if w != spec.core_width else nn.Identity()
        self.memory_norm = nn.LayerNorm(w)
        self.query = nn.Parameter(torch.randn(1, 1, w) * 0.02)
        self.attn_norms = nn.ModuleList(nn.LayerNorm(w) for _ in range(spec.depth))
        self.attns = nn.ModuleList(CrossAttention(w, spec.heads) for _ in range(spec.depth))
        self.mlp_norms = nn.ModuleList(nn.LayerNorm(w) for _ in range(spec.depth))
        self.mlps = nn.ModuleList(MLP(w, 4 * w) for _ in range(spec.depth))
        self.norm_out = nn.LayerNorm(w)
        self.head = nn.Linear(w, spec.latent_dim)

    def forward(self, latent_action_states: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        if latent_action_states.ndim != 3 or latent_action_states.shape[-1] != self.spec.core_width:
            raise ValueError(
                f"latent_action_states must have shape (B, N, {self.spec.core_width}) (mapper.core_width), "
                f"got {tuple(latent_action_states.shape)}"
            )
        memory = self.memory_norm(self.memory_proj(latent_action_states.to(self.query.dtype)))
        q = self.query.expand(memory.shape[0], -1, -1)
        for an, attn, mn, mlp in zip(self.attn_norms, self.attns, self.mlp_norms, self.mlps):
            q = q + attn(an(q), memory, memory_mask=mask)
            q = q + mlp(mn(q))
        return self.head(self.norm_out(q[:, 0]))
