"""The adapter contract, one function per clause.

Each clause draws its inputs with hypothesis and raises :class:`ContractViolation` naming
the clause when the adapter breaks it. The same functions run in the shipped pytest suite
and in the repository's tests against deliberately broken adapters.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from typing import Any, Callable

import torch
from hypothesis import HealthCheck, Phase, given, note, settings
from hypothesis import strategies as st

from wamcore.adapter import BackboneAdapter, BackboneOutput, BatchError, CanonicalBatch, torch_dtype
from wamcore.contract.strategies import BatchRecipe, batch_recipes, core_widths, hidden_sizes
from wamcore.specs import FreezeSpec, QueryLayout, QuerySlices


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
              fresh: bool = False, layout: QueryLayout | None = None) -> BackboneAdapter:
        key = (hidden_size, core_width, self.seed if seed is None else seed, layout)
        if fresh or key not in self._cache:
            spec = self.adapter_cls.tiny_spec(hidden_size=hidden_size, seed=key[2])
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
    )


def _forward(adapter: BackboneAdapter, batch: CanonicalBatch) -> BackboneOutput:
    with torch.no_grad():
        return adapter(batch)


def _scale(x: torch.Tensor) -> float:
    return float(x.float().abs().mean()) + 1e-6


def _violate(clause_key: str, detail: str) -> ContractViolation:
    return ContractViolation(CLAUSES[clause_key], detail)


# --------------------------------------------------------------------------- clause 1


#: the default layout and one that changes both counts and the order
LAYOUTS = (QueryLayout(), QueryLayout(num_latent_action=3, num_flow=5, order="flow_first"))


def check_shapes(subject: ContractSubject, examples: int) -> dict[str, Any]:
    views = subject.adapter_cls.supported_views

    @_settings(examples)
    @given(recipe=batch_recipes(views), layout=st.sampled_from(LAYOUTS))
    def prop(recipe: BatchRecipe, layout: QueryLayout) -> None:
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
        note(repr(recipe))
        batch = recipe.build()
        base = _forward(adapter, batch)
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
                           f"(mean abs change {change:.3g}, state scale {scale:.3g})")
        # the image must matter
        other_images = {v: 255 - x for v, x in batch.images.items()}
        img_out = _forward(adapter, CanonicalBatch(batch.instructions, other_images, batch.view_mask))
        d_img = float((img_out.latent_action_states.float() - base.latent_action_states.float()).abs().mean())
        if d_img <= 1e-4 * scale:
            raise _violate("query_influence", f"query states do not depend on the image (change {d_img:.3g})")
        # the instruction must matter
        texts = [other_text if t != other_text else other_text + " now" for t in batch.instructions]
        txt_out = _forward(adapter, CanonicalBatch(texts, batch.images, batch.view_mask))
        la_b, la_t = base.latent_action_states.float(), txt_out.latent_action_states.float()
        d_txt = float((la_b - la_t).abs().mean())
        if d_txt <= 1e-4 * scale:
            raise _violate("query_influence", f"query states do not depend on the instruction (change {d_txt:.3g})")

    prop()
    return {"query_state_change_mean_abs": sum(changes) / max(len(changes), 1)}


# --------------------------------------------------------------------------- clause 3


def check_batch_independence(subject: ContractSubject, examples: int) -> dict[str, Any]:
    adapter = subject.build()
    worst = [0.0]

    @_settings(examples)
    @given(recipe=batch_recipes(adapter.supported_views, min_batch=2, max_batch=3), data=st.data())
    def prop(recipe: BatchRecipe, data) -> None:
        note(repr(recipe))
        batch = recipe.build()
        full = _forward(adapter, batch)
        i = data.draw(st.integers(0, recipe.batch_size - 1), label="sample")
        alone = _forward(adapter, batch.select([i]))
        for name in ("latent_action_states", "flow_states"):
            a = getattr(full, name)[i].float()
            b = getattr(alone, name)[0].float()
            diff = float((a - b).abs().max())
            worst[0] = max(worst[0], diff)
            rel = 1e-4 if getattr(full, name).dtype == torch.float32 else 5e-2  # half precision rounds per batch shape
            tol = rel * (1.0 + float(b.abs().max()))
            if diff > tol:
                raise _violate("batch_independence", f"{name} of sample {i} differ by {diff:.3g} between its batch "
                               f"of {recipe.batch_size} and a batch of one (tolerance {tol:.3g})")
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
    adapter = subject.build(fresh=True)
    groups = adapter.parameter_groups()
    group_names = sorted(groups)
    recipe = BatchRecipe(("put the bowl on the plate", "ouvre le tiroir"), adapter.supported_views, 32, 40, 7, None)
    batch = recipe.build()
    adapter.eval()
    a, b = _forward(adapter, batch), _forward(adapter, batch)
    if not torch.equal(a.latent_action_states, b.latent_action_states) or not torch.equal(a.flow_states, b.flow_states):
        raise _violate("determinism_gradients", "two forwards of the same batch in eval mode differ")

    @_settings(examples)
    @given(frozen=st.lists(st.sampled_from(group_names), unique=True, max_size=len(group_names)))
    def prop(frozen: list[str]) -> None:
        note(f"frozen groups: {frozen}")
        spec = FreezeSpec(groups={g: ("frozen" if g in frozen else "trainable") for g in group_names})
        adapter.apply_freeze(spec)
        adapter.zero_grad(set_to_none=True)
        out = adapter(batch)
        loss = out.latent_action_states.float().pow(2).mean() + out.flow_states.float().pow(2).mean()
        if loss.requires_grad:
            loss.backward()
        params = dict(adapter.named_parameters())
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
                                   f"{len(missing)} parameter(s), e.g. {missing[0]!r}")
                if not any(bool(params[n].grad.abs().sum() > 0) for n in names):
                    raise _violate("determinism_gradients", f"trainable group {g!r}: all gradients are zero")
        for q in ("latent_action_queries", "flow_queries"):
            if "query_embeddings" not in frozen and (params[q].grad is None or not bool(params[q].grad.abs().sum() > 0)):
                raise _violate("determinism_gradients", f"no gradient reaches {q}")

    try:
        prop()
    finally:
        adapter.zero_grad(set_to_none=True)
    return {"groups": group_names}


# --------------------------------------------------------------------------- clause 5


def check_vocabulary_safety(subject: ContractSubject, examples: int) -> dict[str, Any]:
    snapshot: dict[str, torch.Tensor] = {}

    class Probe(subject.adapter_cls):  # type: ignore[misc, valid-type]
        def register_placeholders(self):
            snapshot["rows"] = self.backbone.get_input_embeddings().weight.detach().clone()
            return super().register_placeholders()

    Probe.__name__ = f"VocabularyProbe[{subject.adapter_cls.__name__}]"
    adapter = Probe(subject.adapter_cls.tiny_spec(seed=subject.seed))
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
    ref = _forward(adapter, batch)
    emb = adapter.backbone.get_input_embeddings().weight
    saved = emb.data[[la, fl]].clone()
    try:
        emb.data[[la, fl]] = emb.data[[la, fl]] + 3.0
        poked = _forward(adapter, batch)
    finally:
        emb.data[[la, fl]] = saved
    if not torch.allclose(poked.latent_action_states, ref.latent_action_states, atol=1e-6):
        raise _violate("vocabulary_safety", "placeholder embedding rows leak into the query states")
    return {"original_vocab": n, "vocab_after": int(after.shape[0]), "resized": int(after.shape[0]) != n}


# --------------------------------------------------------------------------- clause 6


def check_save_reload(subject: ContractSubject, examples: int) -> dict[str, Any]:
    from safetensors.torch import load_model, save_model

    adapter = subject.build()
    recipe = BatchRecipe(("place the cream cheese in the bowl", "🍅 → basket"), adapter.supported_views, 24, 36, 11,
                         (True, False) if "wrist" in adapter.supported_views else None)
    batch = recipe.build()
    ref = _forward(adapter, batch)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "adapter.safetensors")
        save_model(adapter, path)
        other = subject.build(seed=subject.seed + 1000, fresh=True)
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
            raise _violate("save_reload", f"{name} differ after save and reload (max abs diff {diff:.3g})")
    return {}


# --------------------------------------------------------------------------- clause 7


def check_alignment(subject: ContractSubject, examples: int) -> dict[str, Any]:
    views = subject.adapter_cls.supported_views

    @_settings(examples)
    @given(hidden=hidden_sizes(), core=core_widths())
    def prop(hidden: int, core: int) -> None:
        adapter = subject.build(hidden_size=hidden, core_width=core)
        if adapter.backbone_hidden_size() != hidden:
            raise _violate("alignment", f"tiny preset asked for hidden size {hidden}, backbone reports "
                           f"{adapter.backbone_hidden_size()}")
        al = adapter.alignment
        if al.backbone_hidden != hidden or al.core_width != core:
            raise _violate("alignment", f"alignment spec {al} does not match backbone {hidden} -> core {core}")
        if (al.projection == "identity") != (hidden == core):
            raise _violate("alignment", f"projection {al.projection!r} for widths {hidden} -> {core}")
        out = _forward(adapter, BatchRecipe(("open the microwave",), views[:1], 20, 20, 1, None).build())
        if out.latent_action_states.shape[-1] != core or out.tokens.shape[-1] != core:
            raise _violate("alignment", f"aligned width {out.latent_action_states.shape[-1]} != core width {core}")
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
    }


def check_bad_input(subject: ContractSubject, examples: int) -> dict[str, Any]:
    adapter = subject.build()
    for case, (batch, needle) in _bad_batches(adapter.supported_views).items():
        try:
            _forward(adapter, batch)
        except BatchError as exc:
            if needle.lower() not in str(exc).lower():
                raise _violate("bad_input", f"{case}: error {str(exc)!r} does not name {needle!r}") from exc
            continue
        except Exception as exc:  # an error, but not a clear one
            raise _violate("bad_input", f"{case}: raised {type(exc).__name__}: {exc} instead of a BatchError") from exc
        raise _violate("bad_input", f"{case}: accepted without error")
    return {}


# --------------------------------------------------------------------------- clause 9


def check_training_smoke(subject: ContractSubject, examples: int) -> dict[str, Any]:
    adapter = subject.build(fresh=True)
    adapter.train()
    recipe = BatchRecipe(("stack the bowls", "put the mug on the plate"), adapter.supported_views, 32, 32, 5, None)
    batch = recipe.build()
    gen = torch.Generator().manual_seed(0)
    d = adapter.core_width
    target = torch.randn(2, adapter.layout.num_queries, d, generator=gen)
    opt = torch.optim.Adam([p for p in adapter.parameters() if p.requires_grad], lr=3e-3)
    losses = []
    for _ in range(6):
        out = adapter(batch)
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
    ]
}

#: examples each clause draws by default (forward passes are the cost)
DEFAULT_EXAMPLES = {"shapes": 8, "query_influence": 4, "batch_independence": 6, "determinism_gradients": 4,
                    "vocabulary_safety": 1, "save_reload": 1, "alignment": 4, "bad_input": 1, "training_smoke": 1}


def run_clause(key: str, subject: ContractSubject, examples: int | None = None) -> dict[str, Any]:
    clause = CLAUSES[key]
    return clause.check(subject, examples or DEFAULT_EXAMPLES[key])


__all__ = ["CLAUSES", "Clause", "ContractSubject", "ContractViolation", "run_clause"]
