"""Demonstration recording: run any policy through the LIBERO harness into a LeRobot v3 dataset.

Every executed step of an episode becomes one frame: both camera views at the eval spec's policy
image size, upright as the policy saw them (``observation.images.image`` /
``observation.images.wrist_image``), the 8-D state, the 7-D action as sent to the env, and the
instruction as the task, at the control rate (20 Hz). Episode keys are ``"suite/task/episode"``.
Each episode's metadata says which placement it started from: ``placement_kind`` (``official``:
the task's init state ``episode``; ``wide``: a placement of :mod:`wamcore.eval.placements`),
``placement_seed`` (-1 for official) and ``placement`` (JSON: each movable object's x, y, z, yaw
as set in the initial state), so :func:`wamcore.eval.heldout.check_heldout` can prove the
recording never starts where the evaluation does.

The goal predicate can fire before the gripper has let go, so an episode does not end at its first
success: it goes on for at most ``after_success_steps`` more steps and ends earlier, at a chunk
boundary, once the policy reports it is done (a policy with ``status(episode_id)`` returning
``{"status": ...}`` other than ``"running"``, as the scripted policy does). Success is whether the
predicate held at some step within ``max_steps``.

The dataset folder holds, besides the LeRobot files, ``meta/wamcore_record.json`` (eval spec,
record options, policy) and ``meta/wamcore_record_results/`` (the harness's per-episode results,
failures included, so a rerun does not replay them). A rerun resumes: keys already in the dataset
or in the results are skipped; a rerun with a different spec or options is an error naming the
differing fields.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable, Literal

from pydantic import NonNegativeInt, model_serializer, model_validator

from wamcore.errors import WamcoreError
from wamcore.eval.libero_env import EvalInputError, resolve_tasks
from wamcore.eval.spec import EvalSpec, spec_differences
from wamcore.specs import StrictModel

RECORD_FILE = "meta/wamcore_record.json"
RESULTS_DIR = "meta/wamcore_record_results"
RECORD_FORMAT = 1
CONTROL_HZ = 20  # LIBERO's robosuite control_freq
# Eval-spec camera view -> LeRobot camera key of the published LIBERO datasets.
VIEW_KEYS = {"main": "observation.images.image", "wrist": "observation.images.wrist_image"}


class RecordError(WamcoreError, ValueError):
    """A dataset folder that does not fit this recording (different spec/options, not a recording)."""


class RecordOptions(StrictModel):
    """How episodes become demonstrations; saved in ``meta/wamcore_record.json``.

    ``after_success_steps``: the most steps run after the first success (the scripted policy
    needs 35-80 on libero_object to release and retreat, more when a grasp is retried). ``stop_on_policy_done``: end earlier once the
    policy's ``status(episode_id)`` says it is no longer running. ``keep_failures``: keep failed
    episodes too (episode column ``success`` = false); by default only successes are written.
    """

    after_success_steps: NonNegativeInt = 120
    stop_on_policy_done: bool = True
    keep_failures: bool = False
    fps: Literal[20] = CONTROL_HZ
    video_codec: Literal["libx264", "libsvtav1", "libopenh264", "mpeg4"] = "libx264"
    #: "image": lossless PNG frames in the parquet (what the evaluator feeds the policy, bit for
    #: bit); "video": MP4 (smaller, lossy: ~36 dB against the raw render at 64 px)
    camera_dtype: Literal["video", "image"] = "video"
    robot_type: str = "panda"
    #: noise injection (recovery data): the spread of Gaussian noise added to every executed
    #: action, one per action dimension (None: off). The recorded action stays the policy's
    #: clean one, so the demonstrations show it correcting states it would not reach alone
    action_noise: tuple[float, ...] | None = None
    noise_seed: int = 0
    #: False: no camera frames, only states, actions and placements (the eval spec must have
    #: render_cameras=false): a source for blind replay, such as the fair memorisation baseline's
    #: clean recording, without the renders that are much of a recording's time
    cameras: bool = True

    @model_serializer(mode="wrap")
    def _drop_default_cameras(self, handler):
        # left out when true, so recordings saved before the field existed compare equal
        data = handler(self)
        if isinstance(data, dict) and data.get("cameras") is True:
            data.pop("cameras")
        return data

    @model_validator(mode="after")
    def _noise(self) -> "RecordOptions":
        n = self.action_noise
        if n is not None and (len(n) != 7 or any(not (x >= 0) for x in n)):
            raise ValueError(f"action_noise={list(n)}: expected 7 non-negative spreads (one per action dimension)")
        return self


def _config(spec: EvalSpec, options: RecordOptions, policy_info: dict[str, Any]) -> dict[str, Any]:
    return {"format": RECORD_FORMAT, "eval_spec": spec.model_dump(mode="json"),
            "record": options.model_dump(mode="json"), "policy": policy_info}


def _saved_config(saved: dict[str, Any]) -> dict[str, Any]:
    """A saved record config read through today's models, so a field added since (with its
    default) is not a difference; a part the models refuse is compared as saved."""
    out = dict(saved)
    for key, model in (("eval_spec", EvalSpec), ("record", RecordOptions)):
        try:
            out[key] = model.model_validate(saved[key]).model_dump(mode="json")
        except (KeyError, TypeError, ValueError):
            pass
    return out


def _check_spec(spec: EvalSpec, options: RecordOptions) -> None:
    if not options.cameras:
        if spec.render_cameras:
            raise EvalInputError("render_cameras: a recording without cameras (record options cameras=false) needs "
                                 "an eval spec with render_cameras=false, which renders nothing")
        return
    if not spec.render_cameras:
        raise EvalInputError("render_cameras: recording needs camera images, the eval spec has render_cameras=false "
                             "(or record without cameras: record options cameras=false)")
    if set(spec.cameras) != set(VIEW_KEYS):
        raise EvalInputError(f"cameras: recording needs exactly the views {sorted(VIEW_KEYS)} (LeRobot keys "
                             f"{list(VIEW_KEYS.values())}), the eval spec has {sorted(spec.cameras)}")


def _parse_key(key: str) -> tuple[str, int, int] | None:
    parts = key.split("/")
    if len(parts) != 3 or not parts[1].isdigit() or not parts[2].isdigit():
        return None
    return parts[0], int(parts[1]), int(parts[2])


def _holds_episodes(out: Path) -> bool:
    from wamcore.data.lerobot import PROGRESS_PATH

    progress, info = out / PROGRESS_PATH, out / "meta" / "info.json"
    if progress.exists() and progress.stat().st_size > 0:
        return True
    try:
        return bool(info.exists() and json.loads(info.read_text()).get("total_episodes", 0))
    except json.JSONDecodeError:
        return True


def record_dataset(
    policy,
    spec: EvalSpec,
    out: str | Path,
    *,
    options: RecordOptions | None = None,
    workers: int = 1,
    policy_info: dict[str, Any] | None = None,
    progress: bool = True,
    mujoco_gl: str = "egl",
    tap: Callable[[Any], None] | None = None,
) -> dict[str, Any]:
    """Record every pending episode of ``spec`` with ``policy`` into the dataset at ``out``.

    ``tap`` (optional) sees each :class:`~wamcore.eval.runner.RecordedEpisode` after it was
    written (or dropped). Returns counts: ``recorded`` (this run), ``dropped_failures``,
    ``episodes``/``frames`` (whole dataset), ``wall_s``, and ``eval`` (the harness summary).
    """
    from wamcore.data.lerobot import LeRobotWriter, libero_features
    from wamcore.eval.results import atomic_write_text
    from wamcore.eval.runner import RecordedEpisode, run_eval

    options = options or RecordOptions()
    _check_spec(spec, options)
    resolve_tasks(spec)  # unknown suites/tasks fail before anything is written
    out = Path(out)
    meta = policy.metadata()
    policy_info = policy_info or {"name": meta.get("name", type(policy).__name__)}
    config = _config(spec, options, policy_info)
    cfg_path = out / RECORD_FILE
    if cfg_path.exists():
        saved = _saved_config(json.loads(cfg_path.read_text()))
        diff = spec_differences(saved, config)
        if diff:
            raise RecordError(f"{cfg_path} was recorded with a different setup; differing fields: {diff}. "
                              "Use a new --out folder, or the spec/options/policy this dataset was made with.")
    elif _holds_episodes(out):
        # (an empty dataset without the file is a run killed between creating the writer and writing it)
        raise RecordError(f"{out} holds a LeRobot dataset without {RECORD_FILE}: not made by 'wamcore record'; "
                          "choose a new --out folder")

    from wamcore.eval.heldout import describe

    tasks = resolve_tasks(spec)
    placements = {}
    for t in tasks:  # the object poses every trial starts from (a spawned process per task, seconds each)
        d = describe(spec, t.suite, t.task, mujoco_gl)
        for i, poses in enumerate(d["poses"]):
            placements[(t.suite, t.task, i)] = poses
    kind = "official" if spec.placements is None else spec.placements.kind
    seed = -1 if spec.placements is None else int(spec.placements.seed)
    size = spec.policy_image_size
    counts = {"recorded": 0, "dropped_failures": 0}
    t0 = time.time()
    features = libero_features(size, camera_dtype=options.camera_dtype)
    if not options.cameras:
        features = {k: v for k, v in features.items() if k not in VIEW_KEYS.values()}
    with LeRobotWriter(out, fps=options.fps, features=features, robot_type=options.robot_type,
                       video_codec=options.video_codec, resume=True) as writer:
        if not cfg_path.exists():
            atomic_write_text(cfg_path, json.dumps(config, indent=2, sort_keys=True) + "\n")
        skip = {k for k in (_parse_key(s) for s in writer.existing_keys()) if k is not None}

        def observe(ep: RecordedEpisode) -> None:
            if ep.success or options.keep_failures:
                frames = {VIEW_KEYS[v]: ep.images[v] for v in VIEW_KEYS} if options.cameras else {}
                frames["observation.state"] = ep.state
                frames["action"] = ep.action
                extra = {"success": bool(ep.success), "suite": ep.suite, "task_id": int(ep.task),
                         "trial": int(ep.episode), "seed": int(spec.seed),
                         "first_success_step": int(ep.first_success_step), "policy_status": ep.policy_status,
                         "placement_kind": kind, "placement_seed": seed,
                         "placement": json.dumps(placements[(ep.suite, int(ep.task), int(ep.episode))],
                                                 sort_keys=True)}
                if spec.goals is not None:  # what this trial named (wamcore.eval.goals): the held-out check reads it
                    extra["goal_objects"] = json.dumps(list(ep.goal_objects))
                writer.add_episode(frames, task=ep.instruction, extra=extra, key=ep.key)
                counts["recorded"] += 1
            else:
                counts["dropped_failures"] += 1
            if tap is not None:
                tap(ep)

        summary = run_eval(policy, spec, out / RESULTS_DIR, workers=workers, policy_info=policy_info,
                           progress=progress, mujoco_gl=mujoco_gl, observer=observe,
                           after_success_steps=options.after_success_steps,
                           stop_on_policy_done=options.stop_on_policy_done, skip_keys=skip,
                           progress_desc="record",
                           action_noise=None if options.action_noise is None else
                           {"std": list(options.action_noise), "seed": options.noise_seed})
    info = json.loads((out / "meta" / "info.json").read_text())  # written by finalize on leaving the block
    return {**counts, "episodes": info["total_episodes"], "frames": info["total_frames"],
            "wall_s": round(time.time() - t0, 2), "eval": summary}
