"""How far noise-injected demonstrations leave the clean ones' paths (recovery data).

For each episode of NOISY whose placement (the recorder's per-episode metadata) is also in
CLEAN, every frame's end-effector position is compared with the nearest end-effector position
of the clean episode: the distance says how far off the path a clean demonstrator ever goes
that the noisy demonstration shows a correction from. Reported over all frames and over the
carry (gripper command closed). Prints a table; ``--out`` writes the numbers as JSON.

    python benchmarks/recovery_spread.py NOISY_DATASET CLEAN_DATASET --out spread.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def episodes(root: Path) -> dict[str, dict]:
    """placement -> {"eef": (T, 3), "grip": (T,), "key": str} from a recorded dataset."""
    from wamcore.data.lerobot import LeRobotDataset
    from wamcore.eval.placements import recorded_placements

    ds = LeRobotDataset(root, check_videos=False)
    state, action = ds.column("observation.state"), ds.column("action")
    out = {}
    for ep, row in enumerate(recorded_placements(ds)):
        a, b = ds.episode_range(ep)
        out[json.dumps(row["placement"], sort_keys=True)] = {"eef": state[a:b, :3], "grip": action[a:b, 6],
                                                              "key": row["key"]}
    return out


def spread(noisy: dict, clean: dict) -> np.ndarray:
    d = np.linalg.norm(noisy["eef"][:, None, :] - clean["eef"][None, :, :], axis=-1)
    return d.min(axis=1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("noisy", type=Path)
    ap.add_argument("clean", type=Path)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    noisy, clean = episodes(args.noisy), episodes(args.clean)
    shared = [p for p in noisy if p in clean]
    if not shared:
        raise SystemExit(f"{args.noisy} and {args.clean}: no placement in common")
    rows, all_d, carry_d = [], [], []
    for p in shared:
        d = spread(noisy[p], clean[p])
        carry = noisy[p]["grip"] > 0
        all_d.append(d)
        carry_d.append(d[carry])
        rows.append({"key": noisy[p]["key"], "frames": int(len(d)), "clean_frames": int(len(clean[p]["eef"])),
                     "median_mm": round(1000 * float(np.median(d)), 2), "max_mm": round(1000 * float(d.max()), 2),
                     "carry_max_mm": round(1000 * float(d[carry].max()), 2) if carry.any() else None})
    a, c = np.concatenate(all_d), np.concatenate(carry_d)

    def q(x):
        return {k: round(1000 * float(np.quantile(x, v)), 2) for k, v in
                (("median_mm", 0.5), ("p90_mm", 0.9), ("p99_mm", 0.99), ("max_mm", 1.0))}

    report = {"noisy": str(args.noisy), "clean": str(args.clean), "episodes": len(shared),
              "noisy_frames_mean": round(float(np.mean([r["frames"] for r in rows])), 1),
              "clean_frames_mean": round(float(np.mean([r["clean_frames"] for r in rows])), 1),
              "all_frames": q(a), "carry_frames": q(c), "per_episode": rows}
    print(f"{len(shared)} episodes in common; frames per episode {report['noisy_frames_mean']} noisy, "
          f"{report['clean_frames_mean']} clean")
    print("| frames | median | p90 | p99 | max |")
    print("|---|---:|---:|---:|---:|")
    for name in ("all_frames", "carry_frames"):
        r = report[name]
        print(f"| {name.replace('_frames', '')} | {r['median_mm']} mm | {r['p90_mm']} mm | {r['p99_mm']} mm | {r['max_mm']} mm |")
    if args.out is not None:
        from wamcore.io import atomic_write_json

        atomic_write_json(args.out, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
