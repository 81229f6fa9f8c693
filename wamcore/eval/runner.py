"""The closed-loop harness: N simulator workers in lockstep, one batched policy call per chunk."""

from __future__ import annotations

import logging
import multiprocessing as mp
import time
from collections import deque
from dataclasses import dataclass, field
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any, Callable

import numpy as np

from wamcore.eval.keys import all_keys, shard_keys
from wamcore.eval.libero_env import CONTROL_HZ, EvalInputError, resolve_tasks, video_stride
from wamcore.eval.results import (
    ResultWriter,
    key_of,
    prepare_folder,
    read_records,
    results_file_name,
    write_summary,
)
from wamcore.eval.spec import EvalSpec
from wamcore.eval.worker import worker_main
from wamcore.protocol import ActionChunkPolicy, ObservationBatch

logger = logging.getLogger(__name__)

MAX_ATTEMPTS = 2  # a crashed worker's episode is retried once
#: per-episode fields the harness can put in ``ObservationBatch.extra``; a policy gets only
#: those its ``metadata()["extra_fields"]`` lists (none by default: the suite name alone
#: would tell it which perturbation it faces)
EXTRA_FIELDS = ("suite", "task", "task_name", "episode", "seed")
RENDER_MODES = ("on_demand", "every_step")


@dataclass
class RecordedEpisode:
    """Every executed step of one finished episode, handed to ``run_eval``'s ``observer``.

    Frame t is the observation action t was taken from: ``images[view]`` (T, S, S, 3) uint8 at
    the spec's policy image size, upright as the policy saw them; ``state`` (T, 8) float32;
    ``action`` (T, 7) float32 as sent to the env (clipped, gripper binarized per the spec).
    ``success``: the goal predicate held at some step <= max_steps (``first_success_step``, -1
    if never); ``steps`` counts every executed step, including those after the first success.
    """

    suite: str
    task: int
    task_name: str
    episode: int
    instruction: str
    success: bool
    steps: int
    first_success_step: int
    images: dict[str, np.ndarray]
    state: np.ndarray
    action: np.ndarray
    policy_status: str = ""  # the policy's status(episode_id)["status"] at the end, if it reports one
    goal_objects: tuple[str, ...] = ()  # the movable objects the episode's goal named (the simulator's)

    @property
    def key(self) -> str:
        return f"{self.suite}/{self.task}/{self.episode}"


@dataclass
class _Job:
    suite: str
    task: int
    task_name: str
    episode: int
    max_steps: int
    attempts: int = 0
    started: float = 0.0
    step: int = 0
    instruction: str = ""
    frames: list = field(default_factory=list, repr=False)  # recording: per-reply step batches

    @property
    def key(self) -> tuple[str, int, int]:
        return (self.suite, self.task, self.episode)

    @property
    def episode_id(self) -> str:
        return f"{self.suite}/{self.task}/{self.episode}"


@dataclass
class _Worker:
    proc: Any
    conn: Any
    task_key: tuple[str, int] | None = None
    job: _Job | None = None
    fresh: bool = False  # next obs is the episode's first
    obs: dict | None = field(default=None, repr=False)


class _Pool:
    def __init__(self, n: int, spec: EvalSpec, extractor: str | None, extractor_kwargs: dict, video_dir: str | None,
                 mujoco_gl: str, record_steps: bool = False, after_success_steps: int = 0, on_demand: bool = True,
                 video_every: int = 1, action_noise: dict | None = None):
        self.ctx = mp.get_context("spawn")  # a fresh process per rendering context; never fork a GL state
        self.args = (spec.model_dump_json(), extractor, extractor_kwargs, video_dir, mujoco_gl, record_steps,
                     after_success_steps, on_demand, video_every, action_noise)
        self.workers = [self._spawn() for _ in range(n)]

    def _spawn(self) -> _Worker:
        parent, child = self.ctx.Pipe()
        proc = self.ctx.Process(target=worker_main, args=(child, *self.args), daemon=True)
        proc.start()
        child.close()
        return _Worker(proc=proc, conn=parent)

    def replace(self, w: _Worker) -> _Worker:
        self._stop(w, graceful=False)
        new = self._spawn()
        self.workers[self.workers.index(w)] = new
        return new

    @staticmethod
    def send(w: _Worker, msg) -> bool:
        """False if the worker's process is gone (its end of the pipe is closed)."""
        try:
            w.conn.send(msg)
            return True
        except (BrokenPipeError, ConnectionResetError, EOFError, OSError):
            return False

    @staticmethod
    def recv(w: _Worker):
        """The worker's reply, or None if its process died."""
        while True:
            if w.conn.poll():
                try:
                    return w.conn.recv()
                except (EOFError, OSError):
                    return None
            ready = wait([w.conn, w.proc.sentinel])
            if w.conn not in ready:
                return None

    @staticmethod
    def _stop(w: _Worker, graceful: bool) -> None:
        if graceful and w.proc.is_alive():
            try:
                w.conn.send(("close",))
            except (BrokenPipeError, OSError):
                pass
            w.proc.join(timeout=15)
        if w.proc.is_alive():
            w.proc.terminate()
            w.proc.join(timeout=5)
        w.conn.close()

    def close(self) -> None:
        for w in self.workers:
            self._stop(w, graceful=True)


def _pick(todo: deque, w: _Worker) -> _Job:
    """Prefer a job of the task this worker's env already holds (env creation takes seconds)."""
    for i, job in enumerate(todo):
        if (job.suite, job.task) == w.task_key:
            del todo[i]
            return job
    return todo.popleft()


def run_eval(
    policy: ActionChunkPolicy,
    spec: EvalSpec,
    out: str | Path,
    *,
    workers: int = 1,
    shard: tuple[int, int] | None = None,
    video: bool = False,
    policy_info: dict[str, Any] | None = None,
    progress: bool = True,
    mujoco_gl: str = "egl",
    observer: Callable[[RecordedEpisode], None] | None = None,
    after_success_steps: int = 0,
    stop_on_policy_done: bool = False,
    skip_keys: set[tuple[str, int, int]] | None = None,
    progress_desc: str = "LIBERO eval",
    render: str = "on_demand",
    video_fps: int = CONTROL_HZ,
    action_noise: dict | None = None,
) -> dict[str, Any]:
    """Evaluate ``policy`` on every pending episode of ``spec`` (this shard), appending to ``out``.

    Finished keys already in ``out`` (and ``skip_keys``) are skipped. Returns the folder's summary.

    ``observer`` (demonstration recording) gets a :class:`RecordedEpisode` for every episode that
    ends without an error, before its result line is written. With it, an episode goes on after
    its first success for up to ``after_success_steps`` steps, ending earlier when
    ``stop_on_policy_done`` and the policy's ``status(episode_id)["status"]`` is no longer
    ``"running"`` (checked at each chunk boundary). Without an observer nothing changes.

    ``render``: ``"on_demand"`` renders the cameras only at the steps whose observation is read
    (chunk boundaries, and video frames at ``video_fps``); ``"every_step"`` renders at every
    step as robosuite does. Both give the same episodes, bit for bit (tests/eval).

    ``action_noise`` (recording only: ``{"std": [7 floats], "seed": int}``): every executed
    action gets Gaussian noise of that spread per dimension (drawn per episode key and step from
    the seed), while the observer's recorded action stays the policy's clean one, so the
    demonstrations show the policy correcting states it would not reach on its own.
    """
    if render not in RENDER_MODES:
        raise ValueError(f"render must be one of {RENDER_MODES}, got {render!r}")
    video_every = video_stride(video_fps)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if after_success_steps < 0:
        raise ValueError(f"after_success_steps must be >= 0, got {after_success_steps}")
    # an observer with render_cameras=false records states and actions only (wamcore.eval.record
    # checks that its options ask for that)
    recording = observer is not None
    if action_noise is not None and not recording:
        raise EvalInputError("action_noise: only a recording (an observer) executes noisy actions")
    status_fn = getattr(policy, "status", None) if recording else None
    status_fn = status_fn if callable(status_fn) else None
    if video and not spec.render_cameras:
        raise EvalInputError("--video needs camera rendering, but the eval spec has render_cameras=false")
    out = Path(out)
    tasks = resolve_tasks(spec)
    meta = policy.metadata()
    if meta.get("action_dim", 7) != spec.action_dim:
        raise EvalInputError(f"policy metadata action_dim={meta.get('action_dim')} but the eval spec needs {spec.action_dim}")
    prepare_folder(out, spec, policy_info or {"name": meta.get("name", type(policy).__name__)})
    max_steps = {s.name: s.max_steps for s in spec.suites}
    names = {(t.suite, t.task): t.name for t in tasks}
    keys = shard_keys(all_keys(spec, tasks), shard)
    finished = {key_of(r) for r in read_records(out)} | set(skip_keys or ())
    todo = deque(
        _Job(suite=k[0], task=k[1], task_name=names[(k[0], k[1])], episode=k[2], max_steps=max_steps[k[0]])
        for k in keys if k not in finished
    )
    extractor = meta.get("privileged_extractor")
    extra_fields = requested_extra_fields(meta)
    video_dir = None
    if video:
        (out / "videos").mkdir(exist_ok=True)
        video_dir = str(out / "videos")
    writer = ResultWriter(out / results_file_name(shard))
    done_before = len(keys) - len(todo)
    prior = [r for r in read_records(out) if key_of(r) in set(keys)]
    successes = sum(1 for r in prior if r["success"])
    n_done = done_before

    from tqdm import tqdm

    bar = tqdm(total=len(keys), initial=done_before, unit="ep", desc=progress_desc, disable=not progress,
               dynamic_ncols=True)
    pool = None

    def record(job: _Job, success: bool, steps: int, error: str | None, extra: dict | None = None) -> None:
        nonlocal successes, n_done
        job.frames = []
        writer.append({
            "suite": job.suite, "task": job.task, "task_name": job.task_name, "episode": job.episode,
            "success": bool(success and not error), "steps": int(steps), "wall_s": round(time.time() - job.started, 3),
            "seed": spec.seed, "init_state": job.episode, "attempts": job.attempts + 1, "error": error,
            **(extra or {}),
        })
        successes += int(bool(success and not error))
        n_done += 1
        bar.update(1)
        bar.set_postfix(success=f"{successes / n_done:.1%}")

    try:
        if todo:
            pool = _Pool(min(workers, len(todo)), spec, extractor, dict(meta.get("privileged_extractor_kwargs", {})),
                         video_dir, mujoco_gl, recording, after_success_steps, render == "on_demand", video_every,
                         action_noise)

        def lost(w: _Worker) -> None:
            """``w``'s process died (or its pipe broke): its episode is retried once on a fresh worker."""
            w.proc.join(timeout=5)
            job, code = w.job, w.proc.exitcode
            pool.replace(w)
            if job is None:
                return
            if job.attempts + 1 < MAX_ATTEMPTS:
                logger.warning("worker died (exit code %s) in %s task %d episode %d; retrying on a fresh worker",
                               code, job.suite, job.task, job.episode)
                job.attempts += 1
                todo.appendleft(job)
            else:
                logger.warning("worker died (exit code %s) in %s task %d episode %d again; recorded as failed",
                               code, job.suite, job.task, job.episode)
                record(job, False, job.step, f"worker process died (exit code {code}) on {MAX_ATTEMPTS} attempts")

        while pool is not None and (todo or any(w.job for w in pool.workers)):
            for w in list(pool.workers):
                if w.job is None and todo:
                    if not w.proc.is_alive():  # died while idle: no episode to retry
                        w = pool.replace(w)
                    w.job = _pick(todo, w)
                    w.job.started, w.job.step, w.job.frames = time.time(), 0, []
                    w.task_key, w.fresh = (w.job.suite, w.job.task), True
                    if not pool.send(w, ("episode", {"suite": w.job.suite, "task": w.job.task,
                                                     "episode": w.job.episode, "max_steps": w.job.max_steps})):
                        lost(w)
            waiting: list[_Worker] = []
            new_ids: list[str] = []
            for i, w in enumerate(list(pool.workers)):
                if w.job is None or w.obs is not None:
                    continue
                msg = pool.recv(w)
                if msg is None:  # the process died: retry once on a fresh worker
                    lost(w)
                    continue
                kind, payload = msg
                if recording and kind in ("obs", "done"):
                    w.job.frames.append(payload.pop("frames"))
                if kind == "obs":
                    w.job.step = payload["step"]
                    w.job.instruction = payload["instruction"]
                    if (recording and stop_on_policy_done and status_fn is not None and not w.fresh
                            and payload["success_step"] is not None
                            and _policy_status(status_fn, w.job.episode_id) not in ("", "running")):
                        if not pool.send(w, ("stop",)):  # success seen and the policy has finished its motion
                            lost(w)
                        continue
                    w.obs = payload
                    if w.fresh:
                        new_ids.append(w.job.episode_id)
                        w.fresh = False
                    waiting.append(w)
                elif kind == "done":
                    extra = None
                    if recording:
                        ep = _recorded(w.job, payload, _policy_status(status_fn, w.job.episode_id))
                        observer(ep)
                        extra = {"first_success_step": ep.first_success_step, "policy_status": ep.policy_status}
                    extra = {**(extra or {}), "state_sha256": payload["state_sha256"],
                             # which objects left the table: adherence when the instruction names another
                             "lifted": payload.get("lifted", []), "goal_objects": payload.get("goal_objects", []),
                             "told_objects": payload.get("told_objects", []),
                             # where the gripper first closed against the goal object (grasp failures)
                             "approach": payload.get("approach"), "instruction": w.job.instruction}
                    record(w.job, payload["success"], payload["steps"], None, extra)
                    w.job = None
                else:
                    record(w.job, False, w.job.step, f"worker error: {payload}")
                    w.job, w.task_key = None, None  # rebuild the env: its state is unknown
            if not waiting:
                continue
            for w, chunk in _policy_step(policy, spec, waiting, new_ids, record, extra_fields):
                if not pool.send(w, ("act", chunk)):  # the worker died while the policy ran
                    lost(w)
    finally:
        bar.close()
        if pool is not None:
            pool.close()
        writer.close()
    return write_summary(out)


def _policy_status(status_fn, episode_id: str) -> str:
    """The policy's own episode status ("" when it reports none or cannot say)."""
    if status_fn is None:
        return ""
    try:
        st = status_fn(episode_id)
    except KeyError:  # never reset on this policy
        return ""
    return str(st.get("status", "")) if isinstance(st, dict) else str(st)


def _recorded(job: _Job, payload: dict, policy_status: str) -> RecordedEpisode:
    parts = job.frames
    views = list(parts[0]["images"]) if parts else []
    success_step = payload.get("success_step")
    return RecordedEpisode(
        suite=job.suite, task=job.task, task_name=job.task_name, episode=job.episode, instruction=job.instruction,
        success=bool(payload["success"]), steps=int(payload["steps"]),
        first_success_step=-1 if success_step is None else int(success_step),
        images={v: np.concatenate([p["images"][v] for p in parts]) for v in views},
        state=np.concatenate([p["state"] for p in parts]) if parts else np.zeros((0, 8), np.float32),
        action=np.concatenate([p["action"] for p in parts]) if parts else np.zeros((0, 7), np.float32),
        policy_status=policy_status, goal_objects=tuple(payload.get("goal_objects", ())),
    )


def requested_extra_fields(meta: dict) -> tuple[str, ...]:
    """The ``EXTRA_FIELDS`` a policy's metadata asks for (``"extra_fields"``); others are an error."""
    asked = meta.get("extra_fields", ())
    if isinstance(asked, str) or not all(isinstance(f, str) for f in asked):
        raise EvalInputError(f"policy metadata extra_fields={asked!r}: expected a list of names from {EXTRA_FIELDS}")
    unknown = sorted(set(asked) - set(EXTRA_FIELDS))
    if unknown:
        raise EvalInputError(f"policy metadata extra_fields names {unknown}; the harness gives {EXTRA_FIELDS}")
    return tuple(f for f in EXTRA_FIELDS if f in asked)


def _policy_step(policy, spec: EvalSpec, waiting: list[_Worker], new_ids: list[str], record,
                 extra_fields: tuple[str, ...] = ()) -> list:
    """One batched ``predict`` for every waiting episode; bad output fails only the episodes it concerns.
    ``extra`` holds only ``extra_fields`` (what the policy's metadata declares).

    Returns the (worker, action chunk) pairs to send.
    """
    obs = [w.obs for w in waiting]
    jobs = [w.job for w in waiting]
    views = list(obs[0]["images"])
    every = {"suite": [j.suite for j in jobs], "task": [j.task for j in jobs],
             "task_name": [j.task_name for j in jobs], "episode": [j.episode for j in jobs],
             "seed": [spec.seed] * len(jobs)}
    batch = ObservationBatch(
        instructions=[o["instruction"] for o in obs],
        images={v: np.stack([o["images"][v] for o in obs]) for v in views},
        state=np.stack([o["state"] for o in obs]).astype(np.float32),
        episode_ids=[j.episode_id for j in jobs],
        steps=np.array([o["step"] for o in obs], dtype=np.int64),
        privileged=[o["privileged"] for o in obs] if obs[0]["privileged"] is not None else None,
        extra={f: every[f] for f in extra_fields},
    )
    for w in waiting:
        w.obs = None
    bsz = len(waiting)
    try:
        if new_ids:
            policy.reset(new_ids)
        actions = np.asarray(policy.predict(batch))
    except Exception as exc:
        for w, o in zip(waiting, obs):
            record(w.job, False, o["step"], f"policy raised {type(exc).__name__}: {exc}")
            w.job = None
        return []
    if actions.ndim != 3 or actions.shape[0] != bsz or actions.shape[2] != spec.action_dim or actions.shape[1] < 1:
        for w, o in zip(waiting, obs):
            record(w.job, False, o["step"],
                   f"policy returned actions of shape {tuple(actions.shape)}; expected ({bsz}, H>=1, {spec.action_dim})")
            w.job = None
        return []
    chunk = actions[:, : spec.actions_per_chunk].astype(np.float64)
    sends = []
    for i, (w, o) in enumerate(zip(waiting, obs)):
        if not np.all(np.isfinite(chunk[i])):
            record(w.job, False, o["step"], f"policy returned non-finite action values at step {o['step']}")
            w.job = None
            continue
        sends.append((w, chunk[i]))
    return sends
