"""Stage-2 image augmentation: a real shift of the content, the same for a sample's views and its
future frame, drawn per step so resume repeats it, off unless configured, and a shift the
images cannot take is an error naming the field."""

import pytest
import torch

from wamcore.policy.config import ConfigError
from wamcore.train.config import AugmentSpec
from wamcore.train.loop import StepNoise
from wamcore.train.stages import Stage2Runner, augment_batch, jitter_images, shift_images


def _images(b=2, h=12, w=10):
    g = torch.Generator().manual_seed(0)
    return torch.randint(0, 256, (b, h, w, 3), generator=g, dtype=torch.uint8)


def test_shift_moves_the_content_by_the_offset():
    x = _images()
    pad = 3
    out = shift_images(x, torch.tensor([[pad, pad], [1, 5]]), pad)
    assert out.dtype == torch.uint8 and out.shape == x.shape
    assert torch.equal(out[0], x[0])  # offset (pad, pad): no move
    # offset (1, 5): content moves down by 2 and left by 2; interior pixels equal
    assert torch.equal(out[1, 2:, :-2], x[1, :-2, 2:])


def test_jitter_scales_brightness_and_contrast():
    x = torch.full((1, 4, 4, 3), 100, dtype=torch.uint8)
    assert torch.equal(jitter_images(x, torch.tensor([[1.0, 1.0]])), x)
    assert int(jitter_images(x, torch.tensor([[1.2, 1.0]]))[0, 0, 0, 0]) == 120


def test_augment_batch_shifts_views_and_future_alike(synthetic_dataset, run_factory, tmp_path):
    from wamcore.data.windows import collate
    from wamcore.policy.model import Stage2Batch

    run = run_factory(synthetic_dataset, tmp_path)
    runner = Stage2Runner()
    runner.build(run, run.stage2)
    ds, _ = runner.datasets(run)
    s2 = Stage2Batch.from_collated(collate([ds[0], ds[5]]))
    aug = AugmentSpec(random_shift=2)
    noise = StepNoise(0, 3, 2, 0, 2, torch.device("cpu"))
    u = noise.uniform(2)
    out = augment_batch(s2, aug, u, torch.zeros(2, 2))
    offsets = (u * 5).floor().long()
    for view, x in s2.obs.images.items():
        assert torch.equal(out.obs.images[view], shift_images(x, offsets, 2))
    assert torch.equal(out.future_image, shift_images(s2.future_image, offsets, 2))
    assert out.obs.instructions == s2.obs.instructions and torch.equal(out.actions, s2.actions)
    # the same step draws the same shifts (resume repeats them); another step others
    assert torch.equal(StepNoise(0, 3, 2, 0, 2, torch.device("cpu")).uniform(2), u)


def test_augmentation_changes_training_only_when_configured(synthetic_dataset, run_factory, tmp_path):
    from wamcore.train.loop import train

    plain = train(run_factory(synthetic_dataset, tmp_path / "a"), Stage2Runner(), progress=False).last_metrics
    again = train(run_factory(synthetic_dataset, tmp_path / "b"), Stage2Runner(), progress=False).last_metrics
    shifted = train(run_factory(synthetic_dataset, tmp_path / "c", stage2={"augment": {"random_shift": 3}}),
                    Stage2Runner(), progress=False).last_metrics
    assert plain["loss"] == again["loss"]
    assert shifted["loss"] != plain["loss"]


def test_a_shift_the_images_cannot_take_is_an_error_naming_the_field(synthetic_dataset, run_factory, tmp_path):
    run = run_factory(synthetic_dataset, tmp_path, stage2={"augment": {"random_shift": 16}})
    with pytest.raises(ConfigError, match="stage2.augment.random_shift=16"):
        Stage2Runner().build(run, run.stage2)
    with pytest.raises(ValueError, match="color_jitter"):
        AugmentSpec(color_jitter=1.5)


def test_color_jitter_scales_every_view_and_the_future_alike(synthetic_dataset, run_factory, tmp_path):
    from wamcore.data.windows import collate
    from wamcore.policy.model import Stage2Batch

    run = run_factory(synthetic_dataset, tmp_path)
    runner = Stage2Runner()
    runner.build(run, run.stage2)
    ds, _ = runner.datasets(run)
    s2 = Stage2Batch.from_collated(collate([ds[0], ds[5]]))
    u = torch.tensor([[0.9, 0.1], [0.2, 0.75]])
    out = augment_batch(s2, AugmentSpec(color_jitter=0.3), torch.zeros(2, 2), u)
    factors = 1.0 + 0.3 * (2.0 * u - 1.0)  # brightness 1.24 / 0.82, contrast 0.76 / 1.15
    for view, x in s2.obs.images.items():
        assert torch.equal(out.obs.images[view], jitter_images(x, factors))
        assert not torch.equal(out.obs.images[view], x)
    assert torch.equal(out.future_image, jitter_images(s2.future_image, factors))
    assert not torch.equal(out.future_image, s2.future_image)


def test_color_jitter_alone_changes_training(synthetic_dataset, run_factory, tmp_path):
    from wamcore.train.loop import train

    plain = train(run_factory(synthetic_dataset, tmp_path / "a"), Stage2Runner(), progress=False).last_metrics
    jittered = train(run_factory(synthetic_dataset, tmp_path / "b", stage2={"augment": {"color_jitter": 0.5}}),
                     Stage2Runner(), progress=False).last_metrics
    assert jittered["loss"] != plain["loss"]


@pytest.mark.parametrize("augment", [{"color_jitter": 0.2}, {"random_shift": 2}])
def test_stage1_augment_is_an_error_naming_the_field(augment, synthetic_dataset, run_factory, tmp_path):
    # stage 1 trains on frozen features and never reads it: accepting it would be a silent no-op
    from wamcore.errors import WamcoreError
    from wamcore.train.config import with_overrides

    with pytest.raises(ValueError, match=r"stage1\.augment"):
        run_factory(synthetic_dataset, tmp_path, stage1={"augment": augment})
    base = run_factory(synthetic_dataset, tmp_path).model_dump(mode="json")
    key, value = next(iter(augment.items()))
    with pytest.raises(WamcoreError, match=r"stage1\.augment"):  # --set's error
        with_overrides(base, [f"stage1.augment.{key}={value}"])
    with_overrides(base, [f"stage2.augment.{key}={value}"])  # where it belongs
