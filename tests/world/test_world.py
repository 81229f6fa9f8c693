import math
import time

import pytest
import torch

from wamcore.world import (
    GaussianPosterior,
    InverseDynamicsTeacher,
    LatentMapper,
    LatentMapperSpec,
    LatentWorldDecoder,
    LatentWorldModel,
    StateGroundingHead,
    WorldModelSpec,
    kl_standard_normal,
    masked_state_l2,
    stage1_loss,
)

SPEC = WorldModelSpec(feature_dim=32, num_tokens=16, latent_dim=8, width=64, depth=2, heads=4,
                      teacher_depth=1, state_dim=5, state_hidden=32, beta_kl=1e-4)


def _h(b=3, seed=0, spec=SPEC):
    return torch.randn(b, spec.num_tokens, spec.feature_dim, generator=torch.Generator().manual_seed(seed))


def test_decoder_is_identity_at_init():
    torch.manual_seed(0)
    dec = LatentWorldDecoder(SPEC)
    h = _h()
    z = torch.randn(3, SPEC.latent_dim)
    assert torch.equal(dec(h, z), h)
    # not a constant identity: one training step makes the output depend on z
    opt = torch.optim.SGD(dec.parameters(), lr=0.1)
    (dec(h, z) - h - 1).pow(2).mean().backward()
    opt.step()
    opt.zero_grad()
    (dec(h, z) - h - 1).pow(2).mean().backward()
    opt.step()
    assert not torch.allclose(dec(h, z), dec(h, torch.zeros_like(z)))


def test_decoder_shape_errors():
    dec = LatentWorldDecoder(SPEC)
    with pytest.raises(ValueError, match="world.num_tokens"):
        dec(torch.zeros(1, 15, 32), torch.zeros(1, 8))
    with pytest.raises(ValueError, match=r"z must have shape \(1, 8\)"):
        dec(torch.zeros(1, 16, 32), torch.zeros(1, 7))


def test_teacher_mean_in_eval_sample_in_train():
    torch.manual_seed(0)
    teacher = InverseDynamicsTeacher(SPEC)
    h0, h1 = _h(seed=1), _h(seed=2)
    post = teacher(h0, h1)
    assert post.mu.shape == post.logvar.shape == (3, SPEC.latent_dim)
    teacher.eval()
    assert torch.equal(teacher.sample(h0, h1), post.mu)
    teacher.train()
    g = torch.Generator().manual_seed(5)
    z = teacher.sample(h0, h1, generator=g)
    eps = torch.randn(post.mu.shape, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(z, post.mu + torch.exp(0.5 * post.logvar) * eps)
    assert not torch.allclose(z, post.mu)
    # the order of the pair matters (time embedding)
    assert not torch.allclose(teacher(h1, h0).mu, post.mu)


def test_kl_against_hand_computation():
    mu = torch.tensor([[0.5, -1.0], [0.0, 2.0]])
    logvar = torch.tensor([[0.0, math.log(4.0)], [math.log(0.25), 0.0]])
    # 0.5 * sum(mu^2 + var - 1 - log var) per row
    row0 = 0.5 * ((0.25 + 1 - 1 - 0) + (1 + 4 - 1 - math.log(4)))
    row1 = 0.5 * ((0 + 0.25 - 1 - math.log(0.25)) + (4 + 1 - 1 - 0))
    assert kl_standard_normal(mu, logvar).item() == pytest.approx((row0 + row1) / 2, rel=1e-6)
    assert kl_standard_normal(torch.zeros(3, 4), torch.zeros(3, 4)).item() == 0.0
    assert GaussianPosterior(mu, logvar).kl().tolist() == pytest.approx([row0, row1], rel=1e-6)


def test_state_mask_excludes_dims():
    pred = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    target = torch.tensor([[1.0, 0.0, 100.0], [1.0, 1.0, 1.0]])
    mask = torch.tensor([[True, True, False], [False, False, False]])
    assert masked_state_l2(pred, target, mask).item() == pytest.approx((0 + 4) / 2)
    none = torch.zeros_like(mask)
    assert masked_state_l2(pred, target, none).item() == 0.0
    # gradient reaches only the unmasked entries
    p = pred.clone().requires_grad_(True)
    masked_state_l2(p, target, mask).backward()
    assert p.grad[0, 2] == 0 and (p.grad[1] == 0).all() and p.grad[0, 1] != 0


def test_stage1_loss_terms():
    h, f = _h(seed=0), _h(seed=1)
    mu, logvar = torch.randn(3, 8), torch.randn(3, 8) * 0.1
    ps, ts = torch.randn(3, 5), torch.randn(3, 5)
    m = torch.rand(3, 5) > 0.5
    spec = SPEC.model_copy(update={"lambda_state": 0.3, "beta_kl": 0.01, "kl_free_bits": 0.0})
    out = stage1_loss(h, f, ps, ts, m, mu, logvar, spec)
    fut = torch.nn.functional.smooth_l1_loss(h, f, beta=0.1)
    assert out["future"].item() == pytest.approx(fut.item(), rel=1e-6)
    assert out["state"].item() == pytest.approx(masked_state_l2(ps, ts, m).item(), rel=1e-6)
    want = fut + 0.3 * masked_state_l2(ps, ts, m) + 0.01 * kl_standard_normal(mu, logvar)
    assert out["total"].item() == pytest.approx(want.item(), rel=1e-6)
    assert stage1_loss(h, f, None, None, None, mu, logvar, spec)["state"].item() == 0.0
    # free bits: per-dimension batch-mean KL below the floor counts as the floor, with no gradient
    free = spec.model_copy(update={"kl_free_bits": 0.5})
    per_dim = 0.5 * (mu.pow(2) + logvar.exp() - 1 - logvar).mean(0)
    got = stage1_loss(h, f, ps, ts, m, mu, logvar, free)
    want = fut + 0.3 * masked_state_l2(ps, ts, m) + 0.01 * per_dim.clamp_min(0.5).sum()
    assert got["total"].item() == pytest.approx(want.item(), rel=1e-6)
    assert got["kl"].item() == pytest.approx(out["kl"].item(), rel=1e-6)  # the logged KL is the plain one
    mu_g = torch.zeros(3, 8, requires_grad=True)
    stage1_loss(h, f, None, None, None, mu_g, torch.zeros(3, 8), free)["total"].backward()
    assert (mu_g.grad == 0).all()  # a posterior at the prior is inside the free nats: nothing pulls it


def test_state_head_categories():
    spec = SPEC.model_copy(update={"num_state_categories": 3})
    head = StateGroundingHead(spec)
    s, z = torch.randn(4, 5), torch.randn(4, 8)
    cat = torch.tensor([0, 2, 1, 2])
    out = head(s, z, cat)
    x = torch.cat([s, z], -1)
    for i, c in enumerate(cat.tolist()):
        torch.testing.assert_close(out[i], head.heads[c](x[i : i + 1])[0])
    with pytest.raises(ValueError, match="category"):
        head(s, z)


def test_parameter_groups_cover_everything():
    model = LatentWorldModel(SPEC)
    groups = model.parameter_groups()
    names = {n for n, _ in model.named_parameters()}
    assert set().union(*map(set, groups.values())) == names
    assert all(groups[g] for g in ("teacher", "decoder", "state_head"))


def test_stage1_overfits_fixed_batch():
    torch.manual_seed(0)
    spec = SPEC
    model = LatentWorldModel(spec)
    g = torch.Generator().manual_seed(0)
    b = 8
    h_t = torch.randn(b, spec.num_tokens, spec.feature_dim, generator=g)
    # structured change: each pair moves along a mix of two fixed token-wise patterns
    patterns = torch.randn(2, spec.num_tokens, spec.feature_dim, generator=g)
    act = torch.randn(b, 2, generator=g)
    h_future = h_t + torch.einsum("bk,knd->bnd", act, patterns)
    s_t = torch.randn(b, 5, generator=g)
    delta_s = torch.cat([act, act.sum(-1, keepdim=True), torch.zeros(b, 2)], dim=-1)
    mask = torch.ones(b, 5, dtype=torch.bool)
    mask[:, 3:] = False
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=0.0)
    gen = torch.Generator().manual_seed(1)
    start = time.perf_counter()
    first = None
    for step in range(300):
        out = model(h_t, h_future, s_t, delta_s, mask, generator=gen)
        if first is None:
            first = out.losses["total"].item()
        opt.zero_grad()
        out.losses["total"].backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        last = model(h_t, h_future, s_t, delta_s, mask).losses["total"].item()
    elapsed = time.perf_counter() - start
    print(f"stage-1 overfit: total {first:.4f} -> {last:.5f} (x{first / last:.1f}) in {elapsed:.1f}s")
    assert first / last >= 10


def test_mapper_shapes_and_grad():
    torch.manual_seed(0)
    mapper = LatentMapper(LatentMapperSpec(core_width=48, latent_dim=32, width=64, heads=4))
    states = torch.randn(3, 8, 48, requires_grad=True)
    z = mapper(states)
    assert z.shape == (3, 32)
    z.sum().backward()
    assert states.grad.abs().sum() > 0
    # a masked-out query state has no influence
    mask = torch.ones(3, 8, dtype=torch.bool)
    mask[:, -1] = False
    other = states.detach().clone()
    other[:, -1] += 10
    torch.testing.assert_close(mapper(states.detach(), mask), mapper(other, mask))
    with pytest.raises(ValueError, match="mapper.core_width"):
        mapper(torch.randn(3, 8, 40))
    assert LatentMapper(LatentMapperSpec(core_width=32, heads=4)).memory_proj.__class__.__name__ == "Identity"
