"""Tests of the discrete PID (i2d_control.pid)."""
import math

import pytest

from i2d_control.pid import PID, PIDGains


def _first_order(pid, setpoint=1.0, tau=1.0, dt=0.01, t_end=10.0):
    """Close the loop on y' = (u - y) / tau; return the list of (t, y, u)."""
    y, out = 0.0, []
    for k in range(int(round(t_end / dt))):
        u = pid.step(setpoint - y, dt)
        y += (u - y) / tau * dt
        out.append(((k + 1) * dt, y, u))
    return out


def test_proportional_only_leaves_the_textbook_offset():
    trace = _first_order(PID(PIDGains(kp=4.0)))
    assert trace[-1][1] == pytest.approx(4.0 / 5.0, abs=1e-3)  # kp / (1 + kp)


def test_pi_step_response_reaches_setpoint():
    pid = PID(PIDGains(kp=2.0, ki=2.0))
    trace = _first_order(pid, t_end=15.0)
    ys = [y for _, y, _ in trace]
    assert ys[-1] == pytest.approx(1.0, abs=1e-3)
    assert max(ys) < 1.05  # ki = kp/tau cancels the pole: no overshoot to speak of
    settle = next(t for t, y, _ in trace if abs(y - 1.0) < 0.02)
    assert settle < 3.0


def test_output_is_clipped():
    pid = PID(PIDGains(kp=100.0, output_limit=2.5))
    assert pid.step(1.0, 0.1) == 2.5
    assert pid.step(-1.0, 0.1) == -2.5


def test_anti_windup_clamps_the_integral():
    g = PIDGains(kp=0.0, ki=1.0, integral_limit=0.5, output_limit=10.0)
    pid = PID(g)
    for _ in range(1000):
        u = pid.step(1.0, 0.1)  # a saturated actuator: the error never goes away
    assert pid.integral == 0.5 and u == pytest.approx(0.5)
    # When the error reverses, the output follows at once (no 100 s of windup to unwind).
    u = pid.step(-1.0, 0.1)
    assert u == pytest.approx(0.4)


def test_windup_recovery_on_a_saturated_plant():
    """With the clamp the plant overshoots much less after a long saturation."""
    def run(limit):
        pid = PID(PIDGains(kp=1.0, ki=1.0, integral_limit=limit, output_limit=1.2))
        y, peak = 0.0, 0.0
        for _ in range(2000):
            u = pid.step(1.0 - y, 0.01)
            y += (u - y) * 0.01 * 0.2  # slow plant, tau = 5 s
            peak = max(peak, y)
        return peak
    assert run(0.5) < run(math.inf)


def test_integral_zone():
    pid = PID(PIDGains(ki=1.0, integral_zone=0.2))
    pid.step(1.0, 0.1)
    assert pid.integral == 0.0
    pid.step(0.1, 0.1)
    assert pid.integral == pytest.approx(0.01)


def test_derivative_of_the_error_first_step_zero():
    pid = PID(PIDGains(kd=2.0))
    assert pid.step(1.0, 0.1) == 0.0  # no previous error: derivative 0, no kick
    assert pid.step(1.5, 0.1) == pytest.approx(2.0 * 5.0)
    assert pid.step(1.5, 0.1) == 0.0
    pid.reset()
    assert pid.step(-3.0, 0.1) == 0.0
    assert pid.integral == pytest.approx(-0.3)


def test_reset_forgets_state():
    pid = PID(PIDGains(kp=1.0, ki=1.0, kd=1.0))
    for _ in range(10):
        pid.step(1.0, 0.1)
    pid.reset()
    assert pid.integral == 0.0 and pid.prev_error is None
    assert pid.step(1.0, 0.1) == pytest.approx(1.0 + 0.1)


@pytest.mark.parametrize('error,dt', [(1.0, 0.0), (1.0, -0.1), (1.0, math.nan), (math.nan, 0.1),
                                      (math.inf, 0.1)])
def test_bad_inputs_raise_and_keep_state(error, dt):
    pid = PID(PIDGains(kp=1.0, ki=1.0))
    pid.step(1.0, 0.1)
    with pytest.raises(ValueError):
        pid.step(error, dt)
    assert pid.integral == pytest.approx(0.1) and pid.prev_error == 1.0


@pytest.mark.parametrize('kwargs', [dict(kp=math.nan), dict(integral_limit=-1.0),
                                    dict(output_limit=0.0), dict(integral_zone=-0.1)])
def test_bad_gains_raise(kwargs):
    with pytest.raises(ValueError):
        PIDGains(**kwargs)
