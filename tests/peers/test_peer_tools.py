"""The peer tools' own checks, without the peer environment (these run in CI): train.py's dataset
checks, command and PNG copy; serve_lerobot.py's checkpoint lookup and key maps."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from peer_scripts import load_script

REPO = Path(__file__).resolve().parents[2]




train = load_script("train")
serve = load_script("serve_lerobot")


def _run_train(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "benchmarks/peers/train.py"), *args],
                          capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def video_dataset(tmp_path_factory):
    from wamcore.data.synthetic import build_synthetic_dataset

    return build_synthetic_dataset(tmp_path_factory.mktemp("vid") / "ds", lengths=(6, 9), image_size=32, fps=20)


def test_missing_peer_venv_is_named(tmp_path, video_dataset):
    r = _run_train("--policy", "act", "--dataset", str(video_dataset), "--out", str(tmp_path / "o"), "--steps", "1",
                   "--peer-venv", str(tmp_path / "nope"))
    assert r.returncode == 2 and f"{tmp_path / 'nope'}/bin/lerobot-train does not exist" in r.stderr
    assert "setup_venv.sh" in r.stderr


def test_dataset_checks(tmp_path, video_dataset):
    with pytest.raises(train.PeerError, match="no meta/info.json there"):
        train.dataset_summary(tmp_path)
    s = train.dataset_summary(video_dataset)
    assert s["episodes"] == 2 and s["frames"] == 15 and s["fps"] == 20 and s["state_dim"] == 8
    assert s["cameras"] == {"observation.images.image": "video", "observation.images.wrist_image": "video"}
    assert s["image_hw"]["observation.images.image"] == [32, 32]
    info = json.loads((video_dataset / "meta/info.json").read_text())
    bare = tmp_path / "bare"
    (bare / "meta").mkdir(parents=True)
    info["features"] = {k: v for k, v in info["features"].items() if v["dtype"] not in ("video", "image")}
    (bare / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(train.PeerError, match="no camera feature"):
        train.dataset_summary(bare)


def test_policy_args_train_from_scratch():
    act = train.policy_args("act", None, None)
    assert "--policy.pretrained_backbone_weights=null" in act and "--policy.chunk_size=50" in act
    dp = train.policy_args("diffusion", 16, 8)
    assert {"--policy.horizon=16", "--policy.n_obs_steps=1", "--policy.n_action_steps=8",
            "--policy.drop_n_last_frames=8", "--policy.pretrained_backbone_weights=null"} <= set(dp)
    with pytest.raises(train.PeerError, match="n_action_steps <= horizon - n_obs_steps \\+ 1 = 16"):
        train.policy_args("diffusion", 16, 17)


def test_video_dataset_is_copied_as_png_images(tmp_path, video_dataset):
    from PIL import Image

    from wamcore.data.lerobot import LeRobotDataset

    dst = tmp_path / "copy"
    train.copy_as_images(video_dataset, dst, 16)
    src, cp = LeRobotDataset(video_dataset), LeRobotDataset(dst)
    assert cp.image_keys == src.camera_keys and cp.video_keys == [] and cp.num_frames == src.num_frames
    for k in ("observation.state", "action"):
        assert np.array_equal(cp.column(k), src.column(k))
    assert [e["task"] for e in cp.episodes] == [e["task"] for e in src.episodes]
    assert [e["key"] for e in cp.episodes] == [e["key"] for e in src.episodes]
    want = np.asarray(Image.fromarray(src.frame(7)["observation.images.wrist_image"]).resize((16, 16), Image.BILINEAR))
    assert np.array_equal(cp.frame(7)["observation.images.wrist_image"], want)


def test_find_checkpoint_layouts_and_errors(tmp_path):
    with pytest.raises(serve.CheckpointError, match="no such file or folder"):
        serve.find_checkpoint(tmp_path / "missing")
    with pytest.raises(serve.CheckpointError, match="no LeRobot config.json there"):
        serve.find_checkpoint(tmp_path)
    pm = tmp_path / "lerobot" / "checkpoints" / "last" / "pretrained_model"
    pm.mkdir(parents=True)
    (pm / "config.json").write_text("{}")
    with pytest.raises(serve.CheckpointError, match=r"lacks \['model.safetensors', 'policy_preprocessor.json'"):
        serve.find_checkpoint(tmp_path)
    for f in ("model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
        (pm / f).write_text("")
    for p in (tmp_path, tmp_path / "lerobot", pm.parent, pm):
        assert serve.find_checkpoint(p) == pm


def test_key_maps():
    assert serve.parse_map(["a/b=observation.images.x"], "--image-key") == {"a/b": "observation.images.x"}
    with pytest.raises(ValueError, match="--image-key 'observation/image': expected OPENPI_KEY=LEROBOT_FEATURE"):
        serve.parse_map(["observation/image"], "--image-key")


def test_loss_curve_steps_come_from_the_log_frequency_not_the_rounded_counts(tmp_path):
    """LeRobot prints 'step:1K smpl:8K' for steps 1,000-1,499: the curve counts logged lines."""
    lines = [f"INFO step:{s} smpl:{b} ep:0 epch:0.1 loss:{loss} grdn:1.0 lr:1e-05" for s, b, loss in
             (("500", "4K", 2.5), ("1K", "8K", 1.75), ("1K", "12K", 1.5), ("2K", "16K", 1.25))]
    code = "import sys; [print(l) for l in sys.argv[1:]]; print('Checkpoint policy after step 2000')"
    got = train.run_lerobot([sys.executable, "-c", code, train.START_MARK, *lines], tmp_path / "log.txt", env=None,
                            log_freq=500, batch_size=8)["loss_curve"]
    assert [p["step"] for p in got] == [500, 1000, 1500, 2000]
    assert [p["samples"] for p in got] == [4000, 8000, 12000, 16000] and [p["loss"] for p in got] == [2.5, 1.75, 1.5, 1.25]
    raw = train.run_lerobot([sys.executable, "-c", code, *lines], tmp_path / "log2.txt", env=None)["loss_curve"]
    assert [p["step"] for p in raw] == [500, 1000, 1000, 2000]  # what the rounded counts alone would give


def test_epochs_count_the_frames_of_the_episodes_trained_on(video_dataset):
    # train_peer.json's epochs divide by these frames, not by every recorded one
    assert train.trained_frames(video_dataset, []) == 6 + 9
    assert train.trained_frames(video_dataset, ["--dataset.episodes=[1]"]) == 9
    with pytest.raises(train.PeerError, match=r"--dataset.episodes names \[2\]"):
        train.trained_frames(video_dataset, ["--dataset.episodes=[0,2]"])
