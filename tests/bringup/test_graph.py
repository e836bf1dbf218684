"""The whole graph as separate processes: drive, determinism, recording, supervision, loopback."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from i2d_common.dds import free_domain_id, ros_environment

SCENARIO = 'test_straight'


def run_drive(tmp: Path, name: str, *extra: str, timeout: float = 240.0) -> subprocess.CompletedProcess:
    cmd = [sys.executable, '-m', 'i2d_bringup.drive', '--scenario', SCENARIO, '--episodes', '1',
           '--seed', '3', '--planner', 'rule', '--quiet', '--no-plot', '--run-dir', str(tmp / name),
           '--domain-id', str(free_domain_id()), *extra]
    return subprocess.run(cmd, env=ros_environment(), capture_output=True, text=True, timeout=timeout)


def read_bag(path: Path) -> dict[str, list]:
    from rosbags.highlevel import AnyReader

    out: dict[str, list] = {}
    with AnyReader([path]) as reader:  # no typestore: definitions come from the bag
        for conn, _t, raw in reader.messages():
            out.setdefault(conn.topic.lstrip('/'), []).append(reader.deserialize(raw, conn.msgtype))
    return out


@pytest.fixture(scope='module')
def two_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp('graph')
    runs = []
    for name in ('a', 'b'):
        proc = run_drive(tmp, name, '--record', str(tmp / f'bag_{name}'))
        assert proc.returncode == 0, proc.stdout + proc.stderr
        metrics = json.loads((tmp / name / 'metrics.json').read_text())
        runs.append((proc, metrics, read_bag(tmp / f'bag_{name}')))
    return runs


def test_lockstep_episode_completes_route(two_runs):
    proc, metrics, _ = two_runs[0]
    ep = metrics['episodes'][0]
    assert ep['end_reason'] == 'route_complete', proc.stdout
    assert ep['route_completion'] >= 0.999
    assert ep['infractions'] == 0
    assert ep['lockstep_timeouts'] == 0
    assert ep['success']
    assert 'RC 100.0%' in proc.stdout


def test_bag_holds_every_message_published(two_runs):
    _, metrics, bag = two_runs[0]
    steps = metrics['episodes'][0]['steps']
    # One message per tick (steps + the reset tick) on every tick topic.
    for topic in ('camera/image_raw', 'camera/camera_info', 'odom', 'sim/status'):
        assert len(bag[topic]) == steps + 1, topic
    statuses = bag['sim/status']
    # sim/traffic on the policy steps only, stamped as their status
    due = [s.header.stamp for s in statuses if s.plan_due]
    assert [m.header.stamp for m in bag['sim/traffic']] == due
    assert [s.step for s in statuses] == list(range(steps + 1))
    # A command answered every tick but the last; a plan on every plan_due tick.
    assert len(bag['cmd']) == steps
    assert len(bag['plan']) == sum(s.plan_due for s in statuses)
    stamps = [s.header.stamp.sec * 10**9 + s.header.stamp.nanosec for s in statuses]
    assert all(b - a == 50_000_000 for a, b in zip(stamps, stamps[1:]))
    img = bag['camera/image_raw'][0]
    assert img.encoding == 'rgb8' and img.header.frame_id == 'camera'


def test_same_seed_gives_identical_odometry(two_runs):
    odom_a = [(m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.orientation.z)
              for m in two_runs[0][2]['odom']]
    odom_b = [(m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.orientation.z)
              for m in two_runs[1][2]['odom']]
    assert len(odom_a) > 100
    assert odom_a == odom_b


def assert_png(path: Path) -> None:
    from PIL import Image

    assert path.is_file(), path
    with Image.open(path) as im:
        im.verify()
        assert im.format == 'PNG' and im.size[0] > 500, (path, im.format, im.size)


def test_main_job_drives_with_the_shipped_dpa(tmp_path):
    """`drive` with its defaults: the DPA node on the shipped checkpoint, the bridge's camera at
    the checkpoint's frame size, a whole lockstep episode (test_traffic: 30 m) without timeouts,
    and its pictures: the episode's top-down picture with the traffic from sim/traffic (which
    only drive subscribes here, from the first tick on) and trajectories.png."""
    cmd = [sys.executable, '-m', 'i2d_bringup.drive', '--scenario', 'test_traffic', '--episodes', '1',
           '--seed', '0', '--quiet', '--run-dir', str(tmp_path / 'run'),
           '--domain-id', str(free_domain_id())]
    proc = subprocess.run(cmd, env=ros_environment(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    ep = json.loads((tmp_path / 'run' / 'metrics.json').read_text())['episodes'][0]
    assert ep['steps'] > 10 and ep['route_completion'] > 0.0
    assert ep['lockstep_timeouts'] == 0
    log = (tmp_path / 'run' / 'logs' / 'dpa_policy.log').read_text()
    assert 'dpa_default.pt' in log, log[-2000:]
    assert not (tmp_path / 'run' / 'logs' / 'rule_planner.log').exists()
    assert_png(tmp_path / 'run' / 'episode-1-topdown.png')
    assert_png(tmp_path / 'run' / 'trajectories.png')
    assert not (tmp_path / 'run' / 'episode-2-topdown.png').exists()
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith('drive: top-down picture in'))
    m = re.search(r'\((\d+) poses, (\d+) traffic instants kept of (\d+) received\)', line)
    poses, kept, received = map(int, m.groups())
    assert poses == ep['steps'] + 1            # every tick's odom, the reset tick included
    assert received == -(-ep['steps'] // 10)   # one sim/traffic per policy step (10 ticks), tick 0 included
    assert 2 <= kept <= received


def test_dead_node_is_reported_and_exit_is_nonzero(tmp_path):
    proc = run_drive(tmp_path, 'bad', '--scenario', 'no_such_scenario', '--connect-timeout', '20')
    assert proc.returncode != 0
    assert 'sim_bridge' in proc.stderr and 'no_such_scenario' in proc.stderr


def _socket_inodes(pid: int) -> set[str]:
    inodes = set()
    for fd in Path(f'/proc/{pid}/fd').iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith('socket:['):
            inodes.add(target[8:-1])
    return inodes


def _local_addresses(inodes: set[str]) -> list[tuple[str, str]]:
    found = []
    for proto in ('udp', 'udp6', 'tcp', 'tcp6'):
        path = Path(f'/proc/net/{proto}')
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            cols = line.split()
            if cols[9] in inodes:
                found.append((proto, cols[1]))
    return found


def _is_loopback(proto: str, hexaddr: str) -> bool:
    addr = hexaddr.split(':')[0]
    if proto.endswith('6'):
        return addr in ('00000000000000000000000001000000',) or addr.endswith('0100007F')
    return addr.endswith('7F') or addr == '0100007F'  # little-endian 127.x.x.x


def _ephemeral_range() -> tuple[int, int]:
    lo, hi = Path('/proc/sys/net/ipv4/ip_local_port_range').read_text().split()
    return int(lo), int(hi)


def test_stack_listens_on_loopback_only(tmp_path):
    """Every DDS receive socket (fixed RTPS ports) of every process is bound to 127.0.0.1.

    Fast DDS 2.14 in ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST mode also opens one send-only socket
    per interface (an ephemeral port, from UDPTransportInterface::OpenAndBindUnicastOutputSocket
    for the localhost initial peers; seen with strace); those carry traffic to 127.0.0.1 peers
    only and are not receive resources. They are told apart by their ephemeral port.
    """
    import rclpy
    from i2d_bringup.drive import expected_subscriptions, parse_args, stack_specs
    from i2d_bringup.drive_client import DriveClient
    from i2d_bringup.processes import Stack

    # Domain ids <= 100 keep the RTPS ports (7400 + 250 d ...) below the ephemeral range, so a
    # send-only socket can never be mistaken for a receive socket by its port.
    domain = free_domain_id(start=1)
    assert domain <= 100
    args = parse_args(['--scenario', SCENARIO, '--planner', 'rule', '--record', str(tmp_path / 'bag')])
    stack = Stack(stack_specs(args), ros_environment(domain), tmp_path / 'logs')
    old = os.environ.get('ROS_DOMAIN_ID')
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    stack.start()
    rclpy.init()
    client = DriveClient(stack, topdown=not args.no_plot)   # as drive builds it: sim/traffic too
    try:
        client.wait_connected(expected_subscriptions(args), 30.0)
        pids = list(stack.pids().values()) + [os.getpid()]
        addresses = []
        for pid in pids:
            addresses += [(pid, *a) for a in _local_addresses(_socket_inodes(pid))]
        assert addresses, 'no sockets found'
        lo, hi = _ephemeral_range()
        rtps = 7400 + 250 * domain  # the domain's well-known RTPS ports: [rtps, rtps + 250)
        def port(a):
            return int(a[2].split(':')[1], 16)
        listening = [a for a in addresses if rtps <= port(a) < rtps + 250 or not lo <= port(a) <= hi]
        assert sum(rtps <= port(a) < rtps + 250 for a in listening) >= len(pids), listening
        bad = [a for a in listening if not _is_loopback(a[1], a[2])]
        assert not bad, f'receive sockets bound off loopback: {bad}'
    finally:
        client.destroy_node()
        rclpy.try_shutdown()
        stack.stop()
        if old is None:
            os.environ.pop('ROS_DOMAIN_ID', None)
        else:
            os.environ['ROS_DOMAIN_ID'] = old


def start_drive(tmp_path, *extra: str, plot: bool = False) -> tuple[subprocess.Popen, list[str]]:
    """drive (rule planner, many episodes, recorded; pictures with ``plot``) started and connected
    -> (process, its lines so far)."""
    import time

    cmd = [sys.executable, '-m', 'i2d_bringup.drive', '--scenario', 'day_straight', '--planner', 'rule', '--quiet',
           '--episodes', '50', *([] if plot else ['--no-plot']), '--run-dir', str(tmp_path / 'run'),
           '--domain-id', str(free_domain_id()), '--record', str(tmp_path / 'bag'), *extra]
    proc = subprocess.Popen(cmd, env=ros_environment(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    deadline = time.monotonic() + 120
    lines = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        lines.append(line)
        if 'graph connected' in line or not line:
            break
    assert 'graph connected' in lines[-1], ''.join(lines)
    return proc, lines


def assert_stopped_cleanly(tmp_path, out: str) -> dict:
    """No node left, the bag complete and readable, the metrics written -> metrics.json."""
    pids_alive = subprocess.run(['pgrep', '-f', str(tmp_path)], capture_output=True, text=True).stdout.split()
    assert not pids_alive, f'processes left running: {pids_alive}'
    # The recorder closed its bag on the way down: it is complete and readable.
    bag = read_bag(tmp_path / 'bag')
    # every tick of every episode driven so far, in order (the signal may come in any episode)
    by_episode: dict[int, list[int]] = {}
    for s in bag['sim/status']:
        by_episode.setdefault(s.episode, []).append(s.step)
    assert by_episode, 'no sim/status recorded'
    for episode, steps in by_episode.items():
        assert steps == list(range(len(steps))), (episode, steps[:20])
    assert list(by_episode) == sorted(by_episode)
    assert (tmp_path / 'run' / 'logs').is_dir()
    metrics = json.loads((tmp_path / 'run' / 'metrics.json').read_text())
    assert metrics['episodes'] or metrics['partial'], metrics
    assert 'drive: metrics in' in out
    return metrics


@pytest.mark.parametrize('mode,sig', [('lockstep', 'SIGTERM'), ('realtime', 'SIGINT')])
def test_a_signal_stops_drive_with_one_line_its_metrics_and_a_closed_bag(tmp_path, mode, sig):
    """Ctrl-C (SIGINT) or SIGTERM mid-episode: one line, the partial episode's metrics, exit 130 / 143,
    no node left, the bag complete. In realtime mode rclpy's handler makes the spin raise
    ExternalShutdownException (once a traceback). In lockstep with pictures on: one top-down
    picture per episode, the one cut short included."""
    import signal
    import time

    plot = mode == 'lockstep'
    proc, lines = start_drive(tmp_path, '--mode', mode, plot=plot)
    time.sleep(4.0)  # let it drive a little (under load the first reset may wait for discovery)
    t0 = time.monotonic()
    proc.send_signal(getattr(signal, sig))
    out, _ = proc.communicate(timeout=60)
    stop_s = time.monotonic() - t0
    assert proc.returncode == 128 + getattr(signal, sig), ''.join(lines) + out
    assert 'Traceback' not in out, out
    stops = [ln for ln in out.splitlines() if ln.startswith('drive: stopped on')]
    assert len(stops) == 1 and stops[0].startswith(f'drive: stopped on {sig}'), out
    metrics = assert_stopped_cleanly(tmp_path, out)
    if metrics['partial'] is not None:   # the signal came inside an episode (not between two)
        assert metrics['partial']['end_reason'] == 'stopped' and 'episode so far: RC' in stops[0]
    if plot:
        n = len(metrics['episodes']) + (metrics['partial'] is not None)
        for k in range(1, n + 1):
            assert_png(tmp_path / 'run' / f'episode-{k}-topdown.png')
        assert not (tmp_path / 'run' / f'episode-{n + 1}-topdown.png').exists()
        assert out.count('drive: top-down picture in') == n, out
    print(f'{mode} {sig}: exit {proc.returncode} {stop_s:.1f} s after the signal')


@pytest.mark.parametrize('node,topic', [('rule_planner', 'plan'), ('pid_follower', 'cmd')])
def test_a_node_that_stops_answering_is_named_not_waited_on(tmp_path, node, topic):
    """Lockstep, a node SIGSTOPped: drive names the topic the bridge waits for and the node (stopped)
    within --stall-timeout, stops the stack (the stopped node too), closes the bag, exits 1."""
    import signal
    import time

    # 8 s: under heavy load (two suites and a training run on 2 cores) a healthy planner once took
    # over 4 s for a plan, and the report named it instead of the stopped follower
    proc, lines = start_drive(tmp_path, '--mode', 'lockstep', '--stall-timeout', '8')
    time.sleep(2.0)
    pid = _child_pid(proc.pid, node)
    t0 = time.monotonic()
    os.kill(pid, signal.SIGSTOP)
    try:
        out, _ = proc.communicate(timeout=90)
    finally:
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass
    stall_s = time.monotonic() - t0
    assert proc.returncode == 1, ''.join(lines) + out
    assert 'Traceback' not in out, out
    report = [ln for ln in out.splitlines() if ln.startswith('drive: lockstep stall:')]
    assert len(report) == 1, out
    assert f'waits for {topic} of tick' in report[0] and f'{node} (pid {pid}, stopped' in report[0], report
    metrics = assert_stopped_cleanly(tmp_path, out)
    if metrics['partial'] is not None:
        assert metrics['partial']['end_reason'] == 'stalled'
    print(f'{node} stopped: drive exited {stall_s:.1f} s later: {report[0]}')


def _child_pid(parent: int, node: str) -> int:
    """The pid of drive's child process running ``node`` (read from /proc)."""
    for name in os.listdir('/proc'):   # (a glob over /proc fails on a process that exits meanwhile)
        if not name.isdigit():
            continue
        try:
            text = Path(f'/proc/{name}/stat').read_text()
            cmdline = Path(f'/proc/{name}/cmdline').read_bytes().split(b'\0')
        except OSError:
            continue
        ppid = int(text[text.rfind(')') + 2:].split()[1])
        if ppid == parent and any(a.decode(errors='replace').endswith(f'/{node}') for a in cmdline[:3]):
            return int(name)
    raise AssertionError(f'no {node} child of {parent}')


@pytest.mark.parametrize('sig', ['SIGTERM', 'SIGINT'])
def test_idle_node_stops_on_a_signal(tmp_path, sig):
    """A node with no traffic at all still exits promptly on SIGTERM / SIGINT: one line, 143 / 130."""
    import signal
    import time

    from i2d_bringup.processes import NodeSpec, node_command

    proc = subprocess.Popen(node_command(NodeSpec('i2d_policy', 'rule_planner')),
                            env=ros_environment(free_domain_id()), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if 'ready' in line:
            break
    t0 = time.monotonic()
    proc.send_signal(getattr(signal, sig))
    out, _ = proc.communicate(timeout=10)
    assert time.monotonic() - t0 < 3.0
    assert proc.returncode == 128 + getattr(signal, sig), out
    # one line of its own (rcl may add 'Failed to publish log message to rosout: publisher's context
    # is invalid' when a log call races rclpy's shutdown of the context: ~1 in 6 SIGINTs)
    assert out.strip().splitlines()[-1] == f'rule_planner: stopped on {sig}' and 'Traceback' not in out, out
