"""rule_planner in-process: a plan on plan_due ticks, as the DPA publishes it."""
from __future__ import annotations

import pytest
from geometry_msgs.msg import Pose, PoseArray
from nav_msgs.msg import Path
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from i2d_common.stamps import ns_to_stamp, stamp_to_ns
from i2d_interfaces.msg import StepStatus
from i2d_policy.actions import DEFAULT_ACTION_SPACE
from ros_helpers import spin_until


@pytest.fixture
def rig(ros_context):
    from i2d_policy.rule_planner_node import QOS, RulePlannerNode

    planner = RulePlannerNode(context=ros_context)
    peer = Node('fake_bridge', context=ros_context)
    pubs = (peer.create_publisher(StepStatus, 'sim/status', QOS),
            peer.create_publisher(PoseArray, 'sim/traffic', QOS))
    plans: list[Path] = []
    peer.create_subscription(Path, 'plan', plans.append, QOS)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(planner)
    ex.add_node(peer)
    assert spin_until(ex, lambda: all(p.get_subscription_count() for p in pubs)
                      and peer.count_publishers('plan') > 0, 30)
    yield ex, pubs, plans
    ex.shutdown()
    planner.destroy_node()
    peer.destroy_node()


def _tick(pubs, step, plan_due, cars=(), lane_index=1):
    stamp = ns_to_stamp((step + 1) * 50_000_000)
    status = StepStatus()
    status.header.stamp = stamp
    status.step, status.plan_due = step, plan_due
    status.lane_index, status.lane_count, status.lane_width = lane_index, 3, 4.0
    traffic = PoseArray()
    traffic.header.stamp = stamp
    traffic.header.frame_id = 'base_link'
    for x, y in cars:
        p = Pose()
        p.position.x, p.position.y = float(x), float(y)
        p.orientation.w = 1.0
        traffic.poses.append(p)
    pubs[1].publish(traffic)
    pubs[0].publish(status)
    return stamp


def test_plans_only_on_due_ticks_with_the_tick_stamp(rig):
    ex, pubs, plans = rig
    _tick(pubs, 0, plan_due=False)
    stamp = _tick(pubs, 1, plan_due=True)
    assert spin_until(ex, lambda: len(plans) == 1, 5)
    ex.spin_once(timeout_sec=0.1)
    assert len(plans) == 1
    plan = plans[0]
    assert stamp_to_ns(plan.header.stamp) == stamp_to_ns(stamp)
    assert plan.header.frame_id == 'base_link'
    assert [p.pose.position.x for p in plan.poses] == pytest.approx([1.0 * i for i in range(1, 10)])
    assert all(p.pose.position.y == 0.0 for p in plan.poses)  # centred, free road: straight


def test_slow_car_ahead_makes_it_change_lanes(rig):
    ex, pubs, plans = rig
    _tick(pubs, 0, plan_due=True, cars=[(8.0, 0.0)])
    assert spin_until(ex, lambda: len(plans) == 1, 5)
    ys = [p.pose.position.y for p in plans[0].poses]
    assert abs(ys[-1]) > 1.0  # moving towards an adjacent lane
    dy = DEFAULT_ACTION_SPACE.waypoints_to_dy([[p.pose.position.x, p.pose.position.y] for p in plans[0].poses])
    assert max(abs(dy)) <= DEFAULT_ACTION_SPACE.max_abs_dy + 1e-9
