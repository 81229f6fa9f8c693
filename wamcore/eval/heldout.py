"""The held-out check of a recording, run in the simulator: each recorded placement against the
official init states of the evaluation suites (:mod:`wamcore.eval.placements` has the
placement draws and the comparison itself)."""

from __future__ import annotations

import json
from typing import Any, Sequence

import numpy as np

from wamcore.data.lerobot import LeRobotDataset
from wamcore.eval.goals import HELD_OUT_SUITE
from wamcore.eval.libero_env import LiberoTaskEnv
from wamcore.eval.placements import (
    COINCIDE_TOL,
    EVAL_SUITES,
    coincidences,
    distance,
    movable_objects,
    poses_from_state,
    recorded_placements,
)
from wamcore.eval.spec import EvalSpec, SuiteSpec, upstream_max_steps


def describe_task(eval_spec_json: str, suite: str, task: int) -> dict[str, Any]:
    """Per trial of ``suite``/``task`` under the eval spec: the placement's object poses.

    Runs a LIBERO env without cameras (call it in a spawned process: it imports MuJoCo)."""
    spec = EvalSpec.model_validate_json(eval_spec_json).model_copy(update={"render_cameras": False})
    env = LiberoTaskEnv(spec, suite, task)
    try:
        objects = movable_objects(env.env)
        return {"suite": suite, "task": task, "objects": sorted(objects),
                "kind": "official" if spec.placements is None else spec.placements.kind,
                "seed": None if spec.placements is None else spec.placements.seed,
                "poses": [poses_from_state(s, objects) for s in env.init_states[: spec.trials_per_task]]}
    finally:
        env.close()


def describe(spec, suite: str, task: int, mujoco_gl: str = "egl") -> dict[str, Any]:
    """:func:`describe_task` in a fresh spawned process (MuJoCo never enters the caller)."""
    import multiprocessing as mp
    import os
    from concurrent.futures import ProcessPoolExecutor

    os.environ.setdefault("MUJOCO_GL", mujoco_gl)
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
        return pool.submit(describe_task, spec.model_dump_json(), suite, task).result()


def official_spec(suite: str, task: int):
    return EvalSpec(suites=(SuiteSpec(name=suite, tasks=(task,), max_steps=upstream_max_steps(suite)),),
                    render_cameras=False, hard_reset=False)


def per_object_nearest(recorded: Sequence[dict[str, Any]], references: dict[tuple[str, int], list[dict]]
                       ) -> dict[str, float]:
    """Per object: the smallest x-y distance (metres) between its place in any recorded placement
    and in any official init state of the same task. The target and the container each get a
    number: the largest-over-objects :func:`distance` can hide an object that does not move."""
    import math

    out: dict[str, float] = {}
    for r in recorded:
        for (_, task), states in references.items():
            if task != r["task"]:
                continue
            for ref in states:
                for name in set(r["placement"]) & set(ref):
                    d = math.dist(r["placement"][name][:2], ref[name][:2])
                    out[name] = min(out.get(name, math.inf), d)
    return {k: round(v, 5) for k, v in sorted(out.items())}


def check_heldout(dataset_root, eval_suites: Sequence[str] = EVAL_SUITES, tol: float = COINCIDE_TOL,
                  mujoco_gl: str = "egl") -> dict[str, Any]:
    """Compare every recorded placement of ``dataset_root`` with the official init states of the
    same task in ``eval_suites``, and every episode's goal with the (scene, named object) pairs of
    ``libero_object_task`` (wamcore.eval.goals). ``ok`` is true when nothing coincides."""
    ds = LeRobotDataset(dataset_root)
    rec = recorded_placements(ds)
    goal_hits = recorded_goal_pairs(ds, HELD_OUT_SUITE)
    tasks = sorted({r["task"] for r in rec})
    refs, nearest = {}, {}
    for suite in eval_suites:
        for t in tasks:
            refs[(suite, t)] = describe(official_spec(suite, t), suite, t, mujoco_gl)["poses"]
    for r in rec:
        d = min(distance(r["placement"], p) for (s, t), ps in refs.items() if t == r["task"] for p in ps)
        nearest[r["key"]] = round(d, 5)
    hits = coincidences(rec, refs, tol)
    return {"dataset": str(dataset_root), "episodes": len(rec), "eval_suites": list(eval_suites), "tasks": tasks,
            "tol_m": tol, "coincidences": hits, "held_out_goal_pairs": goal_hits, "ok": not hits and not goal_hits,
            "nearest_per_object_m": per_object_nearest(rec, refs),
            "min_distance_to_eval_m": min(nearest.values()) if nearest else None,
            "median_distance_to_eval_m": float(np.median(list(nearest.values()))) if nearest else None}


def recorded_goal_pairs(dataset, held_out_suite: str = HELD_OUT_SUITE) -> list[str]:
    """The episodes of a recording that name a held-out (scene, object) pair of ``held_out_suite``
    (``suite/task/trial names object``); episodes recorded without ``goals`` name their task's
    own target, which is checked as well. Episodes without a ``suite`` (not recorded from LIBERO)
    name no scene and are passed over."""
    from wamcore.eval.libero_env import _suite, _suite_names, held_out_pairs, task_targets

    held = held_out_pairs(held_out_suite)
    known = set(_suite_names())
    files: dict[tuple[str, int], str] = {}
    hits = []
    for e in dataset.episodes:
        if "suite" not in e:
            continue
        suite, task = str(e["suite"]), int(e.get("task_id", -1))
        if (suite, task) not in files:
            if suite not in known:
                raise ValueError(f"{getattr(dataset, 'root', 'recording')}: episode {e.get('key', '?')} names the "
                                 f"suite {suite!r}, which LIBERO does not have")
            files[(suite, task)] = _suite(suite).get_task(task).bddl_file
        named = json.loads(e["goal_objects"]) if "goal_objects" in e else None
        if named is None:  # the task's own goal
            named = task_targets(suite, task)
        hits += [f"{suite}/{task}/{e.get('trial', '?')} names {o}" for o in named if (files[(suite, task)], o) in held]
    return hits
