"""Specs of the policy-world-action boundary (pydantic v2, frozen, unknown keys rejected).

These are data. They are validated once, at the boundary, and saved with every
checkpoint and result, so a run can always be rebuilt from what it wrote.
"""

from __future__ import annotations

import fnmatch
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, PositiveInt, model_validator

from wamcore.errors import WamcoreError

SPEC_VERSION = 1


class StrictModel(BaseModel):
    """Base of every spec: immutable, no unknown keys, no coercion surprises."""

    model_config = ConfigDict(frozen=True, extra="forbid", validate_default=True)


def check_one_source(spec: BaseModel, section: str) -> None:
    """A model spec (``backbone``, ``vision``) names exactly one of ``model`` and ``preset``;
    ``preset_hidden_size`` goes with a preset, ``weights='random'`` with a model."""
    if (spec.model is None) == (spec.preset is None):
        raise ValueError(f"set exactly one of {section}.model (hub id or folder) and {section}.preset")
    if spec.preset_hidden_size is not None and spec.preset is None:
        raise ValueError(f"{section}.preset_hidden_size only applies to a preset")
    if spec.weights != "pretrained" and spec.model is None:
        raise ValueError(f"{section}.weights={spec.weights!r} needs {section}.model (the folder or id whose config "
                         "to build)")


class SpecError(WamcoreError, ValueError):
    """A spec that is well-formed but contradicts itself or the model it describes."""


# --------------------------------------------------------------------------- queries


class QuerySlice(StrictModel):
    """A half-open range [start, stop) of positions in the backbone sequence."""

    start: int = Field(ge=0)
    stop: int = Field(ge=0)

    @model_validator(mode="after")
    def _non_empty(self) -> "QuerySlice":
        if self.stop <= self.start:
            raise ValueError(f"query slice [{self.start}, {self.stop}) is empty")
        return self

    @property
    def length(self) -> int:
        return self.stop - self.start

    def as_slice(self) -> slice:
        return slice(self.start, self.stop)

    def overlaps(self, other: "QuerySlice") -> bool:
        return self.start < other.stop and other.start < self.stop


class QuerySlices(StrictModel):
    """The two slices an adapter returns, checked against the sequence they index."""

    latent_action: QuerySlice
    flow: QuerySlice
    seq_len: PositiveInt

    @model_validator(mode="after")
    def _disjoint_and_inside(self) -> "QuerySlices":
        for name in ("latent_action", "flow"):
            s = getattr(self, name)
            if s.stop > self.seq_len:
                raise ValueError(
                    f"{name} slice [{s.start}, {s.stop}) lies outside the sequence of length {self.seq_len}"
                )
        if self.latent_action.overlaps(self.flow):
            raise ValueError(
                f"latent_action slice [{self.latent_action.start}, {self.latent_action.stop}) overlaps "
                f"flow slice [{self.flow.start}, {self.flow.stop})"
            )
        return self


class QueryLayout(StrictModel):
    """How many learned queries of each group the backbone reads, and where they sit.

    ``suffix`` puts both groups after the prompt (instruction and images), so with left
    padding every sample's queries sit at the same positions and attend, causally, to the
    whole prompt. ``order`` says which group comes first.
    """

    num_latent_action: PositiveInt = 8
    num_flow: PositiveInt = 8
    placement: Literal["suffix"] = "suffix"
    order: Literal["latent_action_first", "flow_first"] = "latent_action_first"

    @property
    def num_queries(self) -> int:
        return self.num_latent_action + self.num_flow

    def slices(self, seq_len: int) -> QuerySlices:
        """The slices of both groups in a sequence of ``seq_len`` positions."""
        if seq_len < self.num_queries:
            raise SpecError(
                f"sequence of length {seq_len} cannot hold {self.num_queries} queries "
                f"({self.num_latent_action} latent-action + {self.num_flow} flow)"
            )
        first_len, second_len = (
            (self.num_latent_action, self.num_flow)
            if self.order == "latent_action_first"
            else (self.num_flow, self.num_latent_action)
        )
        first = QuerySlice(start=seq_len - self.num_queries, stop=seq_len - second_len)
        second = QuerySlice(start=seq_len - second_len, stop=seq_len)
        la, fl = (first, second) if self.order == "latent_action_first" else (second, first)
        assert la.length == self.num_latent_action and fl.length == self.num_flow
        return QuerySlices(latent_action=la, flow=fl, seq_len=seq_len)


# --------------------------------------------------------------------------- alignment


class HiddenAlignment(StrictModel):
    """Backbone width -> core width, and the projection the core builds between them."""

    backbone_hidden: PositiveInt
    core_width: PositiveInt
    projection: Literal["identity", "linear"]

    @model_validator(mode="after")
    def _consistent(self) -> "HiddenAlignment":
        if self.projection == "identity" and self.backbone_hidden != self.core_width:
            raise ValueError(
                f"identity alignment needs equal widths, got backbone hidden size "
                f"{self.backbone_hidden} and core width {self.core_width}"
            )
        return self

    @classmethod
    def resolve(
        cls, backbone_hidden: int, core_width: int, mode: Literal["auto", "identity", "linear"]
    ) -> "HiddenAlignment":
        """``auto`` picks identity for equal widths and a linear projection otherwise."""
        if mode == "auto":
            projection = "identity" if backbone_hidden == core_width else "linear"
        else:
            projection = mode
        try:
            return cls(backbone_hidden=backbone_hidden, core_width=core_width, projection=projection)
        except ValueError as exc:
            raise SpecError(
                f"backbone.alignment={mode!r} cannot align backbone hidden size {backbone_hidden} "
                f"to core width {core_width}; use 'auto' or 'linear'"
            ) from exc


# --------------------------------------------------------------------------- freezing

Mode = Literal["trainable", "frozen"]


class FreezeRule(StrictModel):
    """An extra rule on top of the groups: parameter names matching ``pattern`` (fnmatch)."""

    pattern: str = Field(min_length=1)
    mode: Mode


class FreezeSpec(StrictModel):
    """Which named parameter groups train. Freezing only sets ``requires_grad``.

    It never removes or replaces a module: truncation is ``BackboneSpec.num_language_layers``.
    Groups not named keep ``default``; rules apply after groups, in order.
    """

    groups: dict[str, Mode] = Field(default_factory=dict)
    rules: tuple[FreezeRule, ...] = ()
    default: Mode = "trainable"

    def resolve(self, group_members: dict[str, list[str]]) -> dict[str, bool]:
        """Map each parameter name to ``requires_grad``.

        ``group_members`` maps every group the model declares to its parameter names; every
        parameter must be in exactly one group (the model's duty, checked here).
        """
        unknown = sorted(set(self.groups) - set(group_members))
        if unknown:
            raise SpecError(
                f"freeze.groups names unknown group(s) {unknown}; the model has {sorted(group_members)}"
            )
        empty = sorted(g for g in self.groups if not group_members[g])
        if empty:
            raise SpecError(f"freeze.groups: group(s) {empty} match no parameter")
        owner: dict[str, str] = {}
        for group, names in group_members.items():
            for name in names:
                if name in owner:
                    raise SpecError(f"parameter {name!r} is in both group {owner[name]!r} and {group!r}")
                owner[name] = group
        trainable = {
            name: self.groups.get(group, self.default) == "trainable" for name, group in owner.items()
        }
        for i, rule in enumerate(self.rules):
            hits = [n for n in trainable if fnmatch.fnmatchcase(n, rule.pattern)]
            if not hits:
                raise SpecError(f"freeze.rules[{i}].pattern {rule.pattern!r} matches no parameter")
            for n in hits:
                trainable[n] = rule.mode == "trainable"
        return trainable


# --------------------------------------------------------------------------- backbone

DType = Literal["float32", "bfloat16", "float16"]


class BackboneSpec(StrictModel):
    """Which backbone, from where, and how it is built.

    Exactly one of ``model`` (hub id or local folder, loaded with ``from_pretrained``) and
    ``preset`` (``tiny``: the real classes at test sizes with random weights) is set.
    ``weights="random"`` builds ``model``'s architecture from its config alone, with random
    weights and a byte-level tokenizer (benchmarks and parameter accounting at real sizes).
    ``weights="supplied"`` builds it from its config with its own tokenizer and processor and
    loads no weights: the caller supplies every tensor (a deploy export, a stage-2 checkpoint).
    """

    adapter: str = Field(min_length=1)
    model: str | None = None
    revision: str | None = None
    preset: Literal["tiny"] | None = None
    preset_hidden_size: PositiveInt | None = None
    weights: Literal["pretrained", "random", "supplied"] = "pretrained"
    seed: int = 0
    dtype: DType = "float32"
    attn_implementation: Literal["eager", "sdpa", "flash_attention_2"] = "sdpa"
    trust_remote_code: bool = False
    num_language_layers: PositiveInt | None = None
    alignment: Literal["auto", "identity", "linear"] = "auto"
    image_size: PositiveInt = 64
    max_instruction_tokens: PositiveInt = 96
    #: an instruction longer than max_instruction_tokens: None does what the adapter declares
    #: (``instruction_overflow``: the shipped ones truncate, with a warning), "error" raises
    instruction_overflow: Literal["truncate", "error"] | None = None

    @model_validator(mode="after")
    def _one_source(self) -> "BackboneSpec":
        check_one_source(self, "backbone")
        return self

    @property
    def source(self) -> str:
        return self.model if self.model is not None else f"preset:{self.preset}"
