"""Spec of the flow-matching DiT action expert."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, NonNegativeInt, PositiveFloat, PositiveInt, model_validator

from wamcore.specs import StrictModel


class FlowExpertSpec(StrictModel):
    """Sizes default to the paper's expert (hidden 1024, 16 layers, 16 heads, H = 50, 10 steps).

    ``noise_at`` records the flow-time convention: ``t0`` (paper, LaWAM, GR00T) puts the
    Gaussian at tau = 0 and the data at tau = 1; ``t1`` (openpi, LeRobot) the reverse.
    ``time_sampling="beta"`` draws the noise level (distance from the data end) from
    Beta(time_beta_alpha, time_beta_beta); openpi's (1.5, 1.0) favours noisy times.
    ``condition_routing`` says what the cross-attention blocks read: ``alternate`` gives the
    k-th cross-attention block the backbone context for even k and the visual tokens
    [h_t, h_hat] for odd k; ``concat`` gives every one of them both streams, concatenated,
    each with a stream-type embedding.
    """

    action_dim: PositiveInt = 7
    horizon: PositiveInt = 50
    hidden: PositiveInt = 1024
    layers: PositiveInt = 16
    heads: PositiveInt = 16
    mlp_ratio: PositiveFloat = 4.0
    backbone_width: PositiveInt
    feature_dim: PositiveInt = 768
    num_visual_tokens: PositiveInt = 256
    #: in a policy, action.state_dim (derived) or 0: an expert that reads no proprioceptive state
    #: and must take where the arm heads from the images (the world model still reads the state)
    state_dim: NonNegativeInt = 0
    time_embed_dim: PositiveInt = 256
    num_integration_steps: PositiveInt = 10
    #: inference only: the starting noise is scaled by this (1: the trained distribution; 0: a
    #: deterministic chunk from the zero start, no sampling noise between calls)
    sample_temperature: float = Field(default=1.0, ge=0.0, le=1.0)
    #: inference only: temporal ensembling across replans. A new chunk's steps that the
    #: episode's previous chunk also covered become (1 - w) new + w previous (the previous one
    #: itself blended): w = 0 is off, larger w smooths more and reacts later
    chunk_ensemble: float = Field(default=0.0, ge=0.0, lt=1.0)
    #: inference only: language classifier-free guidance, v = v_uncond + s (v_cond - v_uncond),
    #: v_uncond from the same observation with the instruction blanked (1: off, one pass).
    #: Needs a policy trained with loss.instruction_dropout > 0
    guidance_scale: float = Field(default=1.0, ge=0.0, le=20.0)
    #: visual frames the expert reads, K tokens each: [h_t, h_hat] (2), then h_t of each of the
    #: policy's expert_views (derived from the policy config)
    visual_frames: int = Field(default=2, ge=2)
    noise_at: Literal["t0", "t1"] = "t0"
    time_sampling: Literal["uniform", "beta"] = "uniform"
    time_beta_alpha: PositiveFloat = 1.5
    time_beta_beta: PositiveFloat = 1.0
    condition_routing: Literal["alternate", "concat"] = "alternate"
    #: the visual tokens are standardised per token and channel by the training set's
    #: statistics (saved with the weights) before the expert projects them: what is constant
    #: over the data (table, walls) goes to zero and what varies (objects, arm) gets unit scale
    visual_standardize: bool = False
    #: smallest standard deviation a standardised entry is divided by (features are LayerNorm'd,
    #: about unit scale): an entry that never varies is not blown up from rounding noise
    visual_std_floor: PositiveFloat = 0.1

    @model_validator(mode="after")
    def _consistent(self) -> "FlowExpertSpec":
        if self.hidden % self.heads:
            raise ValueError(f"expert.hidden {self.hidden} is not divisible by expert.heads {self.heads}")
        if self.condition_routing == "alternate" and self.num_cross_blocks < 2:
            raise ValueError(
                f"expert.condition_routing='alternate' needs at least 2 cross-attention blocks "
                f"(expert.layers >= 3), got expert.layers={self.layers}"
            )
        return self

    def block_kind(self, i: int) -> Literal["cross", "self"]:
        """Blocks alternate, starting with cross-attention."""
        return "cross" if i % 2 == 0 else "self"

    @property
    def num_cross_blocks(self) -> int:
        return (self.layers + 1) // 2

    def cross_stream(self, cross_index: int) -> Literal["context", "visual", "both"]:
        if self.condition_routing == "concat":
            return "both"
        return "context" if cross_index % 2 == 0 else "visual"
