"""Per-feature statistics and the normaliser applied to states and actions.

Stats are computed streaming over episodes: mean/std by exact pairwise merging
(float64), min/max exactly, quantiles exactly from the kept values for low-dim
features (LIBERO: ~300k frames x 15 floats, a few MB) and from 256-bin histograms
for uint8 images (also exact). Image stats are per channel in [0, 1] with shape
(3, 1, 1), as in LeRobot's stats.json.

The normaliser records its mode by name and the feature names/shapes its stats
belong to, so a checkpoint can refuse data it was not normalised for.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from wamcore.errors import WamcoreError
from wamcore.io import atomic_write_text  # noqa: F401  (re-exported)

QUANTILES: dict[str, float] = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
STAT_NAMES = ("mean", "std", "min", "max", *QUANTILES)
NORMALIZER_FORMAT = "wamcore.normalizer"
NORMALIZER_VERSION = 1
NormMode = Literal["mean_std", "quantile", "identity"]
MODES: tuple[str, ...] = ("mean_std", "quantile", "identity")


class NormalizationError(WamcoreError, ValueError):
    """Stats that are missing, malformed, or do not belong to the data they are applied to."""


@dataclass(frozen=True)
class NormStats:
    """Statistics of one feature; every array has the feature's shape."""

    mean: np.ndarray
    std: np.ndarray
    min: np.ndarray
    max: np.ndarray
    q01: np.ndarray
    q10: np.ndarray
    q50: np.ndarray
    q90: np.ndarray
    q99: np.ndarray
    count: int
    names: tuple[str, ...] | None = None  # per-dimension names, when the dataset has them

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.mean.shape)

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {k: np.asarray(getattr(self, k)).tolist() for k in STAT_NAMES}
        d["count"] = [int(self.count)]  # LeRobot stores count as a one-element list
        d["shape"] = list(self.shape)
        if self.names is not None:
            d["names"] = list(self.names)
        return d

    @classmethod
    def from_json(cls, key: str, d: Mapping[str, Any], shape: tuple[int, ...] | None = None) -> "NormStats":
        missing = [k for k in ("mean", "std", "min", "max") if k not in d]
        if missing:
            raise NormalizationError(f"stats for feature {key!r} lack {missing}")
        arrays = {}
        ref = np.asarray(d["mean"], dtype=np.float64)
        shp = tuple(d["shape"]) if "shape" in d else (shape if shape is not None else ref.shape)
        for k in STAT_NAMES:
            # quantiles may be absent from older stats files: fall back to min/max for q01/q99 only
            v = d.get(k)
            if v is None:
                v = d["min"] if k in ("q01", "q10") else d["max"] if k in ("q90", "q99") else d["mean"]
            a = np.asarray(v, dtype=np.float64)
            if a.size != math.prod(shp):
                raise NormalizationError(
                    f"stats for feature {key!r}: {k!r} has {a.size} values, expected shape {list(shp)}"
                )
            arrays[k] = a.reshape(shp)
        c = d.get("count", [0])
        count = int(c[0] if isinstance(c, (list, tuple)) else c)
        names = tuple(d["names"]) if d.get("names") is not None else None
        return cls(**arrays, count=count, names=names)


# --------------------------------------------------------------------------- accumulation


@dataclass
class StatsAccumulator:
    """Streaming stats of one feature; ``update`` takes a batch (N, *shape)."""

    image: bool = False  # uint8 (N, H, W, 3) frames; stats per channel in [0, 1]
    names: tuple[str, ...] | None = None
    _n: int = 0
    _mean: np.ndarray | None = None
    _m2: np.ndarray | None = None
    _min: np.ndarray | None = None
    _max: np.ndarray | None = None
    _values: list[np.ndarray] = field(default_factory=list)
    _hist: np.ndarray | None = None
    _frames: int = 0  # images: frames seen (LeRobot's image 'count'); _n counts pixels

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x)
        if x.shape[0] == 0:
            return
        if self.image:
            if x.dtype != np.uint8 or x.ndim != 4 or x.shape[-1] != 3:
                raise NormalizationError(f"image stats need uint8 (N, H, W, 3), got {x.dtype} {x.shape}")
            flat = x.reshape(-1, 3)
            hist = np.stack([np.bincount(flat[:, c], minlength=256) for c in range(3)]).astype(np.int64)
            self._hist = hist if self._hist is None else self._hist + hist
            vals = flat.astype(np.float64) / 255.0
            self._frames += x.shape[0]
        else:
            vals = x.reshape(x.shape[0], -1).astype(np.float64)
            self._values.append(vals)
            self._shape = x.shape[1:]
        n_b = vals.shape[0]
        mean_b = vals.mean(axis=0)
        m2_b = ((vals - mean_b) ** 2).sum(axis=0)
        if self._n == 0:
            self._mean, self._m2 = mean_b, m2_b
            self._min, self._max = vals.min(axis=0), vals.max(axis=0)
        else:  # Chan et al. pairwise merge: exact up to rounding, no catastrophic cancellation
            n = self._n + n_b
            d = mean_b - self._mean
            self._mean = self._mean + d * n_b / n
            self._m2 = self._m2 + m2_b + d * d * self._n * n_b / n
            self._min = np.minimum(self._min, vals.min(axis=0))
            self._max = np.maximum(self._max, vals.max(axis=0))
        self._n += n_b

    def result(self) -> NormStats:
        if self._n == 0:
            raise NormalizationError("no data was given to compute stats from")
        if self.image:
            cdf = np.cumsum(self._hist, axis=1)
            total = cdf[:, -1:]
            qs = {}
            for k, q in QUANTILES.items():
                # same rule as np.quantile(method="inverted_cdf") on the 0..255 levels
                qs[k] = np.argmax(cdf >= q * total, axis=1).astype(np.float64) / 255.0
            shape: tuple[int, ...] = (3, 1, 1)
        else:
            allv = np.concatenate(self._values, axis=0)
            qs = {k: np.quantile(allv, q, axis=0) for k, q in QUANTILES.items()}
            shape = tuple(self._shape)
        std = np.sqrt(self._m2 / self._n)  # population std, as numpy's default
        r = lambda a: np.asarray(a, dtype=np.float64).reshape(shape)  # noqa: E731
        return NormStats(
            mean=r(self._mean), std=r(std), min=r(self._min), max=r(self._max),
            **{k: r(v) for k, v in qs.items()}, count=self._frames if self.image else self._n, names=self.names,
        )


def compute_stats(dataset, keys: Iterable[str] | None = None, episodes: Iterable[int] | None = None,
                  progress: bool = False) -> dict[str, NormStats]:
    """Stats of low-dim features of a :class:`LeRobotDataset`, streaming over episodes.

    Reads only parquet columns (no video decoding), so it is fast on full LIBERO.
    """
    keys = list(keys) if keys is not None else list(dataset.lowdim_keys)
    for k in keys:
        if k not in dataset.features:
            raise NormalizationError(f"feature {k!r} is not in the dataset (has {sorted(dataset.features)})")
        if dataset.features[k]["dtype"] in ("video", "image"):
            raise NormalizationError(f"feature {k!r} is a camera; compute_stats is for low-dim features")
    accs = {k: StatsAccumulator(names=dataset.feature_names(k)) for k in keys}
    eps = list(episodes) if episodes is not None else list(range(dataset.num_episodes))
    it: Iterable[int] = eps
    if progress:
        from tqdm import tqdm

        it = tqdm(eps, desc="stats", unit="ep")
    for ep in it:
        lo, hi = dataset.episode_range(ep)
        for k in keys:
            accs[k].update(dataset.column(k)[lo:hi])
    return {k: a.result() for k, a in accs.items()}


# --------------------------------------------------------------------------- normaliser


def _as_backend(a: np.ndarray, like):
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a dependency
        torch = None
    if torch is not None and isinstance(like, torch.Tensor):
        return torch.as_tensor(a, dtype=like.dtype, device=like.device)
    return a.astype(like.dtype if np.issubdtype(np.asarray(like).dtype, np.floating) else np.float32)


class Normalizer:
    """Normalise / unnormalise features with one mode; the inverse uses the same denominators.

    mean_std: (x - mean) / (std + eps); quantile: 2 (x - q01) / (q99 - q01 + eps) - 1 (not
    clipped, so unnormalise is an exact inverse); identity: x.
    """

    def __init__(self, mode: NormMode, stats: Mapping[str, NormStats], eps: float = 1e-6,
                 episodes: Iterable[int] | None = None):
        if mode not in MODES:
            raise NormalizationError(f"mode: expected one of {MODES}, got {mode!r}")
        self.mode: str = mode
        self.stats: dict[str, NormStats] = dict(stats)
        self.eps = float(eps)
        #: the dataset episodes the stats were computed over (None: not recorded)
        self.episodes: list[int] | None = None if episodes is None else [int(e) for e in episodes]

    def _get(self, key: str, x) -> NormStats:
        st = self.stats.get(key)
        if st is None:
            raise NormalizationError(f"no stats for feature {key!r} (have {sorted(self.stats)})")
        shp = tuple(x.shape[-len(st.shape):]) if len(st.shape) else ()
        if shp != st.shape:
            raise NormalizationError(
                f"feature {key!r}: data has trailing shape {list(x.shape)}, stats have shape {list(st.shape)}"
            )
        return st

    def _affine(self, key: str, x) -> tuple[np.ndarray, np.ndarray]:
        st = self._get(key, x)
        if self.mode == "mean_std":
            return st.mean, st.std + self.eps
        if self.mode == "quantile":
            scale = (st.q99 - st.q01 + self.eps) / 2.0
            return st.q01 + scale, scale  # centre and half-range: maps [q01, q99] to [-1, 1]
        return np.zeros(st.shape), np.ones(st.shape)

    def normalize(self, key: str, x):
        if self.mode == "identity":
            self._get(key, x)
            return x
        shift, scale = self._affine(key, x)
        return (x - _as_backend(shift, x)) / _as_backend(scale, x)

    def unnormalize(self, key: str, x):
        if self.mode == "identity":
            self._get(key, x)
            return x
        shift, scale = self._affine(key, x)
        return x * _as_backend(scale, x) + _as_backend(shift, x)

    # ------------------------------------------------------------------ checks

    def check_features(self, features: Mapping[str, Mapping[str, Any]], keys: Iterable[str] | None = None) -> None:
        """Raise if these stats were not computed for these features (names, shapes)."""
        check_stats_match(self.stats, features, keys)

    # ------------------------------------------------------------------ files

    def to_json(self) -> dict[str, Any]:
        out = {
            "format": NORMALIZER_FORMAT,
            "version": NORMALIZER_VERSION,
            "mode": self.mode,
            "eps": self.eps,
            "features": {k: s.to_json() for k, s in sorted(self.stats.items())},
        }
        if self.episodes is not None:
            out["episodes"] = list(self.episodes)
        return out

    def save(self, path: str | Path) -> None:
        atomic_write_text(Path(path), json.dumps(self.to_json(), indent=2))

    @classmethod
    def from_json(cls, d: Mapping[str, Any], source: str = "<dict>") -> "Normalizer":
        if d.get("format") != NORMALIZER_FORMAT:
            raise NormalizationError(f"{source}: 'format' is {d.get('format')!r}, expected {NORMALIZER_FORMAT!r}")
        if d.get("version") != NORMALIZER_VERSION:
            raise NormalizationError(f"{source}: 'version' is {d.get('version')!r}, expected {NORMALIZER_VERSION}")
        for k in ("mode", "features"):
            if k not in d:
                raise NormalizationError(f"{source}: missing field {k!r}")
        stats = {k: NormStats.from_json(k, v) for k, v in d["features"].items()}
        return cls(d["mode"], stats, eps=float(d.get("eps", 1e-6)), episodes=d.get("episodes"))

    @classmethod
    def load(cls, path: str | Path, require: Iterable[str] = ()) -> "Normalizer":
        path = Path(path)
        n = cls.from_json(json.loads(path.read_text()), source=str(path))
        missing = [k for k in require if k not in n.stats]
        if missing:
            raise NormalizationError(f"{path}: no stats for feature(s) {missing}")
        return n

    def __repr__(self) -> str:
        return f"Normalizer(mode={self.mode!r}, features={sorted(self.stats)})"


def check_stats_match(stats: Mapping[str, NormStats], features: Mapping[str, Mapping[str, Any]],
                      keys: Iterable[str] | None = None) -> None:
    """The guard against silent normalisation mismatch.

    ``features`` is info.json's ``features`` (or ``LeRobotDataset.features``). Every key in
    ``keys`` (default: all keys of ``stats``) must exist in both, with the same shape and,
    where both record them, the same per-dimension names.
    """
    keys = list(keys) if keys is not None else sorted(stats)
    problems = []
    for k in keys:
        if k not in stats:
            problems.append(f"{k!r}: no stats")
            continue
        if k not in features:
            problems.append(f"{k!r}: stats exist but the data has no such feature")
            continue
        ft = features[k]
        shape = tuple(ft["shape"])
        st = stats[k]
        if ft.get("dtype") in ("video", "image"):
            if st.shape != (3, 1, 1):
                problems.append(f"{k!r}: camera stats have shape {list(st.shape)}, expected [3, 1, 1]")
            continue
        if math.prod(shape) != math.prod(st.shape) or (len(shape) > 1 and shape != st.shape):
            problems.append(f"{k!r}: stats have shape {list(st.shape)}, data has {list(shape)}")
            continue
        names = flatten_names(ft.get("names"))
        if names is not None and st.names is not None and tuple(names) != tuple(st.names):
            problems.append(f"{k!r}: stats are for dimensions {list(st.names)}, data has {names}")
    if problems:
        raise NormalizationError("normalisation stats do not match the data: " + "; ".join(problems))


def flatten_names(names: Any) -> list[str] | None:
    """info.json ``names`` is a list, a {"motors": [...]} dict, or null."""
    if names is None:
        return None
    if isinstance(names, Mapping):
        vals = list(names.values())
        if len(vals) == 1 and isinstance(vals[0], list):
            return [str(v) for v in vals[0]]
        return None
    if isinstance(names, list) and all(isinstance(n, str) for n in names):
        return list(names)
    return None


# --------------------------------------------------------------------------- LeRobot stats.json


def stats_to_lerobot(stats: Mapping[str, NormStats]) -> dict[str, Any]:
    out = {}
    for k, s in stats.items():
        d = {n: np.asarray(getattr(s, n)).tolist() for n in STAT_NAMES}
        d["count"] = [int(s.count)]
        out[k] = d
    return out


def save_lerobot_stats(path: str | Path, stats: Mapping[str, NormStats]) -> None:
    atomic_write_text(Path(path), json.dumps(stats_to_lerobot(stats), indent=4))


def load_lerobot_stats(path: str | Path, features: Mapping[str, Mapping[str, Any]] | None = None,
                       require: Iterable[str] = ()) -> dict[str, NormStats]:
    """Read meta/stats.json; with ``features`` the shapes and names come from info.json."""
    path = Path(path)
    if not path.exists():
        raise NormalizationError(f"{path}: stats file does not exist")
    raw = json.loads(path.read_text())
    out = {}
    for k, d in raw.items():
        if not isinstance(d, Mapping) or "mean" not in d:
            continue
        shape = None
        names = None
        if features is not None and k in features:
            ft = features[k]
            shape = (3, 1, 1) if ft.get("dtype") in ("video", "image") else tuple(ft["shape"])
            names = flatten_names(ft.get("names")) if ft.get("dtype") not in ("video", "image") else None
        st = NormStats.from_json(k, d, shape=shape)
        if names is not None and len(names) == math.prod(st.shape):
            st = NormStats(**{n: getattr(st, n) for n in STAT_NAMES}, count=st.count, names=tuple(names))
        out[k] = st
    missing = [k for k in require if k not in out]
    if missing:
        raise NormalizationError(f"{path}: no stats for feature(s) {missing}")
    return out
