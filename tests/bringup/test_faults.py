"""Fault injection: each node of a running stack killed with SIGKILL mid-episode (issue 12 section 2).

drive must name the node that died, with its exit code, exit non-zero within a bound, leave no
process behind, and the bag recorded until then must open with rosbags holding every tick of the
episodes driven so far in order; when the recorder itself is the one killed, its unfinished bag
holds every tick up to its flush bound before the kill and ``topic bag recover`` makes a bag of it
(``test_a_killed_recorder_leaves_a_bag_that_recovers``).
"""
from __future__ import annotations

import json
import os
import signal
import time

import pytest

from test_graph import _child_pid, assert_stopped_cleanly, start_drive

EXIT_WITHIN_S = 30.0
"""How long drive may take, after a node is killed, to report it and stop the rest."""


@pytest.mark.parametrize('node,extra', [
    ('sim_bridge', ()),
    ('rule_planner', ()),
    ('pid_follower', ()),
    ('dpa_policy', ('--planner', 'dpa')),
    ('diffdreamer', ('--imagine',)),
])
def test_a_node_killed_mid_episode_is_named_and_the_bag_holds_every_tick(tmp_path, node, extra):
    proc, lines = start_drive(tmp_path, '--mode', 'lockstep', *extra)
    time.sleep(3.0)   # drive a few policy steps
    pid = _child_pid(proc.pid, node)
    t0 = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    out, _ = proc.communicate(timeout=EXIT_WITHIN_S + 60)
    took = time.monotonic() - t0
    assert proc.returncode == 1, ''.join(lines) + out
    assert 'Traceback' not in out, out
    assert f'node {node} exited with code -9' in out, out
    assert took < EXIT_WITHIN_S, f'drive took {took:.1f} s to report the dead {node}'
    metrics = assert_stopped_cleanly(tmp_path, out)   # no process left, bag complete, metrics.json
    if metrics['partial'] is not None:   # the episode the death cut short, as far as it got
        assert metrics['partial']['end_reason'] == 'node_died', metrics['partial']
    print(f'{node} killed: drive exited {took:.1f} s later; {len(metrics["episodes"])} episodes done')


RECORDER_FLUSH_S = 1.0
"""The recorder's ``flush_interval`` (its default, which drive keeps): what a SIGKILL may lose."""


def test_a_killed_recorder_leaves_a_bag_that_recovers(tmp_path):
    """kill -9 of bag_recorder mid-drive: drive names it and exits 1, ``<bag>.partial`` is left, and
    ``topic bag recover`` makes of it a bag rosbags opens, each episode's ticks contiguous from 0,
    up to within the recorder's flush bound of the kill. The ticks are held still for the bound
    and a margin before the kill (the bridge SIGSTOPped), so "before the kill" is exact under any
    load: every tick drive saw (metrics.json) was received that long before the kill and must be
    in the bag. Without the flush the chunk being filled (~2 s of a drive) would be lost."""
    import hashlib
    import subprocess
    import sys

    from i2d_common.dds import ros_environment
    from test_graph import read_bag

    proc, lines = start_drive(tmp_path, '--mode', 'lockstep')
    mcap = tmp_path / 'bag.partial' / 'bag' / 'bag.mcap'
    deadline = time.monotonic() + 60.0   # ticks recorded (a first flush) under any load, then more
    while time.monotonic() < deadline and (not mcap.is_file() or mcap.stat().st_size < 8000):
        time.sleep(0.2)
    time.sleep(2.0)
    bridge = _child_pid(proc.pid, 'sim_bridge')
    recorder = _child_pid(proc.pid, 'bag_recorder')
    os.kill(bridge, signal.SIGSTOP)
    try:
        time.sleep(RECORDER_FLUSH_S + 2.0)
        os.kill(recorder, signal.SIGKILL)
        out, _ = proc.communicate(timeout=EXIT_WITHIN_S + 60)
    finally:
        try:
            os.kill(bridge, signal.SIGCONT)   # drive continues it to stop it; in case it did not
        except ProcessLookupError:
            pass
    assert proc.returncode == 1, ''.join(lines) + out
    assert 'Traceback' not in out, out
    assert 'node bag_recorder exited with code -9' in out, out
    left = subprocess.run(['pgrep', '-f', str(tmp_path)], capture_output=True, text=True).stdout.split()
    assert not left, f'processes left running: {left}'
    # what the kill left: no bag, its unfinished .partial (no metadata.yaml, no mcap summary)
    partial = tmp_path / 'bag.partial'
    assert not (tmp_path / 'bag').exists() and mcap.is_file()
    assert not (partial / 'bag' / 'metadata.yaml').exists()
    before = hashlib.sha256(mcap.read_bytes()).hexdigest()

    rec = subprocess.run([sys.executable, '-m', 'i2d_bringup.topic_tool', 'bag', 'recover', str(partial)],
                         env=ros_environment(), capture_output=True, text=True, timeout=120)
    assert rec.returncode == 0, rec.stdout + rec.stderr
    assert 'time span:' in rec.stdout and '/sim/status' in rec.stdout, rec.stdout
    assert hashlib.sha256(mcap.read_bytes()).hexdigest() == before   # the input only read
    bag = read_bag(tmp_path / 'bag.recovered')
    by_episode: dict[int, list[int]] = {}
    for s in bag['sim/status']:
        by_episode.setdefault(s.episode, []).append(s.step)
    for episode, steps in by_episode.items():
        assert steps == list(range(len(steps))), (episode, steps[:20])
    assert list(by_episode) == sorted(by_episode)

    metrics = json.loads((tmp_path / 'run' / 'metrics.json').read_text())
    assert metrics['partial'] is None or metrics['partial']['end_reason'] == 'node_died', metrics['partial']
    episodes = metrics['episodes'] + ([metrics['partial']] if metrics['partial'] else [])
    seen = sum(ep['steps'] + 1 for ep in episodes)   # each episode's reset tick and its steps
    recorded = len(bag['sim/status'])
    assert len(by_episode) == len(episodes), (by_episode.keys(), episodes)
    # every tick drive saw, but at most the one the freeze may have caught in flight
    assert seen - 1 <= recorded <= seen, (recorded, seen, rec.stdout)
    print(f'recorder killed: {recorded} of {seen} ticks recovered\n{rec.stdout}')


def test_a_node_restarted_alone_rejoins_and_the_next_episode_runs(tmp_path):
    """--respawn 1: pid_follower killed in episode 1 is started again, rejoins the graph, and
    episode 2 runs to its end; episode 1 is reported as interrupted, the exit code is 0."""
    import json
    import subprocess

    # drive's options take their last value: a short scenario, two episodes, one restart allowed
    proc, lines = start_drive(tmp_path, '--scenario', 'test_traffic', '--episodes', '2', '--seed', '3',
                              '--respawn', '1')
    time.sleep(1.0)
    os.kill(_child_pid(proc.pid, 'pid_follower'), signal.SIGKILL)
    out, _ = proc.communicate(timeout=180)
    out = ''.join(lines) + out
    assert proc.returncode == 0, out
    assert 'pid_follower exited with code -9 in episode 1' in out and 'rejoined the graph' in out, out
    metrics = json.loads((tmp_path / 'run' / 'metrics.json').read_text())
    assert len(metrics['episodes']) == 1 and metrics['episodes'][0]['end_reason'] != 'node_died', metrics
    assert metrics['respawned'] == {'pid_follower': 1}
    assert [e['end_reason'] for e in metrics['interrupted']] in ([], ['node_died'])
    assert 'episode 2/2' in out
    assert not subprocess.run(['pgrep', '-f', str(tmp_path)], capture_output=True, text=True).stdout.split()
