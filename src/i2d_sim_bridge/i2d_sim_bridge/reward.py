"""The paper's per-tick reward (section IV-C, "Reward Function").

    r_t = v_ego . u_h * dt  -  xi1 * |collision_cost|  -  xi2 * |dY|  +  c

with v_ego . u_h the ego velocity projected on the road direction (so ``progress`` is the metres of
road progress made in one tick of ``dt`` = 0.05 s), ``collision_cost`` = 10 paid on a collision,
dY the lateral offset of the action in effect, and ``c`` = 1 for staying alive;
xi1 = xi2 = 1. Frame-agnostic: ``heading`` and ``lane_heading`` only enter through their difference.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class RewardConfig:
    dt: float = 0.05
    """Tick length [s] scaling the projected speed into metres of progress."""
    collision_cost: float = 10.0
    """Penalty magnitude of a collision."""
    xi1: float = 1.0
    """Weight of the collision penalty."""
    xi2: float = 1.0
    """Weight of the |dY| penalty [1/m]."""
    c: float = 1.0
    """Alive bonus per tick."""
    off_road_is_collision: bool = True
    """The environment also charges the collision cost when the ego's body leaves the road (the
    paper's "collisions with ... the environment"); :func:`reward_terms` itself only sees
    ``collided``."""


@dataclass(frozen=True)
class RewardTerms:
    progress: float
    collision: float
    lateral: float
    alive: float

    @property
    def total(self) -> float:
        return self.progress + self.collision + self.lateral + self.alive


ZERO_TERMS = RewardTerms(0.0, 0.0, 0.0, 0.0)


def reward_terms(speed: float, heading: float, lane_heading: float, collided: bool,
                 delta_y: float, cfg: RewardConfig = RewardConfig()) -> RewardTerms:
    """The four terms of one tick's reward.

    :param speed: ego speed [m/s]
    :param heading: ego yaw [rad]
    :param lane_heading: yaw of the road at the ego [rad], same frame as ``heading``
    :param collided: whether this tick ended in a collision
    :param delta_y: dY of the action in effect [m]
    """
    return RewardTerms(
        progress=float(speed * math.cos(heading - lane_heading) * cfg.dt),
        collision=-cfg.xi1 * abs(cfg.collision_cost) if collided else 0.0,
        lateral=-cfg.xi2 * abs(float(delta_y)),
        alive=float(cfg.c),
    )
