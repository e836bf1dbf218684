"""The reward head r_hat_{t+i} = MLP(s_hat_{t+i}, a_{t+i}) (paper eq. reward-gamma-predict).

- State: s_hat_{t+i} = state_encoder(frames t+i-P .. t+i), i = 1..H: for every future step the
  encoder sees the P+1 most recent frames of the clip (real context first, then the imagined
  or, in training, the recorded future frames). The reward of step i is paired with the state
  *after* that step, the frame where a collision or a lane offset becomes visible.
- Action: a_{t+i} = tau_i - tau_{i-1} with tau_0 = (0, 0), i.e. the paper's (Delta X, Delta Y) of
  that step in metres, two scalars. Scalars rather than the policy's 11-bin one-hot, so the head
  takes any Delta Y (continuous or binned) and does not depend on the policy's discretisation.
- State encoder: any nn.Module / callable mapping (N, P+1, 3, h, w) uint8 -> (N, state_dim), e.g.
  the policy's encoder from i2d_policy. An external encoder is used frozen (no gradients; it is not
  registered as a sub-module, so it is neither trained nor saved by the world model: pass the same
  one again when loading). Without one, a small internal conv encoder is built and trained with the
  reward loss; it encodes each frame of the clip once and reuses the features across windows.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import nn

from .config import WorldModelConfig

StateEncoder = Callable[[torch.Tensor], torch.Tensor]
"""(N, P+1, 3, h, w) uint8 frames -> (N, state_dim) float states."""


def actions_from_trajectory(trajectory: torch.Tensor) -> torch.Tensor:
    """(B, H, 2) waypoints -> (B, H, 2) per-step (Delta X, Delta Y) = tau_i - tau_{i-1}, tau_0 = 0."""
    prev = torch.cat([torch.zeros_like(trajectory[:, :1]), trajectory[:, :-1]], dim=1)
    return trajectory - prev


def window_index(n_context: int, horizon: int, device=None) -> torch.Tensor:
    """(H, P+1) clip indices of the window ending at each future frame (clip index P = current frame)."""
    return (torch.arange(1, horizon + 1, device=device)[:, None] + torch.arange(n_context, device=device)[None, :])


class FallbackStateEncoder(nn.Module):
    """Small conv encoder used when no state encoder is given: (N, P+1, 3, h, w) uint8 -> (N, state_dim)."""

    def __init__(self, n_context: int, state_dim: int, channels: int, latent_channels: int = 0):
        super().__init__()
        c = channels
        self.latent = latent_channels > 0
        if self.latent:  # frame-autoencoder latents (C, h/4, w/4), float: the pixel net without its first 4x
            self.frame_net = nn.Sequential(
                nn.Conv2d(latent_channels, 2 * c, 3, padding=1), nn.SiLU(),
                nn.Conv2d(2 * c, 2 * c, 3, stride=2, padding=1), nn.SiLU(),
                nn.AdaptiveAvgPool2d(1), nn.Flatten(),
            )
        else:
            self.frame_net = nn.Sequential(
                nn.Conv2d(3, c, 4, stride=2, padding=1), nn.SiLU(),
                nn.Conv2d(c, 2 * c, 4, stride=2, padding=1), nn.SiLU(),
                nn.Conv2d(2 * c, 2 * c, 3, stride=2, padding=1), nn.SiLU(),
                nn.AdaptiveAvgPool2d(1), nn.Flatten(),
            )
        self.feature_dim = 2 * c
        self.n_context = n_context
        self.head = nn.Sequential(nn.Linear(n_context * 2 * c, 2 * state_dim), nn.SiLU(),
                                  nn.Linear(2 * state_dim, state_dim))

    def frame_features(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, T, 3, h, w) uint8 (or, for a latent encoder, (B, T, C, h/4, w/4) latents) -> (B, T, feature_dim)."""
        b, t = frames.shape[:2]
        x = frames.flatten(0, 1)
        x = x if self.latent else x.float() / 127.5 - 1.0
        return self.frame_net(x).view(b, t, -1)

    def from_features(self, feats: torch.Tensor) -> torch.Tensor:
        """(N, P+1, feature_dim) window features -> (N, state_dim)."""
        return self.head(feats.flatten(1))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.from_features(self.frame_features(frames))


class RewardHead(nn.Module):
    """forward(clip (B, P+1+H, 3, h, w) uint8, trajectory (B, H, 2)) -> rewards (B, H)."""

    def __init__(self, cfg: WorldModelConfig, state_encoder: StateEncoder | None = None):
        super().__init__()
        self.n_context = cfg.context_frames
        self.horizon = cfg.horizon
        self.state_dim = cfg.reward.state_dim
        latent = cfg.latent.channels if cfg.space == 'latent' else 0
        if latent and state_encoder is not None:
            raise ValueError("a latent world model's heads read its latents: an external (pixel) state encoder "
                             'is not supported')
        if state_encoder is None:
            self.fallback = FallbackStateEncoder(cfg.context_frames, cfg.reward.state_dim,
                                                 cfg.reward.fallback_encoder_channels, latent)
            self._external: tuple = ()
        else:
            self.fallback = None
            self._external = (state_encoder,)  # a tuple keeps it out of parameters() and state_dict()
        h = cfg.reward.hidden
        self.mlp = nn.Sequential(nn.Linear(cfg.reward.state_dim + 2, h), nn.SiLU(), nn.Linear(h, h), nn.SiLU(),
                                 nn.Linear(h, 1))

    @property
    def external_encoder(self) -> StateEncoder | None:
        return self._external[0] if self._external else None

    def states(self, clip: torch.Tensor) -> torch.Tensor:
        """(B, P+1+K, 3, h, w) uint8 -> (B, K, state_dim): s_hat of each future step (K = H, or fewer
        for a latent model's partial imagination; latents in place of frames for a latent model)."""
        b = clip.shape[0]
        k = clip.shape[1] - self.n_context
        idx = window_index(self.n_context, k, clip.device)  # (K, P+1)
        if self.fallback is not None:
            feats = self.fallback.frame_features(clip)  # (B, F, C): each frame encoded once
            win = feats[:, idx]  # (B, H, P+1, C)
            return self.fallback.from_features(win.flatten(0, 1)).view(b, k, -1)
        windows = clip[:, idx].flatten(0, 1)  # (B*H, P+1, 3, h, w)
        with torch.no_grad():
            s = self.external_encoder(windows)
        s = torch.as_tensor(s).detach().float()
        if s.shape != (windows.shape[0], self.state_dim):
            raise ValueError(f'state encoder returned shape {tuple(s.shape)}, expected '
                             f'({windows.shape[0]}, {self.state_dim}) (config.reward.state_dim)')
        return s.to(clip.device).view(b, k, -1)

    def inputs(self, clip: torch.Tensor, trajectory: torch.Tensor) -> torch.Tensor:
        """(B, H, state_dim + 2): [s_hat, a] of each future step, what the MLP (and the termination
        head, termination_head.py) reads."""
        s = self.states(clip)  # (B, K, S)
        a = actions_from_trajectory(trajectory.to(s.dtype))[:, :s.shape[1]]  # (B, K, 2)
        return torch.cat([s, a], dim=-1)

    def predict(self, features: torch.Tensor) -> torch.Tensor:
        """(B, H, state_dim + 2) inputs -> (B, H) rewards."""
        return self.mlp(features).squeeze(-1)

    def forward(self, clip: torch.Tensor, trajectory: torch.Tensor) -> torch.Tensor:
        return self.predict(self.inputs(clip, trajectory))  # (B, H)
