"""stage2.world_from: one run's latent world model, frozen, under another backbone family."""

import pytest
import torch

from wamcore.data.synthetic import build_synthetic_dataset
from wamcore.policy.config import ConfigError
from wamcore.policy.presets import tiny_policy_config
from wamcore.train.checkpoint import CheckpointError, open_checkpoint
from wamcore.train.config import RunConfig
from wamcore.train.loop import train
from wamcore.train.stages import Stage1Runner, Stage2Runner, world_digest


def _run(root, backbone, out, stage1=False, world_from=None, freeze=None, policy=None, delta=4, **stage2):
    cfg = (policy or tiny_policy_config(backbone)).model_dump(mode="json")
    if freeze is not None:
        cfg["freeze"] = freeze
    s2 = {"steps": 2, "batch_size": 2, "output_dir": str(root / out / "s2"), "checkpoint_every": 2, **stage2}
    if world_from is not None:
        s2["world_from"] = world_from
    data = {"policy": cfg, "data": {"dataset": str(root / "data"), "delta": delta},
            "stage1": {"steps": 2, "batch_size": 2, "output_dir": str(root / out / "s1")}, "stage2": s2}
    return RunConfig.model_validate(data)


@pytest.fixture(scope="module")
def first(tmp_path_factory):
    """The first family's run (qwen35 tiny): stage 1, then stage 2 from it."""
    root = tmp_path_factory.mktemp("frozen")
    build_synthetic_dataset(root / "data", lengths=(16, 20), image_size=32, fps=20)
    torch.manual_seed(0)
    s1 = train(_run(root, "qwen35", "a"), Stage1Runner(), progress=False).final_checkpoint
    torch.manual_seed(1)
    s2 = train(_run(root, "qwen35", "a", init_from=str(s1)), Stage2Runner(), progress=False).final_checkpoint
    return root, s2, world_digest(open_checkpoint(s2).weights())


FROZEN = {"groups": {"decoder": "frozen"}}


def test_another_family_trains_on_the_frozen_decoder(first):
    root, source, digest = first
    torch.manual_seed(2)
    run = _run(root, "qwen3vl", "b", world_from={"checkpoint": str(source), "digest": digest}, freeze=FROZEN)
    result = train(run, Stage2Runner(), progress=False)
    theirs, mine = open_checkpoint(source).weights(), open_checkpoint(result.final_checkpoint).weights()
    world = [k for k in theirs if k.startswith("world.")]
    assert any(k.startswith("world.decoder.") for k in world) and any(k.startswith("world.teacher.") for k in world)
    assert all(torch.equal(theirs[k], mine[k]) for k in world)  # D and the teacher: not one bit moved
    assert world_digest(mine) == digest
    # while the other family's backbone and the mapper did train
    assert open_checkpoint(result.final_checkpoint).policy_config["backbone"]["adapter"] == "qwen3vl"
    assert any(not torch.equal(theirs[k], mine[k]) for k in theirs if k.startswith("mapper."))


def test_a_wrong_digest_is_refused_naming_the_field_and_the_real_digest(first):
    root, source, digest = first
    wrong = "sha256:" + "0" * 64
    run = _run(root, "minicpmv", "c", world_from={"checkpoint": str(source), "digest": wrong}, freeze=FROZEN)
    with pytest.raises(CheckpointError, match=rf"stage2.world_from.digest: .* holds the world model {digest}"):
        Stage2Runner().build(run, run.stage2)


@pytest.mark.parametrize("change,message", [
    (lambda p: p.update(world={**p["world"], "latent_dim": 16}, mapper={**p["mapper"], "latent_dim": 16}),
     r"policy.world.latent_dim is 16 here, .* trained with 32"),
    (lambda p: p.update(vision={**p["vision"], "seed": 1}), r"policy.vision is .*'seed': 1.* trained with .*'seed': 0"),
])
def test_a_decoder_of_another_latent_or_feature_space_is_refused(first, change, message):
    from wamcore.policy.config import PolicyConfig

    root, source, digest = first
    data = tiny_policy_config("qwen3vl").model_dump(mode="json")
    change(data)
    data["expert"] = {k: v for k, v in data["expert"].items()
                      if k not in ("num_visual_tokens", "feature_dim")}  # derived again from the world/vision
    policy = PolicyConfig.model_validate(data)
    run = _run(root, "qwen3vl", "d", world_from={"checkpoint": str(source), "digest": digest}, freeze=FROZEN,
               policy=policy)
    with pytest.raises(CheckpointError, match=message):
        Stage2Runner().build(run, run.stage2)


def test_another_delta_is_refused(first):
    root, source, digest = first
    run = _run(root, "qwen3vl", "e", world_from={"checkpoint": str(source), "digest": digest}, freeze=FROZEN, delta=2)
    with pytest.raises(CheckpointError, match=r"data.delta is 2 here, .* predicts h_\(t\+4\)"):
        Stage2Runner().build(run, run.stage2)


def test_a_frozen_decoder_the_optimiser_would_update_is_refused_before_step_1(first):
    root, source, digest = first
    src = {"checkpoint": str(source), "digest": digest}
    with pytest.raises(ValueError, match=r"policy.freeze.groups.decoder is 'trainable'.*optimiser would update"):
        _run(root, "qwen3vl", "f", world_from=src)
    with pytest.raises(ValueError, match="stage2.world_from and stage2.init_from both"):
        _run(root, "qwen3vl", "f", world_from=src, freeze=FROZEN, init_from=str(source))
    reopened = {"groups": {"decoder": "frozen"}, "rules": [{"pattern": "world.decoder.*", "mode": "trainable"}]}
    run = _run(root, "qwen3vl", "g", world_from=src, freeze=reopened)
    with pytest.raises(ConfigError, match=r"stage2.world_from: the frozen decoder D would be updated"):
        train(run, Stage2Runner(), progress=False)
    assert not (root / "g" / "s2" / "checkpoints").exists()


def test_world_digest_command_prints_what_world_from_wants(first, capsys):
    from wamcore.cli.main import main

    root, source, digest = first
    assert main(["learn", "world-digest", str(source)]) == 0
    assert capsys.readouterr().out.startswith(digest + "  ")
