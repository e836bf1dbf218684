"""The plan-warp guide: poses along a trajectory, the warp's geometry against the bridge's own renderer,
and the guide channels inside DiffDreamer and the autoregressive model."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from i2d_sim_bridge.camera import CameraConfig, CameraRenderer, PinholeCamera
from i2d_sim_bridge.road import RoadGeometry
from i2d_sim_bridge.scenarios import Appearance, Segment
from i2d_world_model import checkpoint as ckpt
from i2d_world_model import config as C
from i2d_world_model.autoregressive import AutoregressiveWorldModel
from i2d_world_model.evaluate_fidelity import horizontal_shift, psnr, side_trajectories
from i2d_world_model.plan_warp import GUIDE_CHANNELS, PlanWarp, poses_from_waypoints, relative_poses
from i2d_world_model.world_model import DiffDreamer

from .conftest import make_batch


def to_float(img: np.ndarray) -> torch.Tensor:
    """(h, w, 3) uint8 -> (1, 3, h, w) in [-1, 1]."""
    return torch.from_numpy(img).permute(2, 0, 1)[None].float() / 127.5 - 1


def to_uint8(x: torch.Tensor) -> np.ndarray:
    return ((x.clamp(-1, 1) + 1) * 127.5).round().byte().permute(1, 2, 0).numpy()


def test_heading_follows_a_straight_path_with_the_configured_lag():
    theta, step = 0.3, 1.0
    k = torch.arange(1, 10, dtype=torch.float32)
    traj = torch.stack([k * step * math.cos(theta), k * step * math.sin(theta)], dim=1)[None]
    poses = poses_from_waypoints(traj, heading_lag_m=2.5)
    np.testing.assert_allclose(poses[0, :, :2].numpy(), traj[0].numpy())
    expect = theta * (1 - np.exp(-k.numpy() * step / 2.5))  # the gap shrinks by exp(-l / lag) per segment
    np.testing.assert_allclose(poses[0, :, 2].numpy(), expect, atol=1e-6)
    np.testing.assert_allclose(poses_from_waypoints(traj, 0.0)[0, :, 2].numpy(), theta, atol=1e-6)
    straight = torch.stack([k, torch.zeros(9)], dim=1)[None]
    assert poses_from_waypoints(straight)[..., 2].abs().max() == 0


def test_relative_poses_compose_back_to_the_absolute_ones():
    g = torch.Generator().manual_seed(0)
    traj = torch.cumsum(torch.stack([torch.ones(3, 9), torch.rand(3, 9, generator=g) - 0.5], dim=-1), dim=1)
    poses = poses_from_waypoints(traj)
    rel = relative_poses(poses)
    x = y = yaw = torch.zeros(3)
    for k in range(9):  # compose: pose_k = pose_{k-1} * rel_k
        dx, dy, dth = rel[:, k].unbind(-1)
        x, y = x + torch.cos(yaw) * dx - torch.sin(yaw) * dy, y + torch.sin(yaw) * dx + torch.cos(yaw) * dy
        yaw = yaw + dth
        torch.testing.assert_close(torch.stack([x, y, yaw], -1), poses[:, k], atol=1e-5, rtol=0)


def test_identity_pose_returns_the_frame():
    warp = PlanWarp(C.PlanWarpConfig(), 16, 16)
    cur = torch.rand(2, 3, 16, 16) * 2 - 1
    out = warp.warp(cur, torch.zeros(2, 1, 3))
    assert out.shape == (2, 1, GUIDE_CHANNELS, 16, 16)
    assert torch.all(out[:, 0, 3] == 1)
    torch.testing.assert_close(out[:, 0, :3], cur, atol=1e-5, rtol=0)


def _render(x: float, y: float, yaw: float, size: int = 64) -> np.ndarray:
    road = RoadGeometry((Segment(300.0),), lanes=3, lane_width=4.0)
    cam = PinholeCamera(CameraConfig(width=size, height=size))
    return CameraRenderer(cam, Appearance(), road).render(x, y, yaw)


@pytest.mark.parametrize('pose', [(1.0, 0.4, 0.08), (2.0, -0.8, -0.15)])
def test_warp_predicts_the_renderer_from_a_moved_pose(pose):
    """The bridge's renderer seen from `pose` (relative to the ego at (20, 4, 0) on a 3-lane road) is
    much closer to the warped current frame than to the current frame itself (measured: +12 and +9 dB;
    straight ahead the scene barely changes and the warp gains ~0.5 dB at 1 m, 1.8 dB at 3 m)."""
    x0, y0 = 20.0, 4.0
    now, later = _render(x0, y0, 0.0), _render(x0 + pose[0], y0 + pose[1], pose[2])
    warp = PlanWarp(C.PlanWarpConfig(), 64, 64)
    g = warp.warp(to_float(now), torch.tensor([[pose]], dtype=torch.float32))[0, 0]
    pred = np.where(g[3:].permute(1, 2, 0).numpy() > 0, to_uint8(g[:3]), now)
    assert g[3].mean() > 0.85  # most of the view has a source
    assert psnr(pred, later) > psnr(now, later) + 4.0


def test_turning_left_moves_the_scene_right():
    left, right = side_trajectories(9)
    cur = to_float(_render(20.0, 4.0, 0.0))
    warp = PlanWarp(C.PlanWarpConfig(), 64, 64)
    pl = warp(cur, torch.from_numpy(left)[None])[0]
    pr = warp(cur, torch.from_numpy(right)[None])[0]
    shifts = [horizontal_shift(to_uint8(pl[k, :3]), to_uint8(pr[k, :3])) for k in range(3)]
    assert all(s > 0 for s in shifts), shifts


def test_diffdreamer_guide_layout_and_dropout(randomize):
    cfg = C.tiny().replace(plan_warp=True)
    model = randomize(DiffDreamer(cfg))
    batch = make_batch(cfg)
    cur = batch['frames'][:, cfg.past_frames].float() / 127.5 - 1
    g = model.guide(cur, batch['trajectory'])
    assert g.shape == (2, cfg.clip_frames, GUIDE_CHANNELS, *cfg.frame_shape[1:])
    assert torch.all(g[:, :cfg.past_frames] == 0)
    torch.testing.assert_close(g[:, cfg.past_frames, :3], cur)
    assert torch.all(g[:, cfg.past_frames, 3] == 1)
    torch.testing.assert_close(g[:, cfg.context_frames:], model.warp(cur, batch['trajectory']))
    dropped = model.guide(cur, batch['trajectory'], keep=torch.tensor([True, False]))
    torch.testing.assert_close(dropped[0], g[0])
    assert torch.all(dropped[1, cfg.context_frames:] == 0)
    torch.testing.assert_close(dropped[1, :cfg.context_frames], g[1, :cfg.context_frames])


@pytest.mark.parametrize('cls', [DiffDreamer, AutoregressiveWorldModel])
def test_guide_reaches_the_network_and_training_runs(cls, randomize):
    cfg = C.tiny().replace(plan_warp=True)
    model = randomize(cls(cfg))
    batch = make_batch(cfg)
    loss, _ = model.loss(batch)
    loss.backward()
    stem = model.denoiser.net.stem
    p = cfg.unet.patch_size
    assert stem.in_channels == (6 + GUIDE_CHANNELS) * p * p
    assert stem.weight.grad[:, 6 * p * p:].abs().sum() > 0  # the guide channels get gradient
    left, right = (torch.from_numpy(t)[None].expand(2, -1, -1) for t in side_trajectories(cfg.horizon))
    ctx = batch['frames'][:, :cfg.context_frames]
    a = model.imagine(ctx, left, seed=0)['frames']
    b = model.imagine(ctx, right, seed=0)['frames']
    assert a.shape == (2, cfg.horizon, *cfg.frame_shape) and not torch.equal(a, b)


@pytest.mark.parametrize('cls', [DiffDreamer, AutoregressiveWorldModel])
def test_a_model_without_the_guide_loads_into_one_with_it(cls, tmp_path, randomize):
    old = randomize(cls(C.tiny()))
    path = old.save(tmp_path / 'old.pt')
    new = cls(C.tiny().replace(plan_warp=True))
    with pytest.raises(ckpt.CheckpointError, match='plan_warp'):
        new.load_weights(path)
    new.load_weights(path, add_guide=True)
    batch = make_batch(C.tiny())
    ctx = batch['frames'][:, :C.tiny().context_frames]
    assert torch.equal(old.imagine(ctx, batch['trajectory'], seed=1)['frames'],  # new inputs start at zero
                       new.imagine(ctx, batch['trajectory'], seed=1)['frames'])
    # and the widened model saves and reloads as a plan-warp model of its own
    again = cls.load(new.save(tmp_path / 'new.pt'))
    assert again.config.plan_warp and again.warp is not None


def test_old_config_dicts_load_without_the_guide():
    d = C.default().to_dict()
    del d['plan_warp'], d['warp']
    cfg = C.WorldModelConfig.from_dict(d)
    assert cfg.plan_warp is False and cfg.warp == C.PlanWarpConfig()
    with pytest.raises(C.ConfigError, match='heading_lag_m'):
        C.PlanWarpConfig(heading_lag_m=-1.0)


@pytest.mark.parametrize('cls', [DiffDreamer, AutoregressiveWorldModel])
def test_guidance_pairs_the_guide_with_a_null_guide(cls, randomize):
    import dataclasses

    cfg = C.tiny().replace(plan_warp=True)
    cfg = cfg.replace(edm=dataclasses.replace(cfg.edm, guidance_scale=2.0))
    model = randomize(cls(cfg))
    seen = []
    orig = model.denoiser.forward

    def spy(x, sigma, current, emb, guide=None):
        seen.append((emb.clone(), guide.clone()))
        return orig(x, sigma, current, emb, guide)
    model.denoiser.forward = spy
    batch = make_batch(cfg)
    model.imagine(batch['frames'][:, :cfg.context_frames], batch['trajectory'], seed=0, n_steps=1)
    n = cfg.context_frames
    for emb, guide in seen:  # one call per sampler step: [conditional; unconditional] stacked on the batch
        cond, uncond = guide.chunk(2)
        assert cond[:, n:].abs().sum() > 0 and torch.all(uncond[:, n:] == 0)
        torch.testing.assert_close(uncond[:, :n], cond[:, :n])
        assert torch.all(emb.chunk(2)[1] == 0)
