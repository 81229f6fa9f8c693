"""The expert solves real episodes and finishes the motion after the goal fires."""

from wamcore.experts.policy import make_expert_policy
from wamcore.experts.rollout import run_episode


def _check(r):
    assert r.success, (r.expert_status, r.reason)
    assert r.gripper_open_after_success
    assert r.retreated_after_success
    assert r.expert_status == "done"


def test_solves_libero_object_episode(object_env):
    env, task, init = object_env
    _check(run_episode(env, make_expert_policy(), "libero_object", 0, task.language, init[0], 0))


def test_solves_libero_spatial_episode(spatial_env):
    env, task, init = spatial_env
    _check(run_episode(env, make_expert_policy(), "libero_spatial", 0, task.language, init[0], 0))


def test_turns_on_the_stove():
    # libero_goal 7 "turn on the stove": grasp the knob's handle, twist it past 0.5 rad.
    from wamcore.experts.privileged import extract
    from wamcore.experts.rollout import make_env

    env, task, init = make_env("libero_goal", 7)
    try:
        r = run_episode(env, make_expert_policy(), "libero_goal", 7, task.language, init[0], 0)
        _check(r)
        knob = [j for j in extract(env)["bodies"]["flat_stove_1"]["joints"] if j["type"] == "hinge"][0]
        assert knob["qpos"] >= 0.5
    finally:
        env.close()
