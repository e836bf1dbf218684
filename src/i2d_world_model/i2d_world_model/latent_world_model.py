"""The latent world model: imagination cheaper than the simulator (issue 11), ROS-free.

    model = LatentWorldModel(config.latent())       # then model.autoencoder.load_state_dict(...) (trained first)
    loss, logs = model.loss(batch)                  # as DiffDreamer.loss
    out = model.imagine(context (B, P+1, 3, h, w) uint8, trajectory (B, H, 2), seed=0)
    out['frames'] (B, H, 3, h, w) uint8, out['rewards'], out['terminations'] (B, H), out['latents']
    model.imagine(..., n_frames=1, context_latents=z)   # what ImaginationEnv does at stride 1

Why: at stride 1 (one imagine per policy step, as the DPA trains) DiffDreamer denoises P+1+H = 15
frames of 64 x 64 twice to use one of them: 3.7 imagined policy steps/s on this project's 2-core
CPU against the simulator's ~40-58 (docs/benchmarks/world_model.md). This model changes three
things, each measured (docs/world_model_training.md, "Imagination cheaper than the simulator"):

- **Latent space**: frames are encoded by a small frozen conv autoencoder (frame_autoencoder.py,
  3 x 64 x 64 <-> C x 16 x 16, trained first on the recorded frames), as SVD and Vista do.
- **One future frame per denoiser call**: the P+1 context latents are stacked on the channels of
  the one noisy latent (DIAMOND's layout; the network is `video_unet.VideoUNet` with one frame,
  the P past latents and the guide as its guide channels, the current latent as its `current`),
  conditioned on that step's own motion (Delta X, Delta Y) = tau_{i+1} - tau_i, as the
  autoregressive baseline is. `imagine` rolls it out H times in latent space (no decode in between);
  `n_frames=1` stops after the first, all that stride-1 imagination uses.
- **Frames k > 1** (`config.future_frames`): 'rollout' makes each from the frames imagined before
  it (autoregressive); 'direct' makes frame k from the recorded context and the trajectory's pose
  at k (the offset is read off that pose: the waypoint and the warp to it), none depending on
  another, as DiffDreamer's joint frames; trained on offsets k = 1..H. Frame 1 is the same call.
- **One Euler step** (EDM's sigma_max -> 0 jump; the default preset measured 2 vs 1 steps within
  0.05 dB, docs/world_model_training.md "Sampler steps").

The plan-warp guide (plan_warp.py) is applied in latent space: the current latent warped (bilinear)
to the pose of that step's motion (plan_warp.relative_poses), with its validity mask, at the latent
resolution (the camera's intrinsics scaled to h/4 x w/4). The reward and termination heads read the
latents (reward_head.FallbackStateEncoder with `latent_channels`), so imagination decodes only the
frames it returns. Training (`loss`): per clip one step j in [0, H) is drawn, latents j .. j+P+1 are
the context and the target (the autoregressive baseline's scheme); the heads train on all H
recorded windows' latents. Classifier-free guidance is not implemented (edm.guidance_scale must be 1).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from .checkpoint import shipped_model_file
from .config import WorldModelConfig, latent
from .edm import Denoiser, sample, sample_training_sigma
from .frame_autoencoder import FrameAutoencoder
from .losses import world_model_loss
from .plan_warp import PlanWarp, poses_from_waypoints, relative_poses
from .reward_head import StateEncoder, actions_from_trajectory
from .video_unet import VideoUNet
from .world_model import WorldModelBase, eval_mode, make_generator


def pose_in_frame(pose: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """(..., 3) poses (x, y, yaw) -> the same poses expressed in the frame of the (..., 3) poses `ref`."""
    d = pose[..., :2] - ref[..., :2]
    c, s = torch.cos(ref[..., 2]), torch.sin(ref[..., 2])
    dyaw = pose[..., 2] - ref[..., 2]
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1],
                        torch.atan2(torch.sin(dyaw), torch.cos(dyaw))], dim=-1)


class LatentWorldModel(WorldModelBase):
    """One latent frame per sampler run, context stacked on channels; `loss` / `imagine` as DiffDreamer's."""

    kind = 'latent'
    imagines_latents = True
    """ImaginationEnv keeps a latent window beside the frames and asks for `stride` frames only."""

    def __init__(self, config: WorldModelConfig | None = None, state_encoder: StateEncoder | None = None):
        cfg = config if config is not None else latent()
        if cfg.space != 'latent':
            raise ValueError(f"LatentWorldModel needs config.space 'latent', got {cfg.space!r}")
        super().__init__(cfg, state_encoder)
        c, lh, lw = cfg.latent_shape
        self.autoencoder = FrameAutoencoder(cfg.latent)
        for p in self.autoencoder.parameters():
            p.requires_grad_(False)   # trained first (frame_autoencoder.py), frozen here
        self.warp = PlanWarp(cfg.warp, lh, lw) if cfg.plan_warp else None
        self.n_guide = c * cfg.past_frames + (c + 1 if cfg.plan_warp else 0)
        net = VideoUNet(cfg.unet, n_frames=1, horizon=1, traj_dim=cfg.trajectory.embed_dim, in_channels=c,
                        guide_channels=self.n_guide)
        self.denoiser = Denoiser(net, cfg.edm)
        self._add_termination_head()

    def train(self, mode: bool = True):
        super().train(mode)
        self.autoencoder.eval()   # frozen: always in eval mode
        return self

    # ------------------------------------------------------------------------------ latents
    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, T, 3, h, w) uint8 -> (B, T, C, h/4, w/4) latents (no gradient)."""
        b, t = frames.shape[:2]
        with torch.no_grad():
            return self.autoencoder.encode(frames.flatten(0, 1)).view(b, t, *self.config.latent_shape)

    def decode_latents(self, z: torch.Tensor) -> torch.Tensor:
        """(B, T, C, h/4, w/4) latents -> (B, T, 3, h, w) uint8 frames."""
        b, t = z.shape[:2]
        with torch.no_grad():
            return self.autoencoder.frames(z.flatten(0, 1)).view(b, t, *self.config.frame_shape)

    def heads(self, clip: torch.Tensor, trajectory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """As WorldModelBase.heads, on a latent clip (B, P+1+K, C, h/4, w/4) or a uint8 frame clip (encoded first)."""
        if clip.dtype == torch.uint8:
            clip = self.encode_frames(clip)
        return super().heads(clip, trajectory)

    # ------------------------------------------------------------------------------ denoiser
    def _denoise(self, noisy: torch.Tensor, sigma: torch.Tensor, ctx: torch.Tensor, emb: torch.Tensor,
                 motion: torch.Tensor | None, keep: torch.Tensor | None = None) -> torch.Tensor:
        """D(noisy (B, 1, C, h, w); sigma (B, 1)) given the context latents (B, P+1, C, h, w), the step's
        trajectory embedding (B, 1, D) and motion (B, 1, 3) -> (B, 1, C, h, w)."""
        cur = ctx[:, -1]
        parts = [ctx[:, :-1].flatten(1, 2)]  # (B, P*C, h, w): the past, stacked on channels
        if self.warp is not None:
            g = self.warp.warp(cur, motion)[:, 0]  # (B, C+1, h, w): warped current latent, mask
            if keep is not None:
                g = g * keep.to(g.dtype).view(-1, 1, 1, 1)   # dropped trajectory: the null guide
            parts.append(g)
        guide = torch.cat(parts, dim=1).unsqueeze(1)  # (B, 1, G, h, w)
        return self.denoiser(noisy, sigma, cur, emb, guide)

    def _motion(self, traj: torch.Tensor) -> torch.Tensor | None:
        return relative_poses(self.warp.poses(traj)) if self.warp is not None else None

    def loss(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """L_M on one randomly chosen step per clip (batch as DiffDreamer.loss, optionally with
        'latents' (B, P+1+H, C, h/4, w/4), the frames' latents: then they are not encoded), in latent space."""
        cfg = self.config
        n_ctx = cfg.context_frames
        frames = self._frames(batch['frames'], cfg.clip_frames, "batch['frames']")
        b = frames.shape[0]
        traj = self._trajectory(batch['trajectory'], b)
        if batch.get('latents') is not None:   # encoded once up front (LatentClips)
            z = torch.as_tensor(batch['latents']).to(device=self.device, dtype=torch.float32)
            if tuple(z.shape) != (b, cfg.clip_frames, *cfg.latent_shape):
                raise ValueError(f"batch['latents'] must have shape {(b, cfg.clip_frames, *cfg.latent_shape)}, "
                                 f'got {tuple(z.shape)}')
        else:
            z = self.encode_frames(frames)  # (B, F, C, h, w)
        rows = torch.arange(b, device=z.device)
        if cfg.future_frames == 'direct':   # offset k = 1..H (k = 1 a third of the time) from a window at j
            hz = cfg.horizon
            k = torch.where(torch.rand(b, device=z.device) < 1 / 3, torch.ones(b, dtype=torch.long, device=z.device),
                            torch.randint(2, hz + 1, (b,), device=z.device)) if hz > 1 else \
                torch.ones(b, dtype=torch.long, device=z.device)
            j = (torch.rand(b, device=z.device) * (hz - k + 1)).long().clamp(max=hz - k)
            idx = torch.cat([j[:, None] + torch.arange(n_ctx, device=z.device)[None, :], (j + n_ctx - 1 + k)[:, None]], 1)
            win = z[rows[:, None], idx]  # (B, P+2, ...): the window's context and frame j+P+k
            poses = poses_from_waypoints(traj, cfg.warp.heading_lag_m)
            poses = torch.cat([torch.zeros_like(poses[:, :1]), poses], dim=1)  # pose 0 = the origin
            rel = pose_in_frame(poses[rows, j + k], poses[rows, j])[:, None]  # (B, 1, 3): target in frame j
            step = rel[..., :2]
            motion = rel if self.warp is not None else None
        else:
            j = torch.randint(0, cfg.horizon, (b,), device=z.device)
            win = z[rows[:, None], j[:, None] + torch.arange(n_ctx + 1, device=z.device)[None, :]]  # (B, P+2, ...)
            step = actions_from_trajectory(traj)[rows, j][:, None]  # (B, 1, 2)
            motion = self._motion(traj)
            motion = motion[rows, j][:, None] if motion is not None else None
        sigma = sample_training_sigma(b, cfg.edm, device=z.device)
        target = win[:, n_ctx:]
        noisy = target + sigma.view(-1, 1, 1, 1, 1) * torch.randn_like(target)
        keep = self.traj_embed.sample_keep(b, z.device)
        denoised = self._denoise(noisy, sigma[:, None], win[:, :n_ctx], self.traj_embed(step, keep=keep), motion, keep)
        heads = self._head_targets(z, traj, batch)  # on all H recorded windows' latents
        loss, logs = world_model_loss(torch.cat([win[:, :n_ctx], denoised], dim=1), win, sigma, n_ctx,
                                      heads.get('reward_pred'), heads.get('reward_target'), cfg.loss,
                                      cfg.edm.sigma_data, heads.get('termination_logits'),
                                      heads.get('termination_target'))
        logs['sigma'] = sigma.mean().item()
        return loss, logs

    # ------------------------------------------------------------------------------ imagine
    @torch.no_grad()
    def imagine(self, context, trajectory, seed: int | torch.Generator | None = None, n_steps: int | None = None,
                sampler: str | None = None, return_clip: bool = False, n_frames: int | None = None,
                context_latents: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Imagine the frames and rewards that follow `context` when driving `trajectory`.

        As DiffDreamer.imagine, plus:
            n_frames: imagine only the first n_frames of the H steps (default H); the outputs then
                have n_frames along their step axis.
            context_latents: (B, P+1, C, h/4, w/4) latents of `context` (e.g. kept from the previous
                call) instead of encoding it.
        Returns also 'latents' (B, n_frames, C, h/4, w/4), the imagined latents.
        """
        cfg = self.config
        if cfg.edm.guidance_scale != 1.0:
            raise ValueError('LatentWorldModel does not implement classifier-free guidance (edm.guidance_scale 1)')
        n_ctx = cfg.context_frames
        ctx = self._frames(context, n_ctx, 'context')
        b = ctx.shape[0]
        traj = self._trajectory(trajectory, b)
        n = cfg.horizon if n_frames is None else int(n_frames)
        if not 1 <= n <= cfg.horizon:
            raise ValueError(f'n_frames must lie in [1, H = {cfg.horizon}], got {n}')
        if context_latents is None:
            z = self.encode_frames(ctx)
        else:
            z = torch.as_tensor(context_latents).to(device=self.device, dtype=torch.float32)
            if tuple(z.shape) != (b, n_ctx, *cfg.latent_shape):
                raise ValueError(f'context_latents must have shape {(b, n_ctx, *cfg.latent_shape)}, got {tuple(z.shape)}')
        gen = make_generator(seed, self.device)
        direct = cfg.future_frames == 'direct'
        if direct:   # frame i from the context and pose i in the current frame (the trajectory's own frame)
            steps = traj
            motion = poses_from_waypoints(traj, cfg.warp.heading_lag_m) if self.warp is not None else None
        else:        # frame i from the frames before it and the motion of step i
            steps = actions_from_trajectory(traj)
            motion = self._motion(traj)
        new = []
        with eval_mode(self):
            lat = z
            for i in range(n):
                win = z if direct else lat[:, -n_ctx:]
                emb = self.traj_embed(steps[:, i:i + 1])
                mot = motion[:, i:i + 1] if motion is not None else None

                def fn(clip, sig, win=win, emb=emb, mot=mot):
                    out = self._denoise(clip[:, n_ctx:], sig[:, n_ctx:], win, emb, mot)
                    return torch.cat([win, out], dim=1)
                x = sample(fn, win, 1, cfg.edm, gen, n_steps, sampler)[:, -1:]
                new.append(x)
                lat = torch.cat([win, x], dim=1)
            latents = torch.cat(new, dim=1)  # (B, n, C, h, w)
            rewards, logits = self.heads(torch.cat([z, latents], dim=1), traj)
            frames = self.decode_latents(latents)
        out = {'frames': frames, 'rewards': rewards.float(), 'latents': latents}
        if logits is not None:
            out['terminations'] = torch.sigmoid(logits.float())
        if return_clip:
            out['clip'] = torch.cat([ctx, frames], dim=1)
        return out


class LatentClips(torch.utils.data.Dataset):
    """A BagClipDataset whose items also carry 'latents' (F, C, h/4, w/4): every recorded frame of its
    bags encoded once, up front, by the model's frozen autoencoder (train_world_model --model latent:
    encoding the 15 frames of every clip at every step would cost several times the denoiser's step).
    Same clips, same order, same 'frames' as the wrapped dataset."""

    def __init__(self, ds, model: LatentWorldModel, batch: int = 256):
        from .dataset import resize_frames
        self.ds = ds
        self.latents = []
        for s in ds.steps:
            frames = torch.from_numpy(np.ascontiguousarray(resize_frames(s.frames, ds.size).transpose(0, 3, 1, 2)))
            z = [model.encode_frames(frames[i:i + batch].unsqueeze(0).to(model.device))[0].cpu()
                 for i in range(0, len(frames), batch)]
            self.latents.append(torch.cat(z) if z else torch.zeros(0, *model.config.latent_shape))

    def __len__(self) -> int:
        return len(self.ds)

    def __getattr__(self, name):   # the wrapped dataset's attributes (index, steps, clip, ...)
        if name == 'ds':
            raise AttributeError(name)
        return getattr(self.ds, name)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        item = self.ds[i]
        b, t = self.ds.index[i]
        item['latents'] = self.latents[b][torch.from_numpy(self.ds.rows(b, t))]
        return item


SHIPPED_LATENT_MODEL = Path('models') / 'latent_default.pt'
"""The shipped latent world model, relative to the package's share folder (and to src/i2d_world_model/)."""


def shipped_latent_checkpoint() -> Path:
    """The installed share folder's ``models/latent_default.pt``, else the source tree's (returned
    even where no file is; the caller reports it)."""
    return shipped_model_file(SHIPPED_LATENT_MODEL)


def load_shipped_latent_model(map_location='cpu') -> LatentWorldModel:
    """The shipped latent world model (models/README.md), e.g. for
    ``ImaginationPolicyEnv(load_shipped_latent_model(), contexts, n_envs, action_space, ...)``."""
    return LatentWorldModel.load(shipped_latent_checkpoint(), map_location=map_location).eval()
