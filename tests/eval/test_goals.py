"""Trials that name another object of the scene (wamcore.eval.goals): the simulator's success
check, the scripted demonstrator and the instruction follow the named object; libero_object_task's
(scene, named object) pairs are never drawn, and a recording that holds one is refused."""

import json

import pytest

from wamcore.eval.goals import GoalError, GoalSpec, candidates, goal_for_trial, phrase, rewrite, single_goal
from wamcore.eval.libero_env import EvalInputError, _suite, held_out_pairs, resolve_tasks, scene_goal
from wamcore.eval.spec import EvalSpec, SuiteSpec

SOUP_SCENE = "pick_up_the_alphabet_soup_and_place_it_in_the_basket.bddl"


def _spec(goals=None, tasks=(0,), trials=1, max_steps=280, **kw):
    return EvalSpec(suites=(SuiteSpec(name="libero_object", tasks=tasks, max_steps=max_steps),), trials_per_task=trials,
                    render_cameras=False, hard_reset=False, goals=goals, **kw)


def test_the_held_out_pairs_are_libero_object_tasks_ten():
    pairs = held_out_pairs("libero_object_task")
    assert len(pairs) == 10 and (SOUP_SCENE, "cream_cheese_1") in pairs
    assert held_out_pairs(None) == set()


def test_a_scene_names_its_other_objects_never_a_held_out_pair():
    goal, movable = scene_goal(_suite("libero_object").get_task(0))
    _, target, region = single_goal(goal, movable, "task 0")
    pool = candidates(GoalSpec(fraction=1.0), SOUP_SCENE, target, region, movable,
                      held_out_pairs("libero_object_task"), "task 0")
    assert target == "alphabet_soup_1" and "basket_1" not in pool and "cream_cheese_1" not in pool
    assert sorted(pool) == ["butter_1", "milk_1", "salad_dressing_1", "tomato_sauce_1"]
    # every draw is one of them; the share of trials that keep the target follows fraction
    spec = GoalSpec(fraction=0.5, seed=2001)
    drawn = [goal_for_trial(spec, 0, i, target, pool) for i in range(400)]
    assert set(drawn) <= set(pool) | {target} and 150 < drawn.count(target) < 250
    assert drawn == [goal_for_trial(spec, 0, i, target, pool) for i in range(400)]  # deterministic
    with pytest.raises(GoalError, match="goals.objects.*held-out.*libero_object_task"):
        candidates(GoalSpec(fraction=1.0, objects=("cream_cheese_1",)), SOUP_SCENE, target, region, movable,
                   held_out_pairs("libero_object_task"), "task 0")
    with pytest.raises(GoalError, match="goals.objects: none of \\['ketchup_1'\\]"):
        candidates(GoalSpec(fraction=1.0, objects=("ketchup_1",)), SOUP_SCENE, target, region, movable, set(), "t")


def test_the_goal_and_the_instruction_are_rewritten_together():
    goal, text = rewrite([["in", "alphabet_soup_1", "basket_1_contain_region"]],
                         "pick up the alphabet soup and place it in the basket", "alphabet_soup_1", "milk_1", "t")
    assert goal == [["in", "milk_1", "basket_1_contain_region"]]
    assert text == "pick up the milk and place it in the basket" and phrase("tomato_sauce_1") == "tomato sauce"
    with pytest.raises(GoalError, match="does not name its target"):
        rewrite([["in", "a_1", "b"]], "put it away", "a_1", "c_1", "t")
    with pytest.raises(GoalError, match="one movable object"):
        single_goal([["turnon", "flat_stove_1"]], ["bowl_1"], "libero_goal task 3")


def test_a_task_the_override_cannot_take_fails_before_anything_runs():
    bad = EvalSpec(suites=(SuiteSpec(name="libero_10", tasks=(0,), max_steps=10),), trials_per_task=1,
                   render_cameras=False, goals=GoalSpec(fraction=1.0))
    with pytest.raises(EvalInputError, match="goals: libero_10 task 0 has the goal"):
        resolve_tasks(bad)
    with pytest.raises(EvalInputError, match="goals.objects"):
        resolve_tasks(_spec(GoalSpec(fraction=1.0, objects=("cream_cheese_1",))))
    assert len(resolve_tasks(_spec(GoalSpec(fraction=1.0)))) == 1


def test_the_spec_keeps_goals_only_when_set_and_never_on_test_keys():
    assert "goals" not in _spec().to_json()
    spec = _spec(GoalSpec(fraction=0.5))
    assert json.loads(spec.to_json())["goals"]["fraction"] == 0.5
    assert EvalSpec.model_validate_json(spec.to_json()) == spec
    with pytest.raises(ValueError, match="goals must be unset"):
        _spec(GoalSpec(fraction=0.5), split="test")


def test_the_scripted_expert_puts_the_named_object_in_the_basket(tmp_path):
    from wamcore.eval.results import read_records
    from wamcore.eval.runner import run_eval
    from wamcore.scripted.policy import make_scripted_policy

    run_eval(make_scripted_policy(), _spec(GoalSpec(fraction=1.0, objects=("milk_1",))), tmp_path, progress=False)
    (rec,) = read_records(tmp_path)
    assert rec["instruction"] == "pick up the milk and place it in the basket"
    assert rec["goal_objects"] == ["milk_1"] and rec["lifted"] == ["milk_1"] and rec["success"]


def test_a_recording_that_names_a_held_out_pair_is_refused():
    from wamcore.eval.heldout import recorded_goal_pairs

    class Recording:
        def __init__(self, episodes):
            self.episodes = episodes

    ok = Recording([{"suite": "libero_object", "task_id": 0, "trial": 0, "goal_objects": json.dumps(["milk_1"])},
                    {"suite": "libero_object", "task_id": 1, "trial": 0}])  # no override: its own target
    assert recorded_goal_pairs(ok) == []
    bad = Recording(ok.episodes + [{"suite": "libero_object", "task_id": 0, "trial": 3,
                                    "goal_objects": json.dumps(["cream_cheese_1"])}])
    assert recorded_goal_pairs(bad) == ["libero_object/0/3 names cream_cheese_1"]
