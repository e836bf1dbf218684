"""``topic``: a small stand-in for ``ros2 topic list / echo / hz`` and ``ros2 bag info``
(ros2cli and ros2bag are not on PyPI).

    topic list [-t]                          topics on the graph (with their types)
    topic echo TOPIC [TYPE] [--count N] [--timeout S]
                                             messages as YAML-like text, '---' after each
    topic hz TOPIC [--window N] [--duration S]
                                             receive rate: average, min/max/std dev of the interval
    topic bag info BAG                       a recorded bag's topics, types, counts, duration, size
    topic bag echo BAG TOPIC [-n N]          a recorded topic's messages (images summarised)
    topic bag recover PARTIAL [OUT]          a complete bag of what a killed recorder left;
                                             the three in :mod:`i2d_bringup.bag_tool`, without DDS

Also ``python -m i2d_bringup.topic_tool ...``. The process applies the stack's loopback DDS
settings itself (keeping the caller's ROS_DOMAIN_ID). Types are taken from the graph and imported
by name (``pkg/msg/Name`` -> ``pkg.msg.Name``).

Exit status: 0 on success; 1 when the topic never appeared, no message (echo) or fewer than two
(hz) arrived before the timeout/duration, or the type cannot be imported; 2 for bad arguments.
Ctrl-C (SIGINT) or SIGTERM ends any subcommand with one line and status 130 / 143.
"""
from __future__ import annotations

import argparse
import array
import dataclasses
import json
import math
import os
import re
import sys
import time
from collections import deque
from typing import Any, Callable, Iterable

from i2d_common.graceful_stop import entry_point
from i2d_common.msgtypes import import_message_type

#: Elements of an array (and characters of a string) printed before '...' (as ros2 topic echo).
DEFAULT_TRUNCATE = 128
TRUNCATED = '...'


# -- message -> text (ROS-free apart from the message classes) ------------------------------------
def _is_message(value: Any) -> bool:
    return hasattr(type(value), 'get_fields_and_field_types')


def _is_rosbags_message(value: Any) -> bool:
    """A message deserialized by ``rosbags`` (a dataclass with ``__msgtype__``)."""
    return dataclasses.is_dataclass(value) and hasattr(value, '__msgtype__')


def to_plain(value: Any, truncate_length: int = DEFAULT_TRUNCATE) -> Any:
    """A message (or field value) as dicts, lists and scalars; arrays and strings longer than
    ``truncate_length`` are cut, arrays with a final ``'...'`` element (0 = never cut).
    Messages are rclpy's or those ``rosbags`` deserializes (``topic bag echo``)."""
    if _is_message(value):
        return {name: to_plain(getattr(value, name), truncate_length)
                for name in type(value).get_fields_and_field_types()}
    if _is_rosbags_message(value):
        return {f.name: to_plain(getattr(value, f.name), truncate_length)
                for f in dataclasses.fields(value) if not f.name.startswith('__')}
    if isinstance(value, (bytes, bytearray)):
        if len(value) == 1:  # a single `byte` field
            return value[0]
        value = list(value)
    if isinstance(value, (list, tuple, array.array)) or _is_ndarray(value):
        n = len(value)
        cut = truncate_length > 0 and n > truncate_length
        items = [to_plain(v, truncate_length) for v in (value[:truncate_length] if cut else value)]
        return items + [TRUNCATED] if cut else items
    if isinstance(value, str):
        if truncate_length > 0 and len(value) > truncate_length:
            return value[:truncate_length] + TRUNCATED
        return value
    if hasattr(value, 'item') and callable(value.item):  # numpy scalar
        return value.item()
    return value


def _is_ndarray(value: Any) -> bool:
    return type(value).__module__ == 'numpy' and type(value).__name__ == 'ndarray'


_PLAIN_STR = re.compile(r'^[A-Za-z_/][A-Za-z0-9_./\-]*( [A-Za-z0-9_./\-]+)*$')
_YAML_WORDS = {'true', 'false', 'yes', 'no', 'on', 'off', 'null', 'none', '~', 'y', 'n'}


def _scalar(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return '.nan'
        if math.isinf(value):
            return '.inf' if value > 0 else '-.inf'
        return repr(value)
    if value is None:
        return 'null'
    text = str(value)
    if _PLAIN_STR.match(text) and text.lower() not in _YAML_WORDS:
        return text
    if '\n' in text or any(ord(c) < 32 for c in text):
        return json.dumps(text)
    return "'" + text.replace("'", "''") + "'"


def to_yaml(value: Any, indent: int = 0) -> str:
    """Block-style YAML of :func:`to_plain` output; lists of scalars in flow style."""
    pad = ' ' * indent
    if isinstance(value, dict):
        if not value:
            return pad + '{}'
        lines = []
        for key, item in value.items():
            if isinstance(item, dict) and item:
                lines.append(f'{pad}{key}:')
                lines.append(to_yaml(item, indent + 2))
            elif isinstance(item, list) and item and any(isinstance(v, (dict, list)) for v in item):
                lines.append(f'{pad}{key}:')
                lines.append(to_yaml(item, indent))
            else:
                lines.append(f'{pad}{key}: {_inline(item)}')
        return '\n'.join(lines)
    if isinstance(value, list):
        if not value or not any(isinstance(v, (dict, list)) for v in value):
            return pad + _inline(value)
        lines = []
        for item in value:
            if isinstance(item, (dict, list)):
                body = to_yaml(item, indent + 2)
            else:
                body = pad + '  ' + _inline(item)
            lines.append(pad + '- ' + body[indent + 2:])
        return '\n'.join(lines)
    return pad + _scalar(value)


def _inline(value: Any) -> str:
    if isinstance(value, list):
        return '[' + ', '.join(_inline(v) for v in value) + ']'
    if isinstance(value, dict):
        return '{' + ', '.join(f'{k}: {_inline(v)}' for k, v in value.items()) + '}'
    return _scalar(value)


def format_message(msg: Any, truncate_length: int = DEFAULT_TRUNCATE) -> str:
    """A message as ros2-topic-echo-like text (without the trailing ``---``)."""
    return to_yaml(to_plain(msg, truncate_length))


# -- receive-rate statistics (ROS-free) -----------------------------------------------------------
class RateStats:
    """Arrival times of the last ``window`` messages -> rate and interval statistics."""

    def __init__(self, window: int = 10000):
        if window < 2:
            raise ValueError('window must be at least 2')
        self._times: deque[int] = deque(maxlen=window)
        self.total = 0

    def add(self, t_ns: int) -> None:
        self._times.append(int(t_ns))
        self.total += 1

    def summary(self) -> dict | None:
        """``{'rate', 'min', 'max', 'std', 'window'}`` (Hz, s) or None with fewer than 2 times."""
        times = self._times
        if len(times) < 2:
            return None
        intervals = [(b - a) * 1e-9 for a, b in zip(list(times)[:-1], list(times)[1:])]
        mean = sum(intervals) / len(intervals)
        std = math.sqrt(sum((d - mean) ** 2 for d in intervals) / len(intervals))
        return {'rate': 1.0 / mean if mean > 0 else math.inf, 'min': min(intervals),
                'max': max(intervals), 'std': std, 'window': len(times)}


def format_rate(summary: dict) -> str:
    return (f"average rate: {summary['rate']:.3f}\n"
            f"\tmin: {summary['min']:.3f}s max: {summary['max']:.3f}s "
            f"std dev: {summary['std']:.5f}s window: {summary['window']}")


# -- the ROS side ---------------------------------------------------------------------------------
def _is_hidden(name: str) -> bool:
    return any(part.startswith('_') for part in name.split('/') if part)


class _Session:
    """One node and executor in their own context; ``spin(seconds, until)`` with a deadline."""

    def __init__(self):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.rclpy = rclpy
        self.context = Context()
        rclpy.init(args=[], context=self.context)
        self.node = rclpy.create_node(f'_topic_tool_{os.getpid()}', context=self.context,
                                      start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin(self, seconds: float | None, until: Callable[[], bool] = lambda: False,
             step: float = 0.05) -> bool:
        """Spin until ``until()`` is true (returns True) or ``seconds`` pass (False)."""
        deadline = None if seconds is None else time.monotonic() + seconds
        while not until():
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return False
            self.executor.spin_once(timeout_sec=step if left is None else min(step, left))
        return True

    def topic_types(self, topic: str) -> list[str]:
        return dict(self.node.get_topic_names_and_types()).get(topic, [])

    def wait_for_type(self, topic: str, timeout: float | None) -> str | None:
        found: list[str] = []

        def appeared() -> bool:
            found[:] = self.topic_types(topic)
            return bool(found)

        if not appeared():
            print(f'waiting for {topic} to appear ...', file=sys.stderr, flush=True)
            if not self.spin(timeout, appeared, step=0.1):
                return None
        if len(found) > 1:
            print(f'{topic} has several types {found}: using {found[0]}', file=sys.stderr)
        return found[0]

    def close(self) -> None:
        try:
            self.executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
        finally:
            self.rclpy.try_shutdown(context=self.context)


def _subscriber_qos(session: _Session, topic: str, depth: int = 100):
    """Reliable unless a publisher is best effort; transient-local if every publisher is."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    pubs = [p.qos_profile for p in session.node.get_publishers_info_by_topic(topic)]
    best_effort = any(p.reliability == ReliabilityPolicy.BEST_EFFORT for p in pubs)
    latched = bool(pubs) and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in pubs)
    return QoSProfile(
        depth=depth,
        reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def cmd_list(session: _Session, args) -> int:
    session.spin(args.spin_time)
    for name, types in sorted(session.node.get_topic_names_and_types()):
        if _is_hidden(name) and not args.include_hidden_topics:
            continue
        print(f'{name} [{", ".join(types)}]' if args.show_types else name)
    return 0


def _resolve(session: _Session, topic: str) -> str:
    return session.node.resolve_topic_name(topic)


def cmd_echo(session: _Session, args) -> int:
    topic = _resolve(session, args.topic)
    msgtype = args.type or session.wait_for_type(topic, args.timeout)
    if msgtype is None:
        print(f'{topic} did not appear within {args.timeout} s', file=sys.stderr)
        return 1
    msg_class = import_message_type(msgtype)
    received = [0]

    def on_message(msg) -> None:
        if args.count and received[0] >= args.count:
            return
        received[0] += 1
        sys.stdout.write(format_message(msg, args.truncate_length) + '\n---\n')
        sys.stdout.flush()

    session.node.create_subscription(msg_class, topic, on_message, _subscriber_qos(session, topic))
    done = session.spin(args.timeout, lambda: bool(args.count) and received[0] >= args.count)
    if not done and received[0] == 0 and args.timeout is not None:
        print(f'no message on {topic} within {args.timeout} s', file=sys.stderr)
        return 1
    return 0


def cmd_hz(session: _Session, args) -> int:
    topic = _resolve(session, args.topic)
    msgtype = session.wait_for_type(topic, args.duration)
    if msgtype is None:
        print(f'{topic} did not appear within {args.duration} s', file=sys.stderr)
        return 1
    stats = RateStats(args.window)

    def on_message(_data, info) -> None:
        # rmw's receive time (ns), so that executor scheduling does not show up in the intervals
        stamp = info.get('received_timestamp') if isinstance(info, dict) else None
        stats.add(stamp if stamp else time.time_ns())

    session.node.create_subscription(import_message_type(msgtype), topic, on_message,
                                     _subscriber_qos(session, topic, depth=1000), raw=True)
    start = time.monotonic()
    end = None if args.duration is None else start + args.duration
    summary = None
    while end is None or time.monotonic() < end:
        period_end = time.monotonic() + args.period
        if end is not None:
            period_end = min(period_end, end)
        session.spin(max(0.0, period_end - time.monotonic()))
        summary = stats.summary()
        if summary is not None:
            print(format_rate(summary), flush=True)
        else:
            print('no new messages' if stats.total else f'waiting for messages on {topic} ...',
                  flush=True)
    if summary is None:
        print(f'fewer than 2 messages on {topic} in {args.duration} s', file=sys.stderr)
        return 1
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='topic', description=__doc__.split('\n\n')[0])
    sub = parser.add_subparsers(dest='command', required=True)

    p = sub.add_parser('list', help='topics on the graph')
    p.add_argument('-t', '--show-types', action='store_true', help='print each topic\'s type(s)')
    p.add_argument('--spin-time', type=float, default=1.0,
                   help='seconds to discover the graph before printing (default 1.0)')
    p.add_argument('--include-hidden-topics', action='store_true')
    p.set_defaults(handler=cmd_list)

    p = sub.add_parser('echo', help='print the messages of a topic')
    p.add_argument('topic')
    p.add_argument('type', nargs='?', help='pkg/msg/Name (default: the type on the graph)')
    p.add_argument('--count', '-n', type=_non_negative_int, default=0,
                   help='exit after N messages (default 0: until Ctrl-C or --timeout)')
    p.add_argument('--timeout', type=_positive_float, default=None,
                   help='give up after S seconds (exit 1 if nothing arrived)')
    p.add_argument('--truncate-length', type=_non_negative_int, default=DEFAULT_TRUNCATE,
                   help=f'elements of arrays / characters of strings shown (default '
                        f'{DEFAULT_TRUNCATE}, 0 = all)')
    p.set_defaults(handler=cmd_echo)

    p = sub.add_parser('hz', help='receive rate of a topic')
    p.add_argument('topic')
    p.add_argument('--window', '-w', type=_window, default=10000,
                   help='messages the statistics cover (default 10000)')
    p.add_argument('--duration', type=_positive_float, default=None,
                   help='stop after S seconds (default: until Ctrl-C)')
    p.add_argument('--period', type=_positive_float, default=1.0,
                   help='seconds between printed statistics (default 1.0)')
    p.set_defaults(handler=cmd_hz)

    from .bag_tool import add_parsers as add_bag_parsers

    add_bag_parsers(sub, _non_negative_int, DEFAULT_TRUNCATE)
    return parser


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f'must be > 0, got {text}')
    return value


def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f'must be >= 0, got {text}')
    return value


def _window(text: str) -> int:
    value = int(text)
    if value < 2:
        raise argparse.ArgumentTypeError(f'must be >= 2, got {text}')
    return value


@entry_point('topic')
def main(argv: Iterable[str] | None = None) -> int:
    args = build_parser().parse_args(None if argv is None else list(argv))
    if not getattr(args, 'needs_ros', True):  # topic bag ...: files only, no DDS
        return args.handler(args)
    from i2d_common.dds import apply_to_process

    apply_to_process()  # loopback-only DDS, the caller's ROS_DOMAIN_ID kept
    session = None
    try:
        session = _Session()
        return args.handler(session, args)
    except ValueError as exc:
        print(f'topic {args.command}: {exc}', file=sys.stderr)
        return 1
    finally:
        if session is not None:
            session.close()


if __name__ == '__main__':
    sys.exit(main())
