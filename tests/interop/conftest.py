"""Shared fixtures of the interop tests: a tiny trained stage-2 checkpoint and its in-process policy."""

import sys
from pathlib import Path

import pytest
import torch

HERE = Path(__file__).resolve().parent
for p in (HERE, HERE.parent / "export"):  # export_helpers: tiny untrained checkpoints (test_hub)
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """A stage-2 checkpoint trained for a few steps on a small synthetic LeRobot dataset."""
    from wamcore.data.synthetic import build_synthetic_dataset
    from wamcore.policy.presets import tiny_policy_config
    from wamcore.train.config import RunConfig
    from wamcore.train.loop import train
    from wamcore.train.stages import Stage2Runner

    root = tmp_path_factory.mktemp("interop")
    build_synthetic_dataset(root / "data", lengths=(16, 20), image_size=32, fps=20)
    run = RunConfig.model_validate({
        "policy": tiny_policy_config("qwen35").model_dump(mode="json"),
        "data": {"dataset": str(root / "data"), "delta": 4},
        "stage1": {"steps": 1, "batch_size": 2, "output_dir": str(root / "stage1")},
        # stage 2 alone: a random teacher, stated in the config (the serving path is under test)
        "stage2": {"steps": 3, "batch_size": 2, "output_dir": str(root / "stage2"), "checkpoint_every": 3,
                   "allow_random_teacher": True},
    })
    torch.manual_seed(0)
    return train(run, Stage2Runner(), progress=False).final_checkpoint


@pytest.fixture(scope="session")
def learned_policy(tiny_checkpoint):
    from wamcore.export.loader import load_policy

    return load_policy(tiny_checkpoint)
