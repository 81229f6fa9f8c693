"""Clauses 3, 8 and 12: batch independence and padding, clear errors on bad input, the
caller's batch left unchanged."""

from __future__ import annotations

import math
from typing import Any

import torch
from hypothesis import given, note
from hypothesis import strategies as st

from wamcore.adapter import BackboneOutput, BatchError, CanonicalBatch
from wamcore.contract.clauses._base import (
    BatchSnapshot,
    ContractSubject,
    _call,
    _drawn_one,
    _forward,
    _forward_raw,
    _repeatable,
    _settings,
    _violate,
)
from wamcore.contract.strategies import BatchRecipe, batch_recipes


def _check_padded_row(full: BackboneOutput, alone: BackboneOutput, i: int, batch_size: int) -> float:
    """Sample ``i`` of a padded batch against the same sample run alone: the reported mask
    and the context tokens at its real positions."""
    # the reported mask is the sample's own real-token pattern, left-aligned like the padding
    n, m = full.attention_mask.shape[1], alone.attention_mask.shape[1]
    own = alone.attention_mask[0]
    if m > n or full.attention_mask[i, : n - m].any() or not torch.equal(full.attention_mask[i, n - m:], own):
        raise _violate("batch_independence", f"attention_mask of sample {i} in its padded batch of "
                       f"{batch_size} is not its own real-token pattern (as when it runs alone, left-"
                       "padded): the returned mask marks padding as real, is built on the wrong side, or "
                       "comes from another row")
    real = own.nonzero().flatten() + (n - m)
    ctx = float((full.tokens[i, real].float() - alone.tokens[0, own.nonzero().flatten()].float()).abs().max())
    tol_ctx = (1e-4 if full.tokens.dtype == torch.float32 else 5e-2) * (1.0 + float(alone.tokens.abs().max()))
    if ctx > tol_ctx:
        raise _violate("batch_independence", f"context tokens of sample {i} at its real positions differ by "
                       f"{ctx:.3g} between its batch of {batch_size} and a batch of one (tolerance "
                       f"{tol_ctx:.3g}): positions or masks that depend on the padding, or image features "
                       "scattered into the wrong row")
    return ctx


def check_batch_independence(subject: ContractSubject, examples: int) -> dict[str, Any]:
    adapter = subject.build()
    worst = [0.0]

    @_settings(examples)
    @given(recipe=batch_recipes(adapter.supported_views, min_batch=2, max_batch=6), data=st.data())
    def prop(recipe: BatchRecipe, data) -> None:
        _drawn_one()
        note(repr(recipe))
        batch = recipe.build()
        full = _repeatable(adapter, batch, "batch_independence")
        i = data.draw(st.integers(0, recipe.batch_size - 1), label="sample")
        # the drawn sample, and the one with the shortest instruction (the most padding)
        j = min(range(recipe.batch_size), key=lambda k: (len(batch.instructions[k].encode()), k))
        for k in dict.fromkeys((j, i)):
            alone = _forward(adapter, batch.select([k]))
            _check_padded_row(full, alone, k, recipe.batch_size)
        for name in ("latent_action_states", "flow_states"):
            a = getattr(full, name)[i].float()
            b = getattr(alone, name)[0].float()
            diff = float((a - b).abs().max())
            worst[0] = max(worst[0], diff)
            rel = 1e-4 if getattr(full, name).dtype == torch.float32 else 5e-2  # half precision rounds per batch shape
            tol = rel * (1.0 + float(b.abs().max()))
            if diff > tol:
                raise _violate("batch_independence", f"{name} of sample {i} differ by {diff:.3g} between its batch "
                               f"of {recipe.batch_size} and a batch of one (tolerance {tol:.3g}): padding on the right, "
                               "an attention mask that lets queries see padding, positions counted from the padded "
                               "start, or statistics taken over the batch")
        # reversing the batch permutes the outputs and changes nothing else
        rev = list(range(recipe.batch_size))[::-1]
        flipped = _forward(adapter, batch.select(rev))
        diff = float((flipped.latent_action_states.flip(0) - full.latent_action_states).abs().max())
        if diff > 1e-4 * (1.0 + float(full.latent_action_states.abs().max())):
            raise _violate("batch_independence", f"reordering the batch changes latent-action states by {diff:.3g}")

    prop()
    worst[0] = max(worst[0], _every_row_of_a_large_batch(adapter))
    leak = _adversarial_padding(adapter)
    return {"batch_independence_max_abs_diff": worst[0], "pad_probe_max_abs_diff": leak}


#: five instructions whose order by length is no involution (sorting by length and
#: applying the sort again instead of its inverse puts other samples in most rows)
_FIVE = ("put the mug in the basket and then close the top drawer", "open", "pick up the black bowl",
         "turn on the stove", "place the bowl on the plate")


def _every_row_of_a_large_batch(adapter) -> float:
    """Every sample of a batch of five (lengths all different, the wrist camera missing in
    some) against the same sample run alone: an adapter that reorders samples from some
    batch size on (sorting by length for packing) must hand every row back to its sample."""
    views = adapter.supported_views
    present = (True, False, True, True, False) if "wrist" in views else None
    sizes = ((40, 48),) + tuple((32, 56) for _ in views[1:])
    batch = BatchRecipe(_FIVE, views, 40, 48, 31, present, sizes if len(views) > 1 else None, "scene").build()
    full = _forward(adapter, batch)
    worst = 0.0
    for k in range(batch.batch_size):
        alone = _forward(adapter, batch.select([k]))
        _check_padded_row(full, alone, k, batch.batch_size)
        for name in ("latent_action_states", "flow_states"):
            a, b = getattr(full, name)[k].float(), getattr(alone, name)[0].float()
            diff = float((a - b).abs().max())
            worst = max(worst, diff)
            tol = (1e-4 if getattr(full, name).dtype == torch.float32 else 5e-2) * (1.0 + float(b.abs().max()))
            if diff > tol:
                raise _violate("batch_independence", f"{name} of sample {k} in a batch of {batch.batch_size} differ "
                               f"by {diff:.3g} from the sample run alone (tolerance {tol:.3g}): rows handed back to "
                               "the wrong samples (a reordering for packing or sorting by length undone with the "
                               "permutation instead of its inverse), or state shared between rows")
    return worst


#: a long instruction (past the token limit: it is truncated there) beside a one-word one
_LONG = " ".join(["pick up the black bowl between the plate and the ketchup and place it on the plate"] * 4)


def _adversarial_padding(adapter) -> float:
    """Padding that leaks shows: rows of very different lengths, and at every padded position
    of the language model's input large random embeddings instead of the pad token's own
    (a pad embedding that happens to be near zero, or a recurrent layer whose memory decays
    fast, would otherwise hide a leak). Real tokens' outputs must not move."""
    # recurrent and linear-attention layers (Mamba, Gated DeltaNet: the ``A_log`` convention)
    # get long memory for the probe, so a leak into their state reaches the real tokens
    slow = [m.A_log for m in adapter.backbone.modules() if isinstance(getattr(m, "A_log", None), torch.Tensor)]
    saved = [a.detach().clone() for a in slow]
    try:
        with torch.no_grad():
            for a in slow:
                a.fill_(math.log(1e-4))
        return _probe_padding(adapter)
    finally:
        with torch.no_grad():
            for a, v in zip(slow, saved):
                a.copy_(v)


def _probe_padding(adapter) -> float:
    from wamcore.contract.clauses.reference import language_model

    views = adapter.supported_views
    sizes = ((48, 64),) + tuple((96, 32) for _ in views[1:])
    worst = 0.0
    for texts in ((_LONG, "open"), ("open", "Stack the bowls.", _LONG)):
        batch = BatchRecipe(texts, views, 48, 64, 21, None, sizes, "scene").build()
        prepared = _call("prepare()", adapter.prepare, batch)
        pad = ~prepared.attention_mask.bool().cpu()
        if not pad.any():
            continue
        base = _forward(adapter, batch)
        _, lm = _call("language_layers()", language_model, adapter)
        gen = torch.Generator().manual_seed(5)

        def noisy(module, args, kwargs):
            emb = kwargs.get("inputs_embeds")
            if emb is None or emb.shape[:2] != pad.shape:
                return None
            scale = 30.0 * (1.0 + float(emb.detach().float().abs().max()))
            junk = (torch.randn(emb.shape, generator=gen) * scale).to(emb.dtype).to(emb.device)
            return args, {**kwargs, "inputs_embeds": torch.where(pad.to(emb.device)[..., None], junk, emb)}

        handle = lm.register_forward_pre_hook(noisy, with_kwargs=True)
        try:
            poked = _forward(adapter, batch)
        finally:
            handle.remove()
        real = ~pad
        for i in range(batch.batch_size):
            r = real[i].nonzero().flatten()
            a, b = base.tokens[i, r].float(), poked.tokens[i, r].float()
            d = float((a - b).abs().max())
            worst = max(worst, d)
            tol = (1e-4 if base.tokens.dtype == torch.float32 else 5e-2) * (1.0 + float(a.abs().max()))
            if d > tol:
                raise _violate("batch_independence", f"padding leaks into real tokens: with large values at the "
                               f"{int(pad[i].sum()) if pad[i].any() else int(pad.sum())} padded positions of the "
                               f"language model's input, sample {i}'s outputs at its real positions move by {d:.3g} "
                               f"(tolerance {tol:.3g}) in a batch of lengths "
                               f"{[int(x) for x in real.sum(-1)]}: an attention mask in a form some layers ignore "
                               "(recurrent and linear-attention layers read only the 2-D padding mask, not a 4-D "
                               "or float one), no mask at all, or padding on the side the model does not expect")
    return worst


def _bad_batches(views: tuple[str, ...]) -> dict[str, tuple[CanonicalBatch, str]]:
    img = torch.zeros(2, 24, 24, 3, dtype=torch.uint8)
    return {
        "empty instruction list": (CanonicalBatch([], {"main": img[:0]}), "instructions"),
        "mismatched batch sizes": (CanonicalBatch(["a", "b", "c"], {"main": img}), "batch size"),
        "wrong image rank": (CanonicalBatch(["a", "b"], {"main": img[:, :, :, 0]}), "shape"),
        "wrong image dtype": (CanonicalBatch(["a", "b"], {"main": img.float()}), "uint8"),
        "missing main view": (CanonicalBatch(["a", "b"], {v: img for v in views if v != "main"} or {"side": img}), "main"),
        "non-string instruction": (CanonicalBatch(["a", 3], {"main": img}), "instructions[1]"),  # type: ignore[list-item]
        "unsupported view name": (CanonicalBatch(["a", "b"], {"main": img, "overhead_left": img}), "overhead_left"),
    }


def check_bad_input(subject: ContractSubject, examples: int) -> dict[str, Any]:
    adapter = subject.build()
    for case, (batch, needle) in _bad_batches(adapter.supported_views).items():
        try:
            _forward_raw(adapter, batch)
        except BatchError as exc:
            if needle.lower() not in str(exc).lower():
                raise _violate("bad_input", f"{case}: error {str(exc)!r} does not name {needle!r}") from exc
            continue
        except Exception as exc:  # an error, but not a clear one
            raise _violate("bad_input", f"{case}: raised {type(exc).__name__}: {exc} instead of a BatchError") from exc
        raise _violate("bad_input", f"{case}: accepted without error (an adapter must not drop or repair what it "
                       "cannot read: the caller would never learn its data is ignored)")
    return {}


def check_caller_batch(subject: ContractSubject, examples: int) -> dict[str, Any]:
    adapter = subject.build()

    @_settings(examples)
    @given(recipe=batch_recipes(adapter.supported_views), train=st.booleans())
    def prop(recipe: BatchRecipe, train: bool) -> None:
        _drawn_one()
        note(f"{recipe!r}, train={train}")
        batch = recipe.build()
        snap = BatchSnapshot.of(batch)
        instructions = batch.instructions
        try:
            adapter.train(train)
            if train:
                _call("the adapter's forward in train mode", adapter, batch)
            else:
                _forward(adapter, batch)
        finally:
            adapter.eval()
        change = snap.changes(batch)
        if change is None and batch.instructions is not instructions:
            change = "batch.instructions was replaced by another list"
        if change:
            raise _violate("caller_batch", f"the forward modified the caller's batch: {change}. Instructions, images "
                           "and masks must be bitwise unchanged (copy before normalising, converting colour, "
                           "filtering views or stripping text)")

    prop()
    return {}
