"""Stage-1 levers: which loss scaling and teacher input make the latent action carry the future.

Trains stage 1 of the ``wamcore learn`` recipe (the ``cpu`` preset) once per lever, on one
recorded dataset with the same seed, steps and held-out episodes, and prints the health
report of each (wamcore.world.health) as one table row. Each lever is a set of
``policy.world`` fields on top of the recipe's config:

    python benchmarks/stage1_levers.py --dataset runs/learn/dataset --out runs/stage1_levers \\
        --steps 400 --levers old,scaled,difference,difference_free_bits

``--json-out`` writes the rows (with every lever's fields) as JSON. Runs resume: a lever whose
folder holds a finished run is only re-reported.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

#: lever name -> policy.world fields (on top of the cpu preset's)
LEVERS = {
    # what the recipe trained before the fix: raw Delta s, pair teacher, no free bits
    "old": {"state_delta_scale": "none", "teacher_input": "pair", "beta_kl": 1e-3, "kl_free_bits": 0.0},
    "scaled": {"state_delta_scale": "train_std", "teacher_input": "pair", "beta_kl": 1e-3, "kl_free_bits": 0.0},
    "scaled_free_bits": {"state_delta_scale": "train_std", "teacher_input": "pair", "beta_kl": 1e-3,
                         "kl_free_bits": 0.5},
    "difference": {"state_delta_scale": "train_std", "teacher_input": "pair_and_difference", "beta_kl": 1e-3,
                   "kl_free_bits": 0.0},
    "difference_free_bits": {"state_delta_scale": "train_std", "teacher_input": "pair_and_difference",
                             "beta_kl": 1e-3, "kl_free_bits": 0.5},
    "difference_old_state": {"state_delta_scale": "none", "teacher_input": "pair_and_difference",
                             "beta_kl": 1e-3, "kl_free_bits": 0.0},
    "joint_teacher": {"state_delta_scale": "train_std", "teacher_input": "pair", "teacher_joint_attention": True,
                      "beta_kl": 1e-3, "kl_free_bits": 0.0},
}


def _row(name: str, r: dict, seconds: float) -> dict:
    q, p = r["ratios"], r.get("probe_r2", {})
    return {"lever": name, "active_dims": r["active_dims"], "kl_total": round(r["kl_total"], 3),
            "true_over_shuffled": round(q["true_over_shuffled"], 3), "true_over_copy": round(q["true_over_copy"], 3),
            "changed_true_over_shuffled": round(q["changed_true_over_shuffled"], 3),
            "changed_true_over_copy": round(q["changed_true_over_copy"], 3),
            "probe_translation": round(p.get("translation", float("nan")), 3),
            "probe_rotation": round(p.get("rotation", float("nan")), 3),
            "probe_gripper": round(p.get("gripper", float("nan")), 3),
            "state_ratio": round(r.get("state_error", {}).get("ratio", float("nan")), 3),
            "train_s": round(seconds, 1), "world": LEVERS[name]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--val-episodes", type=int, default=2)
    ap.add_argument("--levers", default=",".join(LEVERS))
    ap.add_argument("--json-out", default=None)
    args = ap.parse_args()

    from wamcore.train.config import RunConfig
    from wamcore.train.loop import train
    from wamcore.learn.recipe import RecipeSize, run_config
    from wamcore.train.stages import Stage1Runner

    out = Path(args.out)
    size = RecipeSize(stage1_steps=args.steps, stage1_batch=args.batch, val_episodes=args.val_episodes,
                      checkpoint_every=args.steps, warmup_steps=min(200, args.steps // 4))
    rows = []
    for name in args.levers.split(","):
        if name not in LEVERS:
            raise SystemExit(f"--levers: unknown {name!r}; choose from {sorted(LEVERS)}")
        base = run_config(out / name, size).model_dump(mode="json")
        base["data"]["dataset"] = str(Path(args.dataset).resolve())
        base["data"]["feature_cache"] = str(out / "feature_cache")  # shared: the same frozen encoder
        base["data"]["frame_cache"] = str(out / "frame_cache")
        base["policy"]["world"].update(LEVERS[name])
        base["stage1"]["health"] = {"allow_collapsed_latent": True}
        base["stage1"]["output_dir"] = str(out / name / "stage1")
        base.pop("stage2")
        run = RunConfig.model_validate(base)
        t = time.perf_counter()
        train(run, Stage1Runner(), progress=False)
        seconds = time.perf_counter() - t
        report = json.loads((out / name / "stage1" / "stage1_health.json").read_text())
        rows.append(_row(name, report, seconds))
        print(json.dumps(rows[-1]), flush=True)
    cols = ["lever", "active_dims", "kl_total", "true_over_shuffled", "true_over_copy", "changed_true_over_shuffled",
            "changed_true_over_copy", "probe_translation", "probe_rotation", "probe_gripper", "state_ratio", "train_s"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(str(r[c]) for c in cols) + " |")
    import os

    print(f"load average {os.getloadavg()[0]:.2f} (1 min) on {os.cpu_count()} cores")
    if args.json_out:
        from wamcore.io import atomic_write_json

        atomic_write_json(args.json_out, {"steps": args.steps, "batch": args.batch, "dataset": args.dataset,
                                          "rows": rows})


if __name__ == "__main__":
    main()
