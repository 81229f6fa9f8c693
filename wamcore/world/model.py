"""Stage 1: the action-bearing latent world model.

- ``InverseDynamicsTeacher`` q_phi(z | h_t, h_{t+Delta}): a one-query Q-Former over the
  temporally positioned token pair, returning a diagonal Gaussian posterior.
- ``LatentWorldDecoder`` D_omega(h_t, z): AdaLN-Zero transformer blocks modulated by z,
  predicting the future features as h_t plus a residual; at initialisation D(h, z) == h.
- ``StateGroundingHead`` g_xi(s_t, z) -> Delta s_t, one MLP per state category.
- ``stage1_loss``: SmoothL1_beta(future) + lambda_s * masked L2(state) + beta_KL * KL, the KL
  with optional free bits per dimension.

Whether the latent carries anything is measured by :mod:`wamcore.world.health`, not by the
KL: a posterior that moves away from the prior the same way for every sample pays KL and
carries nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from pydantic import Field, NonNegativeInt, PositiveFloat, PositiveInt, model_validator
from torch import nn

from wamcore.specs import SpecError, StrictModel
from wamcore.world.layers import MLP, CrossAttention, SelfAttention, modulate

LOGVAR_RANGE = (-12.0, 8.0)  # keeps exp(logvar) finite in reduced precision


class WorldModelSpec(StrictModel):
    """Sizes and loss weights of stage 1. Widths default to LaWAM's decoder (1024 x 12).

    ``lambda_state``, ``beta_kl`` and ``kl_free_bits`` are not given in the paper; the defaults
    are ours, chosen by measurement (docs/stage1.md, results/stage1/): ``lambda_state`` weighs
    the state term on Delta s standardised per dimension with the training pairs' spread (the
    stage-1 runner does that), ``kl_free_bits`` nats per dimension are not penalised (batch
    mean KL per dimension, clamped from below), so the prior cannot pull an informative
    dimension back to zero.

    ``teacher_input="pair_and_difference"`` gives the teacher a third token segment,
    h_{t+Delta} - h_t, beside the pair: softmax attention can only average tokens, so the
    change between the frames is otherwise left for the query's MLP to reconstruct.

    ``teacher_joint_attention``: LaWAM's inverse-dynamics encoder. The query reads the token
    pair once (cross-attention block), then ``teacher_depth`` transformer layers run over the
    pair and the query together; otherwise ``teacher_depth`` query-only cross-attention
    layers. ``state_layout="encode_decode"``: LaWAM's state predictor (z and s_t encoded to
    ``state_hidden`` each, the pair decoded to Delta s); ``"mlp"``: one MLP on [s_t, z].
    """

    feature_dim: PositiveInt = 768
    num_tokens: PositiveInt = 256
    latent_dim: PositiveInt = 32
    width: PositiveInt = 1024
    depth: PositiveInt = 12
    heads: PositiveInt = 16
    mlp_ratio: PositiveFloat = 4.0
    teacher_width: PositiveInt | None = None
    teacher_depth: PositiveInt = 2
    teacher_heads: PositiveInt | None = None
    teacher_joint_attention: bool = False
    state_dim: NonNegativeInt = 0
    state_hidden: PositiveInt = 256
    num_state_categories: PositiveInt = 1
    #: the state predictor of samples that come without a category; None: an error when
    #: there are several (LaWAM keeps 32 and gives a one-robot dataset one id)
    default_state_category: NonNegativeInt | None = None
    state_layout: Literal["mlp", "encode_decode"] = "mlp"
    teacher_input: Literal["pair", "pair_and_difference"] = "pair_and_difference"
    #: how the stage-1 runner scales Delta s in the state term: by its per-dimension spread
    #: over the training pairs ("train_std"), or not at all ("none": raw deltas, ~1e-3)
    state_delta_scale: Literal["train_std", "none"] = "train_std"
    lambda_state: float = Field(default=1.0, ge=0)
    beta_kl: float = Field(default=1e-3, ge=0)
    kl_free_bits: float = Field(default=0.5, ge=0)
    smooth_l1_beta: PositiveFloat = 0.1

    @model_validator(mode="after")
    def _divisible(self) -> "WorldModelSpec":
        if self.default_state_category is not None and self.default_state_category >= self.num_state_categories:
            raise ValueError(f"world.default_state_category {self.default_state_category} is not below "
                             f"world.num_state_categories {self.num_state_categories}")
        if self.width % self.heads:
            raise ValueError(f"world.width {self.width} is not divisible by world.heads {self.heads}")
        if self.resolved_teacher_width % self.resolved_teacher_heads:
            raise ValueError(
                f"world.teacher_width {self.resolved_teacher_width} is not divisible by "
                f"world.teacher_heads {self.resolved_teacher_heads}"
            )
        return self

    @property
    def resolved_teacher_width(self) -> int:
        return self.teacher_width or self.width

    @property
    def resolved_teacher_heads(self) -> int:
        return self.teacher_heads or self.heads


def _check_features(name: str, h: torch.Tensor, spec: WorldModelSpec) -> None:
    if h.ndim != 3 or h.shape[1] != spec.num_tokens or h.shape[2] != spec.feature_dim:
        raise ValueError(
            f"{name} must have shape (B, {spec.num_tokens}, {spec.feature_dim}) "
            f"(world.num_tokens, world.feature_dim), got {tuple(h.shape)}"
        )


# --------------------------------------------------------------------------- teacher


@dataclass
class GaussianPosterior:
    mu: torch.Tensor  # (B, d_z)
    logvar: torch.Tensor  # (B, d_z)

    def sample(self, training: bool, generator: torch.Generator | None = None) -> torch.Tensor:
        """Reparameterised sample when training, the mean otherwise."""
        if not training:
            return self.mu
        eps = torch.randn(self.mu.shape, generator=generator, device=self.mu.device, dtype=self.mu.dtype)
        return self.mu + torch.exp(0.5 * self.logvar) * eps

    def kl(self) -> torch.Tensor:
        """KL(q || N(0, I)) per sample, summed over latent dimensions: (B,)."""
        return 0.5 * (self.mu.pow(2) + self.logvar.exp() - 1.0 - self.logvar).sum(-1)


class _QFormerLayer(nn.Module):
    def __init__(self, width: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.norm_q = nn.LayerNorm(width)
        self.attn = CrossAttention(width, heads)
        self.norm_mlp = nn.LayerNorm(width)
        self.mlp = MLP(width, int(width * mlp_ratio))

    def forward(self, q: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        q = q + self.attn(self.norm_q(q), memory)
        return q + self.mlp(self.norm_mlp(q))


class _QueryRead(nn.Module):
    """The query's one read of the token pair before the joint layers (LaWAM's encoder)."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.norm_q = nn.LayerNorm(width)
        self.attn = CrossAttention(width, heads)
        self.norm_mlp = nn.LayerNorm(width)
        self.mlp = MLP(width, width)

    def forward(self, q: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        q = q + self.attn(self.norm_q(q), memory)
        return q + self.mlp(self.norm_mlp(q))


class _JointLayer(nn.Module):
    """Pre-norm self-attention + MLP over [tokens, query]."""

    def __init__(self, width: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(width)
        self.attn = SelfAttention(width, heads)
        self.norm2 = nn.LayerNorm(width)
        self.mlp = MLP(width, int(width * mlp_ratio))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class InverseDynamicsTeacher(nn.Module):
    """q_phi(z | h_t, h_{t+Delta}): one learned query over [h_t + e_t, h_{t+Delta} + e_{t+Delta}] + pos."""

    def __init__(self, spec: WorldModelSpec):
        super().__init__()
        self.spec = spec
        w = spec.resolved_teacher_width
        self.in_proj = nn.Linear(spec.feature_dim, w)
        self.pos_embed = nn.Parameter(torch.randn(1, spec.num_tokens, w) * 0.02)
        segments = 3 if spec.teacher_input == "pair_and_difference" else 2
        self.time_embed = nn.Parameter(torch.randn(segments, w) * 0.02)  # [t, t + Delta(, difference)]
        self.memory_norm = nn.LayerNorm(w)
        self.query = nn.Parameter(torch.randn(1, 1, w) * 0.02)
        heads = spec.resolved_teacher_heads
        self.read = _QueryRead(w, heads) if spec.teacher_joint_attention else None
        layer = _JointLayer if spec.teacher_joint_attention else _QFormerLayer
        self.layers = nn.ModuleList(layer(w, heads, spec.mlp_ratio) for _ in range(spec.teacher_depth))
        self.norm_out = nn.LayerNorm(w)
        self.head = nn.Linear(w, 2 * spec.latent_dim)

    def forward(self, h_t: torch.Tensor, h_future: torch.Tensor) -> GaussianPosterior:
        _check_features("h_t", h_t, self.spec)
        _check_features("h_future", h_future, self.spec)
        if h_t.shape[0] != h_future.shape[0]:
            raise ValueError(f"h_t and h_future batch sizes differ: {h_t.shape[0]} vs {h_future.shape[0]}")
        dt = self.in_proj.weight.dtype
        now = self.in_proj(h_t.to(dt)) + self.pos_embed + self.time_embed[0]
        fut = self.in_proj(h_future.to(dt)) + self.pos_embed + self.time_embed[1]
        parts = [now, fut]
        if self.spec.teacher_input == "pair_and_difference":
            parts.append(self.in_proj((h_future - h_t).to(dt)) + self.pos_embed + self.time_embed[2])
        memory = self.memory_norm(torch.cat(parts, dim=1))
        q = self.query.expand(h_t.shape[0], -1, -1)
        if self.read is None:
            for layer in self.layers:
                q = layer(q, memory)
        else:
            x = torch.cat([memory, self.read(q, memory)], dim=1)
            for layer in self.layers:
                x = layer(x)
            q = x[:, -1:]
        mu, logvar = self.head(self.norm_out(q[:, 0])).chunk(2, dim=-1)
        return GaussianPosterior(mu=mu, logvar=logvar.clamp(*LOGVAR_RANGE))

    def sample(self, h_t: torch.Tensor, h_future: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """z_t: reparameterised in training mode, the posterior mean in eval mode."""
        return self(h_t, h_future).sample(self.training, generator)


# --------------------------------------------------------------------------- decoder


class _AdaLNBlock(nn.Module):
    """Self-attention + MLP, each behind an AdaLN (shift, scale) and a gate, all from z."""

    def __init__(self, width: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.attn = SelfAttention(width, heads)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.mlp = MLP(width, int(width * mlp_ratio))
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(width, 6 * width))
        nn.init.zeros_(self.modulation[1].weight)
        nn.init.zeros_(self.modulation[1].bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        sh_a, sc_a, g_a, sh_m, sc_m, g_m = self.modulation(cond).chunk(6, dim=-1)
        x = x + g_a.unsqueeze(1) * self.attn(modulate(self.norm1(x), sh_a, sc_a))
        return x + g_m.unsqueeze(1) * self.mlp(modulate(self.norm2(x), sh_m, sc_m))


class LatentWorldDecoder(nn.Module):
    """D_omega(h_t, z) = h_t + out(blocks(in(h_t) + pos; z)); the output layer starts at zero."""

    def __init__(self, spec: WorldModelSpec):
        super().__init__()
        self.spec = spec
        w = spec.width
        self.in_proj = nn.Linear(spec.feature_dim, w)
        self.pos_embed = nn.Parameter(torch.randn(1, spec.num_tokens, w) * 0.02)
        self.latent_embed = nn.Sequential(nn.Linear(spec.latent_dim, w), nn.SiLU(), nn.Linear(w, w))
        self.blocks = nn.ModuleList(_AdaLNBlock(w, spec.heads, spec.mlp_ratio) for _ in range(spec.depth))
        self.norm_out = nn.LayerNorm(w, elementwise_affine=False, eps=1e-6)
        self.final_modulation = nn.Sequential(nn.SiLU(), nn.Linear(w, 2 * w))
        self.out_proj = nn.Linear(w, spec.feature_dim)
        for lin in (self.final_modulation[1], self.out_proj):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, h_t: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        _check_features("h_t", h_t, self.spec)
        if z.ndim != 2 or z.shape != (h_t.shape[0], self.spec.latent_dim):
            raise ValueError(f"z must have shape ({h_t.shape[0]}, {self.spec.latent_dim}), got {tuple(z.shape)}")
        dt = self.in_proj.weight.dtype
        cond = self.latent_embed(z.to(dt))
        x = self.in_proj(h_t.to(dt)) + self.pos_embed
        for block in self.blocks:
            x = block(x, cond)
        shift, scale = self.final_modulation(cond).chunk(2, dim=-1)
        return h_t + self.out_proj(modulate(self.norm_out(x), shift, scale))


# --------------------------------------------------------------------------- state head


class _EncodeDecodeState(nn.Module):
    """LaWAM's state predictor on x = [s_t, z_e] (z_e: the shared z encoding): s_t is
    encoded to ``hidden`` as well, the pair decoded to Delta s."""

    def __init__(self, state_dim: int, hidden: int):
        super().__init__()
        self.state_dim = state_dim
        self.state_encoder = nn.Sequential(nn.Linear(state_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))
        self.decoder = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.SiLU(), nn.Linear(hidden, state_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s, z_e = x[:, : self.state_dim], x[:, self.state_dim :]
        return self.decoder(torch.cat([z_e, self.state_encoder(s)], dim=-1))


class StateGroundingHead(nn.Module):
    """g_xi(s_t, z) -> Delta s_t, with one predictor per state category (embodiment)."""

    def __init__(self, spec: WorldModelSpec):
        super().__init__()
        if spec.state_dim == 0:
            raise SpecError("StateGroundingHead needs world.state_dim > 0")
        self.spec = spec
        d_in, hid = spec.state_dim + spec.latent_dim, spec.state_hidden

        # encode_decode: one z encoder shared by every category, as in LaWAM
        self.z_encoder = nn.Linear(spec.latent_dim, hid) if spec.state_layout == "encode_decode" else None

        def make() -> nn.Module:
            if spec.state_layout == "encode_decode":
                return _EncodeDecodeState(spec.state_dim, hid)
            return nn.Sequential(nn.Linear(d_in, hid), nn.SiLU(), nn.Linear(hid, hid), nn.SiLU(),
                                 nn.Linear(hid, spec.state_dim))

        self.heads = nn.ModuleList(make() for _ in range(spec.num_state_categories))

    def forward(self, s_t: torch.Tensor, z: torch.Tensor, category: torch.Tensor | None = None) -> torch.Tensor:
        if s_t.ndim != 2 or s_t.shape[1] != self.spec.state_dim:
            raise ValueError(f"s_t must have shape (B, {self.spec.state_dim}) (world.state_dim), got {tuple(s_t.shape)}")
        dt = next(self.heads[0].parameters()).dtype
        if self.z_encoder is not None:
            z = self.z_encoder(z.to(dt))
        x = torch.cat([s_t.to(dt), z.to(dt)], dim=-1)
        if len(self.heads) == 1:
            return self.heads[0](x)
        if category is None and self.spec.default_state_category is not None:
            return self.heads[self.spec.default_state_category](x)
        if category is None or category.shape != (s_t.shape[0],):
            raise ValueError(f"category must be a (B,) long tensor with {len(self.heads)} state categories "
                             "(or set world.default_state_category)")
        if int(category.min()) < 0 or int(category.max()) >= len(self.heads):
            raise ValueError(f"category values must lie in [0, {len(self.heads)})")
        out = torch.stack([head(x) for head in self.heads], dim=1)  # (B, C, state_dim)
        return out.gather(1, category.view(-1, 1, 1).expand(-1, 1, out.shape[-1])).squeeze(1)


# --------------------------------------------------------------------------- loss


def kl_standard_normal(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """Mean over the batch of KL(N(mu, exp(logvar)) || N(0, I)) summed over dimensions."""
    return GaussianPosterior(mu, logvar).kl().mean()


def kl_per_dimension(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """Batch mean of KL(q || N(0, 1)) per latent dimension: (d_z,)."""
    return (0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar)).mean(0)


def kl_penalty(mu: torch.Tensor, logvar: torch.Tensor, free_bits: float) -> torch.Tensor:
    """The KL term that is penalised: per-dimension batch means below ``free_bits`` nats count
    as ``free_bits`` (no gradient there), summed over dimensions."""
    per_dim = kl_per_dimension(mu, logvar)
    return per_dim.clamp_min(free_bits).sum() if free_bits > 0 else per_dim.sum()


def masked_state_l2(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Squared error averaged over valid (sample, dimension) entries; 0 when none is valid."""
    if pred.shape != target.shape or mask.shape != pred.shape:
        raise ValueError(
            f"state prediction, target and mask must share a shape, got {tuple(pred.shape)}, "
            f"{tuple(target.shape)}, {tuple(mask.shape)}"
        )
    m = mask.to(pred.dtype)
    return (m * (pred - target.to(pred.dtype)).pow(2)).sum() / m.sum().clamp_min(1.0)


def stage1_loss(
    pred_future: torch.Tensor,
    future: torch.Tensor,
    pred_delta_s: torch.Tensor | None,
    delta_s: torch.Tensor | None,
    state_mask: torch.Tensor | None,
    mu: torch.Tensor,
    logvar: torch.Tensor,
    spec: WorldModelSpec,
) -> dict[str, torch.Tensor]:
    """{"future", "state", "kl", "total"} of Eq. (stage 1). ``future`` is SmoothL1 (beta
    ``smooth_l1_beta``) over every feature element; ``kl`` is the plain KL (summed over
    dimensions, batch mean) whatever ``kl_free_bits`` is; ``total`` uses the free-bits KL."""
    future_loss = F.smooth_l1_loss(pred_future.float(), future.float(), beta=spec.smooth_l1_beta)
    if pred_delta_s is None:
        state_loss = future_loss.new_zeros(())
    else:
        if delta_s is None:
            raise ValueError("stage1_loss: pred_delta_s given without delta_s")
        mask = torch.ones_like(delta_s, dtype=torch.bool) if state_mask is None else state_mask
        state_loss = masked_state_l2(pred_delta_s.float(), delta_s.float(), mask)
    kl = kl_standard_normal(mu.float(), logvar.float())
    penalty = kl_penalty(mu.float(), logvar.float(), spec.kl_free_bits)
    total = future_loss + spec.lambda_state * state_loss + spec.beta_kl * penalty
    return {"future": future_loss, "state": state_loss, "kl": kl, "total": total}


@dataclass
class Stage1Output:
    losses: dict[str, torch.Tensor]
    z: torch.Tensor
    posterior: GaussianPosterior
    pred_future: torch.Tensor
    pred_delta_s: torch.Tensor | None


class LatentWorldModel(nn.Module):
    """Teacher + decoder + state head. Parameter prefixes ``teacher.``, ``decoder.`` and
    ``state_head.`` are the groups; only ``decoder`` is kept at deployment."""

    def __init__(self, spec: WorldModelSpec):
        super().__init__()
        self.spec = spec
        self.teacher = InverseDynamicsTeacher(spec)
        self.decoder = LatentWorldDecoder(spec)
        self.state_head = StateGroundingHead(spec) if spec.state_dim > 0 else None

    def parameter_groups(self) -> dict[str, list[str]]:
        groups: dict[str, list[str]] = {"teacher": [], "decoder": [], "state_head": []}
        for name, _ in self.named_parameters():
            groups[name.split(".", 1)[0]].append(name)
        return groups

    def forward(
        self,
        h_t: torch.Tensor,
        h_future: torch.Tensor,
        s_t: torch.Tensor | None = None,
        delta_s: torch.Tensor | None = None,
        state_mask: torch.Tensor | None = None,
        category: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Stage1Output:
        posterior = self.teacher(h_t, h_future)
        z = posterior.sample(self.training, generator)
        pred_future = self.decoder(h_t, z)
        pred_delta_s = None
        if s_t is not None:
            if self.state_head is None:
                raise SpecError("s_t given but world.state_dim is 0 (no state grounding head)")
            if delta_s is None:
                raise ValueError("s_t given without delta_s")
            pred_delta_s = self.state_head(s_t, z, category)
        losses = stage1_loss(pred_future, h_future, pred_delta_s, delta_s, state_mask,
                             posterior.mu, posterior.logvar, self.spec)
        return Stage1Output(losses=losses, z=z, posterior=posterior, pred_future=pred_future,
                            pred_delta_s=pred_delta_s)
