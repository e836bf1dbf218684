"""Stable-Baselines3 PPO and DQN baselines on the same footing as the DPA (ROS-free).

Same simulator (:class:`~i2d_policy.policy_env.SimPolicyEnv`: the stack's PID follower over 10
ticks per policy step), same camera frames, same reward, same online-step budget, same evaluation
(:func:`~i2d_policy.evaluate_policy.run_episodes` on the 'eval' split, the paper's metrics)::

    python -m i2d_policy.sb3_baselines train --algo ppo --action-space discrete \\
        --scenarios day_straight test_traffic --steps 100000 --seed 0 --envs 8 --out runs/sb3/ppo-s0
    python -m i2d_policy.sb3_baselines train --out runs/sb3/ppo-s0 --resume --steps 200000
    python -m i2d_policy.sb3_baselines evaluate runs/sb3/ppo-s0 --scenarios test_traffic --episodes 16

The pieces:

- :class:`SimVecEnv`: a ``stable_baselines3`` ``VecEnv`` over one batched ``SimPolicyEnv`` (no
  subprocesses). Observation: the P+1 frames (oldest first) stacked on channels,
  ``Box(0, 255, (3 (P+1), h, w), uint8)``, channel-first, so SB3's ``CnnPolicy`` takes it as an
  image (no ``VecTransposeImage``; scaled to [0, 1] by the policy). Actions: ``'discrete'`` =
  ``Discrete(11)``, a constant-slope plan (all 9 steps in the same ΔY bin: a straight line at
  that slope); ``'multidiscrete'`` = ``MultiDiscrete([11] * 9)``, the DPA's full plan space.
  Reward: the env's (the sum of the policy step's tick rewards) times ``reward_scale``.
  SB3 auto-reset semantics: ``infos[i]['terminal_observation']`` (from ``final_obs``),
  ``infos[i]['TimeLimit.truncated']`` (truncated and not terminated: SB3 bootstraps from the
  terminal observation), ``infos[i]['episode']`` = ``{'r', 'l', 't'}`` (Monitor-style: UNSCALED
  paper return, policy steps, wall seconds) plus ``route_completion``, ``success``, ``infractions``,
  ``scenario``, ``seed``, ``end_reason``, and ``infos[i]['is_success']``.
- :func:`train`: builds PPO / DQN with SB3's defaults except where a flag (or ``hyperparams``)
  says otherwise, learns for exactly ``steps`` online policy steps (a PPO rollout cut by the budget
  is not trained on), evaluates at budgets (``curve.csv``, ``curve.png``, ``eval_episodes.jsonl``),
  logs progress (``train_log.csv``), writes TensorBoard events (``tb/``: SB3's own logger,
  ``rollout/`` ``train/`` ``time/``, the ``train_log.csv`` rows as ``progress/`` and the
  evaluations as ``eval/<scenario>/``; ``--no-tensorboard``: none) and checkpoints atomically.
- :func:`sb3_plan`: a trained model as a :data:`~i2d_policy.evaluate_policy.PlanFn`.

Security (project rule: never unpickle what a user hands you): SB3's own ``.zip`` save/load
unpickles some fields (cloudpickle), so it is not used. A checkpoint is ``torch.save`` of plain
data (state dicts, ints, strings, lists) read back with ``torch.load(..., weights_only=True)``
into a model freshly built from the JSON config stored in it (also written as ``config.json``).

Checkpoints (``OUT/checkpoint.pt``): every ``checkpoint_minutes``, on Ctrl-C / SIGTERM, and at the
end. A PPO checkpoint taken inside a rollout (periodic, or on a stop request) records the position
at that rollout's start (the parameters only change between rollouts), so a resumed run collects
that rollout again: no online step is lost from the budget or counted twice, only the wall time of
the discarded part is spent again (evaluations made in it stay in ``curve.csv``).
``--resume`` restores exactly: the policy's parameters (DQN: online and target Q-network), the
optimizer state, ``num_timesteps`` (so the learning-rate / exploration schedules continue),
SB3's update / episode / call counters, the budgets of the next evaluation and log line, and the
simulator's position (each sub-env's episode and the plans driven so far, replayed). NOT restored
exactly: the DQN replay buffer (it starts empty; ``learning_starts`` is counted again from the
resume point so it refills before updates start), torch / numpy / Python RNG states and the
action-space sampler (exploration noise differs from an uninterrupted run), SB3's 100-episode
statistics window; a PPO rollout cut by a stop or a crash is collected again after the resume,
with other random actions. After a crash (SIGKILL), the resume drops what was logged after the
checkpoint was written (rows of ``train_log.csv`` and ``curve.csv``, lines of
``eval_episodes.jsonl``, TensorBoard events; the checkpoint records the counts) and temporary files
of interrupted writes, so each log budget and each evaluation appears once
(tests/common/test_sigkill_resume.py).
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import inspect
import io
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import CSVOutputFormat, KVWriter, Logger, TensorBoardOutputFormat
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, NatureCNN
from stable_baselines3.common.vec_env import VecEnv

from i2d_common.atomic import atomic_torch_save, atomic_write, remove_stale_temps
from i2d_common.device import resolve_device
from i2d_common.graceful_stop import GracefulStop, entry_point
from i2d_common.tensorboard_events import add_scalars, open_writer
from i2d_sim_bridge.metrics import EpisodeResult, summarize

from .actions import DEFAULT_ACTION_SPACE, ActionSpace
from .evaluate_policy import PlanFn, run_episodes
from .policy_env import SimEnvConfig, SimPolicyEnv, check_split, check_training_episodes

__all__ = ['ALGOS', 'ACTION_KINDS', 'BaselineConfig', 'SimVecEnv', 'SmallCNN', 'frames_to_obs',
           'actions_to_bins', 'make_spaces', 'resolve_hyperparams', 'build_model', 'build_policy',
           'load_checkpoint', 'save_checkpoint', 'sb3_plan', 'policy_plan', 'evaluate_policy_fn',
           'train', 'main', 'finalize_config', 'resolve_cnn', 'make_training_env', 'drain_training_episodes', 'SetupError']

ALGOS = {'ppo': PPO, 'dqn': DQN}
ACTION_KINDS = ('discrete', 'multidiscrete')
CNNS = ('auto', 'nature', 'small')
FORMAT = 'i2d_sb3_baseline'
FORMAT_VERSION = 1
NATURE_MIN_SIZE = 36
"""NatureCNN (8x8/4, 4x4/2, 3x3/1 convolutions, no padding) needs frames of at least 36 x 36."""

# Constructor arguments that are not hyperparameters of the learning rule (structure, I/O, or
# not JSON data); they cannot be set through ``hyperparams``.
_NOT_HYPERPARAMS = {'self', 'policy', 'env', 'policy_kwargs', 'tensorboard_log', 'verbose', 'seed', 'device',
                    '_init_setup_model', 'replay_buffer_class', 'replay_buffer_kwargs', 'rollout_buffer_class',
                    'rollout_buffer_kwargs', 'use_sde', 'sde_sample_freq', 'optimize_memory_usage'}
DQN_DEFAULT_BUFFER = 1_000_000


class SetupError(ValueError):
    """A configuration, checkpoint or command-line problem, reported as one clear message."""


# ----------------------------------------------------------------------------------- conversions
def frames_to_obs(frames: Any) -> np.ndarray:
    """(N, P+1, 3, h, w) uint8 (torch or numpy, oldest frame first) -> (N, 3 (P+1), h, w) uint8
    numpy: the frames stacked on channels, frame-major (channels 0-2 the oldest frame's RGB)."""
    if isinstance(frames, torch.Tensor):
        frames = frames.detach().cpu().numpy()
    arr = np.asarray(frames)
    if arr.ndim != 5 or arr.shape[2] != 3:
        raise ValueError(f'frames must be (N, P+1, 3, h, w), got {arr.shape}')
    n, k, c, h, w = arr.shape
    return np.ascontiguousarray(arr, dtype=np.uint8).reshape(n, k * c, h, w)


def actions_to_bins(actions: Any, kind: str, n_envs: int,
                    action_space: ActionSpace = DEFAULT_ACTION_SPACE) -> np.ndarray:
    """SB3 actions -> plans (N, H) int64 of ΔY bins.

    'discrete': one bin per sub-env, repeated over the H steps (a constant-slope plan: the
    waypoints lie on a straight line of slope ΔY / ΔX); 'multidiscrete': (N, H) bins as they are.
    """
    a = np.asarray(actions)
    if kind == 'discrete':
        if a.size != n_envs:
            raise ValueError(f'discrete actions must be {n_envs} bins, got shape {a.shape}')
        bins = np.repeat(a.reshape(n_envs, 1), action_space.horizon, axis=1)
    elif kind == 'multidiscrete':
        if a.shape != (n_envs, action_space.horizon):
            raise ValueError(f'multidiscrete actions must be ({n_envs}, {action_space.horizon}), got {a.shape}')
        bins = a
    else:
        raise ValueError(f'action kind must be one of {ACTION_KINDS}, got {kind!r}')
    return action_space._check_bins_numpy(bins)


def make_spaces(kind: str, image_size: Sequence[int], context_length: int,
                action_space: ActionSpace = DEFAULT_ACTION_SPACE) -> tuple[spaces.Box, spaces.Space]:
    """(observation space, action space) of :class:`SimVecEnv`."""
    h, w = (int(x) for x in image_size)
    channels = 3 * (int(context_length) + 1)
    if channels > min(h, w):
        # SB3 tells channel-first from channel-last by the smallest dimension
        raise SetupError(f'{context_length + 1} frames stacked give {channels} channels, more than the frame size '
                         f'{h}x{w}: SB3 would take the image for channel-last; use fewer frames or larger ones')
    obs_space = spaces.Box(0, 255, (channels, h, w), np.uint8)
    if kind == 'discrete':
        act: spaces.Space = spaces.Discrete(action_space.n_bins)
    elif kind == 'multidiscrete':
        act = spaces.MultiDiscrete([action_space.n_bins] * action_space.horizon)
    else:
        raise SetupError(f'action space must be one of {ACTION_KINDS}, got {kind!r}')
    return obs_space, act


def _episode_info(ep: EpisodeResult, policy_steps: int, wall: float) -> dict[str, Any]:
    return {'r': float(ep.episode_return), 'l': int(policy_steps), 't': round(float(wall), 6),
            'route_completion': float(ep.route_completion), 'success': bool(ep.success),
            'infractions': int(ep.infractions), 'scenario': ep.scenario, 'seed': int(ep.seed),
            'end_reason': ep.end_reason}


# ------------------------------------------------------------------------------------ the VecEnv
class SimVecEnv(VecEnv):
    """SB3 ``VecEnv`` over one :class:`SimPolicyEnv` of ``n_envs`` sub-envs (module docstring).

    ``split='train'`` (the default, and the only split :func:`train` uses) checks every finished
    episode with :func:`~i2d_policy.policy_env.check_training_episodes`; ``split='eval'`` is for
    evaluating with SB3's own tools. Finished episodes are also appended to ``ended_episodes``
    (the trainer drains it). ``reset()`` uses the seed set by ``seed()`` (SB3 calls it with the
    model's seed) as the SimPolicyEnv schedule seed, else continues the previous schedule seed.
    """

    def __init__(self, n_envs: int = 8, scenarios: Sequence[str] | str = ('test_traffic',),
                 image_size: Sequence[int] = (64, 64), context_length: int = 3, action_kind: str = 'discrete',
                 reward_scale: float = 1.0, split: str = 'train', rank: int = 0,
                 action_space_def: ActionSpace = DEFAULT_ACTION_SPACE) -> None:
        check_split(split)
        if not math.isfinite(reward_scale):
            raise SetupError(f'reward_scale must be finite, got {reward_scale}')
        h, w = (int(x) for x in image_size)
        obs_space, act_space = make_spaces(action_kind, (h, w), context_length, action_space_def)
        if isinstance(scenarios, str):
            scenarios = (scenarios,)
        self.sim = SimPolicyEnv(int(n_envs), config=SimEnvConfig.with_camera(h, w, scenarios=tuple(scenarios)),
                                context_length=int(context_length), action_space=action_space_def, rank=rank,
                                split=split)
        self.split = split
        self.action_kind = action_kind
        self.plan_space = action_space_def
        self.reward_scale = float(reward_scale)
        self.render_mode = None
        self.ended_episodes: list[EpisodeResult] = []
        self._ep_steps = np.zeros(int(n_envs), np.int64)
        self._ep_start = np.full(int(n_envs), time.time())
        self._actions: np.ndarray | None = None
        super().__init__(int(n_envs), obs_space, act_space)

    # --------------------------------------------------------------------------- the protocol
    def reset(self) -> np.ndarray:
        seed = self._seeds[0]
        obs = self.sim.reset(seed)
        self._reset_seeds()
        self._reset_options()
        self._ep_steps[:] = 0
        self._ep_start[:] = time.time()
        return frames_to_obs(obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        if self._actions is None:
            raise RuntimeError('step_wait() without step_async()')
        bins = actions_to_bins(self._actions, self.action_kind, self.num_envs, self.plan_space)
        self._actions = None
        obs, reward, term, trunc, info = self.sim.step(bins)
        term, trunc = term.numpy(), trunc.numpy()
        dones = term | trunc
        rewards = (reward.numpy() * self.reward_scale).astype(np.float32)
        self._ep_steps += 1
        now = time.time()
        infos: list[dict[str, Any]] = []
        ended: list[EpisodeResult] = []
        final = frames_to_obs(info['final_obs']) if dones.any() else None
        for i in range(self.num_envs):
            d: dict[str, Any] = {'TimeLimit.truncated': bool(trunc[i] and not term[i])}
            if dones[i]:
                ep = info['episode'][i]
                d['terminal_observation'] = final[i].copy()
                d['episode'] = _episode_info(ep, int(self._ep_steps[i]), now - self._ep_start[i])
                d['is_success'] = bool(ep.success)
                ended.append(ep)
                self._ep_steps[i] = 0
                self._ep_start[i] = now
            infos.append(d)
        if ended:
            if self.split == 'train':
                check_training_episodes(ended)
            self.ended_episodes.extend(ended)
        return frames_to_obs(obs), rewards, dones, infos

    def close(self) -> None:
        self.sim.close()

    # ---------------------------------------------------------------------- snapshots (resume)
    def get_state(self) -> dict[str, Any]:
        """Plain data (ints, strings, lists): the simulator's position and the episode step counters."""
        return {'sim': self.sim.get_state(), 'ep_steps': [int(x) for x in self._ep_steps]}

    def set_state(self, state: dict[str, Any]) -> np.ndarray:
        """Restore :meth:`get_state` (replaying the plans driven so far) -> the current observation."""
        obs = self.sim.set_state(state['sim'])
        self._ep_steps[:] = np.asarray(state['ep_steps'], np.int64)
        self._ep_start[:] = time.time()
        return frames_to_obs(obs)

    # ------------------------------------------------------------ VecEnv bookkeeping (no subenvs)
    def _indices(self, indices: Any) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, int):
            return [indices]
        return list(indices)

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        value = getattr(self, attr_name)
        return [value for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: Any = None, **method_kwargs) -> list[Any]:
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False for _ in self._indices(indices)]

    def get_images(self) -> list[np.ndarray]:
        """The newest frame of each sub-env, (h, w, 3)."""
        return [np.asarray(s.window[-1]) for s in self.sim._subs]


# -------------------------------------------------------------------------------- networks
class SmallCNN(BaseFeaturesExtractor):
    """A CNN for frames smaller than NatureCNN accepts (< 36 x 36): three 3x3 stride-2 convolutions
    (32, 64, 64 channels, padded) + a linear layer to ``features_dim``, ReLU throughout. Images
    arrive scaled to [0, 1] by the policy, as for NatureCNN."""

    def __init__(self, observation_space: spaces.Box, features_dim: int = 256) -> None:
        super().__init__(observation_space, features_dim)
        c = observation_space.shape[0]
        self.cnn = torch.nn.Sequential(
            torch.nn.Conv2d(c, 32, 3, stride=2, padding=1), torch.nn.ReLU(),
            torch.nn.Conv2d(32, 64, 3, stride=2, padding=1), torch.nn.ReLU(),
            torch.nn.Conv2d(64, 64, 3, stride=2, padding=1), torch.nn.ReLU(),
            torch.nn.Flatten())
        with torch.no_grad():
            n_flat = self.cnn(torch.zeros(1, *observation_space.shape)).shape[1]
        self.linear = torch.nn.Sequential(torch.nn.Linear(n_flat, features_dim), torch.nn.ReLU())

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.linear(self.cnn(observations))


_EXTRACTORS = {'nature': NatureCNN, 'small': SmallCNN}


def resolve_cnn(cnn: str, image_size: Sequence[int]) -> str:
    """'auto' -> 'nature' (SB3's CnnPolicy default) when the frames are >= 36 x 36, else 'small'."""
    if cnn not in CNNS:
        raise SetupError(f'cnn must be one of {CNNS}, got {cnn!r}')
    small = min(int(x) for x in image_size) < NATURE_MIN_SIZE
    if cnn == 'auto':
        return 'small' if small else 'nature'
    if cnn == 'nature' and small:
        raise SetupError(f'NatureCNN needs frames of at least {NATURE_MIN_SIZE}x{NATURE_MIN_SIZE}, got '
                         f'{image_size[0]}x{image_size[1]}: use --cnn small (or auto)')
    return cnn


# -------------------------------------------------------------------------------- the config
@dataclass
class BaselineConfig:
    """Everything a run is built from; stored as JSON in ``config.json`` and in every checkpoint."""

    algo: str = 'ppo'
    """'ppo' or 'dqn'."""
    action_space: str = 'discrete'
    """'discrete' (Discrete(11): constant-slope plans) or 'multidiscrete' (MultiDiscrete([11]*9), PPO only)."""
    scenarios: tuple[str, ...] = ('day_straight', 'test_traffic')
    """Training scenarios (episodes drawn uniformly); also the default evaluation scenarios."""
    image_size: tuple[int, int] = (64, 64)
    """(height, width) of the camera frames."""
    context_length: int = 3
    """P: the observation holds P+1 frames, one policy step apart."""
    n_envs: int = 8
    """Parallel sub-envs of the training SimPolicyEnv."""
    seed: int = 0
    """SB3's seed (torch, numpy, action sampler) and the training episodes' schedule seed."""
    reward_scale: float = 0.05
    """Factor on the env's reward before SB3 sees it (the DPA's PPO uses 0.05 too); logs show the unscaled return."""
    cnn: str = 'auto'
    """Features extractor: 'nature' (SB3's NatureCNN), 'small' (:class:`SmallCNN`), 'auto' (nature from 36x36 up)."""
    hyperparams: dict[str, Any] = field(default_factory=dict)
    """SB3 constructor arguments; after :func:`resolve_hyperparams` every scalar one, defaults included."""
    steps: int = 100_000
    """Online policy steps (env steps summed over the sub-envs, SB3's num_timesteps) to train for."""
    eval_every: int = 10_000
    """Evaluate every this many online steps (and at 0 and at the end); 0 = only at the end."""
    eval_episodes: int = 8
    """Evaluation episodes per scenario per evaluation seed."""
    eval_seeds: tuple[int, ...] = (1, 2, 3)
    """run_episodes seeds (starts from the 'eval' split); episodes are pooled over them."""
    eval_envs: int = 8
    """Parallel sub-envs of an evaluation."""
    checkpoint_minutes: float = 5.0
    """Wall-clock minutes between checkpoints."""
    log_every: int = 2048
    """Online steps between progress lines / train_log.csv rows."""
    device: str = 'auto'
    """'auto' (cuda if available), 'cpu', 'cuda', 'cuda:N'."""
    threads: int = 1
    """torch CPU threads."""
    tensorboard: bool = True
    """Write TensorBoard events to OUT/tb (SB3's logger, the progress rows, the evaluations)."""

    MODEL_FIELDS = ('algo', 'action_space', 'scenarios', 'image_size', 'context_length', 'n_envs', 'seed',
                    'reward_scale', 'cnn', 'hyperparams')
    """What a resumed run cannot change."""

    def __post_init__(self) -> None:
        if isinstance(self.scenarios, str):
            self.scenarios = (self.scenarios,)
        self.scenarios = tuple(str(s) for s in self.scenarios)
        self.image_size = tuple(int(x) for x in self.image_size)  # type: ignore[assignment]
        self.eval_seeds = tuple(int(s) for s in self.eval_seeds)
        if self.algo not in ALGOS:
            raise SetupError(f'algo must be one of {tuple(ALGOS)}, got {self.algo!r}')
        if self.action_space not in ACTION_KINDS:
            raise SetupError(f'action space must be one of {ACTION_KINDS}, got {self.action_space!r}')
        if self.algo == 'dqn' and self.action_space != 'discrete':
            raise SetupError("DQN needs a Discrete action space: use --action-space discrete (Discrete(11), "
                             "constant-slope plans); the full plan space MultiDiscrete([11]*9) is for PPO only")
        if len(self.image_size) != 2 or min(self.image_size) < 8:
            raise SetupError(f'image_size must be (height, width) >= 8, got {self.image_size}')
        if self.context_length < 0 or self.n_envs < 1 or self.steps < 0 or self.threads < 1:
            raise SetupError('need context_length >= 0, n_envs >= 1, steps >= 0, threads >= 1')
        if self.eval_every < 0 or self.eval_episodes < 1 or not self.eval_seeds or self.eval_envs < 1:
            raise SetupError('need eval_every >= 0, eval_episodes >= 1, at least one eval seed, eval_envs >= 1')
        if self.log_every < 1 or not self.checkpoint_minutes > 0:
            raise SetupError('need log_every >= 1 and checkpoint_minutes > 0')
        SimEnvConfig(scenarios=self.scenarios)  # unknown scenario names -> KeyError listing the known ones
        make_spaces(self.action_space, self.image_size, self.context_length)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d['scenarios'], d['image_size'], d['eval_seeds'] = list(self.scenarios), list(self.image_size), list(self.eval_seeds)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> 'BaselineConfig':
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise SetupError(f'unknown config keys {sorted(unknown)}')
        return cls(**d)


def resolve_hyperparams(algo: str, overrides: dict[str, Any], steps: int) -> dict[str, Any]:
    """Every scalar constructor argument of SB3's ``algo`` with its value: SB3's default unless
    ``overrides`` names it. Stored in the config, so a rebuilt model does not depend on the
    installed SB3's defaults.

    One default differs: DQN's ``buffer_size`` is ``min(1e6, steps)`` instead of 1e6: over a run
    of ``steps`` online steps both keep every transition (identical learning), but SB3 allocates
    the whole buffer up front (1e6 x 2 observations of 3 (P+1) x h x w bytes: 98 GB at 64x64, P=3).
    """
    if algo not in ALGOS:
        raise SetupError(f'algo must be one of {tuple(ALGOS)}, got {algo!r}')
    params = inspect.signature(ALGOS[algo].__init__).parameters
    allowed = {k: p.default for k, p in params.items() if k not in _NOT_HYPERPARAMS}
    bad = sorted(set(overrides) - set(allowed))
    if bad:
        raise SetupError(f'{algo.upper()} has no settable hyperparameter {bad}; known: {sorted(allowed)}')
    out: dict[str, Any] = {}
    for k, default in allowed.items():
        v = overrides.get(k, default)
        if k == 'buffer_size' and k not in overrides:
            v = min(DQN_DEFAULT_BUFFER, max(int(steps), 1))
        if isinstance(v, tuple):
            v = list(v)
        if not (v is None or isinstance(v, (bool, int, float, str)) or
                (isinstance(v, list) and all(isinstance(x, (int, str)) for x in v))):
            raise SetupError(f'hyperparameter {k}={v!r} is not a JSON number, string, bool or null')
        out[k] = v
    return out


def _sb3_kwargs(hyperparams: dict[str, Any]) -> dict[str, Any]:
    kw = dict(hyperparams)
    if isinstance(kw.get('train_freq'), list):
        kw['train_freq'] = tuple(kw['train_freq'])
    return kw


def _policy_kwargs(cfg: BaselineConfig) -> dict[str, Any]:
    return {'features_extractor_class': _EXTRACTORS[resolve_cnn(cfg.cnn, cfg.image_size)]}


def finalize_config(cfg: BaselineConfig) -> BaselineConfig:
    """cnn resolved, hyperparams complete (every scalar SB3 argument)."""
    return dataclasses.replace(cfg, cnn=resolve_cnn(cfg.cnn, cfg.image_size),
                               hyperparams=resolve_hyperparams(cfg.algo, cfg.hyperparams, cfg.steps))


def make_training_env(cfg: BaselineConfig) -> SimVecEnv:
    """The training VecEnv of ``cfg``: always split='train'."""
    return SimVecEnv(cfg.n_envs, cfg.scenarios, cfg.image_size, cfg.context_length, cfg.action_space,
                     cfg.reward_scale, split='train')


def build_model(cfg: BaselineConfig, env: VecEnv, device: Any = 'cpu') -> PPO | DQN:
    """A fresh SB3 model for ``cfg`` (finalized: cnn and hyperparams resolved) on ``env``."""
    cls = ALGOS[cfg.algo]
    return cls('CnnPolicy', env, policy_kwargs=_policy_kwargs(cfg), seed=cfg.seed, device=device, verbose=0,
               **_sb3_kwargs(cfg.hyperparams))


def build_policy(cfg: BaselineConfig, device: Any = 'cpu') -> torch.nn.Module:
    """Only the policy network of ``cfg``'s model (no env, no buffers), as SB3's ``_setup_model`` builds it."""
    cls = ALGOS[cfg.algo]
    obs_space, act_space = make_spaces(cfg.action_space, cfg.image_size, cfg.context_length)
    policy_cls = cls.policy_aliases['CnnPolicy']
    extra = {'use_sde': False} if cfg.algo == 'ppo' else {}
    policy = policy_cls(obs_space, act_space, lambda _: 0.0, **extra, **_policy_kwargs(cfg))
    return policy.to(device)


# ---------------------------------------------------------------------------------- checkpoints
def save_checkpoint(path: Path, cfg: BaselineConfig, model: PPO | DQN, env: SimVecEnv | None,
                    extra: dict[str, Any] | None = None, position: dict[str, Any] | None = None) -> Path:
    """``torch.save`` of plain data (no pickled objects), written atomically.

    ``position`` (``num_timesteps``, ``episode_num``, ``env_state``) replaces the model's and the
    env's current ones: PPO's checkpoints inside a rollout record the rollout's start (the
    parameters have not changed since), so a resumed run collects that rollout again."""
    state = {
        'format': FORMAT, 'version': FORMAT_VERSION,
        'config': json.dumps(cfg.to_dict()),
        'policy': {k: v.detach().cpu() for k, v in model.policy.state_dict().items()},
        'optimizer': model.policy.optimizer.state_dict(),
        'num_timesteps': int(model.num_timesteps),
        'n_updates': int(getattr(model, '_n_updates', 0)),
        'episode_num': int(model._episode_num),
        'n_calls': int(getattr(model, '_n_calls', 0)),
        'env_state': env.get_state() if env is not None else None,
        **(extra or {}),
        **(position or {}),
    }
    return atomic_torch_save(state, path)


def _checkpoint_path(model_dir_or_file: str | Path) -> Path:
    p = Path(model_dir_or_file)
    return p / 'checkpoint.pt' if p.is_dir() else p


def load_checkpoint(model_dir_or_file: str | Path) -> tuple[dict[str, Any], BaselineConfig]:
    """(the checkpoint's data, its config), read with ``torch.load(weights_only=True)``.

    FileNotFoundError when missing; :class:`SetupError` (a ValueError) with a clear message when the
    file is not a checkpoint of this module (corrupt, an SB3 ``.zip``, a DPA checkpoint, something
    that would need unpickling of objects, or a config this code cannot build)."""
    path = _checkpoint_path(model_dir_or_file)
    if not path.exists():
        raise FileNotFoundError(f'{path}: no such checkpoint (a run folder with checkpoint.pt, or the file)')
    if path.suffix == '.zip':
        raise SetupError(f'{path}: SB3 .zip archives are not loaded (they unpickle objects); give the '
                         'checkpoint.pt that `sb3_baselines train` writes')
    try:
        data = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as exc:  # corrupt, truncated, or objects that weights_only refuses
        raise SetupError(f'{path}: not a readable SB3-baseline checkpoint ({type(exc).__name__}: '
                         f'{str(exc).splitlines()[0] if str(exc) else ""})') from exc
    if not isinstance(data, dict) or data.get('format') != FORMAT:
        kind = data.get('format', 'no format tag') if isinstance(data, dict) else type(data).__name__
        raise SetupError(f'{path}: not an SB3-baseline checkpoint (format {kind!r}, expected {FORMAT!r}); '
                         'DPA checkpoints are evaluated with `python -m i2d_policy.evaluate_policy --checkpoint`')
    if data.get('version') != FORMAT_VERSION:
        raise SetupError(f'{path}: checkpoint format version {data.get("version")!r}, this code reads {FORMAT_VERSION}')
    try:
        cfg = BaselineConfig.from_dict(json.loads(data['config']))
        finalize_config(cfg)  # validates the hyperparameters
    except (KeyError, TypeError, json.JSONDecodeError) as exc:
        raise SetupError(f'{path}: checkpoint config unreadable ({exc})') from exc
    for key in ('policy', 'num_timesteps'):
        if key not in data:
            raise SetupError(f'{path}: checkpoint lacks {key!r}')
    return data, cfg


def _load_state(module: torch.nn.Module, state: dict[str, Any], path: Path, what: str) -> None:
    try:
        module.load_state_dict(state)
    except (RuntimeError, ValueError, KeyError) as exc:
        raise SetupError(f'{path}: the {what} does not fit the model its config builds: {str(exc).splitlines()[0]}') from exc


# ------------------------------------------------------------------------------------- plan fns
def policy_plan(policy: Any, kind: str, action_space: ActionSpace = DEFAULT_ACTION_SPACE) -> PlanFn:
    """A PlanFn of an SB3 policy (or model): deterministic actions on the obs converted as in training."""
    def plan(obs: torch.Tensor, env: SimPolicyEnv) -> np.ndarray:
        actions, _ = policy.predict(frames_to_obs(obs), deterministic=True)
        return actions_to_bins(actions, kind, obs.shape[0], action_space)
    return plan


def sb3_plan(model_dir_or_file: str | Path, device: Any = 'cpu') -> tuple[PlanFn, int, tuple[int, int]]:
    """(plan_fn, context_length P, image_size (h, w)) of a trained model, for
    :func:`~i2d_policy.evaluate_policy.run_episodes` (give it ``context_length=P`` and a camera of
    ``image_size``). Deterministic actions; weights read with ``weights_only=True``."""
    data, cfg = load_checkpoint(model_dir_or_file)
    policy = build_policy(cfg, device)
    _load_state(policy, data['policy'], _checkpoint_path(model_dir_or_file), 'policy')
    policy.set_training_mode(False)
    return policy_plan(policy, cfg.action_space), cfg.context_length, tuple(cfg.image_size)  # type: ignore[return-value]


def evaluate_policy_fn(plan: PlanFn, context_length: int, image_size: Sequence[int], scenarios: Sequence[str],
                       episodes: int, seeds: Sequence[int], n_envs: int = 8, log: Callable[[str], None] | None = None
                       ) -> tuple[dict[str, dict[str, Any]], list[dict[str, Any]]]:
    """Per scenario (and 'all' when several): summarize() over ``episodes`` x len(seeds) eval-split
    episodes -> (rows by scenario, every episode as a dict with its 'eval_seed'). ``log``: a progress
    line (episodes, rate, ETA) every 30 s of a (scenario, seed) that takes longer."""
    h, w = (int(x) for x in image_size)
    rows: dict[str, dict[str, Any]] = {}
    every: list[dict[str, Any]] = []
    pooled: list[EpisodeResult] = []
    for sc in scenarios:
        res: list[EpisodeResult] = []
        for s in seeds:
            line = None if log is None else (lambda text, sc=sc, s=s: log(f'eval {sc} seed {s}: {text}'))
            got = run_episodes(plan, SimEnvConfig.with_camera(h, w, scenarios=(sc,)), episodes, int(s),
                               n_envs, context_length=context_length, progress=line)
            res += got
            every += [{**r.as_dict(), 'eval_seed': int(s)} for r in got]
        rows[sc] = summarize(res)
        pooled += res
    if len(scenarios) > 1:
        rows['all'] = summarize(pooled)
    return rows, every


def format_row(name: str, s: dict[str, Any]) -> str:
    return (f'{name:<14} SR {s["success_rate"]:5.1f}%  RC {s["route_completion"]:5.1f}%  '
            f'infractions/km {s["infractions_per_km"]:6.1f}  return {s["return_mean"]:7.1f} ± {s["return_std"]:.1f}'
            f'  ({s["episodes"]} episodes)')


# ----------------------------------------------------------------------------------- training
CURVE_FIELDS = ['online_steps', 'scenario', 'episodes', 'success_rate', 'route_completion', 'infractions_per_km',
                'return_mean', 'return_std', 'wall_s']
LOG_FIELDS = ['online_steps', 'wall_s', 'steps_per_s', 'episodes', 'return_mean', 'route_completion', 'success_rate',
              'approx_kl', 'explained_variance', 'value_loss', 'entropy_loss', 'loss', 'exploration_rate', 'n_updates']


class _TensorBoardFormat(TensorBoardOutputFormat):
    """SB3's TensorBoard output on a writer from :func:`~i2d_common.tensorboard_events.open_writer`
    (which says clearly what to do when tensorboard does not import)."""

    def __init__(self, writer) -> None:
        self.writer, self._is_closed = writer, False


class _CaptureFormat(KVWriter):
    """Keeps the last values SB3's logger dumped (for the progress line)."""

    def __init__(self) -> None:
        self.values: dict[str, Any] = {}

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0) -> None:
        self.values.update({k: v for k, v in key_values.items() if isinstance(v, (int, float, np.floating))})

    def close(self) -> None:
        pass


def _fmt_time(s: float) -> str:
    if not math.isfinite(s):
        return '?'
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f'{h}h{m:02d}m' if h else f'{m}m{sec:02d}s'


def _read_csv(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with open(path, newline='') as f:
        return list(csv.DictReader(f))


def _count_lines(path: Path) -> int:
    if not path.exists():
        return 0
    with open(path, 'rb') as f:
        return sum(1 for line in f if line.endswith(b'\n'))


def truncate_to_checkpoint(out: Path, data: dict[str, Any]) -> None:
    """A resumed run's logs as they were when its checkpoint was written: the rows of
    ``train_log.csv`` and ``curve.csv`` and the lines of ``eval_episodes.jsonl`` that a killed run
    (SIGKILL, power loss) wrote after it go, since the resumed run writes them again. Checkpoints
    from before these counts were recorded leave the files as they are."""
    if 'log_rows' in data and (out / 'train_log.csv').exists():
        rows = _read_csv(out / 'train_log.csv')[:int(data['log_rows'])]
        atomic_write(out / 'train_log.csv', lambda f: f.write(_csv_text(rows, LOG_FIELDS)))
    if 'curve_rows' in data and (out / 'curve.csv').exists():
        rows = _read_csv(out / 'curve.csv')[:int(data['curve_rows'])]
        atomic_write(out / 'curve.csv', lambda f: f.write(_csv_text(rows, CURVE_FIELDS)))
    if 'eval_episode_lines' in data and (out / 'eval_episodes.jsonl').exists():
        with open(out / 'eval_episodes.jsonl', 'rb') as f:
            lines = [line for line in f if line.endswith(b'\n')][:int(data['eval_episode_lines'])]
        atomic_write(out / 'eval_episodes.jsonl', lambda f: f.write(b''.join(lines)))


def _csv_text(rows: list[dict[str, Any]], fields: list[str]) -> bytes:
    buf = io.StringIO()
    wr = csv.DictWriter(buf, fieldnames=fields, extrasaction='ignore')
    wr.writeheader()
    for r in rows:
        wr.writerow(r)
    return buf.getvalue().encode()


def plot_curve(rows: list[dict[str, Any]], path: Path, title: str) -> None:
    """SR, RC and return (mean ± std) against online steps, one line per scenario."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    names = list(dict.fromkeys(r['scenario'] for r in rows))
    for name in names:
        rs = [r for r in rows if r['scenario'] == name]
        x = np.array([float(r['online_steps']) for r in rs])
        style = dict(marker='o', ms=3, lw=2.0 if name == 'all' else 1.2, label=name)
        axes[0].plot(x, [float(r['success_rate']) for r in rs], **style)
        axes[1].plot(x, [float(r['route_completion']) for r in rs], **style)
        m = np.array([float(r['return_mean']) for r in rs])
        sd = np.array([float(r['return_std']) for r in rs])
        line, = axes[2].plot(x, m, **style)
        axes[2].fill_between(x, m - sd, m + sd, color=line.get_color(), alpha=0.12)
    for ax, label in zip(axes, ('success rate (%)', 'route completion (%)', 'episodic return (± std)')):
        ax.set_xlabel('online policy steps')
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, dpi=90, format='png'))
    plt.close(fig)


def drain_training_episodes(env: SimVecEnv) -> list[EpisodeResult]:
    """The episodes ``env`` finished since the last call, each checked to be a training-split start
    (:func:`~i2d_policy.policy_env.check_training_episodes`: ValueError otherwise)."""
    eps, env.ended_episodes = env.ended_episodes, []
    check_training_episodes(eps)
    return eps


class _Run:
    """The state of one training session around model.learn (callback side)."""

    def __init__(self, cfg: BaselineConfig, out: Path, model: PPO | DQN, env: SimVecEnv, stop: GracefulStop,
                 next_eval: int, next_log: int, wall_before: float, log: Callable[[str], None], tb=None) -> None:
        self.cfg, self.out, self.model, self.env, self.stop, self.log = cfg, out, model, env, stop, log
        self.tb = tb
        """The TensorBoard writer (None: no events)."""
        self.next_eval, self.next_log = next_eval, next_log
        self.wall_before = wall_before
        self.t0 = time.time()
        self.steps0 = int(model.num_timesteps)
        self.last_ckpt = time.time()
        self.eval_s = 0.0
        self.n_evals = 0
        self.pending: list[EpisodeResult] = []
        self.capture = _CaptureFormat()
        self.curve = _read_csv(out / 'curve.csv')
        self.evaluated_at = {int(r['online_steps']) for r in self.curve}
        self.log_rows = len(_read_csv(out / 'train_log.csv'))
        self.eval_lines = _count_lines(out / 'eval_episodes.jsonl')
        """Rows of train_log.csv and lines of eval_episodes.jsonl so far (recorded in each checkpoint)."""
        self.last_log_t, self.last_log_steps = time.time(), self.steps0
        self.rollout_start: dict[str, Any] | None = None
        """PPO: the position at the start of the rollout in progress (see :meth:`checkpoint`)."""

    # -- pieces the callback calls
    def wall(self) -> float:
        return self.wall_before + time.time() - self.t0

    def drain(self) -> None:
        self.pending += drain_training_episodes(self.env)

    def progress(self) -> None:
        n = int(self.model.num_timesteps)
        dt = time.time() - self.t0 - self.eval_s   # training time of this session, evaluations excluded
        rate = (n - self.steps0) / dt if dt > 0 else float('nan')
        eta = (self.cfg.steps - n) / rate if rate > 0 else float('nan')
        if self.n_evals and self.cfg.eval_every > 0:  # plus the evaluations still to come, at their mean cost
            evals_left = max(0, (self.cfg.steps - 1 - n) // self.cfg.eval_every) + 1
            eta += evals_left * self.eval_s / self.n_evals
        eps = self.pending
        self.pending = []
        row: dict[str, Any] = {'online_steps': n, 'wall_s': round(self.wall(), 1), 'steps_per_s': round(rate, 2),
                               'episodes': len(eps)}
        if eps:
            s = summarize(eps)
            row.update(return_mean=round(s['return_mean'], 2), route_completion=round(s['route_completion'], 2),
                       success_rate=round(s['success_rate'], 2))
        v = {**self.capture.values, **self.model.logger.name_to_value}   # dumped, and recorded since
        for k in ('approx_kl', 'explained_variance', 'value_loss', 'entropy_loss', 'loss', 'n_updates'):
            if f'train/{k}' in v:
                row[k] = float(v[f'train/{k}'])
        if getattr(self.model, 'exploration_rate', None) is not None and self.cfg.algo == 'dqn':
            row['exploration_rate'] = round(float(self.model.exploration_rate), 4)
        ep = (f'ep {len(eps):4d} ret {row["return_mean"]:7.1f} RC {row["route_completion"]:5.1f}% '
              f'SR {row["success_rate"]:5.1f}%' if eps else 'ep    0' + ' ' * 31)
        if self.cfg.algo == 'ppo':
            extra = (f'kl {row["approx_kl"]:.4f} ev {row["explained_variance"]:5.2f} upd {int(row["n_updates"])}'
                     if 'approx_kl' in row else 'no update yet')
        else:
            extra = f'eps {row["exploration_rate"]:.3f}' + (f' loss {row["loss"]:.4f}' if 'loss' in row else '')
        self.log(f'{self.cfg.algo} {n:>8d}/{self.cfg.steps} steps | {rate:6.1f} steps/s | ETA {_fmt_time(eta):>7} | '
                 f'{ep} | {extra} | eval {self.eval_s:.0f}s so far')
        path = self.out / 'train_log.csv'
        new = not path.exists()
        with open(path, 'a', newline='') as f:
            wr = csv.DictWriter(f, fieldnames=LOG_FIELDS, extrasaction='ignore')
            if new:
                wr.writeheader()
            wr.writerow(row)
        self.log_rows += 1
        add_scalars(self.tb, row, n, prefix='progress/', skip=('online_steps',))
        while self.next_log <= n:
            self.next_log += self.cfg.log_every

    def evaluate(self) -> None:
        n = int(self.model.num_timesteps)
        if n in self.evaluated_at:   # a resumed run passing a budget it evaluated before
            self._advance_eval(n)
            return
        t = time.time()
        rows, every = evaluate_policy_fn(policy_plan(self.model.policy, self.cfg.action_space),
                                         self.cfg.context_length, self.cfg.image_size, self.cfg.scenarios,
                                         self.cfg.eval_episodes, self.cfg.eval_seeds, self.cfg.eval_envs,
                                         log=self.log)
        self.eval_s += time.time() - t
        self.n_evals += 1
        for name, s in rows.items():
            self.curve.append({'online_steps': n, 'scenario': name, 'episodes': s['episodes'],
                               'success_rate': round(s['success_rate'], 3),
                               'route_completion': round(s['route_completion'], 3),
                               'infractions_per_km': round(s['infractions_per_km'], 3),
                               'return_mean': round(s['return_mean'], 3), 'return_std': round(s['return_std'], 3),
                               'wall_s': round(self.wall(), 1)})
            self.log(f'eval @ {n:>8d} ' + format_row(name, s))
            add_scalars(self.tb, {k: s[k] for k in ('success_rate', 'route_completion', 'infractions_per_km',
                                                    'return_mean', 'return_std')}, n, prefix=f'eval/{name}/')
        self.evaluated_at.add(n)
        atomic_write(self.out / 'curve.csv', lambda f: f.write(_csv_text(self.curve, CURVE_FIELDS)))
        with open(self.out / 'eval_episodes.jsonl', 'a') as f:
            for e in every:
                f.write(json.dumps({'online_steps': n, **e}) + '\n')
        self.eval_lines += len(every)
        c = self.cfg
        plot_curve(self.curve, self.out / 'curve.png',
                   f'{c.algo.upper()} {c.action_space}, {", ".join(c.scenarios)}, seed {c.seed}: deterministic eval, '
                   f'{c.eval_episodes} episodes x seeds {list(c.eval_seeds)} per scenario')
        self._advance_eval(n)

    def _advance_eval(self, n: int) -> None:
        if self.cfg.eval_every > 0:
            while self.next_eval <= n:
                self.next_eval += self.cfg.eval_every

    def mark_rollout_start(self) -> None:
        if self.cfg.algo == 'ppo':
            self.rollout_start = {'num_timesteps': int(self.model.num_timesteps),
                                  'episode_num': int(self.model._episode_num), 'env_state': self.env.get_state()}

    def checkpoint(self, at_rollout_start: bool = False) -> int:
        """Write the checkpoint -> the online steps it records. ``at_rollout_start`` (PPO, inside a
        rollout): the position of the rollout's start, so no collected-but-unlearned step is counted."""
        pos = self.rollout_start if at_rollout_start else None
        save_checkpoint(self.out / 'checkpoint.pt', self.cfg, self.model, self.env,
                        {'next_eval': int(self.next_eval), 'next_log': int(self.next_log),
                         'wall_s': float(self.wall()), 'written_at': int(self.model.num_timesteps),
                         'log_rows': self.log_rows, 'curve_rows': len(self.curve),
                         'eval_episode_lines': self.eval_lines}, position=pos)
        self.last_ckpt = time.time()
        return int(pos['num_timesteps']) if pos else int(self.model.num_timesteps)


class _Callback(BaseCallback):
    def __init__(self, run: _Run) -> None:
        super().__init__(verbose=0)
        self.run = run

    def _on_training_start(self) -> None:
        self.model.logger.output_formats.append(self.run.capture)

    def _on_rollout_start(self) -> None:
        r = self.run
        r.mark_rollout_start()
        if time.time() - r.last_ckpt >= 60.0 * r.cfg.checkpoint_minutes:
            r.checkpoint()

    def _on_step(self) -> bool:
        r = self.run
        n = int(self.model.num_timesteps)
        r.drain()
        if n >= r.next_log:
            r.progress()
        if r.cfg.eval_every > 0 and n >= r.next_eval and n < r.cfg.steps:
            r.evaluate()
        if r.rollout_start is not None and time.time() - r.last_ckpt >= 60.0 * r.cfg.checkpoint_minutes:
            r.checkpoint(at_rollout_start=True)   # PPO rollouts are long (16 384 steps with SB3's defaults)
        return not (r.stop.requested or n >= r.cfg.steps)


def train(cfg: BaselineConfig, out: str | Path, resume: bool = False, log: Callable[[str], None] = print,
          eval_at_start: bool = True) -> dict[str, Any]:
    """Train (or ``resume``) a baseline into ``out`` -> {'num_timesteps', 'stopped', 'final_eval' rows}.

    With ``resume`` the checkpoint's config is used for everything a model is built from
    (:attr:`BaselineConfig.MODEL_FIELDS`; a ``cfg`` that differs there is refused) and ``cfg``'s
    run settings (steps, evaluation, logging, device, threads) apply.
    """
    out = Path(out)
    ckpt_path = out / 'checkpoint.pt'
    data: dict[str, Any] | None = None
    if resume:
        data, stored = load_checkpoint(ckpt_path)
        stored = finalize_config(stored)
        changed = [k for k in BaselineConfig.MODEL_FIELDS if k not in ('hyperparams', 'cnn')
                   and getattr(cfg, k) != getattr(stored, k)]
        if cfg.cnn != 'auto' and cfg.cnn != stored.cnn:
            changed.append('cnn')
        missing = object()
        changed += [f'hyperparams.{k}' for k, v in sorted(cfg.hyperparams.items())
                    if stored.hyperparams.get(k, missing) != v]
        if changed:
            built = {k: getattr(stored, k) for k in BaselineConfig.MODEL_FIELDS if k != 'hyperparams'}
            raise SetupError(f'{ckpt_path}: --resume cannot change {changed} (the run was built with {built} '
                             f'and hyperparams {stored.hyperparams})')
        cfg = dataclasses.replace(stored, **{k: getattr(cfg, k) for k in (
            'steps', 'eval_every', 'eval_episodes', 'eval_seeds', 'eval_envs', 'checkpoint_minutes', 'log_every',
            'device', 'threads', 'tensorboard')})
    else:
        if ckpt_path.exists():
            raise SetupError(f'{ckpt_path} exists: continue it with --resume, or choose another --out')
        cfg = finalize_config(cfg)
    torch.set_num_threads(cfg.threads)
    device = resolve_device(cfg.device, SetupError)
    out.mkdir(parents=True, exist_ok=True)
    text = json.dumps({**cfg.to_dict(), 'sb3_version': _sb3_version(), 'torch_version': torch.__version__}, indent=1)
    atomic_write(out / 'config.json', lambda f: f.write(text.encode()))

    remove_stale_temps(out)   # what a killed run's writes left (SIGKILL)
    if data is not None:
        truncate_to_checkpoint(out, data)
    # resumed: TensorBoard drops what a killed run logged after the checkpoint was written
    tb = open_writer(out, cfg.tensorboard, '--no-tensorboard', error=SetupError,
                     purge_step=int(data['written_at']) + 1 if data is not None and 'written_at' in data else None)
    env = make_training_env(cfg)
    assert env.split == 'train'
    try:
        model = build_model(cfg, env, device)
        formats: list[KVWriter] = [CSVOutputFormat(str(out / f'sb3_progress{"_resumed" if resume else ""}.csv'))]
        if tb is not None:   # SB3's own records (rollout/, train/, time/) as TensorBoard scalars too
            formats.append(_TensorBoardFormat(tb))
        model.set_logger(Logger(str(out), formats))
        next_eval = 0 if eval_at_start else cfg.eval_every
        next_log = cfg.log_every
        wall_before = 0.0
        if data is not None:
            _load_state(model.policy, data['policy'], ckpt_path, 'policy')
            _load_state(model.policy.optimizer, data['optimizer'], ckpt_path, 'optimizer state')
            model.num_timesteps = int(data['num_timesteps'])
            model._n_updates = int(data.get('n_updates', 0))
            model._episode_num = int(data.get('episode_num', 0))
            if cfg.algo == 'dqn':
                model._n_calls = int(data.get('n_calls', 0))
                model.learning_starts = model.num_timesteps + int(cfg.hyperparams['learning_starts'])
            model._last_obs = env.set_state(data['env_state'])
            model._last_episode_starts = env._ep_steps == 0
            next_eval = int(data.get('next_eval', cfg.eval_every))
            next_log = int(data.get('next_log', cfg.log_every))
            wall_before = float(data.get('wall_s', 0.0))
            log(f'resumed {ckpt_path} at {model.num_timesteps} online steps')
        if cfg.eval_every > 0 and next_eval > 0:  # settings may have changed on resume
            next_eval = min(next_eval, (model.num_timesteps // cfg.eval_every + 1) * cfg.eval_every)
        with GracefulStop() as stop:
            run = _Run(cfg, out, model, env, stop, next_eval, next_log, wall_before, log, tb)
            n_params = sum(p.numel() for p in model.policy.parameters())
            log(f'{cfg.algo.upper()} {cfg.action_space} on {", ".join(cfg.scenarios)}: {cfg.n_envs} envs, '
                f'{cfg.image_size[0]}x{cfg.image_size[1]} x {cfg.context_length + 1} frames, {cfg.cnn} CNN, '
                f'{n_params / 1e6:.2f} M params, device {device}, {cfg.threads} thread(s); '
                f'{cfg.steps} online steps -> {out}')
            if cfg.algo == 'dqn':
                obs_bytes = int(np.prod(env.observation_space.shape))
                log(f'DQN replay buffer: {cfg.hyperparams["buffer_size"]} transitions x 2 observations x '
                    f'{obs_bytes} B = {2 * obs_bytes * cfg.hyperparams["buffer_size"] / 1e9:.1f} GB (allocated now)')
            if eval_at_start and model.num_timesteps == 0:
                run.evaluate()
            if model.num_timesteps < cfg.steps and not stop.requested:
                model.learn(total_timesteps=cfg.steps - model.num_timesteps, callback=_Callback(run),
                            reset_num_timesteps=data is None, log_interval=1)
            run.drain()
            if run.pending:
                run.progress()
            stopped = stop.requested
            saved = run.checkpoint(at_rollout_start=stopped)
            if stopped:
                log(f'train_sb3: stopped on {stop.name} at {model.num_timesteps} online steps; checkpoint at {saved} '
                    f'(PPO: the start of the rollout in progress): continue with --resume')
            elif int(model.num_timesteps) not in run.evaluated_at:
                run.evaluate()
                run.checkpoint()
        final = [r for r in run.curve if int(r['online_steps']) == int(model.num_timesteps)]
        log(f'done: {model.num_timesteps} online steps, {_fmt_time(run.wall())} of training wall time; '
            f'{out / "checkpoint.pt"}, curve.csv, curve.png')
        return {'num_timesteps': int(model.num_timesteps), 'stopped': stopped, 'final_eval': final, 'model': model}
    finally:
        env.close()
        if tb is not None:
            tb.close()


def _sb3_version() -> str:
    import stable_baselines3
    return stable_baselines3.__version__


# ------------------------------------------------------------------------------------------ CLI
def _parse_hp(items: Sequence[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        if '=' not in item:
            raise SetupError(f'--hp takes KEY=VALUE, got {item!r}')
        k, v = item.split('=', 1)
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v
    return out


_HP_FLAGS = {  # flag dest -> (SB3 argument, type, algos)
    'learning_rate': ('learning_rate', float, 'ppo dqn'), 'gamma': ('gamma', float, 'ppo dqn'),
    'batch_size': ('batch_size', int, 'ppo dqn'), 'n_steps': ('n_steps', int, 'ppo: steps per env per rollout; dqn: n-step returns'),
    'n_epochs': ('n_epochs', int, 'ppo'), 'gae_lambda': ('gae_lambda', float, 'ppo'),
    'clip_range': ('clip_range', float, 'ppo'), 'ent_coef': ('ent_coef', float, 'ppo'),
    'buffer_size': ('buffer_size', int, 'dqn'), 'learning_starts': ('learning_starts', int, 'dqn'),
    'train_freq': ('train_freq', int, 'dqn'), 'target_update_interval': ('target_update_interval', int, 'dqn'),
    'exploration_fraction': ('exploration_fraction', float, 'dqn'),
    'exploration_final_eps': ('exploration_final_eps', float, 'dqn'),
}


def _build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='python -m i2d_policy.sb3_baselines', description=__doc__.split('\n\n')[0])
    sub = ap.add_subparsers(dest='command', required=True)
    d = BaselineConfig()
    t = sub.add_parser('train', help='train PPO or DQN in the simulator (SB3 defaults unless a flag says otherwise)',
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    t.add_argument('--out', type=Path, required=True, help='run folder (config.json, checkpoint.pt, curve.csv, ...)')
    t.add_argument('--resume', action='store_true', help='continue OUT/checkpoint.pt (its model settings are kept)')
    t.add_argument('--algo', choices=tuple(ALGOS), default=None, help=f'default {d.algo}')
    t.add_argument('--action-space', choices=ACTION_KINDS, default=None,
                   help=f'discrete: Discrete(11) constant-slope plans; multidiscrete: MultiDiscrete([11]*9), PPO only '
                        f'(default {d.action_space})')
    t.add_argument('--scenarios', nargs='+', default=None, help=f'default {" ".join(d.scenarios)}')
    t.add_argument('--steps', type=int, default=None, help=f'online policy steps (default {d.steps})')
    t.add_argument('--seed', type=int, default=None, help=f'default {d.seed}')
    t.add_argument('--envs', type=int, default=None, help=f'parallel sub-envs (default {d.n_envs})')
    t.add_argument('--image-size', type=int, nargs=2, metavar=('H', 'W'), default=None,
                   help=f'frame size (default {d.image_size[0]} {d.image_size[1]})')
    t.add_argument('--context-length', type=int, default=None, help=f'P, frames = P+1 (default {d.context_length})')
    t.add_argument('--reward-scale', type=float, default=None, help=f'default {d.reward_scale}')
    t.add_argument('--cnn', choices=CNNS, default=None, help='features extractor (default auto: NatureCNN from 36x36)')
    t.add_argument('--eval-every', type=int, default=None, help=f'online steps (default {d.eval_every}; 0: end only)')
    t.add_argument('--eval-episodes', type=int, default=None,
                   help=f'per scenario and seed (default {d.eval_episodes})')
    t.add_argument('--eval-seeds', type=int, nargs='+', default=None,
                   help=f'default {" ".join(map(str, d.eval_seeds))}')
    t.add_argument('--eval-envs', type=int, default=None, help=f'default {d.eval_envs}')
    t.add_argument('--no-eval-at-start', action='store_true', help='skip the evaluation of the untrained policy')
    t.add_argument('--checkpoint-minutes', type=float, default=None, help=f'default {d.checkpoint_minutes}')
    t.add_argument('--log-every', type=int, default=None, help=f'online steps per progress line (default {d.log_every})')
    t.add_argument('--device', default=None, help="'auto' (cuda if available), 'cpu', 'cuda'")
    t.add_argument('--threads', type=int, default=None, help=f'torch CPU threads (default {d.threads})')
    t.add_argument('--no-tensorboard', action='store_true',
                   help='write no TensorBoard events (default: OUT/tb; tensorboard --logdir runs/ shows them)')
    for dest, (name, typ, algos) in _HP_FLAGS.items():
        t.add_argument('--' + dest.replace('_', '-'), dest=dest, type=typ, default=None,
                       help=f'SB3 {name} ({algos.upper()}; default: SB3\'s)')
    t.add_argument('--hp', action='append', default=[], metavar='KEY=VALUE',
                   help='any other scalar SB3 constructor argument, VALUE as JSON (repeatable)')

    e = sub.add_parser('evaluate', help='deterministic evaluation on the eval split (paper metrics)')
    e.add_argument('model', type=Path, help='a run folder or its checkpoint.pt')
    e.add_argument('--scenarios', nargs='+', default=None, help="default: the model's training scenarios")
    e.add_argument('--episodes', type=int, default=16, help='per scenario and seed')
    e.add_argument('--seeds', type=int, nargs='+', default=[12345], help='run_episodes seeds (eval split)')
    e.add_argument('--envs', type=int, default=8)
    e.add_argument('--threads', type=int, default=1)
    e.add_argument('--device', default='cpu')
    e.add_argument('--out', type=Path, default=None, help='write eval.json here')
    return ap


def _config_from_args(args: argparse.Namespace) -> tuple[BaselineConfig, set[str]]:
    """The config the flags ask for, and the names of the fields set explicitly."""
    given: dict[str, Any] = {}
    for flag, fld in (('algo', 'algo'), ('action_space', 'action_space'), ('scenarios', 'scenarios'),
                      ('steps', 'steps'), ('seed', 'seed'), ('envs', 'n_envs'), ('image_size', 'image_size'),
                      ('context_length', 'context_length'), ('reward_scale', 'reward_scale'), ('cnn', 'cnn'),
                      ('eval_every', 'eval_every'), ('eval_episodes', 'eval_episodes'),
                      ('eval_seeds', 'eval_seeds'), ('eval_envs', 'eval_envs'),
                      ('checkpoint_minutes', 'checkpoint_minutes'), ('log_every', 'log_every'),
                      ('device', 'device'), ('threads', 'threads')):
        v = getattr(args, flag)
        if v is not None:
            given[fld] = v
    hp = _parse_hp(args.hp)
    for dest, (name, _, algos) in _HP_FLAGS.items():
        v = getattr(args, dest)
        if v is not None:
            hp[name] = v
    if hp:
        given['hyperparams'] = hp
    if args.no_tensorboard:
        given['tensorboard'] = False
    return BaselineConfig(**given), set(given)


def _main_train(args: argparse.Namespace) -> int:
    cfg, given = _config_from_args(args)
    if args.resume:
        try:
            _, stored = load_checkpoint(args.out / 'checkpoint.pt')
        except FileNotFoundError as exc:
            raise SetupError(str(exc)) from exc
        # model settings not given on the command line come from the checkpoint (train() refuses
        # the given ones that differ; hyperparams: only the flags given are compared)
        cfg = dataclasses.replace(cfg, **{k: getattr(stored, k) for k in BaselineConfig.MODEL_FIELDS
                                          if k not in given and k != 'hyperparams'})
    train(cfg, args.out, resume=args.resume, eval_at_start=not args.no_eval_at_start)
    return 0


def _main_evaluate(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    device = resolve_device(args.device, SetupError)
    plan, p, size = sb3_plan(args.model, device)
    _, cfg = load_checkpoint(args.model)
    scenarios = tuple(args.scenarios or cfg.scenarios)
    SimEnvConfig(scenarios=scenarios)
    print(f'{cfg.algo.upper()} {cfg.action_space} ({args.model}): {args.episodes} episodes x seeds {args.seeds} '
          f'per scenario, eval split, deterministic')
    rows, every = evaluate_policy_fn(plan, p, size, scenarios, args.episodes, args.seeds, args.envs, log=print)
    for name, s in rows.items():
        print(format_row(name, s))
    if args.out is not None:
        text = json.dumps({'model': str(args.model), 'config': cfg.to_dict(), 'scenarios': list(scenarios),
                           'episodes': args.episodes, 'seeds': args.seeds, 'rows': rows, 'episodes_list': every},
                          indent=1)
        atomic_write(Path(args.out) / 'eval.json', lambda f: f.write(text.encode()))
        print(f'wrote {Path(args.out) / "eval.json"}')
    return 0


@entry_point('train_sb3')
def main(argv: list[str] | None = None) -> int:
    """Exit codes: 0 done, 2 a usage / setup error, 130 / 143 stopped by SIGINT / SIGTERM (train: with
    a checkpoint to --resume)."""
    args = _build_parser().parse_args(argv)
    try:
        return _main_train(args) if args.command == 'train' else _main_evaluate(args)
    except (SetupError, FileNotFoundError, KeyError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f'sb3_baselines: {msg}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
