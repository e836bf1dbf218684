"""Time stamps as integers: builtin_interfaces/Time <-> nanoseconds, and pairing by stamp.

Messages of one simulation tick (frame, odom, status) carry the same stamp; nodes that need
several of them key by the stamp in nanoseconds and act when a tick is complete.
"""
from __future__ import annotations

from collections import OrderedDict
from typing import Callable, Hashable, Iterable


def stamp_to_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int):
    from builtin_interfaces.msg import Time

    ns = int(ns)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def ns_to_sec(ns: int) -> float:
    return ns * 1e-9


class StampPairer:
    """Collects messages of several named streams by stamp; calls back once a stamp is complete.

    ``StampPairer(('odom', 'status'), on_complete)``; ``add('odom', stamp_ns, msg)``. When every
    stream has a message for one stamp, ``on_complete(stamp_ns, {'odom': .., 'status': ..})`` runs
    and that stamp and all older ones are dropped. At most ``max_pending`` stamps are kept.
    """

    def __init__(self, streams: Iterable[str], on_complete: Callable[[int, dict], None],
                 max_pending: int = 64):
        self.streams = tuple(streams)
        self._on_complete = on_complete
        self._pending: OrderedDict[int, dict] = OrderedDict()
        self._max_pending = max_pending
        self._last_done: int | None = None

    def add(self, stream: Hashable, stamp_ns: int, msg) -> bool:
        if stream not in self.streams:
            raise KeyError(f'unknown stream {stream!r}; streams are {self.streams}')
        if self._last_done is not None and stamp_ns <= self._last_done:
            return False  # older than a completed tick: late duplicate
        slot = self._pending.setdefault(stamp_ns, {})
        slot[stream] = msg
        if len(slot) == len(self.streams):
            for old in [s for s in self._pending if s <= stamp_ns]:
                del self._pending[old]
            self._last_done = stamp_ns
            self._on_complete(stamp_ns, slot)
            return True
        while len(self._pending) > self._max_pending:
            self._pending.popitem(last=False)
        return False

    def reset(self) -> None:
        self._pending.clear()
        self._last_done = None
