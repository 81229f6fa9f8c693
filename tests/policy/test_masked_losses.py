"""L_subgoal and L_distill are means over the samples whose future frame exists."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from wamcore.adapter import CanonicalBatch
from wamcore.policy.model import Stage2Batch, WorldActionPolicy
from wamcore.policy.presets import tiny_policy_config

B = 4
TASKS = ["pick up the black bowl", "open the top drawer", "put the mug on the plate", "turn on the stove"]


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return WorldActionPolicy(tiny_policy_config("qwen3vl")).eval()  # the fastest tiny backbone on CPU


def _batch(policy, valid: list[bool], seed: int = 0) -> Stage2Batch:
    gen = torch.Generator().manual_seed(seed)
    img = lambda: torch.randint(0, 256, (B, 32, 32, 3), generator=gen, dtype=torch.uint8)  # noqa: E731
    e = policy.config.expert
    return Stage2Batch(obs=CanonicalBatch(TASKS, {"main": img(), "wrist": img()}),
                       state=torch.randn(B, e.state_dim, generator=gen),
                       actions=torch.randn(B, e.horizon, e.action_dim, generator=gen),
                       action_mask=torch.ones(B, e.horizon, dtype=torch.bool), future_image=img(),
                       future_valid=torch.tensor(valid))


def _rows(batch: Stage2Batch, keep: list[int]) -> Stage2Batch:
    return Stage2Batch(obs=CanonicalBatch([batch.obs.instructions[i] for i in keep],
                                          {v: x[keep] for v, x in batch.obs.images.items()}),
                       state=batch.state[keep], actions=batch.actions[keep], action_mask=batch.action_mask[keep],
                       future_image=batch.future_image[keep], future_valid=batch.future_valid[keep])


def _losses(policy, batch):
    n = policy.config.loss.num_noise_samples
    e = policy.config.expert
    b = len(batch.obs.instructions)
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        return policy.stage2_losses(batch, noise=torch.randn(b * n, e.horizon, e.action_dim, generator=gen),
                                    time=torch.rand(b * n, generator=gen))


def test_no_valid_future_gives_zero_subgoal_and_distill(policy):
    out = _losses(policy, _batch(policy, [False] * B))
    assert float(out["subgoal"]) == 0.0 and float(out["distill"]) == 0.0
    assert all(torch.isfinite(v) for v in out.values())
    assert torch.allclose(out["loss"], out["flow"])


@settings(max_examples=6, deadline=None)
@given(valid=st.lists(st.booleans(), min_size=B, max_size=B).filter(any), seed=st.integers(0, 100))
def test_losses_are_means_over_the_valid_samples(policy, valid, seed):
    batch = _batch(policy, valid, seed)
    full = _losses(policy, batch)
    keep = [i for i, v in enumerate(valid) if v]
    only_valid = _losses(policy, _rows(batch, keep))  # the invalid samples add nothing, and do not dilute
    for k in ("subgoal", "distill"):
        torch.testing.assert_close(full[k], only_valid[k], rtol=1e-4, atol=1e-6)
    assert float(full["distill"]) > 0 and float(full["subgoal"]) > 0


def test_valid_count_is_the_divisor(policy):
    # the trainer passes the global count / world size: the masked sum divided by it
    batch = _batch(policy, [True, False, True, True])
    local = _losses(policy, batch)
    n = policy.config.loss.num_noise_samples
    e = policy.config.expert
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        given_count = policy.stage2_losses(batch, noise=torch.randn(B * n, e.horizon, e.action_dim, generator=gen),
                                           time=torch.rand(B * n, generator=gen), valid_count=1.5)
    for k in ("subgoal", "distill"):
        torch.testing.assert_close(given_count[k], local[k] * 3 / 1.5)


def test_loss_action_weights_reach_the_flow_loss(policy):
    """The config's loss.action_weights weigh L_flow: weighting one dimension alone gives that
    dimension's share, and the shares of all dimensions add up to the unweighted loss."""
    batch = _batch(policy, [True] * B)
    plain = _losses(policy, batch)["flow"]
    d = policy.config.action.action_dim
    parts = []
    for k in range(d):
        one = WorldActionPolicy(policy.config.model_copy(update={"loss": policy.config.loss.model_copy(
            update={"action_weights": tuple(1.0 if i == k else 0.0 for i in range(d))})}))
        one.load_state_dict(policy.state_dict())
        parts.append(_losses(one.eval(), batch)["flow"] / d)
    torch.testing.assert_close(sum(parts), plain, rtol=1e-5, atol=1e-6)
    assert min(parts) < 0.9 * max(parts)
