"""``topic bag info`` / ``topic bag echo``: what a recorded rosbag2 holds (ros2bag is not on PyPI).

    topic bag info BAG                       files, size, storage, duration, start/end, and per
                                             topic its type and message count (as ros2 bag info)
    topic bag echo BAG TOPIC [-n N]          the topic's messages decoded, as ``topic echo``
                                             prints them, each after a ``# <log time>`` line;
                                             images summarised (size, encoding, pixel statistics)

    topic bag recover PARTIAL [OUT]          a complete bag (default ``<output>.recovered``) of
                                             what a killed recorder left in ``<output>.partial``:
                                             every message of its complete mcap chunks; prints
                                             the count per topic and the time span

``BAG`` is a bag directory (``metadata.yaml`` and its ``.mcap`` / ``.db3`` file), or one ``.mcap``
or ``.db3`` file. Read with ``rosbags`` and the message definitions stored in the bag (no ROS
installation or typestore needed); an mcap bag's chunk compression is read with ``mcap``. No DDS.
ROS-free apart from the text formatting shared with ``topic echo``.
"""
from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Any, Iterator

#: Files of a bag's storage, by suffix.
STORAGE_OF_SUFFIX = {'.mcap': 'mcap', '.db3': 'sqlite3'}
#: Message types whose ``data`` is summarised rather than printed.
IMAGE_TYPES = ('sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage')


@dataclasses.dataclass(frozen=True)
class TopicSummary:
    name: str
    msgtype: str
    count: int
    serialization_format: str


@dataclasses.dataclass(frozen=True)
class BagSummary:
    path: Path
    files: tuple[tuple[str, int], ...]
    """(file name, bytes) of the storage files."""
    size: int
    """Bytes of the storage files and metadata.yaml together."""
    storage: str
    ros_distro: str
    message_count: int
    start_ns: int
    """Log time of the first message (0 without messages)."""
    end_ns: int
    """Log time of the last message (0 without messages)."""
    topics: tuple[TopicSummary, ...]
    chunks: tuple[int, tuple[str, ...]] | None = None
    """mcap only: (chunk count, their compressions; '' = none), from the file's summary."""

    @property
    def duration_ns(self) -> int:
        return self.end_ns - self.start_ns if self.message_count else 0


def _storage_files(path: Path) -> list[Path]:
    if path.is_dir():
        return sorted(p for p in path.iterdir() if p.suffix in STORAGE_OF_SUFFIX)
    return [path]


def read_summary(path: str | Path) -> BagSummary:
    """What ``topic bag info`` prints, read from the bag's metadata and index (no messages)."""
    from rosbags.rosbag2 import Reader

    path = Path(path)
    with Reader(path) as reader:
        topics = tuple(TopicSummary(c.topic, c.msgtype, c.msgcount,
                                    getattr(c.ext, 'serialization_format', 'cdr'))
                       for c in reader.connections)
        count = reader.message_count
        start = reader.start_time if count else 0
        end = reader.end_time - 1 if count else 0  # rosbags' end is one past the last message
        distro = reader.ros_distro or ''
    files = _storage_files(path)
    sizes = tuple((f.name, f.stat().st_size) for f in files)
    size = sum(s for _, s in sizes)
    if path.is_dir() and (path / 'metadata.yaml').is_file():
        size += (path / 'metadata.yaml').stat().st_size
    storage = STORAGE_OF_SUFFIX.get(files[0].suffix, '?') if files else '?'
    chunks = _mcap_chunks(files) if storage == 'mcap' else None
    return BagSummary(path, sizes, size, storage, distro, count, start, end, topics, chunks)


def _mcap_chunks(files: list[Path]) -> tuple[int, tuple[str, ...]] | None:
    from mcap.reader import make_reader

    n, kinds = 0, set()
    for file in files:
        with file.open('rb') as f:
            summary = make_reader(f).get_summary()
        if summary is None:  # no summary (an unfinished file): nothing to say cheaply
            return None
        n += len(summary.chunk_indexes)
        kinds.update(c.compression for c in summary.chunk_indexes)
    return n, tuple(sorted(kinds))


def _size_text(n: int) -> str:
    for unit in ('B', 'KiB', 'MiB', 'GiB'):
        if n < 1024 or unit == 'GiB':
            return f'{n} B' if unit == 'B' else f'{n:.1f} {unit}'
        n /= 1024
    raise AssertionError


def _time_text(t_ns: int) -> str:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return f'{time.strftime("%b %d %Y %H:%M:%S", time.localtime(sec))}.{nsec:09d} ({sec}.{nsec:09d})'


def format_summary(s: BagSummary) -> str:
    """``ros2 bag info``-like text."""
    label = '{:<19}'.format
    lines = [label('Files:') + ', '.join(name for name, _ in s.files),
             label('Bag size:') + _size_text(s.size),
             label('Storage id:') + s.storage]
    if s.chunks is not None:
        n, kinds = s.chunks
        lines.append(label('Chunks:') + f'{n} ({", ".join(k or "uncompressed" for k in kinds)})'
                     if n else label('Chunks:') + '0')
    sec, nsec = divmod(s.duration_ns, 1_000_000_000)
    lines += [label('ROS Distro:') + s.ros_distro,
              label('Duration:') + f'{sec}.{nsec:09d}s']
    if s.message_count:
        lines += [label('Start:') + _time_text(s.start_ns), label('End:') + _time_text(s.end_ns)]
    lines.append(label('Messages:') + str(s.message_count))
    width = max((len(t.name) for t in s.topics), default=0)
    type_width = max((len(t.msgtype) for t in s.topics), default=0)
    for i, t in enumerate(s.topics):
        lines.append(label('Topic information:' if i == 0 else '')
                     + f'Topic: {t.name:<{width}} | Type: {t.msgtype:<{type_width}} | '
                       f'Count: {t.count} | Serialization Format: {t.serialization_format}')
    if not s.topics:
        lines.append(label('Topic information:'))
    return '\n'.join(lines)


# -- messages ------------------------------------------------------------------------------------
def _topic_key(name: str) -> str:
    return '/' + name.strip('/')


def read_messages(path: str | Path, topic: str, count: int = 0) -> Iterator[tuple[int, str, Any]]:
    """(log time ns, type, message) of ``topic`` in log-time order; the first ``count`` (0 = all).

    Raises ``KeyError`` (naming the bag's topics) if the bag has no such topic."""
    from rosbags.highlevel import AnyReader

    with AnyReader([Path(path)]) as reader:
        connections = [c for c in reader.connections if _topic_key(c.topic) == _topic_key(topic)]
        if not connections:
            names = ', '.join(sorted({c.topic for c in reader.connections})) or 'none'
            raise KeyError(f'no topic {_topic_key(topic)} in {path} (its topics: {names})')
        n = 0
        for connection, t_ns, raw in reader.messages(connections=connections):
            if count and n >= count:
                return
            n += 1
            yield t_ns, connection.msgtype, reader.deserialize(raw, connection.msgtype)


def summarise_image(msgtype: str, plain: dict, data: Any) -> dict:
    """``plain`` (an image message through ``to_plain``) with ``data`` (its pixel bytes) as one
    line: size, layout and byte statistics instead of the bytes."""
    import numpy as np

    raw = np.frombuffer(bytes(data), dtype=np.uint8) if data is not None else np.zeros(0, np.uint8)
    out = dict(plain)
    if msgtype == 'sensor_msgs/msg/Image':
        text = (f'<{raw.size} bytes: {plain.get("width")} x {plain.get("height")} '
                f'{plain.get("encoding")}, step {plain.get("step")}')
        if raw.size:
            text += f'; bytes min {int(raw.min())} max {int(raw.max())} mean {raw.mean():.1f}'
        out['data'] = text + '>'
    else:
        out['data'] = f'<{raw.size} bytes of {plain.get("format") or "compressed"} data>'
    return out


def message_text(msgtype: str, msg: Any, truncate_length: int) -> str:
    """One message as ``topic echo`` prints it, an image's pixels summarised."""
    from .topic_tool import to_plain, to_yaml

    plain = to_plain(msg, truncate_length)
    if msgtype in IMAGE_TYPES:
        plain = summarise_image(msgtype, plain, getattr(msg, 'data', None))
    return to_yaml(plain)


# -- the subcommands -----------------------------------------------------------------------------
def cmd_info(args) -> int:
    try:
        summary = read_summary(args.bag)
    except Exception as exc:  # not a bag, unreadable metadata, missing files
        print(f'topic bag info: cannot read {args.bag}: {exc}', file=sys.stderr)
        return 1
    print(format_summary(summary))
    return 0


def cmd_echo(args) -> int:
    try:
        for t_ns, msgtype, msg in read_messages(args.bag, args.topic, args.count):
            sec, nsec = divmod(t_ns, 1_000_000_000)
            sys.stdout.write(f'# {_topic_key(args.topic)} [{msgtype}] log time '
                             f'{sec}.{nsec:09d}\n'
                             + message_text(msgtype, msg, args.truncate_length) + '\n---\n')
    except KeyError as exc:
        print(f'topic bag echo: {exc.args[0]}', file=sys.stderr)
        return 1
    except BrokenPipeError:  # `| head`
        sys.stderr.close()
        return 0
    except Exception as exc:
        print(f'topic bag echo: cannot read {args.bag}: {exc}', file=sys.stderr)
        return 1
    return 0


def cmd_recover(args) -> int:
    from i2d_sim_bridge.bag_recovery import NotMcapError, format_report, recover_bag
    from i2d_sim_bridge.bag_writer import BagExistsError

    try:
        report = recover_bag(args.partial, args.out)
    except (NotMcapError, FileNotFoundError, BagExistsError) as exc:
        print(f'topic bag recover: {exc}', file=sys.stderr)
        return 1
    except Exception as exc:
        print(f'topic bag recover: cannot recover {args.partial}: {type(exc).__name__}: {exc}',
              file=sys.stderr)
        return 1
    print(format_report(report))
    return 0


def add_parsers(sub, non_negative_int, default_truncate: int) -> None:
    """The ``bag`` subcommand with ``info`` and ``echo`` on ``topic``'s subparsers."""
    bag = sub.add_parser('bag', help='what a recorded bag holds (info, echo); recover a killed one')
    bag_sub = bag.add_subparsers(dest='bag_command', required=True)
    p = bag_sub.add_parser('info', help='topics, types, counts, duration, size (ros2 bag info)')
    p.add_argument('bag', help='bag directory, or its .mcap / .db3 file')
    p.set_defaults(handler=cmd_info, needs_ros=False)
    p = bag_sub.add_parser('echo', help="a topic's messages, decoded")
    p.add_argument('bag', help='bag directory, or its .mcap / .db3 file')
    p.add_argument('topic')
    p.add_argument('-n', '--count', type=non_negative_int, default=0,
                   help='the first N messages (default 0: all)')
    p.add_argument('--truncate-length', type=non_negative_int, default=default_truncate,
                   help=f'elements of arrays / characters of strings shown (default '
                        f'{default_truncate}, 0 = all; image data is always summarised)')
    p.set_defaults(handler=cmd_echo, needs_ros=False)
    p = bag_sub.add_parser('recover', help='a complete bag of what a killed recorder left '
                                           '(<output>.partial): every complete mcap chunk')
    p.add_argument('partial', help='the unfinished bag: <output>.partial, the directory in it, '
                                   'or its .mcap file (only read)')
    p.add_argument('out', nargs='?', default=None,
                   help='the bag to write (refused if it exists; default <output>.recovered '
                        'beside the .partial)')
    p.set_defaults(handler=cmd_recover, needs_ros=False)
