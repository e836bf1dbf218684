"""Entry scripts as processes, stopped by a signal once they are running (the SIGINT / SIGTERM tests)."""
from __future__ import annotations

import os
import subprocess
import time
from typing import Callable


def start_until(cmd: list[str], ready: Callable[[str], bool], timeout: float = 180.0,
                stderr: int = subprocess.STDOUT) -> tuple[subprocess.Popen, list[str]]:
    """Start ``cmd`` (one torch thread) and read its stdout until a line satisfies ``ready``, the
    output ends or ``timeout`` s pass; returns the process and the lines read."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=stderr, text=True,
                            env=dict(os.environ, OMP_NUM_THREADS='1'))
    lines, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        lines.append(line)
        if ready(line) or not line:
            break
    return proc, lines


def stop_with(proc: subprocess.Popen, lines: list[str], sig: int, timeout: float = 120.0) -> tuple[str, str]:
    """Send ``sig`` and wait; returns (all of stdout, stderr or '' when merged into stdout)."""
    proc.send_signal(sig)
    rest, err = proc.communicate(timeout=timeout)
    return ''.join(lines) + rest, err or ''
