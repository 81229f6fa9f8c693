"""The episode state machine: waiting for objects to settle, banning a failed rim side on retry."""

import math

import numpy as np

from expert_helpers import bowl_body, place_scene, priv_with
from wamcore.scripted.grasps import grasp_plan
from wamcore.scripted.policy import SETTLE_WAIT_STEPS, Episode, restart_mem, settled


def test_failed_side_is_banned_on_retry():
    priv = priv_with({"bowl": bowl_body([-0.1, 0.0, 0.9])})
    mem = {"grasp": grasp_plan(priv, "bowl"), "place": {}}
    first = mem["grasp"]["ang"]
    restart_mem(mem)
    assert "grasp" not in mem and mem["_banned"] == [first]
    again = grasp_plan(priv, "bowl", mem["_banned"])
    d = abs((again["ang"] - first + math.pi) % (2 * math.pi) - math.pi)
    assert d >= 0.6


def test_planning_waits_until_objects_come_to_rest():
    ep = Episode(horizon=8)
    out = ep.plan(place_scene(bowl_vel=(0.0, 0.1, -0.05)), step=0)  # still tipping
    assert ep.skills is None and ep.status == "running"
    assert np.all(out[:, :6] == 0) and np.all(out[:, 6] == -1.0)  # holds still, gripper open
    # at rest: plans and moves towards the bowl
    out = ep.plan(place_scene(), step=8)
    assert ep.skills is not None and np.abs(out[:, :3]).max() > 0.1
    # a fixture in motion (a drawer swinging) does not hold planning up
    scene = place_scene()
    scene["bodies"]["plate"].update(is_fixture=True, lin_vel=np.array([0.5, 0.0, 0.0]), ang_vel=np.zeros(3))
    assert settled(scene)
    # and an object that never settles is planned on after SETTLE_WAIT_STEPS
    ep = Episode(horizon=8)
    ep.plan(place_scene(bowl_vel=(0.0, 0.0, 0.2)), step=SETTLE_WAIT_STEPS - 8)
    assert ep.skills is None
    ep.plan(place_scene(bowl_vel=(0.0, 0.0, 0.2)), step=SETTLE_WAIT_STEPS)
    assert ep.skills is not None


def test_executing_part_of_a_chunk_equals_planning_that_many_actions():
    """Recording with ``actions_per_chunk`` 1 runs one action of each 8-action chunk. A phase
    restart late in the look-ahead (the approach's 60-step timeout) clears the skill's memory;
    the next plan must start from the memory the executed action left, as a 1-action plan does."""
    scene = place_scene()  # the arm never moves in this snapshot: the approach times out and restarts
    long, short = Episode(horizon=8), Episode(horizon=1)
    restarts, prev_count = 0, 0
    for step in range(8, 8 + 400):
        a = long.plan(scene, step)[0]
        b = short.plan(scene, step)[0]
        np.testing.assert_array_equal(a, b, err_msg=f"step {step}")
        first, one = long.planned[0], short.planned[0]  # the track after the executed action
        assert (first.phase, first.count) == (one.phase, one.count)
        restarts += step > 9 and first.count < prev_count
        prev_count = first.count
    assert restarts >= 2  # the scene did exercise the restart inside a look-ahead
