"""LIBERO access: task resolution, environment creation and the eval spec's observation preprocessing.

Everything that imports mujoco runs in a worker process, after ``MUJOCO_GL`` is set there.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from wamcore.errors import WamcoreError
from wamcore.eval.placements import sample_init_states
from wamcore.eval.spec import EvalSpec


class EvalInputError(WamcoreError, ValueError):
    """A suite, task or policy input that does not exist or does not fit the spec."""


@dataclass(frozen=True)
class TaskRef:
    suite: str
    task: int
    name: str
    instruction: str


def _suite(name: str):
    """The suite object; LIBERO's chatter goes to stderr so stdout stays machine-readable."""
    import contextlib
    import sys

    from libero.libero import benchmark

    with contextlib.redirect_stdout(sys.stderr):
        return benchmark.get_benchmark_dict()[name]()


def _suite_names() -> list[str]:
    from libero.libero import benchmark

    return list(benchmark.get_benchmark_dict())


def bddl_language(task) -> str:
    """The instruction a task's BDDL file states (``(:language ...)``), lower case."""
    import re

    from libero.libero import get_libero_path

    path = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    if not os.path.isfile(path):
        raise EvalInputError(f"{path}: the task's BDDL file is not installed")
    with open(path) as f:
        found = re.search(r"\(:language\s+([^)]*)\)", f.read())
    if found is None:
        raise EvalInputError(f"{path}: no (:language ...) in the BDDL file")
    return " ".join(found.group(1).lower().split())


#: LIBERO-PRO's suites that rewrite the instruction in the BDDL file but keep the base task's file
#: name, from which LIBERO derives ``task.language``: rephrased (``_lan``), another goal (``_task``)
INSTRUCTION_PERTURBED = ("_lan", "_task")


def task_instruction(task, suite: str, source: str = "auto") -> str:
    """What the policy is told for ``task`` of ``suite``. ``task``: LIBERO's ``task.language``,
    derived from the BDDL file's name (the string LIBERO policies are trained and evaluated
    on); ``bddl``: the BDDL file's own ``(:language ...)``; ``auto``: the BDDL's in the suites
    that perturb the instruction (``INSTRUCTION_PERTURBED``), where ``task.language`` would tell
    the policy the unperturbed one, else the name's."""
    if source == "task" or (source == "auto" and not suite.endswith(INSTRUCTION_PERTURBED)):
        return task.language
    return bddl_language(task)


def resolve_tasks(spec: EvalSpec) -> list[TaskRef]:
    """The tasks the spec names, in spec order; unknown names raise with the valid ones listed."""
    bench = _suite_names()
    refs: list[TaskRef] = []
    for s in spec.suites:
        if s.name not in bench:
            standard = [n for n in ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")]
            raise EvalInputError(
                f"unknown LIBERO suite {s.name!r}; valid suites: {standard} "
                f"(and {len(bench) - len(standard)} LIBERO-PRO variants: {sorted(set(bench) - set(standard))})"
            )
        suite = _suite(s.name)
        names = [suite.get_task(i).name for i in range(suite.n_tasks)]
        chosen = range(suite.n_tasks) if s.tasks == "all" else s.tasks
        for t in chosen:
            if isinstance(t, int):
                if not 0 <= t < suite.n_tasks:
                    raise EvalInputError(
                        f"suite {s.name!r}: task index {t} out of range 0..{suite.n_tasks - 1}; tasks: {names}"
                    )
                idx = t
            else:
                if t not in names:
                    raise EvalInputError(f"suite {s.name!r}: unknown task {t!r}; valid tasks: {names}")
                idx = names.index(t)
            task = suite.get_task(idx)
            refs.append(TaskRef(suite=s.name, task=idx, name=task.name,
                                instruction=task_instruction(task, s.name, spec.instruction_source)))
    if spec.goals is not None:  # a goal override the scene cannot take fails before anything runs
        from wamcore.eval.goals import GoalError

        try:
            check_goals(spec, refs)
        except GoalError as exc:
            raise EvalInputError(str(exc)) from None
    return refs


CONTROL_HZ = 20  # LIBERO's control frequency: one env.step is 1/20 s
#: tags the numpy stream of the language control's object draws (instruction_control other_object)
CONTROL_STREAM = 0x1A9C71


class LiberoTaskEnv:
    """One task's environment, reused across its trials (creation takes seconds).

    Rendering is on demand by default: robosuite renders every camera at every step, but the
    harness needs images only where the policy or a video reads them. The camera sensors are
    gated, and ``step(action, render=True)`` opens the gate for that step only. The sensors are
    still sampled at the same sub-steps, so the images that are rendered are the ones every-step
    rendering gives, and the physics never sees the difference. ``on_demand=False`` renders at
    every step (robosuite's own behaviour), for comparison.
    """

    def __init__(self, spec: EvalSpec, suite_name: str, task: int, on_demand: bool = True):
        os.environ.setdefault("MUJOCO_GL", "egl")
        from libero.libero import get_libero_path
        from libero.libero.envs import OffScreenRenderEnv

        self.spec = spec
        suite = _suite(suite_name)
        t = suite.get_task(task)
        self.instruction = task_instruction(t, suite_name, spec.instruction_source)
        self.init_states = np.asarray(suite.get_task_init_states(task))
        if spec.placements is None and spec.trials_per_task > len(self.init_states):
            raise EvalInputError(
                f"trials_per_task={spec.trials_per_task} but {suite_name} task {task} has only "
                f"{len(self.init_states)} init states"
            )
        bddl = os.path.join(get_libero_path("bddl_files"), t.problem_folder, t.bddl_file)
        kwargs = dict(bddl_file_name=bddl, camera_heights=spec.render_size, camera_widths=spec.render_size,
                      hard_reset=spec.hard_reset)
        if spec.render_cameras:
            kwargs["camera_names"] = list(spec.cameras.values())
        else:
            kwargs.update(use_camera_obs=False, has_offscreen_renderer=False)
        self.on_demand = bool(on_demand and spec.render_cameras)
        self._image_keys = [f"{cam}_image" for cam in spec.cameras.values()] if spec.render_cameras else []
        self._gate_open = not self.on_demand
        self._renders = 0  # camera renders made through the gate (on demand)
        self.env = OffScreenRenderEnv(**kwargs)
        self._task, self._where = task, f"{suite_name} task {task}"
        self._goal = None
        if spec.goals is not None:  # trials that name another object of the scene (wamcore.eval.goals)
            from wamcore.eval import goals

            e = self.env.env
            base = [[str(a) for a in g] for g in e.parsed_problem["goal_state"]]
            _, movable = scene_goal(t)
            _, target, region = goals.single_goal(base, movable, self._where)
            pool = goals.candidates(spec.goals, t.bddl_file, target, region, movable,
                                    held_out_pairs(spec.goals.held_out), self._where)
            self._goal = (base, self.instruction, target, pool)
        self._told = self.instruction  # the trial's instruction before a language control
        self._control_pool: list[str] = []
        if spec.instruction_control == "other_object":
            from wamcore.eval import goals

            goal_state, movable = scene_goal(t)
            _, target, region = goals.single_goal(goal_state, movable, self._where)
            self._control_pool = sorted(o for o in movable if not region.startswith(o + "_"))  # not the container
        if spec.placements is not None:  # recording from wide placements instead of the official states

            self.init_states = sample_init_states(self.env, spec.placements, task, spec.trials_per_task,
                                                  self.init_states)
        if self.on_demand:
            self._gate_cameras()

    def _gate_cameras(self) -> None:
        """Wrap the camera sensors, now and whenever a hard reset makes new ones."""
        rs = self.env.env  # the robosuite problem env
        create = rs._create_camera_sensors
        keys = set(self._image_keys)

        def create_camera_sensors(*args, **kwargs):
            sensors, names = create(*args, **kwargs)
            return [self._gated(f) if n in keys else f for f, n in zip(sensors, names)], names

        rs._create_camera_sensors = create_camera_sensors
        for key in self._image_keys:
            rs.modify_observable(key, "sensor", self._gated(rs._observables[key]._sensor))

    def _gated(self, sensor):
        blank = np.zeros((self.spec.render_size, self.spec.render_size, 3), dtype=np.uint8)

        def gated(obs_cache):
            if not self._gate_open:
                return blank
            self._renders += 1
            return sensor(obs_cache)

        gated.__modality__ = sensor.__modality__  # robosuite's @sensor marker
        return gated

    def _run(self, fn, render: bool):
        """``fn()`` with the camera gate open iff ``render``; unrendered images are removed from obs."""
        if not self.on_demand:
            return fn()
        before = self._renders
        self._gate_open = render
        try:
            out = fn()
        finally:
            self._gate_open = False
        obs = out[0] if isinstance(out, tuple) else out
        if render and self._renders - before < len(self._image_keys):
            raise RuntimeError(f"on-demand rendering: cameras {self._image_keys} were not sampled during the step; "
                               "the simulator's observation schedule differs from the one this harness assumes")
        if not render:
            for key in self._image_keys:
                obs.pop(key, None)  # never let a blank image reach a reader
        return out

    def reset(self, trial: int, render: bool = True) -> dict:
        """Seed, reset, load init state ``trial``, then the settle steps; images rendered for the last."""
        self.env.seed(self.spec.seed)  # per episode, so results do not depend on worker scheduling
        self._run(self.env.reset, render=False)
        if self._goal is not None:  # after the reset, which a hard reset rebuilds the problem in
            self._name_goal(trial)
        if self.spec.instruction_control != "none":
            self._control_instruction(trial)
        # robosuite keeps the gripper's command integrator across resets that reuse the sim
        # (hard_reset=false); a new env starts it at zero, so an episode must not depend on the last
        for robot in self.env.env.robots:
            robot.gripper.current_action = np.zeros(robot.gripper.dof)
        n = self.spec.settle_steps
        self._lift_base = None  # the settle steps are not the policy's
        obs = self._run(lambda: self.env.set_init_state(self.init_states[trial]), render=render and n == 0)
        for i in range(n):
            obs, _, _, _ = self._run(lambda: self.env.step(self.spec.settle_action), render=render and i == n - 1)
        self._lift_base, self._lift_max, self._lift_first, self._lift_step = self._heights(), {}, {}, 0
        goal = self.goal_objects()  # after _name_goal: the trial's own goal object
        self._approach = _no_approach(goal[0] if goal else None)
        return obs

    def _name_goal(self, trial: int) -> None:
        """This trial's goal object: the task's goal predicate and instruction rewritten, so the
        simulator's success check and the scripted demonstrator (which reads the goal) follow it."""
        from wamcore.eval import goals

        base, instruction, target, pool = self._goal
        obj = goals.goal_for_trial(self.spec.goals, self._task, trial, target, pool)
        goal_state, self.instruction = goals.rewrite(base, instruction, target, obj, self._where)
        e = self.env.env
        e.parsed_problem["goal_state"] = goal_state
        e.obj_of_interest = [obj if o == target else o for o in e.obj_of_interest]

    def _control_instruction(self, trial: int) -> None:
        """The language control's instruction for this trial; the goal (and success) stay."""
        told = self.instruction if self._goal is not None else self._told
        if self.spec.instruction_control == "blank":
            self.instruction = ""
            return
        from wamcore.eval import goals

        goal = self.goal_objects()
        pool = [o for o in self._control_pool if o not in goal]
        if not goal or not pool:
            raise EvalInputError(f"instruction_control: {self._where} has no other movable object to name "
                                 f"(goal {goal}, scene {self._control_pool})")
        obj = pool[int(np.random.default_rng([CONTROL_STREAM, self._task, trial]).integers(len(pool)))]
        self.instruction = goals.rewrite([], told, goal[0], obj, self._where)[1]

    def told_objects(self) -> list[str]:
        """The objects the instruction this trial told names to be moved (adherence: one of them
        lifted); the goal's container ("in the basket") is not one of them."""
        import re

        from wamcore.eval.goals import phrase

        e = self.env.env
        regions = [str(a) for g in e.parsed_problem["goal_state"] for a in list(g)[2:]]
        return sorted(o for o in e.objects_dict if not any(r.startswith(o + "_") for r in regions)
                      and re.search(rf"\b{re.escape(phrase(o))}\b", self.instruction, flags=re.IGNORECASE))

    def step(self, action: np.ndarray, render: bool = True):
        """One control step; with on-demand rendering, camera images are in obs only if ``render``."""
        out = self._run(lambda: self.env.step(action), render=render)
        self._track_lift()
        self._track_approach(action)
        return out

    # ------------------------------------------------------------------ which object was lifted

    def _heights(self) -> dict[str, float]:
        e = self.env.env
        return {name: float(e.sim.data.body_xpos[e.obj_body_id[name]][2]) for name in e.objects_dict}

    def _track_lift(self) -> None:
        base = getattr(self, "_lift_base", None)
        if base is None:
            return
        self._lift_step += 1
        for name, z in self._heights().items():
            rise = z - base.get(name, z)
            if rise > self._lift_max.get(name, 0.0):
                self._lift_max[name] = rise
            if rise >= LIFT_HEIGHT and name not in self._lift_first:
                self._lift_first[name] = self._lift_step

    def _track_approach(self, action) -> None:
        # where the gripper was when it first closed, relative to the goal object: a failed grasp
        # reads as beside (x-y), above (z) or never closed, instead of only "nothing lifted"
        state = getattr(self, "_approach", None)
        if state is None or state["object"] is None:
            return
        e = self.env.env
        eef = np.asarray(e.sim.data.site_xpos[e.robots[0].eef_site_id], dtype=np.float64)
        offset = eef - np.asarray(e.sim.data.body_xpos[e.obj_body_id[state["object"]]], dtype=np.float64)
        xy = float(np.hypot(offset[0], offset[1]))
        if state["min_xy"] is None or xy < state["min_xy"]:
            state["min_xy"] = xy
        if state["close_step"] is None and float(np.asarray(action)[-1]) > 0:  # LIBERO: +1 closes
            state["close_step"], state["close_offset"] = self._lift_step, offset

    def approach(self) -> dict:
        """The gripper (end-effector site) against the first goal object over the episode: its
        closest x-y distance (m), and the step and x-y-z offset (m) of the first close command
        (None: never closed)."""
        state = getattr(self, "_approach", None) or _no_approach(None)
        off = state["close_offset"]
        return {"object": state["object"],
                "min_xy_m": None if state["min_xy"] is None else round(state["min_xy"], 4),
                "close_step": state["close_step"],
                "close_offset_m": None if off is None else [round(float(v), 4) for v in off]}

    def lifted(self) -> list[str]:
        """The movable objects raised at least ``LIFT_HEIGHT`` above where the episode started them,
        in the order they first were (from the simulator's body positions at every step)."""
        first = getattr(self, "_lift_first", {})
        return sorted(first, key=lambda n: (first[n], n))

    def max_rise(self) -> dict[str, float]:
        """Each movable object's largest height above its start during the episode (m)."""
        return {n: round(v, 4) for n, v in sorted(getattr(self, "_lift_max", {}).items())}

    def goal_objects(self) -> list[str]:
        """The movable objects the task's goal predicates name (BDDL ``goal_state``)."""
        e = self.env.env
        names = [str(t) for g in e.parsed_problem["goal_state"] for t in list(g)[1:]]
        return [n for n in dict.fromkeys(names) if n in e.objects_dict]

    def sim_state(self) -> np.ndarray:
        """The flattened MuJoCo state (time, qpos, qvel)."""
        return np.asarray(self.env.get_sim_state(), dtype=np.float64)

    def close(self) -> None:
        try:
            self.env.close()
        except Exception:  # teardown of EGL contexts can fail at exit; nothing to save
            pass


def _no_approach(obj: str | None) -> dict:
    """An episode's approach before its first step: the goal object, nothing tracked yet."""
    return {"object": obj, "min_xy": None, "close_step": None, "close_offset": None}


#: an object counts as lifted once it is this far (m) above where the episode started it: clear of
#: the table and of the basket's rim wobble, below any carry height of the scripted policy
LIFT_HEIGHT = 0.05


def state_digest(state: np.ndarray) -> str:
    """SHA-256 of a float64 state vector's bytes: equal digests mean bitwise-equal states."""
    import hashlib

    return hashlib.sha256(np.ascontiguousarray(state, dtype=np.float64).tobytes()).hexdigest()


def quat_to_axis_angle(quat_xyzw: np.ndarray) -> np.ndarray:
    """Axis-angle (3,) of a unit quaternion in robosuite's (x, y, z, w) order."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    w = float(np.clip(q[3], -1.0, 1.0))
    s = np.sqrt(max(1.0 - w * w, 0.0))
    if s < 1e-8:
        return np.zeros(3, dtype=np.float64)
    return q[:3] * (2.0 * np.arccos(w) / s)


def state_vector(obs: dict) -> np.ndarray:
    return np.concatenate(
        [obs["robot0_eef_pos"], quat_to_axis_angle(obs["robot0_eef_quat"]), obs["robot0_gripper_qpos"]]
    ).astype(np.float32)


def upright(img: np.ndarray, spec: EvalSpec) -> np.ndarray:
    return np.ascontiguousarray(img[::-1, ::-1]) if spec.rotate_180 else img


def resize_with_pad(img: np.ndarray, size: int) -> np.ndarray:
    """Keep the aspect ratio, pad with black to a ``size`` x ``size`` square (bilinear)."""
    from PIL import Image

    h, w = img.shape[:2]
    if (h, w) == (size, size):
        return img
    scale = size / max(h, w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    resized = np.asarray(Image.fromarray(img).resize((nw, nh), Image.BILINEAR))
    out = np.zeros((size, size, 3), dtype=np.uint8)
    top, left = (size - nh) // 2, (size - nw) // 2
    out[top : top + nh, left : left + nw] = resized
    return out


def policy_images(obs: dict, spec: EvalSpec) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(images at the policy size, upright images at render size for video) per view."""
    if not spec.render_cameras:
        return {}, {}
    full = {view: upright(obs[f"{cam}_image"], spec) for view, cam in spec.cameras.items()}
    return {v: resize_with_pad(im, spec.policy_image_size) for v, im in full.items()}, full


def video_frame(obs: dict, spec: EvalSpec) -> np.ndarray:
    """The views side by side, upright, at render size."""
    return np.concatenate([upright(obs[f"{cam}_image"], spec) for cam in spec.cameras.values()], axis=1)


def video_stride(video_fps: int) -> int:
    """Control steps per video frame; the video's rate must divide the control rate."""
    if not isinstance(video_fps, int) or video_fps < 1 or CONTROL_HZ % video_fps:
        divisors = [d for d in range(1, CONTROL_HZ + 1) if CONTROL_HZ % d == 0]
        raise EvalInputError(f"video fps {video_fps!r}: must divide the {CONTROL_HZ} Hz control rate, one of {divisors}")
    return CONTROL_HZ // video_fps


def postprocess_action(action: np.ndarray, spec: EvalSpec) -> np.ndarray:
    a = np.asarray(action, dtype=np.float64).copy()
    if spec.clip_actions:
        a = np.clip(a, -1.0, 1.0)
    if spec.binarize_gripper:
        a[-1] = 1.0 if a[-1] > 0 else -1.0
    return a


# --------------------------------------------------------------------------- goal overrides (wamcore.eval.goals)


def held_out_pairs(suite: str | None) -> set[tuple[str, str]]:
    """The (BDDL file name, named object) of every task of ``suite``: its scenes keep the base
    task's file name, and its goal names another object."""
    if suite is None:
        return set()
    s = _suite(suite)
    return {(s.get_task(i).bddl_file, obj) for i in range(s.n_tasks) for obj in task_targets(suite, i)}


def task_targets(suite: str, task: int) -> list[str]:
    import os
    import re

    from libero.libero import get_libero_path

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
    from wamcore.eval.goals import candidates, single_goal, target_span

    if spec.goals is None:
        return
    held = held_out_pairs(spec.goals.held_out)
    for ref in refs:
        task = _suite(ref.suite).get_task(ref.task)
        where = f"{ref.suite} task {ref.task}"
        goal, movable = scene_goal(task)
        _, target, region = single_goal(goal, movable, where)
        candidates(spec.goals, task.bddl_file, target, region, movable, held, where)
        target_span(ref.instruction, target, where)
