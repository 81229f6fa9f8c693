"""Stage 1 through ``train``: the health report is written and printed at every checkpoint, a
collapsed latent ends the run with an error naming the numbers and the knobs (unless the config
allows it, which is saved with the run), and a health check without held-out data is an error."""

import json
import logging

import pytest

from wamcore.policy.config import ConfigError
from wamcore.train.config import RunConfig
from wamcore.train.loop import train
from wamcore.train.stages import Stage1Runner, checkpoint_health
from wamcore.world.health import CollapsedLatentError, HealthError

KEYS = {"active_dims", "kl_per_dim", "future_error", "probe_r2", "state_error", "ratios", "collapsed"}


def _run(run_factory, dataset, out, world=None, health=None, steps=4, **data):
    run = run_factory(dataset, out, stage1={"steps": steps, "health": health or {}}, **data)
    d = run.model_dump(mode="json")
    d["policy"]["world"].update(world or {})
    return RunConfig.model_validate(d)


# a prior that outweighs everything: the posterior sits on N(0, I) for every sample
COLLAPSE = {"beta_kl": 100.0, "kl_free_bits": 0.0}


def test_a_collapsing_stage1_fails_naming_the_numbers_and_the_knobs(synthetic_dataset, run_factory, tmp_path):
    run = _run(run_factory, synthetic_dataset, tmp_path, world=COLLAPSE, val_episodes=1)
    with pytest.raises(CollapsedLatentError) as err:
        train(run, Stage1Runner(), progress=False)
    msg = str(err.value)
    assert "latent dims are active" in msg and "shuffled z" in msg
    for knob in ("policy.world.beta_kl", "policy.world.kl_free_bits", "stage1.health.allow_collapsed_latent"):
        assert knob in msg
    report = json.loads((tmp_path / "stage1" / "stage1_health.json").read_text())
    assert KEYS <= set(report) and report["collapsed"] is True
    assert {"true_z", "zero_z", "shuffled_z", "copy_current"} <= set(report["future_error"])
    assert {"translation", "rotation", "gripper"} == set(report["probe_r2"])
    # every checkpoint got a report (steps 2 and 4)
    steps = [json.loads(x)["step"] for x in (tmp_path / "stage1" / "stage1_health.jsonl").read_text().splitlines()]
    assert steps == [2, 4]
    # resuming the finished run does not pass the collapsed latent on
    with pytest.raises(CollapsedLatentError):
        train(run, Stage1Runner(), progress=False)


def test_allow_collapsed_latent_keeps_the_run_and_is_saved_with_it(synthetic_dataset, run_factory, tmp_path, caplog):
    run = _run(run_factory, synthetic_dataset, tmp_path, world=COLLAPSE, val_episodes=1,
               health={"allow_collapsed_latent": True})
    with caplog.at_level(logging.INFO):
        result = train(run, Stage1Runner(), progress=False)
    assert result.final_checkpoint.name == "step-00000004"
    saved = json.loads((tmp_path / "stage1" / "run_config.json").read_text())
    assert saved["stage1"]["health"]["allow_collapsed_latent"] is True
    lines = [r.getMessage() for r in caplog.records if "stage-1 health @ step" in r.getMessage()]
    assert len(lines) == 2 and "active dims" in lines[-1] and "probe R²" in lines[-1]
    assert any("kept: stage1.health.allow_collapsed_latent" in r.getMessage() for r in caplog.records)
    # the same report from the saved checkpoint, through the command's path
    again = checkpoint_health(result.final_checkpoint)
    saved_report = json.loads((tmp_path / "stage1" / "stage1_health.json").read_text())
    assert again["kind"] == "stage1" and again["active_dims"] == saved_report["active_dims"]
    assert again["future_error"]["true_z"] == pytest.approx(saved_report["future_error"]["true_z"], rel=1e-5)


def test_health_asked_without_held_out_episodes_is_an_error(synthetic_dataset, run_factory, tmp_path):
    run = _run(run_factory, synthetic_dataset, tmp_path, health={"check": True}, val_episodes=0)
    with pytest.raises(ConfigError, match="data.val_episodes"):
        train(run, Stage1Runner(), progress=False)
    # by default it is skipped with a warning, and no report is written
    run = _run(run_factory, synthetic_dataset, tmp_path / "b", val_episodes=0)
    train(run, Stage1Runner(), progress=False)
    assert not (tmp_path / "b" / "stage1" / "stage1_health.json").exists()
    with pytest.raises(ConfigError, match="--val-episodes"):
        checkpoint_health(tmp_path / "b" / "stage1" / "checkpoints" / "step-00000004")


def test_health_without_actions_for_the_probe_is_an_error(synthetic_dataset, run_factory, tmp_path):
    from wamcore.train.stages import stage1_health

    run = _run(run_factory, synthetic_dataset, tmp_path, val_episodes=1)
    runner = Stage1Runner()
    model = runner.build(run, run.stage1)
    train_ds, val_ds = runner.datasets(run)

    class NoActions:
        def __init__(self, inner):
            self.inner = inner

        def __len__(self):
            return len(self.inner)

        def __getitem__(self, i):
            return {k: v for k, v in self.inner[i].items() if k != "actions"}

    with pytest.raises(ValueError, match="no actions"):
        stage1_health(model, NoActions(train_ds), NoActions(val_ds), 0, run.stage1.health)
    with pytest.raises(HealthError, match="held-out"):
        stage1_health(model, train_ds, None, 0, run.stage1.health)


def test_stage2_writes_its_health_report_and_the_command_reproduces_it(synthetic_dataset, run_factory, tmp_path):
    from wamcore.train.stages import Stage2Runner

    run = run_factory(synthetic_dataset, tmp_path, val_episodes=1)
    result = train(run, Stage2Runner(), progress=False)
    report = json.loads((tmp_path / "stage2" / "stage2_health.json").read_text())
    assert {"mapper_r2", "mapper_cosine", "subgoal_error", "ratios"} <= set(report)
    assert {"predicted", "shuffled_z", "zero_z", "copy_current"} <= set(report["subgoal_error"])
    assert report["pairs"] > 0 and report["step"] == 4
    again = checkpoint_health(result.final_checkpoint)
    assert again["kind"] == "stage2"
    assert again["mapper_r2"] == pytest.approx(report["mapper_r2"], rel=1e-5, abs=1e-6)
    assert again["subgoal_error"]["predicted"] == pytest.approx(report["subgoal_error"]["predicted"], rel=1e-5)


def test_the_reports_are_of_the_held_out_episodes(synthetic_dataset, run_factory, tmp_path):
    """Both stages' reports come from the held-out split (the last data.val_episodes episodes),
    never from the training episodes; checkpoint_health splits as asked."""
    from wamcore.train.stages import Stage2Runner

    run = _run(run_factory, synthetic_dataset, tmp_path, world=COLLAPSE, val_episodes=1,
               health={"allow_collapsed_latent": True})
    runner = Stage1Runner()
    result = train(run, runner, progress=False)
    held_out = len(runner.datasets(run)[1])
    r1 = json.loads((tmp_path / "stage1" / "stage1_health.json").read_text())
    assert r1["episodes"] == [2] and r1["pairs"] == held_out  # the synthetic dataset has episodes 0, 1, 2
    assert checkpoint_health(result.final_checkpoint)["episodes"] == [2]

    run2 = run_factory(synthetic_dataset, tmp_path, val_episodes=1)
    s2 = Stage2Runner()
    ckpt2 = train(run2, s2, progress=False).final_checkpoint
    r2 = json.loads((tmp_path / "stage2" / "stage2_health.json").read_text())
    val = s2.datasets(run2)[1]
    valid = sum(bool(val[i]["future_valid"]) for i in range(len(val)))
    assert r2["episodes"] == [2] and r2["pairs"] == valid
    assert checkpoint_health(ckpt2, val_episodes=2)["episodes"] == [1, 2]


def test_a_report_that_cannot_be_computed_warns_until_the_verdict(synthetic_dataset, run_factory, tmp_path, caplog):
    """One held-out pair is too few for the shuffled-z comparison: the intermediate checkpoint
    warns and training goes on; the end of stage 1, where the verdict is given, is the error
    (and again on resuming the finished run). Stage 2 never stops on its report."""
    from wamcore.train.loop import checkpoints
    from wamcore.train.stages import Stage2Runner

    run = _run(run_factory, synthetic_dataset, tmp_path, val_episodes=1, health={"max_pairs": 1})
    with caplog.at_level(logging.WARNING), pytest.raises(HealthError, match="stage1.health.check: false"):
        train(run, Stage1Runner(), progress=False)
    assert [c.name for c in checkpoints(tmp_path / "stage1")] == ["step-00000002", "step-00000004"]
    warned = [r.getMessage() for r in caplog.records if "health report cannot be computed" in r.getMessage()]
    assert len(warned) == 1 and "step 2" in warned[0] and "at least 2 held-out pairs" in warned[0]
    with pytest.raises(HealthError, match="step 4"):
        train(run, Stage1Runner(), progress=False)

    run2 = run_factory(synthetic_dataset, tmp_path, val_episodes=1, stage2={"health": {"max_pairs": 1}})
    assert train(run2, Stage2Runner(), progress=False).final_checkpoint.name == "step-00000004"
    assert not (tmp_path / "stage2" / "stage2_health.json").exists()


def test_stage2_health_is_of_the_weights_that_are_deployed(synthetic_dataset, run_factory, tmp_path, capsys):
    """With a moving average, evaluation, export and serving load it (weights auto): the report
    written in training is of it and says so; `wamcore learn health --weights` picks either."""
    from wamcore.cli.main import main
    from wamcore.train.checkpoint import CheckpointError
    from wamcore.train.stages import Stage2Runner

    run = run_factory(synthetic_dataset, tmp_path, val_episodes=1, stage2={"ema": {"decay": 0.5}})
    ckpt = train(run, Stage2Runner(), progress=False).final_checkpoint
    report = json.loads((tmp_path / "stage2" / "stage2_health.json").read_text())
    assert report["weights"] == "ema"
    ema, raw = checkpoint_health(ckpt), checkpoint_health(ckpt, weights="raw")
    assert ema["weights"] == "ema" and raw["weights"] == "raw"
    for key in ("mapper_r2", "mapper_mse"):
        assert report[key] == pytest.approx(ema[key], rel=1e-5, abs=1e-7)
        assert raw[key] != pytest.approx(ema[key], rel=1e-6, abs=0)  # the two really differ
    out = tmp_path / "raw.json"
    assert main(["learn", "health", str(ckpt), "--weights", "raw", "--json-out", str(out)]) == 0
    assert json.loads(out.read_text())["mapper_mse"] == pytest.approx(raw["mapper_mse"], rel=1e-6)
    capsys.readouterr()
    # without an average: raw, and asking for one is an error naming the file
    plain = train(run_factory(synthetic_dataset, tmp_path / "b", val_episodes=1), Stage2Runner(),
                  progress=False).final_checkpoint
    assert json.loads((tmp_path / "b" / "stage2" / "stage2_health.json").read_text())["weights"] == "raw"
    with pytest.raises(CheckpointError, match="ema.safetensors: missing"):
        checkpoint_health(plain, weights="ema")
