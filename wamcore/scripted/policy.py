"""Scripted policies for LIBERO that plan from privileged simulator state.

The expert reads the task goal (BDDL goal predicates) and object poses from
``ObservationBatch.privileged`` (made by :func:`wamcore.scripted.privileged.extract`) and
drives robosuite's OSC_POSE delta controller: action = (dx, dy, dz, drx, dry, drz, grip),
each in [-1, 1]; the controller scales position by 0.05 m and rotation by 0.5 rad
(world-frame axis-angle) per unit; grip -1 opens, +1 closes.

Each episode runs a state machine of skills (pick-and-place, ...), each a list of
phases (move to a pose, close/open the gripper). A chunk of ``horizon`` actions is
planned by rolling the phases forward on a predicted end-effector track; the next
``predict`` works out from ``obs.steps`` how many of those actions were executed and
re-anchors on the measured state.

Layout: :mod:`~wamcore.scripted.geometry` (rotations, oriented boxes),
:mod:`~wamcore.scripted.grasps` (reach, grasp points, clearances),
:mod:`~wamcore.scripted.skills` (the phases of each skill),
:mod:`~wamcore.scripted.planner` (goal to skill sequence), and here the episode state
machine and the policy.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wamcore.scripted.geometry import down_mat, expmap, rotvec
from wamcore.scripted.grasps import brakes
from wamcore.scripted.planner import SUPPORTED_PREDICATES, plan_task
from wamcore.scripted.skills import OPEN, Phase, UnsupportedTask

__all__ = ["SUPPORTED_PREDICATES", "ScriptedPolicy", "UnsupportedTask", "make_scripted_policy", "plan_task"]

EXTRACTOR = "wamcore.scripted.privileged:extract"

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


# Status strings returned by ScriptedPolicy.status().
RUNNING, DONE, UNSUPPORTED, FAILED = "running", "done", "unsupported", "failed"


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


# ----------------------------------------------------------------------------- episode


# Objects placed on an unstable support keep moving after the harness's settle steps (the
# bowl on the ramekin tips over to ~50 degrees in ~20 steps); planning waits for them, up to
# this many steps.
SETTLE_WAIT_STEPS = 40
SETTLE_LIN_VEL, SETTLE_ANG_VEL = 0.02, 0.2  # m/s, rad/s


def settled(priv: dict[str, Any]) -> bool:
    """Every movable body at rest (bodies without velocities in the snapshot count as resting)."""
    for b in priv["bodies"].values():
        if b["is_fixture"]:
            continue
        if (float(np.linalg.norm(b.get("lin_vel", np.zeros(3)))) > SETTLE_LIN_VEL
                or float(np.linalg.norm(b.get("ang_vel", np.zeros(3)))) > SETTLE_ANG_VEL):
            return False
    return True


def restart_mem(mem: dict[str, Any], ban: bool = True) -> None:
    """Forget a skill's plan but remember the rim side that failed, so the retry picks another."""
    banned = list(mem.get("_banned", []))
    g = mem.get("grasp")
    if ban and g is not None and g.get("ang") is not None:
        banned.append(float(g["ang"]))
    keep = {k: v for k, v in mem.items() if k.startswith("_")}
    mem.clear()
    mem.update(keep)
    mem["_banned"] = banned


class Episode:
    def __init__(self, horizon: int):
        self.horizon = horizon
        self.skills: list[tuple[str, list[Phase]]] | None = None
        self.mem: list[dict[str, Any]] = []
        self.status = RUNNING
        self.reason = ""
        self.track = _Track()
        self.planned: list[_Track] = []  # track after each planned action
        # the skills' memory after each planned action, and the track and memory the chunk was
        # planned from: a phase restart inside the look-ahead clears the memory, and when fewer
        # actions than planned ran, the adopted track must get the memory it had then
        self.planned_mem: list[list[dict[str, Any]]] = []
        self.before: tuple[_Track, list[dict[str, Any]]] | None = None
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
                self.mem = copy.deepcopy(self.planned_mem[k - 1])
            elif self.before is not None:
                self.track = self.before[0].copy()
                self.mem = copy.deepcopy(self.before[1])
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
            if step < SETTLE_WAIT_STEPS and not settled(priv):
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
                restart_mem(self.mem[t.skill], ban=False)
                self.mem[t.skill]["_replans"] = n
            elif verdict == "regrasp":
                self.retries += 1
                if self.retries > 2:
                    self.status, self.reason = FAILED, "grasp failed three times"
                    return out
                t.phase, t.count, t.entered, t.integ = 0, 0, False, np.zeros(3)
                restart_mem(self.mem[t.skill])
        self.before = (t.copy(), copy.deepcopy(self.mem))
        self.planned, self.planned_mem = [], []
        for h in range(self.horizon):
            out[h] = self._act(t, priv)
            self.planned.append(t.copy())
            self.planned_mem.append(copy.deepcopy(self.mem))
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
            goal_mat = goal_yaw if isinstance(goal_yaw, np.ndarray) else down_mat(goal_yaw)
            rot_err = rotvec(goal_mat @ t.mat.T)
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
                restart_mem(self.mem[t.skill])
                continue
            if (ph.integrate and t.measured and t.count > 8 and np.linalg.norm(t.vel) < 0.03
                    and np.linalg.norm(err) > 0.5 * ph.tol):
                t.integ = np.clip(t.integ + 0.4 * err, -0.05, 0.05)
            t.measured = False
            t.count += 1
            # Proportional velocity command: full speed beyond ~5 cm, slowing near the goal.
            gain = 10.0 if brakes(priv, goal_pos, err, t.vel) else 20.0
            vel = np.clip((err + t.integ) * gain, -ph.speed, ph.speed)
            n = np.linalg.norm(vel)
            if n > ph.speed:
                vel *= ph.speed / n
            w = np.clip(rot_err * 4.0, -1.0, 1.0)
            a[:3], a[3:6] = vel, w
            t.pos, t.vel = _predict_step(t.pos, t.vel, vel)
            t.mat = expmap(w * ROT_PER_UNIT) @ t.mat
            # A move that runs too long is stuck against something: start the skill over.
            if t.count > 60 and ph.name in ("approach", "descend"):
                t.phase, t.count, t.entered, t.integ = 0, 0, False, np.zeros(3)
                restart_mem(self.mem[t.skill])
            elif t.count > 200 or (ph.stall_ok and t.count > (100 if ph.name == "carry" else 60)):
                # a lowering that has not arrived in 3 s rests on something: let go; a carry
                # gets 5 s (long carries crawl the last cm near the reach limit)
                self._advance(t)
            return a
        return a


# ----------------------------------------------------------------------------- policy


class ScriptedPolicy:
    """ActionChunkPolicy that solves LIBERO pick-and-place goals from privileged state."""

    def __init__(self, horizon: int = 8, name: str = "scripted_expert"):
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon: expected a positive int, got {horizon!r}")
        self.horizon = horizon
        self.name = name
        self._episodes: dict[str, Episode] = {}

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
            self._episodes[eid] = Episode(self.horizon)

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
                ep = self._episodes[eid] = Episode(self.horizon)
            out[i] = ep.plan(priv[i], int(np.asarray(obs.steps)[i]))
        return np.clip(out, -1.0, 1.0)


def make_scripted_policy(**kwargs: Any) -> ScriptedPolicy:
    """Factory: ``make_scripted_policy(horizon=8)``."""
    return ScriptedPolicy(**kwargs)
