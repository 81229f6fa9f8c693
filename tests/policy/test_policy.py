"""The policy's inference graph, its config files, and freezing."""

from pathlib import Path

import numpy as np
import pytest
import torch

from wamcore.adapter import CanonicalBatch
from wamcore.policy.config import ConfigError, PolicyConfig, load_policy_config
from wamcore.policy.model import WorldActionPolicy
from wamcore.policy.presets import tiny_policy_config
from wamcore.specs import FreezeSpec, SpecError

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "configs"


def _obs(b=2, wrist=True):
    gen = torch.Generator().manual_seed(0)
    images = {"main": torch.randint(0, 256, (b, 32, 32, 3), generator=gen, dtype=torch.uint8)}
    if wrist:
        images["wrist"] = torch.randint(0, 256, (b, 32, 32, 3), generator=gen, dtype=torch.uint8)
    return CanonicalBatch(["pick up the black bowl", "open the top drawer"][:b], images)


@pytest.fixture(scope="module")
def policy():
    return WorldActionPolicy(tiny_policy_config("qwen35")).eval()


def test_inference_never_touches_teacher_state_head_or_future(policy):
    noise = torch.randn(2, 8, 7, generator=torch.Generator().manual_seed(1))
    state = torch.zeros(2, 8)
    ref = policy.predict(_obs(), state, noise=noise)

    def forbid(module, args):
        raise AssertionError(f"{type(module).__name__} was called at inference")

    hooks = [policy.world.teacher.register_forward_pre_hook(forbid),
             policy.world.state_head.register_forward_pre_hook(forbid)]
    saved = {k: v.clone() for k, v in policy.world.teacher.state_dict().items()}
    try:
        with torch.no_grad():
            for p in [*policy.world.teacher.parameters(), *policy.world.state_head.parameters()]:
                p.fill_(float("nan"))
        out = policy.predict(_obs(), state, noise=noise)
    finally:
        for h in hooks:
            h.remove()
        policy.world.teacher.load_state_dict(saved)
    assert torch.equal(out, ref) and torch.isfinite(out).all()


def test_predict_is_deterministic_for_fixed_noise_and_depends_on_it(policy):
    state = torch.zeros(2, 8)
    a = policy.predict(_obs(), state, noise=torch.zeros(2, 8, 7))
    b = policy.predict(_obs(), state, noise=torch.zeros(2, 8, 7))
    c = policy.predict(_obs(), state, noise=torch.ones(2, 8, 7))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_freezing_never_changes_the_architecture(policy):
    before = {k: tuple(v.shape) for k, v in policy.state_dict().items()}
    counts = policy.apply_freeze(FreezeSpec(groups={"language_model": "frozen", "vision_tower": "frozen"}))
    assert {k: tuple(v.shape) for k, v in policy.state_dict().items()} == before
    assert counts["language_model"]["trainable"] == 0 and counts["language_model"]["frozen"] > 0
    for group in ("vision_encoder", "teacher", "state_head"):  # always frozen in stage 2
        assert counts[group]["trainable"] == 0
    assert counts["flow_expert"]["frozen"] == 0
    with pytest.raises(SpecError, match="unknown group"):
        policy.apply_freeze(FreezeSpec(groups={"visual_tower": "frozen"}))
    policy.apply_freeze(FreezeSpec())


def test_example_configs_differ_only_in_the_backbone():
    a = load_policy_config(EXAMPLES / "policy_qwen35.yaml").model_dump()
    b = load_policy_config(EXAMPLES / "policy_minicpmv.yaml").model_dump()
    assert (a["backbone"]["adapter"], b["backbone"]["adapter"]) == ("qwen35", "minicpmv")
    for d in (a, b):
        d["backbone"].pop("adapter"), d["backbone"].pop("model")
    assert a == b
    assert a["expert"]["backbone_width"] == a["core_width"] == 1024  # derived, not repeated in the file


def test_invalid_config_error_names_the_file_and_field(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text((EXAMPLES / "policy_qwen35.yaml").read_text().replace("horizon: 50", "horizon: -3"))
    with pytest.raises(ConfigError, match=r"(?s)bad.yaml: invalid policy config:\n.*action.horizon"):
        load_policy_config(bad)
    bad.write_text("backbone: [unclosed")
    with pytest.raises(ConfigError, match="bad.yaml: not valid YAML"):
        load_policy_config(bad)


def test_contradicting_widths_are_an_error():
    data = tiny_policy_config().model_dump()
    data["expert"]["backbone_width"] = 48
    with pytest.raises(ConfigError, match="expert.backbone_width=48 contradicts core_width=32"):
        PolicyConfig.from_dict(data)


def test_core_width_differs_from_backbone_width_through_a_projection():
    cfg = tiny_policy_config("minicpmv", core_width=48, backbone={"preset_hidden_size": 32})
    p = WorldActionPolicy(cfg)
    assert p.adapter.alignment.projection == "linear" and p.adapter.core_width == 48
    out = p.predict(_obs(1, wrist=False), torch.zeros(1, 8), noise=torch.zeros(1, 8, 7))
    assert out.shape == (1, 8, 7) and np.isfinite(out.numpy()).all()


def test_expert_views_feed_the_wrist_features_to_the_expert():
    """expert_views=("wrist",): the expert reads [h_t, h_hat, h_wrist] (3 frames of K tokens), the
    third the frozen encoder's features of the wrist image, at inference and in the loss."""
    cfg = tiny_policy_config("qwen35", expert_views=("wrist",))
    assert cfg.expert.visual_frames == 3 and tiny_policy_config("qwen35").expert.visual_frames == 2
    torch.manual_seed(0)
    pol = WorldActionPolicy(cfg).eval()
    obs, state = _obs(), torch.zeros(2, 8)
    seen = []
    hook = pol.expert.register_forward_pre_hook(lambda m, args: seen.append(args[3]))
    try:
        pol.integrate_recompute_all(obs, state, noise=torch.zeros(2, 8, 7), steps=1)
    finally:
        hook.remove()
    k = cfg.expert.num_visual_tokens
    assert seen[0].shape == (2, 3 * k, cfg.expert.feature_dim)
    torch.testing.assert_close(seen[0][:, 2 * k:], pol.encoder(obs.images["wrist"]))
    # the fast path and the recompute-everything reference give the same chunk
    torch.testing.assert_close(pol.predict(obs, state, noise=torch.zeros(2, 8, 7)),
                               pol.integrate_recompute_all(obs, state, noise=torch.zeros(2, 8, 7)),
                               rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match=r"expert reads the view\(s\) \['wrist'\]"):
        pol.predict(_obs(wrist=False), state, noise=torch.zeros(2, 8, 7))
    with pytest.raises(ValueError, match="expert_views"):
        tiny_policy_config("qwen35", expert_views=("main",))
    with pytest.raises(ValueError, match="expert_views"):
        tiny_policy_config("qwen35", expert_views=("side",))


def _trained_looking(pol):
    """The expert's zero-initialised output layers filled, so its velocity is not zero everywhere."""
    gen = torch.Generator().manual_seed(2)
    with torch.no_grad():
        for p in pol.expert.parameters():
            if not p.any():
                p.copy_(0.1 * torch.randn(p.shape, generator=gen))
    return pol


def test_an_expert_that_reads_no_state_ignores_it_and_other_widths_are_refused():
    """expert.state_dim 0 with action.state_dim 8: the world model keeps its state head, the
    expert has no state input, and the chunk does not move with the state; any other width than
    0 or action.state_dim names both fields."""
    cfg = tiny_policy_config("qwen35", expert={"state_dim": 0})
    assert (cfg.expert.state_dim, cfg.action.state_dim, cfg.world.state_dim) == (0, 8, 8)
    torch.manual_seed(0)
    pol = _trained_looking(WorldActionPolicy(cfg).eval())
    assert pol.expert.state_in is None and pol.world.state_head is not None
    noise = torch.randn(2, 8, 7, generator=torch.Generator().manual_seed(1))
    a = pol.predict(_obs(), torch.zeros(2, 8), noise=noise)
    b = pol.predict(_obs(), torch.randn(2, 8), noise=noise)
    assert torch.equal(a, b)
    reads = _trained_looking(WorldActionPolicy(tiny_policy_config("qwen35")).eval())  # the default reads it
    assert not torch.equal(reads.predict(_obs(), torch.zeros(2, 8), noise=noise),
                           reads.predict(_obs(), torch.randn(2, 8), noise=noise))
    data = tiny_policy_config().model_dump()
    data["expert"]["state_dim"] = 3
    with pytest.raises(ConfigError, match=r"expert.state_dim=3 contradicts action.state_dim=8 \(expected 8, or 0"):
        PolicyConfig.from_dict(data)
