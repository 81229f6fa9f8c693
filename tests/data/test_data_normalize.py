"""Stats against numpy, normaliser round trips, files, and the mismatch guard."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from wamcore.data.normalize import (
    QUANTILES,
    NormalizationError,
    Normalizer,
    NormStats,
    StatsAccumulator,
    check_stats_match,
    compute_stats,
    load_lerobot_stats,
    save_lerobot_stats,
)


def _stats_of(x: np.ndarray) -> NormStats:
    acc = StatsAccumulator()
    for part in np.array_split(x, 7):  # uneven streaming chunks
        acc.update(part)
    return acc.result()


def test_streaming_stats_equal_numpy():
    rng = np.random.default_rng(0)
    x = (rng.normal(3.0, 2.0, size=(1001, 7)) * np.arange(1, 8)).astype(np.float32)
    s = _stats_of(x)
    x64 = x.astype(np.float64)
    np.testing.assert_allclose(s.mean, x64.mean(0), rtol=1e-12)
    np.testing.assert_allclose(s.std, x64.std(0), rtol=1e-10)
    np.testing.assert_array_equal(s.min, x64.min(0))
    np.testing.assert_array_equal(s.max, x64.max(0))
    for k, q in QUANTILES.items():
        np.testing.assert_allclose(getattr(s, k), np.quantile(x64, q, axis=0), rtol=1e-12)
    assert s.count == 1001 and s.shape == (7,)


def test_image_stats_from_histograms_equal_numpy():
    rng = np.random.default_rng(1)
    imgs = rng.integers(0, 256, size=(9, 8, 6, 3), dtype=np.uint8)
    imgs[..., 2] //= 4  # a skewed channel
    acc = StatsAccumulator(image=True)
    for part in np.array_split(imgs, 3):
        acc.update(part)
    s = acc.result()
    flat = imgs.reshape(-1, 3).astype(np.float64) / 255.0
    assert s.shape == (3, 1, 1) and s.count == 9
    np.testing.assert_allclose(s.mean.reshape(3), flat.mean(0), rtol=1e-12)
    np.testing.assert_allclose(s.std.reshape(3), flat.std(0), rtol=1e-10)
    for k, q in QUANTILES.items():
        np.testing.assert_allclose(getattr(s, k).reshape(3), np.quantile(flat, q, axis=0, method="inverted_cdf"))


def test_compute_stats_and_stats_json_match_numpy(synthetic_ds):
    stats = compute_stats(synthetic_ds)
    assert set(stats) == {"observation.state", "action"}
    a = synthetic_ds.column("action").astype(np.float64)
    np.testing.assert_allclose(stats["action"].mean, a.mean(0), rtol=1e-12)
    np.testing.assert_allclose(stats["action"].q99, np.quantile(a, 0.99, axis=0), rtol=1e-12)
    assert stats["action"].names == ("x", "y", "z", "axis_angle1", "axis_angle2", "axis_angle3", "gripper")
    disk = synthetic_ds.stats  # meta/stats.json written by the writer at finalize
    for k in stats:
        for name in ("mean", "std", "min", "max", "q01", "q99"):
            np.testing.assert_allclose(getattr(disk[k], name), getattr(stats[k], name), rtol=1e-6, atol=1e-9)
        assert disk[k].count == stats[k].count == synthetic_ds.num_frames
    cam = disk["observation.images.image"]
    assert cam.shape == (3, 1, 1) and np.all((cam.min >= 0) & (cam.max <= 1))


@settings(derandomize=True, database=None, max_examples=40, deadline=None)
@given(mode=st.sampled_from(["mean_std", "quantile", "identity"]), seed=st.integers(0, 2**16),
       constant_dim=st.booleans())
def test_round_trip(mode, seed, constant_dim):
    rng = np.random.default_rng(seed)
    x = rng.normal(rng.normal(size=7), rng.uniform(0.01, 5, size=7), size=(200, 7))
    if constant_dim:
        x[:, 6] = 1.0  # zero spread: eps keeps it finite and invertible
    norm = Normalizer(mode, {"action": _stats_of(x)})
    y = norm.normalize("action", x)
    assert np.all(np.isfinite(y))
    np.testing.assert_allclose(norm.unnormalize("action", y), x, rtol=1e-9, atol=1e-9)
    xt = torch.tensor(x, dtype=torch.float64)
    yt = norm.normalize("action", xt)
    assert isinstance(yt, torch.Tensor)
    torch.testing.assert_close(yt, torch.tensor(y))
    torch.testing.assert_close(norm.unnormalize("action", yt), xt)


def test_modes_do_what_they_say():
    rng = np.random.default_rng(3)
    x = rng.normal(2.0, 3.0, size=(5000, 3))
    s = _stats_of(x)
    ms = Normalizer("mean_std", {"a": s}).normalize("a", x)
    np.testing.assert_allclose(ms.mean(0), 0, atol=1e-6)
    np.testing.assert_allclose(ms.std(0), 1, atol=1e-5)
    qn = Normalizer("quantile", {"a": s})
    np.testing.assert_allclose(qn.normalize("a", s.q01), -1, atol=1e-6)
    np.testing.assert_allclose(qn.normalize("a", s.q99), 1, atol=1e-6)
    assert Normalizer("identity", {"a": s}).normalize("a", x) is x
    with pytest.raises(NormalizationError, match="mode"):
        Normalizer("minmax", {"a": s})


def test_save_load_and_errors(tmp_path):
    x = np.random.default_rng(4).normal(size=(50, 7))
    n = Normalizer("quantile", {"action": _stats_of(x)})
    n.save(tmp_path / "norm.json")
    m = Normalizer.load(tmp_path / "norm.json", require=["action"])
    assert m.mode == "quantile"
    np.testing.assert_array_equal(m.normalize("action", x), n.normalize("action", x))
    with pytest.raises(NormalizationError, match=r"no stats for feature\(s\) \['observation.state'\]"):
        Normalizer.load(tmp_path / "norm.json", require=["action", "observation.state"])
    with pytest.raises(NormalizationError, match="no stats for feature 'observation.state'"):
        m.normalize("observation.state", np.zeros(8))
    with pytest.raises(NormalizationError, match=r"feature 'action': data has trailing shape \[4, 8\]"):
        m.normalize("action", np.zeros((4, 8)))
    d = json.loads((tmp_path / "norm.json").read_text())
    d["features"]["action"]["q99"] = [0.0] * 6
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(NormalizationError, match=r"feature 'action': 'q99' has 6 values, expected shape \[7\]"):
        Normalizer.load(tmp_path / "bad.json")
    d["format"] = "something-else"
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(NormalizationError, match="'format'"):
        Normalizer.load(tmp_path / "bad.json")


def test_lerobot_stats_json_round_trip(tmp_path, synthetic_ds):
    stats = compute_stats(synthetic_ds)
    save_lerobot_stats(tmp_path / "stats.json", stats)
    back = load_lerobot_stats(tmp_path / "stats.json", synthetic_ds.features, require=["action"])
    np.testing.assert_array_equal(back["action"].q01, stats["action"].q01)
    assert back["action"].names == stats["action"].names
    with pytest.raises(NormalizationError, match=r"no stats for feature\(s\) \['observation.velocity'\]"):
        load_lerobot_stats(tmp_path / "stats.json", synthetic_ds.features, require=["observation.velocity"])


def test_checkpoint_stats_for_other_data_are_refused(synthetic_ds):
    stats = compute_stats(synthetic_ds)
    Normalizer("mean_std", stats).check_features(synthetic_ds.features)  # matches: no error
    feats = json.loads(json.dumps(synthetic_ds.features))
    feats["action"]["shape"] = [8]
    with pytest.raises(NormalizationError, match=r"'action': stats have shape \[7\], data has \[8\]"):
        check_stats_match(stats, feats)
    feats = json.loads(json.dumps(synthetic_ds.features))
    feats["observation.state"]["names"] = {"motors": ["j0", "j1", "j2", "j3", "j4", "j5", "j6", "j7"]}
    with pytest.raises(NormalizationError, match=r"'observation.state': stats are for dimensions"):
        check_stats_match(stats, feats)
    feats.pop("action")
    with pytest.raises(NormalizationError, match="'action': stats exist but the data has no such feature"):
        check_stats_match(stats, feats, keys=["action"])
    with pytest.raises(NormalizationError, match="'observation.velocity': no stats"):
        check_stats_match(stats, synthetic_ds.features, keys=["observation.velocity"])
