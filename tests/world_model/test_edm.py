"""EDM preconditioning, Karras schedule and the few-step sampler (context restoration, seeding)."""

import math

import pytest
import torch

from i2d_world_model.config import EDMConfig, VideoUNetConfig
from i2d_world_model.edm import Denoiser, karras_sigmas, preconditioning, sample, sample_training_sigma
from i2d_world_model.video_unet import VideoUNet


def test_preconditioning_by_hand():
    c_skip, c_out, c_in, c_noise = preconditioning(torch.tensor([0.5, 0.0]), 0.5)
    torch.testing.assert_close(c_skip, torch.tensor([0.5, 1.0]))
    torch.testing.assert_close(c_out, torch.tensor([0.25 / math.sqrt(0.5), 0.0]))
    torch.testing.assert_close(c_in, torch.tensor([1 / math.sqrt(0.5), 2.0]))
    torch.testing.assert_close(c_noise, torch.tensor([math.log(0.5) / 4, 0.0]))  # finite on the context


def test_karras_schedule_by_hand():
    cfg = EDMConfig(sigma_min=0.002, sigma_max=5.0, rho=7.0)
    s = karras_sigmas(3, cfg)
    mid = ((5.0 ** (1 / 7) + 0.002 ** (1 / 7)) / 2) ** 7
    torch.testing.assert_close(s, torch.tensor([5.0, mid, 0.002, 0.0]))
    assert karras_sigmas(1, cfg).tolist() == [5.0, 0.0]


def test_training_sigma_is_lognormal():
    cfg = EDMConfig(P_mean=-0.4, P_std=1.2)
    ln = sample_training_sigma(20000, cfg, generator=torch.Generator().manual_seed(0)).log()
    assert ln.mean().item() == pytest.approx(-0.4, abs=0.03)
    assert ln.std().item() == pytest.approx(1.2, abs=0.03)


def _tiny_denoiser(randomize, n_ctx=3, hz=2):
    cfg = VideoUNetConfig(channels=(8, 16), cond_dim=16, norm_groups=4, temporal_heads=2)
    net = randomize(VideoUNet(cfg, n_frames=n_ctx + hz, horizon=hz, traj_dim=6))
    return Denoiser(net, EDMConfig())


def test_denoiser_returns_context_frames_bit_identical(randomize):
    d = _tiny_denoiser(randomize)
    torch.manual_seed(0)
    x = torch.rand(2, 5, 3, 8, 8) * 2 - 1
    sigma = torch.tensor([[0, 0, 0, 1.0, 1.0], [0, 0, 0, 0.1, 0.1]])
    out = d(x, sigma, x[:, 2], torch.randn(2, 2, 6))
    assert out.shape == x.shape
    assert torch.equal(out[:, :3], x[:, :3])
    assert not torch.allclose(out[:, 3:], x[:, 3:])


class RecordingDenoiser:
    """D(x; sigma) = target for every frame, recording each call's clip and sigma."""

    def __init__(self, target):
        self.target = target
        self.calls = []

    def __call__(self, clip, sigma):
        self.calls.append((clip.clone(), sigma.clone()))
        return self.target.expand_as(clip).clone()


@pytest.mark.parametrize('sampler, n_steps, n_calls', [('euler', 3, 3), ('euler', 1, 1), ('heun', 3, 5)])
def test_sampler_restores_context_before_every_call_and_integrates(sampler, n_steps, n_calls):
    cfg = EDMConfig()
    ctx = torch.rand(2, 3, 3, 4, 4) * 2 - 1
    target = torch.full((1, 1, 3, 4, 4), 0.25)
    den = RecordingDenoiser(target)
    out = sample(den, ctx, horizon=2, cfg=cfg, generator=torch.Generator().manual_seed(0), n_steps=n_steps,
                 sampler=sampler)
    assert out.shape == (2, 5, 3, 4, 4)
    assert torch.equal(out[:, :3], ctx)  # context exact
    assert len(den.calls) == n_calls
    sig = karras_sigmas(n_steps, cfg)
    for clip, s in den.calls:
        assert torch.equal(clip[:, :3], ctx)  # restored before every network call
        assert torch.equal(s[:, :3], torch.zeros(2, 3))  # context at noise level 0
        assert (s[:, 3:] == s[0, 3]).all() and s[0, 3] in sig
    # the first call sees sigma_max-scaled noise; with D = const the ODE lands exactly on it
    assert den.calls[0][0][:, 3:].std().item() == pytest.approx(cfg.sigma_max, rel=0.4)
    torch.testing.assert_close(out[:, 3:], target.expand(2, 2, 3, 4, 4), atol=1e-5, rtol=0)


def test_sampler_is_seeded_and_batched(randomize):
    d = _tiny_denoiser(randomize)
    ctx = torch.rand(3, 3, 3, 8, 8) * 2 - 1
    emb = torch.randn(3, 2, 6)

    def fn(c, s):
        return d(c, s, ctx[:, -1], emb)
    a = sample(fn, ctx, 2, EDMConfig(), torch.Generator().manual_seed(1))
    b = sample(fn, ctx, 2, EDMConfig(), torch.Generator().manual_seed(1))
    c = sample(fn, ctx, 2, EDMConfig(), torch.Generator().manual_seed(2))
    assert torch.equal(a, b)
    assert not torch.allclose(a[:, 3:], c[:, 3:])
    assert torch.equal(c[:, :3], ctx)
