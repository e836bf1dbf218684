"""bag_recorder node: in-process (same executor as the publishers) and as a process under SIGTERM.

Every bag is read back with rosbags' AnyReader and no typestore: the stored definitions decode it.
"""
from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from i2d_common.dds import MAX_DOMAIN_ID, apply_to_process, free_domain_id, ros_environment

apply_to_process()  # the loopback DDS settings (conftest applied them too)
# A domain of this module's own (passed explicitly to rclpy.init and the processes it starts), so
# that the process-wide ROS_DOMAIN_ID the other test modules rely on stays as it is.
DOMAIN = free_domain_id(
    start=(int(os.environ.get('ROS_DOMAIN_ID', '100')) + 11) % (MAX_DOMAIN_ID + 1))

import rclpy  # noqa: E402  (after the DDS settings)
from rclpy.context import Context  # noqa: E402
from rclpy.duration import Duration  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from sensor_msgs.msg import Image  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from i2d_interfaces.msg import StepStatus  # noqa: E402
from i2d_sim_bridge.bag_recorder_node import BagRecorderNode  # noqa: E402
from i2d_sim_bridge.bag_writer import BagExistsError, partial_path  # noqa: E402
from ros_helpers import spin_until  # noqa: E402  (tests/, on sys.path by conftest)

REPO = Path(__file__).resolve().parents[2]
RECORDER = REPO / 'install/i2d_sim_bridge/lib/i2d_sim_bridge/bag_recorder'
N = 40
N_IMAGES = 3


@pytest.fixture
def ctx():
    context = Context()
    rclpy.init(context=context, domain_id=DOMAIN)
    yield context
    rclpy.shutdown(context=context)


def make_status(i: int) -> StepStatus:
    msg = StepStatus(scenario='straight', episode=1 + i // 10, step=i, plan_due=i % 10 == 0,
                     reward=0.1 * i, episode_return=0.5 * i, collision=i == 7,
                     route_completion=i / N, end_reason='collision' if i == 7 else '')
    msg.header.stamp.sec, msg.header.stamp.nanosec = i, 50_000_000 * (i % 20)
    msg.header.frame_id = 'camera'
    return msg


def make_image(i: int) -> Image:
    msg = Image(height=48, width=64, encoding='rgb8', is_bigendian=0, step=64 * 3)
    msg.header.frame_id = 'camera'
    msg.header.stamp.sec = i
    msg.data = bytes((i + k) % 256 for k in range(48 * 64 * 3))
    return msg


class Publishers:
    """String on /chatter, StepStatus on /sim/status, Image on /camera/image_raw."""

    def __init__(self, context):
        self.node = rclpy.create_node('test_publishers', context=context)
        qos = QoSProfile(depth=500, reliability=ReliabilityPolicy.RELIABLE)
        self.chatter = self.node.create_publisher(String, '/chatter', qos)
        self.status = self.node.create_publisher(StepStatus, '/sim/status', qos)
        self.image = self.node.create_publisher(Image, '/camera/image_raw', qos)
        self.all = (self.chatter, self.status, self.image)

    def matched(self, pubs=None) -> bool:
        return all(p.get_subscription_count() > 0 for p in (pubs or self.all))

    def publish(self, images: bool = True) -> None:
        for i in range(N):
            self.chatter.publish(String(data=f'hello {i}'))
            self.status.publish(make_status(i))
            if images and i < N_IMAGES:
                self.image.publish(make_image(i))


def read_bag(path: Path):
    msgs: dict[str, list] = {}
    stamps: dict[str, list] = {}
    with AnyReader([path]) as reader:  # no typestore: the bag's own definitions
        types = {c.topic: c.msgtype for c in reader.connections}
        for conn, t_ns, raw in reader.messages():
            msgs.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
            stamps.setdefault(conn.topic, []).append(t_ns)
    return types, msgs, stamps


def check_contents(msgs, images: bool = True) -> None:
    assert [m.data for m in msgs['/chatter']] == [f'hello {i}' for i in range(N)]
    for i, got in enumerate(msgs['/sim/status']):
        want = make_status(i)
        fields = ('scenario', 'episode', 'step', 'plan_due', 'collision', 'end_reason')
        assert [getattr(got, f) for f in fields] == [getattr(want, f) for f in fields]
        assert got.reward == pytest.approx(want.reward, rel=1e-6)
        assert got.episode_return == want.episode_return
        assert got.route_completion == pytest.approx(want.route_completion, rel=1e-6)
        assert (got.header.stamp.sec, got.header.stamp.nanosec, got.header.frame_id) \
            == (want.header.stamp.sec, want.header.stamp.nanosec, 'camera')
    assert len(msgs['/sim/status']) == N
    if images:
        assert len(msgs['/camera/image_raw']) == N_IMAGES
        for i, got in enumerate(msgs['/camera/image_raw']):
            want = make_image(i)
            assert (got.height, got.width, got.encoding, got.step) == (48, 64, 'rgb8', 192)
            assert bytes(got.data) == bytes(want.data)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_records_in_process_and_reads_back_without_typestore(ctx, tmp_path, storage):
    out = tmp_path / f'bag_{storage}'
    # The recorder starts first: every topic appears later and is subscribed when it does.
    recorder = BagRecorderNode(context=ctx, parameter_overrides=[
        Parameter('topics', Parameter.Type.STRING_ARRAY, ['chatter', 'sim/status',
                                                          'camera/image_raw']),
        Parameter('output', Parameter.Type.STRING, str(out)),
        Parameter('storage', Parameter.Type.STRING, storage),
        Parameter('discovery_period', Parameter.Type.DOUBLE, 0.05),
    ])
    pubs = Publishers(ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(recorder)
    executor.add_node(pubs.node)
    try:
        assert spin_until(executor, pubs.matched, 10.0), recorder.subscribed_topics
        assert partial_path(out).is_dir() and not out.exists()
        t_start = time.time_ns()
        pubs.publish()
        expected = {'/chatter': N, '/sim/status': N, '/camera/image_raw': N_IMAGES}
        assert spin_until(executor, lambda: recorder.received == expected, 10.0), recorder.received
        t_end = time.time_ns()
        path = recorder.close_bag()
    finally:
        executor.shutdown(timeout_sec=1.0)
        recorder.destroy_node()
        pubs.node.destroy_node()
    assert path == out and out.is_dir() and not partial_path(out).exists()
    assert recorder.counts == expected

    types, msgs, stamps = read_bag(out)
    assert types == {'/chatter': 'std_msgs/msg/String',
                     '/sim/status': 'i2d_interfaces/msg/StepStatus',
                     '/camera/image_raw': 'sensor_msgs/msg/Image'}
    check_contents(msgs)
    # receive time of the node clock (system time here), in order
    for topic, ts in stamps.items():
        assert ts == sorted(ts) and t_start <= ts[0] and ts[-1] <= t_end, topic


def test_existing_output_is_refused_in_process(ctx, tmp_path):
    out = tmp_path / 'existing'
    out.mkdir()
    (out / 'data.txt').write_text('keep me')
    with pytest.raises(BagExistsError, match='exists already'):
        BagRecorderNode(context=ctx, parameter_overrides=[
            Parameter('topics', Parameter.Type.STRING_ARRAY, ['chatter']),
            Parameter('output', Parameter.Type.STRING, str(out))])
    assert (out / 'data.txt').read_text() == 'keep me'
    assert not partial_path(out).exists()


def _start_recorder(out: Path, topics: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [str(RECORDER), '--ros-args', '-p', f'topics:={topics}', '-p', f'output:={out}', *extra],
        env=ros_environment(DOMAIN), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_process_closes_a_complete_bag_on_sigterm(ctx, tmp_path):
    out = tmp_path / 'bag_sigterm'
    proc = _start_recorder(out, '[/chatter, /sim/status]', '-p', 'storage:=sqlite3')
    pubs = Publishers(ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(pubs.node)
    try:
        assert spin_until(executor, lambda: pubs.matched((pubs.chatter, pubs.status))
                          or proc.poll() is not None, 15.0)
        assert proc.poll() is None, proc.communicate()[0]
        pubs.publish(images=False)
        # Delivered (acknowledged by the recorder's reliable readers); SIGTERM right away: what
        # the executor has not taken yet is taken at close.
        for pub in (pubs.chatter, pubs.status):
            assert pub.wait_for_all_acked(Duration(seconds=5.0))
        proc.send_signal(signal.SIGTERM)
        log, _ = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        executor.shutdown(timeout_sec=1.0)
        pubs.node.destroy_node()
    assert proc.returncode == 143, log   # stopped by SIGTERM (i2d_common.graceful_stop), cleanly
    assert f'bag closed: {out} ({2 * N} messages' in log, log
    assert f'/chatter: {N}' in log and f'/sim/status: {N}' in log
    assert out.is_dir() and not partial_path(out).exists()
    types, msgs, _ = read_bag(out)
    assert types == {'/chatter': 'std_msgs/msg/String',
                     '/sim/status': 'i2d_interfaces/msg/StepStatus'}
    check_contents(msgs, images=False)


def test_process_refuses_an_existing_output(tmp_path):
    out = tmp_path / 'taken'
    out.mkdir()
    proc = _start_recorder(out, '[/chatter]')
    log, _ = proc.communicate(timeout=20)
    assert proc.returncode != 0
    assert 'exists already' in log and 'not overwriting' in log, log
    assert list(out.iterdir()) == [] and not partial_path(out).exists()
