"""The one-step autoregressive baseline for the fidelity study (the "RSSM-like" rollout the paper argues against).

Same building blocks and the same config as DiffDreamer, so the comparison isolates one thing:
imagining H frames at once versus one frame at a time. The network is the same video U-Net on a
clip of P+1 context frames plus ONE noisy frame, conditioned on one waypoint; `imagine` rolls it
out H times, each imagined frame (rounded to uint8, as a recorded frame would be) sliding into the
next step's context. The same EDM training noise, sampler (n_steps per frame, so H times the
network calls of DiffDreamer per imagine, each on P+2 instead of P+1+H frames), loss terms and
reward head are used. Measured at the default preset (2 CPU threads): 1.67 M parameters,
0.67-0.76 s per imagine at batch 1, about 5x DiffDreamer's.

- Waypoint of a step: the step's own (Delta X, Delta Y) = tau_{j+1} - tau_j, i.e. the next
  waypoint expressed relative to the frame being extended (translation only, the convention of
  the trajectory's cumulative Delta Y).
- With `config.plan_warp`, the one future frame also gets the current frame of its window warped by
  that step's motion (plan_warp.relative_poses of the trajectory's poses: translation and turn).
- Training: for each clip, one step j in [0, H) is drawn uniformly; frames j .. j+P+1 of the clip
  are the context and the target. With one future frame L_dynamics is 0 (losses.py). The reward
  head (and the termination head) are trained exactly as DiffDreamer's, on all H recorded windows.
"""

from __future__ import annotations

from typing import Any

import torch

from .config import WorldModelConfig
from .edm import Denoiser, sample, sample_training_sigma
from .losses import world_model_loss
from .plan_warp import relative_poses
from .reward_head import StateEncoder, actions_from_trajectory
from .video_unet import VideoUNet
from .world_model import WorldModelBase, eval_mode, frames_to_float, frames_to_uint8, make_generator


class AutoregressiveWorldModel(WorldModelBase):
    """One frame per sampler run, rolled out H times; same `loss` / `imagine` interface as DiffDreamer."""

    kind = 'autoregressive'

    def __init__(self, config: WorldModelConfig | None = None, state_encoder: StateEncoder | None = None):
        super().__init__(config, state_encoder)
        cfg = self.config
        net = VideoUNet(cfg.unet, n_frames=cfg.context_frames + 1, horizon=1, traj_dim=cfg.trajectory.embed_dim,
                        guide_channels=self.guide_channels)
        self.denoiser = Denoiser(net, cfg.edm)
        self._add_termination_head()

    def loss(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """L_M on one randomly chosen step per clip (batch as DiffDreamer.loss)."""
        cfg = self.config
        n_ctx = cfg.context_frames
        frames = self._frames(batch['frames'], cfg.clip_frames, "batch['frames']")
        b = frames.shape[0]
        traj = self._trajectory(batch['trajectory'], b)
        j = torch.randint(0, cfg.horizon, (b,), device=frames.device)  # (B,) step per clip
        idx = j[:, None] + torch.arange(n_ctx + 1, device=frames.device)[None, :]  # (B, P+2)
        win = frames[torch.arange(b, device=frames.device)[:, None], idx]  # (B, P+2, 3, h, w)
        step = actions_from_trajectory(traj)[torch.arange(b, device=frames.device), j][:, None]  # (B, 1, 2)
        x = frames_to_float(win)
        sigma = sample_training_sigma(b, cfg.edm, device=x.device)
        noisy = x[:, n_ctx:] + sigma.view(-1, 1, 1, 1, 1) * torch.randn_like(x[:, n_ctx:])
        x_noisy = torch.cat([x[:, :n_ctx], noisy], dim=1)
        sig = torch.cat([sigma.new_zeros(b, n_ctx), sigma[:, None]], dim=1)  # (B, P+2)
        keep = self.traj_embed.sample_keep(b, x.device)
        guide = None
        if self.warp is not None:
            motion = relative_poses(self.warp.poses(traj))[torch.arange(b, device=frames.device), j][:, None]  # (B, 1, 3)
            guide = self.guide_from_poses(x[:, n_ctx - 1], motion, keep)
        denoised = self.denoiser(x_noisy, sig, x[:, n_ctx - 1], self.traj_embed(step, keep=keep), guide)
        heads = self._head_targets(frames, traj, batch)  # on all H recorded windows, as DiffDreamer's
        loss, logs = world_model_loss(denoised, x, sigma, n_ctx, heads.get('reward_pred'), heads.get('reward_target'),
                                      cfg.loss, cfg.edm.sigma_data, heads.get('termination_logits'),
                                      heads.get('termination_target'))
        logs['sigma'] = sigma.mean().item()
        return loss, logs

    @torch.no_grad()
    def imagine(self, context, trajectory, seed: int | torch.Generator | None = None, n_steps: int | None = None,
                sampler: str | None = None, return_clip: bool = False) -> dict[str, torch.Tensor]:
        """As DiffDreamer.imagine: {'frames': (B, H, 3, h, w) uint8, 'rewards': (B, H)[, 'terminations'][, 'clip']}."""
        cfg = self.config
        ctx = self._frames(context, cfg.context_frames, 'context')
        traj = self._trajectory(trajectory, ctx.shape[0])
        steps = actions_from_trajectory(traj)  # (B, H, 2)
        motion = relative_poses(self.warp.poses(traj)) if self.warp is not None else None  # (B, H, 3)
        gen = make_generator(seed, self.device)
        clip = ctx
        with eval_mode(self):
            for i in range(cfg.horizon):
                window = frames_to_float(clip[:, -cfg.context_frames:])
                guide = None if motion is None else self.guide_from_poses(window[:, -1], motion[:, i:i + 1])
                fn = self.denoise_fn(window[:, -1], self.traj_embed(steps[:, i:i + 1]), guide=guide)
                new = sample(fn, window, 1, cfg.edm, gen, n_steps, sampler)[:, -1:]
                clip = torch.cat([clip, frames_to_uint8(new)], dim=1)
        return self.imagined(clip, traj, return_clip)
