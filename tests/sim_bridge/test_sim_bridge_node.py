"""sim_bridge in-process: coherent Image/CameraInfo/odom/status per tick, reset, bad reset refused."""
from __future__ import annotations

import pytest
from geometry_msgs.msg import TwistStamped
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image

from i2d_common.stamps import stamp_to_ns
from i2d_interfaces.msg import StepStatus
from i2d_interfaces.srv import ResetEpisode
from ros_helpers import spin_until


@pytest.fixture
def rig(ros_context):
    from i2d_sim_bridge.sim_bridge_node import TICK_QOS, SimBridgeNode

    bridge = SimBridgeNode(context=ros_context, parameter_overrides=[
        Parameter('scenario', value='test_straight'), Parameter('wait_for_plan', value=False),
        Parameter('camera_width', value=48), Parameter('camera_height', value=32)])
    peer = Node('fake_follower', context=ros_context)
    got = {'image': [], 'info': [], 'odom': [], 'status': []}
    for key, typ, topic in (('image', Image, 'camera/image_raw'), ('info', CameraInfo, 'camera/camera_info'),
                            ('odom', Odometry, 'odom'), ('status', StepStatus, 'sim/status')):
        peer.create_subscription(typ, topic, got[key].append, TICK_QOS)
    cmd_pub = peer.create_publisher(TwistStamped, 'cmd', TICK_QOS)

    def answer(msg: Odometry):  # a follower that drives straight at 7 km/h
        cmd = TwistStamped()
        cmd.header.stamp = msg.header.stamp
        cmd.twist.linear.x = 7 / 3.6
        cmd_pub.publish(cmd)
    peer.create_subscription(Odometry, 'odom', answer, TICK_QOS)
    client = peer.create_client(ResetEpisode, 'sim/reset')
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(bridge)
    ex.add_node(peer)
    assert spin_until(ex, lambda: client.service_is_ready() and cmd_pub.get_subscription_count() > 0
                      and peer.count_publishers('sim/status') > 0, 30)
    yield ex, client, got
    ex.shutdown()
    bridge.destroy_node()
    peer.destroy_node()


def _call(ex, client, scenario, seed):
    fut = client.call_async(ResetEpisode.Request(scenario=scenario, seed=seed))
    assert spin_until(ex, fut.done, 30)
    return fut.result()


def test_ticks_are_coherent(rig):
    ex, client, got = rig
    res = _call(ex, client, 'test_straight', 1)
    assert res.success and res.episode == 1, res.message
    assert spin_until(ex, lambda: len(got['status']) >= 25 and len(got['image']) >= 25, 30)
    statuses = got['status'][:25]
    assert [s.step for s in statuses] == list(range(25))
    stamps = [stamp_to_ns(s.header.stamp) for s in statuses]
    assert all(b - a == 50_000_000 for a, b in zip(stamps, stamps[1:]))
    assert [s.plan_due for s in statuses[:11]] == [True] + [False] * 9 + [True]
    for img, info, odom, st in zip(got['image'][:25], got['info'][:25], got['odom'][:25], statuses):
        assert stamp_to_ns(img.header.stamp) == stamp_to_ns(info.header.stamp) == \
            stamp_to_ns(odom.header.stamp) == stamp_to_ns(st.header.stamp)
        assert (img.encoding, img.width, img.height, img.step) == ('rgb8', 48, 32, 48 * 3)
        assert len(img.data) == 48 * 32 * 3
        assert img.header.frame_id == 'camera' and info.header.frame_id == 'camera'
        assert (info.width, info.height) == (48, 32) and len(info.k) == 9
        assert (odom.header.frame_id, odom.child_frame_id) == ('map', 'base_link')
        assert st.scenario == 'test_straight' and st.episode == 1
    xs = [o.pose.pose.position.x for o in got['odom'][:25]]
    assert all(b > a for a, b in zip(xs, xs[1:]))  # driving forward
    assert statuses[5].reward_alive == pytest.approx(1.0)
    assert statuses[5].reward == pytest.approx(statuses[5].reward_progress + statuses[5].reward_collision
                                               + statuses[5].reward_lateral + statuses[5].reward_alive, abs=1e-5)


def test_bad_reset_is_refused_and_node_keeps_serving(rig):
    ex, client, got = rig
    res = _call(ex, client, 'no_such_scenario', 0)
    assert not res.success
    assert 'no_such_scenario' in res.message
    res = _call(ex, client, '', 2)  # empty = the current scenario
    assert res.success, res.message
    assert spin_until(ex, lambda: len(got['status']) >= 3, 30)
    res = _call(ex, client, 'test_curve', 3)  # a reset mid-episode starts a new one
    assert res.success and res.episode == 2
    assert spin_until(ex, lambda: any(s.episode == 2 and s.scenario == 'test_curve' for s in got['status']), 30)
