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
    assert got[0]["suites"]["libero_object"]["draws"] == [{"successes": 4, "episodes": 50}]
    assert got[1]["suites"]["libero_object"]["draws"] == [{"successes": 6, "episodes": 50}]
    assert got[1]["suites"]["libero_object"]["mean"] == pytest.approx(0.12)
    want = {s["group"]: s for s in compare_folders(rows["rows"][0]["eval"], rows["rows"][1]["eval"])["suites"]}
    (v,) = got[1]["vs_reference"]["libero_object"]
    assert (v["only_reference"], v["only_this"]) == (want["libero_object"]["b_only_a"], want["libero_object"]["c_only_b"])
    assert v["p_value"] == pytest.approx(want["libero_object"]["p_value"])
    assert "| nearest | 1 | 12 % (12-12; 6/50) | 0 % (0-0; 0/50) |" in (tmp_path / "out" / "peers.md").read_text()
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


def test_the_lever_table_counts_where_the_gripper_first_closed(tmp_path):
    import shutil

    levers = _load("benchmarks/policy_levers.py")
    folder = tmp_path / "with_approach"
    shutil.copytree(A40I / "subgoal" / "step-00003000", folder)
    recs = [json.loads(line) for line in (folder / "results.jsonl").read_text().splitlines() if line.strip()]
    for r in recs:  # successes closed over the target, failures 3 cm beside it or never
        off = [0.004, 0.0, 0.01] if r["success"] else ([0.03, 0.0, 0.02] if r["episode"] % 2 else None)
        r["approach"] = {"object": "alphabet_soup_1", "min_xy_m": 0.004, "close_step": None if off is None else 40,
                         "close_offset_m": off}
    (folder / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    spec = {"base": "learned", "rows": [
        {"name": "learned", "what": "a40i", "eval": str(A40I / "subgoal" / "step-00003000")},
        {"name": "kept", "what": "the same records, with approaches", "eval": str(folder)}]}
    (tmp_path / "levers.json").write_text(json.dumps(spec))
    assert levers.main([str(tmp_path / "levers.json"), "--out", str(tmp_path / "out")]) == 0
    rows = json.loads((tmp_path / "out" / "levers.json").read_text())["rows"]
    wins = sum(r["success"] for r in recs)
    beside = sum(1 for r in recs if not r["success"] and r["episode"] % 2)
    assert "grasp" not in rows[0]
    g = rows[1]["grasp"]
    assert (g["closed_over_object"], g["closed_beside"], g["never_closed"]) == (wins, beside, len(recs) - wins - beside)
    assert g["reached_object"] == len(recs)  # min_xy_m 4 mm in every record
    cell = f"| {len(recs)} / {wins} / {beside} / {len(recs) - wins - beside} (3.0) |"
    assert cell in (tmp_path / "out" / "levers.md").read_text()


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
    # balancing: the lone demonstration at the soup's own slot is listed twice (2 / 1), the others once
    assert slots.balanced_repeats(t, [5, 6, 7]) == {"5": 2}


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


def _fake_train_record(path, recording, digest):
    path.write_text(json.dumps({"samples_seen": 800, "train_loop_s": 100.0, "wall_s": 110.0, "steps": 100,
                                "batch_size": 8, "epochs": 0.5,
                                "dataset": {"path": str(recording), "recording_digest": digest}}))
    return str(path)


def test_peers_table_over_draws_and_the_recording_each_peer_saw(tmp_path):
    """Mean and range over draws, the better peer per suite, wamcore's best and worst draw against
    it, and a peer trained on another recording than its entry names is refused."""
    from wamcore.data.lerobot import recording_digest
    from wamcore.data.synthetic import build_synthetic_dataset

    table = _load("benchmarks/peers/table.py")
    rec_a = build_synthetic_dataset(tmp_path / "rec_a", lengths=(6,), image_size=16, fps=20)
    rec_b = build_synthetic_dataset(tmp_path / "rec_b", lengths=(7,), image_size=16, fps=20)
    da, db = recording_digest(rec_a), recording_digest(rec_b)
    assert da != db and recording_digest(rec_a) == da
    learned, nosub = str(A40I / "subgoal" / "step-00003000"), str(A40I / "no_subgoal" / "step-00003000")
    peer = lambda i, rec, dig: {"eval": [nosub, learned][i], "recording": str(rec),  # noqa: E731
                                "train_peer": _fake_train_record(tmp_path / f"tp{i}.json", rec, dig)}
    rows = {"reference": "wamcore", "rows": [
        {"name": "wamcore", "draws": [{"eval": learned, "recording": str(rec_a)}, {"eval": nosub}]},
        {"name": "peer", "peer": True, "draws": [peer(0, rec_a, da), peer(1, rec_a, da)]}]}
    got = table.build(rows)
    w, pr = got["rows"]
    assert w["suites"]["libero_object"]["draws"] == [{"successes": 4, "episodes": 50}, {"successes": 6, "episodes": 50}]
    assert w["suites"]["libero_object"]["mean"] == pytest.approx(0.10)
    assert (w["suites"]["libero_object"]["min"], w["suites"]["libero_object"]["max"]) == (0.08, 0.12)
    assert pr["epochs"] == 0.5 and pr["samples_seen"] == 800
    v = got["versus_better_peer"]["libero_object"]
    assert v["peer"] == "peer" and v["best"]["draw"] == nosub and v["worst"]["draw"] == learned
    assert v["best"]["p_value"] == 1.0  # the same folder on both sides: no discordant keys
    assert (v["best"]["only_reference"], v["best"]["only_peer"]) == (0, 0)
    # a peer draw trained on recording b, whose entry names recording a: refused, naming both
    rows["rows"][1]["draws"][1] = {**peer(1, rec_b, db), "recording": str(rec_a)}
    with pytest.raises(SystemExit, match=r"row 'peer' draw 1: .* was trained on .*rec_b.*not on the recording"):
        table.build(rows)
    rows["rows"][1]["draws"][1] = {k: v for k, v in peer(1, rec_a, None).items()}
    with pytest.raises(SystemExit, match="no recording digest"):
        table.build(rows)
    rows["rows"][1]["draws"][1] = {k: v for k, v in peer(1, rec_a, da).items() if k != "recording"}
    with pytest.raises(SystemExit, match="must name the recording"):
        table.build(rows)
