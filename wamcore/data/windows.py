"""Training samples cut from a :class:`LeRobotDataset`.

``ChunkWindowDataset`` (Stage 2): one sample per frame t of the chosen episodes: the views
at t, the main view at t + delta (clamped to the episode's last frame, with a validity
flag), the state, the normalised action chunk a_{t:t+H-1} with a padding mask, the state
displacement s_{t+delta} - s_t and the instruction.

Padding past the episode end repeats the last real (normalised) action; ``action_mask``
is False there, so a masked loss ignores it and an unmasked one sees "hold the last
command", which is what the robot does after a LIBERO episode ends. ``pad="zeros"`` puts
zeros (the mean action under mean_std) instead.

``FramePairDataset`` (Stage 1): pairs (t, t + delta) fully inside an episode, with both
frames, both states and the delta actions executed between them.

Both read camera frames through ``frames``: the dataset itself (a video seek and decode per
sample), or a :class:`DecodedFrames` cache that decodes every frame once, at the training image
size, into a memory-mapped array on disk that DataLoader workers and later runs share.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import Field, PositiveInt, model_validator

from wamcore.errors import WamcoreError
from wamcore.specs import StrictModel

from .lerobot import LIBERO_MAIN, LIBERO_WRIST, LeRobotDataset
from .normalize import Normalizer

LIBERO_VIEWS: dict[str, str] = {"main": LIBERO_MAIN, "wrist": LIBERO_WRIST}


class WindowConfigError(WamcoreError, ValueError):
    """A window configuration that the dataset cannot satisfy; names the field."""


class WindowConfig(StrictModel):
    """What a training sample holds; saved with the run that used it."""

    horizon: PositiveInt = Field(description="H: actions per chunk")
    delta: PositiveInt = Field(description="frames between t and t + Delta")
    views: dict[str, str] = Field(default_factory=lambda: dict(LIBERO_VIEWS))
    future_view: str = "main"
    image_size: PositiveInt | None = Field(default=None, description="square resize; None keeps the stored size")
    pad: Literal["repeat_last", "zeros"] = "repeat_last"
    action_key: str = "action"
    state_key: str = "observation.state"
    normalize_state: bool = True

    @model_validator(mode="after")
    def _future_view_is_a_view(self) -> "WindowConfig":
        if not self.views:
            raise ValueError("views: at least one view is needed")
        if self.future_view not in self.views:
            raise ValueError(f"future_view {self.future_view!r} is not one of views {sorted(self.views)}")
        return self


def _check_common(ds: LeRobotDataset, views: Mapping[str, str], action_key: str, state_key: str,
                  episodes: Sequence[int] | None) -> list[int]:
    for name, key in views.items():
        if key not in ds.camera_keys:
            raise WindowConfigError(f"views[{name!r}] = {key!r} is not a camera of {ds.root} (has {ds.camera_keys})")
    for field, key in (("action_key", action_key), ("state_key", state_key)):
        if key not in ds.lowdim_keys:
            raise WindowConfigError(f"{field} = {key!r} is not a low-dim feature of {ds.root} (has {ds.lowdim_keys})")
    eps = list(range(ds.num_episodes)) if episodes is None else [int(e) for e in episodes]
    bad = [e for e in eps if not 0 <= e < ds.num_episodes]
    if bad:
        raise WindowConfigError(f"episodes: {bad[:5]} are out of range 0..{ds.num_episodes - 1}")
    if not eps:
        raise WindowConfigError("episodes: empty selection")
    return eps


def _frame_source(ds: LeRobotDataset, frames: "DecodedFrames | None", image_size: int | None):
    if frames is None:
        return ds
    if frames.ds is not ds or frames.image_size != image_size:
        raise WindowConfigError(f"frames: a frame cache of another dataset or size ({frames.image_size}) than "
                                f"this window's image_size={image_size}")
    return frames


def _resize(img: np.ndarray, size: int | None) -> np.ndarray:
    if size is None or img.shape[0] == size and img.shape[1] == size:
        return img
    from PIL import Image

    return np.array(Image.fromarray(img).resize((size, size), Image.BILINEAR))


class DecodedFrames:
    """Every frame of some cameras of a dataset, decoded once and resized to ``image_size``.

    One ``.npy`` per camera under ``folder``, named by a digest of the dataset's contents (the
    fingerprint the feature cache uses: every meta file, and the size and modification time of
    every data and video file), the camera and the size, written atomically and opened
    memory-mapped; a changed or re-recorded dataset gets a new file. ``video_frames(key, ep,
    idx)`` answers like the dataset's.
    """

    def __init__(self, dataset: LeRobotDataset, keys: Sequence[str], folder: str | Path,
                 image_size: int | None = None):
        import hashlib

        from wamcore.vision.cache import dataset_fingerprint

        self.ds, self.image_size, self.folder = dataset, image_size, Path(folder)
        root = Path(dataset.root)
        ident = dataset_fingerprint(root).encode()
        self._arrays: dict[str, np.ndarray] = {}
        for key in keys:
            if key not in dataset.camera_keys:
                raise WindowConfigError(f"frame cache: {key!r} is not a camera of {root} (has {dataset.camera_keys})")
            digest = hashlib.sha256(ident + f"|{key}|{image_size}".encode()).hexdigest()[:16]
            path = self.folder / f"frames-{key.replace('/', '_')}-{image_size or 'stored'}-{digest}.npy"
            if not path.is_file():
                self._decode(key, path)
            self._arrays[key] = np.load(path, mmap_mode="r")
            if len(self._arrays[key]) != dataset.num_frames:
                raise WindowConfigError(f"{path}: holds {len(self._arrays[key])} frames, the dataset "
                                        f"{dataset.num_frames}; delete the file to rebuild it")

    def _decode(self, key: str, path: Path) -> None:
        from wamcore.io import atomic_path

        ds = self.ds
        first = _resize(ds.video_frames(key, 0, [0])[0], self.image_size)
        with atomic_path(path) as tmp:
            out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=(ds.num_frames, *first.shape))
            for ep in range(ds.num_episodes):
                lo, hi = ds.episode_range(ep)
                frames = ds.video_frames(key, ep, np.arange(hi - lo))  # one forward pass per episode
                out[lo:hi] = np.stack([_resize(f, self.image_size) for f in frames])
            out.flush()
            del out

    def video_frames(self, key: str, ep: int, frame_indices: Sequence[int] | np.ndarray) -> np.ndarray:
        lo, hi = self.ds.episode_range(ep)
        idx = np.asarray(frame_indices, dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= hi - lo):
            raise IndexError(f"episode {ep} has frames 0..{hi - lo - 1}, asked for {idx.min()}..{idx.max()}")
        return np.asarray(self._arrays[key][lo + idx])


def _since_phase_start(ds: LeRobotDataset, action_key: str, eps: np.ndarray, ts: np.ndarray) -> np.ndarray:
    """Per sample (episode, frame): frames since the episode's start or the last change of sign
    of the gripper command (the action's last dimension), whichever is later."""
    gripper = np.sign(ds.column(action_key)[:, -1])
    out = np.empty(len(ts), dtype=np.int64)
    for e in np.unique(eps):
        lo, hi = ds.episode_range(int(e))
        g = gripper[lo:hi]
        starts = np.zeros(hi - lo, dtype=np.int64)
        change = np.nonzero(g[1:] != g[:-1])[0] + 1
        starts[change] = change
        starts = np.maximum.accumulate(starts)
        sel = eps == e
        out[sel] = ts[sel] - starts[ts[sel]]
    return out


class ChunkWindowDataset(torch.utils.data.Dataset):
    """Stage-2 samples; see the module docstring for the item layout."""

    def __init__(self, dataset: LeRobotDataset, config: WindowConfig | None = None, *,
                 normalizer: Normalizer | None = None, episodes: Sequence[int] | None = None,
                 frames: DecodedFrames | None = None, **kwargs: Any):
        if config is None:
            config = WindowConfig(**kwargs)
        elif kwargs:
            raise TypeError(f"pass either config or keyword fields, not both (got {sorted(kwargs)})")
        self.ds, self.config, self.normalizer = dataset, config, normalizer
        c = config
        self.frames = _frame_source(dataset, frames, c.image_size)
        self.episodes = _check_common(dataset, c.views, c.action_key, c.state_key, episodes)
        lengths = [dataset.episode_length(e) for e in self.episodes]
        if c.horizon > max(lengths):
            raise WindowConfigError(f"horizon = {c.horizon} is longer than every selected episode "
                                    f"(longest has {max(lengths)} frames)")
        if c.delta >= max(lengths):
            raise WindowConfigError(f"delta = {c.delta} reaches past the end of every selected episode "
                                    f"(longest has {max(lengths)} frames)")
        if normalizer is not None:
            keys = [c.action_key] + ([c.state_key] if c.normalize_state else [])
            normalizer.check_features(dataset.features, keys)
        self._ep = np.repeat(np.array(self.episodes, dtype=np.int64), lengths)
        self._t = np.concatenate([np.arange(n, dtype=np.int64) for n in lengths])

    def __len__(self) -> int:
        return len(self._t)

    def frame_indices(self) -> np.ndarray:
        """The frame t of every sample, in sample order."""
        return self._t

    def episode_indices(self) -> np.ndarray:
        """The episode of every sample, in sample order."""
        return self._ep

    def frames_since_phase_start(self) -> np.ndarray:
        """Per sample: frames since its episode's start or the gripper command's last change of sign."""
        return _since_phase_start(self.ds, self.config.action_key, self._ep, self._t)

    def __getitem__(self, i: int) -> dict[str, Any]:
        c, ds = self.config, self.ds
        ep, t = int(self._ep[i]), int(self._t[i])
        lo, hi = ds.episode_range(ep)
        n = hi - lo
        tf = min(t + c.delta, n - 1)
        images = {}
        future = None
        for name, key in c.views.items():
            if name == c.future_view:
                pair = self.frames.video_frames(key, ep, [t, tf])
                images[name], future = pair[0], pair[1]
            else:
                images[name] = self.frames.video_frames(key, ep, [t])[0]
        actions_all = ds.column(c.action_key)
        states = ds.column(c.state_key)
        k = np.arange(t, t + c.horizon)
        mask = k < n
        chunk = actions_all[lo + np.minimum(k, n - 1)].astype(np.float32)
        state = states[lo + t].astype(np.float32)
        if self.normalizer is not None:
            chunk = self.normalizer.normalize(c.action_key, chunk).astype(np.float32)
            if c.normalize_state:
                state = self.normalizer.normalize(c.state_key, state).astype(np.float32)
        if c.pad == "zeros":
            chunk[~mask] = 0.0
        delta_state = (states[lo + tf] - states[lo + t]).astype(np.float32)
        return {
            "images": {name: torch.from_numpy(np.ascontiguousarray(_resize(im, c.image_size)))
                       for name, im in images.items()},
            "future_image": torch.from_numpy(np.ascontiguousarray(_resize(future, c.image_size))),
            "future_valid": torch.tensor(t + c.delta < n),
            "state": torch.from_numpy(state),
            "actions": torch.from_numpy(chunk),
            "action_mask": torch.from_numpy(mask),
            "delta_state": torch.from_numpy(delta_state),
            "instruction": ds.episode_task(ep),
            "episode_index": ep,
            "frame_index": t,
        }


class FramePairDataset(torch.utils.data.Dataset):
    """Stage-1 samples: (o_t, o_{t+delta}) inside one episode, states, and actions a_t..a_{t+delta-1}."""

    def __init__(self, dataset: LeRobotDataset, delta: int, *, views: Mapping[str, str] | None = None,
                 image_size: int | None = None, normalizer: Normalizer | None = None,
                 action_key: str = "action", state_key: str = "observation.state",
                 episodes: Sequence[int] | None = None, frames: DecodedFrames | None = None):
        if not isinstance(delta, int) or delta < 1:
            raise WindowConfigError(f"delta = {delta!r}: expected a positive integer")
        if image_size is not None and image_size < 1:
            raise WindowConfigError(f"image_size = {image_size!r}: expected a positive integer or None")
        self.views = dict(views) if views is not None else {"main": LIBERO_MAIN}
        self.ds, self.delta, self.image_size, self.normalizer = dataset, delta, image_size, normalizer
        self.frames = _frame_source(dataset, frames, image_size)
        self.action_key, self.state_key = action_key, state_key
        self.episodes = _check_common(dataset, self.views, action_key, state_key, episodes)
        if normalizer is not None:
            normalizer.check_features(dataset.features, [action_key])
        eps, ts = [], []
        for e in self.episodes:
            n = dataset.episode_length(e)
            if n > delta:
                eps.append(np.full(n - delta, e, dtype=np.int64))
                ts.append(np.arange(n - delta, dtype=np.int64))
        if not eps:
            longest = max(dataset.episode_length(e) for e in self.episodes)
            raise WindowConfigError(f"delta = {delta}: no selected episode is longer than delta "
                                    f"(longest has {longest} frames)")
        self._ep, self._t = np.concatenate(eps), np.concatenate(ts)

    def __len__(self) -> int:
        return len(self._t)

    def frame_indices(self) -> np.ndarray:
        """The frame t of every pair, in sample order."""
        return self._t

    def episode_indices(self) -> np.ndarray:
        """The episode of every pair, in sample order."""
        return self._ep

    def frames_since_phase_start(self) -> np.ndarray:
        """Per pair: frames since its episode's start or the gripper command's last change of sign."""
        return _since_phase_start(self.ds, self.action_key, self._ep, self._t)

    def __getitem__(self, i: int) -> dict[str, Any]:
        ds = self.ds
        ep, t = int(self._ep[i]), int(self._t[i])
        lo, _ = ds.episode_range(ep)
        cur, fut = {}, {}
        for name, key in self.views.items():
            pair = self.frames.video_frames(key, ep, [t, t + self.delta])
            cur[name] = torch.from_numpy(np.ascontiguousarray(_resize(pair[0], self.image_size)))
            fut[name] = torch.from_numpy(np.ascontiguousarray(_resize(pair[1], self.image_size)))
        states = ds.column(self.state_key)
        acts = ds.column(self.action_key)[lo + t: lo + t + self.delta].astype(np.float32)
        if self.normalizer is not None:
            acts = self.normalizer.normalize(self.action_key, acts).astype(np.float32)
        s0 = states[lo + t].astype(np.float32)
        s1 = states[lo + t + self.delta].astype(np.float32)
        return {
            "images": cur,
            "future_images": fut,
            "state": torch.from_numpy(s0),
            "future_state": torch.from_numpy(s1),
            "delta_state": torch.from_numpy(s1 - s0),
            "actions": torch.from_numpy(acts),
            "instruction": ds.episode_task(ep),
            "episode_index": ep,
            "frame_index": t,
        }


class StartOversampled(torch.utils.data.Dataset):
    """``dataset`` with every sample less than ``start_frames`` frames after its episode's start
    (or, with ``at_gripper_changes``, after the gripper command's last change of sign) listed
    ``start_weight`` times, and every sample of episode e ``episode_repeats[e]`` times more (the
    two multiply): an epoch then draws each of them that many times as often."""

    def __init__(self, dataset: torch.utils.data.Dataset, start_frames: int, start_weight: int,
                 at_gripper_changes: bool = False, field: str = "sampling",
                 episode_repeats: Mapping[int, int] | None = None):
        if start_frames < 0 or start_weight < 1:
            raise WindowConfigError(f"{field}: start_frames={start_frames} must be >= 0 and "
                                    f"start_weight={start_weight} positive")
        weight = np.ones(len(dataset), dtype=np.int64)
        if start_frames > 0 and start_weight > 1:
            method = "frames_since_phase_start" if at_gripper_changes else "frame_indices"
            since = getattr(dataset, method, None)
            if since is None:
                what = "at_gripper_changes" if at_gripper_changes else "start_frames"
                raise WindowConfigError(f"{field}.{what}: {type(dataset).__name__} does not say where each sample "
                                        f"is in its episode (no {method}())")
            weight *= np.where(np.asarray(since()) < start_frames, start_weight, 1)
        if episode_repeats:
            episodes = getattr(dataset, "episode_indices", None)
            if episodes is None:
                raise WindowConfigError(f"{field}.episode_repeats: {type(dataset).__name__} does not say which "
                                        "episode each sample is from (no episode_indices())")
            eps = np.asarray(episodes())
            recorded = getattr(getattr(dataset, "ds", None), "num_episodes", None)
            bad = sorted(int(e) for e in episode_repeats if int(e) < 0 or (recorded is not None and int(e) >= recorded))
            if bad:
                raise WindowConfigError(f"{field}.episode_repeats: episodes {bad} are not in the recording "
                                        f"({recorded} episodes)")
            if any(int(r) < 1 for r in episode_repeats.values()):
                raise WindowConfigError(f"{field}.episode_repeats: every repeat count must be a positive integer")
            repeats = {int(e): int(r) for e, r in episode_repeats.items()}
            weight *= np.array([repeats.get(int(e), 1) for e in eps], dtype=np.int64)
        self.dataset = dataset
        self.index = np.repeat(np.arange(len(weight), dtype=np.int64), weight)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.dataset[int(self.index[i])]


def collate(batch: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Stack a list of samples: tensors -> (B, ...), nested dicts recursively, str -> list[str],
    Python numbers and bools -> tensors. Images stay uint8 (B, H, W, 3)."""
    if not batch:
        raise ValueError("collate: empty batch")
    out: dict[str, Any] = {}
    for key in batch[0]:
        vals = [b[key] for b in batch]
        v0 = vals[0]
        if isinstance(v0, Mapping):
            out[key] = collate(vals)
        elif isinstance(v0, torch.Tensor):
            out[key] = torch.stack(vals)
        elif isinstance(v0, str):
            out[key] = list(vals)
        elif isinstance(v0, (bool, np.bool_)):
            out[key] = torch.tensor(vals, dtype=torch.bool)
        elif isinstance(v0, (int, np.integer)):
            out[key] = torch.tensor(vals, dtype=torch.int64)
        elif isinstance(v0, (float, np.floating)):
            out[key] = torch.tensor(vals, dtype=torch.float32)
        else:
            raise TypeError(f"collate: cannot batch field {key!r} of type {type(v0).__name__}")
    return out
