"""What every clause shares: the violation, the subject, hypothesis settings, the forward
wrappers that report an adapter's error under the running clause, and the comparisons."""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from typing import Any, Callable

import torch
from hypothesis import HealthCheck, Phase, settings

from wamcore.adapter import BackboneAdapter, BackboneOutput, CanonicalBatch
from wamcore.specs import QueryLayout


class ContractViolation(AssertionError):
    """An adapter broke a clause of the contract."""

    def __init__(self, clause: "Clause", detail: str):
        self.clause = clause
        super().__init__(f"contract clause {clause.number} ({clause.title}) violated: {detail}")


@dataclass(frozen=True)
class Clause:
    number: int
    key: str
    title: str
    check: Callable[["ContractSubject", int], dict[str, Any]]


@dataclass
class ContractSubject:
    """The adapter class under test and a cache of built instances (building is the slow part)."""

    adapter_cls: type[BackboneAdapter]
    seed: int = 0
    _cache: dict[tuple, BackboneAdapter] = field(default_factory=dict)
    _extra: dict[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.adapter_cls.name

    def build(self, hidden_size: int | None = None, core_width: int | None = None, seed: int | None = None,
              fresh: bool = False, layout: QueryLayout | None = None, **overrides: Any) -> BackboneAdapter:
        """The tiny preset (``overrides`` are further spec fields, e.g. ``dtype``)."""
        key = (hidden_size, core_width, self.seed if seed is None else seed, layout, tuple(sorted(overrides.items())))
        if fresh or key not in self._cache:
            spec = self.adapter_cls.tiny_spec(hidden_size=hidden_size, seed=key[2], **overrides)
            adapter = self.adapter_cls(spec, layout=layout, core_width=core_width)
            adapter.eval()
            if fresh:
                return adapter
            self._cache[key] = adapter
        return self._cache[key]

    #: width and seed offset of the tiny checkpoint the reference clauses load
    CHECKPOINT_HIDDEN = 32
    CHECKPOINT_SEED_OFFSET = 3

    def checkpoint(self) -> str:
        """A folder written once by ``save_tiny_checkpoint`` (removed when the process ends)."""
        if "checkpoint" not in self._extra:
            tmp = tempfile.TemporaryDirectory(prefix=f"wamcore-contract-{self.name}-")
            folder = os.path.join(tmp.name, "tiny-checkpoint")
            self.adapter_cls.save_tiny_checkpoint(folder, hidden_size=self.CHECKPOINT_HIDDEN,
                                                  seed=self.seed + self.CHECKPOINT_SEED_OFFSET)
            self._extra["checkpoint"] = (tmp, folder)
        return self._extra["checkpoint"][1]


def _settings(max_examples: int) -> settings:
    return settings(
        max_examples=max_examples,
        deadline=None,
        derandomize=True,
        database=None,
        phases=[Phase.explicit, Phase.generate],
        suppress_health_check=list(HealthCheck),
        print_blob=False,
        report_multiple_bugs=False,
    )


#: the clause being run, so an error raised inside the adapter is reported under its name
_running: list[str] = []
#: hypothesis examples drawn by the clause being run
_drawn: list[int] = [0]


def _drawn_one() -> None:
    _drawn[0] += 1


def _violate(clause_key: str, detail: str) -> ContractViolation:
    return ContractViolation(CLAUSES[clause_key], detail)


def _wrap(exc: BaseException, what: str) -> ContractViolation:
    """An adapter or model error as a violation of the running clause (the cause is kept)."""
    key = _running[-1] if _running else "shapes"
    violation = _violate(key, f"{what} raised {type(exc).__name__}: {exc}")
    violation.__cause__ = exc
    return violation


def _call(what: str, fn: Callable, *args, **kwargs):
    try:
        return fn(*args, **kwargs)
    except ContractViolation:
        raise
    except Exception as exc:
        raise _wrap(exc, what) from exc


def _forward(adapter: BackboneAdapter, batch: CanonicalBatch) -> BackboneOutput:
    try:
        with torch.no_grad():
            return adapter(batch)
    except ContractViolation:
        raise
    except Exception as exc:
        raise _wrap(exc, f"the adapter's forward on a batch of {batch.batch_size} "
                         f"(views {sorted(batch.images)})") from exc


def _scale(x: torch.Tensor) -> float:
    return float(x.float().abs().mean()) + 1e-6


def _max_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    if a.shape != b.shape:
        return float("inf")
    return float((a.float() - b.float()).abs().max()) if a.numel() else 0.0


# --------------------------------------------------------------------------- the caller's batch


@dataclass(frozen=True)
class BatchSnapshot:
    instructions: tuple
    images: dict
    view_mask: dict

    @classmethod
    def of(cls, batch: CanonicalBatch) -> "BatchSnapshot":
        return cls(tuple(batch.instructions), {v: x.clone() for v, x in batch.images.items()},
                   {v: m.clone() for v, m in batch.view_mask.items()})

    def changes(self, batch: CanonicalBatch) -> str | None:
        """What the forward changed in the caller's batch, or None."""
        if tuple(batch.instructions) != self.instructions:
            i = next((k for k, (a, b) in enumerate(zip(batch.instructions, self.instructions)) if a != b),
                     min(len(batch.instructions), len(self.instructions)))
            return f"batch.instructions changed (first at index {i})"
        for name, before, now in (("images", self.images, batch.images), ("view_mask", self.view_mask, batch.view_mask)):
            if sorted(before) != sorted(now):
                return f"batch.{name} keys changed from {sorted(before)} to {sorted(now)}"
            for v, x in before.items():
                y = now[v]
                if y.dtype != x.dtype or y.shape != x.shape or not torch.equal(y, x):
                    return f"batch.{name}[{v!r}] changed in place"
        return None


def _repeatable(adapter: BackboneAdapter, batch: CanonicalBatch, key: str) -> BackboneOutput:
    """Two forwards of the same batch, which must agree exactly before a clause compares
    forwards; otherwise the comparison would blame the wrong thing."""
    snap = BatchSnapshot.of(batch)
    first = _forward(adapter, batch)
    change = snap.changes(batch)
    if change:
        raise _violate(key, f"the forward modified the caller's batch ({change}), so this clause cannot compare "
                       "forwards; an adapter must copy before normalising, converting or filtering (clause 12)")
    second = _forward(adapter, batch)
    for name in ("tokens", "latent_action_states", "flow_states", "attention_mask"):
        a, b = getattr(first, name), getattr(second, name)
        if a.shape != b.shape or not torch.equal(a, b):
            raise _violate(key, f"two forwards of the same batch in eval mode give different {name} (max abs diff "
                           f"{_max_diff(a, b):.3g}), so this clause cannot compare forwards: dropout or other "
                           "randomness active in eval mode, unseeded preprocessing, or state kept between forwards "
                           "(a cache)")
    return first


# --------------------------------------------------------------------------- clause 1


#: the default layout and one that changes both counts and the order
LAYOUTS = (QueryLayout(), QueryLayout(num_latent_action=3, num_flow=5, order="flow_first"))


def _sample_states(out: BackboneOutput, i: int) -> torch.Tensor:
    return torch.cat([out.latent_action_states[i], out.flow_states[i]], dim=0).float()


def _same_seed_same_adapter(a: BackboneAdapter, b: BackboneAdapter, key: str) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    if sorted(sa) != sorted(sb):
        raise _violate(key, "two builds of the same spec have different state-dict keys")
    differ = [k for k in sa if sa[k].shape != sb[k].shape or not torch.equal(sa[k], sb[k])]
    if differ:
        raise _violate(key, f"two builds of the same spec (same seed) differ in {len(differ)} tensor(s), e.g. "
                       f"{differ[0]!r}: the tiny preset's weights are not drawn from spec.seed (seed inside "
                       "torch.random.fork_rng), or something is built from an unordered source")


def _forward_raw(adapter: BackboneAdapter, batch: CanonicalBatch) -> BackboneOutput:
    with torch.no_grad():
        return adapter(batch)


#: clause key -> Clause, filled by the package (one module per family of clauses)
CLAUSES: dict[str, Clause] = {}
