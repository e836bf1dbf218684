"""Stack.stop: a Ctrl-C during the shutdown leaves no node running."""
from __future__ import annotations

import time

import pytest

from i2d_bringup import processes
from i2d_bringup.processes import NodeSpec, Stack
from i2d_common.dds import free_domain_id, ros_environment


@pytest.mark.parametrize('where', ['drain', 'signalling'])
def test_ctrl_c_inside_stop_still_stops_every_node(tmp_path, monkeypatch, where):
    specs = [NodeSpec('i2d_control', 'pid_follower'), NodeSpec('i2d_control', 'pid_follower', name='recorder_like')]
    stack = Stack(specs, ros_environment(free_domain_id()), tmp_path / 'logs')
    stack.start()
    time.sleep(2.0)  # let both start
    assert all(p.poll() is None for p in stack.procs.values())
    real_sleep = time.sleep
    calls = []

    def interrupting_sleep(s):
        calls.append(s)
        if (where == 'drain' and s == 7.0) or (where == 'signalling' and len(calls) == 3):
            raise KeyboardInterrupt
        real_sleep(s)

    monkeypatch.setattr(processes.time, 'sleep', interrupting_sleep)
    stack.stop(grace=5.0, last=('recorder_like',), drain=7.0)
    monkeypatch.setattr(processes.time, 'sleep', real_sleep)
    assert stack.interrupted
    assert all(p.poll() is not None for p in stack.procs.values()), stack.pids()
