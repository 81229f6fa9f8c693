"""Scripted experts for LIBERO that plan from privileged simulator state.

The expert reads the task goal (BDDL goal predicates) and object poses from
``ObservationBatch.privileged`` (made by :func:`wamcore.experts.privileged.extract`) and
drives robosuite's OSC_POSE delta controller: action = (dx, dy, dz, drx, dry, drz, grip),
each in [-1, 1]; the controller scales position by 0.05 m and rotation by 0.5 rad
(world-frame axis-angle) per unit; grip -1 opens, +1 closes.

Each episode runs a state machine of skills (pick-and-place, ...), each a list of
phases (move to a pose, close/open the gripper). A chunk of ``horizon`` actions is
planned by rolling the phases forward on a predicted end-effector track; the next
``predict`` works out from ``obs.steps`` how many of those actions were executed and
re-anchors on the measured state. Every skill ends with release and retreat, so the
motion finishes cleanly even when the goal predicate fires earlier.

Grasps: objects narrower than the open fingers are taken across their narrow side; wide
open ones (bowls, plates) by the rim, on the side whose fingers clear every other collision
geom, that the arm can reach both at the object and where it will be set down, and that
has not failed before in this episode (a stalled or missed try bans its side). The rim
point is computed in the body frame, so it follows a tilted or sliding bowl.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

EXTRACTOR = "wamcore.experts.privileged:extract"

# Measured on LIBERO (robosuite 1.4 OSC_POSE, kp=150, 20 Hz): end-effector travel per
# step per unit action, used to predict the track inside a chunk.
ROT_PER_UNIT = 0.06  # rad / step
POS_SCALE = 0.05  # m per unit action: the OSC goal offset
# The arm tracks the OSC goal like a critically damped spring (kp = 150 per unit mass);
# predicting that lag and momentum keeps chunks from overshooting.
KP = 150.0
KD = 2.0 * math.sqrt(KP)
CONTROL_DT, SUBSTEPS = 0.05, 25


def _predict_step(pos: np.ndarray, vel: np.ndarray, a_pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    goal = pos + POS_SCALE * a_pos
    dt = CONTROL_DT / SUBSTEPS
    x, v = pos.copy(), vel.copy()
    for _ in range(SUBSTEPS):
        v = v + (KP * (goal - x) - KD * v) * dt
        x = x + v * dt
    return x, v
OPEN, CLOSE = -1.0, 1.0

# Goal predicates this expert plans for. Anything else makes the episode "unsupported".
SUPPORTED_PREDICATES = ("on", "in", "turnon", "turnoff", "close", "open")

# Status strings returned by ScriptedExpert.status().
RUNNING, DONE, UNSUPPORTED, FAILED = "running", "done", "unsupported", "failed"


class UnsupportedTask(Exception):
    """The goal needs a skill this expert does not have."""


# ----------------------------------------------------------------------------- geometry


def _rotvec(r: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix."""
    cos = float(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))
    ang = math.acos(cos)
    if ang < 1e-6:
        return np.zeros(3)
    if math.pi - ang < 1e-4:
        # Near 180 degrees: axis from the diagonal.
        axis = np.sqrt(np.maximum((np.diag(r) + 1.0) / 2.0, 0.0))
        k = int(np.argmax(axis))
        sign = np.sign(r[k] + r[:, k])
        sign[k] = 1.0
        axis = axis * np.where(sign == 0, 1.0, sign)
        return axis / np.linalg.norm(axis) * ang
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return w / (2.0 * math.sin(ang)) * ang


def _expmap(v: np.ndarray) -> np.ndarray:
    ang = float(np.linalg.norm(v))
    if ang < 1e-9:
        return np.eye(3)
    k = v / ang
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(ang) * kx + (1 - math.cos(ang)) * kx @ kx


def _down_mat(yaw: float) -> np.ndarray:
    """Gripper pointing down with its finger (closing) axis at ``yaw`` in the xy plane."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


def _hand_mat(yaw: float, pitch: float, d: np.ndarray) -> np.ndarray:
    """``_down_mat(yaw)`` with the approach axis tilted by ``pitch`` towards the horizontal
    direction ``d``: fingertips leading, the wrist and forearm trailing behind them."""
    d = np.asarray(d, dtype=np.float64)[:2]
    d = d / (np.linalg.norm(d) + 1e-12)
    return _expmap(np.array([d[1], -d[0], 0.0]) * pitch) @ _down_mat(yaw)


def _yaw_of(mat: np.ndarray) -> float:
    """Yaw of a hand pointing down. A hand turned far from down (after pulling a drawer
    handle face-on) gets the yaw of the nearest down orientation, so turning back is the
    shortest rotation rather than a wrist twist to its limit."""
    if mat[2, 2] > -0.7:
        return math.atan2(mat[0, 1] + mat[1, 0], mat[0, 0] - mat[1, 1])
    return math.atan2(mat[1, 0], mat[0, 0])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _closest_yaw(yaw: float, ref: float) -> float:
    """The yaw equivalent to ``yaw`` modulo pi (the gripper is symmetric) nearest ``ref``."""
    best = yaw
    for k in range(-2, 3):
        cand = yaw + k * math.pi
        if abs(_wrap(cand - ref)) < abs(_wrap(best - ref)):
            best = cand
    return ref + _wrap(best - ref)


@dataclass
class Box:
    """World-frame view of a body: position, rotation, and its collision box."""

    pos: np.ndarray
    mat: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    @property
    def center(self) -> np.ndarray:
        return self.pos + self.mat @ ((self.lo + self.hi) / 2)

    @property
    def half(self) -> np.ndarray:
        return np.abs(self.mat) @ ((self.hi - self.lo) / 2)

    @property
    def top(self) -> float:
        return float(self.center[2] + self.half[2])

    @property
    def bottom(self) -> float:
        return float(self.center[2] - self.half[2])

    def horizontal_axes(self) -> list[tuple[np.ndarray, float]]:
        """Body axes lying (mostly) horizontal, with the body's half extent along each."""
        half_local = (self.hi - self.lo) / 2
        out = []
        for i in range(3):
            ax = self.mat[:, i]
            if abs(ax[2]) < 0.7:
                d = ax[:2] / (np.linalg.norm(ax[:2]) + 1e-9)
                out.append((d, float(half_local[i])))
        return out


def _box(priv: dict[str, Any], name: str) -> Box:
    b = priv["bodies"][name]
    return Box(np.asarray(b["pos"]), np.asarray(b["mat"]), np.asarray(b["bbox_lo"]),
               np.asarray(b["bbox_hi"]))


# ----------------------------------------------------------------------------- phases


@dataclass
class Phase:
    """One segment of a skill.

    ``target(priv, mem)`` returns (position, yaw) for a move; ``grip`` is the gripper
    command held during the phase; ``steps`` makes it a timed phase (gripper actuation,
    settling); ``tol`` ends a move when the end effector is that close.
    """

    name: str
    grip: float
    target: Callable[[dict[str, Any], dict[str, Any]], tuple[np.ndarray, float]] | None = None
    steps: int = 0
    tol: float = 0.01
    speed: float = 1.0
    on_enter: Callable[[dict[str, Any], dict[str, Any]], None] | None = None
    check: Callable[[dict[str, Any], dict[str, Any]], str | None] | None = None
    # Precise moves end only when the measured pose (at a chunk start) is within tol;
    # inside a chunk the predicted track merely holds there.
    confirm: bool = False
    # Ends the move when the arm has stopped short of the goal (object resting on a surface).
    stall_ok: bool = False
    # Integral action against the OSC's steady-state offset (grasp moves; with a load it
    # only adds overshoot).
    integrate: bool = False
    # With z_tol, ``tol`` bounds the horizontal error only and z_tol the height: above a
    # grasp the height matters little, and high up the arm sags a few cm.
    z_tol: float | None = None


@dataclass
class _Track:
    """Internal state that is rolled forward action by action."""

    skill: int = 0
    phase: int = 0
    count: int = 0  # steps spent in the phase
    entered: bool = False
    measured: bool = False  # pos/mat are the measured pose (chunk start), not predicted
    pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mat: np.ndarray = field(default_factory=lambda: np.eye(3))
    # Integral of the measured error while the arm rests short of a goal: far out or high up
    # the OSC settles a few cm off, and a pure P command then never arrives.
    integ: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def copy(self) -> "_Track":
        return _Track(self.skill, self.phase, self.count, self.entered, self.measured,
                      self.pos.copy(), self.vel.copy(), self.mat.copy(), self.integ.copy())


# ----------------------------------------------------------------------------- skills


# Panda hand with open fingers, around the grasp point (eef site between the pads), in the
# frame (u: finger closing axis, v: across it, z): finger pads at u = +-0.045.
_FINGER_U = (0.035, 0.045, 0.055)
_FINGER_V = (-0.01, 0.0, 0.01)
_FINGER_Z = (-0.012, 0.01, 0.035, 0.06)
# Horizontal reach from the robot base beyond which the arm stalls with the gripper down
# (measured: 0.75 m reached, 0.81 m not, at table height).
MAX_REACH = 0.76
FAR_REACH = 0.70  # beyond this, moves brake from further out
REACH_SOFT = 0.73  # beyond this, far moves overshoot and a rim grasp point is pulled in
BRAKE_MIN_SPEED = 0.1  # m/s: slower than this, far moves do not brake
EMPTY_GRIP = 0.0015  # m: finger opening below which the gripper holds nothing
APPROACH_SHORT = 0.025  # m: far approaches stop this much short (see _short_of_reach)
MIN_REACH = 0.33  # closer in, the wrist cannot point down at table height


def _world_half(obbs: np.ndarray) -> np.ndarray:
    """World-axis half extents (n, 3) of oriented boxes (n, 15)."""
    return np.einsum("nij,nj->ni", np.abs(obbs[:, 3:12].reshape(-1, 3, 3)), obbs[:, 12:])


def _as_obbs(boxes: np.ndarray) -> np.ndarray:
    """Oriented boxes (n, 15): centre, rotation row-major, half extents; axis-aligned rows
    (n, 6: lo xyz, hi xyz) are converted."""
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.size == 0:
        return np.zeros((0, 15))
    if boxes.shape[-1] == 15:
        return boxes.reshape(-1, 15)
    boxes = boxes.reshape(-1, 6)
    eye = np.tile(np.eye(3).ravel(), (len(boxes), 1))
    return np.concatenate([(boxes[:, :3] + boxes[:, 3:]) / 2, eye, (boxes[:, 3:] - boxes[:, :3]) / 2], axis=1)


def _obb_distance(obbs: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Distance (P, N) from each point to each oriented box (0 inside)."""
    rot = obbs[:, 3:12].reshape(-1, 3, 3)
    local = np.einsum("nji,pnj->pni", rot, pts[:, None, :] - obbs[None, :, :3])
    return np.linalg.norm(np.maximum(np.abs(local) - obbs[None, :, 12:], 0.0), axis=-1)


def _base_xy(priv: dict[str, Any]) -> np.ndarray:
    """The robot base in the table plane (LIBERO's default mount when the state lacks it)."""
    return np.asarray(priv.get("robot_base_pos", np.array([-0.66, 0.0, 0.9])))[:2]


def _obstacle_boxes(priv: dict[str, Any], exclude: str) -> np.ndarray:
    """Oriented boxes of every other body's collision geoms, less those around ``exclude``'s
    centre (a container's own box says nothing about where its walls are)."""
    rows = [_as_obbs(b["geom_obbs"] if "geom_obbs" in b else b.get("geom_boxes", np.zeros((0, 6))))
            for n, b in priv["bodies"].items() if n != exclude]
    boxes = np.concatenate(rows) if rows else np.zeros((0, 15))
    if exclude in priv["bodies"] and len(boxes):
        c = _box(priv, exclude).center
        boxes = boxes[_obb_distance(boxes, c[None])[0] > 0.0]
    return boxes


def _finger_cost(boxes: np.ndarray, p: np.ndarray, z: float, u: np.ndarray, inner: bool) -> float:
    """Collision penalty of the open fingers at grasp point (p, z) closing along ``u``;
    ``boxes`` oriented (n, 15) or axis-aligned (n, 6).

    ``inner`` also checks the finger on the -u side. For rim grasps that finger goes inside
    the object, which is not among ``boxes``, but another body can overhang it (a bowl in a
    drawer, under the cabinet top)."""
    boxes = _as_obbs(boxes)
    if boxes.size == 0:
        return 0.0
    v = np.array([-u[1], u[0]])
    pts = []
    for sgn in ((1.0, -1.0) if inner else (1.0,)):
        for a in _FINGER_U:
            for b in _FINGER_V:
                xy = p + sgn * a * u + b * v
                for dz in _FINGER_Z:
                    pts.append((xy[0], xy[1], z + dz))
    dist = _obb_distance(boxes, np.asarray(pts)).min(axis=1)
    # near misses cost a little, a finger inside a geom a lot (more than any reach cost)
    return float(np.sum(np.maximum(0.02 - dist, 0.0)) * 60.0 + 2.0 * np.sum(dist < 0.002))


def _reach_cost(priv: dict[str, Any], p: np.ndarray, limit: float = MAX_REACH) -> float:
    base = _base_xy(priv)
    r = float(np.linalg.norm(p - base))
    return 20.0 * (max(r - limit, 0.0) + max(MIN_REACH - r, 0.0))


def _soft_reach(z: float) -> float:
    """REACH_SOFT at table height, less higher up (a bowl on the cabinet: the arm locked up
    at 0.75 m out and 1.24 m high with the gripper down)."""
    return REACH_SOFT - 0.25 * max(z - 1.0, 0.0)


def _within_reach(priv: dict[str, Any], target: np.ndarray, margin: float = 0.01,
                  max_pull: float = 0.015) -> np.ndarray:
    """``target`` pulled towards the robot base (by at most ``max_pull``: LIBERO's On needs the
    centres within 3 cm) so that its horizontal reach is at most MAX_REACH - margin: a
    stretched arm commanded further out hits a joint limit and freezes."""
    base = _base_xy(priv)
    d = target[:2] - base
    r = float(np.linalg.norm(d))
    limit = MAX_REACH - margin
    if r <= limit:
        return target
    out = target.copy()
    out[:2] = base + d * (max(limit, r - max_pull) / r)
    return out


def _brakes(priv: dict[str, Any], goal: np.ndarray, err: np.ndarray, vel: np.ndarray) -> bool:
    """Whether a move commands at half gain. Near the reach limit the stretched arm carries
    more momentum, so a fast move there brakes from 10 cm out; the last 3 cm and a slow
    crawl keep the normal gain (a halved command barely moves the stretched arm)."""
    return (float(np.linalg.norm(np.asarray(goal)[:2] - _base_xy(priv))) > FAR_REACH
            and float(np.linalg.norm(err)) > 0.03 and float(np.linalg.norm(vel)) > BRAKE_MIN_SPEED)


def _short_of_reach(priv: dict[str, Any], p: np.ndarray, short: float = APPROACH_SHORT) -> np.ndarray:
    """A point above a far grasp, moved ``short`` towards the robot: an overshoot there
    stretches the arm into its singular pose (elbow straight), where it stops answering
    commands; the descent then goes out and down, which unbends the arm."""
    base = _base_xy(priv)
    d = p[:2] - base
    r = float(np.linalg.norm(d))
    if r <= FAR_REACH:
        return p
    out = p.copy()
    out[:2] = base + d * (max(FAR_REACH, r - short) / r)
    return out


def _rim_point(priv: dict[str, Any], obj: str, ang: float, inset: float = 0.012) -> np.ndarray:
    """World point on the rim of a wide open object (bowl, plate) on the side ``ang``.

    Worked out in the body frame, so a tilted bowl gives the height of that side's rim."""
    b = priv["bodies"][obj]
    mat, pos = np.asarray(b["mat"]), np.asarray(b["pos"])
    lo, hi = np.asarray(b["bbox_lo"]), np.asarray(b["bbox_hi"])
    up = int(np.argmax(np.abs(mat[2])))
    others = [i for i in range(3) if i != up]
    radius = float(min((hi[i] - lo[i]) / 2 for i in others))
    d = mat.T @ np.array([math.cos(ang), math.sin(ang), 0.0])
    d[up] = 0.0
    d /= np.linalg.norm(d) + 1e-9
    pt = (lo + hi) / 2
    pt[up] = hi[up] if mat[2, up] > 0 else lo[up]
    pt = pt + d * (radius - inset)
    return pos + mat @ pt


def _base_center(priv: dict[str, Any], obj: str) -> np.ndarray:
    """World point at the centre of the body's lowest face (its local up axis found from the pose)."""
    b = priv["bodies"][obj]
    mat, pos = np.asarray(b["mat"]), np.asarray(b["pos"])
    lo, hi = np.asarray(b["bbox_lo"]), np.asarray(b["bbox_hi"])
    up = int(np.argmax(np.abs(mat[2])))
    pt = (lo + hi) / 2
    pt[up] = lo[up] if mat[2, up] > 0 else hi[up]
    return pos + mat @ pt


def _grasp_plan(priv: dict[str, Any], obj: str, banned: list[float] | None = None,
                place_xy: np.ndarray | None = None) -> dict[str, Any]:
    """Where and how to grasp ``obj`` from above: eef position, yaw, and for rim grasps the
    side ``ang`` (so the point follows the object as it moves). ``banned`` sides (angles
    where an earlier try stalled or missed) are avoided; with ``place_xy`` the hand must also
    be within reach where the object will be put down."""
    box = _box(priv, obj)
    eef_yaw = _yaw_of(np.asarray(priv["eef_mat"]))
    axes = box.horizontal_axes()
    if not axes:  # degenerate: use world axes
        axes = [(np.array([1.0, 0.0]), float(box.half[0])), (np.array([0.0, 1.0]), float(box.half[1]))]
    axes.sort(key=lambda a: a[1])
    narrow_dir, narrow_half = axes[0]
    c = box.center
    height = box.top - box.bottom
    ang = None
    if narrow_half <= 0.037:
        # Fits between the fingers (max opening ~0.08 m): grasp across the narrow side.
        yaw = math.atan2(narrow_dir[1], narrow_dir[0])
        depth = min(0.03, 0.5 * height)
        z = max(box.top - depth, box.bottom + 0.012)
        xy = c[:2]
    elif (handle := _handle_grasp(priv, obj)) is not None:
        # Too wide and closed on top (a moka pot): hold it by its handle.
        xy, z, yaw = handle
    else:
        # Too wide (bowls, plates, mugs): grasp the rim wall, fingers across it radially.
        boxes = _obstacle_boxes(priv, obj)
        base = np.asarray(priv["eef_pos"])[:2]
        best = None
        for cand in np.linspace(0, 2 * math.pi, 24, endpoint=False):
            cand = float(cand)
            u = np.array([math.cos(cand), math.sin(cand)])
            p, zc = _rim_grasp(priv, obj, cand)
            cost = (_finger_cost(boxes, p, zc, u, inner=True) + _reach_cost(priv, p, _soft_reach(zc))
                    + (0.0 if place_xy is None
                       else _reach_cost(priv, np.asarray(place_xy) + p - c[:2], REACH_SOFT))
                    + 0.3 * np.linalg.norm(p - base)
                    + 0.05 * abs(_wrap(_closest_yaw(cand, eef_yaw) - eef_yaw)))
            if banned and any(abs(_wrap(cand - b)) < 0.6 for b in banned):
                cost += 5.0
            if best is None or cost < best[0]:
                best = (cost, p, zc, cand)
        _, xy, z, ang = best
        yaw = ang
    yaw = _closest_yaw(yaw, eef_yaw)
    return {"xy": np.asarray(xy, dtype=np.float64), "z": float(z), "yaw": float(yaw), "ang": ang}


def _handle_grasp(priv: dict[str, Any], obj: str) -> tuple[np.ndarray, float, float] | None:
    """(xy, z, yaw) on the handle of a wide object that is solid below its top (no bowl
    or mug cavity 3 cm down), or None. The handle is its thin upright geom (4 cm or taller)
    that sticks out furthest (over 5 cm from the body origin); the fingers close across its
    thin side."""
    b = priv["bodies"][obj]
    obbs = _as_obbs(b.get("geom_obbs", np.zeros((0, 15))))
    if len(obbs) == 0:
        return None
    box = _box(priv, obj)
    c = box.center
    probe = np.array([[c[0], c[1], box.top - 0.03]])
    if float(_obb_distance(obbs, probe).min()) > 0.0:
        return None  # open on top: a rim grasp
    world_half = _world_half(obbs)
    dist = np.linalg.norm(obbs[:, :2] - np.asarray(b["pos"])[:2], axis=1)
    ok = (world_half[:, :2].min(axis=1) < 0.01) & (world_half[:, 2] > 0.02) & (dist > 0.05)
    if not ok.any():
        return None
    k = int(np.argmax(np.where(ok, dist, -np.inf)))
    yaw = 0.0 if world_half[k, 0] < world_half[k, 1] else math.pi / 2
    return obbs[k, :2].copy(), float(obbs[k, 2]) + 0.005, yaw


def _rim_grasp(priv: dict[str, Any], obj: str, ang: float) -> tuple[np.ndarray, float]:
    """Grasp point (xy, z) for the rim side ``ang``. Beyond REACH_SOFT it slides towards the
    robot, up to 2.5 cm (past the wall's outer face: the fingers still straddle the wall),
    because a stretched arm overshoots and locks up."""
    rim = _rim_point(priv, obj, ang)
    p = rim[:2].copy()
    base = _base_xy(priv)
    r = float(np.linalg.norm(p - base))
    pull = min(max(r - _soft_reach(float(rim[2])), 0.0), 0.025)
    if pull > 0:
        p = p - pull * (p - base) / r
    return p, float(rim[2]) - 0.02


def _grasp_point(priv: dict[str, Any], obj: str, g: dict[str, Any]) -> tuple[np.ndarray, float]:
    """Current grasp (xy, z): rim grasps follow the object's pose."""
    if g.get("ang") is None:
        return g["xy"], g["z"]
    return _rim_grasp(priv, obj, g["ang"])


def _place_spec(priv: dict[str, Any], obj: str, pred: str, target: str,
                slot: np.ndarray | None = None) -> dict[str, Any]:
    """Where the held object's centre (xy) and bottom (z) should go; ``slot`` shifts a
    placement on a region shared with other objects."""
    if target in priv["bodies"]:
        tb = _box(priv, target)
        xy = np.asarray(priv["bodies"][target]["pos"])[:2].copy()
        # A target at the edge of the workspace (plate far right): place off-centre towards
        # the robot, still well inside the target's footprint.
        base = _base_xy(priv)
        r = float(np.linalg.norm(xy - base))
        # (On needs the centres within 3 cm, so at most 1 cm)
        shift = min(max(r - (MAX_REACH - 0.03), 0.0), 0.01, 0.35 * float(min(tb.half[:2])))
        if shift > 0:
            xy = xy - shift * (xy - base) / r
        return {"xy": xy, "bottom": tb.top + 0.01, "top": tb.top}
    if target in priv["sites"]:
        s = priv["sites"][target]
        pos, size = np.asarray(s["pos"]), np.asarray(s["size"])
        half = np.abs(np.asarray(s["mat"])) @ size
        if pred == "in" and not s["is_zone"]:
            # Containment box: drop with the object's centre low inside it.
            top = pos[2] + half[2]
            parent = s["parent"]
            if parent in priv["bodies"]:
                top = max(top, _box(priv, parent).top)
            return {"xy": pos[:2], "bottom": pos[2] - half[2] + 0.03, "top": top,
                    "center_z_max": pos[2] + half[2] - 0.01}
        xy = pos[:2] if slot is None else pos[:2] + np.asarray(slot)
        return {"xy": xy, "bottom": pos[2] + half[2] + 0.01, "top": pos[2] + half[2]}
    raise UnsupportedTask(f"goal target {target!r} is neither a body nor a site")


def _path_top(priv: dict[str, Any], exclude: str, a: np.ndarray, b: np.ndarray, margin: float) -> float:
    """Highest top of the collision geoms within ``margin`` (horizontally) of the xy segment
    a-b. Per geom, with oriented boxes where known: a rotated cabinet's body box also covers
    the open drawer and the floor beside it."""
    top = -np.inf
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    steps = max(2, int(np.ceil(float(np.linalg.norm(b - a)) / 0.01)) + 1)
    seg = a[None] + np.linspace(0.0, 1.0, steps)[:, None] * (b - a)[None]
    for name, body in priv["bodies"].items():
        if name == exclude:
            continue
        if "geom_obbs" in body and len(body["geom_obbs"]):
            obbs = _as_obbs(body["geom_obbs"])
            rot = obbs[:, 3:12].reshape(-1, 3, 3)
            d3 = np.zeros((steps, len(obbs), 3))
            d3[:, :, :2] = seg[:, None, :] - obbs[None, :, :2]
            local = np.einsum("nji,pnj->pni", rot, d3)
            dist = np.linalg.norm(np.maximum(np.abs(local) - obbs[None, :, 12:], 0.0), axis=-1).min(0)
            near = dist < margin
            if near.any():
                tops = obbs[:, 2] + np.einsum("nj,nj->n", np.abs(rot[:, 2, :]), obbs[:, 12:])
                top = max(top, float(tops[near].max()))
            continue
        box = _box(priv, name)
        c = box.center[:2]
        d = np.maximum(np.abs(seg - c) - box.half[:2], 0.0)
        if float(np.linalg.norm(d, axis=1).min()) < margin:
            top = max(top, box.top)
    return float(top)


def _rise(priv: dict[str, Any], toward: np.ndarray, min_z: float = -np.inf) -> tuple[np.ndarray, float]:
    """Straight up from where the hand is, to 8 cm over everything between it and ``toward``
    (and at least ``min_z``), so the move that follows does not sweep the scene."""
    eef = np.asarray(priv["eef_pos"])
    z = max(float(eef[2]), _path_top(priv, "", eef[:2], np.asarray(toward)[:2], 0.06) + 0.08, min_z)
    return np.array([eef[0], eef[1], z]), _yaw_of(np.asarray(priv["eef_mat"]))


def _retreat_target(priv: dict[str, Any], mem: dict[str, Any], offset: np.ndarray) -> np.ndarray:
    """Where the hand backs off to after letting go: fixed on entry, ``offset`` from there."""
    if "retreat" not in mem:
        mem["retreat"] = np.asarray(priv["eef_pos"]) + offset
    return mem["retreat"]


def pick_place(obj: str, pred: str, target: str, slot: np.ndarray | None = None) -> list[Phase]:
    """Approach above, descend, grasp, lift, carry, lower, release, retreat."""

    def enter_approach(priv, mem):
        mem["grasp"] = _grasp_plan(priv, obj, mem.get("_banned"), _place_spec(priv, obj, pred, target, slot)["xy"])
        mem["obj_z0"] = _box(priv, obj).bottom
        mem["obj_xy0"] = _box(priv, obj).center[:2].copy()

    def check_descend(priv, mem):
        # The fingers pushed the object (a bowl sliding off a ramekin): plan again from
        # where it lies now instead of chasing it.
        moved = float(np.linalg.norm(_box(priv, obj).center[:2] - mem["obj_xy0"]))
        if moved > 0.02 and mem.get("_replans", 0) < 3:
            return "replan"
        return None

    def above(priv, mem):
        g = mem["grasp"]
        xy, gz = _grasp_point(priv, obj, g)
        if g.get("ang") is None:
            z = max(_box(priv, obj).top + 0.08, gz + 0.1)
        else:  # rim: a short descent keeps high reaches (bowl on a cabinet) on track
            z = gz + 0.07
        return _short_of_reach(priv, np.array([xy[0], xy[1], z])), g["yaw"]

    def rise(priv, mem):
        return _rise(priv, mem["grasp"]["xy"], _box(priv, obj).top + 0.08)

    def descend(priv, mem):
        g = mem["grasp"]
        xy, gz = _grasp_point(priv, obj, g)
        return np.array([xy[0], xy[1], gz]), g["yaw"]

    def enter_lift(priv, mem):
        box = _box(priv, obj)
        eef = np.asarray(priv["eef_pos"])
        spec = _place_spec(priv, obj, pred, target, slot)
        mem["place"] = spec
        # bodies within the object's own half width (+2 cm) of the straight path count
        margin = float(max(box.half[:2])) + 0.02
        clear = max(_path_top(priv, obj, box.center[:2], spec["xy"], margin), spec["top"])
        # Object bottom clears everything on the way by 4 cm.
        mem["carry_z"] = float(eef[2] + max(clear + 0.05 - box.bottom, 0.10))
        mem["lift_xy"] = eef[:2].copy()
        mem["lift_z0"] = float(eef[2])
        mem["hold_d"] = float(np.linalg.norm(eef - np.asarray(priv["bodies"][obj]["pos"])))
        mem["yaw_hold"] = _yaw_of(np.asarray(priv["eef_mat"]))

    def lift(priv, mem):
        return np.array([mem["lift_xy"][0], mem["lift_xy"][1], mem["carry_z"]]), mem["yaw_hold"]

    def check_lift(priv, mem):
        # Fingers closed on nothing: try again at once.
        if float(np.max(np.abs(priv["gripper_qpos"]))) < EMPTY_GRIP:
            return "regrasp"
        # Once the gripper has risen, the object must have come up with it: it keeps its
        # distance to the hand (a bowl held by the rim swings to ~40 degrees as it leaves the
        # table, so its lowest point says little).
        if float(priv["eef_pos"][2]) < mem["lift_z0"] + 0.05:
            return None
        d = float(np.linalg.norm(np.asarray(priv["eef_pos"]) - np.asarray(priv["bodies"][obj]["pos"])))
        if d > mem["hold_d"] + 0.03:
            return "regrasp"
        return None

    def check_carry(priv, mem):
        # A held object keeps its distance to the hand even as it swings about the grasp;
        # one that slipped out of a short lift (which can end inside one chunk) stays behind.
        d = float(np.linalg.norm(np.asarray(priv["eef_pos"]) - np.asarray(priv["bodies"][obj]["pos"])))
        if d > mem["hold_d"] + 0.04:
            return "regrasp"
        return None

    def _eef_target_for(priv, mem, bottom_z):
        box = _box(priv, obj)
        eef = np.asarray(priv["eef_pos"])
        # xy of the base centre (body frame), not of the world box: a bowl hanging tilted
        # from a rim grasp would otherwise land off-centre.
        base = _base_center(priv, obj)
        off = eef - np.array([base[0], base[1], box.bottom])
        spec = mem["place"]
        return np.array([spec["xy"][0] + off[0], spec["xy"][1] + off[1], bottom_z + off[2]])

    def carry(priv, mem):
        t = _eef_target_for(priv, mem, 0.0)
        return _within_reach(priv, np.array([t[0], t[1], mem["carry_z"]])), mem["yaw_hold"]

    def lower(priv, mem):
        spec = mem["place"]
        return _within_reach(priv, _eef_target_for(priv, mem, spec["bottom"])), mem["yaw_hold"]

    def lower_fast(priv, mem):
        # Full speed down to 3 cm above the drop height, then the slow final lowering.
        t, _ = lower(priv, mem)
        return np.array([t[0], t[1], t[2] + 0.03]), mem["yaw_hold"]

    def retreat(priv, mem):
        return _retreat_target(priv, mem, np.array([0.0, 0.0, 0.10])), mem["yaw_hold"]

    return [
        Phase("rise", OPEN, rise, tol=0.02, on_enter=enter_approach),
        Phase("approach", OPEN, above, tol=0.02, z_tol=0.03, confirm=True, integrate=True),
        Phase("descend", OPEN, descend, tol=0.015, z_tol=0.01, speed=0.6, confirm=True, check=check_descend,
              integrate=True),
        Phase("grasp", CLOSE, None, steps=14),
        Phase("lift", CLOSE, lift, tol=0.02, on_enter=enter_lift, check=check_lift),
        Phase("carry", CLOSE, carry, tol=0.015, confirm=True, check=check_carry, stall_ok=True),
        Phase("lower_fast", CLOSE, lower_fast, tol=0.015, stall_ok=True),
        Phase("lower", CLOSE, lower, tol=0.008, speed=0.7, confirm=True, stall_ok=True),
        Phase("release", OPEN, None, steps=10),
        Phase("retreat", OPEN, retreat, tol=0.02),
    ]


def plan_task(goal: list[list[str]], priv: dict[str, Any]) -> list[tuple[str, list[Phase]]]:
    """Skill sequence for a conjunction of goal predicates; raises UnsupportedTask."""
    skills, turning, opening, closing = [], [], [], []
    # Several objects set on one region (both moka pots on the stove) get side-by-side slots.
    shared = [g[2] for g in goal if g[0].lower() == "on" and len(g) > 2 and g[2] in priv["sites"]]
    slots: dict[str, int] = {}
    for g in goal:
        pred = g[0].lower()
        if pred not in SUPPORTED_PREDICATES:
            raise UnsupportedTask(f"goal predicate ({' '.join(g)}) has no scripted skill")
        if pred in ("turnon", "turnoff", "open", "close"):
            try:
                if pred in ("turnon", "turnoff"):
                    turning.append((f"{pred}({g[1]})", turn_knob(g[1], *_knob_goal(priv, g), on=pred == "turnon")))
                elif pred == "open":
                    opening.append((f"open({g[1]})", open_slide(*_slide_of(priv, g[1], "open_ranges"))))
                elif g[1] in priv["bodies"]:  # close a door on a fixture (the microwave)
                    closing.append((f"close({g[1]})", close_hinge(*_hinge_of(priv, g[1]))))
                else:  # close a region: the drawer behind it
                    closing.append((f"close({g[1]})", close_slide(*_slide_of(priv, g[1]))))
            except UnsupportedTask as exc:
                raise UnsupportedTask(f"({' '.join(g)}): {exc}") from None
            continue
        obj, target = g[1], g[2]
        if obj not in priv["bodies"] or priv["bodies"][obj]["is_fixture"]:
            raise UnsupportedTask(f"({' '.join(g)}): {obj!r} is not a movable object")
        opened = any(o[0].lower() == "open" and o[1] == target for o in goal)  # opened first
        if (target in priv["sites"] and priv["sites"][target]["joint_qpos"].size and not opened
                and not _region_open(priv, target)):
            # a shut drawer ("open the top drawer and put the bowl inside" has only the In):
            # pull it open first
            try:
                opening.append((f"open({target})", open_slide(*_slide_of(priv, target, "open_ranges"))))
                opened = True
            except UnsupportedTask as exc:
                raise UnsupportedTask(f"({' '.join(g)}): target inside a closed articulated fixture "
                                      f"that cannot be opened ({exc})") from None
        if pred == "in" and target in priv["sites"] and not opened and _region_roofed(priv, target):
            raise UnsupportedTask(f"({' '.join(g)}): target under a roof (a microwave); placing from the "
                                  "side is not scripted")
        slot = None
        if pred == "on" and shared.count(target) > 1:
            slot = _region_slot(priv, target, slots.get(target, 0), shared.count(target))
            slots[target] = slots.get(target, 0) + 1
        skills.append((f"{pred}({obj},{target})", pick_place(obj, pred, target, slot)))
    # Knobs first (objects set on a stove can block its knob), then drawers to open ("open
    # the top drawer and put the bowl inside"); closing last: "put the bowl in the drawer and
    # close it" lists the close first.
    return turning + opening + skills + closing


def _region_slot(priv: dict[str, Any], region: str, i: int, n: int) -> np.ndarray:
    """Offset of the i-th of n placements on one region: spread along its longer side,
    at most 4.5 cm apart from the centre, within the region."""
    s = priv["sites"][region]
    half = (np.abs(np.asarray(s["mat"])) @ np.asarray(s["size"], dtype=np.float64))[:2]
    axis = np.eye(2)[int(np.argmax(half))]
    step = min(0.09, 2 * float(half.max()) * 0.6 / max(n - 1, 1))
    return axis * step * (i - (n - 1) / 2)


def _knob_joint(priv: dict[str, Any], fixture: str) -> dict[str, Any]:
    body = priv["bodies"].get(fixture)
    hinges = [j for j in (body or {}).get("joints", []) if j["type"] == "hinge"]
    if body is None or len(hinges) != 1:
        raise UnsupportedTask(f"{fixture!r}: expected a fixture with one hinge (a knob), found "
                              f"{'no such body' if body is None else len(hinges)}")
    return hinges[0]


def _knob_goal(priv: dict[str, Any], g: list[str]) -> tuple[float, float, float]:
    """Joint angle to turn to, well inside the predicate's range (LIBERO's flat stove is on
    from 0.5 rad, off below 0: the knob lags the hand by ~0.3 rad), and the range."""
    fixture = g[1]
    joint = _knob_joint(priv, fixture)
    key = "turnon_ranges" if g[0].lower() == "turnon" else "turnoff_ranges"
    rng = priv.get("articulation", {}).get(fixture, {}).get(key)
    if not rng:
        raise UnsupportedTask(f"{fixture!r} has no {key}")
    lo, hi = float(min(rng)), float(max(rng))
    jlo, jhi = float(joint["range"][0]), float(joint["range"][1])
    if g[0].lower() == "turnon":
        return float(np.clip(lo + 0.6, max(lo, jlo), min(hi, jhi))), lo, hi
    return float(np.clip(lo - 0.3, jlo, jhi)), lo, hi


def _knob_grasp(joint: dict[str, Any]) -> tuple[np.ndarray, float, float]:
    """Grasp of a knob's handle: the axis point (so a twist of the hand turns the knob in
    place), the yaw closing across the handle's narrow side, and the height 1.5 cm below its top."""
    obbs = _as_obbs(joint["part_obbs"])
    rot = obbs[:, 3:12].reshape(-1, 3, 3)
    world_half = _world_half(obbs)
    tops = obbs[:, 2] + world_half[:, 2]
    handle = int(np.argmax(tops))
    # the handle's horizontal axes; the fingers close along the shorter one
    axes = []
    for i in range(3):
        ax = rot[handle][:, i]
        if abs(ax[2]) < 0.7:
            axes.append((float(obbs[handle, 12 + i]), math.atan2(ax[1], ax[0])))
    yaw = min(axes)[1] if axes else 0.0
    return np.asarray(joint["anchor"])[:2].copy(), yaw, float(tops[handle]) - 0.015


def turn_knob(fixture: str, goal_qpos: float, lo: float, hi: float, on: bool = True) -> list[Phase]:
    """Approach above the knob, grasp its handle, twist the hand about the knob axis towards
    ``goal_qpos``, release (and start over unless LIBERO's predicate holds: on from ``lo``,
    off below ``hi``), retreat."""

    def enter_approach(priv, mem):
        joint = _knob_joint(priv, fixture)
        xy, yaw, z = _knob_grasp(joint)
        mem["grasp"] = {"xy": xy, "yaw": _closest_yaw(yaw, _yaw_of(np.asarray(priv["eef_mat"]))), "z": z}
        # A hinge along +z turns the same way as the hand's yaw; along -z the other way.
        mem["twist_sign"] = 1.0 if float(joint["axis"][2]) >= 0 else -1.0

    def rise(priv, mem):
        return _rise(priv, mem["grasp"]["xy"], mem["grasp"]["z"] + 0.08)

    def above(priv, mem):
        g = mem["grasp"]
        return np.array([g["xy"][0], g["xy"][1], g["z"] + 0.08]), g["yaw"]

    def descend(priv, mem):
        g = mem["grasp"]
        return np.array([g["xy"][0], g["xy"][1], g["z"]]), g["yaw"]

    def enter_twist(priv, mem):
        q = float(_knob_joint(priv, fixture)["qpos"])
        mem["twist_yaw"] = mem["grasp"]["yaw"] + mem["twist_sign"] * (goal_qpos - q)

    def twist(priv, mem):
        g = mem["grasp"]
        return np.array([g["xy"][0], g["xy"][1], g["z"]]), mem["twist_yaw"]

    def check_release(priv, mem):
        # The handle slipped out of the fingers: grasp and twist again.
        q = float(_knob_joint(priv, fixture)["qpos"])
        return None if (q >= lo if on else q < hi) else "regrasp"

    def retreat(priv, mem):
        return _retreat_target(priv, mem, np.array([0.0, 0.0, 0.10])), mem["twist_yaw"]

    return [
        Phase("rise", OPEN, rise, tol=0.02, on_enter=enter_approach),
        Phase("approach", OPEN, above, tol=0.012, z_tol=0.03, confirm=True, integrate=True),
        Phase("descend", OPEN, descend, tol=0.01, z_tol=0.01, speed=0.6, confirm=True, integrate=True),
        Phase("grasp", CLOSE, None, steps=14),
        Phase("twist", CLOSE, twist, tol=0.02, on_enter=enter_twist),
        Phase("release", OPEN, None, steps=10, check=check_release),
        Phase("retreat", OPEN, retreat, tol=0.02),
    ]


def _region_roofed(priv: dict[str, Any], region: str) -> bool:
    """Whether a geom of the region's fixture lies over the region's centre, above its
    bottom: a top-down hand cannot reach in (the microwave's roof; a drawer pulled out is
    open above)."""
    s = priv["sites"][region]
    body = priv["bodies"].get(s["parent"])
    if body is None or "geom_obbs" not in body:
        return False
    obbs = _as_obbs(body["geom_obbs"])
    world_half = _world_half(obbs)
    half = np.abs(np.asarray(s["mat"])) @ np.asarray(s["size"], dtype=np.float64)
    c = np.asarray(s["pos"], dtype=np.float64)
    over = np.all(np.abs(obbs[:, :2] - c[:2]) <= world_half[:, :2], axis=1)
    above = obbs[:, 2] - world_half[:, 2] > c[2] - half[2] + 0.05
    return bool(np.any(over & above))


def _region_open(priv: dict[str, Any], region: str) -> bool:
    """Whether every joint of an articulated region (a drawer) is open by its fixture's
    open range (LIBERO's cabinets: open below -0.14 m; a little slack)."""
    site = priv["sites"][region]
    rng = priv.get("articulation", {}).get(site["parent"], {}).get("open_ranges")
    if not rng:
        return False
    return bool(np.all(np.asarray(site["joint_qpos"]) < max(rng) + 0.03))


def _slide_of(priv: dict[str, Any], region: str, key: str = "close_ranges") -> tuple[str, str, float]:
    """(fixture, joint name, goal position) of the drawer behind a region: closed just past
    LIBERO's close threshold (``close_ranges``, at the joint's limit), or open in the middle
    of ``open_ranges``."""
    site = priv["sites"].get(region)
    if site is None:
        raise UnsupportedTask(f"{region!r} is not a region of the scene")
    fixture = site["parent"]
    joints = {j["name"]: j for j in priv["bodies"].get(fixture, {}).get("joints", [])}
    names = [n for n in site.get("joints", []) if n in joints and joints[n]["type"] == "slide"]
    if len(names) != 1:
        raise UnsupportedTask(f"{region!r}: expected one sliding joint (a drawer), found {len(names)}")
    rng = priv.get("articulation", {}).get(fixture, {}).get(key)
    if not rng:
        raise UnsupportedTask(f"{fixture!r} has no {key}")
    j = joints[names[0]]
    goal = max(rng) if key == "close_ranges" else (min(rng) + max(rng)) / 2
    return fixture, names[0], float(np.clip(goal, j["range"][0], j["range"][1]))


def _joint_named(priv: dict[str, Any], fixture: str, name: str) -> dict[str, Any]:
    return next(j for j in priv["bodies"][fixture]["joints"] if j["name"] == name)


def _slide_dir(joint: dict[str, Any], target_q: float) -> np.ndarray:
    """World direction (unit) in which a slide's part moves on the way to ``target_q``."""
    d = np.asarray(joint["axis"], dtype=np.float64) * np.sign(target_q - joint["qpos"] or 1.0)
    return d / (np.linalg.norm(d) + 1e-12)


def _part_face(joint: dict[str, Any], n: np.ndarray) -> np.ndarray:
    """Centre of the face that looks along ``n`` on the moving part's outermost geom in that
    direction (a drawer's handle, seen from the front)."""
    obbs = _as_obbs(joint["part_obbs"])
    rot = obbs[:, 3:12].reshape(-1, 3, 3)
    faces = obbs[:, :3] @ n + np.einsum("ni,ni->n", np.abs(np.einsum("nji,j->ni", rot, n)), obbs[:, 12:])
    k = int(np.argmax(faces))
    return obbs[k, :3] + n * (float(faces[k]) - float(obbs[k, :3] @ n))


def _slide_push(joint: dict[str, Any], closed_q: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Where to push a drawer shut: the handle's front face, the closing direction ``d``
    (unit, world) and the travel."""
    d = _slide_dir(joint, closed_q)
    return _part_face(joint, -d), d, abs(float(closed_q - joint["qpos"]))


PUSH_PITCH = 0.6  # rad
HOME_OFFSET = np.array([0.45, 0.0, 0.26])  # LIBERO's start pose of the hand, from the robot base


def open_slide(fixture: str, joint_name: str, open_q: float) -> list[Phase]:
    """Pull a drawer open: the hand turned to face the handle (fingers closing vertically
    across the bar: the gap behind it is too narrow for a finger from above), grasp, pull
    along the slide to ``open_q``, let go, back off."""

    def joint(priv):
        return _joint_named(priv, fixture, joint_name)

    def enter(priv, mem):
        j = joint(priv)
        d = _slide_dir(j, open_q)  # the pull: where the handle goes
        point = _part_face(j, d)  # the handle's front face
        # closing axis along the pull; pitching the hand back by 90 degrees turns it vertical
        yaw = math.atan2(d[1], d[0])
        mem["pull"] = {"grasp": point - d * 0.012, "d": d, "travel": abs(open_q - j["qpos"]),
                       "rot": _hand_mat(yaw, -math.pi / 2, d)}

    def rise(priv, mem):
        return _rise(priv, mem["pull"]["grasp"])

    def front(priv, mem):
        p = mem["pull"]
        return p["grasp"] + p["d"] * 0.10, p["rot"]

    def insert(priv, mem):
        p = mem["pull"]
        return p["grasp"], p["rot"]

    def pull(priv, mem):
        p = mem["pull"]
        return p["grasp"] + p["d"] * (p["travel"] + 0.02), p["rot"]

    def check_release(priv, mem):
        q = float(joint(priv)["qpos"])
        ok = abs(q - open_q) < 0.03 or mem.get("_replans", 0) >= 2
        return None if ok else "replan"

    def back(priv, mem):
        return _retreat_target(priv, mem, mem["pull"]["d"] * 0.08 + np.array([0.0, 0.0, 0.05])), mem["pull"]["rot"]

    def home(priv, mem):
        base = np.asarray(priv.get("robot_base_pos", np.array([-0.66, 0.0, 0.912])))
        return base + HOME_OFFSET, _yaw_of(np.asarray(priv["eef_mat"]))

    return [
        Phase("rise", OPEN, rise, tol=0.02, on_enter=enter),
        Phase("front", OPEN, front, tol=0.015, z_tol=0.015, confirm=True, integrate=True),
        Phase("insert", OPEN, insert, tol=0.01, z_tol=0.01, speed=0.5, confirm=True, integrate=True),
        Phase("grasp", CLOSE, None, steps=14),
        Phase("pull", CLOSE, pull, tol=0.015, speed=0.5, stall_ok=True),
        Phase("release", OPEN, None, steps=10, check=check_release),
        Phase("back", OPEN, back, tol=0.02),
        # the face-on hand leaves the wrist near its limits: go back to the start pose
        # (gripper down above the table) before the next skill
        Phase("home", OPEN, home, tol=0.05, z_tol=0.08),
    ]


def _hinge_of(priv: dict[str, Any], fixture: str) -> tuple[str, str, float]:
    """(fixture, joint name, closed angle) of a fixture's door: its one hinge, closed at the
    end of LIBERO's close range."""
    joints = [j for j in priv["bodies"][fixture].get("joints", []) if j["type"] == "hinge"]
    if len(joints) != 1:
        raise UnsupportedTask(f"{fixture!r}: expected one hinge (a door), found {len(joints)}")
    rng = priv.get("articulation", {}).get(fixture, {}).get("close_ranges")
    if not rng:
        raise UnsupportedTask(f"{fixture!r} has no close_ranges")
    j = joints[0]
    return fixture, j["name"], float(np.clip(max(rng), j["range"][0], j["range"][1]))


def _door_geometry(joint: dict[str, Any], closed_q: float) -> dict[str, Any]:
    """The door's swing, read off its largest geom (the panel): hinge point, the panel's
    direction from the hinge at the current angle, its length, and the turn direction."""
    obbs = _as_obbs(joint["part_obbs"])
    panel = obbs[int(np.argmax(np.prod(obbs[:, 12:], axis=1)))]
    anchor = np.asarray(joint["anchor"], dtype=np.float64)
    d = panel[:2] - anchor[:2]
    length = 2.0 * float(np.linalg.norm(d))
    # world turn (about +z) per unit joint angle, and which way closing turns
    per_q = float(np.sign(joint["axis"][2]) or 1.0)
    return {"anchor": anchor, "u0": d / (np.linalg.norm(d) + 1e-12), "q0": float(joint["qpos"]),
            "length": length, "per_q": per_q, "turn": float(np.sign((closed_q - joint["qpos"]) * per_q) or 1.0),
            "z": float(panel[2])}


def _door_push_pose(geo: dict[str, Any], q: float) -> tuple[np.ndarray, np.ndarray]:
    """Hand position beside the door at angle ``q`` (on the side it swings towards, 6 cm
    off the panel, 45 % of the way out from the hinge) and the swing direction there."""
    a = (q - geo["q0"]) * geo["per_q"]
    c, s = math.cos(a), math.sin(a)
    u = np.array([c * geo["u0"][0] - s * geo["u0"][1], s * geo["u0"][0] + c * geo["u0"][1]])
    n = geo["turn"] * np.array([-u[1], u[0]])
    xy = geo["anchor"][:2] + 0.45 * geo["length"] * u - 0.06 * n
    return np.array([xy[0], xy[1], geo["z"] - 0.01]), n


def close_hinge(fixture: str, joint_name: str, closed_q: float) -> list[Phase]:
    """Swing a door shut: closed hand beside the panel, then a sweep along the door's arc
    that keeps aiming 0.4 rad ahead of the measured angle, back off, up."""

    def joint(priv):
        return _joint_named(priv, fixture, joint_name)

    def orient(n, priv):
        # gripper down, thin side leading (a pitched hand here twists the wrist to its limit)
        return _closest_yaw(math.atan2(n[1], n[0]) + math.pi / 2, _yaw_of(np.asarray(priv["eef_mat"])))

    def enter(priv, mem):
        mem["door"] = _door_geometry(joint(priv), closed_q)
        start, n = _door_push_pose(mem["door"], mem["door"]["q0"])
        mem["push"] = {"start": start, "rot": orient(n, priv)}

    def rise(priv, mem):
        return _rise(priv, mem["push"]["start"])

    def above(priv, mem):
        z = max(mem["push"]["start"][2] + 0.10, _box(priv, fixture).top + 0.05)
        return np.array([*mem["push"]["start"][:2], z]), mem["push"]["rot"]

    def descend(priv, mem):
        return mem["push"]["start"], mem["push"]["rot"]

    def sweep(priv, mem):
        geo = mem["door"]
        q = float(joint(priv)["qpos"])
        step = 0.4 * np.sign(closed_q - geo["q0"])
        lead = q + step
        # past the closed angle by at most 0.15 rad: the door stops there and is pressed shut
        lead = min(lead, closed_q + 0.15) if step > 0 else max(lead, closed_q - 0.15)
        pos, n = _door_push_pose(geo, lead)
        return pos, orient(n, priv)

    def check_back(priv, mem):
        q = float(joint(priv)["qpos"])
        return None if abs(q - closed_q) < 0.01 or mem.get("_replans", 0) >= 2 else "replan"

    def back(priv, mem):
        _, n = _door_push_pose(mem["door"], float(joint(priv)["qpos"]))
        return _retreat_target(priv, mem, np.array([-0.06 * n[0], -0.06 * n[1], 0.08])), _yaw_of(np.asarray(priv["eef_mat"]))

    return [
        Phase("rise", CLOSE, rise, tol=0.02, on_enter=enter),
        Phase("approach", CLOSE, above, tol=0.02, z_tol=0.03, confirm=True, integrate=True),
        Phase("descend", CLOSE, descend, tol=0.015, z_tol=0.015, speed=0.6, confirm=True, integrate=True),
        Phase("sweep", CLOSE, sweep, tol=0.01, speed=0.5, stall_ok=True, confirm=True),
        Phase("release", OPEN, None, steps=8),
        Phase("back", OPEN, back, tol=0.02, check=check_back, confirm=True),
    ]


def close_slide(fixture: str, joint_name: str, closed_q: float) -> list[Phase]:
    """Push a drawer shut: closed gripper in front of its handle, a straight push along
    the slide until the drawer stops at its limit, then back off and up."""

    def joint(priv):
        return _joint_named(priv, fixture, joint_name)

    def enter(priv, mem):
        point, d, travel = _slide_push(joint(priv), closed_q)
        start = point - d * 0.04
        yaw = _closest_yaw(math.atan2(d[1], d[0]) + math.pi / 2, _yaw_of(np.asarray(priv["eef_mat"])))
        # fingertips tilted towards the drawer, so the forearm stays clear of the cabinet face
        mem["push"] = {"start": start, "end": point + d * (travel + 0.01), "d": d,
                       "yaw": _hand_mat(yaw, PUSH_PITCH, d)}

    def rise(priv, mem):
        return _rise(priv, mem["push"]["start"])

    def above(priv, mem):
        p = mem["push"]
        return p["start"] + np.array([0.0, 0.0, 0.10]), p["yaw"]

    def descend(priv, mem):
        p = mem["push"]
        return p["start"], p["yaw"]

    def push(priv, mem):
        p = mem["push"]
        return p["end"], p["yaw"]

    def check_back(priv, mem):
        # still open: the push slipped off the handle; start over from where the drawer is now
        q = float(joint(priv)["qpos"])
        return None if abs(q - closed_q) < 0.01 or mem.get("_replans", 0) >= 2 else "replan"

    def back(priv, mem):
        return _retreat_target(priv, mem, np.array([0.0, 0.0, 0.08]) - mem["push"]["d"] * 0.05), mem["push"]["yaw"]

    return [
        Phase("rise", CLOSE, rise, tol=0.02, on_enter=enter),
        Phase("approach", CLOSE, above, tol=0.02, z_tol=0.03, confirm=True, integrate=True),
        Phase("descend", CLOSE, descend, tol=0.015, z_tol=0.015, speed=0.6, confirm=True, integrate=True),
        Phase("push", CLOSE, push, tol=0.01, speed=0.5, stall_ok=True),
        Phase("release", OPEN, None, steps=8),  # the hand opens as it lets go, as in a demonstration
        Phase("back", OPEN, back, tol=0.02, check=check_back, confirm=True),
    ]


# ----------------------------------------------------------------------------- episode


# Objects placed on an unstable support keep moving after the harness's settle steps (the
# bowl on the ramekin tips over to ~50 degrees in ~20 steps); planning waits for them, up to
# this many steps.
SETTLE_WAIT_STEPS = 40
SETTLE_LIN_VEL, SETTLE_ANG_VEL = 0.02, 0.2  # m/s, rad/s


def _settled(priv: dict[str, Any]) -> bool:
    """Every movable body at rest (bodies without velocities in the snapshot count as resting)."""
    for b in priv["bodies"].values():
        if b["is_fixture"]:
            continue
        if (float(np.linalg.norm(b.get("lin_vel", np.zeros(3)))) > SETTLE_LIN_VEL
                or float(np.linalg.norm(b.get("ang_vel", np.zeros(3)))) > SETTLE_ANG_VEL):
            return False
    return True


def _restart_mem(mem: dict[str, Any], ban: bool = True) -> None:
    """Forget a skill's plan but remember the rim side that failed, so the retry picks another."""
    banned = list(mem.get("_banned", []))
    g = mem.get("grasp")
    if ban and g is not None and g.get("ang") is not None:
        banned.append(float(g["ang"]))
    keep = {k: v for k, v in mem.items() if k.startswith("_")}
    mem.clear()
    mem.update(keep)
    mem["_banned"] = banned


class _Episode:
    def __init__(self, horizon: int):
        self.horizon = horizon
        self.skills: list[tuple[str, list[Phase]]] | None = None
        self.mem: list[dict[str, Any]] = []
        self.status = RUNNING
        self.reason = ""
        self.track = _Track()
        self.planned: list[_Track] = []  # track after each planned action
        self.last_step: int | None = None
        self.retries = 0
        self.skill_log: list[str] = []

    # -- bookkeeping

    def _sync(self, priv: dict[str, Any], step: int) -> None:
        """Adopt the planned internal state for the actions actually executed."""
        if self.last_step is not None and self.planned:
            k = int(np.clip(step - self.last_step, 0, len(self.planned)))
            if k > 0:
                self.track = self.planned[k - 1].copy()
        self.track.pos = np.asarray(priv["eef_pos"], dtype=np.float64).copy()
        self.track.mat = np.asarray(priv["eef_mat"], dtype=np.float64).copy()
        self.track.vel = np.asarray(priv.get("eef_vel", np.zeros(3)), dtype=np.float64).copy()
        self.track.measured = True
        self.last_step = step

    def _phase(self, t: _Track) -> Phase | None:
        if self.skills is None or t.skill >= len(self.skills):
            return None
        return self.skills[t.skill][1][t.phase]

    def _advance(self, t: _Track) -> None:
        phases = self.skills[t.skill][1]
        t.phase += 1
        t.count = 0
        t.entered = False
        t.integ = np.zeros(3)
        if t.phase >= len(phases):
            t.skill += 1
            t.phase = 0

    # -- planning

    def plan(self, priv: dict[str, Any], step: int) -> np.ndarray:
        out = np.zeros((self.horizon, 7), dtype=np.float32)
        out[:, 6] = OPEN
        if self.skills is None and self.status == RUNNING:
            if step < SETTLE_WAIT_STEPS and not _settled(priv):
                return out  # a bowl still tipping off a ramekin: plan on where it comes to rest
            try:
                self.skills = plan_task(priv["goal"], priv)
                self.mem = [{} for _ in self.skills]
            except UnsupportedTask as exc:
                self.status, self.reason = UNSUPPORTED, str(exc)
        if self.status in (UNSUPPORTED, FAILED):
            return out  # hold still, gripper open
        self._sync(priv, step)
        t = self.track
        # Measured-state checks happen only here, at a chunk start.
        ph = self._phase(t)
        if ph is not None and ph.check is not None and t.entered:
            verdict = ph.check(priv, self.mem[t.skill])
            if verdict == "replan":
                n = self.mem[t.skill].get("_replans", 0) + 1
                t.phase, t.count, t.entered, t.integ = 0, 0, False, np.zeros(3)
                _restart_mem(self.mem[t.skill], ban=False)
                self.mem[t.skill]["_replans"] = n
            elif verdict == "regrasp":
                self.retries += 1
                if self.retries > 2:
                    self.status, self.reason = FAILED, "grasp failed three times"
                    return out
                t.phase, t.count, t.entered, t.integ = 0, 0, False, np.zeros(3)
                _restart_mem(self.mem[t.skill])
        self.planned = []
        for h in range(self.horizon):
            out[h] = self._act(t, priv)
            self.planned.append(t.copy())
        if self._phase(t) is None and self.status == RUNNING:
            self.status = DONE
        return out

    def _act(self, t: _Track, priv: dict[str, Any]) -> np.ndarray:
        """One action from the rolled-forward state; mutates ``t``."""
        a = np.zeros(7, dtype=np.float32)
        a[6] = OPEN
        for _ in range(64):  # phases that finish immediately fall through to the next
            ph = self._phase(t)
            if ph is None:
                return a
            mem = self.mem[t.skill]
            # Targets are computed from the measured snapshot (consistent object and
            # gripper poses); only the error below uses the predicted track.
            view = priv
            if not t.entered:
                if ph.on_enter is not None:
                    ph.on_enter(view, mem)
                t.entered = True
            a[6] = ph.grip
            if ph.target is None:
                if t.count >= ph.steps:
                    self._advance(t)
                    continue
                t.count += 1
                return a
            goal_pos, goal_yaw = ph.target(view, mem)
            err = goal_pos - t.pos
            # a yaw (gripper down), or a full hand orientation (a pitched push)
            goal_mat = goal_yaw if isinstance(goal_yaw, np.ndarray) else _down_mat(goal_yaw)
            rot_err = _rotvec(goal_mat @ t.mat.T)
            # Tilt sags by up to ~0.14 rad far out and high up; a few degrees of tilt do not
            # matter for a grasp from above, the yaw does.
            close = (np.linalg.norm(err) < ph.tol if ph.z_tol is None
                     else np.linalg.norm(err[:2]) < ph.tol and abs(err[2]) < ph.z_tol)
            reached = (close and abs(rot_err[2]) < 0.08
                       and np.linalg.norm(rot_err[:2]) < 0.16
                       and (not ph.confirm or np.linalg.norm(t.vel) < 0.05))
            stalled = (ph.stall_ok and t.measured and t.count > 12
                       and np.linalg.norm(t.vel) < 0.01)
            if (reached and (not ph.confirm or t.measured)) or stalled:
                self._advance(t)
                continue
            # A descent resting 2.5 cm above its goal right over it sits on something (a finger
            # on a drawer wall): try another side now rather than after the 60-step timeout.
            # (Far out the arm also crawls, but off to the side of its goal.)
            if (ph.name == "descend" and t.measured and t.count > 12 and np.linalg.norm(t.vel) < 0.01
                    and err[2] < -0.025 and np.linalg.norm(err[:2]) < 0.015):
                t.phase, t.count, t.entered, t.integ = 0, 0, False, np.zeros(3)
                _restart_mem(self.mem[t.skill])
                continue
            if (ph.integrate and t.measured and t.count > 8 and np.linalg.norm(t.vel) < 0.03
                    and np.linalg.norm(err) > 0.5 * ph.tol):
                t.integ = np.clip(t.integ + 0.4 * err, -0.05, 0.05)
            t.measured = False
            t.count += 1
            # Proportional velocity command: full speed beyond ~5 cm, slowing near the goal.
            gain = 10.0 if _brakes(priv, goal_pos, err, t.vel) else 20.0
            vel = np.clip((err + t.integ) * gain, -ph.speed, ph.speed)
            n = np.linalg.norm(vel)
            if n > ph.speed:
                vel *= ph.speed / n
            w = np.clip(rot_err * 4.0, -1.0, 1.0)
            a[:3], a[3:6] = vel, w
            t.pos, t.vel = _predict_step(t.pos, t.vel, vel)
            t.mat = _expmap(w * ROT_PER_UNIT) @ t.mat
            # A move that runs too long is stuck against something: start the skill over.
            if t.count > 60 and ph.name in ("approach", "descend"):
                t.phase, t.count, t.entered, t.integ = 0, 0, False, np.zeros(3)
                _restart_mem(self.mem[t.skill])
            elif t.count > 200 or (ph.stall_ok and t.count > (100 if ph.name == "carry" else 60)):
                # a lowering that has not arrived in 3 s rests on something: let go; a carry
                # gets 5 s (long carries crawl the last cm near the reach limit)
                self._advance(t)
            return a
        return a


# ----------------------------------------------------------------------------- policy


class ScriptedExpert:
    """ActionChunkPolicy that solves LIBERO pick-and-place goals from privileged state."""

    def __init__(self, horizon: int = 8, name: str = "scripted_expert"):
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon: expected a positive int, got {horizon!r}")
        self.horizon = horizon
        self.name = name
        self._episodes: dict[str, _Episode] = {}

    def metadata(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "action_dim": 7,
            "horizon": self.horizon,
            "privileged_extractor": EXTRACTOR,
            "gripper_convention": "-1 open, +1 close",
            "supported_predicates": list(SUPPORTED_PREDICATES),
        }

    def reset(self, episode_ids: list[str]) -> None:
        for eid in episode_ids:
            self._episodes[eid] = _Episode(self.horizon)

    def status(self, episode_id: str) -> dict[str, Any]:
        """``{"status": running|done|unsupported|failed, "reason": str, "skill": str}``."""
        ep = self._episodes.get(episode_id)
        if ep is None:
            raise KeyError(f"episode_id {episode_id!r}: not reset on this policy")
        skill = ""
        if ep.skills is not None and ep.track.skill < len(ep.skills):
            skill = f"{ep.skills[ep.track.skill][0]}:{ep.skills[ep.track.skill][1][ep.track.phase].name}"
        return {"status": ep.status, "reason": ep.reason, "skill": skill, "retries": ep.retries}

    def predict(self, obs: Any) -> np.ndarray:
        priv = getattr(obs, "privileged", None)
        b = len(obs.episode_ids)
        if priv is None or len(priv) != b:
            raise ValueError(
                "obs.privileged: expected one dict per episode from "
                f"{EXTRACTOR} (set by the harness from metadata()['privileged_extractor']), "
                f"got {None if priv is None else len(priv)} for batch size {b}"
            )
        out = np.zeros((b, self.horizon, 7), dtype=np.float32)
        for i, eid in enumerate(obs.episode_ids):
            ep = self._episodes.get(eid)
            if ep is None:
                ep = self._episodes[eid] = _Episode(self.horizon)
            out[i] = ep.plan(priv[i], int(np.asarray(obs.steps)[i]))
        return np.clip(out, -1.0, 1.0)


def make_expert_policy(**kwargs: Any) -> ScriptedExpert:
    """Factory: ``make_expert_policy(horizon=8)``."""
    return ScriptedExpert(**kwargs)
