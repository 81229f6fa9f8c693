"""The module sizes of the paper preset, pinned by closed-form counts from its config.

Each formula is written from the module's structure (linear = in * out + out, LayerNorm =
2 * width, ...) and the config's fields, never from a measured total; the same formulas
are checked on random small specs, so a changed layer fails here whatever the sizes.
The paper preset is built on the meta device (no memory)."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from wamcore.action.dit import FlowDiTExpert
from wamcore.action.spec import FlowExpertSpec
from wamcore.policy.presets import paper_policy_config
from wamcore.world.mapper import LatentMapper, LatentMapperSpec
from wamcore.world.model import InverseDynamicsTeacher, LatentWorldDecoder, StateGroundingHead, WorldModelSpec


def lin(i: int, o: int) -> int:
    return i * o + o


def ln(w: int) -> int:
    return 2 * w


def teacher_params(s: WorldModelSpec) -> int:
    w, h = s.resolved_teacher_width, int(s.resolved_teacher_width * s.mlp_ratio)
    segments = 3 if s.teacher_input == "pair_and_difference" else 2  # [h_t, h_t+D(, difference)]
    n = lin(s.feature_dim, w) + s.num_tokens * w + segments * w + ln(w) + w  # in, pos, time, memory norm, query
    n += ln(w) + lin(w, 2 * s.latent_dim)  # out norm, (mu, logvar) head
    mlp = lin(w, h) + lin(h, w)
    if s.teacher_joint_attention:  # query read (attention + MLP w->w), then joint self-attention layers
        n += ln(w) + 4 * lin(w, w) + ln(w) + lin(w, w) + lin(w, w)
        return n + s.teacher_depth * (ln(w) + lin(w, 3 * w) + lin(w, w) + ln(w) + mlp)
    return n + s.teacher_depth * (ln(w) + lin(w, w) + lin(w, 2 * w) + lin(w, w) + ln(w) + mlp)


def decoder_params(s: WorldModelSpec) -> int:
    w, h = s.width, int(s.width * s.mlp_ratio)
    n = lin(s.feature_dim, w) + s.num_tokens * w + lin(s.latent_dim, w) + lin(w, w)
    block = lin(w, 3 * w) + lin(w, w) + lin(w, h) + lin(h, w) + lin(w, 6 * w)  # no-affine norms
    return n + s.depth * block + lin(w, 2 * w) + lin(w, s.feature_dim)


def state_head_params(s: WorldModelSpec) -> int:
    hid, sd, c = s.state_hidden, s.state_dim, s.num_state_categories
    if s.state_layout == "encode_decode":  # shared z encoder; per category state encoder + decoder
        return lin(s.latent_dim, hid) + c * (lin(sd, hid) + lin(hid, hid) + lin(2 * hid, hid) + lin(hid, sd))
    return c * (lin(sd + s.latent_dim, hid) + lin(hid, hid) + lin(hid, sd))


def mapper_params(s: LatentMapperSpec) -> int:
    w = s.resolved_width
    n = (0 if w == s.core_width else lin(s.core_width, w)) + ln(w) + w
    n += s.depth * (ln(w) + lin(w, w) + lin(w, 2 * w) + lin(w, w) + ln(w) + lin(w, 4 * w) + lin(4 * w, w))
    return n + ln(w) + lin(w, s.latent_dim)


def expert_params(s: FlowExpertSpec) -> int:
    d, h = s.hidden, int(s.hidden * s.mlp_ratio)
    n = lin(s.action_dim, d) + s.horizon * d + (lin(s.state_dim, d) if s.state_dim else 0)
    n += lin(s.time_embed_dim, d) + lin(d, d)
    n += lin(s.backbone_width, d) + lin(s.feature_dim, d) + s.num_visual_tokens * d + 2 * d + 2 * d + ln(d) + ln(d)
    attn = 4 * lin(d, d)  # cross: q + kv (2) + out; self: qkv (3) + out
    n += s.layers * (attn + lin(d, h) + lin(h, d) + lin(d, 6 * d))
    return n + lin(d, 2 * d) + lin(d, s.action_dim)


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize("adapter", ["qwen35", "qwen3vl"])
def test_paper_preset_module_sizes_follow_from_its_config(adapter):
    cfg = paper_policy_config(adapter)
    w = cfg.world
    # the sizes the preset promises: LaWAM's decoder and teacher, the paper's expert
    assert (w.width, w.depth, w.heads, w.feature_dim, w.num_tokens, w.latent_dim) == (1024, 12, 16, 768, 256, 32)
    assert (w.teacher_depth, w.teacher_joint_attention, w.mlp_ratio) == (24, True, 4.0)
    assert (w.state_layout, w.state_hidden, w.num_state_categories, w.default_state_category) == \
        ("encode_decode", 1024, 32, 0)
    assert (cfg.expert.hidden, cfg.expert.layers, cfg.expert.heads, cfg.expert.horizon) == (1024, 16, 16, 50)
    with torch.device("meta"):
        parts = {
            "teacher": (InverseDynamicsTeacher(w), teacher_params(w)),
            "decoder": (LatentWorldDecoder(w), decoder_params(w)),
            "state_head": (StateGroundingHead(w), state_head_params(w)),
            "mapper": (LatentMapper(cfg.mapper), mapper_params(cfg.mapper)),
            "expert": (FlowDiTExpert(cfg.expert), expert_params(cfg.expert)),
        }
    for name, (module, want) in parts.items():
        assert count(module) == want, name
    # each joint layer has the size of the torch encoder layer LaWAM's teacher stacks
    with torch.device("meta"):
        ref = torch.nn.TransformerEncoderLayer(1024, 16, dim_feedforward=4096, batch_first=True, norm_first=True)
        ours = InverseDynamicsTeacher(w).layers[0]
    assert count(ours) == count(ref) == 12_596_224


world_specs = st.builds(
    lambda heads, hw, depth, tdepth, joint, layout, cats, sd, hid, ratio, f, k, dz: WorldModelSpec(
        feature_dim=f, num_tokens=k, latent_dim=dz, width=heads * hw, depth=depth, heads=heads,
        teacher_depth=tdepth, teacher_joint_attention=joint, state_layout=layout, num_state_categories=cats,
        state_dim=sd, state_hidden=hid, mlp_ratio=ratio),
    st.sampled_from([1, 2, 4]), st.integers(2, 8), st.integers(1, 3), st.integers(1, 3), st.booleans(),
    st.sampled_from(["mlp", "encode_decode"]), st.integers(1, 3), st.integers(1, 6), st.integers(2, 12),
    st.sampled_from([1.0, 2.0, 4.0]), st.integers(2, 12), st.integers(1, 6), st.integers(1, 6),
)


@settings(max_examples=40, deadline=None)
@given(world_specs)
def test_world_formulas_hold_for_any_spec(spec):
    assert count(InverseDynamicsTeacher(spec)) == teacher_params(spec)
    assert count(LatentWorldDecoder(spec)) == decoder_params(spec)
    assert count(StateGroundingHead(spec)) == state_head_params(spec)


@settings(max_examples=30, deadline=None)
@given(st.sampled_from([1, 2, 4]), st.integers(2, 6), st.integers(3, 5), st.integers(0, 4), st.integers(1, 9),
       st.integers(2, 16), st.sampled_from([None, 8]), st.integers(1, 2))
def test_expert_and_mapper_formulas_hold_for_any_spec(heads, hw, layers, state_dim, action_dim, core, mwidth, mdepth):
    d = heads * hw
    spec = FlowExpertSpec(hidden=d, heads=heads, layers=layers, state_dim=state_dim, action_dim=action_dim,
                          horizon=4, backbone_width=core, feature_dim=6, num_visual_tokens=3, time_embed_dim=8)
    assert count(FlowDiTExpert(spec)) == expert_params(spec)
    m = LatentMapperSpec(core_width=core * 2, latent_dim=3, width=mwidth, heads=2, depth=mdepth)
    assert count(LatentMapper(m)) == mapper_params(m)
