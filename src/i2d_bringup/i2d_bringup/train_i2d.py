"""``train_i2d``: the paper's Algorithm 1, iterated: DiffDreamer and the DPA trained in turn.

    train_i2d --preset cpu --run.out_dir runs/i2d-cpu            # a few hours on a 2-core machine
    train_i2d --run.out_dir runs/i2d-cpu --resume                # after Ctrl-C, SIGTERM or a crash
    train_i2d --run.out_dir runs/i2d-cpu --resume --budget.total_online 8000   # a longer run
    train_i2d --preset paper --print-config                      # every setting, as JSON

One iteration of Algorithm 1 (paper, section III-C, "Training of DPA", and the algorithm box) is
four stages, each a function of this module, called in this order by :func:`train_i2d`:

1. :func:`collect_experience`: ``budget.rollout_online`` online policy steps of the current DPA
   (DDIM eta ``collect.eta`` = 1, the exploring policy PPO trains) in the simulator, through the
   ROS graph in lockstep: ``drive --planner dpa --checkpoint ... --eta 1 --record ...`` starts
   sim_bridge, dpa_policy, pid_follower and bag_recorder as processes; one bag per scenario goes
   into the experience buffer B (``<run>/bags``). The policy steps driven are counted; their sum
   over the iterations is the online budget ``budget.total_online`` (N_total_online).
2. :func:`train_world_model_stage`: DiffDreamer (``i2d_world_model.train_world_model``, in
   process) on all bags so far: a warm start of ``budget.world_ws`` steps (N_world_ws) on the first
   data, then ``budget.world`` steps (N_world) per iteration, each continuing the previous model
   and its optimizer (``train_state.pt``).
3. :func:`train_policy_in_imagination`: ``budget.policy`` PPO iterations (N_policy) of the DPA in
   the frozen world model's imagination (``i2d_policy.train_dpa.train(make_env=...)`` over
   ``ImaginationPolicyEnv``: episodes start from recorded contexts of B, rewards and ends come from
   the world model's heads). The DPA run continues across iterations through train_dpa's own
   resume (``run.iterations`` grows by N_policy per iteration). Skipped while fewer than
   ``budget.policy_after_online`` online steps were collected (the algorithm's "if n >= N_world_ws").
4. :func:`evaluate_policy` (``evaluate.every``; off in the tiny preset): the current DPA on
   evaluation starts (the yardstick ``i2d_policy.evaluate``, odd episode seeds only); SR / RC /
   return against the online steps so far go to ``curve.csv`` and ``curve.png``.

Repeat until the online budget is spent. Presets (:data:`PRESETS`): ``paper`` (Algorithm 1's
budgets and the paper's network sizes), ``cpu`` (a few hours on this project's 2-core machine),
``tiny`` (the tests). Every leaf of :class:`I2DConfig` is a flag (``--budget.world 50``,
``--dpa.ppo.lr_policy 3e-4``); precedence: preset, then ``--config FILE.json``, then flags.

Run folder (``run.out_dir``): ``config.json``, ``state.json`` (iteration, finished stages, online
steps, every stage's record; written atomically), ``progress.log`` (the one line per stage printed
on stdout), ``bags/`` (B), ``collect/`` (drive's logs per call), ``world_model/``
(train_world_model's folder: model.pt, train_state.pt, log.csv, samples/), ``dpa/`` (train_dpa's:
checkpoint.pt, train_log.csv, learning_curve.png), ``policies/dpa_iNNNN.pt`` (the DPA after
iteration N; 0 = the random initialisation) and ``world_models/wm_iNNNN.pt`` (kept every
``run.keep_every`` iterations and the latest), ``eval/iNNNN/``, ``logs/`` (each stage's own
output), ``curve.csv`` / ``curve.png``, and TensorBoard events (``run.tensorboard``, on by default):
``tb/`` (every stage's record, ``<stage>/<number>``, against the online steps), ``world_model/tb``
(its losses, fidelity and sample pictures) and ``dpa/tb`` (PPO's log and imagined frames with the
plans sampled on them); ``tensorboard --logdir <run folder>`` shows the three together.

Resumable at any point: a stage either completes and is recorded in ``state.json`` or it is
resumed (the world model from its ``train_state.pt``, the DPA from its checkpoint, both written
when a stop is requested) or redone (a collection call that did not finish: its bag is removed).
Ctrl-C / SIGTERM (:class:`~i2d_common.graceful_stop.GracefulStop`) stops at the next safe point
(the end of a world-model step or PPO iteration; a running ``drive`` is stopped with SIGINT);
``--resume`` continues. A second signal stops at once. Killed with SIGKILL (with or without its
drive and nodes), a resume continues from the last atomic writes to the uninterrupted run's result
(tests/common/test_sigkill_resume.py). docs/algorithm1.md has the details.
"""
from __future__ import annotations

import argparse
import ast
import contextlib
import csv
import dataclasses
import functools
import inspect
import io
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from i2d_common.atomic import atomic_write, remove_stale_temps
from i2d_common.graceful_stop import GracefulStop, entry_point
from i2d_common.tensorboard_events import add_scalars, open_writer
from i2d_policy.train_dpa import TrainConfig
from i2d_policy.train_dpa import _leaf_fields as _dpa_leaf_fields, _scalar_parser  # one CLI for both trainers

STATE_NAME, CONFIG_NAME, PROGRESS_NAME = 'state.json', 'config.json', 'progress.log'
CURVE_CSV, CURVE_PNG = 'curve.csv', 'curve.png'
STATE_FORMAT, STATE_VERSION = 'i2d_train_i2d_state', 1
STAGES = ('collect', 'world_model', 'policy', 'evaluate')
"""The stages of one iteration, in Algorithm 1's order."""
COLLECT_RANK = 20_000
"""Episode-schedule rank of the collection episodes (train split, apart from train_dpa's sub-envs)."""
RESUME_MAY_CHANGE = ('budget.', 'evaluate.', 'run.quiet', 'run.keep_every', 'run.out_dir', 'run.tensorboard',
                     'dpa.run.device', 'dpa.run.threads', 'dpa.run.quiet', 'dpa.run.checkpoint_every',
                     'dpa.run.tensorboard',
                     'dpa.run.plot_every', 'world_model.device', 'world_model.threads', 'world_model.log_every',
                     'world_model.eval_every', 'world_model.ckpt_every', 'collect.episode_timeout',
                     'collect.connect_timeout')
"""Settings a resumed run may change (prefixes); any other difference from config.json is an error."""
CURVE_FIELDS = ('iteration', 'online_steps', 'world_model_steps', 'ppo_iterations', 'imagined_steps',
                'imagined_return', 'success_rate', 'route_completion', 'return_mean', 'infractions_per_km',
                'episodes', 'wall_time_s')


class TrainI2DError(RuntimeError):
    """A clear, user-facing error (bad input, a stage that failed): ``train_i2d: error: ...``."""


class StageStopped(Exception):
    """A stop was requested inside a stage: it did not finish (``--resume`` continues it)."""


# ----------------------------------------------------------------------------- configuration
@dataclass
class BudgetConfig:
    """Algorithm 1's budgets (the paper's values in the `paper` preset)."""

    total_online: int = 1_000_000
    """N_total_online: online policy steps in the simulator, all iterations together (the budget)."""
    rollout_online: int = 5000
    """N_rollout_online: online policy steps collected per iteration (the last one takes what is left;
    an episode that reaches the quota runs to its end, and the steps it really drove are counted)."""
    world_ws: int = 10_000
    """N_world_ws: world-model optimizer steps of the warm start (iteration 1, on the first data)."""
    world: int = 2
    """N_world: world-model optimizer steps in each later iteration (continuing the previous model)."""
    policy: int = 5
    """N_policy: PPO iterations of the DPA in imagination per Algorithm-1 iteration."""
    policy_after_online: int = 10_000
    """Train the policy only once this many online steps were collected (Algorithm 1's
    "if n >= N_world_ws"; until then the random-init DPA keeps collecting); 0 = from the first iteration."""

    def check(self) -> None:
        if self.total_online < 1 or self.rollout_online < 1:
            raise ValueError('budget.total_online and budget.rollout_online must be >= 1')
        if self.world_ws < 1 or self.world < 0 or self.policy < 0 or self.policy_after_online < 0:
            raise ValueError('budget.world_ws must be >= 1 (a world model must exist); budget.world, '
                             'budget.policy and budget.policy_after_online >= 0')


@dataclass
class CollectConfig:
    """Stage 1: online experience through the ROS graph (drive, lockstep, recorded by bag_recorder)."""

    scenarios: tuple[str, ...] = ('day_straight', 'test_traffic')
    """Scenarios driven; an iteration's quota is shared between them (one drive call and bag each, the
    order rotating over iterations)."""
    eta: float = 1.0
    """DDIM eta of the DPA while collecting (1 = the stochastic chain PPO trains: it explores)."""
    ticks_per_policy_step: int = 10
    """Simulator ticks per policy step (drive --ticks-per-policy-step; the bridge's default is 10)."""
    episode_timeout: float = 1800.0
    """Wall seconds one episode may take (drive --episode-timeout)."""
    connect_timeout: float = 120.0
    """Wall seconds drive waits for the graph to connect (drive --connect-timeout)."""

    def check(self) -> None:
        from i2d_sim_bridge.scenarios import get_scenario

        self.scenarios = tuple(self.scenarios)
        if not self.scenarios:
            raise ValueError('collect.scenarios: need at least one scenario')
        for name in self.scenarios:
            get_scenario(name)   # KeyError naming the known ones
        if not 0.0 <= self.eta <= 1.0:
            raise ValueError(f'collect.eta must be in [0, 1], got {self.eta}')
        if self.ticks_per_policy_step < 1:
            raise ValueError('collect.ticks_per_policy_step must be >= 1')


@dataclass
class WorldModelStageConfig:
    """Stage 2: how DiffDreamer is trained (the settings of i2d_world_model.train_world_model)."""

    preset: str = 'default'
    """World-model preset (i2d_world_model.config: tiny 16x16, default 64x64, large 64x64): its frame
    size must be the DPA's (dpa.actor.encoder.image_size), and its P at least the DPA's."""
    model: str = 'diffdreamer'
    """diffdreamer (the paper's) or autoregressive (the one-step baseline of the fidelity study)."""
    batch_size: int = 8
    """Clips per optimizer step."""
    lr: float = 3e-4
    """AdamW learning rate after the warm-up."""
    weight_decay: float = 1e-2
    """AdamW weight decay."""
    warmup_steps: int = 100
    """Linear learning-rate warm-up steps (counted from the run's first step)."""
    grad_clip: float = 1.0
    """Global gradient-norm clip (0 = off)."""
    val_episodes: int = 1
    """Hold out the last N recorded episodes for the validation losses and sample pictures (0 = none:
    validate on training clips)."""
    log_every: int = 10
    """Steps between its log lines and log.csv rows."""
    eval_every: int = 200
    """Steps between validation losses and sample pictures (and one at the end of every stage)."""
    ckpt_every: int = 50
    """Steps between checkpoints inside a stage (one is always written at its end and on a stop)."""
    device: str = 'auto'
    """'auto' (cuda if available), 'cpu' or 'cuda'."""
    threads: int = 0
    """torch CPU threads while training it (0 = torch's default)."""
    init_from: str = ''
    """Start the warm start from the weights of this world-model checkpoint (model.pt of the same
    preset and model) instead of a random init ('' = random, as Algorithm 1)."""
    plan_warp: str = 'preset'
    """'on' / 'off' / 'preset': the plan-warp guide channels (train_world_model --plan-warp)."""
    trajectory: str = 'driven'
    """What a clip is conditioned on: 'driven' (the recorded path) or 'plan' (train_world_model --trajectory)."""
    traj_dropout: float = -1.0
    """Probability of a clip without its trajectory (classifier-free guidance); < 0 = the preset's."""
    pad_end: bool = False
    """Also train on the clips that run past a terminated episode's end, as an absorbing end
    (train_world_model --pad-end): the crashes sooner than H steps ahead reach the termination head."""

    def check(self) -> None:
        from i2d_world_model import config as C
        from i2d_world_model.dataset import TRAJECTORY_SOURCES
        from i2d_world_model.train_world_model import MODELS

        if self.preset not in C.PRESETS:
            raise ValueError(f'world_model.preset must be one of {sorted(C.PRESETS)}, got {self.preset!r}')
        if self.model not in MODELS:
            raise ValueError(f'world_model.model must be one of {sorted(MODELS)}, got {self.model!r}')
        if self.plan_warp not in ('preset', 'on', 'off'):
            raise ValueError(f'world_model.plan_warp must be preset, on or off, got {self.plan_warp!r}')
        if self.trajectory not in TRAJECTORY_SOURCES:
            raise ValueError(f'world_model.trajectory must be one of {TRAJECTORY_SOURCES}, got {self.trajectory!r}')
        if self.batch_size < 1 or self.log_every < 1 or self.eval_every < 1 or self.ckpt_every < 1:
            raise ValueError('world_model.batch_size, log_every, eval_every and ckpt_every must be >= 1')

    def frame_config(self):
        """The WorldModelConfig of the preset (frame size, P, H)."""
        from i2d_world_model import config as C

        return C.PRESETS[self.preset]()


@dataclass
class ImaginationConfig:
    """Stage 3: the imagined episodes the DPA trains in (i2d_world_model.imagination_policy_env)."""

    episode_length: int = 16
    """T: imagined policy steps after which an episode is truncated (imagined frames drift from real
    ones as an episode goes on; DIAMOND trains on 15-step imagined rollouts)."""
    termination_threshold: float = 0.5
    """An imagined step ends its episode where the probability that the episode terminates there is
    >= this. The termination head is trained with a class-balancing BCE weight w
    (loss.termination_pos_weight, stored in the world model's config), so its sigmoid is the
    probability under balanced classes; it is converted (odds / w) before this threshold applies
    (make_imagination_env)."""
    sampler_steps: int = 0
    """Denoising steps per imagined step (0 = the world model's own setting)."""
    termination: str = 'threshold'
    """'threshold' (termination_threshold above), 'sample' (an imagined step ends its episode with
    the head's calibrated probability) or 'sample_head' (with the head's output as trained:
    pessimistic, w times the calibrated odds): ImaginationEnvConfig.termination."""

    def check(self) -> None:
        if self.episode_length < 1 or not 0.0 < self.termination_threshold <= 1.0 or self.sampler_steps < 0:
            raise ValueError('imagination.episode_length must be >= 1, termination_threshold in (0, 1], '
                             'sampler_steps >= 0')
        from i2d_world_model.imagination_policy_env import TERMINATION_MODES

        if self.termination not in TERMINATION_MODES:
            raise ValueError(f'imagination.termination must be one of {TERMINATION_MODES}, got {self.termination!r}')


@dataclass
class EvalStageConfig:
    """Stage 4: the yardstick (i2d_policy.evaluate) on evaluation starts, for the curve."""

    every: int = 1
    """Evaluate after every this many iterations (and after the last); 0 = never."""
    scenarios: tuple[str, ...] = ('day_straight', 'test_traffic')
    """Evaluation scenarios."""
    seeds: tuple[int, ...] = (1,)
    """Evaluation seeds (each fixes a cell's starts; odd episode seeds, never trained on)."""
    episodes: int = 8
    """Episodes per (scenario, seed) cell."""
    envs: int = 4
    """Parallel simulator sub-envs per cell."""
    eta: float = 1.0
    """DDIM eta of the evaluated DPA (1 = the policy PPO trains; docs/dpa_training.md: for a DPA
    trained from scratch the eta 0 chain is untrained)."""

    def check(self) -> None:
        from i2d_sim_bridge.scenarios import get_scenario

        self.scenarios, self.seeds = tuple(self.scenarios), tuple(int(s) for s in self.seeds)
        if self.every < 0 or self.episodes < 1 or self.envs < 1 or not self.seeds or not self.scenarios:
            raise ValueError('evaluate.every must be >= 0, episodes and envs >= 1, seeds and scenarios non-empty')
        for name in self.scenarios:
            get_scenario(name)
        if not 0.0 <= self.eta <= 1.0:
            raise ValueError(f'evaluate.eta must be in [0, 1], got {self.eta}')


@dataclass
class RunConfig:
    """The run folder, seed and bookkeeping."""

    out_dir: str = 'runs/i2d'
    """Run folder (config.json, state.json, bags/, world_model/, dpa/, policies/, curve.csv, ...)."""
    seed: int = 0
    """Seeds the DPA's initialisation and training (dpa.run.seed), the world model's, the collection's
    episode starts and the DPA's sampling noise while collecting."""
    keep_every: int = 10
    """Keep the snapshots policies/dpa_iNNNN.pt and world_models/wm_iNNNN.pt of every this many
    iterations (and iteration 0 and the latest); 1 = all."""
    quiet: bool = False
    """No progress lines on stdout (progress.log is still written)."""
    tensorboard: bool = True
    """TensorBoard events: tb/ (every stage's record against the online steps) and the trainers' own in
    world_model/tb and dpa/tb (false = none of them; dpa.run.tensorboard false turns off the DPA's alone)."""


@dataclass
class I2DConfig:
    """Everything a train_i2d run needs (saved as config.json in the run folder)."""

    budget: BudgetConfig = field(default_factory=BudgetConfig)
    """Algorithm 1's budgets."""
    collect: CollectConfig = field(default_factory=CollectConfig)
    """Stage 1: online collection through the ROS graph."""
    world_model: WorldModelStageConfig = field(default_factory=WorldModelStageConfig)
    """Stage 2: DiffDreamer training."""
    dpa: TrainConfig = field(default_factory=lambda: _dpa_for_imagination(64, 3, CollectConfig.scenarios))
    """Stage 3: the DPA and its PPO (train_dpa's TrainConfig). train_i2d sets dpa.run.iterations,
    out_dir, resume and seed itself (leave them at 0, '', '' and 0); dpa.env follows the actor's frame
    size, collect.scenarios and collect.ticks_per_policy_step (the DPA trains in imagination, never
    in SimPolicyEnv)."""
    imagination: ImaginationConfig = field(default_factory=ImaginationConfig)
    """Stage 3: the imagined episodes."""
    evaluate: EvalStageConfig = field(default_factory=EvalStageConfig)
    """Stage 4: the evaluation for the curve."""
    run: RunConfig = field(default_factory=RunConfig)
    """Run folder, seed, snapshots."""

    def check(self) -> None:
        """Raise ValueError where the parts do not fit together."""
        for part in (self.budget, self.collect, self.world_model, self.imagination, self.evaluate):
            part.check()
        if self.run.keep_every < 1:
            raise ValueError('run.keep_every must be >= 1')
        d = self.dpa
        # dpa.env is never driven (the DPA trains in imagination): it only has to agree with the actor
        sim = d.env.sim
        d.env = dataclasses.replace(d.env, scenarios=self.collect.scenarios, sim=dataclasses.replace(
            sim, ticks_per_policy_step=self.collect.ticks_per_policy_step, camera=dataclasses.replace(
                sim.camera, height=int(d.actor.encoder.image_size[0]), width=int(d.actor.encoder.image_size[1]))))
        if (d.run.iterations, d.run.out_dir, d.run.resume, d.run.seed) != (0, '', '', 0):
            raise ValueError('dpa.run.iterations, out_dir, resume and seed are set by train_i2d (budget.policy, '
                             "the run folder, run.seed): leave them at 0, '', '' and 0")
        if d.run.eval_episodes:
            raise ValueError('dpa.run.eval_episodes must be 0: the DPA is evaluated by stage 4 (evaluate.*)')
        if d.ppo.aux_label_coef > 0:
            raise ValueError('dpa.ppo.aux_label_coef must be 0: its driving-state labels come from the simulator, '
                             'which imagination does not have')
        if d.encoder.calibrate_bn or d.encoder.pretrain:
            raise ValueError('dpa.encoder.calibrate_bn and dpa.encoder.pretrain drive the simulator outside the '
                             'online budget: in Algorithm 1 the encoder trains end to end in imagination '
                             "(dpa.actor.encoder.backbone_type 'conv', dpa.encoder.freeze 'none')")
        wm = self.world_model.frame_config()
        wm_size = (wm.image_height, wm.image_width)
        dpa_size = tuple(d.actor.encoder.image_size)
        if dpa_size != wm_size:
            raise ValueError(f"the world model's frames are {wm_size[0]}x{wm_size[1]} (world_model.preset "
                             f"{self.world_model.preset!r}), the DPA's {dpa_size[0]}x{dpa_size[1]} "
                             '(dpa.actor.encoder.image_size): they must be equal (imagination does not resize)')
        if d.actor.encoder.context_length > wm.past_frames:
            raise ValueError(f'the DPA looks at P = {d.actor.encoder.context_length} past frames, the world model '
                             f'keeps P = {wm.past_frames}')
        if d.actor.action_space.horizon != wm.horizon:
            raise ValueError(f'the DPA plans H = {d.actor.action_space.horizon} steps, the world model imagines '
                             f'H = {wm.horizon}')
        d.check()
        if self.world_model.init_from:
            check_world_model_file(Path(self.world_model.init_from), self, 'world_model.init_from')

    def to_dict(self) -> dict[str, Any]:
        from i2d_policy.dpa import config_to_dict

        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> 'I2DConfig':
        from i2d_policy.dpa import config_from_dict

        return config_from_dict(cls, d)


def _dpa_for_imagination(size: int, context_length: int, scenarios: tuple[str, ...]):
    """train_dpa's e2e recipe (the small conv backbone trained end to end by PPO, whole-env-step
    minibatches, the critic's pull on the shared encoder cut to value_coef 0.005, clip 0.2; measured
    in docs/dpa_training.md) at the world model's frame size, without its auxiliary driving-state
    loss (its labels come from the simulator; imagination has none); the fields train_i2d sets left unset."""
    from i2d_policy.policy_env import SimEnvConfig

    cfg = TrainConfig.e2e()
    cfg.actor = dataclasses.replace(cfg.actor, encoder=dataclasses.replace(
        cfg.actor.encoder, image_size=(size, size), context_length=context_length))
    cfg.env = SimEnvConfig.with_camera(size, size, scenarios=scenarios)
    cfg.ppo = dataclasses.replace(cfg.ppo, value_coef=0.005, aux_label_coef=0.0)
    cfg.run = dataclasses.replace(cfg.run, iterations=0, out_dir='', resume='', seed=0, eval_episodes=0,
                                  actor_every_steps=0, rollout_steps=16, n_envs=8, checkpoint_every=1, plot_every=1)
    return cfg


def paper() -> I2DConfig:
    """Algorithm 1's budgets (N_total_online 10^6, N_rollout_online 5000, N_world_ws 10 000,
    N_world 2, N_policy 5, the policy from n >= N_world_ws), P = 5, H = 9, K = 50 and the paper's
    transformer (d_model 512, 4 layers, 4 heads, d_FF 2048); the large world-model preset at the
    DPA's 64 x 64 and the paper's effective world-model batch of 16. Not the paper's: the conv
    backbone in place of a pretrained EfficientNet (nothing can be downloaded; trained end to end)."""
    from i2d_policy.ddim import DiffusionConfig
    from i2d_policy.unet1d import UNet1DConfig

    scenarios = ('day_straight', 'test_traffic')
    dpa = _dpa_for_imagination(64, 5, scenarios)
    dpa.actor = dataclasses.replace(
        dpa.actor, encoder=dataclasses.replace(dpa.actor.encoder, d_model=512, n_layers=4, n_heads=4, d_ff=2048,
                                               mlp_hidden=(256, 128, 64)),
        unet=UNet1DConfig(), diffusion=DiffusionConfig(), value_hidden=(256, 256))
    return I2DConfig(
        budget=BudgetConfig(total_online=1_000_000, rollout_online=5000, world_ws=10_000, world=2, policy=5,
                            policy_after_online=10_000),
        collect=CollectConfig(scenarios=scenarios),
        world_model=WorldModelStageConfig(preset='large', batch_size=16, eval_every=500, ckpt_every=200),
        dpa=dpa, imagination=ImaginationConfig(episode_length=16),
        evaluate=EvalStageConfig(every=10, scenarios=scenarios, seeds=(1, 3, 5), episodes=8, envs=8),
        run=RunConfig(out_dir='runs/i2d-paper', keep_every=20))


def cpu() -> I2DConfig:
    """A run this project's 2-core CPU finishes in about 1 hour (docs/algorithm1.md): 4 iterations
    of 1000 online steps over the ten paper scenarios, the latent world model (preset `latent`,
    latent_world_model.py: imagination ~5x the simulator's policy steps/s, where the pixel
    DiffDreamer is 10x slower than the simulator) warm-started from the shipped
    ``latent_paper10.pt`` (the ten scenarios' looks; trained on 8 519 distinct recorded online
    steps: count them as online experience when comparing, models/README.md), 400 world-model
    steps on the first data and 300 per iteration after, with the clips that run past a crash as
    absorbing ends (world_model.pad_end: the crashes sooner than H steps ahead, most of a learning
    DPA's, reach the termination head), trained on the plans (world_model.trajectory 'plan', what
    imagination conditions it on); 128 PPO iterations of 8 x 16 imagined steps (16 384) per
    iteration in imagined episodes of up to 64 steps (16 made the DPA crash more, docs/results.md
    section 6), ended with the termination head's output as trained (imagination.termination
    'sample_head'); the DPA of train_dpa's e2e preset (P = 3, K = 10); the yardstick's evaluation
    (ten paper scenarios, seed 1, 4 episodes) after every iteration."""
    from i2d_sim_bridge.scenarios import PAPER_SCENARIOS
    from i2d_world_model.checkpoint import shipped_model_file

    scenarios = tuple(PAPER_SCENARIOS)
    dpa = _dpa_for_imagination(64, 3, scenarios)
    dpa.run = dataclasses.replace(dpa.run, threads=2)
    return I2DConfig(
        budget=BudgetConfig(total_online=4000, rollout_online=1000, world_ws=400, world=300, policy=128,
                            policy_after_online=0),
        collect=CollectConfig(scenarios=scenarios),
        world_model=WorldModelStageConfig(preset='latent', model='latent', batch_size=16, warmup_steps=20, threads=2,
                                          eval_every=100, ckpt_every=25, trajectory='plan', pad_end=True,
                                          init_from=str(shipped_model_file('models/latent_paper10.pt'))),
        dpa=dpa, imagination=ImaginationConfig(episode_length=64, termination='sample_head'),
        evaluate=EvalStageConfig(every=1, scenarios=scenarios, seeds=(1,), episodes=4, envs=4),
        run=RunConfig(out_dir='runs/i2d-cpu', keep_every=1))


def tiny() -> I2DConfig:
    """Seconds per stage, for the tests: 16 x 16 frames (the tiny world model), a 25 k-parameter DPA
    (P = 1, K = 3), test_straight, 30 online steps, 3 + 1 world-model steps, 2 PPO iterations of
    2 x 2 imagined steps; no evaluation."""
    from i2d_policy.conv_backbone import ConvBackboneConfig
    from i2d_policy.ddim import DiffusionConfig
    from i2d_policy.dpa import DPAConfig
    from i2d_policy.ppo import PPOConfig
    from i2d_policy.state_encoder import StateEncoderConfig
    from i2d_policy.unet1d import UNet1DConfig

    scenarios = ('test_straight',)
    dpa = _dpa_for_imagination(16, 1, scenarios)
    dpa.actor = DPAConfig(
        encoder=StateEncoderConfig(image_size=(16, 16), context_length=1, d_model=16, n_layers=1, n_heads=2,
                                   d_ff=32, state_dim=32, mlp_hidden=(16,), dropout=0.0, backbone_type='conv',
                                   conv=ConvBackboneConfig(channels=(8, 16, 16), features=32)),
        unet=UNet1DConfig(dim=8, dim_mults=(1, 2), blocks_per_level=1, mid_blocks=1, step_embed_dim=8),
        diffusion=DiffusionConfig(n_steps=3, n_train_timesteps=100), value_hidden=(16,))
    dpa.ppo = PPOConfig(lr_policy=1e-3, lr_value=1e-3, n_epochs=1, minibatch_size=4, minibatch_by='env_step',
                        clip_ratio=0.1, gamma=0.9, advantage='gae', gae_lambda=0.8, value_target='return',
                        value_coef=0.005)
    dpa.run = dataclasses.replace(dpa.run, rollout_steps=2, n_envs=2, threads=1)
    return I2DConfig(
        budget=BudgetConfig(total_online=30, rollout_online=30, world_ws=3, world=1, policy=2, policy_after_online=0),
        collect=CollectConfig(scenarios=scenarios, connect_timeout=180.0),
        world_model=WorldModelStageConfig(preset='tiny', batch_size=2, warmup_steps=1, log_every=1, eval_every=100,
                                          ckpt_every=100, val_episodes=0, threads=1),
        dpa=dpa, imagination=ImaginationConfig(episode_length=4),
        evaluate=EvalStageConfig(every=0, scenarios=scenarios, seeds=(1,), episodes=1, envs=1),
        run=RunConfig(out_dir='runs/i2d-tiny', keep_every=1))


PRESETS: dict[str, Callable[[], I2DConfig]] = {'paper': paper, 'cpu': cpu, 'tiny': tiny}


# ----------------------------------------------------------------------------- command line
@functools.lru_cache(maxsize=None)
def _module_field_docs(module: str) -> dict[str, dict[str, str]]:
    """{class: {field: the docstring under it}} of every class of a module, its source parsed once."""
    try:
        tree = ast.parse(inspect.getsource(sys.modules[module]))
    except (KeyError, OSError, TypeError, SyntaxError):
        return {}
    out: dict[str, dict[str, str]] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef):
            docs = out.setdefault(node.name, {})
            for a, b in zip(node.body, node.body[1:]):
                if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr) \
                        and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str):
                    docs[a.target.id] = ' '.join(b.value.value.split())
    return out


def _leaf_fields(cls: type, prefix: str = '') -> list[tuple[str, Any, str]]:
    """(dotted name, type, help) of every non-dataclass field of a dataclass tree (the same flags as
    train_dpa's for its TrainConfig part; the help read from each class's module)."""
    return _dpa_leaf_fields(cls, prefix, lambda c: _module_field_docs(c.__module__).get(c.__name__, {}))


def _deep_update(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            _deep_update(base[key], value)
        else:
            base[key] = value
    return base


def _set_dotted(d: dict[str, Any], dotted: str, value: Any) -> None:
    *path, last = dotted.split('.')
    for key in path:
        d = d.setdefault(key, {})
    d[last] = list(value) if isinstance(value, (list, tuple)) else value


def build_parser() -> argparse.ArgumentParser:
    """Every leaf of I2DConfig as a --dotted.flag with its docstring as help (as train_dpa's flags)."""
    parser = argparse.ArgumentParser(prog='train_i2d', description=__doc__.split('\n\n')[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--preset', choices=sorted(PRESETS), default=None,
                        help="base configuration (default 'cpu'; with --resume: the run's config.json)")
    parser.add_argument('--config', default=None, help='JSON file of (part of) an I2DConfig, applied over the preset')
    parser.add_argument('--resume', action='store_true',
                        help="continue the run in --run.out_dir (its config.json, updated by the flags)")
    parser.add_argument('--print-config', action='store_true', help='print the resolved config as JSON and exit')
    for name, kind, doc in _leaf_fields(I2DConfig):
        if typing.get_origin(kind) is tuple:
            elem = typing.get_args(kind)[0] if typing.get_args(kind) else str
            parser.add_argument(f'--{name}', nargs='+', type=_scalar_parser(elem), default=argparse.SUPPRESS,
                                metavar='V', help=doc)
        elif not (dataclasses.is_dataclass(kind) or kind is typing.Any):
            parser.add_argument(f'--{name}', type=_scalar_parser(kind), default=argparse.SUPPRESS, metavar='V',
                                help=doc)
    return parser


def resolve_config(argv: list[str] | None = None) -> tuple[I2DConfig, bool, bool]:
    """Parse the command line -> (config, resume, print_only); SystemExit (usage error) on bad settings."""
    parser = build_parser()
    ns = vars(parser.parse_args(argv))
    preset, config_file = ns.pop('preset'), ns.pop('config')
    resume, print_only = ns.pop('resume'), ns.pop('print_config')
    stored: dict[str, Any] | None = None
    if resume:
        if preset is not None:
            parser.error("--preset and --resume: a resumed run keeps its own config.json (flags may change "
                         "what RESUME_MAY_CHANGE lists)")
        out_dir = Path(ns.get('run.out_dir', RunConfig.out_dir))
        try:
            stored = json.loads((out_dir / CONFIG_NAME).read_text())
        except FileNotFoundError:
            parser.error(f'--resume: {out_dir} holds no run ({CONFIG_NAME} is missing)')
        except (OSError, json.JSONDecodeError) as exc:
            parser.error(f'--resume: {out_dir / CONFIG_NAME} is not readable JSON: {exc}')
        base = json.loads(json.dumps(stored))
    else:
        base = PRESETS[preset or 'cpu']().to_dict()
    if config_file:
        with open(config_file) as f:
            _deep_update(base, json.load(f))
    for dotted, value in ns.items():
        _set_dotted(base, dotted, value)
    try:
        cfg = I2DConfig.from_dict(base)
        cfg.check()
    except (TypeError, ValueError, KeyError, TrainI2DError) as exc:
        parser.error(str(exc))
    if stored is not None:
        try:
            old = I2DConfig.from_dict(stored).to_dict()
        except (TypeError, ValueError, KeyError) as exc:
            parser.error(f'--resume: {CONFIG_NAME} does not fit this code: {exc}')
        diffs = [d for d in config_changes(old, cfg.to_dict()) if not d.startswith(RESUME_MAY_CHANGE)]
        if diffs:
            parser.error("--resume: a resumed run keeps its settings; these differ from the run's config.json: "
                         + '; '.join(diffs))
    return cfg, resume, print_only


def config_changes(stored: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """'dotted.key: run X, now Y' for every leaf that differs between two config dicts."""
    def flat(d: Any, prefix: str = '') -> dict[str, Any]:
        if isinstance(d, dict):
            return {k: v for key, val in d.items() for k, v in flat(val, f'{prefix}{key}.').items()}
        return {prefix[:-1]: tuple(d) if isinstance(d, list) else d}

    a, b = flat(stored), flat(current)
    return [f'{k}: run {a.get(k, "<absent>")!r}, now {b.get(k, "<absent>")!r}'
            for k in sorted(set(a) | set(b)) if a.get(k, '<absent>') != b.get(k, '<absent>')]


# ----------------------------------------------------------------------------- small helpers
def _fmt_time(seconds: float | None) -> str:
    if seconds is None or not math.isfinite(seconds):
        return '?'
    s = max(0, int(round(seconds)))
    return f'{s // 3600}h{s // 60 % 60:02d}m' if s >= 3600 else f'{s // 60}m{s % 60:02d}s'


def _write_json(path: Path, data: Any) -> None:
    text = json.dumps(data, indent=1) + '\n'
    atomic_write(path, lambda f: f.write(text.encode()))


def check_world_model_file(path: Path, cfg: I2DConfig, what: str) -> None:
    """A world-model checkpoint must read and have the DPA's frame size: TrainI2DError otherwise."""
    from i2d_world_model import checkpoint as ckpt

    try:
        payload = ckpt.read_checkpoint(path, cfg.world_model.model)
    except (FileNotFoundError, ckpt.CheckpointError) as exc:
        raise TrainI2DError(f'{what}: {exc}') from exc
    wm = payload['config']
    have, want = (wm.image_height, wm.image_width), tuple(cfg.dpa.actor.encoder.image_size)
    if have != want:
        raise TrainI2DError(f'{what}: {path} imagines {have[0]}x{have[1]} frames, the DPA takes {want[0]}x{want[1]} '
                            '(dpa.actor.encoder.image_size): train the DPA at the world model\'s frame size')
    if wm.past_frames < cfg.dpa.actor.encoder.context_length or wm.horizon != cfg.dpa.actor.action_space.horizon:
        raise TrainI2DError(f'{what}: {path} has P = {wm.past_frames}, H = {wm.horizon}; the DPA needs '
                            f'P >= {cfg.dpa.actor.encoder.context_length}, H = {cfg.dpa.actor.action_space.horizon}')


# ----------------------------------------------------------------------------- the run folder
class Run:
    """The run folder and its state file: what is finished, what comes next."""

    def __init__(self, cfg: I2DConfig, resume: bool, log: Callable[[str], None] | None = None) -> None:
        self.cfg = cfg
        self.dir = Path(cfg.run.out_dir)
        self.bags = self.dir / 'bags'
        self.world_model_dir = self.dir / 'world_model'
        self.dpa_dir = self.dir / 'dpa'
        self.logs = self.dir / 'logs'
        self.state_path = self.dir / STATE_NAME
        self._print = log or (lambda line: print(line, flush=True))
        self.tb = None
        """train_i2d's TensorBoard writer on tb/ (None: no events), opened by :func:`train_i2d`."""
        if resume:
            if not self.state_path.exists():
                raise TrainI2DError(f'--resume: {self.dir} has no {STATE_NAME}: nothing to continue')
            self.state = self._read_state()
            self._check_buffer()
        else:
            if self.state_path.exists():
                st = self._read_state()
                raise TrainI2DError(f'{self.dir} holds a run (iteration {st["iteration"]}, {st["online_steps"]} online '
                                    'steps): continue it with --resume, or choose another --run.out_dir')
            self.dir.mkdir(parents=True, exist_ok=True)
            self.state = {'format': STATE_FORMAT, 'version': STATE_VERSION, 'iteration': 1, 'online_steps': 0,
                          'policy': '', 'stages': {}, 'partial': {}, 'history': [], 'started': time.time()}
        for d in (self.bags, self.logs):
            d.mkdir(parents=True, exist_ok=True)
        for d in (self.dir, self.dir / 'policies', self.dir / 'world_models'):
            remove_stale_temps(d)   # what writes a SIGKILL cut short left (the trainers clean their own folders)
        _write_json(self.dir / CONFIG_NAME, cfg.to_dict())
        self.t0 = time.monotonic()

    # ---- state file
    def _read_state(self) -> dict[str, Any]:
        try:
            state = json.loads(self.state_path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise TrainI2DError(f'{self.state_path} is corrupt ({type(exc).__name__}: {exc}); it is written '
                                'atomically, so something else changed it: restore it or start a new '
                                '--run.out_dir') from exc
        need = {'iteration': int, 'online_steps': int, 'policy': str, 'stages': dict, 'partial': dict, 'history': list}
        bad = [k for k, kind in need.items() if not isinstance(state.get(k) if isinstance(state, dict) else None, kind)]
        if not isinstance(state, dict) or state.get('format') != STATE_FORMAT or bad:
            raise TrainI2DError(f'{self.state_path} is not a train_i2d state file (format {STATE_FORMAT!r}, keys '
                                f'{sorted(need)}; bad or missing: {bad}): restore it or start a new --run.out_dir')
        if state.get('version') != STATE_VERSION:
            raise TrainI2DError(f'{self.state_path} has state version {state.get("version")!r}, this code reads '
                                f'{STATE_VERSION}')
        unknown = set(state['stages']) - set(STAGES)
        if unknown:
            raise TrainI2DError(f'{self.state_path} names unknown stages {sorted(unknown)}')
        return state

    def save(self) -> None:
        _write_json(self.state_path, self.state)

    def _check_buffer(self) -> None:
        """Every bag a finished collection recorded must still be there (the world model trains on all)."""
        records = [h.get('collect') for h in self.state['history']] + [self.state['stages'].get('collect')]
        records += [self.state['partial'].get('collect')]
        for rec in records:
            for call in (rec or {}).get('calls', []):
                bag = self.dir / call['bag']
                if not (bag / 'metadata.yaml').is_file():
                    raise TrainI2DError(f'bag {bag} (recorded in a finished collection) is missing or incomplete: the '
                                        'world model trains on every bag so far; restore it or start a new run')
        policy = self.state['policy']
        if policy and not (self.dir / policy).is_file():
            raise TrainI2DError(f'the current DPA {self.dir / policy} is missing: restore it or start a new run')

    # ---- bookkeeping
    @property
    def iteration(self) -> int:
        return int(self.state['iteration'])

    @property
    def iteration_open(self) -> bool:
        """Some stage of the current iteration finished or started: the iteration must be completed."""
        return bool(self.state['stages'] or self.state['partial'])

    def done(self, stage: str) -> bool:
        return stage in self.state['stages']

    def record(self, stage: str, result: dict[str, Any]) -> None:
        self.state['stages'][stage] = result
        self.state['partial'].pop(stage, None)
        if stage == 'collect':
            self.state['online_steps'] += int(result['online_steps'])
        self.save()

    def close_iteration(self) -> None:
        """All stages done: into the history, on to the next iteration."""
        entry = {'iteration': self.iteration, **self.state['stages']}
        self.state['history'].append(entry)
        self.state['iteration'] += 1
        self.state['stages'], self.state['partial'] = {}, {}
        self.save()
        write_curve(self)

    def last(self, stage: str, key: str, default: Any = 0) -> Any:
        """``key`` of the most recent finished ``stage`` record (this iteration's first), or ``default``."""
        for rec in [self.state['stages'].get(stage)] + [h.get(stage) for h in reversed(self.state['history'])]:
            if rec and key in rec:
                return rec[key]
        return default

    def path(self, rel: str) -> Path:
        return self.dir / rel

    def rel(self, path: Path) -> str:
        return str(Path(path).relative_to(self.dir))

    def iteration_name(self, it: int) -> str:
        return f'i{it:04d}'

    def stage_log(self, it: int, stage: str) -> Path:
        return self.logs / f'{self.iteration_name(it)}_{stage}.log'

    def say(self, line: str) -> None:
        with open(self.dir / PROGRESS_NAME, 'a') as f:
            f.write(line + '\n')
        if not self.cfg.run.quiet:
            self._print(line)

    def note(self, line: str) -> None:
        """A line on stdout only (not in progress.log, which keeps one line per finished stage)."""
        if not self.cfg.run.quiet:
            self._print(line)

    # ---- ETA from the stages' durations so far
    def iterations_planned(self) -> int:
        """Iterations the budget takes: those done, the current one, and as many more as the online
        steps left after its collection need (an estimate: collections overshoot by part of an episode)."""
        b = self.cfg.budget
        online = self.state['online_steps']
        current = self.iteration_open or online < b.total_online
        after = online if self.done('collect') else online + min(b.rollout_online, max(0, b.total_online - online))
        return self.iteration - 1 + int(current) + math.ceil(max(0, b.total_online - after) / b.rollout_online)

    def eta(self) -> float | None:
        """Seconds until the budget is spent, from the mean duration of each stage so far (the world
        model's from its seconds per step); None while a stage still to come has never run."""
        recs = {s: [h[s] for h in self.state['history'] if s in h] for s in STAGES}
        for s, r in self.state['stages'].items():
            recs[s].append(r)
        after = self.iterations_planned() - self.iteration   # iterations after the current one
        b, total = self.cfg.budget, 0.0
        for s in STAGES:
            n = after + (0 if self.done(s) else 1)
            if n <= 0:
                continue
            if s == 'world_model':
                first = not self.state['history'] and not self.done(s)
                steps = (b.world_ws + b.world * (n - 1)) if first else b.world * n
                timed = [r for r in recs[s] if r.get('trained_steps')]
                if steps and not timed:
                    return None
                if steps:
                    total += steps * sum(r['seconds'] for r in timed) / sum(r['trained_steps'] for r in timed)
                continue
            timed = [r for r in recs[s] if not r.get('skipped')] if s == 'policy' else recs[s]
            if not timed:
                return None
            total += n * sum(r['seconds'] for r in timed) / len(timed)
        return total


def _prune(folder: Path, prefix: str, keep_every: int, latest: int) -> None:
    """Delete folder/<prefix>NNNN.pt snapshots but iteration 0, multiples of keep_every and ``latest``."""
    for p in folder.glob(f'{prefix}*.pt'):
        try:
            it = int(p.stem[len(prefix):])
        except ValueError:
            continue
        if it != 0 and it != latest and it % keep_every:
            p.unlink(missing_ok=True)


# ----------------------------------------------------------------------------- stage (0): initialisation
def initial_policy(run: Run) -> None:
    """Algorithm 1's "Initialize: randomly initialized policy pi_theta": the DPA PPO will start from
    (train_dpa builds it the same way: torch.manual_seed(seed), then DiffusionPolicyActor), saved as
    policies/dpa_i0000.pt for the first collection. The world model starts with the warm start."""
    if run.state['policy']:
        return
    import torch
    from i2d_policy.dpa import DiffusionPolicyActor

    torch.manual_seed(run.cfg.run.seed)
    actor = DiffusionPolicyActor(run.cfg.dpa.actor)
    path = actor.save(run.path('policies/dpa_i0000.pt'), extra={'train_i2d_iteration': 0})
    run.state['policy'] = run.rel(path)
    run.save()


# ----------------------------------------------------------------------------- stage (1): collection
def drive_command(run: Run, it: int, scenario: str, bag: Path, run_dir: Path, quota: int,
                  seeds: list[int]) -> list[str]:
    """The ``drive`` command of one collection call: the current DPA exploring (eta), recorded."""
    from i2d_common.dds import free_domain_id

    c = run.cfg.collect
    return [sys.executable, '-m', 'i2d_bringup.drive', '--scenario', scenario, '--planner', 'dpa',
            '--checkpoint', str(run.path(run.state['policy'])), '--eta', str(c.eta),
            '--episode-seeds', *map(str, seeds), '--max-policy-steps', str(quota),
            '--seed', str(run.cfg.run.seed * 100_003 + it),   # the DPA node's sampling noise
            '--ticks-per-policy-step', str(c.ticks_per_policy_step), '--record', str(bag), '--run-dir', str(run_dir),
            '--domain-id', str(free_domain_id()), '--episode-timeout', str(c.episode_timeout),
            '--connect-timeout', str(c.connect_timeout), '--quiet', '--no-plot']


DRIVE_PID_NAME = 'drive.pid'
"""In a collection call's folder while its drive runs: {'pid', 'start'} (its /proc start time)."""


def _process_start(pid: int) -> str | None:
    """The start time of a running process (/proc/<pid>/stat, clock ticks since boot); None if it is
    not running (or a zombie)."""
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    except (OSError, IndexError):
        return None
    return None if fields[0] in ('Z', 'X') else fields[19]


def _stop_leftover_drive(pid_file: Path, grace: float = 60.0) -> int | None:
    """Stop the drive an earlier session of this run started and left running (train_i2d was killed
    with SIGKILL, drive and its nodes were not): one SIGINT to its process group (drive stops its
    nodes and closes its bag, as on a stop request), after ``grace`` s SIGKILL to it and to the
    sessions of its nodes. The pid file's start time guards against a pid reused since.
    -> the pid stopped, or None when no such drive runs."""
    try:
        rec = json.loads(pid_file.read_text())
        pid, start = int(rec['pid']), str(rec['start'])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if _process_start(pid) != start:
        return None
    nodes = [int(p.parent.name) for p in Path('/proc').glob('[0-9]*/stat')   # its children: the nodes
             if _parent_pid(p) == pid]
    with contextlib.suppress(ProcessLookupError):
        os.killpg(pid, signal.SIGINT)
    deadline = time.monotonic() + grace
    while _process_start(pid) == start and time.monotonic() < deadline:
        time.sleep(0.1)
    if _process_start(pid) == start:
        for group in [pid, *nodes]:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(group, signal.SIGKILL)
        while _process_start(pid) == start and time.monotonic() < deadline + 10:
            time.sleep(0.1)
    return pid


def _parent_pid(stat: Path) -> int | None:
    try:
        return int(stat.read_text().rsplit(')', 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return None


def _run_drive(cmd: list[str], log_path: Path, stop_request: Any, pid_file: Path | None = None) -> int:
    """Run drive in its own session (a terminal's Ctrl-C reaches train_i2d only); a stop request
    is passed on as one SIGINT (drive then stops its nodes and closes the bag). ``pid_file``: where
    its pid is kept while it runs (a resumed run stops a drive left running: _stop_leftover_drive).
    -> exit code."""
    from i2d_common.dds import ros_environment

    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, 'w') as log:
        proc = subprocess.Popen(cmd, env=ros_environment(), stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
        if pid_file is not None:
            _write_json(pid_file, {'pid': proc.pid, 'start': _process_start(proc.pid)})
        try:
            interrupted = False
            while proc.poll() is None:
                if not interrupted and stop_request is not None and stop_request.requested:
                    proc.send_signal(signal.SIGINT)
                    interrupted = True
                time.sleep(0.2)
            return proc.returncode
        finally:
            if proc.poll() is None:   # an exception here (or a second signal): never leave a stack running
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            if pid_file is not None:
                pid_file.unlink(missing_ok=True)


def collect_experience(run: Run, it: int, stop_request: Any) -> dict[str, Any]:
    """Algorithm 1 (1): N_rollout_online policy steps of the current DPA through the ROS graph,
    recorded into the buffer B; -> the stage record (``online_steps`` = the policy steps driven).

    One ``drive`` call per scenario (the order rotates with the iteration), each with the quota left
    divided by the scenarios left, stopping after the episode that reaches it (``--max-policy-steps``).
    Episode starts come from the training split (even seeds, ``policy_env.episode_schedule``).
    Finished calls are recorded at once; a call that did not finish is redone from scratch."""
    from i2d_policy.policy_env import episode_schedule

    from .drive import policy_steps

    cfg = run.cfg
    quota = min(cfg.budget.rollout_online, cfg.budget.total_online - run.state['online_steps'])
    progress = run.state['partial'].setdefault('collect', {'calls': []})
    calls: list[dict[str, Any]] = progress['calls']
    scenarios = list(cfg.collect.scenarios)
    shift = (it - 1) % len(scenarios)
    order = scenarios[shift:] + scenarios[:shift]
    t0 = time.monotonic()
    for scenario in order:   # what a call that did not finish left (a killed run): gone before anything is driven
        if not any(c['scenario'] == scenario for c in calls):
            name = f'{run.iteration_name(it)}_{scenario}'
            bag, call_dir = run.bags / name, run.dir / 'collect' / name
            pid = _stop_leftover_drive(call_dir / DRIVE_PID_NAME)
            if pid is not None:
                run.note(f'[train_i2d] stopped drive (pid {pid}) that an earlier session left running ({scenario})')
            for stale in (bag, Path(f'{bag}.partial'), call_dir):   # its bag, half-recorded bag, logs: redone
                shutil.rmtree(stale, ignore_errors=True)
    for j, scenario in enumerate(order):
        if any(c['scenario'] == scenario for c in calls):
            continue
        left = quota - sum(c['online_steps'] for c in calls)
        share = math.ceil(left / (len(order) - j))
        if share <= 0:
            break
        name = f'{run.iteration_name(it)}_{scenario}'
        bag, call_dir = run.bags / name, run.dir / 'collect' / name
        seeds = [episode_schedule(cfg.run.seed, COLLECT_RANK, it, k, 1, 'train')[1] for k in range(share)]
        t_call = time.monotonic()
        code = _run_drive(drive_command(run, it, scenario, bag, call_dir, share, seeds), call_dir / 'drive.log',
                          stop_request, call_dir / DRIVE_PID_NAME)
        stop = stop_request is not None and stop_request.requested
        if code != 0 and stop:
            raise StageStopped(f'drive stopped ({scenario})')
        if code != 0:
            tail = (call_dir / 'drive.log').read_text(errors='replace')[-3000:]
            raise TrainI2DError(f'collection: drive exited with {code} on {scenario} (log {call_dir / "drive.log"}, '
                                f'node logs in {call_dir / "logs"}):\n{tail}')
        try:
            metrics = json.loads((call_dir / 'metrics.json').read_text())
            episodes = metrics['episodes']
        except (OSError, KeyError, json.JSONDecodeError) as exc:
            raise TrainI2DError(f'collection: drive wrote no usable {call_dir / "metrics.json"}: {exc}') from exc
        if not (bag / 'metadata.yaml').is_file():
            raise TrainI2DError(f'collection: drive finished but the bag {bag} is missing')
        steps = sum(policy_steps(e['steps'], cfg.collect.ticks_per_policy_step) for e in episodes)
        calls.append({'scenario': scenario, 'bag': run.rel(bag), 'online_steps': steps, 'episodes': len(episodes),
                      'return_sum': sum(float(e['episode_return']) for e in episodes),
                      'rc_sum': sum(float(e['route_completion']) for e in episodes),
                      'successes': sum(bool(e['success']) for e in episodes), 'seconds': time.monotonic() - t_call})
        run.save()   # this call is done whatever happens next
        if stop:
            raise StageStopped(f'after the {scenario} call')
    n_ep = max(1, sum(c['episodes'] for c in calls))
    return {'online_steps': sum(c['online_steps'] for c in calls), 'episodes': sum(c['episodes'] for c in calls),
            'calls': calls, 'return_mean': sum(c['return_sum'] for c in calls) / n_ep,
            'route_completion': 100 * sum(c['rc_sum'] for c in calls) / n_ep,
            'seconds': sum(c['seconds'] for c in calls) or time.monotonic() - t0}


# ----------------------------------------------------------------------------- stage (2): world model
def world_model_args(run: Run, steps: int, resume: bool):
    """train_world_model's Args for a stage that trains up to ``steps`` steps in all."""
    from i2d_world_model.train_world_model import Args

    w = run.cfg.world_model
    return Args(bags=str(run.bags), out=str(run.world_model_dir), preset=w.preset, model=w.model,
                batch_size=w.batch_size, lr=w.lr, weight_decay=w.weight_decay, warmup_steps=w.warmup_steps,
                grad_clip=w.grad_clip, steps=int(steps), val_episodes=w.val_episodes, log_every=w.log_every,
                eval_every=w.eval_every, ckpt_every=w.ckpt_every, seed=run.cfg.run.seed, device=w.device,
                threads=w.threads, resume=resume, init_from='' if resume else w.init_from, plan_warp=w.plan_warp,
                trajectory=w.trajectory, traj_dropout=w.traj_dropout, pad_end=w.pad_end,
                tensorboard=run.cfg.run.tensorboard)


def world_model_step(run: Run) -> int:
    """Optimizer steps in the world model's train_state.pt (0 if there is none yet)."""
    import torch

    path = run.world_model_dir / 'train_state.pt'
    if not path.is_file():
        return 0
    try:
        return int(torch.load(path, map_location='cpu', weights_only=True)['step'])
    except Exception as exc:   # truncated / not a torch file: it is written atomically, so this is foreign
        raise TrainI2DError(f'{path} is not a readable train_world_model state ({type(exc).__name__}: {exc}): '
                            'restore it, or delete the world_model folder to train it again from the bags') from exc


def _run_world_model_trainer(args, stop_request: Any) -> None:
    """i2d_world_model.train_world_model in process, with this run's stop request (so that Ctrl-C
    stops it at the end of a step with a checkpoint, and a second one stops at once)."""
    from i2d_world_model import train_world_model

    try:
        train_world_model._train(args, stop_request if stop_request is not None else _NeverStop())
    except SystemExit as exc:   # its clear errors: no clips, a state that does not fit
        raise TrainI2DError(f'world model: {exc}') from exc


class _NeverStop:
    requested = False
    name = ''


def train_world_model_stage(run: Run, it: int, stop_request: Any) -> dict[str, Any]:
    """Algorithm 1 (2): DiffDreamer on all bags so far; N_world_ws steps the first time (the warm
    start), N_world steps after that, continuing the previous model and optimizer."""
    b = run.cfg.budget
    before = int(run.last('world_model', 'steps', 0))
    target = before + (b.world_ws if before == 0 else b.world)
    have = world_model_step(run)
    t0 = time.monotonic()
    if have < target:
        if have == 0:   # a fresh start: python's and numpy's global RNGs, which train_world_model saves and
            _seed_global_rngs(run.cfg.run.seed)   # restores but does not seed, start from the run's seed, not
                                                  # from what this process did before (collected or not)
        with open(run.stage_log(it, 'world_model'), 'a') as log, contextlib.redirect_stdout(log):
            _run_world_model_trainer(world_model_args(run, target, resume=have > 0), stop_request)
        have = world_model_step(run)
        if have < target:
            if stop_request is not None and stop_request.requested:
                raise StageStopped(f'world model at step {have} of {target}')
            raise TrainI2DError(f'world model: train_world_model stopped at step {have} of {target} '
                                f'(log {run.stage_log(it, "world_model")})')
    seconds = time.monotonic() - t0
    model = run.world_model_dir / 'model.pt'
    snapshot = run.path(f'world_models/wm_{run.iteration_name(it)}.pt')
    snapshot.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(snapshot, lambda f: f.write(model.read_bytes()))   # never a half-copied snapshot
    _prune(snapshot.parent, 'wm_i', run.cfg.run.keep_every, it)
    rows = _read_csv(run.world_model_dir / 'log.csv')
    losses = [float(r['loss']) for r in rows if r.get('loss') not in (None, '') and int(r['step']) > before]
    data = _read_json(run.world_model_dir / 'data.json')
    return {'steps': have, 'trained_steps': have - before, 'seconds': seconds, 'model': run.rel(snapshot),
            'loss': losses[-1] if losses else float('nan'), 'train_clips': data.get('train_clips', 0)}


def _seed_global_rngs(seed: int) -> None:
    import random

    import numpy as np

    random.seed(seed)
    np.random.seed(seed)


def _read_csv(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with open(path, newline='') as f:
        return list(csv.DictReader(f))


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}


# ----------------------------------------------------------------------------- stage (3): policy
def head_threshold(threshold: float, pos_weight: float) -> float:
    """The termination head's output that means probability ``threshold`` of terminating (a head
    trained with BCE weight w settles at odds w x the true odds): termination_head's mapping."""
    from i2d_world_model.termination_head import head_threshold as to_head_scale
    return min(1.0, to_head_scale(threshold, pos_weight))


def make_imagination_env(model, bags: Path, n_envs: int, context_length: int, action_space, rank: int,
                         cfg: ImaginationConfig, ticks_per_policy_step: int):
    """THE place that builds the imagination env (i2d_world_model.imagination_policy_env), so that a
    change of its constructor is fixed here only. Episodes start from every recorded context of B,
    episode starts included (the padded past, as the DPA sees an episode's first steps). The env
    compares the head's sigmoid with its threshold, so the threshold handed over is the head's
    output for ``cfg.termination_threshold`` (:func:`head_threshold`): if the env ever calibrates
    the head itself, hand ``cfg.termination_threshold`` over unchanged."""
    from i2d_world_model.dataset import BagClipDataset
    from i2d_world_model.imagination_policy_env import ImaginationEnvConfig, ImaginationPolicyEnv

    wm = model.config
    contexts = BagClipDataset(bags, past_frames=wm.past_frames, horizon=wm.horizon,
                              size=(wm.image_height, wm.image_width), trajectory='plan', episode_ends=True,
                              pad_start=True)
    threshold = head_threshold(cfg.termination_threshold, wm.loss.termination_pos_weight)
    env_cfg = ImaginationEnvConfig(episode_length=cfg.episode_length, termination_threshold=threshold,
                                   ticks_per_policy_step=ticks_per_policy_step, sampler_steps=cfg.sampler_steps or None,
                                   termination=cfg.termination)
    return ImaginationPolicyEnv(model, contexts, n_envs, action_space, env_cfg, context_length=context_length,
                                image_size=(wm.image_height, wm.image_width), rank=rank)


class IterationEnv:
    """The imagination env of one Algorithm-1 iteration, as train_dpa sees it (the PolicyEnv protocol).

    train_dpa's resume restores the env state its checkpoint holds. Within an iteration (a policy
    stage stopped and resumed) that continues it exactly; a state written in an earlier iteration
    belongs to another world model and fewer recorded contexts, so there the env starts fresh
    episodes instead (``reset`` with a seed of this iteration)."""

    def __init__(self, env, iteration: int, seed: int) -> None:
        self.env, self.iteration, self.seed = env, int(iteration), int(seed)
        self.n_envs, self.obs_shape, self.action_space = env.n_envs, env.obs_shape, env.action_space

    def reset(self, seed: int | None = None):
        return self.env.reset(seed)

    def step(self, bins):
        return self.env.step(bins)

    def get_state(self) -> dict[str, Any]:
        return {'i2d_iteration': self.iteration, 'env': self.env.get_state()}

    def set_state(self, state: dict[str, Any]):
        if isinstance(state, dict) and state.get('i2d_iteration') == self.iteration:
            return self.env.set_state(state['env'])
        return self.reset(self.seed)

    def close(self) -> None:
        self.env.close()


def dpa_stage_config(run: Run, iterations: int):
    """train_dpa's TrainConfig of a policy stage: the run's, continued to ``iterations`` PPO iterations."""
    d = run.cfg.dpa
    cfg = dataclasses.replace(d, run=dataclasses.replace(d.run, iterations=int(iterations), out_dir=str(run.dpa_dir),
                                                         resume='auto', seed=run.cfg.run.seed, eval_episodes=0,
                                                         tensorboard=d.run.tensorboard and run.cfg.run.tensorboard))
    cfg.check()
    return cfg


def load_world_model(run: Run, device):
    """The world model this iteration trained (world_model/model.pt), frozen, checked against the DPA."""
    from i2d_world_model import checkpoint as ckpt
    from i2d_world_model.train_world_model import MODELS

    path = run.world_model_dir / 'model.pt'
    check_world_model_file(path, run.cfg, 'policy stage')
    try:
        model = MODELS[run.cfg.world_model.model].load(path, map_location=device)
    except (FileNotFoundError, ckpt.CheckpointError) as exc:
        raise TrainI2DError(f'policy stage: {exc}') from exc
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model


def train_policy_in_imagination(run: Run, it: int, stop_request: Any) -> dict[str, Any]:
    """Algorithm 1 (3): N_policy PPO iterations of the DPA in the frozen world model's imagination
    (train_dpa.train with an ImaginationPolicyEnv), continuing the DPA run of the previous iterations."""
    from i2d_policy.dpa import DiffusionPolicyActor
    from i2d_policy.train_dpa import CKPT_NAME, CSV_NAME, pick_device, train

    b = run.cfg.budget
    before = int(run.last('policy', 'ppo_iterations', 0))
    if run.state['online_steps'] < b.policy_after_online or b.policy == 0:
        return {'skipped': True, 'ppo_iterations': before, 'seconds': 0.0,
                'reason': f'online steps {run.state["online_steps"]} < budget.policy_after_online '
                          f'{b.policy_after_online}' if b.policy else 'budget.policy = 0'}
    target = before + b.policy
    cfg = dpa_stage_config(run, target)
    device = pick_device(cfg.run.device)
    model = load_world_model(run, device)
    seed = run.cfg.run.seed * 1_000_003 + it

    def make_env(n_envs: int, context_length: int, action_space, rank: int) -> IterationEnv:
        try:
            env = make_imagination_env(model, run.bags, n_envs, context_length, action_space, rank,
                                       run.cfg.imagination, run.cfg.collect.ticks_per_policy_step)
        except ValueError as exc:   # no recorded contexts, sizes that do not fit
            raise TrainI2DError(f'policy stage: the imagination env: {exc}') from exc
        return IterationEnv(env, it, seed)

    t0 = time.monotonic()
    with open(run.stage_log(it, 'policy'), 'a') as log, contextlib.redirect_stdout(log):
        try:
            summary = train(cfg, stop_request, make_env=make_env)
        except SystemExit as exc:   # train_dpa's clear errors (a checkpoint that does not fit)
            raise TrainI2DError(f'policy stage: {exc}') from exc
    seconds = time.monotonic() - t0
    if summary.get('stopped_at') is not None and summary['stopped_at'] < target:
        raise StageStopped(f'PPO at iteration {summary["stopped_at"]} of {target}')
    actor = DiffusionPolicyActor.from_checkpoint(run.dpa_dir / CKPT_NAME)
    path = actor.save(run.path(f'policies/dpa_{run.iteration_name(it)}.pt'),
                      extra={'train_i2d_iteration': it, 'ppo_iterations': target,
                             'online_steps': run.state['online_steps']})
    _prune(path.parent, 'dpa_i', run.cfg.run.keep_every, it)
    run.state['policy'] = run.rel(path)
    rows = [r for r in _read_csv(run.dpa_dir / CSV_NAME) if before < int(r['iteration']) <= target]
    returns = [float(r['return_mean']) for r in rows if r.get('return_mean') not in (None, '')]
    steps = int(cfg.run.rollout_steps * cfg.run.n_envs * (target - before))
    return {'skipped': False, 'ppo_iterations': target, 'imagined_steps': steps, 'seconds': seconds,
            'imagined_return': sum(returns) / len(returns) if returns else float('nan'),
            'imagined_episodes': sum(int(r['episodes']) for r in rows), 'policy': run.rel(path)}


# ----------------------------------------------------------------------------- stage (4): evaluation
def evaluate_policy(run: Run, it: int, stop_request: Any) -> dict[str, Any]:
    """Algorithm 1 (4), not in the paper's box: the current DPA on evaluation starts (the
    yardstick, i2d_policy.evaluate: odd episode seeds only), for the curve against online steps."""
    from i2d_policy.evaluate import PlannerSpec, build_planner, evaluate

    e, b = run.cfg.evaluate, run.cfg.budget
    last = run.state['online_steps'] >= b.total_online
    if e.every == 0 or (it % e.every and not last):
        return {'skipped': True, 'seconds': 0.0}
    label = f'dpa {run.iteration_name(it)} eta={e.eta:g}'
    planner = build_planner(PlannerSpec('dpa', str(run.path(run.state['policy'])), {'eta': e.eta, 'name': label}))
    t0 = time.monotonic()
    with open(run.stage_log(it, 'evaluate'), 'a') as log, contextlib.redirect_stdout(log):
        result = evaluate([planner], e.scenarios, e.seeds, e.episodes, e.envs,
                          out=run.path(f'eval/{run.iteration_name(it)}'), log=print,
                          meta={'what': f'train_i2d iteration {it}, {run.state["online_steps"]} online steps'})
    row = result['rows'][planner.label]
    steps = sum(len(ep.plans) for ep in result['episodes'])
    return {'skipped': False, 'seconds': time.monotonic() - t0, 'policy_steps': steps,
            **{k: float(row[k]) for k in ('success_rate', 'route_completion', 'return_mean', 'infractions_per_km')},
            'episodes': int(row['episodes'])}


def write_curve(run: Run) -> None:
    """curve.csv / curve.png from the state's history: every evaluated iteration against online steps."""
    rows = []
    online = 0
    for h in run.state['history']:
        online += int(h['collect']['online_steps'])
        ev, pol, wm = h.get('evaluate', {}), h.get('policy', {}), h.get('world_model', {})
        rows.append({'iteration': h['iteration'], 'online_steps': online, 'world_model_steps': wm.get('steps', ''),
                     'ppo_iterations': pol.get('ppo_iterations', ''), 'imagined_steps': pol.get('imagined_steps', ''),
                     'imagined_return': pol.get('imagined_return', ''),
                     **{k: ev.get(k, '') for k in ('success_rate', 'route_completion', 'return_mean',
                                                   'infractions_per_km', 'episodes')},
                     'wall_time_s': sum(float(h[s].get('seconds', 0.0)) for s in STAGES if s in h)})
    text = io.StringIO(newline='')
    w = csv.DictWriter(text, fieldnames=CURVE_FIELDS)
    w.writeheader()
    w.writerows(rows)
    atomic_write(run.path(CURVE_CSV), lambda f: f.write(text.getvalue().encode()))
    evaluated = [r for r in rows if r['success_rate'] != '']
    if evaluated:
        plot_curve(evaluated, run.path(CURVE_PNG), title=f'{run.dir.name}: train_i2d (evaluation starts, '
                                                          f'eta {run.cfg.evaluate.eta:g})')


def plot_curve(rows: list[dict[str, Any]], path: Path, title: str = '') -> None:
    """SR, RC and return of the evaluations against the online policy steps (Agg, atomic write)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    x = [int(r['online_steps']) for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    for ax, key, label in zip(axes, ('success_rate', 'route_completion', 'return_mean'),
                              ('success rate %', 'route completion %', 'episodic return')):
        ax.plot(x, [float(r[key]) for r in rows], 'o-', ms=4)
        ax.set_xlabel('online policy steps')
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, dpi=90, format='png'))
    plt.close(fig)


# ----------------------------------------------------------------------------- progress lines
def _summary_line(run: Run, stage: str, rec: dict[str, Any]) -> str:
    dur = _fmt_time(rec.get('seconds'))
    if stage == 'collect':
        rate = rec['online_steps'] / max(rec['seconds'], 1e-9)
        return (f"{rec['online_steps']:6d} online steps, {rec['episodes']} episodes ({rate:5.1f} steps/s) in {dur}; "
                f"their return {rec['return_mean']:.1f} RC {rec['route_completion']:.1f}% "
                f"(eta {run.cfg.collect.eta:g})")
    if stage == 'world_model':
        rate = rec['trained_steps'] / max(rec['seconds'], 1e-9)
        return (f"steps -> {rec['steps']} (+{rec['trained_steps']}, {rate:5.2f} steps/s, {rec['train_clips']} clips) "
                f"in {dur}; loss {rec['loss']:.4f}")
    if stage == 'policy':
        if rec.get('skipped'):
            return f"skipped: {rec['reason']}"
        rate = rec['imagined_steps'] / max(rec['seconds'], 1e-9)
        return (f"PPO iterations -> {rec['ppo_iterations']}, {rec['imagined_steps']} imagined steps ({rate:5.1f}/s) "
                f"in {dur}; imagined return {rec['imagined_return']:.1f} ({rec['imagined_episodes']} episodes)")
    if rec.get('skipped'):
        return 'skipped (evaluate.every)'
    rate = rec['policy_steps'] / max(rec['seconds'], 1e-9)
    return (f"SR {rec['success_rate']:5.1f}% RC {rec['route_completion']:5.1f}% return {rec['return_mean']:7.1f} "
            f"({rec['episodes']} episodes, {rate:5.1f} policy steps/s) in {dur}")


def replay_records(run: Run) -> None:
    """A resumed run's tb/: the records at the latest online step are written again after a
    SessionLog.START there, which makes TensorBoard drop what earlier sessions logged at that step
    and later. A session killed (SIGKILL) between recording a stage in state.json and flushing its
    scalars lost them, one killed inside a collection call that is redone logged nothing past its
    last record: either way tb/ then holds every recorded stage once."""
    if run.tb is None:
        return
    from i2d_common.tensorboard_events import purge_from

    online, at = 0, []
    for h in run.state['history']:
        online += int(h['collect']['online_steps'])
        at.append((online, h))
    if run.done('collect'):
        at.append((run.state['online_steps'], run.state['stages']))
    step = int(run.state['online_steps'])
    purge_from(run.tb, step)
    for online, records in at:
        if online == step:
            for stage in STAGES:
                if stage in records:
                    add_scalars(run.tb, records[stage], step, prefix=f'{stage}/')


STAGE_TITLES = {'collect': '(1) collect', 'world_model': '(2) world model', 'policy': '(3) policy',
                'evaluate': '(4) evaluate'}
STAGE_LOGGED = ('world_model', 'policy', 'evaluate')
"""The stages whose trainer writes its progress lines into logs/ (the collection's drive runs quiet)."""


def run_stage(run: Run, it: int, stage: str, fn: Callable[[Run, int, Any], dict[str, Any]], stop_request: Any) -> None:
    """Run one stage unless it is recorded as finished; record it and print its progress line.
    StageStopped when a stop is requested before or inside it."""
    if run.done(stage):
        return
    if stop_request is not None and stop_request.requested:
        raise StageStopped(f'before {stage}')
    if stage in STAGE_LOGGED:   # a long stage: where its own progress lines (rate, ETA) go meanwhile
        run.note(f'[train_i2d] it {it:3d} {stage.replace("_", " ")}: its progress lines go to '
                 f'{run.rel(run.stage_log(it, stage))}')
    t0 = time.monotonic()
    try:
        rec = fn(run, it, stop_request)
    except StageStopped:
        if stage != 'collect':   # (the collection keeps each finished call's seconds itself)
            part = run.state['partial'].setdefault(stage, {})
            part['seconds'] = float(part.get('seconds', 0.0)) + time.monotonic() - t0
        raise
    if stage != 'collect':       # a stage resumed: the seconds of its earlier sessions too
        rec['seconds'] = float(rec.get('seconds', 0.0)) + float(run.state['partial'].get(stage, {}).get('seconds', 0.0))
    run.record(stage, rec)
    b = run.cfg.budget
    online = run.state['online_steps']
    add_scalars(run.tb, rec, online, prefix=f'{stage}/')
    run.say(f'[train_i2d] it {it:3d}/{run.iterations_planned()} {STAGE_TITLES[stage]:<15} | '
            f'{_summary_line(run, stage, rec)} | online {online}/{b.total_online} | ETA {_fmt_time(run.eta())}')


# ----------------------------------------------------------------------------- Algorithm 1
def train_i2d(cfg: I2DConfig, stop_request: Any = None, resume: bool = False,
              log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run (or, with ``resume``, continue) Algorithm 1 until the online budget is spent.

    ``stop_request``: an object whose ``requested`` turns true to stop (GracefulStop): the run stops
    at the next safe point with everything needed to continue (``resume=True``). Returns
    ``{'finished': bool, 'iteration', 'online_steps', 'stopped': where or None, 'run_dir'}``."""
    cfg.check()
    run = Run(cfg, resume, log)                      # B, the run folder, what is already done
    run.tb = open_writer(run.dir, cfg.run.tensorboard, '--run.tensorboard false', error=TrainI2DError)
    if resume:
        replay_records(run)
    initial_policy(run)                               # "Initialize: randomly initialized policy"
    run.say(f'[train_i2d] {"resumed" if resume else "started"} {run.dir}: iteration {run.iteration}, '
            f'{run.state["online_steps"]}/{cfg.budget.total_online} online steps'
            + (f', finished stages {list(run.state["stages"])}' if run.state['stages'] else ''))
    try:
        while run.iteration_open or run.state['online_steps'] < cfg.budget.total_online:   # for n = 1 .. N_total_online
            it = run.iteration
            run_stage(run, it, 'collect', collect_experience, stop_request)               # (1) collect experience
            run_stage(run, it, 'world_model', train_world_model_stage, stop_request)     # (2) train the world model
            run_stage(run, it, 'policy', train_policy_in_imagination, stop_request)      # (3) train pi in M_phi
            run_stage(run, it, 'evaluate', evaluate_policy, stop_request)                # (4) the curve
            run.close_iteration()
    except StageStopped as exc:
        run.save()
        why = getattr(stop_request, 'name', '')
        run.say(f'[train_i2d] stopped on request{f" ({why})" if why else ""} in iteration {run.iteration} ({exc}); '
                f'continue with: train_i2d --run.out_dir {run.dir} --resume')
        return {'finished': False, 'iteration': run.iteration, 'online_steps': run.state['online_steps'],
                'stopped': str(exc), 'run_dir': str(run.dir)}
    finally:
        if run.tb is not None:
            run.tb.close()
    run.state['finished'] = True
    run.save()
    run.say(f'[train_i2d] done: {run.iteration - 1} iterations, {run.state["online_steps"]} online steps in '
            f'{_fmt_time(time.monotonic() - run.t0)} (this session); curve in {run.path(CURVE_CSV)}')
    return {'finished': True, 'iteration': run.iteration - 1, 'online_steps': run.state['online_steps'],
            'stopped': None, 'run_dir': str(run.dir)}


@entry_point('train_i2d')
def main(argv: list[str] | None = None) -> int:
    """Exit codes: 0 finished, 130 / 143 stopped by SIGINT / SIGTERM (resumable), 1 an error, 2 a usage error."""
    cfg, resume, print_only = resolve_config(argv)
    if print_only:
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0
    try:
        with GracefulStop() as stop_request:   # Ctrl-C / SIGTERM: stop at the next safe point
            result = train_i2d(cfg, stop_request, resume=resume)
    except TrainI2DError as exc:
        print(f'train_i2d: error: {exc}', file=sys.stderr)
        return 1
    return 0 if result['finished'] else 130


if __name__ == '__main__':
    raise SystemExit(main())
