"""What ``drive`` waits for: a node that stops answering is reported, not waited on (ROS-free).

In lockstep the bridge steps tick t once ``cmd`` stamped t (from ``pid_follower``) and, on a
``plan_due`` tick, ``plan`` stamped t (from the planner) arrived; after its ``lockstep_timeout``
(2 s) it steps with the latest inputs instead, so a node that stopped answering (crashed inside a
callback, deadlocked, SIGSTOPped) does not hang the graph: it turns the episode into one driven on
stale inputs, a tick every 2 s. :class:`LockstepWatch` sees the same traffic as the bridge (drive
subscribes ``sim/status``, ``cmd`` and ``plan``) and names the first answer that has been
outstanding for longer than its timeout; a bridge that publishes no ``sim/status`` at all (in
either mode) is named the same way. ``drive`` then stops the stack and exits non-zero.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass
class Awaited:
    """The oldest tick whose answer on ``topic`` has not arrived."""
    topic: str
    stamp_ns: int
    step: int
    since: float
    """Wall time (monotonic s) at which drive saw the tick's status."""


@dataclass
class Stall:
    topic: str
    """'plan', 'cmd', or 'sim/status' (the bridge itself is silent)."""
    step: int
    """The tick waiting for it (the last tick seen for 'sim/status')."""
    stamp_ns: int
    seconds: float
    """How long it has been outstanding."""


class LockstepWatch:
    """The answers the bridge waits for, and since when.

    ``timeout`` (wall s, > 0): how long an answer (or, in any mode, the next ``sim/status``) may be
    outstanding before :meth:`stall` reports it; 0 switches the watch off. ``lockstep``: watch the
    answers (cmd every tick, plan on ``plan_due`` ticks); without it only the status is watched.
    """

    def __init__(self, timeout: float, lockstep: bool = True):
        self.timeout = float(timeout)
        self.lockstep = bool(lockstep)
        self.awaited: dict[str, Awaited] = {}
        self.last_status: tuple[float, int, int] | None = None   # (wall time, step, stamp)
        self.running = False

    def start(self, now: float) -> None:
        """An episode was requested (sim/reset answered): the bridge owes a status from now on."""
        self.awaited.clear()
        self.last_status = (now, 0, 0)
        self.running = True

    def stop(self) -> None:
        """No episode runs (it ended, or drive stopped driving): nothing is owed."""
        self.awaited.clear()
        self.running = False

    def on_status(self, stamp_ns: int, step: int, plan_due: bool, ended: bool, now: float) -> None:
        self.last_status = (now, int(step), int(stamp_ns))
        if ended:
            self.awaited.clear()
            return
        if not self.lockstep:
            return
        for topic, due in (('cmd', True), ('plan', bool(plan_due))):
            if due and topic not in self.awaited:   # the oldest unanswered tick counts
                self.awaited[topic] = Awaited(topic, int(stamp_ns), int(step), now)

    def on_answer(self, topic: str, stamp_ns: int) -> None:
        """A cmd / plan stamped ``stamp_ns`` arrived: it answers every tick up to its stamp."""
        a = self.awaited.get(topic)
        if a is not None and int(stamp_ns) >= a.stamp_ns:
            del self.awaited[topic]

    def stall(self, now: float) -> Stall | None:
        """The answer outstanding for longer than the timeout, if any. The plan comes first: the
        follower waits for it too, so a silent planner also silences cmd."""
        if self.timeout <= 0 or not self.running:
            return None
        for topic in ('plan', 'cmd'):
            a = self.awaited.get(topic)
            if a is not None and now - a.since > self.timeout:
                return Stall(topic, a.step, a.stamp_ns, now - a.since)
        if self.last_status is not None and now - self.last_status[0] > self.timeout:
            t, step, stamp = self.last_status
            return Stall('sim/status', step, stamp, now - t)
        return None


def process_state(pid: int) -> str:
    """What Linux says of a process: 'running', 'sleeping', 'stopped (SIGSTOP/SIGTSTP)', ... ('' if unknown)."""
    try:
        text = Path(f'/proc/{int(pid)}/stat').read_text()
    except OSError:
        return ''
    state = text[text.rfind(')') + 2:].split(' ', 1)[0]   # the field after "(comm)"
    return {'R': 'running', 'S': 'sleeping', 'D': 'in uninterruptible I/O', 'T': 'stopped (SIGSTOP/SIGTSTP)',
            't': 'stopped by a debugger', 'Z': 'a zombie (exited)', 'X': 'dead'}.get(state, state)


def describe(stall: Stall, publishers: list[str], pids: dict[str, int]) -> str:
    """The one line drive prints: what the bridge (or drive) waits for, from which node, in what state."""
    t = stall.stamp_ns / 1e9
    if stall.topic == 'sim/status':
        what = (f'no sim/status for {stall.seconds:.0f} s after tick {stall.step} (t = {t:.2f} s): '
                f'drive waits for sim_bridge')
        nodes = ['sim_bridge']
    else:
        what = (f'the bridge waits for {stall.topic} of tick {stall.step} (t = {t:.2f} s); none came in '
                f'{stall.seconds:.0f} s')
        nodes = publishers or []
        if stall.topic == 'plan':
            what += ' (pid_follower waits for it too)'
    kind = 'stall' if stall.topic == 'sim/status' else 'lockstep stall'
    if not nodes:
        return f'{kind}: {what}; nothing publishes {stall.topic}'
    states = []
    for n in nodes:
        pid = pids.get(n)
        state = process_state(pid) if pid is not None else ''
        states.append(f'{n} (pid {pid}, {state})' if pid is not None and state else n)
    return f'{kind}: {what}; {stall.topic} comes from {", ".join(states)}'
