"""Test policies and extractors for the eval harness (imported by spawned workers by name)."""

from __future__ import annotations

import os

import numpy as np

from wamcore.eval.policies import ZeroPolicy
from wamcore.eval.selfcheck import TeleportPolicy


class RecordingTeleportPolicy(TeleportPolicy):
    """The teleport oracle, keeping every batch it was given."""

    def __init__(self, at_step: int, horizon: int):
        super().__init__(at_step, horizon)
        self.batches = []
        self.resets = []

    def metadata(self):
        return {**super().metadata(), "extra_fields": ["suite", "task", "episode"]}

    def reset(self, episode_ids):
        self.resets.append(list(episode_ids))

    def predict(self, obs):
        self.batches.append(obs)
        return super().predict(obs)


def crash_on_episode_1(env, context):
    """Kills the worker process (no Python cleanup) whenever episode 1 is observed."""
    if context["episode"] == 1:
        os._exit(17)
    return {"step": context["step"]}


class FaultyPolicy(ZeroPolicy):
    """Episode 0: wrong action shape. Episode 1: its worker crashes. Episode 2: NaN. Others: zero."""

    def metadata(self):
        return {**super().metadata(), "name": "faulty", "privileged_extractor": "libero_eval_helpers:crash_on_episode_1",
                "extra_fields": ["episode"]}

    def predict(self, obs):
        out = super().predict(obs)
        episodes = obs.extra["episode"]
        if 0 in episodes:
            return out[..., :6]
        for i, e in enumerate(episodes):
            if e == 2:
                out[i, 3, 2] = np.nan
        return out


class ObservationLogPolicy(ZeroPolicy):
    """Actions that depend on every pixel and the state, row by row (so batching cannot change
    them); keeps the digest of every observation it was given and the size of every batch."""

    def __init__(self, horizon: int = 8):
        super().__init__(horizon)
        self.seen = {}  # (episode_id, step) -> (image digests, state bytes)
        self.batch_sizes = []

    def predict(self, obs):
        import hashlib

        self.batch_sizes.append(obs.batch_size)
        out = np.zeros((obs.batch_size, self.horizon, 7), dtype=np.float32)
        for i, (eid, step) in enumerate(zip(obs.episode_ids, obs.steps)):
            digests = {v: hashlib.sha256(x[i].tobytes()).hexdigest() for v, x in sorted(obs.images.items())}
            self.seen[(eid, int(step))] = (digests, obs.state[i].tobytes())
            m = float(np.mean([x[i].mean() for x in obs.images.values()])) / 255.0 if obs.images else 0.0
            s = obs.state[i].astype(np.float64)
            t = np.arange(self.horizon)[:, None]
            out[i, :, :3] = 0.6 * np.sin(3.0 * m + s[:3] * 7.0 + t * 0.4 + int(step) * 0.1)
            out[i, :, 6] = 1.0 if (int(step) // 16) % 2 else -1.0
        return out


def kill_self_once(env, context, marker_dir: str, points: list):
    """SIGKILLs its own worker at each (episode, step) in ``points``, once (a marker file remembers)."""
    import signal
    from pathlib import Path

    if [context["episode"], context["step"]] in [list(p) for p in points]:
        marker = Path(marker_dir) / f"killed-{context['episode']}-{context['step']}"
        if not marker.exists():
            marker.touch()
            os.kill(os.getpid(), signal.SIGKILL)
    return None


class KillingPolicy(ZeroPolicy):
    """Zero actions; its workers are SIGKILLed at the given points, each once.

    ``predict_kill``: (episode, step) at which, inside ``predict``, every worker process is killed
    (the main process then sends actions to dead workers). ``worker_kills``: (episode, step)
    observations at which the worker kills itself (during reset for step 0, mid-episode otherwise).
    """

    def __init__(self, marker_dir: str, predict_kill: tuple[int, int], worker_kills: list, horizon: int = 8):
        super().__init__(horizon)
        self.marker_dir, self.predict_kill, self.worker_kills = marker_dir, predict_kill, worker_kills
        self.killed_in_predict = []

    def metadata(self):
        return {**super().metadata(), "name": "killing", "privileged_extractor": "libero_eval_helpers:kill_self_once",
                "privileged_extractor_kwargs": {"marker_dir": self.marker_dir, "points": self.worker_kills},
                "extra_fields": ["episode"]}

    def predict(self, obs):
        import multiprocessing as mp
        import signal

        ep, step = self.predict_kill
        if not self.killed_in_predict and any(e == ep and int(s) == step for e, s in zip(obs.extra["episode"], obs.steps)):
            for p in mp.active_children():
                os.kill(p.pid, signal.SIGKILL)
                p.join()
            self.killed_in_predict = list(obs.extra["episode"])
        return super().predict(obs)
