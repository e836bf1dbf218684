"""evaluate_fidelity: PSNR/SSIM against hand values, the controllability sign, and the command end to end."""
from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from i2d_world_model import config as C
from i2d_world_model.evaluate_fidelity import horizontal_shift, main, psnr, side_trajectories, ssim


def _img(seed=0, shape=(32, 32, 3), lo=0, hi=256):
    return np.random.default_rng(seed).integers(lo, hi, shape, dtype=np.uint8)


def test_identical_images():
    a = _img()
    assert psnr(a, a) == math.inf
    assert ssim(a, a) == pytest.approx(1.0, abs=1e-12)


def test_known_noise_level_gives_known_psnr():
    a = _img(lo=20, hi=230)
    b = a.astype(np.int16) + 10  # constant offset: MSE = 100
    assert psnr(a, b.astype(np.uint8)) == pytest.approx(10 * math.log10(255 ** 2 / 100), abs=1e-9)  # 28.13 dB
    sign = np.where(np.random.default_rng(1).random(a.shape) < 0.5, -5, 5)  # +-5: MSE = 25
    assert psnr(a, (a + sign).astype(np.uint8)) == pytest.approx(10 * math.log10(255 ** 2 / 25), abs=1e-9)


def test_ssim_hand_values():
    a = _img(shape=(24, 24))
    flat1, flat2 = np.full((16, 16), 100, np.uint8), np.full((16, 16), 150, np.uint8)
    c1 = (0.01 * 255) ** 2
    expect = (2 * 100 * 150 + c1) / (100 ** 2 + 150 ** 2 + c1)  # variance terms cancel to 1
    assert ssim(flat1, flat2) == pytest.approx(expect, rel=1e-9)
    noisy = np.clip(a.astype(int) + np.random.default_rng(2).normal(0, 40, a.shape), 0, 255).astype(np.uint8)
    assert 0.0 < ssim(a, noisy) < ssim(a, a) and ssim(a, noisy) < 0.9
    assert ssim(a, noisy) == pytest.approx(ssim(noisy, a))  # symmetric


def _road(marking_col: int, w=32, h=32):
    img = np.full((h, w, 3), 60, np.uint8)
    img[h // 2:, marking_col:marking_col + 2] = 255
    img[h // 2:, (marking_col + 11) % w] = 200
    return img


def test_horizontal_shift_sign():
    assert horizontal_shift(_road(14), _road(10)) == 4   # first image's content lies 4 px right
    assert horizontal_shift(_road(10), _road(14)) == -4
    assert horizontal_shift(_road(12), _road(12)) == 0
    flat = np.full((16, 16, 3), 9, np.uint8)
    assert horizontal_shift(flat, flat) == 0
    left, right = side_trajectories(9)
    assert left.shape == (9, 2) and np.all(np.diff(left[:, 1]) > 0) and np.all(right[:, 1] == -left[:, 1])


def test_command_end_to_end(tmp_path, capsys):
    from i2d_world_model.autoregressive import AutoregressiveWorldModel
    from i2d_world_model.world_model import DiffDreamer

    cfg = C.tiny()
    wm, ar = tmp_path / 'wm.pt', tmp_path / 'ar.pt'
    DiffDreamer(cfg).save(wm)
    AutoregressiveWorldModel(cfg).save(ar)
    n = 3
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (n, cfg.clip_frames, cfg.image_height, cfg.image_width, 3), dtype=np.uint8)
    traj = np.zeros((n, cfg.horizon, 2), np.float32)
    traj[..., 0] = np.arange(1, cfg.horizon + 1)
    clips = tmp_path / 'clips.npz'
    np.savez(clips, frames=frames, trajectory=traj, rewards=rng.normal(size=(n, cfg.horizon)).astype(np.float32))
    out = tmp_path / 'out'
    assert main(['--checkpoint', str(wm), '--baseline', str(ar), '--clips', str(clips), '--out', str(out),
                 '--pictures', '2', '--threads', '2']) == 0
    text = capsys.readouterr().out
    assert 'diffdreamer' in text and 'autoregressive' in text
    rows = list(csv.DictReader(open(out / 'fidelity.csv')))
    assert len(rows) == 4 * cfg.horizon
    assert {r['model'] for r in rows} == {'diffdreamer', 'autoregressive', 'copy_last', 'plan_warp'}
    assert all(math.isfinite(float(r['psnr_db'])) and -1 <= float(r['ssim']) <= 1 for r in rows)
    # copy_last by hand: the last context frame against every future frame
    n_ctx = cfg.context_frames
    for k in (1, cfg.horizon):
        want = np.mean([psnr(frames[i, n_ctx - 1], frames[i, n_ctx + k - 1]) for i in range(n)])
        got = next(float(r['psnr_db']) for r in rows if r['model'] == 'copy_last' and int(r['step']) == k)
        assert got == pytest.approx(want, abs=1e-3)
    ctl = list(csv.DictReader(open(out / 'controllability.csv')))
    assert len(ctl) == 4 * cfg.horizon
    assert (out / 'fidelity.png').stat().st_size > 0
    assert (out / 'case_0.png').exists() and (out / 'case_1.png').exists() and not (out / 'case_2.png').exists()
    import cv2
    pic = cv2.imread(str(out / 'case_0.png'))
    assert pic is not None and pic.shape[0] > 5 * cfg.image_height


def test_plan_warp_reference_on_rendered_drives():
    """Clips rendered by the bridge's camera along a lane change: the plan-warp reference beats
    copy_last at every step (measured: by 12 dB at k = 1, 2.7 dB at k = 9) and moves the scene the right way for left and right plans."""
    from i2d_sim_bridge.camera import CameraConfig, CameraRenderer, PinholeCamera
    from i2d_sim_bridge.road import RoadGeometry
    from i2d_sim_bridge.scenarios import Appearance, Segment
    from i2d_world_model.evaluate_fidelity import evaluate_copy_last, evaluate_plan_warp
    from i2d_world_model.plan_warp import poses_from_waypoints
    import torch

    cfg = C.default()
    render = CameraRenderer(PinholeCamera(CameraConfig()), Appearance(),
                            RoadGeometry((Segment(300.0),), lanes=3, lane_width=4.0)).render
    clips, trajs = [], []
    for sign in (1.0, -1.0):
        k = np.arange(1, cfg.horizon + 1, dtype=np.float32)
        traj = np.stack([k, sign * 0.3 * np.minimum(k, 6)], axis=1).astype(np.float32)  # drift sideways, then straight
        poses = poses_from_waypoints(torch.from_numpy(traj)[None])[0].numpy()
        x0, y0 = 30.0, 4.0
        past = [render(x0 - (cfg.past_frames - j), y0, 0.0) for j in range(cfg.context_frames)]
        future = [render(x0 + x, y0 + y, yaw) for x, y, yaw in poses]
        clips.append(np.stack(past + future))
        trajs.append(traj)
    data = {'frames': np.stack(clips), 'trajectory': np.stack(trajs), 'rewards': np.zeros((2, cfg.horizon), np.float32)}
    warp, copy = evaluate_plan_warp(data, cfg), evaluate_copy_last(data, cfg.context_frames)
    assert np.all(warp['psnr'].mean(0) > copy['psnr'].mean(0) + 2.0), (warp['psnr'].mean(0), copy['psnr'].mean(0))
    assert np.all(warp["shift"] > 0), warp["shift"]


def test_steps_override_reaches_the_sampler(tmp_path, monkeypatch):
    from i2d_world_model.world_model import DiffDreamer

    cfg = C.tiny()
    wm = tmp_path / 'wm.pt'
    DiffDreamer(cfg).save(wm)
    rng = np.random.default_rng(0)
    clips = tmp_path / 'clips.npz'
    traj = np.zeros((1, cfg.horizon, 2), np.float32)
    traj[..., 0] = np.arange(1, cfg.horizon + 1)
    np.savez(clips, frames=rng.integers(0, 256, (1, cfg.clip_frames, cfg.image_height, cfg.image_width, 3), dtype=np.uint8),
             trajectory=traj, rewards=np.zeros((1, cfg.horizon), np.float32))
    seen = []
    orig = DiffDreamer.imagine

    def spy(self, *a, **k):
        seen.append(self.config.edm.n_sampling_steps)
        return orig(self, *a, **k)
    monkeypatch.setattr(DiffDreamer, 'imagine', spy)
    assert main(['--checkpoint', str(wm), '--clips', str(clips), '--out', str(tmp_path / 'o'), '--steps', '1',
                 '--pictures', '0', '--no-plan-warp']) == 0
    assert seen and set(seen) == {1}
    with pytest.raises(SystemExit):
        main(['--checkpoint', str(wm), '--clips', str(clips), '--out', str(tmp_path / 'o'), '--steps', '0'])
