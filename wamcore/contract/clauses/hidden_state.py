"""Clause 19: no hidden state, global random state untouched."""

from __future__ import annotations

import dataclasses
import gc
import warnings
from typing import Any

import torch
from hypothesis import given, note
from hypothesis import strategies as st

from wamcore.adapter import BackboneAdapter, BackboneOutput, CanonicalBatch
from wamcore.contract.clauses._base import (
    ContractSubject,
    DistinctiveRNG,
    defaults_changed,
    restore_defaults,
    rng_changed,
    rng_state,
    torch_defaults,
    _call,
    _drawn_one,
    _forward,
    _repeatable,
    _same_seed_same_adapter,
    _settings,
    _violate,
)
from wamcore.contract.strategies import BatchRecipe, batch_recipes


# shared with every build path and every clause (_base); the old names stay importable
_rng_state, _DistinctiveRNG, _rng_changed = rng_state, DistinctiveRNG, rng_changed
_torch_defaults, _restore_defaults, _defaults_changed = torch_defaults, restore_defaults, defaults_changed


def _check_global_defaults(subject: ContractSubject) -> None:
    """Building and running adapters (a bfloat16 spec and a short token limit among them)
    leaves torch's global settings alone; two instances with different specs, called in
    turn, each keep their own spec; an earlier output is not changed by the next call."""
    views = subject.adapter_cls.supported_views
    x_recipe = BatchRecipe(("put the bowl on the plate", "Open the drawer."), views, 32, 40, 4, None)
    x = x_recipe.build()
    y = BatchRecipe(("turn on the stove", "把碗放在盘子上"), views, 40, 32, 5, None).build()
    saved = _torch_defaults()
    try:
        a = _call("building the adapter", subject.build, seed=subject.seed + 21, fresh=True)
        where = _defaults_changed(saved)
        if where:
            raise _violate("no_hidden_state", f"building the adapter changed torch's global settings ({where}): "
                           "set dtypes, threads and modes on the model, never process-wide")
        out_a = _forward(a, x)
        kept = {n: getattr(out_a, n).clone() for n in ("tokens", "latent_action_states", "flow_states")}
        _forward(a, dataclasses.replace(x_recipe, image_seed=6).build())  # same shapes, other pixels
        for n, t in kept.items():
            if not torch.equal(getattr(out_a, n), t):
                raise _violate("no_hidden_state", f"an earlier output's {n} changed when the adapter ran on the next "
                               "batch: outputs are views of a buffer the adapter reuses (return fresh tensors)")
        b = _call("building the adapter with dtype=bfloat16", subject.build, seed=subject.seed + 22, fresh=True,
                  dtype="bfloat16", max_instruction_tokens=8)
        out_b = _forward(b, y)
        where = _defaults_changed(saved)
        if where:
            raise _violate("no_hidden_state", f"building or running an adapter with dtype=bfloat16 changed torch's "
                           f"global settings ({where}): cast the model (.to(dtype)); never torch.set_default_dtype")
        if out_b.latent_action_states.dtype != torch.bfloat16:
            raise _violate("no_hidden_state", f"the bfloat16 instance built after a float32 one gives "
                           f"{out_b.latent_action_states.dtype} states: a spec read from shared (class-level) state")
        again = _forward(a, x)
        for n, t in kept.items():
            if not torch.equal(getattr(again, n), t):
                raise _violate("no_hidden_state", f"the float32 instance's {n} changed after a bfloat16 instance with "
                               "another max_instruction_tokens was built and called: state shared between "
                               "instances (a class attribute, a module-level tokenizer or config)")
    finally:
        _restore_defaults(saved)


def check_no_hidden_state(subject: ContractSubject, examples: int) -> dict[str, Any]:
    views = subject.adapter_cls.supported_views
    _check_global_defaults(subject)
    with _DistinctiveRNG():
        before = _rng_state()
        # at a core width other than the backbone's, so the alignment projection is built too
        first = _call("building the adapter", subject.build, seed=subject.seed + 11, core_width=24, fresh=True)
        second = _call("building the adapter", subject.build, seed=subject.seed + 11, core_width=24, fresh=True)
        other = _call("building the adapter", subject.build, seed=subject.seed + 12, core_width=24, fresh=True)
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
        # the same recipe with other pixels (view sizes kept: the refill below copies in place)
        y = dataclasses.replace(recipe, image_seed=other_seed).build()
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
    _near_frames(first, second, views)
    return {}


def _near_frames(first: BackboneAdapter, second: BackboneAdapter, views) -> None:
    """A frame that differs from the previous one only a little (an object moved a few
    pixels, the whole image a couple of grey levels brighter) gets its own outputs, the same
    as on an instance that never saw the previous frame: no cache that reuses the previous
    prepared inputs when "nothing changed"."""
    def same(a: BackboneOutput, b: BackboneOutput) -> bool:
        return all(torch.equal(getattr(a, n), getattr(b, n)) for n in ("tokens", "latent_action_states", "flow_states"))

    base = BatchRecipe(("put the bowl on the plate",), views, 48, 64, 33, None, None, "scene").build()
    moved = {v: x.clone() for v, x in base.images.items()}
    block = moved["main"][:, 20:26, 30:36].clone()
    moved["main"][:, 20:26, 33:39] = block  # a 6x6 object three pixels to the right
    moved["main"][:, 20:26, 30:33] = base.images["main"][:, 28:34, 30:33]
    brighter = {v: (x.int() + 2).clamp(0, 255).to(torch.uint8) for v, x in base.images.items()}
    for what, images in (("an object moved three pixels", moved), ("every pixel two grey levels brighter", brighter)):
        near = CanonicalBatch(list(base.instructions), images)
        _forward(first, base)
        after = _forward(first, near)
        _forward(second, BatchRecipe(("open",), views, 48, 64, 34, None, None, "noise").build())
        fresh = _forward(second, near)
        if not same(after, fresh):
            raise _violate("no_hidden_state", f"a frame that differs from the previous one only a little ({what}) "
                           "gets other outputs right after that frame than on an instance that ran another batch: "
                           "a frame cache reuses the previous prepared inputs when the new frame is close (the policy "
                           "never sees a small motion)")


# --------------------------------------------------------------------------- clause 21


def _hook_count(adapter: BackboneAdapter) -> int:
    from torch.nn.modules import module as nn_module

    n = 0
    for m in adapter.modules():
        for attr in ("_forward_hooks", "_forward_pre_hooks", "_backward_hooks", "_backward_pre_hooks",
                     "_state_dict_hooks", "_load_state_dict_pre_hooks"):
            n += len(getattr(m, attr, None) or ())
    for p in adapter.parameters():
        n += len(getattr(p, "_backward_hooks", None) or ())
    for attr in ("_global_forward_hooks", "_global_forward_pre_hooks", "_global_backward_hooks"):
        n += len(getattr(nn_module, attr, None) or ())
    return n


def _reachable_tensors(adapter: BackboneAdapter) -> tuple[int, int]:
    """Tensors reachable from the adapter's attributes (its parameters and buffers included),
    as (count, bytes): a cache, a list of retained outputs or a growing buffer shows here."""
    seen: set[int] = set()
    count = size = 0
    stack: list[tuple[Any, int]] = [(m.__dict__, 0) for m in adapter.modules()]
    while stack:
        obj, depth = stack.pop()
        if id(obj) in seen or depth > 6:
            continue
        seen.add(id(obj))
        if isinstance(obj, torch.Tensor):
            count += 1
            size += obj.numel() * obj.element_size()
        elif isinstance(obj, dict):
            stack += [(v, depth + 1) for v in obj.values()]
        elif isinstance(obj, (list, tuple, set, frozenset)):
            stack += [(v, depth + 1) for v in obj]
        elif hasattr(obj, "__dict__") and not isinstance(obj, (type, torch.nn.Module)) and depth < 4:
            stack.append((vars(obj), depth + 1))
    return count, size


def _live_tensors() -> tuple[int, int]:
    gc.collect()
    with warnings.catch_warnings():  # isinstance on some objects (torch.distributed.reduce_op) warns
        warnings.simplefilter("ignore")
        ts = [o for o in gc.get_objects() if isinstance(o, torch.Tensor)]
    return len(ts), sum(t.numel() * t.element_size() for t in ts if not t.is_meta)


def _resources(adapter: BackboneAdapter) -> dict[str, tuple]:
    return {"hooks": (_hook_count(adapter),), "tensors reachable from the adapter": _reachable_tensors(adapter),
            "live tensors in the process": _live_tensors()}


def _grown(before: dict[str, tuple], after: dict[str, tuple]) -> str | None:
    for what, was in before.items():
        now = after[what]
        if any(b > a for a, b in zip(was, now)):
            return f"{what}: {was} -> {now}" if len(was) > 1 else f"{what}: {was[0]} -> {now[0]}"
    return None


def check_resources(subject: ContractSubject, examples: int) -> dict[str, Any]:
    adapter = _call("building the adapter", subject.build, fresh=True)
    views = adapter.supported_views
    texts = ("pick up the bowl", "Open the top drawer.", "把碗放在盘子上", "turn on the stove", "put the mug\nin the basket")
    calls = max(3, examples)

    def batch(k: int) -> CanonicalBatch:
        return BatchRecipe((texts[k % len(texts)], texts[(k + 2) % len(texts)]), views, 32 + 8 * (k % 2), 40, k,
                           None).build()

    opt = torch.optim.SGD([p for p in adapter.parameters() if p.requires_grad], lr=1e-3)

    def step(k: int) -> None:
        adapter.train()
        try:
            out = _call("the adapter's forward in train mode", adapter, batch(k))
            loss = out.latent_action_states.float().pow(2).mean() + out.flow_states.float().pow(2).mean()
            opt.zero_grad(set_to_none=False)
            loss.backward()
            opt.step()
        finally:
            adapter.eval()

    for k in range(2):  # warm-up: lazily built processors, first-call caches, gradient buffers
        _forward(adapter, batch(k))
        step(k)
    before = _resources(adapter)
    for k in range(2, 2 + calls):
        _forward(adapter, batch(k))
        step(k)
    grew = _grown(before, _resources(adapter))
    if grew:
        raise _violate("resources", f"over {calls} more eval forwards and training steps {grew}: something is kept "
                       "per call (a hook registered in forward, a cache keyed by the input, retained outputs, "
                       "losses or prepared inputs)")
    return {"calls": calls, "hooks": before["hooks"][0], "adapter_tensors": before["tensors reachable from the adapter"][0]}
