"""DiffDreamer: the video-diffusion world model of Imagine-2-Drive (paper section III-B), ROS-free.

    model = DiffDreamer(config.default(), state_encoder=None)
    loss, logs = model.loss({'frames': (B, P+1+H, 3, h, w) uint8,
                             'trajectory': (B, H, 2) float, 'rewards': (B, H) float,
                             'terminations': (B, H) 0/1})        # rewards, terminations optional
    out = model.imagine(context (B, P+1, 3, h, w) uint8, trajectory (B, H, 2), seed=0)
    out['frames'] (B, H, 3, h, w) uint8, out['rewards'] (B, H) float32,
    out['terminations'] (B, H) float32 probabilities (only with a termination head)
    model.save(path); DiffDreamer.load(path)

One clip of P+1+H frames is denoised at once (all H futures together, no one-step rollout): the
P+1 clean context frames sit at noise level 0 and are restored before every sampler step, the
current frame is concatenated on channels to every frame, and the trajectory's Fourier embedding
steers every frame through adaptive GroupNorm (video_unet.py). With `config.plan_warp` each future
frame also gets the current frame warped to the trajectory's camera pose there, and its mask, as
input channels (plan_warp.py). EDM preconditioning and the few-step sampler are in edm.py, the
loss terms in losses.py, the reward head in reward_head.py, the termination head (not in the
paper; `config.termination_head`, absent from checkpoints written before it) in termination_head.py.

Pixel space, decided by measurement (`python -m i2d_world_model.bench`; torch 2.13 CPU, 2 threads
of this project's shared 2-core Xeon; other jobs shared the cores, so the figures are the min over
repeats, cross-checked as process CPU time / 2; medians under load ran 1.1x to 10x higher):

- default preset, pixel space 64x64 (2x2 patches -> U-Net at 32/16/8): 1.70 M parameters,
  5.3 GFLOP per denoiser call on the 15-frame clip, 40-45 ms per call; imagine H = 9 with 3 Euler
  steps + reward head: 125-150 ms at batch 1 (budget 250 ms), 1.1 s at batch 8 (~7.4 imagines/s;
  larger batches barely raise throughput on 2 cores). Training step (AdamW, batch 8):
  135-150 ms per clip, i.e. ~25 k clips per hour.
- latent alternative (untrained f = 4 conv autoencoder 3x64x64 <-> 4x16x16, 0.1 M parameters, and a
  3.0 M-parameter U-Net at 16x16): 106-109 ms for the same imagine.
- the autoregressive baseline (autoregressive.py) at the default preset: 0.67-0.76 s per imagine.
- the default preset imagines with 2 Euler steps since 2026-12-14 (the figures above are for 3;
  a node request 174 ms p50 at 2 steps against 242-251 ms at 3, docs/benchmarks/world_model.md).
- the plan-warp guide (on in the default preset since 2026-12-14): 2.1-2.6 ms per imagine at batch
  1, and the imagine 1.01x (bf16) / 0.99x (fp32) the time of the same network without it (medians
  of alternating calls, one thread, idle: `python -m i2d_world_model.bench --plan-warp-cost
  [--bf16] --threads 1`; 125.7 / 127.3 ms bf16, 2 steps).
(Superseded for imagination at stride 1, where only one of the H frames is used: the latent model
of latent_world_model.py, one latent frame per call, is what makes imagination cheaper than the
simulator; docs/world_model_training.md. The reasoning of 2026-12-13 follows.)
Pixel space is within budget, and the ~25 % the latent variant saves does not pay for its costs:
a second model to train first, its reconstruction error as a ceiling on fidelity
(at 64x64 a distant car is a few pixels, what f = 4 blurs first), and Vista's high-pass structure
loss acting on latents instead of images. DIAMOND makes the same choice at 64x64.
Synthetic check (16x16 scrolling textures steered by the trajectory; a 16x16 config with
channels (16, 32), 800 steps of batch 16): imagined MSE (uint8 units) per
future step 58 -> 500 vs 144 -> 4056 for copying the current frame; with the mirrored trajectory it
is 2-4x worse than with the true one; the autoregressive baseline starts lower (30) and ends
higher (1152), the compounding error the paper argues against.
"""

from __future__ import annotations

import contextlib
import os
from typing import Any

import numpy as np
import torch
from torch import nn

from . import checkpoint as ckpt
from .config import WorldModelConfig, default
from .edm import Denoiser, sample, sample_training_sigma
from .fourier import TrajectoryEmbedding
from .losses import head_terms, world_model_loss
from .plan_warp import GUIDE_CHANNELS, PlanWarp
from .reward_head import RewardHead, StateEncoder
from .termination_head import TerminationHead
from .video_unet import VideoUNet


def frames_to_float(frames: torch.Tensor) -> torch.Tensor:
    """uint8 [0, 255] -> float32 [-1, 1]."""
    return frames.float() / 127.5 - 1.0


def frames_to_uint8(x: torch.Tensor) -> torch.Tensor:
    """float [-1, 1] -> uint8, clamped and rounded (inverse of frames_to_float on uint8 values)."""
    return ((x.clamp(-1.0, 1.0) + 1.0) * 127.5).round().to(torch.uint8)


def make_generator(seed: int | torch.Generator | None, device) -> torch.Generator | None:
    """A torch.Generator from a seed (None: use torch's global generator)."""
    if seed is None or isinstance(seed, torch.Generator):
        return seed
    g = torch.Generator(device=device)
    g.manual_seed(int(seed))
    return g


@contextlib.contextmanager
def eval_mode(module: nn.Module):
    """Temporarily switch to eval mode (dropout and trajectory dropout off), then restore."""
    was = module.training
    module.eval()
    try:
        yield
    finally:
        module.train(was)


class WorldModelBase(nn.Module):
    """Shared parts of DiffDreamer and the autoregressive baseline: validation, reward head, checkpoints."""

    kind = 'base'

    def __init__(self, config: WorldModelConfig | None, state_encoder: StateEncoder | None):
        super().__init__()
        self.config = config if config is not None else default()
        self.traj_embed = TrajectoryEmbedding(self.config.trajectory)
        self.reward_head = RewardHead(self.config, state_encoder)
        cfg = self.config
        self.warp = PlanWarp(cfg.warp, cfg.image_height, cfg.image_width) if cfg.plan_warp else None
        self.termination_head: TerminationHead | None = None  # built last by the subclass (_add_termination_head)

    def _add_termination_head(self) -> None:
        """Build the termination head (config.termination_head) after every other module, so that a
        seeded init of the rest is the one it was before the head existed."""
        self.termination_head = TerminationHead(self.config) if self.config.termination_head else None

    # ------------------------------------------------------------------------------------ heads
    def heads(self, clip: torch.Tensor, trajectory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(rewards (B, H), termination logits (B, H) or None) of a clip (B, P+1+H, 3, h, w) uint8
        and its trajectory; both heads read the same features (RewardHead.inputs, computed once):
        the reward head the states and the actions, the termination head the states only
        (termination_head.py says why)."""
        x = self.reward_head.inputs(clip, trajectory)
        logits = self.termination_head(x[..., :-2]) if self.termination_head is not None else None
        return self.reward_head.predict(x), logits

    def _head_targets(self, frames: torch.Tensor, traj: torch.Tensor, batch: dict[str, Any]) -> dict[str, Any]:
        """world_model_loss's head arguments for a batch: predictions on the recorded frames (the
        heads are trained on what was recorded) for the targets the batch has ('rewards',
        'terminations'; without a termination head its targets are ignored)."""
        b = frames.shape[0]
        want_r = batch.get('rewards') is not None
        want_t = batch.get('terminations') is not None and self.termination_head is not None
        out: dict[str, Any] = {}
        if not (want_r or want_t):
            return out
        r_pred, logits = self.heads(frames, traj)
        if want_r:
            out.update(reward_pred=r_pred, reward_target=self._rewards(batch['rewards'], b))
        if want_t:
            out.update(termination_logits=logits, termination_target=self._terminations(batch['terminations'], b))
        return out

    def head_loss(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """Only the heads' terms of L_M (reward, termination) on a training batch, no denoiser call:
        to train or fine-tune the heads alone (train_world_model --heads-only). Same logs as `loss`
        (the frame terms 0)."""
        cfg = self.config
        frames = self._frames(batch['frames'], cfg.clip_frames, "batch['frames']")
        traj = self._trajectory(batch['trajectory'], frames.shape[0])
        return head_terms(**self._head_targets(frames, traj, batch), cfg=cfg.loss, device=frames.device)

    def imagined(self, clip: torch.Tensor, traj: torch.Tensor, return_clip: bool = False) -> dict[str, torch.Tensor]:
        """`imagine`'s answer for a sampled clip (B, P+1+H, 3, h, w) uint8: its future frames and the
        heads' predictions on them."""
        with eval_mode(self):
            rewards, logits = self.heads(clip, traj)
        out = {'frames': clip[:, self.config.context_frames:], 'rewards': rewards.float()}
        if logits is not None:
            out['terminations'] = torch.sigmoid(logits.float())
        if return_clip:
            out['clip'] = clip
        return out

    @property
    def guide_channels(self) -> int:
        """Per-frame guide channels of the denoiser (plan_warp.GUIDE_CHANNELS with plan_warp, else 0)."""
        return GUIDE_CHANNELS if self.warp is not None else 0

    def guide_from_poses(self, current: torch.Tensor, poses: torch.Tensor, keep: torch.Tensor | None = None
                         ) -> torch.Tensor | None:
        """The plan-warp channels of a clip of P+1+K frames, (B, P+1+K, 4, h, w), or None without plan_warp.

        Past frames: zeros; the current frame (B, 3, h, w): itself with mask 1 (pose 0 is the
        identity); future frame k: the current frame warped to poses[:, k] (B, K, 3)
        (plan_warp.PlanWarp). Samples with keep False (dropped trajectory) get zeros on their
        future frames, the null guide."""
        if self.warp is None:
            return None
        future = self.warp.warp(current, poses)  # (B, K, 4, h, w)
        if keep is not None:
            future = future * keep.to(future.dtype).view(-1, 1, 1, 1, 1)
        now = torch.cat([current, torch.ones_like(current[:, :1])], dim=1).unsqueeze(1)  # (B, 1, 4, h, w)
        past = future.new_zeros(current.shape[0], self.config.past_frames, *future.shape[2:])
        return torch.cat([past, now, future], dim=1)

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    # ------------------------------------------------------------------------------- validation
    def _frames(self, frames, n: int, name: str) -> torch.Tensor:
        t = torch.as_tensor(frames)
        c, h, w = self.config.frame_shape
        if t.dim() != 5 or tuple(t.shape[1:]) != (n, c, h, w):
            raise ValueError(f'{name} must have shape (B, {n}, {c}, {h}, {w}), got {tuple(t.shape)}')
        if t.dtype != torch.uint8:
            raise ValueError(f'{name} must be uint8 (rgb8), got {t.dtype}')
        return t.to(self.device)

    def _trajectory(self, trajectory, batch: int) -> torch.Tensor:
        t = torch.as_tensor(np.asarray(trajectory) if not torch.is_tensor(trajectory) else trajectory)
        t = t.to(device=self.device, dtype=torch.float32)
        hz = self.config.horizon
        if tuple(t.shape) != (batch, hz, 2):
            raise ValueError(f'trajectory must have shape ({batch}, {hz}, 2), got {tuple(t.shape)}')
        if not torch.isfinite(t).all():
            raise ValueError('trajectory contains NaN or inf')
        return t

    def _rewards(self, rewards, batch: int) -> torch.Tensor:
        r = torch.as_tensor(rewards).to(device=self.device, dtype=torch.float32)
        if tuple(r.shape) != (batch, self.config.horizon):
            raise ValueError(f'rewards must have shape ({batch}, {self.config.horizon}), got {tuple(r.shape)}')
        return r

    def _terminations(self, terminations, batch: int) -> torch.Tensor:
        t = torch.as_tensor(terminations).to(device=self.device, dtype=torch.float32)
        if tuple(t.shape) != (batch, self.config.horizon):
            raise ValueError(f'terminations must have shape ({batch}, {self.config.horizon}), got {tuple(t.shape)}')
        if not bool(((t == 0) | (t == 1)).all()):
            raise ValueError('terminations must be 0 or 1')
        return t

    # --------------------------------------------------------------------------------- sampling
    def denoise_fn(self, current: torch.Tensor, traj_emb: torch.Tensor, guidance_scale: float | None = None,
                   guide: torch.Tensor | None = None):
        """D(clip; sigma) for the sampler (self.denoiser), with classifier-free guidance on the trajectory
        when guidance_scale (default config.edm.guidance_scale) != 1; `guide` holds the clip's plan-warp
        channels (guide_from_poses; None: the model has none), whose unconditional branch has its
        future frames zeroed as in trajectory dropout."""
        if guidance_scale is None:
            guidance_scale = self.config.edm.guidance_scale
        extra = () if guide is None else (guide,)
        if guidance_scale == 1.0:
            return lambda clip, sig: self.denoiser(clip, sig, current, traj_emb, *extra)
        null = TrajectoryEmbedding.null_like(traj_emb)
        guides = ()
        if guide is not None:
            null_guide = guide.clone()
            null_guide[:, self.config.context_frames:] = 0
            guides = (torch.cat([guide, null_guide]),)

        def guided(clip, sig):
            both = self.denoiser(torch.cat([clip, clip]), torch.cat([sig, sig]), torch.cat([current, current]),
                                 torch.cat([traj_emb, null]), *guides)
            cond, uncond = both.chunk(2)
            return uncond + guidance_scale * (cond - uncond)
        return guided

    # ------------------------------------------------------------------------------ checkpoints
    def save(self, path: str | os.PathLike, extra: dict[str, Any] | None = None):
        """Atomic checkpoint (temporary file + os.replace); see checkpoint.py for the payload."""
        return ckpt.save_checkpoint(path, self, self.kind, self.config,
                                    self.reward_head.external_encoder is not None, extra)

    def load_weights(self, path: str | os.PathLike, map_location=None, add_guide: bool = False,
                     add_termination: bool = False) -> dict[str, Any]:
        """Load a checkpoint into this model; CheckpointError if incompatible. Returns its 'extra'.
        add_guide / add_termination: also from a checkpoint without this model's plan-warp guide /
        termination head (checkpoint.load_state); `self.parts_added_on_load` names what was added."""
        payload = ckpt.read_checkpoint(path, self.kind, map_location or self.device)
        ckpt.check_encoder(path, payload, self.reward_head.external_encoder is not None)
        self.parts_added_on_load = ckpt.load_state(self, path, payload, self.config, add_guide=add_guide,
                                                   add_termination=add_termination)
        return payload.get('extra', {})

    @classmethod
    def load(cls, path: str | os.PathLike, state_encoder: StateEncoder | None = None, map_location='cpu'):
        """Build the model from the checkpoint's own config and load its weights."""
        payload = ckpt.read_checkpoint(path, cls.kind, map_location)
        ckpt.check_encoder(path, payload, state_encoder is not None)
        model = cls(payload['config'], state_encoder=state_encoder)
        ckpt.load_state(model, path, payload, model.config)
        model.checkpoint_extra = payload.get('extra', {})
        return model.to(map_location)


class DiffDreamer(WorldModelBase):
    """Video-diffusion world model: H future frames at once from P+1 context frames and a trajectory."""

    kind = 'diffdreamer'

    def __init__(self, config: WorldModelConfig | None = None, state_encoder: StateEncoder | None = None):
        super().__init__(config, state_encoder)
        cfg = self.config
        net = VideoUNet(cfg.unet, n_frames=cfg.clip_frames, horizon=cfg.horizon, traj_dim=cfg.trajectory.embed_dim,
                        guide_channels=self.guide_channels)
        self.denoiser = Denoiser(net, cfg.edm)
        self._add_termination_head()

    def guide(self, current: torch.Tensor, trajectory: torch.Tensor,
              keep: torch.Tensor | None = None) -> torch.Tensor | None:
        """The clip's plan-warp channels for `trajectory` (guide_from_poses), None without plan_warp."""
        if self.warp is None:
            return None
        return self.guide_from_poses(current, self.warp.poses(trajectory), keep)

    def loss(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """L_M on a training batch.

        batch: 'frames' (B, P+1+H, 3, h, w) uint8 (context then recorded future),
               'trajectory' (B, H, 2) the trajectory that was driven, 'rewards' (B, H) (optional),
               'terminations' (B, H) 1 where the episode terminated in that step (optional; used
               with a termination head).
        Returns (loss, logs) as losses.world_model_loss, plus logs['sigma'] (mean training sigma).
        """
        cfg = self.config
        n_ctx = cfg.context_frames
        frames = self._frames(batch['frames'], cfg.clip_frames, "batch['frames']")
        b = frames.shape[0]
        traj = self._trajectory(batch['trajectory'], b)
        x = frames_to_float(frames)  # (B, F, 3, h, w)
        sigma = sample_training_sigma(b, cfg.edm, device=x.device)  # (B,)
        noisy_future = x[:, n_ctx:] + sigma.view(-1, 1, 1, 1, 1) * torch.randn_like(x[:, n_ctx:])
        context = x[:, :n_ctx]
        if self.training and cfg.loss.context_dropout > 0:  # a still past: the motion must come from traj
            still = torch.rand(b, device=x.device) < cfg.loss.context_dropout
            context = torch.where(still.view(-1, 1, 1, 1, 1), x[:, n_ctx - 1:n_ctx].expand_as(context), context)
        x_noisy = torch.cat([context, noisy_future], dim=1)
        sig = torch.cat([sigma.new_zeros(b, n_ctx), sigma[:, None].expand(b, cfg.horizon)], dim=1)  # (B, F)
        keep = self.traj_embed.sample_keep(b, x.device)  # trajectory dropout, shared by embedding and guide
        emb = self.traj_embed(traj, keep=keep)
        denoised = self.denoiser(x_noisy, sig, x[:, n_ctx - 1], emb, self.guide(x[:, n_ctx - 1], traj, keep))
        heads = self._head_targets(frames, traj, batch)  # trained on the recorded frames
        loss, logs = world_model_loss(denoised, x, sigma, n_ctx, heads.get('reward_pred'), heads.get('reward_target'),
                                      cfg.loss, cfg.edm.sigma_data, heads.get('termination_logits'),
                                      heads.get('termination_target'))
        logs['sigma'] = sigma.mean().item()
        return loss, logs

    @torch.no_grad()
    def imagine(self, context, trajectory, seed: int | torch.Generator | None = None, n_steps: int | None = None,
                sampler: str | None = None, return_clip: bool = False) -> dict[str, torch.Tensor]:
        """Imagine the H frames and rewards that follow `context` when driving `trajectory`.

        Args:
            context: (B, P+1, 3, h, w) uint8, oldest first; the last one is the current frame.
            trajectory: (B, H, 2) waypoints in metres (x = 1..H, y = cumulative Delta Y, + = left).
            seed: int or torch.Generator for the initial noise (same seed + same batch -> same frames).
            n_steps, sampler: override config.edm.n_sampling_steps / config.edm.sampler.
            return_clip: also return 'clip' (B, P+1+H, 3, h, w) uint8, the context as the sampler kept it.
        Returns:
            {'frames': (B, H, 3, h, w) uint8, 'rewards': (B, H) float32[, 'terminations'][, 'clip']}:
            'terminations' (B, H) float32, the probability that the episode terminates in each step
            (given that it had not before), only with a termination head.
        """
        cfg = self.config
        ctx = self._frames(context, cfg.context_frames, 'context')
        traj = self._trajectory(trajectory, ctx.shape[0])
        gen = make_generator(seed, self.device)
        with eval_mode(self):
            x_ctx = frames_to_float(ctx)
            emb = self.traj_embed(traj)
            fn = self.denoise_fn(x_ctx[:, -1], emb, guide=self.guide(x_ctx[:, -1], traj))
            clip = frames_to_uint8(sample(fn, x_ctx, cfg.horizon, cfg.edm, gen, n_steps, sampler))
        return self.imagined(clip, traj, return_clip)
