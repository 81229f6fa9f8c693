"""Open-loop action error (rung 3 of the diagnostic ladder): a policy's chunks on recorded frames.

For frames t of some episodes of a recording, the policy predicts a chunk from the recorded
observation (images, state, instruction) through the same :class:`ActionChunkPolicy` call the
evaluator makes; its first ``actions`` actions are compared with the recorded a[t : t + actions]
(steps past the episode end are not counted). Beside it, the mean-action baseline predicts the
training mean everywhere: a ratio of policy to baseline error near 1 means the policy has learnt
no more than the average motion, well under 1 that it follows the demonstrations. Closed-loop
failure with a low open-loop error on held-out episodes points at the loop (compounding error,
timing), a high error on the training episodes themselves at underfitting.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from wamcore.protocol import ObservationBatch

#: action dimensions of LIBERO's 7-D delta end-effector action
ACTION_GROUPS = {"translation": [0, 1, 2], "rotation": [3, 4, 5], "gripper": [6]}


def open_loop_error(policy: Any, dataset: Any, episodes: Sequence[int], *, mean_action: np.ndarray,
                    actions: int = 8, every: int = 4, batch_size: int = 16,
                    views: dict[str, str] | None = None, state_key: str = "observation.state",
                    action_key: str = "action", progress: bool = False) -> dict[str, Any]:
    """Errors of ``policy`` on frames 0, every, 2 every, ... of ``episodes`` of ``dataset``.

    ``mean_action`` (7,) is the baseline's constant prediction (the training set's mean action).
    Returns per-dimension mean squared errors of the policy and the baseline in the env's action
    space, their ratio per group, and the gripper sign agreement of both.

    Each frame's chunk must be the policy's answer to that frame alone: a policy that blends
    chunks across calls (``inference.chunk_ensemble`` > 0 in its metadata) is an error, since
    its errors would depend on ``every`` and on the order of the calls."""
    from wamcore.data.windows import LIBERO_VIEWS

    views = dict(views or LIBERO_VIEWS)
    mean_action = np.asarray(mean_action, dtype=np.float32).reshape(-1)
    if actions < 1 or every < 1:
        raise ValueError(f"actions={actions}, every={every}: both must be >= 1")
    meta = policy.metadata() if hasattr(policy, "metadata") else {}
    inference = meta.get("inference") if isinstance(meta, dict) else None
    if inference and inference.get("chunk_ensemble"):
        raise ValueError(f"open-loop error: the policy blends each chunk with the episode's previous one "
                         f"(inference.chunk_ensemble={inference['chunk_ensemble']}), so its errors would depend "
                         "on `every` and the call order; load it with chunk_ensemble 0 "
                         "(load_policy(..., inference={'chunk_ensemble': 0.0}), as wamcore learn open-loop does)")
    acts_all = dataset.column(action_key).astype(np.float32)
    states_all = dataset.column(state_key).astype(np.float32)
    if mean_action.shape != acts_all.shape[1:]:
        raise ValueError(f"mean_action has shape {mean_action.shape}, the dataset's actions {acts_all.shape[1:]}")
    jobs = []
    for ep in episodes:
        lo, hi = dataset.episode_range(int(ep))
        jobs += [(int(ep), t) for t in range(0, hi - lo, every)]
    if not jobs:
        raise ValueError("open-loop error: no frame selected")
    d = acts_all.shape[1]
    sq_pol, sq_base = np.zeros(d), np.zeros(d)
    count = 0
    grip_pol = grip_base = grip_n = 0
    per_episode: dict[int, list[float]] = {}
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), desc="open-loop error", unit="frame", disable=not progress)
    for start in range(0, len(jobs), batch_size):
        part = jobs[start:start + batch_size]
        images = {v: np.stack([dataset.video_frames(key, ep, [t])[0] for ep, t in part]) for v, key in views.items()}
        lows = [dataset.episode_range(ep) for ep, _ in part]
        obs = ObservationBatch(instructions=[dataset.episode_task(ep) for ep, _ in part], images=images,
                               state=np.stack([states_all[lo + t] for (lo, _), (_, t) in zip(lows, part)]),
                               episode_ids=[f"open-loop/{ep}" for ep, _ in part],
                               steps=np.array([t for _, t in part]))
        pred = np.asarray(policy.predict(obs), dtype=np.float32)
        if pred.ndim != 3 or pred.shape[0] != len(part) or pred.shape[2] != d or pred.shape[1] < actions:
            raise ValueError(f"the policy returned shape {pred.shape}, expected ({len(part)}, >= {actions}, {d})")
        for i, ((lo, hi), (ep, t)) in enumerate(zip(lows, part)):
            k = min(actions, hi - lo - t)
            true = acts_all[lo + t: lo + t + k]
            ep_sq = (pred[i, :k] - true) ** 2
            sq_pol += ep_sq.sum(0)
            sq_base += ((mean_action - true) ** 2).sum(0)
            count += k
            per_episode.setdefault(ep, []).append(float(ep_sq.mean()))
            grip_pol += int((np.sign(pred[i, :k, 6]) == np.sign(true[:, 6])).sum())
            grip_base += int((np.sign(mean_action[6]) == np.sign(true[:, 6])).sum())
            grip_n += k
        bar.update(len(part))
    bar.close()
    mse_pol, mse_base = sq_pol / count, sq_base / count

    def ratio(idx):
        b = float(mse_base[idx].sum())
        return float(mse_pol[idx].sum()) / b if b > 0 else None

    return {
        "episodes": [int(e) for e in episodes], "frames": len(jobs), "actions_compared": int(count),
        "actions_per_frame": actions, "every": every,
        "mse_policy": [round(float(x), 6) for x in mse_pol],
        "mse_mean_action": [round(float(x), 6) for x in mse_base],
        "ratio": {g: ratio(idx) for g, idx in {**ACTION_GROUPS, "all": list(range(d))}.items()},
        "gripper_sign_agreement": {"policy": grip_pol / grip_n, "mean_action": grip_base / grip_n},
        "mse_policy_per_episode": {str(ep): round(float(np.mean(v)), 6) for ep, v in per_episode.items()},
        **({"inference": dict(inference)} if inference else {}),
    }
