"""bench_soak (issue 12 section 3): its ROS-free helpers, a short soak through the real graph, and a
SIGINT mid-soak.

The graph tests run ``python -m i2d_bringup.bench_soak`` as a process: a 0.5 min realtime soak of
``test_traffic`` (about a minute with start-up and shutdown on 2 busy cores) must pass every
check it judges and write every node's RSS row and the bag's counts; a SIGINT once the soak has
started must stop it with one line, exit 130, write no result and leave no node process behind.
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from i2d_bringup import bench_soak as bs
from i2d_common.dds import free_domain_id, ros_environment

NODES = ('drive', 'sim_bridge', 'dpa_policy', 'pid_follower', 'diffdreamer', 'bag_recorder')
"""The processes of the soaked stack: drive (its own node) and the nodes it starts."""

STATUS_TEXT = """Name:\tsim_bridge
State:\tS (sleeping)
VmPeak:\t 1234567 kB
VmHWM:\t  200000 kB
VmRSS:\t  169472 kB
RssAnon:\t  100000 kB
"""


# ---------------------------------------------------------------------------------------- pure helpers

def test_rss_is_read_from_proc_status():
    assert bs.parse_vm_kib(STATUS_TEXT) == 169472
    assert bs.parse_vm_kib(STATUS_TEXT, 'VmHWM') == 200000
    assert bs.parse_vm_kib('Name:\tzombie\nState:\tZ (zombie)\n') is None
    assert bs.read_rss_kib(os.getpid()) > 10 * 1024   # this interpreter: well over 10 MiB
    dead = subprocess.Popen([sys.executable, '-c', 'pass'])
    dead.wait()
    assert bs.read_rss_kib(dead.pid) is None


def test_node_processes_are_found_by_their_executable(tmp_path):
    assert bs.node_name(['/venv/bin/python3', '/ws/install/i2d_sim_bridge/lib/i2d_sim_bridge/sim_bridge',
                         '--ros-args']) == 'sim_bridge'
    assert bs.node_name(['/ws/install/i2d_control/lib/i2d_control/pid_follower', '--ros-args']) == 'pid_follower'
    assert bs.node_name(['/venv/bin/python3', '-m', 'i2d_bringup.drive']) is None
    exe = tmp_path / 'install' / 'pkg' / 'lib' / 'pkg' / 'fake_node'
    exe.parent.mkdir(parents=True)
    exe.write_text('import time\ntime.sleep(60)\n')
    child = subprocess.Popen([sys.executable, str(exe)])
    try:
        deadline = time.monotonic() + 10
        while 'fake_node' not in bs.child_nodes(os.getpid()) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert bs.child_nodes(os.getpid()) == {'fake_node': child.pid}
        assert bs.runs_node(child.pid, 'fake_node') and not bs.runs_node(child.pid, 'sim_bridge')
    finally:
        child.kill()
        child.wait()
    assert not bs.runs_node(child.pid, 'fake_node')


def test_rss_growth_is_judged_from_the_first_sample_after_the_warmup():
    mib = 1024
    samples = [(0.0, 100 * mib), (5.0, 150 * mib), (20.0, 200 * mib), (60.0, 230 * mib), (90.0, 225 * mib)]
    row = bs.rss_row('dpa_policy', 7, samples, warmup_s=10.0, max_pct=10.0, max_mib=20.0)
    assert (row.start_kib, row.base_kib, row.base_t, row.end_kib, row.peak_kib) == (
        100 * mib, 200 * mib, 20.0, 225 * mib, 230 * mib)
    assert row.growth_kib == 25 * mib and row.growth_pct == pytest.approx(12.5)
    assert row.bound_kib == pytest.approx(40 * mib) and row.flat and not row.baseline_in_warmup
    leaky = bs.rss_row('dpa_policy', 7, samples + [(120.0, 241 * mib)], 10.0, 10.0, 20.0)
    assert leaky.growth_kib == 41 * mib and not leaky.flat
    # a soak shorter than its warm-up: the baseline is the first sample, and it says so
    short = bs.rss_row('x', 1, samples[:2], warmup_s=10.0, max_pct=0.0, max_mib=60.0)
    assert short.baseline_in_warmup and short.base_kib == 100 * mib and short.flat
    assert bs.rss_row('x', 1, [], 10.0, 10.0, 20.0) is None
    assert bs.growth_bound_kib(1000.0, 10.0, 1.0) == pytest.approx(1124.0)
    table = bs.rss_table([row, leaky])
    assert table.count('\n| dpa_policy | 7 |') == 2 and '| **no** |' in table and '+12.5 %' in table


def test_missed_ticks_count_what_the_wall_clock_ran_ahead_of_the_ticks():
    dt = bs.TICK_S
    # episode 1: steps 1..20 on time; episode 2: the timer overran twice (2 and 3 periods for one tick)
    on_time = [(1, 0, 0.013)] + [(1, s, 0.02 + s * dt) for s in range(1, 21)]
    times, t = [], 10.0
    for s in range(1, 11):
        t += {4: 2, 7: 3}.get(s, 1) * dt
        times.append((2, s, t + (0.004 if s % 2 else 0.0)))   # delivery jitter below half a tick
    timing = bs.tick_timing(on_time + [(2, 0, 10.0)] + times, dt)
    assert timing.episodes == 2 and timing.ticks == 19 + 9
    assert timing.missed == 3 and timing.max_gap_s == pytest.approx(3 * dt + 0.004, abs=1e-9)
    assert timing.missed_pct == pytest.approx(100 * 3 / 31)
    assert bs.tick_timing([]).missed == 0 and bs.tick_timing([]).missed_pct == 0.0


def test_plan_latency_and_percentiles():
    status = {100: 1.0, 200: 2.0, 300: 3.0}
    plan = {100: 1.02, 300: 3.08, 400: 4.0}   # 200: no plan seen; 400: no status seen
    lat = bs.latencies(status, plan)
    assert lat == pytest.approx([0.02, 0.08])
    p = bs.percentiles(lat)
    assert p['n'] == 2 and p['p50'] == pytest.approx(50.0) and p['max'] == pytest.approx(80.0)
    assert bs.percentiles([]) == {'n': 0, 'p50': None, 'p99': None, 'max': None}
    assert bs.percentiles([i / 1000 for i in range(1, 101)])['p99'] == pytest.approx(99.0)


def _bag(episode_steps, tpps=10):
    """A bag as the bridge, the follower and the planner record it: statuses, stamps per topic."""
    statuses, stamps, stamp = [], {t: [] for t in bs.TICK_TOPICS + ('sim/traffic', 'cmd', 'plan')}, 0
    for episode, steps in enumerate(episode_steps, start=1):
        for step in range(steps + 1):
            stamp += 50_000_000
            final = step == steps
            due = step % tpps == 0
            statuses.append(bs.Status(episode, step, stamp, due, final))
            for t in bs.TICK_TOPICS:
                stamps[t].append(stamp)
            if due:
                stamps['sim/traffic'].append(stamp)
            if not final:
                stamps['cmd'].append(stamp)
                if due:
                    stamps['plan'].append(stamp)
    counts = {'sim/status': len(statuses), **{t: len(v) for t, v in stamps.items()}}
    return statuses, stamps, counts


def test_a_complete_bag_passes_every_count_check():
    statuses, stamps, counts = _bag([25, 40])
    rows, checks = bs.check_bag(statuses, stamps, [25, 40], counts, dict(counts))
    assert all(c.ok for c in checks), checks
    by = {r.topic: r for r in rows}
    assert by['sim/status'].in_bag == by['sim/status'].expected == 26 + 41
    assert by['odom'].expected == 67 and by['sim/traffic'].expected == 3 + 5
    assert by['cmd'].unanswered == 0 and by['plan'].in_bag == 3 + 4   # no plan on a final plan_due tick (40)
    assert bs.bag_table(rows).count('| ok: ') == len(rows)


def test_the_bag_checks_find_what_is_missing_extra_or_unanswered():
    statuses, stamps, counts = _bag([25, 40])
    lost = dict(stamps, odom=stamps['odom'][:-1])
    _, checks = bs.check_bag(statuses, lost, [25, 40], counts, dict(counts))
    assert [c.name for c in checks if not c.ok] == ['bag: odom once per tick']
    dup = dict(stamps, plan=stamps['plan'] + stamps['plan'][:1])
    _, checks = bs.check_bag(statuses, dup, [25, 40], counts, dict(counts))
    assert [c.detail for c in checks if not c.ok] == ['7 non-final plan_due ticks, 0 unanswered, 1 duplicates']
    # a plan that never came is counted (realtime: the planner fell behind), not a broken bag
    late = dict(stamps, plan=stamps['plan'][1:], cmd=stamps['cmd'][:-2])
    rows, checks = bs.check_bag(statuses, late, [25, 40], counts, dict(counts))
    assert all(c.ok for c in checks)
    assert {r.topic: r.unanswered for r in rows if r.unanswered is not None} == {'cmd': 2, 'plan': 1}
    # drive reported another length of episode 2 than the bag holds
    _, checks = bs.check_bag(statuses, stamps, [25, 41], counts, dict(counts))
    assert [c.name for c in checks if not c.ok] == ['bag: one sim/status per tick of every episode, steps 0..N']
    # the first ticks of an episode not recorded
    _, checks = bs.check_bag(statuses[3:], stamps, [25, 40], counts, dict(counts))
    assert not checks[0].ok and 'not contiguous' in checks[0].detail
    _, checks = bs.check_bag(statuses, stamps, [25, 40], counts, dict(counts, odom=1))
    assert [c.ok for c in checks][-1] is False and 'odom' in checks[-1].detail


def test_budget_tick_and_options(capsys):
    from i2d_bringup.drive import DEFAULT_TICKS_PER_POLICY_STEP
    from i2d_sim_bridge.driving_env import EnvConfig

    assert bs.TICK_S == EnvConfig().dt
    assert bs.policy_step_budget(30, DEFAULT_TICKS_PER_POLICY_STEP) == 3600   # 30 min at 2 policy steps/s
    assert bs.policy_step_budget(0.001, 10) == 1
    args = bs.parse_args(['--minutes', '0.5', '--run-dir', '/nonexistent/soak', '--', '--world-model', 'x.pt'])
    assert args.minutes == 0.5 and args.drive_args == ['--world-model', 'x.pt'] and args.mode == 'realtime'
    for bad, says in ((['--minutes', '0'], '--minutes must be > 0'), (['--', '--record', 'b'], '--record is set by'),
                      (['--', '--respawn', '1'], '--respawn is set by')):
        with pytest.raises(SystemExit):
            bs.parse_args(['--run-dir', '/nonexistent/soak'] + bad)
        assert says in capsys.readouterr().err


# ---------------------------------------------------------------------------------------- through the graph

def _soak_cmd(tmp_path: Path, *extra: str) -> list[str]:
    return [sys.executable, '-m', 'i2d_bringup.bench_soak', '--scenario', 'test_traffic', '--warmup', '5',
            '--sample-period', '2', '--imagine-period', '3', '--progress-period', '10',
            '--run-dir', str(tmp_path / 'soak'), '--domain-id', str(free_domain_id()), *extra]


def _pids(line: str) -> dict[str, int]:
    return {n: int(p) for n, p in re.findall(r'(\w+) \(pid (\d+)\)', line)}


def test_a_short_soak_through_the_graph_writes_every_node_and_matching_counts(tmp_path):
    """0.5 min of realtime driving: exit 0, every judged check passed; the markdown has a row per
    process, the bag's counts are positive and match the ticks drive reported. (RSS bound widened:
    a 30 s soak measures the plumbing, not a leak; the start-up allocations are still settling.)"""
    md, js = tmp_path / 'soak.md', tmp_path / 'soak.json'
    t0 = time.monotonic()
    proc = subprocess.run(_soak_cmd(tmp_path, '--minutes', '0.5', '--max-growth-mib', '500',
                                    '--write', str(md), '--json', str(js)),
                          env=ros_environment(), capture_output=True, text=True, timeout=400)
    took = time.monotonic() - t0
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    assert 'Traceback' not in out, out
    res = json.loads(js.read_text())
    assert res['passed'] and all(c['ok'] for c in res['checks']), res['checks']
    assert [r['node'] for r in res['rss']] == list(NODES)
    assert all(r['samples'] >= 3 and r['start_kib'] > 0 and r['end_kib'] > 0 for r in res['rss']), res['rss']
    text = md.read_text()
    for r in res['rss']:
        assert f'| {r["node"]} | {r["pid"]} | ' in text, text
    assert text.lstrip().startswith('## Soak: 0.5 min realtime, test_traffic, PASS'), text[:200]
    assert res['machine']['cpu'] in text and res['command'] in text and res['date'] in text

    metrics = json.loads((tmp_path / 'soak' / 'drive' / 'metrics.json').read_text())
    episodes = metrics['episodes']
    assert episodes and metrics['partial'] is None
    assert metrics['policy_steps'] >= res['config']['budget_policy_steps'] == 60
    by = {t['topic']: t for t in res['bag']['topics']}
    ticks = sum(e['steps'] + 1 for e in episodes)
    assert by['sim/status']['in_bag'] == by['sim/status']['expected'] == ticks > 100
    for topic in ('odom', 'camera/image_raw', 'camera/camera_info'):
        assert by[topic]['in_bag'] == by[topic]['expected'] == ticks, by[topic]
    assert 0 < by['sim/traffic']['in_bag'] == by['sim/traffic']['expected']
    assert by['cmd']['in_bag'] > 0 and by['plan']['in_bag'] > 0
    assert res['bag']['file_counts'] == res['bag']['metadata_counts']
    assert res['bag']['bytes'] > 100_000
    for topic, n in res['bag']['file_counts'].items():
        assert f'| {topic} | {n} | ' in text
    tm = res['timing']
    assert tm['ticks'] > 100 and tm['plan_latency_ms']['n'] > 0 and tm['lockstep_timeouts'] == 0
    assert 0.5 < tm['realtime_factor'] <= 1.05
    assert res['imagine']['ok'] >= 1 and res['imagine']['failed'] == 0
    started = next(ln for ln in proc.stdout.splitlines() if 'soak started' in ln)
    pids = _pids(started)
    assert set(pids) == set(NODES)
    assert not [n for n, p in pids.items() if bs.runs_node(p, n)]
    print(f'short soak: {took:.0f} s in all, {len(episodes)} episodes, {ticks} ticks, '
          f'imagine {res["imagine"]["ok"]} answered')


def test_sigint_mid_soak_stops_drive_and_every_node(tmp_path):
    """SIGINT once the soak runs: one line naming the stop, exit 130, drive stopped by the same
    signal (its metrics: the episode cut short), no result written, no node process left."""
    md = tmp_path / 'soak.md'
    proc = subprocess.Popen(_soak_cmd(tmp_path, '--minutes', '5', '--write', str(md)), env=ros_environment(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines, deadline = [], time.monotonic() + 240
    try:
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if 'soak started' in line or not line:
                break
        assert 'soak started' in lines[-1], ''.join(lines)
        pids = _pids(lines[-1])
        assert set(pids) == set(NODES), lines[-1]
        time.sleep(3.0)   # a few seconds of driving
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=150)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    out = ''.join(lines) + rest
    took = time.monotonic() - t0
    assert proc.returncode == 130, out
    assert 'Traceback' not in out, out
    stops = [ln for ln in out.splitlines() if ln.startswith('bench_soak: stopped on')]
    assert len(stops) == 1 and stops[0].startswith('bench_soak: stopped on SIGINT'), out
    assert 'drive stopped (exit 130), no node left; no result written' in stops[0], stops[0]
    assert not md.exists()
    assert not [n for n, p in pids.items() if bs.runs_node(p, n)], pids
    drive_out = (tmp_path / 'soak' / 'drive.out').read_text()
    assert 'drive: stopped on SIGINT' in drive_out, drive_out
    metrics = json.loads((tmp_path / 'soak' / 'drive' / 'metrics.json').read_text())
    assert metrics['partial'] is None or metrics['partial']['end_reason'] == 'stopped'
    print(f'SIGINT: bench_soak exited {took:.1f} s after the signal')
