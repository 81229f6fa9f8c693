"""Shared fixtures: tiny stage-2 checkpoints of the three adapters and their exports."""

from __future__ import annotations

import shutil

import pytest
import torch
from export_helpers import ADAPTERS, perturb, write_checkpoint

from wamcore.policy.model import WorldActionPolicy
from wamcore.policy.presets import tiny_policy_config


@pytest.fixture(scope="session")
def exports(tmp_path_factory):
    """adapter -> (checkpoint folder, export folder), built once per session."""
    from wamcore.export.export import export_checkpoint

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("exports")
    out = {}
    for name in ADAPTERS:
        torch.manual_seed(0)
        policy = WorldActionPolicy(tiny_policy_config(name))
        perturb(policy)
        ckpt = write_checkpoint(root / f"{name}-ckpt", policy)
        result = export_checkpoint(ckpt, root / f"{name}-export")
        out[name] = (ckpt, result.path, result)
    torch.set_num_threads(threads)
    return out


@pytest.fixture
def export_copy(exports, tmp_path):
    """A fresh copy of the qwen35 export to damage, and its checkpoint."""
    ckpt, export, _ = exports["qwen35"]
    dst = tmp_path / "export"
    shutil.copytree(export, dst)
    return ckpt, dst
