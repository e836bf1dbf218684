"""Planar pose helpers for geometry_msgs quaternions (rotations about z only)."""
from __future__ import annotations

import math


def yaw_to_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` about z."""
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


def quaternion_to_yaw(q) -> float:
    """Yaw of a geometry_msgs Quaternion (or any object with x, y, z, w)."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def set_yaw(orientation, yaw: float) -> None:
    """Write a yaw-only rotation into a geometry_msgs Quaternion in place."""
    orientation.x, orientation.y, orientation.z, orientation.w = yaw_to_quaternion(yaw)
