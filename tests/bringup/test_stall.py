"""i2d_bringup.stall: which answer the lockstep bridge waits for, and for how long (ROS-free)."""
import os
import signal
import subprocess
import sys
import time

from i2d_bringup.stall import LockstepWatch, Stall, describe, process_state

MS = 1_000_000


def tick(w: LockstepWatch, step: int, now: float, plan_due: bool = False, ended: bool = False) -> int:
    stamp = step * 50 * MS
    w.on_status(stamp, step, plan_due, ended, now)
    return stamp


def test_answered_ticks_never_stall():
    w = LockstepWatch(timeout=1.0)
    w.start(0.0)
    for step in range(100):
        now = step * 0.1
        stamp = tick(w, step, now, plan_due=step % 10 == 0)
        if step % 10 == 0:
            w.on_answer('plan', stamp)
        w.on_answer('cmd', stamp)
        assert w.stall(now + 0.05) is None


def test_a_silent_planner_is_named_before_the_follower_that_waits_for_it():
    w = LockstepWatch(timeout=2.0)
    w.start(0.0)
    stamp = tick(w, 10, 0.0, plan_due=True)   # plan due: neither plan nor cmd comes
    for k, step in enumerate(range(11, 14)):  # the bridge steps on its own timeout; cmd answers again
        s = tick(w, step, 0.5 * (k + 1))
        w.on_answer('cmd', s)
    assert w.stall(1.9) is None
    assert w.stall(2.1) == Stall('plan', 10, stamp, 2.1)
    # an answer to a later tick answers the earlier ones too
    w.on_answer('plan', stamp + 50 * MS)
    assert w.stall(2.1) is None


def test_a_silent_follower_and_a_silent_bridge():
    w = LockstepWatch(timeout=1.0)
    w.start(0.0)
    stamp = tick(w, 3, 0.0)
    assert w.stall(1.5) == Stall('cmd', 3, stamp, 1.5)
    w.on_answer('cmd', stamp)
    assert w.stall(1.5) == Stall('sim/status', 3, stamp, 1.5)   # and no next tick either
    # realtime: only the status is watched; an ended episode or a stopped watch owes nothing
    rt = LockstepWatch(timeout=1.0, lockstep=False)
    rt.start(0.0)
    tick(rt, 1, 0.0)
    assert rt.stall(0.5) is None and rt.stall(1.5).topic == 'sim/status'
    tick(w, 4, 2.0, ended=True)
    w.stop()
    assert w.stall(10.0) is None
    assert LockstepWatch(timeout=0).stall(1e9) is None


def test_the_report_names_topic_node_and_its_state():
    proc = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(30)'])
    try:
        os.kill(proc.pid, signal.SIGSTOP)
        deadline = time.monotonic() + 5
        while process_state(proc.pid) != 'stopped (SIGSTOP/SIGTSTP)' and time.monotonic() < deadline:
            time.sleep(0.01)
        line = describe(Stall('plan', 40, 2_000_000_000, 5.0), ['rule_planner'], {'rule_planner': proc.pid})
        assert line == (f'lockstep stall: the bridge waits for plan of tick 40 (t = 2.00 s); none came in 5 s '
                        f'(pid_follower waits for it too); plan comes from rule_planner (pid {proc.pid}, '
                        'stopped (SIGSTOP/SIGTSTP))')
    finally:
        proc.kill()
        proc.wait()
    assert 'drive waits for sim_bridge' in describe(Stall('sim/status', 7, 0, 3.0), [], {})
    assert describe(Stall('cmd', 7, 0, 3.0), [], {}).endswith('nothing publishes cmd')
