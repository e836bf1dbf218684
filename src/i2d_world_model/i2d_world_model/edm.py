"""EDM (Karras et al. 2022) around the video U-Net: preconditioning, training noise and the sampler.

Preconditioning, per frame with noise level sigma (sigma_data = 0.5 for frames in [-1, 1]):

    c_skip = sigma_data^2 / (sigma^2 + sigma_data^2)
    c_out  = sigma * sigma_data / sqrt(sigma^2 + sigma_data^2)
    c_in   = 1 / sqrt(sigma^2 + sigma_data^2)
    c_noise = ln(sigma) / 4
    D(x; sigma) = c_skip * x + c_out * F_theta(c_in * x, c_noise)

A context frame has sigma = 0, so c_skip = 1 and c_out = 0: D returns it unchanged, bit for bit,
and its c_noise (-inf) is replaced by 0 and by the U-Net's learned context embedding.

Training noise: one sigma per clip for all H future frames, ln(sigma) ~ N(P_mean, P_std).
Loss weight: EDM's lambda(sigma) = (sigma^2 + sigma_data^2) / (sigma * sigma_data)^2, which makes
the weighted loss the unit-variance loss on F_theta's target. Vista's code writes
(sigma^2 + 1) / sigma^2, which is the same formula with sigma_data = 1 (its latents); with frames
in [-1, 1] and sigma_data = 0.5 we keep the EDM form.

Sampler: Euler (or Heun) steps of the probability-flow ODE over the Karras schedule
sigma_i = (s_max^(1/rho) + i/(n-1) (s_min^(1/rho) - s_max^(1/rho)))^rho, i < n, then 0. The clean
context is re-inserted before every network call (the future frames are the only state that is
integrated), so it comes back exactly. Noise comes from a torch.Generator, so a seed fixes the
result for a given batch.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import nn

from .config import EDMConfig


def preconditioning(sigma: torch.Tensor, sigma_data: float):
    """(c_skip, c_out, c_in, c_noise), each shaped like sigma; c_noise is 0 where sigma == 0."""
    s2 = sigma * sigma
    d2 = sigma_data * sigma_data
    c_skip = d2 / (s2 + d2)
    c_out = sigma * sigma_data / torch.sqrt(s2 + d2)
    c_in = 1.0 / torch.sqrt(s2 + d2)
    c_noise = torch.where(sigma > 0, torch.log(sigma.clamp_min(1e-20)) / 4.0, torch.zeros_like(sigma))
    return c_skip, c_out, c_in, c_noise


def loss_weight(sigma: torch.Tensor, sigma_data: float) -> torch.Tensor:
    """EDM lambda(sigma) = (sigma^2 + sigma_data^2) / (sigma * sigma_data)^2 (sigma > 0)."""
    return (sigma * sigma + sigma_data * sigma_data) / (sigma * sigma_data) ** 2


def sample_training_sigma(batch: int, cfg: EDMConfig, device=None, generator: torch.Generator | None = None
                          ) -> torch.Tensor:
    """(batch,) noise levels with ln(sigma) ~ N(P_mean, P_std)."""
    n = _randn((batch,), generator, device, torch.float32)
    return torch.exp(cfg.P_mean + cfg.P_std * n)


class Denoiser(nn.Module):
    """D(x; sigma): the EDM-preconditioned wrapper of a video U-Net.

    forward(x_noisy (B, F, C, h, w), sigma (B, F), current (B, C, h, w), traj_emb (B, H, D)[, guide])
    -> denoised clip (B, F, C, h, w). Frames with sigma == 0 are the context; `guide` goes to the
    network unscaled (video_unet.VideoUNet).
    """

    def __init__(self, net: nn.Module, cfg: EDMConfig):
        super().__init__()
        self.net = net
        self.sigma_data = cfg.sigma_data

    def forward(self, x_noisy: torch.Tensor, sigma: torch.Tensor, current: torch.Tensor,
                traj_emb: torch.Tensor, guide: torch.Tensor | None = None) -> torch.Tensor:
        c_skip, c_out, c_in, c_noise = preconditioning(sigma, self.sigma_data)
        bc = (..., None, None, None)
        if guide is None:
            out = self.net(c_in[bc] * x_noisy, c_noise, sigma == 0, current, traj_emb)
        else:
            out = self.net(c_in[bc] * x_noisy, c_noise, sigma == 0, current, traj_emb, guide)
        return c_skip[bc] * x_noisy + c_out[bc] * out


def karras_sigmas(n_steps: int, cfg: EDMConfig, device=None) -> torch.Tensor:
    """(n_steps + 1,) decreasing noise levels from sigma_max to sigma_min, then 0."""
    if n_steps < 1:
        raise ValueError('n_steps must be >= 1')
    if n_steps == 1:
        s = torch.tensor([cfg.sigma_max], dtype=torch.float64)
    else:
        ramp = torch.linspace(0, 1, n_steps, dtype=torch.float64)
        lo, hi = cfg.sigma_min ** (1 / cfg.rho), cfg.sigma_max ** (1 / cfg.rho)
        s = (hi + ramp * (lo - hi)) ** cfg.rho
    return torch.cat([s, torch.zeros(1, dtype=torch.float64)]).to(device=device, dtype=torch.float32)


DenoiseFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""(clip (B, F, C, h, w), sigma (B, F)) -> denoised clip (B, F, C, h, w)."""


@torch.no_grad()
def sample(denoise: DenoiseFn, context: torch.Tensor, horizon: int, cfg: EDMConfig,
           generator: torch.Generator | None = None, n_steps: int | None = None,
           sampler: str | None = None) -> torch.Tensor:
    """Imagine `horizon` frames after a clean context.

    Args:
        denoise: D(x; sigma) over whole clips, see DenoiseFn.
        context: (B, P+1, C, h, w) clean context frames (the network's value range, e.g. [-1, 1]).
        horizon: H future frames.
        cfg: schedule and default step count / sampler.
        generator: source of the initial noise (None: torch's global generator).
        n_steps: denoising steps (default cfg.n_sampling_steps).
        sampler: 'euler' or 'heun' (default cfg.sampler).
    Returns:
        (B, P+1+H, C, h, w): the context, bit-identical, followed by the H denoised frames.
    """
    n_steps = cfg.n_sampling_steps if n_steps is None else int(n_steps)
    sampler = cfg.sampler if sampler is None else sampler
    if sampler not in ('euler', 'heun'):
        raise ValueError(f"sampler must be 'euler' or 'heun', got {sampler!r}")
    b, n_ctx = context.shape[:2]
    sigmas = karras_sigmas(n_steps, cfg, context.device)
    x = _randn((b, horizon, *context.shape[2:]), generator, context.device, context.dtype) * sigmas[0]
    ctx_sigma = torch.zeros(b, n_ctx, device=context.device, dtype=context.dtype)

    def d_future(x_future: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        clip = torch.cat([context, x_future], dim=1)  # context restored before every call
        sig = torch.cat([ctx_sigma, s.expand(b, horizon).to(context.dtype)], dim=1)  # (B, F)
        return denoise(clip, sig)[:, n_ctx:]

    for i in range(n_steps):
        s, s_next = sigmas[i], sigmas[i + 1]
        d = (x - d_future(x, s)) / s
        x_next = x + (s_next - s) * d
        if sampler == 'heun' and s_next > 0:
            d2 = (x_next - d_future(x_next, s_next)) / s_next
            x_next = x + (s_next - s) * 0.5 * (d + d2)
        x = x_next
    return torch.cat([context, x], dim=1)


def _randn(shape, generator, device, dtype) -> torch.Tensor:
    gen_device = generator.device if generator is not None else device
    n = torch.randn(shape, generator=generator, device=gen_device, dtype=dtype)
    return n.to(device) if device is not None else n
