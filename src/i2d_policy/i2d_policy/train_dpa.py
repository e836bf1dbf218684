"""Train the diffusion policy actor (DPA) with PPO over the denoising MDP.

    python -m i2d_policy.train_dpa --preset demo --run.seed 0 --run.out_dir runs/dpa/demo-s0
    python -m i2d_policy.train_dpa --run.out_dir runs/dpa/demo-s0 --run.resume auto --run.iterations 150
    torchrun --standalone --nproc_per_node 2 -m i2d_policy.train_dpa --preset demo ...

Model-free here (the policy interacts with :class:`~i2d_policy.policy_env.SimPolicyEnv`); the
loop only uses the :class:`~i2d_policy.policy_env.PolicyEnv` protocol, so the same loop runs in
the world model's imagination (section III-C, Algorithm 1 step 3).

Configuration: a :class:`TrainConfig` tree of dataclasses (``env``, ``actor`` = DPAConfig,
``ppo``, ``encoder``, ``run``); every leaf is a flag (``--ppo.lr_policy 3e-4``,
``--actor.diffusion.n_steps 10``, ``--env.scenarios test_traffic test_straight``). Precedence:
``--preset`` (default: the paper's sizes), then ``--config FILE.json`` (e.g. a run's
``config.json``), then the flags. ``--print-config`` prints the result and exits.

One iteration (straight-line code in :func:`train`):

1. rollout: ``run.rollout_steps`` policy steps of ``run.n_envs`` sub-envs; each step encodes the
   (N, P+1) frame windows, samples a plan with the fine-tuning eta and keeps the denoising chain;
2. PPO update over (env step, denoising step) pairs of the last ``ppo.ft_steps`` denoising steps
   (0 = all K, as the paper; DPPO validated fine-tuning the last 5-10);
3. logs (CSV per iteration; TensorBoard events in ``tb/``: the CSV's columns and, every
   ``run.tensorboard_images_every`` iterations, a strip of sub-env 0's camera frames with the plans
   sampled on them; a learning-curve PNG redrawn from the whole CSV), progress line with rates and
   ETA, checkpoint every ``run.checkpoint_every`` iterations.

Checkpoints (``checkpoint.pt`` in the run folder, written atomically by
:meth:`~i2d_policy.dpa.DiffusionPolicyActor.save`): actor weights and config, optimizer states,
iteration, every rank's RNG states (as tensors) and environment state (episode schedule position
and the plans executed in the current episodes, replayed on resume), and the training config. All
plain data: ``torch.load(weights_only=True)`` reads it. ``--resume`` continues exactly: the resumed
run produces the same parameters and log rows as one that was never interrupted, also after a
SIGKILL (the CSV rows and TensorBoard events of iterations after the checkpoint are dropped and
written again, temporary files of interrupted writes removed: tests/common/test_sigkill_resume.py).

Data parallel: under ``torchrun`` (RANK / WORLD_SIZE set) each rank joins the process group (gloo
on CPU, nccl on GPU), starts from rank 0's parameters, collects its own rollouts (its own episode
schedule), and :func:`~i2d_policy.ppo.ppo_update` averages the gradients with ``all_reduce``;
episode statistics are summed over ranks; only rank 0 writes logs and checkpoints. At the end
every rank's parameter digest goes to ``ranks.json`` (they must all be equal).

Encoder (``encoder.calibrate_bn``, ``encoder.pretrain``, ``encoder.freeze``): its BatchNorm
statistics are set from warm-up frames of the initial policy (an EfficientNet at initialisation
passes almost nothing in eval mode without them), optionally it is pretrained with the temporal
InfoNCE objective of :mod:`i2d_policy.encoder_pretraining` on clips of the same warm-up rollouts
(the demo does, then freezes it all); then the ``freeze`` part stays fixed and the rest trains through PPO (the value
loss and the policy's log-likelihood, ``ppo.train_encoder``). With a frozen backbone the rollout
keeps the backbone's tokens and PPO recomputes only the transformer and MLP, which is what makes
encoder training affordable on a CPU. See docs/dpa_training.md for what each choice gave.
"""
from __future__ import annotations

import argparse
import ast
import csv
import dataclasses
import hashlib
import inspect
import io
import json
import os
import time
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from i2d_common.atomic import atomic_write, remove_stale_temps
from i2d_common.graceful_stop import GracefulStop, entry_point
from i2d_common.tensorboard_events import add_image, add_scalars, open_writer
from i2d_sim_bridge.metrics import EpisodeResult, summarize

from .ddim import DiffusionConfig
from .dpa import DiffusionPolicyActor, DPAConfig, config_diff, config_from_dict, config_to_dict
from .efficientnet import EfficientNetConfig
from .evaluate_policy import dpa_plan, run_episodes
from .encoder_pretraining import (ContrastivePretrainConfig, StateLabelHead, TemporalContrastiveHead, freeze,
                                  linear_probe_r2, pretrain_step, trainable_parameters)
from .policy_env import check_training_episodes, DRIVING_STATE_LABELS, PolicyEnv, SimEnvConfig, SimPolicyEnv
from .ppo import PPOConfig, RolloutBatch, make_optimizers, ppo_update, set_learning_rates
from .conv_backbone import ConvBackboneConfig
from .state_encoder import StateEncoder, StateEncoderConfig
from .unet1d import UNet1DConfig

ENCODER_FREEZE = ('none', 'backbone', 'backbone+transformer', 'all')
CSV_NAME, PNG_NAME, CKPT_NAME, CONFIG_NAME = 'train_log.csv', 'learning_curve.png', 'checkpoint.pt', 'config.json'
RESUME_MAY_CHANGE = ('run.iterations', 'run.resume', 'run.device', 'run.checkpoint_every',
                     'run.plot_every', 'run.eval_episodes', 'run.eval_seed', 'run.eval_envs',
                     'run.out_dir', 'run.threads', 'run.quiet', 'run.actor_every_steps', 'run.tensorboard')
"""Settings a resumed run may change; any other difference from the checkpoint's config is an error."""


# ----------------------------------------------------------------------------- configuration
@dataclass
class EncoderTrainingConfig:
    """How the state encoder is trained: optional contrastive pretraining, then a frozen part, the rest through PPO."""

    calibrate_bn: bool = True
    """Set the backbone's BatchNorm statistics from the warm-up frames before RL (an EfficientNet at its
    initialisation passes almost no signal in eval mode without them)."""
    pretrain: bool = False
    """Then train the encoder with temporal InfoNCE (encoder_pretraining.py) on the warm-up clips."""
    freeze: str = 'none'
    """Part kept fixed during PPO: 'none' (end to end), 'backbone', 'backbone+transformer' or 'all'
    (sets ppo.train_encoder)."""
    warmup_env_steps: int = 512
    """Policy steps (all sub-envs together) of the initial policy whose frames calibrate BatchNorm and
    feed pretraining."""
    pretrain_steps: int = 200
    """Pretraining: InfoNCE optimisation steps."""
    pretrain_batch: int = 64
    """Pretraining: clips per InfoNCE batch (the other clips are the negatives)."""
    pretrain_lr: float = 1e-3
    """Pretraining: Adam learning rate."""
    contrastive: ContrastivePretrainConfig = field(default_factory=ContrastivePretrainConfig)
    """Pretraining: the InfoNCE head and temperature."""
    state_labels: float = 0.0
    """Pretraining: weight of the supervised driving-state term (a linear head on s_t regresses the
    simulator's lane offset, heading error and room ahead per lane, policy_env.driving_state_labels;
    PRIVILEGED, used only to shape the encoder before RL); 0 = InfoNCE alone."""

    def __post_init__(self) -> None:
        if self.freeze not in ENCODER_FREEZE:
            raise ValueError(f'encoder.freeze must be one of {ENCODER_FREEZE}, got {self.freeze!r}')

    @property
    def token_inputs(self) -> bool:
        """PPO can work from cached backbone tokens (the backbone is frozen) instead of frames."""
        return self.freeze in ('backbone', 'backbone+transformer')


@dataclass
class RunConfig:
    """The run: length, batch shape, seed, device, outputs."""

    iterations: int = 500
    """PPO iterations (rollout + update)."""
    rollout_steps: int = 32
    """Policy steps per sub-env per iteration (T)."""
    n_envs: int = 8
    """Parallel sub-envs per rank (E); one iteration is T x E env steps per rank."""
    seed: int = 0
    """Seeds the actor's initialisation, the episode schedule and every sampler."""
    device: str = 'auto'
    """'auto' (cuda if available, else cpu), 'cpu', 'cuda' or 'cuda:N'."""
    threads: int = 1
    """torch intra-op threads per process (the simulator is single-threaded Python)."""
    out_dir: str = 'runs/dpa'
    """Run folder: config.json, train_log.csv, learning_curve.png, checkpoint.pt, eval.json."""
    checkpoint_every: int = 10
    """Write checkpoint.pt every this many iterations (and after the last); <= 0: only after the last."""
    plot_every: int = 5
    """Redraw learning_curve.png every this many iterations (and after the last)."""
    reward_scale: float = 1.0
    """PPO sees the env reward times this (keeps the value targets near unit scale); logs show the unscaled reward."""
    eval_episodes: int = 0
    """Episodes of the deterministic (eta = 0) evaluation before and after training; 0 = none."""
    eval_seed: int = 12345
    """Episode schedule seed of the evaluation (the same episodes before and after)."""
    eval_envs: int = 8
    """Parallel sub-envs of the evaluation."""
    resume: str = ''
    """Checkpoint to continue from: a path, 'auto' (checkpoint.pt in out_dir, if any), '' = start fresh."""
    init_actor: str = ''
    """A fresh run starts from this DPA checkpoint's weights (an ``actors/actor_*.pt``, a run's
    ``checkpoint.pt`` or a shipped model; its config must match ``actor``) instead of a random
    initialisation, with fresh optimizers and no encoder warm-up: fine-tuning a trained actor on other
    scenarios. Ignored when the run resumes (the checkpoint holds the weights)."""
    quiet: bool = False
    """No progress lines."""
    tensorboard: bool = True
    """Write TensorBoard events to <out_dir>/tb (every train_log.csv column against env steps, the
    evaluations, the rollout images); false = none (``tensorboard --logdir runs/`` shows them)."""
    tensorboard_images_every: int = 10
    """TensorBoard image of the rollout (sub-env 0's first camera frames, each with the plan sampled
    there) at the first iteration of a session, then every this many iterations and at the last; <= 0 = none."""
    actor_every_steps: int = 0
    """Also keep the actor alone every this many env steps as actors/actor_<env steps>.pt (for
    evaluation at online-step budgets: ``evaluate --planner dpa:PATH``); 0 = never."""
    ema_decay: float = 0.0
    """> 0: also keep an exponential moving average of the actor's weights, updated after every
    PPO update (ema = d * ema + (1 - d) * weights; 0.95 averages about the last 20 iterations), kept
    beside each ``actor_every_steps`` actor as ``actors/ema_<env steps>.pt`` and in checkpoint.pt
    (exact resume). The rollouts still use the current weights; the average is for deployment and
    evaluation, where one iterate of a noisy PPO run may be far from the policy's recent level."""


@dataclass
class TrainConfig:
    """Everything a training run needs (saved as config.json and inside the checkpoint)."""

    env: SimEnvConfig = field(default_factory=SimEnvConfig)
    """The simulator policy environment (scenarios, camera, follower)."""
    actor: DPAConfig = field(default_factory=DPAConfig)
    """The DPA (encoder, U-Net, diffusion, action space, value head): the paper's sizes by default."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """The PPO update over the denoising MDP."""
    encoder: EncoderTrainingConfig = field(default_factory=EncoderTrainingConfig)
    """How the state encoder is trained."""
    run: RunConfig = field(default_factory=RunConfig)
    """Iterations, batch, seed, device, outputs."""

    def __post_init__(self) -> None:
        # PPO trains the encoder exactly when some of it is not frozen.
        self.ppo.train_encoder = self.encoder.freeze != 'all'

    def check(self) -> None:
        """Raise ValueError where the parts do not fit together (and re-derive ppo.train_encoder)."""
        self.ppo.train_encoder = self.encoder.freeze != 'all'
        enc, cam = self.actor.encoder, self.env.sim.camera
        if tuple(enc.image_size) != (cam.height, cam.width):
            raise ValueError(f'actor.encoder.image_size {tuple(enc.image_size)} must equal the camera\'s '
                             f'(height, width) = ({cam.height}, {cam.width})')
        k = self.actor.diffusion.n_steps
        if not 0 <= self.ppo.ft_steps <= k:
            raise ValueError(f'ppo.ft_steps={self.ppo.ft_steps} must be in [0, K={k}]')
        if not 0.0 <= self.run.ema_decay < 1.0:
            raise ValueError(f'run.ema_decay must be in [0, 1), got {self.run.ema_decay}')
        if self.ppo.aux_label_coef > 0 and not self.ppo.train_encoder:
            raise ValueError("ppo.aux_label_coef > 0 shapes the encoder: it needs encoder.freeze other than 'all'")
        if self.run.rollout_steps < 1 or self.run.n_envs < 1 or self.run.iterations < 0:
            raise ValueError('run.rollout_steps and run.n_envs must be >= 1, run.iterations >= 0')

    @property
    def n_ft_steps(self) -> int:
        """K', the fine-tuned denoising steps."""
        return self.ppo.ft_steps or self.actor.diffusion.n_steps

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> 'TrainConfig':
        return config_from_dict(cls, d)

    @classmethod
    def demo(cls) -> 'TrainConfig':
        """The CPU demo of docs/dpa_training.md: test_traffic at 32x32, a small encoder, K = 10.

        Sized for ~5-10 minutes per seed on one shared core: EfficientNet width/depth 0.25,
        d_model 64, 1 transformer layer, P = 2 (frames 1 m apart), U-Net dim 16 with one block per
        level; everything else (H = 9, 11 bins, s_t in R^32, reward, follower) as the paper. The
        encoder is pretrained (InfoNCE on 512 warm-up steps) and then frozen; PPO uses GAE with a
        lambda-return critic and gamma = 0.9 per policy step (docs/dpa_training.md says why).
        """
        size = 32
        encoder = StateEncoderConfig(image_size=(size, size), context_length=2, d_model=64, n_layers=1,
                                     n_heads=4, d_ff=128, state_dim=32, mlp_hidden=(128, 64), dropout=0.0,
                                     backbone=EfficientNetConfig(width_mult=0.25, depth_mult=0.25))
        actor = DPAConfig(encoder=encoder,
                          unet=UNet1DConfig(dim=16, dim_mults=(1, 2), blocks_per_level=1, mid_blocks=1,
                                            step_embed_dim=16),
                          diffusion=DiffusionConfig(n_steps=10, n_train_timesteps=1000),
                          value_hidden=(128, 128))
        ppo = PPOConfig(lr_policy=1e-3, lr_value=1e-3, n_epochs=4, minibatch_size=128, clip_ratio=0.1,
                        gamma=0.9, advantage='gae', gae_lambda=0.8, value_target='return', ft_steps=0,
                        target_kl=0.0)
        env = SimEnvConfig.with_camera(size, size, scenarios=('test_traffic',))
        run = RunConfig(iterations=100, rollout_steps=32, n_envs=8, out_dir='runs/dpa/demo', reward_scale=0.05,
                        eval_episodes=24, checkpoint_every=10)
        encoder_training = EncoderTrainingConfig(calibrate_bn=True, pretrain=True, freeze='all',
                                                 warmup_env_steps=512, pretrain_steps=200)
        return cls(env=env, actor=actor, ppo=ppo, encoder=encoder_training, run=run)

    @classmethod
    def tiny(cls) -> 'TrainConfig':
        """Seconds-long runs for the tests: 32x32 frames, P = 1, K = 3, 2 sub-envs x 4 steps."""
        cfg = cls.demo()
        cfg.actor = DPAConfig(
            encoder=StateEncoderConfig(image_size=(32, 32), context_length=1, d_model=16, n_layers=1,
                                       n_heads=2, d_ff=32, state_dim=32, mlp_hidden=(16,), dropout=0.0,
                                       backbone=EfficientNetConfig(width_mult=0.1, depth_mult=0.1)),
            unet=UNet1DConfig(dim=8, dim_mults=(1, 2), blocks_per_level=1, mid_blocks=1, step_embed_dim=8),
            diffusion=DiffusionConfig(n_steps=3, n_train_timesteps=100), value_hidden=(16,))
        cfg.ppo = dataclasses.replace(cfg.ppo, n_epochs=1, minibatch_size=8)
        cfg.run = RunConfig(iterations=2, rollout_steps=4, n_envs=2, out_dir='runs/dpa/tiny',
                            checkpoint_every=1, plot_every=1, eval_envs=2)
        cfg.encoder = EncoderTrainingConfig(pretrain=False, freeze='backbone', warmup_env_steps=8, pretrain_steps=2,
                                            pretrain_batch=4)
        return cfg


    @classmethod
    def e2e(cls) -> 'TrainConfig':
        """The demo's DPA with its state encoder trained end to end by PPO: 64 x 64 frames, P = 3
        (4 frames, as a model-free CNN baseline sees them), the small convolutional backbone
        (conv_backbone.py) instead of the frozen pretrained EfficientNet, minibatches of whole env
        steps (the encoder runs once per env step), on the day_straight + test_traffic mix; the
        value loss's pull on the shared encoder cut to 0.005, the auxiliary driving-state loss on
        s_t (weight 1), PPO's clip at 0.2 and both learning rates annealed linearly to a tenth
        over 50 k online steps, the four changes that made it learn.
        docs/dpa_training.md (sections 1-7): each change, measured at equal online steps. The runs
        before 2026-12-17 14:40 used value_coef 0.5, aux_label_coef 0, clip_ratio 0.1; before
        2026-12-17 18:30 a constant learning rate (``--ppo.lr_schedule constant``)."""
        cfg = cls.demo()
        size = 64
        cfg.actor = dataclasses.replace(cfg.actor, encoder=StateEncoderConfig(
            image_size=(size, size), context_length=3, d_model=64, n_layers=1, n_heads=4, d_ff=128, state_dim=32,
            mlp_hidden=(128, 64), dropout=0.0, backbone_type='conv',
            conv=ConvBackboneConfig(channels=(32, 64, 64), features=256)))
        cfg.env = SimEnvConfig.with_camera(size, size, scenarios=('day_straight', 'test_traffic'))
        cfg.ppo = dataclasses.replace(cfg.ppo, minibatch_by='env_step', minibatch_size=320, value_coef=0.005,
                                      aux_label_coef=1.0, clip_ratio=0.2, lr_schedule='linear',
                                      lr_anneal_env_steps=50_000, lr_final_frac=0.1)
        cfg.encoder = EncoderTrainingConfig(calibrate_bn=False, pretrain=False, freeze='none')
        cfg.run = dataclasses.replace(cfg.run, iterations=400, out_dir='runs/dpa/e2e', eval_episodes=0,
                                      actor_every_steps=10240)
        return cfg


PRESETS = {'default': TrainConfig, 'demo': TrainConfig.demo, 'tiny': TrainConfig.tiny, 'e2e': TrainConfig.e2e}


# ----------------------------------------------------------------------------- command line
def _field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (cleanrl / tyro style), '' where none."""
    try:
        tree = ast.parse(inspect.getsource(cls).lstrip())
    except (OSError, TypeError, SyntaxError):
        return {}
    docs: dict[str, str] = {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    for node, nxt in zip(body, body[1:] + [None]):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and \
                isinstance(nxt, ast.Expr) and isinstance(getattr(nxt, 'value', None), ast.Constant) and \
                isinstance(nxt.value.value, str):
            docs[node.target.id] = ' '.join(nxt.value.value.split())
    return docs


def _leaf_fields(cls: type, prefix: str = '',
                 field_docs: Callable[[type], dict[str, str]] | None = None) -> list[tuple[str, Any, str]]:
    """(dotted name, type, help) of every non-dataclass field of a dataclass tree; ``field_docs``
    gives a class's {field: docstring} (default: read from the class's own source)."""
    out = []
    hints = typing.get_type_hints(cls)
    docs = (field_docs or _field_docs)(cls)
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        name = f'{prefix}{f.name}'
        if dataclasses.is_dataclass(kind):
            out += _leaf_fields(kind, name + '.', field_docs)
        else:
            out.append((name, kind, docs.get(f.name, '')))
    return out


def _parse_bool(text: str) -> bool:
    low = text.lower()
    if low in ('1', 'true', 'yes', 'on'):
        return True
    if low in ('0', 'false', 'no', 'off'):
        return False
    raise argparse.ArgumentTypeError(f'expected a boolean, got {text!r}')


def _scalar_parser(kind: Any):
    """argparse ``type`` for int / float / str / bool and their Optional forms."""
    args = typing.get_args(kind)
    if type(None) in args:   # X | None: 'none' -> None
        inner = next(a for a in args if a is not type(None))
        base = _scalar_parser(inner)
        return lambda text: None if text.lower() == 'none' else base(text)
    return {bool: _parse_bool, int: int, float: float, str: str}.get(kind, str)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='python -m i2d_policy.train_dpa', description=__doc__.split('\n\n')[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--preset', choices=sorted(PRESETS), default=None,
                        help="base configuration (default: 'default', the paper's sizes; "
                             "with --resume: the checkpoint's)")
    parser.add_argument('--config', default=None, help='JSON file of (part of) a TrainConfig, applied over the preset')
    parser.add_argument('--print-config', action='store_true', help='print the resolved config as JSON and exit')
    for name, kind, doc in _leaf_fields(TrainConfig):
        origin = typing.get_origin(kind)
        if origin is tuple:
            elem = typing.get_args(kind)[0] if typing.get_args(kind) else str
            parser.add_argument(f'--{name}', nargs='+', type=_scalar_parser(elem), default=argparse.SUPPRESS,
                                metavar='V', help=doc)
        elif dataclasses.is_dataclass(kind) or kind is typing.Any:
            continue
        else:
            parser.add_argument(f'--{name}', type=_scalar_parser(kind), default=argparse.SUPPRESS, metavar='V',
                                help=doc)
    return parser


def _deep_update(base: dict[str, Any], over: dict[str, Any], where: str = '') -> dict[str, Any]:
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            _deep_update(base[key], value, f'{where}{key}.')
        else:
            base[key] = value
    return base


def _set_dotted(d: dict[str, Any], dotted: str, value: Any) -> None:
    *path, last = dotted.split('.')
    for key in path:
        d = d.setdefault(key, {})
    d[last] = list(value) if isinstance(value, (list, tuple)) else value


def resolve_config(argv: list[str] | None = None) -> tuple[TrainConfig, bool]:
    """Parse the command line -> (TrainConfig, print_only)."""
    parser = build_parser()
    ns = vars(parser.parse_args(argv))
    preset, config_file, print_only = ns.pop('preset'), ns.pop('config'), ns.pop('print_config')
    resume = ns.get('run.resume', '')
    base: dict[str, Any] | None = None
    if resume and preset is None and config_file is None:
        out_dir = ns.get('run.out_dir', RunConfig.out_dir)
        path = _resume_path(resume, out_dir)
        if path is not None:   # continue with the checkpoint's own settings
            base = _read_checkpoint(path)['extra']['train_config']
    if base is None:
        base = PRESETS[preset or 'default']().to_dict()
    if config_file:
        with open(config_file) as f:
            _deep_update(base, json.load(f))
    for dotted, value in ns.items():
        _set_dotted(base, dotted, value)
    try:
        cfg = TrainConfig.from_dict(base)
        cfg.check()
    except (TypeError, ValueError, KeyError) as exc:
        parser.error(str(exc))
    return cfg, print_only


# ----------------------------------------------------------------------------- distributed
@dataclass
class Dist:
    """This process's place in a data-parallel run (world_size 1 without torchrun)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def main(self) -> bool:
        return self.rank == 0

    def all_reduce_mean(self, t: torch.Tensor) -> torch.Tensor:
        """Average ``t`` over the ranks, in place."""
        if self.enabled:
            dist.all_reduce(t, op=dist.ReduceOp.SUM)
            t.div_(self.world_size)
        return t

    def all_reduce_sum(self, t: torch.Tensor) -> torch.Tensor:
        if self.enabled:
            dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return t

    def gather(self, obj: Any) -> list[Any]:
        """Every rank's ``obj`` (on every rank)."""
        if not self.enabled:
            return [obj]
        out: list[Any] = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out


def pick_device(name: str, local_rank: int = 0) -> torch.device:
    if name == 'auto':
        name = 'cuda' if torch.cuda.is_available() else 'cpu'
    device = torch.device(name)
    if device.type == 'cuda' and device.index is None:
        device = torch.device('cuda', local_rank)
    return device


def init_distributed(device_name: str) -> tuple[Dist, torch.device]:
    """Join the process group when started by torchrun (gloo on CPU, nccl on GPU)."""
    world = int(os.environ.get('WORLD_SIZE', '1'))
    rank, local = int(os.environ.get('RANK', '0')), int(os.environ.get('LOCAL_RANK', '0'))
    device = pick_device(device_name, local)
    if world > 1 and not dist.is_initialized():
        if device.type == 'cuda':
            torch.cuda.set_device(device)
        dist.init_process_group(backend='nccl' if device.type == 'cuda' else 'gloo')
    return Dist(rank, world, local), device


# ----------------------------------------------------------------------------- evaluation
def evaluate(actor: DiffusionPolicyActor, env_cfg: SimEnvConfig, episodes: int, seed: int = 12345,
             n_envs: int = 8, eta: float = 0.0, log: Callable[[str], None] | None = None) -> list[EpisodeResult]:
    """Run the policy (deterministic DDIM, eta = 0) for ``episodes`` episodes -> their EpisodeResults.

    The episodes are fixed by ``seed`` (:func:`i2d_policy.evaluate_policy.run_episodes`: the same
    starts for every policy); the initial noise of the sampler is seeded by ``seed`` too. ``log``:
    a progress line (episodes done, rate, ETA) every 30 s while it runs.
    """
    was_training = actor.training
    actor.eval()
    try:
        return run_episodes(dpa_plan(actor, eta, seed), env_cfg, episodes, seed, n_envs,
                            context_length=actor.cfg.encoder.context_length, action_space=actor.action_space,
                            progress=None if log is None else (lambda line: log(f'[eval] {line}')))
    finally:
        actor.train(was_training)


# ----------------------------------------------------------------------------- encoder warm-up
def warmup_clips(actor: DiffusionPolicyActor, cfg: TrainConfig,
                 device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Clips (M, P+2, 3, h, w) uint8 of the initial policy's rollouts (P+1 context frames and the
    next one) and the driving-state labels (M, 8) of each context's last frame.

    Played on an episode schedule of its own (rank 10000), apart from the training episodes.
    """
    run, p = cfg.run, actor.cfg.encoder.context_length
    env = SimPolicyEnv(run.n_envs, config=cfg.env, context_length=p, action_space=actor.action_space,
                       rank=10_000, split='train')
    gen = torch.Generator(device=device).manual_seed(run.seed + 777)
    clips, labels = [], []
    obs = env.reset(run.seed + 777)
    actor.eval()
    for _ in range(max(1, cfg.encoder.warmup_env_steps // run.n_envs)):
        labels.append(env.driving_state())   # ground truth of obs's last frame (pretraining targets)
        plan = actor.predict_action(frames=obs, generator=gen, eta=actor.cfg.diffusion.eta)
        nxt, _, term, trunc, info = env.step(plan['bins'].cpu())
        done = (term | trunc)[:, None, None, None]
        last = torch.where(done, info['final_obs'][:, -1], nxt[:, -1])   # (N, 3, h, w)
        clips.append(torch.cat([obs, last[:, None]], dim=1))              # (N, P+2, 3, h, w)
        obs = nxt
    env.close()
    return torch.cat(clips), torch.cat(labels)


def calibrate_batchnorm(encoder: StateEncoder, frames: torch.Tensor, batch_size: int = 256) -> None:
    """Reset the backbone's BatchNorm running statistics to the mean/variance over ``frames``
    (N, 3, h, w) (a forward pass in train mode, no gradients; cumulative averages)."""
    bns = [m for m in encoder.backbone.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    momenta = [m.momentum for m in bns]
    was_training = encoder.training
    for m in bns:
        m.reset_running_stats()
        m.momentum = None
    encoder.train()
    param = next(encoder.parameters())
    with torch.no_grad():
        for chunk in frames.split(batch_size):
            encoder.backbone(encoder.normalise(chunk.to(param.device)))
    for m, momentum in zip(bns, momenta):
        m.momentum = momentum
    encoder.train(was_training)


def prepare_encoder(actor: DiffusionPolicyActor, cfg: TrainConfig, device: torch.device,
                    log=print) -> dict[str, float]:
    """Before RL: BatchNorm calibration and/or pretraining (temporal InfoNCE, plus the driving-state
    term when ``encoder.state_labels`` > 0) on warm-up clips, with a linear probe of s_t before and after."""
    ec, run = cfg.encoder, cfg.run
    if not (ec.calibrate_bn or ec.pretrain):
        return {}
    t0 = time.perf_counter()
    data, labels = warmup_clips(actor, cfg, device)
    logs: dict[str, float] = {'clips': float(len(data)), 'collect_s': time.perf_counter() - t0}
    if ec.calibrate_bn:
        calibrate_batchnorm(actor.encoder, data.flatten(0, 1))
    # a fixed shuffle: the probe fits on 3/4 of the warm-up states and scores the last quarter,
    # which pretraining never sees (so the "after" R^2 is measured on held-out states)
    probe_order = torch.randperm(len(data), generator=torch.Generator().manual_seed(run.seed + 779))
    train_rows = probe_order[:int(round(0.75 * len(data)))]

    def probe(tag: str) -> None:
        actor.eval()
        with torch.no_grad():
            states = torch.cat([actor.encoder(chunk[:, :-1].to(device)).cpu()
                                for chunk in data[probe_order].split(256)])
        r2 = linear_probe_r2(states, labels[probe_order])
        logs.update({f'probe_r2_{tag}_{n}': float(v) for n, v in zip(DRIVING_STATE_LABELS, r2)})
        log(f'[pretrain] linear probe R^2 of s_t {tag}: ' + ', '.join(
            f'{n} {float(v):.2f}' for n, v in zip(DRIVING_STATE_LABELS, r2)))

    if ec.pretrain:
        probe('before')
        head = TemporalContrastiveHead.for_encoder(actor.encoder, ec.contrastive).to(device)
        label_head = StateLabelHead(actor.encoder.cfg.state_dim, labels.shape[1]).to(device)
        params = trainable_parameters(actor.encoder) + list(head.parameters())
        if ec.state_labels > 0:
            params += list(label_head.parameters())
        opt = torch.optim.Adam(params, lr=ec.pretrain_lr)
        gen = torch.Generator().manual_seed(run.seed + 778)
        step_logs: dict[str, float] = {}
        t_pre = time.perf_counter()
        for step in range(ec.pretrain_steps):
            pick = torch.randperm(len(train_rows), generator=gen)[:min(ec.pretrain_batch, len(train_rows))]
            idx = train_rows[pick]
            batch = {'frames': data[idx].to(device), 'labels': labels[idx].to(device)}
            step_logs = pretrain_step(actor.encoder, batch, opt, head, label_head, ec.state_labels)
            if step % 50 == 0 or step == ec.pretrain_steps - 1:
                rate = (step + 1) / max(time.perf_counter() - t_pre, 1e-9)
                log(f'[pretrain] step {step:4d} loss {step_logs["loss"]:.3f} top1 {step_logs["top1"]:.2f} '
                    f'state_std {step_logs["state_std"]:.3f}'
                    + (f' label_mse {step_logs["label_mse"]:.4f}' if 'label_mse' in step_logs else '')
                    + f' | {rate:.1f} steps/s ETA {_fmt_time((ec.pretrain_steps - step - 1) / rate)}')
        logs.update({f'pretrain_{k}': v for k, v in step_logs.items()})
        probe('after')
    actor.eval()
    with torch.no_grad():
        s = actor.encoder(data[:256, :-1].to(device))
    logs['state_std'] = float(s.std(dim=0).mean())   # ~0: the state carries no information
    logs['total_s'] = time.perf_counter() - t0
    return logs


# ----------------------------------------------------------------------------- checkpoints, logs
def _resume_path(resume: str, out_dir: str) -> Path | None:
    if not resume:
        return None
    if resume == 'auto':
        path = Path(out_dir) / CKPT_NAME
        return path if path.is_file() else None
    return Path(resume)


def _read_checkpoint(path: Path) -> dict[str, Any]:
    """A training checkpoint (a DPA checkpoint whose extra holds the trainer's state), or SystemExit."""
    try:
        payload = DiffusionPolicyActor.read_checkpoint(path)
    except (FileNotFoundError, ValueError) as exc:
        raise SystemExit(f'cannot resume: {exc}') from exc
    extra = payload.get('extra', {})
    missing = [k for k in ('iteration', 'optimizers', 'ranks', 'train_config') if k not in extra]
    if missing:
        raise SystemExit(f'cannot resume: {path} is a DPA checkpoint without training state '
                         f'(missing {", ".join(missing)}): it cannot be resumed, only loaded')
    return payload


def _rng_state(generators: dict[str, torch.Generator]) -> dict[str, torch.Tensor]:
    state = {name: g.get_state() for name, g in generators.items()}
    state['torch_global'] = torch.get_rng_state()
    if torch.cuda.is_available():
        state['cuda_global'] = torch.cuda.get_rng_state()
    return state


def _set_rng_state(generators: dict[str, torch.Generator], state: dict[str, torch.Tensor]) -> None:
    for name, g in generators.items():
        g.set_state(state[name])
    torch.set_rng_state(state['torch_global'])
    if 'cuda_global' in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(state['cuda_global'])


def parameter_digest(module: torch.nn.Module) -> str:
    """SHA-256 of every parameter's bytes (equal digests = bit-identical parameters)."""
    h = hashlib.sha256()
    for name, p in module.state_dict().items():
        h.update(name.encode())
        h.update(p.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


CSV_FIELDS = ('iteration', 'env_steps', 'episodes', 'return_mean', 'route_completion', 'success_rate',
              'collision_rate', 'step_reward_mean', 'pg_loss', 'value_loss', 'approx_kl', 'clipfrac',
              'explained_variance', 'grad_norm', 'ratio_max_dev', 'epochs', 'aux_label_mse', 'lr_policy', 'time_rollout_s',
              'time_update_s', 'time_iteration_s', 'env_steps_per_s', 'denoise_transitions_per_s',
              'ticks_per_s', 'wall_time_s')
TIMING_FIELDS = ('time_rollout_s', 'time_update_s', 'time_iteration_s', 'env_steps_per_s',
                 'denoise_transitions_per_s', 'ticks_per_s', 'wall_time_s')
"""Columns that depend on the machine's load (the others are reproducible bit for bit)."""


def read_log(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with open(path, newline='') as f:
        return list(csv.DictReader(f))


def write_log(path: Path, rows: list[dict[str, Any]]) -> None:
    text = io.StringIO(newline='')
    w = csv.DictWriter(text, fieldnames=CSV_FIELDS, extrasaction='ignore')
    w.writeheader()
    w.writerows(rows)
    atomic_write(path, lambda f: f.write(text.getvalue().encode()))


def plot_learning_curve(rows: list[dict[str, Any]], path: Path, title: str = '',
                        reference: dict[str, float] | None = None) -> None:
    """Training-episode return and route completion against env steps (Agg backend, atomic write)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    def column(name: str) -> np.ndarray:
        return np.array([float(r[name]) if r[name] not in ('', None) else np.nan for r in rows])

    x = column('env_steps')
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, name, label in ((axes[0], 'return_mean', 'episodic return'),
                            (axes[1], 'route_completion', 'route completion %')):
        y = column(name)
        ax.plot(x, y, 'o', ms=2.5, alpha=0.45, label='training episodes (eta = 1), per iteration')
        if len(y) >= 5:   # centred 5-iteration mean
            smooth = np.convolve(np.nan_to_num(y), np.ones(5), 'valid') / np.convolve(~np.isnan(y), np.ones(5), 'valid')
            ax.plot(x[2:-2], smooth, '-', lw=1.8, c='C0', label='5-iteration mean')
        if reference:
            for key, style in (('before', ':'), ('after', '--')):
                if f'{key}_{name}' in reference:
                    ax.axhline(reference[f'{key}_{name}'], ls=style, c='k', lw=1,
                               label=f'eval {key} (eta = 0)')
        ax.set_xlabel('env steps (policy steps)')
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[2].plot(x, column('explained_variance'), label='explained variance')
    axes[2].plot(x, column('clipfrac'), label='clip fraction')
    axes[2].plot(x, 100 * column('approx_kl'), label='approx KL x 100')
    axes[2].set_xlabel('env steps (policy steps)')
    axes[2].legend(fontsize=7)
    axes[2].grid(alpha=0.3)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, dpi=90, format='png'))
    plt.close(fig)


TB_FRAMES = 6
"""Camera frames (policy steps) in the rollout's TensorBoard image."""


def rollout_image(shots: list[tuple[np.ndarray, np.ndarray]], image_size: tuple[int, int], action_space) -> np.ndarray:
    """(frame (h, w, 3) uint8, plan (H,) bins) of consecutive policy steps -> one picture: the
    frames side by side, each with its plan projected onto it (evaluate.plan_strip)."""
    from .evaluate import plan_strip

    return plan_strip([f for f, _ in shots], [b for _, b in shots], tuple(image_size), action_space)


def _fmt_time(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    return f'{seconds // 3600}h{seconds // 60 % 60:02d}m' if seconds >= 3600 else f'{seconds // 60}m{seconds % 60:02d}s'


# ----------------------------------------------------------------------------- rollout
class _TokenEncoder(nn.Module):
    """The encoder's transformer + MLP on cached backbone tokens (for a PPO update with a frozen backbone)."""

    def __init__(self, encoder: StateEncoder) -> None:
        super().__init__()
        self.encoder = encoder

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.encoder.forward_tokens(tokens)   # (B, P+1, d_model) -> (B, state_dim)


class _PPOView(nn.Module):
    """What :func:`~i2d_policy.ppo.ppo_update` sees: the actor's U-Net and value head, and its
    encoder taking either frames or (with a frozen backbone) the backbone's cached tokens."""

    def __init__(self, actor: DiffusionPolicyActor, token_inputs: bool,
                 label_head: nn.Module | None = None) -> None:
        super().__init__()
        self.unet, self.value = actor.unet, actor.value
        self.encoder = _TokenEncoder(actor.encoder) if token_inputs else actor.encoder
        self.label_head = label_head   # the auxiliary driving-state head (ppo.aux_label_coef), or None


def collect_rollout(actor: DiffusionPolicyActor, env: PolicyEnv, obs: torch.Tensor, steps: int,
                    n_ft: int, eta: float, generator: torch.Generator,
                    keep: str = 'none', labels: bool = False,
                    watch: Callable[[torch.Tensor, torch.Tensor], None] | None = None
                    ) -> tuple[RolloutBatch, torch.Tensor, list[EpisodeResult], int]:
    """``steps`` policy steps of every sub-env -> (batch, last obs, episodes that ended, ticks run).

    ``keep``: what the batch carries for an encoder update: 'frames' (the observations), 'tokens'
    (their backbone tokens, for a frozen backbone) or 'none'. ``labels``: the batch also carries
    the simulator's driving-state labels of every observation (``env.driving_state()``, for
    ``ppo.aux_label_coef``). ``watch(obs, bins)``: called at every step with the observation and the
    sampled plans (E, H) (it only reads them: the rollout is the same with or without it).
    """
    device = actor.device
    enc = actor.encoder
    preds, rewards, terms, truncs, inputs, episodes, label_rows = [], [], [], [], [], [], []
    final_obs: list[tuple[int, int, torch.Tensor]] = []   # (t, env, final window) of truncations
    ticks = 0
    for t in range(steps):
        if labels:
            label_rows.append(env.driving_state())   # ground truth of obs's last frame, before the step
        with torch.inference_mode():
            tokens = enc.encode_frames(obs.to(device))     # (E, P+1, d_model)
            state = enc.forward_tokens(tokens)             # (E, state_dim)
        pred = actor.predict_action(state=state, generator=generator, eta=eta, return_chain=True)
        if watch is not None:
            watch(obs, pred['bins'])
        next_obs, reward, term, trunc, info = env.step(pred['bins'].cpu())
        preds.append({k: pred[k] for k in ('state', 'chain', 'log_probs', 'value')})
        rewards.append(reward)
        terms.append(term)
        truncs.append(trunc)
        if keep == 'frames':
            inputs.append(obs)
        elif keep == 'tokens':
            inputs.append(tokens)
        for i in torch.nonzero(trunc).flatten().tolist():
            final_obs.append((t, i, info['final_obs'][i]))
        ended = [e for e in info['episode'] if e is not None]
        check_training_episodes(ended)   # an evaluation start is never trained on
        episodes += ended
        ticks += int(info['ticks'].sum())
        obs = next_obs
    with torch.inference_mode():
        last_value = actor.value(enc(obs.to(device)))                              # V(s_T)
        next_values = torch.stack([p['value'] for p in preds[1:]] + [last_value])  # (T, E)
        if final_obs:   # a truncated episode bootstraps from its own last window, not the reset's
            v_fin = actor.value(enc(torch.stack([f for _, _, f in final_obs]).to(device)))
            for (t, i, _), v in zip(final_obs, v_fin):
                next_values[t, i] = v
    extra = {'truncateds': torch.stack(truncs)}
    if inputs:
        extra['frames'] = torch.stack(inputs)
    if label_rows:
        extra['labels'] = torch.stack(label_rows)
    batch = RolloutBatch.from_predictions(preds, torch.stack(rewards), torch.stack(terms), next_values,
                                          n_ft_steps=n_ft, eta=eta, **extra)
    return batch, obs, episodes, ticks


# ----------------------------------------------------------------------------- training
def train(cfg: TrainConfig, stop_request: Any = None,
          make_env: Callable[[int, int, Any, int], PolicyEnv] | None = None) -> dict[str, Any]:
    """Run (or resume) a training run; returns a summary (rank 0's view).

    ``stop_request``: an object whose ``requested`` turns true to stop (``GracefulStop``): the run
    ends after the current iteration with a checkpoint (continue with ``run.resume``), without the
    after-training evaluation.
    ``make_env``: builds the environment PPO trains in, ``(n_envs, context_length, action_space,
    rank) -> PolicyEnv`` (e.g. the world model's imagination); None: :class:`SimPolicyEnv` over
    ``cfg.env`` on the training split. Its observations must have the actor's frame size and P;
    ``get_state`` / ``set_state`` make a resumed run continue exactly. Encoder warm-up and the
    before / after evaluations always run in the simulator."""
    cfg.check()
    run = cfg.run
    torch.set_num_threads(max(1, run.threads))
    ddp, device = init_distributed(run.device)
    log = (lambda *a, **k: None) if (run.quiet or not ddp.main) else (lambda *a, **k: print(*a, **k, flush=True))
    out_dir = Path(run.out_dir)
    if ddp.main:
        out_dir.mkdir(parents=True, exist_ok=True)
        for folder in (out_dir, out_dir / 'actors'):   # what a killed run's writes left (SIGKILL)
            remove_stale_temps(folder)

    # ---- the actor, its optimizers, the env and the random generators
    torch.manual_seed(run.seed)
    actor = DiffusionPolicyActor(cfg.actor).to(device).eval()
    if ddp.enabled:   # every rank starts from rank 0's parameters
        for t in actor.state_dict().values():
            dist.broadcast(t, src=0)
    resume_path = _resume_path(run.resume, run.out_dir)
    payload = _read_checkpoint(resume_path) if resume_path is not None else None
    if payload is not None:
        stored = TrainConfig.from_dict(payload['extra']['train_config'])
        diffs = [d for d in config_diff(stored.to_dict(), cfg.to_dict())
                 if not d.startswith(RESUME_MAY_CHANGE)]
        if diffs:
            raise SystemExit(f'cannot resume {resume_path}: the config differs from the checkpoint\'s: '
                             + '; '.join(diffs))
        if cfg.encoder.freeze != 'none':
            freeze(actor.encoder, cfg.encoder.freeze)
        actor.load(resume_path)
        actor.eval()
    p_ctx = cfg.actor.encoder.context_length
    if make_env is None:
        env = SimPolicyEnv(run.n_envs, config=cfg.env, context_length=p_ctx,
                           action_space=actor.action_space, rank=ddp.rank, split='train')
    else:
        env = make_env(run.n_envs, p_ctx, actor.action_space, ddp.rank)
        want = (p_ctx + 1, 3, *cfg.actor.encoder.image_size)
        if tuple(env.obs_shape) != want:
            raise ValueError(f'the training env gives observations {tuple(env.obs_shape)}, the actor takes {want}')
        if cfg.ppo.aux_label_coef > 0 and not hasattr(env, 'driving_state'):
            raise ValueError('ppo.aux_label_coef > 0 needs an env with driving_state() (the simulator\'s labels)')
    # resumed: TensorBoard drops what a killed run logged after its checkpoint (logged again below)
    writer = (open_writer(out_dir, run.tensorboard, '--run.tensorboard false', who='train_dpa', fresh=payload is None,
                          purge_step=None if payload is None else int(payload['extra']['env_steps']) + 1)
              if ddp.main else None)
    generators = {'rollout': torch.Generator(device=device).manual_seed(run.seed * 7919 + ddp.rank),
                  'update': torch.Generator().manual_seed(run.seed * 7919 + 104729 + ddp.rank)}
    eval_ref: dict[str, float] = {}
    pretrain_logs: dict[str, float] = {}
    init_extra: dict[str, Any] = {}   # the extra of run.init_actor's checkpoint (a run's holds its label head)
    if payload is None and run.init_actor:
        try:
            init_extra = actor.load(run.init_actor) or {}
        except (OSError, ValueError) as exc:
            raise SystemExit(f'cannot start from run.init_actor: {exc}') from exc
        actor.eval()
        log(f'[init] actor weights from {run.init_actor}')
    if payload is None:
        if ddp.main and not run.init_actor:
            pretrain_logs = prepare_encoder(actor, cfg, device, log)
            if pretrain_logs:
                log(f'[encoder] {int(pretrain_logs["clips"])} warm-up clips, '
                    f'state std {pretrain_logs["state_std"]:.3f}, {pretrain_logs["total_s"]:.0f} s')
        if ddp.enabled:
            for t in actor.state_dict().values():
                dist.broadcast(t, src=0)
        if cfg.encoder.freeze != 'none':
            freeze(actor.encoder, cfg.encoder.freeze)
        actor.eval()
        if run.eval_episodes > 0 and ddp.main:   # the policy PPO starts from
            before = summarize(evaluate(actor, cfg.env, run.eval_episodes, run.eval_seed, run.eval_envs, log=log))
            eval_ref.update({f'before_{k}': v for k, v in before.items()})
            log(f'[eval] before training: return {before["return_mean"]:.1f} RC {before["route_completion"]:.1f}% '
                f'SR {before["success_rate"]:.1f}%')
            add_scalars(writer, before, 0, prefix='eval/')
    label_head = None
    if cfg.ppo.aux_label_coef > 0:   # the auxiliary driving-state head (trainer state, not part of the actor)
        label_head = StateLabelHead(cfg.actor.encoder.state_dim, len(DRIVING_STATE_LABELS)).to(device)
        if ddp.enabled:
            for t in label_head.state_dict().values():
                dist.broadcast(t, src=0)
        if payload is not None:
            if 'label_head' not in payload['extra']:
                raise SystemExit(f'cannot resume {resume_path}: it holds no auxiliary label head')
            label_head.load_state_dict(payload['extra']['label_head'])
    fit_label_head = False   # a trained actor's features without their head: fit it on the first rollout
    if label_head is not None and payload is None and run.init_actor:
        if isinstance(init_extra, dict) and 'label_head' in init_extra:   # a run's checkpoint.pt keeps it
            label_head.load_state_dict(init_extra['label_head'])
            log(f'[init] auxiliary label head from {run.init_actor}')
        else:
            fit_label_head = True
    optimizers = make_optimizers(actor, cfg.ppo, label_head)
    start, env_steps = 0, 0
    if payload is None:
        obs = env.reset(run.seed)
        rows: list[dict[str, Any]] = []
    else:
        extra = payload['extra']
        ranks = extra['ranks']
        if len(ranks) != ddp.world_size:
            raise SystemExit(f'cannot resume {resume_path}: it was written by {len(ranks)} rank(s), '
                             f'this run has {ddp.world_size}')
        for name, opt in optimizers.items():
            opt.load_state_dict(extra['optimizers'][name])
        mine = ranks[ddp.rank]
        _set_rng_state(generators, mine['rng'])
        obs = env.set_state(mine['env'])
        start, env_steps = int(extra['iteration']), int(extra['env_steps'])
        eval_ref = dict(extra.get('eval_ref', {}))
        rows = [r for r in read_log(out_dir / CSV_NAME) if int(r['iteration']) <= start] if ddp.main else []
        log(f'resumed {resume_path} at iteration {start} ({env_steps} env steps)')
    if ddp.main:
        (out_dir / CONFIG_NAME).write_text(json.dumps(cfg.to_dict(), indent=2) + '\n')

    k_total, n_ft = cfg.actor.diffusion.n_steps, cfg.n_ft_steps
    keep = 'none' if not cfg.ppo.train_encoder else ('tokens' if cfg.encoder.token_inputs else 'frames')
    ppo_view = _PPOView(actor, token_inputs=keep == 'tokens', label_head=label_head)
    eta = cfg.actor.diffusion.eta
    steps_per_iter = run.rollout_steps * run.n_envs * ddp.world_size
    n_params = sum(p.numel() for p in actor.parameters())
    log(f'DPA {n_params / 1e6:.2f} M parameters on {device} x {ddp.world_size} rank(s); K={k_total}, '
        f"fine-tuning the last {n_ft}; encoder pretrain={cfg.encoder.pretrain} freeze='{cfg.encoder.freeze}'; "
        f'{steps_per_iter} env steps/iteration')
    t_start = time.perf_counter()
    iter_times: list[float] = []

    def save_checkpoint(iteration: int) -> None:
        state = {'rng': _rng_state(generators), 'env': env.get_state()}
        ranks = ddp.gather(state)
        if ddp.main:
            extra = {'iteration': iteration, 'env_steps': env_steps,
                     'optimizers': {n: o.state_dict() for n, o in optimizers.items()},
                     'ranks': ranks, 'train_config': cfg.to_dict(), 'eval_ref': eval_ref,
                     'world_size': ddp.world_size}
            if label_head is not None:
                extra['label_head'] = label_head.state_dict()
            if ema is not None:
                extra['ema'] = ema
            actor.save(out_dir / CKPT_NAME, extra=extra)

    ema: dict[str, torch.Tensor] | None = None   # the weights' moving average (run.ema_decay)
    if run.ema_decay > 0:
        if payload is not None and 'ema' not in payload['extra']:
            raise SystemExit(f'cannot resume {resume_path}: it holds no weight average (run.ema_decay)')
        ema = ({k: v.to(device) for k, v in payload['extra']['ema'].items()} if payload is not None
               else {k: v.detach().clone() for k, v in actor.state_dict().items()})

    def save_average(path: Path, iteration: int) -> None:
        """The weights' moving average as an actor checkpoint (the current weights are put back)."""
        current = {k: v.detach().clone() for k, v in actor.state_dict().items()}
        actor.load_state_dict(ema)
        try:
            actor.save(path, extra={'env_steps': env_steps, 'iteration': iteration, 'train_config': cfg.to_dict(),
                                    'ema_decay': run.ema_decay})
        finally:
            actor.load_state_dict(current)

    stopped_at = None
    for iteration in range(start + 1, run.iterations + 1):
        # ---- 1. rollout in the policy environment
        t0 = time.perf_counter()
        actor.eval()
        every_image = run.tensorboard_images_every
        shots: list[tuple[np.ndarray, np.ndarray]] = []   # sub-env 0's first frames and plans, for TensorBoard

        def watch(o: torch.Tensor, bins: torch.Tensor) -> None:
            if len(shots) < TB_FRAMES:
                shots.append((o[0, -1].permute(1, 2, 0).cpu().numpy().copy(), bins[0].cpu().numpy().copy()))

        image_due = writer is not None and every_image > 0 and (
            iteration == start + 1 or iteration % every_image == 0 or iteration == run.iterations)
        batch, obs, episodes, ticks = collect_rollout(actor, env, obs, run.rollout_steps, n_ft, eta,
                                                      generators['rollout'], keep,
                                                      labels=label_head is not None,
                                                      watch=watch if image_due else None)
        t_rollout = time.perf_counter() - t0
        if fit_label_head:
            mse = label_head.fit_(batch.states.reshape(-1, batch.states.shape[-1]).to(device),
                                  batch.labels.reshape(-1, batch.labels.shape[-1]).to(device),
                                  reduce=ddp.all_reduce_sum if ddp.enabled else None)
            log(f'[init] auxiliary label head fitted to the actor\'s states of the first rollout: MSE {mse:.4f}')
            fit_label_head = False
        step_reward_sum = float(batch.rewards.sum())
        batch.rewards = batch.rewards * run.reward_scale

        # ---- 2. PPO update over the denoising MDP (gradients averaged over ranks)
        t1 = time.perf_counter()
        lr_f = set_learning_rates(optimizers, cfg.ppo, env_steps)   # (the steps before this batch)
        ppo_logs = ppo_update(ppo_view, actor.sampler, batch, cfg.ppo, optimizers, generator=generators['update'],
                              all_reduce=ddp.all_reduce_mean if ddp.enabled else None)
        t_update = time.perf_counter() - t1
        env_steps += steps_per_iter
        if ema is not None:
            with torch.no_grad():
                for name, value in actor.state_dict().items():
                    if value.is_floating_point():
                        ema[name].mul_(run.ema_decay).add_(value, alpha=1.0 - run.ema_decay)
                    else:
                        ema[name].copy_(value)

        # ---- 3. statistics over all ranks, logs, checkpoint
        stats = torch.tensor([len(episodes), sum(e.episode_return for e in episodes),
                              sum(e.route_completion for e in episodes), sum(e.success for e in episodes),
                              sum(e.end_reason in ('collision', 'off_road') for e in episodes),
                              step_reward_sum, float(ticks)],
                             dtype=torch.float64, device=device)   # (nccl reduces GPU tensors only)
        stats = ddp.all_reduce_sum(stats).cpu()
        n_ep = max(1.0, float(stats[0]))
        t_iter = time.perf_counter() - t0
        iter_times.append(t_iter)
        row = {'iteration': iteration, 'env_steps': env_steps, 'episodes': int(stats[0]),
               'return_mean': float(stats[1]) / n_ep if stats[0] else '',
               'route_completion': 100 * float(stats[2]) / n_ep if stats[0] else '',
               'success_rate': 100 * float(stats[3]) / n_ep if stats[0] else '',
               'collision_rate': 100 * float(stats[4]) / n_ep if stats[0] else '',
               'step_reward_mean': float(stats[5]) / steps_per_iter,
               **{k: ppo_logs.get(k, float('nan')) for k in ('pg_loss', 'value_loss', 'approx_kl', 'clipfrac',
                                                             'explained_variance', 'grad_norm', 'ratio_max_dev',
                                                             'epochs', 'aux_label_mse')},
               'lr_policy': cfg.ppo.lr_policy * lr_f,
               'time_rollout_s': t_rollout, 'time_update_s': t_update, 'time_iteration_s': t_iter,
               'env_steps_per_s': steps_per_iter / t_iter,
               'denoise_transitions_per_s': steps_per_iter * n_ft / t_iter,
               'ticks_per_s': float(stats[6]) / t_rollout, 'wall_time_s': time.perf_counter() - t_start}
        if ddp.main:
            rows.append(row)
            write_log(out_dir / CSV_NAME, rows)
            add_scalars(writer, row, env_steps, skip=('iteration',))
            if shots:
                add_image(writer, 'rollout/frames_and_plans',
                          rollout_image(shots, cfg.actor.encoder.image_size, actor.action_space), env_steps)
            if iteration % max(1, run.plot_every) == 0 or iteration == run.iterations:
                plot_learning_curve(rows, out_dir / PNG_NAME, title=f'{out_dir.name}: {", ".join(cfg.env.scenarios)}',
                                    reference=eval_ref)
        eta_s = (run.iterations - iteration) * float(np.mean(iter_times[-5:]))
        ret = f'{row["return_mean"]:7.1f}' if stats[0] else '      -'
        rc = f'{row["route_completion"]:5.1f}%' if stats[0] else '    -'
        log(f'it {iteration:4d}/{run.iterations} | {env_steps:7d} steps | ep {int(stats[0]):3d} ret {ret} RC {rc} | '
            f'kl {row["approx_kl"]:.4f} clip {row["clipfrac"]:.2f} ev {row["explained_variance"]:5.2f} | '
            f'{row["env_steps_per_s"]:5.1f} env-steps/s {row["denoise_transitions_per_s"]:6.0f} denoise/s | '
            f'{t_iter:5.1f} s/it (roll {t_rollout:.1f} upd {t_update:.1f}) | ETA {_fmt_time(eta_s)}')
        stop_now = torch.tensor([float(stop_request is not None and stop_request.requested)],
                                dtype=torch.float64, device=device)
        stop_now = bool(ddp.all_reduce_sum(stop_now).item() > 0)  # every rank stops at the same iteration
        every = run.actor_every_steps
        if ddp.main and every > 0 and env_steps // every > (env_steps - steps_per_iter) // every:
            actor.save(out_dir / 'actors' / f'actor_{env_steps:07d}.pt',
                       extra={'env_steps': env_steps, 'iteration': iteration, 'train_config': cfg.to_dict()})
            if ema is not None:
                save_average(out_dir / 'actors' / f'ema_{env_steps:07d}.pt', iteration)
        if ((run.checkpoint_every > 0 and iteration % run.checkpoint_every == 0) or iteration == run.iterations
                or stop_now):
            save_checkpoint(iteration)
        if stop_now:
            stopped_at = iteration
            log(f'train_dpa: stopped on {getattr(stop_request, "name", "") or "request"} after iteration '
                f'{iteration}: checkpoint written; continue with '
                f'--run.out_dir {out_dir} --run.resume auto')
            break

    # ---- after training: evaluation, rank consistency
    summary: dict[str, Any] = {'iterations': run.iterations, 'env_steps': env_steps,
                               'wall_time_s': time.perf_counter() - t_start, 'pretrain': pretrain_logs,
                               'stopped_at': stopped_at}
    if run.eval_episodes > 0 and ddp.main and stopped_at is None:
        after = summarize(evaluate(actor, cfg.env, run.eval_episodes, run.eval_seed, run.eval_envs, log=log))
        eval_ref.update({f'after_{k}': v for k, v in after.items()})
        log(f'[eval] after training: return {after["return_mean"]:.1f} RC {after["route_completion"]:.1f}% '
            f'SR {after["success_rate"]:.1f}%')
        (out_dir / 'eval.json').write_text(json.dumps(eval_ref, indent=2) + '\n')
        add_scalars(writer, after, env_steps, prefix='eval/')
        if rows:
            plot_learning_curve(rows, out_dir / PNG_NAME, title=f'{out_dir.name}: {", ".join(cfg.env.scenarios)}',
                                reference=eval_ref)
    summary['eval'] = eval_ref
    digests = ddp.gather(parameter_digest(actor))
    summary['rank_digests'] = digests
    if ddp.main:
        (out_dir / 'ranks.json').write_text(json.dumps({'world_size': ddp.world_size, 'digests': digests,
                                                        'identical': len(set(digests)) == 1}, indent=2) + '\n')
        if len(set(digests)) != 1:
            log('WARNING: the ranks\' parameters differ')
    if writer is not None:
        writer.close()
    env.close()
    return summary


@entry_point('train_dpa')
def main(argv: list[str] | None = None) -> int:
    """Train; Ctrl-C / SIGTERM stops after the current iteration with a checkpoint (resume with
    --run.resume auto) and exit code 130 / 143; a second signal stops at once."""
    cfg, print_only = resolve_config(argv)
    if print_only:
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0
    try:
        with GracefulStop() as stop_request:  # Ctrl-C / SIGTERM: stop after this iteration, with a checkpoint
            train(cfg, stop_request)
        if dist.is_initialized():
            # every rank reaches teardown together: a rank that destroyed its gloo group while the
            # other was still finishing aborted once ("terminate called without an active exception")
            dist.barrier()
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
