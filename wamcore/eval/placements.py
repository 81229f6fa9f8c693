"""Object placements: wider-than-official initial states for recording, and the held-out check.

LIBERO's own init states barely move the objects (libero_object task 0: the soup does not move
at all over its 50 states), so demonstrations recorded from them teach one trajectory. With
``EvalSpec.placements`` set, trial ``i`` of a task starts instead from a state sampled here:
every movable object of the scene at a uniform position over the floor area its objects occupy
in the official states (widened by ``margin``), turned by a uniform yaw, with no two objects
closer than their footprints plus ``clearance`` and no contact between objects. The draw of
trial ``i`` depends only on (``seed``, task, i) through a tagged stream that no evaluation
draws from, so a placement is reproduced exactly in any process; the robot and everything else
come from the task's official init state 0. Objects named in ``anchored`` stay within ``jitter``
of their official state-0 position (the basket, say), the others roam. Objects named in
``shuffle`` (a subset of ``anchored``) trade official slots: in a trial that shuffles (a fraction
``shuffle_fraction`` of them, drawn per trial), each takes the state-0 position of another object
of the group under a uniform random permutation, so the target is seen at every slot of the scene
(``shuffle_derange``: a uniform derangement, every object of the group off its own slot).
Objects named in ``roam`` (also anchored) leave their slot in a share ``roam_fraction`` of the
trials for a uniform position over the whole area, so the target is also seen between and around
the slots; a roaming object that lands at a held-out (``exclude``) slot is drawn again.

A placement is described by each movable object's world x, y, z and yaw (radians): pre-settle,
as set in the state. :func:`coincidences` compares those with the official init states of the
evaluation suites, which is how a recording proves its placements held out.
"""

from __future__ import annotations

import itertools
import json
import math
from typing import Any, Sequence

import numpy as np
from pydantic import (Field, NonNegativeFloat, PositiveFloat, PositiveInt, ValidationError, model_serializer,
                      model_validator)

from wamcore.specs import StrictModel

#: tags the numpy stream of the placement draws; evaluation draws nothing from it
PLACEMENT_STREAM = 0x57A3C0
#: evaluation suites a recording must not coincide with (official init states)
EVAL_SUITES = ("libero_object", "libero_object_swap")
#: two placements coincide when every movable object is within this distance (metres, in x-y),
#: boundary included; distances are compared at COINCIDE_RESOLUTION, so float error in a
#: displacement of exactly the tolerance (0.0099999...) cannot decide the answer either way
COINCIDE_TOL = 0.01
COINCIDE_RESOLUTION = 1e-6


def coincide(d: float, tol: float = COINCIDE_TOL) -> bool:
    """Whether a largest displacement ``d`` (:func:`distance`) is within ``tol``: ``d <= tol``
    after rounding both to the micrometre."""
    digits = 6  # log10(1 / COINCIDE_RESOLUTION)
    return round(d, digits) <= round(tol, digits)


class TaskPlacement(StrictModel):
    """One task's own object names (each libero_object scene has its own objects): a field set
    here replaces the spec's field of the same name for that task's trials."""

    anchored: tuple[str, ...] | None = None
    shuffle: tuple[str, ...] | None = None
    roam: tuple[str, ...] | None = None
    exclude: tuple[dict[str, str], ...] | None = None
    require: tuple[dict[str, str], ...] | None = None

    @model_serializer(mode="wrap")
    def _drop_unset(self, handler):
        data = handler(self)
        return {k: v for k, v in data.items() if v is not None} if isinstance(data, dict) else data


class PlacementSpec(StrictModel):
    """Wide placements (see the module docstring); part of the eval spec when set."""

    kind: str = Field(default="wide", pattern="^wide$")
    seed: int = Field(default=1000, ge=1000, description="placement seed; >= 1000 so no eval seed (7) is reused")
    margin: NonNegativeFloat = 0.04
    clearance: NonNegativeFloat = 0.01
    yaw_range: NonNegativeFloat = Field(default=math.pi / 6, le=math.pi)
    max_tries: PositiveInt = 2000
    #: objects that stay near where official state 0 has them (within +-``jitter`` in x and y);
    #: the others roam over the whole area
    anchored: tuple[str, ...] = ()
    jitter: NonNegativeFloat = 0.05
    footprint_scale: PositiveFloat = 1.0
    #: anchored objects that trade their official slots under a random permutation per trial
    shuffle: tuple[str, ...] = ()
    #: the share of trials that shuffle (each trial draws it); the others keep every slot
    shuffle_fraction: float = Field(default=1.0, ge=0.0, le=1.0)
    #: a trial that shuffles moves every object of the group off its own slot (a derangement;
    #: with two objects, the swap), so ``shuffle_fraction`` is the share of trials in a changed layout
    shuffle_derange: bool = False
    #: anchored objects that, in a share ``roam_fraction`` of the trials (each trial draws it),
    #: take a uniform position over the whole area instead of their (shuffled) slot
    roam: tuple[str, ...] = ()
    roam_fraction: float = Field(default=0.5, ge=0.0, le=1.0)
    #: 0: every trial starts the arm where official state 0 has it. Else the arm starts at the
    #: robot's nominal joint pose plus Gaussian noise of this standard deviation (radians) per
    #: joint, drawn per trial: robosuite's own initialisation noise is 0.02, and libero_object's
    #: init states spread 0.018-0.021 per joint (libero_object_swap's all start at the nominal pose)
    robot_joint_noise: float = Field(default=0.0, ge=0.0, le=0.2)
    #: slot maps (object -> the object whose official state-0 spot it takes) that no trial may
    #: contain: held-out slot permutations (issue 39). A trial contains a map when every object
    #: the map names takes the named slot; the permutation is redrawn until it contains none
    exclude: tuple[dict[str, str], ...] = ()
    #: every trial contains one of these maps (a validation set with the target at held-out
    #: slots); needs shuffle_fraction 1
    require: tuple[dict[str, str], ...] = ()
    #: an object within this x-y distance (metres) of a slot's official spot is at that slot
    #: (the check of a recording against ``exclude``); at least jitter * sqrt(2)
    slot_radius: PositiveFloat = 0.05
    #: task -> its own objects and maps (a multi-task size: a scene's slots are its objects');
    #: a task not named here uses the fields above
    per_task: dict[int, TaskPlacement] = Field(default_factory=dict)

    def for_task(self, task: int) -> "PlacementSpec":
        """The spec that draws ``task``'s trials: its ``per_task`` fields in place of the shared ones."""
        own = self.per_task.get(int(task))
        if own is None:
            return self.model_copy(update={"per_task": {}}) if self.per_task else self
        fields = self.model_dump(mode="json", exclude={"per_task"}) | own.model_dump(mode="json", exclude_none=True)
        try:
            return PlacementSpec.model_validate(fields)
        except ValidationError as e:
            why = "; ".join(err["msg"].removeprefix("Value error, ") for err in e.errors())
            raise ValueError(f"placements.per_task[{task}]: {why}") from e

    @model_serializer(mode="wrap")
    def _drop_unset_slot_maps(self, handler):
        # left out when unused, so specs saved before the fields existed compare equal
        data = handler(self)
        if isinstance(data, dict):
            for k in ("exclude", "require"):
                if not data.get(k):
                    data.pop(k, None)
            if not data.get("roam"):
                data.pop("roam", None)
                data.pop("roam_fraction", None)
            if not data.get("per_task"):
                data.pop("per_task", None)
            if "exclude" not in data and "require" not in data and data.get("slot_radius") == 0.05:
                data.pop("slot_radius", None)
        return data

    @model_validator(mode="after")
    def _slot_maps_are_drawable(self) -> "PlacementSpec":
        for field in ("exclude", "require"):
            for i, m in enumerate(getattr(self, field)):
                check_slot_map(m, self.shuffle, f"placements.{field}[{i}]")
        if not (self.exclude or self.require):
            return self
        if self.require and self.roam and self.roam_fraction > 0.0:
            raise ValueError(f"placements.require: needs roam_fraction 0 (got {self.roam_fraction} with roam "
                             f"{list(self.roam)}); a roaming object leaves the slot a required map names")
        if self.require and self.shuffle_fraction < 1.0:
            raise ValueError(f"placements.require: needs shuffle_fraction 1 (got {self.shuffle_fraction}); a trial that "
                             "keeps every slot contains none of the required maps")
        identity = {n: n for n in self.shuffle}
        for i, m in enumerate(self.exclude):
            if self.shuffle_fraction < 1.0 and contains_slots(identity, m):
                raise ValueError(f"placements.exclude[{i}]: {m} is the official layout's, which every trial that keeps "
                                 f"its slots (shuffle_fraction {self.shuffle_fraction} < 1) would record")
        if self.jitter * math.sqrt(2) > self.slot_radius + 1e-12:
            raise ValueError(f"placements.slot_radius: {self.slot_radius} m is under jitter * sqrt(2) = "
                             f"{self.jitter * math.sqrt(2):.4f} m: a jittered object could leave its slot's radius")
        if len(self.shuffle) <= 8 and not any(
                allowed_slots(self, dict(zip(self.shuffle, p))) for p in itertools.permutations(self.shuffle)):
            raise ValueError(f"placements.exclude / placements.require: no permutation of {list(self.shuffle)} "
                             "satisfies them (and shuffle_derange)")
        return self

    @model_validator(mode="after")
    def _per_task_is_drawable(self) -> "PlacementSpec":
        for task in self.per_task:
            self.for_task(task)
        return self

    @model_validator(mode="after")
    def _shuffle_is_anchored(self) -> "PlacementSpec":
        loose = sorted(set(self.shuffle) - set(self.anchored))
        if loose:
            raise ValueError(f"placements.shuffle: {loose} are not in placements.anchored; only anchored objects "
                             "have an official slot to trade")
        loose = sorted(set(self.roam) - set(self.anchored))
        if loose:
            raise ValueError(f"placements.roam: {loose} are not in placements.anchored; name the anchored objects "
                             "that sometimes leave their slot (the others roam in every trial)")
        if len(set(self.roam)) != len(self.roam):
            raise ValueError(f"placements.roam: {list(self.roam)} names an object twice")
        if len(set(self.shuffle)) != len(self.shuffle):
            raise ValueError(f"placements.shuffle: {list(self.shuffle)} names an object twice")
        if self.shuffle_derange and len(self.shuffle) < 2:
            raise ValueError(f"placements.shuffle_derange: needs at least two objects in placements.shuffle to move "
                             f"each off its slot, got {list(self.shuffle)}")
        return self


def check_slot_map(m: dict[str, str], group: Sequence[str], field: str) -> None:
    """A slot map names objects of the shuffle group, each at another group object's slot, no slot twice."""
    if not m:
        raise ValueError(f"{field}: empty; name at least one object and the slot it takes")
    loose = sorted((set(m) | set(m.values())) - set(group))
    if loose:
        raise ValueError(f"{field}: {loose} are not in placements.shuffle {list(group)}; only the objects that trade "
                         "slots have a slot the permutation decides")
    if len(set(m.values())) != len(m):
        raise ValueError(f"{field}: {m} puts two objects at one slot")


def contains_slots(slots: dict[str, str], m: dict[str, str]) -> bool:
    """Whether a trial's slot assignment (object -> whose slot it takes) contains the map ``m``."""
    return all(slots.get(k) == v for k, v in m.items())


def allowed_slots(spec: "PlacementSpec", slots: dict[str, str]) -> bool:
    """Whether a shuffled trial may take this slot assignment (derangement, exclude, require)."""
    if spec.shuffle_derange and any(slots[n] == n for n in spec.shuffle):
        return False
    if any(contains_slots(slots, m) for m in spec.exclude):
        return False
    return not spec.require or any(contains_slots(slots, m) for m in spec.require)


def at_slots(placement: dict[str, Sequence[float]], m: dict[str, str], slot_xy: dict[str, Sequence[float]],
             radius: float) -> bool:
    """Whether a placement (object poses) holds the map ``m`` geometrically: every object it names
    within ``radius`` (x-y) of the named slot's official spot (``slot_xy``: official state 0)."""
    return all(k in placement and math.dist(placement[k][:2], slot_xy[v][:2]) <= radius for k, v in m.items())


# --------------------------------------------------------------------------- scene access


def _domain(env: Any) -> Any:
    """The BDDL domain env (has ``objects_dict`` and ``sim``) of an OffScreenRenderEnv or itself."""
    for cand in (env, getattr(env, "env", None)):
        if cand is not None and hasattr(cand, "objects_dict") and hasattr(cand, "sim"):
            return cand
    raise TypeError(f"expected a LIBERO env with objects_dict and sim, got {type(env).__name__}")


def _arm_joints(env: Any) -> tuple[np.ndarray, np.ndarray]:
    """(qpos addresses, nominal joint positions) of the scene's single robot arm."""
    robots = getattr(_domain(env), "robots", None)
    if not robots or len(robots) != 1:
        raise ValueError("placements.robot_joint_noise: needs a scene with exactly one robot")
    robot = robots[0]
    return np.asarray(robot._ref_joint_pos_indexes, dtype=int), np.asarray(robot.init_qpos, dtype=np.float64)


def movable_objects(env: Any) -> dict[str, int]:
    """Name -> qpos address of the free joint of each movable object of the scene."""
    dom = _domain(env)
    out = {}
    for name, obj in dom.objects_dict.items():
        joints = list(getattr(obj, "joints", []) or [])
        if not joints:
            continue
        adr = dom.sim.model.get_joint_qpos_addr(joints[0])
        if isinstance(adr, tuple) and adr[1] - adr[0] == 7:  # a free joint: pos(3) + quat(4)
            out[name] = int(adr[0])
    return out


def _yaw(q_wxyz: np.ndarray) -> float:
    w, x, y, z = q_wxyz
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _rotate_z(q_wxyz: np.ndarray, angle: float) -> np.ndarray:
    """Quaternion of a world-z rotation by ``angle`` applied after ``q`` (MuJoCo's w, x, y, z)."""
    c, s = math.cos(angle / 2), math.sin(angle / 2)
    w, x, y, z = q_wxyz
    return np.array([c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w])


def poses_from_state(state: np.ndarray, objects: dict[str, int]) -> dict[str, list[float]]:
    """Each object's [x, y, z, yaw] from a flattened MuJoCo state (time, qpos, qvel)."""
    q = np.asarray(state, dtype=np.float64)[1:]
    return {n: [*(round(float(v), 5) for v in q[a:a + 3]), round(_yaw(q[a + 3:a + 7]), 5)] for n, a in objects.items()}


_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)


def _footprints(env: Any, objects: dict[str, int]) -> dict[str, float]:
    """x-y radius of each object's collision geoms (their bounding boxes) around its body origin."""
    dom = _domain(env)
    m, d = dom.sim.model, dom.sim.data
    parent = np.asarray(m.body_parentid)
    radius = {}
    for name, adr in objects.items():
        jnt = int(np.nonzero(np.asarray(m.jnt_qposadr) == adr)[0][0])
        root = int(m.jnt_bodyid[jnt])
        bodies = {root}
        for b in range(root + 1, m.nbody):
            if int(parent[b]) in bodies:
                bodies.add(b)
        r = 0.0
        for g in range(m.ngeom):
            if int(m.geom_bodyid[g]) in bodies and (int(m.geom_contype[g]) or int(m.geom_conaffinity[g])):
                c, h = np.asarray(m.geom_aabb[g][:3]), np.asarray(m.geom_aabb[g][3:])
                world = (_CORNERS * h + c) @ np.asarray(d.geom_xmat[g]).reshape(3, 3).T + np.asarray(d.geom_xpos[g])
                r = max(r, float(np.linalg.norm(world[:, :2] - np.asarray(d.body_xpos[root][:2]), axis=1).max()))
        radius[name] = r
    return radius


def _object_contact(env: Any, objects: dict[str, int]) -> bool:
    """Whether any two different movable objects touch in the current (forwarded) state."""
    dom = _domain(env)
    m, d = dom.sim.model, dom.sim.data
    roots = {}
    for name, adr in objects.items():
        jnt = int(np.nonzero(np.asarray(m.jnt_qposadr) == adr)[0][0])
        roots[int(m.jnt_bodyid[jnt])] = name
    def owner(geom: int):
        b = int(m.geom_bodyid[geom])
        while b not in roots and b != 0:  # up the tree to an object root or the world
            b = int(m.body_parentid[b])
        return roots.get(b)

    for i in range(int(d.ncon)):
        c = d.contact[i]
        a, b = owner(int(c.geom1)), owner(int(c.geom2))
        if a is not None and b is not None and a != b:
            return True
    return False


# --------------------------------------------------------------------------- sampling


def placement_rng(spec: PlacementSpec, task: int, trial: int) -> np.random.Generator:
    return np.random.default_rng([PLACEMENT_STREAM, int(spec.seed), int(task), int(trial)])


def sample_init_states(env: Any, spec: PlacementSpec, task: int, trials: int,
                       official: np.ndarray) -> np.ndarray:
    """``trials`` flattened init states (time, qpos, qvel) of wide placements for ``task``.

    Uses ``env``'s simulator to check contacts and leaves it in official state 0."""
    spec = spec.for_task(task)
    dom = _domain(env)
    sim = dom.sim
    objects = movable_objects(env)
    if not objects:
        raise ValueError("placements: the scene has no movable object with a free joint")
    for field in ("anchored", "shuffle"):
        unknown = sorted(set(getattr(spec, field)) - set(objects))
        if unknown:
            raise ValueError(f"placements.{field}: {unknown} are not movable objects of this scene {sorted(objects)}")
    base = np.asarray(official[0], dtype=np.float64)
    nq = sim.model.nq
    all_xy = np.concatenate([np.asarray(official)[:, 1 + a:1 + a + 2] for a in objects.values()])
    lo, hi = all_xy.min(0) - spec.margin, all_xy.max(0) + spec.margin
    sim.set_state_from_flattened(base)
    sim.forward()
    radius = {n: r * spec.footprint_scale for n, r in _footprints(env, objects).items()}
    order = [n for n in objects if n in spec.anchored] + [n for n in objects if n not in spec.anchored]
    arm = _arm_joints(env) if spec.robot_joint_noise > 0 else None
    out = []
    for trial in range(trials):
        rng = placement_rng(spec, task, trial)
        shuffles = bool(spec.shuffle) and rng.uniform() < spec.shuffle_fraction
        # drawn only when roam is set, so every size without it draws exactly as before
        roaming = set(spec.roam) if spec.roam and rng.uniform() < spec.roam_fraction else set()
        for _ in range(spec.max_tries):
            slot = {n: n for n in objects}  # whose official state-0 position each object takes
            if shuffles:  # a fresh permutation per try: some cannot fit (a wide object in a tight slot)
                group = sorted(spec.shuffle)
                perm = rng.permutation(len(group))
                # rejection (a derangement: about e tries; held-out maps): stays on the tagged stream,
                # and draws exactly as before when no map is declared
                while not allowed_slots(spec, dict(zip(group, (group[i] for i in perm)))):
                    perm = rng.permutation(len(group))
                slot.update(zip(group, (group[i] for i in perm)))
            state = base.copy()
            q = state[1:1 + nq]
            placed: dict[str, np.ndarray] = {}
            ok = True
            for n in order:
                a = objects[n]
                if n in spec.anchored and n not in roaming:
                    home = objects[slot[n]]
                    xy = base[1 + home:1 + home + 2] + rng.uniform(-spec.jitter, spec.jitter, size=2)
                else:
                    xy = rng.uniform(lo, hi)
                yaw = rng.uniform(-spec.yaw_range, spec.yaw_range)
                if any(np.linalg.norm(xy - p) < radius[n] + radius[m] + spec.clearance for m, p in placed.items()):
                    ok = False
                    break
                placed[n] = xy
                q[a:a + 2] = xy
                q[a + 3:a + 7] = _rotate_z(q[a + 3:a + 7], yaw)
            if not ok:
                continue
            if arm is not None:  # drawn after the objects: unless the contact check then rejects the try,
                # the objects are placed as a noise-free recording places them
                idx, nominal = arm
                q[idx] = nominal + rng.normal(0.0, spec.robot_joint_noise, size=len(idx))
            state[1 + nq:] = 0.0  # at rest
            sim.set_state_from_flattened(state)
            sim.forward()
            if _object_contact(env, objects):
                continue
            held = [(i, m) for i, m in enumerate(spec.exclude)
                    if at_slots({n: q[objects[n]:objects[n] + 2] for n in objects}, m,
                                {n: base[1 + objects[n]:1 + objects[n] + 2] for n in objects}, spec.slot_radius)]
            if any(roaming & set(m) for _, m in held):
                continue  # a roaming object landed at a held-out slot: draw again
            if held:  # the last guard: a held-out layout is never handed to a recording
                i, m = held[0]
                raise ValueError(f"placements.exclude[{i}]: task {task} trial {trial} would place {m} "
                                 f"(within slot_radius {spec.slot_radius} m); refusing to record a held-out layout")
            out.append(state)
            break
        else:
            raise ValueError(f"placements: no collision-free placement for task {task} trial {trial} in "
                             f"{spec.max_tries} tries (area {lo.round(3).tolist()}..{hi.round(3).tolist()}); "
                             "raise placements.margin or lower placements.clearance")
    sim.set_state_from_flattened(base)
    sim.forward()
    return np.stack(out)


# --------------------------------------------------------------------------- comparison


def distance(a: dict[str, Sequence[float]], b: dict[str, Sequence[float]]) -> float:
    """Largest x-y displacement of an object present in both placements (metres)."""
    shared = sorted(set(a) & set(b))
    if not shared:
        raise ValueError(f"placements share no object ({sorted(a)} vs {sorted(b)})")
    return max(math.dist(a[n][:2], b[n][:2]) for n in shared)


def coincidences(recorded: Sequence[dict[str, Any]], references: dict[tuple[str, int], list[dict]],
                 tol: float = COINCIDE_TOL) -> list[dict[str, Any]]:
    """Recorded placements within ``tol`` (:func:`coincide`) of a reference placement of the same task.

    ``recorded``: dicts with ``key``, ``task`` and ``placement`` (object poses). ``references``:
    (suite, task) -> the poses of each official init state. Returns one row per coincidence."""
    out = []
    for ep in recorded:
        for (suite, task), states in references.items():
            if task != ep["task"]:
                continue
            for i, ref in enumerate(states):
                d = distance(ep["placement"], ref)
                if coincide(d, tol):
                    out.append({"key": ep["key"], "eval_key": f"{suite}/{task}/{i}", "distance_m": round(d, 5)})
    return out


def recorded_placements(dataset) -> list[dict[str, Any]]:
    """Each episode's key, task and placement from a recording's episode metadata."""
    rows = []
    for e in dataset.episodes:
        if "placement" not in e:
            raise ValueError(f"{dataset.root}: episode {e.get('key', e['index'])} has no placement metadata "
                             "(recorded before placements were kept); re-record it")
        rows.append({"key": e["key"], "task": int(e["task_id"]), "placement": json.loads(e["placement"]),
                     "kind": e.get("placement_kind"), "seed": e.get("placement_seed")})
    return rows


def object_poses(env: Any) -> dict[str, Any]:
    """Privileged extractor for the replay baseline: each movable object's [x, y, z, yaw] now."""
    dom = _domain(env)
    objects = movable_objects(env)
    state = np.concatenate([[0.0], np.asarray(dom.sim.data.qpos, dtype=np.float64)])
    return {"object_poses": poses_from_state(state, objects)}

