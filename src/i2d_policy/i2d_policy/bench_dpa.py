"""Measure the DPA's CPU costs: per-frame backbone, state from a frame context, K-step sampling.

    python -m i2d_policy.bench_dpa [--threads 1] [--repeats 7] [--image 64]

Prints the median (and minimum) wall time of each stage over ``--repeats`` runs after a warm-up.
The sampler is timed eager and with the traced + frozen U-Net (:func:`i2d_policy.ddim.trace_eps_net`).
"""
from __future__ import annotations

import argparse
import statistics
import time
from typing import Callable

import torch

from i2d_common.graceful_stop import entry_point

from .ddim import DDIMSampler, DiffusionConfig, trace_eps_net
from .state_encoder import FrameContext, StateEncoder, StateEncoderConfig
from .unet1d import UNet1D, UNet1DConfig


def timed(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """(median, min) milliseconds of ``fn`` over ``repeats`` runs, after two warm-up runs."""
    fn()
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), min(times)


@entry_point('bench_dpa')
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--threads', type=int, default=1, help='torch intra-op threads')
    parser.add_argument('--repeats', type=int, default=7, help='timed runs per measurement')
    parser.add_argument('--image', type=int, default=64, help='square frame size in pixels')
    parser.add_argument('--steps', type=int, default=50, help='K, denoising steps')
    parser.add_argument('--skip-encoder', action='store_true', help='time only the sampler')
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    r = args.repeats
    print(f'torch {torch.__version__}, {args.threads} thread(s), median (min) of {r} runs')

    with torch.inference_mode():
        if not args.skip_encoder:
            enc = StateEncoder(StateEncoderConfig(image_size=(args.image, args.image))).eval()
            n = enc.cfg.n_frames
            one = torch.randint(0, 256, (1, 1, 3, args.image, args.image), dtype=torch.uint8)
            clip = torch.randint(0, 256, (1, n, 3, args.image, args.image), dtype=torch.uint8)
            tokens = enc.encode_frames(clip)
            ctx = FrameContext(enc)
            ctx.push(one[0, 0])

            def stream_step() -> None:
                ctx.push(one[0, 0])
                ctx.state()

            for name, fn in [(f'EfficientNet-B0, 1 frame {args.image}x{args.image}', lambda: enc.encode_frames(one)),
                             (f'EfficientNet-B0, {n} frames', lambda: enc.encode_frames(clip)),
                             (f'transformer + MLP on {n} tokens', lambda: enc.forward_tokens(tokens)),
                             (f'full encoder on {n} frames', lambda: enc(clip)),
                             ('FrameContext push + state', stream_step)]:
                med, low = timed(fn, r)
                print(f'{name:44s} {med:8.1f} ms ({low:.1f})')

    sampler = DDIMSampler(DiffusionConfig(n_steps=args.steps))
    variants = [('U-Net default (1,2) x1 block', UNet1DConfig()),
                ('U-Net (1,2) x2 blocks (Diffuser counts)', UNet1DConfig(blocks_per_level=2, mid_blocks=2)),
                ('U-Net (1,2,4) x2 blocks', UNet1DConfig(dim_mults=(1, 2, 4), blocks_per_level=2, mid_blocks=2))]
    for name, cfg in variants:
        net = UNet1D(cfg).eval()
        n_params = sum(p.numel() for p in net.parameters()) / 1e6
        for batch in (1, 64):
            cond = torch.randn(batch, cfg.cond_dim)
            traced = trace_eps_net(net, batch)
            reps = r if batch == 1 else max(2, r // 3)
            e = timed(lambda: sampler.sample(net, cond, seed=0, eta=0.0), reps)
            t = timed(lambda: sampler.sample(traced, cond, seed=0, eta=0.0), reps)
            print(f'{name} ({n_params:.2f} M) K={args.steps} B={batch:<3d} eager {e[0]:7.1f} ms ({e[1]:.1f}), '
                  f'traced {t[0]:7.1f} ms ({t[1]:.1f})')
            if batch == 64 and cfg == UNet1DConfig():
                c = timed(lambda: sampler.sample(traced, cond, seed=0, eta=1.0, return_chain=True), reps)
                print(f'{name} K={args.steps} B=64 rollout (eta 1, chain + log-probs), traced {c[0]:7.1f} ms ({c[1]:.1f})')


if __name__ == '__main__':
    raise SystemExit(main())
