"""The environment interface the DPA's PPO trainer talks to, and its simulator implementation.

The trainer (:mod:`i2d_policy.train_dpa`) only sees this small batched protocol, so the same loop
runs later inside the world model's imagination (DIAMOND's ``WorldModelEnv`` habit: the RL code
cannot tell imagination from the simulator).

The protocol (:class:`PolicyEnv`), for ``N`` parallel sub-environments::

    obs = env.reset(seed)                         # (N, P+1, 3, h, w) uint8, oldest frame first
    obs, reward, terminated, truncated, info = env.step(bins)   # bins (N, H) int

- One ``step`` is one POLICY step: each sub-env executes the plan it was given (``H`` dY bins of
  :mod:`i2d_policy.actions`, ``dX`` = 1 m each) for one policy step, and returns the reward of that
  step (for the simulator: the sum of its ticks' rewards, NOTES.md section 5).
- ``obs`` is the frame context of the state encoder: the ``P+1`` most recent frames, ONE POLICY
  STEP APART (the world model's frame spacing), oldest first. At an episode's start the window is
  padded by repeating its first frame.
- Vector-env semantics with automatic reset (the Stable-Baselines3 convention, not gymnasium 1.x's
  "next step" one): where ``terminated[i] or truncated[i]``, sub-env ``i`` has already been reset
  and ``obs[i]`` is the FIRST observation of its next episode; the last observation of the episode
  that ended is ``info['final_obs'][i]`` (bootstrap a truncated episode's value from it) and its
  metrics are ``info['episode'][i]`` (an :class:`~i2d_sim_bridge.metrics.EpisodeResult`; None
  where nothing ended).
- ``terminated``: the episode ended in a way that has no future (collision, off-road): no
  bootstrap. ``truncated``: it was cut (route complete, time limit): bootstrap from
  ``final_obs``.
- Torch tensors on the CPU come out (obs uint8, reward float32, flags bool); bins may be a torch
  tensor or a numpy array.
- Determinism: ``reset(seed)`` fixes every sub-env's sequence of episodes (scenario and episode
  seed of its j-th episode are a function of (seed, rank, i, j) only), and the same bins give the
  same observations and rewards.

:class:`SimPolicyEnv` implements it with ``N`` in-process :class:`~i2d_sim_bridge.driving_env.
DrivingEnv` simulators, each driven by a :class:`~i2d_control.path_tracking.PathFollower` (the
stack's own PID follower, as in the ROS graph): one policy step follows the plan for
``ticks_per_policy_step`` ticks of 0.05 s (stopping early when the episode ends), with the plan's
FIRST dY as the reward's |dY| term. It renders only the frames it keeps (the last tick of a step).
Its :meth:`SimPolicyEnv.get_state` / :meth:`SimPolicyEnv.set_state` snapshot the sub-envs as plain
data (episode seeds and the plans executed so far) and restore them by replaying, which is what
makes a resumed training run continue exactly. :meth:`SimPolicyEnv.driving_state` reads the
simulator's ground truth for the current observations (:func:`driving_state_labels`): the
targets of the state encoder's optional supervised pretraining, never a policy input.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, Sequence

import numpy as np
import torch

from i2d_control.path_tracking import FollowerConfig, PathFollower
from i2d_sim_bridge.camera import CameraConfig
from i2d_sim_bridge.driving_env import DrivingEnv, EnvConfig, TickStatus
from i2d_sim_bridge.metrics import EpisodeResult
from i2d_sim_bridge.scenarios import get_scenario

from .actions import DEFAULT_ACTION_SPACE, ActionSpace
from .rule_planner import RulePlanner

__all__ = ['PolicyEnv', 'SimEnvConfig', 'SimPolicyEnv', 'episode_schedule', 'SPLITS', 'check_split', 'check_training_episodes', 'driving_state_labels',
           'DRIVING_STATE_LABELS']

DRIVING_STATE_LABELS = ('lane_offset', 'heading_error', 'room_left', 'room_ego', 'room_right',
                        'left_lane_exists', 'right_lane_exists', 'road_position')
"""Names of :func:`driving_state_labels`' columns."""

ROOM_SCALE = 30.0
"""Room ahead is clipped to [0, ROOM_SCALE] m and divided by it (beyond 30 m nothing is urgent at 7 km/h)."""

_LANE_GEOMETRY = RulePlanner()


def driving_state_labels(status: TickStatus, traffic: np.ndarray) -> np.ndarray:
    """Ground truth of one state as 8 numbers of order 1 (names in ``DRIVING_STATE_LABELS``).

    lane offset / lane width; heading error / 0.2 rad; the room ahead (bumper to bumper) in the
    lane to the left, the ego's lane and the lane to the right, clipped to 30 m and divided by it
    (0 where the lane does not exist, 1 when nothing is ahead); whether a left / right lane exists;
    the position across the road, 0 at the left edge of the lanes and 1 at the right edge (unlike
    the lane offset it does not jump when the ego crosses a lane line, and it says how near the
    road's edge the ego is).
    ``traffic``: (N, 5) poses in base_link (``DrivingEnv.traffic_in_base_link``). PRIVILEGED: what
    a state encoder should be able to read from the frames; used only as pretraining targets.
    """
    width = float(status.lane_width)
    rooms = _LANE_GEOMETRY.lane_rooms(status.lane_index, status.lane_count, width, status.lane_offset,
                                      status.heading_error, traffic)
    exists = ~np.isnan(rooms)
    rooms = np.where(exists, np.clip(np.nan_to_num(rooms, nan=0.0, posinf=ROOM_SCALE), 0.0, ROOM_SCALE)
                     / ROOM_SCALE, 0.0)
    across = (status.lane_index + 0.5) * width - status.lane_offset   # from the lanes' left edge, m
    return np.array([status.lane_offset / width, status.heading_error / 0.2, *rooms,
                     float(exists[0]), float(exists[2]), across / (status.lane_count * width)], dtype=np.float32)


class PolicyEnv(Protocol):
    """What the PPO trainer needs from an environment (see the module docstring)."""

    n_envs: int
    """N, the number of parallel sub-environments."""
    action_space: ActionSpace
    """The plan's discretisation (H steps, n_bins dY bins)."""
    obs_shape: tuple[int, int, int, int]
    """(P+1, 3, h, w) of one observation."""

    def reset(self, seed: int | None = None) -> torch.Tensor:
        """Start every sub-env's first episode -> obs (N, P+1, 3, h, w) uint8."""
        ...

    def step(self, bins: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, dict[str, Any]]:
        """Execute (N, H) plans for one policy step -> (obs, reward (N,), terminated (N,), truncated (N,), info)."""
        ...


@dataclass
class SimEnvConfig:
    """The simulator side of the policy environment."""

    scenarios: tuple[str, ...] = ('test_traffic',)
    """Scenarios the episodes are drawn from (seeded, uniformly)."""
    sim: EnvConfig = field(default_factory=EnvConfig)
    """The DrivingEnv: camera (set its width/height to the encoder's image_size), reward, ticks_per_policy_step."""
    follower: FollowerConfig = field(default_factory=FollowerConfig)
    """The PID path follower that executes the plans (the stack's defaults: 7 km/h)."""

    def __post_init__(self) -> None:
        if isinstance(self.scenarios, str):
            self.scenarios = (self.scenarios,)
        self.scenarios = tuple(self.scenarios)
        if not self.scenarios:
            raise ValueError('need at least one scenario')
        for name in self.scenarios:
            get_scenario(name)  # KeyError listing the known names

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width) of the frames."""
        return self.sim.camera.height, self.sim.camera.width

    @classmethod
    def with_camera(cls, height: int, width: int, **kw: Any) -> 'SimEnvConfig':
        """A config whose camera renders (height, width) frames."""
        return cls(sim=EnvConfig(camera=CameraConfig(width=width, height=height)), **kw)


SPLITS = ('train', 'eval')
"""The two disjoint seed spaces of episode starts: training episodes get even episode seeds,
evaluation episodes odd ones, so no training run can ever drive an evaluation start."""


def check_split(split: str) -> str:
    if split not in SPLITS:
        raise ValueError(f'split must be one of {SPLITS}, got {split!r}')
    return split


def check_training_episodes(episodes: Sequence[Any]) -> None:
    """Raise ValueError if any of ``episodes`` (EpisodeResults, or anything with ``.seed``) started
    from the evaluation seed space: trainers call it on every episode they learn from."""
    bad = [int(e.seed) for e in episodes if int(e.seed) % 2 == 1]
    if bad:
        raise ValueError(f'refusing to train on evaluation starts (odd episode seeds {bad[:5]}): '
                         "training environments must use split='train'")


def episode_schedule(seed: int, rank: int, env_index: int, episode: int,
                     n_scenarios: int, split: str = 'train') -> tuple[int, int]:
    """(scenario index, episode seed) of sub-env ``env_index``'s ``episode``-th episode.

    A pure function of its arguments (numpy SeedSequence hashing), so any episode can be
    reproduced, and different seeds, ranks and sub-envs get unrelated episodes. The episode seed's
    parity is the split (:data:`SPLITS`): even for 'train', odd for 'eval', disjoint by construction.
    """
    check_split(split)
    ss = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(rank), int(env_index), int(episode)])
    words = ss.generate_state(2)
    return int(words[0] % n_scenarios), int(words[1] & 0x7FFFFFFE) | (1 if split == 'eval' else 0)


class _SubEnv:
    """One DrivingEnv + follower + the frame window and the replay log of its current episode."""

    def __init__(self, sim: EnvConfig, follower: FollowerConfig, first_scenario: str) -> None:
        self.env = DrivingEnv(sim, first_scenario)
        self.follower = PathFollower(follower)
        self.window: list[np.ndarray] = []
        self.episode = -1          # index of the current episode in this sub-env's schedule
        self.scenario = first_scenario
        self.episode_seed = 0
        self.plans: list[list[int]] = []   # bins executed so far this episode (for replay)
        self.last_status: TickStatus | None = None


class SimPolicyEnv:
    """``N`` in-process DrivingEnvs behind the :class:`PolicyEnv` protocol (module docstring).

    Args:
        n_envs: N parallel sub-environments.
        scenarios: names the episodes are drawn from (overrides ``config.scenarios`` when given).
        config: simulator, camera and follower settings.
        context_length: P; observations hold P+1 frames.
        action_space: must match the policy's.
        rank: offsets the episode schedule (data-parallel ranks collect different episodes).
        split: 'train' (even episode seeds) or 'eval' (odd): the seed space of the starts
            (:data:`SPLITS`); trainers use 'train' and refuse anything else.
    """

    def __init__(self, n_envs: int, scenarios: Sequence[str] | str | None = None,
                 config: SimEnvConfig | None = None, context_length: int = 5,
                 action_space: ActionSpace = DEFAULT_ACTION_SPACE, rank: int = 0,
                 split: str = 'train') -> None:
        self.split = check_split(split)
        if n_envs < 1:
            raise ValueError(f'n_envs must be >= 1, got {n_envs}')
        if context_length < 0:
            raise ValueError(f'context_length must be >= 0, got {context_length}')
        cfg = config or SimEnvConfig()
        if scenarios is not None:
            cfg = SimEnvConfig(scenarios=scenarios, sim=cfg.sim, follower=cfg.follower)
        self.config = cfg
        self.n_envs = int(n_envs)
        self.context_length = int(context_length)
        self.action_space = action_space
        self.rank = int(rank)
        h, w = cfg.image_size
        self.obs_shape = (self.context_length + 1, 3, h, w)
        self.ticks_per_step = cfg.sim.ticks_per_policy_step
        self.dt = cfg.sim.dt
        self._seed = 0
        self._subs = [_SubEnv(cfg.sim, cfg.follower, cfg.scenarios[0]) for _ in range(self.n_envs)]
        self.total_ticks = 0
        """Simulator ticks run since construction (replays included), for throughput logs."""

    # ------------------------------------------------------------------ episodes
    def _start_episode(self, i: int, episode: int) -> np.ndarray:
        sub = self._subs[i]
        k, ep_seed = episode_schedule(self._seed, self.rank, i, episode, len(self.config.scenarios), self.split)
        sub.episode, sub.scenario, sub.episode_seed = episode, self.config.scenarios[k], ep_seed
        frame, status = sub.env.reset(sub.scenario, seed=ep_seed)
        sub.follower.reset()
        sub.window = [frame] * (self.context_length + 1)
        sub.plans = []
        sub.last_status = status
        return frame

    def _obs(self, i: int) -> np.ndarray:
        return np.stack(self._subs[i].window)  # (P+1, h, w, 3)

    @staticmethod
    def _to_chw(obs: np.ndarray) -> torch.Tensor:
        """(N, P+1, h, w, 3) uint8 -> torch (N, P+1, 3, h, w) uint8."""
        return torch.from_numpy(np.ascontiguousarray(obs.transpose(0, 1, 4, 2, 3)))

    def reset(self, seed: int | None = None) -> torch.Tensor:
        """Start episode 0 of every sub-env's schedule for ``seed`` -> obs (N, P+1, 3, h, w) uint8."""
        if seed is not None:
            self._seed = int(seed)
        for i in range(self.n_envs):
            self._start_episode(i, 0)
        return self._to_chw(np.stack([self._obs(i) for i in range(self.n_envs)]))

    # ---------------------------------------------------------------------- step
    def _check_bins(self, bins: Any) -> np.ndarray:
        if isinstance(bins, torch.Tensor):
            bins = bins.detach().cpu().numpy()
        arr = np.asarray(bins)
        a = self.action_space
        if arr.shape != (self.n_envs, a.horizon):
            raise ValueError(f'bins must be ({self.n_envs}, {a.horizon}), got {arr.shape}')
        a.bins_to_dy(arr)  # raises ValueError on non-integer or out-of-range bins
        return arr.astype(np.int64)

    def _run_plan(self, i: int, bins: np.ndarray) -> tuple[float, TickStatus, int]:
        """Follow one plan for a policy step: (sum of tick rewards, last status, ticks run)."""
        sub = self._subs[i]
        env, follower, a = sub.env, sub.follower, self.action_space
        dy = a.bins_to_dy(bins)
        points = a.dy_to_waypoints(dy)   # (H, 2) in the base_link at the planning instant
        e = env.ego
        pose_at_plan = (e.x, e.y, e.yaw)
        delta_y = float(dy[0])
        total, ticks = 0.0, 0
        status = sub.last_status
        for _ in range(self.ticks_per_step):
            e = env.ego
            speed_cmd, yaw_rate_cmd = follower.follow_plan(points, pose_at_plan, (e.x, e.y, e.yaw),
                                                           e.speed, self.dt)
            _, status = env.step(speed_cmd, yaw_rate_cmd, delta_y, render=False)
            total += status.reward
            ticks += 1
            if status.terminated or status.truncated:
                break
        self.total_ticks += ticks
        sub.plans.append([int(b) for b in bins])
        sub.last_status = status
        sub.window = sub.window[1:] + [env.render()]
        return total, status, ticks

    def step(self, bins: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, dict[str, Any]]:
        """One policy step of every sub-env under its (H,) plan; see the module docstring.

        info: ``final_obs`` (N, P+1, 3, h, w) uint8 (the last window of the episodes that ended,
        zeros elsewhere), ``episode`` (list of N EpisodeResult or None), ``ticks`` (N,) int64
        ticks run, ``route_completion`` (N,) float32 and ``end_reason`` (N strings) of the step's
        last tick (before any reset).
        """
        bins = self._check_bins(bins)
        n = self.n_envs
        obs = np.empty((n,) + (self.context_length + 1,) + self.config.image_size + (3,), np.uint8)
        final_obs = np.zeros_like(obs)
        reward = np.zeros(n, np.float32)
        terminated = np.zeros(n, bool)
        truncated = np.zeros(n, bool)
        ticks = np.zeros(n, np.int64)
        rc = np.zeros(n, np.float32)
        reasons: list[str] = []
        episodes: list[EpisodeResult | None] = [None] * n
        for i in range(n):
            total, status, ticks[i] = self._run_plan(i, bins[i])
            reward[i] = total
            terminated[i], truncated[i] = status.terminated, status.truncated
            rc[i] = status.route_completion
            reasons.append(status.end_reason)
            if status.terminated or status.truncated:
                sub = self._subs[i]
                final_obs[i] = self._obs(i)
                episodes[i] = EpisodeResult.from_status(status, seed=sub.episode_seed)
                self._start_episode(i, sub.episode + 1)
            obs[i] = self._obs(i)
        info = {'final_obs': self._to_chw(final_obs), 'episode': episodes,
                'ticks': torch.from_numpy(ticks), 'route_completion': torch.from_numpy(rc),
                'end_reason': reasons}
        return (self._to_chw(obs), torch.from_numpy(reward), torch.from_numpy(terminated),
                torch.from_numpy(truncated), info)

    def ground_truth(self) -> list[tuple[TickStatus, np.ndarray]]:
        """Per sub-env, PRIVILEGED: the status of its current observation's tick and the other cars
        in base_link ((M, 5), ``DrivingEnv.traffic_in_base_link``). For pretraining targets and the
        privileged reference planner only, never a policy input."""
        return [(s.last_status, s.env.traffic_in_base_link()) for s in self._subs]

    def driving_state(self) -> torch.Tensor:
        """(N, 8) float32 :func:`driving_state_labels` of each sub-env's current observation
        (PRIVILEGED ground truth, for encoder pretraining targets only)."""
        return torch.from_numpy(np.stack([driving_state_labels(st, tr) for st, tr in self.ground_truth()]))

    # -------------------------------------------------------------- snapshots
    def get_state(self) -> dict[str, Any]:
        """The sub-envs' positions as plain data: the schedule seed and, per sub-env, its episode
        index and the plans executed so far in it (ints only; torch.load(weights_only=True) safe)."""
        return {'seed': self._seed, 'rank': self.rank, 'n_envs': self.n_envs, 'split': self.split,
                'episodes': [s.episode for s in self._subs],
                'plans': [[list(p) for p in s.plans] for s in self._subs]}

    def set_state(self, state: dict[str, Any]) -> torch.Tensor:
        """Restore :meth:`get_state` by resetting each sub-env to its episode and replaying its
        plans (the simulator and the follower are deterministic) -> the current obs."""
        if int(state['n_envs']) != self.n_envs or int(state['rank']) != self.rank:
            raise ValueError(f"env state is for n_envs={state['n_envs']}, rank={state['rank']}; this env "
                             f'has n_envs={self.n_envs}, rank={self.rank}')
        if state.get('split', 'train') != self.split:
            raise ValueError(f"env state is for split {state.get('split', 'train')!r}, this env is {self.split!r}")
        self._seed = int(state['seed'])
        for i, (episode, plans) in enumerate(zip(state['episodes'], state['plans'])):
            self._start_episode(i, int(episode))
            for plan in plans:
                _, status, _ = self._run_plan(i, np.asarray(plan, dtype=np.int64))
                if status.terminated or status.truncated:
                    raise ValueError(f'replaying sub-env {i} ended its episode early: the simulator '
                                     'or the follower is not the one that made this state')
        return self._to_chw(np.stack([self._obs(i) for i in range(self.n_envs)]))

    def close(self) -> None:
        for s in self._subs:
            s.env.close()

    def __enter__(self) -> 'SimPolicyEnv':
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
