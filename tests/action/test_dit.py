import time

import pytest
import torch
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

from wamcore.action import FlowDiTExpert, FlowExpertSpec, decoder_flops, expert_chunk_flops, mapper_flops
from wamcore.world import LatentMapper, LatentMapperSpec, LatentWorldDecoder, WorldModelSpec


def _spec(**kw):
    base = dict(action_dim=7, horizon=10, hidden=64, layers=4, heads=4, backbone_width=48,
                feature_dim=32, num_visual_tokens=16, state_dim=5)
    base.update(kw)
    return FlowExpertSpec(**base)


def _inputs(spec, b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    ctx = torch.randn(b, 8, spec.backbone_width, generator=g)
    vis = torch.randn(b, 2 * spec.num_visual_tokens, spec.feature_dim, generator=g)
    state = torch.randn(b, spec.state_dim, generator=g) if spec.state_dim else None
    return ctx, vis, state


def _randomise(model, seed=0):
    # move off the zero init so every path (gates, output) contributes
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.05)


@pytest.mark.parametrize("routing", ["alternate", "concat"])
@pytest.mark.parametrize("noise_at", ["t0", "t1"])
def test_fast_equals_naive(routing, noise_at):
    spec = _spec(condition_routing=routing, noise_at=noise_at)
    model = FlowDiTExpert(spec).eval()
    _randomise(model)
    ctx, vis, state = _inputs(spec)
    noise = torch.randn(2, 10, 7, generator=torch.Generator().manual_seed(9))
    fast = model.sample(ctx, vis, state, noise=noise)
    naive = model.sample(ctx, vis, state, noise=noise, fast=False)
    assert fast.shape == (2, 10, 7) and not fast.is_inference()
    torch.testing.assert_close(fast, naive, atol=1e-5, rtol=1e-5)
    assert (fast - noise).abs().max() > 1e-2  # it did move
    # the generator path is reproducible
    a = model.sample(ctx, vis, state, generator=torch.Generator().manual_seed(1), steps=3)
    b = model.sample(ctx, vis, state, generator=torch.Generator().manual_seed(1), steps=3, fast=False)
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_conditioning_matters_and_context_mask():
    spec = _spec(condition_routing="concat")
    model = FlowDiTExpert(spec).eval()
    _randomise(model)
    ctx, vis, state = _inputs(spec)
    noise = torch.randn(2, 10, 7)
    base = model.sample(ctx, vis, state, noise=noise)
    for changed in ((ctx + 1, vis, state), (ctx, vis.flip(1), state), (ctx, vis, state + 1)):
        assert (model.sample(*changed, noise=noise) - base).abs().max() > 1e-4
    mask = torch.ones(2, 8, dtype=torch.bool)
    mask[:, -2:] = False
    ctx2 = ctx.clone()
    ctx2[:, -2:] = 100.0
    torch.testing.assert_close(model.sample(ctx, vis, state, noise=noise, context_mask=mask),
                               model.sample(ctx2, vis, state, noise=noise, context_mask=mask, fast=False))


def test_bf16_autocast_runs():
    spec = _spec()
    model = FlowDiTExpert(spec).eval()
    _randomise(model)
    ctx, vis, state = _inputs(spec)
    noise = torch.randn(2, 10, 7)
    ref = model.sample(ctx, vis, state, noise=noise)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model.sample(ctx, vis, state, noise=noise)
        loss = model.loss(torch.randn(2, 10, 7), torch.ones(2, 10, dtype=torch.bool), ctx, vis, state)
    assert out.dtype == torch.float32 and torch.isfinite(out).all() and torch.isfinite(loss)
    assert (out - ref).abs().max() < 0.1


def test_gradient_reaches_context_and_visual():
    spec = _spec()
    torch.manual_seed(0)
    model = FlowDiTExpert(spec)
    ctx, vis, state = _inputs(spec)
    actions = torch.randn(2, 10, 7)
    mask = torch.ones(2, 10, dtype=torch.bool)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    for _ in range(3):  # AdaLN-Zero: gates and output start at zero, open after a few steps
        opt.zero_grad()
        model.loss(actions, mask, ctx, vis, state).backward()
        opt.step()
    c, v = ctx.clone().requires_grad_(True), vis.clone().requires_grad_(True)
    model.loss(actions, mask, c, v, state, generator=torch.Generator().manual_seed(0)).backward()
    assert c.grad.abs().sum() > 0
    k = spec.num_visual_tokens
    assert v.grad[:, :k].abs().sum() > 0 and v.grad[:, k:].abs().sum() > 0  # both h_t and h_hat


def test_loss_is_per_sample_masked_mean():
    from wamcore.action import flow

    spec = _spec()
    model = FlowDiTExpert(spec)
    _randomise(model)
    ctx, vis, state = _inputs(spec)
    a = torch.randn(2, 10, 7)
    mask = torch.ones(2, 10, dtype=torch.bool)
    mask[0, 6:] = False
    mask[1, 3:] = False
    got = model.loss(a, mask, ctx, vis, state, num_noise_samples=3, generator=torch.Generator().manual_seed(0))
    # the same draws, by hand
    g = torch.Generator().manual_seed(0)
    data = a.repeat_interleave(3, 0)
    noise = torch.randn(data.shape, generator=g)
    t = flow.sample_time(6, "t0", generator=g)
    x_t = (1 - t.view(-1, 1, 1)) * noise + t.view(-1, 1, 1) * data
    v = model(x_t, t, ctx.repeat_interleave(3, 0), vis.repeat_interleave(3, 0), state.repeat_interleave(3, 0))
    err = (v - (data - noise)).pow(2)
    m = mask.repeat_interleave(3, 0)
    # each sample's mean over its valid steps, then the mean over samples
    want = torch.stack([err[i][m[i]].mean() for i in range(len(err))]).mean()
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(want, err.mean())  # the padded steps would have changed it
    assert not torch.allclose(want, err[m].mean())  # pooling all valid steps weighs long samples more


@pytest.mark.parametrize("noise_at", ["t0", "t1"])
def test_expert_overfits_fixed_batch(noise_at):
    torch.manual_seed(0)
    spec = _spec(noise_at=noise_at)
    model = FlowDiTExpert(spec)
    ctx, vis, state = _inputs(spec, b=4)
    g = torch.Generator().manual_seed(2)
    # smooth, structured action chunks
    tt = torch.linspace(0, 1, 10)
    actions = torch.sin(tt[None, :, None] * torch.randn(4, 1, 7, generator=g) * 3 + torch.randn(4, 1, 7, generator=g))
    mask = torch.ones(4, 10, dtype=torch.bool)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.0)
    eval_gen = lambda: torch.Generator().manual_seed(123)  # noqa: E731
    with torch.no_grad():
        first = model.loss(actions, mask, ctx, vis, state, num_noise_samples=8, generator=eval_gen()).item()
    steps = 250
    decay = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: 1 - i / steps)
    gen = torch.Generator().manual_seed(0)
    start = time.perf_counter()
    for _ in range(steps):
        opt.zero_grad()
        model.loss(actions, mask, ctx, vis, state, num_noise_samples=2, generator=gen).backward()
        opt.step()
        decay.step()
    with torch.no_grad():
        last = model.loss(actions, mask, ctx, vis, state, num_noise_samples=8, generator=eval_gen()).item()
    print(f"expert overfit ({noise_at}): flow loss {first:.4f} -> {last:.4f} (x{first / last:.1f}) "
          f"in {time.perf_counter() - start:.1f}s")
    assert first / last >= 10
    # sampling reproduces the memorised chunks
    out = model.sample(ctx, vis, state, generator=torch.Generator().manual_seed(0))
    assert (out - actions).pow(2).mean() < 0.1 * actions.pow(2).mean()


def test_spec_and_input_validation():
    with pytest.raises(ValueError, match="divisible"):
        _spec(hidden=65)
    with pytest.raises(ValueError, match="alternate"):
        _spec(layers=2)
    with pytest.raises(ValueError, match="noise_at"):
        _spec(noise_at="t2")
    spec = _spec()
    model = FlowDiTExpert(spec)
    ctx, vis, state = _inputs(spec)
    with pytest.raises(ValueError, match="expert.backbone_width"):
        model.sample(ctx[..., :40], vis, state)
    with pytest.raises(ValueError, match="h_hat"):
        model.sample(ctx, vis[:, :16], state)
    with pytest.raises(ValueError, match="expert.state_dim"):
        model.sample(ctx, vis, None)
    with pytest.raises(ValueError, match="action_mask"):
        model.loss(torch.zeros(2, 10, 7), torch.ones(2, 10), ctx, vis, state)


@pytest.mark.parametrize("routing", ["alternate", "concat"])
@pytest.mark.parametrize("fast", [True, False])
def test_flop_count_matches_flop_counter(routing, fast):
    spec = _spec(condition_routing=routing, layers=5)
    model = FlowDiTExpert(spec).eval()
    ctx, vis, state = _inputs(spec, b=3)
    with sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as counter:
        model.sample(ctx, vis, state, steps=4, fast=fast)
    want = expert_chunk_flops(spec, batch=3, num_context=8, steps=4, fast=fast)
    assert counter.get_total_flops() == want["total"]
    if fast:
        naive = expert_chunk_flops(spec, batch=3, num_context=8, steps=4, fast=False)
        assert naive["condition"] == 4 * want["condition"] and naive["action_steps"] == want["action_steps"]


def test_world_and_mapper_flop_counts():
    ws = WorldModelSpec(feature_dim=32, num_tokens=16, latent_dim=8, width=64, depth=2, heads=4)
    dec = LatentWorldDecoder(ws)
    with sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as counter:
        dec(torch.randn(2, 16, 32), torch.randn(2, 8))
    assert counter.get_total_flops() == decoder_flops(ws, batch=2)
    for width in (None, 64):
        ms = LatentMapperSpec(core_width=48, latent_dim=32, width=width, heads=4)
        mapper = LatentMapper(ms)
        with sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as counter:
            mapper(torch.randn(2, 8, 48))
        assert counter.get_total_flops() == mapper_flops(ms, batch=2, num_latent_action=8)


def test_pure_bf16_modules_run():
    spec = _spec()
    model = FlowDiTExpert(spec).to(torch.bfloat16).eval()
    ctx, vis, state = _inputs(spec)  # float32 inputs into a bf16 model
    out = model.sample(ctx, vis, state, steps=2)
    assert out.dtype == torch.float32 and torch.isfinite(out).all()
    ws = WorldModelSpec(feature_dim=32, num_tokens=16, latent_dim=8, width=64, depth=2, heads=4)
    dec = LatentWorldDecoder(ws).to(torch.bfloat16)
    h = torch.randn(2, 16, 32)
    assert torch.isfinite(dec(h, torch.randn(2, 8))).all()
    mapper = LatentMapper(LatentMapperSpec(core_width=48, heads=4)).to(torch.bfloat16)
    assert mapper(torch.randn(2, 8, 48)).shape == (2, 32)


def test_sample_temperature_scales_the_start_and_zero_makes_chunks_deterministic():
    spec = _spec()
    model = FlowDiTExpert(spec).eval()
    _randomise(model)
    ctx, vis, state = _inputs(spec)
    g = lambda s: torch.Generator().manual_seed(s)  # noqa: E731
    # temperature 1 (default): different noise seeds give different chunks
    a, b = model.sample(ctx, vis, state, generator=g(1)), model.sample(ctx, vis, state, generator=g(2))
    assert (a - b).abs().max() > 1e-3
    cold = FlowDiTExpert(spec.model_copy(update={"sample_temperature": 0.0})).eval()
    cold.load_state_dict(model.state_dict())
    c1, c2 = cold.sample(ctx, vis, state, generator=g(1)), cold.sample(ctx, vis, state, generator=g(2))
    torch.testing.assert_close(c1, c2)
    torch.testing.assert_close(c1, model.sample(ctx, vis, state, noise=torch.zeros(2, 10, 7)))
    torch.testing.assert_close(c1, cold.sample(ctx, vis, state, generator=g(1), fast=False), atol=1e-5, rtol=1e-5)
    half = FlowDiTExpert(spec.model_copy(update={"sample_temperature": 0.5})).eval()
    half.load_state_dict(model.state_dict())
    noise = torch.randn(2, 10, 7, generator=g(3))
    torch.testing.assert_close(half.sample(ctx, vis, state, noise=noise), model.sample(ctx, vis, state, noise=0.5 * noise))
    with pytest.raises(ValueError, match="sample_temperature"):
        _spec(sample_temperature=1.5)


def test_action_weights_scale_each_dimension_by_its_share_of_the_mean():
    spec = _spec()
    model = FlowDiTExpert(spec)
    _randomise(model)
    ctx, vis, state = _inputs(spec)
    a = torch.randn(2, 10, 7)
    mask = torch.ones(2, 10, dtype=torch.bool)

    def loss(w):
        return model.loss(a, mask, ctx, vis, state, num_noise_samples=2,
                          generator=torch.Generator().manual_seed(3), dim_weights=w)

    plain = loss(None).detach()
    torch.testing.assert_close(loss(torch.full((7,), 5.0)).detach(), plain)  # only relative weights count
    # one dimension alone: its error times 7 (its weight over the mean weight)
    per_dim = [loss(torch.eye(7)[d]).detach() / 7 for d in range(7)]
    torch.testing.assert_close(sum(per_dim), plain, rtol=1e-5, atol=1e-6)
    assert len({round(float(x), 6) for x in per_dim}) == 7
    with pytest.raises(ValueError, match=r"dim_weights must have shape \(7,\)"):
        loss(torch.ones(6))


def test_action_weights_are_checked_against_the_action_dim():
    from wamcore.policy.config import Stage2LossSpec
    from wamcore.policy.presets import tiny_policy_config

    cfg = tiny_policy_config("qwen35").model_dump(mode="json")
    with pytest.raises(ValueError, match="loss.action_weights has 3 weights, action.action_dim is 7"):
        type(tiny_policy_config("qwen35")).model_validate({**cfg, "loss": {"action_weights": [1, 1, 1]}})
    with pytest.raises(ValueError, match="loss.action_weights"):
        Stage2LossSpec(action_weights=(1, -1, 1, 1, 1, 1, 1))
    with pytest.raises(ValueError, match="not all 0"):
        Stage2LossSpec(action_weights=(0,) * 7)


def test_visual_standardize_feeds_the_standardised_tokens_and_floors_the_spread():
    spec = _spec(visual_standardize=True, visual_std_floor=0.25)
    plain = FlowDiTExpert(_spec()).eval()
    _randomise(plain)
    std_expert = FlowDiTExpert(spec).eval()
    std_expert.load_state_dict({**plain.state_dict(), "visual_mean": std_expert.visual_mean,
                                "visual_std": std_expert.visual_std})
    ctx, vis, state = _inputs(spec)
    g = torch.Generator().manual_seed(3)
    mean = torch.randn(vis.shape[1:], generator=g)
    std = torch.rand(vis.shape[1:], generator=g) + 0.01  # some below the floor
    std_expert.set_visual_statistics(mean, std)
    torch.testing.assert_close(std_expert.visual_std, std.clamp_min(0.25))
    noise = torch.randn(2, 10, 7, generator=g)
    want = plain.sample(ctx, (vis - mean) / std.clamp_min(0.25), state, noise=noise)
    torch.testing.assert_close(std_expert.sample(ctx, vis, state, noise=noise), want)
    torch.testing.assert_close(std_expert.sample(ctx, vis, state, noise=noise, fast=False), want, atol=1e-5, rtol=1e-5)
    assert {"visual_mean", "visual_std"} <= set(std_expert.state_dict())  # saved with the weights
    assert "visual_mean" not in plain.state_dict()
    with pytest.raises(ValueError, match=r"visual mean must have shape \(32, 32\)"):
        std_expert.set_visual_statistics(mean[:4], std)
    with pytest.raises(ValueError, match="non-finite"):
        std_expert.set_visual_statistics(mean, std * float("nan"))
    with pytest.raises(ValueError, match="expert.visual_standardize is false"):
        plain.set_visual_statistics(mean, std)
    with pytest.raises(ValueError, match="visual_std_floor"):
        _spec(visual_standardize=True, visual_std_floor=0.0)
