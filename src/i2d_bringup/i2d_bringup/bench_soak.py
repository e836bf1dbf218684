"""Soak benchmark: the whole stack drives for N minutes; is it flat, on time and fully recorded?

Issue 12 section 3. One ``drive`` runs as a child process, ``--mode realtime --planner dpa
--imagine --record <run-dir>/bag --no-plot --quiet``, so the graph is ``sim_bridge``,
``dpa_policy``, ``pid_follower``, ``diffdreamer``, ``bag_recorder`` and ``drive``'s own node, each a
process of its own. It drives episodes until ``--minutes`` of driving are done: drive's own
``--max-policy-steps`` (minutes x 60 s / (ticks per policy step x 0.05 s)), so drive ends by itself
after the episode that reaches the budget, every episode complete (the soak runs over by at most
that episode's rest). Meanwhile this process:

- samples each node process's resident set (``VmRSS`` in ``/proc/<pid>/status``; the nodes are
  found as drive's children, named by their executable) when the graph is connected, every
  ``--sample-period`` s, and when the last episode ended, before drive stops the nodes;
- runs a node of its own, ``bench_soak`` (it joins once drive reports the graph connected, so it
  does not count among the subscribers the bridge waits for): it times the arrival of every
  ``sim/status`` and ``plan`` and asks the world model (``world_model/imagine``) for the future of
  the plan in effect from the last P + 1 policy-step camera frames every ``--imagine-period`` s
  (one request at a time), so the diffdreamer serves requests all along;
- prints a progress line once a minute (driven, elapsed, ETA, RSS, imagine requests).

At the end it reads drive's ``metrics.json`` and the bag (``rosbags``) and reports:

- per node: RSS when the graph was connected, after the warm-up (``--warmup`` s: the baseline),
  at the end and at its peak; growth from the baseline in MiB and %, against the bound
  ``--max-growth-pct`` % of the baseline + ``--max-growth-mib`` MiB (judged);
- realtime: missed ticks, as this process's node sees them: per episode, the wall time between the
  first and the last status it received (from step 1: the reset publishes step 0) over 0.05 s,
  less the ticks between them (the bridge's 20 Hz timer skips a period it overran: simulated time
  then falls behind wall time); the longest
  gap between two statuses; drive's real-time factor (simulated / wall time of its episodes);
  plan latency (a plan's arrival after its tick's status; late: over ``--late-ms``, by default
  one tick); the bridge's lockstep timeouts from ``metrics.json`` (in realtime the bridge waits for
  nobody: 0 by construction; meaningful with ``--mode lockstep``). Reported; judged only against
  ``--max-missed-pct`` / ``--max-late-pct`` when given;
- the bag: its size on disk and its messages per topic checked against what the bridge published
  (``metrics.json``: each episode's ticks): per episode one ``sim/status`` per tick, steps 0..N in
  order; ``odom``, ``camera/image_raw``, ``camera/camera_info`` exactly once per tick (its stamp);
  ``sim/traffic`` once per ``plan_due`` tick; every ``cmd`` and ``plan`` answers a tick of the bag
  (at most once; the ticks left unanswered are counted: cmd on every non-final tick, plan on every
  non-final ``plan_due`` tick); the counts in ``metadata.yaml`` equal those in the file (judged);
- the imagine requests: answered, failed, timed out, latency (judged: all answered).

Exit 0 when every judged check passes, 1 otherwise (drive failing included). ``--write FILE``
appends the result (markdown: command, machine, date, tables, PASS / FAIL) to FILE, ``--json
FILE`` writes it as JSON. Ctrl-C (SIGINT) or SIGTERM stops the soak: drive gets the signal and
stops its nodes (a second signal: at once), one line says so, no result is written, exit 130 / 143.

    python -m i2d_bringup.bench_soak --minutes 30 --write docs/benchmarks/soak.md
    python -m i2d_bringup.bench_soak --minutes 0.5 --scenario test_traffic --warmup 5   # a smoke run
    python -m i2d_bringup.bench_soak --minutes 30 -- --world-model runs/wm/x/model.pt   # more drive options
"""
from __future__ import annotations

import argparse
import collections
import datetime as _dt
import json
import math
import os
import queue
import re
import shlex
import signal
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterable, Mapping, Sequence

from i2d_common.device import cpu_model
from i2d_common.graceful_stop import entry_point, exit_code, stop_line, stop_signal

PROG = 'bench_soak'

TICK_S = 0.05
"""The bridge's tick (``i2d_sim_bridge.driving_env.EnvConfig.dt``, which takes seconds to import;
the tests check that the two agree)."""

KIB_PER_MIB = 1024

TICK_TOPICS = ('odom', 'camera/image_raw', 'camera/camera_info')
"""Bridge topics published exactly once per tick, stamped with it (every tick has readers here)."""

OVERRUN_FACTOR, OVERRUN_MARGIN_S = 2.0, 600.0
"""The soak is stopped (and fails) once it has run this long: FACTOR x --minutes + MARGIN s."""


# ------------------------------------------------------------------------------------------------
# The ROS-free part: /proc, RSS rows, tick and plan timing, the bag's counts, the report.

def parse_vm_kib(status_text: str, key: str = 'VmRSS') -> int | None:
    """``key`` (kB) from the text of ``/proc/<pid>/status``; None if it is not there (a zombie)."""
    for line in status_text.splitlines():
        if line.startswith(key + ':'):
            parts = line.split()
            return int(parts[1]) if len(parts) > 1 and parts[1].isdigit() else None
    return None


def read_rss_kib(pid: int) -> int | None:
    """VmRSS of ``pid`` in KiB, None if the process is gone."""
    try:
        return parse_vm_kib(Path(f'/proc/{pid}/status').read_text())
    except OSError:
        return None


_NODE_EXE = re.compile(r'/lib/[^/]+/([^/]+)$')


def node_name(cmdline: Sequence[str]) -> str | None:
    """The node a process runs, from its command line: the colcon executable
    ``.../lib/<package>/<node>`` among its first three words (after the interpreter), else None."""
    for word in cmdline[:3]:
        m = _NODE_EXE.search(word)
        if m:
            return m.group(1)
    return None


def _cmdline(pid: int) -> list[str] | None:
    try:
        raw = Path(f'/proc/{pid}/cmdline').read_bytes()
    except OSError:
        return None
    return [a.decode(errors='replace') for a in raw.split(b'\0') if a]


def child_nodes(parent: int) -> dict[str, int]:
    """``{node: pid}`` of ``parent``'s child processes that run a node (read from /proc)."""
    found = {}
    for name in os.listdir('/proc'):   # (a glob over /proc fails on a process that exits meanwhile)
        if not name.isdigit():
            continue
        try:
            stat = Path(f'/proc/{name}/stat').read_text()
        except OSError:
            continue
        if int(stat[stat.rfind(')') + 2:].split()[1]) != parent:
            continue
        node = node_name(_cmdline(int(name)) or [])
        if node is not None:
            found[node] = int(name)
    return found


def runs_node(pid: int, node: str) -> bool:
    """Whether ``pid`` is still a live process running ``node`` (not one that reused the pid)."""
    cmd = _cmdline(pid)
    if not cmd:
        return False
    try:
        state = Path(f'/proc/{pid}/stat').read_text()
    except OSError:
        return False
    if state[state.rfind(')') + 2:].split()[0] == 'Z':
        return False
    return node_name(cmd) == node or (node == 'drive' and 'i2d_bringup.drive' in cmd)


@dataclass
class RssRow:
    """One node's resident set over the soak (KiB; times in s since the graph was connected)."""
    node: str
    pid: int
    start_kib: int
    base_kib: int
    base_t: float
    end_kib: int
    end_t: float
    peak_kib: int
    samples: int
    bound_kib: float
    baseline_in_warmup: bool
    """True when no sample came after the warm-up: the baseline is the first sample."""

    @property
    def growth_kib(self) -> int:
        return self.end_kib - self.base_kib

    @property
    def growth_pct(self) -> float:
        return 100.0 * self.growth_kib / self.base_kib if self.base_kib else float('inf')

    @property
    def flat(self) -> bool:
        return self.growth_kib <= self.bound_kib

    def as_dict(self) -> dict:
        return dict(asdict(self), growth_kib=self.growth_kib, growth_pct=self.growth_pct, flat=self.flat)


def growth_bound_kib(base_kib: float, max_pct: float, max_mib: float) -> float:
    """The growth a flat node may show: ``max_pct`` % of its baseline plus ``max_mib`` MiB."""
    return base_kib * max_pct / 100.0 + max_mib * KIB_PER_MIB


def rss_row(node: str, pid: int, samples: Sequence[tuple[float, int]], warmup_s: float,
            max_pct: float, max_mib: float) -> RssRow | None:
    """The row of ``samples`` ((t s, KiB) in time order, None-free): baseline = the first sample
    at t >= ``warmup_s`` (the first sample if none is); None without samples."""
    if not samples:
        return None
    after = [s for s in samples if s[0] >= warmup_s]
    base = after[0] if after else samples[0]
    end = samples[-1]
    return RssRow(node=node, pid=pid, start_kib=samples[0][1], base_kib=base[1], base_t=base[0],
                  end_kib=end[1], end_t=end[0], peak_kib=max(k for _, k in samples), samples=len(samples),
                  bound_kib=growth_bound_kib(base[1], max_pct, max_mib), baseline_in_warmup=not after)


@dataclass
class TickTiming:
    """Realtime ticks as a receiver of sim/status saw them."""
    ticks: int = 0
    """Ticks the bridge stepped between the first and the last status received, over all episodes."""
    wall_s: float = 0.0
    """Wall time those spans took."""
    missed: int = 0
    """Ticks 20 Hz would have stepped in that wall time that the bridge did not step (>= 0 per episode)."""
    max_gap_s: float = 0.0
    """Longest wall time between two consecutive statuses of an episode."""
    episodes: int = 0

    @property
    def missed_pct(self) -> float:
        return 100.0 * self.missed / (self.ticks + self.missed) if self.ticks + self.missed else 0.0


def tick_timing(arrivals: Iterable[tuple[int, int, float]], dt: float = TICK_S) -> TickTiming:
    """``arrivals``: (episode, step, wall time of receipt) of each status, in the order received.
    Per episode: missed = round(wall span / dt) - (last step - first step), at least 0 (only the
    two ends' receive times count, so a late delivery in between adds nothing). Step 0 is left
    out: the reset publishes it, not the 20 Hz timer, at any time before the timer's next tick."""
    spans: dict[int, list] = {}
    out = TickTiming()
    last: dict[int, float] = {}
    for episode, step, t in arrivals:
        if step == 0:
            continue
        if episode in last:
            out.max_gap_s = max(out.max_gap_s, t - last[episode])
        last[episode] = t
        span = spans.setdefault(episode, [step, t, step, t])
        if step < span[0]:
            span[0], span[1] = step, t
        if step >= span[2]:
            span[2], span[3] = step, t
    for first_step, first_t, last_step, last_t in spans.values():
        ticks = last_step - first_step
        wall = max(0.0, last_t - first_t)
        out.ticks += ticks
        out.wall_s += wall
        out.missed += max(0, round(wall / dt) - ticks)
        out.episodes += 1
    return out


def latencies(first: Mapping[int, float], then: Mapping[int, float]) -> list[float]:
    """Seconds from ``first[stamp]`` to ``then[stamp]`` for every stamp in both (e.g. a tick's
    status and its plan), in stamp order."""
    return [then[s] - first[s] for s in sorted(then) if s in first]


def percentiles(values: Sequence[float], scale: float = 1e3) -> dict:
    """n, p50, p99, max of ``values`` times ``scale`` (s -> ms by default)."""
    if not values:
        return {'n': 0, 'p50': None, 'p99': None, 'max': None}
    v = sorted(x * scale for x in values)
    return {'n': len(v), 'p50': statistics.median(v), 'p99': v[min(len(v) - 1, math.ceil(0.99 * len(v)) - 1)],
            'max': v[-1]}


@dataclass(frozen=True)
class Status:
    """What the bag's checks need of one recorded sim/status."""
    episode: int
    step: int
    stamp: int
    plan_due: bool
    final: bool


@dataclass
class Check:
    name: str
    ok: bool
    detail: str = ''


@dataclass
class TopicCount:
    topic: str
    in_bag: int
    expected: int | None
    """Messages the bridge's ticks call for (None: answers, where ``unanswered`` says what is missing)."""
    detail: str = ''
    unanswered: int | None = None
    ok: bool = True


def check_bag(statuses: Sequence[Status], stamps: Mapping[str, Sequence[int]], episode_steps: Sequence[int],
              file_counts: Mapping[str, int], metadata_counts: Mapping[str, int]) -> tuple[list[TopicCount], list[Check]]:
    """The bag's messages against what was published. ``statuses``: the recorded sim/status in bag
    order; ``stamps``: header stamps per other recorded topic; ``episode_steps``: each episode's
    final step as drive reported it (metrics.json), in order; ``file_counts`` / ``metadata_counts``:
    messages per topic counted in the file / listed in metadata.yaml. -> (per-topic rows, checks)."""
    rows: list[TopicCount] = []
    checks: list[Check] = []
    by_episode: dict[int, list[int]] = {}
    for s in statuses:
        by_episode.setdefault(s.episode, []).append(s.step)
    recorded = [len(v) for v in by_episode.values()]
    expected = [n + 1 for n in episode_steps]
    contiguous = all(v == list(range(len(v))) for v in by_episode.values())
    ordered = list(by_episode) == sorted(by_episode)
    bad = [i + 1 for i, (r, e) in enumerate(zip(recorded, expected)) if r != e]
    ok = recorded == expected and contiguous and ordered
    detail = (f'{len(by_episode)} episodes in the bag, {len(expected)} driven'
              + ('' if contiguous else '; steps not contiguous from 0')
              + ('' if ordered else '; episodes out of order')
              + (f'; episodes {bad[:5]} differ' if bad else ''))
    rows.append(TopicCount('sim/status', len(statuses), sum(expected), detail, ok=ok))
    checks.append(Check('bag: one sim/status per tick of every episode, steps 0..N', ok, detail))

    tick_stamps = collections.Counter(s.stamp for s in statuses)
    due = collections.Counter(s.stamp for s in statuses if s.plan_due)
    nonfinal = {s.stamp for s in statuses if not s.final}
    due_nonfinal = {s.stamp for s in statuses if s.plan_due and not s.final}
    for topic in TICK_TOPICS + ('sim/traffic',):
        if topic not in stamps:
            continue
        want = due if topic == 'sim/traffic' else tick_stamps
        got = collections.Counter(stamps[topic])
        missing, extra = sum((want - got).values()), sum((got - want).values())
        ok = not missing and not extra
        rule = 'plan_due tick' if topic == 'sim/traffic' else 'tick'
        detail = f'{missing} ticks missing, {extra} extra' if not ok else f'one per {rule}'
        rows.append(TopicCount(topic, len(stamps[topic]), sum(want.values()), detail, ok=ok))
        checks.append(Check(f'bag: {topic} once per {rule}', ok, detail))
    for topic, answered in (('cmd', nonfinal), ('plan', due_nonfinal)):
        if topic not in stamps:
            continue
        got = collections.Counter(stamps[topic])
        stray = sum(n for st, n in got.items() if st not in answered)
        dup = sum(n - 1 for st, n in got.items() if n > 1 and st in answered)
        ok = not stray and not dup
        unanswered = len(answered - set(got))
        rule = 'non-final tick' if topic == 'cmd' else 'non-final plan_due tick'
        detail = (f'{len(answered)} {rule}s, {unanswered} unanswered'
                  + (f', {stray} for no such tick' if stray else '') + (f', {dup} duplicates' if dup else ''))
        rows.append(TopicCount(topic, len(stamps[topic]), None, detail, unanswered=unanswered, ok=ok))
        checks.append(Check(f'bag: each {topic} answers one {rule}', ok, detail))
    differ = {t: (file_counts.get(t, 0), metadata_counts.get(t, 0))
              for t in set(file_counts) | set(metadata_counts) if file_counts.get(t, 0) != metadata_counts.get(t, 0)}
    checks.append(Check('bag: metadata.yaml message counts = messages in the file', not differ,
                        f'differ (file, metadata): {differ}' if differ else f'{sum(file_counts.values())} messages'))
    return rows, checks


def mib(kib: float) -> str:
    return f'{kib / KIB_PER_MIB:.1f}'


def _ms(v) -> str:
    return '-' if v is None else f'{v:.0f}'


def rss_table(rows: Sequence[RssRow]) -> str:
    lines = ['| node | pid | RSS at start (MiB) | after warm-up (MiB) | at the end (MiB) | peak (MiB) | '
             'growth (MiB) | growth | bound (MiB) | flat? |',
             '|---|---|---|---|---|---|---|---|---|---|']
    for r in rows:
        base = mib(r.base_kib) + (' (first sample)' if r.baseline_in_warmup else f' ({r.base_t:.0f} s)')
        lines.append(f'| {r.node} | {r.pid} | {mib(r.start_kib)} | {base} | {mib(r.end_kib)} ({r.end_t:.0f} s) | '
                     f'{mib(r.peak_kib)} | {r.growth_kib / KIB_PER_MIB:+.1f} | {r.growth_pct:+.1f} % | '
                     f'{mib(r.bound_kib)} | {"yes" if r.flat else "**no**"} |')
    return '\n'.join(lines)


def bag_table(rows: Sequence[TopicCount]) -> str:
    lines = ['| topic | in the bag | expected | check |', '|---|---|---|---|']
    for r in rows:
        exp = '-' if r.expected is None else str(r.expected)
        lines.append(f'| {r.topic} | {r.in_bag} | {exp} | {"ok" if r.ok else "**FAIL**"}: {r.detail} |')
    return '\n'.join(lines)


def report(res: Mapping) -> str:
    """The markdown of a result (the dict :meth:`Soak.result` builds and ``--json`` writes)."""
    verdict = 'PASS' if res['passed'] else 'FAIL'
    cfg, tm, im = res['config'], res['timing'], res['imagine']
    out = [f'## Soak: {cfg["minutes"]:g} min {cfg["mode"]}, {cfg["scenario"]}, {verdict}', '',
           f'{res["date"]}, {res["machine"]["cpu"]} ({res["machine"]["cores"]} cores, load '
           f'{res["machine"]["load_start"]:.1f} at the start, {res["machine"]["load_end"]:.1f} at the end), '
           f'commit {res["commit"]}: `{res["command"]}`', '',
           f'drive: `{res["drive"]["command"]}` (exit {res["drive"]["exit"]}); '
           f'{res["drive"]["episodes"]} episodes, {res["drive"]["ticks"]} ticks, {res["drive"]["policy_steps"]} '
           f'policy steps ({cfg["budget_policy_steps"]} asked) in {res["soak_s"] / 60:.1f} min from graph connected '
           f'to the last episode\'s end. RSS samples every {cfg["sample_period"]:g} s; baseline: the first after '
           f'{cfg["warmup"]:g} s; bound: {cfg["max_growth_pct"]:g} % of it + {cfg["max_growth_mib"]:g} MiB.', '',
           rss_table([RssRow(**{k: v for k, v in r.items() if k in RssRow.__dataclass_fields__})
                      for r in res['rss']]), '',
           '| realtime (as seen by bench_soak\'s node, from when it joined) | value |', '|---|---|']
    if tm['mode'] == 'realtime':
        out += [f'| missed ticks | {tm["missed"]} of {tm["missed"] + tm["ticks"]} ({tm["missed_pct"]:.2f} %) over '
                f'{tm["wall_s"] / 60:.1f} min of {tm["episodes"]} episodes |',
                f'| longest gap between two statuses | {tm["max_gap_ms"]:.0f} ms |']
    else:
        out += ['| missed ticks | n/a: lockstep steps when answered |']
    pl = tm['plan_latency_ms']
    out += [f'| real-time factor (drive: simulated / wall time of its episodes) | {tm["realtime_factor"]:.3f} |',
            f'| plan latency, status -> plan (ms) | p50 {_ms(pl["p50"])}, p99 {_ms(pl["p99"])}, max {_ms(pl["max"])} '
            f'(n {pl["n"]}) |',
            f'| late plans (> {cfg["late_ms"]:g} ms) | {tm["late_plans"]} of {pl["n"]} ({tm["late_pct"]:.2f} %) |',
            f'| unanswered ticks in the bag (cmd / plan) | {tm["unanswered_cmd"]} / {tm["unanswered_plan"]} |',
            f'| lockstep timeouts (bridge, metrics.json) | {tm["lockstep_timeouts"]}'
            + (' (realtime: the bridge waits for nobody, 0 by construction)' if tm['mode'] == 'realtime' else '')
            + ' |', '']
    bag = res['bag']
    if bag is not None:
        out += [f'Bag `{bag["path"]}`: {bag["bytes"] / 2**20:.1f} MiB on disk '
                f'({bag["bytes"] / 2**20 / max(res["soak_s"] / 60, 1e-9):.2f} MiB per minute), '
                f'{sum(bag["file_counts"].values())} messages.', '',
                bag_table([TopicCount(**r) for r in bag['topics']]), '']
    lat = im['latency_ms']
    out += [f'Imagine requests (`world_model/imagine`, every {cfg["imagine_period"]:g} s, one at a time): '
            f'{im["sent"]} sent, {im["ok"]} answered, {im["failed"]} failed, {im["timed_out"]} timed out; '
            f'latency p50 {_ms(lat["p50"])} ms, p99 {_ms(lat["p99"])} ms, max {_ms(lat["max"])} ms.', '',
            'Checks:', '']
    out += [f'- {"PASS" if c["ok"] else "**FAIL**"} {c["name"]}' + (f': {c["detail"]}' if c['detail'] else '')
            for c in res['checks']]
    return '\n'.join(out) + '\n'


def policy_step_budget(minutes: float, ticks_per_policy_step: int, dt: float = TICK_S) -> int:
    """Policy steps in ``minutes`` of driving (at least 1)."""
    return max(1, math.ceil(minutes * 60.0 / (ticks_per_policy_step * dt)))


# ------------------------------------------------------------------------------------------------
# The ROS side: the monitor node.

def _monitor_class():
    """SoakMonitor, defined once rclpy is imported (this module's pure half needs no ROS)."""
    from nav_msgs.msg import Path as PathMsg
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    from i2d_common.stamps import stamp_to_ns
    from i2d_interfaces.msg import StepStatus
    from i2d_interfaces.srv import ImagineFutures

    qos = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                     depth=50, durability=DurabilityPolicy.VOLATILE)

    class SoakMonitor(Node):
        """Times sim/status and plan arrivals; asks world_model/imagine every ``period`` s."""

        def __init__(self, model_size: tuple[int, int], context_frames: int, horizon: int, period: float,
                     timeout: float):
            super().__init__('bench_soak')
            self.model_size, self.context_frames, self.horizon = model_size, context_frames, horizon
            self.period, self.timeout = period, timeout
            self.arrivals: list[tuple[int, int, float]] = []   # (episode, step, t) of each status
            self.status_t: dict[int, float] = {}
            self.plan_t: dict[int, float] = {}
            self.last_status = None
            self.frames: collections.deque = collections.deque(maxlen=context_frames)
            self._due: collections.deque = collections.deque(maxlen=50)
            self.plan = None
            self.sent = 0
            self.ok_s: list[float] = []
            self.failures: list[str] = []
            self.timed_out = 0
            self._pending = None
            self._next_imagine = time.monotonic() + period
            self.create_subscription(StepStatus, 'sim/status', self._on_status, qos)
            self.create_subscription(PathMsg, 'plan', self._on_plan, qos)
            self.client = None
            if period > 0:
                self.create_subscription(Image, 'camera/image_raw', self._on_frame, qos)
                self.client = self.create_client(ImagineFutures, 'world_model/imagine')

        def _on_status(self, msg) -> None:
            t = time.monotonic()
            stamp = stamp_to_ns(msg.header.stamp)
            self.arrivals.append((int(msg.episode), int(msg.step), t))
            self.status_t.setdefault(stamp, t)
            self.last_status = msg
            if msg.plan_due:
                self._due.append(stamp)

        def _on_plan(self, msg) -> None:
            self.plan_t.setdefault(stamp_to_ns(msg.header.stamp), time.monotonic())
            if len(msg.poses) == self.horizon:
                self.plan = msg

        def _on_frame(self, msg) -> None:
            if stamp_to_ns(msg.header.stamp) in self._due:   # policy-step frames: one step apart
                self.frames.append(msg)

        def _request(self):
            from i2d_common.image import image_to_numpy, numpy_to_image

            from .imagined import resize

            ctx = list(self.frames)
            if (ctx[-1].height, ctx[-1].width) != tuple(self.model_size):
                ctx = [numpy_to_image(resize(image_to_numpy(m, 'rgb8'), self.model_size), 'rgb8', m.header)
                       for m in ctx]
            traj = self.plan
            if traj is None:   # no plan of the model's horizon yet: straight ahead
                from std_msgs.msg import Header

                from i2d_policy.actions import waypoints_to_path
                import numpy as np

                wp = np.stack([np.arange(1, self.horizon + 1, dtype=float), np.zeros(self.horizon)], axis=1)
                traj = waypoints_to_path(wp, Header(stamp=ctx[-1].header.stamp, frame_id='base_link'))
            return ImagineFutures.Request(context=ctx, trajectory=traj, seed=self.sent)

        def poll_imagine(self, now: float, send: bool) -> None:
            """Collect a finished request; send the next one when it is due (``send``) and the
            context is full."""
            if self._pending is not None:
                fut, t0 = self._pending
                if fut.done():
                    self._pending = None
                    res = fut.result()
                    if res is not None and res.success and len(res.frames) == self.horizon:
                        self.ok_s.append(now - t0)
                    else:
                        self.failures.append('no response' if res is None else
                                             (res.message or f'{len(res.frames)} frames'))
                elif now - t0 > self.timeout:
                    self.client.remove_pending_request(fut)
                    self._pending = None
                    self.timed_out += 1
            if (send and self.client is not None and self._pending is None and now >= self._next_imagine
                    and len(self.frames) == self.context_frames and self.client.service_is_ready()):
                self._next_imagine = now + self.period
                self._pending = (self.client.call_async(self._request()), now)
                self.sent += 1

    return SoakMonitor


# ------------------------------------------------------------------------------------------------
# The soak.

_EPISODE_LINE = re.compile(r'^episode (\d+)/\d+: .*\((\d+) ticks in ')


class DriveExited(Exception):
    pass


class Soak:
    """One soak: drive as a child process, the samples, the monitor, the result."""

    def __init__(self, args: argparse.Namespace, command: str):
        from .drive import DEFAULT_TICKS_PER_POLICY_STEP, parse_args as drive_args, stack_specs

        self.args, self.command = args, command
        self.run_dir = args.run_dir
        self.bag = self.run_dir / 'bag'
        self.tpps = args.ticks_per_policy_step or DEFAULT_TICKS_PER_POLICY_STEP
        self.budget = policy_step_budget(args.minutes, self.tpps)
        from i2d_common.dds import free_domain_id

        self.domain = args.domain_id if args.domain_id is not None else free_domain_id()
        self.drive_argv = ['--mode', args.mode, '--planner', 'dpa', '--imagine', '--record', str(self.bag),
                           '--scenario', args.scenario, '--seed', str(args.seed),
                           '--episodes', str(self.budget + 1), '--max-policy-steps', str(self.budget),
                           '--quiet', '--no-plot', '--run-dir', str(self.run_dir / 'drive'),
                           '--domain-id', str(self.domain), '--connect-timeout', f'{args.connect_timeout:g}']
        if args.ticks_per_policy_step:
            self.drive_argv += ['--ticks-per-policy-step', str(args.ticks_per_policy_step)]
        self.drive_argv += list(args.drive_args)
        dargs = drive_args(self.drive_argv)   # drive's own validation (exits 2 with its message)
        self.drive_command = 'python -m i2d_bringup.drive ' + shlex.join(self.drive_argv)
        self.nodes = ['drive'] + [s.name for s in stack_specs(dargs)]
        wmc = dargs.world_model_config
        self.model = ((wmc.image_height, wmc.image_width), wmc.context_frames, wmc.horizon)
        self.proc: subprocess.Popen | None = None
        self.lines: queue.Queue = queue.Queue()
        self.reader: threading.Thread | None = None
        self.pids: dict[str, int] = {}
        self.samples: dict[str, list[tuple[float, int]]] = {}
        self.t0: float | None = None   # graph connected
        self.t_end: float | None = None   # the last episode ended
        self.final = False
        self.episodes_done = 0
        self.steps_done = 0
        self.monitor = None
        self.overran = False
        self.load_start = os.getloadavg()[0]

    # -------------------------------------------------------------- drive, its output, its nodes
    def start(self) -> None:
        from i2d_common.dds import apply_to_process, ros_environment

        apply_to_process(self.domain)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, '-m', 'i2d_bringup.drive', *self.drive_argv]
        print(f'{PROG}: {self.args.minutes:g} min ({self.budget} policy steps) of {self.args.mode} driving; '
              f'drive\'s output in {self.run_dir / "drive.out"}\n{PROG}: {self.drive_command}', flush=True)
        self.proc = subprocess.Popen(cmd, env=ros_environment(self.domain), stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True,
                                     start_new_session=True)   # a terminal's Ctrl-C reaches us; we pass it on
        self.pids['drive'] = self.proc.pid
        self.reader = threading.Thread(target=self._read_output, daemon=True)
        self.reader.start()

    def _read_output(self) -> None:
        with open(self.run_dir / 'drive.out', 'w') as log:
            for line in self.proc.stdout:
                log.write(line)
                log.flush()
                self.lines.put(line.rstrip('\n'))
        self.lines.put(None)

    def _handle_line(self, line: str, now: float) -> None:
        m = _EPISODE_LINE.match(line)
        if m:
            from .drive import policy_steps

            self.episodes_done = int(m.group(1))
            self.steps_done += policy_steps(int(m.group(2)), self.tpps)
            self.sample(now)
        elif 'no further episode' in line and line.startswith('drive:'):
            self.final, self.t_end = True, now   # the nodes still run: the end sample is the one just taken

    def _drain(self, now: float) -> None:
        while True:
            try:
                line = self.lines.get_nowait()
            except queue.Empty:
                return
            if line is None:
                raise DriveExited()
            self._handle_line(line, now)

    def wait_connected(self) -> None:
        deadline = time.monotonic() + self.args.connect_timeout + 60.0
        while self.t0 is None:
            if time.monotonic() > deadline:
                raise TimeoutError(f'drive did not connect its graph in {self.args.connect_timeout + 60:.0f} s')
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                continue
            if line is None:
                raise DriveExited()
            if line.startswith('drive: graph connected'):
                self.t0 = time.monotonic()
        found = child_nodes(self.proc.pid)
        self.pids.update({n: found[n] for n in self.nodes if n in found})
        missing = [n for n in self.nodes if n not in self.pids]
        print(f'{PROG}: soak started: RSS of ' + ', '.join(f'{n} (pid {p})' for n, p in self.pids.items())
              + (f'; not found: {missing}' if missing else ''), flush=True)
        self.sample(self.t0)

    def sample(self, now: float) -> None:
        if self.t0 is None or self.final:
            return
        for node, pid in self.pids.items():
            kib = read_rss_kib(pid)
            if kib is not None:
                self.samples.setdefault(node, []).append((now - self.t0, kib))

    # -------------------------------------------------------------- the loop
    def run(self) -> None:
        """Until drive exits (by itself, after the budget)."""
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self.start()
        try:
            self.wait_connected()
        except DriveExited:   # drive failed before its graph connected: its output says why
            self.proc.wait()
            return
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)   # signals: the entry point's
        executor = None
        try:
            (hw, ctx, horizon) = self.model
            self.monitor = _monitor_class()(hw, ctx, horizon, self.args.imagine_period, self.args.imagine_timeout)
            executor = SingleThreadedExecutor()
            executor.add_node(self.monitor)
            next_sample = self.t0 + self.args.sample_period
            next_progress = self.t0 + self.args.progress_period
            cap = self.t0 + OVERRUN_FACTOR * self.args.minutes * 60 + OVERRUN_MARGIN_S
            while True:
                executor.spin_once(timeout_sec=0.05)
                now = time.monotonic()
                try:
                    self._drain(now)
                except DriveExited:
                    break
                self.monitor.poll_imagine(now, send=not self.final)
                if now >= next_sample:
                    next_sample = now + self.args.sample_period
                    self.sample(now)
                if now >= next_progress:
                    next_progress = now + self.args.progress_period
                    self.progress(now)
                if now > cap and not self.overran:
                    self.overran = True
                    print(f'{PROG}: the soak ran {(now - self.t0) / 60:.1f} min, over its cap: stopping drive',
                          flush=True)
                    self.proc.send_signal(signal.SIGINT)
            self.proc.wait()
        finally:
            if executor is not None:
                executor.shutdown(timeout_sec=1.0)
            if self.monitor is not None:
                self.monitor.destroy_node()
            rclpy.try_shutdown()

    def progress(self, now: float) -> None:
        s = self.monitor.last_status if self.monitor is not None else None
        current = 0 if s is None or s.terminated or s.truncated else int(s.step) // self.tpps
        done = min(self.budget, self.steps_done + current)
        elapsed = now - self.t0
        eta = elapsed * (self.budget - done) / done if done else float('nan')
        rss = ' '.join(f'{n} {mib(v[-1][1])}' for n, v in self.samples.items())
        m = self.monitor
        print(f'{PROG}: {elapsed / 60:.1f} min elapsed, {done}/{self.budget} policy steps '
              f'({self.episodes_done} episodes done), ETA {eta / 60:.1f} min (then the episode in progress ends); '
              f'RSS MiB {rss}; imagine {len(m.ok_s)} answered, {len(m.failures)} failed', flush=True)

    # -------------------------------------------------------------- stopping
    def stop(self, sig: int) -> tuple[int | None, list[str]]:
        """Pass ``sig`` on to drive and wait for it (a second signal here: passed on too, drive then
        kills its nodes at once); kill what is left after ``--stop-grace`` s. -> (drive's exit code, nodes left)."""
        proc = self.proc
        if proc is None:
            return None, []
        if proc.poll() is None:
            for node, pid in child_nodes(proc.pid).items():   # the nodes started so far, to check on after
                self.pids.setdefault(node, pid)
            proc.send_signal(sig)
        try:
            try:
                proc.wait(timeout=self.args.stop_grace)
            except KeyboardInterrupt:
                if proc.poll() is None:
                    proc.send_signal(sig)
                proc.wait(timeout=15)
        except (subprocess.TimeoutExpired, KeyboardInterrupt):
            pass
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        return proc.returncode, self.leftovers()

    def leftovers(self, kill: bool = True) -> list[str]:
        """The nodes of this soak still running (killed with SIGKILL when ``kill``): none, normally."""
        left = [f'{n} (pid {p})' for n, p in self.pids.items() if runs_node(p, n)]
        if kill:
            for n, p in self.pids.items():
                if runs_node(p, n):
                    try:
                        os.kill(p, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
        return left

    # -------------------------------------------------------------- the result
    def result(self) -> dict:
        a = self.args
        checks: list[Check] = []
        rc = self.proc.returncode
        tail = self._tail()
        checks.append(Check('drive exited 0 (every episode ended; no node died or stalled)', rc == 0,
                            f'exit {rc}' + ('' if rc == 0 else f'; its output ends: {tail}')))
        if self.overran:
            checks.append(Check('the soak ended within its cap', False,
                                f'{OVERRUN_FACTOR:g} x {a.minutes:g} min + {OVERRUN_MARGIN_S:g} s'))
        metrics = self._metrics()
        episodes = metrics.get('episodes', [])
        rows = []
        for node in self.nodes:
            row = rss_row(node, self.pids.get(node, -1), self.samples.get(node, []), a.warmup,
                          a.max_growth_pct, a.max_growth_mib)
            if row is None:
                checks.append(Check(f'RSS of {node} sampled', False, 'process not found'))
                continue
            rows.append(row)
            checks.append(Check(f'RSS of {node} flat', row.flat,
                                f'{row.growth_kib / KIB_PER_MIB:+.1f} MiB ({row.growth_pct:+.1f} %) from '
                                f'{mib(row.base_kib)} MiB, bound {mib(row.bound_kib)} MiB'))
        left = self.leftovers()
        checks.append(Check('no node process left after drive exited', not left, ', '.join(left)))

        bag = None
        unanswered = {'cmd': None, 'plan': None}
        if self.bag.is_dir():
            print(f'{PROG}: reading the bag ({sum(len(v) for v in self.samples.values())} RSS samples taken)',
                  flush=True)
            try:
                bag = read_bag(self.bag)
            except Exception as exc:  # noqa: BLE001  (a bag that does not open is the finding)
                checks.append(Check('bag opens with rosbags', False, f'{type(exc).__name__}: {exc}'))
        else:
            checks.append(Check('bag written', False, f'{self.bag} missing'))
        if bag is not None:
            topics, bag_checks = check_bag(bag.pop('statuses'), bag.pop('stamps'), [e['steps'] for e in episodes],
                                           bag['file_counts'], bag['metadata_counts'])
            checks += bag_checks
            bag['topics'] = [asdict(t) for t in topics]
            unanswered.update({t.topic: t.unanswered for t in topics if t.unanswered is not None})

        m = self.monitor
        timing = tick_timing(m.arrivals if m else [])
        lat = latencies(m.status_t, m.plan_t) if m else []
        late = sum(x * 1e3 > a.late_ms for x in lat)
        wall = sum(e['wall_time'] for e in episodes)
        tm = {'mode': a.mode, 'ticks': timing.ticks, 'missed': timing.missed, 'missed_pct': timing.missed_pct,
              'wall_s': timing.wall_s, 'episodes': timing.episodes, 'max_gap_ms': 1e3 * timing.max_gap_s,
              'realtime_factor': sum(e['steps'] * TICK_S for e in episodes) / wall if wall else 0.0,
              'plan_latency_ms': percentiles(lat), 'late_plans': late,
              'late_pct': 100.0 * late / len(lat) if lat else 0.0,
              'unanswered_cmd': unanswered['cmd'], 'unanswered_plan': unanswered['plan'],
              'lockstep_timeouts': sum(e.get('lockstep_timeouts', 0) for e in episodes)}
        if a.max_missed_pct is not None and a.mode == 'realtime':
            checks.append(Check(f'missed ticks <= {a.max_missed_pct:g} %', timing.missed_pct <= a.max_missed_pct,
                                f'{timing.missed_pct:.2f} %'))
        if a.max_late_pct is not None:
            checks.append(Check(f'late plans <= {a.max_late_pct:g} %', tm['late_pct'] <= a.max_late_pct,
                                f'{tm["late_pct"]:.2f} %'))
        imagine = {'sent': m.sent if m else 0, 'ok': len(m.ok_s) if m else 0,
                   'failed': len(m.failures) if m else 0, 'timed_out': m.timed_out if m else 0,
                   'failures': (m.failures[:5] if m else []), 'latency_ms': percentiles(m.ok_s if m else [])}
        if a.imagine_period > 0:
            ok = imagine['ok'] > 0 and not imagine['failed'] and not imagine['timed_out']
            checks.append(Check('the world model answered every imagine request', ok,
                                f'{imagine["ok"]} of {imagine["sent"]} answered, {imagine["failed"]} failed'
                                + (f' {imagine["failures"][:2]}' if imagine['failures'] else '')
                                + f', {imagine["timed_out"]} timed out'))
        end = self.t_end or (max((s[-1][0] for s in self.samples.values()), default=0.0) + (self.t0 or 0.0))
        return {
            'passed': all(c.ok for c in checks),
            'command': self.command, 'date': _dt.datetime.now(_dt.timezone.utc).strftime('%Y-%m-%d %H:%M UTC'),
            'commit': _commit(),
            'machine': {'cpu': cpu_model(), 'cores': os.cpu_count(), 'load_start': self.load_start,
                        'load_end': os.getloadavg()[0]},
            'config': {'minutes': a.minutes, 'mode': a.mode, 'scenario': a.scenario, 'seed': a.seed,
                       'budget_policy_steps': self.budget, 'warmup': a.warmup, 'sample_period': a.sample_period,
                       'max_growth_pct': a.max_growth_pct, 'max_growth_mib': a.max_growth_mib,
                       'late_ms': a.late_ms, 'imagine_period': a.imagine_period},
            'soak_s': (end - self.t0) if self.t0 is not None else 0.0,
            'drive': {'command': self.drive_command, 'exit': rc, 'episodes': len(episodes),
                      'ticks': sum(e['steps'] for e in episodes), 'policy_steps': metrics.get('policy_steps', 0),
                      'run_dir': str(self.run_dir / 'drive')},
            'rss': [r.as_dict() for r in rows],
            'timing': tm, 'bag': bag, 'imagine': imagine,
            'checks': [asdict(c) for c in checks],
        }

    def _metrics(self) -> dict:
        try:
            return json.loads((self.run_dir / 'drive' / 'metrics.json').read_text())
        except (OSError, ValueError):
            return {}

    def _tail(self, n: int = 6) -> str:
        try:
            lines = (self.run_dir / 'drive.out').read_text(errors='replace').splitlines()
        except OSError:
            return ''
        return ' / '.join(lines[-n:])


def read_bag(path: Path) -> dict:
    """What :func:`check_bag` needs of a bag: statuses, header stamps per topic, counts, size."""
    from rosbags.highlevel import AnyReader

    from i2d_common.stamps import stamp_to_ns

    statuses: list[Status] = []
    stamps: dict[str, list[int]] = {}
    counts: collections.Counter = collections.Counter()
    with AnyReader([path]) as reader:   # no typestore: the definitions stored in the bag
        meta = {c.topic.lstrip('/'): c.msgcount for c in reader.connections}
        for conn, _t, raw in reader.messages():
            topic = conn.topic.lstrip('/')
            counts[topic] += 1
            msg = reader.deserialize(raw, conn.msgtype)
            header = getattr(msg, 'header', None)
            if header is None:
                continue
            stamp = stamp_to_ns(header.stamp)
            if topic == 'sim/status':
                statuses.append(Status(int(msg.episode), int(msg.step), stamp, bool(msg.plan_due),
                                       bool(msg.terminated or msg.truncated)))
            else:
                stamps.setdefault(topic, []).append(stamp)
    size = sum(f.stat().st_size for f in path.rglob('*') if f.is_file())
    return {'path': str(path), 'bytes': size, 'file_counts': dict(counts), 'metadata_counts': meta,
            'statuses': statuses, 'stamps': stamps}


def _commit() -> str:
    try:
        out = subprocess.run(['git', 'describe', '--always', '--dirty'], capture_output=True, text=True,
                             timeout=10, cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() or 'unknown'
    except (OSError, subprocess.SubprocessError):
        return 'unknown'


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    argv = list(argv)
    extra: list[str] = []
    if '--' in argv:
        k = argv.index('--')
        argv, extra = argv[:k], argv[k + 1:]
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split('\n\n')[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                                epilog='Options after -- go to drive as they are (e.g. -- --world-model PATH).')
    p.add_argument('--minutes', type=float, default=30.0, help='minutes of driving (simulated time; realtime: wall)')
    p.add_argument('--mode', choices=('realtime', 'lockstep'), default='realtime',
                   help="drive's --mode (lockstep runs faster than real time: the minutes are then simulated)")
    p.add_argument('--scenario', default='day_straight')
    p.add_argument('--seed', type=int, default=0, help='seed of the first episode (+1 per episode)')
    p.add_argument('--ticks-per-policy-step', type=int, default=None, help="drive's option (default: the bridge's)")
    p.add_argument('--warmup', type=float, default=60.0,
                   help='s after the graph connected before the RSS baseline (the first sample after it)')
    p.add_argument('--sample-period', type=float, default=10.0, help='s between RSS samples')
    p.add_argument('--max-growth-pct', type=float, default=10.0, help='flat: growth <= this %% of the baseline ...')
    p.add_argument('--max-growth-mib', type=float, default=20.0, help='... + this many MiB')
    p.add_argument('--late-ms', type=float, default=1e3 * TICK_S,
                   help='a plan is late when it arrives more than this after its tick\'s status (one tick)')
    p.add_argument('--max-missed-pct', type=float, default=None, help='fail above this %% of missed ticks (unset: reported only)')
    p.add_argument('--max-late-pct', type=float, default=None, help='fail above this %% of late plans (unset: reported only)')
    p.add_argument('--imagine-period', type=float, default=5.0,
                   help='s between world_model/imagine requests of bench_soak\'s own (0 = none)')
    p.add_argument('--imagine-timeout', type=float, default=60.0, help='s an imagine request may take')
    p.add_argument('--progress-period', type=float, default=60.0, help='s between progress lines')
    p.add_argument('--connect-timeout', type=float, default=300.0, help="drive's --connect-timeout")
    p.add_argument('--stop-grace', type=float, default=90.0, help='s drive may take to stop after a signal')
    p.add_argument('--domain-id', type=int, default=None, help='ROS_DOMAIN_ID (default: a free one)')
    p.add_argument('--run-dir', type=Path, default=None,
                   help='drive\'s run folder (drive/), its output (drive.out) and the bag (bag/); '
                        'default runs/soak-<time>')
    p.add_argument('--write', type=Path, default=None, help='append the result (markdown) to FILE')
    p.add_argument('--json', type=Path, default=None, help='write the result (JSON) to FILE')
    args = p.parse_args(argv)
    args.drive_args = extra
    if args.minutes <= 0:
        p.error(f'--minutes must be > 0, got {args.minutes}')
    if args.sample_period <= 0 or args.progress_period <= 0:
        p.error('--sample-period and --progress-period must be > 0')
    if args.imagine_period < 0 or args.warmup < 0:
        p.error('--imagine-period and --warmup must be >= 0')
    # (--respawn: a restarted node is a new process, its RSS another series than the one sampled)
    for opt in ('--record', '--run-dir', '--domain-id', '--episodes', '--episode-seeds', '--max-policy-steps',
                '--mode', '--planner', '--respawn'):
        if opt in extra:
            p.error(f'{opt} is set by {PROG} (its own option, where it has one), not after --')
    if args.run_dir is None:
        args.run_dir = Path('runs') / f'soak-{_dt.datetime.now():%Y%m%d-%H%M%S}'
    if (args.run_dir / 'bag').exists() or (args.run_dir / 'drive').exists():
        p.error(f'{args.run_dir} holds an earlier soak: choose a new --run-dir')
    return args


@entry_point(PROG)
def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    command = 'python -m i2d_bringup.bench_soak' + (' ' + shlex.join(argv) if argv else '')
    soak = Soak(args, command)
    t_start = time.monotonic()
    try:
        soak.run()
    except BaseException as exc:
        sig = stop_signal()
        if sig is None and isinstance(exc, TimeoutError):   # the graph did not connect
            rc, left = soak.stop(signal.SIGTERM)
            print(f'{PROG}: {exc}; drive stopped (exit {rc})' + (f', nodes left and killed: {left}' if left else '')
                  + f'; its output: {soak.run_dir / "drive.out"}', file=sys.stderr, flush=True)
            return 1
        if sig is None and not isinstance(exc, KeyboardInterrupt):
            soak.stop(signal.SIGTERM)   # an error of our own: drive and its nodes stop all the same
            raise
        sig = sig or signal.SIGINT
        rc, left = soak.stop(sig)
        where = (f'{(time.monotonic() - soak.t0) / 60:.1f} min into' if soak.t0 is not None
                 else f'{time.monotonic() - t_start:.0f} s after starting (graph not connected yet) of')
        print(stop_line(PROG, f' {where} the {args.minutes:g} min soak; drive stopped (exit {rc}), '
                              + (f'nodes left and killed: {left}' if left else 'no node left')
                              + f'; no result written (drive\'s output: {soak.run_dir / "drive.out"})', sig),
              file=sys.stderr, flush=True)
        return exit_code(sig)
    if soak.reader is not None:
        soak.reader.join(timeout=10)
    res = soak.result()
    text = report(res)
    print(text, flush=True)
    if args.write is not None:
        with args.write.open('a') as f:
            f.write('\n' + text)
    if args.json is not None:
        args.json.write_text(json.dumps(res, indent=2, default=str))
    print(f'{PROG}: {"PASS" if res["passed"] else "FAIL"} ({sum(not c["ok"] for c in res["checks"])} checks failed); '
          f'run folder {args.run_dir}', flush=True)
    return 0 if res['passed'] else 1


if __name__ == '__main__':
    raise SystemExit(main())
