"""i2d_common.throttle: the rate gate of per-tick log lines."""
import pytest

from i2d_common import throttle
from i2d_common.throttle import Throttle


def test_opens_once_per_period(monkeypatch):
    now = [100.0]
    monkeypatch.setattr(throttle.time, 'monotonic', lambda: now[0])
    gate = Throttle(2.0)
    assert gate() is True          # the first call always logs
    assert [gate() for _ in range(5)] == [False] * 5
    assert gate.suppressed == 5
    now[0] = 101.9
    assert gate() is False
    now[0] = 102.0
    assert gate() is True and gate.suppressed == 0
    zero = Throttle(0.0)
    assert all(zero() for _ in range(3))


@pytest.mark.parametrize('bad', [-1.0, float('nan')])
def test_bad_period_is_refused(bad):
    with pytest.raises(ValueError, match='period'):
        Throttle(bad)
