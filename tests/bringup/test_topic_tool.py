"""The `topic` CLI (list / echo / hz) against publishers in this process, and its ROS-free parts."""
from __future__ import annotations

import os
import re
import subprocess
import sys
import time

import pytest

from i2d_common.dds import MAX_DOMAIN_ID, apply_to_process, free_domain_id, ros_environment

apply_to_process()  # the loopback DDS settings (conftest applied them too)
# A domain of this module's own (passed explicitly to rclpy.init and the processes it starts), so
# that the process-wide ROS_DOMAIN_ID the other test modules rely on stays as it is.
DOMAIN = free_domain_id(
    start=(int(os.environ.get('ROS_DOMAIN_ID', '100')) + 13) % (MAX_DOMAIN_ID + 1))

import rclpy  # noqa: E402  (after the DDS settings)
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from i2d_bringup.topic_tool import (RateStats, format_message, format_rate,  # noqa: E402
                                    import_message_type, main)
from i2d_interfaces.msg import StepStatus  # noqa: E402


@pytest.fixture
def ctx():
    context = Context()
    rclpy.init(context=context, domain_id=DOMAIN)
    yield context
    rclpy.shutdown(context=context)


def run_tool(context, args, publish=None, rate_hz=10.0, timeout=20.0):
    """Run `python -m i2d_bringup.topic_tool ARGS` while this process spins a publisher node;
    ``publish(node)`` returns the callback a timer calls at ``rate_hz``. -> (rc, stdout, stderr)."""
    node = rclpy.create_node('topic_tool_test_pub', context=context)
    tick = publish(node)
    node.create_timer(1.0 / rate_hz, tick)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    proc = subprocess.Popen([sys.executable, '-m', 'i2d_bringup.topic_tool', *args],
                            env=ros_environment(DOMAIN), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + timeout
        while proc.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
        assert proc.poll() is not None, f'topic {args} still running after {timeout} s'
        out, err = proc.communicate()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
    return proc.returncode, out, err


def status_publisher(node):
    pub = node.create_publisher(StepStatus, 'sim/status', 10)
    count = [0]

    def tick():
        msg = StepStatus(scenario='straight', episode=3, step=count[0], reward=0.5,
                         collision=False, end_reason='')
        msg.header.frame_id = 'camera'
        pub.publish(msg)
        count[0] += 1
    return tick


def test_list_shows_a_published_topic_with_its_type(ctx):
    rc, out, err = run_tool(ctx, ['list', '-t', '--spin-time', '1.0'], status_publisher)
    assert rc == 0, err
    assert '/sim/status [i2d_interfaces/msg/StepStatus]' in out.splitlines(), out
    rc, out, err = run_tool(ctx, ['list', '--spin-time', '1.0'], status_publisher)
    assert rc == 0 and '/sim/status' in out.splitlines(), out + err


def test_echo_prints_the_fields_of_messages(ctx):
    rc, out, err = run_tool(ctx, ['echo', 'sim/status', '--count', '2', '--timeout', '10'],
                            status_publisher)
    assert rc == 0, err
    assert out.count('\n---\n') == 2, out
    first = out.split('\n---\n')[0].splitlines()
    for line in ('scenario: straight', 'episode: 3', 'reward: 0.5', 'collision: false',
                 "end_reason: ''", 'header:', '  frame_id: camera', '  stamp:', '    sec: 0'):
        assert line in first, out
    assert re.search(r'^step: \d+$', out, re.MULTILINE)


def test_echo_of_a_missing_topic_times_out_with_status_1(ctx):
    rc, out, err = run_tool(ctx, ['echo', '/nobody/publishes/this', '--timeout', '0.5'],
                            status_publisher)
    assert rc == 1 and 'did not appear' in err and out == ''


def test_hz_measures_a_20_hz_publisher(ctx):
    def chatter(node):
        pub = node.create_publisher(String, 'chatter', 10)
        return lambda: pub.publish(String(data='x'))

    rc, out, err = run_tool(ctx, ['hz', '/chatter', '--duration', '3.0', '--period', '0.5'],
                            chatter, rate_hz=20.0)
    assert rc == 0, err
    rates = [float(x) for x in re.findall(r'^average rate: ([0-9.]+)$', out, re.MULTILINE)]
    assert rates, out
    assert rates[-1] == pytest.approx(20.0, rel=0.15), out
    last = out.strip().splitlines()[-1]
    assert re.match(r'^\tmin: [0-9.]+s max: [0-9.]+s std dev: [0-9.]+s window: \d+$', last), out


@pytest.mark.parametrize('sig', ['SIGINT', 'SIGTERM'])
def test_echo_until_a_signal_stops_with_one_line_and_128_plus_it(ctx, sig):
    """`topic echo` runs until Ctrl-C: once it printed a message, the signal ends it (one line, 130 / 143)."""
    import signal
    import threading

    node = rclpy.create_node('topic_tool_test_pub', context=ctx)
    node.create_timer(0.1, status_publisher(node))
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    proc = subprocess.Popen([sys.executable, '-m', 'i2d_bringup.topic_tool', 'echo', 'sim/status'],
                            env=ros_environment(DOMAIN), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, '')), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 30
        while '---\n' not in lines and proc.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
        assert '---\n' in lines, ''.join(lines)
        proc.send_signal(getattr(signal, sig))
        while proc.poll() is None and time.monotonic() < deadline + 10:
            executor.spin_once(timeout_sec=0.01)
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
    reader.join(5)
    assert proc.returncode == 128 + getattr(signal, sig), err
    assert err.strip().splitlines()[-1] == f'topic: stopped on {sig}' and 'Traceback' not in err, err


# -- ROS-free parts -------------------------------------------------------------------------------
def test_format_message_truncates_long_arrays_like_ros2():
    img = Image(height=2, width=100, encoding='rgb8', step=300, data=bytes(range(200)) * 3)
    img.header.frame_id = 'camera'
    text = format_message(img, truncate_length=4)
    assert "data: [0, 1, 2, 3, '...']" in text.splitlines()
    assert '  frame_id: came...' in text.splitlines()  # strings are cut too
    info = format_message(CameraInfo())
    assert 'k: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]' in info.splitlines()
    assert 'roi:' in info.splitlines() and '  do_rectify: false' in info.splitlines()
    assert format_message(String(data="it's: x")) == "data: 'it''s: x'"
    assert format_message(String(data='true')) == "data: 'true'"
    assert format_message(String(data='a' * 10), truncate_length=3) == 'data: aaa...'


def test_format_message_nested_sequences():
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path

    path = Path(poses=[PoseStamped(), PoseStamped()])
    path.poses[1].pose.position.x = 2.0
    lines = format_message(path).splitlines()
    assert lines.count('- header:') == 2
    assert '      x: 2.0' in lines


def test_rate_stats():
    stats = RateStats(window=5)
    assert stats.summary() is None
    for t in (0, 50, 100, 150, 200, 250, 300):  # ms; the window keeps the last 5
        stats.add(t * 1_000_000)
    s = stats.summary()
    assert s['window'] == 5 and s['rate'] == pytest.approx(20.0)
    assert s['min'] == pytest.approx(0.05) and s['std'] == pytest.approx(0.0)
    assert format_rate(s).startswith('average rate: 20.000\n\tmin: 0.050s max: 0.050s')


def test_type_import_and_bad_arguments(capsys):
    assert import_message_type('i2d_interfaces/msg/StepStatus') is StepStatus
    assert import_message_type('std_msgs/String') is String
    with pytest.raises(ValueError, match='cannot import'):
        import_message_type('std_msgs/msg/Nope')
    with pytest.raises(SystemExit) as exc:
        main(['hz', '/x', '--window', '1'])
    assert exc.value.code == 2
