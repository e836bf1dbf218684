"""A discrete PID controller (ROS-free core).

``u = kp * e + ki * I + kd * D`` with ``I`` the integral of the error (anti-windup: clamped to
``±integral_limit``, and only accumulated while ``|e| <= integral_zone``) and ``D`` the backward
difference of the error (0 on the first step after construction or ``reset()``); the output is
clipped to ``±output_limit``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ['PIDGains', 'PID']


@dataclass
class PIDGains:
    """Gains and limits of one PID loop."""

    kp: float = 0.0
    """Proportional gain (output units per error unit)."""
    ki: float = 0.0
    """Integral gain (output units per error unit-second)."""
    kd: float = 0.0
    """Derivative gain (output units per error unit per second)."""
    integral_limit: float = math.inf
    """Anti-windup: the error integral is clamped to ±this (error unit-seconds), >= 0."""
    output_limit: float = math.inf
    """The output is clipped to ±this (output units), > 0."""
    integral_zone: float = math.inf
    """Anti-windup: the error is integrated only while |error| <= this (error units), >= 0."""

    def __post_init__(self) -> None:
        for name in ('kp', 'ki', 'kd'):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f'{name} must be finite, got {getattr(self, name)!r}')
        if math.isnan(self.integral_limit) or self.integral_limit < 0.0:
            raise ValueError(f'integral_limit must be >= 0, got {self.integral_limit!r}')
        if math.isnan(self.output_limit) or self.output_limit <= 0.0:
            raise ValueError(f'output_limit must be > 0, got {self.output_limit!r}')
        if math.isnan(self.integral_zone) or self.integral_zone < 0.0:
            raise ValueError(f'integral_zone must be >= 0, got {self.integral_zone!r}')


class PID:
    """Discrete PID with integral clamping, derivative-of-error and output clipping."""

    def __init__(self, gains: PIDGains) -> None:
        self.gains = gains
        self.reset()

    def reset(self) -> None:
        """Forget the integral and the previous error (the next derivative is 0)."""
        self.integral = 0.0
        self.prev_error: float | None = None
        self.last_output = 0.0

    def step(self, error: float, dt: float) -> float:
        """Advance one step of ``dt`` seconds with ``error`` (setpoint - measurement); return u.

        Raises ValueError if ``dt`` is not a positive finite number or ``error`` is not finite
        (the state is left unchanged then).
        """
        error = float(error)
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f'dt must be finite and > 0, got {dt!r}')
        if not math.isfinite(error):
            raise ValueError(f'error must be finite, got {error!r}')
        g = self.gains
        lim = g.integral_limit
        if abs(error) <= g.integral_zone:
            self.integral = min(max(self.integral + error * dt, -lim), lim)
        derivative = 0.0 if self.prev_error is None else (error - self.prev_error) / dt
        self.prev_error = error
        u = g.kp * error + g.ki * self.integral + g.kd * derivative
        u = min(max(u, -g.output_limit), g.output_limit)
        self.last_output = u
        return u
