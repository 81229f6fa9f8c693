"""The environment worker: one process, one rendering context, one LIBERO env at a time.

Protocol on the pipe (main -> worker): ``("episode", job)``, ``("act", actions[n, 7])``,
``("close",)``. Replies: ``("obs", obs)``, ``("done", result)``, ``("error", message)``.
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


def worker_main(conn, spec_json: str, extractor_ref: str | None, extractor_kwargs: dict, video_dir: str | None,
                mujoco_gl: str) -> None:
    os.environ["MUJOCO_GL"] = mujoco_gl  # before anything imports mujoco
    import numpy as np

    from wamcore.eval.libero_env import LiberoTaskEnv, policy_images, postprocess_action, state_vector
    from wamcore.eval.spec import EvalSpec
    from wamcore.eval.video import video_name, write_mp4

    spec = EvalSpec.model_validate_json(spec_json)
    extractor = _make_extractor(extractor_ref, extractor_kwargs)
    env: LiberoTaskEnv | None = None
    current: tuple[str, int] | None = None
    job: dict = {}
    step = 0
    frames: list = []

    def observe(obs: dict, first: bool) -> dict:
        images, full = policy_images(obs, spec)
        if first and video_dir is not None and full:
            frames.append(np.concatenate([full[v] for v in spec.cameras], axis=1))
        context = {"suite": job["suite"], "task": job["task"], "episode": job["episode"], "step": step}
        privileged = extractor(env.env, context) if extractor is not None else None  # env.env: LIBERO's OffScreenRenderEnv
        return {"instruction": env.instruction, "images": images, "state": state_vector(obs), "step": step,
                "privileged": privileged}

    def finish(success: bool) -> dict:
        if video_dir is not None and frames:
            write_mp4(os.path.join(video_dir, video_name(job["suite"], job["task"], job["episode"])), frames)
        return {"success": success, "steps": step}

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
                key = (job["suite"], job["task"])
                if current != key:
                    if env is not None:
                        env.close()
                    env, current = None, None
                    env, current = LiberoTaskEnv(spec, *key), key
                obs = env.reset(job["episode"])
                conn.send(("obs", observe(obs, first=True)))
            elif kind == "act":
                done = False
                for a in msg[1]:
                    obs, _, done, _ = env.step(postprocess_action(a, spec))
                    step += 1
                    if video_dir is not None and spec.render_cameras:
                        _, full = policy_images(obs, spec)
                        frames.append(np.concatenate([full[v] for v in spec.cameras], axis=1))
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
