"""Eval spec presets, results folder bookkeeping, sharding and preprocessing (no simulator)."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from wamcore.eval.keys import parse_shard, shard_keys
from wamcore.eval.libero_env import postprocess_action, quat_to_axis_angle, resize_with_pad
from wamcore.eval.results import ResultsError, ResultWriter, prepare_folder, read_records, summarize, summary_markdown
from wamcore.eval.spec import EvalSpec, SuiteSpec, get_preset, load_spec, paper_spec


def test_paper_preset_is_the_papers_protocol():
    spec = paper_spec()
    assert [(s.name, s.max_steps, s.tasks) for s in spec.suites] == [
        ("libero_10", 520, "all"), ("libero_object", 280, "all"), ("libero_goal", 300, "all"), ("libero_spatial", 220, "all")]
    assert (spec.trials_per_task, spec.seed, spec.settle_steps, spec.actions_per_chunk) == (50, 7, 10, 8)
    assert (spec.render_size, spec.policy_image_size, spec.rotate_180, spec.state_dim) == (256, 224, True, 8)
    with pytest.raises(ValueError, match="unknown eval preset 'nope'.*paper.*smoke"):
        get_preset("nope")


def test_spec_is_strict(tmp_path):
    with pytest.raises(ValidationError, match="max_step"):
        EvalSpec(suites=(SuiteSpec(name="libero_object", max_step=3),))
    with pytest.raises(ValidationError, match="more than once"):
        EvalSpec(suites=(SuiteSpec(name="libero_goal", max_steps=3), SuiteSpec(name="libero_goal", max_steps=4)))
    p = tmp_path / "s.yaml"
    p.write_text("suites: [{name: libero_object, tasks: [0, pick_up_the_milk_and_place_it_in_the_basket], max_steps: 5}]\n")
    assert load_spec(str(p)).suites[0].tasks == (0, "pick_up_the_milk_and_place_it_in_the_basket")


def test_rerun_with_other_spec_names_fields(tmp_path):
    spec = get_preset("smoke")
    prepare_folder(tmp_path, spec, {"policy": "zero"})
    prepare_folder(tmp_path, spec, {"policy": "zero"})  # same spec: fine
    other = spec.model_copy(update={"seed": 1, "actions_per_chunk": 5})
    with pytest.raises(ResultsError, match=r"differing fields: \['actions_per_chunk', 'seed'\]"):
        prepare_folder(tmp_path, other, {"policy": "zero"})
    with pytest.raises(ResultsError, match=r"different policy; differing fields: \['policy'\]"):
        prepare_folder(tmp_path, spec, {"policy": "expert"})


def test_writer_drops_torn_line_and_reader_tolerates_it(tmp_path):
    path = tmp_path / "results.jsonl"
    rec = {"suite": "s", "task": 0, "episode": 0, "success": True, "steps": 3}
    path.write_text(json.dumps(rec) + "\n" + '{"suite": "s", "ta')
    assert [r["episode"] for r in read_records(tmp_path)] == [0]
    w = ResultWriter(path)
    w.append({**rec, "episode": 1})
    w.close()
    assert [r["episode"] for r in read_records(tmp_path)] == [0, 1]
    path.write_text('{"bad"\n' + json.dumps(rec) + "\n")
    with pytest.raises(ResultsError, match=r"results.jsonl:1: not valid JSON"):
        read_records(tmp_path)


@settings(derandomize=True, database=None, max_examples=50)
@given(n_keys=st.integers(0, 60), n=st.integers(1, 7))
def test_shards_partition_keys(n_keys, n):
    keys = [("libero_goal", i % 10, i // 10) for i in range(n_keys)]
    parts = [shard_keys(keys, (k, n)) for k in range(n)]
    merged = [k for p in parts for k in p]
    assert sorted(merged) == sorted(keys) and len(set(merged)) == len(keys)
    assert max(map(len, parts)) - min(map(len, parts)) <= 1


def test_parse_shard_errors():
    assert parse_shard("1/3") == (1, 3) and parse_shard(None) is None
    for bad in ("3/3", "a/b", "1", "-1/2"):
        with pytest.raises(ValueError, match="--shard"):
            parse_shard(bad)


def test_summary_counts():
    recs = [{"suite": "a", "task": 0, "episode": e, "success": e < 2, "error": "x" if e == 3 else None} for e in range(4)]
    recs += [{"suite": "b", "task": 1, "episode": 0, "success": True, "error": None}]
    s = summarize(recs)
    assert s["pooled"] == {"episodes": 5, "successes": 3, "errors": 1, "success_rate": 0.6}
    assert [(t["suite"], t["successes"], t["episodes"]) for t in s["tasks"]] == [("a", 2, 4), ("b", 1, 1)]
    assert "grasp" not in s  # records written before approaches were kept


def test_grasp_summary_reads_where_the_gripper_first_closed():
    def rec(e, offset):
        return {"suite": "a", "task": 0, "episode": e, "success": False, "error": None,
                "approach": {"object": "soup", "min_xy_m": 0.01, "close_step": None if offset is None else 30,
                             "close_offset_m": offset}}

    recs = [rec(0, [0.003, -0.004, 0.01]), rec(1, [0.03, 0.0, 0.02]), rec(2, [0.0, -0.025, 0.05]), rec(3, None),
            {"suite": "a", "task": 0, "episode": 4, "success": True, "error": None}]  # an older record: not counted
    g = summarize(recs)["grasp"]
    assert (g["episodes"], g["never_closed"], g["closed_over_object"], g["closed_beside"]) == (4, 1, 1, 2)
    assert g["reached_object"] == 4  # every one came within 1 cm at some step (min_xy_m 0.01)
    assert g["median_close_xy_m"] == pytest.approx(0.025) and g["median_close_z_m"] == pytest.approx(0.02)
    assert "1 over it" in summary_markdown(summarize(recs)) and "1 never closed" in summary_markdown(summarize(recs))
    nothing = summarize([rec(0, None)])["grasp"]
    assert nothing["never_closed"] == 1 and nothing["median_close_xy_m"] is None
    far = rec(1, None)
    far["approach"]["min_xy_m"] = 0.2  # a heading failure: never near the object
    assert summarize([far])["grasp"]["reached_object"] == 0


def test_axis_angle_and_preprocessing():
    angle = 0.7
    quat = np.array([0.0, 0.0, np.sin(angle / 2), np.cos(angle / 2)])  # xyzw, about z
    np.testing.assert_allclose(quat_to_axis_angle(quat), [0, 0, angle], atol=1e-12)
    np.testing.assert_allclose(quat_to_axis_angle(np.array([0, 0, 0, 1.0])), 0)
    img = np.full((40, 20, 3), 200, np.uint8)
    out = resize_with_pad(img, 32)
    assert out.shape == (32, 32, 3) and out[:, :8].max() == 0 and out[:, 8:24].min() > 0
    spec = get_preset("smoke")
    np.testing.assert_array_equal(postprocess_action(np.array([2, -3, 0, 0, 0, 0.5, 0.2]), spec), [1, -1, 0, 0, 0, 0.5, 1])
    raw = spec.model_copy(update={"binarize_gripper": False})
    assert postprocess_action(np.array([0, 0, 0, 0, 0, 0, -0.2]), raw)[-1] == pytest.approx(-0.2)


@settings(derandomize=True, database=None, max_examples=4, deadline=None)
@given(n=st.integers(1, 3), note=st.text(max_size=4))
def test_nothing_written_completely_is_lost_on_rerun(tmp_path_factory, n, note):
    """A run killed at any byte of its results file: the rerun keeps every whole record (with
    or without its newline), reruns only the rest, and ends with every key exactly once."""
    recs = [{"suite": "libero_object", "task": 0, "episode": e, "success": e % 2 == 0, "steps": 3 + e,
             "error": None, "note": note * e} for e in range(n)]
    lines = [(json.dumps(r, sort_keys=True) + "\n").encode() for r in recs]
    ends = np.cumsum([len(x) for x in lines])
    full = b"".join(lines)
    folder = tmp_path_factory.mktemp("cut")
    path = folder / "results.jsonl"
    for cut in range(len(full) + 1):  # every byte, the one between a record and its newline included
        path.write_bytes(full[:cut])
        whole = [r for r, end in zip(recs, ends) if end - 1 <= cut]  # its closing brace was written
        done = {r["episode"] for r in read_records(folder)}  # what a rerun skips
        assert done == {r["episode"] for r in whole}, cut
        w = ResultWriter(path)
        for r in recs:
            if r["episode"] not in done:
                w.append(r)
        w.close()
        assert read_records(folder) == whole + [r for r in recs if r["episode"] not in done], cut
        assert path.read_bytes().endswith(b"\n")


# --------------------------------------------------------------------------- what a policy is given


class _Recorder:
    """Returns zeros and keeps every batch's ``extra``."""

    def __init__(self, fields=None):
        self.fields, self.seen = fields, []

    def metadata(self):
        return {"action_dim": 7, "horizon": 8, **({} if self.fields is None else {"extra_fields": self.fields})}

    def reset(self, episode_ids):
        pass

    def predict(self, obs):
        self.seen.append(dict(obs.extra))
        return np.zeros((obs.batch_size, 8, 7), np.float32)


def _waiting(n=2):
    from wamcore.eval.runner import _Job, _Worker

    jobs = [_Job(suite="libero_object_swap", task=3, task_name="pick_up_x", episode=i, max_steps=10) for i in range(n)]
    obs = {"instruction": "pick up x", "images": {"main": np.zeros((8, 8, 3), np.uint8)},
           "state": np.zeros(8, np.float32), "step": 0, "privileged": None}
    return [_Worker(proc=None, conn=None, job=j, obs=dict(obs)) for j in jobs]


def test_a_policy_gets_only_the_extra_fields_its_metadata_declares():
    from wamcore.eval.runner import EvalInputError, _policy_step, requested_extra_fields

    spec = paper_spec()
    quiet = _Recorder()
    sends = _policy_step(quiet, spec, _waiting(), [], record=None, extra_fields=requested_extra_fields(quiet.metadata()))
    assert len(sends) == 2 and quiet.seen == [{}]  # no suite name, task, episode or seed
    asks = _Recorder(["task", "episode"])
    _policy_step(asks, spec, _waiting(), [], record=None, extra_fields=requested_extra_fields(asks.metadata()))
    assert asks.seen == [{"task": [3, 3], "episode": [0, 1]}]
    for bad, match in ((["suite", "placement"], r"names \['placement'\]"), ("suite", "expected a list")):
        with pytest.raises(EvalInputError, match=match):
            requested_extra_fields({"extra_fields": bad})
