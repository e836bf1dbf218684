"""Ctrl-C / SIGTERM as a request to stop a long job at its next safe point.

A training loop checks ``stop.requested`` once per step; when set it writes its checkpoint and
returns normally, so an interrupted run resumes from where it stopped instead of from its last
periodic checkpoint. A second signal is not caught: it stops the process at once. The previous
handlers are restored on exit (the trainers also run in-process, e.g. under pytest).

    with GracefulStop() as stop:
        for batch in loader:
            ...
            if stop.requested:
                save(); break
"""
from __future__ import annotations

import signal
import threading

__all__ = ['GracefulStop']


class GracefulStop:
    """Context manager catching SIGINT and SIGTERM (in the main thread only; elsewhere a no-op)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signal: int | None = None
        """The signal that asked to stop, or None."""
        self._previous: dict[int, object] = {}

    @property
    def requested(self) -> bool:
        return self.signal is not None

    @property
    def name(self) -> str:
        return signal.Signals(self.signal).name if self.signal is not None else ''

    def _handle(self, signum, frame) -> None:
        if self.signal is not None:  # the second one: no more waiting
            self._restore()
            signal.raise_signal(signum)
            return
        self.signal = signum

    def _restore(self) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous.clear()

    def __enter__(self) -> 'GracefulStop':
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        self._restore()
