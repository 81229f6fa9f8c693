"""The subgoal-conditioned flow-matching DiT action expert v_eta(a_tau, tau | c, h_t, h_hat, s_t).

Action tokens (plus an optional state token) run through blocks that alternate
cross-attention (to the conditioning) and self-attention, each followed by an MLP; every
sub-layer sits behind an AdaLN-Zero (shift, scale, gate) driven by the flow time.

Conditioning has two streams, each projected to the expert width with its own LayerNorm:
the backbone context c (B, Nc, D_core: the flow-query states) and the visual tokens
[h_t, h_hat] (B, 2K, d_v, with a learned patch position and a current/predicted-future
embedding). ``FlowExpertSpec.condition_routing`` decides which cross-attention block reads
which stream (default ``alternate``: the few context tokens get blocks of their own instead
of competing in one softmax with 2K visual tokens).

Fast inference: the conditioning does not depend on the flow time, so ``prepare_condition``
projects it to keys/values for every cross-attention block once per chunk; the AdaLN
modulations of all integration times are likewise computed in one batched pass. Both are
reused across the integration steps under ``torch.inference_mode``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from wamcore.action import flow
from wamcore.action.spec import FlowExpertSpec
from wamcore.world.layers import MLP, CrossAttention, SelfAttention, modulate, timestep_embedding


@dataclass
class ConditionCache:
    """Per cross-attention block: keys/values (B, heads, M, head_dim) and key mask (B, M) or None;
    plus the embedded state token (B, 1, hidden) or None."""

    kv: list[tuple[torch.Tensor, torch.Tensor]]
    masks: list[torch.Tensor | None]
    state_token: torch.Tensor | None
    batch_size: int

    def repeat_interleave(self, n: int) -> "ConditionCache":
        """Each batch element repeated n times (for several noise samples per element)."""
        if n == 1:
            return self
        rep = lambda x: None if x is None else x.repeat_interleave(n, dim=0)  # noqa: E731
        return ConditionCache(
            kv=[(rep(k), rep(v)) for k, v in self.kv],
            masks=[rep(m) for m in self.masks],
            state_token=rep(self.state_token),
            batch_size=self.batch_size * n,
        )


class _DiTBlock(nn.Module):
    def __init__(self, kind: str, hidden: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.kind = kind
        self.norm1 = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.attn = CrossAttention(hidden, heads) if kind == "cross" else SelfAttention(hidden, heads)
        self.norm2 = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.mlp = MLP(hidden, int(hidden * mlp_ratio))
        self.modulation = nn.Linear(hidden, 6 * hidden)  # input: SiLU(time conditioning)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    def forward(self, x, mod, kv=None, mask=None):
        sh_a, sc_a, g_a, sh_m, sc_m, g_m = mod.chunk(6, dim=-1)
        y = modulate(self.norm1(x), sh_a, sc_a)
        y = self.attn(y, kv=kv, memory_mask=mask) if self.kind == "cross" else self.attn(y)
        x = x + g_a.unsqueeze(1) * y
        return x + g_m.unsqueeze(1) * self.mlp(modulate(self.norm2(x), sh_m, sc_m))


class FlowDiTExpert(nn.Module):
    def __init__(self, spec: FlowExpertSpec):
        super().__init__()
        self.spec = spec
        d = spec.hidden
        self.action_in = nn.Linear(spec.action_dim, d)
        self.action_pos = nn.Parameter(torch.randn(1, spec.horizon, d) * 0.02)
        self.state_in = nn.Linear(spec.state_dim, d) if spec.state_dim > 0 else None
        self.time_mlp = nn.Sequential(nn.Linear(spec.time_embed_dim, d), nn.SiLU(), nn.Linear(d, d))
        # conditioning streams
        self.context_in = nn.Linear(spec.backbone_width, d)
        self.visual_in = nn.Linear(spec.feature_dim, d)
        self.visual_pos = nn.Parameter(torch.randn(1, spec.num_visual_tokens, d) * 0.02)
        # [current h_t, predicted h_hat, then h_t of each extra view]
        self.frame_embed = nn.Parameter(torch.randn(spec.visual_frames, d) * 0.02)
        self.stream_embed = nn.Parameter(torch.randn(2, d) * 0.02)  # [context, visual]
        self.context_norm = nn.LayerNorm(d)
        self.visual_norm = nn.LayerNorm(d)
        if spec.visual_standardize:  # set from the training data (set_visual_statistics), saved with the weights
            shape = (spec.visual_frames * spec.num_visual_tokens, spec.feature_dim)
            self.register_buffer("visual_mean", torch.zeros(shape))
            self.register_buffer("visual_std", torch.ones(shape))
        self.blocks = nn.ModuleList(
            _DiTBlock(spec.block_kind(i), d, spec.heads, spec.mlp_ratio) for i in range(spec.layers)
        )
        self.norm_out = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.final_modulation = nn.Linear(d, 2 * d)
        self.action_out = nn.Linear(d, spec.action_dim)
        for lin in (self.final_modulation, self.action_out):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    # ------------------------------------------------------------------ conditioning

    def set_visual_statistics(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Per token and channel statistics of the visual tokens ([h_t, h_hat, extra views], as
        the expert reads them) over training data; ``std`` is floored at ``visual_std_floor``."""
        s = self.spec
        if not s.visual_standardize:
            raise ValueError("expert.visual_standardize is false: this expert keeps no visual statistics")
        want = tuple(self.visual_mean.shape)
        for name, t in (("mean", mean), ("std", std)):
            if tuple(t.shape) != want:
                raise ValueError(f"visual {name} must have shape {want} (expert.visual_frames x "
                                 f"expert.num_visual_tokens, expert.feature_dim), got {tuple(t.shape)}")
            if not torch.isfinite(t).all():
                raise ValueError(f"visual {name} has non-finite entries")
        with torch.no_grad():
            self.visual_mean.copy_(mean)
            self.visual_std.copy_(std.clamp_min(s.visual_std_floor))

    def _check_condition(self, context, visual, state, context_mask):
        s = self.spec
        if context.ndim != 3 or context.shape[-1] != s.backbone_width:
            raise ValueError(
                f"context must have shape (B, Nc, {s.backbone_width}) (expert.backbone_width), got {tuple(context.shape)}"
            )
        b = context.shape[0]
        want = (b, s.visual_frames * s.num_visual_tokens, s.feature_dim)
        if tuple(visual.shape) != want:
            raise ValueError(
                f"visual must be [h_t, h_hat{', extra views' if s.visual_frames > 2 else ''}] concatenated along "
                f"tokens, shape {want} ({s.visual_frames} x expert.num_visual_tokens, expert.feature_dim), "
                f"got {tuple(visual.shape)}"
            )
        if s.state_dim > 0:
            if state is None or tuple(state.shape) != (b, s.state_dim):
                raise ValueError(f"state must have shape ({b}, {s.state_dim}) (expert.state_dim), "
                                 f"got {None if state is None else tuple(state.shape)}")
        elif state is not None:
            raise ValueError("state given but expert.state_dim is 0")
        if context_mask is not None and (context_mask.dtype != torch.bool or tuple(context_mask.shape) != context.shape[:2]):
            raise ValueError(f"context_mask must be a bool tensor of shape {tuple(context.shape[:2])}")

    def prepare_condition(
        self,
        context: torch.Tensor,
        visual: torch.Tensor,
        state: torch.Tensor | None = None,
        context_mask: torch.Tensor | None = None,
    ) -> ConditionCache:
        """Project both streams to keys/values of every cross-attention block (once per chunk)."""
        self._check_condition(context, visual, state, context_mask)
        s = self.spec
        k = s.num_visual_tokens
        dt = self.context_in.weight.dtype
        if s.visual_standardize:
            visual = (visual.float() - self.visual_mean) / self.visual_std
        ctx = self.context_norm(self.context_in(context.to(dt)) + self.stream_embed[0])
        frames = self.frame_embed.repeat_interleave(k, dim=0).unsqueeze(0)  # (1, F K, d)
        vis = (self.visual_in(visual.to(dt)) + self.visual_pos.repeat(1, s.visual_frames, 1) + frames
               + self.stream_embed[1])
        vis = self.visual_norm(vis)
        both = torch.cat([ctx, vis], dim=1)
        both_mask = None
        if context_mask is not None:
            ones = torch.ones(vis.shape[:2], dtype=torch.bool, device=vis.device)
            both_mask = torch.cat([context_mask, ones], dim=1)
        kv, masks = [], []
        cross = [blk for blk in self.blocks if blk.kind == "cross"]
        for j, blk in enumerate(cross):
            stream = s.cross_stream(j)
            memory, mask = {"context": (ctx, context_mask), "visual": (vis, None), "both": (both, both_mask)}[stream]
            kv.append(blk.attn.project_kv(memory))
            masks.append(mask)
        state_token = None if self.state_in is None else self.state_in(state.to(dt)).unsqueeze(1)
        return ConditionCache(kv=kv, masks=masks, state_token=state_token, batch_size=context.shape[0])

    def time_modulations(self, t: torch.Tensor) -> list[torch.Tensor]:
        """AdaLN modulations for times t (N,): per block (N, 6 hidden), then the final (N, 2 hidden)."""
        emb = timestep_embedding(t, self.spec.time_embed_dim).to(self.time_mlp[0].weight.dtype)
        cond = F.silu(self.time_mlp(emb))
        return [blk.modulation(cond) for blk in self.blocks] + [self.final_modulation(cond)]

    # ------------------------------------------------------------------ velocity

    def velocity(
        self,
        x_t: torch.Tensor,
        t: torch.Tensor,
        cache: ConditionCache,
        modulations: list[torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """v_eta(x_t, t | cache): (B, H, d_a). ``modulations`` (from ``time_modulations``) may be
        given precomputed, with rows broadcast over the batch."""
        s = self.spec
        b = x_t.shape[0]
        if tuple(x_t.shape[1:]) != (s.horizon, s.action_dim):
            raise ValueError(f"x_t must have shape (B, {s.horizon}, {s.action_dim}), got {tuple(x_t.shape)}")
        if b != cache.batch_size:
            raise ValueError(f"x_t batch {b} does not match the condition cache batch {cache.batch_size}")
        if modulations is None:
            modulations = self.time_modulations(t)
        modulations = [m.expand(b, -1) for m in modulations]
        x = self.action_in(x_t.to(self.action_in.weight.dtype)) + self.action_pos
        if cache.state_token is not None:
            x = torch.cat([cache.state_token.to(x.dtype), x], dim=1)
        j = 0
        for blk, mod in zip(self.blocks, modulations):
            if blk.kind == "cross":
                x = blk(x, mod, kv=cache.kv[j], mask=cache.masks[j])
                j += 1
            else:
                x = blk(x, mod)
        x = x[:, -s.horizon:]
        shift, scale = modulations[-1].chunk(2, dim=-1)
        return self.action_out(modulate(self.norm_out(x), shift, scale))

    def forward(self, x_t, t, context, visual, state=None, context_mask=None) -> torch.Tensor:
        """The velocity, recomputing the conditioning (training and the naive path)."""
        return self.velocity(x_t, t, self.prepare_condition(context, visual, state, context_mask))

    # ------------------------------------------------------------------ training

    def loss(
        self,
        actions_norm: torch.Tensor,
        action_mask: torch.Tensor,
        context: torch.Tensor,
        visual: torch.Tensor,
        state: torch.Tensor | None = None,
        num_noise_samples: int = 2,
        generator: torch.Generator | None = None,
        context_mask: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
        time: torch.Tensor | None = None,
        dim_weights: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Masked MSE between v_eta and the straight-path target; each batch element gets
        ``num_noise_samples`` independent (noise, time) draws. Mean over valid (step, dim);
        ``dim_weights`` (d_a,) scales each dimension's error (divided by their mean).

        ``noise`` (B n, H, d_a) and ``time`` (B n,), sample-major, may be drawn by the caller
        (the trainer draws them for the global batch, so ranks match one process)."""
        s = self.spec
        b = actions_norm.shape[0]
        if tuple(actions_norm.shape[1:]) != (s.horizon, s.action_dim):
            raise ValueError(f"actions_norm must have shape (B, {s.horizon}, {s.action_dim}), "
                             f"got {tuple(actions_norm.shape)}")
        if action_mask.dtype != torch.bool or tuple(action_mask.shape) != (b, s.horizon):
            raise ValueError(f"action_mask must be a bool tensor of shape ({b}, {s.horizon})")
        if num_noise_samples < 1:
            raise ValueError(f"num_noise_samples must be >= 1, got {num_noise_samples}")
        n = num_noise_samples
        cache = self.prepare_condition(context, visual, state, context_mask).repeat_interleave(n)
        data = actions_norm.float().repeat_interleave(n, dim=0)
        mask = action_mask.repeat_interleave(n, dim=0)
        if noise is None:
            noise = torch.randn(data.shape, generator=generator, device=data.device)
        elif tuple(noise.shape) != tuple(data.shape):
            raise ValueError(f"noise must have shape {tuple(data.shape)} (B * num_noise_samples, H, d_a), "
                             f"got {tuple(noise.shape)}")
        if time is None:
            t = flow.sample_time(b * n, s.noise_at, s.time_sampling, s.time_beta_alpha, s.time_beta_beta,
                                 generator=generator, device=data.device)
        elif tuple(time.shape) != (b * n,):
            raise ValueError(f"time must have shape ({b * n},), got {tuple(time.shape)}")
        else:
            t = time.to(data.device)
        noise = noise.float()
        x_t = flow.interpolate(noise, data, t, s.noise_at)
        target = flow.target_velocity(noise, data, s.noise_at)
        sq = (self.velocity(x_t, t, cache).float() - target).pow(2)
        if dim_weights is not None:
            w = torch.as_tensor(dim_weights, dtype=torch.float32, device=sq.device)
            if tuple(w.shape) != (s.action_dim,):
                raise ValueError(f"dim_weights must have shape ({s.action_dim},), got {tuple(w.shape)}")
            sq = sq * (w / w.mean())
        err = sq.sum(-1)  # (B n, H)
        # mean over each sample's valid steps, then over samples: N ranks then average to
        # exactly the loss of one process on the global batch
        m = mask.float()
        per_sample = (err * m).sum(1) / (m.sum(1).clamp_min(1.0) * s.action_dim)
        return per_sample.mean()

    # ------------------------------------------------------------------ inference

    def _start(self, context: torch.Tensor, noise: torch.Tensor | None, generator: torch.Generator | None,
               steps: int | None) -> tuple[torch.Tensor, torch.Tensor]:
        """The integration grid and the starting point: ``noise`` (drawn if None) at the sampling temperature."""
        s = self.spec
        b = context.shape[0]
        if noise is None:
            noise = torch.randn((b, s.horizon, s.action_dim), generator=generator, device=context.device)
        elif tuple(noise.shape) != (b, s.horizon, s.action_dim):
            raise ValueError(f"noise must have shape ({b}, {s.horizon}, {s.action_dim}), got {tuple(noise.shape)}")
        grid = flow.time_grid(steps or s.num_integration_steps, s.noise_at, device=context.device)
        return grid, (noise.float() * s.sample_temperature if s.sample_temperature != 1.0 else noise.float())

    def sample(
        self,
        context: torch.Tensor,
        visual: torch.Tensor,
        state: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        steps: int | None = None,
        fast: bool = True,
        context_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Integrate from Gaussian noise to a normalised action chunk (B, H, d_a), float32."""
        grid, noise = self._start(context, noise, generator, steps)
        if fast:
            with torch.inference_mode():
                cache = self.prepare_condition(context, visual, state, context_mask)
                mods = self.time_modulations(grid[:-1])  # all integration times at once
                x = flow.euler_integrate(
                    lambda x, t, k: self.velocity(x, t, cache, [m[k : k + 1] for m in mods]), noise, grid
                )
        else:
            with torch.no_grad():
                x = flow.euler_integrate(
                    lambda x, t, k: self(x, t, context, visual, state, context_mask), noise, grid
                )
        return x.clone()  # a normal tensor, usable outside inference mode

    def sample_guided(
        self,
        cond: tuple[torch.Tensor, torch.Tensor],
        uncond: tuple[torch.Tensor, torch.Tensor],
        scale: float,
        state: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        steps: int | None = None,
        fast: bool = True,
    ) -> torch.Tensor:
        """Classifier-free guidance: every Euler step moves along v_u + scale (v_c - v_u), v_c and
        v_u the velocities under the (context, visual) pairs ``cond`` and ``uncond``."""
        (ctx_c, vis_c), (ctx_u, vis_u) = cond, uncond
        grid, noise = self._start(ctx_c, noise, generator, steps)

        def mix(v_c: torch.Tensor, v_u: torch.Tensor) -> torch.Tensor:
            return v_u + scale * (v_c - v_u)

        with torch.inference_mode():
            if fast:
                cache_c = self.prepare_condition(ctx_c, vis_c, state)
                cache_u = self.prepare_condition(ctx_u, vis_u, state)
                mods = self.time_modulations(grid[:-1])
                x = flow.euler_integrate(lambda x, t, k: mix(
                    self.velocity(x, t, cache_c, [m[k : k + 1] for m in mods]),
                    self.velocity(x, t, cache_u, [m[k : k + 1] for m in mods])), noise, grid)
            else:
                x = flow.euler_integrate(lambda x, t, k: mix(self(x, t, ctx_c, vis_c, state),
                                                             self(x, t, ctx_u, vis_u, state)), noise, grid)
        return x.clone()
