"""Language classifier-free guidance: instruction dropout in training, v_u + s (v_c - v_u) at inference."""

import pytest
import torch

from wamcore.adapter import CanonicalBatch
from wamcore.policy.config import PolicyConfig
from wamcore.policy.model import WorldActionPolicy, blank_instructions
from wamcore.policy.presets import tiny_policy_config


def _config(dropout=0.3, scale=1.0, steps=None) -> PolicyConfig:
    data = tiny_policy_config("qwen35").model_dump(mode="json")
    data["loss"]["instruction_dropout"] = dropout
    data["expert"]["guidance_scale"] = scale
    if steps:
        data["expert"]["num_integration_steps"] = steps
    return PolicyConfig.model_validate(data)


def _obs(instructions=("pick up the black bowl", "open the top drawer")):
    gen = torch.Generator().manual_seed(0)
    b = len(instructions)
    return CanonicalBatch(list(instructions), {v: torch.randint(0, 256, (b, 32, 32, 3), generator=gen,
                                                                 dtype=torch.uint8) for v in ("main", "wrist")})


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    policy = WorldActionPolicy(_config(steps=1)).eval()
    # the DiT starts with zero gates (its velocity ignores the condition): give it weights that read it
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in policy.expert.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.05)
    return policy


def _predict(policy, scale, obs=None):
    policy.expert.spec = policy.expert.spec.model_copy(update={"guidance_scale": scale})
    noise = torch.randn(2, 8, 7, generator=torch.Generator().manual_seed(1))
    return policy.predict(obs or _obs(), torch.zeros(2, 8), noise=noise)


def test_scale_zero_is_the_policy_with_the_instruction_blanked(policy):
    unconditional = _predict(policy, 1.0, blank_instructions(_obs()))
    assert torch.equal(_predict(policy, 0.0), unconditional)
    # and the instruction matters to this policy, so the guided chunks are not all the same
    assert not torch.allclose(_predict(policy, 1.0), unconditional, atol=1e-4)


def test_guidance_extrapolates_along_the_conditional_direction(policy):
    # one Euler step: x1 = x0 + dt (v_u + s (v_c - v_u)), linear in s
    a0, a1, a2, a4 = (_predict(policy, s) for s in (0.0, 1.0, 2.0, 4.0))
    torch.testing.assert_close(a2 - a1, a1 - a0, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(a4 - a0, 4 * (a1 - a0), rtol=1e-4, atol=1e-5)
    # a guided scale of 1 is the unguided policy up to rounding (v_u + (v_c - v_u))
    policy.expert.spec = policy.expert.spec.model_copy(update={"guidance_scale": 1.0})
    noise = torch.randn(2, 8, 7, generator=torch.Generator().manual_seed(1))
    out = policy.backbone_pass(_obs())
    _, h_t, h_hat = policy.subgoal(out, _obs().images["main"])
    vis = policy.expert_visual(h_t, h_hat, policy.extra_visual(_obs()))
    guided_one = policy.expert.sample_guided((out.flow_states.float(), vis), (out.flow_states.float() * 0, vis), 1.0,
                                             torch.zeros(2, 8), noise=noise)
    torch.testing.assert_close(guided_one, a1, rtol=1e-4, atol=1e-5)


def test_fast_and_reference_paths_agree_under_guidance(policy):
    policy.expert.spec = policy.expert.spec.model_copy(update={"guidance_scale": 3.0})
    noise = torch.randn(2, 8, 7, generator=torch.Generator().manual_seed(2))
    fast = policy.predict(_obs(), torch.zeros(2, 8), noise=noise, fast=True)
    slow = policy.predict(_obs(), torch.zeros(2, 8), noise=noise, fast=False)
    torch.testing.assert_close(fast, slow, rtol=1e-4, atol=1e-5)


def test_guidance_on_a_policy_trained_without_instruction_dropout_is_an_error():
    with pytest.raises(ValueError, match=r"expert.guidance_scale=2.0.*loss.instruction_dropout=0"):
        _config(dropout=0.0, scale=2.0)
    _config(dropout=0.0, scale=1.0)  # off: fine
    _config(dropout=0.2, scale=2.0)


def test_instruction_dropout_blanks_training_instructions_and_guidance_loads(tmp_path):
    import numpy as np

    from wamcore.adapter import BackboneAdapter
    from wamcore.data.synthetic import build_synthetic_dataset
    from wamcore.export.loader import load_policy
    from wamcore.protocol import ObservationBatch
    from wamcore.train.config import RunConfig
    from wamcore.train.loop import train
    from wamcore.train.stages import Stage2Runner

    build_synthetic_dataset(tmp_path / "data", lengths=(16, 20), image_size=32, fps=20)
    seen: list[str] = []

    def record(module, args):
        if isinstance(module, BackboneAdapter) and module.training:
            seen.extend(args[0].instructions)

    def run(dropout, out):
        cfg = _config(dropout=dropout).model_dump(mode="json")
        return RunConfig.model_validate({
            "policy": cfg, "data": {"dataset": str(tmp_path / "data"), "delta": 4},
            "stage1": {"steps": 1, "batch_size": 2, "output_dir": str(tmp_path / out / "s1")},
            "stage2": {"steps": 4, "batch_size": 4, "output_dir": str(tmp_path / out / "s2"), "checkpoint_every": 4,
                       "allow_random_teacher": True}})

    hook = torch.nn.modules.module.register_module_forward_pre_hook(record)
    try:
        torch.manual_seed(0)
        ckpt = train(run(0.5, "drop"), Stage2Runner(), progress=False).final_checkpoint
        dropped = list(seen)
        seen.clear()
        torch.manual_seed(0)
        train(run(0.0, "keep"), Stage2Runner(), progress=False)
        kept = list(seen)
    finally:
        hook.remove()
    assert len(dropped) == len(kept) == 16
    assert 0 < dropped.count("") < 16 and kept.count("") == 0
    # the same samples otherwise: dropout only blanks
    assert all(d in ("", k) for d, k in zip(dropped, kept))

    rng = np.random.default_rng(0)
    obs = ObservationBatch(instructions=["pick up the black bowl"],
                           images={v: rng.integers(0, 256, (1, 32, 32, 3), dtype=np.uint8) for v in ("main", "wrist")},
                           state=np.zeros((1, 8), np.float32), episode_ids=["e"], steps=np.array([0]))
    plain, guided = load_policy(ckpt), load_policy(ckpt, inference={"guidance_scale": 3.0})
    assert guided.metadata()["inference"]["guidance_scale"] == 3.0
    passes: list[list[str]] = []
    hook = torch.nn.modules.module.register_module_forward_pre_hook(
        lambda m, a: passes.append(list(a[0].instructions)) if isinstance(m, BackboneAdapter) else None)
    try:
        a, b = plain.predict(obs), guided.predict(obs)
    finally:
        hook.remove()
    # one backbone pass unguided; guided, a second one with the instruction blanked
    assert passes == [["pick up the black bowl"], ["pick up the black bowl"], [""]]
    assert not np.array_equal(a, b)
    with pytest.raises(ValueError, match="loss.instruction_dropout=0"):
        from wamcore.policy.runtime import with_inference

        with_inference(_config(dropout=0.0), {"guidance_scale": 2.0})


def test_blank_instructions_keeps_images_and_view_mask():
    obs = CanonicalBatch(["a", "b", "c"], {"main": torch.zeros(3, 4, 4, 3, dtype=torch.uint8)},
                         {"wrist": torch.tensor([True, False, True])})
    out = blank_instructions(obs, torch.tensor([True, False, True]))
    assert out.instructions == ["", "b", ""] and out.images is obs.images and out.view_mask is obs.view_mask
    assert blank_instructions(obs).instructions == ["", "", ""]
