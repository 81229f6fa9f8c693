"""Can the layout a demonstration starts from be read from its first frames? A ridge classifier,
cross-validated by episode, on h_t (the frozen encoder's cached features) and on the raw pixels of
each camera: whether the target sits at its own slot or at another object's (``placement_slots.py``).

    .venv/bin/python benchmarks/layout_probe.py RUN SLOTS_JSON [--frames 1] [--folds 10] [--out probe.json]

RUN is a ``wamcore learn run`` folder (its ``dataset`` and ``feature_cache``). High accuracy says
the policy's inputs carry the layout; a policy that still heads to one layout from every frame
fails to use them, not to see them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ALPHAS = (1.0, 1e2, 1e4)


def cv_accuracy(x: np.ndarray, y: np.ndarray, groups: np.ndarray, alpha: float, folds: int, seed: int = 0) -> float:
    """Mean held-out accuracy of a ridge classifier (labels +-1, dual form), folds by episode."""
    x = (x - x.mean(0)) / (x.std(0) + 1e-6)
    eps = np.unique(groups)
    np.random.default_rng(seed).shuffle(eps)
    acc = []
    for k in range(folds):
        test = np.isin(groups, eps[k::folds])
        xt, yt = x[~test], np.where(y[~test], 1.0, -1.0)
        a = np.linalg.solve(xt @ xt.T + alpha * np.eye(len(xt)), yt)
        acc.append(float(((x[test] @ (xt.T @ a) > 0) == y[test]).mean()))
    return float(np.mean(acc))


def _features(run: Path, episodes: int, frames: int) -> np.ndarray:
    """Frames 0..frames-1 of every episode from RUN's feature cache, read through FeatureCache."""
    from safetensors import safe_open

    from wamcore.vision.cache import FeatureCache

    folders = [p for p in (run / "feature_cache").glob("*/*") if p.is_dir()]
    if len(folders) != 1:
        raise SystemExit(f"{run / 'feature_cache'}: expected one cached feature set, found {len(folders)}")
    shard = next(folders[0].glob("episode_*.safetensors"), None)
    if shard is None:
        raise SystemExit(f"{folders[0]}: no cached episode")
    with safe_open(str(shard), framework="pt") as f:
        dataset_id = (f.metadata() or {}).get("dataset_id", "")
    cache = FeatureCache(run / "feature_cache", dataset_id, folders[0].parent.name)
    out = []
    for ep in range(episodes):
        feats = cache.get(ep, list(range(frames)))
        if feats is None:
            raise SystemExit(f"{cache.folder}: episode {ep} lacks cached features for frames 0..{frames - 1}")
        out.append(feats.reshape(frames, -1).float().numpy())
    return np.concatenate(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("slots", type=Path, help="placement_slots.py's output for RUN's dataset")
    ap.add_argument("--frames", type=int, default=1, help="the first N frames of every episode")
    ap.add_argument("--folds", type=int, default=10)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)

    from wamcore.data.lerobot.reader import LeRobotDataset

    ds = LeRobotDataset(args.run / "dataset")
    slots = json.loads(args.slots.read_text())
    target = slots["target"]
    by_key = {r["key"]: r["slots"][target] != target for r in slots["rows"]}
    keys = [e["key"] for e in ds.episodes]
    if set(keys) - set(by_key):
        raise SystemExit(f"{args.slots}: no slots for episodes {sorted(set(keys) - set(by_key))[:5]}")
    y_ep = np.array([by_key[k] for k in keys])
    if y_ep.all() or not y_ep.any():
        raise SystemExit(f"{args.slots}: every episode has the same layout; nothing to tell apart")
    n = len(keys)
    y = np.repeat(y_ep, args.frames)
    groups = np.repeat(np.arange(n), args.frames)
    inputs = {"h_t (cached encoder features)": _features(args.run, n, args.frames)}
    for cam in ds.camera_keys:
        inputs[f"{cam} pixels"] = np.concatenate(
            [ds.image_frames(cam, ep, list(range(args.frames))).reshape(args.frames, -1) for ep in range(n)]
        ).astype(np.float32)
    rows = []
    print(f"{n} episodes, {int(y_ep.sum())} with {target} off its own slot; frames 0..{args.frames - 1}; "
          f"{args.folds}-fold cross-validation by episode")
    print("| input | dims | " + " | ".join(f"ridge alpha {a:g}" for a in ALPHAS) + " |")
    print("|---|---:|" + "---:|" * len(ALPHAS))
    for name, x in inputs.items():
        acc = {f"{a:g}": cv_accuracy(x, y, groups, a, args.folds) for a in ALPHAS}
        rows.append({"input": name, "dims": int(x.shape[1]), "accuracy": acc})
        print(f"| {name} | {x.shape[1]} | " + " | ".join(f"{v:.2f}" for v in acc.values()) + " |")
    # the control: the same classifier on h_t with the episodes' labels permuted should be near chance
    perm = np.random.default_rng(1).permutation(y_ep)
    x = inputs["h_t (cached encoder features)"]
    acc = {f"{a:g}": cv_accuracy(x, np.repeat(perm, args.frames), groups, a, args.folds) for a in ALPHAS}
    rows.append({"input": "h_t, labels permuted over episodes (control)", "dims": int(x.shape[1]), "accuracy": acc})
    print(f"| h_t, labels permuted over episodes (control) | {x.shape[1]} | "
          + " | ".join(f"{v:.2f}" for v in acc.values()) + " |")
    if args.out:
        tmp = args.out.with_suffix(args.out.suffix + ".tmp")
        tmp.write_text(json.dumps({"episodes": n, "off_own_slot": int(y_ep.sum()), "target": target,
                                   "frames": args.frames, "folds": args.folds, "rows": rows}, indent=1))
        tmp.replace(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
