"""A rule-based lane-keeping / lane-changing planner (ROS-free core).

PRIVILEGED BASELINE: this planner reads the simulator's ground truth (the ego's lane state and
the other vehicles' poses), not pixels. It is a reference and a test fixture for the stack (it
publishes the same ``plan`` as the diffusion policy actor), not a method of the paper, and its
numbers must never be reported as a learned policy's.

Behaviour:

- Keep the current lane, steering towards its centre.
- If a vehicle in the ego's lane is ahead within ``trigger_gap`` (bumper to bumper; the paper's
  traffic drives at 1-5 km/h, slower than the ego's constant 7 km/h, so any vehicle ahead is
  slower unless ``traffic_speed`` says otherwise), change to an adjacent lane that exists and is
  free (no vehicle within ``free_gap_ahead`` ahead or ``free_gap_behind`` behind), preferring the
  one with the most room ahead (ties: ``prefer_left``). If neither is free, keep the lane.
- Hysteresis: once a lane change starts, the planner commits to the target lane until the ego is
  in it and within ``reach_tolerance`` of its centre. It aborts only if, before the ego has left
  its lane, the target lane is blocked within the much smaller ``abort_gap_ahead`` /
  ``abort_gap_behind``.
- No preferred lane: once the way is clear it stays in whatever lane it is in.
- Exploration (off by default; for recording world-model data): with probability ``explore_prob``
  per plan, an excursion starts: for the next ``explore_min_steps`` .. ``explore_max_steps`` plans
  (drawn uniformly) every plan is the straight line that crosses the lanes at one random slope
  (a non-zero bin's dY per m, in the lane's frame), expressed in ``base_link``: one bin held over
  all H steps, ``tan(atan(slope) - heading_error)``. Only lines that keep ``explore_margin`` from the road's edge over the
  excursion (about 1 m of travel per plan) are drawn, so exploring rarely ends an episode. The plans of one excursion agree with each other, so the frames that follow a
  plan really show the motion it asks for (a world model learns what a trajectory does from them);
  afterwards the rules steer back to a lane. Draws come from a generator seeded by
  ``explore_seed`` at construction, so a run is reproducible.

Output: the paper's action, ``H`` bins (dY per dX = 1 m step, see :mod:`.actions`). Each step
follows the slope of the target lane's centre line and removes ``lateral_gain`` of the remaining
lateral error to it, limited to the largest dY a bin can express; the steps are quantised one
after the other from the quantised positions, so the waypoints do not drift.

Geometry (``base_link``: x forward, y LEFT): with the ego's lane offset ``o`` (+ = left of centre)
and heading error ``h`` (ego heading - lane heading), the centre line of the lane ``k`` lanes to the
left (k < 0: right) is ``y_c(x) = (k * lane_width - o) / cos(h) - x * tan(h)``. Vehicles are placed
in lanes with the exact lane-aligned coordinates ``s = x cos h - y sin h`` (along the lane) and
``n = x sin h + y cos h + o`` (across, from the ego lane's centre, + = left).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from .actions import DEFAULT_ACTION_SPACE, ActionSpace

__all__ = ['RulePlannerConfig', 'RulePlanner']

MAX_HEADING_ERROR = 1.2
"""|heading_error| (rad) is clipped to this before the lane geometry (which needs < pi/2)."""


@dataclass
class RulePlannerConfig:
    """Thresholds and gains of the privileged rule-based planner (metres unless stated)."""

    trigger_gap: float = 15.0
    """A vehicle ahead in the ego's lane closer than this (bumper to bumper) starts a lane change."""
    free_gap_ahead: float = 12.0
    """An adjacent lane is free if no vehicle in it is ahead closer than this (bumper to bumper)."""
    free_gap_behind: float = 4.0
    """... and none is behind closer than this (bumper to bumper; alongside always blocks)."""
    abort_gap_ahead: float = 3.0
    """Abort a started lane change (ego not yet out of its lane) if a vehicle in the target lane
    is ahead closer than this..."""
    abort_gap_behind: float = 1.0
    """... or behind closer than this (alongside always aborts)."""
    reach_tolerance: float = 0.3
    """The lane change is done once the ego is in the target lane within this of its centre."""
    lateral_gain: float = 0.5
    """Fraction of the remaining lateral error to the target centre removed per 1 m step, (0, 1]."""
    ego_length: float = 4.8
    """Length of the ego vehicle, used for the bumper-to-bumper gaps."""
    min_lateral_overlap: float = 0.3
    """A vehicle occupies a lane if its footprint overlaps the lane by more than this across."""
    speed_margin: float = 0.3
    """With ``traffic_speed`` given, only vehicles slower than ego_speed - this (m/s) trigger."""
    ego_speed: float = 7.0 / 3.6
    """The ego's speed (m/s), used only with ``traffic_speed``."""
    prefer_left: bool = True
    """Between two equally free adjacent lanes, change to the left one (overtake on the left)."""
    explore_prob: float = 0.0
    """Probability per plan of starting an exploration excursion, [0, 1] (0 = never)."""
    explore_min_steps: int = 3
    """Fewest plans an excursion lasts (>= 1)."""
    explore_max_steps: int = 9
    """Most plans an excursion lasts (>= explore_min_steps)."""
    explore_seed: int = 0
    """Seed of the exploration draws."""
    explore_margin: float = 2.0
    """An excursion ends at least this far (m, ego centre) from the road's edge: half the car's
    width plus room to turn back."""

    def check(self) -> str | None:
        """Return the reason this config is unusable, or None (never raises)."""
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == 'prefer_left':
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                return f'{f.name}={v!r} must be a finite number'
            if v < 0.0:
                return f'{f.name}={v!r} must be >= 0'
        if not 0.0 <= self.explore_prob <= 1.0:
            return f'explore_prob={self.explore_prob!r} must be in [0, 1]'
        for name in ('explore_min_steps', 'explore_max_steps', 'explore_seed'):
            if int(getattr(self, name)) != getattr(self, name):
                return f'{name}={getattr(self, name)!r} must be an integer'
        if not 1 <= self.explore_min_steps <= self.explore_max_steps:
            return (f'need 1 <= explore_min_steps <= explore_max_steps, got '
                    f'{self.explore_min_steps}, {self.explore_max_steps}')
        if not 0.0 < self.lateral_gain <= 1.0:
            return f'lateral_gain={self.lateral_gain!r} must be in (0, 1]'
        if self.abort_gap_ahead > self.free_gap_ahead or self.abort_gap_behind > self.free_gap_behind:
            return 'abort gaps must not exceed the free gaps (else a started change can flip-flop)'
        return None


class RulePlanner:
    """Privileged rule-based planner: lane state + ground-truth traffic -> ``(H,)`` int bins.

    State between calls: the committed target lane of a lane change in progress (``target_lane``).
    Call :meth:`reset` at the start of each episode.
    """

    def __init__(self, cfg: RulePlannerConfig | None = None,
                 action_space: ActionSpace = DEFAULT_ACTION_SPACE) -> None:
        cfg = RulePlannerConfig() if cfg is None else cfg
        reason = cfg.check()
        if reason is not None:
            raise ValueError(f'invalid RulePlannerConfig: {reason}')
        self.cfg = cfg
        self.actions = action_space
        self._rng = np.random.default_rng(int(cfg.explore_seed))
        self.reset()

    def reset(self) -> None:
        """Forget any lane change in progress."""
        self.target_lane: int | None = None
        """Committed target lane index (0 = leftmost) of a lane change in progress, else None."""
        self.last_reason: str = 'reset'
        """Why the last plan chose its lane (for logs)."""
        self.excursion_left: int = 0
        """Plans left in the exploration excursion in progress (0 = none)."""
        self.excursion_slope: float = 0.0
        """Lateral slope (m per m along the lane, + = left) of the excursion in progress."""

    # --------------------------------------------------------------- traffic
    def _lane_frame(self, traffic: np.ndarray, lane_offset: float, heading_error: float,
                    lane_width: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per vehicle: along-lane s, across n (from the ego lane's centre), half extents."""
        x, y, yaw, length, width = (traffic[:, i] for i in range(5))
        c, s_ = math.cos(heading_error), math.sin(heading_error)
        s = x * c - y * s_
        n = x * s_ + y * c + lane_offset
        rel = yaw + heading_error  # vehicle yaw relative to the lane
        half_long = 0.5 * (np.abs(length * np.cos(rel)) + np.abs(width * np.sin(rel)))
        half_lat = 0.5 * (np.abs(length * np.sin(rel)) + np.abs(width * np.cos(rel)))
        return s, n, half_long, half_lat

    def _occupies(self, n: np.ndarray, half_lat: np.ndarray, k: int,
                  lane_width: float) -> np.ndarray:
        """Mask of vehicles whose footprint overlaps relative lane ``k`` (left +) enough."""
        centre = k * lane_width
        overlap = (np.minimum(n + half_lat, centre + 0.5 * lane_width)
                   - np.maximum(n - half_lat, centre - 0.5 * lane_width))
        return overlap > self.cfg.min_lateral_overlap

    def _gaps(self, s: np.ndarray, half_long: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bumper-to-bumper gap ahead (s > 0) and behind (s < 0); negative = alongside."""
        reach = half_long + 0.5 * self.cfg.ego_length
        return s - reach, -s - reach

    def _lane_is_clear(self, k: int, geo: tuple, lane_width: float, ahead: float,
                       behind: float) -> tuple[bool, float]:
        """(clear, room ahead) of relative lane k with the given gap thresholds."""
        s, n, half_long, half_lat = geo
        occ = self._occupies(n, half_lat, k, lane_width)
        if not np.any(occ):
            return True, math.inf
        gap_ahead, gap_behind = self._gaps(s[occ], half_long[occ])
        is_ahead = s[occ] >= 0.0
        blocked = np.where(is_ahead, gap_ahead < ahead, gap_behind < behind)
        room = gap_ahead[is_ahead].min() if np.any(is_ahead) else math.inf
        return not bool(np.any(blocked)), float(room)

    def _clean_traffic(self, traffic: Any, traffic_speed: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """(N, 5) poses that can be placed (finite, not the ego itself) and their 'slower' mask."""
        tr = np.zeros((0, 5)) if traffic is None else np.asarray(traffic, dtype=np.float64)
        if tr.size == 0:
            tr = np.zeros((0, 5))
        if tr.ndim != 2 or tr.shape[1] != 5:
            raise ValueError(f'traffic must have shape (N, 5), got {tr.shape}')
        finite = np.all(np.isfinite(tr), axis=1)
        slower = np.ones(len(tr), dtype=bool)
        if traffic_speed is not None:
            sp = np.asarray(traffic_speed, dtype=np.float64).reshape(-1)
            if sp.shape != (len(tr),):
                raise ValueError(f'traffic_speed must have shape ({len(tr)},), got {sp.shape}')
            slower = ~(sp >= self.cfg.ego_speed - self.cfg.speed_margin)  # NaN speed: slower
        # A vehicle with a NaN pose cannot be placed; one centred on the ego is the ego itself.
        keep = finite & ~(np.hypot(np.nan_to_num(tr[:, 0]), np.nan_to_num(tr[:, 1])) < 0.5)
        return tr[keep], slower[keep]

    def lane_rooms(self, lane_index: int, lane_count: int, lane_width: float, lane_offset: float,
                   heading_error: float, traffic: Any = None, lanes: tuple[int, ...] = (1, 0, -1)) -> np.ndarray:
        """Room ahead (bumper to bumper, m) in each relative lane k of ``lanes`` (+1 = the lane to the
        left, 0 = the ego's, -1 = right): ``inf`` if nothing is ahead in it, NaN if the lane does not
        exist. The same lane geometry as :meth:`plan` (arguments as there)."""
        heading_error = min(max(float(heading_error), -MAX_HEADING_ERROR), MAX_HEADING_ERROR)
        tr, _ = self._clean_traffic(traffic)
        geo = self._lane_frame(tr, float(lane_offset), heading_error, float(lane_width))
        out = np.full(len(lanes), np.nan)
        for j, k in enumerate(lanes):
            if 0 <= int(lane_index) - k < int(lane_count):
                out[j] = self._lane_is_clear(k, geo, float(lane_width), 0.0, 0.0)[1]
        return out

    # ------------------------------------------------------------------ plan
    def plan(self, lane_index: int, lane_count: int, lane_width: float, lane_offset: float,
             heading_error: float, traffic: Any = None,
             traffic_speed: Any = None) -> np.ndarray:
        """Plan the next ``H`` steps -> ``(H,)`` int64 bins.

        ``lane_index`` (0 = leftmost) of ``lane_count`` lanes of ``lane_width`` m; ``lane_offset``
        (m, + = ego left of its lane centre); ``heading_error`` (rad, ego heading - lane heading);
        ``traffic`` ``(N, 5)`` of the other vehicles in base_link: x, y (m), yaw (rad), length,
        width (m); None or ``(0, 5)`` for none. ``traffic_speed`` ``(N,)`` m/s, optional: if given,
        only vehicles slower than the ego trigger a lane change. A vehicle with a NaN pose, or
        centred within 0.5 m of the ego (the ego itself), is ignored. Raises ValueError if the
        lane index is not in [0, lane_count), lane_width <= 0, or a lane value is NaN / inf.
        """
        lane_index, lane_count = int(lane_index), int(lane_count)
        if lane_count < 1 or not 0 <= lane_index < lane_count:
            raise ValueError(f'need 0 <= lane_index < lane_count, got {lane_index}, {lane_count}')
        for name, v in (('lane_width', lane_width), ('lane_offset', lane_offset),
                        ('heading_error', heading_error)):
            if not math.isfinite(float(v)):
                raise ValueError(f'{name} must be finite, got {v!r}')
        lane_width, lane_offset, heading_error = float(lane_width), float(lane_offset), float(heading_error)
        if lane_width <= 0.0:
            raise ValueError(f'lane_width must be > 0, got {lane_width}')
        # A car turned across the road (an episode about to end) still gets a plan back to the
        # lane rather than an exception: the lane geometry is taken at a bounded angle.
        heading_error = min(max(heading_error, -MAX_HEADING_ERROR), MAX_HEADING_ERROR)
        if self._exploring(lane_index, lane_count, lane_width, lane_offset):
            dy = math.tan(math.atan(self.excursion_slope) - heading_error) * self.actions.dx
            return np.full(self.actions.horizon, int(self.actions.dy_to_bins(dy)), dtype=np.int64)
        tr, slower = self._clean_traffic(traffic, traffic_speed)
        geo = self._lane_frame(tr, lane_offset, heading_error, lane_width)

        target, self.last_reason = self._choose_target(lane_index, lane_count, lane_width,
                                                       lane_offset, geo, slower)
        k = lane_index - target  # lanes to the left (+) of the ego's lane
        return self._bins_towards(k * lane_width, lane_offset, heading_error)

    def _exploring(self, lane_index: int, lane_count: int, lane_width: float, lane_offset: float) -> bool:
        """Advance the exploration excursion (start one with probability ``explore_prob``);
        True if this plan belongs to one."""
        cfg = self.cfg
        if self.excursion_left == 0 and cfg.explore_prob > 0.0 and self._rng.random() < cfg.explore_prob:
            # Room (m) from the ego's centre to each road edge, less the margin; one plan ~ dX.
            room_left = (lane_index + 0.5) * lane_width - lane_offset - cfg.explore_margin
            room_right = (lane_count - lane_index - 0.5) * lane_width + lane_offset - cfg.explore_margin
            choices = []  # (bin, longest excursion that stays on the road)
            for b, c in enumerate(self.actions.bin_centres):
                if abs(c) > 1e-9:
                    room = room_left if c > 0 else room_right
                    longest = min(cfg.explore_max_steps, int(max(room, 0.0) / (abs(c) * self.actions.dx)))
                    if longest >= cfg.explore_min_steps:
                        choices.append((b, longest))
            if choices:
                b, longest = choices[int(self._rng.integers(len(choices)))]
                self.excursion_slope = float(self.actions.bin_centres[b] / self.actions.dx)
                self.excursion_left = int(self._rng.integers(cfg.explore_min_steps, longest + 1))
                self.target_lane = None  # the rules decide afresh once the excursion ends
        if self.excursion_left == 0:
            return False
        self.excursion_left -= 1
        self.last_reason = (f'exploring: a line at {self.excursion_slope:+.1f} m per m across the lanes '
                            f'({self.excursion_left} more plans)')
        return True

    def _choose_target(self, lane_index: int, lane_count: int, lane_width: float,
                       lane_offset: float, geo: tuple, slower: np.ndarray) -> tuple[int, str]:
        """(target lane index, reason); updates the commitment ``target_lane``."""
        cfg = self.cfg
        s, n, half_long, half_lat = geo
        note = ''
        if self.target_lane is not None:
            # The road may have lost lanes since: never keep a target off the road.
            target = self.target_lane = min(max(self.target_lane, 0), lane_count - 1)
            k = lane_index - target
            if k == 0 and abs(lane_offset) <= cfg.reach_tolerance:
                self.target_lane = None
                note = 'lane change done; '
            elif k == 0:
                return target, 'reaching the target lane centre'
            elif abs(k) == 1:
                clear, _ = self._lane_is_clear(k, geo, lane_width, cfg.abort_gap_ahead,
                                               cfg.abort_gap_behind)
                if clear:
                    return target, f'changing to lane {target} (committed)'
                self.target_lane = None
                note = 'lane change aborted, target lane blocked; '
            else:
                self.target_lane = None
                note = 'lane change dropped, target lane not adjacent; '

        occ = self._occupies(n, half_lat, 0, lane_width) & slower
        gap_ahead, _ = self._gaps(s, half_long)
        blockers = occ & (s >= 0.0) & (gap_ahead < cfg.trigger_gap)
        if not np.any(blockers):
            return lane_index, note + 'keeping lane, clear ahead'
        candidates = []
        for k, side_pref in ((+1, cfg.prefer_left), (-1, not cfg.prefer_left)):
            t = lane_index - k
            if not 0 <= t < lane_count:
                continue  # never plan off the road's lanes
            clear, room = self._lane_is_clear(k, geo, lane_width, cfg.free_gap_ahead,
                                              cfg.free_gap_behind)
            if clear:
                candidates.append((room, side_pref, t))
        if not candidates:
            return lane_index, note + 'keeping lane, blocked ahead and no free adjacent lane'
        _, _, t = max(candidates)
        self.target_lane = t
        return t, note + f'changing to lane {t}, blocked ahead'

    def _bins_towards(self, centre_offset: float, lane_offset: float,
                      heading_error: float) -> np.ndarray:
        """Bins that steer the ego towards the centre line ``centre_offset`` m left of its lane's
        centre: each 1 m step removes ``lateral_gain`` of the remaining error, quantised."""
        a = self.actions
        c, t = math.cos(heading_error), math.tan(heading_error)
        centres = a.bin_centres
        gain = self.cfg.lateral_gain
        y = 0.0
        error = (centre_offset - lane_offset) / c  # target centre line minus y, at x = 0
        bins = np.empty(a.horizon, dtype=np.int64)
        for i in range(a.horizon):
            # Follow the centre line's slope (feed-forward) and remove `gain` of the error.
            b = int(a.dy_to_bins(-a.dx * t + gain * error))
            bins[i] = b
            y += centres[b]  # continue from the quantised position: no drift
            error = (centre_offset - lane_offset) / c - a.step_x[i] * t - y
        return bins
