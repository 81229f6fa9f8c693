import shutil

import pytest
import torch

from wamcore.vision import FeatureCache, FrozenDINOv3, VisionEncoderSpec, encoder_fingerprint

FP_A = "a" * 32
FP_B = "b" * 32


def _feats(n, seed=0):
    return torch.randn(n, 4, 6, generator=torch.Generator().manual_seed(seed))


def test_round_trip_and_merge(tmp_path):
    cache = FeatureCache(tmp_path, "libero/spatial", FP_A)
    assert cache.get(3, 0) is None and not cache.has(3, 0)
    f = _feats(3)
    cache.put(3, [5, 1, 9], f)
    assert cache.has(3, 1) and not cache.has(3, 2)
    torch.testing.assert_close(cache.get(3, [9, 5]), f[[2, 0]], rtol=0, atol=0)
    torch.testing.assert_close(cache.get(3, 1), f[1], rtol=0, atol=0)
    assert cache.get(3, [1, 2]) is None  # one frame missing: a miss
    g = _feats(2, seed=1)
    cache.put(3, [1, 4], g)  # overwrite frame 1, add 4
    torch.testing.assert_close(cache.get(3, [1, 4, 5, 9]), torch.stack([g[0], g[1], f[0], f[2]]), rtol=0, atol=0)
    assert not list(cache.folder.glob(".*tmp"))  # no temporary file left behind


def test_wrong_fingerprint_is_a_miss(tmp_path):
    a = FeatureCache(tmp_path, "ds", FP_A)
    a.put(0, [0], _feats(1))
    b = FeatureCache(tmp_path, "ds", FP_B)
    assert b.get(0, 0) is None
    # even a shard copied into b's place is rejected by its metadata
    b.shard_path(0).parent.mkdir(parents=True)
    shutil.copy(a.shard_path(0), b.shard_path(0))
    assert b.get(0, 0) is None and not b.has(0, 0)
    # and one copied to another episode or dataset too
    shutil.copy(a.shard_path(0), a.shard_path(1))
    assert a.get(1, 0) is None
    other = FeatureCache(tmp_path, "ds2", FP_A)
    other.shard_path(0).parent.mkdir(parents=True)
    shutil.copy(a.shard_path(0), other.shard_path(0))
    assert other.get(0, 0) is None


def test_truncated_shard_is_a_miss(tmp_path):
    c = FeatureCache(tmp_path, "ds", FP_A)
    p = c.put(0, [0, 1], _feats(2))
    p.write_bytes(p.read_bytes()[:40])
    assert c.get(0, 0) is None
    c.put(0, [0], _feats(1))  # rewritten whole
    assert c.has(0, 0)


def test_bad_input(tmp_path):
    with pytest.raises(ValueError, match="fingerprint"):
        FeatureCache(tmp_path, "ds", "not hex!")
    c = FeatureCache(tmp_path, "ds", FP_A)
    with pytest.raises(ValueError, match=r"\(N, K, d\)"):
        c.put(0, [0, 1], _feats(1))
    with pytest.raises(ValueError, match="distinct"):
        c.put(0, [0, 0], _feats(2))
    c.put(0, [0], _feats(1))
    with pytest.raises(ValueError, match="holds features"):
        c.put(0, [1], torch.zeros(1, 5, 6))


def test_with_real_encoder(tmp_path):
    enc = FrozenDINOv3(VisionEncoderSpec(preset="tiny", image_size=8))
    images = torch.randint(0, 256, (3, 8, 8, 3), generator=torch.Generator().manual_seed(0), dtype=torch.uint8)
    h = enc(images)
    cache = FeatureCache(tmp_path, "ds", encoder_fingerprint(enc))
    cache.put(7, [0, 1, 2], h)
    torch.testing.assert_close(cache.get(7, [0, 1, 2]), h, rtol=0, atol=0)
    other = FrozenDINOv3(VisionEncoderSpec(preset="tiny", image_size=8, seed=1))
    assert FeatureCache(tmp_path, "ds", encoder_fingerprint(other)).get(7, 0) is None
