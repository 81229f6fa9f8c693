"""benchmarks/recovery_spread.py: distances of a noisy demonstration's end effector to the clean
path of the same placement, overall and during the carry."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

ROOT = Path(__file__).resolve().parents[2]


def _load():
    spec = importlib.util.spec_from_file_location("recovery_spread", ROOT / "benchmarks" / "recovery_spread.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _dataset(root: Path, episodes: list[tuple[str, np.ndarray, np.ndarray]]) -> Path:
    """A dataset with the columns and per-episode metadata the recorder writes, one file per episode."""
    (root / "meta").mkdir(parents=True)
    lines = []
    for i, (placement, eef, grip) in enumerate(episodes):
        state = np.concatenate([eef, np.zeros((len(eef), 5))], axis=1).astype(np.float32)
        action = np.zeros((len(eef), 7), np.float32)
        action[:, 6] = grip
        rel = f"data/chunk-000/file-{i:03d}.parquet"
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table({"observation.state": list(state), "action": list(action),
                                 "episode_index": np.full(len(eef), i)}), root / rel)
        lines.append(json.dumps({"episode_index": i, "key": f"libero_object/0/{i}", "data_file": rel,
                                 "extra": {"placement": placement}}))
    (root / "meta" / "wamcore_progress.jsonl").write_text("\n".join(lines) + "\n")
    return root


def test_spread_is_the_distance_to_the_nearest_clean_position(tmp_path):
    mod = _load()
    line = np.stack([np.linspace(0, 0.1, 11), np.zeros(11), np.zeros(11)], axis=1)  # 1 cm apart
    grip = np.where(np.arange(11) >= 6, 1.0, -1.0)
    noisy = line.copy()
    noisy[3, 1] += 0.004  # 4 mm off the path before the grasp
    noisy[8, 2] += 0.025  # 25 mm off during the carry
    _dataset(tmp_path / "clean", [("A", line, grip), ("B", line, grip)])
    _dataset(tmp_path / "noisy", [("A", noisy, grip), ("C", line + 1.0, grip)])  # C: no clean twin
    out = tmp_path / "spread.json"
    assert mod.main([str(tmp_path / "noisy"), str(tmp_path / "clean"), "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["episodes"] == 1
    assert r["all_frames"]["max_mm"] == pytest.approx(25.0, abs=0.01)
    assert r["carry_frames"]["max_mm"] == pytest.approx(25.0, abs=0.01)
    assert r["per_episode"][0]["median_mm"] == 0.0
    d = mod.spread(mod.episodes(tmp_path / "noisy")["A"], mod.episodes(tmp_path / "clean")["A"])
    np.testing.assert_allclose(d[3], 0.004, atol=1e-6)  # nearest clean point, not the same frame index


def test_datasets_without_a_shared_placement_are_refused(tmp_path):
    mod = _load()
    line = np.zeros((3, 3))
    _dataset(tmp_path / "clean", [("A", line, -np.ones(3))])
    _dataset(tmp_path / "noisy", [("B", line, -np.ones(3))])
    with pytest.raises(SystemExit, match="no placement in common"):
        mod.main([str(tmp_path / "noisy"), str(tmp_path / "clean")])
    with pytest.raises(SystemExit, match="wamcore_progress.jsonl"):
        mod.main([str(tmp_path / "none"), str(tmp_path / "clean")])
