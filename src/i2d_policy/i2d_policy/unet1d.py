"""The DPA's noise-prediction network: a Diffuser-style temporal 1-D U-Net over the plan.

The diffusion variable is the plan as a (soft) one-hot, ``x (B, H, n_bins)``; the U-Net convolves
over the horizon with the bins as channels (Janner et al., "Planning with Diffusion"):

- ``Conv1dBlock`` = Conv1d(k=5) + GroupNorm + Mish;
- ``ResidualBlock`` = two Conv1dBlocks with FiLM between them and a 1x1 (or identity) skip. The
  FiLM input is ``[step embedding, s_t]``; the step embedding is sinusoidal(t) -> MLP. Diffuser
  only adds a time embedding and conditions by inpainting; conditioning on the state needs FiLM
  (per-channel scale and shift), as DPPO's Unet1D does (NOTES.md section 6);
- one level per entry of ``dim_mults``: two residual blocks then a strided-conv Downsample1d
  (none after the last level); two middle blocks; the mirror image with skip concatenations and
  transposed-conv Upsample1d; a final Conv1dBlock and 1x1 conv back to ``n_bins`` channels.

H = 9 does not halve cleanly: the input is zero-padded on the right to the next multiple of
``2 ** (levels - 1)`` (9 -> 12 with three levels) and the output is cropped back.

The FiLM parameters depend only on (t, s_t), not on the noisy plan, so :meth:`UNet1D.film`
computes them for every block in one call and :meth:`UNet1D.forward_with_film` reuses them: the
sampler computes the FiLM of all K denoising steps at once before its loop, which removes the
per-step embedding MLPs from the latency-critical path.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
import torch.nn.functional as F


@dataclass
class UNet1DConfig:
    """Architecture of the temporal U-Net."""

    horizon: int = 9
    """H, plan length (the sequence axis of the convolutions)."""
    n_bins: int = 11
    """One-hot size of a plan step (the input and output channels)."""
    cond_dim: int = 32
    """Size of the conditioning state s_t."""
    dim: int = 32
    """Channels of the first level; level j has ``dim * dim_mults[j]``."""
    dim_mults: tuple[int, ...] = (1, 2, 4)
    """Channel multipliers per level; ``len(dim_mults) - 1`` down/upsamplings (Diffuser: (1, 2, 4, 8))."""
    kernel_size: int = 5
    """Temporal kernel of the convolutions."""
    n_groups: int = 8
    """GroupNorm groups (reduced automatically where a layer has fewer channels)."""
    step_embed_dim: int = 32
    """Width of the sinusoidal denoising-step embedding (its MLP goes to 4x and back)."""

    def __post_init__(self) -> None:
        self.dim_mults = tuple(int(m) for m in self.dim_mults)
        if not self.dim_mults:
            raise ValueError('dim_mults must have at least one level')
        if self.kernel_size % 2 != 1:
            raise ValueError(f'kernel_size must be odd, got {self.kernel_size}')

    @property
    def padded_horizon(self) -> int:
        """H rounded up to a multiple of 2 ** (levels - 1), the length the convolutions see."""
        m = 2 ** (len(self.dim_mults) - 1)
        return int(math.ceil(self.horizon / m) * m)


def _groups(channels: int, n_groups: int) -> int:
    g = min(n_groups, channels)
    while channels % g:
        g -= 1
    return g


def sinusoidal_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """(B,) timesteps (int or float) -> (B, dim) sine/cosine features."""
    half = dim // 2
    freq = torch.exp(torch.arange(half, device=t.device, dtype=torch.float32)
                     * (-math.log(10000.0) / max(1, half - 1)))
    arg = t.to(torch.float32)[:, None] * freq[None]  # (B, half)
    return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    """Conv1d + GroupNorm + Mish, length preserving."""

    def __init__(self, c_in: int, c_out: int, kernel: int, n_groups: int) -> None:
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2),
                         nn.GroupNorm(_groups(c_out, n_groups), c_out),
                         nn.Mish())


class ResidualBlock(nn.Module):
    """Two Conv1dBlocks with FiLM (scale, shift from the embedding) in between, plus a skip."""

    def __init__(self, c_in: int, c_out: int, emb_dim: int, kernel: int, n_groups: int) -> None:
        super().__init__()
        self.block1 = Conv1dBlock(c_in, c_out, kernel, n_groups)
        self.block2 = Conv1dBlock(c_out, c_out, kernel, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(emb_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()
        self.out_channels = c_out

    def film_params(self, emb: torch.Tensor) -> torch.Tensor:
        """(B, E) embedding -> (B, 2 * C) concatenated [1 + scale, shift]."""
        p = self.film(emb)
        return torch.cat([p[:, : self.out_channels] + 1.0, p[:, self.out_channels:]], dim=1)

    def forward(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """x (B, C_in, L), film (B, 2 * C_out) -> (B, C_out, L)."""
        scale, shift = film[:, :, None].chunk(2, dim=1)  # (B, C_out, 1) each
        h = torch.addcmul(shift, self.block1(x), scale)  # FiLM: h * (1 + s) + b
        return self.block2(h) + self.skip(x)


class UNet1D(nn.Module):
    """Epsilon network: x (B, H, n_bins), t (B,), cond (B, cond_dim) -> eps (B, H, n_bins)."""

    def __init__(self, cfg: UNet1DConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or UNet1DConfig()
        k, g = cfg.kernel_size, cfg.n_groups
        e = cfg.step_embed_dim
        self.step_mlp = nn.Sequential(nn.Linear(e, 4 * e), nn.Mish(), nn.Linear(4 * e, e))
        emb_dim = e + cfg.cond_dim

        dims = [cfg.n_bins] + [cfg.dim * m for m in cfg.dim_mults]
        n_levels = len(cfg.dim_mults)
        self.downs = nn.ModuleList()
        for j, (c_in, c_out) in enumerate(zip(dims[:-1], dims[1:])):
            last = j == n_levels - 1
            self.downs.append(nn.ModuleList([
                ResidualBlock(c_in, c_out, emb_dim, k, g),
                ResidualBlock(c_out, c_out, emb_dim, k, g),
                nn.Conv1d(c_out, c_out, 3, stride=2, padding=1) if not last else nn.Identity(),
            ]))
        c_mid = dims[-1]
        self.mid1 = ResidualBlock(c_mid, c_mid, emb_dim, k, g)
        self.mid2 = ResidualBlock(c_mid, c_mid, emb_dim, k, g)
        self.ups = nn.ModuleList()
        for c_in, c_out in reversed(list(zip(dims[1:-1], dims[2:]))):
            # c_out is the deeper width coming up, c_in the width of the level we return to
            self.ups.append(nn.ModuleList([
                ResidualBlock(2 * c_out, c_in, emb_dim, k, g),
                ResidualBlock(c_in, c_in, emb_dim, k, g),
                nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1),
            ]))
        self.final = nn.Sequential(Conv1dBlock(dims[1], dims[1], k, g), nn.Conv1d(dims[1], cfg.n_bins, 1))

        self.res_blocks = [m for m in self.modules() if isinstance(m, ResidualBlock)]
        self.film_sizes = [2 * b.out_channels for b in self.res_blocks]

    # --------------------------------------------------------------- FiLM
    def film(self, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """FiLM parameters of every residual block: t (N,), cond (N, cond_dim) -> (N, F).

        ``F = sum(film_sizes)``; the order is that of ``res_blocks`` (module order).
        """
        emb = torch.cat([self.step_mlp(sinusoidal_embedding(t, self.cfg.step_embed_dim)), cond], dim=-1)
        return torch.cat([b.film_params(emb) for b in self.res_blocks], dim=-1)

    def forward_with_film(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """x (B, H, n_bins), film (B, F) from :meth:`film` -> eps (B, H, n_bins)."""
        films = iter(torch.split(film, self.film_sizes, dim=1))
        h_len = self.cfg.horizon
        h = x.transpose(1, 2)  # (B, n_bins, H)
        pad = self.cfg.padded_horizon - h_len
        if pad:
            h = F.pad(h, (0, pad))  # (B, n_bins, Hp)
        skips = []
        for res1, res2, down in self.downs:
            h = res2(res1(h, next(films)), next(films))
            skips.append(h)
            h = down(h)
        h = self.mid2(self.mid1(h, next(films)), next(films))
        skips.pop()  # the deepest level is not upsampled into
        for res1, res2, up in self.ups:
            h = torch.cat([h, skips.pop()], dim=1)
            h = res2(res1(h, next(films)), next(films))
            h = up(h)
        h = self.final(h)  # (B, n_bins, Hp)
        return h[:, :, :h_len].transpose(1, 2)  # (B, H, n_bins)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x (B, H, n_bins), t (B,) diffusion timesteps, cond (B, cond_dim) -> eps (B, H, n_bins)."""
        return self.forward_with_film(x, self.film(t, cond))
