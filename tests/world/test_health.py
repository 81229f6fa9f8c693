"""The stage-1 health report tells a live latent from a dead one.

A synthetic world where the future depends on a hidden action: h_{t+Delta} = h_t plus a
displacement that a 3-D action a spreads over a few tokens, and Delta s = A a. A latent that
carries a lets the decoder beat a shuffled z and lets a linear probe recover a; a collapsed
one does neither, and the report says so whatever the KL is.
"""

import math

import pytest
import torch

from wamcore.world import LatentWorldModel, WorldModelSpec
from wamcore.world.health import (
    ACTIVE_THRESHOLD,
    HealthError,
    collapse_reasons,
    probe_r2,
    r2_score,
    shuffled_partner,
    stage1_line,
    stage1_report,
)

TOKENS, FEAT, ACT, STATE = 8, 16, 3, 4


def _world(n: int, seed: int):
    """Episodes of 10 frames; a is constant per frame pair, drawn per sample."""
    g = torch.Generator().manual_seed(seed)
    proj = torch.randn(ACT, TOKENS, FEAT, generator=torch.Generator().manual_seed(123)) * 0.5
    a_state = torch.randn(ACT, STATE, generator=torch.Generator().manual_seed(321))
    h_t = torch.randn(n, TOKENS, FEAT, generator=g)
    a = torch.rand(n, ACT, generator=g) * 2 - 1
    h_f = h_t + torch.einsum("na,atf->ntf", a, proj)
    s = torch.randn(n, STATE, generator=g)
    ds = a @ a_state
    episodes = [i // 10 for i in range(n)]
    frames = [i % 10 for i in range(n)]
    return h_t, h_f, a, s, ds, episodes, frames


def _spec(**kw) -> WorldModelSpec:
    base = dict(feature_dim=FEAT, num_tokens=TOKENS, latent_dim=8, width=32, depth=1, heads=2, teacher_depth=1,
                state_dim=STATE, state_hidden=32)
    return WorldModelSpec(**{**base, **kw})


def _train(spec: WorldModelSpec, steps: int = 300, seed: int = 0) -> LatentWorldModel:
    torch.manual_seed(seed)
    model = LatentWorldModel(spec)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    h_t, h_f, a, s, ds, _, _ = _world(512, seed=1)
    g = torch.Generator().manual_seed(2)
    for _ in range(steps):
        i = torch.randint(len(h_t), (64,), generator=g)
        out = model(h_t[i], h_f[i], s[i], ds[i], generator=g)
        opt.zero_grad()
        out.losses["total"].backward()
        opt.step()
    return model.eval()


def _report(model: LatentWorldModel) -> dict:
    h_t, h_f, a, s, ds, eps, frs = _world(200, seed=7)
    tr = _world(400, seed=8)
    with torch.no_grad():
        post = model.teacher(h_t, h_f)
        mu_tr = model.teacher(tr[0], tr[1]).mu
    probe = probe_r2(mu_tr, tr[2][:, None, :], post.mu, a[:, None, :],
                     groups={"translation": (0, 1, 2)})
    return stage1_report(mu=post.mu, logvar=post.logvar, h_t=h_t, h_future=h_f, decode=model.decoder,
                         partner=shuffled_partner(eps, frs, min_gap=4), probe=probe, state=None, step=1,
                         episodes=eps, partner_same_episode=shuffled_partner(eps, frs, 4, same_episode=True),
                         frames=frs)


@pytest.fixture(scope="module")
def live_report():
    return _report(_train(_spec()))


def test_defaults_learn_a_latent_that_carries_the_hidden_action(live_report):
    r = live_report
    assert r["active_dims"] >= 3, stage1_line(r)
    assert r["ratios"]["true_over_shuffled"] < 0.6, stage1_line(r)
    assert r["ratios"]["true_over_copy"] < 0.6, stage1_line(r)
    assert r["probe_r2"]["translation"] > 0.8, stage1_line(r)
    assert r["ratios"]["true_over_shuffled_same_episode"] < 0.6, stage1_line(r)
    assert r["same_episode_frames_apart"] >= 4
    assert collapse_reasons(r) == []  # the default verdict


def test_a_prior_that_wins_collapses_the_latent_and_the_report_says_so():
    r = _report(_train(_spec(beta_kl=10.0, kl_free_bits=0.0)))
    assert r["active_dims"] <= 1, stage1_line(r)
    assert r["ratios"]["true_over_shuffled"] > 0.95, stage1_line(r)
    assert r["probe_r2"]["translation"] < 0.2, stage1_line(r)
    reasons = collapse_reasons(r, min_active_dims=2, max_true_over_shuffled=0.95)
    assert len(reasons) == 4 and "latent dims are active" in reasons[0] and "shuffled z" in reasons[1]
    assert "same episode" in reasons[2] and "probe" in reasons[3]


def test_kl_alone_is_fooled_by_a_shared_shift_but_active_units_are_not():
    # every sample's posterior moves to the same place: many nats, nothing carried
    n, d = 100, 8
    mu = torch.full((n, d), 2.0) + 1e-3 * torch.randn(n, d, generator=torch.Generator().manual_seed(0))
    logvar = torch.full((n, d), -2.0)
    h = torch.randn(n, TOKENS, FEAT)
    r = stage1_report(mu=mu, logvar=logvar, h_t=h, h_future=h + 0.1, decode=lambda h_t, z: h_t,
                      partner=shuffled_partner([i // 10 for i in range(n)], list(range(n)), 4), probe=None,
                      state=None, step=0, episodes=[0])
    assert r["kl_total"] > 10
    assert r["active_dims"] == 0 and all(v < ACTIVE_THRESHOLD for v in r["mu_variance_per_dim"])
    assert r["ratios"]["true_over_shuffled"] == pytest.approx(1.0)


def test_shuffled_partner_comes_from_another_episode_or_a_distant_frame():
    eps = [0] * 5 + [1] * 5 + [2] * 5
    p = shuffled_partner(eps, list(range(15)), min_gap=3, seed=4)
    assert all(eps[int(j)] != eps[i] for i, j in enumerate(p))
    one = shuffled_partner([0] * 12, list(range(12)), min_gap=5, seed=4)
    assert all(abs(int(j) - i) >= 5 for i, j in enumerate(one))
    with pytest.raises(HealthError, match="at least 2"):
        shuffled_partner([0], [0], 1)


def test_r2_and_probe():
    y = torch.randn(50, 3)
    assert r2_score(y, y) == pytest.approx(1.0)
    assert r2_score(torch.zeros_like(y) + y.mean(0), y) == pytest.approx(0.0, abs=1e-12)
    assert math.isnan(r2_score(torch.zeros(4, 1), torch.ones(4, 1)))
    with pytest.raises(HealthError, match="chunks"):
        probe_r2(torch.randn(20, 2), torch.randn(20, 3), torch.randn(5, 2), torch.randn(5, 3))
    with pytest.raises(HealthError, match="too few"):
        probe_r2(torch.randn(3, 4), torch.randn(3, 1, 3), torch.randn(5, 4), torch.randn(5, 1, 3))


# --------------------------------------------------------------------------- an episode-identity code


LAYOUT = 4  # dimensions of the per-episode layout


def _layout_world(episodes: int, seed: int, frames: int = 12):
    """The future depends on the episode's layout (constant within it) and on a per-frame action."""
    g = torch.Generator().manual_seed(seed)
    proj = torch.randn(ACT, TOKENS, FEAT, generator=torch.Generator().manual_seed(123)) * 0.5
    proj_layout = torch.randn(LAYOUT, TOKENS, FEAT, generator=torch.Generator().manual_seed(124)) * 0.5
    n = episodes * frames
    ep = torch.arange(n) // frames
    layout = (torch.rand(episodes, LAYOUT, generator=g) * 2 - 1)[ep]
    a = torch.rand(n, ACT, generator=g) * 2 - 1
    h_t = torch.randn(n, TOKENS, FEAT, generator=g)
    h_f = h_t + torch.einsum("na,atf->ntf", a, proj) + torch.einsum("nl,ltf->ntf", layout, proj_layout)
    code = torch.cat([layout, torch.zeros(n, 8 - LAYOUT)], dim=1)  # z: which layout, nothing of a
    return h_t, h_f, a, code, ep.tolist(), (torch.arange(n) % frames).tolist()


@pytest.fixture(scope="module")
def identity_report():
    """The real world decoder trained on an episode-identity z: it learns what the layout
    predicts and uses z for it, on held-out episodes too (the code is the layout itself)."""
    torch.manual_seed(0)
    decoder = LatentWorldModel(_spec()).decoder
    opt = torch.optim.AdamW(decoder.parameters(), lr=3e-3)
    h_t, h_f, a, z, _, _ = _layout_world(48, seed=1)
    g = torch.Generator().manual_seed(2)
    for _ in range(300):
        i = torch.randint(len(h_t), (64,), generator=g)
        loss = (decoder(h_t[i], z[i]) - h_f[i]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    decoder.eval()
    h_t, h_f, a, z, eps, frs = _layout_world(16, seed=7)
    tr = _layout_world(32, seed=8)
    probe = probe_r2(tr[3], tr[2][:, None, :], z, a[:, None, :], groups={"translation": (0, 1, 2)})
    return stage1_report(mu=z, logvar=torch.full_like(z, -4.0), h_t=h_t, h_future=h_f, decode=decoder,
                         partner=shuffled_partner(eps, frs, 4), probe=probe, state=None, step=1, episodes=eps,
                         partner_same_episode=shuffled_partner(eps, frs, 4, same_episode=True), frames=frs)


def test_an_episode_identity_code_fails_the_verdict(identity_report):
    """A z constant within an episode and different across episodes: the decoder uses it (another
    episode's z is worse, which the old verdict took as proof), but a distant frame of the same
    episode has the same z, so the decisive ratio is 1, and z predicts none of the actions."""
    r = identity_report
    q = r["ratios"]
    assert r["active_dims"] >= 2, stage1_line(r)
    assert q["true_over_shuffled"] < 0.9, stage1_line(r)  # passes the old test (< 0.95) clearly
    assert q["true_over_shuffled_same_episode"] == pytest.approx(1.0), stage1_line(r)
    assert r["probe_r2"]["translation"] < 0.1, stage1_line(r)
    reasons = collapse_reasons(r)
    assert len(reasons) == 2, reasons
    assert "same episode" in reasons[0] and "which episode" in reasons[0] and "probe" in reasons[1]


def test_a_five_percent_improvement_does_not_pass():
    r = {"active_dims": 8, "latent_dim": 8, "active_threshold": ACTIVE_THRESHOLD,
         "ratios": {"true_over_shuffled": 0.95, "true_over_shuffled_same_episode": 0.95},
         "probe_r2": {"translation": 0.05}}
    assert len(collapse_reasons(r)) == 3
    r["ratios"] = {"true_over_shuffled": 0.36, "true_over_shuffled_same_episode": 0.4}
    r["probe_r2"] = {"translation": 0.76, "rotation": -0.03}  # the committed default run's probe
    assert collapse_reasons(r) == []
    del r["ratios"]["true_over_shuffled_same_episode"]  # a report without the comparison
    assert "same episode" in collapse_reasons(r)[0]


def test_same_episode_partners_are_distant_frames_of_the_same_episode():
    eps = [0] * 8 + [1] * 8
    frs = list(range(8)) * 2
    p = shuffled_partner(eps, frs, min_gap=5, seed=3, same_episode=True)
    for i, j in enumerate(p.tolist()):
        assert eps[j] == eps[i] and abs(frs[j] - frs[i]) >= 4  # the farthest where none is 5 away
    assert all(abs(frs[j] - frs[i]) >= 5 for i, j in enumerate(p.tolist()) if frs[i] <= 2 or frs[i] >= 5)
    # a sample alone in its episode has no partner (-1, left out of the comparison) ...
    assert shuffled_partner([0, 0, 1], [0, 5, 0], 1, same_episode=True).tolist() == [1, 0, -1]
    with pytest.raises(HealthError, match="every episode has 1"):  # ... and with none there is no comparison
        shuffled_partner([0, 1, 2], [0, 5, 0], 1, same_episode=True)
    mu = torch.tensor([[1.0], [-1.0], [3.0]])
    h = torch.zeros(3, TOKENS, FEAT)
    r = stage1_report(mu=mu, logvar=torch.zeros(3, 1), h_t=h, h_future=h + mu[:, :, None],
                      decode=lambda h_t, z: h_t + z[:, :, None],
                      partner=shuffled_partner([0, 0, 1], [0, 5, 0], 1), probe=None, state=None, step=0,
                      episodes=[0, 0, 1], partner_same_episode=torch.tensor([1, 0, -1]), frames=[0, 5, 0])
    assert r["same_episode_pairs"] == 2 and r["same_episode_frames_apart"] == 5.0
    assert r["future_error"]["shuffled_z_same_episode"] == pytest.approx(4.0)  # (1 - -1)², sample 2 left out
