"""Two-stage training: overfitting, exact resume, backbone swap, bad input."""

import json

import pytest
import torch
from safetensors.torch import load_file

from wamcore.data.lerobot import DatasetError
from wamcore.data.windows import collate
from wamcore.train.checkpoint import CheckpointError, load_into, open_checkpoint
from wamcore.train.loop import checkpoints, train
from wamcore.train.stages import Stage1Runner, Stage2Runner
from wamcore.world.model import stage1_loss



def _fixed_batch(runner, run, n):
    model = runner.build(run, run.stage(runner.kind))
    ds, _ = runner.datasets(run)
    return model, collate([ds[i] for i in range(0, len(ds), max(1, len(ds) // n))][:n])


def test_stage1_overfits_a_fixed_batch(synthetic_dataset, run_factory, tmp_path):
    run = run_factory(synthetic_dataset, tmp_path)
    runner = Stage1Runner()
    model, batch = _fixed_batch(runner, run, 8)
    # the encoder is frozen: encode the fixed pairs once, then train teacher, decoder, state head
    h_t, h_f, *_ = model.posterior_and_prediction(batch, eps=None)
    h_t, h_f = h_t.detach(), h_f.detach()
    world = model.world
    eps = torch.randn(8, world.spec.latent_dim, generator=torch.Generator().manual_seed(0))
    opt = torch.optim.AdamW(runner.optimizer_groups(model, run.stage1)[0]["params"], lr=2e-3)
    history = []
    for _ in range(150):
        post = world.teacher(h_t, h_f)
        z = post.mu + torch.exp(0.5 * post.logvar) * eps
        delta = batch["delta_state"]
        parts = stage1_loss(world.decoder(h_t, z), h_f, world.state_head(batch["state"], z), delta,
                            torch.ones_like(delta, dtype=torch.bool), post.mu, post.logvar, world.spec)
        opt.zero_grad()
        parts["total"].backward()
        opt.step()
        # what is fitted: the free-bits KL floor (kl_free_bits x latent_dim x beta_kl) is a constant
        history.append(float((parts["future"] + world.spec.lambda_state * parts["state"]).detach()))
    assert history[-1] < history[0] / 10, history[::25]


def test_stage2_overfits_a_fixed_batch(synthetic_dataset, run_factory, tmp_path):
    run = run_factory(synthetic_dataset, tmp_path, adapter="qwen3vl")  # the fastest tiny backbone on CPU
    runner = Stage2Runner()
    policy, batch = _fixed_batch(runner, run, 2)
    from wamcore.policy.model import Stage2Batch

    s2 = Stage2Batch.from_collated(batch)
    e = policy.config.expert
    gen = torch.Generator().manual_seed(0)
    n = policy.config.loss.num_noise_samples
    noise = torch.randn(2 * n, e.horizon, e.action_dim, generator=gen)
    t = torch.rand(2 * n, generator=gen)
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=3e-3)
    history = []
    for _ in range(40):
        losses = policy.stage2_losses(s2, noise=noise, time=t)
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
        history.append(float(losses["loss"]))
    assert history[-1] < history[0] / 10, history[::10]


def _tensors(path):
    return load_file(str(path / "model.safetensors")), load_file(str(path / "optimizer.safetensors"))


def test_stage2_resume_equals_uninterrupted_run_bitwise(synthetic_dataset, run_factory, tmp_path):
    straight = run_factory(synthetic_dataset, tmp_path / "straight")
    train(straight, Stage2Runner(), progress=False)
    broken = run_factory(synthetic_dataset, tmp_path / "broken")
    # three steps, then an "interruption": step 3 was never checkpointed and is redone
    train(broken, Stage2Runner(), progress=False, stop_after=3)
    assert [p.name for p in checkpoints(tmp_path / "broken" / "stage2")] == ["step-00000002"]
    train(broken, Stage2Runner(), progress=False)
    a = checkpoints(tmp_path / "straight" / "stage2")[-1]
    b = checkpoints(tmp_path / "broken" / "stage2")[-1]
    assert a.name == b.name == "step-00000004"
    (wa, oa), (wb, ob) = _tensors(a), _tensors(b)
    assert wa.keys() == wb.keys() and oa.keys() == ob.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
    for k in oa:
        assert torch.equal(oa[k], ob[k]), k
    steps = [json.loads(x)["step"] for x in (tmp_path / "broken" / "stage2" / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]
    meta = open_checkpoint(b, kind="stage2").meta
    for field in ("noise_at", "num_integration_steps"):
        assert field in meta["policy"]["expert"]
    assert meta["policy"]["action"]["control_rate_hz"] == 20.0 and meta["policy"]["action"]["horizon"] == 8
    assert (tmp_path / "broken" / "stage2" / "run_config.json").is_file()
    assert "torch" in json.loads((tmp_path / "broken" / "stage2" / "versions.json").read_text())


@pytest.mark.parametrize("adapter", ["qwen3vl", "qwen35", "minicpmv"])
def test_swapping_the_backbone_in_config_trains_stage2(synthetic_dataset, run_factory, tmp_path, adapter):
    run = run_factory(synthetic_dataset, tmp_path, adapter=adapter, stage2={"steps": 2})
    reference = run_factory(synthetic_dataset, tmp_path, adapter="qwen35", stage2={"steps": 2}).model_dump(mode="json")
    mine = run.model_dump(mode="json")
    # the configs differ in the backbone's adapter (and the derived name) only
    reference["policy"]["backbone"]["adapter"] = adapter
    reference["policy"]["name"] = mine["policy"]["name"]
    assert reference == mine
    result = train(run, Stage2Runner(), progress=False)
    assert result.last_metrics["step"] == 2 and torch.isfinite(torch.tensor(result.last_metrics["loss"]))


def test_stage2_starts_from_the_stage1_world_model(synthetic_dataset, run_factory, tmp_path):
    run = run_factory(synthetic_dataset, tmp_path, stage1={"steps": 2})
    s1 = train(run, Stage1Runner(), progress=False).final_checkpoint
    run2 = run_factory(synthetic_dataset, tmp_path, stage1={"steps": 2}, stage2={"init_from": str(s1)})
    runner = Stage2Runner()
    policy = runner.build(run2, run2.stage2)
    saved = load_file(str(s1 / "model.safetensors"))
    for k, v in policy.world.state_dict().items():
        assert torch.equal(saved["world." + k], v), k
    assert not any(p.requires_grad for p in policy.world.teacher.parameters())
    assert all(p.requires_grad for p in policy.world.decoder.parameters())


def test_a_stage1_checkpoint_older_than_a_spec_field_still_starts_stage2(synthetic_dataset, run_factory, tmp_path):
    # a checkpoint written before vision.preset_patch_size existed: the field reads as its default
    run = run_factory(synthetic_dataset, tmp_path, stage1={"steps": 1, "checkpoint_every": 1})
    s1 = train(run, Stage1Runner(), progress=False).final_checkpoint
    cfg_file = s1 / "config.json"
    cfg = json.loads(cfg_file.read_text())
    section = cfg["policy"] if "policy" in cfg else cfg
    del section["vision"]["preset_patch_size"]
    cfg_file.write_text(json.dumps(cfg))
    run2 = run_factory(synthetic_dataset, tmp_path, stage1={"steps": 1}, stage2={"init_from": str(s1)})
    policy = Stage2Runner().build(run2, run2.stage2)
    saved = load_file(str(s1 / "model.safetensors"))
    assert all(torch.equal(saved["world." + k], v) for k, v in policy.world.state_dict().items())
    # a real difference is still an error naming the field
    section["vision"]["image_size"] = section["vision"]["image_size"] + 8
    cfg_file.write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match=r"config.json: policy.vision differs from this config in \['image_size'\]"):
        Stage2Runner().build(run2, run2.stage2)
    section["vision"]["feature_layer"] = "last"
    cfg_file.write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match=r"policy.vision is not a valid VisionEncoderSpec"):
        Stage2Runner().build(run2, run2.stage2)


def test_data_that_contradicts_the_config_is_an_error_naming_the_field(synthetic_dataset, run_factory, tmp_path):
    run = run_factory(synthetic_dataset, tmp_path)
    data = run.model_dump(mode="json")
    data["policy"]["action"].update(control_rate_hz=10.0, chunk_duration_s=0.8)
    from wamcore.train.config import RunConfig

    with pytest.raises(DatasetError, match=r"info.json: fps is 20.*action.control_rate_hz=10.0"):
        Stage2Runner().build(RunConfig.model_validate(data), run.stage2)
    data = run.model_dump(mode="json")
    data["policy"]["action"]["action_dim"] = 6
    data["policy"]["expert"]["action_dim"] = 6
    with pytest.raises(DatasetError, match=r"features.action.shape is \[7\].*action.action_dim=6"):
        Stage2Runner().build(RunConfig.model_validate(data), run.stage2)


def test_checkpoint_from_another_architecture_is_an_error_naming_the_file(synthetic_dataset, run_factory, tmp_path):
    run = run_factory(synthetic_dataset, tmp_path, stage2={"steps": 1, "checkpoint_every": 1})
    ckpt = train(run, Stage2Runner(), progress=False).final_checkpoint
    other = Stage2Runner().build(run_factory(synthetic_dataset, tmp_path / "o", adapter="minicpmv"), run.stage2)
    with pytest.raises(CheckpointError, match=r"model.safetensors: does not fit this architecture"):
        load_into(other, open_checkpoint(ckpt).weights(), ckpt / "model.safetensors")


def test_an_expert_without_state_trains_from_a_stage1_that_read_it(synthetic_dataset, run_factory, tmp_path):
    """policy.expert.state_dim 0 is a stage-2 lever: stage 1 (the world model, which reads the
    state) is reused as is, the expert trains without a state input, and the saved policy loads."""
    from wamcore.export.loader import load_policy

    run = run_factory(synthetic_dataset, tmp_path, stage1={"steps": 2})
    s1 = train(run, Stage1Runner(), progress=False).final_checkpoint
    run2 = run_factory(synthetic_dataset, tmp_path, stage1={"steps": 2},
                       stage2={"steps": 2, "init_from": str(s1), "output_dir": str(tmp_path / "nostate")})
    data = run2.model_dump(mode="json")
    data["policy"]["expert"]["state_dim"] = 0
    run2 = type(run2).model_validate(data)
    result = train(run2, Stage2Runner(), progress=False)
    assert torch.isfinite(torch.tensor(result.last_metrics["flow"]))
    saved = load_file(str(result.final_checkpoint / "model.safetensors"))
    assert not any(k.startswith("expert.state_in") for k in saved)
    assert any(k.startswith("world.state_head") for k in saved)
    loaded = load_policy(result.final_checkpoint)
    assert loaded.policy.config.expert.state_dim == 0 and loaded.policy.expert.state_in is None
