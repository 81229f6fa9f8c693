"""Wide placements in the real LIBERO simulator: deterministic, collision-free, used by the
eval worker, kept in the recording's metadata, and held out from the evaluation's init states."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from wamcore.data.lerobot import LeRobotDataset
from wamcore.eval.heldout import check_heldout, describe, official_spec
from wamcore.eval.placements import PlacementSpec, coincidences, distance, placement_rng, recorded_placements
from wamcore.eval.record import RecordOptions, record_dataset
from wamcore.eval.runner import run_eval
from wamcore.eval.spec import EvalSpec, SuiteSpec

os.environ.setdefault("MUJOCO_GL", "egl")

WIDE = PlacementSpec(seed=1000, anchored=("basket_1",), jitter=0.03)


def _spec(trials, placements=WIDE, cameras=False, max_steps=8):
    return EvalSpec(suites=(SuiteSpec(name="libero_object", tasks=(0,), max_steps=max_steps),),
                    trials_per_task=trials, render_cameras=cameras, render_size=32, policy_image_size=32,
                    hard_reset=False, placements=placements)


@pytest.fixture(scope="module")
def wide():
    return describe(_spec(6), "libero_object", 0)


@pytest.fixture(scope="module")
def official():
    return {s: describe(official_spec(s, 0), s, 0)["poses"] for s in ("libero_object", "libero_object_swap")}


def test_wide_placements_are_reproducible_spread_and_apart(wide, official):
    again = describe(_spec(6), "libero_object", 0)  # another process: the same draws
    assert again == wide and wide["kind"] == "wide" and wide["seed"] == 1000
    other = describe(_spec(6, WIDE.model_copy(update={"seed": 1001})), "libero_object", 0)
    assert all(distance(a, b) > 0.02 for a, b in zip(wide["poses"], other["poses"]))
    ref = official["libero_object"][0]
    xy = np.array([[v[:2] for v in p.values()] for p in official["libero_object"]]).reshape(-1, 2)
    lo, hi = xy.min(0) - WIDE.margin, xy.max(0) + WIDE.margin
    soup = []
    for poses in wide["poses"]:
        assert sorted(poses) == sorted(ref)
        assert max(abs(poses["basket_1"][i] - ref["basket_1"][i]) for i in (0, 1)) <= WIDE.jitter + 1e-6
        for name, p in poses.items():
            assert lo[0] - 1e-6 <= p[0] <= hi[0] + 1e-6 and lo[1] - 1e-6 <= p[1] <= hi[1] + 1e-6, name
            assert p[2] == pytest.approx(ref[name][2], abs=1e-6)  # resting height kept
        names = sorted(poses)
        gaps = [np.hypot(poses[a][0] - poses[b][0], poses[a][1] - poses[b][1]) for a in names for b in names if a < b]
        assert min(gaps) > 0.04  # footprints plus clearance keep objects apart
        soup.append(poses["alphabet_soup_1"][:2])
    assert np.ptp(np.array(soup), axis=0).min() > 0.05  # the official states never move the soup
    refs = {("libero_object", 0): official["libero_object"], ("libero_object_swap", 0): official["libero_object_swap"]}
    rows = [{"key": f"w/{i}", "task": 0, "placement": p} for i, p in enumerate(wide["poses"])]
    assert coincidences(rows, refs) == []
    # the same check does catch an official state recorded as a demonstration
    hits = coincidences([{"key": "o", "task": 0, "placement": official["libero_object"][3]}], refs)
    assert "libero_object/0/3" in {h["eval_key"] for h in hits}


def test_shuffled_slots_put_each_object_of_the_group_at_another_ones_official_spot(official):
    ref = official["libero_object"][0]
    group = ("alphabet_soup_1", "butter_1", "milk_1", "tomato_sauce_1")
    spec = WIDE.model_copy(update={"anchored": ("basket_1", *group), "shuffle": group, "yaw_range": 0.0})
    poses = describe(_spec(8, spec), "libero_object", 0)["poses"]
    assert poses == describe(_spec(8, spec), "libero_object", 0)["poses"]  # reproducible
    moved = 0
    for p in poses:
        slots = []
        for n in group:
            near = [m for m in group if max(abs(p[n][i] - ref[m][i]) for i in (0, 1)) <= spec.jitter + 1e-6]
            assert len(near) == 1, (n, near)  # within jitter of exactly one slot of the group
            slots.append(near[0])
        assert sorted(slots) == sorted(group)  # a permutation: every slot taken once
        moved += slots[0] != "alphabet_soup_1"
        assert max(abs(p["basket_1"][i] - ref["basket_1"][i]) for i in (0, 1)) <= spec.jitter + 1e-6
    assert moved >= 4  # the target leaves its own slot in most of them (3 of 4 slots are others')
    none = describe(_spec(8, spec.model_copy(update={"shuffle_fraction": 0.0})), "libero_object", 0)["poses"]
    for p in none:
        assert all(max(abs(p[n][i] - ref[n][i]) for i in (0, 1)) <= spec.jitter + 1e-6 for n in group)


def test_shuffle_derange_moves_every_object_of_the_group_off_its_own_slot(official):
    ref = official["libero_object"][0]

    def slots(spec, n):
        out = []
        for p in describe(_spec(n, spec), "libero_object", 0)["poses"]:
            out.append({m: next(o for o in spec.shuffle if max(abs(p[m][i] - ref[o][i]) for i in (0, 1))
                                <= spec.jitter + 1e-6) for m in spec.shuffle})
        return out

    for group in (("alphabet_soup_1", "butter_1"), ("alphabet_soup_1", "butter_1", "milk_1")):
        spec = WIDE.model_copy(update={"anchored": ("basket_1", *group), "shuffle": group, "yaw_range": 0.0,
                                       "shuffle_derange": True})
        for s in slots(spec, 6):
            assert all(s[m] != m for m in group), s  # every object on another one's slot
            assert sorted(s.values()) == sorted(group)
    # with half the trials shuffling, the two-object layouts split by the per-trial draw alone
    pair = ("alphabet_soup_1", "butter_1")
    spec = WIDE.model_copy(update={"anchored": ("basket_1", *pair), "shuffle": pair, "yaw_range": 0.0,
                                   "shuffle_derange": True, "shuffle_fraction": 0.5})
    swapped = [s["alphabet_soup_1"] == "butter_1" for s in slots(spec, 12)]
    rngs = [placement_rng(spec, 0, t).uniform() < 0.5 for t in range(12)]
    assert swapped == rngs and 0 < sum(swapped) < 12


def test_a_roaming_target_leaves_the_slots_in_its_share_of_trials_and_never_takes_a_held_out_one(official):
    ref = official["libero_object"][0]
    group = ("alphabet_soup_1", "butter_1", "milk_1", "tomato_sauce_1")
    spec = WIDE.model_copy(update={"anchored": ("basket_1", *group), "shuffle": group, "yaw_range": 0.0,
                                   "roam": ("alphabet_soup_1",), "roam_fraction": 0.5})
    poses = describe(_spec(10, spec), "libero_object", 0)["poses"]

    def at_a_slot(p, n):
        return any(max(abs(p[n][i] - ref[m][i]) for i in (0, 1)) <= spec.jitter + 1e-6 for m in group)

    # each trial's draw decides: the shuffle's uniform first, then the roam's
    roams = []
    for t in range(10):
        rng = placement_rng(spec, 0, t)
        rng.uniform()
        roams.append(rng.uniform() < spec.roam_fraction)
    assert 0 < sum(roams) < 10
    for p, r in zip(poses, roams):
        assert all(at_a_slot(p, n) for n in group[1:])  # the distractors keep to the slots
        if not r:
            assert at_a_slot(p, "alphabet_soup_1")
    assert sum(not at_a_slot(p, "alphabet_soup_1") for p, r in zip(poses, roams) if r) >= sum(roams) - 1
    # a held-out slot is redrawn away (a wide radius: an object fills the slot itself, so only a
    # disc wider than it catches free draws)
    butter = np.array(ref["butter_1"][:2])
    free = spec.model_copy(update={"roam_fraction": 1.0})
    near = [np.linalg.norm(np.array(p["alphabet_soup_1"][:2]) - butter)
            for p in describe(_spec(12, free), "libero_object", 0)["poses"]]
    held = free.model_copy(update={"exclude": ({"alphabet_soup_1": "butter_1"},), "slot_radius": 0.2})
    kept = [np.linalg.norm(np.array(p["alphabet_soup_1"][:2]) - butter)
            for p in describe(_spec(12, held), "libero_object", 0)["poses"]]
    assert min(near) <= 0.2 < min(kept)
    assert np.ptp(near) > 0.1


class PoseSpy:
    """Zero actions; keeps the object poses the worker reports at each episode's first step."""

    def __init__(self):
        self.first = {}

    def metadata(self):
        return {"action_dim": 7, "horizon": 8, "name": "pose-spy",
                "privileged_extractor": "wamcore.eval.placements:object_poses"}

    def reset(self, ids):
        pass

    def predict(self, obs):
        for eid, st, pr in zip(obs.episode_ids, obs.steps, obs.privileged):
            if int(st) == 0:
                self.first[eid] = pr["object_poses"]
        out = np.zeros((obs.batch_size, 8, 7), np.float32)
        out[..., 6] = -1
        return out


def test_the_eval_worker_starts_each_trial_from_its_wide_placement(wide, tmp_path):
    spy = PoseSpy()
    run_eval(spy, _spec(3), tmp_path / "ev", workers=1, progress=False)
    for i in range(3):
        seen = spy.first[f"libero_object/0/{i}"]  # after the settle steps
        assert distance(seen, wide["poses"][i]) < 0.01, i
    assert distance(spy.first["libero_object/0/0"], spy.first["libero_object/0/1"]) > 0.02


class StartSpy(PoseSpy):
    """PoseSpy that also keeps each episode's first state (end-effector position first)."""

    def __init__(self):
        super().__init__()
        self.state = {}

    def predict(self, obs):
        for eid, st, s in zip(obs.episode_ids, obs.steps, obs.state):
            if int(st) == 0:
                self.state[eid] = np.asarray(s, dtype=np.float64)
        return super().predict(obs)


def test_robot_joint_noise_moves_the_arm_start_per_trial_and_leaves_the_objects(wide, tmp_path):
    still, noisy = StartSpy(), StartSpy()
    run_eval(still, _spec(3), tmp_path / "still", workers=1, progress=False)
    run_eval(noisy, _spec(3, WIDE.model_copy(update={"robot_joint_noise": 0.02})), tmp_path / "noisy",
             workers=1, progress=False)
    keys = [f"libero_object/0/{i}" for i in range(3)]
    eef = lambda spy, k: spy.state[k][:3]  # noqa: E731
    # without noise every trial starts the arm where official state 0 has it
    assert max(np.linalg.norm(eef(still, k) - eef(still, keys[0])) for k in keys) < 1e-4
    # with it each trial has its own start, a few millimetres to centimetres away (0.02 rad per joint)
    moved = [np.linalg.norm(eef(noisy, k) - eef(still, k)) for k in keys]
    assert all(1e-3 < m < 0.08 for m in moved), moved
    assert np.linalg.norm(eef(noisy, keys[0]) - eef(noisy, keys[1])) > 1e-3
    # the noise is drawn after the objects: the same placements as the noise-free recording
    for k, p in zip(keys, wide["poses"]):
        assert distance(noisy.first[k], p) < 0.01, k


def test_recording_keeps_placements_and_passes_the_heldout_check(wide, tmp_path):
    out = tmp_path / "ds"
    record_dataset(PoseSpy(), _spec(2, cameras=True, max_steps=4), out, options=RecordOptions(keep_failures=True),
                   progress=False)
    ds = LeRobotDataset(out)
    rows = recorded_placements(ds)
    assert [r["key"] for r in rows] == ["libero_object/0/0", "libero_object/0/1"]
    for r, want in zip(rows, wide["poses"]):
        assert r["kind"] == "wide" and r["seed"] == 1000 and r["placement"] == json.loads(json.dumps(want))
    verdict = check_heldout(out)
    assert verdict["ok"] and verdict["episodes"] == 2 and verdict["min_distance_to_eval_m"] > 0.01
    # per object (target and container included); at the nearest placement pair every object is
    # within the largest-over-objects distance, so each object's own nearest is at most that
    per = verdict["nearest_per_object_m"]
    assert {"alphabet_soup_1", "basket_1"} <= set(per)
    assert max(per.values()) <= verdict["min_distance_to_eval_m"] + 1e-5
    official_rec = tmp_path / "official"
    record_dataset(PoseSpy(), _spec(1, placements=None, cameras=True, max_steps=4), official_rec,
                   options=RecordOptions(keep_failures=True), progress=False)
    bad = check_heldout(official_rec)
    assert not bad["ok"] and "libero_object/0/0" in {h["eval_key"] for h in bad["coincidences"]}


def test_rendering_changes_no_simulated_outcome(tmp_path):
    """The same actions with and without camera rendering end in bitwise the same MuJoCo state,
    which is why compare pairs folders that differ only in render_cameras."""
    from wamcore.eval.policies import ZeroPolicy
    from wamcore.eval.stats import compare_folders

    class Wiggle(ZeroPolicy):  # moves the arm, so a physics difference would show
        def predict(self, obs):
            out = super().predict(obs)
            out[..., 0] = 0.5 * np.sin(obs.steps[:, None] + np.arange(self.horizon))
            out[..., 6] = np.where(obs.steps[:, None] % 16 < 8, -1.0, 1.0)
            return out

    spec = _spec(2, placements=None, max_steps=24)
    run_eval(Wiggle(), spec, tmp_path / "off", workers=1, progress=False)
    run_eval(Wiggle(), spec.model_copy(update={"render_cameras": True}), tmp_path / "on", workers=1, progress=False)
    rows = {d: [json.loads(x) for x in (tmp_path / d / "results.jsonl").read_text().splitlines()] for d in ("on", "off")}
    assert [r["state_sha256"] for r in rows["on"]] == [r["state_sha256"] for r in rows["off"]]
    assert compare_folders(tmp_path / "on", tmp_path / "off")["ignored_spec_differences"] == ["render_cameras"]
