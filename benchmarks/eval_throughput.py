"""Episodes per hour of the LIBERO harness: 1 and 2 workers, with and without camera rendering.

Zero-action policy on libero_spatial task 0 (every episode runs to max steps, the worst case).
Wall time includes env creation and resets, as in a real run with few episodes per worker.

    python benchmarks/eval_throughput.py --episodes 4 --max-steps 40
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="libero_spatial")
    ap.add_argument("--episodes", type=int, default=4, help="episodes per configuration (trials of task 0)")
    ap.add_argument("--max-steps", type=int, default=40)
    ap.add_argument("--render-size", type=int, default=256)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--hard-reset", action="store_true", help="rebuild the sim on every reset (upstream default)")
    args = ap.parse_args()

    from wamcore.eval.policies import ZeroPolicy
    from wamcore.eval.results import read_records
    from wamcore.eval.runner import run_eval
    from wamcore.eval.spec import EvalSpec, SuiteSpec

    rows = []
    for render in (False, True):
        for workers in (int(w) for w in args.workers.split(",")):
            spec = EvalSpec(suites=(SuiteSpec(name=args.suite, tasks=(0,), max_steps=args.max_steps),),
                            trials_per_task=args.episodes, render_cameras=render, render_size=args.render_size,
                            policy_image_size=min(224, args.render_size), hard_reset=args.hard_reset)
            with tempfile.TemporaryDirectory() as out:
                t0 = time.perf_counter()
                run_eval(ZeroPolicy(spec.actions_per_chunk), spec, out, workers=workers, progress=False)
                wall = time.perf_counter() - t0
                steps = sum(r["steps"] + spec.settle_steps for r in read_records(out))
            rows.append((workers, "on" if render else "off", args.episodes, wall, 3600 * args.episodes / wall, steps / wall))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\nsuite={args.suite} max_steps={args.max_steps} render={args.render_size}px "
          f"hard_reset={args.hard_reset} cpus={os.cpu_count()} load1={load:.1f}")
    print(f"{'workers':>7}  {'cameras':>7}  {'episodes':>8}  {'wall s':>7}  {'episodes/h':>10}  {'sim steps/s':>11}")
    for w, cam, n, wall, eph, sps in rows:
        print(f"{w:>7}  {cam:>7}  {n:>8}  {wall:>7.1f}  {eph:>10.0f}  {sps:>11.1f}")


if __name__ == "__main__":
    main()
