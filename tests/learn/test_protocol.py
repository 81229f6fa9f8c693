"""Issue 39's validation / test protocol without a simulator: held-out slot maps, validation
sets, the test split, the test ledger, the protocol size and the generated results index."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from wamcore.eval.placements import PlacementSpec, allowed_slots, at_slots, contains_slots
from wamcore.eval.protocol import (
    LEDGER_FILE,
    SlotMap,
    TestReuseError,
    ValSplit,
    check_test_allowed,
    close_test_evaluation,
    ledger_summary,
    open_test_evaluation,
    read_ledger,
    split_verdict,
)
from wamcore.eval.spec import EvalSpec, learn_spec
from wamcore.learn.recipe import (MEASURED, SIZES, RecipeSize, default_steps, record_spec, run_config, run_recipe,
                                  val_spec, with_draw)
from wamcore.learn.recipe import test_spec as make_test_spec

ROOT = Path(__file__).resolve().parents[2]
GROUP = ("alphabet_soup_1", "butter_1", "cream_cheese_1", "milk_1")
ROAM = SIZES["cpu_roam"]


def _pl(**kw):
    base = dict(seed=1000, anchored=("basket_1", *GROUP), shuffle=GROUP, yaw_range=0.0, jitter=0.03)
    return PlacementSpec(**{**base, **kw})


# --------------------------------------------------------------------------- slot maps


def test_slot_maps_that_cannot_be_held_out_are_errors_naming_the_field():
    with pytest.raises(ValueError, match=r"placements.exclude\[0\].*'tomato_sauce_1'.*not in placements.shuffle"):
        _pl(exclude=({"alphabet_soup_1": "tomato_sauce_1"},))
    with pytest.raises(ValueError, match=r"placements.exclude\[0\].*two objects at one slot"):
        _pl(exclude=({"alphabet_soup_1": "milk_1", "butter_1": "milk_1"},))
    with pytest.raises(ValueError, match=r"placements.require: needs shuffle_fraction 1"):
        _pl(require=({"alphabet_soup_1": "milk_1"},), shuffle_fraction=0.5)
    with pytest.raises(ValueError, match=r"placements.exclude\[0\].*official layout's"):
        _pl(exclude=({"alphabet_soup_1": "alphabet_soup_1"},), shuffle_fraction=0.5)
    with pytest.raises(ValueError, match=r"placements.slot_radius"):
        _pl(exclude=({"alphabet_soup_1": "milk_1"},), jitter=0.04)
    everywhere = tuple({"alphabet_soup_1": s} for s in GROUP)
    with pytest.raises(ValueError, match="no permutation"):
        _pl(exclude=everywhere)
    with pytest.raises(ValueError, match="no permutation"):  # required and excluded at once
        _pl(require=({"alphabet_soup_1": "milk_1"},), exclude=({"alphabet_soup_1": "milk_1"},))


@settings(max_examples=30, deadline=None)
@given(perm=st.permutations(GROUP), target=st.sampled_from(GROUP[1:]))
def test_a_held_out_map_is_never_allowed_and_a_required_one_always_held(perm, target):
    slots = dict(zip(GROUP, perm))
    held = {"alphabet_soup_1": target}
    ex = _pl(exclude=(held,))
    req = _pl(require=(held,), exclude=({"butter_1": "butter_1"},))
    assert allowed_slots(ex, slots) == (slots["alphabet_soup_1"] != target)
    assert allowed_slots(req, slots) == (slots["alphabet_soup_1"] == target and slots["butter_1"] != "butter_1")
    # without maps nothing changes: only the derangement rejects (the sampler draws as before)
    assert allowed_slots(_pl(), slots)
    assert allowed_slots(_pl(shuffle_derange=True), slots) == all(slots[n] != n for n in GROUP)


def test_roaming_objects_are_anchored_ones_and_never_roam_off_a_required_slot():
    with pytest.raises(ValueError, match=r"placements.roam: \['bowl_1'\] are not in placements.anchored"):
        _pl(roam=("bowl_1",))
    with pytest.raises(ValueError, match=r"placements.roam: .* names an object twice"):
        _pl(roam=("alphabet_soup_1", "alphabet_soup_1"))
    with pytest.raises(ValueError, match=r"placements.require: needs roam_fraction 0"):
        _pl(roam=("alphabet_soup_1",), require=({"alphabet_soup_1": "milk_1"},), shuffle_fraction=1.0)
    assert _pl(roam=("alphabet_soup_1",), roam_fraction=0.0, require=({"alphabet_soup_1": "milk_1"},)).roam
    with pytest.raises(ValueError, match=r"roam: \['bowl_1'\] are not in anchored"):
        _roam(roam=["bowl_1"])
    # unset, neither field is saved: specs saved before roam existed compare equal
    assert not {"roam", "roam_fraction"} & set(_pl().model_dump(mode="json"))
    assert _pl(roam=("alphabet_soup_1",)).model_dump(mode="json")["roam_fraction"] == 0.5


def test_a_roaming_size_records_the_target_roaming_and_validates_it_at_its_slots():
    size = _roam(roam=["alphabet_soup_1"], roam_fraction=0.25)
    rec = record_spec(size)
    assert rec.placements.roam == ("alphabet_soup_1",) and rec.placements.roam_fraction == 0.25
    train, held = (val_spec(size, v) for v in size.val)
    assert train.placements.roam == ("alphabet_soup_1",) and train.placements.roam_fraction == 0.25
    # the held-out val set keeps the target at its held-out slot: the keys of the size without roam
    assert held.placements.roam == ()
    assert held.model_dump(mode="json") == val_spec(ROAM, ROAM.val[1]).model_dump(mode="json")


def test_at_slots_is_within_the_radius_of_the_named_slot():
    slot_xy = {"alphabet_soup_1": [0.0, 0.0], "butter_1": [0.2, 0.0]}
    near = {"alphabet_soup_1": [0.2 + 0.049, 0.0, 0.0, 0.0]}
    assert at_slots(near, {"alphabet_soup_1": "butter_1"}, slot_xy, 0.05)
    assert not at_slots({"alphabet_soup_1": [0.2 + 0.051, 0.0]}, {"alphabet_soup_1": "butter_1"}, slot_xy, 0.05)
    assert contains_slots({"alphabet_soup_1": "butter_1", "butter_1": "alphabet_soup_1"}, {"alphabet_soup_1": "butter_1"})


def test_unused_protocol_fields_leave_every_committed_eval_spec_as_saved():
    # specs saved before the fields existed compare equal (resume, compare): no new key appears
    saved = sorted((ROOT / "results" / "learn").rglob("eval_spec.json"))
    assert len(saved) > 20
    for path in saved:
        raw = json.loads(path.read_text())
        dumped = EvalSpec.model_validate(raw).model_dump(mode="json")
        # a protocol field appears only in the specs saved with it (the val splits of issue 39)
        added = {"split", "goals", "instruction_source"} & (set(dumped) - set(raw))
        assert not added, (path, added)
        added = {"exclude", "require", "slot_radius"} & (set(dumped.get("placements") or {})
                                                         - set(raw.get("placements") or {}))
        assert not added, (path, added)
    assert "exclude" not in record_spec(SIZES["cpu"]).model_dump(mode="json")["placements"]
    assert not {"split", "goals", "instruction_source"} & set(record_spec(SIZES["cpu"]).model_dump(mode="json"))


# --------------------------------------------------------------------------- splits


def test_val_sets_are_fresh_placements_and_test_the_official_init_states():
    rec = record_spec(ROAM)
    train, held = (val_spec(ROAM, v) for v in ROAM.val)
    assert rec.placements.exclude == ({"alphabet_soup_1": "butter_1"}, {"alphabet_soup_1": "salad_dressing_1"})
    assert {train.placements.seed, held.placements.seed}.isdisjoint({rec.placements.seed})
    assert train.placements.model_copy(update={"seed": rec.placements.seed}) == rec.placements
    assert held.placements.require == ({"alphabet_soup_1": "salad_dressing_1"},)
    assert held.placements.exclude == ({"alphabet_soup_1": "butter_1"},) and held.placements.shuffle_fraction == 1.0
    for v, s in zip(ROAM.val, (train, held)):
        assert s.split == v.name and s.trials_per_task == v.trials and s.actions_per_chunk == 8 and s.render_cameras
    test = make_test_spec(ROAM)
    assert test.split == "test" and test.placements is None
    assert test.model_dump(mode="json") == {**learn_spec().model_dump(mode="json"), "split": "test"}
    with pytest.raises(ValueError, match="split: 'val_x' is a validation split"):
        EvalSpec.model_validate({**learn_spec().model_dump(mode="json"), "split": "val_x"})
    with pytest.raises(ValueError, match="split: 'test' is a test split"):
        EvalSpec.model_validate({**train.model_dump(mode="json"), "split": "test"})


def _roam(**kw):
    return RecipeSize.model_validate({**ROAM.model_dump(mode="json"), **kw})


def test_a_protocol_size_that_breaks_the_protocol_names_the_field():
    val = [v.model_dump() for v in ROAM.val]
    with pytest.raises(ValueError, match=r"val\[0\].seed: 3000 is the recording's placement seed"):
        _roam(val=[{**val[0], "seed": 3000}, val[1]])
    with pytest.raises(ValueError, match=r"--draw 2000: .*val\[0\].seed: 5000"):
        with_draw(ROAM, 2000)
    assert with_draw(ROAM, 2).recording_seed == 3002 and record_spec(with_draw(ROAM, 2)).placements.seed == 3002
    with pytest.raises(ValueError, match=r"val\[0\].seed: 5000 is another"):
        _roam(val=[val[0], {**val[1], "seed": 5000}])
    keep = ROAM.held_out[1].model_dump()
    with pytest.raises(ValueError, match=r"held_out\[0\].slots.*'basket_1'"):
        _roam(held_out=[{"name": "x", "slots": {"alphabet_soup_1": "basket_1"}, "measured_by": "test"}, keep])
    with pytest.raises(ValueError, match=r"held_out\[0\].slots.*official layout's"):
        _roam(held_out=[{"name": "x", "slots": {"alphabet_soup_1": "alphabet_soup_1"}, "measured_by": "test"}, keep])
    with pytest.raises(ValueError, match=r"val\[1\].layouts: 'held_out' needs"):
        _roam(held_out=[ROAM.held_out[0].model_dump()])
    with pytest.raises(ValueError, match="test_checkpoint: a size with val sets"):
        _roam(test_checkpoint=None)
    with pytest.raises(ValueError, match="test_checkpoint: 1000 is not a kept"):
        _roam(test_checkpoint=1000)
    with pytest.raises(ValueError, match="test_checkpoint: 4200 is not a kept"):
        _roam(test_checkpoint=4200)
    with pytest.raises(ValueError, match=r"held_out: names \['swap', 'swap'\]"):
        _roam(held_out=[ROAM.held_out[0].model_dump()] * 2)
    assert _roam(test_checkpoint=3500).test_checkpoint == 3500


def test_a_protocol_size_runs_val_and_test_never_eval(tmp_path):
    assert default_steps(ROAM) == ("record", "record_clean", "check", "stage1", "stage2", "val", "test", "baseline",
                                   "plot")
    assert "val" not in default_steps(SIZES["cpu"]) and "eval" in default_steps(SIZES["cpu"])
    with pytest.raises(ValueError, match="steps: eval evaluates the official init states"):
        run_recipe(tmp_path / "r", ROAM, steps=("eval",), progress=False)
    with pytest.raises(ValueError, match=r"steps: \['test'\] need a size with a protocol"):
        run_recipe(tmp_path / "c", SIZES["ci"], steps=("test",), progress=False)
    assert not (tmp_path / "r").exists()  # refused before any folder is made


def test_every_named_size_is_measured_or_marked_unmeasured():
    assert set(MEASURED) == set(SIZES)
    for name, folder in MEASURED.items():
        if folder is not None:
            assert (ROOT / "results" / "learn" / folder / "recipe.json").is_file(), name
    # an unmeasured size claims no committed run: no recipe.json under results/learn has its size
    unmeasured = {n: SIZES[n].model_dump(mode="json") for n, f in MEASURED.items() if f is None}
    for path in (ROOT / "results" / "learn").rglob("recipe.json"):
        size = json.loads(path.read_text()).get("size")
        assert all(size != s for s in unmeasured.values()), path


# --------------------------------------------------------------------------- the check's logic


def test_split_verdict_finds_held_out_recordings_and_coinciding_val_layouts():
    slots = {"alphabet_soup_1": [0.0, 0.0, 0, 0], "butter_1": [0.2, 0.0, 0, 0], "milk_1": [0.0, 0.3, 0, 0]}
    swap = SlotMap(name="swap", slots={"alphabet_soup_1": "butter_1"}, measured_by="test")
    own = {"alphabet_soup_1": [0.01, 0.0, 0, 0], "butter_1": [0.2, 0.01, 0, 0], "milk_1": [0.0, 0.3, 0, 0]}
    swapped = {"alphabet_soup_1": [0.21, 0.0, 0, 0], "butter_1": [0.0, 0.01, 0, 0], "milk_1": [0.0, 0.3, 0, 0]}
    rec = [{"key": "r/0/0", "task": 0, "placement": own}, {"key": "r/0/1", "task": 0, "placement": swapped}]
    tests = {("libero_object", 0): [slots]}
    fresh = {"alphabet_soup_1": [0.0, 0.3, 0, 0], "butter_1": [0.2, 0.0, 0, 0], "milk_1": [0.0, 0.0, 0, 0]}
    val = {"val_a": {"seed": 5000, "require": {0: [{"alphabet_soup_1": "milk_1"}]},
                     "layouts": [{"key": "val_a/0/0", "task": 0, "placement": fresh}]}}
    good = split_verdict(rec[:1], {0: slots}, tests, val, [swap], 0.05)
    assert good["ok"] and good["problems"] == [] and good["val"]["val_a"]["min_distance_to_recording_m"] > 0.2
    bad = split_verdict(rec, {0: slots}, tests, val, [swap], 0.05)
    assert bad["recorded_held_out"] == [{"key": "r/0/1", "held_out": "swap"}] and not bad["ok"]
    assert "held_out 'swap': recorded in r/0/1" in bad["problems"]
    # a val layout within 1 cm of the recording and of a test init state, and one without its map
    copies = {"val_b": {"seed": 5001, "require": {0: [{"alphabet_soup_1": "milk_1"}]},
                        "layouts": [{"key": "val_b/0/0", "task": 0, "placement": own}]}}
    got = split_verdict(rec[:1], {0: slots}, tests, copies, [swap], 0.05)
    assert got["val"]["val_b"]["coincide_with_recording"] and got["val"]["val_b"]["coincide_with_test"]
    assert got["val"]["val_b"]["without_required_map"] == ["val_b/0/0"]
    assert any("coincides with test key libero_object/0/0" in p for p in got["problems"])
    assert any("coincides with the recording's" in p for p in got["problems"])


def test_split_verdict_applies_a_task_s_maps_to_that_task_alone():
    slots = {"alphabet_soup_1": [0.0, 0.0, 0, 0], "butter_1": [0.2, 0.0, 0, 0], "milk_1": [0.0, 0.3, 0, 0]}
    swapped = {"alphabet_soup_1": [0.21, 0.0, 0, 0], "butter_1": [0.0, 0.01, 0, 0], "milk_1": [0.0, 0.3, 0, 0]}
    only1 = SlotMap(name="swap", slots={"alphabet_soup_1": "butter_1"}, measured_by="test", task=1)
    rec = [{"key": f"r/{t}/0", "task": t, "placement": swapped} for t in (0, 1)]
    got = split_verdict(rec, {0: slots, 1: slots}, {}, {}, [only1], 0.05)
    assert got["recorded_held_out"] == [{"key": "r/1/0", "held_out": "swap"}]
    # per-task required maps: task 0's layout needs none, task 1's needs the soup at the milk's
    at_butter = {"key": "v/0/0", "task": 0, "placement": swapped}
    val = {"v": {"seed": 5000, "require": {0: [], 1: [{"alphabet_soup_1": "milk_1"}]},
                 "layouts": [at_butter, {**at_butter, "key": "v/1/0", "task": 1}]}}
    got = split_verdict([], {0: slots, 1: slots}, {}, val, [], 0.05)
    assert got["val"]["v"]["without_required_map"] == ["v/1/0"]


def test_per_task_placements_replace_the_shared_fields_for_their_task_alone():
    spec = _pl(per_task={3: {"anchored": ("basket_1", "ketchup_1", "milk_1"), "shuffle": ("ketchup_1", "milk_1"),
                             "exclude": ({"ketchup_1": "milk_1"},)}})
    three = spec.for_task(3)
    assert three.shuffle == ("ketchup_1", "milk_1") and three.exclude == ({"ketchup_1": "milk_1"},)
    assert three.jitter == spec.jitter and not three.per_task
    assert spec.for_task(0).shuffle == GROUP and spec.for_task(0).exclude == ()
    assert PlacementSpec.model_validate_json(spec.model_dump_json()) == spec  # JSON keys are strings
    assert spec.model_dump(mode="json")["per_task"]["3"] == {"anchored": ["basket_1", "ketchup_1", "milk_1"],
                                                             "shuffle": ["ketchup_1", "milk_1"],
                                                             "exclude": [{"ketchup_1": "milk_1"}]}
    with pytest.raises(ValueError, match=r"placements.per_task\[2\]: placements.shuffle: \['bowl_1'\] are not in"):
        _pl(per_task={2: {"shuffle": ("bowl_1",)}})
    with pytest.raises(ValueError, match=r"placements.per_task\[2\]: .*needs roam_fraction 0"):
        _pl(per_task={2: {"roam": ("alphabet_soup_1",), "require": ({"alphabet_soup_1": "milk_1"},)}},
            shuffle_fraction=1.0)


def test_the_ten_task_size_gives_each_task_its_own_objects_and_maps(tmp_path):
    size = SIZES["cpu_objects10"]
    run = run_config(tmp_path, size)  # its policy fields build (guidance needs instruction dropout)
    assert run.policy.loss.instruction_dropout == 0.1 and run.policy.expert.visual_standardize
    rec, (train, held) = record_spec(size).placements, (val_spec(size, v).placements for v in size.val)
    for t in size.tasks:
        lay, maps = size.layout(t), size.maps(t)
        assert [m.measured_by for m in maps] == ["test", "val"] and {m.task for m in maps} == {t}
        r = rec.for_task(t)
        assert r.shuffle == lay.shuffle and set(r.anchored) == {"basket_1", *lay.shuffle}
        assert list(r.exclude) == [m.slots for m in maps] and r.require == ()
        assert train.for_task(t).exclude == r.exclude and train.for_task(t).seed == 5100
        h = held.for_task(t)
        assert list(h.require) == [maps[1].slots] and list(h.exclude) == [maps[0].slots] and h.roam == ()
    assert val_spec(size, size.val[1]).goals is None and val_spec(size, size.val[0]).goals == size.goals
    assert make_test_spec(size).placements is None and make_test_spec(size).goals is None
    assert [s.tasks for s in make_test_spec(size).suites] == [tuple(range(10))] * 2


def test_a_ten_task_size_that_breaks_its_layouts_names_the_task_and_field():
    size = SIZES["cpu_objects10"].model_dump(mode="json")

    def bad(**kw):
        return RecipeSize.model_validate({**size, **kw})

    with pytest.raises(ValueError, match=r"task_layouts: tasks \[12\] are not in tasks"):
        bad(task_layouts={**size["task_layouts"], "12": size["task_layouts"]["0"]})
    maps = size["held_out"]
    with pytest.raises(ValueError, match=r"held_out\[0\].task: 11 is not in tasks"):
        bad(held_out=[{**maps[0], "task": 11}, *maps[1:]])
    # task 3's scene has no butter: a map naming it is an error naming the map and the task
    with pytest.raises(ValueError, match=r"held_out\[6\].slots \(task 3\).*'butter_1'.*not in placements.shuffle"):
        bad(held_out=[*maps[:6], {**maps[6], "slots": {"bbq_sauce_1": "butter_1"}}, *maps[7:]])
    without_val = [m for m in maps if not (m["task"] == 5 and m["measured_by"] == "val")]
    with pytest.raises(ValueError, match=r"val\[1\].layouts: 'held_out' needs .* for task 5"):
        bad(held_out=without_val)
    with pytest.raises(ValueError, match=r"task_layouts\[2\].roam: \['bowl_1'\] are not in anchored"):
        bad(task_layouts={**size["task_layouts"], "2": {**size["task_layouts"]["2"], "roam": ["bowl_1"]}})


# --------------------------------------------------------------------------- the test ledger


def test_the_ledger_counts_each_test_evaluation_once_and_refuses_a_second(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    entry, folder = open_test_evaluation(run, "subgoal", 4000)
    assert entry["n"] == 1 and folder == run / "eval/test/subgoal/01-step-00004000"
    # an interrupted evaluation resumes in its folder and is not counted again
    again, folder2 = open_test_evaluation(run, "subgoal", 4000)
    assert again["n"] == 1 and folder2 == folder and len(read_ledger(run)["evaluations"]) == 1
    summary = {"suites": [{"suite": "libero_object", "successes": 3, "episodes": 4}]}
    close_test_evaluation(run, 1, summary)
    saved = (run / LEDGER_FILE).read_bytes()
    for arm, step in (("subgoal", 4000), ("subgoal", 3500), ("no_subgoal", 4000)):
        with pytest.raises(TestReuseError, match=r"test_ledger.json: evaluations: .*1 test evaluation\(s\) of its limit 1"
                                                 r".*--allow-test-reuse"):
            open_test_evaluation(run, arm, step)
        assert (run / LEDGER_FILE).read_bytes() == saved  # nothing recorded lost or changed
    second, f2 = open_test_evaluation(run, "subgoal", 3500, allow_test_reuse=True)
    assert second["n"] == 2 and f2.name == "02-step-00003500" and second["allow_test_reuse"] is True
    got = ledger_summary(run)
    assert got["test_evaluations"] == 2 and got["evaluations"][0]["results"] == {"libero_object": [3, 4]}
    assert got["evaluations"][0]["finished"] and not got["evaluations"][1]["finished"]
    # a ledger edited to a higher limit or with entries dropped does not open test again
    kept = (run / LEDGER_FILE).read_text()
    (run / LEDGER_FILE).write_text(json.dumps({**json.loads(kept), "limit": 9}))
    with pytest.raises(TestReuseError, match="2 test evaluation"):
        open_test_evaluation(run, "subgoal", 3000)
    folder.mkdir(parents=True)
    f2.mkdir(parents=True)
    (run / LEDGER_FILE).write_text(json.dumps({"limit": 1, "evaluations": []}))
    with pytest.raises(TestReuseError, match=r"holds test folders it does not list: \['eval/test/subgoal/01-step"):
        open_test_evaluation(run, "subgoal", 4000)
    (run / LEDGER_FILE).write_text("{not json")
    with pytest.raises(TestReuseError, match="unreadable"):
        check_test_allowed(run, "subgoal", 4000)
    assert (run / LEDGER_FILE).read_text() == "{not json"


def test_a_test_step_past_the_ledger_is_refused_before_anything_runs(tmp_path, capsys):
    from wamcore.cli.main import main

    size = RecipeSize.model_validate({**SIZES["ci"].model_dump(mode="json"), "test_checkpoint": 4})
    out = tmp_path / "run"
    with pytest.raises(RuntimeError, match=r"no checkpoint step-00000004 \(size.test_checkpoint\)"):
        run_recipe(out, size, steps=("test",), progress=False)
    assert not (out / LEDGER_FILE).exists()  # a checkpoint missing costs no test evaluation
    open_test_evaluation(out, "subgoal", 4)
    close_test_evaluation(out, 1, {"suites": []})
    saved = (out / LEDGER_FILE).read_bytes()
    size_file = tmp_path / "size.json"
    size_file.write_text(size.model_dump_json())
    assert main(["learn", "run", "--out", str(out), "--size", str(size_file), "--steps", "test", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "test_ledger.json: evaluations" in err and "--allow-test-reuse" in err
    assert (out / LEDGER_FILE).read_bytes() == saved and not (out / "timings.json").exists()
    # with reuse allowed it gets past the ledger (to the missing checkpoint here) and counts nothing yet
    assert main(["learn", "run", "--out", str(out), "--size", str(size_file), "--steps", "test", "--no-progress",
                 "--allow-test-reuse"]) == 2
    assert "size.test_checkpoint" in capsys.readouterr().err and (out / LEDGER_FILE).read_bytes() == saved
    assert main(["learn", "ledger", str(out)]) == 0
    assert json.loads(capsys.readouterr().out)["test_evaluations"] == 1


# --------------------------------------------------------------------------- the results index


def _folder(path: Path, spec: EvalSpec, outcomes: dict[str, list[int]], policy: dict, prov: dict | None = None):
    path.mkdir(parents=True)
    (path / "eval_spec.json").write_text(spec.to_json())
    (path / "policy.json").write_text(json.dumps(policy))
    path.joinpath("results.jsonl").write_text("".join(
        json.dumps({"suite": s, "task": 0, "episode": i, "success": bool(ok), "steps": 1, "error": None}) + "\n"
        for s, oks in outcomes.items() for i, ok in enumerate(oks)))
    if prov is not None:
        (path / "provenance.json").write_text(json.dumps(prov))


def test_the_results_index_is_generated_from_each_folders_files(tmp_path, capsys):
    from wamcore.cli.main import main

    root = tmp_path / "results" / "learn"
    new = root / "roam" / "draw0"
    new.mkdir(parents=True)
    (new / "recipe.json").write_text(json.dumps({"size": ROAM.model_dump(mode="json"), "backbone": "qwen3vl",
                                                 "overrides": []}))
    test = make_test_spec(ROAM).model_copy(update={"trials_per_task": 2})
    prov = {"start": {"date": "2027-01-02T03:04:05Z", "load_avg": [2.1, 2, 2], "code_commit": "abcdef123456",
                      "code_dirty": False}, "end": {"load_avg": [2.5, 2, 2]}}
    open_test_evaluation(new, "subgoal", 4000)  # the ledger counts it before the folder is made
    _folder(new / "eval/test/subgoal/01-step-00004000", test,
            {"libero_object": [1, 1], "libero_object_swap": [0, 1]}, {"name": "learn-qwen3vl", "policy":
                                                                       "run/step-00004000"}, prov)
    _folder(new / "eval/val/val_heldout/subgoal/step-00004000", val_spec(ROAM, ROAM.val[1]).model_copy(
        update={"trials_per_task": 3}), {"libero_object": [1, 0, 0]}, {"name": "learn-qwen3vl"})
    old = root / "old"
    old.mkdir()
    (old / "size.json").write_text(SIZES["cpu"].model_copy(update={"demos_per_task": 40}).model_dump_json())
    _folder(old / "eval/subgoal/step-00003000", learn_spec().model_copy(update={"trials_per_task": 1}),
            {"libero_object": [1]}, {"name": "learn-qwen3vl", "policy": "x/step-00003000"})
    _folder(old / "eval/replay_nearest", learn_spec().model_copy(update={"trials_per_task": 1}),
            {"libero_object": [0]}, {"name": "replay-nearest", "policy": "replay:x:nearest"})
    assert main(["learn", "index", str(root)]) == 0
    rows = {r["folder"]: r for r in json.loads((root / "INDEX.json").read_text())["rows"]}
    t = rows["roam/draw0/eval/test/subgoal/01-step-00004000"]
    assert t["split"] == "test" and t["success"] == {"libero_object": [2, 2], "libero_object_swap": [1, 2]}
    assert t["test_ledger"] == "1 (limit 1)" and t["date"] == "2027-01-02T03:04:05Z"
    assert t["machine_load"] == "2.1-2.5" and t["code_commit"] == "abcdef1" and t["keys"].endswith("x2")
    assert t["differs_from_default"].startswith("= size cpu_roam: ") and "held_out=" in t["differs_from_default"]
    v = rows["roam/draw0/eval/val/val_heldout/subgoal/step-00004000"]
    assert v["split"] == "val_heldout" and v["success"] == {"libero_object": [1, 3]} and v["date"] == "uncommitted"
    o = rows["old/eval/subgoal/step-00003000"]
    assert o["differs_from_default"] == "demos_per_task=40" and o["split"].startswith("test keys")
    assert o["test_ledger"] == "no ledger (1 policy evaluations of this run on the official keys)"
    assert o["machine_load"] == "not recorded" and o["policy"] == "learn-qwen3vl step-00003000"
    md = (root / "INDEX.md").read_text()
    assert "wamcore learn index results/learn" in md and md.count("\n| `") == 4
    assert "| 1 (limit 1) |" in md


def test_the_committed_results_index_is_the_generated_one():
    from wamcore.learn.index import index_rows, render_markdown

    root = ROOT / "results" / "learn"
    rows = index_rows(root)
    assert json.loads((root / "INDEX.json").read_text())["rows"] == rows, "rerun: wamcore learn index results/learn"
    assert (root / "INDEX.md").read_text() == render_markdown(rows, "results/learn")


def test_the_report_shows_the_split_and_the_runs_test_ledger(tmp_path):
    from wamcore.eval.report import build_report

    run = tmp_path / "run"
    folder = run / "eval/test/subgoal/01-step-00004000"
    _folder(folder, make_test_spec(ROAM).model_copy(update={"trials_per_task": 1}),
            {"libero_object": [1], "libero_object_swap": [0]}, {"name": "learn-qwen3vl", "policy": "p"})
    page = build_report(folder, tmp_path / "rep").read_text()
    assert "split <b>test</b>" in page and "test ledger" not in page  # no ledger yet: nothing claimed
    (run / LEDGER_FILE).write_text(json.dumps({"limit": 1, "evaluations": [
        {"n": 1, "arm": "subgoal", "step": 4000, "folder": "eval/test/subgoal/01-step-00004000", "finished": None}]}))
    page = build_report(folder, tmp_path / "rep2").read_text()
    assert "test ledger of this run: 1 test evaluation(s), limit 1 (../../../../test_ledger.json)" in page


def test_success_vs_steps_draws_each_validation_set_and_its_replay(tmp_path):
    from wamcore.learn.recipe import plot_success_vs_steps

    spec = val_spec(ROAM, ROAM.val[0])
    _folder(tmp_path / "eval/val/val_train/subgoal/step-00002000", spec, {"libero_object": [0, 1]}, {"name": "p"})
    _folder(tmp_path / "eval/val/val_train/subgoal/step-00004000", spec, {"libero_object": [1, 1]}, {"name": "p"})
    _folder(tmp_path / "eval/val/val_heldout/subgoal/step-00004000", spec, {"libero_object": [0, 0, 1]}, {"name": "p"})
    _folder(tmp_path / "eval/val/val_train/replay_nearest_clean", spec, {"libero_object": [1, 0, 0, 0]}, {"name": "r"})
    got = json.loads(Path(plot_success_vs_steps(tmp_path)["json"]).read_text())
    assert [(p["step"], p["successes"]) for p in got["points"]["val_train/subgoal/libero_object"]] == [(2000, 1),
                                                                                                      (4000, 2)]
    assert got["points"]["val_heldout/subgoal/libero_object"][0]["episodes"] == 3
    assert got["baselines"] == {"val_train/replay_nearest_clean/libero_object": 0.25}


def test_learn_spec_writes_a_splits_eval_spec_for_wamcore_eval(tmp_path, capsys):
    from wamcore.cli.main import main
    from wamcore.eval.spec import load_spec

    out = tmp_path / "val.json"
    assert main(["learn", "spec", "--size", "cpu_roam", "--split", "val_heldout", "--out", str(out)]) == 0
    capsys.readouterr()
    assert load_spec(str(out)) == val_spec(ROAM, ROAM.val[1])
    assert main(["learn", "spec", "--split", "test", "--out", str(out)]) == 0
    capsys.readouterr()
    assert load_spec(str(out)) == make_test_spec(ROAM)
    assert main(["learn", "spec", "--split", "record", "--draw", "1", "--out", str(out)]) == 0
    capsys.readouterr()
    assert load_spec(str(out)).placements.seed == 3001
    assert main(["learn", "spec", "--split", "val_nope"]) == 2
    assert "this size's splits are ['test', 'val_train', 'val_heldout', 'record']" in capsys.readouterr().err


def test_provenance_keeps_the_first_start_and_a_rerun_that_ran_nothing_changes_it_not(tmp_path):
    from wamcore.eval.protocol import episodes_in, provenance, write_provenance

    folder = tmp_path / "f"
    assert episodes_in(folder) == 0
    _folder(folder, learn_spec(), {"libero_object": [1]}, {"name": "p"})
    first = {**provenance(), "date": "2027-01-01T00:00:00Z"}
    write_provenance(folder, first, 0)
    saved = json.loads((folder / "provenance.json").read_text())
    assert saved["start"]["date"] == "2027-01-01T00:00:00Z" and "resumed" not in saved
    assert saved["start"]["load_avg"] is None or len(saved["start"]["load_avg"]) == 3
    write_provenance(folder, provenance(), episodes_in(folder))  # a rerun with nothing left to do
    assert json.loads((folder / "provenance.json").read_text()) == saved
    with open(folder / "results.jsonl", "a") as f:  # a resumed run that finished one more episode
        f.write(json.dumps({"suite": "libero_object", "task": 0, "episode": 1, "success": False, "steps": 1,
                            "error": None}) + "\n")
    write_provenance(folder, provenance(), 1)
    again = json.loads((folder / "provenance.json").read_text())
    assert again["start"] == saved["start"] and again["resumed"] is True


def test_the_test_checkpoint_and_the_draw_are_pinned_from_the_first_call(tmp_path):
    from wamcore.errors import ConfigError

    size = RecipeSize.model_validate({**SIZES["ci"].model_dump(mode="json"), "test_checkpoint": 4})
    out = tmp_path / "run"
    with pytest.raises(RuntimeError, match="size.test_checkpoint"):
        run_recipe(out, size, steps=("test",), progress=False)
    other = RecipeSize.model_validate({**size.model_dump(mode="json"), "test_checkpoint": 2})
    with pytest.raises(ConfigError, match=r"size.test_checkpoint 4 -> 2"):  # chosen after training: refused
        run_recipe(out, other, steps=("test",), progress=False)
    with pytest.raises(ConfigError, match=r"size.draw 0 -> 1"):
        run_recipe(out, with_draw(size, 1), steps=("test",), progress=False)
    assert json.loads((out / "recipe.json").read_text())["size"]["test_checkpoint"] == 4


def test_the_baseline_step_replays_what_the_size_names():
    from wamcore.learn.recipe import protocol_baseline_runs

    runs = protocol_baseline_runs(ROAM)  # the fair baseline only: nearest, test and every val set
    assert [(n, m) for n, m, _ in runs] == [("test/replay_nearest_clean", "nearest"),
                                            ("val/val_train/replay_nearest_clean", "nearest"),
                                            ("val/val_heldout/replay_nearest_clean", "nearest")]
    assert runs[0][2].split == "test" and [r[2].split for r in runs[1:]] == ["val_train", "val_heldout"]
    both = RecipeSize.model_validate({**ROAM.model_dump(mode="json"), "baseline_replays": ["nearest", "first"]})
    assert [n for n, _, _ in protocol_baseline_runs(both)][:2] == ["test/replay_nearest_clean", "test/replay_first_clean"]
    with pytest.raises(ValidationError, match="baseline_replays"):
        RecipeSize.model_validate({**ROAM.model_dump(mode="json"), "baseline_replays": []})
    with pytest.raises(ValidationError, match="baseline_replays"):
        RecipeSize.model_validate({**ROAM.model_dump(mode="json"), "baseline_replays": ["last"]})


def test_a_later_call_may_change_which_replays_the_baseline_step_runs(tmp_path):
    from wamcore.errors import ConfigError
    from wamcore.learn.recipe import check_same_recipe

    path = tmp_path / "recipe.json"
    path.write_text(json.dumps({"size": ROAM.model_dump(mode="json"), "backbone": "qwen3vl", "overrides": []}))
    both = {**ROAM.model_dump(mode="json"), "baseline_replays": ["nearest", "first"]}
    check_same_recipe(path, {"size": both, "backbone": "qwen3vl", "overrides": []})  # evaluation only: allowed
    with pytest.raises(ConfigError, match="size.demos_per_task"):
        check_same_recipe(path, {"size": {**both, "demos_per_task": 81}, "backbone": "qwen3vl", "overrides": []})


def test_the_lever_table_refuses_a_row_off_the_validation_split(tmp_path, capsys):
    import importlib.util

    spec = importlib.util.spec_from_file_location("policy_levers", ROOT / "benchmarks" / "policy_levers.py")
    levers = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(levers)
    val = val_spec(ROAM, ROAM.val[0]).model_copy(update={"trials_per_task": 2})
    _folder(tmp_path / "base", val, {"libero_object": [1, 0]}, {"name": "p"})
    _folder(tmp_path / "lever", val, {"libero_object": [1, 1]}, {"name": "p"})
    _folder(tmp_path / "on_test", make_test_spec(ROAM).model_copy(update={"trials_per_task": 2}),
            {"libero_object": [1, 1], "libero_object_swap": [1, 1]}, {"name": "p"})
    rows = [{"name": "base", "eval": str(tmp_path / "base")}, {"name": "lever", "eval": str(tmp_path / "lever")}]
    table = tmp_path / "levers.json"
    table.write_text(json.dumps({"base": "base", "rows": rows}))
    assert levers.main([str(table), "--split", "val", "--out", str(tmp_path / "out")]) == 0
    got = json.loads((tmp_path / "out" / "levers.json").read_text())["rows"]
    assert [r["split"] for r in got] == ["val_train", "val_train"] and "1 / 2" in capsys.readouterr().out
    table.write_text(json.dumps({"base": "base", "rows": [*rows, {"name": "t", "eval": str(tmp_path / "on_test"),
                                                                  "paired": False}]}))
    with pytest.raises(SystemExit, match=r"rows not evaluated on a 'val' split: .*t \(.*split 'test'\)"):
        levers.main([str(table), "--split", "val"])


def _draw(run: Path, draw: int, policy: dict, replay: dict, val: list[int], evaluations: int = 1):
    run.mkdir(parents=True)
    (run / "recipe.json").write_text(json.dumps({"size": with_draw(ROAM, draw).model_dump(mode="json")}))
    spec = make_test_spec(ROAM).model_copy(update={"trials_per_task": 4})
    for i in range(evaluations):
        entry, folder = open_test_evaluation(run, "subgoal", 4000 - 500 * i, allow_test_reuse=True)
        _folder(folder, spec, policy, {"name": "learn-qwen3vl"})
        close_test_evaluation(run, entry["n"], {"suites": []})
    _folder(run / "eval/test/replay_nearest_clean", spec.model_copy(update={"render_cameras": False}), replay,
            {"name": "replay-nearest"})
    _folder(run / "eval/val/val_heldout/subgoal/step-00004000", val_spec(ROAM, ROAM.val[1]).model_copy(
        update={"trials_per_task": len(val)}), {"libero_object": val}, {"name": "learn-qwen3vl"})
    if draw == 0:  # the replay on the same val keys
        _folder(run / "eval/val/val_heldout/replay_nearest_clean", val_spec(ROAM, ROAM.val[1]).model_copy(
            update={"trials_per_task": len(val), "render_cameras": False}), {"libero_object": [0] * len(val)},
            {"name": "replay-nearest"})


def test_draws_put_each_test_evaluation_beside_its_own_clean_replay(tmp_path, capsys):
    from wamcore.cli.main import main
    from wamcore.learn.draws import DrawsError, draws_table

    _draw(tmp_path / "d0", 0, {"libero_object": [1, 1, 1, 1], "libero_object_swap": [1, 1, 1, 0]},
          {"libero_object": [1, 0, 1, 0], "libero_object_swap": [0, 0, 0, 0]}, [1, 1, 0])
    _draw(tmp_path / "d1", 1, {"libero_object": [1, 1, 0, 1], "libero_object_swap": [1, 0, 0, 0]},
          {"libero_object": [1, 1, 1, 1], "libero_object_swap": [0, 0, 0, 1]}, [1, 0, 0], evaluations=2)
    got = draws_table([tmp_path / "d0", tmp_path / "d1"])
    d0, d1 = got["draws"]
    assert d0["draw"] == 0 and d1["draw"] == 1 and d0["step"] == 4000
    assert d0["suites"]["libero_object_swap"] == {"successes": 3, "episodes": 4, "replay": 0, "only_policy": 3,
                                                  "only_replay": 0, "p_value": 0.25}
    assert d1["suites"]["libero_object"]["only_replay"] == 1 and d1["test_evaluations"] == 2
    assert got["summary"]["test/libero_object_swap"] == {"draws": 2, "mean": 0.5, "min": 0.25, "max": 0.75}
    assert got["summary"]["val_heldout"]["mean"] == 0.5 and not got["one_test_evaluation_each"]
    assert d0["val_replay"] == {"val_heldout": [0, 3]} and d1["val_replay"] == {}
    assert got["summary"]["val_heldout/replay_nearest"] == {"draws": 1, "mean": 0.0, "min": 0.0, "max": 0.0}
    assert main(["learn", "draws", str(tmp_path / "d0"), str(tmp_path / "d1"), "--out", str(tmp_path / "t")]) == 0
    md = capsys.readouterr().out
    assert "2/3 (replay 0/3)" in md
    assert "one test evaluation per draw: NO" in md and "libero_object_swap: mean 50.0 %, range 25-75 %" in md
    assert json.loads((tmp_path / "t" / "draws.json").read_text())["draws"][0]["val"] == {"val_heldout": [2, 3]}
    (tmp_path / "d2").mkdir()
    with pytest.raises(DrawsError, match="no finished test evaluation"):
        draws_table([tmp_path / "d2"])
    assert main(["learn", "draws", str(tmp_path / "d2")]) == 2
