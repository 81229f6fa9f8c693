"""Clauses 14 and 15: the spec's dtype, truncation of the language model."""

from __future__ import annotations

from typing import Any

import torch
from hypothesis import given
from hypothesis import strategies as st

from wamcore.adapter import torch_dtype
from wamcore.contract.clauses._base import (
    ContractSubject,
    _call,
    _drawn_one,
    _forward,
    _max_diff,
    _repeatable,
    _settings,
    _violate,
)
from wamcore.contract.strategies import BatchRecipe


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
