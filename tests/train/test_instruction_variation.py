"""stage2.instructions: paraphrase templates while training, saved with the run, checked against
the recording."""

import pytest
import torch
from pydantic import ValidationError

from wamcore.policy.config import ConfigError
from wamcore.train.config import InstructionVariationSpec

LIBERO = "pick up the {object} and place it in the {container}"


def test_templates_fill_the_fields_the_pattern_reads():
    spec = InstructionVariationSpec(pattern=LIBERO, probability=0.5,
                                    templates=("grab the {object} and put it into the {container}",
                                               "{object} into the {container}, please"))
    assert spec.fields("Pick up the alphabet soup and place it in the basket ") == {"object": "alphabet soup",
                                                                                    "container": "basket"}
    assert spec.rephrase("pick up the alphabet soup and place it in the basket", 0) == \
        "grab the alphabet soup and put it into the basket"
    assert spec.rephrase("pick up the butter and place it in the basket", 1) == "butter into the basket, please"
    assert spec.fields("open the top drawer") is None
    with pytest.raises(ValueError, match="does not read 'open the top drawer'"):
        spec.rephrase("open the top drawer", 0)


@pytest.mark.parametrize("kw,message", [
    ({"templates": ("grab it and put it into the {container}",)},
     r"templates\[0\] .*leaves out \['\{object\}'\] \(the task's object"),
    ({"templates": ("grab the {object}", )}, r"leaves out \['\{container\}'\]"),
    ({"templates": ("grab the {object} into the {container} with the {hand}",)}, r"uses \['hand'\], which the pattern"),
    ({"pattern": "pick up the object", "templates": ("x",)}, "expected distinct named fields"),
    ({"pattern": None}, "give both pattern and templates"),
    ({"probability": 0.0}, "probability is 0"),
])
def test_a_template_that_drops_a_field_is_an_error_naming_it(kw, message):
    args = {"pattern": LIBERO, "templates": ("grab the {object} and put it into the {container}",),
            "probability": 0.5, **kw}
    with pytest.raises(ValidationError, match=message):
        InstructionVariationSpec(**args)


def test_training_reads_rephrased_instructions_and_checks_the_recording(tmp_path):
    from wamcore.adapter import BackboneAdapter
    from wamcore.data.synthetic import build_synthetic_dataset
    from wamcore.policy.presets import tiny_policy_config
    from wamcore.train.config import RunConfig
    from wamcore.train.loop import train
    from wamcore.train.stages import Stage2Runner

    build_synthetic_dataset(tmp_path / "data", lengths=(16, 20, 18), image_size=32, fps=20)

    def run(out, **instructions):
        return RunConfig.model_validate({
            "policy": tiny_policy_config("qwen35").model_dump(mode="json"),
            "data": {"dataset": str(tmp_path / "data"), "delta": 4},
            "stage2": {"steps": 4, "batch_size": 4, "output_dir": str(tmp_path / out), "checkpoint_every": 4,
                       "allow_random_teacher": True, "instructions": instructions}})

    seen: list[str] = []
    hook = torch.nn.modules.module.register_module_forward_pre_hook(
        lambda m, a: seen.extend(a[0].instructions) if isinstance(m, BackboneAdapter) and m.training else None)
    try:
        torch.manual_seed(0)
        train(run("plain"), Stage2Runner(), progress=False)
        plain = list(seen)
        seen.clear()
        torch.manual_seed(0)
        varied = run("varied", pattern="{verb} the {rest}", probability=0.5,
                     templates=("please {verb} the {rest}", "{rest}: {verb} the {rest}? no: {verb} the {rest}"))
        result = train(varied, Stage2Runner(), progress=False)
        got = list(seen)
    finally:
        hook.remove()
    assert len(got) == len(plain) == 16
    changed = [(a, b) for a, b in zip(plain, got) if a != b]
    assert 0 < len(changed) < 16  # a share, not all
    assert all(b.startswith("please ") or ": " in b for _, b in changed)
    assert all(b.endswith(a.split(" ", 2)[-1]) for a, b in changed)  # the object survives every rephrasing
    from wamcore.train.checkpoint import open_checkpoint

    saved = open_checkpoint(result.final_checkpoint).meta["train"]["instructions"]
    assert saved["probability"] == 0.5 and len(saved["templates"]) == 2  # saved with the run
    with pytest.raises(ConfigError, match=r"stage2.instructions.pattern .* does not read the recorded instruction"):
        bad = run("bad", pattern="pick up the {object} and place it in the {container}", probability=0.5,
                  templates=("grab the {object} into the {container}",))
        Stage2Runner().build(bad, bad.stage2)
