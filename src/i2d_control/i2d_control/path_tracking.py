"""PID path following: the planner's waypoints -> (speed, yaw-rate) commands (ROS-free core).

The paper's ego "maintains a constant velocity of 7 km/h and follows the output waypoint
trajectory via a default PID controller". Here that controller is:

- yaw rate  = ``k_heading * heading_error + PID(cross_track)``, clipped to ``±max_yaw_rate``;
- speed     = ``target_speed + PI(target_speed - speed)``, clipped to ``[0, max_speed]``.

Frames follow ROS: ``base_link`` x forward, y LEFT, yaw counter-clockwise. Both errors are signed
so that "the path is to the left" gives a positive (left) yaw rate:

- ``cross_track`` > 0: the path lies to the left of the car;
- ``heading_error`` > 0: the path direction (at the lookahead point) is turned left of the car.

A plan is a polyline of points in the ``base_link`` of the pose where it was planned; its true
start is that pose's origin (the car when it planned). :func:`transform_path` carries the points to
the current ``base_link``; :func:`plan_start` gives where that start now lies. Pass it as
``start=`` to :func:`tracking_errors` / :meth:`PathFollower.follow_path`, or call
:meth:`PathFollower.follow_plan` that does both. Without a ``start`` the polyline is used as it is,
its first segment extended backwards (and its last one forwards), which is nearly the same for
plans whose first steps have the same dY.

:func:`simulate_unicycle` is a small kinematic unicycle used to tune and test the gains.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Sequence

import numpy as np

from .pid import PID, PIDGains

__all__ = [
    'FollowerConfig',
    'PathFollower',
    'relative_pose',
    'transform_path',
    'plan_start',
    'tracking_errors',
    'validate_path',
    'wrap_angle',
    'simulate_unicycle',
]

Pose = Sequence[float]  # (x, y, yaw) in map: metres, metres, radians


@dataclass
class FollowerConfig:
    """Gains and limits of the PID path follower (the node exposes each field as a parameter).

    Defaults tuned on :func:`simulate_unicycle` at 7 km/h, dt = 0.05 s: a 1 m lateral offset to a
    straight path is removed with 1.6 % overshoot, inside ±5 cm after 2.9 s and ±2 cm after 3.2 s;
    a 4 m-over-9 m lane-change path is followed within 0.43 m (corners cut), 8 mm overshoot; a
    0.02 rad/s yaw-rate bias is integrated away; from rest through a 0.5 s speed lag the speed
    overshoots 3.4 % and is inside 2 % after 3.8 s.
    """

    target_speed: float = 7.0 / 3.6
    """Speed to hold, m/s (the paper's 7 km/h). Range [0, max_speed]."""
    max_speed: float = 3.0
    """Upper limit of the speed command, m/s. Range [0, 30]."""
    lookahead: float = 2.0
    """Arc length ahead of the closest path point where the heading error is taken, m. [0.5, 10]."""
    heading_window: float = 1.0
    """Length of the chord around the lookahead point that defines the path direction, m. [0.1, 5]."""
    kp_cross_track: float = 0.8
    """Yaw rate per metre of cross-track error, rad/(s m). Range [0, 5]."""
    ki_cross_track: float = 0.1
    """Yaw rate per metre-second of integrated cross-track error, rad/(s^2 m). Range [0, 1]."""
    kd_cross_track: float = 0.0
    """Yaw rate per m/s of cross-track error rate, rad/m (k_heading already damps). Range [0, 2]."""
    cross_track_integral_limit: float = 0.5
    """Anti-windup clamp of the cross-track integral, m s (ki * limit = 0.05 rad/s of bias). [0, 20]."""
    cross_track_integral_zone: float = 0.1
    """The cross-track error is integrated only while |error| <= this, m (no windup while a large
    offset is being removed). Range [0, 10]."""
    k_heading: float = 2.0
    """Yaw rate per radian of heading error, 1/s. Range [0, 10]."""
    max_yaw_rate: float = 0.6
    """Yaw-rate command limit, rad/s (0.6 at 7 km/h is a 3.2 m turn radius). Range (0, 3]."""
    kp_speed: float = 1.0
    """Speed loop P gain, (m/s) per (m/s) of speed error. Range [0, 5]."""
    ki_speed: float = 0.5
    """Speed loop I gain, (m/s) per (m/s * s) of speed error. Range [0, 5]."""
    speed_integral_limit: float = 0.3
    """Anti-windup clamp of the speed-error integral, m. Range [0, 20]."""
    stale_after: float = 1.5
    """A plan older than this (s, simulation time) is stale: hold the lane instead. (0, 60]."""
    max_path_poses: int = 50
    """Paths with more poses than this are rejected. Range [1, 10000]."""
    max_path_extent: float = 30.0
    """Paths with a point farther than this from the car are rejected, m. Range (0, 1000]."""

    def check(self) -> str | None:
        """Reason this config cannot be used, or None (never raises).

        Only impossible values are refused (NaN, negative gains or limits, a non-positive
        lookahead, heading window, yaw-rate limit, staleness or path limits); the ranges in the
        field docstrings are advice for parameter descriptors. A target_speed above max_speed is
        allowed: the command is clipped to max_speed.
        """
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                return f'{f.name}={v!r} must be a finite number'
            if v < 0:
                return f'{f.name}={v!r} must be >= 0'
        for name in _POSITIVE_FIELDS:
            if getattr(self, name) <= 0:
                return f'{name}={getattr(self, name)!r} must be > 0'
        if self.max_path_poses < 1 or int(self.max_path_poses) != self.max_path_poses:
            return f'max_path_poses={self.max_path_poses!r} must be an integer >= 1'
        return None


_POSITIVE_FIELDS = ('lookahead', 'heading_window', 'max_yaw_rate', 'stale_after',
                    'max_path_extent')


# ------------------------------------------------------------------ geometry
def wrap_angle(a: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def relative_pose(pose_from: Pose, pose_to: Pose) -> tuple[float, float, float]:
    """``pose_to`` expressed in the frame of ``pose_from`` (both (x, y, yaw) in the same frame)."""
    x0, y0, th0 = (float(v) for v in pose_from)
    x1, y1, th1 = (float(v) for v in pose_to)
    dx, dy = x1 - x0, y1 - y0
    c, s = math.cos(th0), math.sin(th0)
    return c * dx + s * dy, -s * dx + c * dy, wrap_angle(th1 - th0)


def transform_path(points: Any, pose_at_plan: Pose, pose_now: Pose) -> np.ndarray:
    """``(N, 2)`` points in the base_link of ``pose_at_plan`` -> ``(N, 2)`` in that of ``pose_now``.

    Both poses are (x, y, yaw) in map, e.g. the odometry at the plan's stamp and at this tick.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    rx, ry, rth = relative_pose(pose_now, pose_at_plan)
    c, s = math.cos(rth), math.sin(rth)
    rot = np.array([[c, -s], [s, c]])
    return pts @ rot.T + np.array([rx, ry])


def plan_start(pose_at_plan: Pose, pose_now: Pose) -> np.ndarray:
    """``(2,)`` where a plan's start (the car's position when it planned) lies in base_link now."""
    return transform_path(np.zeros((1, 2)), pose_at_plan, pose_now)[0]


def _point_at(pts: np.ndarray, cum: np.ndarray, units: np.ndarray, s: float) -> np.ndarray:
    """Point at arc length ``s`` on the polyline, extended linearly beyond both ends."""
    if s <= 0.0:
        return pts[0] + s * units[0]
    j = int(np.searchsorted(cum, s, side='right')) - 1
    j = min(j, len(units) - 1)
    return pts[j] + (s - cum[j]) * units[j]


def tracking_errors(path: Any, lookahead: float, start: Any = None,
                    heading_window: float = 1.0) -> tuple[float, float]:
    """``(cross_track, heading_error)`` of the car (at the origin, heading +x) w.r.t. a path.

    ``path`` is ``(N, 2)`` in the current base_link. If ``start`` (a point, e.g. ``(0, 0)`` for a
    path planned at the current pose, or :func:`plan_start` for an older one) is given it is
    prepended as the path's first point. The polyline is extended along its first segment
    backwards and its last one forwards.

    - ``cross_track``: signed distance from the car to the closest point of the polyline,
      + = the path lies to the LEFT of the car.
    - ``heading_error``: direction of the path at arc length ``lookahead`` past that closest point
      (the chord of length ``heading_window`` centred there), relative to the car heading,
      + = the path turns left. Wrapped to [-pi, pi).

    Raises ValueError on an empty path, NaN / inf, or a wrong shape.
    """
    pts = np.asarray(path, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f'path must have shape (N, 2), got {pts.shape}')
    if start is not None:
        pts = np.vstack([np.asarray(start, dtype=np.float64).reshape(1, 2), pts])
    if len(pts) == 0:
        raise ValueError('path is empty')
    if not np.all(np.isfinite(pts)):
        raise ValueError('path contains NaN or inf')
    # Drop zero-length segments (repeated points): they have no direction.
    keep = np.ones(len(pts), dtype=bool)
    keep[1:] = np.hypot(*np.diff(pts, axis=0).T) > 1e-9
    pts = pts[keep]
    if len(pts) == 1:
        # A single point: head for it (the car's own position is the implied start).
        p = pts[0]
        if np.hypot(p[0], p[1]) <= 1e-9:
            return 0.0, 0.0
        return 0.0, wrap_angle(math.atan2(p[1], p[0]))

    seg = np.diff(pts, axis=0)                      # (M, 2)
    length = np.hypot(seg[:, 0], seg[:, 1])         # (M,)
    units = seg / length[:, None]                   # (M, 2)
    cum = np.concatenate([[0.0], np.cumsum(length)])  # (M+1,) arc length at each vertex

    # Projection of the origin on every segment; the first may extend backwards, the last forwards.
    t = -np.einsum('ij,ij->i', pts[:-1], units)     # (M,) along-segment coordinate of the origin
    lo = np.zeros_like(t)
    hi = length.copy()
    lo[0] = -np.inf
    hi[-1] = np.inf
    t = np.clip(t, lo, hi)
    closest = pts[:-1] + t[:, None] * units         # (M, 2)
    dist = np.hypot(closest[:, 0], closest[:, 1])
    i = int(np.argmin(dist))
    q, u = closest[i], units[i]
    cross_track = float(u[0] * q[1] - u[1] * q[0])  # u x (q - origin): + when the path is left

    s_la = cum[i] + t[i] + float(lookahead)
    half = 0.5 * float(heading_window)
    a = _point_at(pts, cum, units, s_la - half)
    b = _point_at(pts, cum, units, s_la + half)
    d = b - a
    if np.hypot(d[0], d[1]) <= 1e-9:
        d = u
    heading_error = wrap_angle(math.atan2(d[1], d[0]))
    return cross_track, heading_error


def validate_path(points: Any, cfg: FollowerConfig) -> str | None:
    """Reason a plan's points (``(N, 2)`` in its base_link) are unusable, or None if they are fine.

    Rejected: a wrong shape, no points, NaN / inf, more than ``cfg.max_path_poses`` points, a point
    farther than ``cfg.max_path_extent`` from the car, x not strictly increasing (the paper's plans
    advance dX = 1 m per step).
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or (pts.size and pts.shape[1] != 2):
        return f'path must have shape (N, 2), got {pts.shape}'
    n = len(pts)
    if n == 0:
        return 'path is empty'
    if not np.all(np.isfinite(pts)):
        bad = int(np.argmax(~np.all(np.isfinite(pts), axis=1)))
        return f'path has NaN or inf (pose {bad})'
    if n > cfg.max_path_poses:
        return f'path has {n} poses, more than max_path_poses={cfg.max_path_poses}'
    extent = float(np.max(np.hypot(pts[:, 0], pts[:, 1])))
    if extent > cfg.max_path_extent:
        return f'path reaches {extent:.2f} m from the car, more than max_path_extent={cfg.max_path_extent}'
    dx = np.diff(pts[:, 0])
    if np.any(dx <= 0.0):
        k = int(np.argmax(dx <= 0.0))
        return f'path x is not strictly increasing (pose {k + 1}: {pts[k + 1, 0]:.3f} <= {pts[k, 0]:.3f})'
    return None


# ------------------------------------------------------------------ follower
class PathFollower:
    """The PID path follower: errors -> (speed_cmd m/s, yaw_rate_cmd rad/s), state between ticks.

    Assigning ``follower.cfg = new_cfg`` takes new gains and limits at once and keeps the loops'
    state (raises ValueError if ``new_cfg.check()`` finds a problem).
    """

    def __init__(self, cfg: FollowerConfig | None = None) -> None:
        self._cross_pid = PID(PIDGains())
        self._speed_pid = PID(PIDGains())
        self._mode: str | None = None
        self.cfg = FollowerConfig() if cfg is None else cfg

    @property
    def cfg(self) -> FollowerConfig:
        return self._cfg

    @cfg.setter
    def cfg(self, cfg: FollowerConfig) -> None:
        reason = cfg.check()
        if reason is not None:
            raise ValueError(f'invalid FollowerConfig: {reason}')
        self._cfg = cfg
        self._cross_pid.gains = PIDGains(
            kp=cfg.kp_cross_track, ki=cfg.ki_cross_track, kd=cfg.kd_cross_track,
            integral_limit=cfg.cross_track_integral_limit, output_limit=cfg.max_yaw_rate,
            integral_zone=cfg.cross_track_integral_zone)
        self._speed_pid.gains = PIDGains(
            kp=cfg.kp_speed, ki=cfg.ki_speed, kd=0.0,
            integral_limit=cfg.speed_integral_limit,
            output_limit=max(cfg.max_speed, 1e-9))

    def reset(self) -> None:
        """Forget the loops' integrals and previous errors (a new episode)."""
        self._cross_pid.reset()
        self._speed_pid.reset()
        self._mode = None

    def is_stale(self, plan_age: float) -> bool:
        """True if a plan ``plan_age`` seconds old should no longer be followed."""
        return not (plan_age <= self._cfg.stale_after)

    def _set_mode(self, mode: str) -> None:
        # The cross-track of a path and of the lane centre are different signals: do not let the
        # integral or the derivative of one leak into the other.
        if mode != self._mode:
            self._cross_pid.reset()
            self._mode = mode

    def follow(self, cross_track: float, heading_error: float, speed: float,
               dt: float) -> tuple[float, float]:
        """One tick of the control laws -> ``(speed_cmd, yaw_rate_cmd)``, both clipped.

        ``cross_track`` (m, + = path to the left), ``heading_error`` (rad, + = path turns left),
        ``speed`` the measured speed (m/s), ``dt`` seconds since the last tick (> 0).
        Raises ValueError on non-finite inputs or dt <= 0.
        """
        cfg = self._cfg
        for name, v in (('cross_track', cross_track), ('heading_error', heading_error),
                        ('speed', speed)):
            if not math.isfinite(float(v)):
                raise ValueError(f'{name} must be finite, got {v!r}')
        if self._mode is None:
            self._mode = 'path'
        yaw_rate = cfg.k_heading * float(heading_error) + self._cross_pid.step(cross_track, dt)
        yaw_rate = min(max(yaw_rate, -cfg.max_yaw_rate), cfg.max_yaw_rate)
        speed_cmd = cfg.target_speed + self._speed_pid.step(cfg.target_speed - float(speed), dt)
        speed_cmd = min(max(speed_cmd, 0.0), cfg.max_speed)
        return speed_cmd, yaw_rate

    def follow_path(self, path_now: Any, speed: float, dt: float,
                    start: Any = None) -> tuple[float, float]:
        """Track ``path_now`` (``(N, 2)`` in the current base_link) -> ``(speed_cmd, yaw_rate_cmd)``.

        ``start``: where the plan started, in the current base_link (see :func:`plan_start`);
        None uses the polyline as it is (first segment extended backwards).
        """
        self._set_mode('path')
        ct, he = tracking_errors(path_now, self._cfg.lookahead, start=start,
                                 heading_window=self._cfg.heading_window)
        return self.follow(ct, he, speed, dt)

    def follow_plan(self, points: Any, pose_at_plan: Pose, pose_now: Pose, speed: float,
                    dt: float) -> tuple[float, float]:
        """Track a plan given in the base_link of ``pose_at_plan`` from ``pose_now`` (map poses).

        The same as ``follow_path(transform_path(points, ...), start=plan_start(...))``.
        """
        path_now = transform_path(points, pose_at_plan, pose_now)
        return self.follow_path(path_now, speed, dt, start=plan_start(pose_at_plan, pose_now))

    def hold_lane(self, lane_offset: float, lane_heading_error: float, speed: float,
                  dt: float) -> tuple[float, float]:
        """No fresh plan: steer back to the lane centre -> ``(speed_cmd, yaw_rate_cmd)``.

        ``lane_offset``: the car's offset from the lane centre (m, + = car is LEFT of the centre);
        ``lane_heading_error``: car heading minus lane heading (rad, + = car turned left), as in
        ``StepStatus``. The lane centre is then a path at cross-track ``-lane_offset`` heading
        ``-lane_heading_error``.
        """
        self._set_mode('lane')
        return self.follow(-float(lane_offset), -float(lane_heading_error), speed, dt)


# ----------------------------------------------------------------------- sim
def simulate_unicycle(follower: PathFollower, path_map: Any, pose0: Pose, duration: float,
                      dt: float = 0.05, speed0: float | None = None,
                      speed_tau: float = 0.0, yaw_rate_bias: float = 0.0) -> np.ndarray:
    """Close the loop on a kinematic unicycle that follows a fixed path given in map.

    Every tick the path is expressed in the car's base_link, ``follower.follow_path`` gives
    ``(v_cmd, w_cmd)``, the yaw rate is applied at once and the speed through a first-order lag of
    ``speed_tau`` seconds (0: at once); ``yaw_rate_bias`` (rad/s) is added to the applied yaw rate
    (an actuator bias, for the integral term to remove). Returns ``(T+1, 6)`` rows of ``(t, x, y, yaw, v, w_cmd)``.
    """
    path_map = np.asarray(path_map, dtype=np.float64)
    x, y, yaw = (float(v) for v in pose0)
    v = follower.cfg.target_speed if speed0 is None else float(speed0)
    n = int(round(duration / dt))
    out = np.zeros((n + 1, 6))
    out[0] = (0.0, x, y, yaw, v, 0.0)
    world = (0.0, 0.0, 0.0)
    for k in range(1, n + 1):
        v_cmd, w_cmd = follower.follow_path(transform_path(path_map, world, (x, y, yaw)), v, dt)
        w = w_cmd + yaw_rate_bias
        mid = yaw + 0.5 * w * dt
        x += v * math.cos(mid) * dt
        y += v * math.sin(mid) * dt
        yaw = wrap_angle(yaw + w * dt)
        v = v_cmd if speed_tau <= 0.0 else v + (v_cmd - v) * (1.0 - math.exp(-dt / speed_tau))
        out[k] = (k * dt, x, y, yaw, v, w_cmd)
    return out
