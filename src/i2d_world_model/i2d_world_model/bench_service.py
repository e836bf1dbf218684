"""Benchmark of the world model as the stack uses it: one imagine through the ROS service and in-core,
batched imagination throughput, training throughput and peak memory.

    python -m i2d_world_model.bench_service --preset default --threads 2 --out docs/benchmarks/world_model.md
    python -m i2d_world_model.bench_service --checkpoint runs/wm/x/model.pt --separate-process --threads 1

- service: the `diffdreamer` node (random init of the preset, same cost as trained weights, or
  `--checkpoint`: a trained model, e.g. to compare two configurations) and a
  client node in one process, spun by a MultiThreadedExecutor on a background thread, loopback
  DDS on a free domain id; one request = P+1 rgb8 frames + an H-pose Path, round trip measured
  from call_async to the response (includes message (de)serialisation, decode, imagine, encode).
- in-core: the node's own model's `DiffDreamer.imagine` at batch 1 (no ROS), one call after each
  request (interleaved, so both see the same load from the machine's other jobs).
- throughput: `imagine` at batch B -> imagined policy steps per second = B * H / time.
- training: AdamW step of `DiffDreamer.loss` on random clips of batch `--train-batch` -> clips/s.
- memory: resource.getrusage ru_maxrss (peak resident set of the process, so monotone over the
  phases: each phase's value is the peak so far) and tracemalloc's peak of Python-heap
  allocations (torch tensors are not seen by tracemalloc).
The machine's 2 cores are shared with other engineers' jobs: p50 / p99 over repeats are given,
and /proc/loadavg before and after.
"""
from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import resource
import sys
import threading
import time
import tracemalloc

import numpy as np
import torch

from i2d_common.graceful_stop import entry_point

from . import config as C
from .world_model import DiffDreamer

GOAL_MS = 250.0


def _pct(ts: list[float]) -> dict[str, float]:
    a = np.asarray(ts) * 1e3
    return {'p50': float(np.percentile(a, 50)), 'p99': float(np.percentile(a, 99)), 'min': float(a.min()), 'n': len(a)}


def _maxrss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def _loadavg() -> str:
    try:
        return open('/proc/loadavg').read().strip()
    except OSError:
        return 'n/a'


def _inputs(cfg: C.WorldModelConfig, b: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    ctx = torch.randint(0, 256, (b, cfg.context_frames, *cfg.frame_shape), generator=g, dtype=torch.uint8)
    traj = torch.zeros(b, cfg.horizon, 2)
    traj[..., 0] = torch.arange(1, cfg.horizon + 1, dtype=torch.float32)
    traj[..., 1] = 0.1 * traj[..., 0]
    return ctx, traj


def _autocast(precision: str):
    """The imagine precision of the node (diffdreamer_node.ImagineServer): bf16 = autocast."""
    return torch.autocast('cpu', dtype=torch.bfloat16, enabled=precision == 'bf16')


def _request(cfg: C.WorldModelConfig):
    """An ImagineFutures request for ``cfg``: P+1 random rgb8 frames and an H-pose Path (dY 0.1 m/m)."""
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path

    from i2d_common.image import numpy_to_image
    from i2d_interfaces.srv import ImagineFutures

    rng = np.random.default_rng(0)
    req = ImagineFutures.Request()
    req.context = [numpy_to_image(rng.integers(0, 256, (cfg.image_height, cfg.image_width, 3), dtype=np.uint8))
                   for _ in range(cfg.context_frames)]
    req.trajectory = Path()
    req.trajectory.header.frame_id = 'base_link'
    for i in range(cfg.horizon):
        ps = PoseStamped()
        ps.pose.position.x, ps.pose.position.y = float(i + 1), 0.1 * (i + 1)
        req.trajectory.poses.append(ps)
    return req


def bench_core(model: DiffDreamer, repeats: int, batches: list[int], precision: str = 'fp32') -> dict:
    cfg = model.config
    out = {'throughput': {}}
    for b in batches:
        ctx, traj = _inputs(cfg, b)
        with _autocast(precision):
            model.imagine(ctx, traj, seed=0)
        ts = []
        for i in range(max(2, min(5, repeats // 4))):
            t = time.perf_counter()
            with _autocast(precision):
                model.imagine(ctx, traj, seed=i)
            ts.append(time.perf_counter() - t)
        med = float(np.median(ts))
        out['throughput'][b] = {'ms': med * 1e3, 'steps_per_s': b * cfg.horizon / med, 'imagines_per_s': b / med}
    out['rss_after_throughput'] = _maxrss_mib()
    return out


def bench_train(model: DiffDreamer, batch: int, repeats: int) -> dict:
    cfg = model.config
    g = torch.Generator().manual_seed(1)
    data = {'frames': torch.randint(0, 256, (batch, cfg.clip_frames, *cfg.frame_shape), generator=g, dtype=torch.uint8),
            'trajectory': _inputs(cfg, batch)[1], 'rewards': torch.zeros(batch, cfg.horizon)}
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    model.train()

    def step():
        loss, _ = model.loss(data)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    step()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        step()
        ts.append(time.perf_counter() - t)
    model.eval()
    med = float(np.median(ts))
    return {'train_step_ms': med * 1e3, 'clips_per_s': batch / med, 'batch': batch, 'n': repeats,
            'rss_after_train': _maxrss_mib()}


def _model_params(preset: str, checkpoint: str) -> dict:
    """The node's parameters that choose its model: a checkpoint, or a random init of the preset."""
    return {'checkpoint': checkpoint} if checkpoint else {'allow_random_init': True, 'preset': preset}


def bench_service(preset: str, threads: int, repeats: int, precision: str = 'fp32', checkpoint: str = '') -> dict:
    """Round trips of one imagine request through world_model/imagine (in-process node + client)."""
    from i2d_common.dds import apply_to_process, free_domain_id
    apply_to_process(free_domain_id())
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from i2d_interfaces.srv import ImagineFutures

    from .diffdreamer_node import SERVICE, DiffDreamerNode

    ctx = Context()
    rclpy.init(context=ctx)
    node = peer = ex = spin = None
    try:
        node = DiffDreamerNode(context=ctx, parameter_overrides=[
            *(Parameter(k, value=v) for k, v in _model_params(preset, checkpoint).items()),
            Parameter('threads', value=threads), Parameter('warmup', value=1), Parameter('log_period', value=3600.0),
            Parameter('precision', value=precision)])
        cfg = node.server.model.config
        peer = Node('bench_client', context=ctx)
        client = peer.create_client(ImagineFutures, SERVICE)
        ex = MultiThreadedExecutor(num_threads=2, context=ctx)
        ex.add_node(node)
        ex.add_node(peer)
        spin = threading.Thread(target=ex.spin, daemon=True)
        spin.start()
        if not client.wait_for_service(timeout_sec=30):
            raise RuntimeError(f'{SERVICE} did not appear')
        req = _request(cfg)

        def call(seed: int):
            req.seed = seed
            done = threading.Event()
            fut = client.call_async(req)
            fut.add_done_callback(lambda _f: done.set())
            if not done.wait(60):
                raise RuntimeError('no response within 60 s')
            res = fut.result()
            if not res.success:
                raise RuntimeError(f'request failed: {res.message}')
            return res
        call(0)
        model = node.server.model
        c_ctx, c_traj = _inputs(cfg, 1)
        with _autocast(precision):
            model.imagine(c_ctx, c_traj, seed=0)
        ts, inner, core = [], [], []
        for i in range(repeats):  # interleaved, so service and in-core see the same machine load
            s0 = node.server.total_s
            t = time.perf_counter()
            call(i + 1)
            ts.append(time.perf_counter() - t)
            inner.append(node.server.total_s - s0)
            t = time.perf_counter()
            with _autocast(precision):
                model.imagine(c_ctx, c_traj, seed=i + 1)
            core.append(time.perf_counter() - t)
        return {'service': _pct(ts), 'handler': _pct(inner), 'core_b1': _pct(core), 'horizon': cfg.horizon,
                'context_frames': cfg.context_frames, 'size': f'{cfg.image_width}x{cfg.image_height}',
                'rss_after_service': _maxrss_mib()}
    finally:
        if ex is not None:
            ex.shutdown()
            if spin is not None:
                spin.join(timeout=5)
        for n in (node, peer):
            if n is not None:
                n.destroy_node()
        rclpy.try_shutdown(context=ctx)


def bench_service_process(preset: str, threads: int, repeats: int, precision: str = 'fp32',
                          start_timeout: float = 120.0, checkpoint: str = '') -> dict:
    """Round trips to a `diffdreamer` node running in a process of its own (as a deployment runs
    it): the client alone in this process, spun in the calling thread."""
    import subprocess
    import tempfile

    from ament_index_python.packages import get_package_prefix

    from i2d_common.dds import apply_to_process, free_domain_id, ros_environment
    domain = free_domain_id()
    apply_to_process(domain)
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from i2d_interfaces.srv import ImagineFutures

    from .diffdreamer_node import SERVICE

    exe = os.path.join(get_package_prefix('i2d_world_model'), 'lib', 'i2d_world_model', 'diffdreamer')
    params = {**{k: str(v).lower() if isinstance(v, bool) else v for k, v in _model_params(preset, checkpoint).items()},
              'threads': str(threads), 'warmup': '1', 'precision': precision, 'log_period': '3600.0'}
    cmd = [str(exe), '--ros-args'] + [a for k, v in params.items() for a in ('-p', f'{k}:={v}')]
    log = tempfile.NamedTemporaryFile(prefix='i2d-bench-diffdreamer-', suffix='.log', delete=False)
    proc = subprocess.Popen(cmd, env=ros_environment(domain), stdout=log, stderr=subprocess.STDOUT)
    ctx = Context()
    rclpy.init(context=ctx)
    peer = None
    try:
        cfg = DiffDreamer.load(checkpoint).config if checkpoint else C.PRESETS[preset]()
        peer = Node('bench_client', context=ctx)
        client = peer.create_client(ImagineFutures, SERVICE)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(peer)
        deadline = time.monotonic() + start_timeout
        while not client.service_is_ready():
            if proc.poll() is not None:
                raise RuntimeError(f'diffdreamer exited with {proc.returncode}: see {log.name}')
            if time.monotonic() > deadline:
                raise RuntimeError(f'{SERVICE} did not appear in {start_timeout} s: see {log.name}')
            ex.spin_once(timeout_sec=0.1)
        req = _request(cfg)
        ts = []
        for i in range(repeats + 1):
            req.seed = i
            t = time.perf_counter()
            fut = client.call_async(req)
            ex.spin_until_future_complete(fut, timeout_sec=60.0)
            if not fut.done() or not fut.result().success:
                raise RuntimeError(f'request {i} failed: {fut.result().message if fut.done() else "no answer in 60 s"}')
            if i > 0:  # the first one is a warm-up
                ts.append(time.perf_counter() - t)
        return {'service_process': _pct(ts)}
    finally:
        if peer is not None:
            peer.destroy_node()
        rclpy.try_shutdown(context=ctx)
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def _cpu_model() -> str:
    from i2d_common.device import cpu_model
    return cpu_model()


def report(res: dict, args, command: str) -> str:
    s, h, c = res['service']['service'], res['service']['handler'], res['service']['core_b1']
    tr = res['train']
    lines = [
        '# World model (DiffDreamer) benchmark',
        '',
        f'Measured {res["date"]} with `{command}`',
        '',
        f'Machine: {_cpu_model()} (torch CPU capability {torch.backends.cpu.get_cpu_capability()}), '
        f'`uname -m` = {res["arch"]}, `nproc` = {res["nproc"]}, torch {torch.__version__}, '
        f'{args.threads} torch threads, preset `{args.preset if not args.checkpoint else "of the checkpoint"}` ({res["params"] / 1e6:.2f} M parameters, '
        f'{res["service"]["size"]}, P+1 = {res["service"]["context_frames"]}, H = {res["service"]["horizon"]}, '
        f'{res["sampler_steps"]} Euler steps, plan-warp guide {"on" if res["plan_warp"] else "off"}), '
        f'imagine precision **{res["precision"]}** (training: fp32), '
        + (f'weights of `{args.checkpoint}`.' if args.checkpoint else 'random weights (cost does not depend on them).'),
        f'`/proc/loadavg` before: `{res["load_before"]}`, after: `{res["load_after"]}` (above ~1 other jobs '
        'shared the 2 cores; the min is then the least-contended run).',
        '',
        f'Goal: one request < {GOAL_MS:.0f} ms on this 2-core CPU.',
        '',
        '| measurement | p50 | p99 | min | n |',
        '|---|---|---|---|---|',
        f'| one imagine request (H = {res["service"]["horizon"]}) through `world_model/imagine`, round trip | '
        f'{s["p50"]:.0f} ms | {s["p99"]:.0f} ms | {s["min"]:.0f} ms | {s["n"]} |',
        f'| of which inside the service handler (decode + imagine + encode) | {h["p50"]:.0f} ms | {h["p99"]:.0f} ms | '
        f'{h["min"]:.0f} ms | {h["n"]} |',
    ] + ([
        f'| one request to a `diffdreamer` node in its own process, round trip | '
        f'{res["process"]["p50"]:.0f} ms | {res["process"]["p99"]:.0f} ms | {res["process"]["min"]:.0f} ms | '
        f'{res["process"]["n"]} |'] if res.get('process') else []) + [
        f'| in-core `DiffDreamer.imagine`, batch 1 (same model, interleaved with the requests) | {c["p50"]:.0f} ms | {c["p99"]:.0f} ms | {c["min"]:.0f} ms | {c["n"]} |',
        '',
        f'Goal met at p50: **{"yes" if s["p50"] < GOAL_MS else "no"}**; at p99: **{"yes" if s["p99"] < GOAL_MS else "no"}**'
        + (f'; node in its own process, p50: **{"yes" if res["process"]["p50"] < GOAL_MS else "no"}**'
           if res.get('process') else '') + '.',
        '',
        '| batched imagination, batch | median time per imagine call | imagined policy steps/s | imagines/s |',
        '|---|---|---|---|',
    ]
    for b, t in res['core']['throughput'].items():
        lines.append(f'| {b} | {t["ms"]:.0f} ms | {t["steps_per_s"]:.1f} | {t["imagines_per_s"]:.2f} |')
    lines += [
        '',
        f'Training (AdamW step of `DiffDreamer.loss`, batch {tr["batch"]}, median of {tr["n"]}): '
        f'{tr["train_step_ms"]:.0f} ms per step, **{tr["clips_per_s"]:.1f} clips/s** '
        f'(~{tr["clips_per_s"] * 3600 / 1000:.0f} k clips per hour).',
        '',
        'Peak memory (ru_maxrss, peak resident set of the whole process so far, MiB): '
        f'after service + in-core latency {res["service"]["rss_after_service"]:.0f}, '
        f'after batched imagination {res["core"]["rss_after_throughput"]:.0f}, after training {tr["rss_after_train"]:.0f}. '
        f'tracemalloc peak of Python-heap allocations (not torch tensors): {res["tracemalloc_peak_mib"]:.1f} MiB.',
        '',
    ]
    return '\n'.join(lines)


@entry_point('bench_service')
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--preset', default='default', choices=sorted(C.PRESETS))
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--repeats', type=int, default=30, help='requests for the latency percentiles')
    ap.add_argument('--batches', default='1,4,8', help='batch sizes of the throughput measurement')
    ap.add_argument('--train-batch', type=int, default=8)
    ap.add_argument('--train-repeats', type=int, default=4)
    ap.add_argument('--out', default='', help='markdown report to write (default: print only)')
    ap.add_argument('--append', action='store_true', help='append to --out as a further section instead of replacing it')
    ap.add_argument('--separate-process', action='store_true',
                    help='also time requests to a diffdreamer node started as a process of its own')
    ap.add_argument('--checkpoint', default='', help='serve and time this DiffDreamer checkpoint instead of a random '
                    'init of --preset')
    ap.add_argument('--precision', default='auto', choices=('auto', 'fp32', 'bf16'),
                    help="imagine precision, as the node's parameter (auto: bf16 where the CPU has it)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    tracemalloc.start()
    res = {'date': dt.datetime.now(dt.timezone.utc).strftime('%Y-%m-%d %H:%M UTC'), 'arch': platform.machine(),
           'nproc': os.cpu_count(), 'load_before': _loadavg()}
    from i2d_common.device import resolve_precision
    res['precision'] = resolve_precision(args.precision, torch.device('cpu'))
    res['service'] = bench_service(args.preset, args.threads, args.repeats, res['precision'], args.checkpoint)
    if args.separate_process:
        res['process'] = bench_service_process(args.preset, args.threads, args.repeats, res['precision'],
                                               checkpoint=args.checkpoint)['service_process']
    torch.manual_seed(0)
    model = (DiffDreamer.load(args.checkpoint) if args.checkpoint else DiffDreamer(C.PRESETS[args.preset]())).eval()
    res['plan_warp'] = model.config.plan_warp
    res['params'] = sum(p.numel() for p in model.parameters())
    res['sampler_steps'] = model.config.edm.n_sampling_steps
    res['core'] = bench_core(model, args.repeats, [int(b) for b in args.batches.split(',')], res['precision'])
    res['train'] = bench_train(model, args.train_batch, args.train_repeats)
    res['tracemalloc_peak_mib'] = tracemalloc.get_traced_memory()[1] / 2 ** 20
    res['load_after'] = _loadavg()
    command = 'python -m i2d_world_model.bench_service ' + ' '.join(argv if argv is not None else sys.argv[1:])
    text = report(res, args, command.strip())
    print(text)
    if args.out:
        os.makedirs(os.path.dirname(args.out) or '.', exist_ok=True)
        if args.append and os.path.exists(args.out):
            with open(args.out, 'a') as f:
                f.write('\n' + text.replace('# World model (DiffDreamer) benchmark', f'## Run with {args.threads} thread(s)', 1))
        else:
            with open(args.out + '.tmp', 'w') as f:
                f.write(text)
            os.replace(args.out + '.tmp', args.out)
    return 0


if __name__ == '__main__':
    sys.exit(main())
