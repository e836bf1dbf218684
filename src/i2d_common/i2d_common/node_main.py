"""The executable main() of every node: build it, spin it, shut down cleanly (STYLE.md tier 3)."""
from __future__ import annotations

import signal
import sys
from typing import Callable


#: Period (s) of the no-op timer that lets a quiet node notice SIGTERM.
SIGNAL_WAKEUP_PERIOD = 0.25


def _sigterm_as_interrupt(signum, frame):  # noqa: ARG001
    raise KeyboardInterrupt


def spin_node(make_node: Callable[[], object], args=None, executor: str = 'single',
              num_threads: int = 2) -> int:
    """rclpy.init, build the node, spin until Ctrl-C/SIGTERM/shutdown, then clean up.

    ``executor``: 'single' (SingleThreadedExecutor) or 'multi' (MultiThreadedExecutor with
    ``num_threads``, for nodes with a heavy service in its own callback group).
    rclpy.experimental.EventsExecutor was measured and is not offered: in rclpy 7.1.6 it did not
    answer a service call and lost lockstep messages (the bridge timed out on every tick).

    SIGTERM is handled like Ctrl-C so that supervisors can stop a node gracefully (nodes that
    own files, such as the bag recorder, close them in ``destroy_node``).
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor

    rclpy.init(args=sys.argv if args is None else args)
    signal.signal(signal.SIGTERM, _sigterm_as_interrupt)
    node = None
    code = 0
    try:
        node = make_node()
        if executor == 'multi':
            ex = MultiThreadedExecutor(num_threads=num_threads)
        elif executor == 'single':
            from rclpy.executors import SingleThreadedExecutor
            ex = SingleThreadedExecutor()
        else:
            raise ValueError(f"executor must be 'single' or 'multi', got {executor!r}")
        # Python runs the SIGTERM handler only when the executor returns to Python: a node with
        # no traffic would never see it. A cheap periodic wake-up bounds the delay to 0.25 s.
        node.create_timer(SIGNAL_WAKEUP_PERIOD, lambda: None)
        ex.add_node(node)
        ex.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:  # a node that cannot start says why and exits non-zero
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
