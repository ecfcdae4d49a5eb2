"""The robot's pose on the floor: pure SE(2) functions of the agent's odometry.

Poses are ``(x_m, y_m, yaw_rad)`` of ``base_link`` (REP 103: x forward, yaw about z, left
positive); ``compose(a, b)`` is ``a ∘ b`` (``b`` given in ``a``'s frame). The agent keeps its
published poses in one continuous ``odom`` frame across MCU resets (:func:`rebase`) and places a
frame pair taken while driving at its ON frame's time (:func:`interpolate`).
"""

from __future__ import annotations

import math

import numpy as np

Pose2D = tuple[float, float, float]
"""(x_m, y_m, yaw_rad)."""


def wrap_angle(a: float) -> float:
    """Angle in [-π, π]."""
    return math.atan2(math.sin(a), math.cos(a))


def compose(a: Pose2D, b: Pose2D) -> Pose2D:
    """The pose ``a ∘ b``: ``b`` given in ``a``'s frame, in ``a``'s parent frame."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap_angle(a[2] + b[2])


def inverse(a: Pose2D) -> Pose2D:
    """The pose ``a⁻¹`` (``compose(a, inverse(a))`` is the identity)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return -c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2]


def rebase(last: Pose2D, fresh: Pose2D) -> Pose2D:
    """The offset that takes a restarted odometry's first pose ``fresh`` to the last published ``last``:
    ``compose(rebase(last, fresh), fresh) == last``."""
    return compose(last, inverse(fresh))


def interpolate(a: Pose2D, b: Pose2D, f: float) -> Pose2D:
    """The pose a fraction ``f`` (0 … 1) of the way from ``a`` to ``b`` (yaw the short way round)."""
    return (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), wrap_angle(a[2] + f * wrap_angle(b[2] - a[2])))


def covariance6(cov3: tuple[float, ...]) -> np.ndarray:
    """The 6x6 pose covariance (x, y, z, yaw, pitch, roll) from odometry's 3x3 (x, y, yaw)."""
    c3 = np.asarray(cov3, dtype=np.float64).reshape(3, 3)
    c6 = np.zeros((6, 6))
    idx = [0, 1, 3]
    c6[np.ix_(idx, idx)] = c3
    return c6
