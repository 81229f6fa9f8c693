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


class _Still:
    """Zero actions, gripper open: a recording's placements without a policy worth the name."""

    def metadata(self):
        return {"action_dim": 7, "horizon": 8, "name": "still"}

    def reset(self, ids):
        pass

    def predict(self, obs):
        import numpy as np

        out = np.zeros((obs.batch_size, 8, 7), np.float32)
        out[..., 6] = -1
        return out


def test_the_check_finds_a_recorded_held_out_layout_and_clears_fresh_val_layouts(tmp_path):
    from wamcore.eval.protocol import SlotMap, check_splits
    from wamcore.eval.record import RecordOptions, record_dataset

    # a recording made against the protocol: its one demonstration has the soup at the butter's slot
    rec = record_spec(ROAM)
    bad = rec.placements.model_copy(update={"exclude": (), "require": ({SOUP: "butter_1"},), "shuffle_fraction": 1.0})
    spec = rec.model_copy(update={"trials_per_task": 1, "render_size": 32, "policy_image_size": 32, "placements": bad,
                                  "suites": (rec.suites[0].model_copy(update={"max_steps": 2}),)})
    record_dataset(_Still(), spec, tmp_path / "ds", options=RecordOptions(keep_failures=True), progress=False)
    swap = SlotMap(name="swap", slots={SOUP: "butter_1"}, measured_by="test")
    val = _small(val_spec(ROAM, ROAM.val[1]), 2)
    got = check_splits(tmp_path / "ds", [swap], {"val_heldout": val}, ROAM.slot_radius, test_suites=("libero_object",))
    assert got["recorded_held_out"] == [{"key": "libero_object/0/0", "held_out": "swap"}]
    assert not got["ok"] and got["problems"] == ["held_out 'swap': recorded in libero_object/0/0"]
    v = got["val"]["val_heldout"]  # fresh layouts, the soup at the salad dressing's slot: nothing to report
    assert v["layouts"] == 2 and v["coincide_with_test"] == [] and v["coincide_with_recording"] == []
    assert v["without_required_map"] == [] and v["min_distance_to_recording_m"] > 0.05


# --------------------------------------------------------------------------- ten scenes


def _state0(pairs):
    """Official state 0's object poses of each (suite, task), in one spawned process."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from wamcore.eval.heldout import describe_task

    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
        jobs = {p: pool.submit(describe_task, official_spec(*p).model_copy(update={"trials_per_task": 1})
                               .model_dump_json(), *p) for p in pairs}
        return {p: j.result()["poses"][0] for p, j in jobs.items()}


def test_the_ten_scenes_table_is_the_benchmarks_own():
    from libero.libero import benchmark

    from wamcore.eval.libero_env import scene_goal
    from wamcore.learn.recipe import OBJECT_SCENES

    suite = benchmark.get_benchmark_dict()["libero_object"]()
    assert sorted(OBJECT_SCENES) == list(range(suite.n_tasks))
    state0 = _state0([(s, t) for t in OBJECT_SCENES for s in ("libero_object", "libero_object_swap")])
    for t, scene in OBJECT_SCENES.items():
        goal, movable = scene_goal(suite.get_task(t))
        assert goal[0][1] == scene.target and goal[0][2].startswith("basket_1"), (t, goal)
        assert tuple(sorted(set(movable) - {"basket_1"})) == scene.graspable, t
        assert scene.val_slot in scene.graspable and scene.val_slot not in (scene.target, scene.swap_slot)
        own, swap = state0[("libero_object", t)], state0[("libero_object_swap", t)]
        # swap puts the target at swap_slot's official spot, and that object at the target's
        assert math.dist(swap[scene.target][:2], own[scene.swap_slot][:2]) < 0.02, t
        assert math.dist(swap[scene.swap_slot][:2], own[scene.target][:2]) < 0.02, t


def test_each_task_of_the_ten_task_size_draws_its_own_objects_and_holds_out_its_own_maps():
    size = SIZES["cpu_objects10"]
    for t in (3, 8):
        scene = size.layout(t)
        own = describe(official_spec("libero_object", t), "libero_object", t)["poses"][0]
        rec = describe(_small(record_spec(size), 6), "libero_object", t)["poses"]
        held = describe(_small(val_spec(size, size.val[1]), 3), "libero_object", t)["poses"]
        maps = size.maps(t)
        assert {m.task for m in maps} == {t}
        for p in rec:
            slots = [_nearest(p[n], own, scene.shuffle) for n in scene.shuffle]
            assert sorted(slots) == sorted(scene.shuffle)  # a permutation of this scene's slots
            assert not any(at_slots(p, m.slots, own, size.slot_radius) for m in maps), (t, p)
        val_map = next(m.slots for m in maps if m.measured_by == "val")
        assert all(at_slots(p, val_map, own, size.slot_radius) for p in held)


def _nearest(pose, slots, group):
    return min(group, key=lambda n: math.dist(pose[:2], slots[n][:2]))
