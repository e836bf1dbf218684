"""Benchmark: what the recorder's ``flush_interval`` costs, against chunks that end by size only.

Replays a recorded bag's messages (their bytes, topics, definitions and receive times) through
:class:`~i2d_sim_bridge.bag_writer.BagWriter` as fast as it writes, once per interval, flushing
by the rule the recorder's writer thread applies (``ThreadedBagWriter``: once the oldest message
written since the last flush is ``interval`` old), on the recorded receive times instead of the
clock, so every run writes the same chunks. Per interval: the file's bytes, its chunks, the
longest time a chunk spans (what a SIGKILL can lose at most: the chunk being filled), and the
writer's cost per CPU second of this process (best of ``--repeats``; process CPU time, so that
other work on the machine counts less than in wall time): MB/s of message data, messages/s, and
how many seconds of this recording one CPU second writes.

    python -m i2d_bringup.bench_bag_flush BAG [--intervals 0 1 0.25] [--repeats 10] [--write FILE]

``BAG``: a bag directory (metadata.yaml and its .mcap / .db3), e.g. one ``drive --record`` wrote.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from i2d_common.device import cpu_model
from i2d_common.graceful_stop import entry_point


@dataclass(frozen=True)
class Recording:
    topics: list[tuple[str, str, str, str]]
    """(topic, type, definition, type hash)."""
    messages: list[tuple[str, int, bytes]]
    """(topic, receive time ns, CDR bytes) in log-time order."""

    @property
    def data_bytes(self) -> int:
        return sum(len(m[2]) for m in self.messages)

    @property
    def seconds(self) -> float:
        return (self.messages[-1][1] - self.messages[0][1]) / 1e9 if self.messages else 0.0


@dataclass(frozen=True)
class Result:
    interval: float
    file_bytes: int
    chunks: int
    longest_chunk_s: float
    write_s: float
    """Best process CPU time of writing the whole recording (open to close)."""

    def row(self, rec: Recording) -> dict:
        return {'interval': self.interval, 'file_bytes': self.file_bytes, 'chunks': self.chunks,
                'longest_chunk_s': self.longest_chunk_s, 'write_s': self.write_s,
                'mb_per_s': rec.data_bytes / 1e6 / self.write_s,
                'msgs_per_s': len(rec.messages) / self.write_s,
                'recorded_s_per_s': rec.seconds / self.write_s}


def load(bag: Path) -> Recording:
    from rosbags.rosbag2 import Reader

    with Reader(bag) as reader:
        topics = [(c.topic, c.msgtype, c.msgdef.data, c.digest) for c in reader.connections]
        messages = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
    return Recording(topics, messages)


def write_once(rec: Recording, out: Path, interval: float) -> float:
    """Write ``rec`` to ``out`` with the flush rule -> CPU seconds from open to close."""
    from i2d_sim_bridge.bag_writer import BagWriter

    limit = int(interval * 1e9)
    t0 = time.process_time()
    bag = BagWriter(out, 'mcap').open()
    for topic, msgtype, msgdef, digest in rec.topics:
        bag.add_topic(topic, msgtype, msgdef=msgdef, type_hash=digest or None)
    unflushed_since = None
    for topic, t_ns, data in rec.messages:
        bag.write(topic, t_ns, data)
        if unflushed_since is None:
            unflushed_since = t_ns
        elif limit and t_ns - unflushed_since >= limit:
            bag.flush()
            unflushed_since = None
    bag.close()
    return time.process_time() - t0


def chunks_of(mcap: Path) -> tuple[int, float]:
    """(chunk count, longest chunk's span in s) from the file's summary."""
    from mcap.reader import make_reader

    with mcap.open('rb') as f:
        summary = make_reader(f).get_summary()
    spans = [(c.message_end_time - c.message_start_time) / 1e9 for c in summary.chunk_indexes]
    return len(spans), max(spans, default=0.0)


def measure(rec: Recording, intervals: list[float], repeats: int, tmp: Path) -> list[Result]:
    """Each interval ``repeats`` times, round robin (so a change of the machine's load spreads
    over all of them); the best time of each."""
    best = {i: float('inf') for i in intervals}
    files: dict[float, tuple[int, int, float]] = {}
    for k in range(repeats):
        for interval in intervals:
            out = tmp / f'bag_{interval:g}_{k}'
            best[interval] = min(best[interval], write_once(rec, out, interval))
            mcap = out / f'{out.name}.mcap'
            files[interval] = (mcap.stat().st_size, *chunks_of(mcap))
            shutil.rmtree(out)
    return [Result(i, *files[i], best[i]) for i in intervals]


def table(rec: Recording, results: list[Result]) -> str:
    base = next((r for r in results if r.interval == 0), results[0])
    lines = ['| flush_interval | file bytes | vs size-only | chunks | longest chunk (s) | '
             'MB/s per CPU s | messages per CPU s | recorded s per CPU s |',
             '|---|---|---|---|---|---|---|---|']
    for r in results:
        row = r.row(rec)
        lines.append(f'| {"size only (0)" if r.interval == 0 else f"{r.interval:g} s"} | '
                     f'{r.file_bytes} | {100 * (r.file_bytes / base.file_bytes - 1):+.1f} % | '
                     f'{r.chunks} | {r.longest_chunk_s:.2f} | {row["mb_per_s"]:.1f} | '
                     f'{row["msgs_per_s"]:.0f} | {row["recorded_s_per_s"]:.0f} |')
    return '\n'.join(lines)


@entry_point('bench_bag_flush')
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('bag', type=Path)
    p.add_argument('--intervals', type=float, nargs='+', default=[0.0, 1.0, 0.25])
    p.add_argument('--repeats', type=int, default=10)
    p.add_argument('--write', type=Path, default=None, help='append the result (markdown) to FILE')
    args = p.parse_args(argv)
    rec = load(args.bag)
    if not rec.messages:
        print(f'bench_bag_flush: no messages in {args.bag}', file=sys.stderr)
        return 1
    with tempfile.TemporaryDirectory(prefix='bench_bag_flush_') as tmp:
        results = measure(rec, args.intervals, args.repeats, Path(tmp))
    head = (f'{_dt.date.today()}, {cpu_model()} ({os.cpu_count()} cores, load '
            f'{os.getloadavg()[0]:.1f}): `python -m i2d_bringup.bench_bag_flush {args.bag.name} '
            f'--repeats {args.repeats}`; {len(rec.messages)} messages, '
            f'{rec.data_bytes / 1e6:.1f} MB of message data, {rec.seconds:.1f} s recorded '
            f'({rec.data_bytes / 1e3 / max(rec.seconds, 1e-9):.0f} kB/s)')
    text = head + '\n\n' + table(rec, results) + '\n'
    print(text)
    if args.write is not None:
        with args.write.open('a') as f:
            f.write('\n' + text)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
