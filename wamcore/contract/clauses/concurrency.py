"""Clause 25: two forwards at once on one adapter (a policy server's threads) each get their
own result."""

from __future__ import annotations

import threading
from typing import Any

import torch

from wamcore.adapter import BackboneAdapter, BackboneOutput, CanonicalBatch
from wamcore.contract.clauses._base import ContractSubject, _call, _forward, _max_diff, _violate
from wamcore.contract.strategies import BatchRecipe

#: how long a thread waits at the gate for the other one (a broken adapter may never arrive)
GATE_TIMEOUT_S = 5.0


class _Gate:
    """Holds each thread at its first arrival until every thread has arrived (or the timeout
    passes), so both have prepared their inputs before either runs the model: state one
    forward keeps on the adapter between prepare and the model is then the other's."""

    def __init__(self, parties: int):
        self.parties = parties
        self.arrived: set[int] = set()
        self.lock = threading.Lock()
        self.all_here = threading.Event()

    def hook(self, module, args):
        me = threading.get_ident()
        with self.lock:
            if me in self.arrived:
                return None
            self.arrived.add(me)
            if len(self.arrived) >= self.parties:
                self.all_here.set()
        self.all_here.wait(GATE_TIMEOUT_S)
        return None


def _gate_modules(adapter: BackboneAdapter) -> list[torch.nn.Module]:
    """The first modules every forward reaches after prepare: the input embedding and the
    language model (whichever comes first holds the thread)."""
    from wamcore.contract.clauses.reference import language_model

    mods = []
    try:
        mods.append(adapter.backbone.get_input_embeddings())
    except Exception:  # a backbone without the transformers accessor
        pass
    try:
        mods.append(language_model(adapter)[1])
    except Exception:
        pass
    return mods


def _same(a: BackboneOutput, b: BackboneOutput) -> str | None:
    for name in ("tokens", "latent_action_states", "flow_states", "attention_mask"):
        x, y = getattr(a, name), getattr(b, name)
        tol = 1e-5 * (1.0 + float(y.float().abs().max())) if y.is_floating_point() else 0.0
        if x.shape != y.shape or _max_diff(x, y) > tol:
            return f"{name} ({'shape ' + str(tuple(x.shape)) if x.shape != y.shape else f'max abs diff {_max_diff(x, y):.3g}'})"
    return None


def find_image_processors(adapter: BackboneAdapter) -> list[Any]:
    """The transformers image processors the adapter can reach (the same walk as the
    tokenizer search of clause 23)."""
    from transformers.image_processing_utils import ImageProcessingMixin

    from wamcore.contract.clauses.instruction import find_objects

    return list(find_objects(adapter, ImageProcessingMixin).values())


class _SlowView:
    """While active, every call of the adapter's image processors whose images include one of
    ``shape`` (height, width) sleeps first: a preprocessing step that is slow for one view,
    as a large main camera is beside a small wrist camera."""

    DELAY_S = 0.1

    def __init__(self, processors: list[Any], shape: tuple[int, int]):
        self.classes = list(dict.fromkeys(type(p) for p in processors))
        self.shape = shape
        self.saved: list[tuple[type, str, Any]] = []

    def _has_shape(self, value: Any) -> bool:
        if isinstance(value, (list, tuple)):
            return any(self._has_shape(v) for v in value)
        shape = getattr(value, "shape", None)
        return shape is not None and len(shape) >= 2 and tuple(shape[:2]) == self.shape

    def __enter__(self):
        import time

        for cls in self.classes:
            for name in ("__call__", "preprocess"):
                original = cls.__dict__.get(name)
                if original is None:
                    continue

                def slowed(this, *args, _original=original, **kwargs):
                    if self._has_shape(list(args) + list(kwargs.values())):
                        time.sleep(self.DELAY_S)
                    return _original(this, *args, **kwargs)

                self.saved.append((cls, name, original))
                setattr(cls, name, slowed)
        return self

    def __exit__(self, *exc):
        for cls, name, original in reversed(self.saved):
            setattr(cls, name, original)
        return False


def _slow_preprocessing(adapter: BackboneAdapter, views: tuple[str, ...]) -> int:
    """``prepare`` gives the same inputs when one view's preprocessing is slow: results taken
    in completion order (a thread pool over the views) would swap the views' slots."""
    processors = find_image_processors(adapter)
    if not processors or len(views) < 2:
        return 0
    sizes = ((48, 64),) + tuple((24 + 8 * k, 40 - 4 * k) for k in range(1, len(views)))
    batch = BatchRecipe(("put the bowl on the plate", "open"), views, 48, 64, 44, None, sizes, "scene").build()
    plain = _call("prepare()", adapter.prepare, batch)
    for view, shape in zip(views, sizes):
        with _SlowView(processors, shape):
            slow = _call("prepare() with one view's preprocessing slowed", adapter.prepare, batch)
        for name, a, b in (("input_ids", slow.input_ids, plain.input_ids),
                           *((k, slow.model_kwargs.get(k), v) for k, v in plain.model_kwargs.items())):
            if isinstance(b, torch.Tensor) and (not isinstance(a, torch.Tensor) or a.shape != b.shape
                                                or not torch.equal(a, b)):
                raise _violate("concurrency", f"with the {view!r} view's image preprocessing slowed by "
                               f"{_SlowView.DELAY_S * 1000:.0f} ms, prepare() gives other {name}: the views' results are "
                               "taken in completion order (a thread pool or as_completed over the views), so a slow "
                               "camera swaps the main and wrist slots; collect them in supported_views order")
    return len(views)


def check_concurrency(subject: ContractSubject, examples: int) -> dict[str, Any]:
    adapter = subject.build()
    views = adapter.supported_views
    wrist = "wrist" in views
    # different sizes, instructions and masks, so one thread's inputs cannot pass for the other's
    batches: list[CanonicalBatch] = [
        BatchRecipe(("put the bowl on the plate", "open"), views, 32, 40, 41,
                    (True, False) if wrist else None, ((32, 40),) + ((40, 24),) * (len(views) - 1), "scene").build(),
        BatchRecipe(("turn on the stove and then open the top drawer",), views, 48, 32, 42, None, None,
                    "noise").build(),
    ]
    slowed = _slow_preprocessing(adapter, views)  # first: it needs one thread only
    alone = [_forward(adapter, b) for b in batches]
    rounds = max(1, examples)
    for r in range(rounds):
        gate = _Gate(len(batches))
        handles = [m.register_forward_pre_hook(gate.hook) for m in _gate_modules(adapter)]
        results: list[Any] = [None] * len(batches)

        def run(i: int) -> None:
            try:
                with torch.no_grad():  # grad mode is per thread
                    results[i] = adapter(batches[i])
            except BaseException as exc:  # reported below, under the clause
                results[i] = exc

        order = range(len(batches)) if r % 2 == 0 else reversed(range(len(batches)))
        threads = [threading.Thread(target=run, args=(i,), name=f"wamcore-contract-{i}") for i in order]
        try:
            for t in threads:
                t.start()
            for t in threads:
                t.join(60)
        finally:
            for h in handles:
                h.remove()
        for i, got in enumerate(results):
            if isinstance(got, BaseException):
                raise _violate("concurrency", f"a forward on a batch of {batches[i].batch_size} running at the same "
                               f"time as another forward on the same adapter raised {type(got).__name__}: {got} "
                               "(state kept on the adapter between prepare and the model: self._prepared, a "
                               "last-batch attribute, a shared buffer)") from got
            if got is None:
                raise _violate("concurrency", "a forward running beside another never finished (a lock held "
                               "across forwards, or a deadlock)")
            diff = _same(got, alone[i])
            if diff:
                raise _violate("concurrency", f"two forwards at once on one adapter: the batch of "
                               f"{batches[i].batch_size} gets other {diff} than when it runs alone: one thread is "
                               "served another's inputs (prepare()'s result, images or the instruction kept on self "
                               "between prepare and the model), as in a policy server answering two clients")
    return {"threads": len(batches), "rounds": rounds, "views_slowed": slowed}
