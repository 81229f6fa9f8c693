"""The policy config: one YAML file, validated by the specs, saved with every checkpoint.

Swapping backbones is one edit: ``backbone.adapter`` (and ``backbone.model``). Widths that
follow from other fields (the expert's backbone width, the mapper's input width, the visual
token shape) are filled in when left out, and an error when given and contradictory.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import Field, PositiveFloat, PositiveInt, ValidationError, model_validator

from wamcore.action.spec import FlowExpertSpec
from wamcore.deprecation import rename_keys, with_implied_fields
from wamcore.errors import ConfigError, describe_parse_error, format_validation_error, invalid_message
from wamcore.specs import SPEC_VERSION, BackboneSpec, FreezeSpec, QueryLayout, SpecError, StrictModel
from wamcore.vision.encoder import VisionEncoderSpec
from wamcore.world.mapper import LatentMapperSpec
from wamcore.world.model import WorldModelSpec


class ActionSpec(StrictModel):
    """The action chunk and its timing. ``chunk_duration_s`` must equal horizon / control rate."""

    action_dim: PositiveInt = 7
    horizon: PositiveInt = 50
    control_rate_hz: PositiveFloat = 20.0
    chunk_duration_s: PositiveFloat = 2.5
    state_dim: int = Field(default=8, ge=0)
    normalization: Literal["mean_std", "quantile", "identity"] = "mean_std"
    action_key: str = "action"
    state_key: str = "observation.state"

    @model_validator(mode="after")
    def _timing(self) -> "ActionSpec":
        expect = self.horizon / self.control_rate_hz
        if abs(expect - self.chunk_duration_s) > 1e-6:
            raise ValueError(
                f"action.chunk_duration_s={self.chunk_duration_s} contradicts action.horizon={self.horizon} at "
                f"action.control_rate_hz={self.control_rate_hz} (expected {expect:g} s)"
            )
        return self


#: old name -> new name of ``loss`` keys; configs and checkpoints saved with the old name load
RENAMED_LOSS_KEYS = {"detach_future_target": "detach_subgoal_conditioning"}


class Stage2LossSpec(StrictModel):
    """L_S2 = L_flow + lambda_p L_subgoal + lambda_d L_distill (paper eq. 7)."""

    lambda_subgoal: float = Field(default=0.1, ge=0)
    lambda_distill: float = Field(default=0.1, ge=0)
    #: the flow expert is conditioned on a detached copy of the predicted subgoal h_hat, so
    #: L_flow does not train the mapper and decoder (only L_subgoal and L_distill do)
    detach_subgoal_conditioning: bool = True
    num_noise_samples: PositiveInt = 2
    #: one weight per action dimension in L_flow (None: all 1). Normalised actions give a
    #: near-constant dimension (a yaw the demonstrator never turns) the same weight as the
    #: translation; these scale each dimension's squared error, divided by their mean
    action_weights: tuple[float, ...] | None = None
    #: the share of training samples whose instruction is blanked (the backbone reads ""), so
    #: the same policy also learns the unconditional velocity that language classifier-free
    #: guidance (expert.guidance_scale) subtracts; 0: never
    instruction_dropout: float = Field(default=0.0, ge=0.0, lt=1.0)

    @model_validator(mode="after")
    def _weights(self) -> "Stage2LossSpec":
        w = self.action_weights
        if w is not None and (any(not (x >= 0) for x in w) or not sum(w) > 0):
            raise ValueError(f"loss.action_weights={list(w)}: expected non-negative weights, not all 0")
        return self

    @model_validator(mode="before")
    @classmethod
    def _renamed(cls, data: Any) -> Any:
        return rename_keys(data, RENAMED_LOSS_KEYS, "loss")


class ObservationSpec(StrictModel):
    """The observation contract: exactly what training fed the policy, fixed from the config
    and the dataset when a run starts, saved in every checkpoint (and export) and checked at
    inference, which must feed the same views at the same size, or fail naming the difference.
    """

    #: view name of the adapter -> dataset camera key; every view is fed, no other
    views: dict[str, str]
    #: (height, width) of each view as fed: data.image_size, else the dataset's stored size
    image_hw: dict[str, tuple[PositiveInt, PositiveInt]]
    #: how stored frames were brought to image_hw ("none": fed at the stored size)
    resize: Literal["none", "bilinear_square"]
    action_key: str
    action_dim: PositiveInt
    #: None when the policy reads no state (action.state_dim = 0)
    state_key: str | None
    state_dim: int = Field(ge=0)
    normalization: Literal["mean_std", "quantile", "identity"]
    #: features whose statistics normalise inputs and outputs (saved in normalization.json)
    normalization_keys: list[str]

    @model_validator(mode="after")
    def _complete(self) -> "ObservationSpec":
        if "main" not in self.views:
            raise ValueError(f"observation.views must hold the 'main' view, got {sorted(self.views)}")
        if set(self.image_hw) != set(self.views):
            raise ValueError(f"observation.image_hw has views {sorted(self.image_hw)}, "
                             f"observation.views has {sorted(self.views)}")
        if (self.state_key is None) != (self.state_dim == 0):
            raise ValueError(f"observation.state_key={self.state_key!r} contradicts "
                             f"observation.state_dim={self.state_dim}")
        return self


class PolicyConfig(StrictModel):
    version: int = SPEC_VERSION
    name: str = "acrosswam"
    core_width: PositiveInt = 1024
    backbone: BackboneSpec
    layout: QueryLayout = QueryLayout()
    vision: VisionEncoderSpec
    world: WorldModelSpec
    mapper: LatentMapperSpec
    expert: FlowExpertSpec
    action: ActionSpec = ActionSpec()
    loss: Stage2LossSpec = Stage2LossSpec()
    freeze: FreezeSpec = FreezeSpec()
    #: the subgoal ablation when false: the expert reads [h_t, 0] instead of [h_t, h_hat] (same
    #: parameters and training otherwise), so no predicted subgoal reaches the actions
    condition_on_subgoal: bool = True
    #: views (besides main) whose h_t the expert reads directly, after [h_t, h_hat]: ("wrist",)
    #: lets the descend-and-grasp decision see the object from the gripper
    expert_views: tuple[str, ...] = ()
    #: view name of the adapter -> dataset camera key
    views: dict[str, str] = Field(
        default_factory=lambda: {"main": "observation.images.image", "wrist": "observation.images.wrist_image"}
    )
    #: filled by training from the config and the dataset (see ObservationSpec); None in a
    #: config that was never trained
    observation: ObservationSpec | None = None

    @model_validator(mode="before")
    @classmethod
    def _derive(cls, data: Any) -> Any:
        """Fill widths that follow from other fields; keep what the user gave for checking."""
        if not isinstance(data, dict):
            return data
        data = dict(data)
        core = data.get("core_width", 1024)
        world, action, expert, mapper = (_as_dict(data.get(k)) for k in ("world", "action", "expert", "mapper"))
        derived_expert = {
            "backbone_width": core,
            "feature_dim": world.get("feature_dim", 768),
            "num_visual_tokens": world.get("num_tokens", 256),
            "action_dim": action.get("action_dim", 7),
            "horizon": action.get("horizon", 50),
            "state_dim": action.get("state_dim", 8),
        }
        derived_expert["visual_frames"] = 2 + len(data.get("expert_views") or ())
        for k, v in derived_expert.items():
            expert.setdefault(k, v)
        mapper.setdefault("core_width", core)
        mapper.setdefault("latent_dim", world.get("latent_dim", 32))
        world.setdefault("state_dim", action.get("state_dim", 8))
        data.update(world=world, expert=expert, mapper=mapper)
        return data

    @model_validator(mode="after")
    def _consistent(self) -> "PolicyConfig":
        checks = [
            ("expert.backbone_width", self.expert.backbone_width, "core_width", self.core_width),
            ("expert.feature_dim", self.expert.feature_dim, "world.feature_dim", self.world.feature_dim),
            ("expert.num_visual_tokens", self.expert.num_visual_tokens, "world.num_tokens", self.world.num_tokens),
            ("expert.action_dim", self.expert.action_dim, "action.action_dim", self.action.action_dim),
            ("expert.horizon", self.expert.horizon, "action.horizon", self.action.horizon),
            ("world.state_dim", self.world.state_dim, "action.state_dim", self.action.state_dim),
            ("mapper.core_width", self.mapper.core_width, "core_width", self.core_width),
            ("mapper.latent_dim", self.mapper.latent_dim, "world.latent_dim", self.world.latent_dim),
            ("expert.visual_frames", self.expert.visual_frames, "2 + len(expert_views)", 2 + len(self.expert_views)),
        ]
        for a, va, b, vb in checks:
            if va != vb:
                raise ValueError(f"{a}={va} contradicts {b}={vb}")
        if self.expert.state_dim not in (0, self.action.state_dim):  # 0: the expert reads no state
            raise ValueError(f"expert.state_dim={self.expert.state_dim} contradicts action.state_dim="
                             f"{self.action.state_dim} (expected {self.action.state_dim}, or 0 for an expert "
                             "that reads no state while the world model still does)")
        w = self.loss.action_weights
        if w is not None and len(w) != self.action.action_dim:
            raise ValueError(f"loss.action_weights has {len(w)} weights, action.action_dim is {self.action.action_dim}")
        if "main" not in self.views:
            raise ValueError(f"views must map the 'main' view to a dataset camera key, got {sorted(self.views)}")
        bad = [v for v in self.expert_views if v == "main" or v not in self.views]
        if bad or len(set(self.expert_views)) != len(self.expert_views):
            raise ValueError(f"expert_views={list(self.expert_views)}: expected distinct views of {sorted(self.views)} "
                             "other than 'main' (the expert always reads main's h_t)")
        if self.expert.guidance_scale != 1.0 and self.loss.instruction_dropout == 0:
            raise ValueError(f"expert.guidance_scale={self.expert.guidance_scale}: language guidance subtracts the "
                             "velocity of a blanked instruction, which this policy never learned "
                             "(loss.instruction_dropout=0); train with loss.instruction_dropout > 0, or keep "
                             "guidance_scale 1")
        if self.observation is not None:
            self._check_observation(self.observation)
        return self

    def _check_observation(self, obs: ObservationSpec) -> None:
        """A contract must describe this config: its views (stage 1 reads only a part of
        them), action and state keys, dims and normalisation."""
        for view, key in obs.views.items():
            if self.views.get(view) != key:
                raise ValueError(f"observation.views[{view!r}]={key!r} contradicts views[{view!r}]="
                                 f"{self.views.get(view)!r}")
        a = self.action
        checks = [("action_key", obs.action_key, a.action_key), ("action_dim", obs.action_dim, a.action_dim),
                  ("state_dim", obs.state_dim, a.state_dim), ("normalization", obs.normalization, a.normalization),
                  ("state_key", obs.state_key, a.state_key if a.state_dim else None)]
        for field, mine, want in checks:
            if mine != want:
                raise ValueError(f"observation.{field}={mine!r} contradicts action.{field}={want!r}")

    # ------------------------------------------------------------------ files

    @classmethod
    def from_dict(cls, data: dict, source: str = "<dict>") -> "PolicyConfig":
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise ConfigError(invalid_message(source, "policy config", exc, cls)) from exc

    def to_json_dict(self) -> dict:
        return self.model_dump(mode="json")


def _as_dict(section: Any) -> dict:
    if isinstance(section, StrictModel):
        return section.model_dump()
    return dict(section or {})


_format_errors = format_validation_error  # the old private name, kept for callers elsewhere


def read_config_file(path: str | Path) -> dict:
    """A YAML or JSON mapping from ``path``, with errors that name the file."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: config file not found")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read the config file: {exc}") from exc
    try:
        data = json.loads(text) if p.suffix == ".json" else yaml.safe_load(text)
    except (yaml.YAMLError, json.JSONDecodeError) as exc:
        kind = "JSON" if p.suffix == ".json" else "YAML"
        raise ConfigError(f"{p}: not valid {kind}: {describe_parse_error(exc)}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def load_policy_config(path: str | Path) -> PolicyConfig:
    data = read_config_file(path)
    if str(data.get("format", "")).startswith("wamcore-"):  # a checkpoint's or export's config.json
        data = with_implied_fields(data)  # fields it lacks read as the run had them, not today's defaults
    if "policy" in data and isinstance(data["policy"], dict):
        data = data["policy"]
    return PolicyConfig.from_dict(data, source=str(path))


def with_supplied_weights(config: PolicyConfig, *, trust_remote_code: bool = False, **backbone: Any) -> PolicyConfig:
    """The config to build a policy whose every tensor a file supplies (a deploy export, a stage-2
    checkpoint): a pretrained backbone or vision encoder is built from its config alone
    (``weights="supplied"``), so no weights are fetched that the file then overwrites. The
    backbone is built with ``trust_remote_code`` off whatever the saved config says (a folder may
    be a downloaded copy or a hub cache snapshot: loading never runs fetched code), on only when
    the caller passes ``trust_remote_code=True`` (the commands' ``--trust-remote-code``).
    ``backbone``: further backbone fields."""
    b, v = config.backbone, config.vision
    b_update = {**({"weights": "supplied"} if b.model is not None and b.weights == "pretrained" else {}),
                "trust_remote_code": bool(trust_remote_code), **backbone}
    v_update = {"weights": "supplied"} if v.model is not None and v.weights == "pretrained" else {}
    data = config.model_dump(mode="json")
    data["backbone"].update(b_update)
    data["vision"].update(v_update)
    return PolicyConfig.from_dict(data, source="with_supplied_weights")


__all__ = ["ActionSpec", "ConfigError", "ObservationSpec", "PolicyConfig", "Stage2LossSpec", "SpecError",
           "load_policy_config", "read_config_file", "with_supplied_weights"]
