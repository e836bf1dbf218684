"""The plan-warp guide: the current frame re-projected to where the trajectory will put the camera.

A trajectory tau (H waypoints in base_link, ~1 m apart) says where the ego will be at each of the
next H policy steps; the front camera's geometry (i2d_sim_bridge.camera: pinhole, fixed mount and
pitch, flat ground) says how the scene it sees now looks from there. For future frame k, every
pixel's ray is followed from the camera at pose k:

- below the horizon it meets the ground plane z = 0; that ground point is moved into the current
  base_link frame (pose k's rotation and translation) and projected into the current camera;
- at or above the horizon (sky, distant hills) it is a direction, which only pose k's yaw turns;

and the current frame is sampled there (bilinear). Pixels whose source lies outside the current
image or behind the camera are zero with mask 0. Traffic is treated as if painted on the road, so
cars smear; the network learns what the flat-world picture gets wrong.

Pose of step k (`poses_from_waypoints`): the position is waypoint k; the heading follows the path
with a lag: over a path segment of direction phi and length l, the heading psi moves to
phi - (phi - psi) * exp(-l / heading_lag_m), starting from psi_0 = 0 (base_link). This is
highway-env's kinematic bicycle (d psi / ds = sin(beta) / (L / 2), path direction = psi + beta) to
first order, with L / 2 = 2.5 m. On recorded exploration drives (`data/heldout_explore`, 35 clips,
odom poses) it recovers the recorded heading to a median 0.001-0.002 rad at every step; taking the
segment's direction as the heading (heading_lag_m = 0) is off by 0.1-0.18 rad, the car's slip.

Why: a trajectory given only as a Fourier vector through adaptive normalisation (the paper's
conditioning, kept) was ignored by the denoiser at this project's training budget: left and right
plans gave the same futures (docs/world_model_training.md). The warped frame puts the plan's
effect into pixel-aligned input channels of every future frame. Enabled by
`WorldModelConfig.plan_warp`; measured on its own as a no-learning predictor in evaluate_fidelity.

    warp = PlanWarp(config.PlanWarpConfig(), 64, 64)
    guide = warp(current (B, 3, h, w) in [-1, 1], trajectory (B, H, 2))   # (B, H, 4, h, w): rgb, mask
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from i2d_sim_bridge.camera import CameraConfig, PinholeCamera

from .config import PlanWarpConfig

GUIDE_CHANNELS = 4
"""Channels of the guide per frame: the warped current frame (3) and its validity mask (1)."""


def poses_from_waypoints(trajectory: torch.Tensor, heading_lag_m: float = 2.5) -> torch.Tensor:
    """(B, H, 2) waypoints (x, y) in base_link -> (B, H, 3) poses (x, y, yaw) of the ego there."""
    start = torch.zeros_like(trajectory[:, :1])
    seg = torch.diff(torch.cat([start, trajectory], dim=1), dim=1)  # (B, H, 2): segment into waypoint k
    phi = torch.atan2(seg[..., 1], seg[..., 0])
    if heading_lag_m <= 0:
        yaw = phi
    else:
        keep = torch.exp(-seg.norm(dim=-1) / heading_lag_m)  # share of the heading gap left after the segment
        psi = torch.zeros_like(phi[:, 0])
        out = []
        for k in range(phi.shape[1]):
            d = phi[:, k] - psi
            gap = torch.atan2(torch.sin(d), torch.cos(d))
            psi = phi[:, k] - gap * keep[:, k]
            out.append(psi)
        yaw = torch.stack(out, dim=1)
    return torch.cat([trajectory, yaw.unsqueeze(-1)], dim=-1)


def relative_poses(poses: torch.Tensor) -> torch.Tensor:
    """(B, H, 3) poses in the frame of step 0 -> (B, H, 3): pose k expressed in the frame of pose k-1
    (pose 0 = the origin), i.e. one policy step's motion at a time (the autoregressive model's)."""
    prev = torch.cat([torch.zeros_like(poses[:, :1]), poses[:, :-1]], dim=1)
    d = poses[..., :2] - prev[..., :2]
    c, s = torch.cos(prev[..., 2]), torch.sin(prev[..., 2])
    dyaw = poses[..., 2] - prev[..., 2]
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1],
                        torch.atan2(torch.sin(dyaw), torch.cos(dyaw))], dim=-1)


class PlanWarp(nn.Module):
    """Warps a current frame to camera poses (module docstring). No parameters; fixed buffers."""

    def __init__(self, cfg: PlanWarpConfig, height: int, width: int):
        super().__init__()
        cam = PinholeCamera(CameraConfig(width=width, height=height, fov_deg=cfg.fov_deg, mount_x=cfg.mount_x,
                                         mount_y=cfg.mount_y, mount_z=cfg.mount_z, pitch_deg=cfg.pitch_deg))
        self.height, self.width = height, width
        self.heading_lag_m = cfg.heading_lag_m
        self.fx, self.fy, self.cx, self.cy = cam.fx, cam.fy, cam.cx, cam.cy
        rays = torch.tensor(cam.pixel_rays().reshape(-1, 3), dtype=torch.float32)  # (N, 3) base_link
        c = torch.tensor(cam.t_base_optical, dtype=torch.float32)
        ground = rays[:, 2] < -1e-6
        t = torch.where(ground, -c[2] / rays[:, 2].clamp(max=-1e-6), torch.zeros(()))
        pts = torch.where(ground[:, None], c + t[:, None] * rays, rays)
        # homogeneous target-frame points: (x, y, 0, 1) on the ground, (dx, dy, dz, 0) for directions
        self.register_buffer('points', torch.cat([pts, ground[:, None].float()], dim=1), persistent=False)
        self.register_buffer('centre', c, persistent=False)
        self.register_buffer('R_bo', torch.tensor(cam.R_base_optical, dtype=torch.float32), persistent=False)

    def grid(self, poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, K, 3) poses -> sampling grid (B, K, h, w, 2) in grid_sample's [-1, 1] and validity (B, K, h, w)."""
        b, k = poses.shape[:2]
        p = self.points.to(poses.dtype)  # (N, 4)
        cos, sin = torch.cos(poses[..., 2:3]), torch.sin(poses[..., 2:3])  # (B, K, 1)
        x, y, z, w = p[:, 0], p[:, 1], p[:, 2], p[:, 3]
        # pose k -> current base_link: rotate every point and direction, translate the points only
        xt = cos * x - sin * y + w * poses[..., 0:1]
        yt = sin * x + cos * y + w * poses[..., 1:2]
        rel = torch.stack([xt, yt, z.expand_as(xt)], dim=-1) - w[:, None] * self.centre.to(poses.dtype)
        opt = rel @ self.R_bo.to(poses.dtype)  # (B, K, N, 3) optical coordinates (R's columns: optical axes)
        depth = opt[..., 2]
        front = depth > 1e-4
        dz = torch.where(front, depth, torch.ones_like(depth))
        u = self.fx * opt[..., 0] / dz + self.cx
        v = self.fy * opt[..., 1] / dz + self.cy
        inside = front & (u >= -0.5) & (u <= self.width - 0.5) & (v >= -0.5) & (v <= self.height - 0.5)
        gx = u * (2.0 / max(self.width - 1, 1)) - 1.0  # align_corners=True: pixel centres at -1 .. 1
        gy = v * (2.0 / max(self.height - 1, 1)) - 1.0
        g = torch.stack([gx, gy], dim=-1).masked_fill(~inside[..., None], -2.0)  # off-image -> zero padding
        return g.view(b, k, self.height, self.width, 2), inside.view(b, k, self.height, self.width)

    def warp(self, current: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
        """current (B, C, h, w) float, poses (B, K, 3) -> (B, K, C + 1, h, w): warped frame (0 outside), mask.

        Computed in float32 even under autocast (a bf16 projection would misplace pixels by ~1 %)."""
        b, c, h, w = current.shape
        if (h, w) != (self.height, self.width):
            raise ValueError(f'PlanWarp built for {self.height}x{self.width} frames, got {h}x{w}')
        k = poses.shape[1]
        with torch.autocast(current.device.type, enabled=False):
            src = current.float().unsqueeze(1).expand(b, k, c, h, w).reshape(b * k, c, h, w)
            grid, valid = self.grid(poses.float())
            warped = F.grid_sample(src, grid.view(b * k, h, w, 2), mode='bilinear', padding_mode='zeros',
                                   align_corners=True).view(b, k, c, h, w)
            mask = valid.unsqueeze(2).float()
            return torch.cat([warped * mask, mask], dim=2).to(current.dtype)

    def poses(self, trajectory: torch.Tensor) -> torch.Tensor:
        """(B, H, 2) waypoints -> (B, H, 3) ego poses, with this warp's heading lag (poses_from_waypoints)."""
        return poses_from_waypoints(trajectory.float(), self.heading_lag_m)

    def forward(self, current: torch.Tensor, trajectory: torch.Tensor) -> torch.Tensor:
        """current (B, C, h, w), trajectory (B, H, 2) -> guide (B, H, C + 1, h, w) for the H future frames."""
        return self.warp(current, self.poses(trajectory))

    def predict(self, current: torch.Tensor, trajectory: torch.Tensor) -> torch.Tensor:
        """The warp as a predictor of its own: (B, H, C, h, w), the current frame where the warp has no source."""
        g = self(current, trajectory)
        return torch.where(g[:, :, -1:] > 0, g[:, :, :-1], current.unsqueeze(1))
