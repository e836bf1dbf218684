"""EfficientNet-B0 (Tan & Le, 2019) as a frame feature extractor, written from the paper.

The network is the B0 table of the paper: a 3x3 stride-2 stem, seven stages of MBConv blocks
(inverted bottleneck: 1x1 expansion, depthwise kxk convolution, squeeze-and-excitation, 1x1
linear projection, identity skip when shapes allow), a 1x1 head convolution to 1280 channels and
global average pooling. Swish (SiLU) everywhere, BatchNorm after every convolution, optional
stochastic depth on the residual branches, rate growing linearly with depth.

``width_mult`` and ``depth_mult`` scale channels (rounded to multiples of 8) and block repeats
(rounded up) exactly as the compound scaling of the paper does; 1.0/1.0 is B0. Tests use tiny
multipliers. No pretrained weights exist here (NOTES.md section 5): everything trains from scratch.

The total stride is 32, so an input of 32x32 or more ends in at least one spatial cell; any size
works because the pooling is global.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

# One row per stage of EfficientNet-B0 (paper, Table 1):
# (expand ratio, kernel size, stride of the first block, output channels, repeats)
B0_STAGES: tuple[tuple[int, int, int, int, int], ...] = (
    (1, 3, 1, 16, 1),
    (6, 3, 2, 24, 2),
    (6, 5, 2, 40, 2),
    (6, 3, 2, 80, 3),
    (6, 5, 1, 112, 3),
    (6, 5, 2, 192, 4),
    (6, 3, 1, 320, 1),
)
B0_STEM_CHANNELS = 32
B0_HEAD_CHANNELS = 1280


@dataclass
class EfficientNetConfig:
    """Architecture of the EfficientNet feature extractor (B0 when both multipliers are 1.0)."""

    width_mult: float = 1.0
    """Channel multiplier of every layer (stem, stages, head); channels are rounded to multiples of 8."""
    depth_mult: float = 1.0
    """Multiplier of the number of blocks per stage (rounded up)."""
    se_ratio: float = 0.25
    """Squeeze-excitation bottleneck width as a fraction of the block's *input* channels."""
    drop_path_rate: float = 0.0
    """Stochastic depth rate of the last block (linearly less for earlier ones); the paper uses 0.2."""
    bn_momentum: float = 0.1
    """BatchNorm running-statistics momentum (PyTorch convention)."""
    bn_eps: float = 1e-3
    """BatchNorm epsilon (the paper's TensorFlow value)."""


def round_channels(channels: int, width_mult: float, divisor: int = 8) -> int:
    """Scale a channel count and round it to a multiple of ``divisor``, never dropping below 90%."""
    scaled = channels * width_mult
    rounded = max(divisor, int(scaled + divisor / 2) // divisor * divisor)
    if rounded < 0.9 * scaled:
        rounded += divisor
    return int(rounded)


def round_repeats(repeats: int, depth_mult: float) -> int:
    """Scale the number of blocks of a stage, rounding up."""
    return int(math.ceil(depth_mult * repeats))


class ConvBNAct(nn.Sequential):
    """Conv2d (no bias) + BatchNorm + optional SiLU."""

    def __init__(self, c_in: int, c_out: int, kernel: int, stride: int = 1, groups: int = 1,
                 act: bool = True, cfg: EfficientNetConfig | None = None) -> None:
        cfg = cfg or EfficientNetConfig()
        layers: list[nn.Module] = [
            nn.Conv2d(c_in, c_out, kernel, stride, padding=kernel // 2, groups=groups, bias=False),
            nn.BatchNorm2d(c_out, eps=cfg.bn_eps, momentum=cfg.bn_momentum),
        ]
        if act:
            layers.append(nn.SiLU(inplace=True))
        super().__init__(*layers)


class SqueezeExcite(nn.Module):
    """Channel attention: global pool -> 1x1 reduce -> SiLU -> 1x1 expand -> sigmoid gate."""

    def __init__(self, channels: int, squeezed: int) -> None:
        super().__init__()
        self.reduce = nn.Conv2d(channels, squeezed, 1)
        self.expand = nn.Conv2d(squeezed, channels, 1)
        self.act = nn.SiLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C, h, w)
        s = x.mean(dim=(2, 3), keepdim=True)  # (B, C, 1, 1)
        s = self.expand(self.act(self.reduce(s)))
        return x * torch.sigmoid(s)


class DropPath(nn.Module):
    """Stochastic depth: drop the whole residual branch of a sample with probability ``p``."""

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = float(p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = 1.0 - self.p
        mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
        return x * mask / keep


class MBConv(nn.Module):
    """Mobile inverted bottleneck block with squeeze-excitation (MBConv1 / MBConv6)."""

    def __init__(self, c_in: int, c_out: int, expand: int, kernel: int, stride: int,
                 drop_path: float, cfg: EfficientNetConfig) -> None:
        super().__init__()
        mid = c_in * expand
        layers: list[nn.Module] = []
        if expand != 1:
            layers.append(ConvBNAct(c_in, mid, 1, cfg=cfg))
        layers.append(ConvBNAct(mid, mid, kernel, stride, groups=mid, cfg=cfg))  # depthwise
        if cfg.se_ratio > 0:
            layers.append(SqueezeExcite(mid, max(1, int(c_in * cfg.se_ratio))))
        layers.append(ConvBNAct(mid, c_out, 1, act=False, cfg=cfg))  # linear projection
        self.block = nn.Sequential(*layers)
        self.use_residual = stride == 1 and c_in == c_out
        self.drop_path = DropPath(drop_path) if self.use_residual else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.block(x)
        if self.use_residual:
            out = x + self.drop_path(out)
        return out


class EfficientNet(nn.Module):
    """EfficientNet trunk: images (B, 3, H, W) float, normalised -> pooled features (B, out_dim)."""

    def __init__(self, cfg: EfficientNetConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or EfficientNetConfig()
        stem = round_channels(B0_STEM_CHANNELS, cfg.width_mult)
        self.stem = ConvBNAct(3, stem, 3, stride=2, cfg=cfg)

        stages = [(e, k, s, round_channels(c, cfg.width_mult), round_repeats(r, cfg.depth_mult))
                  for e, k, s, c, r in B0_STAGES]
        n_blocks = sum(r for *_, r in stages)
        blocks: list[nn.Module] = []
        c_in, index = stem, 0
        for expand, kernel, stride, c_out, repeats in stages:
            for j in range(repeats):
                rate = cfg.drop_path_rate * index / max(1, n_blocks - 1)
                blocks.append(MBConv(c_in, c_out, expand, kernel, stride if j == 0 else 1, rate, cfg))
                c_in, index = c_out, index + 1
        self.blocks = nn.Sequential(*blocks)
        self.out_dim = round_channels(B0_HEAD_CHANNELS, cfg.width_mult)
        self.head = ConvBNAct(c_in, self.out_dim, 1, cfg=cfg)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode='fan_out', nonlinearity='relu')
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, 3, H, W)
        x = self.stem(x)  # (B, C0, H/2, W/2)
        x = self.blocks(x)  # (B, C7, H/32, W/32)
        x = self.head(x)  # (B, out_dim, H/32, W/32)
        return x.mean(dim=(2, 3))  # (B, out_dim)
