import math

import numpy as np
import pytest
import torch

from i2d_policy.ddim import DDIMSampler, DiffusionConfig, alphas_cumprod, trace_eps_net
from i2d_policy.unet1d import UNet1D

from .conftest import tiny_unet_config

H, NB = 9, 11


def make(n_steps=5, **kw):
    return DDIMSampler(DiffusionConfig(n_steps=n_steps, n_train_timesteps=100, **kw))


def test_schedule_and_timesteps():
    ab = alphas_cumprod(DiffusionConfig())
    assert ab.shape == (1000,) and torch.all(ab[1:] < ab[:-1]) and 0 < ab[-1] < ab[0] < 1
    s = DDIMSampler(DiffusionConfig(n_steps=50))
    assert s.timesteps.tolist() == list(range(980, -1, -20))
    assert DiffusionConfig().n_steps == 50 and DiffusionConfig().min_std == 0.1


def test_eta0_deterministic_and_seeds():
    net, s = UNet1D(tiny_unet_config()), make()
    cond = torch.randn(4, 32)
    a = s.sample(net, cond, seed=7, eta=0.0).x0
    b = s.sample(net, cond, seed=7, eta=0.0).x0
    assert torch.equal(a, b) and a.shape == (4, H, NB)
    assert not torch.allclose(a, s.sample(net, cond, seed=8, eta=0.0).x0)  # another initial noise
    # eta = 0 adds no noise: only the initial noise matters
    x_init = torch.randn(4, H, NB)
    c = s.sample(net, cond, seed=1, eta=0.0, x_init=x_init).x0
    d = s.sample(net, cond, seed=2, eta=0.0, x_init=x_init).x0
    assert torch.equal(c, d)


def test_eta_positive_seeds():
    net, s = UNet1D(tiny_unet_config()), make()
    cond = torch.randn(4, 32)
    x_init = torch.randn(4, H, NB)
    a = s.sample(net, cond, seed=1, eta=1.0, x_init=x_init).x0
    b = s.sample(net, cond, seed=2, eta=1.0, x_init=x_init).x0
    c = s.sample(net, cond, seed=1, eta=1.0, x_init=x_init).x0
    assert not torch.allclose(a, b) and torch.equal(a, c)
    g = torch.Generator().manual_seed(1)
    assert torch.equal(s.sample(net, cond, generator=g, eta=1.0, x_init=x_init).x0, a)
    assert a.abs().max() <= 1.0  # final clip


def test_noise_scale_zero_follows_each_steps_mode():
    """noise_scale=0 with eta=1: no seed matters, the chain starts at x = 0 and every entry is the
    previous step's Gaussian mean (the greedy policy of the chain PPO trains)."""
    net, s = UNet1D(tiny_unet_config()), make()
    cond = torch.randn(3, 32)
    a = s.sample(net, cond, seed=1, eta=1.0, noise_scale=0.0, return_chain=True)
    b = s.sample(net, cond, seed=2, eta=1.0, noise_scale=0.0)
    assert torch.allclose(a.x0, b.x0, atol=1e-5) and torch.equal(a.chain[:, 0], torch.zeros(3, H, NB))
    assert torch.equal(a.x0, s.sample(net, cond, seed=2, eta=1.0, noise_scale=0.0, return_chain=True).x0)
    assert torch.equal(a.chain[:, 1:-1], a.means[:, :-1])   # the last entry is clipped
    zero_start = s.sample(net, cond, seed=3, eta=0.0, x_init=torch.zeros(3, H, NB)).x0
    assert not torch.allclose(a.x0, zero_start)   # eta=0 DDIM is a different chain
    half = s.sample(net, cond, seed=1, eta=1.0, noise_scale=0.5, return_chain=True)
    full = s.sample(net, cond, seed=1, eta=1.0, return_chain=True)
    assert torch.allclose(half.chain[:, 0], 0.5 * full.chain[:, 0])


def test_chain_outputs_and_consistency_with_log_prob():
    net, s = UNet1D(tiny_unet_config()), make(n_steps=6)
    cond = torch.randn(3, 32)
    out = s.sample(net, cond, seed=0, eta=1.0, return_chain=True)
    assert out.chain.shape == (3, 7, H, NB) and out.means.shape == (3, 6, H, NB)
    assert out.stds.shape == (6,) and out.log_probs.shape == (3, 6)
    assert torch.equal(out.chain[:, -1], out.x0)
    assert torch.all(out.stds >= 0.1 - 1e-7)
    # the fast loop's numbers equal the batched, differentiable likelihood over mixed steps
    n = 3 * 6
    steps = torch.arange(6).repeat(3)
    bi = torch.arange(3).repeat_interleave(6)
    lp = s.log_prob(net, out.chain[bi, steps], out.chain[bi, steps + 1], steps, cond[bi])
    assert lp.shape == (n,) and lp.requires_grad
    assert torch.allclose(lp, out.log_probs.reshape(n), atol=1e-5)
    mean, std = s.step_distribution(net, out.chain[bi, steps], steps, cond[bi])
    assert torch.allclose(mean, out.means[bi, steps], atol=1e-5)
    chain, lps = out.last(2)
    assert chain.shape == (3, 3, H, NB) and torch.equal(lps, out.log_probs[:, -2:])


class ConstantEps(torch.nn.Module):
    """A 'network' predicting a fixed eps everywhere."""

    def __init__(self, value):
        super().__init__()
        self.value = value

    def forward(self, x, t, cond):
        return torch.full_like(x, self.value)


def cosine_alphas_bar(n):
    s = 0.008
    f = np.cos((np.arange(n + 1) / n + s) / (1 + s) * np.pi / 2) ** 2
    betas = np.minimum(1 - f[1:] / f[:-1], 0.999)
    return np.cumprod(1 - betas)


@pytest.mark.parametrize('eta', [0.0, 1.0])
def test_log_prob_matches_a_hand_computed_gaussian(eta):
    s = make(n_steps=4)  # training timesteps 75, 50, 25, 0
    step = 1  # t = 50, previous-to-be t = 25
    ab_all = cosine_alphas_bar(100)
    ab, ab_prev = ab_all[50], ab_all[25]
    eps_value = 0.3  # a tiny (1, 3, 2) action below
    x = torch.tensor([[[0.2, -0.5], [1.5, 0.0], [-2.0, 0.7]]])
    x_next = torch.tensor([[[0.1, -0.4], [0.9, 0.2], [-0.6, 0.5]]])
    # by hand
    xn = x.double().numpy()[0]
    x0 = np.clip((xn - np.sqrt(1 - ab) * eps_value) / np.sqrt(ab), -1, 1)
    eps = (xn - np.sqrt(ab) * x0) / np.sqrt(1 - ab)
    sigma = eta * math.sqrt((1 - ab_prev) / (1 - ab) * (1 - ab / ab_prev))
    mean = np.sqrt(ab_prev) * x0 + np.sqrt(1 - ab_prev - sigma ** 2) * eps
    std = max(sigma, 0.1)
    lp = -0.5 * ((x_next.double().numpy()[0] - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    expected = np.clip(lp, -5, 2).mean()

    model = ConstantEps(eps_value)
    got_mean, got_std = s.step_distribution(model, x, step, torch.zeros(1, 32), eta=eta)
    assert np.allclose(got_mean.numpy()[0], mean, atol=1e-5)
    assert float(got_std) == pytest.approx(std, rel=1e-5)
    got = s.log_prob(model, x, x_next, step, torch.zeros(1, 32), eta=eta)
    assert got.shape == (1,) and float(got) == pytest.approx(expected, abs=1e-5)
    # far away: every dimension clamps at logprob_min
    far = s.log_prob(model, x, x_next + 100.0, step, torch.zeros(1, 32), eta=eta)
    assert float(far) == pytest.approx(-5.0)


def test_log_prob_over_the_executed_waypoints_only():
    """logprob_waypoints = w: the log-probability is the mean over the first w waypoints' dimensions;
    what the plan holds after them does not change it."""
    model = ConstantEps(0.3)
    g = torch.Generator().manual_seed(0)
    x, x_next = torch.randn(2, H, NB, generator=g), torch.randn(2, H, NB, generator=g)
    every, first3 = make(n_steps=4), make(n_steps=4, logprob_waypoints=3)
    cond = torch.zeros(2, 32)
    mean, std = every.step_distribution(model, x, 1, cond, eta=1.0)
    lp = (-0.5 * ((x_next - mean) / std) ** 2 - std.log() - 0.5 * math.log(2 * math.pi)).clamp(-5, 2)
    assert torch.allclose(first3.log_prob(model, x, x_next, 1, cond, eta=1.0), lp[:, :3].flatten(1).mean(1), atol=1e-5)
    assert torch.allclose(every.log_prob(model, x, x_next, 1, cond, eta=1.0), lp.flatten(1).mean(1), atol=1e-5)
    later = x_next.clone()
    later[:, 3:] += 5.0
    assert torch.equal(first3.log_prob(model, x, later, 1, cond, eta=1.0),
                       first3.log_prob(model, x, x_next, 1, cond, eta=1.0))
    with pytest.raises(ValueError, match='logprob_waypoints'):
        make(logprob_waypoints=-1)


def test_std_floor_and_step_validation():
    s = make(n_steps=5)
    model = ConstantEps(0.0)
    x = torch.zeros(2, H, NB)
    for eta in (0.0, 0.5, 1.0):
        for step in range(5):
            _, std = s.step_distribution(model, x, step, torch.zeros(2, 32), eta=eta)
            assert torch.all(std >= 0.1 - 1e-7)
    _, std0 = s.step_distribution(model, x, 2, torch.zeros(2, 32), eta=0.0)
    assert torch.allclose(std0, torch.full_like(std0, 0.1))
    with pytest.raises(ValueError):
        s.step_distribution(model, x, 5, torch.zeros(2, 32))
    with pytest.raises(ValueError):
        DiffusionConfig(min_std=0.0)


def test_noise_is_clipped():
    # a huge eta-free std via min_std lets us see the clipped noise directly: eps = 0, x0 = 0
    s = make(n_steps=1, min_std=1.0, final_clip=0.0, x0_clip=1.0)
    out = s.sample(ConstantEps(0.0), torch.zeros(2000, 32), seed=0, eta=1.0,
                   x_init=torch.zeros(2000, 1, 1), return_chain=True)
    # mean = sqrt(ab_prev)*0 + dir*eps(=0) = 0, so x = std * clip(z) with std = 1
    assert out.x0.abs().max() <= 3.0 + 1e-6 and out.x0.abs().max() > 2.5


def test_traced_network_matches_eager():
    net, s = UNet1D(tiny_unet_config()).eval(), make()
    cond = torch.randn(2, 32)
    traced = trace_eps_net(net, batch_size=2)
    a = s.sample(net, cond, seed=3, eta=1.0).x0
    b = s.sample(traced, cond, seed=3, eta=1.0).x0
    assert torch.allclose(a, b, atol=1e-5)
    # other batch sizes work too
    assert s.sample(traced, torch.randn(5, 32), seed=3, eta=0.0).x0.shape == (5, H, NB)
