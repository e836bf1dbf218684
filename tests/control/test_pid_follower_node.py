"""pid_follower in-process with an executor: answers ticks, follows a path, survives bad paths."""
from __future__ import annotations

import math

import pytest
from geometry_msgs.msg import PoseStamped, TwistStamped
from nav_msgs.msg import Odometry, Path
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter

from i2d_common.stamps import ns_to_stamp, stamp_to_ns
from i2d_interfaces.msg import StepStatus
from ros_helpers import spin_until

TICK = 50_000_000


class Rig:
    """The follower plus a fake bridge/planner node in one executor."""

    def __init__(self, ctx, lockstep=False):
        from i2d_control.pid_follower_node import PidFollowerNode, QOS

        self.follower = PidFollowerNode(context=ctx, parameter_overrides=[
            Parameter('lockstep', value=lockstep), Parameter('plan_wait_timeout', value=30.0)])
        self.peer = Node('fake_bridge', context=ctx)
        self.pub_odom = self.peer.create_publisher(Odometry, 'odom', QOS)
        self.pub_status = self.peer.create_publisher(StepStatus, 'sim/status', QOS)
        self.pub_plan = self.peer.create_publisher(Path, 'plan', QOS)
        self.cmds: list[TwistStamped] = []
        self.peer.create_subscription(TwistStamped, 'cmd', self.cmds.append, QOS)
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(self.follower)
        self.ex.add_node(self.peer)
        assert spin_until(self.ex, lambda: self.pub_odom.get_subscription_count() > 0
                          and self.pub_plan.get_subscription_count() > 0
                          and self.peer.count_publishers("cmd") > 0, 30)

    def tick(self, step: int, y: float = 0.0, plan_due: bool = False, lane_offset: float = 0.0):
        stamp = ns_to_stamp((step + 1) * TICK)
        odom = Odometry()
        odom.header.stamp = stamp
        odom.header.frame_id = 'map'
        odom.pose.pose.position.x = step * 0.1
        odom.pose.pose.position.y = y
        odom.pose.pose.orientation.w = 1.0
        odom.twist.twist.linear.x = 7 / 3.6
        status = StepStatus()
        status.header.stamp = stamp
        status.step = step
        status.plan_due = plan_due
        status.lane_offset = lane_offset
        status.lane_count, status.lane_width = 2, 4.0
        self.pub_odom.publish(odom)
        self.pub_status.publish(status)
        return stamp

    def plan(self, stamp, ys, xs=None):
        msg = Path()
        msg.header.stamp = stamp
        msg.header.frame_id = 'base_link'
        xs = xs if xs is not None else [float(i + 1) for i in range(len(ys))]
        for x, y in zip(xs, ys):
            p = PoseStamped()
            p.header = msg.header
            p.pose.position.x, p.pose.position.y = float(x), float(y)
            p.pose.orientation.w = 1.0
            msg.poses.append(p)
        self.pub_plan.publish(msg)

    def wait_cmd(self, stamp, timeout=5.0) -> TwistStamped:
        ns = stamp_to_ns(stamp)
        assert spin_until(self.ex, lambda: any(stamp_to_ns(c.header.stamp) == ns for c in self.cmds), timeout)
        return next(c for c in self.cmds if stamp_to_ns(c.header.stamp) == ns)

    def close(self):
        self.ex.shutdown()
        self.follower.destroy_node()
        self.peer.destroy_node()


@pytest.fixture
def rig(ros_context):
    r = Rig(ros_context)
    yield r
    r.close()


def test_answers_every_tick_with_its_stamp_and_target_speed(rig):
    for step in range(3):
        stamp = rig.tick(step)
        cmd = rig.wait_cmd(stamp)
        assert cmd.header.frame_id == 'base_link'
        assert cmd.twist.linear.x == pytest.approx(7 / 3.6, abs=0.05)


def test_follows_a_path_to_the_left(rig):
    stamp = rig.tick(0)
    rig.wait_cmd(stamp)
    rig.plan(stamp, [0.3 * (i + 1) for i in range(9)])
    assert spin_until(rig.ex, lambda: rig.follower._plan is not None, 5)
    cmd = rig.wait_cmd(rig.tick(1))
    assert cmd.twist.angular.z > 0.05  # path to the left -> turn left


@pytest.mark.parametrize('ys, xs, reason', [
    ([], None, 'empty'),
    ([0.0, float('nan'), 0.0], None, 'nan'),
    ([0.0] * 200, None, 'poses'),
])
def test_bad_paths_are_rejected_and_the_node_keeps_answering(rig, ys, xs, reason):
    stamp = rig.tick(0)
    rig.wait_cmd(stamp)
    rig.plan(stamp, ys, xs)
    assert spin_until(rig.ex, lambda: rig.follower.rejected == 1, 5)
    assert rig.follower._plan is None
    cmd = rig.wait_cmd(rig.tick(1))
    assert math.isfinite(cmd.twist.angular.z)


def test_stale_plan_holds_the_lane(rig):
    stamp = rig.tick(0)
    rig.plan(stamp, [0.4 * (i + 1) for i in range(9)])  # strongly left
    assert spin_until(rig.ex, lambda: rig.follower._plan is not None, 5)
    # 2 s later (> stale_after = 1.5 s): the plan is stale; the car is left of its lane centre.
    cmd = rig.wait_cmd(rig.tick(40, lane_offset=1.0))
    assert cmd.twist.angular.z < 0  # back to the right, towards the lane centre


def test_lockstep_waits_for_the_due_plan(ros_context):
    r = Rig(ros_context, lockstep=True)
    try:
        stamp = r.tick(0, plan_due=True)
        r.ex.spin_once(timeout_sec=0.2)
        r.ex.spin_once(timeout_sec=0.2)
        assert not r.cmds  # waiting for the plan of this tick
        r.plan(stamp, [0.2 * (i + 1) for i in range(9)])
        cmd = r.wait_cmd(stamp)
        assert cmd.twist.angular.z > 0
    finally:
        r.close()
