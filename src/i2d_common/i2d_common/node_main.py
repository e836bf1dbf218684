"""The executable main() of every node: build it, spin it, shut down cleanly (STYLE.md tier 3)."""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Callable

from .graceful_stop import run_entry, stop_line, stop_signal

#: Period (s) of the no-op timer that lets a quiet node notice a signal.
SIGNAL_WAKEUP_PERIOD = 0.25


def spin_node(make_node: Callable[[], object], args=None, executor: str = 'single',
              num_threads: int = 2) -> int:
    """rclpy.init, build the node, spin until Ctrl-C/SIGTERM/shutdown, then clean up.

    ``executor``: 'single' (SingleThreadedExecutor) or 'multi' (MultiThreadedExecutor with
    ``num_threads``, for nodes with a heavy service in its own callback group).
    rclpy.experimental.EventsExecutor was measured and is not offered: in rclpy 7.1.6 it did not
    answer a service call and lost lockstep messages (the bridge timed out on every tick).

    SIGINT and SIGTERM stop the node (:func:`i2d_common.graceful_stop.entry_point`'s policy):
    ``destroy_node`` runs (nodes that own files, such as the bag recorder, close them there), one
    line ``<executable>: stopped on SIGTERM`` goes to stderr, and the exit code is 130 / 143.
    """
    prog = Path(sys.argv[0]).name or 'node'
    return run_entry(prog, lambda: _spin(make_node, args, executor, num_threads, prog))


def _spin(make_node, args, executor: str, num_threads: int, prog: str) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor

    # after run_entry's handlers: rclpy's own (SIGINT and SIGTERM) shut the context down, then call them
    rclpy.init(args=sys.argv if args is None else args)
    node = None
    code = 0
    try:
        # The executor before the node: a node says 'ready' in its constructor, and a signal that
        # came during the executor's __init__ left a half-built executor whose __del__ printed an
        # AttributeError after the stop line.
        if executor == 'multi':
            ex = MultiThreadedExecutor(num_threads=num_threads)
        elif executor == 'single':
            from rclpy.executors import SingleThreadedExecutor
            ex = SingleThreadedExecutor()
        else:
            raise ValueError(f"executor must be 'single' or 'multi', got {executor!r}")
        node = make_node()
        # Python runs a signal handler only when the executor returns to Python: a node with no
        # traffic would see it late. A cheap periodic wake-up bounds the delay to 0.25 s.
        node.create_timer(SIGNAL_WAKEUP_PERIOD, lambda: None)
        ex.add_node(node)
        ex.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        print(stop_line(prog), file=sys.stderr, flush=True)
    except Exception as exc:  # a node that cannot start says why and exits non-zero
        if stop_signal() is not None:
            # An error the stop caused (a call on the shut-down context, or the signal landing
            # inside an rclpy pybind11 call, which comes out as RuntimeError 'Unable to convert
            # call argument'): it is the stop, and is reported as one (the same one line).
            print(stop_line(prog), file=sys.stderr, flush=True)
            return code
        print(f'[{getattr(node, "get_name", lambda: "node")()}] fatal: {exc}', file=sys.stderr)
        code = 1
        if node is None:
            import traceback
            traceback.print_exc()
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code
