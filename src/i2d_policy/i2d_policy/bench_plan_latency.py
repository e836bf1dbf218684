"""Plan latency of the DPA: camera frame in -> nav_msgs/Path out, p50 / p99, with a breakdown.

    python -m i2d_policy.bench_plan_latency [--plans 200] [--ros] [--checkpoint C] \\
        [--paths eager traced_unet traced unrolled onnx] [--threads 1] [--compile] \\
        [--out docs/benchmarks/dpa_latency.md]

It prints the path it ran: the CPU (``i2d_common.device.cpu_model``), torch's SIMD kernels
(``torch.backends.cpu.get_cpu_capability()``: AVX512 / AVX2 / DEFAULT), the precision (fp32: the
DPA has no reduced-precision path), the onnxruntime (and onnx) version and, per variant and node,
the fast path that really ran ('onnx' falls back to 'unrolled' where onnxruntime is missing or
differs).

In-core (no ROS transport): for every variant the same frames go through exactly what the node
does per plan: ``image_to_numpy`` (decode), ``FrameContext.push`` (one backbone pass), the
transformer + MLP (state), the K-step DDIM sampler, and bins -> waypoints -> ``nav_msgs/Path``
(convert). The variants run round-robin, one plan each per round in a rotating order, so a
machine shared with other jobs slows them alike: compare their ratios, within one run.
``naive`` re-encodes all P + 1 frames with ``predict_action(frames=...)`` (no token cache), for
reference.

Through ROS (``--ros``): one ``dpa_policy`` process per node variant (``--ros-paths``), each in
its own namespace; this process publishes an ``Image`` + ``StepStatus`` (plan_due) pair stamped t
and times from just before the image is published until the ``Path`` stamped t arrives. The
requests alternate between the processes.

Without ``--checkpoint`` the paper-size actor is randomly initialised (latency does not depend on
the weights). ``--compile`` adds a variant whose U-Net step is ``torch.compile``'d (inductor);
``--diffuser-unet`` adds ``traced`` on an actor whose U-Net has Diffuser's two residual blocks per
level and two middle blocks (the default before the latency work: another network).
The machine's load (``/proc/loadavg``) is recorded before and after each part.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from i2d_common.graceful_stop import entry_point
from i2d_common.image import image_to_numpy, numpy_to_image
from i2d_common.stamps import ns_to_stamp

from .dpa import DiffusionPolicyActor
from .dpa_policy_node import FAST_PATHS, DPAPlanner, DPAPlannerConfig, build_actor, plan_to_path, plan_seed

STAGES = ('decode', 'push', 'state', 'sample', 'convert')
PATH_CHOICES = FAST_PATHS + tuple(f'{p}_nchw' for p in FAST_PATHS if p != 'eager')


def loadavg() -> str:
    try:
        return ' '.join(Path('/proc/loadavg').read_text().split()[:3])
    except OSError:
        return 'n/a'


def percentiles(values: list[float]) -> tuple[float, float, float]:
    """(p50, p99, mean) of ``values``."""
    a = np.asarray(values, dtype=np.float64)
    return float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.mean())


class CompiledEpsNet:
    """The U-Net's per-step part through torch.compile (inductor), FiLM eager."""

    def __init__(self, unet: torch.nn.Module) -> None:
        self.cfg = unet.cfg
        self._unet = unet
        self._step = torch.compile(unet.forward_with_film, dynamic=False, fullgraph=True)

    def film(self, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self._unet.film(t, cond)

    def forward_with_film(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        return self._step(x, film)

    def __call__(self, x, t, cond):
        return self.forward_with_film(x, self.film(t, cond))


def _split_path(name: str) -> tuple[str, bool]:
    """'<path>_nchw' -> (path, True): that fast path with the NCHW backbone (channels_last off, the
    planner before 2026-12-17); '<path>' -> (path, False)."""
    return (name[:-5], True) if name.endswith('_nchw') else (name, False)


def _enc_label(n: int) -> str:
    """encoder_threads in a variant / node-namespace name: 'auto' for -1 (a ROS name has no '-')."""
    return 'auto' if n < 0 else str(n)


# ------------------------------------------------------------------------------ in-core
class Variant:
    """One way of planning; ``run(msg, seed)`` returns per-stage milliseconds."""

    def __init__(self, name: str, planner: DPAPlanner | None = None, naive_actor: Any = None,
                 threads: int = 0) -> None:
        self.name, self.planner, self.naive, self.threads = name, planner, naive_actor, threads
        if planner is not None and planner.fast_path != planner.cfg.fast_path:
            self.name = f'{name} (ran {planner.fast_path})'
        self.times: dict[str, list[float]] = {s: [] for s in STAGES + ('total',)}
        self._frames: list[torch.Tensor] = []

    def run(self, msg, seed: int, stamp) -> None:
        if self.threads and torch.get_num_threads() != self.threads:
            torch.set_num_threads(self.threads)
        t0 = time.perf_counter()
        if self.planner is not None:
            pl = self.planner
            frame = image_to_numpy(msg, 'rgb8', expect_size=pl.image_size)
            t1 = time.perf_counter()
            pl.push(frame)
            t2 = time.perf_counter()
            state = pl.state()
            t3 = time.perf_counter()
            bins = pl.sample(state, seed)
            t4 = time.perf_counter()
            plan_to_path(pl.action_space, bins, stamp)
        else:  # naive: re-encode the whole context every plan
            actor = self.naive
            frame = image_to_numpy(msg, 'rgb8', expect_size=tuple(actor.cfg.encoder.image_size))
            t1 = time.perf_counter()
            self._frames = (self._frames + [torch.from_numpy(frame).permute(2, 0, 1)])[-actor.cfg.encoder.n_frames:]
            clip = torch.stack([self._frames[0]] * (actor.cfg.encoder.n_frames - len(self._frames)) + self._frames)[None]
            t2 = t3 = time.perf_counter()
            bins = actor.predict_action(frames=clip, seed=seed)['bins'][0].numpy()
            t4 = time.perf_counter()
            plan_to_path(actor.action_space, bins, stamp)
        t5 = time.perf_counter()
        for name, dt in zip(STAGES + ('total',), (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t5 - t0)):
            self.times[name].append(dt * 1e3)


def in_core(args, log: Callable[[str], None]) -> tuple[list[Variant], dict[str, Any]]:
    torch.set_num_threads(args.threads)
    base = DPAPlannerConfig(checkpoint=args.checkpoint or '', allow_random_init=not args.checkpoint,
                            denoising_steps=args.steps, device='cpu', threads=args.threads, warmup=3)
    actor, source = build_actor(base)
    info: dict[str, Any] = {'source': source, 'K': actor.sampler.n_steps,
                            'P': actor.cfg.encoder.context_length, 'image': actor.cfg.encoder.image_size,
                            'setup_s': {}}
    variants = []
    for name in args.paths:
        for enc in args.encoder_threads:
            label = name if len(args.encoder_threads) == 1 else f'{name}_enc{_enc_label(enc)}'
            if name == 'naive':
                if enc == args.encoder_threads[0]:  # predict_action: one thread count throughout
                    variants.append(Variant('naive', naive_actor=actor, threads=args.threads))
                continue
            path, nchw = _split_path(name)
            cfg = DPAPlannerConfig(fast_path='traced' if path == 'compiled' else path, threads=args.threads,
                                   encoder_threads=enc, warmup=3, channels_last=not nchw)
            t0 = time.perf_counter()
            if path == 'compiled':
                planner = DPAPlanner(cfg, actor=actor, eps_net=CompiledEpsNet(actor.unet))
                info['setup_s'][label] = time.perf_counter() - t0
            else:
                planner = DPAPlanner(cfg, actor=actor)
                info['setup_s'][label] = planner.setup_seconds
            log(f'  {label}: set up in {info["setup_s"][label]:.1f} s; ' + planner.describe())
            variants.append(Variant(label, planner=planner, threads=args.threads))
    if args.diffuser_unet:
        from .dpa import DPAConfig, DiffusionPolicyActor
        from .unet1d import UNet1DConfig
        torch.manual_seed(0)
        big = DiffusionPolicyActor(DPAConfig(unet=UNet1DConfig(blocks_per_level=2, mid_blocks=2),
                                             diffusion=actor.sampler.cfg)).eval()
        planner = DPAPlanner(DPAPlannerConfig(fast_path='traced', threads=args.threads,
                                              encoder_threads=args.encoder_threads[0], warmup=3), actor=big)
        info['setup_s']['traced_diffuser_unet'] = planner.setup_seconds
        variants.append(Variant('traced_diffuser_unet', planner=planner, threads=args.threads))
    for n in args.thread_variants:
        planner = DPAPlanner(DPAPlannerConfig(fast_path='traced', threads=n, encoder_threads=0, warmup=3),
                             actor=actor)
        info['setup_s'][f'traced_{n}threads'] = planner.setup_seconds
        variants.append(Variant(f'traced_{n}threads', planner=planner, threads=n))
        torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    h, w = actor.cfg.encoder.image_size
    msgs = [numpy_to_image(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), 'rgb8') for _ in range(16)]
    for msg in msgs:
        msg.header.frame_id = 'camera'
    info['load_before'] = loadavg()
    for i in range(args.plans):
        stamp = ns_to_stamp((i + 1) * 500_000_000)
        order = variants[i % len(variants):] + variants[:i % len(variants)]
        for v in order:
            v.run(msgs[i % len(msgs)], plan_seed(0, 1, i), stamp)
    info['load_after'] = loadavg()
    return variants, info


def core_table(variants: list[Variant], ref: str) -> list[str]:
    ref_p50 = next((percentiles(v.times['total'])[0] for v in variants if v.name == ref), None)
    rows = ['| variant | total p50 | total min | total p99 | mean | vs ' + ref + ' (p50) | decode | backbone push '
            '| transformer+MLP | sampler (K steps) | convert to Path |',
            '|---|---|---|---|---|---|---|---|---|---|---|']
    for v in variants:
        p50, p99, mean = percentiles(v.times['total'])
        low = min(v.times['total'])
        stage = {s: percentiles(v.times[s]) for s in STAGES}
        ratio = f'{p50 / ref_p50:.2f}x' if ref_p50 else ''
        cells = ' | '.join(f'{stage[s][0]:.2f} / {stage[s][1]:.2f}' for s in STAGES)
        if v.name == 'naive':
            cells = (f'{stage["decode"][0]:.2f} / {stage["decode"][1]:.2f} | (in sampler column) | '
                     f'(in sampler column) | {stage["sample"][0]:.2f} / {stage["sample"][1]:.2f} | '
                     f'{stage["convert"][0]:.2f} / {stage["convert"][1]:.2f}')
        rows.append(f'| `{v.name}` | **{p50:.1f}** | {low:.1f} | {p99:.1f} | {mean:.1f} | {ratio} | {cells} |')
    return rows


# ------------------------------------------------------------------------------ through ROS
def through_ros(args, log: Callable[[str], None]) -> tuple[dict[str, list[float]], dict[str, Any]]:
    import rclpy
    from nav_msgs.msg import Path as PathMsg
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image

    from i2d_common.dds import apply_to_process, free_domain_id, ros_environment
    from i2d_common.stamps import stamp_to_ns
    from i2d_interfaces.msg import StepStatus

    from .dpa_policy_node import QOS

    domain = free_domain_id()
    apply_to_process(domain)
    env = ros_environment(domain)
    procs, logs = {}, {}
    log_dir = Path(args.log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    for path, enc in [(p, e) for p in args.ros_paths for e in args.encoder_threads]:
        name = path if len(args.encoder_threads) == 1 else f'{path}_enc{_enc_label(enc)}'
        fast_path, nchw = _split_path(path)
        cmd = [sys.executable, '-m', 'i2d_policy.dpa_policy_node', '--ros-args', '-r', f'__ns:=/{name}',
               '-p', f'fast_path:={fast_path}', '-p', f'channels_last:={str(not nchw).lower()}',
               '-p', f'threads:={args.threads}', '-p', f'encoder_threads:={enc}',
               '-p', f'denoising_steps:={args.steps}', '-p', 'device:=cpu']
        cmd += ['-p', f'checkpoint:={args.checkpoint}'] if args.checkpoint else ['-p', 'allow_random_init:=true']
        logs[name] = open(log_dir / f'dpa_policy_{name}.log', 'wb')
        procs[name] = subprocess.Popen(cmd, env=env, stdout=logs[name], stderr=subprocess.STDOUT,
                                       stdin=subprocess.DEVNULL)
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('bench_plan_latency', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    received: dict[str, dict[int, float]] = {n: {} for n in procs}
    pubs = {}
    for name in procs:
        pubs[name] = (node.create_publisher(Image, f'/{name}/camera/image_raw', QOS),
                      node.create_publisher(StepStatus, f'/{name}/sim/status', QOS))
        node.create_subscription(PathMsg, f'/{name}/plan',
                                 lambda m, n=name: received[n].__setitem__(stamp_to_ns(m.header.stamp),
                                                                           time.perf_counter()), QOS)
    times: dict[str, list[float]] = {n: [] for n in procs}
    info: dict[str, Any] = {'domain': domain}
    try:
        deadline = time.monotonic() + args.start_timeout
        while not all(pubs[n][0].get_subscription_count() and pubs[n][1].get_subscription_count()
                      and node.count_publishers(f'/{n}/plan') for n in procs):
            for n, p in procs.items():
                if p.poll() is not None:
                    raise RuntimeError(f'dpa_policy ({n}) exited with {p.returncode}: see {log_dir}')
            if time.monotonic() > deadline:
                raise RuntimeError(f'dpa_policy processes not connected after {args.start_timeout} s')
            ex.spin_once(timeout_sec=0.05)
        settle = time.monotonic() + 1.0
        while time.monotonic() < settle:
            ex.spin_once(timeout_sec=0.05)
        rng = np.random.default_rng(1)
        h, w = 64, 64   # the paper-size actor's frames; a checkpoint says its own
        if args.checkpoint:
            h, w = DiffusionPolicyActor.checkpoint_image_size(args.checkpoint)
        frames = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(16)]
        info['load_before'] = loadavg()
        total = args.ros_warmup + args.plans
        for i in range(total):
            for name in procs:
                stamp_ns = (i + 1) * 50_000_000
                stamp = ns_to_stamp(stamp_ns)
                img = numpy_to_image(frames[i % len(frames)], 'rgb8')
                img.header.stamp, img.header.frame_id = stamp, 'camera'
                status = StepStatus()
                status.header.stamp = stamp
                status.episode, status.step, status.plan_due = 1, i, True
                t0 = time.perf_counter()
                pubs[name][0].publish(img)
                pubs[name][1].publish(status)
                deadline = time.monotonic() + 10.0
                while stamp_ns not in received[name]:
                    if time.monotonic() > deadline:
                        raise RuntimeError(f'no plan from {name} for request {i} within 10 s')
                    ex.spin_once(timeout_sec=0.01)
                if i >= args.ros_warmup:
                    times[name].append((received[name][stamp_ns] - t0) * 1e3)
                if args.ros_gap > 0:  # the node idles between plans, as between policy steps in a drive
                    gap_end = time.monotonic() + args.ros_gap
                    while time.monotonic() < gap_end:
                        ex.spin_once(timeout_sec=max(0.0, gap_end - time.monotonic()))
        info['load_after'] = loadavg()
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=ctx)
        for p in procs.values():
            p.send_signal(2)
        for n, p in procs.items():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
            logs[n].close()
    info['ready'] = {n: _ready_line(log_dir / f'dpa_policy_{n}.log') for n in procs}
    return times, info


def _ready_line(path: Path) -> str:
    """What a node process said it runs (its 'dpa_policy ready' log line), for the report."""
    try:
        for line in path.read_text(errors='replace').splitlines():
            if 'dpa_policy ready' in line:
                return line.split('dpa_policy ready', 1)[1].strip()
    except OSError:
        pass
    return '(no ready line in its log)'


# ------------------------------------------------------------------------------ report
def simd_path() -> str:
    """What ran: torch's kernel level, the precision, the onnxruntime version (or why none)."""
    from .onnx_path import runtime_version

    return (f'torch CPU capability {torch.backends.cpu.get_cpu_capability()}, precision fp32 '
            f'(the DPA has no reduced-precision path), {runtime_version()}')


def machine() -> list[str]:
    from i2d_common.device import cpu_model

    cpu = cpu_model()
    try:
        uname = subprocess.run(['uname', '-a'], capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        uname = ' '.join(platform.uname())
    return [f'- `uname -a`: `{uname}`', f'- `nproc`: {os.cpu_count()} ({cpu})',
            f'- torch {torch.__version__}, Python {platform.python_version()}',
            f'- path: {simd_path()}']


@entry_point('bench_plan_latency')
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument('--plans', type=int, default=200, help='timed plans per variant')
    ap.add_argument('--steps', type=int, default=50, help='K, denoising steps')
    ap.add_argument('--threads', type=int, default=1, help='torch intra-op threads (the sampler)')
    ap.add_argument('--encoder-threads', type=int, nargs='+', default=[DPAPlannerConfig.encoder_threads],
                    help='torch threads of the state encoder (DPAPlannerConfig.encoder_threads, -1 = auto); '
                         'several values: each variant and node once per value, named <path>_enc<n|auto>')
    ap.add_argument('--checkpoint', default='', help='a DPA checkpoint (default: random-init paper-size actor)')
    ap.add_argument('--paths', nargs='+', default=['naive', 'eager', 'traced_unet', 'traced', 'unrolled', 'onnx'],
                    choices=('naive', 'compiled') + PATH_CHOICES,
                    help="in-core variants; '<path>_nchw': that path with the NCHW backbone (channels_last off)")
    ap.add_argument('--compile', action='store_true', help="add the 'compiled' variant (torch.compile)")
    ap.add_argument('--diffuser-unet', action='store_true',
                    help="add 'traced_diffuser_unet': U-Net with 2 blocks per level and 2 middle blocks")
    ap.add_argument('--thread-variants', type=int, nargs='*', default=[],
                    help="add 'traced_<n>threads' variants run with n torch threads")
    ap.add_argument('--ros', action='store_true', help='also measure through ROS (node processes)')
    ap.add_argument('--ros-paths', nargs='+', default=['unrolled', 'onnx'], choices=PATH_CHOICES,
                    help='fast_path of each node process')
    ap.add_argument('--ros-gap', type=float, default=0.0,
                    help='seconds between a plan received and the next request (0 = back to back)')
    ap.add_argument('--ros-warmup', type=int, default=5, help='untimed requests per node first')
    ap.add_argument('--start-timeout', type=float, default=120.0, help='s to wait for the node processes')
    ap.add_argument('--log-dir', default='/tmp/bench_plan_latency', help='node process logs')
    ap.add_argument('--out', type=Path, default=None, help='write the markdown report here')
    args = ap.parse_args(argv)
    if args.compile and 'compiled' not in args.paths:
        args.paths.append('compiled')

    def log(msg: str) -> None:
        print(msg, flush=True)

    started = _dt.datetime.now().astimezone()
    log(f'bench_plan_latency: {args.plans} plans per variant, K={args.steps}, {args.threads} thread(s) '
        f'(encoder {"/".join(map(str, args.encoder_threads))}), '
        f'load {loadavg()}')
    variants, info = in_core(args, log)
    ref = 'eager' if any(v.name == 'eager' for v in variants) else variants[0].name
    lines = [f'In-core, {args.plans} plans per variant, round-robin; {info["source"]}; K={info["K"]}, '
             f'P={info["P"]}, {info["image"][1]}x{info["image"][0]} rgb8; {args.threads} torch thread(s) in the sampler, '
             f'{"/".join(map(str, args.encoder_threads))} in the state encoder. '
             f'Load (1/5/15 min) before {info["load_before"]}, after {info["load_after"]}.', '',
             'Milliseconds; stage cells are p50 / p99.', ''] + core_table(variants, ref)
    lines += ['', 'Set-up time per variant (tracing, warm-up): '
              + ', '.join(f'`{k}` {v:.1f} s' for k, v in info['setup_s'].items()) + '.']
    lines += ['', f'Path: {simd_path()}.']
    for line in lines:
        log(line)
    ros_lines: list[str] = []
    if args.ros:
        times, rinfo = through_ros(args, log)
        ref_name = next(iter(times))
        ref_p50 = percentiles(times[ref_name])[0]
        ros_lines = [f'Through ROS: Image + StepStatus published -> Path received, {args.plans} requests per '
                     f'node process (after {args.ros_warmup} untimed), alternating, {args.ros_gap:g} s between '
                     f'requests; '
                     f'load before {rinfo["load_before"]}, after {rinfo["load_after"]}.', '',
                     f'| node fast_path | p50 | min | p99 | mean | vs {ref_name} (p50) |', '|---|---|---|---|---|---|']
        for name, t in times.items():
            p50, p99, mean = percentiles(t)
            ros_lines.append(f'| `{name}` | **{p50:.1f}** | {min(t):.1f} | {p99:.1f} | {mean:.1f} | '
                             f'{p50 / ref_p50:.2f}x |')
        ros_lines += [''] + [f'- node `{n}`: {d}' for n, d in rinfo['ready'].items()]
        for line in [''] + ros_lines:
            log(line)
    if args.out is not None:
        cmd = 'python -m i2d_policy.bench_plan_latency ' + ' '.join(argv if argv is not None else sys.argv[1:])
        report = [f'### Run of {started:%Y-%m-%d %H:%M %Z}', '', f'`{cmd.strip()}`', ''] + machine() + [''] + lines
        if ros_lines:
            report += [''] + ros_lines
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with open(args.out, 'a') as f:
            f.write('\n'.join(report) + '\n\n')
        log(f'appended to {args.out}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
