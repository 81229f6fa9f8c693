"""Runs saved by older code load as they were trained: a field their saved config lacks reads the
value the code had before the field existed (IMPLIED_BY_ABSENCE), never today's default.

The fixture (tests/fixtures/old_run_d1a4c1e, README there) was written by the code of commit
d1a4c1e, the last before issue 23 made teacher_input, state_delta_scale and kl_free_bits
default to pair_and_difference, train_std and 0.5."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "old_run_d1a4c1e"
STAGE1 = FIXTURE / "stage1" / "checkpoints" / "step-00000002"
STAGE2 = FIXTURE / "stage2" / "checkpoints" / "step-00000002"
OLD_VALUES = {"teacher_input": "pair", "state_delta_scale": "none", "kl_free_bits": 0.0}


def _observation():
    from wamcore.protocol import ObservationBatch

    arrays = load_file(str(FIXTURE / "observation.safetensors"))
    side = json.loads((FIXTURE / "observation.json").read_text())
    batch = ObservationBatch(instructions=side["instructions"],
                             images={"main": arrays["images.main"], "wrist": arrays["images.wrist"]},
                             state=arrays["state"], episode_ids=side["episode_ids"], steps=arrays["steps"])
    return batch, arrays["actions"]


def test_the_fixture_predates_the_fields():
    saved = json.loads((STAGE2 / "config.json").read_text())
    assert not set(OLD_VALUES) & set(saved["policy"]["world"])
    assert "sampling" not in saved["train"] and "visual_standardize" not in saved["policy"]["expert"]


def test_an_old_stage2_checkpoint_loads_and_predicts_what_it_predicted():
    from wamcore.export.loader import load_policy

    policy = load_policy(STAGE2)
    world = policy.config.world
    assert {k: getattr(world, k) for k in OLD_VALUES} == OLD_VALUES
    assert tuple(policy.policy.world.teacher.time_embed.shape) == (2, world.resolved_teacher_width)
    batch, expected = _observation()
    np.testing.assert_allclose(policy.predict(batch), expected, rtol=1e-4, atol=1e-5)


def test_an_old_checkpoint_config_reads_every_later_field_at_its_implied_value():
    from wamcore.train.checkpoint import IMPLIED_BY_ABSENCE, open_checkpoint

    meta = open_checkpoint(STAGE2, kind="stage2").meta
    for dotted, value in IMPLIED_BY_ABSENCE.items():
        node = meta
        for part in dotted.split("."):
            node = node[part]
        assert node == value, dotted
    # the file itself is not rewritten
    assert "teacher_input" not in json.loads((STAGE2 / "config.json").read_text())["policy"]["world"]


def test_every_field_added_since_the_fixture_is_listed_with_its_implied_value():
    """A field added to the policy, data or train config after d1a4c1e and missing here would be
    read from this checkpoint at today's default: list it in IMPLIED_BY_ABSENCE (fields that change
    neither what is trained nor what is built, RESUME_FREE, may be left out)."""
    from wamcore.policy.config import PolicyConfig
    from wamcore.train.checkpoint import IMPLIED_BY_ABSENCE, open_checkpoint
    from wamcore.train.config import DataSpec, TrainSpec
    from wamcore.train.loop import RESUME_FREE, _flatten

    saved = json.loads((STAGE2 / "config.json").read_text())
    ckpt = open_checkpoint(STAGE2, kind="stage2")
    today = {"policy": PolicyConfig.from_dict(ckpt.policy_config).model_dump(mode="json"),
             "data": DataSpec.model_validate(ckpt.meta["data"]).model_dump(mode="json"),
             "train": TrainSpec.model_validate(ckpt.meta["train"]).model_dump(mode="json")}
    old = _flatten({k: saved[k] for k in today})
    unlisted = sorted(k for k in _flatten(today) if k not in old and k not in IMPLIED_BY_ABSENCE
                      and k not in RESUME_FREE and not k.startswith("policy.observation"))
    assert not unlisted, f"fields a config saved at d1a4c1e lacks, read at today's default: {unlisted}"


def test_an_old_stage1_checkpoint_starts_stage2_with_its_own_world_model():
    from wamcore.policy.config import PolicyConfig
    from wamcore.policy.model import WorldActionPolicy
    from wamcore.train.checkpoint import CheckpointError, open_checkpoint
    from wamcore.train.stages import load_stage1_world

    config = PolicyConfig.from_dict(open_checkpoint(STAGE1, kind="stage1").policy_config)
    assert config.world.teacher_input == "pair"
    policy = WorldActionPolicy(config)
    load_stage1_world(policy, STAGE1)
    saved = load_file(str(STAGE1 / "model.safetensors"))
    assert torch.equal(policy.world.teacher.time_embed.detach(), torch.from_numpy(saved["world.teacher.time_embed"]))
    # today's defaults are another world model: an error naming the fields, not a shape mismatch
    today = config.model_dump(mode="json")
    for k in OLD_VALUES:
        today["world"].pop(k)
    with pytest.raises(CheckpointError, match=r"differs from this config in \['kl_free_bits', 'state_delta_scale', "
                                              r"'teacher_input'\]"):
        load_stage1_world(WorldActionPolicy(PolicyConfig.from_dict(today)), STAGE1)


def test_resuming_an_old_stage2_run_compares_against_the_old_values(tmp_path):
    """The resume check reads the checkpoint's config as it was trained: stated at the old values
    the run continues; left to today's defaults it is an error naming the fields."""
    from wamcore.policy.config import PolicyConfig
    from wamcore.train.checkpoint import open_checkpoint
    from wamcore.train.loop import config_changes

    ckpt = open_checkpoint(STAGE2, kind="stage2")
    saved = {k: ckpt.meta[k] for k in ("policy", "data", "train")}
    same = {"policy": PolicyConfig.from_dict(ckpt.policy_config).model_dump(mode="json"),
            "data": ckpt.meta["data"], "train": ckpt.meta["train"]}
    assert config_changes(saved, same) == {}
    defaults = json.loads(json.dumps(same))
    for k in OLD_VALUES:
        defaults["policy"]["world"].pop(k)
    defaults["policy"] = PolicyConfig.from_dict(defaults["policy"]).model_dump(mode="json")
    assert sorted(config_changes(saved, defaults)) == [f"policy.world.{k}" for k in sorted(OLD_VALUES)]


def test_an_export_config_that_lacks_a_field_reads_its_implied_value(tmp_path):
    """An export saved before a field existed: its config is read through the same table."""
    from wamcore.export.export import export_checkpoint
    from wamcore.export.loader import load_export
    from wamcore.export.manifest import CONFIG_FILE, MANIFEST_FILE, file_sha256

    shutil.copytree(STAGE2, tmp_path / "ckpt")
    export_checkpoint(tmp_path / "ckpt", tmp_path / "export")
    cfg_path = tmp_path / "export" / CONFIG_FILE
    cfg = json.loads(cfg_path.read_text())
    for k in OLD_VALUES:
        cfg["policy"]["world"].pop(k)
    cfg["policy"]["expert"].pop("visual_standardize")
    cfg_path.write_text(json.dumps(cfg))
    manifest = json.loads((tmp_path / "export" / MANIFEST_FILE).read_text())
    manifest["files"][CONFIG_FILE]["sha256"] = file_sha256(cfg_path)
    (tmp_path / "export" / MANIFEST_FILE).write_text(json.dumps(manifest))
    policy, _ = load_export(tmp_path / "export")
    assert {k: getattr(policy.config.world, k) for k in OLD_VALUES} == OLD_VALUES


def test_an_old_checkpoint_config_file_read_as_a_policy_config_reads_the_old_values():
    from wamcore.policy.config import load_policy_config

    config = load_policy_config(STAGE2 / "config.json")
    assert {k: getattr(config.world, k) for k in OLD_VALUES} == OLD_VALUES
