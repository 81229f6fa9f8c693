"""`wamcore learn open-loop` scores each frame's own chunk: ensembling across replans is turned off
there (and the output says so), so the errors do not depend on --every or the call order."""

import json

import pytest

from wamcore.train.config import RunConfig
from wamcore.train.loop import train
from wamcore.train.stages import Stage2Runner


@pytest.fixture
def ensembling_checkpoint(synthetic_dataset, run_factory, tmp_path):
    d = run_factory(synthetic_dataset, tmp_path / "run").model_dump(mode="json")
    d["policy"]["expert"]["chunk_ensemble"] = 0.5  # saved with the policy, as the cpu recipe does
    return train(RunConfig.model_validate(d), Stage2Runner(), progress=False).final_checkpoint


def test_open_loop_turns_ensembling_off_and_says_so(ensembling_checkpoint, synthetic_dataset, tmp_path, capsys):
    from wamcore.cli.main import main
    from wamcore.data.lerobot import LeRobotDataset
    from wamcore.eval.open_loop import open_loop_error
    from wamcore.export.loader import load_policy

    ckpt = ensembling_checkpoint
    assert load_policy(ckpt).metadata()["inference"]["chunk_ensemble"] == 0.5
    out = tmp_path / "open_loop.json"
    assert main(["learn", "open-loop", str(ckpt), "--dataset", str(synthetic_dataset), "--episodes", "1,2",
                 "--every", "2", "--json-out", str(out), "--no-progress"]) == 0
    assert "chunk ensembling off" in capsys.readouterr().err
    got = json.loads(out.read_text())
    assert got["inference"]["chunk_ensemble"] == 0.0
    # the same numbers as each frame's chunk alone, whatever the order the episodes come in
    ds = LeRobotDataset(synthetic_dataset)
    off = load_policy(ckpt, inference={"chunk_ensemble": 0.0})
    obs = off.observation
    kw = dict(mean_action=off.normalizer.stats[obs.action_key].mean, every=2, views=obs.views,
              state_key=obs.state_key, action_key=obs.action_key)
    alone = open_loop_error(off, ds, [2, 1], **kw)
    assert alone["mse_policy_per_episode"] == got["mse_policy_per_episode"]
    assert alone["mse_policy"] == got["mse_policy"]
    # a policy that blends chunks across calls is refused, not scored
    with pytest.raises(ValueError, match=r"chunk_ensemble=0.5"):
        open_loop_error(load_policy(ckpt), ds, [2], **kw)
