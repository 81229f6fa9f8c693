"""Rim grasp geometry on synthetic scenes: tilt, obstacles, reach, and retry bookkeeping."""

import math

import numpy as np

from wamcore.experts.policy import (
    MAX_REACH,
    _base_center,
    _expmap,
    _finger_cost,
    _grasp_plan,
    _restart_mem,
    _rim_point,
)


def _bowl(pos, mat=np.eye(3), radius=0.055, height=0.05):
    return {"pos": np.asarray(pos, float), "mat": np.asarray(mat, float), "quat": np.array([1.0, 0, 0, 0]),
            "bbox_lo": np.array([-radius, -radius, 0.0]), "bbox_hi": np.array([radius, radius, height]),
            "is_fixture": False, "joint_qpos": np.zeros(0), "geom_boxes": np.zeros((0, 6))}


def _priv(bodies, eef=(-0.2, 0.0, 1.1)):
    return {"bodies": bodies, "eef_pos": np.asarray(eef, float),
            "eef_mat": np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]),
            "robot_base_pos": np.array([-0.66, 0.0, 0.91])}


def test_rim_point_upright_and_tilted():
    priv = _priv({"bowl": _bowl([0.0, 0.0, 0.9])})
    p = _rim_point(priv, "bowl", 0.0)
    np.testing.assert_allclose(p, [0.055 - 0.012, 0.0, 0.95], atol=1e-9)
    # Tilted 0.3 rad about y: the +x rim drops, the -x rim rises, by about r*sin(0.3).
    tilt = _expmap(np.array([0.0, 0.3, 0.0]))
    priv = _priv({"bowl": _bowl([0.0, 0.0, 0.9], tilt)})
    lo, hi = _rim_point(priv, "bowl", 0.0)[2], _rim_point(priv, "bowl", math.pi)[2]
    assert hi - lo > 2 * 0.043 * math.sin(0.3) * 0.95
    np.testing.assert_allclose(_base_center(priv, "bowl"), [0.0, 0.0, 0.9], atol=1e-9)


def test_finger_cost_sees_a_wall_only_on_its_side():
    wall = np.array([[0.04, -0.1, 0.85, 0.06, 0.1, 1.0]])  # thin wall at x = 0.04..0.06
    p, z = np.array([0.0, 0.0]), 0.92
    assert _finger_cost(wall, p, z, np.array([1.0, 0.0]), inner=False) > 1.0  # finger in the wall
    assert _finger_cost(wall, p, z, np.array([-1.0, 0.0]), inner=False) == 0.0
    assert _finger_cost(wall, p, z, np.array([-1.0, 0.0]), inner=True) > 1.0  # the other finger


def test_rim_side_avoids_obstacle_and_reach_limit():
    bowl = _bowl([-0.1, 0.0, 0.9])
    box = _bowl([-0.1, 0.0, 0.9])
    # Without obstacles the side facing the gripper (-x) is cheapest ...
    g = _grasp_plan(_priv({"bowl": bowl}), "bowl")
    assert math.cos(g["ang"]) < -0.9, g
    # ... a box hugging that side moves the grasp away from it.
    box["geom_boxes"] = np.array([[-0.26, -0.1, 0.85, -0.165, 0.1, 1.0]])
    g = _grasp_plan(_priv({"bowl": bowl, "box": box}), "bowl")
    assert math.cos(g["ang"]) > -0.5, g
    # A bowl at the edge of the reach: the chosen side faces the robot.
    far = _bowl([MAX_REACH - 0.66 + 0.03, 0.0, 0.9])
    g = _grasp_plan(_priv({"bowl": far}), "bowl")
    assert math.cos(g["ang"]) < 0, g
    assert np.linalg.norm(g["xy"] - np.array([-0.66, 0.0])) <= MAX_REACH + 1e-6


def test_failed_side_is_banned_on_retry():
    priv = _priv({"bowl": _bowl([-0.1, 0.0, 0.9])})
    mem = {"grasp": _grasp_plan(priv, "bowl"), "place": {}}
    first = mem["grasp"]["ang"]
    _restart_mem(mem)
    assert "grasp" not in mem and mem["_banned"] == [first]
    again = _grasp_plan(priv, "bowl", mem["_banned"])
    d = abs((again["ang"] - first + math.pi) % (2 * math.pi) - math.pi)
    assert d >= 0.6
