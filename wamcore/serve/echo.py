"""A policy whose answer is a cheap, exact function of the observation: the server under load.

``wamcore serve --policy wamcore.serve.echo:echo_policy`` serves it. Each action chunk is computed
from the request's own state, main image and prompt (:func:`echo_actions`), so a client can
check that the answer it got is the one for the observation it sent, whatever the number of
clients served at once; its cost is microseconds, so a load test measures the server itself.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from wamcore.protocol import ObservationBatch


def echo_actions(state: np.ndarray, image: np.ndarray, prompt: str, horizon: int = 8, action_dim: int = 7) -> np.ndarray:
    """(horizon, action_dim) float32: state[a % S] + h / 100 + the image's mean / 255 + len(prompt)."""
    state = np.asarray(state, np.float32).reshape(-1)
    base = state[np.arange(action_dim) % len(state)] if len(state) else np.zeros(action_dim, np.float32)
    extra = np.float32(np.asarray(image, np.float64).mean() / 255.0 + len(prompt))
    return (base[None, :] + np.arange(horizon, dtype=np.float32)[:, None] / 100 + extra).astype(np.float32)


class EchoPolicy:
    def __init__(self, horizon: int = 8, action_dim: int = 7):
        self.horizon, self.action_dim = horizon, action_dim

    def metadata(self) -> dict[str, Any]:
        return {"name": "echo", "action_dim": self.action_dim, "horizon": self.horizon}

    def reset(self, episode_ids: list[str]) -> None:
        pass

    def predict(self, obs: ObservationBatch) -> np.ndarray:
        return np.stack([echo_actions(obs.state[i], obs.images["main"][i], obs.instructions[i], self.horizon,
                                      self.action_dim) for i in range(len(obs.instructions))])


def echo_policy() -> EchoPolicy:
    return EchoPolicy()


__all__ = ["EchoPolicy", "echo_actions", "echo_policy"]
