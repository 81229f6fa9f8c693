"""The adapter contract, one function per clause.

Each clause draws its inputs with hypothesis and raises :class:`ContractViolation` naming
the clause when the adapter breaks it. The same functions run in the shipped pytest suite
and in the repository's tests against deliberately broken adapters.
"""

from __future__ import annotations

import os
import random
import tempfile
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch
from hypothesis import HealthCheck, Phase, given, note, settings
from hypothesis import strategies as st

from wamcore.adapter import MAIN_VIEW, BackboneAdapter, BackboneOutput, BatchError, CanonicalBatch, torch_dtype
from wamcore.contract.strategies import (
    BatchRecipe,
    ascii_instruction_pairs,
    batch_recipes,
    core_widths,
    hidden_sizes,
    non_square_sizes,
)
from wamcore.specs import BackboneSpec, FreezeSpec, QueryLayout, QuerySlices, SpecError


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


def check_shapes(subject: ContractSubject, examples: int) -> dict[str, Any]:
    views = subject.adapter_cls.supported_views

    @_settings(examples)
    @given(recipe=batch_recipes(views), layout=st.sampled_from(LAYOUTS))
    def prop(recipe: BatchRecipe, layout: QueryLayout) -> None:
        _drawn_one()
        note(f"{recipe!r}, {layout!r}")
        adapter = subject.build(layout=None if layout == QueryLayout() else layout)
        d = adapter.core_width
        dtype = torch_dtype(adapter.spec.dtype)
        batch = recipe.build()
        out = _forward(adapter, batch)
        b = recipe.batch_size
        if out.tokens.ndim != 3 or out.tokens.shape[0] != b or out.tokens.shape[2] != d:
            raise _violate("shapes", f"tokens have shape {tuple(out.tokens.shape)}, expected ({b}, L, {d})")
        seq_len = out.tokens.shape[1]
        if not torch.isfinite(out.tokens.float()).all():
            raise _violate("shapes", "tokens have non-finite values (at padding too they poison every consumer that "
                           "cross-attends the sequence: a masked position still multiplies its value by 0)")
        expected = {
            "latent_action_states": (b, layout.num_latent_action, d),
            "flow_states": (b, layout.num_flow, d),
        }
        for name, shape in expected.items():
            t = getattr(out, name)
            if tuple(t.shape) != shape:
                raise _violate("shapes", f"{name} has shape {tuple(t.shape)}, expected {shape}")
            if t.dtype != dtype:
                raise _violate("shapes", f"{name} has dtype {t.dtype}, spec says {dtype}")
            if not torch.isfinite(t).all():
                raise _violate("shapes", f"{name} has non-finite values")
        if out.attention_mask.dtype != torch.bool or tuple(out.attention_mask.shape) != (b, seq_len):
            raise _violate("shapes", f"attention_mask must be bool ({b}, {seq_len}), got "
                           f"{out.attention_mask.dtype} {tuple(out.attention_mask.shape)}")
        s = out.slices
        if not isinstance(s, QuerySlices):
            raise _violate("shapes", f"slices must be a QuerySlices, got {type(s).__name__}")
        la, fl = s.latent_action, s.flow
        if la.start < fl.stop and fl.start < la.stop:
            raise _violate("shapes", f"latent_action slice [{la.start}, {la.stop}) overlaps flow slice [{fl.start}, {fl.stop})")
        if la.stop > seq_len or fl.stop > seq_len or s.seq_len != seq_len:
            raise _violate("shapes", f"slices {s} do not lie inside the sequence of length {seq_len}")
        if la.length != layout.num_latent_action or fl.length != layout.num_flow:
            raise _violate("shapes", f"slice lengths {la.length}/{fl.length} differ from the layout "
                           f"{layout.num_latent_action}/{layout.num_flow}")
        if not torch.equal(out.tokens[:, la.as_slice()], out.latent_action_states):
            raise _violate("shapes", "latent_action_states are not the tokens at the latent_action slice")
        if not torch.equal(out.tokens[:, fl.as_slice()], out.flow_states):
            raise _violate("shapes", "flow_states are not the tokens at the flow slice")
        if not out.attention_mask[:, la.as_slice()].all() or not out.attention_mask[:, fl.as_slice()].all():
            raise _violate("shapes", "attention_mask is False at a query position")

    prop()
    return {}


# --------------------------------------------------------------------------- clause 2


def check_query_influence(subject: ContractSubject, examples: int) -> dict[str, Any]:
    adapter = subject.build()
    changes: list[float] = []

    @_settings(examples)
    @given(recipe=batch_recipes(adapter.supported_views), other_text=st.sampled_from(
        ["open the top drawer of the cabinet", "把碗放在盘子上", "turn on the stove"]))
    def prop(recipe: BatchRecipe, other_text: str) -> None:
        _drawn_one()
        note(repr(recipe))
        batch = recipe.build()
        base = _repeatable(adapter, batch, "query_influence")
        states = torch.cat([base.latent_action_states, base.flow_states], dim=1).float()
        scale = _scale(states)
        saved = (adapter.latent_action_queries.data.clone(), adapter.flow_queries.data.clone())
        try:
            adapter.latent_action_queries.data.zero_()
            adapter.flow_queries.data.zero_()
            zeroed = _forward(adapter, batch)
        finally:
            adapter.latent_action_queries.data.copy_(saved[0])
            adapter.flow_queries.data.copy_(saved[1])
        zstates = torch.cat([zeroed.latent_action_states, zeroed.flow_states], dim=1).float()
        change = float((states - zstates).abs().mean())
        changes.append(change)
        if change <= 1e-3 * scale:
            raise _violate("query_influence", f"injected query embeddings do not change the query states "
                           f"(mean abs change {change:.3g}, state scale {scale:.3g}): the queries are not at the "
                           "placeholder positions, query_embeddings() is overridden, or inputs_embeds is ignored "
                           "(the model re-embeds input_ids)")
        # the image must matter
        other_images = {v: 255 - x for v, x in batch.images.items()}
        img_out = _forward(adapter, CanonicalBatch(batch.instructions, other_images, batch.view_mask))
        d_img = float((img_out.latent_action_states.float() - base.latent_action_states.float()).abs().mean())
        if d_img <= 1e-4 * scale:
            raise _violate("query_influence", f"query states do not depend on the image (change {d_img:.3g}): an "
                           "image argument the model ignores, image features not scattered at the image tokens, or a "
                           "zero-initialised projection in the tiny preset (re-initialise it from the seed)")
        # the instruction must matter
        texts = [other_text if t != other_text else other_text + " now" for t in batch.instructions]
        txt_out = _forward(adapter, CanonicalBatch(texts, batch.images, batch.view_mask))
        la_b, la_t = base.latent_action_states.float(), txt_out.latent_action_states.float()
        d_txt = float((la_b - la_t).abs().mean())
        if d_txt <= 1e-4 * scale:
            raise _violate("query_influence", f"query states do not depend on the instruction (change {d_txt:.3g}): "
                           "the instruction is left out of the prompt or placed after the queries")

    prop()
    return {"query_state_change_mean_abs": sum(changes) / max(len(changes), 1)}


# --------------------------------------------------------------------------- clause 3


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
    @given(recipe=batch_recipes(adapter.supported_views, min_batch=2, max_batch=3), data=st.data())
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
    return {"batch_independence_max_abs_diff": worst[0]}


# --------------------------------------------------------------------------- clause 4


def check_determinism_and_gradients(subject: ContractSubject, examples: int) -> dict[str, Any]:
    # linear alignment, so the alignment group is frozen and trained too
    adapter = _call("building the adapter", subject.build, fresh=True, core_width=24)
    groups = _call("parameter_groups()", adapter.parameter_groups)
    group_names = sorted(groups)
    recipe = BatchRecipe(("put the bowl on the plate", "ouvre le tiroir"), adapter.supported_views, 32, 40, 7, None)
    batch = recipe.build()
    adapter.eval()
    _repeatable(adapter, batch, "determinism_gradients")

    @_settings(examples)
    @given(frozen=st.lists(st.sampled_from(group_names), unique=True, max_size=len(group_names)))
    def prop(frozen: list[str]) -> None:
        _drawn_one()
        note(f"frozen groups: {frozen}")
        spec = FreezeSpec(groups={g: ("frozen" if g in frozen else "trainable") for g in group_names})
        _call("apply_freeze", adapter.apply_freeze, spec)
        params = dict(adapter.named_parameters())
        for g in group_names:
            if (g in frozen) == any(params[n].requires_grad for n in groups[g]):
                raise _violate("determinism_gradients", f"{'frozen' if g in frozen else 'trainable'} group {g!r} has "
                               f"the wrong requires_grad right after apply_freeze (apply_freeze overridden?)")
        # the trainer's order: freeze, then train(), eval() for validation, train() again
        for step, mode in enumerate((True, False, True)):
            _call(f"{'train' if mode else 'eval'}()", adapter.train, mode)
            for g in group_names:
                want = g not in frozen
                flipped = [n for n in groups[g] if params[n].requires_grad != want]
                if flipped:
                    call = ["train()", "train(); eval()", "train(); eval(); train()"][step]
                    raise _violate("determinism_gradients", f"after apply_freeze and {call}, group {g!r} "
                                   f"({'frozen' if not want else 'trainable'}) has requires_grad={not want} on "
                                   f"{flipped[0]!r}: train()/eval() must not change requires_grad (an override of "
                                   "train(), or a module that re-enables its own parameters)")
        adapter.zero_grad(set_to_none=True)
        try:
            out = adapter(batch)
        except Exception as exc:
            raise _wrap(exc, "the adapter's forward in train mode") from exc
        loss = out.latent_action_states.float().pow(2).mean() + out.flow_states.float().pow(2).mean()
        if loss.requires_grad:
            loss.backward()
        for g in group_names:
            names = groups[g]
            if g in frozen:
                got = [n for n in names if params[n].grad is not None]
                if got:
                    raise _violate("determinism_gradients", f"frozen group {g!r} received gradients, e.g. {got[0]!r}")
                if any(params[n].requires_grad for n in names):
                    raise _violate("determinism_gradients", f"frozen group {g!r} still has requires_grad=True")
            else:
                missing = [n for n in names if params[n].grad is None]
                if missing:
                    raise _violate("determinism_gradients", f"trainable group {g!r}: no gradient reached "
                                   f"{len(missing)} parameter(s), e.g. {missing[0]!r}: a module the forward never "
                                   "uses is in a trainable group, or the graph is cut (detach, no_grad) before it")
                if not any(bool(params[n].grad.abs().sum() > 0) for n in names):
                    raise _violate("determinism_gradients", f"trainable group {g!r}: all gradients are zero")
        for q in ("latent_action_queries", "flow_queries"):
            if "query_embeddings" not in frozen and (params[q].grad is None or not bool(params[q].grad.abs().sum() > 0)):
                raise _violate("determinism_gradients", f"no gradient reaches {q}")

    try:
        prop()
    finally:
        adapter.zero_grad(set_to_none=True)
        adapter.eval()
    return {"groups": group_names}


# --------------------------------------------------------------------------- clause 5


def check_vocabulary_safety(subject: ContractSubject, examples: int) -> dict[str, Any]:
    snapshot: dict[str, torch.Tensor] = {}

    class Probe(subject.adapter_cls):  # type: ignore[misc, valid-type]
        def register_placeholders(self):
            snapshot["rows"] = self.backbone.get_input_embeddings().weight.detach().clone()
            return super().register_placeholders()

    Probe.__name__ = f"VocabularyProbe[{subject.adapter_cls.__name__}]"
    adapter = _call("building the adapter", Probe, subject.adapter_cls.tiny_spec(seed=subject.seed))
    adapter.eval()
    before = snapshot["rows"]
    n = adapter.original_vocab_size()
    if n != before.shape[0]:
        raise _violate("vocabulary_safety", f"original_vocab_size() is {n} but the embedding had {before.shape[0]} rows "
                       "before placeholder registration")
    after = adapter.backbone.get_input_embeddings().weight.detach()
    if after.shape[0] < n or not torch.equal(after[:n], before):
        raise _violate("vocabulary_safety", "original token embedding rows changed during placeholder registration")
    la, fl = adapter.latent_action_token_id, adapter.flow_token_id
    if la == fl:
        raise _violate("vocabulary_safety", f"latent-action and flow placeholders share token id {la}")
    if not (0 <= la < after.shape[0] and 0 <= fl < after.shape[0]):
        raise _violate("vocabulary_safety", f"placeholder ids {la}, {fl} outside the embedding of {after.shape[0]} rows")
    # the placeholder rows are overwritten by the queries, so their values must not matter
    recipe = BatchRecipe(("pick up the ketchup",), ("main",), 32, 32, 3, None)
    batch = recipe.build()
    ref = _repeatable(adapter, batch, "vocabulary_safety")
    emb = adapter.backbone.get_input_embeddings().weight
    saved = emb.data[[la, fl]].clone()
    try:
        emb.data[[la, fl]] = emb.data[[la, fl]] + 3.0
        poked = _forward(adapter, batch)
    finally:
        emb.data[[la, fl]] = saved
    if not torch.allclose(poked.latent_action_states, ref.latent_action_states, atol=1e-6):
        raise _violate("vocabulary_safety", "placeholder embedding rows leak into the query states: the "
                       "queries do not replace the placeholder positions, or the model re-embeds input_ids")
    return {"original_vocab": n, "vocab_after": int(after.shape[0]), "resized": int(after.shape[0]) != n}


# --------------------------------------------------------------------------- clause 6


def _same_seed_same_adapter(a: BackboneAdapter, b: BackboneAdapter, key: str) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    if sorted(sa) != sorted(sb):
        raise _violate(key, "two builds of the same spec have different state-dict keys")
    differ = [k for k in sa if sa[k].shape != sb[k].shape or not torch.equal(sa[k], sb[k])]
    if differ:
        raise _violate(key, f"two builds of the same spec (same seed) differ in {len(differ)} tensor(s), e.g. "
                       f"{differ[0]!r}: the tiny preset's weights are not drawn from spec.seed (seed inside "
                       "torch.random.fork_rng), or something is built from an unordered source")


def check_save_reload(subject: ContractSubject, examples: int) -> dict[str, Any]:
    from safetensors.torch import load_model, save_model

    adapter = subject.build()
    recipe = BatchRecipe(("place the cream cheese in the bowl", "🍅 → basket"), adapter.supported_views, 24, 36, 11,
                         (True, False) if "wrist" in adapter.supported_views else None)
    batch = recipe.build()
    ref = _repeatable(adapter, batch, "save_reload")
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "adapter.safetensors")
        save_model(adapter, path)
        twin = _call("building a second adapter", subject.build, fresh=True)
        _same_seed_same_adapter(adapter, twin, "save_reload")
        del twin
        other = _call("building a second adapter", subject.build, seed=subject.seed + 1000, fresh=True)
        try:
            missing, unexpected = load_model(other, path, strict=True)
        except RuntimeError as exc:
            raise _violate("save_reload", f"state dict does not load strictly into a fresh adapter: {exc}") from exc
        if missing or unexpected:
            raise _violate("save_reload", f"missing keys {missing}, unexpected keys {unexpected}")
        other.eval()
        out = _forward(other, batch)
    for name in ("tokens", "latent_action_states", "flow_states"):
        if not torch.equal(getattr(out, name), getattr(ref, name)):
            diff = float((getattr(out, name).float() - getattr(ref, name).float()).abs().max())
            raise _violate("save_reload", f"{name} differ after save and reload (max abs diff {diff:.3g}): state "
                           "kept outside the state dict (a plain tensor attribute, a buffer with persistent=False), "
                           "or something built from an unseeded or unordered source (tokenizer ids that change "
                           "between builds)")
    return {}


# --------------------------------------------------------------------------- clause 7


def check_alignment(subject: ContractSubject, examples: int) -> dict[str, Any]:
    views = subject.adapter_cls.supported_views

    @_settings(examples)
    @given(hidden=hidden_sizes(), core=core_widths())
    def prop(hidden: int, core: int) -> None:
        _drawn_one()
        adapter = _call("building the adapter", subject.build, hidden_size=hidden, core_width=core)
        if adapter.backbone_hidden_size() != hidden:
            raise _violate("alignment", f"tiny preset asked for hidden size {hidden}, backbone reports "
                           f"{adapter.backbone_hidden_size()} (text_config().hidden_size): the tiny preset ignores "
                           "preset_hidden_size, or text_config() returns another config than the language model's "
                           "(the vision config, or the top-level config)")
        al = adapter.alignment
        if al.backbone_hidden != hidden or al.core_width != core:
            raise _violate("alignment", f"alignment spec {al} does not match backbone {hidden} -> core {core}")
        if (al.projection == "identity") != (hidden == core):
            raise _violate("alignment", f"projection {al.projection!r} for widths {hidden} -> {core}")
        out = _forward(adapter, BatchRecipe(("open the microwave",), views[:1], 20, 20, 1, None).build())
        if out.latent_action_states.shape[-1] != core or out.tokens.shape[-1] != core:
            raise _violate("alignment", f"aligned width {out.latent_action_states.shape[-1]} != core width {core}: "
                           "forward is overridden and skips self.align, or run_backbone returns another width than "
                           "text_config().hidden_size")
        if out.backbone_hidden is not None and out.backbone_hidden.shape[-1] != hidden:
            raise _violate("alignment", f"backbone_hidden width {out.backbone_hidden.shape[-1]} != {hidden}")

    prop()
    return {}


# --------------------------------------------------------------------------- clause 8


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


# --------------------------------------------------------------------------- clause 9


def check_training_smoke(subject: ContractSubject, examples: int) -> dict[str, Any]:
    adapter = _call("building the adapter", subject.build, fresh=True)
    adapter.train()
    recipe = BatchRecipe(("stack the bowls", "put the mug on the plate"), adapter.supported_views, 32, 32, 5, None)
    batch = recipe.build()
    gen = torch.Generator().manual_seed(0)
    d = adapter.core_width
    target = torch.randn(2, adapter.layout.num_queries, d, generator=gen)
    opt = torch.optim.Adam([p for p in adapter.parameters() if p.requires_grad], lr=3e-3)
    losses = []
    for _ in range(6):
        out = _call("the adapter's forward in train mode", adapter, batch)
        states = torch.cat([out.latent_action_states, out.flow_states], dim=1).float()
        if not states.requires_grad:
            adapter.eval()
            raise _violate("training_smoke", "the query states carry no gradient (the graph is cut), so nothing can learn")
        loss = torch.nn.functional.mse_loss(states, target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    adapter.eval()
    if not all(map(lambda v: v == v and abs(v) != float("inf"), losses)):
        raise _violate("training_smoke", f"non-finite loss during training: {losses}")
    if not losses[-1] < 0.9 * losses[0]:
        raise _violate("training_smoke", f"loss did not decrease over {len(losses)} steps: {losses}")
    return {"loss_first": losses[0], "loss_last": losses[-1]}


# --------------------------------------------------------------------------- clause 10


def _sample_states(out: BackboneOutput, i: int) -> torch.Tensor:
    return torch.cat([out.latent_action_states[i], out.flow_states[i]], dim=0).float()


def check_view_masks(subject: ContractSubject, examples: int) -> dict[str, Any]:
    adapter = subject.build()
    optional = [v for v in adapter.supported_views if v != MAIN_VIEW]
    if not optional:
        return {"optional_views": 0}
    moved: list[float] = []

    @_settings(examples)
    @given(recipe=batch_recipes(adapter.supported_views, min_batch=2, max_batch=3), view=st.sampled_from(optional),
           data=st.data())
    def prop(recipe: BatchRecipe, view: str, data) -> None:
        _drawn_one()
        b = recipe.batch_size
        present = tuple(data.draw(st.lists(st.booleans(), min_size=b, max_size=b).filter(lambda p: any(p) and not all(p)),
                                  label="present"))
        views = (MAIN_VIEW, *[v for v in optional if v == view or v in recipe.views])
        masks = tuple(present if v == view else (True,) * b for v in views[1:])
        recipe = BatchRecipe(recipe.instructions, views, recipe.height, recipe.width, recipe.image_seed, None)
        note(f"{recipe!r}, {view} present {present}")
        base_batch = recipe.build()
        base_batch.view_mask = {v: torch.tensor(m) for v, m in zip(views[1:], masks)}
        base = _repeatable(adapter, base_batch, "view_masks")
        scale = _scale(torch.cat([base.latent_action_states, base.flow_states], 1))
        gen = torch.Generator().manual_seed(recipe.image_seed + 1)

        def changed(target_view: str, rows: list[int]) -> CanonicalBatch:
            images = {v: x.clone() for v, x in base_batch.images.items()}
            for r in rows:
                images[target_view][r] = torch.randint(0, 256, images[target_view][r].shape, generator=gen,
                                                       dtype=torch.uint8)
            return CanonicalBatch(list(base_batch.instructions), images, dict(base_batch.view_mask))

        absent = [r for r in range(b) if not present[r]]
        out = _forward(adapter, changed(view, absent))
        for r in range(b):
            d = _max_diff(_sample_states(out, r), _sample_states(base, r))
            if d > 1e-5 * (1.0 + scale):
                raise _violate("view_masks", f"changing only the pixels of the masked-out {view!r} image of "
                               f"sample(s) {absent} changes the query states of sample {r} by {d:.3g}: the adapter "
                               f"reads batch.images[{view!r}] for a sample whose view_mask is False (use "
                               "images_for_sample / batch.present), or batch-level image statistics")
            if out.tokens.shape != base.tokens.shape:
                raise _violate("view_masks", f"changing only masked-out {view!r} pixels changes the sequence length")
        # a masked-out view is left out: the sample reads as if the batch had no such view
        r0 = absent[0]
        alone = base_batch.select([r0])
        without = CanonicalBatch(alone.instructions, {v: x for v, x in alone.images.items() if v != view},
                                 {v: m for v, m in alone.view_mask.items() if v != view})
        ref = _forward(adapter, without)
        d = _max_diff(_sample_states(ref, 0), _sample_states(base, r0))
        if d > 1e-4 * (1.0 + float(_sample_states(ref, 0).abs().max())):
            raise _violate("view_masks", f"sample {r0}, whose {view!r} view is masked out, differs by {d:.3g} from "
                           f"the same sample in a batch without a {view!r} view: a masked view must be left out "
                           "of the prompt, not replaced by a blank image or an empty placeholder")
        r = next(k for k in range(b) if present[k])
        for target in (MAIN_VIEW, view):
            out = _forward(adapter, changed(target, [r]))
            d = float((_sample_states(out, r) - _sample_states(base, r)).abs().mean())
            moved.append(d)
            if d <= 1e-4 * scale:
                raise _violate("view_masks", f"changing only the {target!r} image of sample {r} (present) leaves its "
                               f"query states unchanged (mean abs change {d:.3g}): that view is left out of the "
                               "prompt, or its image tokens get another view's features")

    prop()
    return {"view_change_min": min(moved) if moved else 0.0}


# --------------------------------------------------------------------------- clause 11

#: control-token strings of common chat and image formats; a tokenizer's own special tokens are added
CONTROL_STRINGS = ("<|im_end|>", "<|im_start|>", "<|image_pad|>", "<|vision_start|>", "<|endoftext|>", "<image>",
                   "<start_of_image>", "<end_of_turn>", "</s>", "<s>")


def _special_ids(adapter: BackboneAdapter) -> list[int]:
    ids = {adapter.latent_action_token_id, adapter.flow_token_id}
    tok = getattr(adapter, "tokenizer", None)
    if tok is not None:
        ids |= {int(i) for i in getattr(tok, "all_special_ids", []) if i is not None}
        ids |= {int(i) for i in getattr(tok, "added_tokens_decoder", {})}
    return sorted(ids)


def _control_strings(adapter: BackboneAdapter) -> list[str]:
    found = list(CONTROL_STRINGS) + [adapter.latent_action_token, adapter.flow_token]
    tok = getattr(adapter, "tokenizer", None)
    if tok is not None:
        found += [str(t) for t in getattr(tok, "all_special_tokens", [])]
    return list(dict.fromkeys(found))


def check_instruction(subject: ContractSubject, examples: int) -> dict[str, Any]:
    adapter = subject.build()
    limit = adapter.spec.max_instruction_tokens
    views = (MAIN_VIEW,)

    def one(text: str, target: BackboneAdapter = adapter) -> BackboneOutput:
        return _forward(target, BatchRecipe((text,), views, 32, 40, 5, None).build())

    @_settings(examples)
    @given(pair=ascii_instruction_pairs(max_chars=min(90, limit - 4)))
    def prop(pair: tuple[str, str]) -> None:
        _drawn_one()
        first, second = pair
        note(f"{first!r} / {second!r}")
        a = _repeatable(adapter, BatchRecipe((first,), views, 32, 40, 5, None).build(), "instruction")
        b = one(second)
        d = float((_sample_states(a, 0) - _sample_states(b, 0)).abs().mean())
        if d <= 1e-4 * _scale(_sample_states(a, 0)):
            raise _violate("instruction", f"two instructions of {len(first)} and {len(second)} characters (within "
                           f"max_instruction_tokens={limit}) that differ only in the last word give the same query "
                           f"states (change {d:.3g}): the instruction is truncated below the limit, or its end is cut "
                           "off with the prompt")

    prop()
    # over the limit: the declared behaviour, pinned down
    small = 8
    short = _call("building the adapter", subject.build, max_instruction_tokens=small)
    head = "put the black bowl on the plate and then "
    texts = (head + "open the top drawer", head + "close the oven door")
    mode = getattr(subject.adapter_cls, "instruction_overflow", "truncate")
    if mode == "error":
        try:
            _forward_raw(short, BatchRecipe((texts[0],), views, 32, 40, 5, None).build())
        except BatchError as exc:
            if "max_instruction_tokens" not in str(exc):
                raise _violate("instruction", f"an over-limit instruction raised {exc!r}, which does not name "
                               "max_instruction_tokens") from exc
        except Exception as exc:
            raise _wrap(exc, "an over-limit instruction (instruction_overflow='error')") from exc
        else:
            raise _violate("instruction", f"instruction_overflow='error' but an instruction longer than "
                           f"max_instruction_tokens={small} was accepted")
    elif mode == "truncate":
        a, b = one(texts[0], short), one(texts[1], short)
        d = _max_diff(_sample_states(a, 0), _sample_states(b, 0))
        if d > 1e-5 * (1.0 + _scale(_sample_states(a, 0))):
            raise _violate("instruction", f"with max_instruction_tokens={small}, two instructions sharing their "
                           f"first {len(head)} characters give query states {d:.3g} apart: the adapter declares "
                           "truncation (instruction_overflow='truncate') but does not apply spec.max_instruction_tokens")
        c = one("open", short)
        if _max_diff(_sample_states(c, 0), _sample_states(a, 0)) <= 1e-6:
            raise _violate("instruction", "truncation drops the whole instruction")
    else:
        raise _violate("instruction", f"instruction_overflow={mode!r}; declare 'truncate' or 'error'")
    # control-token strings are text
    specials = _special_ids(adapter)
    # the plain instruction is the same text with the control string left out
    plain = BatchRecipe(("pick  up the bowl",), views, 32, 40, 5, None).build()
    ref_ids = _call("prepare()", adapter.prepare, plain).input_ids[0]
    ref_counts = {i: int((ref_ids == i).sum()) for i in specials}
    strings = _control_strings(adapter)
    for text in strings:
        batch = CanonicalBatch([f"pick {text} up the bowl"], plain.images)
        ids = _call(f"prepare() of an instruction containing {text!r}", adapter.prepare, batch).input_ids[0]
        if ids.shape[0] <= ref_ids.shape[0]:
            raise _violate("instruction", f"an instruction containing {text!r} is no longer than the plain one: the "
                           "control-token string was dropped instead of kept as text")
        for i in specials:
            got = int((ids == i).sum())
            if got != ref_counts[i]:
                raise _violate("instruction", f"an instruction containing {text!r} gives {got} of special token id {i} "
                               f"where a plain instruction gives {ref_counts[i]}: user text is tokenized with special "
                               "tokens recognised (tokenize it with split_special_tokens=True, or escape it)")
        _forward(adapter, batch)
    # where the config says backbone.instruction_overflow: error, an over-limit instruction is refused
    strict = _call("building the adapter", subject.build, max_instruction_tokens=small, instruction_overflow="error")
    try:
        _forward_raw(strict, BatchRecipe((texts[0],), views, 32, 40, 5, None).build())
    except BatchError as exc:
        if "max_instruction_tokens" not in str(exc):
            raise _violate("instruction", f"an over-limit instruction raised {exc!r}, which does not name "
                           "max_instruction_tokens") from exc
    except Exception as exc:
        raise _wrap(exc, "an over-limit instruction (backbone.instruction_overflow='error')") from exc
    else:
        raise _violate("instruction", f"backbone.instruction_overflow='error' but an instruction longer than "
                       f"max_instruction_tokens={small} was accepted (limit instructions with "
                       "BackboneAdapter.limit_instruction)")
    return {"control_strings": len(strings), "overflow": mode}


def _forward_raw(adapter: BackboneAdapter, batch: CanonicalBatch) -> BackboneOutput:
    with torch.no_grad():
        return adapter(batch)


# --------------------------------------------------------------------------- clause 12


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


# --------------------------------------------------------------------------- clause 13


def check_query_parameters(subject: ContractSubject, examples: int) -> dict[str, Any]:
    @_settings(examples)
    @given(layout=st.sampled_from(LAYOUTS + (QueryLayout(num_latent_action=4, num_flow=4),)))
    def prop(layout: QueryLayout) -> None:
        _drawn_one()
        note(repr(layout))
        adapter = _call("building the adapter", subject.build, layout=None if layout == QueryLayout() else layout)
        params = dict(adapter.named_parameters())
        hidden = adapter.backbone_hidden_size()
        shapes = {"latent_action_queries": (layout.num_latent_action, hidden), "flow_queries": (layout.num_flow, hidden)}
        for name, shape in shapes.items():
            if name not in params:
                raise _violate("query_parameters", f"{name!r} is not in named_parameters(): the two query groups "
                               "must be separate nn.Parameters under their own names (one shared parameter, or a "
                               "view of one tensor, is listed once, so the optimiser and freeze spec cannot tell "
                               "them apart)")
            if params[name] is not getattr(adapter, name):
                raise _violate("query_parameters", f"adapter.{name} is not the parameter named {name!r}")
            if tuple(params[name].shape) != shape:
                raise _violate("query_parameters", f"{name} has shape {tuple(params[name].shape)}, expected {shape}")
        la, fl = params["latent_action_queries"], params["flow_queries"]
        if la.untyped_storage().data_ptr() == fl.untyped_storage().data_ptr():
            raise _violate("query_parameters", "latent_action_queries and flow_queries share storage (views of one "
                           "tensor): training one changes the other")
        for moved, other in ((la, fl), (fl, la)):
            keep, saved = other.detach().clone(), moved.detach().clone()
            with torch.no_grad():
                moved.add_(1.0)
            try:
                if not torch.equal(other.detach(), keep):
                    raise _violate("query_parameters", "changing one query group changes the other: the groups "
                                   "are not independent parameters")
            finally:
                with torch.no_grad():
                    moved.copy_(saved)

    prop()
    return {}


# --------------------------------------------------------------------------- clause 14


def check_dtype(subject: ContractSubject, examples: int) -> dict[str, Any]:
    views = subject.adapter_cls.supported_views
    dtype_name = "bfloat16"
    dtype = torch_dtype(dtype_name)
    done = []

    @_settings(examples)
    @given(core=st.sampled_from([None, 24]))
    def prop(core: int | None) -> None:
        _drawn_one()
        adapter = _call(f"building the adapter with dtype={dtype_name}", subject.build, core_width=core,
                        dtype=dtype_name)
        kind = adapter.alignment.projection
        recipe = BatchRecipe(("open the microwave", "put the mug on the plate"), views, 24, 36, 2,
                             (True, False) if "wrist" in views else None)
        out = _forward(adapter, recipe.build())
        for name in ("tokens", "latent_action_states", "flow_states", "backbone_hidden"):
            t = getattr(out, name)
            if t is None:
                continue
            if t.dtype != dtype:
                raise _violate("dtype", f"with spec dtype {dtype_name} at {kind} alignment, {name} is {t.dtype}: "
                               "build_backbone ignores spec.dtype (cast the model: .to(torch_dtype(spec.dtype))), "
                               "or run_backbone / forward casts the output")
            if not torch.isfinite(t.float()).all():
                raise _violate("dtype", f"{name} has non-finite values in {dtype_name}")
        done.append(kind)

    prop()
    return {"alignments": sorted(set(done))}


# --------------------------------------------------------------------------- clause 15


def check_truncation(subject: ContractSubject, examples: int) -> dict[str, Any]:
    full = subject.build()
    total = len(_call("language_layers()", full.language_layers))
    if total < 2:
        raise _violate("truncation", f"the tiny preset has {total} language layer(s); it needs at least 2 so "
                       "truncation can be checked")
    keep = total - 1
    cut = _call(f"building the adapter with num_language_layers={keep}", subject.build, num_language_layers=keep)
    got = len(cut.language_layers())
    if got != keep or int(cut.text_config().num_hidden_layers) != keep:
        raise _violate("truncation", f"num_language_layers={keep}: language_layers() has {got} layers and "
                       f"text_config().num_hidden_layers is {cut.text_config().num_hidden_layers}: language_layers() "
                       "returns a copy rather than the model's own ModuleList, or text_config() is another config")
    n_full = sum(p.numel() for p in full.parameters())
    n_cut = sum(p.numel() for p in cut.parameters())
    if n_cut >= n_full:
        raise _violate("truncation", f"truncated adapter has {n_cut} parameters, the full one {n_full}: the layers "
                       "were removed from a list the model does not run")
    # the core clauses on the truncated backbone
    recipe = BatchRecipe(("stack the bowls", "把碗放在盘子上"), cut.supported_views, 24, 40, 9, None)
    batch = recipe.build()
    a = _repeatable(cut, batch, "truncation")
    ref = _forward(full, batch)
    if _max_diff(a.latent_action_states, ref.latent_action_states) == 0.0:
        raise _violate("truncation", "the truncated backbone gives the same query states as the full one: the "
                       "removed layer never ran, so truncation does not reach the model")
    alone = _forward(cut, batch.select([1]))
    d = _max_diff(a.latent_action_states[1], alone.latent_action_states[0])
    if d > 1e-4 * (1.0 + float(alone.latent_action_states.abs().max())):
        raise _violate("truncation", f"truncated backbone: sample 1's states depend on its batch (differ by {d:.3g})")
    n = cut.layout.num_queries
    if a.tokens.shape[1] < n or a.latent_action_states.shape[-1] != cut.core_width:
        raise _violate("truncation", "truncated backbone: output shapes are wrong")
    return {"layers": f"{total}->{keep}"}


# --------------------------------------------------------------------------- clause 16


def _backbone_state(adapter: BackboneAdapter) -> dict[str, torch.Tensor]:
    return {k: v for k, v in adapter.backbone.state_dict().items() if torch.is_floating_point(v)}


def check_pretrained(subject: ContractSubject, examples: int) -> dict[str, Any]:
    cls = subject.adapter_cls
    seed = subject.seed + 3
    views = cls.supported_views
    batch = BatchRecipe(("place the cream cheese in the bowl", "open"), views, 30, 44, 13,
                        (False, True) if "wrist" in views else None).build()
    with tempfile.TemporaryDirectory() as tmp:
        folder = os.path.join(tmp, "tiny-checkpoint")
        try:
            cls.save_tiny_checkpoint(folder, hidden_size=32, seed=seed)
        except NotImplementedError as exc:
            raise _violate("pretrained", f"{cls.__name__}.save_tiny_checkpoint is not implemented: write the tiny "
                           "preset with the model class's own save_pretrained (plus tokenizer and processor files) "
                           "so the from_pretrained path can be tested") from exc
        except Exception as exc:
            raise _wrap(exc, "save_tiny_checkpoint") from exc
        files = os.listdir(folder) if os.path.isdir(folder) else []
        if "config.json" not in files or not any(f.endswith(".safetensors") for f in files):
            raise _violate("pretrained", f"save_tiny_checkpoint wrote {sorted(files)}: expected config.json and "
                           "safetensors weights (save_pretrained(..., safe_serialization=True))")
        pickled = [f for f in files if f.endswith((".bin", ".pt", ".pth", ".pkl"))]
        if pickled:
            raise _violate("pretrained", f"save_tiny_checkpoint wrote pickle files {pickled}")
        spec = BackboneSpec(adapter=cls.name, model=folder, seed=seed)
        loaded = _call("building the adapter from the saved folder (backbone.model)", cls, spec).eval()
        preset = _call("building the tiny preset", subject.build, hidden_size=32, seed=seed)
        ref = _repeatable(preset, batch, "pretrained")
        out = _forward(loaded, batch)
        for name in ("tokens", "latent_action_states", "flow_states", "attention_mask"):
            d = _max_diff(getattr(out, name), getattr(ref, name))
            if d > 0.0:
                raise _violate("pretrained", f"{name} differ by {d:.3g} between the saved tiny checkpoint loaded "
                               "through backbone.model and the tiny preset with the same seed: the pretrained path "
                               "builds another tokenizer or image processor (its config not read from the folder), "
                               "loads into another class, save_tiny_checkpoint does not save the preset's weights, or "
                               "the tiny weights are not drawn from spec.seed")
        # weights: random builds the folder's architecture with fresh, seeded weights
        rnd_spec = BackboneSpec(adapter=cls.name, model=folder, weights="random", seed=seed + 7)
        try:
            rnd = cls(rnd_spec).eval()
        except NotImplementedError as exc:
            raise _violate("pretrained", "backbone.weights='random' is not implemented: build the architecture from "
                           "the folder's config with weights drawn from spec.seed (benchmarks and parameter "
                           "accounting use it)") from exc
        except Exception as exc:
            raise _wrap(exc, "building the adapter with weights='random'") from exc
        rs, ls = _backbone_state(rnd), _backbone_state(loaded)
        shapes_r = {k: tuple(v.shape) for k, v in rs.items()}
        shapes_l = {k: tuple(v.shape) for k, v in ls.items()}
        if sorted(shapes_r) != sorted(shapes_l) or any(
                shapes_r[k] != shapes_l[k] for k in shapes_r if not k.endswith("embed_tokens.weight")):
            raise _violate("pretrained", "weights='random' builds another architecture than the checkpoint's config")
        if all(torch.equal(rs[k], ls[k]) for k in rs if rs[k].shape == ls[k].shape and rs[k].numel() > 1
               and not bool((ls[k] == ls[k].flatten()[0]).all())):
            raise _violate("pretrained", "weights='random' loaded the checkpoint's weights (the flag is ignored)")
        _forward(rnd, batch)
        again = _call("building the adapter with weights='random' again", cls, rnd_spec)
        if any(not torch.equal(v, _backbone_state(again)[k]) for k, v in rs.items()):
            raise _violate("pretrained", "two weights='random' builds with the same spec.seed differ: draw the "
                           "weights from spec.seed (torch.random.fork_rng + manual_seed)")
        # weights: supplied builds the folder's architecture and loads none of its weights (an
        # export supplies every tensor); with the checkpoint's tensors it is the loaded adapter
        try:
            sup = cls(BackboneSpec(adapter=cls.name, model=folder, weights="supplied", seed=seed + 11)).eval()
        except NotImplementedError as exc:
            raise _violate("pretrained", "backbone.weights='supplied' is not implemented: build the architecture "
                           "from the folder's config, with its tokenizer and processor, and load no weights (an export "
                           "or checkpoint loads every tensor)") from exc
        except Exception as exc:
            raise _wrap(exc, "building the adapter with weights='supplied'") from exc
        full = loaded.state_dict()
        if sorted(sup.state_dict()) != sorted(full) or any(
                tuple(v.shape) != tuple(full[k].shape) for k, v in sup.state_dict().items()):
            raise _violate("pretrained", "weights='supplied' builds another architecture than the checkpoint's config")
        ss = _backbone_state(sup)
        if all(torch.equal(ss[k], ls[k]) for k in ss if ss[k].shape == ls[k].shape and ss[k].numel() > 1
               and not bool((ls[k] == ls[k].flatten()[0]).all())):
            raise _violate("pretrained", "weights='supplied' loaded the checkpoint's weights: build from the config "
                           "alone (the caller supplies every tensor)")
        sup.load_state_dict(full)
        d = max(_max_diff(getattr(_forward(sup, batch), n), getattr(out, n)) for n in ("tokens", "flow_states"))
        if d > 0.0:
            raise _violate("pretrained", f"weights='supplied' with the checkpoint's tensors differs from the loaded "
                           f"adapter by {d:.3g}: it builds another tokenizer or processor than the folder's")
    return {}


# --------------------------------------------------------------------------- clause 17


def _prepared_value(prepared, key: str):
    if key == "input_ids":
        return prepared.input_ids
    if key == "attention_mask":
        return prepared.attention_mask
    return prepared.model_kwargs.get(key)


def _within_limit(adapter: BackboneAdapter, text: str) -> str:
    """``text`` less its last words until the adapter's tokenizer (if it has one) gives at most
    ``max_instruction_tokens`` tokens."""
    tok = getattr(adapter, "tokenizer", None)
    if tok is None:
        return text
    words = text.split(" ")
    count = lambda t: len(tok(t, add_special_tokens=False, split_special_tokens=True)["input_ids"])  # noqa: E731
    while len(words) > 1 and count(" ".join(words)) > adapter.spec.max_instruction_tokens:
        words.pop()
    return " ".join(words)


def check_reference_inputs(subject: ContractSubject, examples: int) -> dict[str, Any]:
    adapter = subject.build()
    probe = BatchRecipe(("open",), (MAIN_VIEW,), 32, 32, 0, None).build()
    if _call("reference_inputs()", adapter.reference_inputs, probe) is None:
        return {"declared": False}
    compared: set[str] = set()

    @_settings(examples)
    @given(recipe=batch_recipes(adapter.supported_views, max_batch=2, words_only=True), size=non_square_sizes())
    def prop(recipe: BatchRecipe, size: tuple[int, int]) -> None:
        _drawn_one()
        # the backbone's processor does not cut instructions: compare within max_instruction_tokens
        texts = tuple(_within_limit(adapter, t) for t in recipe.instructions)
        recipe = BatchRecipe(texts, recipe.views, size[0], size[1], recipe.image_seed, recipe.wrist_present)
        note(repr(recipe))
        batch = recipe.build()
        prepared = _call("prepare()", adapter.prepare, batch)
        ref = _call("reference_inputs()", adapter.reference_inputs, batch)
        for key, want in ref.items():
            if want is None:
                continue
            got = _prepared_value(prepared, key)
            if got is None:
                raise _violate("reference_inputs", f"the backbone's own processor gives {key!r}, which the adapter's "
                               "prepared inputs lack: the model reads it (e.g. token_type_ids for bidirectional "
                               "image attention, image_grid_thw, position ids)")
            got, want = torch.as_tensor(got).cpu(), torch.as_tensor(want).cpu()
            if tuple(got.shape) != tuple(want.shape):
                raise _violate("reference_inputs", f"{key} has shape {tuple(got.shape)} where the backbone's own "
                               f"processor gives {tuple(want.shape)} for {size[0]}x{size[1]} images: image tokens "
                               "counted from a square or transposed grid, resizing that ignores the aspect ratio, "
                               "or another prompt")
            if torch.is_floating_point(want) or torch.is_floating_point(got):
                d = _max_diff(got, want)
                ok = d <= 1e-4 * (1.0 + float(want.float().abs().max()))
            else:
                d, ok = float((got != want).sum()), torch.equal(got.long(), want.long())
            if not ok:
                raise _violate("reference_inputs", f"{key} differs from what the backbone's own processor gives for "
                               f"{size[0]}x{size[1]} images ({'max abs diff' if torch.is_floating_point(want) else 'entries differing'} "
                               f"{d:.3g}): another normalisation (mean/std), channel order, resampling, patch order, "
                               "prompt text, or positions that ignore the image grid or the padding")
            compared.add(key)

    prop()
    return {"declared": True, "compared": ",".join(sorted(compared))}


# --------------------------------------------------------------------------- clause 18


def check_freeze_groups(subject: ContractSubject, examples: int) -> dict[str, Any]:
    adapter = _call("building the adapter", subject.build, fresh=True, core_width=24)
    try:
        groups = adapter.parameter_groups()
    except SpecError as exc:
        raise _violate("freeze_groups", f"{exc}: add the parameter to exactly one pattern of backbone_groups()") from exc
    except Exception as exc:
        raise _wrap(exc, "parameter_groups()") from exc
    names = [n for n, _ in adapter.named_parameters()]
    owner: dict[str, str] = {}
    for g, members in groups.items():
        for n in members:
            if n in owner:
                raise _violate("freeze_groups", f"parameter {n!r} is in both group {owner[n]!r} and {g!r}")
            owner[n] = g
    left = [n for n in names if n not in owner]
    if left:
        raise _violate("freeze_groups", f"{len(left)} parameter(s) are in no freeze group, e.g. {left[0]!r}: a spec "
                       "that freezes every group would leave them trainable")
    ghosts = sorted(set(owner) - set(names))
    if ghosts:
        raise _violate("freeze_groups", f"group members {ghosts[:3]} are not parameters of the adapter")
    _call("apply_freeze", adapter.apply_freeze, FreezeSpec(default="frozen"))
    live = [n for n, p in adapter.named_parameters() if p.requires_grad]
    if live:
        raise _violate("freeze_groups", f"under FreezeSpec(default='frozen') parameter {live[0]!r} still trains")
    return {"groups": len(groups), "parameters": len(names)}


# --------------------------------------------------------------------------- clause 19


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


CLAUSES: dict[str, Clause] = {
    c.key: c
    for c in [
        Clause(1, "shapes", "output shapes, dtypes and query slices", check_shapes),
        Clause(2, "query_influence", "query embeddings, image and instruction change the query states", check_query_influence),
        Clause(3, "batch_independence", "batch independence", check_batch_independence),
        Clause(4, "determinism_gradients", "determinism and freeze-respecting gradients", check_determinism_and_gradients),
        Clause(5, "vocabulary_safety", "vocabulary safety", check_vocabulary_safety),
        Clause(6, "save_reload", "save and reload", check_save_reload),
        Clause(7, "alignment", "hidden-size alignment", check_alignment),
        Clause(8, "bad_input", "clear errors on bad input", check_bad_input),
        Clause(9, "training_smoke", "training loss decreases", check_training_smoke),
        Clause(10, "view_masks", "view masks are honoured and each present view matters", check_view_masks),
        Clause(11, "instruction", "the whole instruction matters, over-limit and control-token text", check_instruction),
        Clause(12, "caller_batch", "the caller's batch is never modified", check_caller_batch),
        Clause(13, "query_parameters", "two independent query-group parameters", check_query_parameters),
        Clause(14, "dtype", "the spec's dtype is honoured", check_dtype),
        Clause(15, "truncation", "num_language_layers truncates the model", check_truncation),
        Clause(16, "pretrained", "the from_pretrained and weights='random' paths", check_pretrained),
        Clause(17, "reference_inputs", "prepared inputs match the backbone's own processor", check_reference_inputs),
        Clause(18, "freeze_groups", "every parameter in exactly one freeze group", check_freeze_groups),
        Clause(19, "no_hidden_state", "no hidden state, global random state untouched", check_no_hidden_state),
    ]
}

#: examples each clause draws by default (forward passes are the cost)
DEFAULT_EXAMPLES = {"shapes": 8, "query_influence": 4, "batch_independence": 6, "determinism_gradients": 4,
                    "vocabulary_safety": 1, "save_reload": 1, "alignment": 4, "bad_input": 1, "training_smoke": 1,
                    "view_masks": 4, "instruction": 3, "caller_batch": 4, "query_parameters": 3, "dtype": 2,
                    "truncation": 1, "pretrained": 1, "reference_inputs": 4, "freeze_groups": 1,
                    "no_hidden_state": 2}


def _find_violation(exc: BaseException, depth: int = 0) -> ContractViolation | None:
    if isinstance(exc, ContractViolation):
        return exc
    if depth > 5:
        return None
    for inner in [*getattr(exc, "exceptions", ()), exc.__cause__, exc.__context__]:
        if inner is not None and (found := _find_violation(inner, depth + 1)) is not None:
            return found
    return None


def run_clause(key: str, subject: ContractSubject, examples: int | None = None) -> dict[str, Any]:
    """Run one clause; every failure, an error inside the adapter included, is a
    ContractViolation naming it. The result includes ``examples``: the inputs drawn."""
    clause = CLAUSES[key]
    _running.append(key)
    _drawn[0] = 0
    try:
        values = clause.check(subject, examples or DEFAULT_EXAMPLES[key])
    except ContractViolation as exc:
        if exc.clause.key != key:  # raised by a helper clause run inside this one
            raise _violate(key, str(exc)) from exc
        raise
    except Exception as exc:
        # hypothesis reports a failure that does not repeat (a stateful adapter) as Flaky,
        # with the violation inside; report the violation itself
        inner = _find_violation(exc)
        if inner is not None:
            raise _violate(key, f"{inner.args[0].split('violated: ', 1)[-1]} (the failure did not repeat when "
                           "the example ran again: the adapter keeps state between forwards)") from exc
        raise _wrap(exc, "the adapter") from exc
    finally:
        _running.pop()
    return {**(values or {}), "examples": max(_drawn[0], 1)}


__all__ = ["CLAUSES", "Clause", "ContractSubject", "ContractViolation", "run_clause"]
