"""Modules registered under two paths: one key is exported, the other is an alias of it."""

from __future__ import annotations

import pytest
import torch

from wamcore.export.export import export_checkpoint
from wamcore.export.inference import InferencePolicy
from wamcore.export.loader import load_export
from wamcore.export.manifest import ExportError
from wamcore.export.reachability import probe_inputs
from wamcore.export.verify import verify_export
from wamcore.policy.model import WorldActionPolicy
from wamcore.policy.presets import tiny_policy_config
from wamcore.train.checkpoint import read_tensors

from export_helpers import perturb, write_checkpoint


class TeacherSharesMapperHead(WorldActionPolicy):
    """The mapper head is also registered inside the (training-only) teacher."""

    def __init__(self, config):
        super().__init__(config)
        self.world.teacher.shared_head = self.mapper.head


class ExpertOutputTwice(WorldActionPolicy):
    """The expert's output layer also reachable as ``expert.head_alias`` (kept module)."""

    def __init__(self, config):
        super().__init__(config)
        self.expert.head_alias = self.expert.action_out


class ExpertOutputTwiceInference(InferencePolicy):
    def __init__(self, config, pruned):
        super().__init__(config, pruned)
        self.expert.head_alias = self.expert.action_out


def _checkpoint(tmp_path, cls):
    torch.manual_seed(0)
    policy = cls(tiny_policy_config("qwen35"))
    perturb(policy)
    return write_checkpoint(tmp_path / "ckpt", policy), policy.eval()


def _same_actions(a, b):
    for p in probe_inputs(a, seed=5)[:4]:
        assert torch.equal(a.predict(p.obs, p.state, noise=p.noise, fast=p.fast),
                           b.predict(p.obs, p.state, noise=p.noise, fast=p.fast)), p.name


def test_alias_inside_a_pruned_module(tmp_path):
    ckpt, source = _checkpoint(tmp_path, TeacherSharesMapperHead)
    stored = read_tensors(ckpt / "model.safetensors")
    assert "world.teacher.shared_head.weight" in stored  # the checkpoint holds both copies
    result = export_checkpoint(ckpt, tmp_path / "export", build_source=TeacherSharesMapperHead)
    cls = result.classification
    assert cls.twins == {"world.teacher.shared_head.weight": "mapper.head.weight",
                         "world.teacher.shared_head.bias": "mapper.head.bias"}
    assert result.counts["keys"]["alias"] == 2
    n_alias = stored["mapper.head.weight"].numel() + stored["mapper.head.bias"].numel()
    assert result.counts["raw_unique_params"] == sum(t.numel() for t in stored.values()) - n_alias
    assert "world.teacher.shared_head.weight" not in read_tensors(tmp_path / "export" / "model.safetensors")
    rep = verify_export(ckpt, tmp_path / "export", build_source=TeacherSharesMapperHead)
    assert rep.ok, rep.problems
    assert rep.checked["alias_identical"] == 2
    deploy, _ = load_export(tmp_path / "export")  # the default build: no teacher at all
    _same_actions(source, deploy)


def test_alias_inside_a_kept_module(tmp_path):
    ckpt, source = _checkpoint(tmp_path, ExpertOutputTwice)
    result = export_checkpoint(ckpt, tmp_path / "export", build_source=ExpertOutputTwice,
                               build_inference=ExpertOutputTwiceInference)
    assert result.classification.twins == {"expert.head_alias.weight": "expert.action_out.weight",
                                           "expert.head_alias.bias": "expert.action_out.bias"}
    deploy, _ = load_export(tmp_path / "export", build=ExpertOutputTwiceInference)
    assert deploy.expert.head_alias.weight is deploy.expert.action_out.weight
    _same_actions(source, deploy)
    rep = verify_export(ckpt, tmp_path / "export", build_source=ExpertOutputTwice,
                        build_inference=ExpertOutputTwiceInference)
    assert rep.ok, rep.problems
    # the plain inference build has no second path: the export does not fit it
    with pytest.raises(ExportError, match="another architecture"):
        load_export(tmp_path / "export")


def test_alias_copies_that_differ_are_refused(tmp_path):
    from safetensors.torch import save_file

    ckpt, _ = _checkpoint(tmp_path, ExpertOutputTwice)
    t = read_tensors(ckpt / "model.safetensors")
    t["expert.head_alias.bias"] = t["expert.head_alias.bias"] + 1.0
    save_file(t, str(ckpt / "model.safetensors"))
    # the live policy holds one tensor for both keys; the stored copies disagree
    with pytest.raises(ExportError, match=r"key 'expert.head_alias.bias' is an alias of 'expert.action_out.bias'"):
        export_checkpoint(ckpt, tmp_path / "export", build_source=ExpertOutputTwice)
    assert not (tmp_path / "export").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".export")]
