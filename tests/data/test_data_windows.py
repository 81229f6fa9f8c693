"""Training windows: chunk padding and masks at episode ends, clamped futures, Stage-1 pairs, batching."""

from __future__ import annotations

import numpy as np
import pydantic
import pytest
import torch
from data_constants import LENGTHS

from wamcore.data.lerobot import LIBERO_MAIN, LIBERO_WRIST
from wamcore.data.normalize import NormalizationError, Normalizer, compute_stats
from wamcore.data.windows import ChunkWindowDataset, FramePairDataset, WindowConfig, WindowConfigError, collate

H, DELTA = 10, 5


@pytest.fixture(scope="module")
def norm(synthetic_ds):
    return Normalizer("mean_std", compute_stats(synthetic_ds))


def _item_at(w, ep, t):
    i = int(np.nonzero((w._ep == ep) & (w._t == t))[0][0])
    return w[i]


def test_window_inside_episode(synthetic_ds, norm):
    ds = synthetic_ds
    w = ChunkWindowDataset(ds, horizon=H, delta=DELTA, normalizer=norm)
    assert len(w) == sum(LENGTHS)
    lo, _ = ds.episode_range(1)
    it = _item_at(w, 1, 3)
    acts = ds.column("action")[lo + 3: lo + 3 + H]
    torch.testing.assert_close(it["actions"], torch.from_numpy(norm.normalize("action", acts).astype(np.float32)))
    assert it["action_mask"].all() and it["future_valid"].item()
    states = ds.column("observation.state")
    torch.testing.assert_close(it["delta_state"], torch.from_numpy(states[lo + 3 + DELTA] - states[lo + 3]))
    torch.testing.assert_close(it["state"], torch.from_numpy(norm.normalize("observation.state", states[lo + 3]).astype(np.float32)))
    frames = ds.video_frames(LIBERO_MAIN, 1, [3, 3 + DELTA])
    assert torch.equal(it["images"]["main"], torch.from_numpy(frames[0]))
    assert torch.equal(it["future_image"], torch.from_numpy(frames[1]))
    assert torch.equal(it["images"]["wrist"], torch.from_numpy(ds.video_frames(LIBERO_WRIST, 1, [3])[0]))
    assert it["images"]["main"].dtype == torch.uint8 and it["images"]["main"].shape == (64, 64, 3)
    assert it["instruction"] == ds.episode_task(1)


@pytest.mark.parametrize("pad", ["repeat_last", "zeros"])
def test_window_at_episode_end(synthetic_ds, norm, pad):
    ds = synthetic_ds
    w = ChunkWindowDataset(ds, horizon=H, delta=DELTA, normalizer=norm, pad=pad)
    n = LENGTHS[0]
    t = n - 3  # 3 real actions left, then 7 padded
    it = _item_at(w, 0, t)
    assert it["action_mask"].tolist() == [True] * 3 + [False] * 7
    last = torch.from_numpy(norm.normalize("action", ds.column("action")[n - 1]).astype(np.float32))
    pad_rows = it["actions"][3:]
    expected = last.expand(7, -1) if pad == "repeat_last" else torch.zeros(7, 7)
    torch.testing.assert_close(pad_rows, expected)
    assert not it["future_valid"].item()
    assert torch.equal(it["future_image"], torch.from_numpy(ds.video_frames(LIBERO_MAIN, 0, [n - 1])[0]))
    states = ds.column("observation.state")
    torch.testing.assert_close(it["delta_state"], torch.from_numpy(states[n - 1] - states[t]))
    # the very last frame: one real action; the future is the frame itself
    it = _item_at(w, 0, n - 1)
    assert it["action_mask"].sum().item() == 1 and torch.count_nonzero(it["delta_state"]) == 0


def test_window_config_errors(synthetic_ds, norm):
    ds = synthetic_ds
    with pytest.raises(WindowConfigError, match=r"horizon = 41 is longer than every selected episode"):
        ChunkWindowDataset(ds, horizon=41, delta=DELTA)
    with pytest.raises(WindowConfigError, match=r"horizon = 30 .*longest has 24"):
        ChunkWindowDataset(ds, horizon=30, delta=DELTA, episodes=[0])
    with pytest.raises(WindowConfigError, match=r"delta = 40 reaches past the end"):
        ChunkWindowDataset(ds, horizon=H, delta=40)
    with pytest.raises(WindowConfigError, match=r"views\['top'\] = 'observation.images.top' is not a camera"):
        ChunkWindowDataset(ds, horizon=H, delta=DELTA, views={"main": LIBERO_MAIN, "top": "observation.images.top"})
    with pytest.raises(pydantic.ValidationError, match="future_view"):
        WindowConfig(horizon=H, delta=DELTA, views={"wrist": LIBERO_WRIST})
    with pytest.raises(pydantic.ValidationError, match="horizon"):
        WindowConfig(horizon=0, delta=DELTA)
    with pytest.raises(WindowConfigError, match="action_key = 'actions'"):
        ChunkWindowDataset(ds, horizon=H, delta=DELTA, action_key="actions")
    only_state = Normalizer("mean_std", {"observation.state": norm.stats["observation.state"]})
    with pytest.raises(NormalizationError, match="'action': no stats"):
        ChunkWindowDataset(ds, horizon=H, delta=DELTA, normalizer=only_state)


def test_resize_and_config_object(synthetic_ds):
    cfg = WindowConfig(horizon=4, delta=2, image_size=32, views={"main": LIBERO_MAIN})
    w = ChunkWindowDataset(synthetic_ds, cfg, episodes=[2])
    assert len(w) == LENGTHS[2]
    it = w[0]
    assert it["images"]["main"].shape == (32, 32, 3) and it["future_image"].shape == (32, 32, 3)
    assert set(it["images"]) == {"main"} and it["episode_index"] == 2
    assert WindowConfig.model_validate(cfg.model_dump()) == cfg  # saveable with the run


def test_frame_pairs(synthetic_ds, norm):
    ds = synthetic_ds
    p = FramePairDataset(ds, DELTA, views={"main": LIBERO_MAIN, "wrist": LIBERO_WRIST}, normalizer=norm)
    assert len(p) == sum(n - DELTA for n in LENGTHS)
    assert int(p._t[p._ep == 0].max()) == LENGTHS[0] - 1 - DELTA  # every pair lies inside its episode
    it = p[len(p) - 1]  # last pair of the last episode
    ep, t = 2, LENGTHS[2] - 1 - DELTA
    lo, _ = ds.episode_range(ep)
    acts = norm.normalize("action", ds.column("action")[lo + t: lo + t + DELTA]).astype(np.float32)
    torch.testing.assert_close(it["actions"], torch.from_numpy(acts))
    s = ds.column("observation.state")
    torch.testing.assert_close(it["delta_state"], torch.from_numpy(s[lo + t + DELTA] - s[lo + t]))
    torch.testing.assert_close(it["future_state"], torch.from_numpy(s[lo + t + DELTA]))
    assert torch.equal(it["future_images"]["wrist"],
                       torch.from_numpy(ds.video_frames(LIBERO_WRIST, ep, [t + DELTA])[0]))
    with pytest.raises(WindowConfigError, match=r"delta = 40: no selected episode is longer"):
        FramePairDataset(ds, 40)
    with pytest.raises(WindowConfigError, match="delta = 0"):
        FramePairDataset(ds, 0)


def test_collate_through_dataloader_workers(synthetic_ds):
    w = ChunkWindowDataset(synthetic_ds, horizon=H, delta=DELTA)
    synthetic_ds.video_frames(LIBERO_MAIN, 0, [0])  # the parent has open decoders before fork()
    loader = torch.utils.data.DataLoader(w, batch_size=6, shuffle=True, num_workers=2, collate_fn=collate,
                                         generator=torch.Generator().manual_seed(0))
    batch = next(iter(loader))
    assert isinstance(batch["instruction"], list) and all(isinstance(s, str) for s in batch["instruction"])
    assert batch["images"]["main"].dtype == torch.uint8 and batch["images"]["main"].shape == (6, 64, 64, 3)
    assert batch["images"]["wrist"].shape == (6, 64, 64, 3)
    assert batch["actions"].shape == (6, H, 7) and batch["action_mask"].dtype == torch.bool
    assert batch["future_valid"].shape == (6,) and batch["episode_index"].dtype == torch.int64
    with pytest.raises(ValueError, match="empty batch"):
        collate([])
