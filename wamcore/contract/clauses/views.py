"""Clause 10: view masks and the images of each view."""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from hypothesis import given, note
from hypothesis import strategies as st

from wamcore.adapter import MAIN_VIEW, CanonicalBatch
from wamcore.contract.clauses._base import (
    ContractSubject,
    _drawn_one,
    _forward,
    _max_diff,
    _repeatable,
    _sample_states,
    _scale,
    _settings,
    _violate,
)
from wamcore.contract.strategies import BatchRecipe, batch_recipes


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


# --------------------------------------------------------------------------- clause 22


def check_container_order(subject: ContractSubject, examples: int) -> dict[str, Any]:
    adapter = subject.build()
    if len(adapter.supported_views) < 2:
        return {"views": 1}

    @_settings(examples)
    @given(recipe=batch_recipes(adapter.supported_views, min_batch=1, max_batch=2))
    def prop(recipe: BatchRecipe) -> None:
        _drawn_one()
        views = tuple(adapter.supported_views)  # every view, so there is an order to change
        recipe = dataclasses.replace(recipe, views=views, view_sizes=None,
                                     wrist_present=recipe.wrist_present if "wrist" in recipe.views else None)
        note(repr(recipe))
        batch = recipe.build()
        base = _repeatable(adapter, batch, "container_order")
        images = dict(reversed(list(batch.images.items())))
        masks = dict(reversed(list(batch.view_mask.items())))
        out = _forward(adapter, CanonicalBatch(list(batch.instructions), images, masks))
        for name in ("tokens", "latent_action_states", "flow_states", "attention_mask"):
            a, b = getattr(base, name), getattr(out, name)
            if a.shape != b.shape or not torch.equal(a, b):
                raise _violate("container_order", f"the same views given in another dict order ({list(images)} "
                               f"instead of {list(batch.images)}) give different {name} (max abs diff "
                               f"{_max_diff(a, b):.3g}): the prompt follows the caller's dict order; iterate over "
                               "supported_views (images_for_sample does), never over batch.images")

    prop()
    return {"views": len(adapter.supported_views)}
