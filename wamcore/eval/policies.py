"""Policies the CLI can name: ``zero``, ``scripted`` (the privileged-state demonstrator; its old
name ``expert`` still works), ``replay:DATASET[:nearest|first]``, ``module:factory`` or a
checkpoint folder."""

from __future__ import annotations

import warnings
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


REPLAY_MODES = ("nearest", "first")


class ReplayPolicy:
    """The memorisation baseline: replays a recorded demonstration's actions open loop.

    Per evaluation episode it picks one demonstration of the same instruction from a recording
    (``wamcore record``) and returns its actions ``a[t : t + H]`` at policy step ``t``, whatever
    the cameras show; past the demonstration's end it holds still with the gripper as last
    commanded. ``first``: the dataset's first such demonstration. ``nearest``: the one whose
    initial placement (episode metadata ``placement``) is closest to the objects' poses at the
    episode's first observation (largest per-object x-y distance), read from simulator state,
    so this baseline is told where the objects are and still does not look.
    """

    def __init__(self, dataset: str | Path, mode: str = "nearest", horizon: int = 8):
        from wamcore.data.lerobot import LeRobotDataset

        if mode not in REPLAY_MODES:
            raise ValueError(f"--policy replay:...:{mode}: expected one of {REPLAY_MODES}")
        self.ds = LeRobotDataset(dataset)
        self.mode, self.horizon, self.source = mode, horizon, str(dataset)
        if self.ds.num_episodes == 0:
            raise ValueError(f"--policy replay:{dataset}: the dataset has no episode")
        self.actions = self.ds.column("action").astype(np.float32)
        if self.actions.shape[1:] != (7,):
            raise ValueError(f"{dataset}: action has shape {self.actions.shape[1:]}, expected (7,)")
        self.demos = self.ds.episodes
        if mode == "nearest":
            from wamcore.eval.placements import recorded_placements

            self.placements = {r["key"]: r["placement"] for r in recorded_placements(self.ds)}
        self.chosen: dict[str, int] = {}

    def metadata(self) -> dict[str, Any]:
        meta = {"action_dim": 7, "horizon": self.horizon, "name": f"replay-{self.mode}", "source": self.source}
        if self.mode == "nearest":
            meta["privileged_extractor"] = "wamcore.eval.placements:object_poses"
        return meta

    def reset(self, episode_ids: list[str]) -> None:
        for eid in episode_ids:
            self.chosen.pop(eid, None)

    def choose(self, instruction: str, poses: dict[str, Any] | None) -> int:
        """The demonstration index replayed for an episode of ``instruction`` starting at ``poses``."""
        from wamcore.eval.placements import distance

        same = [e for e in self.demos if e["task"] == instruction]
        if not same:
            raise ValueError(f"{self.source}: no demonstration of the instruction {instruction!r} "
                             f"(has {sorted({e['task'] for e in self.demos})})")
        if self.mode == "first" or poses is None:
            return same[0]["index"]
        return min(same, key=lambda e: (distance(self.placements[e["key"]], poses), e["index"]))["index"]

    def predict(self, obs: ObservationBatch) -> np.ndarray:
        out = np.zeros((obs.batch_size, self.horizon, 7), dtype=np.float32)
        for i, eid in enumerate(obs.episode_ids):
            if eid not in self.chosen:
                if self.mode == "nearest" and not obs.privileged:
                    raise ValueError("replay nearest: the observation carries no object poses (privileged state)")
                poses = obs.privileged[i]["object_poses"] if self.mode == "nearest" else None
                self.chosen[eid] = self.choose(obs.instructions[i], poses)
            lo, hi = self.ds.episode_range(self.chosen[eid])
            k = lo + int(obs.steps[i]) + np.arange(self.horizon)
            real = k < hi
            out[i, real] = self.actions[k[real]]
            out[i, ~real, 6] = self.actions[hi - 1, 6]  # past the end: still, gripper as last commanded
        return out


def check_policy(policy: Any, where: str) -> ActionChunkPolicy:
    if not isinstance(policy, ActionChunkPolicy):
        raise TypeError(f"{where} returned {type(policy).__name__}, which lacks metadata/reset/predict "
                        "(wamcore.protocol.ActionChunkPolicy)")
    meta = policy.metadata()
    if meta.get("action_dim") != 7:
        raise ValueError(f"{where}: policy metadata action_dim={meta.get('action_dim')!r}, LIBERO needs 7")
    return policy


def resolve_policy(ref: str, horizon: int = 8, revision: str | None = None, weights: str = "auto",
                   inference: dict | None = None, trust_remote_code: bool = False) -> ActionChunkPolicy:
    """Build the policy that ``--policy REF`` names; ``revision`` pins a hub id (``org/name``: a
    deploy export or stage-2 checkpoint fetched through :func:`wamcore.export.hub.from_pretrained`,
    JSON and safetensors only, no remote code). A checkpoint or export, folder or hub id, builds
    its backbone with ``trust_remote_code`` off unless ``trust_remote_code`` (``--trust-remote-code``)."""
    from wamcore.export.hub import from_pretrained, is_hub_id

    if revision is not None and not is_hub_id(ref):
        raise ValueError(f"--revision {revision}: only applies to a hub id (org/name), not --policy {ref}")
    if (weights != "auto" or inference) and not Path(ref).is_dir():
        raise ValueError(f"--weights, --sample-temperature and --chunk-ensemble apply to a checkpoint or export "
                         f"folder, not --policy {ref}")
    if is_hub_id(ref):
        return check_policy(from_pretrained(ref, revision=revision, trust_remote_code=trust_remote_code),
                            f"wamcore.export.hub.from_pretrained({ref!r})")
    if ref == "zero":
        return ZeroPolicy(horizon)
    if ref.startswith("replay:"):
        body = ref[len("replay:"):]
        mode = "nearest"
        head, _, tail = body.rpartition(":")
        if head and tail in REPLAY_MODES:
            body, mode = head, tail
        if not Path(body).is_dir():
            raise ValueError(f"--policy {ref}: {body!r} is not a dataset folder (replay:DATASET[:nearest|first])")
        return ReplayPolicy(body, mode, horizon)
    if ref == "expert":  # the old name: "expert" is the paper's flow-matching action expert
        from wamcore.deprecation import WamcoreDeprecationWarning

        warnings.warn("--policy expert is deprecated, use --policy scripted", WamcoreDeprecationWarning, stacklevel=2)
        ref = "scripted"
    if ref == "scripted":
        try:
            from wamcore.scripted import make_scripted_policy
        except ImportError as exc:
            raise ValueError(f"--policy scripted needs wamcore.scripted.make_scripted_policy, not available here ({exc})") from exc
        return check_policy(make_scripted_policy(), "wamcore.scripted.make_scripted_policy()")
    path = Path(ref)
    if path.exists():
        try:
            from wamcore.export.loader import load_policy
        except ImportError as exc:
            raise ValueError(f"--policy {ref}: loading a checkpoint folder needs wamcore.export.loader.load_policy, "
                             f"not available here ({exc})") from exc
        return check_policy(load_policy(path, weights=weights, inference=inference,
                                        trust_remote_code=trust_remote_code),
                            f"wamcore.export.loader.load_policy({ref!r})")
    if ":" in ref:
        from wamcore.eval.worker import load_callable

        return check_policy(load_callable(ref, "--policy")(), f"--policy {ref}")
    raise ValueError(f"--policy {ref!r}: expected 'zero', 'scripted', 'replay:DATASET[:nearest|first]', "
                     "'module:factory', an existing checkpoint or export folder, or a hub id 'org/name'")
