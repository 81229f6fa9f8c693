"""Demonstration recording in the real LIBERO simulator (EGL offscreen, 64 px cameras).

Software rendering costs ~0.16 s of CPU per step here, so the scripted episodes are few and the
resume / failure / CLI checks use 16-step episodes.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from wamcore.cli.main import main
from wamcore.data.lerobot import LIBERO_MAIN, LIBERO_WRIST, LeRobotDataset
from wamcore.eval.libero_env import EvalInputError
from wamcore.eval.record import RECORD_FILE, RESULTS_DIR, RecordError, RecordOptions, record_dataset
from wamcore.eval.results import read_records
from wamcore.eval.spec import EvalSpec, SuiteSpec
from wamcore.scripted import make_scripted_policy

os.environ.setdefault("MUJOCO_GL", "egl")


def _spec(tasks, max_steps, trials=1, size=64):
    return EvalSpec(suites=(SuiteSpec(name="libero_object", tasks=tasks, max_steps=max_steps),),
                    trials_per_task=trials, render_size=size, policy_image_size=size, hard_reset=False)


class SpyExpert:
    """The scripted policy, keeping every batch it saw and every chunk it returned."""

    def __init__(self):
        self.inner = make_scripted_policy(horizon=8)
        self.calls = []

    def metadata(self):
        return self.inner.metadata()

    def reset(self, ids):
        self.inner.reset(ids)

    def status(self, eid):
        return self.inner.status(eid)

    def predict(self, obs):
        out = self.inner.predict(obs)
        self.calls.append((list(obs.episode_ids), obs.steps.copy(), {k: v.copy() for k, v in obs.images.items()},
                           obs.state.copy(), out.copy()))
        return out


@pytest.fixture(scope="module")
def expert_run(tmp_path_factory):
    """Two scripted episodes (libero_object tasks 1 and 3, trial 0; 160 and 176 steps), two workers."""
    out = tmp_path_factory.mktemp("rec") / "ds"
    spec = _spec((1, 3), max_steps=220)
    policy, handed = SpyExpert(), []
    result = record_dataset(policy, spec, out, workers=2, progress=False, tap=handed.append)
    return out, spec, policy, {ep.key: ep for ep in handed}, result


def test_expert_episodes_read_back_frame_exact(expert_run):
    out, spec, _, handed, result = expert_run
    assert result["recorded"] == 2 and result["dropped_failures"] == 0 and result["episodes"] == 2
    ds = LeRobotDataset(out)
    assert ds.fps == 20 and sorted(ds.video_keys) == sorted([LIBERO_MAIN, LIBERO_WRIST])
    eps = {e["key"]: e for e in ds.episodes}
    assert sorted(eps) == ["libero_object/1/0", "libero_object/3/0"] == sorted(handed)
    for key, rec in handed.items():
        e = eps[key]
        assert e["success"] is True and e["policy_status"] == "done"
        assert e["task"] == rec.instruction and e["task"].startswith("pick up the ")
        assert e["length"] == rec.steps == len(rec.action) and e["first_success_step"] == rec.first_success_step
        f = ds.episode_frames(e["index"])
        np.testing.assert_array_equal(f["action"], rec.action)
        np.testing.assert_array_equal(f["observation.state"], rec.state)
        for view, cam in (("main", LIBERO_MAIN), ("wrist", LIBERO_WRIST)):
            assert rec.images[view].shape == (rec.steps, 64, 64, 3)
            err = np.abs(f[cam].astype(np.int16) - rec.images[view].astype(np.int16))
            assert err.mean() < 4.0 and err.reshape(rec.steps, -1).mean(1).max() < 8.0, (key, view, err.mean())
    assert set(ds.stats) >= {"action", "observation.state", LIBERO_MAIN}
    assert np.allclose(ds.stats["action"].mean, ds.column("action").mean(0), atol=1e-5)
    saved = json.loads((out / RECORD_FILE).read_text())
    assert saved["eval_spec"] == spec.model_dump(mode="json") and saved["record"]["keep_failures"] is False


def test_frames_are_what_the_policy_saw_and_the_env_got(expert_run):
    _, spec, policy, handed, _ = expert_run
    n = 0
    for ids, steps, images, state, chunks in policy.calls:
        for i, eid in enumerate(ids):
            rec, s = handed[eid], int(steps[i])
            np.testing.assert_array_equal(rec.images["main"][s], images["main"][i])
            np.testing.assert_array_equal(rec.images["wrist"][s], images["wrist"][i])
            np.testing.assert_array_equal(rec.state[s], state[i])
            sent = np.clip(chunks[i, : spec.actions_per_chunk], -1, 1)
            sent[:, 6] = np.where(sent[:, 6] > 0, 1.0, -1.0)
            k = min(len(sent), rec.steps - s)
            np.testing.assert_array_equal(rec.action[s : s + k], sent[:k].astype(np.float32))
            n += 1
    assert n >= sum(r.steps for r in handed.values()) // spec.actions_per_chunk


def test_recording_continues_through_release_and_retreat(expert_run):
    for rec in expert_run[3].values():
        first = rec.first_success_step
        assert 0 < first < rec.steps < first + RecordOptions().after_success_steps  # ended by the policy's done
        after = slice(first, rec.steps)
        opened = np.nonzero(rec.action[after, 6] < 0)[0]
        assert opened.size, "the gripper never opened after the first success"
        z = rec.state[first + opened[0]:, 2]
        assert z.max() > z[0] + 0.05  # retreated upward after letting go
        assert rec.action[-1, 6] == -1.0


def test_rerun_skips_recorded_episodes_and_a_different_spec_is_refused(expert_run):
    out, spec, _, _, _ = expert_run
    again = record_dataset(make_scripted_policy(), spec, out, progress=False)
    assert again["recorded"] == 0 and again["episodes"] == 2
    # a record file written before a field existed (it has its default) resumes the same
    path = out / RECORD_FILE
    saved = path.read_text()
    older = json.loads(saved)
    del older["record"]["after_success_steps"], older["eval_spec"]["actions_per_chunk"]
    path.write_text(json.dumps(older))
    assert record_dataset(make_scripted_policy(), spec, out, progress=False)["recorded"] == 0
    path.write_text(saved)
    with pytest.raises(RecordError, match=r"eval_spec\.policy_image_size.*eval_spec\.render_size"):
        record_dataset(make_scripted_policy(), _spec((1, 3), max_steps=220, size=32), out, progress=False)
    with pytest.raises(RecordError, match=r"record\.after_success_steps"):
        record_dataset(make_scripted_policy(), spec, out, options=RecordOptions(after_success_steps=5), progress=False)
    assert LeRobotDataset(out).num_episodes == 2


def test_interrupted_recording_resumes_without_duplicates(tmp_path):
    """Interrupted right after the first episode is committed, before its result line: the rerun
    takes the dataset's keys as done and records only the rest."""
    out, spec = tmp_path / "ds", _spec((0,), max_steps=16, trials=3)
    opts = RecordOptions(keep_failures=True)

    def interrupt(ep):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        record_dataset(make_scripted_policy(), spec, out, options=opts, progress=False, tap=interrupt)
    first = LeRobotDataset(out)
    assert [e["key"] for e in first.episodes] == ["libero_object/0/0"]
    first_actions = first.column("action").copy()
    assert read_records(out / RESULTS_DIR) == []
    result = record_dataset(make_scripted_policy(), spec, out, options=opts, progress=False)
    ds = LeRobotDataset(out)
    keys = [e["key"] for e in ds.episodes]
    assert sorted(keys) == [f"libero_object/0/{i}" for i in range(3)] and len(set(keys)) == 3
    assert result["recorded"] == 2 and all(e["success"] is False and e["length"] == 16 for e in ds.episodes)
    np.testing.assert_array_equal(ds.column("action")[:16], first_actions)
    assert sorted(r["episode"] for r in read_records(out / RESULTS_DIR)) == [1, 2]


def test_cli_drops_failures_by_default(tmp_path, capsys):
    out = tmp_path / "ds"
    args = ["record", "--policy", "scripted", "--preset", "smoke", "--tasks", "0", "--image-size", "64",
            "--render-size", "64", "--out", str(out), "--no-progress"]
    assert main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["episodes"] == 0 and report["dropped_failures_now"] == 1 and report["success_rate"] == 0.0
    (rec,) = read_records(out / RESULTS_DIR)
    assert rec["success"] is False and rec["steps"] == 16 and rec["first_success_step"] == -1
    assert main(args + ["--keep-failures"]) == 2
    assert "record.keep_failures" in capsys.readouterr().err


def test_cli_records_without_cameras(tmp_path, capsys):
    out = tmp_path / "ds"
    assert main(["record", "--policy", "scripted", "--preset", "smoke", "--tasks", "0", "--keep-failures",
                 "--no-cameras", "--out", str(out), "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 16
    ds = LeRobotDataset(out)
    assert ds.num_episodes == 1 and ds.video_keys == [] and LIBERO_MAIN not in ds.features
    saved = json.loads((out / RECORD_FILE).read_text())
    assert saved["eval_spec"]["render_cameras"] is False and saved["record"]["cameras"] is False


def test_bad_input_names_the_field(tmp_path, capsys):
    out = tmp_path / "ds"
    assert main(["record", "--policy", "scripted", "--preset", "smoke", "--suites", "libero_nope",
                 "--out", str(out), "--no-progress"]) == 2
    assert "unknown LIBERO suite 'libero_nope'" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(EvalInputError, match="render_cameras"):
        record_dataset(make_scripted_policy(), _spec((0,), 16).model_copy(update={"render_cameras": False}), out)
    with pytest.raises(EvalInputError, match="cameras: recording needs exactly the views"):
        record_dataset(make_scripted_policy(), _spec((0,), 16).model_copy(update={"cameras": {"main": "agentview"}}), out)
    assert main(["record", "--policy", "scripted", "--preset", "nope", "--out", str(out)]) == 2
    assert "--preset 'nope'" in capsys.readouterr().err
    assert not out.exists()


def test_cli_overrides_build_the_spec(tmp_path):
    from wamcore.cli.cmd_record import build_spec
    from wamcore.cli.main import build_parser

    args = build_parser().parse_args(["record", "--policy", "scripted", "--preset", "paper", "--suites", "libero_object",
                                      "libero_10", "--tasks", "0", "3", "--trials", "2", "--image-size", "64",
                                      "--out", str(tmp_path)])
    spec = build_spec(args)
    assert [(s.name, s.tasks, s.max_steps) for s in spec.suites] == [("libero_object", (0, 3), 280),
                                                                     ("libero_10", (0, 3), 520)]
    assert spec.trials_per_task == 2 and spec.policy_image_size == 64 and spec.render_size == 256
    f = tmp_path / "s.json"
    f.write_text(_spec((1,), 99).to_json())
    args = build_parser().parse_args(["record", "--policy", "scripted", "--preset", str(f), "--max-steps", "50",
                                      "--out", str(tmp_path / "o")])
    assert build_spec(args).suites == (SuiteSpec(name="libero_object", tasks=(1,), max_steps=50),)


def test_noise_injection_executes_noisy_actions_and_records_the_clean_ones(tmp_path):
    """RecordOptions.action_noise: the env gets the scripted action plus noise (the states drift
    from a clean recording of the same episode), the dataset keeps the scripted action itself."""
    spec = _spec((0,), max_steps=24)
    noisy_policy = SpyExpert()
    noisy_opts = RecordOptions(action_noise=(0.5, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0), noise_seed=3, keep_failures=True)
    handed = []
    record_dataset(noisy_policy, spec, tmp_path / "noisy", options=noisy_opts, progress=False, tap=handed.append)
    clean = []
    record_dataset(make_scripted_policy(), spec, tmp_path / "clean", options=RecordOptions(keep_failures=True),
                   progress=False, tap=clean.append)
    rec, ref = handed[0], clean[0]
    for ids, steps, _, state, chunks in noisy_policy.calls:
        s = int(steps[0])
        np.testing.assert_array_equal(rec.state[s], state[0])
        sent = np.clip(chunks[0, : spec.actions_per_chunk], -1, 1)
        sent[:, 6] = np.where(sent[:, 6] > 0, 1.0, -1.0)
        k = min(len(sent), rec.steps - s)
        np.testing.assert_array_equal(rec.action[s : s + k], sent[:k].astype(np.float32))  # the clean labels
    drift = np.abs(rec.state[8:, :3] - ref.state[8:, :3]).max()
    assert drift > 0.005, drift  # the executed actions were not the recorded ones
    saved = json.loads((tmp_path / "noisy" / RECORD_FILE).read_text())
    assert saved["record"]["action_noise"] == [0.5, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0]
    # a resumed recording with other noise is refused, naming the field; nothing is lost
    with pytest.raises(RecordError, match=r"record\.action_noise"):
        record_dataset(make_scripted_policy(), spec, tmp_path / "noisy", progress=False,
                       options=RecordOptions(action_noise=(0.1,) * 3 + (0.0,) * 4, keep_failures=True))
    assert LeRobotDataset(tmp_path / "noisy").num_episodes == 1


def test_noise_settings_that_cannot_apply_are_errors(tmp_path):
    from wamcore.eval.runner import run_eval
    from wamcore.eval.worker import noisy_action

    with pytest.raises(ValueError, match="action_noise"):
        RecordOptions(action_noise=(0.1, 0.1))
    with pytest.raises(ValueError, match="action_noise"):
        RecordOptions(action_noise=(0.1, -0.1, 0, 0, 0, 0, 0))
    with pytest.raises(EvalInputError, match="action_noise"):
        run_eval(make_scripted_policy(), _spec((0,), 4), tmp_path / "e", action_noise={"std": [0.1] * 7, "seed": 0},
                 progress=False)
    job = {"suite": "libero_object", "task": 0, "episode": 2}
    a = np.array([0.9, 0, 0, 0, 0, 0, 1.0])
    spec = _spec((0,), 4)
    one, two = (noisy_action(a, {"std": [0.5] * 6 + [0.0], "seed": 1}, job, 5, spec) for _ in range(2))
    np.testing.assert_array_equal(one, two)  # seeded by the key and step
    assert np.all(np.abs(one) <= 1) and one[6] == 1.0 and not np.allclose(one[:6], a[:6])
    other = noisy_action(a, {"std": [0.5] * 6 + [0.0], "seed": 1}, job, 6, spec)
    assert not np.allclose(other, one)


def test_a_recording_without_cameras_keeps_the_same_actions_states_and_placements(tmp_path):
    """RecordOptions.cameras=false (the clean recording the replay baseline reads): nothing is
    rendered or stored, and the episode is the one a recording with cameras makes, bit for bit."""
    from wamcore.eval.placements import recorded_placements
    from wamcore.eval.policies import ReplayPolicy

    spec = _spec((0,), max_steps=24)
    record_dataset(make_scripted_policy(), spec, tmp_path / "seen", options=RecordOptions(keep_failures=True),
                   progress=False)
    blind_spec = spec.model_copy(update={"render_cameras": False})
    opts = RecordOptions(keep_failures=True, cameras=False)
    with pytest.raises(EvalInputError, match="render_cameras=false"):  # a spec that would render for nothing
        record_dataset(make_scripted_policy(), spec, tmp_path / "blind", options=opts, progress=False)
    result = record_dataset(make_scripted_policy(), blind_spec, tmp_path / "blind", options=opts, progress=False)
    assert result["recorded"] == 1
    seen, blind = LeRobotDataset(tmp_path / "seen"), LeRobotDataset(tmp_path / "blind")
    assert blind.video_keys == [] and LIBERO_MAIN not in blind.features and LIBERO_WRIST not in blind.features
    for key in ("action", "observation.state"):
        np.testing.assert_array_equal(blind.column(key), seen.column(key))
    assert recorded_placements(blind) == recorded_placements(seen)
    np.testing.assert_array_equal(ReplayPolicy(tmp_path / "blind", "first").actions,
                                  ReplayPolicy(tmp_path / "seen", "first").actions)
    assert json.loads((tmp_path / "blind" / RECORD_FILE).read_text())["record"]["cameras"] is False
    assert "cameras" not in json.loads((tmp_path / "seen" / RECORD_FILE).read_text())["record"]  # as saved before
