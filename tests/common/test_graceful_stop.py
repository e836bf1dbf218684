"""i2d_common.graceful_stop: the executables' stop policy (entry_point, run_child) and the trainers'
stop request (GracefulStop: the first SIGINT/SIGTERM is a request, the handlers are restored)."""
import signal
from pathlib import Path

import pytest

from i2d_common.graceful_stop import GracefulStop


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_first_signal_is_a_request_and_handlers_come_back(sig):
    before = signal.getsignal(sig)
    with GracefulStop() as stop:
        assert not stop.requested
        signal.raise_signal(sig)
        assert stop.requested and stop.signal == sig and stop.name == signal.Signals(sig).name
    assert signal.getsignal(sig) is before


def test_second_signal_is_not_caught():
    # Python's own SIGINT handler as the one to come back to: a process started in the background
    # by a shell inherits SIGINT ignored, and Python then installs none
    outer = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            with GracefulStop() as stop:
                signal.raise_signal(signal.SIGINT)
                assert stop.requested
                signal.raise_signal(signal.SIGINT)  # the default handler again: KeyboardInterrupt
    finally:
        signal.signal(signal.SIGINT, outer)


# ------------------------------------------------------------------ entry_point: the executables' policy
from i2d_common.graceful_stop import StopSignal, entry_point, exit_code, run_child, stop_signal  # noqa: E402


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_a_stop_escaping_main_is_one_line_and_128_plus_the_signal(sig, capsys):
    finished = []

    @entry_point('tool')
    def main():
        try:
            signal.raise_signal(sig)
        finally:
            finished.append(True)   # its finally blocks run (files closed)
        return 0

    before = signal.getsignal(sig)
    assert main() == exit_code(sig) == 128 + sig
    assert finished == [True]
    assert capsys.readouterr().err == f'tool: stopped on {signal.Signals(sig).name}\n'
    assert signal.getsignal(sig) is before


def test_a_graceful_stop_inside_keeps_its_own_message_and_the_code_says_why(capsys):
    @entry_point('trainer')
    def main():
        with GracefulStop() as stop:
            signal.raise_signal(signal.SIGTERM)
            assert stop.requested
        print('trainer: stopped on SIGTERM at step 3; continue with --resume')
        return 0

    assert main() == 143 and stop_signal() == signal.SIGTERM
    out = capsys.readouterr()
    assert out.out.splitlines() == ['trainer: stopped on SIGTERM at step 3; continue with --resume']
    assert out.err == ''


def test_a_second_signal_inside_a_graceful_stop_stops_at_once(capsys):
    @entry_point('trainer')
    def main():
        with GracefulStop():
            signal.raise_signal(signal.SIGINT)
            signal.raise_signal(signal.SIGINT)   # the entry point's handler: StopSignal
            raise AssertionError('not reached')

    assert main() == 130
    assert capsys.readouterr().err == 'trainer: stopped on SIGINT\n'


def test_errors_without_a_signal_keep_their_traceback():
    @entry_point('tool')
    def fails():
        raise ValueError('its own failure')

    with pytest.raises(ValueError):
        fails()

    @entry_point('ok')
    def ok():
        return 7

    assert ok() == 7 and stop_signal() is None


def test_an_entry_point_inside_another_leaves_the_policy_to_the_outer_one(capsys):
    @entry_point('inner')
    def inner():
        signal.raise_signal(signal.SIGTERM)

    @entry_point('outer')
    def outer():
        with pytest.raises(StopSignal):
            inner()
        print('outer: stopped on SIGTERM, its files closed')
        return 0

    assert outer() == 143
    assert capsys.readouterr().err == ''


CHILD = '''
import signal, sys, time
def h(s, f):
    open(sys.argv[1], 'w').write(signal.Signals(s).name)
    sys.exit(128 + s)
signal.signal(signal.SIGINT, h); signal.signal(signal.SIGTERM, h)
open(sys.argv[1] + '.ready', 'w')
time.sleep(60)
'''

PARENT = '''
import sys
from i2d_common.graceful_stop import entry_point, run_child

@entry_point('parent')
def main():
    try:
        run_child([sys.executable, '-c', {child!r}, {marker!r}], capture_output=True, text=True)
    finally:
        print('parent closed its files', flush=True)
    return 0

print('parent ready', flush=True)
sys.exit(main())
'''


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_a_script_stops_on_a_signal_and_passes_it_to_its_child(tmp_path, sig):
    """As a process: background-started (SIGINT inherited ignored), the signal sent to its pid."""
    import subprocess
    import sys
    import time

    script, marker = tmp_path / 'parent.py', tmp_path / 'child_got'
    script.write_text(PARENT.format(child=CHILD, marker=str(marker)))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    assert proc.stdout.readline().strip() == 'parent ready'
    deadline = time.monotonic() + 30
    while not Path(f'{marker}.ready').exists() and time.monotonic() < deadline:   # the child is running
        time.sleep(0.05)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=30)
    name = signal.Signals(sig).name
    assert proc.returncode == 128 + sig, (out, err)
    assert err == f'parent: stopped on {name}\n', err
    assert 'parent closed its files' in out
    assert marker.read_text() == name   # the child got the same signal, once, and stopped on it
