"""Clause 17: prepared inputs against the backbone's own processor."""

from __future__ import annotations

from typing import Any

import torch
from hypothesis import given, note

from wamcore.adapter import MAIN_VIEW
from wamcore.contract.clauses._base import ContractSubject, _call, _drawn_one, _max_diff, _settings, _violate
from wamcore.contract.strategies import BatchRecipe, batch_recipes, non_square_sizes


def _prepared_value(prepared, key: str):
    if key == "input_ids":
        return prepared.input_ids
    if key == "attention_mask":
        return prepared.attention_mask
    return prepared.model_kwargs.get(key)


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
        recipe = BatchRecipe(recipe.instructions, recipe.views, size[0], size[1], recipe.image_seed,
                             recipe.wrist_present)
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
