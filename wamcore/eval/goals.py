"""Recording with another goal object than the task's (issue 40: instructions that override the
scene).

In libero_object each task's scene has its own objects, so the scene alone often tells the task.
A recording with ``goals`` set names, in a share of its trials, another movable object of the same
scene: the task's goal predicate and its instruction are rewritten for that trial ("pick up the
milk and place it in the basket" in the soup's scene), so the simulator's own success check and
the scripted demonstrator, which reads the goal, follow it. The (scene, named object) pairs of
LIBERO-PRO's ``libero_object_task`` are the test of instruction grounding, so no trial draws them.
What reads LIBERO's files (the held-out pairs, a scene's goal and objects, the check of a spec) is
in :mod:`wamcore.eval.libero_env`; the check of a recording in :mod:`wamcore.eval.heldout`.
"""

from __future__ import annotations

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
    said = target_span(instruction, target, where)
    return ([[obj if a == target else a for a in g] for g in goal_state],
            instruction[:said.start()] + phrase(obj) + instruction[said.end():])


def target_span(instruction: str, target: str, where: str):
    """Where ``instruction`` names ``target`` (a regex match), or an error naming the field."""
    import re

    found = re.search(rf"\b{re.escape(phrase(target))}\b", instruction)
    if found is None:
        raise GoalError(f"goals: the instruction of {where} ({instruction!r}) does not name its target as "
                        f"{phrase(target)!r}, so it cannot be rewritten to name another object")
    return found
