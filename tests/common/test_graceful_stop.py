"""i2d_common.graceful_stop: the first SIGINT/SIGTERM is a request, the handlers are restored."""
import signal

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
