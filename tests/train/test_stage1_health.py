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
