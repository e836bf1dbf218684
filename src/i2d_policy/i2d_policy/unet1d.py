"""The DPA's noise-prediction network: a Diffuser-style temporal 1-D U-Net over the plan.

The diffusion variable is the plan as a (soft) one-hot, ``x (B, H, n_bins)``; the U-Net convolves
over the horizon with the bins as channels (Janner et al., "Planning with Diffusion"):

- ``Conv1dBlock`` = Conv1d(k=5) + GroupNorm + Mish;
- ``ResidualBlock`` = two Conv1dBlocks with FiLM between them and a 1x1 (or identity) skip. The
  FiLM input is ``[step embedding, s_t]``; the step embedding is sinusoidal(t) -> MLP. Diffuser
  only adds a time embedding and conditions by inpainting; conditioning on the state needs FiLM
  (per-channel scale and shift), as DPPO's Unet1D does (NOTES.md section 6);
- one level per entry of ``dim_mults``: ``blocks_per_level`` (1; Diffuser: 2) residual blocks then a
  strided-conv Downsample1d (none after the last level); ``mid_blocks`` (1; Diffuser: 2) middle blocks; the
  mirror image with skip concatenations and transposed-conv Upsample1d; a final Conv1dBlock and a
  1x1 conv back to ``n_bins`` channels.

H = 9 does not halve cleanly: the input is zero-padded on the right to the next multiple of
``2 ** (levels - 1)`` (9 -> 10 with the default two levels, 12 with three, 16 with four) and the
output is cropped back.

Latency (K = 50 calls per plan; the per-op overhead, not FLOPs, dominates at batch 1). The FiLM
parameters depend only on (t, s_t), not on the noisy plan, so :meth:`UNet1D.film` computes them
for every block in one call and :meth:`UNet1D.forward_with_film` reuses them: the sampler computes
the FiLM of all K steps at once before its loop. Measured on the 2-core CPU of NOTES.md section 7
(1 thread, K = 50, batch 1, eager / traced+frozen; ``python -m i2d_policy.bench_dpa``):
dim 32, mults (1, 2, 4) (1.09 M parameters): 72 / 45 ms; (1, 2) with two blocks per level and two
middle blocks (Diffuser's counts, 0.29 M): 34 / 20 ms; (1, 2) with one block per level and one
middle block (the default, 0.16 M): 20 / 12 ms. Batch 64: 326 / 307 ms with two blocks.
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
    dim_mults: tuple[int, ...] = (1, 2)
    """Channel multipliers per level; ``len(dim_mults) - 1`` down/upsamplings. Diffuser uses (1, 2, 4, 8)
    for horizons of 32+; H = 9 gets two levels (9 -> 10 -> 5), which halves the sampler's latency
    against three (module docstring)."""
    blocks_per_level: int = 1
    """Residual blocks per down and per up level. Diffuser uses 2; 1 is the default here because
    the sampler runs the U-Net K = 50 times per plan and one block per level cuts the plan latency
    by a third (docs/benchmarks/dpa_latency.md)."""
    mid_blocks: int = 1
    """Residual blocks at the lowest resolution (Diffuser: 2; 1 here, as ``blocks_per_level``)."""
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
        if self.blocks_per_level < 1 or self.mid_blocks < 0:
            raise ValueError(f'need blocks_per_level >= 1 and mid_blocks >= 0, got '
                             f'{self.blocks_per_level}, {self.mid_blocks}')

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


class Conv1dBlock(nn.Module):
    """Conv1d + GroupNorm + Mish, length preserving.

    ``forward`` calls the three ops directly instead of three submodules: the same maths, but the
    per-call Python overhead matters at batch 1 (K = 50 calls of the whole U-Net per plan).
    """

    def __init__(self, c_in: int, c_out: int, kernel: int, n_groups: int) -> None:
        super().__init__()
        self.conv = nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2)
        self.norm = nn.GroupNorm(_groups(c_out, n_groups), c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C_in, L) -> (B, C_out, L)
        conv, norm = self.conv, self.norm
        h = torch.conv1d(x, conv.weight, conv.bias, 1, conv.padding)
        h = torch.group_norm(h, norm.num_groups, norm.weight, norm.bias, norm.eps)
        return F.mish(h)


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

    def forward(self, x: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
        """x (B, C_in, L), scale = 1 + s and shift (B, C_out, 1) -> (B, C_out, L)."""
        h = torch.addcmul(shift, self.block1(x), scale)  # FiLM: h * (1 + s) + b
        return self.block2(h) + self.skip(x)


class Level(nn.Module):
    """Residual blocks at one resolution, then a resampling layer (or identity)."""

    def __init__(self, blocks: list[ResidualBlock], resample: nn.Module) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(blocks)
        self.resample = resample

    def run(self, h: torch.Tensor, films) -> torch.Tensor:
        """Apply the blocks, taking each one's (1 + scale, shift) from the ``films`` iterator."""
        for block in self.blocks:
            h = block(h, next(films), next(films))
        return h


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
        n_levels, n_res = len(cfg.dim_mults), cfg.blocks_per_level

        def res(c_in: int, c_out: int) -> ResidualBlock:
            return ResidualBlock(c_in, c_out, emb_dim, k, g)

        self.downs = nn.ModuleList()
        for j, (c_in, c_out) in enumerate(zip(dims[:-1], dims[1:])):
            last = j == n_levels - 1
            blocks = [res(c_in, c_out)] + [res(c_out, c_out) for _ in range(n_res - 1)]
            self.downs.append(Level(blocks, nn.Conv1d(c_out, c_out, 3, stride=2, padding=1)
                                    if not last else nn.Identity()))
        c_mid = dims[-1]
        self.mid = Level([res(c_mid, c_mid) for _ in range(cfg.mid_blocks)], nn.Identity())
        self.ups = nn.ModuleList()
        for c_in, c_out in reversed(list(zip(dims[1:-1], dims[2:]))):
            # c_out: the deeper width coming up (and of its skip), c_in: the width it returns to
            blocks = [res(2 * c_out, c_in)] + [res(c_in, c_in) for _ in range(n_res - 1)]
            self.ups.append(Level(blocks, nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1)))
        self.final = nn.Sequential(Conv1dBlock(dims[1], dims[1], k, g), nn.Conv1d(dims[1], cfg.n_bins, 1))

        self.res_blocks = [m for m in self.modules() if isinstance(m, ResidualBlock)]
        # (1 + scale, shift) of each block, in module order: the split sizes of the flat FiLM vector
        self.film_sizes = [c for b in self.res_blocks for c in (b.out_channels, b.out_channels)]

    # --------------------------------------------------------------- FiLM
    def film(self, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """FiLM parameters of every residual block: t (N,), cond (N, cond_dim) -> (N, F).

        ``F = sum(film_sizes)``; the order is that of ``res_blocks`` (module order).
        """
        emb = torch.cat([self.step_mlp(sinusoidal_embedding(t, self.cfg.step_embed_dim)), cond], dim=-1)
        return torch.cat([b.film_params(emb) for b in self.res_blocks], dim=-1)

    def forward_with_film(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """x (B, H, n_bins), film (B, F) from :meth:`film` -> eps (B, H, n_bins)."""
        films = iter(torch.split(film[:, :, None], self.film_sizes, dim=1))  # (B, C_j, 1) each
        h_len = self.cfg.horizon
        h = x.transpose(1, 2)  # (B, n_bins, H)
        pad = self.cfg.padded_horizon - h_len
        if pad:
            h = F.pad(h, (0, pad))  # (B, n_bins, Hp)
        skips = []
        for level in self.downs:
            h = level.run(h, films)
            skips.append(h)
            h = level.resample(h)  # (B, C_j, L / 2) except after the last level
        h = self.mid.run(h, films)
        # As in Diffuser: each up level joins the skip of the level it starts at (deepest first);
        # the first level's skip is left unused, its resolution is reached by the last upsample.
        for level in self.ups:
            h = level.run(torch.cat([h, skips.pop()], dim=1), films)
            h = level.resample(h)  # (B, C_j, 2 L)
        h = self.final(h)  # (B, n_bins, Hp)
        return h[:, :, :h_len].transpose(1, 2)  # (B, H, n_bins)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x (B, H, n_bins), t (B,) diffusion timesteps, cond (B, cond_dim) -> eps (B, H, n_bins)."""
        return self.forward_with_film(x, self.film(t, cond))
