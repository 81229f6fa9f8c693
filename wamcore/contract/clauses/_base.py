"""What every clause shares: the violation, the subject, hypothesis settings, the forward
wrappers that report an adapter's error under the running clause, and the comparisons."""

from __future__ import annotations

import os
import random
import tempfile
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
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
            adapter = self.construct(spec, layout=layout, core_width=core_width)
            adapter.eval()
            if fresh:
                return adapter
            self._cache[key] = adapter
        return self._cache[key]

    def construct(self, spec: Any, what: str = "building the adapter", **kwargs: Any) -> BackboneAdapter:
        """``adapter_cls(spec, **kwargs)``, every build path (the tiny preset, a folder, the
        hub, ``weights`` random or supplied) checked for what it does to the caller's process:
        the global generators and torch's global settings are what they were before."""
        source = getattr(spec, "model", None)
        where = what if source is None or "backbone.model" in what else f"{what} from backbone.model={source!r}"
        defaults = torch_defaults()
        with DistinctiveRNG():
            before = rng_state()
            adapter = self.adapter_cls(spec, **kwargs)
            changed = rng_changed(before)
        if changed:
            raise _violate(_running[-1] if _running else "no_hidden_state",
                           f"{where} changed {changed}: a build must draw from a local generator or inside "
                           "torch.random.fork_rng (seeding the global generator makes every later draw of the caller "
                           "the same; consuming it shifts them)")
        moved = defaults_changed(defaults)
        if moved:
            restore_defaults(defaults)
            raise _violate(_running[-1] if _running else "no_hidden_state",
                           f"{where} changed torch's global settings ({moved}): set dtypes, threads and modes on the "
                           "model, never process-wide")
        return adapter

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


# --------------------------------------------------------------------------- the caller's process


def rng_state() -> tuple:
    return torch.get_rng_state(), random.getstate(), np.random.get_state()


class DistinctiveRNG:
    """Global generators in a state no plain ``manual_seed(k)`` recreates (so an adapter that
    reseeds is seen), restored afterwards (the check leaves the caller's state alone)."""

    def __enter__(self):
        self.saved = rng_state()
        torch.manual_seed(0x5EED)
        torch.rand(7)
        random.seed(0x5EED)
        random.random()
        np.random.seed(0x5EED)
        np.random.random_sample(7)
        return self

    def __exit__(self, *exc):
        torch.set_rng_state(self.saved[0])
        random.setstate(self.saved[1])
        np.random.set_state(self.saved[2])
        return False


def rng_changed(before: tuple) -> str | None:
    now = rng_state()
    if not torch.equal(before[0], now[0]):
        return "torch's global CPU generator"
    if before[1] != now[1]:
        return "Python's random module"
    if any(not np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(before[2], now[2])):
        return "numpy's global random state"
    return None


def torch_defaults() -> dict[str, Any]:
    return {"default dtype": torch.get_default_dtype(), "grad mode": torch.is_grad_enabled(),
            "threads": torch.get_num_threads(), "deterministic algorithms": torch.are_deterministic_algorithms_enabled(),
            "float32 matmul precision": torch.get_float32_matmul_precision(),
            "anomaly detection": torch.is_anomaly_enabled(), "inference mode": torch.is_inference_mode_enabled()}


def restore_defaults(saved: dict[str, Any]) -> None:
    torch.set_default_dtype(saved["default dtype"])
    torch.set_grad_enabled(saved["grad mode"])
    torch.set_num_threads(saved["threads"])
    torch.use_deterministic_algorithms(saved["deterministic algorithms"])
    torch.set_float32_matmul_precision(saved["float32 matmul precision"])
    torch.set_anomaly_enabled(saved["anomaly detection"])


def defaults_changed(before: dict[str, Any]) -> str | None:
    now = torch_defaults()
    diff = [f"{k} {before[k]} -> {now[k]}" for k in before if now[k] != before[k]]
    return ", ".join(diff) or None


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
