"""The world-action policy: adapter -> latent mapper -> world decoder -> flow expert.

Inference reads only the current observation and instruction (``predict``); the
inverse-dynamics teacher, the state-grounding head and the future frame are used by the
training losses alone (``stage2_losses``), which is what the deploy export traces.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from wamcore.action import flow
from wamcore.action.dit import FlowDiTExpert
from wamcore.adapter import MAIN_VIEW, BackboneAdapter, BackboneOutput, CanonicalBatch
from wamcore.plugins import build_adapter
from wamcore.policy.config import PolicyConfig
from wamcore.specs import FreezeSpec, SpecError
from wamcore.vision.encoder import FrozenDINOv3
from wamcore.world.mapper import LatentMapper
from wamcore.world.model import LatentWorldModel

#: groups that never train in stage 2 (frozen encoder, stage-1 teacher and state head)
ALWAYS_FROZEN = ("vision_encoder", "teacher", "state_head")


@dataclass
class Stage2Batch:
    """What one stage-2 step reads. Actions and state are already normalised."""

    obs: CanonicalBatch
    state: torch.Tensor  # (B, state_dim)
    actions: torch.Tensor  # (B, H, d_a)
    action_mask: torch.Tensor  # (B, H) bool
    future_image: torch.Tensor  # (B, H, W, 3) uint8, main view at t + Delta
    future_valid: torch.Tensor  # (B,) bool

    @classmethod
    def from_collated(cls, batch: dict, device: torch.device | str = "cpu") -> "Stage2Batch":
        images = {v: x.to(device) for v, x in batch["images"].items()}
        return cls(
            obs=CanonicalBatch(list(batch["instruction"]), images),
            state=batch["state"].to(device),
            actions=batch["actions"].to(device),
            action_mask=batch["action_mask"].to(device),
            future_image=batch["future_image"].to(device),
            future_valid=batch["future_valid"].to(device),
        )


@dataclass
class ChunkTrace:
    """Intermediate values of one inference pass (for the benchmark and the demo's pictures)."""

    backbone: BackboneOutput
    z_hat: torch.Tensor
    h_t: torch.Tensor
    h_hat: torch.Tensor
    actions: torch.Tensor


def blank_instructions(obs: CanonicalBatch, mask: torch.Tensor | None = None) -> CanonicalBatch:
    """``obs`` with the instructions blanked ("") where ``mask`` is true (everywhere by default):
    the condition classifier-free guidance drops (loss.instruction_dropout, expert.guidance_scale)."""
    keep = [False] * len(obs.instructions) if mask is None else [not bool(m) for m in mask.tolist()]
    return CanonicalBatch([t if k else "" for t, k in zip(obs.instructions, keep)], obs.images, obs.view_mask)


class WorldActionPolicy(nn.Module):
    def __init__(self, config: PolicyConfig, adapter: BackboneAdapter | None = None):
        super().__init__()
        self.config = config
        self.adapter = adapter or build_adapter(config.backbone, config.layout, config.core_width)
        if self.adapter.core_width != config.core_width:
            raise SpecError(f"adapter aligns to {self.adapter.core_width}, config.core_width is {config.core_width}")
        self.encoder = FrozenDINOv3(config.vision)
        if (self.encoder.num_tokens, self.encoder.feature_dim) != (config.world.num_tokens, config.world.feature_dim):
            raise SpecError(
                f"the vision encoder gives {self.encoder.num_tokens} tokens of {self.encoder.feature_dim} "
                f"but world.num_tokens={config.world.num_tokens}, world.feature_dim={config.world.feature_dim}"
            )
        self.world = LatentWorldModel(config.world)
        self.mapper = LatentMapper(config.mapper)
        self.expert = FlowDiTExpert(config.expert)
        #: statistics actions and states are normalised with (set by training or loading)
        self.normalizer = None

    # ------------------------------------------------------------------ groups and freezing

    def parameter_groups(self) -> dict[str, list[str]]:
        groups = {g: [f"adapter.{n}" for n in names] for g, names in self.adapter.parameter_groups().items()}
        groups["vision_encoder"] = [f"encoder.{n}" for n, _ in self.encoder.named_parameters()]
        for g, names in self.world.parameter_groups().items():
            groups[g] = [f"world.{n}" for n in names]
        groups["latent_mapper"] = [f"mapper.{n}" for n, _ in self.mapper.named_parameters()]
        groups["flow_expert"] = [f"expert.{n}" for n, _ in self.expert.named_parameters()]
        return {g: names for g, names in groups.items() if names}

    def apply_freeze(self, freeze: FreezeSpec | None = None) -> dict[str, dict[str, int]]:
        """Set requires_grad from the spec (the config's by default); the encoder and the
        teacher stay frozen. Returns trainable/frozen parameter counts per group."""
        freeze = freeze or self.config.freeze
        groups = self.parameter_groups()
        merged = {**freeze.groups, **{g: "frozen" for g in ALWAYS_FROZEN if g in groups}}
        spec = FreezeSpec(groups=merged, rules=freeze.rules, default=freeze.default)
        trainable = spec.resolve(groups)
        params = dict(self.named_parameters())
        for name, flag in trainable.items():
            params[name].requires_grad_(flag)
        return {
            g: {"trainable": sum(params[n].numel() for n in names if trainable[n]),
                "frozen": sum(params[n].numel() for n in names if not trainable[n])}
            for g, names in groups.items()
        }

    # ------------------------------------------------------------------ inference

    def backbone_pass(self, obs: CanonicalBatch) -> BackboneOutput:
        return self.adapter(obs)

    def subgoal(self, out: BackboneOutput, main_image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """z_hat = M_rho(latent-action states); h_hat = D_omega(h_t, z_hat)."""
        z_hat = self.mapper(out.latent_action_states.float())
        h_t = self.encoder(main_image)
        h_hat = self.world.decoder(h_t, z_hat)
        return z_hat, h_t, h_hat

    def integrate(self, out: BackboneOutput, h_t: torch.Tensor, h_hat: torch.Tensor, state: torch.Tensor | None,
                  noise: torch.Tensor | None = None, generator: torch.Generator | None = None,
                  fast: bool = True, extra: list[torch.Tensor] | None = None) -> torch.Tensor:
        visual = self.expert_visual(h_t, h_hat, extra)
        return self.expert.sample(out.flow_states.float(), visual, self._state(state), noise=noise,
                                  generator=generator, fast=fast)

    @torch.no_grad()
    def integrate_recompute_all(self, obs: CanonicalBatch, state: torch.Tensor | None,
                                noise: torch.Tensor, steps: int | None = None) -> torch.Tensor:
        """Reference for benchmarks: Euler integration where every step re-runs the backbone,
        DINOv3, the mapper, the world decoder and the expert's conditioning, as a policy
        with no prefix cache would. Same actions as ``trace`` (within float tolerance)."""
        spec = self.expert.spec
        grid = flow.time_grid(steps or spec.num_integration_steps, spec.noise_at, device=noise.device)

        def velocity(x, t, k):
            out = self.backbone_pass(obs)
            _, h_t, h_hat = self.subgoal(out, obs.images[MAIN_VIEW])
            visual = self.expert_visual(h_t, h_hat, self.extra_visual(obs))
            return self.expert(x, t, out.flow_states.float(), visual, self._state(state))

        return flow.euler_integrate(velocity, noise.float() * spec.sample_temperature, grid)

    @torch.no_grad()
    def trace(self, obs: CanonicalBatch, state: torch.Tensor | None, noise: torch.Tensor | None = None,
              generator: torch.Generator | None = None, fast: bool = True) -> ChunkTrace:
        out = self.backbone_pass(obs)
        z_hat, h_t, h_hat = self.subgoal(out, obs.images[MAIN_VIEW])
        extra = self.extra_visual(obs)
        scale = self.expert.spec.guidance_scale
        if scale == 1.0:
            actions = self.integrate(out, h_t, h_hat, state, noise, generator, fast, extra)
        else:
            # the unconditional branch is the whole policy with the instruction blanked: its own
            # query states, z_hat and subgoal, the same images and state
            out_u = self.backbone_pass(blank_instructions(obs))
            _, _, h_hat_u = self.subgoal(out_u, obs.images[MAIN_VIEW])
            actions = self.expert.sample_guided(
                (out.flow_states.float(), self.expert_visual(h_t, h_hat, extra)),
                (out_u.flow_states.float(), self.expert_visual(h_t, h_hat_u, extra)),
                scale, self._state(state), noise=noise, generator=generator, fast=fast)
        return ChunkTrace(out, z_hat, h_t, h_hat, actions)

    @torch.no_grad()
    def predict(self, obs: CanonicalBatch, state: torch.Tensor | None, noise: torch.Tensor | None = None,
                generator: torch.Generator | None = None, fast: bool = True) -> torch.Tensor:
        """A normalised action chunk (B, H, d_a) from the current observation and instruction."""
        return self.trace(obs, state, noise, generator, fast).actions

    def extra_visual(self, obs: CanonicalBatch) -> list[torch.Tensor]:
        """h_t of each of ``expert_views`` (the frozen encoder on that view's image)."""
        views = self.config.expert_views
        missing = [v for v in views if v not in obs.images]
        if missing:
            raise ValueError(f"the expert reads the view(s) {missing} (expert_views), the batch has {sorted(obs.images)}")
        with torch.no_grad():
            return [self.encoder(obs.images[v]) for v in views]

    def expert_visual(self, h_t: torch.Tensor, h_hat: torch.Tensor,
                      extra: list[torch.Tensor] | None = None) -> torch.Tensor:
        """The expert's visual tokens: [h_t, h_hat] (or [h_t, 0] in the subgoal ablation), then
        the h_t of each of ``expert_views``."""
        if not self.config.condition_on_subgoal:
            h_hat = torch.zeros_like(h_t)
        extra = list(extra or [])
        if len(extra) != len(self.config.expert_views):
            raise ValueError(f"expert_views={list(self.config.expert_views)} needs {len(self.config.expert_views)} "
                             f"extra h_t, got {len(extra)}")
        return torch.cat([h_t, h_hat, *extra], dim=1)

    def _state(self, state: torch.Tensor | None) -> torch.Tensor | None:
        if self.config.expert.state_dim == 0:
            return None
        if state is None:
            raise ValueError(f"the expert reads a state of {self.config.expert.state_dim} dims (action.state_dim)")
        return state.float()

    # ------------------------------------------------------------------ stage 2 training

    def stage2_losses(self, batch: Stage2Batch, generator: torch.Generator | None = None,
                      noise: torch.Tensor | None = None, time: torch.Tensor | None = None,
                      valid_count: float | torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """L_S2 and its parts. ``noise`` (B n, H, d_a) and ``time`` (B n,) may be given (the
        trainer draws them for the global batch); otherwise they come from ``generator``.

        L_subgoal and L_distill are means over the samples whose future frame is valid
        (``future_valid``); both are 0 when none is. ``valid_count`` is the divisor (the
        trainer passes the global count / world size, so DDP's gradient mean is the global
        batch's); by default the local number of valid samples."""
        cfg = self.config.loss
        out = self.adapter(batch.obs)
        z_hat = self.mapper(out.latent_action_states.float())
        with torch.no_grad():
            h_t = self.encoder(batch.obs.images[MAIN_VIEW])
            h_future = self.encoder(batch.future_image)
            z_star = self.world.teacher(h_t, h_future).mu  # frozen teacher: its mean is the target
        h_hat = self.world.decoder(h_t, z_hat)
        # a clamped future frame (t + Delta past the episode end) is no target for either loss
        valid = batch.future_valid.to(h_hat.device, torch.float32)
        count = valid.sum() if valid_count is None else torch.as_tensor(valid_count, dtype=torch.float32,
                                                                         device=valid.device)
        count = torch.where(count > 0, count, torch.ones_like(count))  # none valid: sums are 0, so losses are 0
        subgoal = ((h_hat - h_future).pow(2).mean(dim=(1, 2)) * valid).sum() / count
        distill = ((z_hat - z_star).pow(2).sum(-1) * valid).sum() / count
        # Detaching keeps the flow loss from shaping the subgoal: only L_subgoal and
        # L_distill train the mapper and decoder through h_hat.
        cond = h_hat.detach() if cfg.detach_subgoal_conditioning else h_hat
        visual = self.expert_visual(h_t, cond, self.extra_visual(batch.obs))
        flow = self.expert.loss(batch.actions, batch.action_mask, out.flow_states.float(), visual,
                                self._state(batch.state), num_noise_samples=cfg.num_noise_samples,
                                generator=generator, noise=noise, time=time,
                                dim_weights=None if cfg.action_weights is None else torch.tensor(cfg.action_weights))
        total = flow + cfg.lambda_subgoal * subgoal + cfg.lambda_distill * distill
        return {"loss": total, "flow": flow, "subgoal": subgoal, "distill": distill}

