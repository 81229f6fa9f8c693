"""Experiment tracking: TensorBoard and W&B (offline) get the JSONL's rows, the run config, the
observation contract, the stage-1 health report and eval summaries; a resume continues the same
tracker run. Read back with tensorboard's own reader and from W&B's local run files; no network."""

import json
import subprocess
import sys

import pytest

from wamcore.errors import ConfigError
from wamcore.train.loop import checkpoints, train
from wamcore.train.stages import Stage1Runner
from wamcore.train.tracking import log_eval_summary, open_tracker

pytest.importorskip("tensorboard", reason="the tracking extra: pip install 'wamcore[tracking]'")
pytest.importorskip("wandb", reason="the tracking extra: pip install 'wamcore[tracking]'")

from wandb_records import offline_runs  # noqa: E402  (tests/train is on sys.path: no __init__.py)

TRACKED = {"log": ["jsonl", "tensorboard", "wandb"],
           "tracker": {"project": "wamcore-test", "run_name": "s1", "tags": ["ci", "tiny"], "mode": "offline"}}


def _jsonl(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _tb_scalars(folder, tag):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder), size_guidance={"scalars": 0, "tensors": 0})
    acc.Reload()
    return acc, [(e.step, e.value) for e in acc.Scalars(tag)]


def test_a_resumed_run_continues_the_same_tracker_run(synthetic_dataset, run_factory, tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")  # belt and braces: the spec already says offline
    run = run_factory(synthetic_dataset, tmp_path, stage1=TRACKED)
    run_dir = tmp_path / "stage1"
    train(run, Stage1Runner(), stop_after=3, progress=False)  # an interruption after step 3 (checkpoint at 2)
    health = {"ok": True, "latent_std": 0.5, "decoder_gain": 1.25}
    (run_dir / "stage1_health.json").write_text(json.dumps(health))
    train(run, Stage1Runner(), progress=False)  # resumes from step 2, redoes 3 and 4

    rows = _jsonl(run_dir / "metrics.jsonl")
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    acc, loss = _tb_scalars(run_dir / "tensorboard", "loss")
    assert [s for s, _ in loss] == [1, 2, 3, 4]  # the redone steps replace the first attempt's
    assert [v for _, v in loss] == pytest.approx([r["loss"] for r in rows], rel=1e-6)
    assert {"run_config/text_summary", "observation/text_summary", "stage1_health/text_summary"} <= \
        set(acc.Tags()["tensors"])
    _, gain = _tb_scalars(run_dir / "tensorboard", "stage1_health/decoder_gain")
    assert [v for _, v in gain] == [1.25]

    runs = offline_runs(run_dir)
    assert len(runs) == 2 and runs[0]["id"] == runs[1]["id"]  # one W&B run, continued
    assert runs[1]["name"] == "s1" and runs[1]["tags"] == ["ci", "tiny"] and runs[1]["project"] == "wamcore-test"
    assert runs[0]["config"]["run"]["stage1"]["steps"] == 4
    obs = runs[0]["config"]["observation"]
    assert obs["views"] == {"main": "observation.images.image"} and obs["action_key"] == "action"
    logged = {}
    for r in runs:
        for h in r["history"]:
            logged[h["_step"]] = h["loss"]
    assert logged == pytest.approx({r["step"]: r["loss"] for r in rows}, rel=1e-6)
    assert runs[1]["summary"]["stage1_health"] == health

    summary = {"suites": [{"suite": "libero_object", "episodes": 4, "successes": 1, "errors": 0,
                           "success_rate": 0.25}],
               "pooled": {"episodes": 4, "successes": 1, "errors": 0, "success_rate": 0.25}}
    assert log_eval_summary(checkpoints(run_dir)[-1], summary)
    _, rate = _tb_scalars(run_dir / "tensorboard" / "eval", "eval/libero_object/success_rate")
    assert rate == [(4, 0.25)]
    _, loss_after = _tb_scalars(run_dir / "tensorboard", "loss")
    assert [s for s, _ in loss_after] == [1, 2, 3, 4]  # reopening for the eval purges nothing
    runs = offline_runs(run_dir)
    assert len({r["id"] for r in runs}) == 1
    assert runs[-1]["summary"]["eval_summary"] == {"checkpoint_step": 4, **summary}
    # after the run's last step (W&B drops a row below it), against the checkpoint's step
    assert any(h.get("eval/pooled/successes") == 1 and h["eval/checkpoint_step"] == 4 and h["_step"] >= 4
               for h in runs[-1]["history"])


def test_a_curve_evaluated_last_checkpoint_first_is_logged_in_step_order(synthetic_dataset, run_factory, tmp_path,
                                                                       monkeypatch):
    """The recipe evaluates the last checkpoint first; W&B keeps no row logged below a run's last
    step, so every point is logged after the training steps, in checkpoint order, each with its
    checkpoint's step as its x-axis (TensorBoard takes them at that step)."""
    from wamcore.train.tracking import log_eval_summaries

    monkeypatch.setenv("WANDB_MODE", "offline")
    run = run_factory(synthetic_dataset, tmp_path, stage1={**TRACKED, "keep_checkpoints": 2})
    train(run, Stage1Runner(), progress=False)
    run_dir = tmp_path / "stage1"
    two, four = checkpoints(run_dir)

    def summary(rate):
        return {"suites": [{"suite": "libero_object", "episodes": 4, "successes": int(4 * rate), "errors": 0,
                            "success_rate": rate}], "pooled": {"episodes": 4, "successes": int(4 * rate),
                                                               "errors": 0, "success_rate": rate}}

    assert log_eval_summaries([(four, summary(0.75)), (two, summary(0.25))])  # as the recipe evaluates
    rows = [h for r in offline_runs(run_dir) for h in r["history"] if "eval/pooled/success_rate" in h]
    assert [(h["eval/checkpoint_step"], h["eval/pooled/success_rate"]) for h in rows] == [(2, 0.25), (4, 0.75)]
    steps = [h["_step"] for h in rows]
    assert steps == sorted(steps) and steps[0] > 4 and len(set(steps)) == 2  # after training's step 4
    _, rate = _tb_scalars(run_dir / "tensorboard" / "eval", "eval/pooled/success_rate")
    assert sorted(rate) == [(2, 0.25), (4, 0.75)]


def test_stage2_logs_the_stage1_health_report_of_the_run_it_starts_from(synthetic_dataset, run_factory, tmp_path):
    from wamcore.train.stages import Stage2Runner

    run = run_factory(synthetic_dataset, tmp_path, stage1={"steps": 2})
    s1 = train(run, Stage1Runner(), progress=False).final_checkpoint
    (tmp_path / "stage1" / "stage1_health.json").write_text(json.dumps({"ok": False, "posterior_collapse": 0.9}))
    run2 = run_factory(synthetic_dataset, tmp_path, adapter="qwen3vl", stage1={"steps": 2},
                       stage2={"init_from": str(s1), "allow_random_teacher": False, "steps": 2, "log": ["jsonl", "tensorboard"]})
    train(run2, Stage2Runner(), progress=False)
    acc, loss = _tb_scalars(tmp_path / "stage2" / "tensorboard", "loss")
    assert [v for _, v in loss] == pytest.approx([r["loss"] for r in _jsonl(tmp_path / "stage2" / "metrics.jsonl")])
    _, collapse = _tb_scalars(tmp_path / "stage2" / "tensorboard", "stage1_health/posterior_collapse")
    assert [v for _, v in collapse] == pytest.approx([0.9])
    assert "observation/text_summary" in acc.Tags()["tensors"]


def test_a_run_without_a_tracker_logs_nothing_for_the_eval(synthetic_dataset, run_factory, tmp_path):
    run = run_factory(synthetic_dataset, tmp_path, stage1={"steps": 2})
    train(run, Stage1Runner(), progress=False)
    assert not log_eval_summary(checkpoints(tmp_path / "stage1")[-1], {"pooled": {}})
    assert not (tmp_path / "stage1" / "tracking.json").exists()


def test_jsonl_only_imports_no_tracker():
    code = ("import sys; from wamcore.train.config import TrainSpec; from wamcore.train.tracking import open_tracker; "
            "t = open_tracker(TrainSpec(output_dir='x'), 'x', 'stage1', 0, {}, None); t.log({'step': 1, 'loss': 1.0}); "
            "t.close(); bad = [m for m in ('wandb', 'tensorboard', 'torch.utils.tensorboard') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_a_missing_extra_names_the_extra(monkeypatch, tmp_path):
    from wamcore.train.config import TrainSpec

    monkeypatch.setitem(sys.modules, "wandb", None)  # as if not installed
    spec = TrainSpec(output_dir=str(tmp_path), log=("jsonl", "wandb"))
    with pytest.raises(ConfigError, match=r"pip install 'wamcore\[tracking\]'"):
        open_tracker(spec, tmp_path, "stage1", 0, {}, None)


@pytest.mark.parametrize("bad,match", [({"log": ["tensorboard"]}, "source of truth"),
                                       ({"log": ["jsonl", "mlflow"]}, "log"),
                                       ({"tracker": {"mode": "sometimes"}}, "mode")])
def test_bad_tracking_settings_are_refused(bad, match, tmp_path):
    from pydantic import ValidationError

    from wamcore.train.config import TrainSpec

    with pytest.raises(ValidationError, match=match):
        TrainSpec(output_dir=str(tmp_path), **bad)
