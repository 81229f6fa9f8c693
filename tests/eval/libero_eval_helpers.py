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
        return {**super().metadata(), "name": "faulty", "privileged_extractor": "libero_eval_helpers:crash_on_episode_1"}

    def predict(self, obs):
        out = super().predict(obs)
        episodes = obs.extra["episode"]
        if 0 in episodes:
            return out[..., :6]
        for i, e in enumerate(episodes):
            if e == 2:
                out[i, 3, 2] = np.nan
        return out
