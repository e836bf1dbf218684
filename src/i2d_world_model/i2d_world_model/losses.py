"""The world-model loss L = L_diffusion + l1 L_dynamics + l2 L_structure + l3 L_r (paper eqs. SVD/WM loss).

Frame terms follow Vista's code (NOTES section 6), on the H future frames only: the P+1 context
frames are cut off before any term is computed (`world_model_loss` takes whole clips and
`n_context`). x is the clean target, x_hat = D(x + sigma n; sigma) the denoiser's output, w = the EDM
loss weight of the clip's sigma, one per sample. All means are over every element.

- L_diffusion = mean[w (x_hat - x)^2].
- Dynamics enhancement. Delta_t = (x_t - x_{t-1}) - (x_hat_t - x_hat_{t-1}) for consecutive future
  frames, squared, then L2-normalised over (time x height x width) separately for every sample and
  channel (torch.nn.functional.normalize of Delta^2 along that axis, as Vista does); the first
  future frame gets 0. Vista weights the whole loss with a = 1 + Delta_n^2 (detached):
  mean[w (x_hat - x)^2 a] = L_diffusion + mean[w (x_hat - x)^2 Delta_n^2]. We keep the paper's sum of
  separate terms, so L_dynamics is the second part, mean[w (x_hat - x)^2 Delta_n^2], and
  l1 = 1 gives Vista's loss exactly (`dynamics_weight` returns a itself).
  Boundary with the context: the first future frame's difference to the current frame is not
  used. The current frame is clean and D returns it unchanged, so that Delta would be
  just that frame's own error (x_1 - x_hat_1), and L_diffusion already penalises it. Rather than
  add it, we keep Vista's convention (the first frame of the predicted sequence gets 0). With
  H = 1 (the autoregressive baseline) L_dynamics is therefore 0.
- Structure preservation: HP(.) = real(IFFT2(ifftshift(M * fftshift(FFT2(.))))) over (h, w), where M
  zeroes the centred bins with (2i/h - 1)^2 + (2j/w - 1)^2 <= 0.5 (i, j = shifted bin indices);
  L_structure = mean[w (HP(x_hat) - HP(x))^2].
- L_r = 1/2 mean[(r_hat - r)^2] over the batch and the H steps (per-step 1/2||r_hat_t - r_t||^2,
  averaged, so l3 does not depend on H).
- Not in the paper: L_term, the termination head's binary cross-entropy over the batch and the H
  steps with the terminal steps weighted by cfg.termination_pos_weight (termination_head.py), added
  with cfg.lambda_termination.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F

from .config import LossConfig
from .edm import loss_weight
from .termination_head import termination_loss


def _w(weight: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """(B,) per-sample weight -> broadcastable against x (B, ...)."""
    return weight.view(-1, *([1] * (x.dim() - 1)))


def diffusion_loss(denoised: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """mean[w (x_hat - x)^2]; denoised/target (B, T, C, h, w) future frames, weight (B,)."""
    return (_w(weight, target) * (denoised - target) ** 2).mean()


def dynamics_delta(denoised: torch.Tensor, target: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Delta_n^2 (B, T, C, h, w), detached: normalised squared motion error, zero on frame 0."""
    with torch.no_grad():
        delta = (target[:, 1:] - target[:, :-1]) - (denoised[:, 1:] - denoised[:, :-1])  # (B, T-1, C, h, w)
        d2 = delta.float() ** 2
        b, t1, c, h, w = d2.shape
        flat = d2.permute(0, 2, 1, 3, 4).reshape(b, c, t1 * h * w)  # per sample and channel
        flat = F.normalize(flat, p=2, dim=-1, eps=eps)
        d2n = flat.view(b, c, t1, h, w).permute(0, 2, 1, 3, 4)
        zero = d2n.new_zeros(b, 1, c, h, w)
        return torch.cat([zero, d2n], dim=1).to(target.dtype)


def dynamics_weight(denoised: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Vista's a = 1 + Delta_n^2 (detached), (B, T, C, h, w)."""
    return 1.0 + dynamics_delta(denoised, target)


def dynamics_loss(denoised: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """mean[w (x_hat - x)^2 Delta_n^2]; with L_diffusion it makes Vista's mean[w (x_hat - x)^2 a]."""
    return (_w(weight, target) * (denoised - target) ** 2 * dynamics_delta(denoised, target)).mean()


@functools.lru_cache(maxsize=16)
def _high_pass_mask_cpu(h: int, w: int) -> torch.Tensor:
    i = torch.arange(h, dtype=torch.float64)
    j = torch.arange(w, dtype=torch.float64)
    d2 = (2 * i / h - 1).pow(2)[:, None] + (2 * j / w - 1).pow(2)[None, :]
    return (d2 > 0.5).to(torch.float32)  # 1 = keep, 0 = the centred low frequencies


def high_pass_mask(h: int, w: int, device=None) -> torch.Tensor:
    """(h, w) mask over the fftshift-ed spectrum: 0 where (2i/h - 1)^2 + (2j/w - 1)^2 <= 0.5."""
    return _high_pass_mask_cpu(h, w).to(device)


def high_pass(x: torch.Tensor) -> torch.Tensor:
    """Vista's Fourier high-pass filter over the last two axes (..., h, w); real output, input dtype."""
    h, w = x.shape[-2:]
    spec = torch.fft.fftshift(torch.fft.fft2(x.float()), dim=(-2, -1))
    spec = spec * high_pass_mask(h, w, x.device)
    return torch.fft.ifft2(torch.fft.ifftshift(spec, dim=(-2, -1))).real.to(x.dtype)


def structure_loss(denoised: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """mean[w (HP(x_hat) - HP(x))^2]."""
    return (_w(weight, target) * (high_pass(denoised) - high_pass(target)) ** 2).mean()


def reward_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """1/2 mean[(r_hat - r)^2], pred/target (B, H)."""
    return 0.5 * ((pred - target) ** 2).mean()


def head_terms(reward_pred: torch.Tensor | None = None, reward_target: torch.Tensor | None = None,
               termination_logits: torch.Tensor | None = None, termination_target: torch.Tensor | None = None,
               *, cfg: LossConfig, device=None) -> tuple[torch.Tensor, dict[str, float]]:
    """The heads' part of L_M, l3 L_r + l_term L_term (a term is 0 where its pair is None), and
    logs {'loss', 'diffusion', 'dynamics', 'structure', 'reward', 'termination'} with the frame
    terms 0: what `WorldModelBase.head_loss` trains on its own."""
    zero = torch.zeros((), device=device)
    l_r = reward_loss(reward_pred, reward_target) if reward_pred is not None else zero
    l_t = (termination_loss(termination_logits, termination_target, cfg.termination_pos_weight)
           if termination_logits is not None else zero)
    loss = cfg.lambda_reward * l_r + cfg.lambda_termination * l_t
    return loss, {'loss': loss.item(), 'diffusion': 0.0, 'dynamics': 0.0, 'structure': 0.0,
                  'reward': l_r.item(), 'termination': l_t.item()}


def world_model_loss(denoised: torch.Tensor, target: torch.Tensor, sigma: torch.Tensor, n_context: int,
                     reward_pred: torch.Tensor | None, reward_target: torch.Tensor | None,
                     cfg: LossConfig, sigma_data: float, termination_logits: torch.Tensor | None = None,
                     termination_target: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """L_M and its logged terms.

    Args:
        denoised: (B, P+1+H, C, h, w) D(x_noisy; sigma) over the whole clip.
        target: (B, P+1+H, C, h, w) clean clip.
        sigma: (B,) the future frames' noise level of each clip.
        n_context: P+1; these leading frames are masked out of every term.
        reward_pred, reward_target: (B, H) or both None (then L_r = 0).
        cfg: the lambdas; sigma_data: for the EDM loss weight.
        termination_logits, termination_target: (B, H) or both None (then L_term = 0).
    Returns:
        (loss, logs) with logs = {'loss', 'diffusion', 'dynamics', 'structure', 'reward', 'termination'}
        as floats (the unweighted terms, and the weighted total).
    """
    x_hat = denoised[:, n_context:]
    x = target[:, n_context:]
    w = loss_weight(sigma, sigma_data)
    l_diff = diffusion_loss(x_hat, x, w)
    l_dyn = dynamics_loss(x_hat, x, w)
    l_struct = structure_loss(x_hat, x, w)
    l_heads, logs = head_terms(reward_pred, reward_target, termination_logits, termination_target, cfg=cfg,
                               device=x.device)
    loss = l_diff + cfg.lambda_dynamics * l_dyn + cfg.lambda_structure * l_struct + l_heads
    logs.update(loss=loss.item(), diffusion=l_diff.item(), dynamics=l_dyn.item(), structure=l_struct.item())
    return loss, logs
