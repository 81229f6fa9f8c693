"""Training runs that would otherwise be silently wrong: bf16 weights that never move, a
camera view missing at one end, stage 2 against a random teacher, a resume with another
config, stop_after=0, and a metrics log that a crash can damage."""

import json
import os

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors.torch import load_file

from wamcore.cli.main import main as cli_main
from wamcore.data.lerobot import LIBERO_WRIST, DatasetError, LeRobotWriter, libero_features
from wamcore.data.synthetic import synthetic_episode
from wamcore.policy.config import ConfigError
from wamcore.specs import SpecError
from wamcore.train.config import RunConfig
from wamcore.train.loop import _truncate_metrics, checkpoints, train
from wamcore.train.precision import MasterWeights
from wamcore.train.stages import Stage1Runner, Stage2Runner


def _with(run: RunConfig, **paths) -> RunConfig:
    """A copy of ``run`` with dotted fields replaced: _with(run, **{"policy.backbone.dtype": "bfloat16"})."""
    data = run.model_dump(mode="json")
    for dotted, value in paths.items():
        *parents, last = dotted.split(".")
        node = data
        for p in parents:
            node = node[p]
        node[last] = value
    return RunConfig.model_validate(data)


# --------------------------------------------------------------------------- bf16 master weights


@settings(max_examples=25, deadline=None)
@given(shape=st.lists(st.integers(1, 5), min_size=1, max_size=3), seed=st.integers(0, 2**31 - 1),
       steps=st.integers(1, 12), lr=st.sampled_from([1e-5, 1e-4, 1e-3]), wd=st.sampled_from([0.0, 0.01]))
def test_master_weights_step_exactly_as_fp32_adamw(shape, seed, steps, lr, wd):
    gen = torch.Generator().manual_seed(seed)
    init = (1.0 + torch.randn(shape, generator=gen)).to(torch.bfloat16)
    grads = [torch.randn(shape, generator=gen).to(torch.bfloat16) for _ in range(steps)]
    ref = torch.nn.Parameter(init.float())
    ref_opt = torch.optim.AdamW([ref], lr=lr, weight_decay=wd)
    p = torch.nn.Parameter(init.clone())
    masters = MasterWeights([{"params": [p], "lr": lr}], {id(p): "w"})
    opt = torch.optim.AdamW(masters.groups, lr=lr, weight_decay=wd)
    for g in grads:
        ref.grad = g.float()
        ref_opt.step()
        p.grad = g.clone()
        masters.grads_to_masters()
        opt.step()
        opt.zero_grad(set_to_none=True)
        masters.masters_to_model()
    assert p.dtype == torch.bfloat16 and p.grad is None
    assert torch.equal(masters.by_name["w"].detach(), ref.detach())  # the fp32 run, bit for bit
    assert torch.equal(p.detach(), ref.detach().to(torch.bfloat16))  # the model holds its rounding


def test_bf16_adamw_alone_loses_small_updates():
    # why the masters exist: the reproduction (1.0 stays 1.0; fp32 gives ~0.999)
    w = torch.nn.Parameter(torch.ones(4, dtype=torch.bfloat16))
    opt = torch.optim.AdamW([w], lr=1e-4)
    for _ in range(10):
        w.grad = torch.ones_like(w)
        opt.step()
    assert torch.equal(w.detach(), torch.ones(4, dtype=torch.bfloat16))


def _ones_initialised(run: RunConfig) -> list[str]:
    """bf16 trainable adapter weights that start at exactly 1.0 (the norm scales)."""
    torch.manual_seed(0)
    model = Stage2Runner().build(run, run.stage2)
    return [n for n, p in model.named_parameters()
            if p.requires_grad and p.dtype == torch.bfloat16 and bool((p == 1).all())]


def test_bf16_training_moves_weights_as_fp32_does(synthetic_dataset, run_factory, tmp_path):
    stage2 = {"steps": 5, "checkpoint_every": 2, "optim": {"lr_backbone": 1e-3}}
    base = run_factory(synthetic_dataset, tmp_path / "fp32", adapter="qwen3vl", stage2=stage2)
    fp32 = train(base, Stage2Runner(), progress=False)
    bf16_run = _with(run_factory(synthetic_dataset, tmp_path / "bf16", adapter="qwen3vl", stage2=stage2),
                     **{"policy.backbone.dtype": "bfloat16"})
    names = _ones_initialised(bf16_run)
    assert len(names) >= 4
    bf16 = train(bf16_run, Stage2Runner(), progress=False)
    w16 = bf16.model.state_dict()
    w32 = fp32.model.state_dict()
    moved_16 = torch.cat([(w16[n].float() - 1).abs().flatten() for n in names])
    moved_32 = torch.cat([(w32[n] - 1).abs().flatten() for n in names])
    assert moved_16.mean() > 0.5 * moved_32.mean() > 0  # plain bf16 AdamW leaves every one at 1.0
    masters = load_file(str(bf16.final_checkpoint / "optimizer.safetensors"))
    gap = torch.cat([(masters[n + "::master"] - w32[n]).abs().flatten() for n in names])
    assert gap.mean() < 0.25 * moved_32.mean()  # the masters follow the fp32 run (bf16 compute noise)
    saved = load_file(str(bf16.final_checkpoint / "model.safetensors"))
    for n in names:
        assert saved[n].dtype == torch.bfloat16 and torch.equal(saved[n], masters[n + "::master"].to(torch.bfloat16))

    # an interrupted bf16 run resumes exactly: the masters come back from the checkpoint
    broken = _with(run_factory(synthetic_dataset, tmp_path / "broken", adapter="qwen3vl", stage2=stage2),
                   **{"policy.backbone.dtype": "bfloat16"})
    train(broken, Stage2Runner(), progress=False, stop_after=3)
    resumed = train(broken, Stage2Runner(), progress=False)
    a = load_file(str(resumed.final_checkpoint / "optimizer.safetensors"))
    assert a.keys() == masters.keys()
    for k in a:
        assert torch.equal(a[k], masters[k]), k


# --------------------------------------------------------------------------- the observation contract


@pytest.fixture(scope="module")
def main_only_dataset(tmp_path_factory):
    """The synthetic dataset without the wrist camera."""
    root = tmp_path_factory.mktemp("mainonly") / "ds"
    writer = LeRobotWriter(root, fps=20, features=libero_features(32, wrist=False), robot_type="synthetic",
                           resume=False)
    for i, n in enumerate((24, 28)):
        ep = synthetic_episode(n, 32, seed=i)
        ep.pop(LIBERO_WRIST)
        writer.add_episode(ep, task="put the red disc on the left", key=f"m/{i}")
    return writer.finalize()


@pytest.mark.parametrize("runner", [Stage2Runner, Stage1Runner])
def test_a_configured_view_the_dataset_lacks_is_an_error_naming_it(main_only_dataset, run_factory, tmp_path, runner):
    run = run_factory(main_only_dataset, tmp_path)
    if runner is Stage1Runner:  # stage 1 reads the main view only: nothing is missing
        runner().build(run, run.stage1)
        return
    with pytest.raises(DatasetError, match=r"lacks the camera\(s\) \['observation.images.wrist_image'\] of policy "
                                           r"views.wrist"):
        runner().build(run, run.stage2)
    # a config that names only the views the data has trains
    only_main = _with(run, **{"policy.views": {"main": "observation.images.image"}})
    runner().build(only_main, only_main.stage2)


def test_a_view_the_adapter_does_not_read_is_an_error(synthetic_dataset, run_factory, tmp_path):
    run = _with(run_factory(synthetic_dataset, tmp_path),
                **{"policy.views": {"main": "observation.images.image", "side": "observation.images.wrist_image"}})
    with pytest.raises(SpecError, match=r"policy.views has \['side'\], which adapter 'qwen35' does not read"):
        Stage2Runner().build(run, run.stage2)


@pytest.mark.parametrize("image_size", [None, 24])
def test_every_checkpoint_saves_the_contract(synthetic_dataset, run_factory, tmp_path, image_size):
    run = run_factory(synthetic_dataset, tmp_path, stage1={"steps": 1, "checkpoint_every": 1},
                      stage2={"steps": 1, "checkpoint_every": 1}, image_size=image_size)
    hw = [image_size or 32] * 2
    for runner, views in ((Stage1Runner(), ["main"]), (Stage2Runner(), ["main", "wrist"])):
        meta = json.loads((train(run, runner, progress=False).final_checkpoint / "config.json").read_text())
        obs = meta["policy"]["observation"]
        assert sorted(obs["views"]) == views and all(obs["image_hw"][v] == hw for v in views)
        assert obs["resize"] == ("bilinear_square" if image_size else "none")
        assert obs["state_key"] == "observation.state" and obs["action_key"] == "action"
        assert obs["normalization_keys"] == ["action", "observation.state"]
        assert meta["train"]["allow_random_teacher"] is (runner.kind == "stage2")


def test_a_contract_that_contradicts_its_config_is_an_error():
    from wamcore.policy.config import PolicyConfig
    from wamcore.policy.presets import tiny_policy_config

    data = tiny_policy_config("qwen35").model_dump(mode="json")
    data["observation"] = {"views": {"main": "observation.images.other"}, "image_hw": {"main": [32, 32]},
                           "resize": "none", "action_key": "action", "action_dim": 7, "state_key": "observation.state",
                           "state_dim": 8, "normalization": "mean_std",
                           "normalization_keys": ["action", "observation.state"]}
    with pytest.raises(ConfigError, match=r"observation.views\['main'\]='observation.images.other' contradicts"):
        PolicyConfig.from_dict(data)


# --------------------------------------------------------------------------- stage 2 needs stage 1


def test_stage2_without_init_from_is_an_error_naming_the_field(synthetic_dataset, run_factory, tmp_path):
    run = run_factory(synthetic_dataset, tmp_path, stage2={"allow_random_teacher": False})
    with pytest.raises(ConfigError, match=r"stage2.init_from is not set.*stage2.allow_random_teacher: true"):
        Stage2Runner().build(run, run.stage2)


def test_cli_trains_stage1_then_stage2_from_it(synthetic_dataset, run_factory, tmp_path, capsys):
    s1_ckpt = tmp_path / "stage1" / "checkpoints" / "step-00000002"
    run = run_factory(synthetic_dataset, tmp_path, stage1={"steps": 2},
                      stage2={"steps": 1, "allow_random_teacher": False, "init_from": str(s1_ckpt)})
    cfg = tmp_path / "run.json"
    cfg.write_text(json.dumps(run.model_dump(mode="json")))
    assert cli_main(["train", "stage1", "--config", str(cfg), "--no-progress"]) == 0
    assert cli_main(["train", "stage2", "--config", str(cfg), "--no-progress"]) == 0
    meta = json.loads((tmp_path / "stage2" / "checkpoints" / "step-00000001" / "config.json").read_text())
    assert meta["train"]["init_from"] == str(s1_ckpt) and meta["train"]["allow_random_teacher"] is False
    assert "stage2: finished at step 1" in capsys.readouterr().out


# --------------------------------------------------------------------------- resume


def test_resume_with_another_config_is_refused_naming_the_fields(synthetic_dataset, run_factory, tmp_path):
    run = run_factory(synthetic_dataset, tmp_path, stage2={"steps": 4})
    train(run, Stage2Runner(), progress=False, stop_after=2)
    changed = run_factory(synthetic_dataset, tmp_path, stage2={"steps": 4, "optim": {"lr_expert": 1e-3}})
    with pytest.raises(ConfigError, match=r"step-00000002/config.json: cannot resume.*"
                                          r"train.optim.lr_expert: 0.0001 -> 0.001.*allow_config_change"):
        train(changed, Stage2Runner(), progress=False)
    assert json.loads((tmp_path / "stage2" / "run_config.json").read_text()) == run.model_dump(mode="json")
    # fields that do not change what is computed may differ
    train(run_factory(synthetic_dataset, tmp_path, stage2={"steps": 4, "log_every": 3}), Stage2Runner(),
          progress=False, stop_after=0)
    # an explicit override continues and is recorded with the run
    result = train(changed, Stage2Runner(), progress=False, allow_config_change=True)
    assert result.last_metrics["step"] == 4
    (rec,) = [json.loads(x) for x in (tmp_path / "stage2" / "config_changes.jsonl").read_text().splitlines()]
    assert rec["step"] == 2 and rec["changed"] == {"train.optim.lr_expert": [1e-4, 1e-3]}
    assert json.loads((tmp_path / "stage2" / "run_config.json").read_text()) == changed.model_dump(mode="json")


def test_allowed_optimiser_change_is_applied_on_resume(synthetic_dataset, run_factory, tmp_path):
    # the saved optimiser state must not bring back the saved lr, weight decay, betas and eps
    run = run_factory(synthetic_dataset, tmp_path, stage2={"steps": 4})
    train(run, Stage2Runner(), progress=False, stop_after=2)
    new = {"lr_backbone": 2e-3, "lr_expert": 1e-3, "lr_world": 4e-3, "lr_mapper": 5e-3, "weight_decay": 0.2,
           "betas": [0.8, 0.9], "eps": 1e-6}
    changed = run_factory(synthetic_dataset, tmp_path, stage2={"steps": 4, "optim": new})
    train(changed, Stage2Runner(), progress=False, allow_config_change=True)
    side = json.loads((tmp_path / "stage2" / "checkpoints" / "step-00000004" / "optimizer.json").read_text())
    want_lr = {"adapter": 2e-3, "expert": 1e-3, "world": 4e-3, "mapper": 5e-3}
    assert {g["name"] for g in side["param_groups"]} <= set(want_lr) and side["param_groups"]
    for g in side["param_groups"]:
        assert g["base_lr"] == g["lr"] == want_lr[g["name"]], g["name"]
        assert (g["weight_decay"], list(g["betas"]), g["eps"]) == (0.2, [0.8, 0.9], 1e-6), g["name"]
    rows = [json.loads(x) for x in (tmp_path / "stage2" / "metrics.jsonl").read_text().splitlines()]
    assert [r["lr"] for r in rows if r["step"] > 2] == [want_lr[side["param_groups"][0]["name"]]] * 2


def test_resume_override_from_the_cli_and_the_config(synthetic_dataset, run_factory, tmp_path, capsys):
    run = run_factory(synthetic_dataset, tmp_path, stage2={"steps": 3, "checkpoint_every": 1})
    train(run, Stage2Runner(), progress=False, stop_after=1)
    cfg = tmp_path / "run.json"
    changed = run_factory(synthetic_dataset, tmp_path, stage2={"steps": 3, "checkpoint_every": 1,
                                                               "optim": {"grad_clip": 0.5}})
    cfg.write_text(json.dumps(changed.model_dump(mode="json")))
    capsys.readouterr()
    assert cli_main(["train", "stage2", "--config", str(cfg), "--no-progress"]) == 2  # the CLI's error boundary
    assert "train.optim.grad_clip: 1.0 -> 0.5" in capsys.readouterr().err
    assert cli_main(["train", "stage2", "--config", str(cfg), "--no-progress", "--allow-config-change"]) == 0
    in_config = run_factory(synthetic_dataset, tmp_path, stage2={"steps": 3, "checkpoint_every": 1,
                                                                 "allow_config_change": True})
    assert train(in_config, Stage2Runner(), progress=False).last_metrics == {}  # already at step 3: nothing to do
    log = [json.loads(x) for x in (tmp_path / "stage2" / "config_changes.jsonl").read_text().splitlines()]
    assert [r["changed"] for r in log] == [{"train.optim.grad_clip": [1.0, 0.5]}, {"train.optim.grad_clip": [0.5, 1.0]}]


@pytest.mark.parametrize("runner", [Stage1Runner, Stage2Runner])
def test_stop_after_zero_trains_no_step(synthetic_dataset, run_factory, tmp_path, runner):
    run = run_factory(synthetic_dataset, tmp_path, stage1={"checkpoint_every": 1}, stage2={"checkpoint_every": 1})
    torch.manual_seed(run.stage(runner.kind).seed)
    init = {k: v.clone() for k, v in runner().build(run, run.stage(runner.kind)).state_dict().items()}
    result = train(run, runner(), progress=False, stop_after=0)
    after = result.model.state_dict()
    assert after.keys() == init.keys() and all(torch.equal(after[k], init[k]) for k in init)
    assert checkpoints(tmp_path / runner.kind) == [] and result.last_metrics == {}
    assert not (tmp_path / runner.kind / "metrics.jsonl").exists()
    with pytest.raises(ValueError, match="stop_after=-1"):
        train(run, runner(), progress=False, stop_after=-1)


@settings(max_examples=30, deadline=None)
@given(steps=st.lists(st.integers(1, 40), min_size=0, max_size=12, unique=True), upto=st.integers(0, 40),
       cut=st.integers(1, 30))
def test_metrics_truncation_keeps_steps_up_to_the_checkpoint_and_drops_a_cut_line(tmp_path_factory, steps, upto, cut):
    path = tmp_path_factory.mktemp("m") / "metrics.jsonl"
    rows = [json.dumps({"step": s, "loss": s / 3}) for s in sorted(steps)]
    partial = json.dumps({"step": 99, "loss": 1.0})[:cut]  # the append a crash cut short
    path.write_text("".join(r + "\n" for r in rows) + partial)
    _truncate_metrics(path, upto)
    kept = [json.loads(x)["step"] for x in path.read_text().splitlines()]
    assert kept == [s for s in sorted(steps) if s <= upto]


def test_metrics_truncation_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "metrics.jsonl"
    text = "".join(json.dumps({"step": s}) + "\n" for s in range(1, 6))
    path.write_text(text)

    def crash(*args, **kwargs):
        raise OSError("disk gone")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="disk gone"):
        _truncate_metrics(path, 2)
    assert path.read_text() == text  # the old log is whole, not half rewritten
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.jsonl"]


def test_a_damaged_line_inside_the_log_is_an_error_naming_the_file(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"step": 1}\n{"step": 2\n{"step": 3}\n')
    with pytest.raises(ValueError, match=r"metrics.jsonl: line 2 is not JSON"):
        _truncate_metrics(path, 3)
