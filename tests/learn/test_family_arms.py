"""Another backbone family's arm on a recipe run (issue 41, level 3): the same recording and
stage 1, its own stage-2 folder; with --frozen-world its stage 2 loads the main arm's world model
and never moves it."""

import json
import shutil

import pytest
import torch

from wamcore.data.lerobot import LeRobotWriter
from wamcore.data.synthetic import libero_features, synthetic_episode
from wamcore.learn.recipe import SIZES, arm_tag, run_config, run_recipe
from wamcore.train.checkpoint import open_checkpoint
from wamcore.train.loop import checkpoints


@pytest.fixture(scope="module")
def main_arm(tmp_path_factory):
    out = tmp_path_factory.mktemp("family") / "run"
    w = LeRobotWriter(out / "dataset", fps=20, features=libero_features(32), robot_type="panda", resume=False)
    for i, n in enumerate((20, 26, 18, 30)):
        w.add_episode(synthetic_episode(n, 32, seed=i), task="pick up the alphabet soup and place it in the basket",
                      key=f"libero_object/0/{i}", extra={"success": True, "task_id": 0})
    w.finalize()
    size = SIZES["ci"]
    run_recipe(out, size, steps=("stage1", "stage2"), progress=False)
    return out, size


def _world(ckpt):
    return {k: v for k, v in open_checkpoint(ckpt).weights().items() if k.startswith("world.")}


def test_a_family_arm_trains_its_own_stage_2_on_the_run(main_arm):
    out, size = main_arm
    run_recipe(out, size, steps=("stage2",), progress=False, family="qwen35")
    last = checkpoints(out / "train_qwen35" / "stage2")[-1]
    cfg = json.loads((last / "config.json").read_text())
    assert cfg["policy"]["backbone"]["adapter"] == "qwen35" and cfg["policy"]["name"] == "learn-qwen35"
    # its D started from the run's stage 1 and trained: not the main arm's
    main = _world(checkpoints(out / "train" / "stage2")[-1])
    assert any(not torch.equal(v, main[k]) for k, v in _world(last).items() if k.startswith("world.decoder."))


def test_a_frozen_world_arm_keeps_the_main_arms_world_model_bit_for_bit(main_arm):
    out, size = main_arm
    run_recipe(out, size, steps=("stage2",), progress=False, family="minicpmv", frozen_world=True)
    last = checkpoints(out / "train_minicpmv_frozen_world" / "stage2")[-1]
    cfg = json.loads((last / "config.json").read_text())
    assert cfg["policy"]["backbone"]["adapter"] == "minicpmv"
    assert cfg["train"]["world_from"]["checkpoint"].endswith(f"step-{size.stage2_steps:08d}")
    main = _world(checkpoints(out / "train" / "stage2")[-1])
    got = _world(last)
    assert got.keys() == main.keys() and all(torch.equal(v, main[k]) for k, v in got.items())


def test_arms_that_cannot_be_are_refused(main_arm, tmp_path):
    out, size = main_arm
    with pytest.raises(ValueError, match="frozen_world: the main arm"):
        arm_tag(frozen_world=True)
    with pytest.raises(ValueError, match="ablation is an arm of the main family"):
        arm_tag(ablate_subgoal=True, family="qwen35")
    with pytest.raises(ValueError, match="--family qwen3vl: that is the run's own family"):
        run_config(out, size, family="qwen3vl")
    with pytest.raises(ValueError, match=r"\['record', 'stage1'\] belong to the run itself"):
        run_recipe(out, size, steps=("record", "stage1", "stage2"), progress=False, family="qwen35")
    bare = tmp_path / "bare"
    shutil.copytree(out / "dataset", bare / "dataset")
    with pytest.raises(ValueError, match="--frozen-world: .*step-00000004 is missing"):
        run_config(bare, size, family="qwen35", frozen_world=True)
    assert arm_tag() == "subgoal" and arm_tag(family="qwen35", frozen_world=True) == "qwen35_frozen_world"
