"""The harness in the real LIBERO simulator (EGL offscreen): short episodes, shared setup."""

import json
import subprocess
import sys
import time

import av
import numpy as np
import pytest

from libero_eval_helpers import FaultyPolicy, RecordingTeleportPolicy
from wamcore.cli.main import main
from wamcore.eval.results import read_records
from wamcore.eval.runner import run_eval
from wamcore.eval.spec import EvalSpec, SuiteSpec
from wamcore.eval.policies import ZeroPolicy
from wamcore.serve import PolicyServer


def _fast_spec(trials, max_steps, render=False, chunk=8, task=0):
    return EvalSpec(suites=(SuiteSpec(name="libero_object", tasks=(task,), max_steps=max_steps),),
                    trials_per_task=trials, render_cameras=render, render_size=64, policy_image_size=64,
                    actions_per_chunk=chunk, hard_reset=False)


def _keys(folder):
    return sorted((r["suite"], r["task"], r["episode"]) for r in read_records(folder))


def test_zero_policy_scores_zero_on_smoke_preset(tmp_path, capsys):
    out = tmp_path / "zero"
    assert main(["eval", "--policy", "zero", "--preset", "smoke", "--out", str(out), "--workers", "2", "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pooled"] == {"episodes": 2, "successes": 0, "errors": 0, "success_rate": 0.0}
    assert summary["complete"] is True
    recs = read_records(out)
    assert sorted((r["task"], r["episode"], r["steps"], r["seed"]) for r in recs) == [(0, 0, 16, 7), (1, 0, 16, 7)]
    assert "| libero_object | 0.00 | 0 | 2 | 0 |" in (out / "summary.md").read_text()
    assert json.loads((out / "eval_spec.json").read_text())["render_size"] == 128
    capsys.readouterr()
    assert main(["summarize", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["pooled"]["episodes"] == 2


def test_teleported_goal_is_a_success_at_the_right_step(tmp_path):
    policy = RecordingTeleportPolicy(at_step=4, horizon=4)
    summary = run_eval(policy, _fast_spec(trials=1, max_steps=30, chunk=4), tmp_path, progress=False)
    (rec,) = read_records(tmp_path)
    assert rec["success"] is True and rec["error"] is None
    assert rec["steps"] == 5  # teleported before the 5th policy step; the goal predicate holds after it
    assert summary["pooled"]["success_rate"] == 1.0
    assert policy.resets == [["libero_object/0/0"]]
    b0, b1 = policy.batches
    assert b0.steps.tolist() == [0] and b1.steps.tolist() == [4]
    assert b0.privileged == [{"object": "alphabet_soup_1", "container": "basket_1", "teleported": False}]
    assert b1.privileged[0]["teleported"] is True
    assert b0.extra == {"suite": ["libero_object"], "task": [0], "episode": [0]}  # what its metadata declares
    assert b0.instructions == ["pick up the alphabet soup and place it in the basket"]
    assert b0.images == {} and b0.state.shape == (1, 8) and b0.state.dtype == np.float32


def test_bad_actions_and_worker_crash_are_recorded_and_run_continues(tmp_path):
    run_eval(FaultyPolicy(), _fast_spec(trials=4, max_steps=8), tmp_path, progress=False)
    recs = {r["episode"]: r for r in read_records(tmp_path)}
    assert sorted(recs) == [0, 1, 2, 3]
    assert "shape (1, 8, 6); expected (1, H>=1, 7)" in recs[0]["error"]
    assert recs[1]["error"] == "worker process died (exit code 17) on 2 attempts" and recs[1]["attempts"] == 2
    assert "non-finite" in recs[2]["error"]
    assert recs[3]["error"] is None and recs[3]["steps"] == 8 and recs[3]["success"] is False
    assert not any(r["success"] for r in recs.values())


@pytest.fixture(scope="module")
def resumed_run(tmp_path_factory, subprocess_env):
    """A run killed after its first episode, then rerun to completion (also the single-run reference)."""
    root = tmp_path_factory.mktemp("resume")
    spec_file = root / "spec.json"
    spec_file.write_text(_fast_spec(trials=4, max_steps=60).to_json())
    out = root / "out"
    cmd = [sys.executable, "-m", "wamcore.cli.main", "eval", "--policy", "zero", "--spec", str(spec_file),
           "--out", str(out), "--no-progress"]
    proc = subprocess.Popen(cmd, env=subprocess_env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    results = out / "results.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if results.exists() and results.read_text().count("\n") >= 1:
            proc.kill()
            break
        time.sleep(0.02)
    proc.wait(timeout=30)
    first = results.read_text()
    rerun = subprocess.run(cmd, env=subprocess_env, capture_output=True, text=True, timeout=240)
    return {"root": root, "out": out, "spec_file": spec_file, "first": first, "rerun": rerun, "cmd": cmd}


def test_killed_run_resumes_without_repeating(resumed_run):
    first, out = resumed_run["first"], resumed_run["out"]
    n_first = first.count("\n")
    assert 1 <= n_first < 4, "the kill should land before the run finished"
    assert resumed_run["rerun"].returncode == 0, resumed_run["rerun"].stderr
    final = (out / "results.jsonl").read_text()
    assert final.startswith(first)  # finished episodes are kept as written, not redone
    assert _keys(out) == [("libero_object", 0, e) for e in range(4)]  # complete and unique


def test_rerun_with_other_spec_is_refused(resumed_run, subprocess_env, tmp_path):
    other = tmp_path / "other.json"
    other.write_text(_fast_spec(trials=4, max_steps=50).to_json())
    cmd = [a if a != str(resumed_run["spec_file"]) else str(other) for a in resumed_run["cmd"]]
    res = subprocess.run(cmd, env=subprocess_env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "differing fields: ['suites[0].max_steps']" in res.stderr


def test_two_shards_merge_to_the_single_run(resumed_run, subprocess_env, capsys):
    out = resumed_run["root"] / "sharded"
    base = [a for a in resumed_run["cmd"] if a != str(resumed_run["out"])]
    base[base.index("--out")] = "--out"
    procs = [subprocess.Popen(base[:base.index("--out") + 1] + [str(out)] + base[base.index("--out") + 1:] +
                              ["--shard", f"{k}/2"], env=subprocess_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for k in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=240)
        assert p.returncode == 0, err.decode()
    shard_files = sorted(f.name for f in out.glob("results*.jsonl"))
    assert shard_files == ["results.shard-0-of-2.jsonl", "results.shard-1-of-2.jsonl"]
    assert _keys(out) == _keys(resumed_run["out"])
    capsys.readouterr()
    assert main(["compare", str(resumed_run["out"]), str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["pooled"]["episodes"] == 4 and res["pooled"]["p_value"] == 1.0


def test_remote_policy_with_video(tmp_path):
    server = PolicyServer(ZeroPolicy(horizon=8), port=0).start()
    try:
        spec_file = tmp_path / "spec.json"
        spec_file.write_text(_fast_spec(trials=1, max_steps=8, render=True).to_json())
        out = tmp_path / "out"
        assert main(["eval", "--policy-url", server.url, "--spec", str(spec_file), "--out", str(out), "--video",
                     "--no-progress"]) == 0
    finally:
        server.stop()
    (rec,) = read_records(out)
    assert rec["error"] is None and rec["steps"] == 8 and rec["success"] is False
    with av.open(str(out / "videos" / "libero_object_task00_ep000.mp4")) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == 9 and frames[0].shape == (64, 128, 3)  # first obs + 8 steps; main | wrist
    saved = json.loads((out / "policy.json").read_text())
    assert {k: v for k, v in saved.items() if k != "server"} == {"policy": "remote", "url": server.url, "name": "zero"}
    assert saved["server"]["name"] == "zero" and saved["server"]["wamcore/server"]["protocol"] == "openpi"


@pytest.mark.parametrize("suite,task,expected", [
    ("libero_nope", 0, "unknown LIBERO suite 'libero_nope'; valid suites: ['libero_spatial', 'libero_object'"),
    ("libero_object", "pick_up_the_moon", "unknown task 'pick_up_the_moon'; valid tasks: ['pick_up_the_alphabet_soup"),
    ("libero_goal", 10, "task index 10 out of range 0..9"),
])
def test_unknown_suite_or_task_lists_valid_names(tmp_path, capsys, suite, task, expected):
    spec = EvalSpec(suites=(SuiteSpec(name=suite, tasks=(task,), max_steps=5),), trials_per_task=1)
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(spec.to_json())
    assert main(["eval", "--policy", "zero", "--spec", str(spec_file), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    assert expected in capsys.readouterr().err


def test_policy_reference_errors(tmp_path, capsys):
    assert main(["eval", "--policy", "no_such_module_xyz:make", "--preset", "smoke", "--out", str(tmp_path)]) == 2
    assert "cannot import module 'no_such_module_xyz'" in capsys.readouterr().err
    assert main(["eval", "--policy", "zeros", "--preset", "smoke", "--out", str(tmp_path)]) == 2
    assert "expected 'zero', 'scripted', 'replay:DATASET[:nearest|first]', 'module:factory'" in capsys.readouterr().err
    assert main(["eval", "--policy-url", "ws://127.0.0.1:9", "--preset", "smoke", "--out", str(tmp_path)]) == 2
    assert "cannot connect to policy server ws://127.0.0.1:9" in capsys.readouterr().err
