"""A small convolutional per-frame backbone, cheap enough to train end to end through PPO.

The paper's state encoder runs EfficientNet-B0 on every frame, pretrained (ViNT's). No pretrained
weights exist here, and on a 2-core CPU backpropagating PPO's loss through an EfficientNet on
every minibatch costs ~50 s per iteration (docs/dpa_training.md). This backbone is the three
convolutions of the DQN "Nature" network (Mnih et al. 2015, as stable-baselines3's ``NatureCNN``:
8x8 stride 4, 4x4 stride 2, 3x3 stride 1, ReLU) with padding so that frames of 16 x 16 and up
work, and a linear layer to ``features``: ~7 M multiply-adds per 64 x 64 frame, so the state
encoder can learn from the reward as a model-free CNN policy's encoder does.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

__all__ = ['ConvBackboneConfig', 'ConvBackbone']


@dataclass
class ConvBackboneConfig:
    """Widths of the three convolutions and of the feature vector."""

    channels: tuple[int, int, int] = (32, 64, 64)
    """Output channels of the 8x8/4, 4x4/2 and 3x3/1 convolutions."""
    features: int = 256
    """Size of the per-frame feature vector (the linear layer after the convolutions)."""

    def __post_init__(self) -> None:
        self.channels = tuple(int(c) for c in self.channels)  # type: ignore[assignment]
        if len(self.channels) != 3 or min(self.channels) < 1 or self.features < 1:
            raise ValueError(f'need three positive channel counts and features >= 1, got '
                             f'{self.channels}, {self.features}')


class ConvBackbone(nn.Module):
    """(N, 3, H, W) normalised frames -> (N, features); H and W >= 16 (multiples of 8 waste nothing)."""

    def __init__(self, cfg: ConvBackboneConfig, image_size: tuple[int, int]) -> None:
        super().__init__()
        self.cfg = cfg
        c1, c2, c3 = cfg.channels
        self.convs = nn.Sequential(
            nn.Conv2d(3, c1, 8, stride=4, padding=2), nn.ReLU(inplace=True),
            nn.Conv2d(c1, c2, 4, stride=2, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(c2, c3, 3, stride=1, padding=1), nn.ReLU(inplace=True),
            nn.Flatten())
        with torch.no_grad():
            n_flat = self.convs(torch.zeros(1, 3, *image_size)).shape[1]
        self.fc = nn.Sequential(nn.Linear(n_flat, cfg.features), nn.ReLU(inplace=True))
        self.out_dim = cfg.features
        for m in self.modules():   # orthogonal init with ReLU gain (the usual for PPO's CNNs)
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                nn.init.orthogonal_(m.weight, gain=nn.init.calculate_gain('relu'))
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(self.convs(x))
