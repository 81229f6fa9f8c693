import json

import pytest
import torch
import torch.nn.functional as F

from wamcore.specs import SpecError
from wamcore.vision import FrozenDINOv3, VisionEncoderSpec, encoder_fingerprint, save_tiny_checkpoint
from wamcore.vision.encoder import IMAGENET_MEAN, IMAGENET_STD


def _images(b=2, h=20, w=24, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, h, w, 3), generator=g, dtype=torch.uint8)


def test_shapes_and_properties():
    enc = FrozenDINOv3(VisionEncoderSpec(preset="tiny", image_size=16))
    h = enc(_images())
    assert enc.num_tokens == 64 and enc.feature_dim == 32
    assert h.shape == (2, 64, 32) and h.dtype == torch.float32
    # non-affine layer norm: every token has zero mean and unit variance
    assert torch.allclose(h.mean(-1), torch.zeros(2, 64), atol=1e-5)
    var = h.var(-1, unbiased=False)  # slightly below 1: eps matters for the small random-init activations
    assert (var > 0.9).all() and (var <= 1.0).all()


def test_second_to_last_hidden_state_patch_tokens_only():
    enc = FrozenDINOv3(VisionEncoderSpec(preset="tiny", image_size=16))
    images = _images(h=16, w=16)
    # manual computation straight from the transformers model
    x = images.permute(0, 3, 1, 2).float() / 255.0
    x = (x - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    with torch.no_grad():
        out = enc.model(pixel_values=x, output_hidden_states=True)
    assert len(out.hidden_states) == 3  # embeddings + 2 layers
    prefix = 1 + enc.model.config.num_register_tokens
    want = F.layer_norm(out.hidden_states[-2][:, prefix:], (32,), eps=enc.spec.norm_eps)
    got = enc(images)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
    # and it is not the last hidden state nor the final-normed output
    last = F.layer_norm(out.hidden_states[-1][:, prefix:], (32,), eps=enc.spec.norm_eps)
    assert (got - last).abs().max() > 1e-2


def test_frozen_no_grad_and_eval_after_train():
    enc = FrozenDINOv3(VisionEncoderSpec(preset="tiny"))
    assert not any(p.requires_grad for p in enc.parameters())
    enc.train()
    assert not enc.training and not any(m.training for m in enc.modules())
    h = enc(_images())
    assert not h.requires_grad and h.grad_fn is None


def test_resize_and_bad_input():
    enc = FrozenDINOv3(VisionEncoderSpec(preset="tiny", image_size=8))
    assert enc(_images(h=31, w=17)).shape == (2, 16, 32)
    with pytest.raises(ValueError, match="uint8"):
        enc(torch.zeros(1, 8, 8, 3))
    with pytest.raises(ValueError, match=r"\(B, H, W, 3\)"):
        enc(torch.zeros(1, 3, 8, 8, dtype=torch.uint8))
    with pytest.raises(SpecError, match="not divisible by the patch size"):
        FrozenDINOv3(VisionEncoderSpec(preset="tiny", image_size=15))


def test_spec_validation():
    with pytest.raises(ValueError, match="exactly one"):
        VisionEncoderSpec()
    with pytest.raises(ValueError, match="exactly one"):
        VisionEncoderSpec(preset="tiny", model="x")
    with pytest.raises(ValueError, match="extra"):
        VisionEncoderSpec(preset="tiny", colour=1)


def test_from_pretrained_folder_reads_preprocessor(tmp_path):
    mean, std = (0.5, 0.4, 0.3), (0.2, 0.25, 0.3)
    folder = save_tiny_checkpoint(tmp_path / "dino", image_size=12, seed=3, image_mean=mean, image_std=std)
    assert json.loads((folder / "config.json").read_text())["model_type"] == "dinov3_vit"
    assert (folder / "model.safetensors").is_file()
    enc = FrozenDINOv3(VisionEncoderSpec(model=str(folder)))
    assert enc.image_size == 12 and enc.num_tokens == 36
    assert torch.allclose(enc.mean.flatten(), torch.tensor(mean))
    assert torch.allclose(enc.std.flatten(), torch.tensor(std))
    # same weights as a freshly seeded tiny model, so from_pretrained loaded them
    tiny = FrozenDINOv3(VisionEncoderSpec(preset="tiny", image_size=12, seed=3))
    assert enc.weights_digest() == tiny.weights_digest()
    assert encoder_fingerprint(enc) != encoder_fingerprint(tiny)  # spec/preprocessing differ
    with pytest.raises(FileExistsError):
        save_tiny_checkpoint(folder)


def test_fingerprint_tracks_weights_and_spec():
    a = FrozenDINOv3(VisionEncoderSpec(preset="tiny", seed=0))
    b = FrozenDINOv3(VisionEncoderSpec(preset="tiny", seed=0))
    c = FrozenDINOv3(VisionEncoderSpec(preset="tiny", seed=1))
    d = FrozenDINOv3(VisionEncoderSpec(preset="tiny", seed=0, feature_layer=-1))
    assert encoder_fingerprint(a) == encoder_fingerprint(b)
    assert len({encoder_fingerprint(x) for x in (a, c, d)}) == 3
    with torch.no_grad():
        next(b.parameters()).add_(1e-3)
    assert encoder_fingerprint(a) != encoder_fingerprint(b)


def test_attention_implementations_agree_and_bf16():
    images = _images(h=16, w=16)
    sdpa = FrozenDINOv3(VisionEncoderSpec(preset="tiny"))
    eager = FrozenDINOv3(VisionEncoderSpec(preset="tiny", attn_implementation="eager"))
    assert eager.model.config._attn_implementation == "eager"
    torch.testing.assert_close(eager(images), sdpa(images), atol=1e-5, rtol=1e-5)
    bf16 = FrozenDINOv3(VisionEncoderSpec(preset="tiny", dtype="bfloat16"))
    assert bf16.model.dtype == torch.bfloat16
    out = bf16(images)
    assert out.dtype == torch.float32 and (out - sdpa(images)).abs().max() < 0.1


def test_preset_patch_size_keeps_the_tokens_at_twice_the_resolution():
    coarse = FrozenDINOv3(VisionEncoderSpec(preset="tiny", image_size=24))
    fine = FrozenDINOv3(VisionEncoderSpec(preset="tiny", image_size=48, preset_patch_size=4))
    assert coarse.num_tokens == fine.num_tokens == 144
    assert fine.model.config.patch_size == 4 and fine.image_size == 48
    assert encoder_fingerprint(coarse) != encoder_fingerprint(fine)
    assert fine(_images(h=48, w=48)).shape == (2, 144, 32)
    with pytest.raises(ValueError, match="preset_patch_size only applies to a preset"):
        VisionEncoderSpec(model="facebook/dinov3-vits16-pretrain-lvd1689m", preset_patch_size=4)
    with pytest.raises(SpecError, match="not divisible by the patch size 4"):
        FrozenDINOv3(VisionEncoderSpec(preset="tiny", image_size=30, preset_patch_size=4))
