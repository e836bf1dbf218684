"""Make a complete rosbag2 of an unfinished one: what a killed recorder left in ``<output>.partial/``.

A :class:`~.bag_writer.BagWriter` that was never closed (SIGKILL, a crash) leaves
``<output>.partial/<name>/<name>.mcap`` with no ``metadata.yaml`` and no summary or footer, so
neither rosbags nor mcap's seeking reader opens it. What is in it is still valid MCAP up to the
point the process stopped: the header, then every chunk finished so far (with its schemas,
channels and messages) and its message indexes; how much of the recording that is, is bounded by
the recorder's ``flush_interval`` (:class:`~.bag_writer.ThreadedBagWriter`).

:func:`recover_bag` reads that file front to back with ``mcap.stream_reader.StreamReader``
(chunk CRCs checked), keeps every message of every complete chunk (and any message written
outside a chunk), stops at the first record the file ends inside or that fails its CRC, and writes
what it kept through :class:`~.bag_writer.BagWriter` -- the recorder's own path, so the result is
what the recorder writes at close: ``metadata.yaml`` and an ``.mcap`` with summary, indexes and
CRCs, each topic with the definition, type hash and offered QoS the channel carried. The input is
only read.

    report = recover_bag('runs/bags/drive-1.partial')   # -> runs/bags/drive-1.recovered
    print(format_report(report))
"""
from __future__ import annotations

import dataclasses
import os
import shutil
import struct
from pathlib import Path

from .bag_writer import PARTIAL_SUFFIX, BagWriter, partial_path

#: Suffix of the default output: ``<output>.partial`` -> ``<output>.recovered``.
RECOVERED_SUFFIX = '.recovered'
MCAP_MAGIC = b'\x89MCAP0\r\n'

__all__ = ['MCAP_MAGIC', 'NotMcapError', 'RECOVERED_SUFFIX', 'RecoveryReport', 'TopicRecovered',
           'default_output', 'find_mcap', 'format_report', 'recover_bag']


class NotMcapError(ValueError):
    """The input is not an MCAP file (or holds none)."""


@dataclasses.dataclass(frozen=True)
class TopicRecovered:
    name: str
    msgtype: str
    count: int
    start_ns: int
    """Log time of its first recovered message (0 without messages)."""
    end_ns: int
    """Log time of its last recovered message (0 without messages)."""


@dataclasses.dataclass(frozen=True)
class RecoveryReport:
    source: Path
    """The ``.mcap`` file read."""
    output: Path
    """The bag written."""
    topics: tuple[TopicRecovered, ...]
    chunks: int
    """Complete chunks whose messages were kept."""
    bytes_read: int
    """Bytes of the input up to the end of the last record kept."""
    bytes_total: int
    stop: str
    """Why reading stopped: 'footer' (a finished file), 'end of file' (after a complete record),
    or the record the file ends inside or that is damaged."""

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics)

    @property
    def start_ns(self) -> int:
        return min((t.start_ns for t in self.topics if t.count), default=0)

    @property
    def end_ns(self) -> int:
        return max((t.end_ns for t in self.topics if t.count), default=0)


def find_mcap(path: str | Path) -> Path:
    """The ``.mcap`` file of ``path``: the file itself, or the only ``.mcap`` in a directory
    (``<output>.partial/``, ``<output>.partial/<name>/`` or a bag directory).

    Raises ``FileNotFoundError`` and :class:`NotMcapError` (a directory without one, or with an
    sqlite3 storage only)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f'{path} does not exist')
    if path.is_file():
        return path
    found = sorted(path.glob('*.mcap')) or sorted(path.glob('*/*.mcap'))
    if len(found) == 1:
        return found[0]
    if found:
        raise NotMcapError(f'{path} holds several .mcap files ({", ".join(f.name for f in found)}): '
                           'give one of them')
    if sorted(path.glob('*.db3')) or sorted(path.glob('*/*.db3')):
        raise NotMcapError(f'{path} holds an sqlite3 storage (.db3): only mcap bags are recovered '
                           '(rosbags commits an sqlite3 bag at close only)')
    raise NotMcapError(f'no .mcap file in {path}')


def default_output(path: str | Path) -> Path:
    """Where :func:`recover_bag` writes by default: ``<output>.recovered`` beside
    ``<output>.partial`` (also for ``.partial/<name>/`` or its ``.mcap``), ``<stem>.recovered``
    beside any other ``.mcap``."""
    path = Path(path).absolute()
    for p in (path, *path.parents[:2]):
        if p.name.endswith(PARTIAL_SUFFIX) and len(p.name) > len(PARTIAL_SUFFIX):
            return p.with_name(p.name[:-len(PARTIAL_SUFFIX)] + RECOVERED_SUFFIX)
    base = path.with_suffix('') if path.is_file() else path
    return base.with_name(base.name + RECOVERED_SUFFIX)


def _check_magic(path: Path) -> int:
    size = path.stat().st_size
    with path.open('rb') as f:
        head = f.read(len(MCAP_MAGIC))
    if size == 0:
        raise NotMcapError(f'{path} is empty (0 bytes): not an MCAP file')
    if head != MCAP_MAGIC:
        raise NotMcapError(f'{path} is not an MCAP file (it starts with {head!r}, not the MCAP '
                           'magic)')
    return size


def recover_bag(path: str | Path, output: str | Path | None = None) -> RecoveryReport:
    """Write a complete bag at ``output`` (default :func:`default_output`) of every message in the
    complete chunks of the mcap file of ``path`` (:func:`find_mcap`); returns what it holds.

    Raises :class:`NotMcapError` for a file that is not MCAP, :class:`~.bag_writer.BagExistsError`
    if the output exists; the input is never written to."""
    from mcap.records import Channel, Chunk, Footer, Message, Schema
    from mcap.stream_reader import StreamReader, breakup_chunk
    from rosbags.rosbag2.metadata import parse_qos

    source = find_mcap(path)
    total = _check_magic(source)
    output = Path(output) if output is not None else default_output(path)

    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    stats: dict[int, list[int]] = {}   # channel id -> [count, first, last]
    chunks = 0
    kept_to = len(MCAP_MAGIC)
    stop = 'end of file'
    writer = BagWriter(output, 'mcap')
    topic_of: dict[int, str] = {}

    def take(records) -> None:
        for rec in records:
            if isinstance(rec, Schema):
                schemas.setdefault(rec.id, rec)
            elif isinstance(rec, Channel):
                channels.setdefault(rec.id, rec)
            elif isinstance(rec, Message):
                topic = topic_of.get(rec.channel_id)
                if topic is None:
                    topic = topic_of[rec.channel_id] = _add_topic(
                        writer, channels.get(rec.channel_id), schemas, parse_qos)
                writer.write(topic, rec.log_time, rec.data)
                s = stats.setdefault(rec.channel_id, [0, rec.log_time, rec.log_time])
                s[0] += 1
                s[1], s[2] = min(s[1], rec.log_time), max(s[2], rec.log_time)

    with source.open('rb') as f:
        f.seek(len(MCAP_MAGIC))   # checked above; the reader starts at the first record
        reader = StreamReader(f, skip_magic=True, emit_chunks=True, validate_crcs=True)
        writer.open()
        try:
            records = iter(reader.records)
            while True:
                # mcap's stream reader takes a record cut short for a shorter one: look at the
                # record's declared length first, and stop at a record the file ends inside.
                pos = f.tell()
                if pos == total:
                    break
                prefix = os.pread(f.fileno(), 9, pos)
                length = struct.unpack('<Q', prefix[1:])[0] if len(prefix) == 9 else None
                if length is None or pos + 9 + length > total:
                    stop = f'end of file inside the record at byte {pos} ({total - pos} bytes lost)'
                    break
                try:
                    rec = next(records)
                    inner = breakup_chunk(rec, validate_crc=True) if isinstance(rec, Chunk) else None
                except StopIteration:
                    break
                except Exception as exc:  # a damaged record (CRC, compression, fields)
                    stop = _stop_reason(exc, kept_to, total)
                    break
                if isinstance(rec, Footer):
                    stop = 'footer'
                    kept_to = f.tell()
                    break
                if inner is not None:
                    take(inner)
                    chunks += 1
                else:
                    take((rec,))
                kept_to = f.tell()
        except BaseException:
            writer.abort()
            shutil.rmtree(partial_path(writer.path), ignore_errors=True)   # ours, half-written
            raise
        # Channels of complete chunks without messages there: recorded topics all the same.
        for cid in sorted(channels):
            if cid not in topic_of:
                topic_of[cid] = _add_topic(writer, channels[cid], schemas, parse_qos)
        writer.set_custom_data('i2d.recovered_from', str(source.absolute()))
        writer.set_custom_data('i2d.recovered', f'{chunks} complete chunks, {kept_to} of {total} '
                                                f'bytes; stopped at {stop}')
        final = writer.close()
    topics = tuple(
        TopicRecovered(topic_of[cid], writer.topics[topic_of[cid]], *stats.get(cid, (0, 0, 0)))
        for cid in sorted(topic_of))
    return RecoveryReport(source, final, topics, chunks, kept_to, total, stop)


def _add_topic(writer: BagWriter, channel, schemas: dict, parse_qos) -> str:
    if channel is None:
        raise ValueError('a message of a channel the file never defined: not a bag this '
                         'project writes')
    schema = schemas.get(channel.schema_id)
    if schema is None:
        raise ValueError(f'channel {channel.topic} has no schema in the file')
    try:
        qos = parse_qos(channel.metadata.get('offered_qos_profiles') or [])
    except Exception:  # damaged QoS text: the topic is worth more than its QoS
        qos = []
    writer.add_topic(channel.topic, schema.name, msgdef=schema.data.decode('utf-8'),
                     type_hash=channel.metadata.get('topic_type_hash') or None, offered_qos=qos)
    return channel.topic


def _stop_reason(exc: Exception, kept_to: int, total: int) -> str:
    return f'the record at byte {kept_to} of {total}: {type(exc).__name__}: {exc}'


def format_report(r: RecoveryReport) -> str:
    """What ``topic bag recover`` prints: the bag written, per topic its count, the time span."""
    span = (r.end_ns - r.start_ns) / 1e9 if r.message_count else 0.0
    lines = [f'recovered {r.message_count} messages from {r.chunks} complete chunks of {r.source} '
             f'({r.bytes_read} of {r.bytes_total} bytes; stopped at {r.stop})',
             f'bag: {r.output}']
    if r.message_count:
        lines.append(f'time span: {r.start_ns / 1e9:.9f} .. {r.end_ns / 1e9:.9f} ({span:.3f} s)')
    width = max((len(t.name) for t in r.topics), default=0)
    for t in r.topics:
        lines.append(f'  {t.name:<{width}}  {t.count:>7}  {t.msgtype}'
                     + (f'  ({(t.end_ns - t.start_ns) / 1e9:.3f} s)' if t.count else ''))
    return '\n'.join(lines)
