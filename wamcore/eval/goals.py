"""Recording with another goal object than the task's (issue 40: instructions that override the
scene).

In libero_object each task's scene has its own objects, so the scene alone often tells the task.
A recording with ``goals`` set names, in a share of its trials, another movable object of the same
scene: the task's goal predicate and its instruction are rewritten for that trial ("pick up the
milk and place it in the basket" in the soup's scene), so the simulator's own success check and
the scripted demonstrator, which reads the goal, follow it. The (scene, named object) pairs of
LIBERO-PRO's ``libero_object_task`` are the test of instruction grounding, so no trial draws them.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
from pydantic import Field

from wamcore.specs import StrictModel

#: the suite whose (scene, named object) pairs no recording may contain
HELD_OUT_SUITE = "libero_object_task"


class GoalSpec(StrictModel):
    """Trials that name another object of the scene; part of the eval spec when set."""

    #: the share of trials (each draws it) whose goal names another object than the task's
    fraction: float = Field(gt=0.0, le=1.0)
    seed: int = Field(default=2000, ge=1000, description="goal seed, apart from the placement seeds")
    #: the objects a trial may name (BDDL names such as "milk_1"); empty: every movable object of
    #: the scene other than the task's target and its container
    objects: tuple[str, ...] = ()
    #: the suite whose (scene, named object) pairs are never drawn (None: none held out)
    held_out: str | None = HELD_OUT_SUITE


class GoalError(ValueError):
    """A goal override the scene or the demonstrator cannot take; the message names the field."""


def phrase(obj: str) -> str:
    """How LIBERO's instructions name an object: ``alphabet_soup_1`` -> ``alphabet soup``."""
    base = obj.rsplit("_", 1)[0] if obj.rsplit("_", 1)[-1].isdigit() else obj
    return base.replace("_", " ")


def single_goal(goal_state: list[list[str]], movable: list[str], where: str) -> tuple[str, str, str]:
    """(predicate, target, region) of a task whose goal is one object put in or on a region."""
    if len(goal_state) != 1 or len(goal_state[0]) != 3 or goal_state[0][0].lower() not in ("in", "on") \
            or goal_state[0][1] not in movable:
        raise GoalError(f"goals: {where} has the goal {goal_state}; another goal object is supported for one "
                        "movable object put in or on a region only")
    pred, target, region = goal_state[0]
    return pred, target, region


def held_out_pairs(suite: str | None) -> set[tuple[str, str]]:
    """The (BDDL file name, named object) of every task of ``suite``: its scenes keep the base
    task's file name, and its goal names another object."""
    if suite is None:
        return set()
    from wamcore.eval.libero_env import _suite

    s = _suite(suite)
    return {(s.get_task(i).bddl_file, obj) for i in range(s.n_tasks) for obj in _task_targets(suite, i)}


def candidates(spec: GoalSpec, bddl_file: str, target: str, region: str, movable: list[str],
               held_out: set[tuple[str, str]], where: str) -> list[str]:
    """The objects a trial of this scene may name instead of ``target``."""
    scene = [o for o in movable if o != target and not region.startswith(o + "_")]  # not the container
    pool = [o for o in scene if not spec.objects or o in spec.objects]
    if not pool:
        raise GoalError(f"goals.objects: none of {list(spec.objects)} is a movable object of {where} other than "
                        f"its target and container (it has {sorted(scene)})")
    left = [o for o in pool if (bddl_file, o) not in held_out]
    if not left:
        raise GoalError(f"goals.objects: every object {where} may name ({pool}) is a held-out (scene, named "
                        f"object) pair of {spec.held_out} (goals.held_out)")
    return left


def goal_for_trial(spec: GoalSpec, task: int, trial: int, target: str, pool: list[str]) -> str:
    """The object trial ``trial`` of ``task`` names (the task's own ``target`` in 1 - fraction)."""
    rng = np.random.default_rng([spec.seed, task, trial])
    if rng.random() >= spec.fraction:
        return target
    return pool[int(rng.integers(len(pool)))]


def rewrite(goal_state: list[list[str]], instruction: str, target: str, obj: str, where: str) -> tuple[list, str]:
    """The goal and instruction with ``target`` replaced by ``obj``."""
    if obj == target:
        return [list(g) for g in goal_state], instruction
    said = _named(instruction, target, where)
    return ([[obj if a == target else a for a in g] for g in goal_state],
            instruction[:said.start()] + phrase(obj) + instruction[said.end():])


def _named(instruction: str, target: str, where: str):
    import re

    found = re.search(rf"\b{re.escape(phrase(target))}\b", instruction)
    if found is None:
        raise GoalError(f"goals: the instruction of {where} ({instruction!r}) does not name its target as "
                        f"{phrase(target)!r}, so it cannot be rewritten to name another object")
    return found


def recorded_goal_pairs(dataset, held_out_suite: str = HELD_OUT_SUITE) -> list[str]:
    """The episodes of a recording that name a held-out (scene, object) pair of ``held_out_suite``
    (``suite/task/trial names object``); episodes recorded without ``goals`` name their task's
    own target, which is checked as well. Episodes without a ``suite`` (not recorded from LIBERO)
    name no scene and are passed over."""
    from wamcore.eval.libero_env import _suite, _suite_names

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
            named = _task_targets(suite, task)
        hits += [f"{suite}/{task}/{e.get('trial', '?')} names {o}" for o in named if (files[(suite, task)], o) in held]
    return hits


def _task_targets(suite: str, task: int) -> list[str]:
    import os
    import re

    from libero.libero import get_libero_path

    from wamcore.eval.libero_env import _suite

    t = _suite(suite).get_task(task)
    with open(os.path.join(get_libero_path("bddl_files"), t.problem_folder, t.bddl_file)) as f:
        text = f.read()
    return re.findall(r"\((?:In|On)\s+(\S+)\s", text[text.index("(:goal"):], flags=re.IGNORECASE)


def scene_goal(task) -> tuple[list[list[str]], list[str]]:
    """(goal predicates, movable objects) of a LIBERO task, from its BDDL file (no simulator)."""
    import os

    from libero.libero import get_libero_path
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    pp = robosuite_parse_problem(os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file))
    movable = [o for names in pp["objects"].values() for o in names]
    return [[str(a) for a in g] for g in pp["goal_state"]], movable


def check_goals(spec, refs) -> None:
    """Every task of the spec can take the goal override (``spec.goals``), before anything runs:
    its goal is one object put somewhere, and it has an object to name that is not held out."""
    from wamcore.eval.libero_env import _suite

    if spec.goals is None:
        return
    held = held_out_pairs(spec.goals.held_out)
    for ref in refs:
        task = _suite(ref.suite).get_task(ref.task)
        where = f"{ref.suite} task {ref.task}"
        goal, movable = scene_goal(task)
        _, target, region = single_goal(goal, movable, where)
        candidates(spec.goals, task.bddl_file, target, region, movable, held, where)
        _named(ref.instruction, target, where)
