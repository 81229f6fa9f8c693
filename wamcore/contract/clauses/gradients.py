"""Clauses 4, 9 and 18: determinism and freeze-respecting gradients, the training smoke
test, freeze groups."""

from __future__ import annotations

from typing import Any

import torch
from hypothesis import given, note
from hypothesis import strategies as st

from wamcore.adapter import CanonicalBatch
from wamcore.contract.clauses._base import (
    ContractSubject,
    _call,
    _drawn_one,
    _max_diff,
    _repeatable,
    _settings,
    _violate,
    _wrap,
)
from wamcore.contract.strategies import BatchRecipe
from wamcore.specs import FreezeSpec, SpecError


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
        _check_modes_and_groups(adapter, batch, groups)
    finally:
        adapter.zero_grad(set_to_none=True)
        adapter.eval()
    return {"groups": group_names}


def _check_modes_and_groups(adapter, batch, groups: dict[str, list[str]]) -> None:
    """The graph follows the caller's grad mode, not train()/eval(); outputs agree with
    gradients on and off; a loss on one query group alone reaches its queries and every
    trainable backbone group."""
    key = "determinism_gradients"
    _call("apply_freeze", adapter.apply_freeze, FreezeSpec(default="trainable"))
    params = dict(adapter.named_parameters())
    for mode, grad in ((False, True), (True, False), (False, False)):
        adapter.train(mode)
        try:
            with torch.set_grad_enabled(grad):
                out = adapter(batch)
        except Exception as exc:
            raise _wrap(exc, f"the adapter's forward in {'train' if mode else 'eval'} mode with gradients "
                             f"{'on' if grad else 'off'}") from exc
        has_graph = any(getattr(out, n).requires_grad for n in ("latent_action_states", "flow_states"))
        if has_graph != grad:
            raise _violate(key, f"in {'train' if mode else 'eval'} mode with gradients {'on' if grad else 'off'} the "
                           f"query states {'carry no' if grad else 'carry a'} graph: the graph must follow the "
                           f"caller's grad mode (torch.no_grad / enable_grad), not train()/eval() (a no_grad or "
                           "set_grad_enabled(self.training) inside the adapter)")
        if not mode and grad:
            with_grad = out
        if mode and not grad:
            in_train = out
    adapter.eval()
    with torch.no_grad():
        no_grad = adapter(batch)
    d = _max_diff(with_grad.latent_action_states.detach(), no_grad.latent_action_states)
    if d > 1e-5 * (1.0 + float(no_grad.latent_action_states.float().abs().max())):
        raise _violate(key, f"eval-mode query states differ by {d:.3g} with gradients on and off: the forward "
                       "takes another path under no_grad")
    dropout = _dropout(adapter)
    if dropout is None:  # nothing random in train mode: train and eval must agree
        for name in ("latent_action_states", "flow_states", "tokens"):
            a, b = getattr(in_train, name), getattr(no_grad, name)
            d = _max_diff(a, b)
            if d > 1e-5 * (1.0 + float(b.float().abs().max())):
                raise _violate(key, f"the backbone has no dropout, yet {name} differ by {d:.3g} between train and "
                               f"eval mode on a padded batch of {batch.batch_size}: the forward takes another path "
                               "in train mode (a padding mask, positions or an image argument left out when "
                               "self.training, augmentation the caller did not ask for)")
    backbone_groups = [g for g in groups if g != "query_embeddings"]
    for out_name, own in (("latent_action_states", "latent_action_queries"), ("flow_states", "flow_queries")):
        adapter.zero_grad(set_to_none=True)
        out = _call("the adapter's forward", adapter, batch)
        getattr(out, out_name).float().pow(2).mean().backward()
        if params[own].grad is None or not bool(params[own].grad.abs().sum() > 0):
            raise _violate(key, f"a loss on {out_name} alone gives {own} no gradient")
        for g in backbone_groups:
            if not any(params[n].grad is not None and bool(params[n].grad.abs().sum() > 0) for n in groups[g]):
                raise _violate(key, f"a loss on {out_name} alone reaches no parameter of trainable group {g!r}: that "
                               "output group is cut from the backbone (detached, computed from a copy, or read "
                               "before the layers run)")
    adapter.zero_grad(set_to_none=True)
    # present is not enough: of the right size (after the presence checks, which say more)
    _check_gradient_scale(adapter, batch)
    adapter.zero_grad(set_to_none=True)


def _dropout(adapter) -> str | None:
    """Where the adapter draws randomness in train mode (a dropout module or a config's
    dropout rate above zero), or None."""
    for name, m in adapter.named_modules():
        if isinstance(m, torch.nn.modules.dropout._DropoutNd) and m.p > 0:
            return name
    configs = [getattr(adapter.backbone, "config", None)]
    seen = set()
    while configs:
        c = configs.pop()
        if c is None or id(c) in seen:
            continue
        seen.add(id(c))
        for k, v in vars(c).items():
            if "dropout" in k and isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0:
                return f"config.{k}"
            if hasattr(v, "to_dict") and hasattr(v, "model_type"):
                configs.append(v)
    return None


def _vision_parameters(adapter) -> list[torch.Tensor]:
    """Backbone parameters outside the language model and the token embedding: the vision
    tower, the merger or connector."""
    from wamcore.contract.clauses.reference import language_model

    _, lm = language_model(adapter)
    inside = {id(p) for p in lm.parameters()}
    try:
        inside.add(id(adapter.backbone.get_input_embeddings().weight))
    except Exception:
        pass
    return [p for p in adapter.backbone.parameters() if id(p) not in inside and p.is_floating_point()]


#: relative agreement of the autograd directional derivative with a central difference
#: (float32 tiny presets agree to about 0.2 %)
GRADIENT_SCALE_TOLERANCE = 0.05


def _check_gradient_scale(adapter, batch) -> None:
    """Gradients of the right size, not only present: the directional derivative autograd
    gives along a random direction equals a central finite difference of the same loss, for
    a loss on each query group alone along its own queries, and for a loss on both groups
    along the vision parameters, with every view present and with the main view alone (so
    the features of a view that are detached while another view's flow show)."""
    key = "determinism_gradients"
    if adapter.latent_action_queries.dtype != torch.float32:
        return  # a central difference in half precision measures rounding
    adapter.eval()
    gen = torch.Generator().manual_seed(43)
    with torch.no_grad():
        ref = _call("the adapter's forward", adapter, batch)
    weights = {n: torch.randn(getattr(ref, n).shape, generator=gen) for n in ("latent_action_states", "flow_states")}

    def loss(out, names) -> torch.Tensor:
        return sum((getattr(out, n).float() * weights[n]).sum() for n in names)

    def compare(what: str, params: list[torch.Tensor], names: tuple[str, ...], b) -> None:
        if not params:
            return
        dirs = [torch.randn(p.shape, generator=gen) * float(p.detach().abs().mean().clamp_min(1e-3)) for p in params]
        flags = [p.requires_grad for p in params]
        try:
            for p in params:
                p.requires_grad_(True)
            with torch.enable_grad():
                value = loss(_call("the adapter's forward with gradients on", adapter, b), names)
                grads = torch.autograd.grad(value, params, allow_unused=True)
            auto = sum(float((g * v).sum()) for g, v in zip(grads, dirs) if g is not None)
            eps = 1e-2
            with torch.no_grad():
                for p, v in zip(params, dirs):
                    p.add_(eps * v)
                up = float(loss(_call("the adapter's forward", adapter, b), names))
                for p, v in zip(params, dirs):
                    p.sub_(2 * eps * v)
                down = float(loss(_call("the adapter's forward", adapter, b), names))
                for p, v in zip(params, dirs):
                    p.add_(eps * v)
        finally:
            for p, f in zip(params, flags):
                p.requires_grad_(f)
        fd = (up - down) / (2 * eps)
        if abs(auto - fd) > GRADIENT_SCALE_TOLERANCE * max(abs(fd), abs(auto)) + 1e-4:
            ratio = f"{auto / fd:.3g}x" if fd else "nonzero where the loss does not move"
            raise _violate(key, f"{what}: autograd gives a directional derivative of {auto:.4g} where a central "
                           f"finite difference of the same loss gives {fd:.4g} ({ratio}): the gradient is scaled, or "
                           "part of the graph is detached while the values stay the same (a straight-through "
                           "trick, x.detach() + s * (x - x.detach()), a view's features computed under no_grad)")

    compare("a loss on latent_action_states along latent_action_queries", [adapter.latent_action_queries],
            ("latent_action_states",), batch)
    compare("a loss on flow_states along flow_queries", [adapter.flow_queries], ("flow_states",), batch)
    vision = _vision_parameters(adapter)
    both = ("latent_action_states", "flow_states")
    compare("a loss on both query groups along the vision parameters, every view present", vision, both, batch)
    optional = [v for v in batch.images if v != "main"]
    if optional:  # the main view alone: its own contribution, which the full batch could hide
        main_only = CanonicalBatch(batch.instructions, batch.images,
                                   {v: torch.zeros(batch.batch_size, dtype=torch.bool) for v in optional})
        compare("a loss on both query groups along the vision parameters, the main view alone", vision, both,
                main_only)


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
