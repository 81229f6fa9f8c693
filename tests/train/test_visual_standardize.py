"""``expert.visual_standardize``: stage 2 fits the statistics of the expert's visual tokens on the
training episodes, saves them with the weights (checkpoint, moving average, deploy export) and
evaluation reads the saved ones."""

import torch
from safetensors.torch import load_file

from wamcore.adapter import MAIN_VIEW
from wamcore.data.windows import collate
from wamcore.policy.config import PolicyConfig
from wamcore.train.loop import train
from wamcore.train.stages import Stage2Runner


def _run(run_factory, dataset, out):
    run = run_factory(dataset, out, stage2={"ema": {"decay": 0.9}}, val_episodes=1)
    data = run.policy.model_dump(mode="json")
    data["expert_views"] = ["wrist"]
    data["expert"] = {**data["expert"], "visual_standardize": True}
    data["expert"].pop("visual_frames")  # derived again from expert_views
    return run.model_copy(update={"policy": PolicyConfig.model_validate(data)})


def test_statistics_are_those_of_the_training_tokens_and_travel_with_the_weights(synthetic_dataset, run_factory,
                                                                                  tmp_path):
    from wamcore.export.export import export_checkpoint
    from wamcore.export.reachability import RETAINED
    from wamcore.export.loader import load_policy

    run = _run(run_factory, synthetic_dataset, tmp_path)
    runner = Stage2Runner()
    policy = runner.build(run, run.stage2)
    train_ds, _ = runner.datasets(run)
    items = collate([train_ds[i] for i in range(len(train_ds))])["images"]  # every sample (fewer than 512)
    with torch.no_grad():
        h = policy.encoder(items[MAIN_VIEW])
        tokens = torch.cat([h, h, policy.encoder(items["wrist"])], dim=1).double()
    floor = run.policy.expert.visual_std_floor
    torch.testing.assert_close(policy.expert.visual_mean, tokens.mean(0).float(), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(policy.expert.visual_std, tokens.std(0, correction=0).clamp_min(floor).float(),
                               atol=1e-5, rtol=1e-5)
    assert (policy.expert.visual_std > floor).any() and (policy.expert.visual_mean.abs() > 1e-3).any()

    result = train(run, Stage2Runner(), progress=False)
    ckpt = result.final_checkpoint
    for name in ("model.safetensors", "ema.safetensors"):
        saved = load_file(str(ckpt / name))
        torch.testing.assert_close(saved["expert.visual_mean"], policy.expert.visual_mean)
        torch.testing.assert_close(saved["expert.visual_std"], policy.expert.visual_std)
    loaded = load_policy(ckpt)
    torch.testing.assert_close(loaded.policy.expert.visual_std, policy.expert.visual_std)
    exported = export_checkpoint(ckpt, tmp_path / "export")
    for key in ("expert.visual_mean", "expert.visual_std"):
        assert exported.classification.classes[key] == RETAINED
    again = load_policy(exported.path)
    torch.testing.assert_close(again.policy.expert.visual_mean, policy.expert.visual_mean)


def test_a_policy_saved_before_the_field_existed_resumes_without_standardisation():
    from wamcore.train.loop import config_changes

    before = {"policy": {"expert": {"hidden": 64}}}
    now = {"policy": {"expert": {"hidden": 64, "visual_standardize": False, "visual_std_floor": 0.1}}}
    assert config_changes(before, now) == {}
    on = {"policy": {"expert": {"hidden": 64, "visual_standardize": True, "visual_std_floor": 0.1}}}
    assert config_changes(before, on) == {"policy.expert.visual_standardize": [False, True]}
