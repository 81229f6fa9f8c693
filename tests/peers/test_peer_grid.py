"""benchmarks/peers/grid.py without the peer environment or the simulator (these run in CI): the
grid's cells and their lerobot-train arguments, the val-only refusal, resume, the sweep's handling
of a failing cell (a real subprocess stands in for train.py), the chosen cell and the atomic log."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest
from peer_scripts import load_script




grid = load_script("grid")

# Stands in for train.py: logs that it ran, then fails like train.py does when lerobot-train fails,
# or writes the train_peer.json the sweep reads.
FAKE_TRAIN = """
import json, pathlib, sys
out, mode, calls = pathlib.Path(sys.argv[1]), sys.argv[2], pathlib.Path(sys.argv[3])
with open(calls, "a") as f:
    f.write(out.name + "\\n")
print("[peers] calibrating: 30 steps", flush=True)
if mode == "fail":
    print("train.py: error: lerobot-train exited with 1; its last lines (all of them in train.log):", file=sys.stderr)
    print("ValueError: The chunk size is the upper bound for the number of action steps", file=sys.stderr)
    sys.exit(2)
out.mkdir(parents=True)
(out / "train_peer.json").write_text(json.dumps({"steps": 5, "samples_seen": 40, "epochs": 2.5, "wall_s": 1.5,
                                                 "checkpoint": str(out / "lerobot")}))
"""


@pytest.fixture
def env(tmp_path):
    """A dataset folder (only its meta/info.json is looked at), two val specs and a 2 x 2 ACT grid."""
    ds = tmp_path / "ds"
    (ds / "meta").mkdir(parents=True)
    (ds / "meta" / "info.json").write_text("{}")
    specs = []
    for split in ("val_a", "val_b"):
        p = tmp_path / f"{split}.json"
        p.write_text(json.dumps({"split": split, "trials_per_task": 10}))
        specs.append(p)
    g = tmp_path / "grid.json"
    g.write_text(json.dumps({"axes": {"lr": [1e-4, 3e-5], "kl_weight": [10, 1]}}))
    return {"tmp": tmp_path, "ds": ds, "specs": specs, "grid": g, "out": tmp_path / "out", "calls": tmp_path / "calls"}


def _argv(env, *more: str) -> list[str]:
    return ["--policy", "act", "--dataset", str(env["ds"]), "--val-spec", str(env["specs"][0]), "--val-spec",
            str(env["specs"][1]), "--out", str(env["out"]), "--grid", str(env["grid"]), "--steps", "5", *more]


def _trainer(env, fail=lambda settings: False):
    def cmd(setup, cell, cell_dir):
        return [sys.executable, "-c", FAKE_TRAIN, str(cell_dir), "fail" if fail(cell["settings"]) else "ok",
                str(env["calls"])]
    return cmd


def _calls(env) -> list[str]:
    return env["calls"].read_text().split() if env["calls"].exists() else []


# successes per split out of 10 episodes each, by (lr, kl_weight)
SCORES = {(1e-4, 10.0): (9, 9), (1e-4, 1.0): (3, 1), (3e-5, 10.0): (2, 2), (3e-5, 1.0): (1, 0)}


def _evaluator(evaluated: list):
    def evaluate(setup, cell, cell_dir):
        assert (cell_dir / "train_peer.json").is_file()  # evaluated only once trained
        evaluated.append(cell["id"])
        a, b = SCORES[(cell["settings"]["lr"], cell["settings"]["kl_weight"])]
        return {"val_a": {"successes": a, "episodes": 10, "errors": 0, "success_rate": a / 10},
                "val_b": {"successes": b, "episodes": 10, "errors": 0, "success_rate": b / 10}}
    return evaluate


def _lines(env) -> list[dict]:
    return [json.loads(x) for x in (env["out"] / "grid.jsonl").read_text().splitlines()]


def test_default_grids_expand_in_declared_order_with_stable_ids_and_lerobot_args():
    for policy in ("act", "diffusion"):
        g = grid.load_grid(policy, None)
        cells = grid.expand(policy, g)
        sizes = [len(v) for v in g["axes"].values()]
        assert len(cells) == sizes[0] * sizes[1] * sizes[2] * sizes[3] == 16
        assert [c["index"] for c in cells] == list(range(16))
        assert len({c["id"] for c in cells}) == 16 and all(len(c["id"]) == 12 for c in cells)
        assert [c["id"] for c in grid.expand(policy, grid.load_grid(policy, None))] == [c["id"] for c in cells]
    act = grid.expand("act", grid.load_grid("act", None))
    # the last axis varies fastest
    assert act[0]["settings"] == {"lr": 1e-4, "chunk": [50, 50], "kl_weight": 10.0, "augment": True}
    assert act[1]["settings"] == {"lr": 1e-4, "chunk": [50, 50], "kl_weight": 10.0, "augment": False}
    assert act[2]["settings"]["kl_weight"] == 1.0 and act[4]["settings"]["chunk"] == [20, 8]
    assert act[8]["settings"]["lr"] == 3e-5
    assert act[0]["lerobot_args"] == ["--policy.optimizer_lr=0.0001", "--policy.optimizer_lr_backbone=0.0001",
                                      "--policy.chunk_size=50", "--policy.n_action_steps=50",
                                      "--policy.kl_weight=10.0", "--dataset.image_transforms.enable=true"]
    assert act[13]["lerobot_args"] == ["--policy.optimizer_lr=3e-05", "--policy.optimizer_lr_backbone=3e-05",
                                       "--policy.chunk_size=20", "--policy.n_action_steps=8",
                                       "--policy.kl_weight=10.0", "--dataset.image_transforms.enable=false"]
    assert act[0]["name"] == "lr=0.0001,chunk=50/50,kl_weight=10,augment=on"
    # a resumed OUT depends on the id scheme: sha256 of the sorted settings, first 12 hex digits
    assert act[0]["id"] == "0eb35868aea9"
    diffusion = grid.expand("diffusion", grid.load_grid("diffusion", None))
    dp = {json.dumps(c["settings"], sort_keys=True): c for c in diffusion}
    c = dp[json.dumps({"augment": False, "horizon": 32, "n_obs_steps": 2, "num_inference_steps": 100}, sort_keys=True)]
    assert c["lerobot_args"] == ["--policy.n_obs_steps=2", "--policy.horizon=32", "--policy.noise_scheduler_type=DDIM",
                                 "--policy.num_inference_steps=100", "--dataset.image_transforms.enable=false",
                                 "--policy.drop_n_last_frames=23"]  # 32 - 8 - 2 + 1
    c = dp[json.dumps({"augment": True, "horizon": 16, "n_obs_steps": 1, "num_inference_steps": 10}, sort_keys=True)]
    assert "--policy.drop_n_last_frames=8" in c["lerobot_args"]  # what train.py sets for its defaults


def test_ids_follow_the_settings_not_the_order_axes_are_declared_in(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps({"axes": {"lr": [1e-4, 3e-5], "kl_weight": [10, 1]}}))
    b.write_text(json.dumps({"axes": {"kl_weight": [10.0, 1.0], "lr": [0.0001, 0.00003]}}))
    ca, cb = grid.expand("act", grid.load_grid("act", a)), grid.expand("act", grid.load_grid("act", b))
    assert {c["id"] for c in ca} == {c["id"] for c in cb}
    assert [c["id"] for c in ca] != [c["id"] for c in cb]  # declared order differs: lr varies slowest in a
    assert ca[1]["settings"] == {"lr": 1e-4, "kl_weight": 1.0} and cb[1]["settings"] == {"kl_weight": 10.0, "lr": 3e-5}


def test_bad_grids_and_conflicting_arguments_are_named(tmp_path):
    g = tmp_path / "g.json"
    g.write_text(json.dumps({"axes": {"horizon": [16]}}))
    with pytest.raises(grid.GridError, match=r"axes.horizon is not an axis of act; its axes are \['augment', 'chunk'"):
        grid.load_grid("act", g)
    g.write_text(json.dumps({"axes": {"lr": [1e-4, -1]}}))
    with pytest.raises(grid.GridError, match=r"axes.lr\[1\] is -1; expected a number > 0"):
        grid.load_grid("act", g)
    g.write_text(json.dumps({"axes": {"chunk": [[20, 30]]}}))
    with pytest.raises(grid.GridError, match=r"axes.chunk\[0\] is \[20, 30\]; expected \[chunk_size, n_action_steps\]"):
        grid.load_grid("act", g)
    g.write_text(json.dumps({"axes": {"n_obs_steps": [2], "horizon": [8], "n_action_steps": [8]}}))
    with pytest.raises(grid.GridError, match=r"n_action_steps <= horizon - n_obs_steps \+ 1, here 8 > 8 - 2 \+ 1"):
        grid.expand("diffusion", grid.load_grid("diffusion", g))
    with pytest.raises(grid.GridError, match=r"'--policy.kl_weight=3' sets --policy.kl_weight, which the grid sets"):
        grid.expand("act", grid.load_grid("act", None), ["--policy.kl_weight=3"])
    # an argument every cell shares that the grid leaves alone goes to every cell
    setup = grid.Setup(policy="act", dataset=tmp_path, out=tmp_path / "o", val_specs=[], grid={}, cells=[], steps=5,
                       extra=["--dataset.episodes=[0,1]"])
    cell = grid.expand("act", grid.load_grid("act", None))[0]
    cmd = grid.train_command(setup, cell, tmp_path / "o" / "cells" / cell["id"])
    assert cmd[cmd.index("--") + 1:] == ["--dataset.episodes=[0,1]", *cell["lerobot_args"]]
    assert cmd[cmd.index("--steps") + 1] == "5" and cmd[cmd.index("--out") + 1].endswith(cell["id"])


def test_a_test_split_val_spec_is_refused_naming_the_file_and_field(env, capsys):
    env["specs"][1].write_text(json.dumps({"split": "test", "trials_per_task": 50}))
    assert grid.main(_argv(env)) == 2
    err = capsys.readouterr().err
    assert f"--val-spec {env['specs'][1]}: field 'split' is 'test'; expected a validation split" in err
    assert not env["out"].exists()  # refused before anything is written
    env["specs"][1].write_text(json.dumps({"trials_per_task": 50}))  # an unsplit spec has no val keys either
    with pytest.raises(grid.GridError, match="field 'split' is None"):
        grid.load_val_spec(env["specs"][1])
    assert grid.load_val_spec(env["specs"][0])["split"] == "val_a"


def test_resume_refuses_another_sweep_naming_the_field(env, capsys):
    assert grid.main(_argv(env), train_cmd=_trainer(env), evaluate=_evaluator([])) == 0
    saved = json.loads((env["out"] / "grid.json").read_text())
    assert saved["policy"] == "act" and [s["split"] for s in saved["val_specs"]] == ["val_a", "val_b"]
    assert len(saved["cells"]) == 4 and saved["train"]["steps"] == 5
    capsys.readouterr()
    env["grid"].write_text(json.dumps({"axes": {"lr": [1e-4, 3e-5], "kl_weight": [10, 3]}}))
    assert grid.main(_argv(env), train_cmd=_trainer(env), evaluate=_evaluator([])) == 2
    assert "grid.json field 'grid.axes.kl_weight[1]' is 1.0 there, 3.0 now" in capsys.readouterr().err
    env["grid"].write_text(json.dumps({"axes": {"lr": [1e-4, 3e-5], "kl_weight": [10, 1]}}))
    env["specs"][0].write_text(json.dumps({"split": "val_a", "trials_per_task": 20}))
    assert grid.main(_argv(env), train_cmd=_trainer(env), evaluate=_evaluator([])) == 2
    assert "grid.json field 'val_specs[0].sha256'" in capsys.readouterr().err
    env["specs"][0].write_text(json.dumps({"split": "val_a", "trials_per_task": 10}))
    assert grid.main(_argv(env)[:-1] + ["6"], train_cmd=_trainer(env), evaluate=_evaluator([])) == 2
    assert "grid.json field 'train.steps' is 5 there, 6 now" in capsys.readouterr().err
    assert len(_calls(env)) == 4 and len(_lines(env)) == 4  # the first run trained each cell once; nothing since


def test_sweep_records_a_failing_cell_with_the_trainers_message_and_goes_on(env, capsys):
    evaluated: list[str] = []
    fail_first = _trainer(env, fail=lambda s: s == {"lr": 1e-4, "kl_weight": 10.0})
    assert grid.main(_argv(env), train_cmd=fail_first, evaluate=_evaluator(evaluated)) == 0
    lines = _lines(env)
    cells = json.loads((env["out"] / "grid.json").read_text())["cells"]
    assert [r["id"] for r in lines] == [c["id"] for c in cells]
    assert [r["status"] for r in lines] == ["failed", "ok", "ok", "ok"]
    failed = lines[0]
    assert failed["stage"] == "train" and failed["returncode"] == 2 and failed["train_s"] > 0
    assert failed["message"].startswith("train.py: error: lerobot-train exited with 1")
    assert "ValueError: The chunk size is the upper bound" in failed["message"]
    assert "calibrating" not in failed["message"]  # the error, not the whole log
    assert failed["settings"] == {"lr": 1e-4, "kl_weight": 10.0} and failed["cell"] == "lr=0.0001,kl_weight=10"
    ok = lines[1]
    assert ok["val"]["val_a"]["successes"] == 3 and ok["val"]["val_b"]["successes"] == 1
    assert ok["pooled"] == {"successes": 4, "episodes": 20, "errors": 0, "success_rate": 0.2}
    assert ok["samples_seen"] == 40 and ok["epochs"] == 2.5 and ok["steps"] == 5 and ok["eval_s"] >= 0
    assert evaluated == [c["id"] for c in cells[1:]]  # the failed cell is never served
    log = (env["out"] / "logs" / f"{cells[0]['id']}.train.log").read_text().splitlines()
    assert log[0].startswith("$ ") and log[-1].startswith("ValueError: The chunk size")  # the trainer's whole output
    # cells 1 and 2 tie at 4/20: the earlier one is chosen
    chosen = json.loads((env["out"] / "chosen.json").read_text())
    assert chosen["chosen"]["id"] == cells[1]["id"] and chosen["chosen"]["settings"] == {"lr": 1e-4, "kl_weight": 1.0}
    assert chosen["ok"] == 3 and chosen["failed"] == 1
    out = capsys.readouterr().out
    assert "| cell | id | settings | status | val val_a | val val_b | pooled |" in out
    assert f"| 0 | {cells[0]['id']} | lr=0.0001,kl_weight=10 | failed (train) | - | - | - |" in out
    assert (f"| 1 | {cells[1]['id']} | lr=0.0001,kl_weight=1 | ok **chosen** | 3/10 (30.0 %) | 1/10 (10.0 %) "
            "| 4/20 (20.0 %) |") in out

    # a rerun resumes: nothing is trained or evaluated again, the choice stands
    evaluated.clear()
    assert grid.main(_argv(env), train_cmd=_trainer(env), evaluate=_evaluator(evaluated)) == 0
    assert len(_calls(env)) == 4 and evaluated == [] and len(_lines(env)) == 4
    # --retry-failed runs only the failed cell, which now trains and wins (18/20)
    assert grid.main(_argv(env, "--retry-failed"), train_cmd=_trainer(env), evaluate=_evaluator(evaluated)) == 0
    assert _calls(env)[-1] == cells[0]["id"] and len(_calls(env)) == 5 and evaluated == [cells[0]["id"]]
    assert [r["status"] for r in _lines(env)] == ["failed", "ok", "ok", "ok", "ok"]
    assert json.loads((env["out"] / "chosen.json").read_text())["chosen"]["id"] == cells[0]["id"]


def test_a_cell_killed_after_training_is_evaluated_not_retrained(env):
    assert grid.main(_argv(env), train_cmd=_trainer(env), evaluate=_evaluator([])) == 0
    jsonl = env["out"] / "grid.jsonl"
    lines = jsonl.read_text().splitlines()
    # cell 3 as if killed between its training and its record; cell 2 as if killed mid-training
    jsonl.write_text("\n".join(lines[:2]) + "\n")
    partial = env["out"] / "cells" / json.loads(lines[2])["id"]
    (partial / "train_peer.json").unlink()
    evaluated: list[str] = []
    assert grid.main(_argv(env), train_cmd=_trainer(env), evaluate=_evaluator(evaluated)) == 0
    last = json.loads(lines[3])["id"]
    assert _calls(env)[4:] == [partial.name]  # only the partial cell trained again
    assert evaluated == [partial.name, last]
    rec = _lines(env)[-1]
    assert rec["id"] == last and rec["train_reused"] is True and rec["train_s"] == 1.5


def test_eval_failure_is_recorded_and_no_success_exits_1(env, capsys):
    def evaluate(setup, cell, cell_dir):
        raise grid.CellError("serve", "serve_lerobot.py exited with 2 before http://127.0.0.1:8100/healthz answered")

    assert grid.main(_argv(env), train_cmd=_trainer(env, fail=lambda s: s["lr"] == 1e-4), evaluate=evaluate) == 1
    lines = _lines(env)
    assert [(r["status"], r["stage"]) for r in lines] == [("failed", "train")] * 2 + [("failed", "serve")] * 2
    assert "exited with 2 before" in lines[2]["message"] and lines[2]["samples_seen"] == 40
    chosen = json.loads((env["out"] / "chosen.json").read_text())
    assert chosen["chosen"] is None and "no cell succeeded (4 failed, 0 not run)" in chosen["reason"]
    assert "no cell succeeded" in capsys.readouterr().err


def test_chosen_cell_is_the_best_pooled_rate_ties_to_the_declared_order():
    cells = [{"index": i, "id": f"c{i}"} for i in range(4)]

    def rec(i, s, status="ok"):
        return {"id": f"c{i}", "index": i, "status": status, "pooled": {"successes": s, "episodes": 10,
                                                                        "success_rate": s / 10}}

    # written in another order than declared (a resumed sweep): the declared order breaks the tie
    records = {r["id"]: r for r in (rec(3, 6), rec(2, 6), rec(1, 9, status="failed"), rec(0, 2))}
    assert grid.choose(cells, records)["id"] == "c2"
    records["c0"] = rec(0, 6)
    assert grid.choose(cells, records)["id"] == "c0"
    records["c3"] = rec(3, 7)
    assert grid.choose(cells, records)["id"] == "c3"
    assert grid.choose(cells, {"c1": rec(1, 9, status="failed")}) is None


def test_jsonl_append_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "grid.jsonl"
    grid.append_line(path, {"id": "a", "status": "ok"})
    grid.append_line(path, {"id": "b", "status": "failed"})
    before = path.read_bytes()
    assert [json.loads(x)["id"] for x in before.decode().splitlines()] == ["a", "b"]

    def killed(*args):
        raise KeyboardInterrupt  # the process dies before the new file replaces the old one

    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        grid.append_line(path, {"id": "c", "status": "ok", "val": {"x": "y" * 10000}})
    monkeypatch.undo()
    assert path.read_bytes() == before  # not a byte of the new line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grid.jsonl"]  # and no temp file left
    assert set(grid.read_records(path)) == {"a", "b"}


def test_dry_run_prints_the_commands_and_runs_nothing(env, capsys):
    assert grid.main(_argv(env, "--dry-run")) == 0
    out = capsys.readouterr().out
    assert "4 cells" in out and out.count("\ntrain: ") == 4 and out.count("\nserve: ") == 4
    assert out.count("\neval:  ") == 8  # one per cell and val spec
    assert "--policy.optimizer_lr=3e-05 --policy.optimizer_lr_backbone=3e-05 --policy.kl_weight=1.0" in out
    assert "serve_lerobot.py" in out and "--port 8100" in out and "--episode-keys" in out
    assert not env["out"].exists()


FAKE_SERVER = """#!{python}
import http.server, os, pathlib, sys
if "{mode}" == "broken":
    print("serve_lerobot: error: checkpoint " + sys.argv[2] + ": no LeRobot config.json there", file=sys.stderr)
    sys.exit(2)
pathlib.Path(sys.argv[2], "server.pid").write_text(str(os.getpid()))
port = int(sys.argv[sys.argv.index("--port") + 1])

class Health(http.server.BaseHTTPRequestHandler):
    def do_GET(self):
        ok = self.path == "/healthz"
        self.send_response(200 if ok else 404)
        self.end_headers()
        self.wfile.write(b"OK\\n" if ok else b"")

    def log_message(self, *args):
        pass

http.server.HTTPServer(("127.0.0.1", port), Health).serve_forever()
"""


def _fake_venv(tmp_path: Path, mode: str) -> Path:
    venv = tmp_path / f"venv-{mode}"
    (venv / "bin").mkdir(parents=True)
    exe = venv / "bin" / "python"
    exe.write_text(FAKE_SERVER.replace("{python}", sys.executable).replace("{mode}", mode))
    exe.chmod(0o755)
    return venv


def test_serve_step_waits_for_healthz_and_always_stops_the_server(tmp_path):
    cell = {"id": "c0", "index": 0}
    cell_dir = tmp_path / "cell"
    cell_dir.mkdir()
    setup = grid.Setup(policy="act", dataset=tmp_path, out=tmp_path / "out", val_specs=[], grid={}, cells=[cell],
                       steps=1, peer_venv=_fake_venv(tmp_path, "ok"), port_base=18100, serve_timeout_s=30)
    assert grid.serve_and_eval(setup, cell, cell_dir) == {}  # healthy, no val spec to run, stopped
    pid = int((cell_dir / "server.pid").read_text())
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # terminated and reaped
    setup.peer_venv = _fake_venv(tmp_path, "broken")
    with pytest.raises(grid.CellError, match=r"serve_lerobot.py exited with 2 before .*/healthz answered") as exc:
        grid.serve_and_eval(setup, cell, cell_dir)
    assert exc.value.stage == "serve" and "no LeRobot config.json there" in str(exc.value)


def test_one_at_a_time_is_the_base_cell_and_one_axis_moved_at_a_time():
    g = grid.load_grid("act", None)
    full, oat = grid.expand("act", g), grid.expand("act", g, design="one_at_a_time")
    axes = g["axes"]
    assert len(full) == 16 and len(oat) == 1 + sum(len(v) - 1 for v in axes.values()) == 5
    base = {n: v[0] for n, v in axes.items()}
    assert oat[0]["settings"] == base and oat[0]["id"] == full[0]["id"]  # the same cell, the same id
    for c in oat[1:]:
        moved = [n for n in axes if c["settings"][n] != base[n]]
        assert len(moved) == 1
    assert {c["id"] for c in oat} <= {c["id"] for c in full}
    with pytest.raises(grid.GridError, match="--design 'latin'"):
        grid.expand("act", g, design="latin")
