"""Every episode record says which objects left the table (from the simulator), beside the
objects the task's goal names: on libero_object_task, adherence (the named object lifted) and
collapse (the scene's usual target lifted) are read off these two fields."""

from wamcore.eval.policies import ZeroPolicy
from wamcore.eval.results import read_records
from wamcore.eval.runner import run_eval
from wamcore.eval.spec import EvalSpec, SuiteSpec
from wamcore.scripted.policy import make_scripted_policy


def _spec(max_steps=280):
    return EvalSpec(suites=(SuiteSpec(name="libero_object", tasks=(0,), max_steps=max_steps),
                            SuiteSpec(name="libero_object_task", tasks=(0,), max_steps=max_steps)),
                    trials_per_task=1, render_cameras=False, hard_reset=False)


def test_the_scripted_expert_lifts_what_the_goal_names(tmp_path):
    run_eval(make_scripted_policy(), _spec(), tmp_path / "expert", progress=False)
    recs = {r["suite"]: r for r in read_records(tmp_path / "expert")}
    soup, cheese = recs["libero_object"], recs["libero_object_task"]
    assert soup["success"] and soup["goal_objects"] == ["alphabet_soup_1"]
    assert soup["lifted"] == ["alphabet_soup_1"]
    # the same scene, another named object: the expert reads the goal, lifts the cream cheese
    assert cheese["success"] and cheese["goal_objects"] == ["cream_cheese_1"]
    assert cheese["lifted"] == ["cream_cheese_1"]
    # and the policy is told what the goal names, not the scene's usual target
    assert soup["instruction"] == "pick up the alphabet soup and place it in the basket"
    assert cheese["instruction"] == "pick the cream cheese and place it in the basket"
    # the gripper first closed over the goal object: within 2 cm of it in x-y, a few mm above
    for rec, obj in ((soup, "alphabet_soup_1"), (cheese, "cream_cheese_1")):
        a = rec["approach"]
        assert a["object"] == obj and a["close_step"] is not None and a["close_step"] > 10
        dx, dy, dz = a["close_offset_m"]
        assert (dx * dx + dy * dy) ** 0.5 < 0.02 and abs(dz) < 0.03
        assert a["min_xy_m"] <= (dx * dx + dy * dy) ** 0.5 + 1e-4


def test_a_policy_that_never_grasps_lifts_nothing(tmp_path):
    run_eval(ZeroPolicy(horizon=8), _spec(max_steps=24), tmp_path / "zero", progress=False)
    for r in read_records(tmp_path / "zero"):
        assert r["lifted"] == [] and r["goal_objects"] and not r["success"]
        # it never closed, and the gripper stayed where it started, far from the target
        assert r["approach"]["close_step"] is None and r["approach"]["close_offset_m"] is None
        assert r["approach"]["object"] == r["goal_objects"][0] and r["approach"]["min_xy_m"] > 0.05, r["approach"]
        assert r["told_objects"] == r["goal_objects"]  # each suite's own instruction names its goal


def test_language_controls_change_what_the_policy_is_told_and_leave_the_goal(tmp_path):
    import json

    base = _spec(max_steps=4).model_copy(update={"trials_per_task": 2})
    blank = base.model_copy(update={"instruction_control": "blank"})
    run_eval(ZeroPolicy(horizon=8), blank, tmp_path / "blank", progress=False)
    for r in read_records(tmp_path / "blank"):
        assert r["instruction"] == "" and r["told_objects"] == [] and r["goal_objects"]
    assert json.loads((tmp_path / "blank" / "eval_spec.json").read_text())["instruction_control"] == "blank"
    # the scripted expert reads the goal, not the instruction: told another object, it still
    # lifts the goal's, the answer of a policy that ignores what it is told (collapse)
    other = _spec().model_copy(update={"instruction_control": "other_object"})
    run_eval(make_scripted_policy(), other, tmp_path / "other", progress=False)
    recs = {r["suite"]: r for r in read_records(tmp_path / "other")}
    for suite, goal in (("libero_object", "alphabet_soup_1"), ("libero_object_task", "cream_cheese_1")):
        r = recs[suite]
        assert r["goal_objects"] == [goal] and r["success"] and r["lifted"] == [goal]
        (told,) = r["told_objects"]
        assert told != goal and told != "basket_1"
        assert r["instruction"].replace(told.rsplit("_", 1)[0].replace("_", " "), "X").count("X") == 1
    summary = json.loads((tmp_path / "other" / "summary.json").read_text())["instruction"]
    assert summary["told_another_object"] == 2 and summary["goal_lifted_when_told_another"] == 2
    assert summary["told_lifted_when_told_another"] == 0
    # the control's draw is the spec's: the same object again in another run
    run_eval(make_scripted_policy(), other.model_copy(update={"suites": other.suites[:1]}), tmp_path / "again",
             progress=False)
    assert read_records(tmp_path / "again")[0]["told_objects"] == recs["libero_object"]["told_objects"]
    # a spec without a control saves none (older specs compare equal)
    assert "instruction_control" not in base.model_dump(mode="json")
