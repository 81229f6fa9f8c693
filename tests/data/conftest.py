"""A small real LeRobot v3.0 dataset, written once per test session through LeRobotWriter."""

from __future__ import annotations

import shutil

import pytest

from wamcore.data.lerobot import LeRobotDataset
from wamcore.data.synthetic import build_synthetic_dataset

from data_constants import FPS, IMAGE_SIZE, LENGTHS


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic") / "ds"
    build_synthetic_dataset(root, lengths=LENGTHS, image_size=IMAGE_SIZE, fps=FPS, seed=0)
    return root


@pytest.fixture(scope="session")
def synthetic_ds(synthetic_root):
    ds = LeRobotDataset(synthetic_root)
    yield ds
    ds.close()


@pytest.fixture
def ds_copy(synthetic_root, tmp_path):
    """A private copy to corrupt."""
    dst = tmp_path / "copy"
    shutil.copytree(synthetic_root, dst)
    return dst
