"""drive's per-episode top-down pictures: the recorder fed from odom and sim/traffic (ROS-free),
and DriveClient receiving them from a publisher on this test's domain."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest
from PIL import Image

from i2d_bringup.episode_topdown import TopdownRecorder
from i2d_sim_bridge.metrics import EpisodeResult
from i2d_sim_bridge.topdown import RoadLines

TICK_NS = 50_000_000


def _result(reason: str = 'collision') -> EpisodeResult:
    return EpisodeResult(scenario='test_traffic', seed=3, steps=10, route_completion=0.25, distance_driven=5.0,
                         infractions=1, episode_return=4.5, end_reason=reason)


def test_traffic_is_paired_with_the_pose_of_its_tick_and_taken_to_the_map_frame():
    rec = TopdownRecorder()
    rec.start('test_traffic', episode=1, seed=3)
    t0 = 7 * 10**9   # stamps go on across episodes: times count from the episode's first pose
    rec.on_odom(t0, 1.0, 2.0, 0.0)
    rec.on_traffic(t0, [[10.0, 0.0, 0.0]])
    rec.on_traffic(t0 + TICK_NS, [[10.0, 0.0, 0.1], [0.0, -3.0, 0.0]])   # before its odom
    assert len(rec.snapshots) == 1
    rec.on_odom(t0 + TICK_NS, 1.0, 2.0, math.pi / 2)
    snaps = rec.snapshots
    assert rec.received == 2 and len(snaps) == 2   # the second one kept as the newest instant
    assert snaps[-1].t == pytest.approx(0.05)
    # heading +y: 10 m ahead is at y + 10, 3 m to the right is at x + 3
    np.testing.assert_allclose(snaps[-1].traffic[:, :3], [[1.0, 12.0, math.pi / 2 + 0.1], [4.0, 2.0, math.pi / 2]],
                               atol=1e-12)
    np.testing.assert_allclose(snaps[-1].traffic[:, 3:], [[5.0, 2.0]] * 2)
    np.testing.assert_allclose(snaps[-1].ego, [1.0, 2.0, math.pi / 2, 5.0, 2.0], atol=1e-12)
    trace = rec.finish(_result(), RoadLines())
    assert trace.end_reason == 'collision' and trace.route_completion == 0.25 and trace.infractions == 1
    assert trace.t == pytest.approx([0.0, 0.05]) and len(trace.snapshots) == 2
    assert rec.finish(_result(), RoadLines()) is None   # nothing until the next start
    rec.on_odom(t0, 0.0, 0.0, 0.0)                       # (ignored between episodes)
    rec.start('test_traffic')
    assert rec.snapshots == [] and rec.received == 0 and rec.finish(_result(), RoadLines()) is None


def test_snapshots_per_second_and_bounded_on_a_long_episode():
    rec = TopdownRecorder(snapshot_period=1.0, max_snapshots=20)
    rec.start('day_straight')
    for k in range(200 * 20 + 7):   # 200 s at 20 Hz, traffic every 10 ticks (0.5 s)
        rec.on_odom(k * TICK_NS, 0.1 * k, 0.0, 0.0)
        if k % 10 == 0:
            rec.on_traffic(k * TICK_NS, np.zeros((3, 3)))
    ts = [s.t for s in rec.snapshots]
    assert rec.received == 401
    assert len(ts) <= 21 and ts[0] == 0.0 and ts[-1] == pytest.approx(200.0)
    assert np.all(np.diff(ts) > 0) and min(np.diff(ts[:-1])) >= 8.0 - 1e-6   # thinned to every 8 s or more
    short = TopdownRecorder()
    short.start('test_traffic')
    for k in range(61):   # 3 s: one instant per second, the newest one besides
        short.on_odom(k * TICK_NS, 0.1 * k, 0.0, 0.0)
        if k % 10 == 0:
            short.on_traffic(k * TICK_NS, np.zeros((1, 3)))
    assert [s.t for s in short.snapshots] == pytest.approx([0.0, 1.0, 2.0, 3.0])


def test_drive_client_keeps_the_traffic_of_each_episode_and_draws_it(tmp_path):
    """DriveClient(topdown=True) on a graph played by one publisher: odom every tick, sim/traffic
    every 10th; its EpisodeTrace draws a valid PNG with the traffic at a few instants."""
    import rclpy
    from geometry_msgs.msg import Pose, PoseArray
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from i2d_bringup.drive_client import QOS, DriveClient
    from i2d_common.stamps import ns_to_stamp

    rclpy.init()
    client = DriveClient(topdown=True)
    pub_node = Node('fake_bridge')
    odom_pub = pub_node.create_publisher(Odometry, 'odom', QOS)
    traffic_pub = pub_node.create_publisher(PoseArray, 'sim/traffic', QOS)
    try:
        deadline = time.monotonic() + 20
        while (odom_pub.get_subscription_count() == 0 or traffic_pub.get_subscription_count() == 0) \
                and time.monotonic() < deadline:
            rclpy.spin_once(client, timeout_sec=0.05)
        client.trajectories.append(('test_traffic seed 3', []))   # what run_episode does before its reset
        client.topdown.start('test_traffic', episode=1, seed=3)
        for k in range(41):
            odom = Odometry()
            odom.header.stamp, odom.header.frame_id = ns_to_stamp(k * TICK_NS), 'map'
            odom.pose.pose.position.x, odom.pose.pose.orientation.w = 10.0 + 0.1 * k, 1.0
            odom_pub.publish(odom)
            if k % 10 == 0:
                msg = PoseArray()
                msg.header.stamp, msg.header.frame_id = odom.header.stamp, 'base_link'
                car = Pose()
                car.position.x, car.position.y, car.orientation.w = 12.0 - 0.05 * k, 3.5, 1.0
                msg.poses = [car]
                traffic_pub.publish(msg)
            rclpy.spin_once(client, timeout_sec=0.01)
        deadline = time.monotonic() + 10
        while (len(client.trajectories[-1][1]) < 41 or client.topdown.received < 5) and time.monotonic() < deadline:
            rclpy.spin_once(client, timeout_sec=0.05)
        assert client.topdown.received == 5 and len(client.trajectories[-1][1]) == 41
        assert [s.t for s in client.topdown.snapshots] == pytest.approx([0.0, 1.0, 2.0])
        trace = client.finish_topdown(_result('route_complete'), RoadLines.from_scenario('test_traffic'))
    finally:
        pub_node.destroy_node()
        client.destroy_node()
        rclpy.try_shutdown()
    np.testing.assert_allclose(trace.snapshots[0].traffic[0, :2], [22.0, 3.5])
    trace.meta['planner'] = 'rule planner'
    trace.draw(tmp_path / 'episode-1-topdown.png')
    with Image.open(tmp_path / 'episode-1-topdown.png') as im:
        im.verify()
        assert im.format == 'PNG' and im.size[0] > 500


def test_drive_subscribes_sim_traffic_from_the_first_tick_unless_no_plot():
    from i2d_bringup.drive import expected_subscriptions, parse_args, required_subscribers

    args = parse_args(['--planner', 'rule'])
    assert ('sim/traffic', 'drive') in expected_subscriptions(args)
    assert 'sim/traffic:2' in required_subscribers(args)   # the rule planner's and drive's: the bridge waits
    quiet = parse_args(['--planner', 'rule', '--no-plot'])
    assert ('sim/traffic', 'drive') not in expected_subscriptions(quiet)
    assert 'sim/traffic:1' in required_subscribers(quiet)
