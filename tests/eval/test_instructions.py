"""The instruction a policy is told: LIBERO's task name everywhere it is the benchmark's
convention, and the BDDL file's own in LIBERO-PRO's `_lan` and `_task` suites, which rewrite it
there but keep the base task's file name (so `task.language` is the unperturbed instruction)."""

import re

import pytest

from wamcore.eval.libero_env import _suite, bddl_language, resolve_tasks, task_instruction
from wamcore.eval.spec import EvalSpec, SuiteSpec


def _goal_object(task) -> str:
    import os

    from libero.libero import get_libero_path

    text = open(os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)).read()
    goal = text[text.index("(:goal"):]
    return re.search(r"\(In (\w+?)_\d+ ", goal).group(1).replace("_", " ")


def test_libero_object_task_tells_the_policy_the_object_its_goal_names():
    suite = _suite("libero_object_task")
    for i in range(suite.n_tasks):
        task = suite.get_task(i)
        told = task_instruction(task, "libero_object_task")
        named = _goal_object(task)
        assert named in told and told != task.language
        assert named not in task.language  # the file name still names the scene's usual target
        assert task_instruction(task, "libero_object_task", "task") == task.language


def test_libero_object_lan_tells_the_rephrased_instruction():
    suite = _suite("libero_object_lan")
    told = [task_instruction(suite.get_task(i), "libero_object_lan") for i in range(suite.n_tasks)]
    assert all(t == bddl_language(suite.get_task(i)) != suite.get_task(i).language for i, t in enumerate(told))


@pytest.mark.parametrize("name", ["libero_object", "libero_object_swap", "libero_spatial", "libero_goal"])
def test_every_other_suite_keeps_the_task_name_the_benchmark_trains_on(name):
    suite = _suite(name)
    for i in range(suite.n_tasks):
        assert task_instruction(suite.get_task(i), name) == suite.get_task(i).language
    # asked for, the file's own: libero_spatial's BDDL files say "akita black bowl"
    if name == "libero_spatial":
        assert "akita" in task_instruction(suite.get_task(0), name, "bddl")


def test_the_spec_saves_a_chosen_source_and_resolves_tasks_with_it():
    spec = EvalSpec(suites=(SuiteSpec(name="libero_object_task", tasks=(0,), max_steps=10),), trials_per_task=1)
    assert "instruction_source" not in spec.to_json()  # auto: specs saved before the field compare equal
    assert EvalSpec.model_validate_json(spec.to_json()) == spec
    assert resolve_tasks(spec)[0].instruction == "pick the cream cheese and place it in the basket"
    plain = spec.model_copy(update={"instruction_source": "task"})
    assert '"instruction_source": "task"' in plain.to_json()
    assert resolve_tasks(plain)[0].instruction == "pick up the alphabet soup and place it in the basket"
    with pytest.raises(ValueError, match="instruction_source"):
        EvalSpec.model_validate({**spec.model_dump(mode="json"), "instruction_source": "file"})
