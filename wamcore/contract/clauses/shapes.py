"""Clauses 1, 2, 7 and 13: output shapes and query slices, what moves the query states,
hidden-size alignment, the two query-group parameters."""

from __future__ import annotations

from typing import Any

import torch
from hypothesis import given, note
from hypothesis import strategies as st

from wamcore.adapter import CanonicalBatch, torch_dtype
from wamcore.contract.clauses._base import (
    LAYOUTS,
    ContractSubject,
    ContractViolation,
    _call,
    _drawn_one,
    _max_diff,
    _forward,
    _repeatable,
    _scale,
    _settings,
    _violate,
)
from wamcore.contract.strategies import BatchRecipe, batch_recipes, core_widths, hidden_sizes, query_layouts
from wamcore.specs import QueryLayout, QuerySlices


def check_shapes(subject: ContractSubject, examples: int) -> dict[str, Any]:
    views = subject.adapter_cls.supported_views

    @_settings(examples)
    @given(recipe=batch_recipes(views), layout=query_layouts())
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


def _zero_vision_tables(adapter) -> list[str]:
    """Parameters outside the language model, neither biases nor norms, that are zero
    everywhere in the tiny preset: a CLS token, a position table or a gate the model's own
    ``_init_weights`` zero-initialises. In a random tiny model they make the image grid or a
    branch invisible, so the clauses cannot see whether the adapter feeds them."""
    from wamcore.contract.clauses.reference import language_model

    try:
        _, lm = language_model(adapter)
    except Exception:  # a backbone the suite cannot take apart: nothing to say here
        return []
    inside = {id(p) for p in lm.parameters()}
    return [n for n, p in adapter.backbone.named_parameters()
            if id(p) not in inside and p.is_floating_point() and p.numel() > 1 and "norm" not in n
            and not n.endswith("bias") and not bool(p.detach().ne(0).any())]


def check_query_influence(subject: ContractSubject, examples: int) -> dict[str, Any]:
    adapter = subject.build()
    changes: list[float] = []
    zero = _zero_vision_tables(adapter)
    if zero:
        raise _violate("query_influence", f"the tiny preset's {zero[0]!r} is zero everywhere"
                       f"{f' (and {len(zero) - 1} more)' if len(zero) > 1 else ''}: a CLS token, position table or "
                       "gate zero-initialised by the model's own _init_weights hides what it carries (the image "
                       "grid, a branch) from every clause; re-draw it from the seed in the tiny preset")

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
        other_images = {v: x ^ 128 for v, x in batch.images.items()}  # every pixel moves by 128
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
        if hidden != core:
            _learned_alignment(adapter, out, hidden, core)

    prop()
    return {}


def _learned_alignment(adapter, out, hidden: int, core: int) -> None:
    """Between two widths the alignment is a learned map of every backbone feature: it has
    parameters in the alignment group, and the core-width states are neither the first
    ``core`` backbone features nor the backbone's padded with zeros (half of a 2048-wide
    state dropped into a 1024 core)."""
    groups = _call("parameter_groups()", adapter.parameter_groups)
    if not groups.get("alignment"):
        raise _violate("alignment", f"the alignment from backbone width {hidden} to core width {core} has no "
                       "parameters (no 'alignment' group): a slice or zero padding drops or invents features; use "
                       "the base class's self.align (an nn.Linear at other widths)")
    h, t = out.backbone_hidden, out.tokens
    if h is None:
        return
    h, t = h.float(), t.float()
    if core < hidden and torch.equal(t, h[..., :core]):
        raise _violate("alignment", f"the core-width states are the first {core} of the backbone's {hidden} features: "
                       "the rest are dropped")
    if core > hidden and (torch.equal(t[..., :hidden], h) or bool((t == 0).all(dim=(0, 1)).any())):
        raise _violate("alignment", f"the core-width states are the backbone's {hidden} features padded to {core} "
                       "(a feature that is zero everywhere)")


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


# --------------------------------------------------------------------------- clause 24


def check_attention_layout(subject: ContractSubject, examples: int) -> dict[str, Any]:
    """The queries are a causal suffix nobody attends to, and every query group attends to
    every real token before it (the images and the instruction), never to padding."""
    from wamcore.contract.clauses.reference import language_model

    adapter = subject.build()
    n = adapter.layout.num_queries
    checked = [0]

    @_settings(examples)
    @given(recipe=batch_recipes(adapter.supported_views, min_batch=2, max_batch=2, words_only=True))
    def prop(recipe: BatchRecipe) -> None:
        _drawn_one()
        note(repr(recipe))
        batch = recipe.build()
        base = _repeatable(adapter, batch, "attention_layout")
        saved = (adapter.latent_action_queries.data.clone(), adapter.flow_queries.data.clone())
        try:
            adapter.latent_action_queries.data.add_(0.5)
            adapter.flow_queries.data.mul_(-2.0)
            moved = _forward(adapter, batch)
        finally:
            adapter.latent_action_queries.data.copy_(saved[0])
            adapter.flow_queries.data.copy_(saved[1])
        L = base.tokens.shape[1]
        d = _max_diff(base.tokens[:, : L - n], moved.tokens[:, : L - n])
        if d > 1e-5 * (1.0 + float(base.tokens[:, : L - n].float().abs().max())):
            raise _violate("attention_layout", f"changing only the query embeddings moves the context tokens before "
                           f"them by {d:.3g}: the queries must be a causal suffix that no other token attends to "
                           "(queries placed inside a bidirectional prefix, a bidirectional or prefix-LM mask over "
                           "the whole prompt, or token types that mark the queries as prefix)")
        # gradients from each query group reach every real position before it, and no padding
        prepared = _call("prepare()", adapter.prepare, batch)
        mask = prepared.attention_mask.bool().cpu()
        _, lm = _call("language_layers()", language_model, adapter)
        leaf: list[torch.Tensor] = []

        def grab(module, args, kwargs):
            emb = kwargs.get("inputs_embeds")
            if emb is None:
                return None
            x = emb.detach().clone().requires_grad_(True)
            leaf.append(x)
            return args, {**kwargs, "inputs_embeds": x}

        gen = torch.Generator().manual_seed(recipe.image_seed)
        for group in ("latent_action_states", "flow_states"):
            leaf.clear()
            handle = lm.register_forward_pre_hook(grab, with_kwargs=True)
            try:
                with torch.enable_grad():
                    out = _call("the adapter's forward with gradients on", adapter, batch)
                    states = getattr(out, group)
                    w = torch.randn(states.shape, generator=gen).to(states.dtype)
                    (states * w).sum().backward()
            finally:
                handle.remove()
            if not leaf or leaf[0].grad is None:
                raise _violate("attention_layout", f"{group} do not depend on the language model's inputs_embeds")
            g = leaf[0].grad.float().abs().sum(-1).cpu()
            if g.shape != mask.shape:
                continue  # the language model's sequence differs from the prepared one (image tokens expanded)
            s = getattr(out.slices, group.replace("_states", ""))
            for i in range(mask.shape[0]):
                before = torch.arange(mask.shape[1]) < s.start
                blind = (mask[i] & before & (g[i] == 0)).nonzero().flatten().tolist()
                if blind:
                    tid = int(prepared.input_ids[i, blind[0]])
                    raise _violate("attention_layout", f"the {group.replace('_states', '')} queries of sample {i} "
                                   f"cannot attend to {len(blind)} real token(s) before them (first at position "
                                   f"{blind[0]}, token id {tid}): every query must see every image token and the whole "
                                   "instruction (a sliding-window or block mask, a mask that hides image tokens, or "
                                   "token types that cut the queries off the prefix)")
                leak = (~mask[i] & (g[i] > 0)).nonzero().flatten().tolist()
                if leak:
                    raise _violate("attention_layout", f"the {group.replace('_states', '')} queries of sample {i} "
                                   f"depend on {len(leak)} padded position(s) (first at {leak[0]}): the attention "
                                   "mask does not reach every layer (a 4-D or float mask ignored by recurrent and "
                                   "linear-attention layers), or padding is marked as real")
            checked[0] += 1
        adapter.zero_grad(set_to_none=True)

    prop()
    orders = _query_order(subject)
    return {"groups_checked": checked[0], "orders": orders}


def _query_order(subject: ContractSubject) -> str:
    """Under either order of the layout (``flow_first`` too), the group placed first does not
    move when only the other group's query embeddings change (it cannot see them through a
    causal suffix), and the other group does: the adapter injects each group at its own slice."""
    views = subject.adapter_cls.supported_views
    batch = BatchRecipe(("put the bowl on the plate", "open"), views, 32, 40, 12, None).build()
    done = []
    for layout in (QueryLayout(), *(lay for lay in LAYOUTS if lay.order == "flow_first")):
        adapter = _call("building the adapter", subject.build, layout=None if layout == QueryLayout() else layout)
        first, second = (("latent_action", "flow") if layout.order == "latent_action_first"
                         else ("flow", "latent_action"))
        base = _repeatable(adapter, batch, "attention_layout")
        param = getattr(adapter, f"{second}_queries")
        saved = param.data.clone()
        try:
            param.data.mul_(-3.0).add_(0.5)
            moved = _forward(adapter, batch)
        finally:
            param.data.copy_(saved)
        a, b = getattr(base, f"{first}_states"), getattr(moved, f"{first}_states")
        d = _max_diff(a, b)
        if d > 1e-5 * (1.0 + float(a.float().abs().max())):
            raise _violate("attention_layout", f"under layout order={layout.order!r} the {first} queries come first, "
                           f"yet changing only the {second} query embeddings moves the {first} states by {d:.3g} "
                           f"({d / _scale(a):.0%} of their scale): the queries are injected in another order than "
                           "the layout's (query_embeddings() or the placeholder ids ignore layout.order)")
        if _max_diff(getattr(base, f"{second}_states"), getattr(moved, f"{second}_states")) == 0.0:
            raise _violate("attention_layout", f"under layout order={layout.order!r}, changing the {second} query "
                           f"embeddings does not move the {second} states: they are not at the {second} slice")
        done.append(layout.order)
    return ",".join(done)


# --------------------------------------------------------------------------- clause 26


def check_image_size(subject: ContractSubject, examples: int) -> dict[str, Any]:
    """``backbone.image_size`` is a budget the adapter honours: at twice the size a camera
    frame gets more image tokens (a hard-coded budget gives the same count at every size)."""
    from wamcore.contract.strategies import SPEC_IMAGE_SIZES
    from wamcore.specs import SpecError

    views = (subject.adapter_cls.supported_views[0],)
    frame = BatchRecipe(("open the drawer",), views, 128, 160, 3, None, None, "scene").build()
    compared: list[str] = []

    def tokens(size: int) -> int | None:
        try:
            adapter = subject.build(image_size=size)
        except SpecError as exc:
            if "image_size" not in str(exc):
                raise _violate("image_size", f"building with backbone.image_size={size} raised SpecError {exc} "
                               "that does not name image_size") from exc
            return None  # a size this backbone refuses, with a clear error
        except ContractViolation:
            raise
        except Exception as exc:
            raise _violate("image_size", f"building with backbone.image_size={size} raised "
                           f"{type(exc).__name__}: {exc} (refuse a size with a SpecError naming image_size)") from exc
        return int(_call("prepare()", adapter.prepare, frame).input_ids.shape[1])

    # every size of the strategy (three builds each way are cheap; a draw could miss the one
    # pair a backbone accepts)
    for size in SPEC_IMAGE_SIZES:
        _drawn_one()
        small, large = tokens(size), tokens(2 * size)
        if small is None or large is None:
            continue
        if large <= small:
            raise _violate("image_size", f"a 128x160 frame gives {large} tokens at backbone.image_size={2 * size} and "
                           f"{small} at {size}: the image budget does not follow the spec (a size hard-coded in "
                           "prepare, the processor's default budget, or a tiling that ignores image_size)")
        compared.append(f"{size}:{small}->{2 * size}:{large}")
    return {"compared": ",".join(dict.fromkeys(compared)) or "none accepted"}
