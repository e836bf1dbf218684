"""Measure a world-model preset on this machine: parameters, FLOPs, imagine latency, throughput, train step.

    python -m i2d_world_model.bench --preset default --threads 2
    python -m i2d_world_model.bench --preset default --model autoregressive
    python -m i2d_world_model.bench --latent-probe      # the latent-space alternative, latency only
    python -m i2d_world_model.bench --plan-warp-cost    # imagine with vs without the plan-warp guide, interleaved

Timings are min and median over repeats (the machine's cores are shared; the min is the
uncontended cost). Weights are random: cost does not depend on them.
"""

from __future__ import annotations

import argparse
import time

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from i2d_common.graceful_stop import entry_point

from . import config as C
from .autoregressive import AutoregressiveWorldModel
from .config import EDMConfig, VideoUNetConfig
from .edm import Denoiser, sample
from .video_unet import VideoUNet
from .world_model import DiffDreamer


def _times(fn, repeats: int, warmup: int = 1) -> tuple[float, float]:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    ts.sort()
    return ts[0], ts[len(ts) // 2]


def _inputs(cfg: C.WorldModelConfig, b: int):
    ctx = torch.randint(0, 256, (b, cfg.context_frames, *cfg.frame_shape), dtype=torch.uint8)
    traj = torch.zeros(b, cfg.horizon, 2)
    traj[..., 0] = torch.arange(1, cfg.horizon + 1, dtype=torch.float32)
    return ctx, traj


def bench_model(model: nn.Module, batches=(1, 8, 32), train_batch: int = 8, repeats: int = 10) -> dict:
    cfg = model.config
    out = {'params': sum(p.numel() for p in model.parameters())}
    x = torch.zeros(1, model.denoiser.net.n_frames, *cfg.frame_shape)
    sig = torch.ones(1, x.shape[1])
    sig[:, :cfg.context_frames] = 0
    emb = torch.zeros(1, model.denoiser.net.horizon, cfg.trajectory.embed_dim)
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        model.denoiser(x, sig, x[:, 0], emb)
    out['gflop_per_denoiser_call'] = fc.get_total_flops() / 1e9
    for b in batches:
        ctx, traj = _inputs(cfg, b)
        mn, md = _times(lambda: model.imagine(ctx, traj, seed=0), repeats if b == 1 else max(2, repeats // 4))
        out[f'imagine_b{b}_ms'] = (mn * 1e3, md * 1e3)
        out[f'imagine_b{b}_per_s'] = b / mn
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    frames = torch.randint(0, 256, (train_batch, cfg.clip_frames, *cfg.frame_shape), dtype=torch.uint8)
    batch = {'frames': frames, 'trajectory': _inputs(cfg, train_batch)[1],
             'rewards': torch.zeros(train_batch, cfg.horizon)}

    def step():
        loss, _ = model.loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    mn, md = _times(step, max(3, repeats // 2))
    out['train_ms_per_clip'] = (mn / train_batch * 1e3, md / train_batch * 1e3)
    return out


class _ProbeAutoencoder(nn.Module):
    """Untrained f=4 conv autoencoder, 3x64x64 <-> 4x16x16: only to time the latent alternative."""

    def __init__(self, c: int = 32, latent: int = 4):
        super().__init__()
        self.enc = nn.Sequential(nn.Conv2d(3, c, 3, padding=1), nn.SiLU(), nn.Conv2d(c, c, 4, 2, 1), nn.SiLU(),
                                 nn.Conv2d(c, 2 * c, 4, 2, 1), nn.SiLU(), nn.Conv2d(2 * c, latent, 3, padding=1))
        self.dec = nn.Sequential(nn.Conv2d(latent, 2 * c, 3, padding=1), nn.SiLU(),
                                 nn.ConvTranspose2d(2 * c, c, 4, 2, 1), nn.SiLU(),
                                 nn.ConvTranspose2d(c, c, 4, 2, 1), nn.SiLU(), nn.Conv2d(c, 3, 3, padding=1))


def latent_probe(repeats: int = 10) -> dict:
    """imagine-equivalent latency in a 4x16x16 latent space with a U-Net of about the default's size."""
    cfg = C.default()
    ae = _ProbeAutoencoder().eval()
    ucfg = VideoUNetConfig(patch_size=1, channels=(64, 96, 128), temporal_from_level=0)
    net = Denoiser(VideoUNet(ucfg, n_frames=cfg.clip_frames, horizon=cfg.horizon,
                             traj_dim=cfg.trajectory.embed_dim, in_channels=4), EDMConfig()).eval()
    ctx, _ = _inputs(cfg, 1)
    emb = torch.zeros(1, cfg.horizon, cfg.trajectory.embed_dim)

    @torch.no_grad()
    def imagine():
        z = ae.enc(ctx[0].float() / 127.5 - 1).unsqueeze(0)  # (1, P+1, 4, 16, 16)
        clip = sample(lambda c, s: net(c, s, z[:, -1], emb), z, cfg.horizon, EDMConfig(),
                      torch.Generator().manual_seed(0))
        return ae.dec(clip[0, cfg.context_frames:])
    mn, md = _times(imagine, repeats)
    return {'params_unet': sum(p.numel() for p in net.parameters()),
            'params_ae': sum(p.numel() for p in ae.parameters()), 'imagine_b1_ms': (mn * 1e3, md * 1e3)}


def plan_warp_cost(repeats: int = 20, batch: int = 1, bf16: bool = False) -> dict:
    """Imagine latency of the default DiffDreamer without and with the plan-warp guide, the two
    calls alternating (so both see the same machine load), and the guide's own cost; bf16: under
    CPU bf16 autocast, as the node's precision 'bf16'."""
    plain, warped = DiffDreamer(C.default()).eval(), DiffDreamer(C.default().replace(plan_warp=True)).eval()
    ctx, traj = _inputs(plain.config, batch)
    traj[..., 1] = torch.linspace(0, 1.5, plain.config.horizon)
    cur = ctx[:, -1].float() / 127.5 - 1
    ts = {'without': [], 'with': [], 'guide': []}
    with torch.no_grad(), torch.autocast('cpu', dtype=torch.bfloat16, enabled=bf16):
        for i in range(repeats + 1):
            for name, model in (('without', plain), ('with', warped)):
                t = time.perf_counter()
                model.imagine(ctx, traj, seed=0)
                if i:
                    ts[name].append(time.perf_counter() - t)
            t = time.perf_counter()
            warped.guide(cur, traj)
            if i:
                ts['guide'].append(time.perf_counter() - t)
    out = {}
    for name, v in ts.items():
        v.sort()
        out[f'{name}_ms'] = (v[0] * 1e3, v[len(v) // 2] * 1e3)
    out['ratio_of_medians'] = out['with_ms'][1] / out['without_ms'][1]
    return out


@entry_point('bench')
def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--preset', default='default', choices=sorted(C.PRESETS))
    ap.add_argument('--model', default='diffdreamer', choices=['diffdreamer', 'autoregressive'])
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--repeats', type=int, default=10)
    ap.add_argument('--latent-probe', action='store_true')
    ap.add_argument('--plan-warp', action='store_true', help='bench the preset with config.plan_warp on')
    ap.add_argument('--plan-warp-cost', action='store_true',
                    help='imagine (batch 1, default preset) with and without the plan-warp guide, alternating')
    ap.add_argument('--bf16', action='store_true', help='--plan-warp-cost under bf16 autocast (the node on this CPU)')
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.latent_probe:
        res = latent_probe(args.repeats)
    elif args.plan_warp_cost:
        res = plan_warp_cost(args.repeats, bf16=args.bf16)
    else:
        cls = DiffDreamer if args.model == 'diffdreamer' else AutoregressiveWorldModel
        cfg = C.PRESETS[args.preset]()
        res = bench_model(cls(cfg.replace(plan_warp=True) if args.plan_warp else cfg), repeats=args.repeats)
    for k, v in res.items():
        if isinstance(v, tuple):
            print(f'{k:28s} min {v[0]:9.1f}  median {v[1]:9.1f}')
        elif isinstance(v, float):
            print(f'{k:28s} {v:.2f}')
        else:
            print(f'{k:28s} {v}')


if __name__ == '__main__':
    raise SystemExit(main())
