"""fast_path 'native' (i2d_policy.native_sampler): the C kernel against the torch modules it replaces.

Tolerances: the kernel sums in another order and uses its own e^x in Mish, a float-rounding
difference (measured ~1e-6 on one U-Net call, ~1e-5 after 50 DDIM steps); 1e-4 leaves a margin
that no float32 kernel difference comes near, and a wrong op (a missing FiLM, a swapped skip, a
wrong clip) misses it by orders of magnitude.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from i2d_policy import native_sampler
from i2d_policy.ddim import DDIMSampler, DiffusionConfig
from i2d_policy.dpa import DiffusionPolicyActor
from i2d_policy.dpa_policy_node import DPAPlanner, DPAPlannerConfig, plan_seed
from i2d_policy.native_sampler import NativeDDIM, NativeUNet, NativeUnavailable
from i2d_policy.unet1d import UNet1D, UNet1DConfig

from .conftest import tiny_dpa_config

ATOL = 1e-4

CONFIGS = {
    'default': UNet1DConfig(),
    'shipped_size': UNet1DConfig(dim=16, step_embed_dim=16),
    'three_levels': UNet1DConfig(dim_mults=(1, 2, 4)),
    'diffuser_counts': UNet1DConfig(blocks_per_level=2, mid_blocks=2),
    'kernel3_no_mid': UNet1DConfig(kernel_size=3, mid_blocks=0, n_groups=4),
}


def _unet(cfg: UNet1DConfig) -> UNet1D:
    torch.manual_seed(0)
    unet = UNet1D(cfg).eval()
    with torch.no_grad():  # GroupNorm affine parameters away from their (1, 0) init
        for m in unet.modules():
            if isinstance(m, nn.GroupNorm):
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.5, 0.5)
    return unet


@pytest.mark.parametrize('name', list(CONFIGS))
def test_one_unet_call_matches_forward_with_film(name):
    unet = _unet(CONFIGS[name])
    native = NativeUNet(unet)
    gen = torch.Generator().manual_seed(1)
    for t in (0, 480, 980):
        x = torch.randn(1, 9, 11, generator=gen) * 2
        cond = torch.randn(1, 32, generator=gen)
        with torch.no_grad():
            film = unet.film(torch.tensor([t]), cond)
            ref = unet.forward_with_film(x, film)
        got = native.eps(x, film)
        assert ref.abs().max() > 0.1
        assert torch.allclose(got, ref, atol=ATOL, rtol=0), float((got - ref).abs().max())


@pytest.mark.parametrize('name', ['default', 'shipped_size', 'three_levels'])
@pytest.mark.parametrize('eta', [0.0, 1.0])
def test_the_k_step_loop_matches_the_ddim_sampler(name, eta):
    unet = _unet(CONFIGS[name])
    sampler = DDIMSampler(DiffusionConfig(n_steps=50, eta=eta))
    native = NativeDDIM(unet, sampler, eta)
    for seed in range(3):
        cond = torch.randn(1, 32, generator=torch.Generator().manual_seed(100 + seed))
        with torch.no_grad():
            films = unet.film(sampler.timesteps, cond.repeat(50, 1))
        assert torch.allclose(native.films(cond), films, atol=1e-5, rtol=0)
        ref = sampler.sample(unet, cond, seed=seed, eta=eta, horizon=9, n_bins=11).x0
        gen = torch.Generator().manual_seed(seed)   # the sampler's draws: x, then the clipped noise
        x = torch.randn(1, 9, 11, generator=gen)
        noise = torch.randn(50, 1, 9, 11, generator=gen).clamp_(-3, 3) if eta > 0 else None
        got = native.sample(cond, x, noise)
        assert torch.allclose(got, ref, atol=ATOL, rtol=0), float((got - ref).abs().max())


def test_planner_native_plans_like_eager_on_the_shipped_checkpoint():
    ckpt = 'src/i2d_policy/models/dpa_default.pt'
    common = dict(checkpoint=ckpt, device='cpu', threads=1, encoder_threads=1, warmup=1)
    ref = DPAPlanner(DPAPlannerConfig(fast_path='eager', **common))
    nat = DPAPlanner(DPAPlannerConfig(fast_path='native', **common))
    assert nat.fast_path == 'native', nat.fallback_reason
    assert nat.eta == ref.eta == 1.0   # the shipped actor's recommendation: stochastic plans
    h, w = ref.image_size
    rng = np.random.default_rng(0)
    for t in range(12):
        frame = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        seed = plan_seed(0, 1, t)
        ref.push(frame)
        nat.push(frame)
        s_ref, s_nat = ref.state(), nat.state()
        assert torch.allclose(s_nat, s_ref, atol=1e-4, rtol=0)
        x_ref = ref.actor.sampler.sample(ref.actor.unet, s_ref, seed=seed, eta=ref.eta).x0
        x, noise = nat._draw(seed)
        x_nat = nat._native.sample(s_nat, x, noise)
        assert torch.allclose(x_nat, x_ref, atol=ATOL, rtol=0), float((x_nat - x_ref).abs().max())
        assert np.array_equal(nat.sample(s_nat, seed), ref.sample(s_ref, seed))


def test_falls_back_to_unrolled_without_a_compiler(monkeypatch, tmp_path):
    monkeypatch.setattr(native_sampler, '_LIB', None)
    monkeypatch.setattr(native_sampler, '_LIB_ERROR', None)
    monkeypatch.setenv('CC', str(tmp_path / 'no-such-cc'))
    monkeypatch.setenv('I2D_NATIVE_CACHE', str(tmp_path / 'cache'))
    torch.manual_seed(0)
    actor = DiffusionPolicyActor(tiny_dpa_config(n_steps=5)).eval()
    logged = []
    planner = DPAPlanner(DPAPlannerConfig(fast_path='native', warmup=1), actor=actor, log=logged.append)
    assert planner.fast_path == 'unrolled' and 'no C compiler' in planner.fallback_reason
    assert any("'native' unavailable" in m for m in logged)
    assert 'native unavailable' in planner.describe()
    unrolled = DPAPlanner(DPAPlannerConfig(fast_path='unrolled', warmup=1), actor=actor)
    f = np.random.default_rng(0).integers(0, 256, (32, 32, 3), dtype=np.uint8)
    assert np.array_equal(planner.plan(f, 3).bins, unrolled.plan(f, 3).bins)


def test_a_network_it_cannot_read_is_refused():
    unet = _unet(CONFIGS['default'])
    unet.final[1] = nn.Sequential(nn.Conv1d(32, 11, 1))
    with pytest.raises(NativeUnavailable, match='unsupported layer'):
        NativeUNet(unet)
    unet = _unet(CONFIGS['default'])
    unet.downs[0].blocks[0].block1.norm = nn.BatchNorm1d(32)
    with pytest.raises(NativeUnavailable, match='unsupported block'):
        NativeUNet(unet)


def test_a_wrong_kernel_result_is_caught_by_the_start_up_check(monkeypatch):
    torch.manual_seed(0)
    actor = DiffusionPolicyActor(tiny_dpa_config(n_steps=5)).eval()
    real = NativeDDIM.sample
    monkeypatch.setattr(NativeDDIM, 'sample', lambda self, s, x, n: real(self, s, x, n) + 0.01)
    planner = DPAPlanner(DPAPlannerConfig(fast_path='native', warmup=0), actor=actor)
    assert planner.fast_path == 'unrolled' and 'differs from the torch sampler' in planner.fallback_reason
