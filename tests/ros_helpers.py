"""Helpers for tests that drive rclpy executors (STYLE.md: spin until a condition or a deadline)."""
from __future__ import annotations

import time


def spin_until(executor, predicate, timeout: float = 10.0, step: float = 0.02) -> bool:
    """Spin ``executor`` until ``predicate()`` holds or ``timeout`` s pass; return whether it held."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        executor.spin_once(timeout_sec=step)
    return bool(predicate())
