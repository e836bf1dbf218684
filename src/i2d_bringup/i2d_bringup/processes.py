"""Start the stack's nodes as separate processes and supervise them (``launch`` is unavailable).

Each node runs its colcon-installed executable (``install/<pkg>/lib/<pkg>/<node>``) with the
loopback DDS environment and ``--ros-args`` parameters; its output goes to a log file. A node that
exits while the stack runs is reported with the end of its log (:class:`NodeDied`). ``stop()``
sends SIGINT, then SIGTERM, then SIGKILL, each after a grace period (with a SIGCONT, so that a
node stopped by SIGSTOP handles them too); a node stopped by a signal exits 130 / 143.
"""
from __future__ import annotations

import os
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence


class NodeDied(RuntimeError):
    def __init__(self, name: str, returncode: int, log_tail: str):
        super().__init__(f'node {name} exited with code {returncode}:\n{log_tail}')
        self.name, self.returncode, self.log_tail = name, returncode, log_tail


@dataclass
class NodeSpec:
    package: str
    executable: str
    name: str = ''
    parameters: Mapping[str, object] = field(default_factory=dict)

    def __post_init__(self):
        self.name = self.name or self.executable


def executable_path(package: str, executable: str) -> Path:
    from ament_index_python.packages import get_package_prefix

    path = Path(get_package_prefix(package)) / 'lib' / package / executable
    if not path.exists():
        raise FileNotFoundError(f'{path} not found: build the workspace (bash scripts/setup.sh)')
    return path


def format_parameter(value) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, (list, tuple)):
        return '[' + ','.join(format_parameter(v) if not isinstance(v, str) else f"'{v}'" for v in value) + ']'
    if isinstance(value, float):
        return repr(value)
    return str(value)


def node_command(spec: NodeSpec) -> list[str]:
    cmd = [str(executable_path(spec.package, spec.executable)), '--ros-args']
    for key, value in spec.parameters.items():
        cmd += ['-p', f'{key}:={format_parameter(value)}']
    return cmd


class Stack:
    """The running processes of one stack."""

    def __init__(self, specs: Sequence[NodeSpec], env: Mapping[str, str], log_dir: Path):
        self.specs = list(specs)
        self.env = dict(env)
        self.log_dir = Path(log_dir)
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs: dict[str, object] = {}
        self.interrupted = False
        """True once a Ctrl-C arrived inside :meth:`stop`."""

    def start(self) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        for spec in self.specs:
            log = open(self.log_dir / f'{spec.name}.log', 'wb')
            self._logs[spec.name] = log
            self.procs[spec.name] = subprocess.Popen(
                node_command(spec), env=self.env, stdout=log, stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL, start_new_session=True)

    def restart(self, name: str) -> None:
        """Start node ``name`` again after it exited (its output appended to the same log)."""
        spec = next((s for s in self.specs if s.name == name), None)
        if spec is None:
            raise KeyError(f'no node {name} in this stack')
        old = self.procs.get(name)
        if old is not None and old.poll() is None:
            raise RuntimeError(f'node {name} is still running (pid {old.pid})')
        if name in self._logs:
            self._logs[name].close()
        log = open(self.log_dir / f'{name}.log', 'ab')
        self._logs[name] = log
        self.procs[name] = subprocess.Popen(
            node_command(spec), env=self.env, stdout=log, stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL, start_new_session=True)

    def log_tail(self, name: str, lines: int = 30) -> str:
        try:
            text = (self.log_dir / f'{name}.log').read_text(errors='replace')
        except OSError:
            return '(no log)'
        return '\n'.join(text.splitlines()[-lines:])

    def check(self) -> None:
        """Raise NodeDied if a node has exited."""
        for name, proc in self.procs.items():
            code = proc.poll()
            if code is not None:
                raise NodeDied(name, code, self.log_tail(name))

    def pids(self) -> dict[str, int]:
        return {name: p.pid for name, p in self.procs.items()}

    def stop(self, grace: float = 5.0, last: Sequence[str] = (), drain: float = 0.0) -> dict[str, int]:
        """Stop every node; returns their exit codes.

        The nodes named in ``last`` (the recorder) are stopped after the others, ``drain`` seconds
        later, so messages already in flight to them when the publishers stopped still arrive.
        A Ctrl-C during the drain skips the rest of it; one while signalling kills what is left.
        Either way no node outlives this call, and ``interrupted`` becomes True.
        """
        first = [p for n, p in self.procs.items() if n not in last]
        later = [p for n, p in self.procs.items() if n in last]
        try:
            self._signal_all(first, grace)
            if later:
                try:
                    time.sleep(drain)
                except KeyboardInterrupt:  # Ctrl-C while draining: stop the recorder now, cleanly
                    self.interrupted = True
                self._signal_all(later, grace)
        except KeyboardInterrupt:
            # Ctrl-C while the nodes are being stopped: no more waiting, but no node is left behind
            self.interrupted = True
            for p in self.procs.values():
                if p.poll() is None:
                    try:
                        os.killpg(p.pid, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
            for p in self.procs.values():
                try:
                    p.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    pass
        finally:
            for log in self._logs.values():
                log.close()
        return {name: p.returncode for name, p in self.procs.items()}

    @staticmethod
    def _signal_all(procs, grace: float) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            alive = [p for p in procs if p.poll() is None]
            if not alive:
                break
            for p in alive:
                try:
                    os.killpg(p.pid, sig)
                    if sig != signal.SIGKILL:  # a stopped (SIGSTOP) node handles it once continued
                        os.killpg(p.pid, signal.SIGCONT)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + grace
            while time.monotonic() < deadline and any(p.poll() is None for p in alive):
                time.sleep(0.05)
