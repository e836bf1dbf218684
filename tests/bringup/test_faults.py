"""Fault injection: each node of a running stack killed with SIGKILL mid-episode (issue 12 section 2).

drive must name the node that died, with its exit code, exit non-zero within a bound, leave no
process behind, and the bag recorded until then must open with rosbags holding every tick of the
episodes driven so far in order; when the recorder itself is the one killed, what a SIGKILL leaves
of an MCAP file is measured in ``test_a_killed_recorder_leaves_a_bag_that_recovers``.
"""
from __future__ import annotations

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
