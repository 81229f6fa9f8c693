"""Clause 19: no hidden state, global random state untouched."""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import torch
from hypothesis import given, note
from hypothesis import strategies as st

from wamcore.adapter import BackboneOutput
from wamcore.contract.clauses._base import (
    ContractSubject,
    _call,
    _drawn_one,
    _forward,
    _repeatable,
    _same_seed_same_adapter,
    _settings,
    _violate,
)
from wamcore.contract.strategies import BatchRecipe, batch_recipes


def _rng_state() -> tuple:
    return torch.get_rng_state(), random.getstate(), np.random.get_state()


class _DistinctiveRNG:
    """Global generators in a state no plain ``manual_seed(k)`` recreates (so an adapter that
    reseeds is seen), restored afterwards (the check leaves the caller's state alone)."""

    def __enter__(self):
        self.saved = _rng_state()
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


def _rng_changed(before: tuple) -> str | None:
    now = _rng_state()
    if not torch.equal(before[0], now[0]):
        return "torch's global CPU generator"
    if before[1] != now[1]:
        return "Python's random module"
    if any(not np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(before[2], now[2])):
        return "numpy's global random state"
    return None


def check_no_hidden_state(subject: ContractSubject, examples: int) -> dict[str, Any]:
    views = subject.adapter_cls.supported_views
    with _DistinctiveRNG():
        before = _rng_state()
        first = _call("building the adapter", subject.build, seed=subject.seed + 11, fresh=True)
        second = _call("building the adapter", subject.build, seed=subject.seed + 11, fresh=True)
        other = _call("building the adapter", subject.build, seed=subject.seed + 12, fresh=True)
        where = _rng_changed(before)
    _same_seed_same_adapter(first, second, "no_hidden_state")
    if where:
        raise _violate("no_hidden_state", f"building the adapter changed {where}: seed with a local generator or "
                       "torch.random.fork_rng, never the global state")

    def same(a: BackboneOutput, b: BackboneOutput) -> bool:
        return all(getattr(a, n).shape == getattr(b, n).shape and torch.equal(getattr(a, n), getattr(b, n))
                   for n in ("tokens", "latent_action_states", "flow_states", "attention_mask"))

    @_settings(examples)
    @given(recipe=batch_recipes(views, max_batch=2), data=st.data())
    def prop(recipe: BatchRecipe, data) -> None:
        _drawn_one()
        note(repr(recipe))
        x = recipe.build()
        other_seed = data.draw(st.integers(0, 2**16).filter(lambda s: s != recipe.image_seed), label="other_seed")
        y = BatchRecipe(recipe.instructions, recipe.views, recipe.height, recipe.width, other_seed,
                        recipe.wrist_present).build()
        with _DistinctiveRNG():
            rng = _rng_state()
            x1 = _repeatable(first, x, "no_hidden_state")
            where = _rng_changed(rng)
        if where:
            raise _violate("no_hidden_state", f"a forward changed {where}: preprocessing or the model draws from the "
                           "global generator (random augmentation in eval, torch.manual_seed inside the adapter)")
        y_after_x = _forward(first, y)
        _forward(other, y)
        y_fresh = _forward(second, y)
        if not same(y_after_x, y_fresh):
            raise _violate("no_hidden_state", "a batch's outputs depend on the batches run before it (same "
                           "instructions, other images give the earlier outputs): a cache keyed by the "
                           "instructions, the shape or the tensor, or state carried between forwards")
        if not same(_forward(first, x), x1):
            raise _violate("no_hidden_state", "running other batches (or another adapter instance) changed a "
                           "batch's outputs: state shared between forwards or between instances (a class-level "
                           "cache, a module-level tokenizer or processor that one instance modifies)")
        # the same tensors, refilled in place, must give the new values' outputs
        x_again = recipe.build()
        _forward(first, x_again)
        for v, t in x_again.images.items():
            t.copy_(y.images[v])
        if not same(_forward(first, x_again), y_fresh):
            raise _violate("no_hidden_state", "refilling the same image tensors with other pixels gives the old "
                           "outputs: a cache keyed by tensor identity (id(), data_ptr())")

    prop()
    return {}
