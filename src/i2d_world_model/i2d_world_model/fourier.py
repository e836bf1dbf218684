"""NeRF-style Fourier embedding of the waypoint trajectory (paper eq. c_t = FFT(tau_t)).

The paper cites NeRF's positional encoding, so "FFT" is read as that encoding, applied per
coordinate of every waypoint:

    gamma(p) = [p, sin(2^0 pi p), ..., sin(2^(L-1) pi p), cos(2^0 pi p), ..., cos(2^(L-1) pi p)]

Layout of the last axis for a waypoint (x, y), after scaling by `coord_scale`
(D = 2 * (1 + 2L)):

    [x, y, sin(f_0 x), sin(f_0 y), ..., sin(f_{L-1} x), sin(f_{L-1} y),
           cos(f_0 x), cos(f_0 y), ..., cos(f_{L-1} x), cos(f_{L-1} y)],   f_k = 2^k pi

The waypoints come in metres (x = 1..H, y = cumulative lateral offset, + = left); without the
scaling every integer x would give sin(2^k pi x) = 0, so they are scaled to about [-1, 1] first.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .config import TrajectoryConfig


def fourier_embed(p: torch.Tensor, n_frequencies: int) -> torch.Tensor:
    """gamma(p) per coordinate. p: (..., C) -> (..., C * (1 + 2 * n_frequencies)), layout as above."""
    if n_frequencies == 0:
        return p
    freqs = (2.0 ** torch.arange(n_frequencies, dtype=p.dtype, device=p.device)) * math.pi  # (L,)
    angles = p.unsqueeze(-2) * freqs.unsqueeze(-1)  # (..., L, C)
    sin = torch.sin(angles).flatten(-2)  # (..., L*C), frequency-major
    cos = torch.cos(angles).flatten(-2)
    return torch.cat([p, sin, cos], dim=-1)


class TrajectoryEmbedding(nn.Module):
    """(B, H, 2) trajectory in metres -> (B, H, D) Fourier embedding, with optional training dropout.

    Dropout (Vista's 15 % for classifier-free guidance) zeroes a whole sample's embedding with
    probability `dropout`, only in training mode; the zero embedding is also what the sampler feeds
    as the unconditional branch of guidance (`null_like`).
    """

    def __init__(self, cfg: TrajectoryConfig):
        super().__init__()
        self.n_frequencies = cfg.n_frequencies
        self.dropout = cfg.dropout
        self.embed_dim = cfg.embed_dim
        self.register_buffer('coord_scale', torch.tensor(cfg.coord_scale, dtype=torch.float32),
                             persistent=False)

    def forward(self, trajectory: torch.Tensor, keep: torch.Tensor | None = None) -> torch.Tensor:
        """keep: (B,) bool, which samples keep their trajectory (None: drawn by `sample_keep`)."""
        if trajectory.shape[-1] != 2:
            raise ValueError(f'trajectory must end in 2 coordinates (x, y), got shape {tuple(trajectory.shape)}')
        emb = fourier_embed(trajectory * self.coord_scale.to(trajectory.dtype), self.n_frequencies)  # (B, H, D)
        if keep is None:
            keep = self.sample_keep(emb.shape[0], emb.device)
        if keep is not None:
            emb = emb * keep.to(emb.dtype).view(-1, *([1] * (emb.dim() - 1)))
        return emb

    def sample_keep(self, batch: int, device=None) -> torch.Tensor | None:
        """(B,) bool mask of the samples that keep their trajectory in training; None when nothing is
        dropped (eval mode or dropout 0). Drawn once per batch so other inputs can drop the same ones."""
        if not (self.training and self.dropout > 0):
            return None
        return torch.rand(batch, device=device) >= self.dropout

    @staticmethod
    def null_like(emb: torch.Tensor) -> torch.Tensor:
        """The dropped ("no trajectory") embedding of the same shape."""
        return torch.zeros_like(emb)
