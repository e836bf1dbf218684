"""Imagined ends per 100 policy steps of one DPA checkpoint, to set beside the simulator's for the
same policy (docs/results.md section 6):

    python scripts/diag/imagined_end_rate.py WORLD_MODEL.pt DPA.pt CONTEXT_BAGS [--steps 48] [--envs 16]
        [--collect RUN_FOLDER/collect/i0001_*]   # the simulator's rate from the drive runs that collected them

Imagination draws each end with the termination head's output ('sample_head', as the cpu preset
trains); episodes are long (256 steps) so that only terminations end them. Prints ends per 100 steps,
the mean head probability and the mean imagined reward; with --collect the same policy's
terminations (collision, off-road) per 100 recorded policy steps.
"""
import argparse
import glob
import json
import sys

import numpy as np
import torch

from i2d_policy.actions import ActionSpace
from i2d_policy.dpa import DiffusionPolicyActor
from i2d_world_model.checkpoint import load_any
from i2d_world_model.dataset import BagClipDataset
from i2d_world_model.imagination_policy_env import ImaginationEnvConfig, ImaginationPolicyEnv


def sim_rate(folders: list[str]) -> tuple[int, float]:
    ends, steps = 0, 0.0
    for folder in folders:
        m = json.load(open(f'{folder}/metrics.json'))
        for e in m['episodes'] + m.get('interrupted', []):
            steps += e['steps'] / 10.0        # ticks -> policy steps (drive's 10 ticks per step)
            ends += e['end_reason'] in ('off_road', 'collision')
    return ends, steps


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('world_model')
    ap.add_argument('dpa')
    ap.add_argument('bags')
    ap.add_argument('--steps', type=int, default=48)
    ap.add_argument('--envs', type=int, default=16)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--collect', nargs='*', default=[])
    a = ap.parse_args(argv)
    torch.set_num_threads(2)
    wm = load_any(a.world_model).eval()
    actor = DiffusionPolicyActor.from_checkpoint(a.dpa).eval()
    enc = actor.encoder
    size = tuple(wm.config.frame_shape[1:])
    ctx = BagClipDataset(a.bags, past_frames=wm.config.past_frames, horizon=wm.config.horizon, size=size,
                         trajectory='plan', episode_ends=True, pad_start=True)
    env = ImaginationPolicyEnv(wm, ctx, a.envs, actor.action_space,
                               ImaginationEnvConfig(episode_length=256, termination='sample_head'),
                               context_length=enc.cfg.context_length, image_size=size)
    obs = env.reset(a.seed)
    gen = torch.Generator().manual_seed(a.seed)
    ends, reward, probs = 0, 0.0, []
    with torch.inference_mode():
        for _ in range(a.steps):
            state = enc.forward_tokens(enc.encode_frames(obs.to(actor.device)))
            bins = actor.predict_action(state=state, generator=gen, eta=1.0)['bins'].cpu()
            obs, r, term, trunc, info = env.step(bins)
            ends += int(term.sum())
            reward += float(r.sum())
            probs.append(info['termination_prob'].float().mean())
    n = a.steps * a.envs
    print(f'imagined: {ends} ends in {n} policy steps = {100 * ends / n:.2f} per 100; head p mean '
          f'{float(torch.stack(probs).mean()):.4f}; reward per step {reward / n:.3f}')
    if a.collect:
        e, s = sim_rate(sorted(set(f for p in a.collect for f in glob.glob(p))))
        print(f'simulator: {e} terminations in {s:.0f} policy steps = {100 * e / max(s, 1):.2f} per 100')
    return 0


if __name__ == '__main__':
    sys.exit(main())
