import pytest
import torch

from wamcore.action import flow


@pytest.mark.parametrize("noise_at", ["t0", "t1"])
def test_interpolation_endpoints_and_target(noise_at):
    g = torch.Generator().manual_seed(0)
    noise, data = torch.randn(4, 5, 3, generator=g), torch.randn(4, 5, 3, generator=g)
    t_noise = torch.full((4,), 0.0 if noise_at == "t0" else 1.0)
    t_data = 1 - t_noise
    torch.testing.assert_close(flow.interpolate(noise, data, t_noise, noise_at), noise)
    torch.testing.assert_close(flow.interpolate(noise, data, t_data, noise_at), data)
    # the target is the time derivative of the path (finite difference)
    t = torch.rand(4, generator=g)
    dt = 1e-3
    fd = (flow.interpolate(noise, data, t + dt, noise_at) - flow.interpolate(noise, data, t, noise_at)) / dt
    torch.testing.assert_close(fd, flow.target_velocity(noise, data, noise_at), atol=1e-3, rtol=1e-3)


def test_paper_convention_formula():
    noise, data, t = torch.tensor([[2.0]]), torch.tensor([[10.0]]), torch.tensor([0.25])
    assert flow.interpolate(noise, data, t, "t0").item() == pytest.approx(0.75 * 2 + 0.25 * 10)
    assert flow.target_velocity(noise, data, "t0").item() == 8.0
    assert flow.interpolate(noise, data, t, "t1").item() == pytest.approx(0.75 * 10 + 0.25 * 2)
    assert flow.target_velocity(noise, data, "t1").item() == -8.0


@pytest.mark.parametrize("noise_at", ["t0", "t1"])
@pytest.mark.parametrize("steps", [1, 3, 10])
def test_euler_with_exact_field_reaches_target(noise_at, steps):
    g = torch.Generator().manual_seed(1)
    data = torch.randn(2, 6, 7, generator=g)
    noise = torch.randn(2, 6, 7, generator=g)
    grid = flow.time_grid(steps, noise_at)
    assert grid[0].item() == (0.0 if noise_at == "t0" else 1.0) and grid[-1].item() == 1 - grid[0].item()

    # the marginal field of a straight path to a fixed target, a function of (x, t) only
    def exact(x, t, k):
        remaining = (1 - t) if noise_at == "t0" else t  # distance to the data end
        direction = 1.0 if noise_at == "t0" else -1.0
        return direction * (data - x) / remaining.view(-1, 1, 1)

    out = flow.euler_integrate(exact, noise, grid)
    torch.testing.assert_close(out, data, atol=1e-5, rtol=1e-5)
    # the same field under the other convention's grid does not get there
    other = flow.time_grid(steps, "t1" if noise_at == "t0" else "t0")
    const = flow.target_velocity(noise, data, noise_at)
    wrong = flow.euler_integrate(lambda x, t, k: const, noise, other)
    assert (wrong - data).abs().max() > 0.5


@pytest.mark.parametrize("noise_at", ["t0", "t1"])
def test_time_sampling(noise_at):
    g = torch.Generator().manual_seed(0)
    u = flow.sample_time(20000, noise_at, "uniform", generator=g)
    assert u.min() >= 0 and u.max() <= 1 and abs(u.mean().item() - 0.5) < 0.01
    b = flow.sample_time(20000, noise_at, "beta", 1.5, 1.0, generator=g)
    sigma = b if noise_at == "t1" else 1 - b  # noise level
    # Beta(1.5, 1): mean 0.6, var 1.5 / (6.25 * 3.5) -> favours the noise end
    assert abs(sigma.mean().item() - 0.6) < 0.01 and abs(sigma.var().item() - 1.5 / 21.875) < 0.003
    small = flow.sample_time(20000, "t1", "beta", 0.5, 0.5, generator=g)  # shape < 1 path
    assert abs(small.mean().item() - 0.5) < 0.01 and abs(small.var().item() - 0.125) < 0.005
    a = flow.sample_time(5, noise_at, "beta", generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, flow.sample_time(5, noise_at, "beta", generator=torch.Generator().manual_seed(3)))


def test_bad_convention():
    with pytest.raises(ValueError, match="noise_at"):
        flow.time_grid(10, "t2")
    with pytest.raises(ValueError, match="steps"):
        flow.time_grid(0, "t0")
