"""``stage2.sampling``: the samples at an episode's first frames drawn ``start_weight`` times as
often, in both stages' datasets and in the batches training draws; off unless configured, saved
with the run, and a setting that cannot apply is an error naming the field."""

from collections import Counter

import numpy as np
import pydantic
import pytest

from wamcore.data.lerobot import LeRobotDataset
from wamcore.data.windows import ChunkWindowDataset, FramePairDataset, StartOversampled, WindowConfigError
from wamcore.train.config import SamplingSpec
from wamcore.train.loop import batch_indices
from wamcore.train.stages import Stage2Runner


@pytest.mark.parametrize("kind", ["windows", "pairs"])
def test_each_start_sample_is_listed_start_weight_times(synthetic_dataset, kind):
    ds = LeRobotDataset(synthetic_dataset)
    base = (ChunkWindowDataset(ds, horizon=4, delta=3) if kind == "windows" else FramePairDataset(ds, delta=3))
    wrapped = StartOversampled(base, start_frames=5, start_weight=3)
    t = base.frame_indices()
    counts = Counter(wrapped.index.tolist())
    assert sorted(counts) == list(range(len(base)))  # nothing dropped
    assert all(counts[i] == (3 if t[i] < 5 else 1) for i in range(len(base)))
    assert len(wrapped) == len(base) + 2 * int((t < 5).sum())
    j = int(np.nonzero(wrapped.index == 7)[0][0])
    a, b = wrapped[j], base[7]
    assert a["instruction"] == b["instruction"] and a["state"].equal(b["state"])


@pytest.mark.parametrize("kind", ["windows", "pairs"])
def test_at_gripper_changes_counts_from_the_last_change_of_the_gripper_command(synthetic_dataset, kind):
    ds = LeRobotDataset(synthetic_dataset)
    base = (ChunkWindowDataset(ds, horizon=4, delta=3) if kind == "windows" else FramePairDataset(ds, delta=3))
    gripper = ds.column("action")[:, -1]
    since = base.frames_since_phase_start()
    changes = 0
    for i, (ep, t) in enumerate(zip(base._ep, base._t)):
        lo, _ = ds.episode_range(int(ep))
        k = int(t)  # walk back to the episode's start or the frame whose sign differs from the one before
        while k > 0 and np.sign(gripper[lo + k]) == np.sign(gripper[lo + k - 1]):
            k -= 1
        changes += k > 0
        assert since[i] == t - k, (ep, t)
    assert changes > 0  # the recording's gripper does change, so the rule is exercised
    wrapped = StartOversampled(base, start_frames=3, start_weight=2, at_gripper_changes=True)
    assert len(wrapped) == len(base) + int((since < 3).sum())
    assert (since < 3).sum() > (base.frame_indices() < 3).sum()


def test_an_epoch_of_batches_draws_the_start_frames_that_much_more_often(synthetic_dataset):
    base = ChunkWindowDataset(LeRobotDataset(synthetic_dataset), horizon=4, delta=3)
    wrapped = StartOversampled(base, start_frames=4, start_weight=5)
    per_step = 6
    steps = len(wrapped) // per_step
    drawn = [wrapped.index[i] for s in range(steps) for i in batch_indices(s, len(wrapped), per_step, seed=0)]
    t = base.frame_indices()[np.array(drawn)]
    n_early, n_late = int((base.frame_indices() < 4).sum()), int((base.frame_indices() >= 4).sum())
    per_early = (t < 4).sum() / n_early
    per_late = (t >= 4).sum() / n_late
    assert per_early == pytest.approx(5 * per_late, rel=0.05)


def test_sampling_changes_training_only_when_configured(synthetic_dataset, run_factory, tmp_path):
    import json

    from wamcore.train.loop import train

    plain = train(run_factory(synthetic_dataset, tmp_path / "a"), Stage2Runner(), progress=False).last_metrics
    same = train(run_factory(synthetic_dataset, tmp_path / "b", stage2={"sampling": {"start_frames": 6}}),
                 Stage2Runner(), progress=False).last_metrics  # weight 1: uniform
    start = run_factory(synthetic_dataset, tmp_path / "c", stage2={"sampling": {"start_frames": 6, "start_weight": 4}})
    weighted = train(start, Stage2Runner(), progress=False).last_metrics
    assert same["loss"] == plain["loss"]
    assert weighted["loss"] != plain["loss"]
    saved = json.loads((tmp_path / "c" / "stage2" / "run_config.json").read_text())
    assert saved["stage2"]["sampling"] == {"start_frames": 6, "start_weight": 4, "at_gripper_changes": False,
                                           "episode_repeats": {}}


def test_a_setting_that_cannot_apply_is_an_error_naming_the_field(synthetic_dataset):
    with pytest.raises(pydantic.ValidationError, match="start_weight"):
        SamplingSpec(start_frames=4, start_weight=0)
    with pytest.raises(pydantic.ValidationError, match="start_frames"):
        SamplingSpec(start_frames=-1)
    with pytest.raises(WindowConfigError, match=r"stage2.sampling.start_frames: list does not say where each sample"):
        StartOversampled([1, 2, 3], start_frames=2, start_weight=2, field="stage2.sampling")
    with pytest.raises(WindowConfigError, match=r"stage2.sampling.at_gripper_changes: .*frames_since_phase_start"):
        StartOversampled([1, 2, 3], start_frames=2, start_weight=2, at_gripper_changes=True, field="stage2.sampling")


def test_a_config_saved_before_sampling_existed_resumes_as_uniform_sampling():
    from wamcore.train.loop import config_changes

    now = {"train": {"steps": 4, "sampling": SamplingSpec().model_dump(mode="json")}}
    before = {"train": {"steps": 4}}
    assert config_changes(before, now) == {}
    weighted = {"train": {"steps": 4, "sampling": {"start_frames": 8, "start_weight": 3}}}
    assert config_changes(before, weighted) == {"train.sampling.start_frames": [0, 8],
                                                "train.sampling.start_weight": [1, 3]}
    assert config_changes(before, {"train": {"steps": 4, "sampling": {"at_gripper_changes": True}}}) == {
        "train.sampling.at_gripper_changes": [False, True]}


@pytest.mark.parametrize("kind", ["windows", "pairs"])
def test_episode_repeats_list_each_episode_that_many_times_and_multiply_the_start_weight(synthetic_dataset, kind):
    ds = LeRobotDataset(synthetic_dataset)
    base = (ChunkWindowDataset(ds, horizon=4, delta=3) if kind == "windows" else FramePairDataset(ds, delta=3))
    eps, t = base.episode_indices(), base.frame_indices()
    wrapped = StartOversampled(base, start_frames=0, start_weight=1, episode_repeats={1: 3})
    counts = Counter(wrapped.index.tolist())
    assert all(counts[i] == (3 if eps[i] == 1 else 1) for i in range(len(base)))
    both = StartOversampled(base, start_frames=5, start_weight=2, episode_repeats={0: 2, 2: 4})
    counts = Counter(both.index.tolist())
    want = {0: 2, 1: 1, 2: 4}
    assert all(counts[i] == want[int(eps[i])] * (2 if t[i] < 5 else 1) for i in range(len(base)))
    j = int(np.nonzero(both.index == 5)[0][0])
    assert both[j]["actions"].equal(base[5]["actions"])


def test_episode_repeats_that_cannot_apply_are_an_error_naming_the_field(synthetic_dataset):
    base = ChunkWindowDataset(LeRobotDataset(synthetic_dataset), horizon=4, delta=3)
    with pytest.raises(WindowConfigError, match=r"stage2.sampling.episode_repeats: episodes \[7\] are not in the "
                                                r"recording \(3 episodes\)"):
        StartOversampled(base, 0, 1, episode_repeats={7: 2, 1: 2}, field="stage2.sampling")
    with pytest.raises(WindowConfigError, match=r"stage2.sampling.episode_repeats: list does not say which episode"):
        StartOversampled([1, 2, 3], 0, 1, episode_repeats={0: 2}, field="stage2.sampling")
    with pytest.raises(pydantic.ValidationError, match="episode_repeats"):
        SamplingSpec(episode_repeats={0: 0})
    spec = SamplingSpec.model_validate({"episode_repeats": {"3": 2}})  # JSON keys are strings
    assert spec.episode_repeats == {3: 2} and spec.enabled
