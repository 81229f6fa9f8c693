"""Policies the CLI can name: ``zero``, ``expert``, ``module:factory`` or a checkpoint folder."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from wamcore.protocol import ActionChunkPolicy, ObservationBatch


class ZeroPolicy:
    """The baseline: no motion (6 zeros), gripper open (-1)."""

    def __init__(self, horizon: int = 8):
        self.horizon = horizon

    def metadata(self) -> dict[str, Any]:
        return {"action_dim": 7, "horizon": self.horizon, "name": "zero"}

    def reset(self, episode_ids: list[str]) -> None:
        pass

    def predict(self, obs: ObservationBatch) -> np.ndarray:
        out = np.zeros((obs.batch_size, self.horizon, 7), dtype=np.float32)
        out[..., 6] = -1.0
        return out


def check_policy(policy: Any, where: str) -> ActionChunkPolicy:
    if not isinstance(policy, ActionChunkPolicy):
        raise TypeError(f"{where} returned {type(policy).__name__}, which lacks metadata/reset/predict "
                        "(wamcore.protocol.ActionChunkPolicy)")
    meta = policy.metadata()
    if meta.get("action_dim") != 7:
        raise ValueError(f"{where}: policy metadata action_dim={meta.get('action_dim')!r}, LIBERO needs 7")
    return policy


def resolve_policy(ref: str, horizon: int = 8) -> ActionChunkPolicy:
    """Build the policy that ``--policy REF`` names."""
    if ref == "zero":
        return ZeroPolicy(horizon)
    if ref == "expert":
        try:
            from wamcore.experts import make_expert_policy
        except ImportError as exc:
            raise ValueError(f"--policy expert needs wamcore.experts.make_expert_policy, not available here ({exc})") from exc
        return check_policy(make_expert_policy(), "wamcore.experts.make_expert_policy()")
    path = Path(ref)
    if path.exists():
        try:
            from wamcore.policy import load_policy
        except ImportError as exc:
            raise ValueError(f"--policy {ref}: loading a checkpoint folder needs wamcore.policy.load_policy, "
                             f"not available here ({exc})") from exc
        return check_policy(load_policy(path), f"wamcore.policy.load_policy({ref!r})")
    if ":" in ref:
        from wamcore.eval.worker import load_callable

        return check_policy(load_callable(ref, "--policy")(), f"--policy {ref}")
    raise ValueError(f"--policy {ref!r}: expected 'zero', 'expert', 'module:factory' or an existing checkpoint folder")
