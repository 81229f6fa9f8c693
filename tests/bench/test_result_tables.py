"""benchmarks/policy_levers.py and benchmarks/peers/table.py on committed results: the counts
are the folders' own, the tests are wamcore compare's, and unpairable folders are refused."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
A40I = ROOT / "results" / "learn" / "a40i" / "eval"


def _load(rel: str):
    spec = importlib.util.spec_from_file_location(Path(rel).stem, ROOT / rel)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_peers_table_counts_and_pairs_on_the_reference(tmp_path):
    from wamcore.eval.stats import compare_folders

    table = _load("benchmarks/peers/table.py")
    rows = {"reference": "learned", "rows": [
        {"name": "learned", "eval": str(A40I / "subgoal" / "step-00003000"), "samples_seen": 48000, "train_s": 1318},
        {"name": "nearest", "eval": str(A40I / "replay_nearest")}]}
    (tmp_path / "rows.json").write_text(json.dumps(rows))
    assert table.main([str(tmp_path / "rows.json"), "--out", str(tmp_path / "out")]) == 0
    got = json.loads((tmp_path / "out" / "peers.json").read_text())["rows"]
    assert got[0]["suites"]["libero_object"] == {"successes": 4, "episodes": 50}
    assert got[1]["suites"]["libero_object"] == {"successes": 6, "episodes": 50}
    want = {s["group"]: s for s in compare_folders(rows["rows"][0]["eval"], rows["rows"][1]["eval"])["suites"]}
    v = got[1]["vs_reference"]["libero_object"]
    assert (v["only_reference"], v["only_this"]) == (want["libero_object"]["b_only_a"], want["libero_object"]["c_only_b"])
    assert v["p_value"] == pytest.approx(want["libero_object"]["p_value"])
    assert "| nearest | 6 / 50 | 0 / 50 |" in (tmp_path / "out" / "peers.md").read_text()
    with pytest.raises(SystemExit, match="reference 'other'"):
        table.build({**rows, "reference": "other"})


def test_lever_table_compares_each_row_with_the_base(tmp_path):
    levers = _load("benchmarks/policy_levers.py")
    spec = {"base": "learned", "rows": [
        {"name": "learned", "what": "a40i", "eval": str(A40I / "subgoal" / "step-00003000")},
        {"name": "no subgoal", "what": "ablation", "eval": str(A40I / "no_subgoal" / "step-00003000")}]}
    (tmp_path / "levers.json").write_text(json.dumps(spec))
    assert levers.main([str(tmp_path / "levers.json"), "--out", str(tmp_path / "out")]) == 0
    rows = json.loads((tmp_path / "out" / "levers.json").read_text())["rows"]
    assert rows[1]["suites"]["libero_object"] == {"successes": 6, "episodes": 50}
    assert (rows[1]["vs_base"]["only_base"], rows[1]["vs_base"]["only_lever"]) == (2, 4)  # results/learn/a40i
    assert rows[1]["vs_base"]["p_value"] == pytest.approx(0.6875)


def test_a_lever_row_from_other_placements_gets_no_paired_test(tmp_path):
    levers = _load("benchmarks/policy_levers.py")
    spec = {"base": "learned", "rows": [
        {"name": "learned", "what": "a40i", "eval": str(A40I / "subgoal" / "step-00003000")},
        {"name": "elsewhere", "what": "its own recording", "eval": str(A40I / "no_subgoal" / "step-00003000"),
         "paired": False}]}
    (tmp_path / "levers.json").write_text(json.dumps(spec))
    assert levers.main([str(tmp_path / "levers.json"), "--out", str(tmp_path / "out")]) == 0
    row = json.loads((tmp_path / "out" / "levers.json").read_text())["rows"][1]
    assert "vs_base" not in row and row["paired"] is False
    assert "other placements: not paired" in (tmp_path / "out" / "levers.md").read_text()
    # "vs" pairs a row with another row than the base (its own training's reference)
    spec["rows"].append({"name": "after", "eval": str(A40I / "subgoal" / "step-00003000"), "vs": "elsewhere"})
    (tmp_path / "levers.json").write_text(json.dumps(spec))
    assert levers.main([str(tmp_path / "levers.json"), "--out", str(tmp_path / "out")]) == 0
    row = json.loads((tmp_path / "out" / "levers.json").read_text())["rows"][2]
    assert row["vs_base"]["reference"] == "elsewhere" and (row["vs_base"]["only_base"], row["vs_base"]["only_lever"]) == (4, 2)
    assert "vs elsewhere: 4 / 2" in (tmp_path / "out" / "levers.md").read_text()
    spec["rows"][2]["vs"] = "nobody"
    (tmp_path / "levers.json").write_text(json.dumps(spec))
    with pytest.raises(SystemExit, match="'vs' names no row"):
        levers.main([str(tmp_path / "levers.json")])


def test_placement_slots_assigns_each_object_its_nearest_official_spot():
    slots = _load("benchmarks/placement_slots.py")
    official = {"alphabet_soup_1": [0.0, 0.0], "butter_1": [0.2, 0.0], "basket_1": [0.0, 0.3]}
    swap = {"alphabet_soup_1": [0.2, 0.0], "butter_1": [0.0, 0.0], "basket_1": [0.0, 0.3]}
    rec = [{"key": "a", "placement": {"alphabet_soup_1": [0.01, 0.0], "butter_1": [0.19, 0.01], "basket_1": [0, 0.3]}},
           {"key": "b", "placement": {"alphabet_soup_1": [0.21, 0.0], "butter_1": [0.02, 0.0], "basket_1": [0, 0.3]}},
           {"key": "c", "placement": {"alphabet_soup_1": [0.18, 0.02], "butter_1": [0.0, 0.3], "basket_1": [0, 0.02]}}]
    t = slots.slot_table(rec, official, swap)
    assert t["target_slot_counts"] == {"alphabet_soup_1": 1, "butter_1": 2}
    assert [r["shuffled"] for r in t["rows"]] == [False, True, True]
    assert t["target_at_swap_slot"] == 2 and t["exact_swap_permutation"] == 1


def test_probe_first_chunk_scores_each_layout_by_the_nearer_mean():
    probe = _load("benchmarks/probe_first_chunk.py")
    true = np.array([[1.0, 0.0], [1.2, 0.0], [0.0, 1.0], [0.0, 1.1]])
    layout = ["a", "a", "b", "b"]
    seeing = probe.layout_agreement(true * 0.9, true, layout)
    assert seeing["a"]["nearer_own_layout"] == seeing["b"]["nearer_own_layout"] == 1.0
    assert seeing["a"]["cosine"] > 0.99
    blind = probe.layout_agreement(np.array([[0.0, 1.0]] * 4), true, layout)  # heads to b's spot from both
    assert blind["a"]["nearer_own_layout"] == 0.0 and blind["b"]["nearer_own_layout"] == 1.0
    assert blind["a"]["cosine"] < 0.01
    with pytest.raises(ValueError, match="at least two"):
        probe.layout_agreement(true, true, ["a"] * 4)


def test_probe_scene_agreement_counts_scenes_nearer_the_expected_layout():
    probe = _load("benchmarks/probe_first_chunk.py")
    means = {"a": np.array([1.0, 0.0]), "b": np.array([0.0, 1.0])}
    pred = np.array([[0.9, 0.1], [0.8, 0.0], [0.1, 0.9], [0.0, 1.2]])
    r = probe.scene_agreement(pred, means, "a")
    assert r["nearer_expected_layout"] == 0.5 and r["n"] == 4
    assert probe.scene_agreement(pred, means, "b")["nearer_expected_layout"] == 0.5
    assert probe.scene_agreement(pred[:2], means, "a")["nearer_expected_layout"] == 1.0
    with pytest.raises(ValueError, match="'c'"):
        probe.scene_agreement(pred, means, "c")


def test_layout_probe_reads_a_layout_that_is_there_and_not_one_that_is_not():
    probe = _load("benchmarks/layout_probe.py")
    rng = np.random.default_rng(0)
    y_ep = np.repeat([False, True], 20)
    groups = np.repeat(np.arange(40), 2)  # two frames per episode: folds must keep them together
    x = rng.normal(size=(80, 20))
    x[:, 7] += np.where(np.repeat(y_ep, 2), 3.0, -3.0)  # one feature carries the layout
    assert probe.cv_accuracy(x, np.repeat(y_ep, 2), groups, 1.0, folds=10) >= 0.95
    chance = probe.cv_accuracy(x, np.repeat(rng.permutation(y_ep), 2), groups, 1.0, folds=10)
    assert 0.2 < chance < 0.8
