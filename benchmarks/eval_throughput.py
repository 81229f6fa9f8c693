"""LIBERO harness throughput: cameras off, every-step and on-demand rendering; 1 and 2 workers;
a zero policy and a learned policy (the tiny preset, random weights: enough for timing).

One episode spec as the paper's (hard reset, 10 settle steps, 8 actions per chunk, 256 px,
224 px policy images), on one task with fewer steps. The configurations are measured
interleaved, round after round, so a change of machine load falls on all of them alike.
Rates are steady state: from the first ``predict`` (every worker has its environment built
and its first episode reset) to the last record; later resets are inside that window, as in a
long run. Wall time with start-up is reported too. The learned policy reads images, so it
has no cameras-off row. Each round draws the next trials of the task, so rounds add keys.

Every-step and on-demand runs of the same policy, worker count and round run the same keys and
must give the same records (success, steps, final-state digest): ``same_outcomes``, counted over
real pairs only (an on-demand episode against its every-step twin), with the number of distinct
keys and of successes among them. A policy that never succeeds (the random tiny one) can hide a
difference that only shows in when an episode ends, so an outcome check runs the scripted policy
(privileged state, succeeds) on ``--outcome-episodes`` trials of ``--outcome-suite`` to the
suite's step limit, both ways.

    python benchmarks/eval_throughput.py --episodes-per-worker 2 --max-steps 48 --rounds 1 --ratio-rounds 1 \
        --outcome-episodes 16
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

# 4 suites x 10 tasks x 50 trials; every episode to max steps is the worst case
PAPER_EPISODES = 2000


class _Timed:
    """A policy wrapper that notes when prediction starts and how long it takes."""

    def __init__(self, inner):
        self.inner = inner
        self.first_predict: float | None = None
        self.predict_s, self.calls, self.rows = 0.0, 0, 0

    def metadata(self):
        return self.inner.metadata()

    def reset(self, episode_ids):
        self.inner.reset(episode_ids)

    def predict(self, obs):
        t = time.time()
        if self.first_predict is None:
            self.first_predict = t
        out = self.inner.predict(obs)
        self.predict_s += time.time() - t
        self.calls += 1
        self.rows += obs.batch_size
        return out


def learned_policy(horizon: int):
    """The tiny preset with random weights behind the real runtime (normalisation, noise per episode)."""
    import numpy as np
    import torch

    from wamcore.data.normalize import Normalizer, NormStats
    from wamcore.policy.model import WorldActionPolicy
    from wamcore.policy.presets import tiny_policy_config
    from wamcore.policy.runtime import LearnedPolicy

    def stats(mean, std):
        mean, std = np.asarray(mean, np.float32), np.asarray(std, np.float32)
        lo, hi = mean - 2 * std, mean + 2 * std
        return NormStats(mean=mean, std=std, min=lo, max=hi, q01=lo, q10=lo, q50=mean, q90=hi, q99=hi, count=1)

    torch.manual_seed(0)
    cfg = tiny_policy_config("qwen35", action={"horizon": horizon})
    norm = Normalizer("mean_std", {"action": stats([0] * 6 + [-0.5], [0.3] * 6 + [0.8]),
                                   "observation.state": stats([0] * 8, [1] * 8)})
    return LearnedPolicy(WorldActionPolicy(cfg), norm, source="preset:tiny (random weights)")


def _episodes(cfg: dict, args) -> int:
    """Trials one measurement of ``cfg`` runs."""
    return cfg.get("episodes", args.episodes_per_worker * cfg["workers"])


def _spec(args, cameras: bool, workers: int = 1, cfg: dict | None = None, first: int = 0):
    """Trials ``first .. first + n - 1`` of task 0 (``run_eval`` skips the ones before ``first``)."""
    from wamcore.eval.spec import SuiteSpec, paper_spec

    cfg = cfg or {"workers": workers}
    suite, max_steps = cfg.get("suite", args.suite), cfg.get("max_steps", args.max_steps)
    return paper_spec().model_copy(update={
        "suites": (SuiteSpec(name=suite, tasks=(0,), max_steps=max_steps),),
        "trials_per_task": first + _episodes(cfg, args), "render_cameras": cameras, "render_size": args.render_size,
        "policy_image_size": min(224, args.render_size), "hard_reset": not args.soft_reset})


def _policy(name: str, horizon: int):
    from wamcore.eval.policies import ZeroPolicy, resolve_policy

    if name == "zero":
        return ZeroPolicy(horizon)
    if name == "scripted":
        return resolve_policy("scripted", horizon=horizon)
    return learned_policy(horizon)


def _measure(cfg: dict, args, round_index: int = 0) -> dict:
    from wamcore.eval.results import read_records
    from wamcore.eval.runner import run_eval

    first = round_index * _episodes(cfg, args)  # each round runs the next trials: new keys
    spec = _spec(args, cfg["cameras"] != "off", cfg["workers"], cfg, first)
    suite = spec.suites[0].name
    policy = _Timed(_policy(cfg["policy"], spec.actions_per_chunk))
    render = "every_step" if cfg["cameras"] == "every_step" else "on_demand"
    with tempfile.TemporaryDirectory() as out:
        t0 = time.time()
        run_eval(policy, spec, out, workers=cfg["workers"], progress=False, render=render,
                 skip_keys={(suite, 0, e) for e in range(first)})
        t_end = time.time()
        recs = read_records(out)
        last = os.stat(Path(out) / "results.jsonl").st_mtime
    errors = [r["error"] for r in recs if r["error"]]
    if errors:
        raise RuntimeError(f"{cfg}: episodes failed: {errors[:2]}")
    window = last - policy.first_predict
    n = len(recs)
    steps = sum(r["steps"] for r in recs)
    return {"wall_s": t_end - t0, "window_s": window, "episodes": n, "steps": steps,
            "window_sim_steps": steps + spec.settle_steps * (n - cfg["workers"]),  # the first resets precede it
            "predict_s": policy.predict_s, "predict_calls": policy.calls, "predict_rows": policy.rows,
            "outcomes": {f"{r['suite']}/{r['task']}/{r['episode']}": [r["success"], r["steps"], r["state_sha256"]]
                         for r in recs}}


def outcome_pairs(configs: list[dict], acc: dict[int, list[dict]]) -> list[dict]:
    """Every on-demand episode beside its every-step twin: the same configuration but the rendering,
    the same round (so the same key). A key run in one of the two only is not a pair."""
    out = []
    for i, cfg in enumerate(configs):
        if cfg["cameras"] != "on_demand":
            continue
        j = configs.index({**cfg, "cameras": "every_step"})
        for lazy, every in zip(acc[i], acc[j]):
            for key in sorted(set(lazy["outcomes"]) & set(every["outcomes"])):
                a, b = lazy["outcomes"][key], every["outcomes"][key]
                out.append({"config": json.dumps({k: v for k, v in cfg.items() if k != "cameras"}, sort_keys=True),
                            "policy": cfg["policy"], "key": key, "same": a == b, "success": bool(a[0] and b[0])})
    return out


def _hours(h: float) -> str:
    return f"{h:.1f} h" if h < 48 else f"{h / 24:.1f} days"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="libero_spatial")
    ap.add_argument("--episodes-per-worker", type=int, default=2,
                    help="episodes per worker, configuration and round (trials of task 0)")
    ap.add_argument("--max-steps", type=int, default=48)
    ap.add_argument("--render-size", type=int, default=256)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--rounds", type=int, default=1, help="rounds over every configuration")
    ap.add_argument("--ratio-rounds", type=int, default=1,
                    help="extra rounds of the headline pair only (learned policy, most workers)")
    ap.add_argument("--soft-reset", action="store_true", help="hard_reset=false (the paper spec rebuilds the sim)")
    ap.add_argument("--out", default="results/bench", help="folder for eval-throughput.json and .md")
    ap.add_argument("--torch-threads", type=int, default=1,
                    help="intra-op threads of the policy process; more contend with the simulator workers")
    ap.add_argument("--outcome-episodes", type=int, default=16,
                    help="trials of the scripted-policy outcome check (0: none), on the most workers")
    ap.add_argument("--outcome-suite", default="libero_object", help="suite of the outcome check (task 0)")
    ap.add_argument("--outcome-max-steps", type=int, default=None,
                    help="step limit of the outcome check (default: the paper spec's for the suite)")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.torch_threads)

    from wamcore.eval.spec import paper_spec
    from wamcore.io import atomic_write_text

    workers = [int(w) for w in args.workers.split(",")]
    # every-step and on-demand of the same policy and workers run back to back, alternating which goes first
    configs, order = [], []
    for p in ("zero", "learned"):
        if p == "zero":
            configs += [{"policy": p, "cameras": "off", "workers": w} for w in workers]
        for k, w in enumerate(workers):
            pair = [{"policy": p, "cameras": c, "workers": w} for c in ("every_step", "on_demand")]
            configs += pair if k % 2 == 0 else pair[::-1]
    w_max = max(workers)
    if args.outcome_episodes:
        limit = args.outcome_max_steps or next((s.max_steps for s in paper_spec().suites
                                                if s.name == args.outcome_suite), 280)
        configs += [{"policy": "scripted", "cameras": c, "workers": w_max, "suite": args.outcome_suite,
                     "max_steps": limit, "episodes": args.outcome_episodes} for c in ("every_step", "on_demand")]
    timed = [i for i, c in enumerate(configs) if c["policy"] != "scripted"]
    check = [i for i, c in enumerate(configs) if c["policy"] == "scripted"]
    head = [i for i, c in enumerate(configs) if c["policy"] == "learned" and c["workers"] == w_max]
    for rnd in range(args.rounds):
        order += timed if rnd % 2 == 0 else timed[::-1]
    for rnd in range(args.ratio_rounds):
        order += head[::-1] if (args.rounds + rnd) % 2 else head
    order += check  # once each, after the timed rounds
    acc = {i: [] for i in range(len(configs))}
    loads = [os.getloadavg()]
    raw_path = Path(args.out) / "eval-throughput.raw.json"
    raw_path.parent.mkdir(parents=True, exist_ok=True)
    for n_done, i in enumerate(order):
        m = _measure(configs[i], args, round_index=len(acc[i]))
        acc[i].append(m)
        loads.append(os.getloadavg())
        atomic_write_text(raw_path, json.dumps({"configs": configs, "acc": acc, "loads": loads}) + "\n")
        print(f"{n_done + 1}/{len(order)}: {configs[i]} window {m['window_s']:.1f} s, wall {m['wall_s']:.1f} s, "
              f"load {loads[-1][0]:.1f}", flush=True)

    rows = []
    for i, cfg in enumerate(configs):
        ms = acc[i]
        window, wall = sum(m["window_s"] for m in ms), sum(m["wall_s"] for m in ms)
        n = sum(m["episodes"] for m in ms)
        rows.append({**cfg, "suite": cfg.get("suite", args.suite), "render_size": args.render_size, "rounds": len(ms),
                     "episodes": n, "max_steps": cfg.get("max_steps", args.max_steps),
                     "successes": sum(v[0] for m in ms for v in m["outcomes"].values()),
                     "window_s": round(window, 2), "wall_s": round(wall, 2),
                     "episodes_per_hour": round(3600 * n / window, 1),
                     "episodes_per_hour_with_startup": round(3600 * n / wall, 1),
                     "sim_steps_per_s": round(sum(m["window_sim_steps"] for m in ms) / window, 2),
                     "predict_ms_per_call": round(1000 * sum(m["predict_s"] for m in ms) /
                                                  max(1, sum(m["predict_calls"] for m in ms)), 1),
                     "mean_batch": round(sum(m["predict_rows"] for m in ms) / max(1, sum(m["predict_calls"] for m in ms)), 2)})

    def row(policy, cameras, w):
        return next(r for r in rows if (r["policy"], r["cameras"], r["workers"]) == (policy, cameras, w))

    # real pairs only: each on-demand episode against its every-step twin (same policy, workers, round: same key)
    pairs = outcome_pairs(configs, acc)
    same = all(p["same"] for p in pairs)
    checked = len(pairs)
    distinct = len({p["key"] for p in pairs})
    successes = sum(p["success"] for p in pairs)
    by_policy = {name: {"pairs": sum(p["policy"] == name for p in pairs),
                        "distinct_keys": len({p["key"] for p in pairs if p["policy"] == name}),
                        "successes": sum(p["success"] for p in pairs if p["policy"] == name),
                        "differing": sorted({p["key"] for p in pairs if p["policy"] == name and not p["same"]})}
                 for name in dict.fromkeys(p["policy"] for p in pairs)}
    lazy, every = row("learned", "on_demand", w_max), row("learned", "every_step", w_max)
    ratio = lazy["episodes_per_hour"] / every["episodes_per_hour"]

    # the paper's protocol: 2,000 episodes, worst case every one to its suite's max steps
    paper = paper_spec()
    per_ep_steps = [s.max_steps for s in paper.suites for _ in range(10 * paper.trials_per_task)]
    protocol_steps = sum(per_ep_steps) + paper.settle_steps * PAPER_EPISODES
    bench_ep_steps = args.max_steps + paper.settle_steps
    protocol = {}
    for cameras in ("every_step", "on_demand"):
        r = row("learned", cameras, w_max)
        # scaled by steps: resets are amortised over fewer steps here, so this is an upper bound
        h = PAPER_EPISODES * (3600 / r["episodes_per_hour"]) * (protocol_steps / PAPER_EPISODES) / bench_ep_steps / 3600
        protocol[cameras] = {"hours_one_machine": round(h, 2),
                             "hours_with_shards": {str(k): round(h / k, 2) for k in (2, 4, 8, 16)}}

    result = {
        "benchmark": "eval_throughput",
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor(),
                    "torch_threads": torch.get_num_threads(), "mujoco_gl": "egl (software, no GPU)",
                    "shared": "measured while other jobs shared the CPUs; see load_average"},
        "load_average": {"start": loads[0], "end": loads[-1], "max_1min": max(l[0] for l in loads),
                         "mean_1min": round(sum(l[0] for l in loads) / len(loads), 2)},
        "args": vars(args),
        "spec": json.loads(_spec(args, True).to_json()),
        "ratio_on_demand_over_every_step": round(ratio, 2),
        "ratio_config": {"policy": "learned (tiny preset)", "workers": w_max, "render_size": args.render_size,
                         "measure": "episodes per hour, steady state"},
        "same_outcomes": bool(same),
        "same_outcomes_pairs": checked,
        "same_outcomes_distinct_keys": distinct,
        "same_outcomes_successes": successes,
        "same_outcomes_by_policy": by_policy,
        "protocol_2000_episodes": {"worst_case_sim_steps": protocol_steps, "policy": "tiny preset (harness cost)",
                                   "workers": w_max, **protocol},
        "rows": rows,
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "eval-throughput.json", json.dumps(result, indent=2) + "\n")

    ld = result["load_average"]
    md = [f"# LIBERO eval throughput ({args.suite} task 0, {args.max_steps} steps, {args.render_size} px, "
          f"hard_reset={not args.soft_reset})", "",
          f"{os.cpu_count()} CPUs, EGL software rendering, load average (1 min) {ld['start'][0]:.1f} at start, "
          f"mean {ld['mean_1min']:.1f}, max {ld['max_1min']:.1f}: the CPUs were shared, so absolute rates are "
          f"depressed; the configurations were measured interleaved over {args.rounds} round(s), every-step and on-demand back to back, plus {args.ratio_rounds} "
          "extra round(s) of the headline pair.", "",
          "| policy | cameras | workers | episodes | episodes/h | sim steps/s | predict ms/call | mean batch | "
          "episodes/h with start-up |",
          "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        md.append(f"| {r['policy']} | {r['cameras']} | {r['workers']} | {r['episodes']} | {r['episodes_per_hour']:.0f} | "
                  f"{r['sim_steps_per_s']:.1f} | {r['predict_ms_per_call']:.1f} | {r['mean_batch']:.2f} | "
                  f"{r['episodes_per_hour_with_startup']:.0f} |")
    if check:
        c = configs[check[0]]
        md += ["", f"The scripted rows are the outcome check ({c['suite']} task 0, {c['episodes']} trials, up to "
                   f"{c['max_steps']} steps), not part of the timing rounds."]
    per = "; ".join(f"{k}: {v['pairs']} pairs over {v['distinct_keys']} distinct keys, {v['successes']} successes"
                    for k, v in by_policy.items())
    md += ["", f"ratio on-demand / every-step (learned, {w_max} workers, episodes/h): **{ratio:.2f}**; "
               f"same outcomes (success, steps, final-state digest) on-demand against every-step: **{same}** "
               f"on {checked} episode pairs, {distinct} distinct keys, {successes} successes ({per})", "",
           f"Paper protocol, 2,000 episodes, worst case ({protocol_steps:,} simulator steps, every episode to its "
           f"max steps), {w_max} workers, tiny policy: every-step "
           f"{_hours(protocol['every_step']['hours_one_machine'])}, on-demand "
           f"{_hours(protocol['on_demand']['hours_one_machine'])} on this machine; with `--shard K/N` on N such "
           "machines: " + ", ".join(f"N={k}: {_hours(v)}" for k, v in protocol['on_demand']['hours_with_shards'].items()),
           ""]
    atomic_write_text(out / "eval-throughput.md", "\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
