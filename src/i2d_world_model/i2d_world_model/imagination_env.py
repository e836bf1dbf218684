"""A gym-like, batched environment inside a world model (DIAMOND's WorldModelEnv pattern).

    env = ImaginationEnv(model, stride=1, seed=0)
    obs = env.reset(context_frames)            # (N, P+1, 3, h, w) uint8, oldest first
    obs, reward, info = env.step(trajectory)   # trajectory (N, H, 2) from the policy

Each `step` imagines H frames and rewards for the given trajectories, then advances `stride`
policy steps (default 1, as the paper's DPA training does): the first `stride` imagined frames
slide into the rolling window of the P+1 most recent frames, and the reward is the sum of their
predicted rewards. The other H - stride imagined frames are discarded (they stay in `info`).

A latent world model (`imagines_latents`, latent_world_model.py) is asked for the first `stride`
frames only (`n_frames`), and the env keeps the latents of its window beside the frames
(`latents`, passed back as `context_latents`), so a step encodes nothing and decodes only the
frames it keeps; `info['frames']` then holds those `stride` frames.

Works with any world model that has `config` (context_frames, horizon) and
`imagine(context, trajectory, seed, n_steps) -> {'frames', 'rewards'[, 'terminations']}`:
DiffDreamer and the autoregressive baseline. The DPA's trainer talks to it through
`imagination_policy_env.ImaginationPolicyEnv`, which puts the trainer's `PolicyEnv` protocol (bins,
termination flags, automatic resets from recorded contexts) in front of it.
"""

from __future__ import annotations

from typing import Any, Protocol

import torch

from .world_model import make_generator


class ImaginingModel(Protocol):
    config: Any

    def imagine(self, context, trajectory, seed=None, n_steps=None) -> dict[str, torch.Tensor]: ...


class ImaginationEnv:
    """Batched imagination rollouts over N parallel episodes.

    Args:
        model: a world model (see module docstring); used in eval mode without gradients.
        stride: policy steps advanced per `step`, 1 <= stride <= H.
        seed: seeds the env's own torch.Generator at construction (None: torch's global RNG);
            `reset(seed=...)` reseeds it. One generator drives all steps, so an episode with the same
            seed, context and trajectories is reproduced exactly.
        n_steps: sampler steps per imagine (None: the model's config).
        episode_length: policy steps after which info['truncated'] becomes True (None: never).
    """

    def __init__(self, model: ImaginingModel, stride: int = 1, seed: int | None = None, n_steps: int | None = None,
                 episode_length: int | None = None):
        hz = model.config.horizon
        if not 1 <= stride <= hz:
            raise ValueError(f'stride must lie in [1, H={hz}], got {stride}')
        if episode_length is not None and episode_length < 1:
            raise ValueError('episode_length must be >= 1 or None')
        self.model = model
        self.stride = stride
        self.n_steps = n_steps
        self.episode_length = episode_length
        self.n_context = model.config.context_frames
        self.horizon = hz
        self._device = next(model.parameters()).device if hasattr(model, 'parameters') else torch.device('cpu')
        self.generator = make_generator(seed, self._device) if seed is not None else None
        self.window: torch.Tensor | None = None
        self.latents: torch.Tensor | None = None
        """(N, P+1, C, h/4, w/4) latents of the window (latent world models only, else None)."""
        self.t = 0

    def reset(self, context_frames, seed: int | None = None) -> torch.Tensor:
        """Start N episodes from recorded context frames (N, P+1, 3, h, w) uint8; returns a copy of the window."""
        frames = torch.as_tensor(context_frames)
        if frames.dim() != 5 or frames.shape[1] != self.n_context or frames.dtype != torch.uint8:
            raise ValueError(f'context_frames must be (N, {self.n_context}, 3, h, w) uint8, '
                             f'got {tuple(frames.shape)} {frames.dtype}')
        if seed is not None:
            self.generator = make_generator(seed, self._device)
        self.window = frames.to(self._device).clone()
        self.latents = self._encode(self.window)
        self.t = 0
        return self.window.clone()

    @property
    def latent(self) -> bool:
        """The model imagines in latent space and keeps a latent window (latent_world_model.py)."""
        return bool(getattr(self.model, 'imagines_latents', False))

    def _encode(self, frames: torch.Tensor) -> torch.Tensor | None:
        return self.model.encode_frames(frames) if self.latent else None

    def restart(self, i: int, context_frames, latents: torch.Tensor | None = None) -> None:
        """Replace episode i's window by new context frames (P+1, 3, h, w) uint8 (an automatic reset);
        latents: their latents, else encoded here (latent models)."""
        frames = torch.as_tensor(context_frames).to(self._device)
        self.window[i] = frames
        if self.latents is not None:
            self.latents[i] = self._encode(frames[None])[0] if latents is None else latents.to(self.latents.device)

    def step(self, trajectory) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
        """Imagine H frames for the (N, H, 2) trajectories, advance `stride` steps.

        Returns:
            window: (N, P+1, 3, h, w) uint8, the P+1 most recent frames after advancing.
            reward: (N,) float32, sum of the predicted rewards of the advanced steps.
            info: {'frames': (N, H, 3, h, w) all imagined frames, 'rewards': (N, H),
                   't': policy steps since reset, 'truncated': bool[, 'terminations': (N, H) the
                   termination head's probabilities, where the model has one]}.
        """
        if self.window is None:
            raise RuntimeError('call reset() before step()')
        if self.latent:
            out = self.model.imagine(self.window, trajectory, seed=self.generator, n_steps=self.n_steps,
                                     n_frames=self.stride, context_latents=self.latents)
            self.latents = torch.cat([self.latents, out['latents'][:, :self.stride]],
                                     dim=1)[:, -self.n_context:].contiguous()
        else:
            out = self.model.imagine(self.window, trajectory, seed=self.generator, n_steps=self.n_steps)
        frames, rewards = out['frames'], out['rewards']
        self.window = torch.cat([self.window, frames[:, :self.stride]], dim=1)[:, -self.n_context:].contiguous()
        reward = rewards[:, :self.stride].sum(dim=1)
        self.t += self.stride
        truncated = self.episode_length is not None and self.t >= self.episode_length
        info = {'frames': frames, 'rewards': rewards, 't': self.t, 'truncated': truncated}
        if out.get('terminations') is not None:
            info['terminations'] = out['terminations']
        return self.window.clone(), reward, info
