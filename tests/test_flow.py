"""Rectified flow: interpolation, velocity target, masked loss, Euler sampler and overlap inpainting."""

import torch

from lerobot_ctvam.sampling.flow import (
    Overlap,
    euler_sample,
    interpolate,
    masked_mse,
    sample_flow_time,
    uniform_noise,
    velocity_target,
)


def test_interpolation_endpoints_and_velocity_target():
    g = torch.Generator().manual_seed(0)
    actions, noise = torch.randn(4, 8, 3, generator=g), uniform_noise((4, 8, 3), generator=g)
    assert noise.min() >= -1 and noise.max() <= 1
    torch.testing.assert_close(interpolate(noise, actions, torch.zeros(4)), noise)
    torch.testing.assert_close(interpolate(noise, actions, torch.ones(4)), actions)
    tau = torch.tensor([0.1, 0.3, 0.6, 0.9])
    # dA_tau/dtau is the constant target velocity A - eps
    slope = (interpolate(noise, actions, tau + 1e-3) - interpolate(noise, actions, tau)) / 1e-3
    torch.testing.assert_close(slope, velocity_target(noise, actions), rtol=1e-3, atol=1e-3)
    per_sample = interpolate(noise, actions, tau)[1]
    torch.testing.assert_close(per_sample, 0.7 * noise[1] + 0.3 * actions[1])


def test_flow_time_is_beta_2_2_then_clipped():
    torch.manual_seed(0)  # the bound below holds for most draws, not all: one fixed draw
    tau = sample_flow_time(20000, 0.0, 1.0).sort().values
    cdf = 3 * tau**2 - 2 * tau**3  # Beta(2, 2)
    empirical = torch.arange(1, len(tau) + 1) / len(tau)
    assert (empirical - cdf).abs().max() < 0.015  # Kolmogorov-Smirnov; Uniform(0.1, 0.9) is 0.034 off
    clipped = sample_flow_time(20000, 0.1, 0.9)
    assert clipped.min() == 0.1 and clipped.max() == 0.9  # clipped, not redrawn: the tails pile up at the ends


def test_flow_time_follows_the_configured_beta():
    torch.manual_seed(0)
    tau = sample_flow_time(20000, 0.0, 1.0, beta=(1.0, 1.5)).sort().values
    cdf = 1 - (1 - tau) ** 1.5  # Beta(1, 1.5): denser near the noise end
    empirical = torch.arange(1, len(tau) + 1) / len(tau)
    assert (empirical - cdf).abs().max() < 0.015  # Beta(2, 2) is 0.12 off


def test_masked_loss_ignores_padded_steps_and_dims():
    g = torch.Generator().manual_seed(0)
    pred, target = torch.randn(2, 8, 4, generator=g), torch.randn(2, 8, 4, generator=g)
    mask = torch.ones(2, 8, 4, dtype=torch.bool)
    mask[0, 5:] = False  # padded steps
    mask[:, :, 3] = False  # a padded action dimension
    loss = masked_mse(pred, target, mask)
    torch.testing.assert_close(loss, ((pred - target) ** 2)[mask].mean())
    corrupted = pred.clone()
    corrupted[~mask] = 1e6
    torch.testing.assert_close(masked_mse(corrupted, target, mask), loss)
    per_sample = masked_mse(pred, target, mask, reduction="none")
    torch.testing.assert_close(per_sample[1], ((pred[1] - target[1]) ** 2)[mask[1]].mean())


def test_euler_on_straight_path_reaches_data():
    """With the exact rectified-flow velocity of a straight path, Euler lands on the data."""
    g = torch.Generator().manual_seed(0)
    data, noise = torch.randn(3, 8, 2, generator=g), uniform_noise((3, 8, 2), generator=g)
    out = euler_sample(lambda a, tau: velocity_target(noise, data), noise, num_steps=8)
    torch.testing.assert_close(out, data)


def test_euler_evaluates_the_field_at_the_left_end_of_each_step():
    """v = tau: forward Euler on the grid tau_i = i / N gives sum_i (i / N) / N = (N - 1) / (2 N),
    where the exact integral is 1/2 and a grid shifted by one step would give (N + 1) / (2 N)."""
    noise = torch.zeros(1, 8, 1)
    for n in (1, 4, 8):
        out = euler_sample(lambda a, tau: tau.view(-1, 1, 1).expand_as(a), noise, num_steps=n)
        torch.testing.assert_close(out, torch.full_like(noise, (n - 1) / (2 * n)))


def _recording_velocity(states):
    g = torch.Generator().manual_seed(1)

    def velocity(a, tau):
        states.append((tau[0].item(), a.clone()))
        return torch.randn(a.shape, generator=g)  # an arbitrary field: the overlap must not care

    return velocity


def test_fci_overlap_follows_flow_path_and_equals_target_at_tau_one():
    g = torch.Generator().manual_seed(0)
    noise = uniform_noise((2, 8, 3), generator=g)
    overlap = Overlap(actions=torch.randn(2, 4, 3, generator=g), noise=uniform_noise((2, 4, 3), generator=g))
    states = []
    out = euler_sample(_recording_velocity(states), noise, num_steps=8, overlap=overlap)
    assert torch.equal(out[:, :4], overlap.actions)  # exact, not approximately
    assert [round(t, 6) for t, _ in states] == [i / 8 for i in range(8)]
    for tau, a in states:  # the decoder always sees the overlap on the training interpolation path
        torch.testing.assert_close(a[:, :4], (1 - tau) * overlap.noise + tau * overlap.actions)
    assert not torch.allclose(out[:, 4:], noise[:, 4:])  # the free part was integrated


def test_free_part_keeps_the_integrated_value():
    g = torch.Generator().manual_seed(0)
    noise = uniform_noise((1, 8, 2), generator=g)
    overlap = Overlap(actions=torch.zeros(1, 3, 2), noise=torch.zeros(1, 3, 2))
    velocity = lambda a, tau: torch.ones_like(a)  # noqa: E731
    out = euler_sample(velocity, noise, num_steps=4, overlap=overlap)
    torch.testing.assert_close(out[:, 3:], noise[:, 3:] + 1.0)


def test_hard_inpainting_clamps_overlap_at_every_step():
    g = torch.Generator().manual_seed(0)
    noise = uniform_noise((2, 8, 3), generator=g)
    overlap = Overlap(actions=torch.randn(2, 4, 3, generator=g), noise=uniform_noise((2, 4, 3), generator=g), mode="hard")
    states = []
    out = euler_sample(_recording_velocity(states), noise, num_steps=8, overlap=overlap)
    for _, a in states:
        assert torch.equal(a[:, :4], overlap.actions)
    assert torch.equal(out[:, :4], overlap.actions)
