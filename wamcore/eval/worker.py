"""The environment worker: one process, one rendering context, one LIBERO env at a time.

Protocol on the pipe (main -> worker): ``("episode", job)``, ``("act", actions[n, 7])``,
``("stop",)``, ``("close",)``. Replies: ``("obs", obs)``, ``("done", result)``, ``("error", message)``.

With ``record_steps`` (demonstration recording) every reply also carries ``"frames"``: the
steps executed since the previous reply, each the observation the action was taken from
(policy-size upright images, state) and the action as sent to the env. They are collected
here, because the main process sees only one observation per chunk; each step's observation is
resized once, and at a chunk boundary the policy gets that same image. After the
first success the episode goes on for up to ``after_success_steps`` steps (release and
retreat), ending earlier on ``("stop",)`` from the main process (the policy reports done).

Rendering (``on_demand``): cameras are rendered only for the steps whose observation is read,
the last step of each chunk (the policy's next observation) and, with a video, every
``video_every``-th step. Recording reads every step, so it renders every step.
``("done", result)`` carries ``state_sha256``, the digest of the final MuJoCo state.
"""

from __future__ import annotations

import importlib
import inspect
import os
import traceback
from typing import Any, Callable


def load_callable(ref: str, what: str) -> Callable:
    """Import ``"module:function"``."""
    if ":" not in ref:
        raise ValueError(f"{what} {ref!r} must look like 'module:function'")
    mod_name, fn_name = ref.split(":", 1)
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as exc:
        raise ValueError(f"{what} {ref!r}: cannot import module {mod_name!r} ({exc})") from exc
    fn = getattr(mod, fn_name, None)
    if not callable(fn):
        raise ValueError(f"{what} {ref!r}: module {mod_name!r} has no callable {fn_name!r}")
    return fn


def _make_extractor(ref: str | None, kwargs: dict[str, Any]) -> Callable | None:
    if ref is None:
        return None
    fn = load_callable(ref, "privileged_extractor")
    wants_context = "context" in inspect.signature(fn).parameters

    def call(env, context):
        return fn(env, context=context, **kwargs) if wants_context else fn(env, **kwargs)

    return call


def noisy_action(action, noise: dict, job: dict, step: int, spec):
    """``action`` plus Gaussian noise of ``noise["std"]`` per dimension, drawn from the seed, the
    episode key and the step (the same episode records the same noise), clipped to [-1, 1] when
    the spec clips; a gripper dimension with noise is binarised again."""
    import hashlib

    import numpy as np

    key = f"{noise['seed']}|{job['suite']}|{job['task']}|{job['episode']}|{step}"
    rng = np.random.default_rng(int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "little"))
    a = np.asarray(action, dtype=np.float64) + rng.normal(size=len(action)) * np.asarray(noise["std"], dtype=np.float64)
    if spec.clip_actions:
        a = np.clip(a, -1.0, 1.0)
    if spec.binarize_gripper and noise["std"][-1] > 0:
        a[-1] = 1.0 if a[-1] > 0 else -1.0
    return a


def worker_main(conn, spec_json: str, extractor_ref: str | None, extractor_kwargs: dict, video_dir: str | None,
                mujoco_gl: str, record_steps: bool = False, after_success_steps: int = 0, on_demand: bool = True,
                video_every: int = 1, action_noise: dict | None = None) -> None:
    os.environ["MUJOCO_GL"] = mujoco_gl  # before anything imports mujoco
    import numpy as np

    from wamcore.eval.libero_env import (
        CONTROL_HZ,
        LiberoTaskEnv,
        policy_images,
        postprocess_action,
        state_digest,
        state_vector,
        video_frame,
    )
    from wamcore.eval.spec import EvalSpec
    from wamcore.eval.video import video_name, write_mp4

    spec = EvalSpec.model_validate_json(spec_json)
    extractor = _make_extractor(extractor_ref, extractor_kwargs)
    env: LiberoTaskEnv | None = None
    current: tuple[str, int] | None = None
    job: dict = {}
    step = 0
    frames: list = []
    first_success: int | None = None
    current_view: tuple | None = None  # (images, state) of the observation the next action is taken from
    executed: list = []  # record_steps: (images, state, action) since the last reply

    def observe(obs: dict, first: bool, cached: tuple | None = None) -> dict:
        nonlocal current_view
        if cached is not None:  # record_steps: this observation's images were made after the step
            (images, state), full = cached, {}
        else:
            (images, full), state = policy_images(obs, spec), state_vector(obs)
        if first and video_dir is not None and full:
            frames.append(np.concatenate([full[v] for v in spec.cameras], axis=1))
        context = {"suite": job["suite"], "task": job["task"], "episode": job["episode"], "step": step}
        privileged = extractor(env.env, context) if extractor is not None else None  # env.env: LIBERO's OffScreenRenderEnv
        out = {"instruction": env.instruction, "images": images, "state": state, "step": step,
               "privileged": privileged}
        if record_steps:
            current_view = (images, state)
            out["frames"] = take_frames()
            out["success_step"] = first_success
        return out

    def take_frames() -> dict:
        nonlocal executed
        views = list(spec.cameras) if spec.render_cameras else []
        n = len(executed)
        size = spec.policy_image_size
        out = {"images": {v: np.stack([e[0][v] for e in executed]) if n else np.zeros((0, size, size, 3), np.uint8)
                          for v in views},
               "state": np.stack([e[1] for e in executed]).astype(np.float32) if n else np.zeros((0, 8), np.float32),
               "action": np.stack([e[2] for e in executed]).astype(np.float32) if n else np.zeros((0, 7), np.float32)}
        executed = []
        return out

    def finish(success: bool) -> dict:
        if video_dir is not None and frames:
            write_mp4(os.path.join(video_dir, video_name(job["suite"], job["task"], job["episode"])), frames,
                      fps=CONTROL_HZ // video_every)
        out = {"success": success, "steps": step, "state_sha256": state_digest(env.sim_state()),
               "lifted": env.lifted(), "goal_objects": env.goal_objects(), "told_objects": env.told_objects(),
               "approach": env.approach()}
        if record_steps:
            out["frames"] = take_frames()
            out["success_step"] = first_success
        return out

    def over() -> bool:
        if first_success is None:
            return step >= job["max_steps"]
        return step >= first_success + after_success_steps

    while True:
        try:
            msg = conn.recv()
        except EOFError:
            break
        kind = msg[0]
        if kind == "close":
            break
        try:
            if kind == "episode":
                job, step, frames = msg[1], 0, []
                first_success, current_view, executed = None, None, []
                key = (job["suite"], job["task"])
                if current != key:
                    if env is not None:
                        env.close()
                    env, current = None, None
                    env, current = LiberoTaskEnv(spec, *key, on_demand=on_demand), key
                obs = env.reset(job["episode"])
                conn.send(("obs", observe(obs, first=True)))
            elif kind == "act" and record_steps:
                for a in msg[1]:
                    sent = postprocess_action(a, spec)
                    executed.append((current_view[0], current_view[1], sent))  # the clean action is the label
                    if action_noise is not None:
                        sent = noisy_action(sent, action_noise, job, step, spec)
                    obs, _, done, _ = env.step(sent)
                    step += 1
                    if done and first_success is None and step <= job["max_steps"]:
                        first_success = step
                    images, full = policy_images(obs, spec)
                    current_view = (images, state_vector(obs))
                    if video_dir is not None and full and step % video_every == 0:
                        frames.append(np.concatenate([full[v] for v in spec.cameras], axis=1))
                    if over():
                        break
                if over():
                    conn.send(("done", finish(first_success is not None)))
                else:
                    conn.send(("obs", observe(obs, first=False, cached=current_view)))
            elif kind == "stop":
                conn.send(("done", finish(first_success is not None)))
            elif kind == "act":
                done = False
                chunk = msg[1]
                for i, a in enumerate(chunk):
                    nxt = step + 1
                    for_video = video_dir is not None and nxt % video_every == 0
                    for_policy = i == len(chunk) - 1 and nxt < job["max_steps"]  # the next observation
                    obs, _, done, _ = env.step(postprocess_action(a, spec), render=for_video or for_policy)
                    step = nxt
                    if for_video:
                        frames.append(video_frame(obs, spec))
                    if done or step >= job["max_steps"]:
                        break
                if done or step >= job["max_steps"]:
                    conn.send(("done", finish(bool(done))))
                else:
                    conn.send(("obs", observe(obs, first=False)))
            else:
                conn.send(("error", f"worker got unknown message {kind!r}"))
        except Exception as exc:  # the episode fails, the worker lives on
            conn.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=4)}"))
    if env is not None:
        env.close()
