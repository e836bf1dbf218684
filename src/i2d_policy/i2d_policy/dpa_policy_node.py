"""The ``dpa_policy`` node: camera frames -> the diffusion policy actor's plan (``plan``, nav_msgs/Path).

It mirrors ``rule_planner`` on the ROS side and replaces ground truth with pixels:

- ``replan_mode = 'status'`` (with the simulator, the default). ``camera/image_raw`` (t) and
  ``sim/status`` (t) are paired by stamp (:class:`~i2d_common.stamps.StampPairer`). On a
  ``plan_due`` tick the frame is decoded, pushed into the frame context (one backbone pass), and
  the DPA samples a plan, published on ``plan`` stamped t: the bridge and the follower wait for
  exactly that stamp in lockstep. Only ``plan_due`` frames enter the context, so the P + 1
  context frames are ONE POLICY STEP apart, the spacing the world model and the PPO trainer use.
  ``step == 0`` (or a new ``episode``) resets the context. No plan on terminated/truncated ticks.
- ``replan_mode = 'period'`` (a real camera, no simulator). Only ``camera/image_raw``: a plan
  every ``replan_period`` seconds of *frame stamps*; those frames are the context (spaced
  ``replan_period`` apart). A stamp that goes backwards, or a gap of more than
  ``PERIOD_RESET_GAP`` periods, resets the context.

A frame of the wrong encoding or size, or with truncated data, is logged (throttled) and skipped;
the node keeps running and plans on the next due frame. A missing checkpoint (unless
``allow_random_init``), an unreadable or incompatible one, or a bad parameter is a clear error at
start: :class:`PlannerSetupError`, whose message names what is wrong or what differs.

The plan: H = 9 poses in ``base_link`` (x = 1..9 m, y = cumulative dY of the sampled bins),
``header.stamp`` = the frame's stamp, ``frame_id`` = ``base_link``.

Sampling is reproducible: each plan draws its noise from a generator seeded with
``plan_seed(seed, episode, step)`` (status mode) or ``plan_seed(seed, stamp_ns)`` (period mode),
so a lockstep run gives the same plans under any CPU load and across restarts.

QoS: ``plan`` reliable, KEEP_LAST 10. Status mode: ``camera/image_raw`` and ``sim/status``
reliable KEEP_LAST 10 (the lockstep loop waits on every tick). Period mode: ``camera/image_raw``
best effort KEEP_LAST 2 (matches a sensor-data camera as well as a reliable one; stale frames are
dropped rather than queued behind a slow plan).

Latency (``docs/benchmarks/dpa_latency.md``, ``python -m i2d_policy.bench_plan_latency``):
``fast_path = 'onnx'`` (the default) exports the per-frame backbone, the transformer + MLP and the
whole K-step DDIM loop over the U-Net (one graph) to ONNX at start and runs them with onnxruntime
(:mod:`i2d_policy.onnx_path`), each checked against the torch modules / sampler at start
(onnxruntime missing, a failed export or a mismatch: the TorchScript encoder and 'unrolled', with
a warning and the reason in the ready line). ``'unrolled'`` runs the backbone and the transformer
+ MLP as ``torch.jit.trace`` + ``freeze`` graphs, each checked against the eager modules at start
(a mismatch falls back to eager with a warning), and the whole K-step DDIM loop as one graph;
``'traced'`` traces the U-Net's per-step part instead; ``'eager'`` runs plain PyTorch.

The file holds the core (:class:`DPAPlannerConfig`, :class:`DPAPlanner`, :func:`build_actor`,
:func:`plan_seed`, :class:`PeriodicReplanner`: no rclpy calls, numpy/torch in and out, used by the
benchmark and ``multimodality`` too) above the thin node (:class:`DPAPolicyNode`) and ``main()``.
"""
from __future__ import annotations

import contextlib
import copy
import os
import dataclasses
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from nav_msgs.msg import Path as PathMsg
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from std_msgs.msg import Header
from torch import nn

from i2d_common.device import resolve_device as _resolve_device
from i2d_common.image import ImageFormatError, image_to_numpy
from i2d_common.node_main import spin_node
from i2d_common.params import ParamSpec, declare, validate_update
from i2d_common.stamps import StampPairer, stamp_to_ns
from i2d_interfaces.msg import StepStatus

from .actions import DEFAULT_ACTION_SPACE, ActionSpace, waypoints_to_path
from .ddim import DDIMSampler
from .dpa import DiffusionPolicyActor, DPAConfig
from .state_encoder import FrameContext, StateEncoder

FAST_PATHS = ('onnx', 'traced', 'unrolled', 'traced_unet', 'eager')
"""'onnx': the backbone, the transformer + MLP and the whole K-step DDIM loop over the U-Net as ONNX
graphs run by onnxruntime (:mod:`i2d_policy.onnx_path`; falls back to 'unrolled' where
onnxruntime is missing or differs); 'traced': encoder parts and the U-Net step traced; 'unrolled':
encoder parts traced and the whole DDIM loop as one
TorchScript graph; 'traced_unet': only the U-Net step (``DiffusionPolicyActor.trace_unet``);
'eager': plain PyTorch."""
KERNEL_TOLERANCE = 1e-3
"""Largest |onnx - torch| of a plan's x0 (in [-1, 1]) accepted by the start-up check."""
REPLAN_MODES = ('status', 'period')
PERIOD_RESET_GAP = 4.0
"""Period mode: a gap of more than this many periods between frames resets the context."""
DEFAULT_IMAGE_SIZE = (64, 64)
"""(height, width) of a random-init actor when no size is given (the bridge's default camera)."""


class PlannerSetupError(ValueError):
    """The planner cannot start; the message says why (missing file, what differs, bad value)."""


# ============================================================================ core (no rclpy calls)
@dataclass
class DPAPlannerConfig:
    """How to build and run the DPA planner (the node's parameters map 1:1 onto these fields)."""

    checkpoint: str = ''
    """Path of a DPA checkpoint (``DiffusionPolicyActor.save``); empty = none."""
    allow_random_init: bool = False
    """Without a checkpoint, start from a randomly initialised paper-size DPA instead of failing."""
    denoising_steps: int = 0
    """K; 0 = the checkpoint's. Another value re-spaces DDIM over the same noise schedule (an
    override: a PPO fine-tuned policy was trained as a K-step denoising MDP)."""
    context_length: int = -1
    """P; -1 = the checkpoint's (5 for a random init); any other value must equal the checkpoint's."""
    image_size: tuple[int, int] = (0, 0)
    """(height, width) of the camera frames; 0 = the checkpoint's (64x64 for a random init);
    any other value must equal the checkpoint's."""
    seed: int = 0
    """Base seed: each plan's noise comes from :func:`plan_seed` of this and the tick."""
    device: str = 'auto'
    """'auto' (cuda if available, else cpu), 'cpu', 'cuda', 'cuda:N'."""
    eta: float = -1.0
    """DDIM eta: 0 = deterministic DDIM; > 0 stochastic (1 = the policy PPO fine-tunes); -1 = the
    checkpoint's recommendation (``export_actor --eta``), 0 where it names none or for a random init."""
    fast_path: str = 'onnx'
    """One of :data:`FAST_PATHS`. 'onnx' is the fastest plan (three onnxruntime graphs, the K
    steps in one; exported at start, ~2-7 s for K = 50 on 2 busy cores, checked against torch) and
    falls back to 'unrolled' (one TorchScript graph for the K steps, a few seconds of tracing at
    start: K = 50 ~2-3 s) where onnxruntime is missing or the check fails; 'traced' starts fastest."""
    threads: int = 1
    """torch intra-op threads of the sampler (0 = leave torch's default). The U-Net's batch-1
    steps are per-op overhead bound: a second thread does not make them faster."""
    encoder_threads: int = -1
    """torch intra-op threads while the state encoder runs (the backbone's convolutions and the
    transformer's 50 MB of matrix products, which two threads run 1.3x / 2x faster on an idle
    2-core machine; docs/benchmarks/dpa_latency.md). -1 = auto: at start two threads (at most the
    cores) are timed against ``threads`` on the warm-up frame and kept if 10 % faster; if a later
    encoder pass takes 3x its start-up time (other jobs took the cores: OpenMP threads then wait
    for each other, up to 1 s per pass measured), the planner falls back to ``threads`` for good.
    0 = the same as ``threads``; N > 0 = N, fixed.
    The encoder's output was bitwise the same with one and two threads here (20 frames, paper size)."""
    channels_last: bool = True
    """CPU, traced paths: trace the backbone on a channels-last copy of itself (NHWC; the same maths,
    ~20 % faster for EfficientNet-B0 at 64x64 on the AMD EPYC of docs/benchmarks/dpa_latency.md);
    False = NCHW, as before 2026-12-17."""
    warmup: int = 2
    """Dummy plans run at start, so the first real plan does not pay the graphs' first runs."""
    random_init_seed: int = 0
    """torch seed of the weights of a random-init actor."""

    def __post_init__(self) -> None:
        self.image_size = tuple(int(v) for v in self.image_size)  # type: ignore[assignment]
        problems = []
        if self.fast_path not in FAST_PATHS:
            problems.append(f'fast_path must be one of {FAST_PATHS}, got {self.fast_path!r}')
        if self.denoising_steps < 0:
            problems.append(f'denoising_steps must be >= 0 (0 = the checkpoint\'s), got {self.denoising_steps}')
        if self.context_length < -1:
            problems.append(f'context_length must be >= -1 (-1 = the checkpoint\'s), got {self.context_length}')
        if len(self.image_size) != 2 or min(self.image_size) < 0:
            problems.append(f'image_size must be (height, width) >= 0, got {self.image_size}')
        if not (np.isfinite(self.eta) and (0.0 <= self.eta <= 1.0 or self.eta == -1.0)):
            problems.append(f"eta must be in [0, 1], or -1 for the checkpoint's, got {self.eta}")
        if self.threads < 0 or self.warmup < 0:
            problems.append('threads and warmup must be >= 0')
        if self.encoder_threads < -1:
            problems.append(f'encoder_threads must be >= -1 (-1 = auto), got {self.encoder_threads}')
        if problems:
            raise PlannerSetupError('; '.join(problems))


def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda if available else cpu; an unusable device is a :class:`PlannerSetupError`."""
    return _resolve_device(name, PlannerSetupError)


def plan_seed(seed: int, *keys: int) -> int:
    """A 63-bit seed from the base seed and integer keys (episode, step / stamp), well mixed."""
    words = [int(seed) & 0xFFFFFFFF] + [int(k) & 0xFFFFFFFFFFFFFFFF for k in keys]
    state = np.random.SeedSequence(words).generate_state(2, np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1])) & (2 ** 63 - 1)


def stack_mismatches(cfg: DPAConfig, context_length: int = -1,
                     image_size: tuple[int, int] = (0, 0),
                     action_space: ActionSpace = DEFAULT_ACTION_SPACE) -> list[str]:
    """What makes an actor config unusable in this stack: 'what: checkpoint X, stack Y' lines.

    The action space is the graph's contract (``plan`` = 9 poses of the paper's 11 bins); the
    context length and image size are checked only where asked for (>= 0 / non-zero).
    """
    theirs, ours = dataclasses.asdict(cfg.action_space), dataclasses.asdict(action_space)
    out = [f'action_space.{k}: checkpoint {theirs[k]!r}, the stack {ours[k]!r}'
           for k in ours if theirs.get(k) != ours[k]]
    if context_length >= 0 and context_length != cfg.encoder.context_length:
        out.append(f'encoder.context_length: checkpoint {cfg.encoder.context_length}, '
                   f'parameter context_length {context_length}')
    if min(image_size) > 0 and tuple(image_size) != tuple(cfg.encoder.image_size):
        h, w = cfg.encoder.image_size
        out.append(f'encoder.image_size: checkpoint {w}x{h}, camera {image_size[1]}x{image_size[0]} '
                   f'(image_width x image_height)')
    return out


def build_actor(cfg: DPAPlannerConfig, device: torch.device | None = None) -> tuple[DiffusionPolicyActor, str]:
    """Load (or randomly initialise) the actor for ``cfg``, checked against the stack.

    Returns ``(actor in eval mode on device, a one-line description of where it came from)``.
    Raises :class:`PlannerSetupError` naming the problem.
    """
    device = device or resolve_device(cfg.device)
    if cfg.checkpoint:
        path = Path(cfg.checkpoint).expanduser()
        if not path.is_file():
            raise PlannerSetupError(f'checkpoint {str(path)!r} does not exist'
                                    + ('' if not cfg.allow_random_init else
                                       ' (allow_random_init applies only when no checkpoint is given)'))
        try:
            actor = DiffusionPolicyActor.from_checkpoint(path, map_location=device)
        except (ValueError, FileNotFoundError) as exc:
            raise PlannerSetupError(f'checkpoint {str(path)!r} cannot be used: {exc}') from exc
        source = f'checkpoint {path}'
    elif cfg.allow_random_init:
        base = DPAConfig()
        p = base.encoder.context_length if cfg.context_length < 0 else cfg.context_length
        size = DEFAULT_IMAGE_SIZE if min(cfg.image_size) <= 0 else tuple(cfg.image_size)
        try:
            enc = dataclasses.replace(base.encoder, context_length=p, image_size=size)
        except ValueError as exc:
            raise PlannerSetupError(f'random init: {exc}') from exc
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.random_init_seed)
            actor = DiffusionPolicyActor(dataclasses.replace(base, encoder=enc)).to(device)
        source = f'RANDOM INIT (seed {cfg.random_init_seed}, untrained: plans are meaningless)'
    else:
        raise PlannerSetupError('no checkpoint given (parameter checkpoint) and allow_random_init '
                                'is false: pass a trained DPA checkpoint, or set allow_random_init '
                                'to true for an untrained actor')
    bad = stack_mismatches(actor.cfg, cfg.context_length, cfg.image_size)
    if bad:
        raise PlannerSetupError(f'{source} is incompatible with this stack: ' + '; '.join(bad))
    steps = cfg.denoising_steps or actor.cfg.diffusion.n_steps
    if steps != actor.cfg.diffusion.n_steps:
        n_train = actor.cfg.diffusion.n_train_timesteps
        if steps > n_train:
            raise PlannerSetupError(f'denoising_steps {steps} exceeds the schedule\'s '
                                    f'n_train_timesteps {n_train}')
        # The documented override: the same noise schedule, DDIM re-spaced over K' steps.
        actor.sampler = DDIMSampler(dataclasses.replace(actor.cfg.diffusion, n_steps=steps), device=device)
        source += f' (denoising steps overridden: {actor.cfg.diffusion.n_steps} -> {steps})'
    actor.sampler.to(device)
    return actor.eval(), source


@contextlib.contextmanager
def _tracing():
    """no_grad, and torch.jit's deprecation and tracer warnings silenced (shape checks become
    constants of the graph: it is traced for one stream, batch 1)."""
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter('ignore', DeprecationWarning)
        warnings.simplefilter('ignore', torch.jit.TracerWarning)
        yield


class _FrameTokens(nn.Module):
    """encoder.encode_frames for one stream: (1, 1, 3, H, W) uint8 -> (1, 1, d_model).

    With ``channels_last`` the backbone runs on a channels-last copy of itself (NHWC: oneDNN's
    convolutions without a layout reorder around each depthwise one; EfficientNet-B0 at 64x64
    ~20 % faster on the AMD EPYC of docs/benchmarks/dpa_latency.md, the same maths)."""

    def __init__(self, encoder: StateEncoder, channels_last: bool = False) -> None:
        super().__init__()
        self.encoder = encoder
        self.backbone = (copy.deepcopy(encoder.backbone).to(memory_format=torch.channels_last)
                         if channels_last else None)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        if self.backbone is None:
            return self.encoder.encode_frames(frames)
        b, t = frames.shape[:2]   # encode_frames with the channels-last backbone (shapes: traced)
        x = self.encoder.normalise(frames.reshape(b * t, *frames.shape[2:]))
        feats = self.backbone(x.contiguous(memory_format=torch.channels_last))
        return self.encoder.to_token(feats).view(b, t, -1)


class _StateHead(nn.Module):
    """encoder.forward_tokens: (1, P+1, d_model) -> (1, state_dim)."""

    def __init__(self, encoder: StateEncoder) -> None:
        super().__init__()
        self.encoder = encoder

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.encoder.forward_tokens(tokens)


class TracedEncoder:
    """The two halves of a :class:`StateEncoder` as traced + frozen graphs, for one stream.

    Offers what :class:`~i2d_policy.state_encoder.FrameContext` uses (``cfg``, ``parameters``,
    ``encode_frames``, ``forward_tokens``), so the context's token cache runs on the graphs.
    Weights are baked in: re-trace after an update.
    """

    def __init__(self, encoder: StateEncoder, device: torch.device, channels_last: bool = True) -> None:
        self.encoder = encoder
        self.cfg = encoder.cfg
        h, w = encoder.cfg.image_size
        frame = torch.randint(0, 256, (1, 1, 3, h, w), dtype=torch.uint8, device=device)
        tokens = torch.randn(1, encoder.cfg.n_frames, encoder.cfg.d_model, device=device)
        with _tracing():
            self._tokens = torch.jit.freeze(torch.jit.trace(
                _FrameTokens(encoder, channels_last=channels_last and device.type == 'cpu').eval(), (frame,), check_trace=False))
            self._state = torch.jit.freeze(torch.jit.trace(_StateHead(encoder).eval(), (tokens,),
                                                           check_trace=False))
        self.check_frame, self.check_tokens = frame, tokens

    def parameters(self):
        return self.encoder.parameters()

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        return self._tokens(frames)

    def forward_tokens(self, tokens: torch.Tensor) -> torch.Tensor:
        return self._state(tokens)

    def max_error(self) -> float:
        """Largest |traced - eager| over a random frame and random tokens."""
        with torch.inference_mode():
            a = (self.encode_frames(self.check_frame) - self.encoder.encode_frames(self.check_frame)).abs().max()
            b = (self.forward_tokens(self.check_tokens) - self.encoder.forward_tokens(self.check_tokens)).abs().max()
        return float(max(a, b))


class UnrolledDDIM(nn.Module):
    """The K DDIM steps of ``sampler`` for one eta, unrolled (for tracing into one graph).

    ``forward(x (B, H, n), films (K, B, F), noise (K, B, H, n))`` -> the plan x0 (B, H, n), the
    same computation as :meth:`DDIMSampler.sample` without a chain (it calls the sampler's own
    step maths); ``noise`` is ignored for eta = 0.
    """

    def __init__(self, unet: nn.Module, sampler: DDIMSampler, eta: float) -> None:
        super().__init__()
        self.unet = unet
        self.sampler = sampler
        self.eta = float(eta)
        self.coefs = sampler.coefs(self.eta).floats

    def forward(self, x: torch.Tensor, films: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        f, cfg = self.coefs, self.sampler.cfg
        for i in range(self.sampler.n_steps):
            eps = self.unet.forward_with_film(x, films[i])
            x = self.sampler._mean_fast(x, eps, f, i)
            if self.eta > 0:
                x = x.add(noise[i], alpha=f['std'][i])
        if cfg.final_clip > 0:
            x = x.clamp(-cfg.final_clip, cfg.final_clip)
        return x


@dataclass
class Plan:
    """One plan of the DPA."""

    bins: np.ndarray
    """(H,) int64 dY bin per step."""
    waypoints: np.ndarray
    """(H, 2) float64 x = 1..H m, y = cumulative dY, in base_link at the planning instant."""


class DPAPlanner:
    """Frames one policy step apart in, plans out (the node's core; no rclpy).

    ``reset()`` at an episode start; per planning frame ``push(frame)`` (one backbone pass) then
    ``sample(state(), seed)``; or ``plan(frame, seed)`` for both. ``timings`` keeps the last
    plan's stage times in ms ('push', 'state', 'sample').
    """

    def __init__(self, cfg: DPAPlannerConfig | None = None,
                 actor: DiffusionPolicyActor | None = None, log=None, eps_net: Any = None) -> None:
        """``actor``: use this actor (``cfg.checkpoint`` etc. are then ignored); ``log``: a
        callable for warnings (a tracing fallback); ``eps_net``: a stand-in for the U-Net's
        per-step part (``film`` / ``forward_with_film``, e.g. a torch.compile'd one), which
        replaces what ``fast_path`` would trace for the sampler."""
        self.cfg = cfg = cfg or DPAPlannerConfig()
        self._log = log or (lambda msg: None)
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        self.threads = torch.get_num_threads()
        self.encoder_threads = (min(cfg.encoder_threads, os.cpu_count() or 1) if cfg.encoder_threads > 0
                                else self.threads)
        self._encoder_reference_ms: float | None = None
        """Auto encoder threads: the start-up time (ms) of one multi-threaded push + state."""
        self.encoder_choice = ''
        """Auto encoder threads: what was measured at start and chosen (for the start-up log)."""
        self.device = resolve_device(cfg.device) if actor is None else actor.device
        if actor is None:
            actor, self.source = build_actor(cfg, self.device)
        else:
            self.source = 'given actor'
            actor.eval()
        self.actor = actor
        self.action_space: ActionSpace = actor.action_space
        self.eta = float(cfg.eta)
        if self.eta < 0:   # the checkpoint's recommendation
            recommended = None
            if cfg.checkpoint:
                try:
                    recommended = DiffusionPolicyActor.checkpoint_eta(Path(cfg.checkpoint).expanduser())
                except (ValueError, FileNotFoundError) as exc:
                    raise PlannerSetupError(f'checkpoint {cfg.checkpoint!r}: {exc}') from exc
            self.eta = 0.0 if recommended is None else recommended
        self.fast_path = cfg.fast_path
        """The path that runs: cfg.fast_path, or 'unrolled' where 'onnx' fell back."""
        self.fallback_reason = ''
        """Why 'onnx' fell back to 'unrolled' (empty when it did not)."""
        self.encoder_fallback_reason = ''
        """Why 'onnx' runs the state encoder as TorchScript graphs instead (empty when it does not)."""
        self._encoder: Any = actor.encoder
        self._eps_net: Any = None
        self._loop: Any = None
        self._kernel: Any = None
        """The K-step sampler of 'onnx': ``sample(state, x, noise) -> x0``."""
        self.timings: dict[str, float] = {}
        t0 = time.perf_counter()
        if cfg.fast_path == 'onnx':
            self._encoder = self._checked_onnx_encoder()
        elif cfg.fast_path in ('traced', 'unrolled'):
            self._encoder = self._checked_encoder()
        if eps_net is not None:
            self._eps_net = eps_net
        elif cfg.fast_path in ('traced', 'traced_unet'):
            self._eps_net = actor.trace_unet(1)
        if cfg.fast_path == 'onnx' and eps_net is None:
            self._kernel = self._checked_kernel()
            if self._kernel is None:
                self.fast_path = 'unrolled'
        if self.fast_path == 'unrolled' and eps_net is None:
            self._loop = self._trace_loop()
        self.setup_seconds = time.perf_counter() - t0
        self.context = FrameContext(self._encoder)
        for i in range(cfg.warmup):
            h, w = self.image_size
            self.plan(np.zeros((h, w, 3), np.uint8), seed=i)
        if cfg.encoder_threads == -1:
            self._choose_encoder_threads()
        self.reset()

    # -------------------------------------------------------------- set-up
    def _checked_encoder(self) -> Any:
        try:
            traced = TracedEncoder(self.actor.encoder, self.device, self.cfg.channels_last)
            err = traced.max_error()
        except Exception as exc:  # noqa: BLE001 - any tracing failure falls back to eager
            self._log(f'tracing the encoder failed ({type(exc).__name__}: {exc}); running it eager')
            return self.actor.encoder
        if not err <= 1e-3:
            self._log(f'traced encoder differs from eager by {err:.3g}; running it eager')
            return self.actor.encoder
        return traced

    def _checked_onnx_encoder(self) -> Any:
        """The state encoder as onnxruntime sessions, checked against eager like the traced one;
        the TorchScript graphs (``_checked_encoder``) where it cannot run here or differs."""
        from .onnx_path import OnnxEncoder, OnnxUnavailable
        try:
            if self.device.type != 'cpu':
                raise OnnxUnavailable(f'runs on the CPU only (device {self.device})')
            with self._encoder_threads():
                enc = OnnxEncoder(self.actor.encoder, _FrameTokens(self.actor.encoder).eval(),
                                  _StateHead(self.actor.encoder).eval())
                err = enc.max_error()
            if not err <= 1e-3:
                raise OnnxUnavailable(f'differs from eager by {err:.3g}')
        except Exception as exc:  # noqa: BLE001 - any failure falls back to the TorchScript graphs
            self.encoder_fallback_reason = f'{type(exc).__name__}: {exc}'
            self._log(f'onnx state encoder unavailable ({self.encoder_fallback_reason}); tracing it')
            return self._checked_encoder()
        return enc

    def _checked_kernel(self) -> Any:
        """The 'onnx' K-step sampler, checked against the torch sampler on a random state; None
        (and ``fallback_reason`` set, logged) where it cannot run here or differs."""
        from .onnx_path import OnnxDDIM, OnnxUnavailable
        try:
            if self.device.type != 'cpu':
                raise OnnxUnavailable(f'runs on the CPU only (device {self.device})')
            kernel = OnnxDDIM(self.actor.unet, self.actor.sampler, self.eta, self.threads)
            err = self._kernel_error(kernel)
            if not err <= KERNEL_TOLERANCE:
                raise OnnxUnavailable(f'differs from the torch sampler by {err:.3g} (> {KERNEL_TOLERANCE:g})')
        except Exception as exc:  # noqa: BLE001 - any failure falls back to the TorchScript loop
            self.fallback_reason = f'{type(exc).__name__}: {exc}'
            self._log(f"fast_path 'onnx' unavailable ({self.fallback_reason}); using 'unrolled'")
            return None
        return kernel

    def _kernel_error(self, kernel: Any, seed: int = 12345) -> float:
        """Largest |kernel - torch sampler| of x0 for a random state (the same noise)."""
        a = self.action_space
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            state = torch.randn(1, self.actor.cfg.encoder.state_dim)
        ref = self.actor.sampler.sample(self.actor.unet, state, seed=seed, eta=self.eta,
                                        horizon=a.horizon, n_bins=a.n_bins).x0
        x, noise = self._draw(seed)
        got = kernel.sample(state, x, noise)
        return float((got - ref).abs().max())

    def _draw(self, seed: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The initial noise and per-step noise of a plan: the same draws, in the same order, as
        DDIMSampler.sample (x, then the clipped per-step noise; none for eta = 0)."""
        s, a = self.actor.sampler, self.action_space
        k, shape = s.n_steps, (1, a.horizon, a.n_bins)
        gen = torch.Generator(device=self.device).manual_seed(int(seed))
        x = torch.randn(shape, generator=gen, device=self.device)
        noise = None
        if self.eta > 0:
            noise = torch.randn((k,) + shape, generator=gen, device=self.device)
            noise.clamp_(-s.cfg.noise_clip, s.cfg.noise_clip)
        return x, noise

    def _trace_loop(self) -> Any:
        a, s = self.action_space, self.actor.sampler
        k, dev = s.n_steps, self.device
        x = torch.zeros(1, a.horizon, a.n_bins, device=dev)
        cond = torch.zeros(1, self.actor.cfg.encoder.state_dim, device=dev)
        noise = torch.zeros(k, 1, a.horizon, a.n_bins, device=dev)
        loop = UnrolledDDIM(self.actor.unet, s, self.eta).eval()
        with _tracing():
            films = self.actor.unet.film(s.timesteps, cond.repeat(k, 1)).view(k, 1, -1)
            return torch.jit.freeze(torch.jit.trace(loop, (x, films, noise), check_trace=False))

    def _encoder_pass_ms(self, n: int, passes: int = 5) -> float:
        """Median ms of push + state with ``n`` encoder threads (after one untimed pass)."""
        self.encoder_threads = n
        frame = np.zeros(self.image_size + (3,), np.uint8)
        times = []
        for i in range(passes + 1):
            t0 = time.perf_counter()
            self.push(frame)
            self.state()
            if i:
                times.append((time.perf_counter() - t0) * 1e3)
        self.context.reset()
        return float(np.median(times))

    def _choose_encoder_threads(self) -> None:
        """encoder_threads = -1: keep min(2, cores) threads if they are 10 % faster than ``threads``."""
        multi = min(2, os.cpu_count() or 1)
        if self.device.type != 'cpu' or multi <= self.threads:
            self.encoder_threads = self.threads
            return
        single_ms, multi_ms = self._encoder_pass_ms(self.threads), self._encoder_pass_ms(multi)
        if multi_ms < 0.9 * single_ms:
            self.encoder_threads, self._encoder_reference_ms = multi, multi_ms
        else:
            self.encoder_threads = self.threads
        self.encoder_choice = (f'encoder threads: {self.encoder_threads} (start-up push + state {single_ms:.1f} ms '
                               f'with {self.threads}, {multi_ms:.1f} ms with {multi})')

    def _guard_encoder(self, pass_ms: float) -> None:
        """Auto encoder threads: fall back to ``threads`` once a pass takes 3x its start-up time."""
        ref = self._encoder_reference_ms
        if ref is not None and self.encoder_threads != self.threads and pass_ms > 3.0 * ref:
            self._log(f'state encoder took {pass_ms:.0f} ms with {self.encoder_threads} threads (start-up: '
                      f'{ref:.1f} ms): the cores are busy, using {self.threads} from now on')
            self.encoder_threads, self._encoder_reference_ms = self.threads, None

    # -------------------------------------------------------------- properties
    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width) the actor takes."""
        return tuple(self.actor.cfg.encoder.image_size)  # type: ignore[return-value]

    @property
    def context_length(self) -> int:
        return self.actor.cfg.encoder.context_length

    @property
    def n_steps(self) -> int:
        return self.actor.sampler.n_steps

    def describe(self) -> str:
        h, w = self.image_size
        return (f'{self.source}; K={self.n_steps}, P={self.context_length}, {w}x{h}, eta {self.eta:g}, '
                f'{self.fast_path}'
                + (f' ({self.cfg.fast_path} unavailable: {self.fallback_reason})' if self.fallback_reason else '')
                + (f' (onnx encoder unavailable: {self.encoder_fallback_reason})'
                   if self.encoder_fallback_reason else '')
                + f', {self.device}, {self.threads} thread(s), '
                + (self.encoder_choice or f'encoder threads: {self.encoder_threads}'))

    # -------------------------------------------------------------- planning
    def reset(self) -> None:
        """Forget the frame context (a new episode)."""
        self.context.reset()

    def push(self, frame: np.ndarray) -> None:
        """Add the newest planning frame, (H, W, 3) uint8 rgb (one backbone pass)."""
        t0 = time.perf_counter()
        with self._encoder_threads():
            self.context.push(frame)
            self._sync()
        self.timings['push'] = (time.perf_counter() - t0) * 1e3

    def state(self) -> torch.Tensor:
        """s_t (1, state_dim) of the current context (transformer + MLP)."""
        t0 = time.perf_counter()
        with self._encoder_threads():
            s = self.context.state()
            self._sync()
        self.timings['state'] = (time.perf_counter() - t0) * 1e3
        self._guard_encoder(self.timings['state'] + self.timings.get('push', 0.0))
        return s

    def sample(self, state: torch.Tensor, seed: int) -> np.ndarray:
        """K denoising steps from ``state`` with noise from ``seed`` -> (H,) int64 bins."""
        t0 = time.perf_counter()
        a = self.action_space
        if self._kernel is not None:
            with torch.inference_mode():
                x, noise = self._draw(seed)
                x0 = self._kernel.sample(state, x, noise)
        elif self._loop is not None:
            x0 = self._sample_unrolled(state, seed)
        else:  # the sampler itself (predict_action would also run the value head)
            x0 = self.actor.sampler.sample(self._eps_net or self.actor.unet, state, seed=int(seed),
                                           eta=self.eta, horizon=a.horizon, n_bins=a.n_bins).x0
        bins = a.onehot_to_bins(x0[0].cpu())
        self.timings['sample'] = (time.perf_counter() - t0) * 1e3
        return bins.numpy()

    def _sample_unrolled(self, state: torch.Tensor, seed: int) -> torch.Tensor:
        # The same draws, in the same order, as DDIMSampler.sample: x, then the per-step noise.
        s, a = self.actor.sampler, self.action_space
        k, shape = s.n_steps, (1, a.horizon, a.n_bins)
        with torch.inference_mode():
            gen = torch.Generator(device=self.device).manual_seed(int(seed))
            x = torch.randn(shape, generator=gen, device=self.device)
            if self.eta > 0:
                noise = torch.randn((k,) + shape, generator=gen, device=self.device)
                noise.clamp_(-s.cfg.noise_clip, s.cfg.noise_clip)
            else:
                noise = torch.zeros((k,) + shape, device=self.device)
            films = self.actor.unet.film(s.timesteps, state.to(self.device).repeat(k, 1)).view(k, 1, -1)
            return self._loop(x, films, noise)

    def plan(self, frame: np.ndarray, seed: int) -> Plan:
        """push(frame), then sample -> :class:`Plan`."""
        self.push(frame)
        bins = self.sample(self.state(), seed)
        return Plan(bins=bins, waypoints=self.action_space.bins_to_waypoints(bins))

    @contextlib.contextmanager
    def _encoder_threads(self):
        """torch runs with ``encoder_threads`` inside, ``threads`` again after (~30 us a switch)."""
        if self.device.type != 'cpu' or self.encoder_threads == self.threads:
            yield
            return
        torch.set_num_threads(self.encoder_threads)
        try:
            yield
        finally:
            torch.set_num_threads(self.threads)

    def _sync(self) -> None:
        if self.device.type == 'cuda':
            torch.cuda.synchronize(self.device)


class PeriodicReplanner:
    """Period mode's schedule over frame stamps (ns): is a plan due, must the context reset?"""

    def __init__(self, period_s: float, reset_gap: float = PERIOD_RESET_GAP, tolerance_s: float = 1e-3) -> None:
        self.period_ns = int(round(period_s * 1e9))
        self.reset_gap = reset_gap
        self.tolerance_ns = int(round(tolerance_s * 1e9))
        self.last_ns: int | None = None

    def check(self, stamp_ns: int) -> tuple[bool, bool]:
        """(due, reset) for a frame stamped ``stamp_ns``; call :meth:`planned` once it planned."""
        if self.last_ns is None:
            return True, False
        gap = stamp_ns - self.last_ns
        if gap < 0 or gap > self.reset_gap * self.period_ns:
            self.last_ns = None
            return True, True
        return gap >= self.period_ns - self.tolerance_ns, False

    def planned(self, stamp_ns: int) -> None:
        self.last_ns = int(stamp_ns)


# ============================================================================ the node
QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                 depth=10, durability=DurabilityPolicy.VOLATILE)
"""plan, and the inputs in status mode (the lockstep loop waits on every tick)."""
CAMERA_QOS_PERIOD = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST,
                               depth=2, durability=DurabilityPolicy.VOLATILE)
"""camera/image_raw in period mode: matches sensor-data and reliable cameras, drops stale frames."""

PARAMS = (
    ParamSpec('checkpoint', 'DPA checkpoint file (DiffusionPolicyActor.save, read with '
              'weights_only=True); empty = none', read_only=True),
    ParamSpec('allow_random_init', 'with no checkpoint, start an untrained random-init paper-size DPA '
              '(smoke tests only) instead of failing', read_only=True),
    ParamSpec('denoising_steps', "K DDIM steps; 0 = the checkpoint's; another value re-spaces DDIM over "
              'the same schedule (an override of what the policy was trained with)', (0, 1000), True),
    ParamSpec('context_length', "P past frames; -1 = the checkpoint's (5 for a random init); any other "
              "value must equal the checkpoint's", (-1, 64), True),
    ParamSpec('image_width', "camera width (px) the actor must take; 0 = the checkpoint's (64 for a random "
              'init); a mismatch is an error at start', (0, 4096), True),
    ParamSpec('image_height', "camera height (px); 0 = the checkpoint's (64 for a random init)", (0, 4096), True),
    ParamSpec('seed', 'base seed of the sampling noise (per plan: mixed with episode and step, or the '
              'frame stamp in period mode)', (0, 2 ** 31 - 1)),
    ParamSpec('device', "'auto' (cuda if available, else cpu), 'cpu', 'cuda' or 'cuda:N'", read_only=True),
    ParamSpec('eta', 'DDIM eta: 0 = deterministic, > 0 stochastic (1 = the policy PPO fine-tunes); '
              "-1 = the checkpoint's recommendation (export_actor --eta), else 0", (-1.0, 1.0), True),
    ParamSpec('replan_mode', "'status': plan on sim/status plan_due ticks (simulator); 'period': every "
              'replan_period s of frame stamps, no sim/status (a real camera)', read_only=True),
    ParamSpec('replan_period', "period mode: seconds of frame stamps between plans, which is also the "
              'spacing of the context frames (the policy step)', (0.01, 60.0)),
    ParamSpec('fast_path', f'inference path, one of {FAST_PATHS} (docs/benchmarks/dpa_latency.md)', read_only=True),
    ParamSpec('threads', "torch intra-op threads of the sampler; 0 = torch's default", (0, 64), True),
    ParamSpec('channels_last', 'CPU, traced paths: run the backbone channels-last (NHWC; the same maths, '
              'faster on oneDNN); false = NCHW', read_only=True),
    ParamSpec('encoder_threads', 'torch intra-op threads of the state encoder (at most the cores); '
              "-1 = auto (2 if faster at start, back to 'threads' when the cores get busy), 0 = as 'threads'",
              (-1, 64), True),
)

DEFAULTS: dict[str, Any] = {
    'checkpoint': '', 'allow_random_init': False, 'denoising_steps': 0, 'context_length': -1,
    'image_width': 0, 'image_height': 0, 'seed': 0, 'device': 'auto', 'eta': -1.0,
    'replan_mode': 'status', 'replan_period': 0.5, 'fast_path': DPAPlannerConfig.fast_path,
    'threads': DPAPlannerConfig.threads, 'encoder_threads': DPAPlannerConfig.encoder_threads,
    'channels_last': DPAPlannerConfig.channels_last,
}


class DPAPolicyNode(Node):
    """``dpa_policy``: see the module docstring. Raises :class:`PlannerSetupError` at start."""

    def __init__(self, **kwargs) -> None:
        super().__init__('dpa_policy', **kwargs)
        try:
            self._setup()
        except BaseException:
            self.destroy_node()
            raise

    def _setup(self) -> None:
        p = {spec.name: declare(self, spec, DEFAULTS[spec.name]) for spec in PARAMS}
        if p['replan_mode'] not in REPLAN_MODES:
            raise PlannerSetupError(f"parameter replan_mode must be one of {REPLAN_MODES}, got {p['replan_mode']!r}")
        self.replan_mode = p['replan_mode']
        self.seed = int(p['seed'])
        cfg = DPAPlannerConfig(
            checkpoint=p['checkpoint'], allow_random_init=bool(p['allow_random_init']),
            denoising_steps=int(p['denoising_steps']), context_length=int(p['context_length']),
            image_size=(int(p['image_height']), int(p['image_width'])), seed=self.seed,
            device=p['device'], eta=float(p['eta']), fast_path=p['fast_path'], threads=int(p['threads']),
            encoder_threads=int(p['encoder_threads']), channels_last=bool(p['channels_last']))
        t0 = time.perf_counter()
        self.planner = DPAPlanner(cfg, log=lambda m: self.get_logger().warning(m))
        if cfg.denoising_steps and cfg.denoising_steps != self.planner.actor.cfg.diffusion.n_steps:
            self.get_logger().warning('denoising_steps overrides the checkpoint\'s K: the policy was '
                                      'trained as a different denoising MDP')
        self.actions = self.planner.action_space
        self.frames = 0
        """Frames handled: paired ticks (status mode) or frames received (period mode)."""
        self.plans = 0
        """Plans published."""
        self.skipped_frames = 0
        """Planning frames skipped (bad encoding or size, truncated data, a failed plan)."""
        self.last_timings: dict[str, float] = {}
        """Stage times (ms) of the last plan: decode, push, state, sample, convert, publish, total."""
        self._recent_totals: list[float] = []
        """In-node plan times (ms) since the last timing log line (one every TIMING_LOG_PLANS)."""
        self._episode: int | None = None
        self.pub_plan = self.create_publisher(PathMsg, 'plan', QOS)
        if self.replan_mode == 'status':
            self._pairer = StampPairer(('image', 'status'), self._on_tick)
            self.create_subscription(Image, 'camera/image_raw',
                                     lambda m: self._pairer.add('image', stamp_to_ns(m.header.stamp), m), QOS)
            self.create_subscription(StepStatus, 'sim/status',
                                     lambda m: self._pairer.add('status', stamp_to_ns(m.header.stamp), m), QOS)
        else:
            self._replanner = PeriodicReplanner(float(p['replan_period']))
            self.create_subscription(Image, 'camera/image_raw', self._on_frame_period, CAMERA_QOS_PERIOD)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(f'dpa_policy ready in {time.perf_counter() - t0:.1f} s '
                               f'({self.replan_mode} mode): {self.planner.describe()}')

    # -------------------------------------------------------------- parameters
    def _on_set_parameters(self, params) -> SetParametersResult:
        reason = validate_update(params, PARAMS)
        if reason is not None:
            return SetParametersResult(successful=False, reason=reason)
        for p in params:
            if p.name == 'seed':
                self.seed = int(p.value)
            elif p.name == 'replan_period' and self.replan_mode == 'period':
                self._replanner.period_ns = int(round(float(p.value) * 1e9))
        return SetParametersResult(successful=True)

    # -------------------------------------------------------------- inputs
    def _on_tick(self, stamp: int, msgs: dict) -> None:
        status, image = msgs['status'], msgs['image']
        self.frames += 1
        if status.step == 0 or status.episode != self._episode:
            self.planner.reset()
            self._episode = status.episode
        if not status.plan_due or status.terminated or status.truncated:
            return
        self._plan(image, plan_seed(self.seed, status.episode, status.step), f'tick {status.step}')

    def _on_frame_period(self, msg: Image) -> None:
        ns = stamp_to_ns(msg.header.stamp)
        self.frames += 1
        due, reset = self._replanner.check(ns)
        if reset:
            self.get_logger().info('frame stamps jumped: frame context reset')
            self.planner.reset()
        if due and self._plan(msg, plan_seed(self.seed, ns), f'frame {ns * 1e-9:.3f} s'):
            self._replanner.planned(ns)

    # -------------------------------------------------------------- planning
    def _plan(self, msg: Image, seed: int, what: str) -> bool:
        t0 = time.perf_counter()
        try:
            frame = image_to_numpy(msg, 'rgb8', expect_size=self.planner.image_size)
        except ImageFormatError as exc:
            self.skipped_frames += 1
            self.get_logger().warning(f'{what}: frame skipped, no plan: {exc}', throttle_duration_sec=2.0)
            return False
        t1 = time.perf_counter()
        try:
            self.planner.push(frame)
            bins = self.planner.sample(self.planner.state(), seed)
        except Exception as exc:  # noqa: BLE001 - a failed plan must not take the node down
            self.skipped_frames += 1
            self.get_logger().error(f'{what}: planning failed: {type(exc).__name__}: {exc}',
                                    throttle_duration_sec=2.0)
            return False
        t2 = time.perf_counter()
        path = plan_to_path(self.actions, bins, msg.header.stamp)
        t3 = time.perf_counter()
        self.pub_plan.publish(path)
        t4 = time.perf_counter()
        self.plans += 1
        self.last_timings = {'decode': (t1 - t0) * 1e3, **self.planner.timings,
                             'convert': (t3 - t2) * 1e3, 'publish': (t4 - t3) * 1e3,
                             'total': (t4 - t0) * 1e3}
        self._recent_totals.append(self.last_timings['total'])
        if len(self._recent_totals) >= TIMING_LOG_PLANS:
            t = np.sort(self._recent_totals)
            self.get_logger().info(
                f'{self.plans} plans; in-node plan time of the last {len(t)}: p50 {np.median(t):.1f} ms, '
                f'p99 {t[min(len(t) - 1, int(0.99 * len(t)))]:.1f} ms (frame decode to Path published)')
            self._recent_totals.clear()
        return True


TIMING_LOG_PLANS = 100
"""The node logs its in-node plan time p50 / p99 once per this many plans."""


def plan_to_path(actions: ActionSpace, bins: np.ndarray, stamp) -> PathMsg:
    """(H,) bins -> nav_msgs/Path of H poses in base_link stamped ``stamp`` (the frame's)."""
    return waypoints_to_path(actions.bins_to_waypoints(bins), Header(stamp=stamp, frame_id='base_link'))


def main(args=None) -> int:
    return spin_node(DPAPolicyNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
