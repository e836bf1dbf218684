"""The ``pid_follower`` node: follows the latest ``plan`` and publishes ``cmd`` for every tick.

Per tick (the ``odom`` and ``sim/status`` of one stamp), the latest plan, whose poses are in the
``base_link`` of its stamp, is carried to the current pose through the odometry of both stamps and
tracked by the PID laws of :mod:`i2d_control.path_tracking`; the answer is stamped with the tick.
A plan older than ``stale_after`` seconds (simulation time) makes the car hold its lane (warned,
throttled). A NaN, empty or oversized path is rejected with the reason logged; the node goes on.

In ``lockstep`` the follower answers a tick on which a plan is due (``StepStatus.plan_due``) only
once the plan stamped with that tick has arrived (or ``plan_wait_timeout`` wall seconds passed),
so a lockstep run is the same whatever the CPU load.
"""
from __future__ import annotations

import dataclasses
import time
from collections import OrderedDict

import numpy as np
from geometry_msgs.msg import TwistStamped
from nav_msgs.msg import Odometry, Path
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from i2d_common.geometry import quaternion_to_yaw
from i2d_common.node_main import spin_node
from i2d_common.params import ParamSpec, declare, validate_update
from i2d_common.stamps import StampPairer, stamp_to_ns
from i2d_common.throttle import Throttle
from i2d_interfaces.msg import StepStatus

from .path_tracking import FollowerConfig, PathFollower, validate_path

QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                 depth=10, durability=DurabilityPolicy.VOLATILE)

#: FollowerConfig fields exposed as parameters, with descriptions and ranges.
FOLLOWER_PARAMS = (
    ParamSpec('target_speed', 'speed to hold (m/s); 7 km/h as the paper', (0.0, 30.0)),
    ParamSpec('max_speed', 'upper limit of the speed command (m/s)', (0.0, 40.0)),
    ParamSpec('lookahead', 'distance along the path where the heading error is taken (m)', (0.1, 20.0)),
    ParamSpec('kp_cross_track', 'P gain, yaw rate per metre of cross-track error (1/(m s))', (0.0, 50.0)),
    ParamSpec('ki_cross_track', 'I gain on the cross-track error', (0.0, 50.0)),
    ParamSpec('kd_cross_track', 'D gain on the cross-track error', (0.0, 50.0)),
    ParamSpec('k_heading', 'yaw rate per radian of heading error (1/s)', (0.0, 50.0)),
    ParamSpec('max_yaw_rate', 'yaw-rate command limit (rad/s)', (0.0, 10.0)),
    ParamSpec('stale_after', 'a plan older than this (s, simulation time) is stale: hold the lane', (0.05, 60.0)),
    ParamSpec('max_path_poses', 'paths with more poses are rejected', (1, 10000)),
    ParamSpec('max_path_extent', 'paths reaching farther than this (m) are rejected', (0.5, 1000.0)),
)
NODE_PARAMS = (
    ParamSpec('lockstep', 'wait for the plan of plan_due ticks before answering them'),
    ParamSpec('plan_wait_timeout', 'lockstep: wall seconds to wait for a due plan', (0.01, 60.0)),
)
HISTORY_TICKS = 2000


class PidFollowerNode(Node):
    def __init__(self, **kwargs):
        super().__init__('pid_follower', **kwargs)
        base = FollowerConfig()
        values = {s.name: declare(self, s, getattr(base, s.name)) for s in FOLLOWER_PARAMS}
        self.cfg = dataclasses.replace(base, **values)
        problem = self.cfg.check()
        if problem is not None:
            raise ValueError(f'invalid follower parameters: {problem}')
        self.lockstep = declare(self, NODE_PARAMS[0], True)
        self.plan_wait_timeout = declare(self, NODE_PARAMS[1], 1.0)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.follower = PathFollower(self.cfg)

        self.pub_cmd = self.create_publisher(TwistStamped, 'cmd', QOS)
        self.create_subscription(Path, 'plan', self._on_plan, QOS)
        self.create_subscription(Odometry, 'odom', lambda m: self._pairer.add('odom', stamp_to_ns(m.header.stamp), m), QOS)
        self.create_subscription(StepStatus, 'sim/status', lambda m: self._pairer.add('status', stamp_to_ns(m.header.stamp), m), QOS)
        self._pairer = StampPairer(('odom', 'status'), self._on_tick)
        self.create_timer(0.05, self._check_plan_wait)

        self._poses: OrderedDict[int, tuple[float, float, float]] = OrderedDict()
        self._plan: tuple[int, np.ndarray] | None = None  # (stamp ns, points (N, 2) in base_link)
        self._pending: tuple[int, Odometry, StepStatus, float] | None = None
        self._last_stamp: int | None = None
        self.rejected = 0
        # Per-tick warnings go through cheap gates (rclpy's own throttle costs ~0.2 ms per call).
        self._warn_reject, self._warn_wait, self._warn_hold = Throttle(1.0), Throttle(2.0), Throttle(2.0)
        self.get_logger().info(f'pid_follower ready: target {self.cfg.target_speed:.3f} m/s, lockstep={self.lockstep}')

    # ---------------------------------------------------------------- inputs
    def _on_plan(self, msg: Path) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        if msg.header.frame_id not in ('base_link', ''):
            return self._reject(f"plan in frame '{msg.header.frame_id}', expected 'base_link'")
        points = np.array([[p.pose.position.x, p.pose.position.y] for p in msg.poses], dtype=float).reshape(-1, 2)
        reason = validate_path(points, self.cfg)
        if reason is not None:
            return self._reject(reason)
        self._plan = (stamp, points)
        if self._pending is not None and self._pending[0] == stamp:
            pending, self._pending = self._pending, None
            self._answer(*pending[:3])

    def _reject(self, reason: str) -> None:
        self.rejected += 1
        if self._warn_reject():
            self.get_logger().warning(f'plan rejected: {reason}')

    def _on_tick(self, stamp: int, msgs: dict) -> None:
        odom, status = msgs['odom'], msgs['status']
        if status.step == 0:  # a new episode: earlier plans and poses belong to the last one
            self._poses.clear()
            if self._plan is not None and self._plan[0] != stamp:
                self._plan = None  # (a plan for this very tick may have arrived first: keep it)
            self._pending = None
            self.follower.reset()
            self._last_stamp = None
        self._poses[stamp] = _pose(odom)
        while len(self._poses) > HISTORY_TICKS:
            self._poses.popitem(last=False)
        if status.terminated or status.truncated:
            return
        if self.lockstep and status.plan_due and (self._plan is None or self._plan[0] != stamp):
            self._pending = (stamp, odom, status, time.monotonic())
            return
        self._answer(stamp, odom, status)

    def _check_plan_wait(self) -> None:
        if self._pending is not None and time.monotonic() - self._pending[3] > self.plan_wait_timeout:
            stamp, odom, status, _ = self._pending
            self._pending = None
            if self._warn_wait():
                self.get_logger().warning('due plan did not arrive in time; answering with the last one')
            self._answer(stamp, odom, status)

    # ---------------------------------------------------------------- output
    def _answer(self, stamp: int, odom: Odometry, status: StepStatus) -> None:
        dt = 0.05 if self._last_stamp is None else max(1e-3, (stamp - self._last_stamp) * 1e-9)
        self._last_stamp = stamp
        speed = float(odom.twist.twist.linear.x)
        pose_now = self._poses[stamp]
        fresh = None
        if self._plan is not None:
            plan_stamp, points = self._plan
            pose_then = self._poses.get(plan_stamp)
            if pose_then is None:
                self._reject('plan stamp matches no odometry of this episode')
                self._plan = None
            elif not self.follower.is_stale((stamp - plan_stamp) * 1e-9):
                fresh = (points, pose_then)
        if fresh is not None:
            v_cmd, w_cmd = self.follower.follow_plan(fresh[0], fresh[1], pose_now, speed, dt)
        else:
            if (status.step > 0 or self._plan is not None) and self._warn_hold():
                self.get_logger().warning('no fresh plan: holding the lane')
            v_cmd, w_cmd = self.follower.hold_lane(status.lane_offset, status.heading_error, speed, dt)
        msg = TwistStamped()
        msg.header.stamp = odom.header.stamp
        msg.header.frame_id = 'base_link'
        msg.twist.linear.x = float(v_cmd)
        msg.twist.angular.z = float(w_cmd)
        self.pub_cmd.publish(msg)

    def _on_set_parameters(self, params) -> SetParametersResult:
        reason = validate_update(params, FOLLOWER_PARAMS + NODE_PARAMS)
        if reason is not None:
            return SetParametersResult(successful=False, reason=reason)
        changes = {p.name: p.value for p in params if hasattr(self.cfg, p.name)}
        if changes:
            new_cfg = dataclasses.replace(self.cfg, **changes)
            problem = new_cfg.check()
            if problem is not None:
                return SetParametersResult(successful=False, reason=problem)
            self.cfg = new_cfg
            self.follower.cfg = new_cfg
        for p in params:
            if p.name == 'lockstep':
                self.lockstep = bool(p.value)
            elif p.name == 'plan_wait_timeout':
                self.plan_wait_timeout = float(p.value)
        return SetParametersResult(successful=True)


def _pose(odom: Odometry) -> tuple[float, float, float]:
    p = odom.pose.pose.position
    return float(p.x), float(p.y), quaternion_to_yaw(odom.pose.pose.orientation)


def main(args=None) -> int:
    return spin_node(PidFollowerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
