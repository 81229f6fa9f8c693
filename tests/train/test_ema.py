"""train.ema: the moving average is the documented recurrence, resumes exactly, is saved as a
whole state dict beside the raw weights, and evaluation, export and verify take it when the
checkpoint has one (or when asked), while a decay outside (0, 1) is an error naming the field."""

import pytest
import torch
from pydantic import ValidationError
from safetensors.torch import load_file

from wamcore.train.checkpoint import CheckpointError, open_checkpoint
from wamcore.train.config import EmaSpec
from wamcore.train.ema import WeightAverage, decay_at
from wamcore.train.loop import checkpoints, train
from wamcore.train.stages import Stage2Runner


@pytest.mark.parametrize("decay", [0.0, 1.0, 1.5, -0.1])
def test_a_decay_outside_0_1_is_an_error_naming_the_field(decay, synthetic_dataset, run_factory, tmp_path):
    with pytest.raises(ValidationError, match=r"stage2\.ema\.decay"):
        run_factory(synthetic_dataset, tmp_path, stage2={"ema": {"decay": decay}})
    with pytest.raises(ValueError, match="train.ema.decay"):
        WeightAverage({"w": torch.nn.Parameter(torch.zeros(2))}, decay)


def test_the_average_follows_the_recurrence():
    p = torch.nn.Parameter(torch.zeros(3))
    avg = WeightAverage({"w": p}, 0.9, warmup=False)
    expect = torch.zeros(3)
    for n, v in enumerate([1.0, 4.0, -2.0, 0.5]):
        with torch.no_grad():
            p.fill_(v)
        assert avg.update(n) == 0.9
        expect = 0.9 * expect + 0.1 * v
        assert torch.allclose(avg.average["w"], expect)
    # warm-up: update n uses min(decay, (1 + n) / (10 + n))
    assert decay_at(0.999, 0, True) == pytest.approx(0.1) and decay_at(0.999, 10_000, True) == 0.999
    with avg.swapped_in():
        assert torch.allclose(p.detach(), expect)
    assert torch.equal(p.detach(), torch.full((3,), 0.5))


def _trainable(run):
    model = Stage2Runner().build(run, run.stage2)
    return {n for n, p in model.named_parameters() if p.requires_grad}


def test_checkpoints_keep_the_average_and_resume_it_exactly(synthetic_dataset, run_factory, tmp_path):
    ema = {"ema": {"decay": 0.6, "warmup": False}, "checkpoint_every": 1, "keep_checkpoints": 10}
    run = run_factory(synthetic_dataset, tmp_path / "a", stage2=ema)
    train(run, Stage2Runner(), progress=False)
    ckpts = checkpoints(tmp_path / "a" / "stage2")
    assert [c.name for c in ckpts] == [f"step-{k:08d}" for k in (1, 2, 3, 4)]
    trainable = _trainable(run)
    raw = [load_file(str(c / "model.safetensors")) for c in ckpts]
    avg = [load_file(str(c / "ema.safetensors")) for c in ckpts]
    assert set(avg[0]) == set(raw[0])  # a whole state dict
    for k in raw[0]:
        if k in trainable:
            # ema_k = d ema_{k-1} + (1 - d) w_k, from the saved raw weights of each step
            for i in (1, 2, 3):
                want = 0.6 * avg[i - 1][k].float() + 0.4 * raw[i][k].float()
                assert torch.allclose(avg[i][k].float(), want, atol=1e-6), k
        else:
            assert torch.equal(avg[3][k], raw[3][k]), k  # frozen tensors are the model's own
    assert any(not torch.equal(avg[3][k], raw[3][k]) for k in trainable)

    # interrupted after 3 steps, resumed: the same average as the uninterrupted run
    run_b = run_factory(synthetic_dataset, tmp_path / "b", stage2={**ema, "checkpoint_every": 2})
    train(run_b, Stage2Runner(), progress=False, stop_after=3)
    assert checkpoints(tmp_path / "b" / "stage2")[-1].name == "step-00000002"
    train(run_b, Stage2Runner(), progress=False)
    resumed = load_file(str(checkpoints(tmp_path / "b" / "stage2")[-1] / "ema.safetensors"))
    assert all(torch.equal(resumed[k], avg[3][k]) for k in resumed)


def test_loaders_take_the_average_when_it_is_there(synthetic_dataset, run_factory, tmp_path):
    from wamcore.export.export import export_checkpoint
    from wamcore.export.loader import read_manifest
    from wamcore.export.verify import verify_export
    from wamcore.export.loader import load_training_policy

    run = run_factory(synthetic_dataset, tmp_path / "a", stage2={"ema": {"decay": 0.5}})
    ckpt = train(run, Stage2Runner(), progress=False).final_checkpoint
    c = open_checkpoint(ckpt)
    assert c.has_ema and c.resolve_weights("auto") == "ema"
    ema_sd, raw_sd = c.weights("ema"), c.weights("raw")
    auto, _ = load_training_policy(ckpt)
    raw, _ = load_training_policy(ckpt, weights="raw")
    assert all(torch.equal(v, ema_sd[k]) for k, v in auto.state_dict().items())
    assert all(torch.equal(v, raw_sd[k]) for k, v in raw.state_dict().items())

    out = export_checkpoint(ckpt, tmp_path / "export")
    assert out.weights == "ema" and read_manifest(tmp_path / "export").source.weights == "ema"
    exported = load_file(str(tmp_path / "export" / "model.safetensors"))
    assert all(torch.equal(v, ema_sd[k]) for k, v in exported.items())
    assert verify_export(ckpt, tmp_path / "export").ok

    plain = train(run_factory(synthetic_dataset, tmp_path / "b"), Stage2Runner(), progress=False).final_checkpoint
    assert not (plain / "ema.safetensors").exists()
    assert open_checkpoint(plain).resolve_weights("auto") == "raw"
    with pytest.raises(CheckpointError, match="ema.safetensors: missing"):
        load_training_policy(plain, weights="ema")
    with pytest.raises(CheckpointError, match="weights='best'"):
        open_checkpoint(plain).weights("best")


def test_ema_is_off_by_default():
    assert not EmaSpec().enabled and EmaSpec(decay=0.99).enabled


def test_low_precision_averages_resume_from_their_fp32_side_file(tmp_path):
    from safetensors.torch import save_file

    half = torch.nn.Parameter(torch.zeros(3, dtype=torch.bfloat16))
    full = torch.nn.Parameter(torch.zeros(2))
    avg = WeightAverage({"h": half, "f": full}, 0.5, warmup=False)
    avg.average["h"].fill_(0.123456789)  # not representable in bf16
    avg.average["f"].fill_(2.0)
    with avg.swapped_in():
        save_file({"h": half.detach().clone(), "f": full.detach().clone()}, str(tmp_path / "ema.safetensors"))
    save_file({"h": avg.average["h"].clone()}, str(tmp_path / "ema_masters.safetensors"))
    back = WeightAverage({"h": half, "f": full}, 0.5, warmup=False)
    back.load(tmp_path / "ema.safetensors", tmp_path / "ema_masters.safetensors")
    assert torch.equal(back.average["h"], avg.average["h"]) and torch.equal(back.average["f"], avg.average["f"])
    rounded = WeightAverage({"h": half, "f": full}, 0.5, warmup=False)
    rounded.load(tmp_path / "ema.safetensors")
    assert not torch.equal(rounded.average["h"], avg.average["h"])  # bf16 alone loses the average's digits


def test_eval_serve_record_and_the_recipe_load_the_average_by_default(synthetic_dataset, run_factory, tmp_path):
    """load_policy (the recipe's evaluation) and resolve_policy (--policy of eval, serve, record)
    take the moving average unless told otherwise."""
    from wamcore.eval.policies import resolve_policy
    from wamcore.export.loader import load_policy

    ckpt = train(run_factory(synthetic_dataset, tmp_path, stage2={"ema": {"decay": 0.5}}), Stage2Runner(),
                 progress=False).final_checkpoint
    c = open_checkpoint(ckpt)
    ema_sd, raw_sd = c.weights("ema"), c.weights("raw")
    for loaded in (load_policy(ckpt), resolve_policy(str(ckpt))):
        sd = loaded.policy.state_dict()
        assert all(torch.equal(v, ema_sd[k]) for k, v in sd.items())
        assert any(not torch.equal(v, raw_sd[k]) for k, v in sd.items())
    sd = load_policy(ckpt, weights="raw").policy.state_dict()
    assert all(torch.equal(v, raw_sd[k]) for k, v in sd.items())


def test_stage1_ema_is_an_error_naming_the_field(synthetic_dataset, run_factory, tmp_path):
    # stage 2 starts from stage 1's raw weights: an average there would be kept for nothing
    from wamcore.errors import WamcoreError
    from wamcore.train.config import with_overrides

    with pytest.raises(ValidationError, match=r"stage1\.ema\.decay"):
        run_factory(synthetic_dataset, tmp_path, stage1={"ema": {"decay": 0.99}})
    base = run_factory(synthetic_dataset, tmp_path).model_dump(mode="json")
    with pytest.raises(WamcoreError, match=r"stage1\.ema\.decay"):  # --set's error
        with_overrides(base, ["stage1.ema.decay=0.99"])
    assert with_overrides(base, ["stage2.ema.decay=0.99"]).stage2.ema.enabled
