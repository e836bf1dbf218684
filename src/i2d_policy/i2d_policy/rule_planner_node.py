"""The ``rule_planner`` node: a privileged rule-based planner that publishes ``plan`` like the DPA.

It is a baseline and a test fixture, not a learned policy: it reads the simulator's ground truth
(``sim/status`` for the ego's lane, ``sim/traffic`` for the other cars) instead of pixels. On every
tick where a plan is due (``StepStatus.plan_due``) it publishes H = 9 poses in ``base_link``
(x = 1..H m, y = cumulative dY in the paper's 11 bins), stamped with the tick, exactly as the
``dpa_policy`` node does.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from geometry_msgs.msg import PoseArray
from nav_msgs.msg import Path
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Header

from i2d_common.geometry import quaternion_to_yaw
from i2d_common.node_main import spin_node
from i2d_common.params import ParamSpec, declare
from i2d_common.stamps import StampPairer, stamp_to_ns
from i2d_interfaces.msg import StepStatus

from .actions import DEFAULT_ACTION_SPACE, waypoints_to_path
from .rule_planner import RulePlanner, RulePlannerConfig

QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                 depth=10, durability=DurabilityPolicy.VOLATILE)

#: Size assumed for the traffic poses (sim/traffic carries poses only), m.
VEHICLE_LENGTH, VEHICLE_WIDTH = 5.0, 2.0


class RulePlannerNode(Node):
    def __init__(self, **kwargs):
        super().__init__('rule_planner', **kwargs)
        base = RulePlannerConfig()
        specs = [ParamSpec(f.name, f'RulePlannerConfig.{f.name} (see i2d_policy/rule_planner.py)')
                 for f in dataclasses.fields(base)
                 if isinstance(getattr(base, f.name), (int, float, bool))]
        values = {s.name: declare(self, s, getattr(base, s.name)) for s in specs}
        self.planner = RulePlanner(dataclasses.replace(base, **values))
        self.actions = DEFAULT_ACTION_SPACE
        self.pub_plan = self.create_publisher(Path, 'plan', QOS)
        self._pairer = StampPairer(('status', 'traffic'), self._on_tick)
        self.create_subscription(StepStatus, 'sim/status',
                                 lambda m: self._pairer.add('status', stamp_to_ns(m.header.stamp), m), QOS)
        self.create_subscription(PoseArray, 'sim/traffic',
                                 lambda m: self._pairer.add('traffic', stamp_to_ns(m.header.stamp), m), QOS)
        self.plans = 0
        self.get_logger().info('rule_planner ready (privileged baseline: reads ground truth)')

    def _on_tick(self, stamp: int, msgs: dict) -> None:
        status, traffic = msgs['status'], msgs['traffic']
        if status.step == 0:
            self.planner.reset()
        if not status.plan_due or status.terminated or status.truncated:
            return
        try:
            bins = self.planner.plan(int(status.lane_index), int(status.lane_count),
                                     float(status.lane_width), float(status.lane_offset),
                                     float(status.heading_error), _traffic_array(traffic))
        except ValueError as exc:  # inconsistent lane state: no plan (the follower holds the lane)
            self.get_logger().warning(f'no plan for tick {status.step}: {exc}', throttle_duration_sec=2.0)
            return
        waypoints = self.actions.bins_to_waypoints(bins)
        self.pub_plan.publish(waypoints_to_path(waypoints, Header(stamp=status.header.stamp, frame_id='base_link')))
        self.plans += 1


def _traffic_array(msg: PoseArray) -> np.ndarray:
    rows = []
    for p in msg.poses:
        rows.append((p.position.x, p.position.y, quaternion_to_yaw(p.orientation),
                     VEHICLE_LENGTH, VEHICLE_WIDTH))
    return np.array(rows, dtype=float).reshape(-1, 5)


def main(args=None) -> int:
    return spin_node(RulePlannerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
