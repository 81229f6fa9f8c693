"""What training read is what it records. The normalisation statistics come from the training
episodes only, say which they are, and are what the exported policy unnormalises with; a
dataset re-recorded at the same path is a new dataset to the frame cache and to resume."""

import json
import shutil

import numpy as np
import pytest

from wamcore.data.lerobot import LeRobotDataset, LeRobotWriter, libero_features
from wamcore.data.synthetic import synthetic_episode
from wamcore.train.loop import train
from wamcore.train.stages import Stage1Runner, Stage2Runner


@pytest.fixture(scope="module")
def shifted_val(tmp_path_factory):
    """Three episodes; the last (the validation one) has actions and states far off the others."""
    root = tmp_path_factory.mktemp("data") / "shifted"
    w = LeRobotWriter(root, fps=20, features=libero_features(32), robot_type="synthetic", resume=False)
    for i, n in enumerate((24, 28, 32)):
        ep = synthetic_episode(n, 32, seed=i)
        if i == 2:
            ep["action"] = (ep["action"] * 0.1 + 0.8).astype(np.float32)
            ep["observation.state"] = (ep["observation.state"] + 5.0).astype(np.float32)
        w.add_episode(ep, task="push the disc", key=f"synthetic/{i}")
    return w.finalize()


def test_statistics_come_from_the_training_episodes_only(shifted_val, run_factory, tmp_path):
    from wamcore.export.export import export_checkpoint
    from wamcore.export.loader import load_policy

    ds = LeRobotDataset(shifted_val)
    lo, hi = ds.episode_range(1)[1], ds.num_frames  # frames of the held-out episode 2
    train_rows = np.arange(lo)
    want = {k: ds.column(k)[train_rows].astype(np.float64) for k in ("action", "observation.state")}
    assert not np.allclose(ds.stats["action"].mean, want["action"].mean(0))  # stats.json has episode 2 in it
    run = run_factory(shifted_val, tmp_path, stage2={"steps": 1, "checkpoint_every": 1}, val_episodes=1)

    s1 = Stage1Runner().build(run, run.stage1).normalizer
    result = train(run, Stage2Runner(), progress=False)
    saved = json.loads((result.final_checkpoint / "normalization.json").read_text())
    assert s1.episodes == saved["episodes"] == [0, 1]
    for k, x in want.items():
        np.testing.assert_allclose(saved["features"][k]["mean"], x.mean(0), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(saved["features"][k]["std"], x.std(0), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(saved["features"][k]["max"], x.max(0))
        np.testing.assert_allclose(s1.stats[k].q99, np.quantile(x, 0.99, axis=0))
    assert hi - lo == 32 and saved["features"]["action"]["count"] == [len(train_rows)]
    # the deploy export carries these statistics, and inference unnormalises with them
    out = export_checkpoint(result.final_checkpoint, tmp_path / "export").path
    assert json.loads((out / "normalization.json").read_text()) == saved
    lp = load_policy(out)
    assert lp.normalizer.episodes == [0, 1]
    np.testing.assert_array_equal(lp.normalizer.stats["action"].mean, np.asarray(saved["features"]["action"]["mean"]))


# --------------------------------------------------------------------------- a re-recorded dataset


def _record(root, offset: float):
    """Two episodes of fixed lengths; ``offset`` changes every pixel, action and state, not the lengths."""
    shutil.rmtree(root, ignore_errors=True)
    w = LeRobotWriter(root, fps=20, features=libero_features(32), robot_type="synthetic", resume=False)
    for i, n in enumerate((24, 28)):
        ep = synthetic_episode(n, 32, seed=i)
        for cam in ("observation.images.image", "observation.images.wrist_image"):
            ep[cam] = (255 - ep[cam]) if offset else ep[cam]
        ep["action"] = np.clip(ep["action"] + offset, -1, 1).astype(np.float32)
        ep["observation.state"] = (ep["observation.state"] + offset).astype(np.float32)
        w.add_episode(ep, task="push the disc", key=f"synthetic/{i}")
    return w.finalize()


def test_frame_cache_misses_after_the_dataset_is_re_recorded(tmp_path):
    from wamcore.data.lerobot import LIBERO_MAIN
    from wamcore.data.windows import DecodedFrames

    root = _record(tmp_path / "ds", 0.0)
    first = DecodedFrames(LeRobotDataset(root), [LIBERO_MAIN], tmp_path / "fc")
    old = first.video_frames(LIBERO_MAIN, 1, np.arange(5))
    again = _record(tmp_path / "ds", 0.5)  # same path, same lengths and keys, other contents
    ds = LeRobotDataset(again)
    cache = DecodedFrames(ds, [LIBERO_MAIN], tmp_path / "fc")
    got = cache.video_frames(LIBERO_MAIN, 1, np.arange(5))
    np.testing.assert_array_equal(got, ds.video_frames(LIBERO_MAIN, 1, np.arange(5)))
    assert not np.array_equal(got, old) and len(list((tmp_path / "fc").glob("*.npy"))) == 2


def test_resume_on_a_re_recorded_dataset_is_a_config_change(tmp_path, run_factory):
    from wamcore.policy.config import ConfigError

    root = _record(tmp_path / "ds", 0.0)
    run = run_factory(root, tmp_path, stage2={"steps": 4})
    train(run, Stage2Runner(), progress=False, stop_after=2)
    _record(tmp_path / "ds", 0.5)
    with pytest.raises(ConfigError, match=r"cannot resume.*dataset.fingerprint: '[0-9a-f]{64}' -> '[0-9a-f]{64}'"):
        train(run, Stage2Runner(), progress=False)
    assert train(run, Stage2Runner(), progress=False, allow_config_change=True).last_metrics["step"] == 4
    (rec,) = [json.loads(x) for x in (tmp_path / "stage2" / "config_changes.jsonl").read_text().splitlines()]
    assert sorted(rec["changed"]) == ["dataset.fingerprint", "normalization.sha256"]  # its statistics changed too


def test_resume_with_other_normalisation_statistics_is_a_config_change(tmp_path, run_factory):
    # e.g. a checkpoint from before the statistics left the validation episodes out
    from wamcore.policy.config import ConfigError

    root = _record(tmp_path / "ds", 0.0)
    run = run_factory(root, tmp_path, stage2={"steps": 4})
    train(run, Stage2Runner(), progress=False, stop_after=2)
    path = tmp_path / "stage2" / "checkpoints" / "step-00000002" / "normalization.json"
    norm = json.loads(path.read_text())
    norm.pop("episodes")
    norm["features"]["action"]["mean"][0] += 0.25
    path.write_text(json.dumps(norm))
    with pytest.raises(ConfigError, match=r"cannot resume.*normalization.sha256: '[0-9a-f]{64}' -> '[0-9a-f]{64}'"):
        train(run, Stage2Runner(), progress=False)
    assert train(run, Stage2Runner(), progress=False, allow_config_change=True).last_metrics["step"] == 4
    (rec,) = [json.loads(x) for x in (tmp_path / "stage2" / "config_changes.jsonl").read_text().splitlines()]
    assert list(rec["changed"]) == ["normalization.sha256"]
