"""Ctrl-C / SIGTERM as a normal way to stop: every executable, every long job.

Two pieces, one signal policy:

- :func:`entry_point` wraps the ``main()`` of every executable (the console scripts, the nodes
  through :func:`i2d_common.node_main.spin_node`, the ``python -m`` tools). SIGINT and SIGTERM
  raise :class:`StopSignal` (a ``KeyboardInterrupt``) in the main thread, so the script's
  ``finally`` blocks close what it owns (bags, logs, child processes). A stop that escapes
  ``main`` is reported in one line, ``<prog>: stopped on SIGINT``, no traceback; either way the
  exit code is 128 + the signal: 130 for SIGINT, 143 for SIGTERM. rclpy installs its own handler
  in ``rclpy.init`` and calls the one it found, so the signal also shuts the ROS context down
  (a spin then raises ``ExternalShutdownException``, counted as the same stop).
- :class:`GracefulStop` turns the first signal into a request that a training loop reads once per
  step: it writes its checkpoint and returns normally (printing its own one line), so an
  interrupted run resumes from where it stopped. A second signal is not caught: it stops the
  process at once (the entry point's handler again). The previous handlers are restored on exit
  (the trainers also run in-process, e.g. under pytest).

    @entry_point('train_x')
    def main(argv=None) -> int:
        with GracefulStop() as stop:
            for batch in loader:
                ...
                if stop.requested:
                    save(); print(stop_line('train_x', ': checkpoint written')); break
        return 0                     # the entry point makes it 130 / 143 after a stop

:func:`run_child` runs another entry script as a child and passes a stop on to it (once).
"""
from __future__ import annotations

import functools
import signal
import subprocess
import sys
import threading
from typing import Callable, Sequence

__all__ = ['GracefulStop', 'StopSignal', 'entry_point', 'exit_code', 'run_child', 'run_entry', 'stop_line',
           'stop_signal']

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopSignal(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived (raised by the entry point's handler in the main thread)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


class _State:
    signal: int | None = None
    """The first stop signal since the outermost entry point started (or since import)."""
    depth = 0
    """Entry points running (an entry point called by another leaves the policy to the outer one)."""


def stop_signal() -> int | None:
    """The first SIGINT/SIGTERM this process got under :func:`entry_point` or :class:`GracefulStop`."""
    return _State.signal


def _record(signum: int) -> None:
    if _State.signal is None:
        _State.signal = int(signum)


def exit_code(signum: int) -> int:
    """The shell's code of a process stopped by ``signum``: 130 for SIGINT, 143 for SIGTERM."""
    return 128 + int(signum)


def stop_line(prog: str, detail: str = '', signum: int | None = None) -> str:
    """The one line that reports a stop: ``<prog>: stopped on SIGINT<detail>``."""
    sig = signum if signum is not None else (stop_signal() or signal.SIGINT)
    return f'{prog}: stopped on {signal.Signals(sig).name}{detail}'


def _raise_stop(signum, frame) -> None:  # noqa: ARG001
    _record(signum)
    raise StopSignal(signum)


def _note_stop(signum, frame) -> None:  # noqa: ARG001
    _record(signum)


def _is_shutdown(exc: BaseException) -> bool:
    """rclpy's answer to its signal handler: ``ExternalShutdownException`` (rclpy imported lazily)."""
    executors = sys.modules.get('rclpy.executors')
    return executors is not None and isinstance(exc, executors.ExternalShutdownException)


def run_entry(prog: str, fn: Callable[[], object]) -> object:
    """Run ``fn()`` under the stop policy of :func:`entry_point` (what the decorator calls)."""
    if threading.current_thread() is not threading.main_thread() or _State.depth > 0:
        return fn()
    previous = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    _State.signal = None
    _State.depth += 1
    try:
        # installed whatever was inherited: a process started in the background by a shell
        # inherits SIGINT ignored, yet a SIGINT sent to it is a request to stop
        for s in STOP_SIGNALS:
            signal.signal(s, _raise_stop)
        try:
            result = fn()
        except SystemExit:
            raise
        except BaseException as exc:
            for s in STOP_SIGNALS:  # main is over: a further signal must not cut the report short
                signal.signal(s, _note_stop)
            stopped = isinstance(exc, KeyboardInterrupt) or _is_shutdown(exc)
            if not stopped and _State.signal is None:
                raise  # a failure of its own: the traceback belongs to it
            sig = _State.signal if _State.signal is not None else getattr(exc, 'signum', signal.SIGINT)
            # an error the stop caused (a call on the shut-down context, a signal inside a
            # pybind11 call) is the stop: the same one line
            print(stop_line(prog, '', sig), file=sys.stderr, flush=True)
            return exit_code(sig)
        if _State.signal is not None:  # it stopped itself (and said so): the code says why
            return exit_code(_State.signal)
        return result
    finally:
        _State.depth -= 1
        for s, h in previous.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)


def entry_point(prog: str) -> Callable[[Callable[..., object]], Callable[..., object]]:
    """Decorator of an executable's ``main``: SIGINT / SIGTERM stop it with one line and code
    128 + signal (module docstring). Outside the main thread, or inside another entry point,
    ``main`` runs as it is."""
    def wrap(main: Callable[..., object]) -> Callable[..., object]:
        @functools.wraps(main)
        def wrapper(*args, **kwargs):
            return run_entry(prog, lambda: main(*args, **kwargs))
        return wrapper
    return wrap


def run_child(cmd: Sequence[str], *, timeout: float | None = None, grace: float = 60.0,
              **popen_kwargs) -> subprocess.CompletedProcess:
    """``subprocess.run`` for a child entry script (``drive``) that owns processes and files of its
    own: it runs in its own session (a terminal's Ctrl-C reaches the parent only), and a stop of
    the parent (``KeyboardInterrupt`` / :class:`StopSignal`) or ``timeout`` is passed on to it as
    one signal (the same one; SIGTERM for a timeout), so it stops its nodes and closes its bag;
    SIGKILL only if it has not exited ``grace`` s later. The exception is raised again after."""
    if popen_kwargs.pop('capture_output', False):
        popen_kwargs.update(stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc = subprocess.Popen(list(cmd), start_new_session=True, **popen_kwargs)
    try:
        out, err = proc.communicate(timeout=timeout)
    except (KeyboardInterrupt, subprocess.TimeoutExpired) as exc:
        sig = getattr(exc, 'signum', signal.SIGINT if isinstance(exc, KeyboardInterrupt) else signal.SIGTERM)
        if proc.poll() is None:
            proc.send_signal(sig)
        try:
            proc.communicate(timeout=grace)
        except BaseException:  # it did not stop in time, or a second signal: no child left behind
            proc.kill()
            proc.wait()
        raise
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


class GracefulStop:
    """Context manager catching SIGINT and SIGTERM (in the main thread only; elsewhere a no-op)."""

    SIGNALS = STOP_SIGNALS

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
        _record(signum)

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
