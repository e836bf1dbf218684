"""Benchmark: what the live view (``foxglove_view``) costs the lockstep graph.

One run measures, in alternating rounds under the same load, the lockstep throughput (ticks/s on
``sim/status``) of the graph ``drive --planner rule`` starts (sim_bridge, rule_planner,
pid_follower, as separate processes):

- ``no view``: the graph alone;
- ``view, no client``: with ``foxglove_view`` running and nobody connected (what ``drive --view``
  costs while the Foxglove app is closed: it then reads no topic);
- ``view + client``: with a Foxglove WebSocket client subscribed to every channel (the app open on
  the default layout): the view then reads the camera (so the bridge renders and sends every frame,
  which the rule-planner graph otherwise skips) and sends pictures at its default rates.

    python -m i2d_bringup.bench_view [--scenario day_straight] [--seconds 10] [--rounds 2] [--write FILE]
"""
from __future__ import annotations

import argparse
import asyncio
import datetime as _dt
import json
import os
import socket
import statistics
import tempfile
import threading
import time
from pathlib import Path

from i2d_common.device import cpu_model
from i2d_common.dds import apply_to_process, free_domain_id, ros_environment
from i2d_common.graceful_stop import entry_point

CONFIGS = ('no view', 'view, no client', 'view + client')
SUBPROTOCOLS = ['foxglove.sdk.v1', 'foxglove.websocket.v1']


def free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return int(s.getsockname()[1])


class Watcher(threading.Thread):
    """A Foxglove client in a thread of its own: connects, subscribes to every channel, counts the
    messages and bytes received per topic until ``stop`` is set."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.port = port
        self.counts: dict[str, int] = {}
        self.bytes = 0
        self.error: BaseException | None = None
        self.stop = threading.Event()
        self.subscribed = threading.Event()

    def run(self) -> None:
        try:
            asyncio.run(self._watch())
        except BaseException as exc:   # reported by the benchmark
            self.error = exc

    async def _watch(self) -> None:
        from websockets.asyncio.client import connect

        deadline = time.monotonic() + 60.0
        while True:   # the view's server starts with its process
            try:
                ws = await connect(f'ws://127.0.0.1:{self.port}', subprotocols=SUBPROTOCOLS, max_size=None,
                                     close_timeout=1.0)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.2)
        async with ws:
            topics: dict[int, str] = {}
            while not topics:
                msg = json.loads(await ws.recv())
                if msg.get('op') == 'advertise':
                    topics = {i + 1: ch['topic'] for i, ch in enumerate(msg['channels'])}
                    await ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [
                        {'id': sid, 'channelId': ch['id']} for sid, ch in zip(topics, msg['channels'])]}))
            self.subscribed.set()
            while not self.stop.is_set():
                try:
                    frame = await asyncio.wait_for(ws.recv(), 0.2)
                except asyncio.TimeoutError:
                    continue
                if isinstance(frame, bytes) and frame[:1] == b'\x01':
                    topic = topics.get(int.from_bytes(frame[1:5], 'little'), '?')
                    self.counts[topic] = self.counts.get(topic, 0) + 1
                    self.bytes += len(frame)


def group_cpu_seconds(pgid: int) -> float:
    """User + system CPU seconds of the processes in process group ``pgid`` (a node started by
    :class:`~i2d_bringup.processes.Stack` leads its own session), read from /proc."""
    tick = os.sysconf('SC_CLK_TCK')
    total = 0
    for d in os.listdir('/proc'):
        if not d.isdigit():
            continue
        try:
            fields = open(f'/proc/{d}/stat').read().rsplit(')', 1)[1].split()
        except OSError:   # gone meanwhile
            continue
        if int(fields[2]) == pgid:       # field 5 of stat: pgrp
            total += int(fields[11]) + int(fields[12])   # utime, stime
    return total / tick


def graph_throughput(scenario: str, seconds: float, config: str, seed: int = 0) -> dict:
    """Ticks/s of the lockstep rule-planner graph in one of :data:`CONFIGS`."""
    import rclpy
    from i2d_interfaces.msg import StepStatus

    from .drive_client import DriveClient
    from .processes import NodeSpec, Stack

    domain = free_domain_id()
    apply_to_process(domain)
    specs = [NodeSpec('i2d_sim_bridge', 'sim_bridge', parameters={'scenario': scenario, 'auto_reset': True}),
             NodeSpec('i2d_policy', 'rule_planner'), NodeSpec('i2d_control', 'pid_follower')]
    port = free_port()
    if config != 'no view':
        specs.append(NodeSpec('i2d_bringup', 'foxglove_view', parameters={'port': port, 'imagine_period': 0.0}))
    stack = Stack(specs, ros_environment(domain), Path(tempfile.mkdtemp(prefix='i2d-bench-view-')))
    stack.start()
    rclpy.init()
    client = DriveClient(stack)
    statuses = []
    client.create_subscription(StepStatus, 'sim/status', lambda m: statuses.append(m.lockstep_timeouts), 100)
    pairs = [('cmd', 'sim_bridge'), ('plan', 'sim_bridge'), ('plan', 'pid_follower'), ('odom', 'pid_follower'),
             ('sim/status', 'pid_follower'), ('sim/status', 'rule_planner'), ('sim/traffic', 'rule_planner')]
    watcher = None
    try:
        client.wait_connected(pairs, 60.0)
        if config == 'view + client':
            watcher = Watcher(port)
            watcher.start()
            if not watcher.subscribed.wait(60.0):
                raise RuntimeError(f'the Foxglove client did not subscribe: {watcher.error!r}')
            client.wait_connected([('camera/image_raw', 'foxglove_view')], 30.0)
        client.reset(scenario, seed)
        deadline = time.monotonic() + 60.0
        while len(statuses) < 20 or (watcher is not None and not {'/sim/status', '/scene', '/camera/plan'}
                                     <= set(watcher.counts)):   # warm up: the client gets every kind
            client._spin(0.01)
            if time.monotonic() > deadline:
                raise RuntimeError(f'no warm-up within 60 s: {len(statuses)} ticks, client got '
                                   f'{sorted(watcher.counts) if watcher else None}')
        n0 = len(statuses)
        got0 = dict(watcher.counts) if watcher else {}
        pids = stack.pids()
        cpu0 = {name: group_cpu_seconds(pid) for name, pid in pids.items()}
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            client._spin(0.01)
            stack.check()
        elapsed = time.perf_counter() - t0
        cpu = {name: group_cpu_seconds(pid) - cpu0[name] for name, pid in pids.items()}
        ticks = len(statuses) - n0
        graph_cpu = sum(v for k, v in cpu.items() if k != 'foxglove_view')
        out = {'config': config, 'ticks_per_s': ticks / elapsed, 'ticks': ticks,
               'lockstep_timeouts': max(statuses[n0:], default=0),
               'graph_cpu_ms_per_tick': 1000 * graph_cpu / max(ticks, 1),
               'bridge_cpu_ms_per_tick': 1000 * cpu['sim_bridge'] / max(ticks, 1),
               'view_cpu_ms_per_tick': 1000 * cpu.get('foxglove_view', 0.0) / max(ticks, 1),
               'view_cpu_share': cpu.get('foxglove_view', 0.0) / elapsed}
        if watcher is not None:
            out['client_msgs_per_s'] = {t: round((c - got0.get(t, 0)) / elapsed, 1)
                                        for t, c in sorted(watcher.counts.items())}
            if watcher.error is not None:
                raise RuntimeError(f'the Foxglove client failed: {watcher.error!r}')
        return out
    finally:
        if watcher is not None:
            watcher.stop.set()
            watcher.join(5)
        client.destroy_node()
        rclpy.try_shutdown()
        stack.stop()


@entry_point('bench_view')
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--scenario', default='day_straight')
    p.add_argument('--seconds', type=float, default=10.0, help='measuring time per configuration and round')
    p.add_argument('--rounds', type=int, default=2, help='rounds, each measuring every configuration in turn')
    p.add_argument('--write', type=Path, default=None,
                   help='append the result as a row of the results table that ends this file '
                        '(docs/benchmarks/foxglove_view.md)')
    args = p.parse_args(argv)
    rates: dict[str, list[float]] = {c: [] for c in CONFIGS}
    cpu: dict[str, dict[str, list[float]]] = {c: {} for c in CONFIGS}
    last_client = {}
    for r in range(args.rounds):
        parts = []
        for config in CONFIGS:
            res = graph_throughput(args.scenario, args.seconds, config, seed=r)
            rates[config].append(res['ticks_per_s'])
            for k in ('graph_cpu_ms_per_tick', 'bridge_cpu_ms_per_tick', 'view_cpu_ms_per_tick', 'view_cpu_share'):
                cpu[config].setdefault(k, []).append(res[k])
            last_client = res.get('client_msgs_per_s', last_client)
            parts.append(f'{config} {res["ticks_per_s"]:6.1f} ticks/s (timeouts {res["lockstep_timeouts"]}; CPU ms/tick: '
                         f'graph {res["graph_cpu_ms_per_tick"]:.2f}, view {res["view_cpu_ms_per_tick"]:.2f})')
        print(f'round {r + 1}: ' + '; '.join(parts) + f', load {open("/proc/loadavg").read().split()[0]}',
              flush=True)
    med = {c: statistics.median(v) for c, v in rates.items()}
    mcpu = {c: {k: statistics.median(v) for k, v in d.items()} for c, d in cpu.items()}
    base = med['no view']
    for c in CONFIGS:
        m = mcpu[c]
        print(f'median {c:16s}: {med[c]:6.1f} ticks/s ({med[c] / base:5.2f} of no view, '
              f'{med[c] * 0.05:4.2f}x real time); CPU per tick: graph {m["graph_cpu_ms_per_tick"]:.2f} ms '
              f'(bridge {m["bridge_cpu_ms_per_tick"]:.2f}), view {m["view_cpu_ms_per_tick"]:.2f} ms '
              f'({100 * m["view_cpu_share"]:.0f} % of a core)')
    print('client received (msgs/s, last round): ' + ', '.join(f'{t} {v}' for t, v in last_client.items()))
    if args.write:
        row = (f'| {_dt.date.today()} | {cpu_model()}, {os.cpu_count()} cores, load '
               f'{open("/proc/loadavg").read().split()[0]} | {args.scenario} | '
               + ' | '.join(f'{med[c]:.1f} ({", ".join(f"{x:.1f}" for x in rates[c])})' for c in CONFIGS)
               + f' | {med["view, no client"] / base:.2f} / {med["view + client"] / base:.2f} | '
               + ' / '.join(f'{mcpu[c]["graph_cpu_ms_per_tick"]:.2f}' for c in CONFIGS) + ' | '
               + ' / '.join(f'{mcpu[c]["view_cpu_ms_per_tick"]:.2f}' for c in CONFIGS[1:]) + ' | '
               f'`python -m i2d_bringup.bench_view --seconds {args.seconds:g} --rounds {args.rounds}` |\n')
        with open(args.write, 'a') as f:
            f.write(row)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
