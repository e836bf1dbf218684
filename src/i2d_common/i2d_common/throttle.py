"""A cheap rate gate for log lines on hot paths.

rclpy's ``logger.warning(..., throttle_duration_sec=T)`` builds its caller id (``inspect`` frame
info and ``os.path.realpath`` of the source file) on every call, also on the calls it then
suppresses: ~0.2 ms per call here, which a node warning once per 20 Hz tick pays on every tick
(a fifth of ``pid_follower``'s CPU time while it held the lane, py-spy, docs/benchmarks/bridge.md).
Test the gate first and log only when it opens:

    self._hold_warning = Throttle(2.0)
    ...
    if self._hold_warning():
        self.get_logger().warning('no fresh plan: holding the lane')
"""
from __future__ import annotations

import time

__all__ = ['Throttle']


class Throttle:
    """True at most once per ``period`` seconds of monotonic wall time (the first call is True)."""

    def __init__(self, period: float) -> None:
        if not period >= 0.0:
            raise ValueError(f'period must be >= 0, got {period!r}')
        self.period = float(period)
        self._last: float | None = None
        self.suppressed = 0
        """Calls answered False since the gate last opened."""

    def __call__(self) -> bool:
        now = time.monotonic()
        if self._last is not None and now - self._last < self.period:
            self.suppressed += 1
            return False
        self._last = now
        self.suppressed = 0
        return True
