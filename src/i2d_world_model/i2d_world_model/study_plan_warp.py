"""The measurements behind the plan-warp guide and the driven trajectory, on recorded bags (no model).

    python -m i2d_world_model.study_plan_warp --bags data/heldout_explore --every 4
    python -m i2d_world_model.study_plan_warp --bags data/heldout_explore --checkpoint runs/wm/x/model.pt

Prints, on every `--every`-th clip of the bags (the default preset's P, H and 64x64 frames):
1. how far the plan of step t is from the path the ego drove (median |lateral difference| per k);
2. the heading at each step given by the lag rule (plan_warp.poses_from_waypoints) and by the
   path segment's direction, against the recorded odom heading (median |error| per k);
3. the warp alone as a predictor (PlanWarp.predict) of the recorded future, PSNR dB per k, with
   the pose of step k taken from: nothing (= copy_last), the plan, the driven path with the
   segment heading, the driven path with the lag rule, the recorded odom pose;
4. the controllability probe on the exact warp: the earlier probe (+-5/11 m per metre, lower
   image half, +-w/4) and evaluate_fidelity's (fraction correct per k);
5. with --checkpoint: left vs right rollouts in ImaginationEnv (stride 1) from the first
   `--rollout-clips` contexts, the probe shift of the newest frame per step.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from i2d_common.graceful_stop import entry_point

from . import config as C
from .dataset import BagClipDataset, driven_waypoints
from .evaluate_fidelity import horizontal_shift, probe_shifts, psnr, side_trajectories
from .plan_warp import PlanWarp, poses_from_waypoints
from .world_model import frames_to_float, frames_to_uint8


def _row(name: str, values) -> str:
    return f'{name:38s}' + ''.join(f'{v:8.3f}' if abs(v) < 10 else f'{v:8.2f}' for v in values)


def _psnr_per_step(pred: np.ndarray, future: np.ndarray) -> list[float]:
    return [float(np.mean([psnr(pred[i, k], future[i, k]) for i in range(len(pred))])) for k in range(future.shape[1])]


@entry_point('study_plan_warp')
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--bags', required=True, help='folder of recorded bags (with odom)')
    ap.add_argument('--every', type=int, default=4, help='use every N-th clip')
    ap.add_argument('--max-clips', type=int, default=120)
    ap.add_argument('--checkpoint', default='', help='a plan-warp DiffDreamer for the rollout check (5.)')
    ap.add_argument('--rollout-clips', type=int, default=4)
    ap.add_argument('--rollout-steps', type=int, default=4)
    ap.add_argument('--threads', type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = C.default()
    ds = BagClipDataset(args.bags, past_frames=cfg.past_frames, horizon=cfg.horizon,
                        size=(cfg.image_height, cfg.image_width), trajectory='driven')
    idx = list(range(0, len(ds), max(1, args.every)))[:args.max_clips]
    if not idx:
        raise SystemExit(f'no clips with odom in {args.bags}')
    clips = [ds.clip(i) for i in idx]
    n_ctx, hz = cfg.context_frames, cfg.horizon
    frames = np.stack([c['frames'] for c in clips])  # (N, F, h, w, 3)
    future = frames[:, n_ctx:]
    plan = torch.from_numpy(np.stack([c['plan'] for c in clips]))
    driven = torch.from_numpy(np.stack([c['driven'] for c in clips]))
    recorded = []  # odom poses of t+1 .. t+H in t's base_link, heading included
    for i in idx:
        b, t = ds.index[i]
        p = ds.steps[b].poses[t:t + hz + 1]
        yaw = np.angle(np.exp(1j * (p[1:, 2] - p[0, 2])))
        recorded.append(np.concatenate([driven_waypoints(p), yaw[:, None]], axis=1))
    recorded = torch.tensor(np.array(recorded), dtype=torch.float32)
    steps = [f'k={k + 1}' for k in range(hz)]
    print(f'{len(idx)} clips of {args.bags} (every {args.every}-th of {len(ds)})')
    print(f'{"":38s}' + ''.join(f'{s:>8s}' for s in steps))

    print('1. |plan y - driven y| [m], median')
    print(_row('', (plan[..., 1] - driven[..., 1]).abs().median(0).values.tolist()))

    print('2. |heading - odom heading| [rad], median')
    lag = poses_from_waypoints(driven, cfg.warp.heading_lag_m)
    seg = poses_from_waypoints(driven, 0.0)
    print(_row(f'lag rule ({cfg.warp.heading_lag_m} m)', (lag[..., 2] - recorded[..., 2]).abs().median(0).values.tolist()))
    print(_row('segment direction', (seg[..., 2] - recorded[..., 2]).abs().median(0).values.tolist()))

    print('3. the warp alone: PSNR dB against the recorded future')
    warp = PlanWarp(cfg.warp, cfg.image_height, cfg.image_width)
    cur = frames_to_float(torch.from_numpy(np.ascontiguousarray(frames[:, n_ctx - 1].transpose(0, 3, 1, 2))))

    def from_poses(poses: torch.Tensor) -> np.ndarray:
        g = warp.warp(cur, poses)
        x = torch.where(g[:, :, -1:] > 0, g[:, :, :-1], cur.unsqueeze(1))
        return frames_to_uint8(x).permute(0, 1, 3, 4, 2).numpy()

    for name, poses in (('nothing (= copy_last)', torch.zeros_like(recorded)),
                        ('plan, lag rule', poses_from_waypoints(plan, cfg.warp.heading_lag_m)),
                        ('driven, segment heading', seg), ('driven, lag rule', lag), ('recorded odom pose', recorded)):
        print(_row(name, _psnr_per_step(from_poses(poses), future)))

    print('4. the probe on the exact warp: fraction of clips moving the right way')
    old_l, old_r = side_trajectories(hz, dy=5.0 / 11.0)
    fl, fr = (from_poses(warp.poses(torch.from_numpy(t)[None].expand(len(idx), -1, -1))) for t in (old_l, old_r))
    old = np.array([[horizontal_shift(fl[i, k], fr[i, k]) for k in range(hz)] for i in range(len(idx))])
    print(_row('+-5/11 m/m, lower half, +-w/4', (old > 0).mean(0).tolist()))
    new_l, new_r = side_trajectories(hz)
    fl, fr = (from_poses(warp.poses(torch.from_numpy(t)[None].expand(len(idx), -1, -1))) for t in (new_l, new_r))
    print(_row('evaluate_fidelity probe', (probe_shifts(fl, fr, cfg) > 0).mean(0).tolist()))

    if args.checkpoint:
        from .imagination_env import ImaginationEnv
        from .world_model import DiffDreamer
        model = DiffDreamer.load(args.checkpoint).eval()
        m = min(args.rollout_clips, len(idx))
        ctx = torch.from_numpy(np.ascontiguousarray(frames[:m, :n_ctx].transpose(0, 1, 4, 2, 3)))
        newest = []
        for traj in (new_l, new_r):
            env = ImaginationEnv(model, stride=1, seed=0)
            env.reset(ctx)
            out = []
            for _ in range(args.rollout_steps):
                obs, _rew, _info = env.step(torch.from_numpy(traj)[None].expand(m, -1, -1))
                out.append(obs[:, -1])
            newest.append(torch.stack(out, 1).permute(0, 1, 3, 4, 2).numpy())
        print(f'5. ImaginationEnv, {m} contexts, left vs right: probe shift [px] of the newest frame per step')
        print(_row('', probe_shifts(newest[0], newest[1], model.config).mean(0).tolist()))
    return 0


if __name__ == '__main__':
    sys.exit(main())
