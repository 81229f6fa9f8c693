"""``--set a.b=c`` on train, learn, eval's spec and demo: typed and validated by the config's own
models, unknown keys refused with the nearest known key, the merged config saved with the run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from wamcore.cli.main import main
from wamcore.data.synthetic import build_synthetic_dataset
from wamcore.overrides import OverrideError, apply_overrides, parse_overrides, parse_value
from wamcore.policy.presets import tiny_policy_config
from wamcore.train.config import RunConfig, load_run_config


def cli(capsys, argv):
    rc = main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return rc, err


def refused(rc, err, *names):
    assert rc == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err  # one clear line
    for n in names:
        assert n in lines[0], (n, err)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data") / "synthetic"
    build_synthetic_dataset(root, lengths=(24, 28), image_size=32, fps=20)
    return root


@pytest.fixture
def config_file(dataset, tmp_path) -> Path:
    cfg = {"policy": tiny_policy_config("qwen35").model_dump(mode="json"),
           "data": {"dataset": str(dataset), "delta": 4},
           "stage1": {"steps": 4, "batch_size": 2, "output_dir": str(tmp_path / "stage1"), "checkpoint_every": 2}}
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_values_are_typed_as_yaml_and_floats_as_users_write_them():
    assert parse_value("3e-4") == 3e-4 and parse_value("6") == 6 and parse_value("true") is True
    assert parse_value("[jsonl, wandb]") == ["jsonl", "wandb"] and parse_value("cosine") == "cosine"
    assert parse_overrides(["a.b=1=2"]) == [("a.b", "1=2")]
    for bad in ["stage2.steps", "=3", "a..b=1"]:
        with pytest.raises(OverrideError, match="KEY=VALUE"):
            parse_overrides([bad])


@pytest.mark.parametrize("key,hint", [("stage1.stepz", "did you mean stage1.steps?"),
                                      ("stage1.lr", "did you mean stage1.optim.lr_"),
                                      ("policy.expert.layrs", "did you mean policy.expert.layers?"),
                                      ("stage1.optim.shedule", "did you mean stage1.optim.schedule?"),
                                      ("polcy.core_width", "did you mean policy?")])
def test_an_unknown_key_names_the_nearest_known_one(key, hint, config_file):
    with pytest.raises(OverrideError, match=key.replace(".", r"\.")) as info:
        load_run_config(config_file, [f"{key}=1"])
    assert hint in str(info.value)


def test_keys_below_a_mapping_and_list_items_are_reached():
    base = {"policy": tiny_policy_config("qwen35").model_dump(mode="json"), "data": {"dataset": "d"},
            "stage1": {"output_dir": "o"}}
    out = apply_overrides(base, parse_overrides(["policy.views.main=cam0", "stage1.optim.betas=[0.9, 0.99]"]),
                          RunConfig)
    assert out["policy"]["views"]["main"] == "cam0" and out["stage1"]["optim"]["betas"] == [0.9, 0.99]
    assert RunConfig.model_validate(out).stage1.optim.betas == (0.9, 0.99)
    assert base["policy"]["views"]["main"] != "cam0"  # the base is left as it was


def test_train_saves_the_merged_config(capsys, config_file, tmp_path):
    rc, err = cli(capsys, ["train", "stage1", "--config", str(config_file), "--no-progress",
                           "--set", "stage1.steps=2", "--set", "stage1.optim.lr_world=3e-4",
                           "--set", "policy.expert.layers=4"])
    assert rc == 0, err
    saved = json.loads((tmp_path / "stage1" / "run_config.json").read_text())
    assert saved["stage1"]["steps"] == 2 and saved["stage1"]["optim"]["lr_world"] == 3e-4
    assert saved["policy"]["expert"]["layers"] == 4
    ckpt = json.loads((tmp_path / "stage1" / "checkpoints" / "step-00000002" / "config.json").read_text())
    assert ckpt["train"]["optim"]["lr_world"] == 3e-4 and ckpt["policy"]["expert"]["layers"] == 4
    assert [json.loads(x)["step"] for x in (tmp_path / "stage1" / "metrics.jsonl").read_text().splitlines()] == [1, 2]


@pytest.mark.parametrize("item,names", [
    ("stage1.stepz=2", ["stage1.stepz", "did you mean stage1.steps?"]),
    ("stage1.steps=abc", ["stage1.steps", "integer"]),
    ("stage1.tracker.mode=sometimes", ["stage1.tracker.mode", "'offline', 'online' or 'disabled'"]),
    ("stage1.log=[tensorboard]", ["stage1.log", "source of truth"]),
])
def test_train_refuses_a_bad_override_in_one_line(capsys, config_file, tmp_path, item, names):
    refused(*cli(capsys, ["train", "stage1", "--config", str(config_file), "--set", item]), *names)
    assert not (tmp_path / "stage1").exists()  # refused before any work


def test_the_log_flag_adds_trackers(config_file):
    from wamcore.cli.main import build_parser

    args = build_parser().parse_args(["train", "stage1", "--config", str(config_file), "--log", "tensorboard"])
    assert args.log == ["tensorboard"]
    cfg = load_run_config(config_file, [f"stage1.log=[jsonl, {', '.join(args.log)}]"])
    assert cfg.stage1.log == ("jsonl", "tensorboard")


def test_eval_spec_overrides(tmp_path, capsys):
    from wamcore.cli.cmd_eval import build_spec
    from wamcore.cli.main import build_parser

    args = build_parser().parse_args(["eval", "--policy", "zero", "--preset", "smoke", "--out", str(tmp_path / "r"),
                                      "--set", "trials_per_task=3", "--set", "suites.0.max_steps=7"])
    spec = build_spec(args)
    assert spec.trials_per_task == 3 and spec.suites[0].max_steps == 7
    refused(*cli(capsys, ["eval", "--policy", "zero", "--preset", "smoke", "--out", str(tmp_path / "r"),
                          "--set", "trial_per_task=3"]), "did you mean trials_per_task?")
    refused(*cli(capsys, ["eval", "--policy", "zero", "--preset", "smoke", "--out", str(tmp_path / "r"),
                          "--set", "suites.tasks=[0]"]), "suites is a list")
    assert not (tmp_path / "r").exists()


def test_learn_and_demo_take_run_config_overrides(tmp_path, capsys):
    from wamcore.demo.run import SIZES as DEMO_SIZES
    from wamcore.demo.run import run_config as demo_config
    from wamcore.learn.recipe import SIZES, run_config

    run = run_config(tmp_path, SIZES["ci"], overrides=["stage1.steps=6", "stage2.optim.lr_expert=1e-4",
                                                      "policy.expert.layers=4"])
    assert run.stage1.steps == 6 and run.stage2.optim.lr_expert == 1e-4 and run.policy.expert.layers == 4
    assert run.stage2.init_from.endswith("step-00000006")  # stage 2 follows the changed stage 1
    demo = demo_config("qwen35", tmp_path / "dataset", tmp_path, DEMO_SIZES["ci"], ["stage2.steps=3"])
    assert demo.stage2.steps == 3
    refused(*cli(capsys, ["learn", "run", "--out", str(tmp_path / "l"), "--size", "ci", "--steps", "plot",
                          "--set", "stage2.optim.lr_expertt=1"]), "did you mean stage2.optim.lr_expert?")
    assert not (tmp_path / "l").exists()
    refused(*cli(capsys, ["demo", "--size", "ci", "--out", str(tmp_path / "d"), "--set", "stage2.stepz=3"]),
            "did you mean stage2.steps?")
    assert not (tmp_path / "d").exists()
