"""`wamcore learn subgoal-arms`: the same expert fed the subgoal from z_hat, z*, a shuffled z_hat,
z = 0 or the current frame, on held-out windows. The mapper arm is the deployed computation."""

import json

import pytest
import torch

from wamcore.data.synthetic import build_synthetic_dataset
from wamcore.data.windows import collate
from wamcore.eval.subgoal_arms import ARMS, checkpoint_subgoal_arms, subgoal_arms
from wamcore.policy.config import ConfigError
from wamcore.policy.model import Stage2Batch
from wamcore.policy.presets import tiny_policy_config
from wamcore.train.config import RunConfig
from wamcore.train.loop import train
from wamcore.train.stages import Stage1Runner, Stage2Runner, checkpoint_runner


def _run(root, out):
    return RunConfig.model_validate({
        "policy": tiny_policy_config("qwen35").model_dump(mode="json"),
        "data": {"dataset": str(root / "data"), "delta": 4, "val_episodes": 1},
        "stage1": {"steps": 2, "batch_size": 2, "output_dir": str(root / out / "s1"),
                   "health": {"allow_collapsed_latent": True}},
        "stage2": {"steps": 4, "batch_size": 2, "output_dir": str(root / out / "s2"), "checkpoint_every": 4,
                   "allow_random_teacher": True}})


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("arms")
    build_synthetic_dataset(root / "data", lengths=(20, 24, 28), image_size=32, fps=20)
    return root


@pytest.fixture(scope="module")
def stage2_ckpt(root):
    torch.manual_seed(0)
    return train(_run(root, "a"), Stage2Runner(), progress=False).final_checkpoint


def test_every_arm_is_reported_and_the_mapper_arm_is_what_the_policy_deploys(stage2_ckpt):
    result = checkpoint_subgoal_arms(stage2_ckpt, max_pairs=64, seed=3)
    assert list(result["arms"]) == list(ARMS) and result["weights"] == "raw" and result["pairs"] >= 2
    runner, model, _, _, _ = checkpoint_runner(stage2_ckpt)
    val_ds = runner.datasets(None)[1]
    # every held-out window with a valid future (fewer than 4 x 64), through the policy's own predict
    batch = collate([val_ds[i] for i in range(len(val_ds))])
    s2 = Stage2Batch.from_collated(batch)
    keep = s2.future_valid
    assert int(keep.sum()) == result["pairs"]
    a = model.config.action
    noise = torch.randn((result["pairs"], a.horizon, a.action_dim), generator=torch.Generator().manual_seed(3))
    obs = type(s2.obs)([t for t, k in zip(s2.obs.instructions, keep) if k],
                       {v: x[keep] for v, x in s2.obs.images.items()})
    chunk = model.predict(obs, s2.state[keep].float(), noise=noise)
    m = s2.action_mask[keep].unsqueeze(-1).float()
    mse = ((chunk - s2.actions[keep]) ** 2 * m).sum((0, 1)) / m.sum()
    assert result["arms"]["mapper"]["action_mse"]["all"] == pytest.approx(float(mse.mean()), rel=1e-4)
    # the copy-current arm's subgoal is h_t itself
    h_t, h_f = model.encoder(obs.images["main"]), model.encoder(s2.future_image[keep])
    assert result["arms"]["copy_current"]["subgoal_mse"] == pytest.approx(float((h_t - h_f).pow(2).mean()), rel=1e-4)
    assert result["arms"]["mapper"]["action_mse_over_mapper"] == 1.0


def test_an_expert_that_reads_the_subgoal_answers_each_arm_differently(stage2_ckpt):
    # 4 steps leave the zero-initialised gates of the expert and of D's z path near 0, so every
    # arm would be alike: give both random weights
    runner, model, _, _, _ = checkpoint_runner(stage2_ckpt)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in [*model.expert.parameters(), *model.world.decoder.parameters()]:
            p.copy_(0.2 * torch.randn(p.shape, generator=gen))
    result = subgoal_arms(model, runner.datasets(None)[1], max_pairs=64)
    for key in ("action_mse", "subgoal_mse"):
        values = [r[key]["all"] if key == "action_mse" else r[key] for r in result["arms"].values()]
        assert len(set(values)) == len(ARMS), (key, values)


def test_the_arms_are_deterministic_in_the_seed(stage2_ckpt):
    a = checkpoint_subgoal_arms(stage2_ckpt, max_pairs=64, seed=1)
    assert checkpoint_subgoal_arms(stage2_ckpt, max_pairs=64, seed=1) == a
    b = checkpoint_subgoal_arms(stage2_ckpt, max_pairs=64, seed=2)
    assert b["arms"]["shuffled"] != a["arms"]["shuffled"]


def test_the_cli_prints_the_table_and_writes_the_json(stage2_ckpt, tmp_path, capsys):
    from wamcore.cli.main import main

    out = tmp_path / "arms.json"
    assert main(["learn", "subgoal-arms", str(stage2_ckpt), "--max-pairs", "16", "--json-out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "| teacher |" in err and "| shuffled |" in err
    assert set(json.loads(out.read_text())["arms"]) == set(ARMS)
    assert main(["learn", "subgoal-arms", str(stage2_ckpt), "--max-pairs", "1"]) != 0
    assert "--max-pairs 1: expected at least 2" in capsys.readouterr().err


def test_a_stage1_checkpoint_or_an_ablated_policy_is_refused(root, stage2_ckpt):
    s1 = train(_run(root, "b"), Stage1Runner(), progress=False).final_checkpoint
    with pytest.raises(ConfigError, match="stage1 checkpoint"):
        checkpoint_subgoal_arms(s1)
    runner, model, _, _, _ = checkpoint_runner(stage2_ckpt)
    model.config = model.config.model_copy(update={"condition_on_subgoal": False})
    with pytest.raises(ValueError, match="condition_on_subgoal"):
        subgoal_arms(model, runner.datasets(None)[1])
    with pytest.raises(ValueError, match="unknown"):
        subgoal_arms(model, runner.datasets(None)[1], arms=("oracle",))
