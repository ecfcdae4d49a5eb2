"""Driving to a goal pose: the agent's ``cmd/goto``, as pure maths on poses.

A goal is a pose of ``base_link`` in the agent's ``odom`` frame — the frame of every Profile's
``pose`` (continuous across MCU resets). The fusion service knows each robot's map ← odom
correction; a planner working in ``map`` turns its target into ``odom`` with it before sending
(issue 15: the robot never needs to know the map).

The controller is the differential-drive robot's plain turn–drive–turn: turn on the spot until
the target lies ahead (within ``heading_tolerance_rad``), drive towards it steering on the heading
error and slowing within ``slow_m`` of it, and at the target turn to the goal's yaw if it has one.
It runs on odometry at ``period_s`` (:class:`~triscan.agent.node.Agent` reads READ_ODOMETRY and
sends DRIVE); the firmware's BUMP and FALL faults end it.

Units: m, rad, s; REP 103 (x forward, yaw about z, left positive).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

Pose2D = tuple[float, float, float]
"""(x_m, y_m, yaw_rad) of base_link in odom."""

#: states a goto reports (``cmd/status`` → ``motion.state``)
STATES = ("idle", "turning", "driving", "arrived", "bumped", "fell", "stopped", "timeout", "failed")


def wrap(a: float) -> float:
    """An angle in (−π, π], rad."""
    return math.atan2(math.sin(a), math.cos(a))


@dataclass(frozen=True)
class GotoSettings:
    """How a robot drives to a goal.

    Attributes
    ----------
    speed_m_s : float
        Cruise speed, m/s (the paper's robot: 20 mm/s).
    omega_rad_s : float
        Largest turn rate, rad/s.
    tolerance_m : float
        Within this of the target it has arrived, m.
    yaw_tolerance_rad : float
        Within this of the goal's yaw it has turned, rad.
    heading_tolerance_rad : float
        It drives only while the target lies within this of its heading; beyond, it turns on the spot.
    slow_m : float
        It slows down linearly within this of the target, m.
    min_speed_m_s : float
        The slowest it drives (so it gets there), m/s.
    gain : float
        Turn rate per radian of heading error, 1/s.
    period_s : float
        Control period, s.
    timeout_margin_s : float
        A goto gives up after (path length / speed) × 2 + this, s.
    """

    speed_m_s: float = 0.02
    omega_rad_s: float = 0.5
    tolerance_m: float = 0.004
    yaw_tolerance_rad: float = math.radians(1.0)
    heading_tolerance_rad: float = math.radians(8.0)
    slow_m: float = 0.02
    min_speed_m_s: float = 0.004
    gain: float = 2.0
    period_s: float = 0.05
    timeout_margin_s: float = 10.0

    def __post_init__(self) -> None:
        for name in ("speed_m_s", "omega_rad_s", "tolerance_m", "yaw_tolerance_rad", "heading_tolerance_rad",
                     "min_speed_m_s", "gain", "period_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a finite value > 0, got {value!r}")
        if not (math.isfinite(self.slow_m) and self.slow_m >= 0):
            raise ValueError(f"slow_m: expected a finite value >= 0, got {self.slow_m!r}")
        if not (math.isfinite(self.timeout_margin_s) and self.timeout_margin_s >= 0):
            raise ValueError(f"timeout_margin_s: expected a finite value >= 0, got {self.timeout_margin_s!r}")


@dataclass(frozen=True)
class Goal:
    """Where to go: ``x_m``, ``y_m`` in odom, and ``yaw_rad`` to face there (None: any)."""

    x_m: float
    y_m: float
    yaw_rad: float | None = None

    @classmethod
    def parse(cls, params: dict[str, str]) -> Goal:
        """From ``cmd/goto`` parameters ``x_m``, ``y_m`` and optional ``yaw_rad`` (or ``yaw_deg``).

        Raises
        ------
        ValueError
            Naming the parameter that is missing, not a number or not finite.
        """
        def number(name: str) -> float:
            if name not in params:
                raise ValueError(f"goto: expected parameter {name}")
            try:
                value = float(params[name])
            except ValueError:
                raise ValueError(f"goto: {name}: expected a number, got {params[name]!r}") from None
            if not math.isfinite(value):
                raise ValueError(f"goto: {name}: expected a finite number, got {params[name]!r}")
            return value

        yaw = None
        if "yaw_rad" in params:
            yaw = wrap(number("yaw_rad"))
        elif "yaw_deg" in params:
            yaw = wrap(math.radians(number("yaw_deg")))
        return cls(number("x_m"), number("y_m"), yaw)

    def as_dict(self) -> dict[str, float | None]:
        return {"x_m": self.x_m, "y_m": self.y_m, "yaw_rad": self.yaw_rad}


def control(pose: Pose2D, goal: Goal, s: GotoSettings = GotoSettings()) -> tuple[float, float, str]:
    """One control step: the track command towards ``goal`` from ``pose``.

    Parameters
    ----------
    pose : (x_m, y_m, yaw_rad)
        Where odometry says the robot is.
    goal : Goal
    s : GotoSettings

    Returns
    -------
    v_m_s, omega_rad_s : float
        The DRIVE command (0, 0 when arrived).
    state : str
        ``"turning"``, ``"driving"`` or ``"arrived"``.
    """
    x, y, yaw = pose
    dx, dy = goal.x_m - x, goal.y_m - y
    dist = math.hypot(dx, dy)
    if dist > s.tolerance_m:
        err = wrap(math.atan2(dy, dx) - yaw)
        omega = max(-s.omega_rad_s, min(s.omega_rad_s, s.gain * err))
        if abs(err) > s.heading_tolerance_rad:
            return 0.0, omega, "turning"
        slow = s.speed_m_s * dist / s.slow_m if s.slow_m > 0 else s.speed_m_s
        return max(s.min_speed_m_s, min(s.speed_m_s, slow)), omega, "driving"
    if goal.yaw_rad is not None:
        err = wrap(goal.yaw_rad - yaw)
        if abs(err) > s.yaw_tolerance_rad:
            omega = max(-s.omega_rad_s, min(s.omega_rad_s, s.gain * err))
            return 0.0, math.copysign(max(abs(omega), 0.05), omega), "turning"
    return 0.0, 0.0, "arrived"


def time_limit_s(pose: Pose2D, goal: Goal, s: GotoSettings = GotoSettings()) -> float:
    """How long a goto may take before it gives up: twice the straight drive and turns, plus a margin, s."""
    dist = math.hypot(goal.x_m - pose[0], goal.y_m - pose[1])
    turns = math.pi * (2 if goal.yaw_rad is not None else 1)
    return 2.0 * (dist / s.speed_m_s + turns / s.omega_rad_s) + s.timeout_margin_s
