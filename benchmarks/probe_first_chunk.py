"""Does the policy's chunk at frame K of each recorded demonstration head where that
demonstration went? Open loop on the recording's own frames, per layout (where the target sat,
from ``benchmarks/placement_slots.py``): the mean recorded and predicted x-y displacement over
the chunk, their cosine, and how often the prediction is nearer its own layout's mean recorded
displacement than any other layout's.

    .venv/bin/python benchmarks/probe_first_chunk.py CHECKPOINT DATASET SLOTS_JSON [--frames 0 10 20]
        [--out probe.json]

A policy that tells the layouts apart on its training frames scores near 1 on every layout; one
that does not heads to one layout's spot from all of them.

With ``--scenes``, the same question on evaluation scenes the policy never saw: each suite's
official init states, reset and settled exactly as ``wamcore eval`` does, and the first chunk
compared with the recorded layout means. libero_object's scenes put the target at its own slot,
libero_object_swap's at the slot its init state 0 gives it (``swap_state0_slots``).

    .venv/bin/python benchmarks/probe_first_chunk.py CHECKPOINT DATASET SLOTS_JSON --scenes 10 \
        [--spec EVAL_SPEC_JSON]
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
        out[m] = {"n": int(s.sum()), "recorded_mean_xy": means[m].round(3).tolist(),
                  "predicted_mean_xy": pred[s].mean(0).round(3).tolist(), "cosine": round(float(cos.mean()), 3),
                  "nearer_own_layout": _nearer(pred[s], means, m)}
    return out


def _nearer(pred: np.ndarray, means: dict[str, np.ndarray], expected: str) -> float:
    """Share of the rows of ``pred`` nearer ``means[expected]`` than every other layout's mean."""
    own = np.linalg.norm(pred - means[expected], axis=1)
    other = np.min([np.linalg.norm(pred - m, axis=1) for k, m in means.items() if k != expected], axis=0)
    return round(float((own < other).mean()), 3)


def scene_agreement(pred: np.ndarray, means: dict[str, np.ndarray], expected: str) -> dict:
    """``pred``: (N, 2) first-chunk x-y displacement on N scenes whose layout is ``expected``;
    ``means``: each layout's mean recorded displacement. How often the prediction is nearer the
    expected layout's mean than any other's."""
    pred = np.asarray(pred, float)
    if expected not in means or len(means) < 2:
        raise ValueError(f"layout {expected!r}: not among {sorted(means)} (needs two or more)")
    return {"n": len(pred), "expected": expected, "predicted_mean_xy": pred.mean(0).round(3).tolist(),
            "nearer_expected_layout": _nearer(pred, means, expected)}


def probe_scenes(policy, spec_path: str | None, trials: int, means: dict, target: str, slots: dict) -> dict:
    """First chunk on the first ``trials`` official init states of each suite in the eval spec."""
    from wamcore.eval.libero_env import LiberoTaskEnv, policy_images, state_vector
    from wamcore.eval.spec import learn_spec, load_spec
    from wamcore.protocol import ObservationBatch

    spec = load_spec(spec_path) if spec_path else learn_spec()
    horizon = policy.config.action.horizon
    out = {}
    for suite in spec.suites:
        slot = slots["swap_state0_slots"][target] if "swap" in suite.name else target
        for task in suite.tasks:
            env = LiberoTaskEnv(spec, suite.name, task)
            pred = []
            try:
                for trial in range(min(trials, len(env.init_states))):
                    obs = env.reset(trial)
                    (images, _), state = policy_images(obs, spec), state_vector(obs)
                    batch = ObservationBatch(instructions=[env.instruction],
                                             images={v: im[None] for v, im in images.items()},
                                             state=state[None], episode_ids=[f"{suite.name}/{trial}"],
                                             steps=np.array([0]))
                    policy.reset([f"{suite.name}/{trial}"])
                    pred.append(policy.predict(batch)[0, :horizon, :2].sum(0))
            finally:
                env.close()
            out[f"{suite.name}/{task}"] = scene_agreement(np.array(pred), means, f"{target} at {slot}")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("dataset")
    ap.add_argument("slots", help="the JSON of benchmarks/placement_slots.py for this dataset")
    ap.add_argument("--frames", type=int, nargs="+", default=[0, 10, 20])
    ap.add_argument("--scenes", type=int, default=0, metavar="N",
                    help="also probe the first N official init states of each suite of the eval spec")
    ap.add_argument("--spec", help="eval spec JSON for --scenes (default: the learn preset)")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    if args.scenes and 0 not in args.frames:
        args.frames = [0, *args.frames]  # scenes are compared with the recorded frame-0 means

    from wamcore.data.lerobot.reader import LeRobotDataset
    from wamcore.export.loader import load_policy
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
            images = {v: ds.video_frames(cam, ep, [k]) for v, cam in views.items()}  # image or video cameras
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
    report = {"checkpoint": args.checkpoint, "dataset": args.dataset, "frames": table}
    if args.scenes:
        first = table[0]
        means = {m: np.array(r["recorded_mean_xy"]) for m, r in first.items()}
        report["scenes"] = probe_scenes(policy, args.spec, args.scenes, means, target, slots)
        print("| scenes | expected layout | n | predicted x-y | nearer expected layout |")
        print("|---|---|---:|---|---:|")
        for name, r in report["scenes"].items():
            print(f"| {name} | {r['expected']} | {r['n']} | {r['predicted_mean_xy']} | {r['nearer_expected_layout']} |")
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
