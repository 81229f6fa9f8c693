"""benchmarks/recovery_spread.py: distances of a noisy demonstration's end effector to the clean
path of the same placement, overall and during the carry."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from wamcore.data.lerobot import LeRobotWriter, libero_features
from wamcore.data.synthetic import synthetic_episode

ROOT = Path(__file__).resolve().parents[2]


def _load():
    spec = importlib.util.spec_from_file_location("recovery_spread", ROOT / "benchmarks" / "recovery_spread.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _dataset(root: Path, episodes: list[tuple[str, np.ndarray, np.ndarray]]) -> Path:
    """A recording written as ``wamcore record`` writes one: end-effector path and gripper command
    per episode, the placement in the episode metadata."""
    w = LeRobotWriter(root, fps=20, features=libero_features(8), robot_type="panda", resume=False)
    for i, (placement, eef, grip) in enumerate(episodes):
        ep = synthetic_episode(len(eef), 8, seed=i)
        ep["observation.state"][:, :3] = eef
        ep["action"][:, 6] = grip
        w.add_episode(ep, task="pick up the alphabet soup and place it in the basket", key=f"libero_object/0/{i}",
                      extra={"success": True, "task_id": 0, "placement": json.dumps({"alphabet_soup_1": placement})})
    w.finalize()
    return root


def test_spread_is_the_distance_to_the_nearest_clean_position(tmp_path):
    mod = _load()
    line = np.stack([np.linspace(0, 0.1, 11), np.zeros(11), np.zeros(11)], axis=1)  # 1 cm apart
    grip = np.where(np.arange(11) >= 6, 1.0, -1.0)
    noisy = line.copy()
    noisy[3, 1] += 0.004  # 4 mm off the path before the grasp
    noisy[8, 2] += 0.025  # 25 mm off during the carry
    a, b, c = [0.1, 0.0, 0.0, 0.0], [0.2, 0.0, 0.0, 0.0], [0.3, 0.0, 0.0, 0.0]
    _dataset(tmp_path / "clean", [(a, line, grip), (b, line, grip)])
    _dataset(tmp_path / "noisy", [(a, noisy, grip), (c, line + 1.0, grip)])  # c: no clean twin
    out = tmp_path / "spread.json"
    assert mod.main([str(tmp_path / "noisy"), str(tmp_path / "clean"), "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["episodes"] == 1
    assert r["all_frames"]["max_mm"] == pytest.approx(25.0, abs=0.01)
    assert r["carry_frames"]["max_mm"] == pytest.approx(25.0, abs=0.01)
    assert r["per_episode"][0]["median_mm"] == 0.0
    key = json.dumps({"alphabet_soup_1": a}, sort_keys=True)
    d = mod.spread(mod.episodes(tmp_path / "noisy")[key], mod.episodes(tmp_path / "clean")[key])
    np.testing.assert_allclose(d[3], 0.004, atol=1e-6)  # nearest clean point, not the same frame index


def test_datasets_without_a_shared_placement_are_refused(tmp_path):
    mod = _load()
    line = np.zeros((3, 3))
    _dataset(tmp_path / "clean", [([0.1, 0.0, 0.0, 0.0], line, -np.ones(3))])
    _dataset(tmp_path / "noisy", [([0.2, 0.0, 0.0, 0.0], line, -np.ones(3))])
    with pytest.raises(SystemExit, match="no placement in common"):
        mod.main([str(tmp_path / "noisy"), str(tmp_path / "clean")])
