"""Does the policy's chunk at frame K of each recorded demonstration head where that
demonstration went? Open loop on the recording's own frames, per layout (where the target sat,
from ``benchmarks/placement_slots.py``): the mean recorded and predicted x-y displacement over
the chunk, their cosine, and how often the prediction is nearer its own layout's mean recorded
displacement than any other layout's.

    .venv/bin/python benchmarks/probe_first_chunk.py CHECKPOINT DATASET SLOTS_JSON [--frames 0 10 20]
        [--out probe.json]

A policy that tells the layouts apart on its training frames scores near 1 on every layout; one
that does not heads to one layout's spot from all of them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

import numpy as np


def layout_agreement(pred: np.ndarray, true: np.ndarray, layout: Sequence[str]) -> dict[str, dict]:
    """``pred``, ``true``: (N, 2) predicted and recorded x-y displacement of each demonstration's
    chunk; ``layout``: each demonstration's layout name. Needs at least two layouts."""
    pred, true, layout = np.asarray(pred, float), np.asarray(true, float), np.asarray(layout)
    names = sorted(set(layout.tolist()))
    if len(names) < 2:
        raise ValueError(f"layouts {names}: the probe compares at least two")
    means = {m: true[layout == m].mean(0) for m in names}
    out = {}
    for m in names:
        s = layout == m
        cos = (pred[s] * true[s]).sum(1) / (np.linalg.norm(pred[s], axis=1) * np.linalg.norm(true[s], axis=1) + 1e-9)
        own = np.linalg.norm(pred[s] - means[m], axis=1)
        other = np.min([np.linalg.norm(pred[s] - means[o], axis=1) for o in names if o != m], axis=0)
        out[m] = {"n": int(s.sum()), "recorded_mean_xy": means[m].round(3).tolist(),
                  "predicted_mean_xy": pred[s].mean(0).round(3).tolist(), "cosine": round(float(cos.mean()), 3),
                  "nearer_own_layout": round(float((own < other).mean()), 3)}
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("dataset")
    ap.add_argument("slots", help="the JSON of benchmarks/placement_slots.py for this dataset")
    ap.add_argument("--frames", type=int, nargs="+", default=[0, 10, 20])
    ap.add_argument("--out")
    args = ap.parse_args(argv)

    from wamcore.data.lerobot.reader import LeRobotDataset
    from wamcore.policy.runtime import load_policy
    from wamcore.protocol import ObservationBatch

    slots = json.loads(Path(args.slots).read_text())
    target = slots["target"]
    ds = LeRobotDataset(args.dataset)
    by_key = {r["key"]: r for r in slots["rows"]}
    keys = [ds.episodes[ep]["key"] for ep in range(ds.num_episodes)]
    unknown = [k for k in keys if k not in by_key]
    if unknown:
        raise SystemExit(f"{args.slots}: no row for the episode(s) {unknown[:3]} of {args.dataset}")
    policy = load_policy(args.checkpoint)
    views = {"main": "observation.images.image", "wrist": "observation.images.wrist_image"}
    missing = [key for key in views.values() if key not in ds.camera_keys]
    if missing:
        raise SystemExit(f"{args.dataset}: no camera {missing[0]}")
    state, action = ds.column("observation.state"), ds.column("action")
    horizon = policy.config.action.horizon
    table = {}
    for k in args.frames:
        pred, true, layout = [], [], []
        for ep, key in enumerate(keys):
            row = by_key[key]
            lo, hi = ds.episode_range(ep)
            i = lo + k
            if i + horizon > hi:
                continue
            images = {v: ds.video_frames(key, ep, [k]) for v, key in views.items()}  # image or video cameras
            obs = ObservationBatch(instructions=[ds.episode_task(ep)], images=images, state=state[i:i + 1],
                                   episode_ids=[f"demo{ep}"], steps=np.array([k]))
            policy.reset([f"demo{ep}"])
            pred.append(policy.predict(obs)[0, :, :2].sum(0))
            true.append(action[i:i + horizon, :2].sum(0))
            layout.append(f"{target} at {row['slots'][target]}")
        table[k] = layout_agreement(np.array(pred), np.array(true), layout)
    print("| frame | layout | n | recorded x-y | predicted x-y | cosine | nearer own layout |")
    print("|---:|---|---:|---|---|---:|---:|")
    for k, rows in table.items():
        for m, r in rows.items():
            print(f"| {k} | {m} | {r['n']} | {r['recorded_mean_xy']} | {r['predicted_mean_xy']} | {r['cosine']} | "
                  f"{r['nearer_own_layout']} |")
    if args.out:
        Path(args.out).write_text(json.dumps({"checkpoint": args.checkpoint, "dataset": args.dataset,
                                              "frames": table}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
