"""Where a robot could stand to decide what is still unknown: the ``needs`` of an obstacle.

A need names what to observe (``"top depth"``, ``"top height"``, ``"far edge"``, ``"floor in the
gap"``) and a viewpoint: the pose of a robot whose rear scanner (on its rear face, looking along
its −x) sees the target from ``view_distance_m``, and the joint range that puts its laser sheet on
the target — from the laser's mounted height and tilt (settings: the fusion service does not know
each robot's calibration), clipped to the joint's range. Robots that go and look (issue 15) drive
there; the service does not check that the viewpoint is reachable, only that it is not inside
something seen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from triscan.fusion.heightgrid import CellState, HeightGrid
from triscan.protocol import Need


@dataclass(frozen=True)
class ViewSettings:
    """Attributes: ``view_distance_m`` from the rear camera to the target; the laser's mounted height
    (m) and tilt (deg, + up) at joint 0; the joint's range (deg); the rear camera's offset behind the
    robot's centre (m); the half-width (deg) of the joint range suggested around the aim."""

    view_distance_m: float = 0.25
    laser_height_m: float = 0.070
    laser_tilt_deg: float = -7.0
    joint_limit_deg: float = 30.0
    camera_offset_m: float = 0.05
    joint_margin_deg: float = 6.0


def aim_joint(distance_m: float, target_height_m: float, s: ViewSettings) -> tuple[float, float]:
    """Joint range (deg) that points the laser sheet at a target ``distance_m`` ahead, ``target_height_m`` high."""
    pitch = math.degrees(math.atan2(target_height_m - s.laser_height_m, max(distance_m, 1e-3)))
    aim = pitch - s.laser_tilt_deg
    lo = max(-s.joint_limit_deg, aim - s.joint_margin_deg)
    hi = min(s.joint_limit_deg, aim + s.joint_margin_deg)
    if lo > hi:  # out of the joint's reach: the nearest end
        lo = hi = max(-s.joint_limit_deg, min(s.joint_limit_deg, aim))
    return round(lo, 1), round(hi, 1)


def view_of(g: HeightGrid, what: str, target_ab: NDArray[np.float64], towards: NDArray[np.float64],
            target_height_m: float, s: ViewSettings) -> Need:
    """The need to observe ``what`` at ``target_ab`` (floor (2,)), looking along ``towards`` (unit (2,), from
    the robot to the target): a ``protocol.Need`` with the robot's pose in ``map`` and the joint range.

    When the robot would stand on something seen (raised or pit cells), the viewpoint is pulled
    closer, then pushed farther, in 50 mm steps.
    """
    towards = towards / max(float(np.linalg.norm(towards)), 1e-12)
    dist = s.view_distance_m
    for k in (0, -1, 1, -2, 2):
        d = max(0.1, s.view_distance_m + 0.05 * k)
        base = target_ab - towards * (d + s.camera_offset_m)
        foot = g.cells_of(base[None, :] + np.array([[0, 0], [0.05, 0.05], [-0.05, 0.05], [0.05, -0.05],
                                                    [-0.05, -0.05]]))
        bad = g.lookup(g.state, foot, 0)
        if not np.isin(bad, [CellState.RAISED, CellState.PIT]).any():
            dist = d
            break
    base = target_ab - towards * (dist + s.camera_offset_m)
    xy = g.map_xy(base[None, :])[0]
    look = g.direction_map(towards)  # the rear camera looks along -x of base_link
    yaw = math.atan2(math.sin(look + math.pi), math.cos(look + math.pi))
    lo, hi = aim_joint(dist, target_height_m, s)
    return Need(what, round(float(xy[0]), 4), round(float(xy[1]), 4), round_angle(yaw), lo, hi)


def round_angle(a: float) -> float:
    """An angle wrapped into [-π, π] and rounded to 4 decimals without leaving it (π rounds to 3.1416 > π)."""
    a = math.atan2(math.sin(a), math.cos(a))
    r = round(a, 4)
    return math.copysign(math.floor(abs(a) * 1e4) / 1e4, a) if abs(r) > math.pi else r


def far_side(centre: NDArray[np.float64], axis: NDArray[np.float64], observers_ab: NDArray[np.float64]) -> float:
    """+1 or -1: which end along ``axis`` (2,) from ``centre`` (2,) lies away from the observers (K, 2)."""
    if len(observers_ab) == 0:
        return 1.0
    side = float(np.mean((observers_ab - centre) @ axis))
    return -1.0 if side > 0 else 1.0
