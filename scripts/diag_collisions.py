"""Where a planner's collisions happen (a diagnostic behind docs/dpa_training.md section 8).

    python scripts/diag_collisions.py runs/dpa/RUN/actors/actor_0030720.pt --episodes 3 \
        --scenarios day_straight noon_curves night_straight fog_four_lane overcast_dense

Drives the actor (eta 1, generator seed 1; or ``keep`` for keep-lane) on the evaluation starts of
evaluation seed 1, one sub-env per scenario, as ``evaluate`` does. Before each policy step it keeps
the simulator's traffic in base_link (privileged, never shown to the planner) and the plan's first
ΔY values; when an episode ends in a collision, the car nearest the ego at the last step is the one
hit, classified by where it was half a second before: in the ego's lane or beside it (|y| < 1.5 m),
ahead (x > 3 m), alongside (|x| <= 3 m, out of the front camera's view) or behind; and whether the
plan was turning (any of its first three ΔY above 0.05 m).
"""
from __future__ import annotations

import argparse
import collections

import numpy as np
import torch

from i2d_policy.dpa import DiffusionPolicyActor
from i2d_policy.evaluate_policy import dpa_plan, keep_plan
from i2d_policy.policy_env import SimEnvConfig, SimPolicyEnv


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('planner', help="a DPA checkpoint, or 'keep'")
    p.add_argument('--episodes', type=int, default=3, help='per scenario')
    p.add_argument('--scenarios', nargs='+', default=['day_straight'])
    args = p.parse_args()
    torch.set_num_threads(1)
    if args.planner == 'keep':
        plan_fn, ctx, size = keep_plan(), 3, (64, 64)
    else:
        actor = DiffusionPolicyActor.from_checkpoint(args.planner, map_location='cpu')
        ctx, size = int(actor.cfg.encoder.context_length), tuple(actor.cfg.encoder.image_size)
        plan_fn = dpa_plan(actor, 1.0, 1)
    rows = []
    for sc in args.scenarios:
        env = SimPolicyEnv(1, config=SimEnvConfig.with_camera(*size, scenarios=(sc,)), context_length=ctx,
                           split='eval')
        obs, done, last = env.reset(1), 0, None
        while done < args.episodes:
            _, traffic = env.ground_truth()[0]
            bins = plan_fn(obs, env)
            last = (traffic.copy(), env.action_space.bins_to_dy(bins[0]))
            obs, _, _, _, info = env.step(bins)
            if info['episode'][0] is None:
                continue
            done += 1
            reason, (tr, dy) = info['end_reason'][0], last
            if reason != 'collision' or not len(tr):
                rows.append((sc, reason, None))
                continue
            j = int(np.argmin(np.hypot(tr[:, 0], tr[:, 1])))
            x, y = float(tr[j, 0]), float(tr[j, 1])
            where = ('same lane' if abs(y) < 1.5 else 'beside') + ', ' + (
                'ahead' if x > 3.0 else 'behind' if x < -3.0 else 'alongside')
            turning = 'turning' if np.abs(dy[:3]).max() > 0.05 else 'straight'
            rows.append((sc, f'collision: car {where}, plan {turning}', (x, y, [round(float(v), 2) for v in dy[:3]])))
        env.close()
    for kind, n in collections.Counter(r[1] for r in rows).most_common():
        print(f'{n:3d}  {kind}')
    for sc, kind, detail in rows:
        if detail is not None:
            print(f'{sc:16s} {kind:40s} car at x {detail[0]:5.1f} y {detail[1]:5.1f} m; first dY {detail[2]}')


if __name__ == '__main__':
    main()
