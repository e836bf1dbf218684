"""The ``diffdreamer`` node: serves ``world_model/imagine`` (i2d_interfaces/srv/ImagineFutures).

    diffdreamer                                                          # the shipped world model
    diffdreamer --ros-args -p checkpoint:=runs/wm/checkpoint.pt
    diffdreamer --ros-args -p allow_random_init:=true -p preset:=tiny     # no weights (tests, demos)

With no parameters it serves the world model that ships with the package,
``share/i2d_world_model/models/diffdreamer_default.pt`` (installed by ``colcon build`` from
``src/i2d_world_model/models/``; how it was trained: ``models/README.md`` there). ``checkpoint:=``
overrides it, ``allow_random_init:=true`` (with no checkpoint) serves an untrained model instead.

Request: ``context`` (P + 1 sensor_msgs/Image, oldest first, rgb8, the model's size),
``trajectory`` (nav_msgs/Path, H poses in ``base_link`` as the DPA publishes them), ``seed``.
Response: H imagined frames (rgb8, the context's size, header = the current frame's header),
H predicted rewards, ``success`` and ``message``.

Every malformed request -- wrong frame count, mixed sizes or encodings, a size other than the
model's, truncated image data, a trajectory of the wrong length, NaN/inf, a frame_id other than
``trajectory_frame`` -- is answered with ``success = false`` and a message that names the problem
(:class:`RequestError`); the node keeps serving. Imagination is seeded: the same request with
the same seed gives the same frames (the sampler's noise comes from a generator seeded with it).

The service lives in its own ``MutuallyExclusiveCallbackGroup`` and ``main()`` spins a
``MultiThreadedExecutor`` (STYLE.md), so a slow imagine never blocks parameter services.
Each request's latency (decode, imagine, encode) is logged, throttled to one line per
``log_period`` seconds, with the running count and mean.

Parameters: ``checkpoint`` (a ``DiffDreamer.save`` file; empty = the shipped one, unless
``allow_random_init``), ``allow_random_init`` (with no checkpoint, a random-init model of ``preset``
instead of the shipped one; a missing, unreadable or incompatible checkpoint, the shipped one
included, is a :class:`WorldModelSetupError` at start that names the file), ``preset`` (config of a
random-init model: tiny/default/large), ``device`` ('auto' = cuda if available), ``sampler_steps``
(0 = the checkpoint's config), ``trajectory_frame``, ``threads`` (torch intra-op threads, default 1, 0 = leave; set in the executor
thread that imagines, since OpenMP's thread count is per thread),
``warmup`` (dummy imagines at start), ``random_init_seed``, ``log_period``.

The core (:class:`ImagineServer`, :func:`request_arrays`) makes no rclpy calls; it is used by
``bench_service`` and the tests, the thin :class:`DiffDreamerNode` adds parameters and the service.
"""
from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node

from i2d_common.device import resolve_device as _resolve_device, resolve_precision
from i2d_common.image import ImageFormatError, image_to_numpy, numpy_to_image
from i2d_common.node_main import spin_node
from i2d_common.params import ParamSpec, declare
from i2d_interfaces.srv import ImagineFutures
from i2d_policy.actions import path_to_waypoints

from . import config as C
from .checkpoint import CheckpointError, model_for_config, shipped_model_file, stored_kind
from .latent_world_model import LatentWorldModel
from .world_model import DiffDreamer

SERVICE = 'world_model/imagine'

SHIPPED_MODEL = Path('models') / 'diffdreamer_default.pt'
"""The shipped world model, relative to the package's share folder (and to src/i2d_world_model/)."""


def shipped_checkpoint() -> Path:
    """The world model the node serves by default: the installed share folder's
    ``models/diffdreamer_default.pt``, else the source tree's (a plain checkout without the ament
    index). The path is returned even where no file is (the caller reports it)."""
    return shipped_model_file(SHIPPED_MODEL)


class WorldModelSetupError(ValueError):
    """The node cannot start; the message says why (missing checkpoint, bad parameter...)."""


class RequestError(ValueError):
    """A malformed ImagineFutures request; the message says what is wrong."""


# ============================================================================ core (no rclpy calls)
@dataclass
class ServerConfig:
    checkpoint: str = ''
    allow_random_init: bool = False
    preset: str = 'default'
    device: str = 'auto'
    sampler_steps: int = 0
    trajectory_frame: str = 'base_link'
    threads: int = 1
    warmup: int = 1
    random_init_seed: int = 0
    precision: str = 'auto'


def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda if available else cpu; an unusable device is a :class:`WorldModelSetupError`."""
    return _resolve_device(name, WorldModelSetupError)


def build_model(cfg: ServerConfig) -> DiffDreamer:
    """Load the checkpoint, or (allow_random_init) build a random model of the preset."""
    device = resolve_device(cfg.device)
    if cfg.sampler_steps < 0:
        raise WorldModelSetupError(f'sampler_steps must be >= 0 (0 = the checkpoint\'s), got {cfg.sampler_steps}')
    if cfg.checkpoint:
        if not os.path.exists(cfg.checkpoint):
            raise WorldModelSetupError(f'world-model checkpoint not found: {cfg.checkpoint!r}')
        model = _load(cfg.checkpoint, device)
    elif cfg.allow_random_init:
        if cfg.preset not in C.PRESETS:
            raise WorldModelSetupError(f'preset must be one of {sorted(C.PRESETS)}, got {cfg.preset!r}')
        torch.manual_seed(cfg.random_init_seed)
        model = model_for_config(C.PRESETS[cfg.preset]()).to(device)
    else:
        path = shipped_checkpoint()
        if not path.is_file():
            raise WorldModelSetupError(
                f'the shipped world model {str(path)!r} is missing (build the workspace: bash scripts/setup.sh); '
                'set checkpoint:=PATH, or allow_random_init:=true for an untrained model')
        model = _load(str(path), device, shipped=True)
    return model.eval()


def source_of(cfg: ServerConfig) -> str:
    """What ``build_model(cfg)`` serves, for the node's log line."""
    if cfg.checkpoint:
        return f'checkpoint {cfg.checkpoint}'
    if cfg.allow_random_init:
        return f'RANDOM-INIT {cfg.preset}'
    return f'the shipped world model {shipped_checkpoint()}'


def _load(path: str, device: torch.device, shipped: bool = False) -> DiffDreamer:
    """DiffDreamer.load (torch.load(weights_only=True), checkpoint.py); every failure -- not a
    checkpoint, truncated, another model kind, a config this code cannot read, weights that do not
    fit -- is a WorldModelSetupError naming the file."""
    try:
        cls = LatentWorldModel if stored_kind(path) == LatentWorldModel.kind else DiffDreamer
        return cls.load(path, map_location=device)
    except (CheckpointError, FileNotFoundError) as exc:
        what = 'the shipped world model' if shipped else 'world-model checkpoint'
        hint = (' (replace it, e.g. git checkout src/i2d_world_model/models/, or set checkpoint:=PATH)'
                if shipped else '')
        raise WorldModelSetupError(f'{what} {path!r} cannot be used: {exc}{hint}') from exc


def request_arrays(context_msgs, path_msg, model_cfg: C.WorldModelConfig,
                   trajectory_frame: str | None = 'base_link') -> tuple[np.ndarray, np.ndarray]:
    """ImagineFutures request parts -> (context (1, P+1, 3, h, w) uint8, trajectory (1, H, 2) float32).

    Raises RequestError naming the problem."""
    n_ctx, hz = model_cfg.context_frames, model_cfg.horizon
    h, w = model_cfg.image_height, model_cfg.image_width
    if len(context_msgs) != n_ctx:
        raise RequestError(f'context has {len(context_msgs)} frames, the model needs P+1 = {n_ctx} (oldest first)')
    encs = sorted({m.encoding for m in context_msgs})
    if len(encs) > 1:
        raise RequestError(f'context frames have mixed encodings {encs}; all must be rgb8')
    sizes = sorted({(int(m.width), int(m.height)) for m in context_msgs})
    if len(sizes) > 1:
        raise RequestError('context frames have mixed sizes ' + ', '.join(f'{a}x{b}' for a, b in sizes))
    if encs[0] not in ('rgb8', 'bgr8'):
        raise RequestError(f'context encoding is {encs[0]!r}; the world model needs rgb8')
    if sizes[0] != (w, h):
        raise RequestError(f'context frames are {sizes[0][0]}x{sizes[0][1]}, the model imagines {w}x{h}')
    frames = []
    for i, m in enumerate(context_msgs):
        try:
            frames.append(image_to_numpy(m, 'rgb8', (h, w)))
        except ImageFormatError as exc:
            raise RequestError(f'context frame {i}: {exc}') from exc
    try:
        wp = path_to_waypoints(path_msg, max_poses=max(50, hz), expected_frame=trajectory_frame or None)
    except ValueError as exc:
        raise RequestError(f'trajectory: {exc}') from exc
    if wp.shape[0] != hz:
        raise RequestError(f'trajectory has {wp.shape[0]} poses, the model needs H = {hz}')
    ctx = np.stack(frames).transpose(0, 3, 1, 2)[None]  # (1, P+1, 3, h, w)
    return np.ascontiguousarray(ctx), wp.astype(np.float32)[None]


class ImagineServer:
    """The model plus the request handling; `imagine_arrays` for numpy, `handle` for messages."""

    def __init__(self, cfg: ServerConfig):
        self.cfg = cfg
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        self.model = build_model(cfg)
        self.precision = resolve_precision(cfg.precision, self.model.device, WorldModelSetupError)
        self.n_steps = cfg.sampler_steps or None
        self._threads_set: set[int] = set()
        self.count = 0
        self.total_s = 0.0
        for i in range(cfg.warmup):
            mc = self.model.config
            ctx = np.zeros((1, mc.context_frames, *mc.frame_shape), np.uint8)
            traj = np.zeros((1, mc.horizon, 2), np.float32)
            traj[..., 0] = np.arange(1, mc.horizon + 1)
            self.imagine_arrays(ctx, traj, seed=i)

    def imagine_arrays(self, ctx: np.ndarray, traj: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """(1, P+1, 3, h, w) uint8, (1, H, 2) -> frames (H, h, w, 3) uint8, rewards (H,) float32."""
        tid = threading.get_ident()
        if self.cfg.threads > 0 and tid not in self._threads_set:
            # OpenMP's thread count is per calling thread: the executor's worker threads do not inherit
            # the main thread's torch.set_num_threads, so set it in every thread that imagines
            torch.set_num_threads(self.cfg.threads)
            self._threads_set.add(tid)
        with torch.autocast(self.model.device.type, dtype=torch.bfloat16, enabled=self.precision == 'bf16'):
            out = self.model.imagine(torch.from_numpy(ctx), torch.from_numpy(traj), seed=int(seed),
                                     n_steps=self.n_steps)
        frames = out['frames'][0].permute(0, 2, 3, 1).contiguous().cpu().numpy()
        rewards = out['rewards'][0].float().cpu().numpy().astype(np.float32)
        if not np.all(np.isfinite(rewards)):
            raise RequestError('the model predicted non-finite rewards (bad checkpoint?)')
        return frames, rewards

    def handle(self, request, response) -> tuple[Any, dict[str, float]]:
        """Fill `response` from `request`; never raises (a malformed request or a runtime failure gives
        success = false and the reason). Returns (response, timings in s; empty on failure)."""
        t0 = time.perf_counter()
        times = {}
        try:
            ctx, traj = request_arrays(request.context, request.trajectory, self.model.config,
                                       self.cfg.trajectory_frame)
            t1 = time.perf_counter()
            frames, rewards = self.imagine_arrays(ctx, traj, request.seed)
            t2 = time.perf_counter()
            header = request.context[-1].header
            response.frames = [numpy_to_image(f, 'rgb8', header) for f in frames]
            response.rewards = [float(r) for r in rewards]
            response.success = True
            response.message = ''
            t3 = time.perf_counter()
            times = {'decode': t1 - t0, 'imagine': t2 - t1, 'encode': t3 - t2, 'total': t3 - t0}
            self.count += 1
            self.total_s += times['total']
        except RequestError as exc:
            response.frames, response.rewards = [], []
            response.success, response.message = False, str(exc)
        except Exception as exc:  # a model/runtime failure must not take the service down
            response.frames, response.rewards = [], []
            response.success, response.message = False, f'internal error: {type(exc).__name__}: {exc}'
        return response, times


# ==================================================================================== the node
SPECS = {
    'checkpoint': ParamSpec('checkpoint', 'DiffDreamer checkpoint (DiffDreamer.save); empty = the shipped one, '
                            'share/i2d_world_model/models/diffdreamer_default.pt', read_only=True),
    'allow_random_init': ParamSpec('allow_random_init', 'without a checkpoint, serve a random-init model of `preset` '
                                   'instead of the shipped one', read_only=True),
    'preset': ParamSpec('preset', 'config preset of a random-init model: tiny, default, large', read_only=True),
    'device': ParamSpec('device', "'auto' (cuda if available), 'cpu', 'cuda', 'cuda:N'", read_only=True),
    'sampler_steps': ParamSpec('sampler_steps', 'denoising steps per imagine; 0 = the config\'s', (0, 1000),
                               read_only=True),
    'trajectory_frame': ParamSpec('trajectory_frame', 'required trajectory header.frame_id; empty = any',
                                  read_only=True),
    'threads': ParamSpec('threads', 'torch intra-op threads of the imagining thread; 0 = leave torch\'s default '
                         '(1 is fastest on the shared 2-core CPU: docs/benchmarks/world_model.md)', (0, 256), read_only=True),
    'warmup': ParamSpec('warmup', 'dummy imagines at start', (0, 100), read_only=True),
    'random_init_seed': ParamSpec('random_init_seed', 'torch seed of random-init weights', (0, 2**31 - 1),
                                  read_only=True),
    'log_period': ParamSpec('log_period', 'seconds between latency log lines', (0.0, 3600.0)),
    'precision': ParamSpec('precision', "imagine in 'fp32', 'bf16' (autocast) or 'auto' (bf16 where the device "
                           'computes it natively: 1.4-1.8x faster on this CPU, frames within ~0.2 of 255 levels '
                           'of fp32; docs/benchmarks/world_model.md)', read_only=True),
}


class DiffDreamerNode(Node):
    def __init__(self, **kwargs):
        super().__init__('diffdreamer', **kwargs)
        base = ServerConfig()
        values = {name: declare(self, SPECS[name], getattr(base, name)) for name in (
            'checkpoint', 'allow_random_init', 'preset', 'device', 'sampler_steps', 'trajectory_frame',
            'threads', 'warmup', 'random_init_seed', 'precision')}
        self.log_period = declare(self, SPECS['log_period'], 5.0)
        self.server = ImagineServer(ServerConfig(**values))
        mc = self.server.model.config
        self._group = MutuallyExclusiveCallbackGroup()
        self.srv = self.create_service(ImagineFutures, SERVICE, self._on_imagine, callback_group=self._group)
        self.get_logger().info(
            f'serving {SERVICE}: {source_of(self.server.cfg)}'
            f', {mc.image_width}x{mc.image_height}, P+1 = {mc.context_frames}, H = {mc.horizon}, '
            f'device {self.server.model.device}, {self.server.precision}, '
            f'sampler steps {self.server.n_steps or mc.edm.n_sampling_steps}')

    def _on_imagine(self, request, response):
        response, times = self.server.handle(request, response)
        log = self.get_logger()
        period = float(self.get_parameter('log_period').value)
        if response.success:
            s = self.server
            log.info(f'imagine: {times["total"] * 1e3:.0f} ms (decode {times["decode"] * 1e3:.1f}, '
                     f'model {times["imagine"] * 1e3:.0f}, encode {times["encode"] * 1e3:.1f}); '
                     f'{s.count} served, mean {s.total_s / s.count * 1e3:.0f} ms',
                     throttle_duration_sec=period)
        else:
            log.warning(f'rejected request: {response.message}', throttle_duration_sec=period)
        return response


def main(args=None) -> int:
    """The executable. Once the node is destroyed and rclpy shut down, the process ends at once
    (``os._exit``): what is left is the interpreter's teardown of torch, ~1 s of CPU that took 5-7 s
    on the shared 2-core machine, longer than the grace ``drive`` gives a node per signal. The
    node owns no files; stdout and stderr are flushed first."""
    import sys

    code = spin_node(DiffDreamerNode, args=args, executor='multi')
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(int(code or 0))


if __name__ == '__main__':
    raise SystemExit(main())
