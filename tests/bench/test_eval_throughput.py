"""benchmarks/eval_throughput.py's outcome check: real pairs only (an on-demand episode against
its every-step twin of the same round), counted with their distinct keys and successes, and
each round running new keys."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import SimpleNamespace

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "eval_throughput.py"


def _bench():
    spec = importlib.util.spec_from_file_location("eval_throughput", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(keys, success=(), differ=()):
    return {"outcomes": {k: [k in success, 40, "d" + ("x" if k in differ else "")] for k in keys}}


def test_outcome_pairs_are_real_pairs_with_their_keys_and_successes():
    bench = _bench()
    configs = [{"policy": "zero", "cameras": "off", "workers": 2},
               {"policy": "learned", "cameras": "every_step", "workers": 2},
               {"policy": "learned", "cameras": "on_demand", "workers": 2},
               {"policy": "scripted", "cameras": "every_step", "workers": 2, "episodes": 3},
               {"policy": "scripted", "cameras": "on_demand", "workers": 2, "episodes": 3}]
    r0, r1 = ["s/0/0", "s/0/1"], ["s/0/2", "s/0/3"]
    acc = {0: [_run(r0), _run(r1)],  # cameras off: no twin, no pair
           1: [_run(r0), _run(r1)], 2: [_run(r0), _run(r1), _run(["s/0/4"])],  # a third on-demand round: unpaired
           3: [_run(["o/0/0", "o/0/1", "o/0/2"], success={"o/0/0", "o/0/1"})],
           4: [_run(["o/0/0", "o/0/1", "o/0/2"], success={"o/0/0", "o/0/1"}, differ={"o/0/2"})]}
    pairs = bench.outcome_pairs(configs, acc)
    assert sorted((p["policy"], p["key"]) for p in pairs) == [
        ("learned", k) for k in r0 + r1] + [("scripted", k) for k in ("o/0/0", "o/0/1", "o/0/2")]
    assert sum(p["success"] for p in pairs) == 2
    assert [p["key"] for p in pairs if not p["same"]] == ["o/0/2"]  # a difference shows
    # the old count compared the reference run with itself: 2 rounds x 2 runs x 2 keys = 8 "pairs" for 4 keys


def test_each_round_runs_the_next_trials():
    bench = _bench()
    args = SimpleNamespace(suite="libero_spatial", max_steps=48, episodes_per_worker=2, render_size=128,
                           soft_reset=False)
    cfg = {"policy": "learned", "cameras": "on_demand", "workers": 2}
    spec = bench._spec(args, True, 2, cfg, first=1 * bench._episodes(cfg, args))  # round 1
    assert spec.trials_per_task == 8 and spec.suites[0].max_steps == 48  # run_eval skips trials 0..3
    check = {"policy": "scripted", "cameras": "on_demand", "workers": 2, "suite": "libero_object", "max_steps": 280,
             "episodes": 16}
    spec = bench._spec(args, True, 2, check)
    assert spec.trials_per_task == 16 and (spec.suites[0].name, spec.suites[0].max_steps) == ("libero_object", 280)
