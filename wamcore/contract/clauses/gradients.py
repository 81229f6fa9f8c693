"""Clauses 4, 9 and 18: determinism and freeze-respecting gradients, the training smoke
test, freeze groups."""

from __future__ import annotations

from typing import Any

import torch
from hypothesis import given, note
from hypothesis import strategies as st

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
    adapter.eval()
    with torch.no_grad():
        no_grad = adapter(batch)
    d = _max_diff(with_grad.latent_action_states.detach(), no_grad.latent_action_states)
    if d > 1e-5 * (1.0 + float(no_grad.latent_action_states.float().abs().max())):
        raise _violate(key, f"eval-mode query states differ by {d:.3g} with gradients on and off: the forward "
                       "takes another path under no_grad")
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
