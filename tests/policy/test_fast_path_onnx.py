"""fast_path 'onnx' (i2d_policy.onnx_path): the onnxruntime graphs against the torch modules they replace.

Tolerances as for the other fast paths: onnxruntime sums in its own order, a float-rounding
difference (measured ~1e-6 on the state, ~1e-5 after 50 DDIM steps); 1e-4 leaves a margin that no
float32 difference comes near, and a wrong op (a missing FiLM, a wrong coefficient or clip)
misses it by orders of magnitude.
"""
from __future__ import annotations

import sys

import numpy as np
import pytest
import torch
from torch import nn

from i2d_policy import onnx_path
from i2d_policy.ddim import DDIMSampler, DiffusionConfig
from i2d_policy.dpa import DiffusionPolicyActor
from i2d_policy.dpa_policy_node import DPAPlanner, DPAPlannerConfig, TracedEncoder, plan_seed
from i2d_policy.onnx_path import OnnxDDIM, OnnxEncoder
from i2d_policy.unet1d import UNet1D, UNet1DConfig

from .conftest import tiny_dpa_config

ATOL = 1e-4

CONFIGS = {   # (U-Net, K)
    'default': (UNet1DConfig(), 50),
    'shipped_size': (UNet1DConfig(dim=16, step_embed_dim=16), 10),
    'three_levels': (UNet1DConfig(dim_mults=(1, 2, 4)), 10),
    'diffuser_counts': (UNet1DConfig(blocks_per_level=2, mid_blocks=2), 10),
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


def _draws(seed: int, k: int, eta: float) -> tuple[torch.Tensor, torch.Tensor | None]:
    gen = torch.Generator().manual_seed(seed)   # the sampler's draws: x, then the clipped noise
    x = torch.randn(1, 9, 11, generator=gen)
    noise = torch.randn(k, 1, 9, 11, generator=gen).clamp_(-3, 3) if eta > 0 else None
    return x, noise


@pytest.mark.parametrize('name', list(CONFIGS))
@pytest.mark.parametrize('eta', [0.0, 1.0])
def test_the_k_step_loop_matches_the_ddim_sampler(name, eta):
    cfg, k = CONFIGS[name]
    unet = _unet(cfg)
    sampler = DDIMSampler(DiffusionConfig(n_steps=k, eta=eta))
    loop = OnnxDDIM(unet, sampler, eta)
    names = {i.name for i in loop.session.get_inputs()}
    assert names == ({'state', 'x', 'noise'} if eta > 0 else {'state', 'x'})   # one graph, the K steps inside
    for seed in range(3):
        cond = torch.randn(1, 32, generator=torch.Generator().manual_seed(100 + seed))
        ref = sampler.sample(unet, cond, seed=seed, eta=eta, horizon=9, n_bins=11).x0
        x, noise = _draws(seed, k, eta)
        got = loop.sample(cond, x, noise)
        assert ref.abs().max() > 0.1
        assert torch.allclose(got, ref, atol=ATOL, rtol=0), float((got - ref).abs().max())
    if eta > 0:   # the noise is used: another draw gives another plan
        other = loop.sample(cond, x, torch.zeros_like(noise))
        assert (other - got).abs().max() > 0.01


def test_the_encoder_graphs_match_eager_at_any_thread_count():
    torch.manual_seed(0)
    actor = DiffusionPolicyActor(tiny_dpa_config()).eval()
    from i2d_policy.dpa_policy_node import _FrameTokens, _StateHead
    enc = OnnxEncoder(actor.encoder, _FrameTokens(actor.encoder), _StateHead(actor.encoder))
    assert enc.max_error() <= ATOL
    frames = torch.randint(0, 256, (1, 1, 3, 32, 32), dtype=torch.uint8)
    tokens = torch.randn(1, 3, 16)
    with torch.inference_mode():
        ref_t, ref_s = actor.encoder.encode_frames(frames), actor.encoder.forward_tokens(tokens)
    for threads in (1, 2):
        torch.set_num_threads(threads)
        assert torch.allclose(enc.encode_frames(frames), ref_t, atol=ATOL, rtol=0)
        assert torch.allclose(enc.forward_tokens(tokens), ref_s, atol=ATOL, rtol=0)
    assert set(enc._sessions) == {1, 2}


def test_planner_onnx_plans_like_eager_on_the_shipped_checkpoint():
    ckpt = 'src/i2d_policy/models/dpa_default.pt'
    common = dict(checkpoint=ckpt, device='cpu', threads=1, encoder_threads=1, warmup=1)
    ref = DPAPlanner(DPAPlannerConfig(fast_path='eager', **common))
    onx = DPAPlanner(DPAPlannerConfig(fast_path='onnx', **common))
    assert onx.fast_path == 'onnx', onx.fallback_reason
    assert isinstance(onx._encoder, OnnxEncoder), onx.encoder_fallback_reason
    assert onx.eta == ref.eta == 1.0   # the shipped actor's recommendation: stochastic plans
    h, w = ref.image_size
    rng = np.random.default_rng(0)
    for t in range(12):
        frame = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        seed = plan_seed(0, 1, t)
        ref.push(frame)
        onx.push(frame)
        s_ref, s_onx = ref.state(), onx.state()
        assert torch.allclose(s_onx, s_ref, atol=1e-4, rtol=0)
        x_ref = ref.actor.sampler.sample(ref.actor.unet, s_ref, seed=seed, eta=ref.eta).x0
        x, noise = onx._draw(seed)
        x_onx = onx._kernel.sample(s_onx, x, noise)
        assert torch.allclose(x_onx, x_ref, atol=ATOL, rtol=0), float((x_onx - x_ref).abs().max())
        assert np.array_equal(onx.sample(s_onx, seed), ref.sample(s_ref, seed))


def test_falls_back_to_unrolled_without_onnxruntime(monkeypatch):
    monkeypatch.setitem(sys.modules, 'onnxruntime', None)   # `import onnxruntime` raises ImportError
    torch.manual_seed(0)
    actor = DiffusionPolicyActor(tiny_dpa_config(n_steps=5)).eval()
    logged = []
    planner = DPAPlanner(DPAPlannerConfig(fast_path='onnx', warmup=1), actor=actor, log=logged.append)
    assert planner.fast_path == 'unrolled' and 'onnxruntime' in planner.fallback_reason
    assert isinstance(planner._encoder, TracedEncoder) and 'onnxruntime' in planner.encoder_fallback_reason
    assert any("'onnx' unavailable" in m for m in logged)
    assert 'onnx unavailable' in planner.describe()
    assert 'onnxruntime unavailable' in onnx_path.runtime_version()
    unrolled = DPAPlanner(DPAPlannerConfig(fast_path='unrolled', warmup=1), actor=actor)
    f = np.random.default_rng(0).integers(0, 256, (32, 32, 3), dtype=np.uint8)
    assert np.array_equal(planner.plan(f, 3).bins, unrolled.plan(f, 3).bins)


def test_a_wrong_result_is_caught_by_the_start_up_check(monkeypatch):
    torch.manual_seed(0)
    actor = DiffusionPolicyActor(tiny_dpa_config(n_steps=5)).eval()
    real = OnnxDDIM.sample
    monkeypatch.setattr(OnnxDDIM, 'sample', lambda self, s, x, n: real(self, s, x, n) + 0.01)
    planner = DPAPlanner(DPAPlannerConfig(fast_path='onnx', warmup=0), actor=actor)
    assert planner.fast_path == 'unrolled' and 'differs from the torch sampler' in planner.fallback_reason
