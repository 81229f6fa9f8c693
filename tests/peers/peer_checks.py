"""Run in the peer environment by test_lerobot_peer.py: LeRobot's own prediction for one dataset
frame (the reference the served chunk must equal) and serve_lerobot's load-time and reply checks.

    .venv-peers/bin/python tests/peers/peer_checks.py CHECKPOINT DATASET FRAME OUT.npz
"""

import json
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "benchmarks" / "peers"))


def reference_chunk(checkpoint: Path, dataset: Path, frame: int) -> np.ndarray:
    """LeRobot's classes end to end: its dataset item -> its preprocessor -> policy -> postprocessor."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    cfg.device = "cpu"
    policy = get_policy_class(cfg.type).from_pretrained(checkpoint, config=cfg)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(checkpoint))
    item = LeRobotDataset("wamcore/ds", root=dataset)[frame]
    batch = {k: item[k] for k in cfg.input_features}
    batch["task"] = item["task"]
    with torch.inference_mode():
        policy.reset()
        return post(policy.predict_action_chunk(pre(batch))).numpy()


def error_of(fn) -> str:
    try:
        fn()
    except Exception as exc:  # noqa: BLE001
        return f"{type(exc).__name__}: {exc}"
    return "no error"


def main() -> None:
    from serve_lerobot import DEFAULT_IMAGES, DEFAULT_STATE, LeRobotPeer

    checkpoint, dataset, frame, out = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    ref = reference_chunk(checkpoint, dataset, frame)
    peer = LeRobotPeer(checkpoint, dict(DEFAULT_IMAGES), DEFAULT_STATE)
    size = peer.visual["observation.images.image"][1]
    obs = {"observation/image": np.zeros((size, size, 3), np.uint8),
           "observation/wrist_image": np.zeros((size, size, 3), np.uint8),
           "observation/state": np.zeros(8, np.float32), "prompt": "x"}
    ok_shape = peer.infer(obs).shape
    peer.policy.predict_action_chunk = lambda batch: torch.zeros(1, 8, 6)  # a peer whose actions are 6-D
    errors = {
        "wrong_action_shape": error_of(lambda: peer.infer(obs)),
        "action_dim": error_of(lambda: LeRobotPeer(checkpoint, dict(DEFAULT_IMAGES), DEFAULT_STATE, action_dim=6)),
        "unmapped_feature": error_of(lambda: LeRobotPeer(
            checkpoint, {"observation/image": "observation.images.image"}, DEFAULT_STATE)),
    }
    np.savez(out, reference=ref)
    print(json.dumps({"ok_shape": list(ok_shape), "errors": errors}))


if __name__ == "__main__":
    main()
