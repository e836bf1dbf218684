"""Recorded bags as other tools see them: a recorded drive through mcap's readers and
mcap-ros2-support, and ``topic bag info`` / ``topic bag echo`` (ROS-free parts and the CLI)."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from rclpy.serialization import serialize_message

from i2d_bringup.bag_tool import format_summary, message_text, read_messages, read_summary
from i2d_bringup.topic_tool import main as topic_main
from i2d_common.dds import free_domain_id, ros_environment

SCENARIO = 'test_straight'  # 20 m, no traffic: ~200 ticks, the graph tests' short drive


def run_topic(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """``python -m i2d_bringup.topic_tool ARGS`` as a process."""
    return subprocess.run([sys.executable, '-m', 'i2d_bringup.topic_tool', *args],
                          env=ros_environment(), capture_output=True, text=True, timeout=timeout)


def topic_in_process(capsys, *args: str) -> tuple[int, str, str]:
    """``topic ARGS`` in this process (the bag commands start no DDS) -> (rc, stdout, stderr)."""
    try:
        rc = topic_main(list(args))
    except SystemExit as exc:  # argparse
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, err


def rosbags_messages(bag: Path) -> dict[str, list]:
    """{topic: [(log time, message), ...]} read with rosbags and the bag's own definitions."""
    from rosbags.highlevel import AnyReader

    out: dict[str, list] = {}
    with AnyReader([bag]) as reader:
        for c in reader.connections:
            out[c.topic] = []
        for c, t_ns, raw in reader.messages():
            out[c.topic].append((t_ns, reader.deserialize(raw, c.msgtype)))
    return out


@pytest.fixture(scope='module')
def drive_bag(tmp_path_factory) -> Path:
    """One short recorded drive (rule planner, lockstep, mcap)."""
    tmp = tmp_path_factory.mktemp('drive')
    cmd = [sys.executable, '-m', 'i2d_bringup.drive', '--scenario', SCENARIO, '--episodes', '1',
           '--seed', '3', '--planner', 'rule', '--quiet', '--no-plot', '--run-dir', str(tmp / 'run'),
           '--domain-id', str(free_domain_id()), '--record', str(tmp / 'bag')]
    proc = subprocess.run(cmd, env=ros_environment(), capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return tmp / 'bag'


@pytest.fixture
def small_bag(tmp_path, request) -> Path:
    """A bag written directly: 5 statuses, 2 images (storage: the test's param, default mcap)."""
    from sensor_msgs.msg import Image

    from i2d_interfaces.msg import StepStatus
    from i2d_sim_bridge.bag_writer import BagWriter

    storage = getattr(request, 'param', 'mcap')
    out = tmp_path / f'bag_{storage}'
    with BagWriter(out, storage) as bag:
        bag.add_topic('/sim/status', 'i2d_interfaces/msg/StepStatus')
        bag.add_topic('/camera/image_raw', 'sensor_msgs/msg/Image')
        for i in range(5):
            bag.write('/sim/status', 1_000_000_000 + i * 50_000_000,
                      serialize_message(StepStatus(scenario='straight', step=i, reward=0.25)))
        for i in range(2):
            img = Image(height=2, width=3, encoding='rgb8', step=9, data=bytes([10 * i + 5] * 18))
            img.header.frame_id = 'camera'
            bag.write('/camera/image_raw', 1_000_000_000 + i * 500_000_000, serialize_message(img))
    return out


# -- a recorded drive -----------------------------------------------------------------------------
def test_recorded_drive_decodes_with_mcap_ros2_support_as_rosbags_reads_it(drive_bag):
    from mcap_check import check_mcap

    files = list(drive_bag.glob('*.mcap'))
    assert len(files) == 1
    decoded = check_mcap(files[0])  # spec, ros2 profile, CRCs, summary; every message decoded
    ours = rosbags_messages(drive_bag)
    counts = {t: len(m) for t, m in ours.items()}
    assert {t: len(m) for t, m in decoded.items()} == counts
    assert {'/sim/status', '/camera/image_raw', '/camera/camera_info', '/odom', '/plan',
            '/cmd', '/sim/traffic'} <= set(counts)
    assert all(counts.values()), counts
    assert read_summary(drive_bag).message_count == sum(counts.values())
    # message for message: same log times, stamps and frames; statuses and images field for field
    for topic, msgs in ours.items():
        got = decoded[topic]
        assert [t for t, _ in got] == [t for t, _ in msgs], topic
        if hasattr(msgs[0][1], 'header'):
            assert [(m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id)
                    for _, m in got] == \
                [(m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id)
                 for _, m in msgs], topic
    fields = ('episode', 'step', 'plan_due', 'reward', 'route_completion', 'end_reason')
    assert [tuple(getattr(m, f) for f in fields) for _, m in decoded['/sim/status']] == \
        [tuple(getattr(m, f) for f in fields) for _, m in ours['/sim/status']]
    assert all(bytes(a.data) == bytes(b.data) for (_, a), (_, b)
               in zip(decoded['/camera/image_raw'], ours['/camera/image_raw']))


def test_topic_bag_info_on_a_recorded_drive(drive_bag, capsys):
    rc, out, err = topic_in_process(capsys, 'bag', 'info', str(drive_bag))
    assert rc == 0, err
    summary = read_summary(drive_bag)
    for t in summary.topics:
        assert re.search(rf'Topic: {re.escape(t.name)} +\| Type: {re.escape(t.msgtype)} +\| '
                         rf'Count: {t.count} \|', out), (t, out)
    counts = {t: len(m) for t, m in rosbags_messages(drive_bag).items()}
    assert {t.name: t.count for t in summary.topics} == counts
    assert f'Messages:          {sum(counts.values())}\n' in out
    assert 'Storage id:        mcap' in out and 'Chunks:' in out and 'zstd' in out
    sec, nsec = divmod(summary.end_ns - summary.start_ns, 1_000_000_000)
    assert f'Duration:          {sec}.{nsec:09d}s' in out
    assert 0.0 < summary.duration_ns * 1e-9 < 120.0   # ~200 lockstep ticks: wall time, as fast as the machine runs them
    assert 'Bag size:' in out


def test_topic_bag_echo_on_a_recorded_drive(drive_bag, capsys):
    rc, out, err = topic_in_process(capsys, 'bag', 'echo', str(drive_bag), 'sim/status', '-n', '3')
    assert rc == 0, err
    blocks = [b for b in out.split('---\n') if b.strip()]
    assert len(blocks) == 3
    assert [int(re.search(r'^step: (\d+)$', b, re.M).group(1)) for b in blocks] == [0, 1, 2]
    assert all(b.startswith('# /sim/status [i2d_interfaces/msg/StepStatus] log time ')
               for b in blocks)

    # as a process, the way a user runs it
    proc = run_topic('bag', 'echo', str(drive_bag), '/camera/image_raw', '-n', '1')
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert out.count('---\n') == 1
    assert re.search(r"^data: '<\d+ bytes: \d+ x \d+ rgb8, step \d+; bytes min \d+ max \d+ "
                     r"mean [\d.]+>'$", out, re.M), out
    assert len(out) < 1000  # summarised, not dumped


# -- the tool on small bags -----------------------------------------------------------------------
@pytest.mark.parametrize('small_bag', ['mcap', 'sqlite3'], indirect=True)
def test_summary_of_a_small_bag(small_bag):
    s = read_summary(small_bag)
    assert s.storage == small_bag.name.split('_')[1]
    assert s.message_count == 7
    assert [(t.name, t.msgtype, t.count) for t in s.topics] == [
        ('/sim/status', 'i2d_interfaces/msg/StepStatus', 5),
        ('/camera/image_raw', 'sensor_msgs/msg/Image', 2)]
    assert (s.start_ns, s.end_ns, s.duration_ns) == (1_000_000_000, 1_500_000_000, 500_000_000)
    assert s.size == sum(p.stat().st_size for p in small_bag.iterdir())
    assert s.chunks == ((1, ('zstd',)) if s.storage == 'mcap' else None)
    text = format_summary(s)
    assert 'Duration:          0.500000000s' in text
    assert '(1.000000000)' in text and '(1.500000000)' in text
    assert re.search(r'Topic: /camera/image_raw +\| Type: sensor_msgs/msg/Image +\| Count: 2 \|',
                     text)


def test_messages_of_a_small_bag(small_bag):
    got = list(read_messages(small_bag, 'sim/status'))
    assert [(t, m.step) for t, _, m in got] == [(1_000_000_000 + i * 50_000_000, i)
                                               for i in range(5)]
    assert len(list(read_messages(small_bag, '/sim/status', count=2))) == 2
    with pytest.raises(KeyError, match=r'no topic /nope .*its topics: /camera/image_raw, '
                                       r'/sim/status'):
        list(read_messages(small_bag, '/nope'))
    (_, msgtype, image), = read_messages(small_bag, 'camera/image_raw', count=1)
    text = message_text(msgtype, image, 128)
    assert "data: '<18 bytes: 3 x 2 rgb8, step 9; bytes min 5 max 5 mean 5.0>'" in text
    assert 'frame_id: camera' in text and 'encoding: rgb8' in text


def test_cli_errors_and_defaults(small_bag, tmp_path, capsys):
    rc, _, err = topic_in_process(capsys, 'bag', 'echo', str(small_bag), 'nope')
    assert rc == 1 and 'no topic /nope' in err
    rc, _, err = topic_in_process(capsys, 'bag', 'info', str(tmp_path / 'missing'))
    assert rc == 1 and 'cannot read' in err
    rc, _, _ = topic_in_process(capsys, 'bag', 'echo', str(small_bag), 'sim/status', '-n', '-1')
    assert rc == 2
    rc, out, _ = topic_in_process(capsys, 'bag', 'echo', str(small_bag), 'sim/status')  # all
    assert rc == 0 and out.count('---\n') == 5
    rc, out, _ = topic_in_process(capsys, 'bag', 'info', str(small_bag / 'bag_mcap.mcap'))
    assert rc == 0 and 'Messages:          7' in out  # the storage file alone
