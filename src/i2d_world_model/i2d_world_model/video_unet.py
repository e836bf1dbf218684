"""The denoiser network F_theta of DiffDreamer: a small video U-Net over a clip of frames.

The clip holds F = P+1+H frames: the first P+1 are the clean context (noise level 0), the last H
are the noisy future frames being denoised (NOTES section 5's reading of the paper). Per frame:

- input channels: the (preconditioned) frame itself, plus the current frame (clip index P)
  concatenated on channels, SVD style, so every frame sees the latest real observation, plus
  `guide_channels` per-frame guide channels when the model has them (plan_warp.py: the current
  frame warped to the trajectory's pose of that frame, and its mask);
- a per-frame conditioning vector e_f (cond_dim) =
      noise embedding of c_noise(sigma_f)   for future frames,
      a learned "context" embedding         for the context frames (sigma = 0),
    + the embedding of that frame's own waypoint gamma(tau_i) (future frames only),
    + a summary embedding of the whole trajectory (every frame),
    + a learned frame-position embedding;
  it enters every residual block through adaptive GroupNorm (x * (1 + scale) + shift);
- spatial layers are per-frame 2-D residual blocks (frames folded into the batch axis);
- temporal layers (self-attention or a 1-D conv across the frame axis at every spatial position)
  follow the residual blocks of the lower-resolution levels and the middle block.

The network maps (B, F, 3, h, w) -> (B, F, 3, h, w); the EDM preconditioning around it
(c_in, c_skip, c_out, c_noise) lives in `edm.Denoiser`.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .config import VideoUNetConfig


def sinusoidal_embedding(x: torch.Tensor, dim: int, min_freq: float = 0.5, max_freq: float = 50.0) -> torch.Tensor:
    """(...,) scalars -> (..., dim) [cos(x w_k), sin(x w_k)], w_k log-spaced in [min_freq, max_freq] rad.

    Sized for c_noise = ln(sigma) / 4, which spans about [-1.6, 0.4] over the sampler's and the
    training's noise levels: the lowest frequency sees that whole range as under one radian, the
    highest resolves ~2 % steps of sigma.
    """
    half = dim // 2
    w = torch.exp(torch.linspace(math.log(min_freq), math.log(max_freq), half, device=x.device))
    ang = x.float().unsqueeze(-1) * w
    emb = torch.cat([torch.cos(ang), torch.sin(ang)], dim=-1)
    if dim % 2:
        emb = F.pad(emb, (0, 1))
    return emb


class AdaGroupNorm(nn.Module):
    """GroupNorm without affine, then x * (1 + scale(e)) + shift(e) from the conditioning vector."""

    def __init__(self, channels: int, cond_dim: int, groups: int):
        super().__init__()
        self.groups = groups
        self.proj = nn.Linear(cond_dim, 2 * channels)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, x: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        # x: (N, C, h, w), e: (N, cond_dim)
        scale, shift = self.proj(e).unsqueeze(-1).unsqueeze(-1).chunk(2, dim=1)  # (N, C, 1, 1) each
        return F.group_norm(x, self.groups) * (1 + scale) + shift


class ResBlock(nn.Module):
    """AdaGN -> SiLU -> conv3x3 -> AdaGN -> SiLU -> dropout -> conv3x3 (zero-init), plus a skip."""

    def __init__(self, in_ch: int, out_ch: int, cond_dim: int, groups: int, dropout: float):
        super().__init__()
        self.norm1 = AdaGroupNorm(in_ch, cond_dim, groups)
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, padding=1)
        self.norm2 = AdaGroupNorm(out_ch, cond_dim, groups)
        self.dropout = nn.Dropout(dropout)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, padding=1)
        nn.init.zeros_(self.conv2.weight)
        nn.init.zeros_(self.conv2.bias)
        self.skip = nn.Conv2d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()

    def forward(self, x: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x, e)))
        h = self.conv2(self.dropout(F.silu(self.norm2(h, e))))
        return self.skip(x) + h


class TemporalAttention(nn.Module):
    """Residual self-attention across the frame axis, independently at every spatial position."""

    def __init__(self, channels: int, n_frames: int, heads: int, groups: int):
        super().__init__()
        self.heads = heads
        self.norm = nn.GroupNorm(groups, channels)
        self.pos = nn.Parameter(torch.randn(n_frames, channels) * 0.02)  # learned frame positions
        self.qkv = nn.Linear(channels, 3 * channels)
        self.out = nn.Linear(channels, channels)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor, n_frames: int) -> torch.Tensor:
        bf, c, h, w = x.shape
        b = bf // n_frames
        t = self.norm(x).view(b, n_frames, c, h * w).permute(0, 3, 1, 2).reshape(b * h * w, n_frames, c)
        t = t + self.pos[:n_frames]
        q, k, v = self.qkv(t).view(b * h * w, n_frames, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v)  # (b*h*w, heads, F, c/heads)
        a = self.out(a.transpose(1, 2).reshape(b * h * w, n_frames, c))  # (b*h*w, F, c)
        a = a.view(b, h * w, n_frames, c).permute(0, 2, 3, 1).reshape(bf, c, h, w)
        return x + a


class TemporalConv(nn.Module):
    """Residual GroupNorm -> SiLU -> 1-D conv (zero-init) across the frame axis at every position."""

    def __init__(self, channels: int, kernel: int, groups: int):
        super().__init__()
        self.norm = nn.GroupNorm(groups, channels)
        self.conv = nn.Conv1d(channels, channels, kernel, padding=kernel // 2)
        nn.init.zeros_(self.conv.weight)
        nn.init.zeros_(self.conv.bias)

    def forward(self, x: torch.Tensor, n_frames: int) -> torch.Tensor:
        bf, c, h, w = x.shape
        b = bf // n_frames
        t = F.silu(self.norm(x)).view(b, n_frames, c, h * w).permute(0, 3, 2, 1).reshape(b * h * w, c, n_frames)
        t = self.conv(t).view(b, h * w, c, n_frames).permute(0, 3, 2, 1).reshape(bf, c, h, w)
        return x + t


class FrameConditioning(nn.Module):
    """Builds the per-frame conditioning e (B, F, cond_dim) from noise levels and the trajectory."""

    def __init__(self, cond_dim: int, n_frames: int, horizon: int, traj_dim: int):
        super().__init__()
        self.cond_dim = cond_dim
        self.n_frames = n_frames
        self.horizon = horizon
        self.noise_mlp = nn.Sequential(nn.Linear(cond_dim, cond_dim), nn.SiLU(), nn.Linear(cond_dim, cond_dim))
        self.context_emb = nn.Parameter(torch.randn(cond_dim) * 0.02)
        self.frame_pos = nn.Parameter(torch.randn(n_frames, cond_dim) * 0.02)
        self.waypoint_mlp = nn.Sequential(nn.Linear(traj_dim, cond_dim), nn.SiLU(), nn.Linear(cond_dim, cond_dim))
        self.summary_mlp = nn.Sequential(nn.Linear(horizon * traj_dim, cond_dim), nn.SiLU(),
                                         nn.Linear(cond_dim, cond_dim))

    def forward(self, c_noise: torch.Tensor, is_context: torch.Tensor, traj_emb: torch.Tensor) -> torch.Tensor:
        # c_noise, is_context: (B, F); traj_emb: (B, H, D)
        b, f = c_noise.shape
        noise = self.noise_mlp(sinusoidal_embedding(c_noise, self.cond_dim))  # (B, F, E)
        e = torch.where(is_context.unsqueeze(-1), self.context_emb.to(noise.dtype), noise)
        wp = self.waypoint_mlp(traj_emb)  # (B, H, E): waypoint i steers future frame i
        wp = F.pad(wp, (0, 0, f - self.horizon, 0))  # (B, F, E): zeros on the context frames
        summary = self.summary_mlp(traj_emb.flatten(1)).unsqueeze(1)  # (B, 1, E)
        return e + wp + summary + self.frame_pos[:f]


class VideoUNet(nn.Module):
    """F_theta: (B, F, 3, h, w) preconditioned clip -> (B, F, 3, h, w) network output.

    Args of forward:
        x: (B, F, 3, h, w) c_in(sigma) * noisy clip (context frames clean).
        c_noise: (B, F) EDM noise conditioning c_noise(sigma) = ln(sigma) / 4; must be finite (e.g. 0)
                 on the context frames, whose value is replaced by the context embedding.
        is_context: (B, F) bool, True for the clean context frames.
        current: (B, 3, h, w) the current frame in [-1, 1], concatenated to every frame.
        traj_emb: (B, H, D) Fourier trajectory embedding (zeros = no trajectory).
        guide: (B, F, guide_channels, h, w) per-frame guide channels (None = zeros), appended after
               the current frame (so a stem trained without them maps onto the first channels).
    """

    def __init__(self, cfg: VideoUNetConfig, n_frames: int, horizon: int, traj_dim: int, in_channels: int = 3,
                 guide_channels: int = 0):
        super().__init__()
        self.cfg = cfg
        self.n_frames = n_frames
        self.horizon = horizon
        self.in_channels = in_channels
        self.guide_channels = guide_channels
        p = cfg.patch_size
        ch = cfg.channels
        e = cfg.cond_dim
        g = cfg.norm_groups

        def temporal(c: int) -> nn.Module:
            if cfg.temporal_kind == 'attention':
                return TemporalAttention(c, n_frames, cfg.temporal_heads, g)
            return TemporalConv(c, cfg.temporal_kernel, g)

        self.cond = FrameConditioning(e, n_frames, horizon, traj_dim)
        self.stem = nn.Conv2d((2 * in_channels + guide_channels) * p * p, ch[0], 3, padding=1)

        self.down_blocks = nn.ModuleList()
        self.down_temporal = nn.ModuleList()
        self.downsample = nn.ModuleList()
        skip_ch = []
        c_prev = ch[0]
        for lvl, c in enumerate(ch):
            for _ in range(cfg.blocks_per_level):
                self.down_blocks.append(ResBlock(c_prev, c, e, g, cfg.dropout))
                self.down_temporal.append(temporal(c) if lvl >= cfg.temporal_from_level else nn.Identity())
                skip_ch.append(c)
                c_prev = c
            if lvl < len(ch) - 1:
                self.downsample.append(nn.Conv2d(c, c, 3, stride=2, padding=1))

        self.mid1 = ResBlock(c_prev, c_prev, e, g, cfg.dropout)
        self.mid_temporal = temporal(c_prev)
        self.mid2 = ResBlock(c_prev, c_prev, e, g, cfg.dropout)

        self.up_blocks = nn.ModuleList()
        self.up_temporal = nn.ModuleList()
        self.upsample = nn.ModuleList()
        for lvl in reversed(range(len(ch))):
            c = ch[lvl]
            for _ in range(cfg.blocks_per_level):
                self.up_blocks.append(ResBlock(c_prev + skip_ch.pop(), c, e, g, cfg.dropout))
                self.up_temporal.append(temporal(c) if lvl >= cfg.temporal_from_level else nn.Identity())
                c_prev = c
            if lvl > 0:
                # 2x2 stride-2 transposed conv: 1/9 the cost of nearest-upsample + conv3x3, and on
                # CPU F.interpolate(nearest) was pathologically slow at these sizes (30 ms at 15x96x8x8)
                self.upsample.append(nn.ConvTranspose2d(c, ch[lvl - 1], 2, stride=2))
                c_prev = ch[lvl - 1]

        self.out_norm = nn.GroupNorm(g, ch[0])
        self.out_conv = nn.Conv2d(ch[0], in_channels * p * p, 3, padding=1)
        nn.init.zeros_(self.out_conv.weight)
        nn.init.zeros_(self.out_conv.bias)

    def forward(self, x: torch.Tensor, c_noise: torch.Tensor, is_context: torch.Tensor, current: torch.Tensor,
                traj_emb: torch.Tensor, guide: torch.Tensor | None = None) -> torch.Tensor:
        b, f, c, h, w = x.shape
        if f != self.n_frames:
            raise ValueError(f'VideoUNet built for {self.n_frames} frames, got {f}')
        p = self.cfg.patch_size
        e = self.cond(c_noise, is_context, traj_emb).reshape(b * f, -1)  # (B*F, E)
        cur = current.unsqueeze(1).expand(b, f, c, h, w)
        parts = [x, cur]
        if self.guide_channels:
            g = self.guide_channels
            if guide is None:
                guide = x.new_zeros(b, f, g, h, w)
            elif tuple(guide.shape) != (b, f, g, h, w):
                raise ValueError(f'guide must have shape {(b, f, g, h, w)}, got {tuple(guide.shape)}')
            parts.append(guide.to(x.dtype))
        elif guide is not None:
            raise ValueError('this network has no guide channels')
        z = torch.cat(parts, dim=2).reshape(b * f, -1, h, w)  # (B*F, 2C [+ G], h, w)
        if p > 1:
            z = F.pixel_unshuffle(z, p)  # (B*F, 2C*p*p, h/p, w/p)
        z = self.stem(z)

        skips = []
        bi = 0
        for lvl in range(len(self.cfg.channels)):
            for _ in range(self.cfg.blocks_per_level):
                z = self.down_blocks[bi](z, e)
                z = self._temporal(self.down_temporal[bi], z, f)
                skips.append(z)
                bi += 1
            if lvl < len(self.cfg.channels) - 1:
                z = self.downsample[lvl](z)

        z = self.mid2(self.mid_temporal(self.mid1(z, e), f), e)

        bi = 0
        for k, lvl in enumerate(reversed(range(len(self.cfg.channels)))):
            for _ in range(self.cfg.blocks_per_level):
                z = self.up_blocks[bi](torch.cat([z, skips.pop()], dim=1), e)
                z = self._temporal(self.up_temporal[bi], z, f)
                bi += 1
            if lvl > 0:
                z = self.upsample[k](z)

        z = self.out_conv(F.silu(self.out_norm(z)))
        if p > 1:
            z = F.pixel_shuffle(z, p)
        return z.view(b, f, c, h, w)

    @staticmethod
    def _temporal(layer: nn.Module, z: torch.Tensor, n_frames: int) -> torch.Tensor:
        return z if isinstance(layer, nn.Identity) else layer(z, n_frames)
