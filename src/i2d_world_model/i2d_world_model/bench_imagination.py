"""Imagined policy steps per second against the simulator's, in one run (issue 11 section 1).

    python -m i2d_world_model.bench_imagination --batches 1 8 32 --threads 1 \\
        --models default=src/i2d_world_model/models/diffdreamer_default.pt latent=runs/wm/latent/model.pt \\
        --contexts data/term/heldout --out docs/benchmarks/world_model.md --append

Both sides behind the DPA trainer's `PolicyEnv` protocol, as `train_dpa` talks to them:
`i2d_policy.policy_env.SimPolicyEnv` (the simulator core with its camera and PID follower,
`ticks_per_policy_step` ticks and one rendered frame per policy step, 64 x 64, the ten paper
scenarios) and `imagination_policy_env.ImaginationPolicyEnv` over each world model (stride 1: one
imagine per policy step, the first imagined frame slides into the window). Each counts one policy
step per sub-env per `step` call, the step the policy acts on. No policy runs: both sides get the
same uniformly random plans (bins), drawn before the timing, so the figures are the environments'
own cost (the policy's cost is the same on both sides).

The environments take turns: per batch size, `--rounds` rounds, each runs `--steps` steps of every
environment in turn (simulator first), so every side sees the same load over the run; the table
gives, per environment, the median and the best (least disturbed) round's policy steps/s, and the
ratio of each world model's median to the simulator's median of the same rounds. The machine's
/proc/loadavg before and after is printed (other jobs share the cores).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import time
from pathlib import Path

import numpy as np
import torch

from i2d_common.device import cpu_model
from i2d_common.graceful_stop import entry_point

from . import config as C
from .checkpoint import load_any, model_for_config
from .dataset import BagClipDataset
from .imagination_policy_env import ImaginationEnvConfig, ImaginationPolicyEnv


def _loadavg() -> str:
    try:
        return Path('/proc/loadavg').read_text().strip()
    except OSError:
        return 'n/a'


def build_model(spec: str):
    """'name=PATH' (a checkpoint) or 'name=preset:NAME' (random init of a preset) -> (name, model)."""
    name, _, src = spec.partition('=')
    if not src:
        raise SystemExit(f'--models: expected name=PATH or name=preset:NAME, got {spec!r}')
    if src.startswith('preset:'):
        torch.manual_seed(0)
        model = model_for_config(C.PRESETS[src[len('preset:'):]]())
    else:
        model = load_any(src)
    return name, model.eval()


def measure(envs: dict, batch: int, steps: int, rounds: int, context_length: int, action_space, seed: int = 0
            ) -> dict[str, list[float]]:
    """Policy steps/s per round of each environment factory in `envs` (name -> (n_envs) -> env)."""
    made = {name: make(batch) for name, make in envs.items()}
    rng = np.random.default_rng(seed)
    plans = rng.integers(0, action_space.n_bins, size=(rounds * steps + 1, batch, action_space.horizon))
    rates: dict[str, list[float]] = {name: [] for name in made}
    for env in made.values():
        env.reset(seed)
        env.step(plans[-1])   # warm-up step (first-call costs)
    for r in range(rounds):
        for name, env in made.items():
            t = time.perf_counter()
            for k in range(steps):
                env.step(plans[r * steps + k])
            rates[name].append(batch * steps / (time.perf_counter() - t))
    for env in made.values():
        env.close()
    return rates


def part_timings(models, batches, repeats: int = 5) -> list[str]:
    """Where an imagined policy step's time goes: per model and batch, the median / min ms per sample
    of its parts at stride 1, timed in turn (alternating, `repeats` rounds). DiffDreamer: one denoiser
    call on the P+1+H frame clip (x sampler steps per imagine), the plan-warp guide, the heads on the
    clip. Latent model: one denoiser call on one latent frame (x sampler steps), the latent warp
    guide, the heads on the latents, the decode of the kept frame, and (only at an episode's start)
    encoding the P+1 context frames."""
    from .latent_world_model import LatentWorldModel
    rows = ['| model | batch | part | ms per sample, median / min | calls per imagined step |', '|---|---|---|---|---|']
    for b in batches:
        fns = {}
        for name, m in models:
            cfg = m.config
            g = torch.Generator().manual_seed(0)
            ctx = torch.randint(0, 256, (b, cfg.context_frames, *cfg.frame_shape), generator=g, dtype=torch.uint8)
            traj = torch.zeros(b, cfg.horizon, 2)
            traj[..., 0] = torch.arange(1, cfg.horizon + 1, dtype=torch.float32)
            steps = cfg.edm.n_sampling_steps
            if isinstance(m, LatentWorldModel):
                from .plan_warp import relative_poses
                from .reward_head import actions_from_trajectory
                z = m.encode_frames(ctx)
                x = torch.randn(b, 1, *cfg.latent_shape, generator=g)
                emb = m.traj_embed(actions_from_trajectory(traj)[:, :1])
                mot = relative_poses(m.warp.poses(traj))[:, :1] if m.warp is not None else None
                sig = torch.ones(b, 1)
                clip = torch.cat([z, x], dim=1)
                fns[(name, 'denoiser call (1 latent frame)', steps)] = lambda m=m, x=x, sig=sig, z=z, emb=emb, mot=mot: \
                    m._denoise(x, sig, z, emb, mot)
                if m.warp is not None:
                    fns[(name, 'plan-warp guide (latent)', 1)] = lambda m=m, z=z, mot=mot: m.warp.warp(z[:, -1], mot)
                fns[(name, 'reward + termination heads (latents)', 1)] = lambda m=m, clip=clip, traj=traj: m.heads(clip, traj)
                fns[(name, 'decode the kept frame', 1)] = lambda m=m, x=x: m.decode_latents(x)
                fns[(name, 'encode P+1 context frames (episode start only)', 0)] = lambda m=m, ctx=ctx: m.encode_frames(ctx)
            else:
                from .world_model import frames_to_float
                xc = frames_to_float(ctx)
                emb = m.traj_embed(traj)
                guide = m.guide(xc[:, -1], traj)
                fn = m.denoise_fn(xc[:, -1], emb, guide=guide)
                clip = torch.cat([xc, torch.randn(b, cfg.horizon, *cfg.frame_shape, generator=g)], dim=1)
                sig = torch.cat([torch.zeros(b, cfg.context_frames), torch.ones(b, cfg.horizon)], dim=1)
                fns[(name, f'denoiser call ({cfg.clip_frames} frames)', steps)] = lambda fn=fn, clip=clip, sig=sig: fn(clip, sig)
                if m.warp is not None:
                    fns[(name, 'plan-warp guide (H frames)', 1)] = lambda m=m, xc=xc, traj=traj: m.guide(xc[:, -1], traj)
                u8 = torch.cat([ctx, ctx[:, -1:].expand(b, cfg.horizon, *cfg.frame_shape)], dim=1)
                fns[(name, 'reward + termination heads (frames)', 1)] = lambda m=m, u8=u8, traj=traj: m.heads(u8, traj)
        ts = {k: [] for k in fns}
        with torch.no_grad():
            for r in range(repeats + 1):
                for k, f in fns.items():
                    t = time.perf_counter()
                    f()
                    if r:
                        ts[k].append((time.perf_counter() - t) * 1e3 / b)
        for (name, part, calls), v in ts.items():
            rows.append(f'| {name} | {b} | {part} | {np.median(v):.2f} / {min(v):.2f} | {calls} |')
    return rows


UNET_VARIANTS = {
    # name: (VideoUNetConfig kwargs, frames per call, channels per frame, frame side, guide channels)
    'pixel 64x64, P+1+H = 15 frames (default)': (dict(), 15, 3, 64, 4),
    'pixel 64x64, 1 frame, context on channels': (dict(temporal_from_level=3), 1, 3, 64, 3 * 5 + 4),
    'latent 8x16x16, 1 frame, context on channels (latent)': (
        dict(patch_size=1, temporal_from_level=3, temporal_kind='conv', temporal_kernel=1), 1, 8, 16, 8 * 5 + 9),
    'latent 8x16x16, 1 frame, channels (64, 96, 128)': (
        dict(patch_size=1, channels=(64, 96, 128), temporal_from_level=3, temporal_kind='conv', temporal_kernel=1),
        1, 8, 16, 8 * 5 + 9),
    'latent 8x16x16, P+1+H = 15 frames': (dict(patch_size=1), 15, 8, 16, 9),
}
"""Denoiser networks timed by `--unet-sizes`: where the default's cost comes from (frames per call,
resolution), one network call each (an imagine makes n_sampling_steps of them)."""


def unet_timings(batches, repeats: int = 5) -> list[str]:
    """ms per sample of one denoiser call of each UNET_VARIANTS network (random weights), in turn."""
    from .config import VideoUNetConfig
    from .video_unet import VideoUNet
    rows = ['| network (one call) | batch | ms per sample, median / min |', '|---|---|---|']
    for b in batches:
        fns = {}
        for name, (kw, f, c, side, g) in UNET_VARIANTS.items():
            torch.manual_seed(0)
            h = max(1, f - 6)
            net = VideoUNet(VideoUNetConfig(**kw), n_frames=f, horizon=h, traj_dim=26, in_channels=c,
                            guide_channels=g).eval()
            args = (torch.randn(b, f, c, side, side), torch.zeros(b, f), torch.zeros(b, f, dtype=torch.bool),
                    torch.randn(b, c, side, side), torch.randn(b, h, 26), torch.randn(b, f, g, side, side))
            fns[name] = lambda net=net, args=args: net(*args)
        ts = {k: [] for k in fns}
        with torch.no_grad():
            for r in range(repeats + 1):
                for k, fn in fns.items():
                    t = time.perf_counter()
                    fn()
                    if r:
                        ts[k].append((time.perf_counter() - t) * 1e3 / b)
        rows += [f'| {k} | {b} | {np.median(v):.2f} / {min(v):.2f} |' for k, v in ts.items()]
    return rows


@entry_point('bench_imagination')
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--models', nargs='+', default=['default=preset:default', 'latent=preset:latent'],
                    help='name=PATH (checkpoint) or name=preset:NAME (random init; cost does not depend on the weights)')
    ap.add_argument('--contexts', default='data/term/heldout', help='bags the imagined episodes start from')
    ap.add_argument('--batches', type=int, nargs='+', default=[1, 8, 32])
    ap.add_argument('--steps', type=int, default=10, help='policy steps per environment per round')
    ap.add_argument('--rounds', type=int, default=5)
    ap.add_argument('--threads', type=int, default=1)
    ap.add_argument('--context-length', type=int, default=3, help="the policy's P (the shipped DPA's: 3)")
    ap.add_argument('--scenarios', nargs='+', default=None, help='simulator scenarios (default: the ten paper ones)')
    ap.add_argument('--out', default='', help='append the report (markdown) to this file')
    ap.add_argument('--parts', action='store_true', help='also time the parts of each model\'s imagined step')
    ap.add_argument('--part-repeats', type=int, default=5)
    ap.add_argument('--unet-sizes', action='store_true',
                    help='also time one call of denoiser networks by frames per call and resolution (UNET_VARIANTS)')
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    from i2d_policy.actions import DEFAULT_ACTION_SPACE
    from i2d_policy.policy_env import SimEnvConfig, SimPolicyEnv
    from i2d_sim_bridge.scenarios import PAPER_SCENARIOS

    scenarios = tuple(args.scenarios) if args.scenarios else tuple(PAPER_SCENARIOS)
    models = [build_model(s) for s in args.models]
    size = (models[0][1].config.image_height, models[0][1].config.image_width)
    sim_cfg = SimEnvConfig.with_camera(*size, scenarios=scenarios)
    ctx = {}
    for _name, m in models:
        key = (m.config.past_frames, m.config.horizon, m.config.image_height, m.config.image_width)
        if key not in ctx:
            ctx[key] = BagClipDataset(args.contexts, past_frames=key[0], horizon=key[1], size=key[2:],
                                      trajectory='plan')
    envs = {'simulator': lambda n: SimPolicyEnv(n, config=sim_cfg, context_length=args.context_length,
                                                action_space=DEFAULT_ACTION_SPACE)}
    for name, m in models:
        key = (m.config.past_frames, m.config.horizon, m.config.image_height, m.config.image_width)
        envs[name] = (lambda n, m=m, key=key: ImaginationPolicyEnv(
            m, ctx[key], n, DEFAULT_ACTION_SPACE, ImaginationEnvConfig(), context_length=args.context_length,
            image_size=size))
    load_before = _loadavg()
    started = _dt.datetime.now(_dt.timezone.utc)
    results = {}
    for b in args.batches:
        results[b] = measure(envs, b, args.steps, args.rounds, args.context_length, DEFAULT_ACTION_SPACE)
        print(f'batch {b}: ' + ', '.join(f'{k} median {np.median(v):.1f} best {max(v):.1f}' for k, v in results[b].items()),
              flush=True)
    load_after = _loadavg()
    lines = [f'## Imagination against the simulator ({started:%Y-%m-%d %H:%M} UTC)', '',
             '`python -m i2d_world_model.bench_imagination ' + ' '.join(argv if argv is not None else
                                                                       __import__('sys').argv[1:]) + '`', '',
             f'CPU: {cpu_model()}, torch {torch.__version__}, {args.threads} torch thread(s); '
             f'`/proc/loadavg` before `{load_before}`, after `{load_after}`. '
             f'Simulator: SimPolicyEnv, {len(scenarios)} scenarios, {size[0]} x {size[1]} camera, '
             f'context_length {args.context_length}; imagination: ImaginationPolicyEnv (stride 1) over '
             + ', '.join(f'{n} ({m.kind}, {m.config.edm.n_sampling_steps} sampler step(s))' for n, m in models)
             + f'. Random plans, no policy on either side; {args.rounds} rounds of {args.steps} steps per '
             'environment, alternating. Policy steps/s per environment (median / best round):', '',
             '| batch (sub-envs) | ' + ' | '.join(envs) + ' | ' + ' | '.join(f'{n} / simulator (medians)'
                                                                    for n, _ in models) + ' |',
             '|---' * (1 + len(envs) + len(models)) + '|']
    for b, r in results.items():
        sim = float(np.median(r['simulator']))
        lines.append(f'| {b} | ' + ' | '.join(f'{np.median(v):.1f} / {max(v):.1f}' for v in r.values()) + ' | '
                     + ' | '.join(f'{np.median(r[n]) / sim:.2f}x' for n, _ in models) + ' |')
    if args.parts:
        lines += ['', 'Where the time goes (the parts of one imagined step, timed in turn; '
                  f'`/proc/loadavg` now `{_loadavg()}`):', '']
        lines += part_timings(models, args.batches, args.part_repeats)
    if args.unet_sizes:
        lines += ['', 'One denoiser call by frames per call and resolution (random weights, timed in turn; '
                  f'`/proc/loadavg` now `{_loadavg()}`):', '']
        lines += unet_timings(args.batches, args.part_repeats)
    report = '\n'.join(lines) + '\n'
    print(report)
    if args.out:
        with open(args.out, 'a') as f:
            f.write('\n' + report)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
