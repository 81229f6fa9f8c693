"""Reachability: what the inference graph reads, on every optional input path."""

from __future__ import annotations

import torch
from torch import nn

from wamcore.adapter import WRIST_VIEW
from wamcore.export.reachability import (
    ALIAS, RETAINED, TRAINING_ONLY, classify, probe_inputs, trace_reachability,
)
from wamcore.policy.model import WorldActionPolicy
from wamcore.policy.presets import tiny_policy_config

from export_helpers import ADAPTERS


def _is_training_part(key: str) -> bool:
    return key.startswith(("world.teacher.", "world.state_head."))


def test_tiny_presets_classified(exports):
    for name in ADAPTERS:
        _, _, result = exports[name]
        cls = result.classification
        keys = result.trace.keys
        assert cls.pruned_modules == ["world.state_head", "world.teacher"], name
        for k in keys:
            want = TRAINING_ONLY if _is_training_part(k) else RETAINED
            assert cls.classes[k] == want, (name, k)
        # the decoder, mapper, expert and queries are read by every probe
        read_all = set.intersection(*result.trace.per_probe_read.values())
        for must in ("world.decoder.in_proj.weight", "mapper.head.weight", "expert.action_out.weight",
                     "adapter.latent_action_queries", "adapter.flow_queries"):
            assert must in read_all, (name, must)
        # DINOv3's mask token is only used for masked-image pretraining: unread, yet kept
        # because its module (the embeddings) runs at inference
        assert cls.read["encoder.model.embeddings.mask_token"] is False


def test_probes_cover_optional_views():
    torch.manual_seed(0)
    policy = WorldActionPolicy(tiny_policy_config("qwen3vl")).eval()
    probes = probe_inputs(policy)
    kinds = {(p.obs.batch_size, tuple(sorted(p.obs.images)), bool(p.obs.view_mask), p.fast) for p in probes}
    for fast in (True, False):
        assert (1, ("main",), False, fast) in kinds
        assert (2, ("main", "wrist"), True, fast) in kinds
        assert (1, ("main", "wrist"), False, fast) in kinds
    masked = [p for p in probes if p.obs.view_mask]
    assert all(p.obs.view_mask[WRIST_VIEW].tolist() == [False, True] for p in masked)


class WristGatedPolicy(WorldActionPolicy):
    """A variant whose wrist camera goes through an extra module only when some sample
    has one: the trace must keep that module even though most inputs never reach it."""

    def __init__(self, config):
        super().__init__(config)
        self.wrist_gain = nn.Linear(config.core_width, config.core_width)

    def backbone_pass(self, obs):
        out = super().backbone_pass(obs)
        has = [obs.present(WRIST_VIEW, i) for i in range(obs.batch_size)]
        if any(has):
            gate = torch.tensor(has, dtype=out.flow_states.dtype, device=out.flow_states.device).view(-1, 1, 1)
            out.flow_states = out.flow_states + gate * self.wrist_gain(out.flow_states)
        return out


def test_branch_seen_only_with_wrist_is_retained():
    torch.manual_seed(0)
    policy = WristGatedPolicy(tiny_policy_config("qwen35")).eval()
    probes = probe_inputs(policy)
    full = classify(policy, trace_reachability(policy, probes))
    assert full.classes["wrist_gain.weight"] == RETAINED and "wrist_gain" not in full.pruned_modules
    main_only = [p for p in probes if set(p.obs.images) == {"main"}]
    partial = classify(policy, trace_reachability(policy, main_only))
    # what a main-view-only trace would wrongly drop: the reason probes cover every view
    assert partial.classes["wrist_gain.weight"] == TRAINING_ONLY and "wrist_gain" in partial.pruned_modules


class TeacherSharesMapperHead(WorldActionPolicy):
    """The mapper head registered a second time inside the teacher (a shared module)."""

    def __init__(self, config):
        super().__init__(config)
        self.world.teacher.shared_head = self.mapper.head


def test_alias_is_the_called_path():
    torch.manual_seed(0)
    policy = TeacherSharesMapperHead(tiny_policy_config("qwen35")).eval()
    cls = classify(policy, trace_reachability(policy))
    # world.teacher.* comes first in state-dict order, but the graph calls mapper.head
    assert cls.classes["mapper.head.weight"] == RETAINED
    assert cls.classes["world.teacher.shared_head.weight"] == ALIAS
    assert cls.twins["world.teacher.shared_head.weight"] == "mapper.head.weight"
    assert "world.teacher" in cls.pruned_modules
