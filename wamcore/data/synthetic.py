"""A tiny synthetic LIBERO-shaped dataset, written through :class:`LeRobotWriter`, for offline tests.

A soft disc moves over a smooth background; its position follows the end-effector x/y
of the state, and each action is the next state's displacement (scaled to [-1, 1]), so
images, states and actions are consistent with each other.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .lerobot import LIBERO_MAIN, LIBERO_WRIST, LeRobotWriter, libero_features
from .video import DEFAULT_ENCODER

SYNTHETIC_TASKS = ("put the red disc on the left", "move the disc to the top right", "push the disc down")


def synthetic_episode(length: int, image_size: int = 64, seed: int = 0) -> dict[str, np.ndarray]:
    """One episode: images (T, S, S, 3) uint8 for both LIBERO cameras, state (T, 8), action (T, 7)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, length)
    start, end = rng.uniform(0.2, 0.8, size=2), rng.uniform(0.2, 0.8, size=2)
    xy = start[None] + (end - start)[None] * (0.5 - 0.5 * np.cos(np.pi * t))[:, None]
    z = 0.1 + 0.05 * np.sin(2 * np.pi * t + rng.uniform(0, np.pi))
    rot = 0.1 * np.stack([np.sin(t * 3 + i) for i in range(3)], axis=1)
    grip = np.where(t > 0.5, 0.0, 0.04)
    state = np.concatenate([xy, z[:, None], rot, grip[:, None], -grip[:, None]], axis=1).astype(np.float32)
    nxt = np.concatenate([state[1:], state[-1:]])
    action = np.concatenate([(nxt[:, :6] - state[:, :6]) * 20.0, np.where(grip > 0, -1.0, 1.0)[:, None]], axis=1)
    action = np.clip(action, -1, 1).astype(np.float32)

    s = image_size
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float32) / s
    bg = np.stack([80 + 60 * xx, 90 + 50 * yy, 120 + 0 * xx], axis=-1)
    main = np.empty((length, s, s, 3), np.uint8)
    wrist = np.empty_like(main)
    for i in range(length):
        d2 = (xx - xy[i, 0]) ** 2 + (yy - xy[i, 1]) ** 2
        disc = np.exp(-d2 / (2 * 0.06**2))[..., None]  # soft edge: codec-friendly, like real renders
        main[i] = np.clip(bg * (1 - disc) + np.array([220, 40, 40]) * disc, 0, 255).astype(np.uint8)
        # wrist view: zoomed background shifted by the state, so it changes as the arm moves
        w = np.exp(-((xx - 0.5) ** 2 + (yy - 0.5 - 2 * (xy[i, 1] - 0.5)) ** 2) / (2 * 0.15**2))[..., None]
        wrist[i] = np.clip(bg[::-1] * (1 - w) + np.array([40, 200, 60]) * w, 0, 255).astype(np.uint8)
    return {LIBERO_MAIN: main, LIBERO_WRIST: wrist, "observation.state": state, "action": action}


def build_synthetic_dataset(root: str | Path, lengths: Sequence[int] = (24, 32, 40), image_size: int = 64,
                            fps: int = 10, seed: int = 0, video_codec: str = DEFAULT_ENCODER,
                            tasks: Sequence[str] = SYNTHETIC_TASKS, camera_dtype: str = "video") -> Path:
    """Write a small real LeRobot v3.0 dataset (one episode per length) and finalize it.
    ``camera_dtype="image"`` stores the cameras as lossless PNG frames instead of video."""
    writer = LeRobotWriter(root, fps=fps, features=libero_features(image_size, camera_dtype=camera_dtype),
                           robot_type="synthetic",
                           video_codec=video_codec, resume=False)
    for i, n in enumerate(lengths):
        writer.add_episode(synthetic_episode(n, image_size, seed=seed * 1000 + i), task=tasks[i % len(tasks)],
                           extra={"success": i % 2 == 0}, key=f"synthetic/{i}")
    return writer.finalize()
