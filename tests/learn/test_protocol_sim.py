"""Issue 39's held-out slot maps in the real LIBERO simulator: the recording's sampler never
draws one, a held-out validation set always does, and the sampler refuses to hand a held-out
layout to a recording."""

from __future__ import annotations

import math
import os

import pytest

from wamcore.eval.heldout import describe, official_spec
from wamcore.eval.placements import at_slots
from wamcore.learn.recipe import SIZES, record_spec, val_spec

os.environ.setdefault("MUJOCO_GL", "egl")

ROAM = SIZES["cpu_roam"]
SOUP = "alphabet_soup_1"


def _small(spec, trials):
    return spec.model_copy(update={"trials_per_task": trials, "render_cameras": False, "render_size": 32,
                                   "policy_image_size": 32})


@pytest.fixture(scope="module")
def slots():
    return describe(official_spec("libero_object", 0), "libero_object", 0)["poses"][0]


def _slot_of(pose, slots, group):
    near = [n for n in group if math.dist(pose[:2], slots[n][:2]) <= ROAM.slot_radius]
    assert len(near) == 1, near  # each graspable object sits at exactly one official slot
    return near[0]


def test_recording_never_draws_a_held_out_map_and_val_heldout_always_does(slots):
    group = ROAM.shuffle
    rec = describe(_small(record_spec(ROAM), 16), "libero_object", 0)["poses"]
    held = [m.slots for m in ROAM.held_out]
    taken = set()
    for p in rec:
        assert not any(at_slots(p, m, slots, ROAM.slot_radius) for m in held), p
        perm = [_slot_of(p[n], slots, group) for n in group]
        assert sorted(perm) == sorted(group)  # a permutation of the official slots
        taken.add(perm[0])
    assert len(taken) >= 3 and "butter_1" not in taken and "salad_dressing_1" not in taken  # the target roams
    val = describe(_small(val_spec(ROAM, ROAM.val[1]), 4), "libero_object", 0)["poses"]
    assert all(_slot_of(p[SOUP], slots, group) == "salad_dressing_1" for p in val)
    assert all(math.dist(a[SOUP][:2], b[SOUP][:2]) > 0 for a in val for b in rec)  # fresh draws


def test_the_sampler_refuses_a_held_out_layout_it_cannot_redraw(slots):
    # a radius so wide that every slot of the soup is "at the butter's": no trial can be drawn
    # without it, and the sampler refuses before any episode would be recorded
    spec = record_spec(ROAM)
    wide = spec.placements.model_copy(update={"slot_radius": 2.0})
    with pytest.raises(Exception, match=r"placements.exclude\[0\].*refusing to record a held-out layout"):
        describe(_small(spec.model_copy(update={"placements": wide}), 1), "libero_object", 0)
