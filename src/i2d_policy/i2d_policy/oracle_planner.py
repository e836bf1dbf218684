"""A privileged oracle planner that searches plan sequences with the simulator itself.

PRIVILEGED, like :mod:`i2d_policy.rule_planner`: it reads the simulator's state (and copies of the
simulator), not pixels. It asks "can this start be won at all with this action space, this
follower and an ego that cannot brake?", so it bounds what a planner can score. Its numbers are
never a learned policy's.

Every policy step, for each sub-env, :class:`OraclePlanner`:

1. **Forecasts the traffic** (:class:`TrafficForecast`): a copy of the road WITHOUT the ego,
   stepped with highway-env's own IDM (and the env's end-of-road drop) to the route's end, one
   sample every ``sample_ticks`` ticks; built at the episode's first decision, then only read.
   The ego at 7 km/h is faster than every car, so it only ever becomes the front vehicle of cars
   it has passed: the cars still ahead of it move exactly as without it. The forecast is exact
   for every car the ego can still run into (a test checks it against the real env).
2. **Values lanes with a lane model** (:func:`lane_survival`): on the forecast, the longest the
   ego can drive on, to the route's end, when it may stay in a lane or change to an adjacent one,
   a lane change taking the times measured in this simulator with this follower
   (:func:`lane_change_profile`: the front of the body enters the new lane seconds before the
   rear does). Two versions: a conservative one (0.6 m and 0.25 m margins) and an optimistic one
   (no margins) that ranks the options when the conservative one finds no way through.
3. **Quiet steps**: when no car of the lanes that the lane model's choice touches can come
   within reach during the lookahead (:meth:`OraclePlanner._quiet`), nothing can happen that the
   model does not know; the plan is the lane model's choice (keep the lane unless heading for
   another lane survives longer), and no simulator copy is made.
4. **Otherwise simulates candidate plan sequences** for ``lookahead`` policy steps on copies of
   the simulator (:func:`clone_env`: the real road's vehicles within a window around the ego
   copied, their IDM leaders included; the stack's PID follower copied; the same 10-tick loop as
   ``SimPolicyEnv._run_plan``, :func:`simulate_plan`), each replanning from the copy's own state:
   head for the ego's lane / the lane to the left / right (in the order of the lane model's
   values), then the rule planner's closed loop, then (only when every one of those crashes
   inside the lookahead) constant-bin plans. Best first: it stops at the first candidate that
   survives the lookahead and whose leaf the lane model values as high as the root (within
   ``accept_tolerance``); else it takes the best by (survival, the env's summed reward over the
   simulated steps: progress, +1 alive, -|dY|). ``exhaustive=True`` simulates every candidate
   (and lane changes delayed by ``delays`` steps) and takes the best.
5. Executes the FIRST plan of the chosen sequence, and replans at the next policy step.

The real environment is never stepped or modified by the search (tests check that an episode
driven by the oracle is the replay of its plans, step for step). ``oracle_plans`` has the
signature of :func:`i2d_policy.evaluate_policy.rule_plans`. :func:`start_report` runs the lane
model over a whole episode from its start: which starts no lane-level strategy can win, and the
cars that close the road. The CLI (``docs/oracle.md``)::

    python -m i2d_policy.oracle_planner --scenarios day_straight test_traffic --episodes 4 --seeds 1 2 3
    python -m i2d_policy.oracle_planner --analyse --scenarios day_straight --episodes 8 --seeds 1
"""
from __future__ import annotations

import argparse
import collections
import copy
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np
import torch

from i2d_common.graceful_stop import entry_point
from i2d_control.path_tracking import PathFollower
from i2d_sim_bridge.driving_env import DrivingEnv, TickStatus
from i2d_sim_bridge.metrics import summarize

from .actions import DEFAULT_ACTION_SPACE, ActionSpace
from .policy_env import SimEnvConfig, SimPolicyEnv
from .rule_planner import RulePlanner

__all__ = ['OracleConfig', 'OraclePlanner', 'TrafficForecast', 'clone_env', 'simulate_plan',
           'lane_bins', 'lane_survival', 'lane_change_profile', 'LaneChange', 'oracle_plans', 'eval_starts',
           'start_report', 'main']

CAR_LENGTH = 5.0
"""highway-env's vehicle length (ego and traffic) [m]."""
CAR_WIDTH = 2.0
"""highway-env's vehicle width [m]."""


@dataclass
class OracleConfig:
    """The oracle's search (see the module docstring)."""

    lookahead: int = 6
    """Policy steps (~1 m each) every candidate sequence is simulated for."""
    delays: tuple[int, ...] = (0, 3)
    """exhaustive only: lane-change candidates that keep the current lane for these many steps first."""
    include_rule: bool = True
    """Also simulate the rule planner's closed loop (a copy of this episode's RulePlanner)."""
    emergency_bins: tuple[int, ...] = (0, 10)
    """Constant-bin plans tried only when every other candidate crashes inside the lookahead."""
    lateral_gain: float = 0.5
    """Lane-target plans remove this fraction of the lateral error to the lane centre per 1 m step."""
    tail: bool = True
    """Value surviving leaves with the lane-level reachability model; False: the simulated steps only."""
    tail_horizon: float | None = None
    """Seconds past the leaf the lane model looks (its survival is capped there); None: to the
    route's end."""
    sample_ticks: int = 5
    """Ticks between two forecast samples (the lane model's time step is sample_ticks * dt)."""
    clearance: float = 5.6
    """Lane model: a car and the ego in one lane touch when their centres are closer than this
    along the road [m] (one car length, plus margin)."""
    lateral_margin: float = 0.25
    """Lane model: a car occupies its lane's centre +- (width / 2 + this) across the road [m]."""
    optimistic_clearance: float = 5.0
    """The optimistic lane model (ranks the candidates when the conservative one finds no way
    through): clearance of exactly one car length ..."""
    optimistic_margin: float = 0.0
    """... and car zones of exactly the car's width."""
    cull_behind: float = 12.0
    """Simulator copies keep the vehicles from this far behind the ego along the road [m] ..."""
    cull_ahead: float = 60.0
    """... to this far ahead (their IDM leaders included; beyond that none can matter in the lookahead)."""
    reach_margin: float = 2.0
    """A car is 'in reach' (the simulator copies are needed) if, over the lookahead, it comes within
    clearance + this of the ego along the road in a lane the ego's candidates can touch [m]."""
    quiet_fast_path: bool = True
    """Decide by the lane model alone when no car is in reach (no simulator copies)."""
    exhaustive: bool = False
    """Simulate every candidate (and the delayed lane changes) and take the best; False: best
    first, stop at the first candidate whose simulated survival is within accept_tolerance of the
    lane model's best from the root."""
    accept_tolerance: float = 0.25
    """[s] (one lane-model step by default)."""

    def __post_init__(self) -> None:
        self.delays = tuple(int(d) for d in self.delays)
        self.emergency_bins = tuple(int(b) for b in self.emergency_bins)
        if self.lookahead < 1:
            raise ValueError(f'lookahead must be >= 1, got {self.lookahead}')
        if any(not 0 <= d < self.lookahead for d in self.delays):
            raise ValueError(f'delays must be in [0, lookahead), got {self.delays}')
        if not 0.0 < self.lateral_gain <= 1.0:
            raise ValueError(f'lateral_gain must be in (0, 1], got {self.lateral_gain}')
        if self.sample_ticks < 1 or (self.tail_horizon is not None and self.tail_horizon <= 0):
            raise ValueError('sample_ticks must be >= 1 and tail_horizon > 0')


# ------------------------------------------------------------------ simulator copies
def _copy_vehicle(v: Any, road: Any) -> Any:
    """A copy of a highway-env vehicle on ``road``: its containers copied, its lane objects shared."""
    c = copy.copy(v)
    for k, val in v.__dict__.items():
        if isinstance(val, np.ndarray):
            setattr(c, k, val.copy())
        elif isinstance(val, (list, dict, collections.deque)):
            setattr(c, k, copy.copy(val))
    c.road = road
    return c


def _road_s(env: DrivingEnv, vehicles: Sequence[Any]) -> np.ndarray:
    """Arc length along the road's centre line of each vehicle."""
    pos = np.array([v.position for v in vehicles], dtype=np.float64).reshape(-1, 2)
    return env.road_geometry.locate(pos[:, 0], -pos[:, 1])[0]


def clone_env(env: DrivingEnv, window: tuple[float, float] | None = None,
              with_ego: bool = True) -> DrivingEnv:
    """A copy of ``env`` (mid-episode) that steps on its own, leaving ``env`` untouched.

    The road network, geometry and renderer are shared (nothing steps them); the vehicles, the
    road's vehicle list and random generator, the scene's counters and the env's episode counters
    are copied. ``window`` = (behind, ahead) [m]: keep only the traffic whose arc length is within
    that of the ego's (None: all). ``with_ego=False``: the copy's road holds only the traffic (for
    :class:`TrafficForecast`, which steps the road itself; the copy's ``step`` must not be called).
    Step it with ``render=False`` (the camera is the real env's).
    """
    scene = env.highway_env
    road = scene.road
    ego = scene.vehicle
    new_road = copy.copy(road)
    new_road._table = None
    new_road.np_random = copy.deepcopy(road.np_random)
    others = [v for v in road.vehicles if v is not ego]
    if window is not None and others:
        s = _road_s(env, others)
        s_ego = float(_road_s(env, [ego])[0])
        others = [v for v, si in zip(others, s) if -window[0] <= si - s_ego <= window[1]]
    copies = {id(v): _copy_vehicle(v, new_road) for v in others}
    new_ego = _copy_vehicle(ego, new_road)
    new_road.vehicles = [new_ego if v is ego else copies[id(v)] for v in road.vehicles
                         if (v is ego and with_ego) or id(v) in copies]
    new_road.objects = [copy.copy(o) for o in road.objects]
    new_scene = copy.copy(scene)
    new_scene.road = new_road
    new_scene.vehicle = new_ego
    new = copy.copy(env)
    new._scene = new_scene
    return new


def simulate_plan(env: DrivingEnv, follower: PathFollower, bins: np.ndarray, action_space: ActionSpace,
                  ticks: int, dt: float) -> tuple[float, TickStatus, int]:
    """Follow one plan for a policy step on ``env`` (a copy): (summed reward, last status, ticks).

    The same loop as ``SimPolicyEnv._run_plan`` (the plan's waypoints in the base_link at the
    planning instant, the follower every tick, the plan's first dY as the reward's |dY| term,
    stopping when the episode ends), without rendering. Raises RuntimeError on an ended episode.
    """
    dy = action_space.bins_to_dy(np.asarray(bins, dtype=np.int64))
    points = action_space.dy_to_waypoints(dy)
    e = env.ego
    pose_at_plan = (e.x, e.y, e.yaw)
    delta_y = float(dy[0])
    total, n, status = 0.0, 0, None
    for _ in range(ticks):
        e = env.ego
        speed_cmd, yaw_rate_cmd = follower.follow_plan(points, pose_at_plan, (e.x, e.y, e.yaw), e.speed, dt)
        _, status = env.step(speed_cmd, yaw_rate_cmd, delta_y, render=False)
        total += status.reward
        n += 1
        if status.terminated or status.truncated:
            break
    return total, status, n


def lane_bins(action_space: ActionSpace, status: TickStatus, target_lane: int, gain: float) -> np.ndarray:
    """(H,) bins that steer towards the centre line of ``target_lane`` (0 = leftmost): every 1 m step
    follows the lane's slope in base_link and removes ``gain`` of the remaining lateral error,
    quantised step after step from the quantised positions (as the rule planner's lane plans)."""
    a = action_space
    h = min(max(float(status.heading_error), -1.2), 1.2)
    c, t = math.cos(h), math.tan(h)
    offset = (status.lane_index - int(target_lane)) * status.lane_width  # target centre, + = left
    centres = a.bin_centres
    y = 0.0
    error = (offset - status.lane_offset) / c
    out = np.empty(a.horizon, dtype=np.int64)
    for i in range(a.horizon):
        b = int(a.dy_to_bins(-a.dx * t + gain * error))
        out[i] = b
        y += centres[b]
        error = (offset - status.lane_offset) / c - a.step_x[i] * t - y
    return out


def across(status: TickStatus) -> float:
    """The ego's position across the road [m], 0 at the left edge of the lanes, + = right."""
    return (status.lane_index + 0.5) * status.lane_width - status.lane_offset


# ------------------------------------------------------------------ traffic forecast
class TrafficForecast:
    """The traffic's future without the ego, sampled every ``sample_ticks`` ticks (module docstring).

    :meth:`arrays` ``(t0, n)`` -> (S, L): ``(n + 1, M)`` arc lengths (NaN: the car has left the
    road, or the ego has certainly passed it) and lanes of the ``M`` cars at ticks ``t0``,
    ``t0 + sample_ticks``, ... It keeps one copy of the road without the ego and steps it only as
    far as it has not been stepped yet.
    """

    EGO_PROGRESS = 0.7
    """The ego's progress along the road is at least this fraction of its speed (lane changes,
    the outer lanes of curves): cars more than ``BEHIND`` m behind that bound are dropped."""
    BEHIND = 15.0

    def __init__(self, env: DrivingEnv, sample_ticks: int) -> None:
        self.sample_ticks = int(sample_ticks)
        self._env = clone_env(env, with_ego=False)   # never stepped through DrivingEnv.step
        e = env.ego
        self._s_ego0 = float(env.road_geometry.locate(e.x, e.y)[0])
        self._v_low = self.EGO_PROGRESS * env.scenario.ego_speed
        self._ticks = 0
        self._road = self._env.highway_env.road
        self._cars = list(self._road.vehicles)
        self._geom = env.road_geometry
        self._dt = env.config.dt
        self.origin = env.step_count
        self._S = np.full((64, len(self._cars)), np.nan)
        self._L = np.full((64, len(self._cars)), -1, np.int64)
        self._n = 0
        self._sample()

    def _sample(self) -> None:
        if self._n == len(self._S):
            self._S = np.concatenate([self._S, np.full_like(self._S, np.nan)])
            self._L = np.concatenate([self._L, np.full_like(self._L, -1)])
        present = {id(v) for v in self._road.vehicles}
        idx = [j for j, v in enumerate(self._cars) if id(v) in present]
        if idx:
            pos = np.array([self._cars[j].position for j in idx], dtype=np.float64)
            s, lat = self._geom.locate(pos[:, 0], -pos[:, 1])
            self._S[self._n, idx] = s
            self._L[self._n, idx] = self._geom.lane_of(lat)
        self._n += 1

    def _tick_once(self) -> None:
        road = self._road
        if road.vehicles:
            road.act()
            road.step(self._dt)
            # DrivingEnv._drop_finished_traffic: cars past the road's end leave it. Cars the ego
            # has certainly passed leave too: they are slower than it and only ever influence
            # the cars behind them, so nothing the ego can still meet changes.
            self._ticks += 1
            s = _road_s(self._env, road.vehicles)
            behind = self._s_ego0 + self._v_low * self._ticks * self._dt - self.BEHIND
            gone = (s > self._geom.length - 2.5) | (s < behind)
            if np.any(gone):
                road.vehicles = [v for v, g in zip(road.vehicles, gone) if not g]

    def arrays(self, t0: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        if (t0 - self.origin) % self.sample_ticks or t0 < self.origin:
            raise ValueError(f'tick {t0} is not on the forecast grid (origin {self.origin}, '
                             f'every {self.sample_ticks})')
        first = (t0 - self.origin) // self.sample_ticks
        while self._n < first + n + 1:
            for _ in range(self.sample_ticks):
                self._tick_once()
            self._sample()
        return self._S[first:first + n + 1], self._L[first:first + n + 1]


@dataclass(frozen=True)
class LaneChange:
    """A lane change from a lane centre as this follower drives it (:func:`lane_change_profile`)."""

    t: np.ndarray
    """[s] since the start, every tick."""
    moved: np.ndarray
    """Lateral displacement towards the new lane [m], made non-decreasing."""
    enter_front: float
    """[s] until the front half of the ego's body reaches the new lane's car zone (its outer front
    corner: what a car AHEAD in the new lane can touch) ..."""
    enter_rear: float
    """... its rear half (the outer rear corner: a car BEHIND in the new lane) ..."""
    clear_front: float
    """... until its front half has left the old lane's car zone (a car ahead in the old lane) ..."""
    clear_rear: float
    """... and its rear half (a car behind in the old lane)."""

    @property
    def enter(self) -> float:
        return min(self.enter_front, self.enter_rear)

    @property
    def clear(self) -> float:
        return max(self.clear_front, self.clear_rear)

    def time_at(self, moved: float) -> float:
        """Where on the profile an ego that has already moved ``moved`` m is [s] (0 for <= 0)."""
        if moved <= 0.0:
            return 0.0
        return float(np.interp(moved, self.moved, self.t))


_PROFILES: dict[tuple, LaneChange] = {}


def lane_change_profile(lane_width: float = 4.0, gain: float = 0.5, zone_margin: float = 0.25,
                        action_space: ActionSpace = DEFAULT_ACTION_SPACE) -> LaneChange:
    """Measure (once per process and arguments) a lane change from a lane centre with
    :func:`lane_bins` plans every policy step and the stack's PID follower, on an empty straight
    two-lane road of ``lane_width`` lanes: the lateral displacement over time, and when the body
    (its rotated footprint) reaches the new lane's car zone / leaves the old one's (a car zone is a
    lane centre +- (car width / 2 + ``zone_margin``)), per half of the body: the ego turns into the
    change, so its front enters the new lane seconds before its rear does."""
    key = (round(float(lane_width), 6), float(gain), float(zone_margin), action_space)
    if key in _PROFILES:
        return _PROFILES[key]
    import dataclasses

    from i2d_control.path_tracking import FollowerConfig
    from i2d_sim_bridge.scenarios import get_scenario

    sc = dataclasses.replace(get_scenario('test_straight'), name='oracle_calibration', lane_width=float(lane_width),
                             segments=(get_scenario('test_straight').segments[0].__class__(60.0),),
                             route_length=50.0, time_limit=None, traffic_zone=None, ego_lane=0,
                             spawn_range=(5.0, 5.0))
    env = DrivingEnv(scenario=sc)
    _, st = env.reset(sc, seed=0)
    follower = PathFollower(FollowerConfig())
    start = across(st)
    zone = 0.5 * CAR_WIDTH + zone_margin
    ts, moved_l = [0.0], [0.0]
    times = {k: math.nan for k in ('enter_front', 'enter_rear', 'clear_front', 'clear_rear')}
    t = 0.0
    while t < 10.0 and not env.ended:
        dy = action_space.bins_to_dy(lane_bins(action_space, st, 1, gain))   # lane 0 -> lane 1 (right)
        pts = action_space.dy_to_waypoints(dy)
        pose = (env.ego.x, env.ego.y, env.ego.yaw)
        for _ in range(10):
            e = env.ego
            v, w = follower.follow_plan(pts, pose, (e.x, e.y, e.yaw), e.speed, env.config.dt)
            _, st = env.step(v, w, float(dy[0]), render=False)
            t += env.config.dt
            h = -st.heading_error             # towards the new lane (to the right) = +
            lon, lat = 0.5 * CAR_LENGTH * math.sin(h), 0.5 * CAR_WIDTH * math.cos(h)
            moved = across(st) - start
            ts.append(t)
            moved_l.append(moved)
            corners = {'enter_front': moved + lon + lat > lane_width - zone,
                       'enter_rear': moved - lon + lat > lane_width - zone,
                       'clear_front': moved + lon - lat > zone, 'clear_rear': moved - lon - lat > zone}
            for k, reached in corners.items():
                if reached and math.isnan(times[k]):
                    times[k] = t
            if env.ended:
                break
    env.close()
    if any(math.isnan(v) for v in times.values()):
        raise RuntimeError(f'lane change calibration did not finish its lane change: {times}')
    prof = LaneChange(np.array(ts), np.maximum.accumulate(np.array(moved_l)), **times)
    _PROFILES[key] = prof
    return prof


def lane_survival(S: np.ndarray, L: np.ndarray, lanes: int, s_ego: float, k0: int, v_ego: float,
                  step: float, s_end: float, cfg: OracleConfig, lane_width: float,
                  x_across: float, heading_error: float, change: LaneChange) -> tuple[float, dict[int, float]]:
    """Lane-level survival from sample ``k0`` of the forecast (S, L of :meth:`TrafficForecast.arrays`,
    ``step`` s apart): the longest time [s] (capped at the last sample) the ego can drive on without
    touching a car, and, per lane it can head for first (the nearest lane = stay, the adjacent ones
    = change now), that lane's survival.

    Model: the ego advances ``v_ego`` m/s along the road from ``s_ego`` at sample k0; it touches a
    car of lane l at sample k when its body is in lane l's car zone and their arc lengths differ by
    less than ``cfg.clearance``; nothing counts past ``s_end`` (the route's end). In a lane it may
    stay, or change to an adjacent lane as ``change`` (measured) does: the front and the rear half
    of its body enter the new lane's zone and leave the old one's at their own times, and a car
    ahead of the ego meets its front half, a car behind it its rear half. At k0 the ego is at
    ``x_across`` (across the road, + = right) with ``heading_error``: heading for a lane, it is
    placed on the profile by the lateral distance it has still to go (plus the time to turn its
    heading round, 1 s per 0.2 rad, if it points away from that lane).
    """
    K = S.shape[0] - 1
    ks = np.arange(K + 1)
    s_e = s_ego + v_ego * (ks - k0) * step
    d = S - s_e[:, None]
    with np.errstate(invalid='ignore'):
        ahead = (d >= 0.0) & (d < cfg.clearance)
        behind = (d < 0.0) & (d > -cfg.clearance)
    bf = np.zeros((lanes, K + 1), bool)
    br = np.zeros((lanes, K + 1), bool)
    for lane in range(lanes):
        in_lane = L == lane
        bf[lane] = np.any(ahead & in_lane, axis=1)
        br[lane] = np.any(behind & in_lane, axis=1)
    past = s_e > s_end
    bf[:, past] = False
    br[:, past] = False

    def next_block(b: np.ndarray) -> list[list[int]]:
        """[l][k]: first sample >= k at which b[l] holds (K + 1: never), k in 0..K+1."""
        idx = np.where(b, ks[None, :], K + 1)
        nb = np.minimum.accumulate(idx[:, ::-1], axis=1)[:, ::-1]
        return np.concatenate([nb, np.full((lanes, 1), K + 1)], axis=1).tolist()

    nbf, nbr, nb = next_block(bf), next_block(br), next_block(bf | br)
    steps_of = lambda t: int(math.ceil(max(t, 0.0) / step - 1e-9))  # noqa: E731
    change_steps = tuple(steps_of(t) for t in (change.enter_front, change.enter_rear,
                                               change.clear_front, change.clear_rear))
    V = [[0.0] * (K + 2) for _ in range(lanes)]

    def through(origin: int | None, target: int, k: int, ef: int, er: int, cf: int, cr: int) -> float:
        """Survival [s] from sample k of a move into ``target`` whose front / rear half is in its
        zone from k + ef / k + er on and out of ``origin``'s zone from k + cf / k + cr on."""
        end = k + max(ef, er, cf, cr)
        fail = K + 1
        if origin is not None:
            x = nbf[origin][k]
            if x < k + cf:
                fail = x
            x = nbr[origin][k]
            if x < k + cr:
                fail = min(fail, x)
        x = nbf[target][min(k + ef, K + 1)]
        if x <= end:
            fail = min(fail, x)
        x = nbr[target][min(k + er, K + 1)]
        if x <= end:
            fail = min(fail, x)
        if fail <= K:
            return (fail - k) * step
        if end >= K:
            return (K - k) * step
        return (end - k) * step + V[target][end]

    for k in range(K - 1, k0 - 1, -1):
        for lane in range(lanes):
            if nb[lane][k] == k:
                continue   # blocked now: V = 0
            if nb[lane][k] > K:      # free to the end: nothing survives longer
                V[lane][k] = (K - k) * step
                continue
            best = step + V[lane][k + 1] if nb[lane][k + 1] != k + 1 else 0.5 * step
            if lane > 0:
                best = max(best, through(lane, lane - 1, k, *change_steps))
            if lane + 1 < lanes:
                best = max(best, through(lane, lane + 1, k, *change_steps))
            V[lane][k] = best
    # Where the ego is at k0, and what heading for each lane near it gives.
    centres = (np.arange(lanes) + 0.5) * lane_width
    nearest = int(np.argmin(np.abs(centres - x_across)))
    options: dict[int, float] = {}
    for target in (nearest, nearest - 1, nearest + 1):
        if not 0 <= target < lanes:
            continue
        side = 1 if x_across > centres[target] else -1          # the ego is on this side of it (+ = right)
        origin = target + side if 0 <= target + side < lanes else None
        t0 = change.time_at(lane_width - abs(x_across - centres[target]))
        # heading_error + = pointing left = towards smaller x_across
        if (heading_error > 0 and side < 0) or (heading_error < 0 and side > 0):
            t0 -= abs(heading_error) / 0.2
        rem = [steps_of(t - t0) for t in (change.enter_front, change.enter_rear, change.clear_front,
                                         change.clear_rear)]
        options[target] = through(origin, target, k0, *rem)
    return max(options.values()), options


# ------------------------------------------------------------------ the planner
@dataclass
class _Node:
    """A simulator copy mid-sequence."""

    env: DrivingEnv
    follower: PathFollower
    status: TickStatus
    rule: RulePlanner | None = None
    reward: float = 0.0
    ticks: int = 0
    dead: bool = False       # terminated (collision / off road)
    done: bool = False       # truncated (route complete / time limit)

    def fork(self) -> '_Node':
        return _Node(clone_env(self.env), copy.deepcopy(self.follower), self.status,
                     copy.deepcopy(self.rule), self.reward, self.ticks, self.dead, self.done)


class Surv(NamedTuple):
    """A candidate's survival, compared in this order: does the conservative lane model reach the
    horizon; the optimistic model's survival; the conservative one's (totals from now, s)."""

    safe: bool
    optimistic: float
    conservative: float


@dataclass
class Decision:
    """What the last plan was chosen from (for logs and tests)."""

    bins: np.ndarray
    name: str
    survival: Surv
    reward: float
    candidates: dict[str, tuple[Surv, float]] = field(default_factory=dict)
    quiet: bool = False


class OraclePlanner:
    """The oracle for one sub-env; call :meth:`reset` at every episode start (see the module docstring)."""

    def __init__(self, cfg: OracleConfig | None = None, action_space: ActionSpace = DEFAULT_ACTION_SPACE,
                 ticks_per_step: int = 10, dt: float = 0.05) -> None:
        self.cfg = cfg or OracleConfig()
        self.actions = action_space
        self.ticks_per_step = int(ticks_per_step)
        self.dt = float(dt)
        if self.ticks_per_step % self.cfg.sample_ticks:
            raise ValueError(f'ticks_per_step ({ticks_per_step}) must be a multiple of sample_ticks '
                             f'({self.cfg.sample_ticks})')
        self.sims = 0
        """Policy steps simulated on copies since construction (a cost counter)."""
        self.decisions = 0
        self.quiet_decisions = 0
        self.reset()

    def reset(self) -> None:
        """Forget the episode (forecast, the rule planner's commitment)."""
        self.rule = RulePlanner(action_space=self.actions)
        self._forecast: TrafficForecast | None = None
        self._episode_key: Any = None
        self.last: Decision | None = None

    # ---------------------------------------------------------------- helpers
    def _rule_bins(self, rule: RulePlanner, env: DrivingEnv, st: TickStatus) -> np.ndarray:
        return rule.plan(st.lane_index, st.lane_count, st.lane_width, st.lane_offset, st.heading_error,
                         env.traffic_in_base_link())

    def _advance(self, node: _Node, bins: np.ndarray) -> None:
        r, st, n = simulate_plan(node.env, node.follower, bins, self.actions, self.ticks_per_step, self.dt)
        self.sims += 1
        node.reward += r
        node.ticks += n
        node.status = st
        node.dead = bool(st.terminated)
        node.done = bool(st.truncated)

    def _forecast_for(self, env: DrivingEnv, key: Any) -> TrafficForecast:
        if self._forecast is None or self._episode_key != key or env.step_count < self._forecast.origin:
            self._forecast = TrafficForecast(env, self.cfg.sample_ticks)
            self._episode_key = key
        return self._forecast

    # ---------------------------------------------------------------- plan
    def plan(self, env: DrivingEnv, follower: PathFollower, status: TickStatus, key: Any = None) -> np.ndarray:
        """(H,) bins for the real env's current state (``status`` = its last status); ``key``
        identifies the episode (a new key rebuilds the forecast). Never steps ``env``."""
        cfg = self.cfg
        self.decisions += 1
        step_t = cfg.sample_ticks * self.dt
        per_step = self.ticks_per_step // cfg.sample_ticks
        k_leaf = cfg.lookahead * per_step
        geom = env.road_geometry
        lanes = status.lane_count
        e = env.ego
        s_ego = float(geom.locate(e.x, e.y)[0])
        s_end = s_ego + (1.0 - status.route_completion) * env.scenario.route_length
        v = env.scenario.ego_speed
        # the lane model looks to the route's end (or tail_horizon s past the leaf)
        n_tail = int(math.ceil(((s_end - s_ego) / v + 2.0) / step_t)) - k_leaf
        if cfg.tail_horizon is not None:
            n_tail = min(n_tail, int(math.ceil(cfg.tail_horizon / step_t)))
        n_tail = max(n_tail, 1)
        horizon = (k_leaf + n_tail) * step_t
        fc = self._forecast_for(env, key)
        models = [(cfg, lane_change_profile(status.lane_width, cfg.lateral_gain, cfg.lateral_margin, self.actions)),
                  (dataclasses.replace(cfg, clearance=cfg.optimistic_clearance),
                   lane_change_profile(status.lane_width, cfg.lateral_gain, cfg.optimistic_margin, self.actions))]
        S, L = fc.arrays(env.step_count, k_leaf + n_tail)
        tol = cfg.accept_tolerance

        def tail(st: TickStatus, node_env: DrivingEnv, k: int, elapsed: float) -> tuple[Surv, dict[int, Surv]]:
            """(survival, per lane to head for) from sample k, both models, as totals from now."""
            ee = node_env.ego
            s = float(geom.locate(ee.x, ee.y)[0])
            out = []
            for m_cfg, prof in models:
                out.append(lane_survival(S, L, lanes, s, k, v, step_t, s_end, m_cfg, st.lane_width, across(st),
                                         st.heading_error, prof))
                if out[0][0] + elapsed >= horizon - tol:   # safe: the optimistic model agrees
                    break
            cons, opts_c = out[0]
            opt, opts_o = out[-1]
            per = {t: Surv(opts_c[t] + elapsed >= horizon - tol, opts_o[t] + elapsed, opts_c[t] + elapsed)
                   for t in opts_c}
            return Surv(cons + elapsed >= horizon - tol, opt + elapsed, cons + elapsed), per

        cur = status.lane_index
        root_surv, options = tail(status, env, 0, 0.0)
        # the lane model's own choice: keep (or finish the change in progress towards) the lane
        # that survives longest, preferring the ego's lane on ties
        target = max(options, key=lambda t: (options[t], t == cur, -abs(t - cur)))
        if cfg.quiet_fast_path and self._quiet(S, L, s_ego, v, step_t, k_leaf, s_end, status, target):
            bins = lane_bins(self.actions, status, target, cfg.lateral_gain)
            self.quiet_decisions += 1
            self._advance_rule(env, status)
            self.last = Decision(bins, f'quiet: lane {target}', options[target], 0.0, quiet=True)
            return bins

        root = _Node(clone_env(env, (cfg.cull_behind, cfg.cull_ahead)), copy.deepcopy(follower), status,
                     copy.deepcopy(self.rule))
        results: dict[str, tuple[Surv, float, np.ndarray]] = {}
        full = cfg.lookahead * self.ticks_per_step * self.dt

        def finish(name: str, node: _Node, first: np.ndarray) -> None:
            t = node.ticks * self.dt
            if node.dead:
                surv = Surv(False, t, t)
            elif node.done:
                surv = Surv(True, math.inf, math.inf)
            elif not cfg.tail:
                surv = Surv(True, full, full)
            else:
                surv = tail(node.status, node.env, k_leaf, t)[0]
            results[name] = (surv, node.reward, first)

        def run(name: str, policy: Callable[[_Node], np.ndarray], steps: int = cfg.lookahead,
                node: _Node | None = None, first: np.ndarray | None = None) -> bool:
            """Run ``policy`` on a copy of the root (or on ``node``) for ``steps`` steps -> accepted?"""
            node = root.fork() if node is None else node
            for _ in range(steps):
                if node.dead or node.done:
                    break
                bins = policy(node)
                if first is None:
                    first = bins
                self._advance(node, bins)
            finish(name, node, first)
            s = results[name][0]
            return (not node.dead and s.safe >= root_surv.safe and s.optimistic >= root_surv.optimistic - tol
                    and s.conservative >= root_surv.conservative - tol)

        def towards(t: int) -> Callable[[_Node], np.ndarray]:
            return lambda node: lane_bins(self.actions, node.status, t, cfg.lateral_gain)

        # Best first: the lanes in the order of the lane model's survival (the ego's lane first on
        # ties), then the rule planner; stop at the first whose simulated outcome is as good as
        # the lane model promised (all of them with cfg.exhaustive).
        targets = [t for t in (cur, cur - 1, cur + 1) if 0 <= t < lanes]
        worst = Surv(False, -1.0, -1.0)
        targets.sort(key=lambda t: (options.get(t, worst), t == cur), reverse=True)
        accepted = None
        for t in targets:
            name = f'keep {t}' if t == cur else f'lane {t}'
            if run(name, towards(t)) and not cfg.exhaustive:
                accepted = name
                break
        if accepted is None and cfg.include_rule:
            if run('rule', lambda n: self._rule_bins(n.rule, n.env, n.status)) and not cfg.exhaustive:
                accepted = 'rule'
        if accepted is None and cfg.exhaustive:
            keep_first = lane_bins(self.actions, status, cur, cfg.lateral_gain)
            for d in sorted(set(d for d in cfg.delays if d > 0)):
                base = root.fork()
                for _ in range(d):
                    if not (base.dead or base.done):
                        self._advance(base, lane_bins(self.actions, base.status, cur, cfg.lateral_gain))
                for t in targets:
                    if t != cur:
                        run(f'keep {d} then lane {t}', towards(t), cfg.lookahead - d, base.fork(), keep_first)
        if accepted is None and all(r[0].conservative < full for r in results.values()):
            # every candidate crashes inside the lookahead: try holding constant bins
            for b in cfg.emergency_bins:
                bins = np.full(self.actions.horizon, b, np.int64)
                run(f'hold bin {b}', lambda n, bins=bins: bins)
        name = accepted or max(results, key=lambda n: (results[n][0], results[n][1]))
        surv, rew, bins = results[name]
        self._advance_rule(env, status)
        self.last = Decision(np.asarray(bins, np.int64), name, surv, rew,
                             {n: (r[0], r[1]) for n, r in results.items()})
        return self.last.bins

    def _advance_rule(self, env: DrivingEnv, status: TickStatus) -> None:
        """Keep this episode's rule planner's commitment up to date (it plans every step, as when it drives)."""
        if self.cfg.include_rule:
            self._rule_bins(self.rule, env, status)

    def _quiet(self, S: np.ndarray, L: np.ndarray, s_ego: float, v: float, step_t: float, k_leaf: int,
               s_end: float, status: TickStatus, target: int) -> bool:
        """True if heading for lane ``target`` cannot touch a car over the lookahead: no car of the
        lanes the ego's body overlaps now or crosses on the way comes within reach (OracleConfig)."""
        ks = np.arange(k_leaf + 1)
        s_e = s_ego + v * ks * step_t
        h = min(abs(status.heading_error), 1.2)
        half = 0.5 * (CAR_LENGTH * math.sin(h) + CAR_WIDTH * math.cos(h))
        x = across(status)
        centres = (np.arange(status.lane_count) + 0.5) * status.lane_width
        zone = half + 0.5 * CAR_WIDTH + self.cfg.lateral_margin
        touched = {int(i) for i in np.nonzero(np.abs(centres - x) < zone)[0]}
        touched |= set(range(min(status.lane_index, target), max(status.lane_index, target) + 1))
        lanes = np.array(sorted(touched))
        rel = np.abs(S[:k_leaf + 1] - s_e[:, None])
        near = (rel < self.cfg.clearance + self.cfg.reach_margin) & np.isin(L[:k_leaf + 1], lanes)
        near &= (s_e < s_end)[:, None]
        return not bool(np.any(near))


# ------------------------------------------------------------------ which starts can be won
def eval_starts(episodes: int, seed: int, n_envs: int = 8) -> list[int]:
    """The episode seeds ``evaluate_policy.run_episodes`` plays (``split='eval'``), in its order."""
    from .policy_env import episode_schedule

    n = max(1, min(n_envs, episodes))
    quota = [episodes // n + (1 if i < episodes % n else 0) for i in range(n)]
    return [episode_schedule(seed, 0, i, j, 1, 'eval')[1] for i in range(n) for j in range(quota[i])]


def start_report(scenario: str, episode_seed: int, cfg: OracleConfig | None = None) -> dict[str, Any]:
    """Can this start be won at the lane level? The lane model (:func:`lane_survival`) over the
    whole route from the start, on the traffic forecast (exact for the cars ahead of the ego).

    Returns the start (lane, arc length), the route time, the longest survival of the conservative
    and of the optimistic lane model, and ``verdict``: 'win' (the conservative model reaches the
    route's end), 'lost' (not even the optimistic one does), else 'unsure'; unless 'win',
    ``wall``: where the ego would be when the conservative model's best strategy runs out, and per
    lane the nearest car there (gap along the road from the ego's nominal position [m], its speed
    [km/h]): the cars that close the road.
    """
    cfg = cfg or OracleConfig()
    env = DrivingEnv(scenario=scenario)
    _, st = env.reset(scenario, seed=int(episode_seed))
    sc = env.scenario
    step = cfg.sample_ticks * env.config.dt
    route_t = sc.route_length / sc.ego_speed
    n = int(math.ceil((route_t + 2.0) / step))
    S, L = TrafficForecast(env, cfg.sample_ticks).arrays(0, n)
    e = env.ego
    s0 = float(env.road_geometry.locate(e.x, e.y)[0])
    surv = []
    for m_cfg, margin in ((cfg, cfg.lateral_margin),
                          (dataclasses.replace(cfg, clearance=cfg.optimistic_clearance), cfg.optimistic_margin)):
        surv.append(lane_survival(S, L, st.lane_count, s0, 0, sc.ego_speed, step, s0 + sc.route_length, m_cfg,
                                  st.lane_width, across(st), st.heading_error,
                                  lane_change_profile(st.lane_width, cfg.lateral_gain, margin))[0])
    best = surv[0]
    full = n * step - 1e-9
    verdict = 'win' if surv[0] >= full else ('lost' if surv[1] < full else 'unsure')
    out: dict[str, Any] = {'scenario': scenario, 'seed': int(episode_seed), 'lane': st.lane_index,
                           's_start': s0, 'route_time': route_t, 'survival': surv[0],
                           'survival_optimistic': surv[1], 'verdict': verdict,
                           'winnable': verdict == 'win', 'traffic': int(S.shape[1])}
    if not out['winnable']:
        k = min(int(round(best / step)), n - 1)
        s_e = s0 + sc.ego_speed * k * step
        wall = []
        for lane in range(st.lane_count):
            m = (L[k] == lane) & np.isfinite(S[k])
            if not np.any(m):
                wall.append({'lane': lane, 'gap': None, 'speed_kmh': None})
                continue
            j = np.nonzero(m)[0][int(np.argmin(np.abs(S[k][m] - s_e)))]
            k1 = min(k + 1, n)
            v = float((S[k1, j] - S[k, j]) / step) if k1 > k else float('nan')
            wall.append({'lane': lane, 'gap': float(S[k, j] - s_e), 'speed_kmh': 3.6 * v})
        out.update({'wall_time': k * step, 'wall_s': s_e, 'wall_route_fraction': (s_e - s0) / sc.route_length,
                    'wall': wall})
    env.close()
    return out


# ------------------------------------------------------------------ evaluation hooks
def oracle_plans(n_envs: int, cfg: OracleConfig | None = None,
                 episodes_per_env: Sequence[int] | int | None = None,
                 **kw: Any) -> tuple[Callable[[torch.Tensor, SimPolicyEnv], np.ndarray], Callable[[int], None]]:
    """The oracle per sub-env as a PlanFn, and its reset: the signature of ``evaluate_policy.rule_plans``.

    ``cfg`` or OracleConfig fields as keywords. ``episodes_per_env`` (optional, the quota
    ``run_episodes`` gives each sub-env): a sub-env past its quota is driven by a cheap keep-lane
    plan instead (``run_episodes`` discards those episodes, so this only saves time).
    """
    if cfg is None:
        cfg = OracleConfig(**kw)
    elif kw:
        raise TypeError('give cfg or OracleConfig fields, not both')
    planners: list[OraclePlanner | None] = [None] * n_envs
    started = [0] * n_envs
    if episodes_per_env is None or isinstance(episodes_per_env, int):
        quota = [episodes_per_env] * n_envs
    else:
        quota = list(episodes_per_env)

    def plan(obs: torch.Tensor, env: SimPolicyEnv) -> np.ndarray:
        out = np.empty((env.n_envs, env.action_space.horizon), np.int64)
        for i, (sub, (st, _)) in enumerate(zip(env._subs, env.ground_truth())):
            if planners[i] is None:
                planners[i] = OraclePlanner(cfg, env.action_space, env.ticks_per_step, env.dt)
            if quota[i] is not None and started[i] > quota[i]:
                out[i] = lane_bins(env.action_space, st, st.lane_index, cfg.lateral_gain)
                continue
            out[i] = planners[i].plan(sub.env, sub.follower, st, key=(sub.episode, sub.episode_seed))
        return out

    def reset(i: int) -> None:
        started[i] += 1
        if planners[i] is not None:
            planners[i].reset()

    plan.planners = planners  # type: ignore[attr-defined]  (cost counters for the CLI)
    return plan, reset


def evaluate(scenario: str, episodes: int, seed: int, cfg: OracleConfig, n_envs: int = 8,
             references: Sequence[str] = (), log: Callable[[str], None] = print,
             oracle: bool = True) -> dict[str, Any]:
    """Play ``episodes`` evaluation starts of ``scenario`` with the oracle (and ``references``:
    'rule', 'keep' on the same starts) -> {'rows', 'episodes', 'seconds' (wall), 'cpu_seconds', and the
    oracle's 'decisions', 'quiet_decisions', 'sim_steps'}."""
    from .evaluate_policy import keep_plan, rule_plans, run_episodes

    env_cfg = SimEnvConfig.with_camera(16, 16, scenarios=(scenario,))
    n = max(1, min(n_envs, episodes))
    quota = [episodes // n + (1 if i < episodes % n else 0) for i in range(n)]
    out: dict[str, Any] = {'rows': {}, 'episodes': {}, 'seconds': {}}
    planners: list[tuple[str, Any, Any]] = []
    if oracle:
        plan, reset = oracle_plans(n, cfg, episodes_per_env=quota)
        planners.append(('oracle', plan, reset))
    for ref in references:
        if ref == 'rule':
            planners.append(('rule', *rule_plans(n)))
        elif ref == 'keep':
            planners.append(('keep', keep_plan(), None))
        else:
            raise ValueError(f'unknown reference {ref!r}')
    out['cpu_seconds'] = {}
    for name, p, r in planners:
        t0, c0 = time.perf_counter(), time.process_time()
        res = run_episodes(p, env_cfg, episodes, seed, n, context_length=0, on_reset=r, split='eval')
        dt = time.perf_counter() - t0
        out['rows'][name] = summarize(res)
        out['episodes'][name] = [x.as_dict() for x in res]
        out['seconds'][name] = dt
        out['cpu_seconds'][name] = time.process_time() - c0
        if name == 'oracle':
            ps = [q for q in p.planners if q is not None]
            out['decisions'] = sum(q.decisions for q in ps)
            out['quiet_decisions'] = sum(q.quiet_decisions for q in ps)
            out['sim_steps'] = sum(q.sims for q in ps)
        s = out['rows'][name]
        log(f'{scenario:<15} seed {seed:<4} {name:<7} SR {s["success_rate"]:5.1f}%  RC {s["route_completion"]:5.1f}%  '
            f'return {s["return_mean"]:7.1f}  ({s["episodes"]} episodes, {dt:.0f} s, '
            f'CPU {out["cpu_seconds"][name]:.0f} s)  '
            + ' '.join(f'{x.seed}:{x.end_reason or "?"}@{100 * x.route_completion:.0f}%' for x in res))
    return out


@entry_point('oracle_planner')
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description='Evaluate the privileged oracle planner per scenario on evaluation '
                                             'starts (SR / RC), or, with --analyse, which of those starts the '
                                             'lane model finds winnable.')
    ap.add_argument('--scenarios', nargs='+', default=['test_traffic'])
    ap.add_argument('--episodes', type=int, default=4, help='episodes per scenario and seed')
    ap.add_argument('--seeds', type=int, nargs='+', default=[1], help='run_episodes seeds (each fixes a set of starts)')
    ap.add_argument('--envs', type=int, default=8, help='sub-envs per run (as evaluate_policy)')
    ap.add_argument('--planners', nargs='+', default=['oracle'], choices=['oracle', 'rule', 'keep'],
                    help='planners to play on the same starts')
    ap.add_argument('--lookahead', type=int, default=OracleConfig.lookahead)
    ap.add_argument('--no-tail', action='store_true', help='value leaves by the simulated steps only')
    ap.add_argument('--analyse', action='store_true',
                    help='do not drive: the lane model\'s verdict per start (win / unsure / lost) and the wall')
    ap.add_argument('--out', type=Path, default=None, help='write the results (JSON) here, after every run')
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cfg = OracleConfig(lookahead=args.lookahead, tail=not args.no_tail)
    results: dict[str, Any] = {'config': {f.name: getattr(cfg, f.name) for f in fields(cfg)},
                               'seeds': args.seeds, 'episodes': args.episodes, 'runs': {}}

    def save() -> None:
        if args.out is not None:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(results, indent=1, default=str))

    if args.analyse:
        rows = []
        for sc in args.scenarios:
            reps = []
            for seed in args.seeds:
                for ep_seed in eval_starts(args.episodes, seed, args.envs):
                    r = start_report(sc, ep_seed, cfg)
                    reps.append(r)
                    wall = ' '.join(f"lane {w['lane']}: " + ('-' if w['gap'] is None else
                                                            f"{w['gap']:+.1f} m at {w['speed_kmh']:.1f} km/h")
                                    for w in r.get('wall', []))
                    print(f"{sc} seed {seed} start {ep_seed}: {r['verdict']} (lane model {r['survival']:.1f} s, "
                          f"optimistic {r['survival_optimistic']:.1f} s of {r['route_time']:.1f} s)"
                          + (f"; wall at {100 * r['wall_route_fraction']:.0f} % of the route: {wall}" if wall else ''),
                          flush=True)
                results['runs'][f'{sc}/{seed}'] = reps
                save()
            rows.append((sc, len(reps), *(sum(r['verdict'] == v for r in reps) for v in ('win', 'unsure', 'lost'))))
        print('\n| scenario | starts | win | unsure | lost |\n|---|---|---|---|---|')
        for row in rows:
            print('| ' + ' | '.join(str(x) for x in row) + ' |')
        return 0

    table = []
    for sc in args.scenarios:
        eps: dict[str, list[dict]] = {}
        cpu: dict[str, float] = {}
        decisions = 0
        for seed in args.seeds:
            r = evaluate(sc, args.episodes, seed, cfg, args.envs, [p for p in args.planners if p != 'oracle'],
                         oracle='oracle' in args.planners)
            results['runs'][f'{sc}/{seed}'] = r
            for name, lst in r['episodes'].items():
                eps.setdefault(name, []).extend(lst)
                cpu[name] = cpu.get(name, 0.0) + r['cpu_seconds'][name]
            decisions += r.get('decisions', 0)
            save()
        for name, lst in eps.items():
            n = len(lst)
            sr = 100.0 * sum(bool(e['success']) for e in lst) / n
            rc = 100.0 * sum(e['route_completion'] for e in lst) / n
            table.append((sc, name, n, sr, rc, cpu[name] / n))
        if 'oracle' in cpu:
            print(f'{sc}: {decisions} oracle decisions, {1000 * cpu["oracle"] / max(decisions, 1):.0f} ms CPU each '
                  '(the env included)', flush=True)
    print('\n| scenario | planner | episodes | SR % | RC % | CPU s / episode |\n|---|---|---|---|---|---|')
    for sc, name, n, sr, rc, c in table:
        print(f'| {sc} | {name} | {n} | {sr:.1f} | {rc:.1f} | {c:.0f} |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
