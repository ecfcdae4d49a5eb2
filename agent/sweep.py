"""Sweep plans of the bending joint: which joint angles a 3-D sweep visits, and how long it settles."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from triscan.agent.kinematics import RobotBody


@dataclass(frozen=True)
class SweepPlan:
    """Joint angles from ``start_rad`` to ``stop_rad`` (inclusive) in steps of ``step_rad``.

    Parameters
    ----------
    start_rad, stop_rad : float
        First and last joint angle, radians (+ raises the rear beam).
    step_rad : float
        Signed step; its sign must lead from start to stop (0 only when start == stop).
    settle_s : float
        Wait after the joint reaches each angle before capturing, seconds.
    """

    start_rad: float = math.radians(-30.0)
    stop_rad: float = math.radians(30.0)
    step_rad: float = math.radians(1.0)
    settle_s: float = 0.050

    def __post_init__(self) -> None:
        for name in ("start_rad", "stop_rad", "step_rad", "settle_s"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"sweep {name}: expected a finite number, got {getattr(self, name)}")
        if self.settle_s < 0:
            raise ValueError(f"sweep settling: expected >= 0 s, got {self.settle_s}")
        span = self.stop_rad - self.start_rad
        if span != 0 and (self.step_rad == 0 or math.copysign(1, span) != math.copysign(1, self.step_rad)):
            raise ValueError(
                f"sweep step: expected a step leading from {math.degrees(self.start_rad):g} to "
                f"{math.degrees(self.stop_rad):g} deg, got {math.degrees(self.step_rad):g} deg"
            )

    @classmethod
    def parse(cls, text: str, settle_s: float = 0.050) -> SweepPlan:
        """Parse ``FROM:TO:STEP`` in degrees (``-30:30:1``); a single angle ``A`` is ``A:A:0``."""
        parts = text.split(":")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise ValueError(f"sweep: expected FROM:TO:STEP in degrees (e.g. -30:30:1), got {text!r}") from None
        if len(values) == 1:
            values = [values[0], values[0], 0.0]
        if len(values) != 3:
            raise ValueError(f"sweep: expected FROM:TO:STEP in degrees (e.g. -30:30:1), got {text!r}")
        a, b, s = (math.radians(v) for v in values)
        return cls(a, b, s, settle_s)

    def angles_rad(self, body: RobotBody | None = None) -> np.ndarray:
        """The joint angles of the sweep, shape (K,), radians; checked against the joint's range."""
        span = self.stop_rad - self.start_rad
        if span == 0:
            angles = np.array([self.start_rad])
        else:
            n = math.floor(span / self.step_rad + 1e-9)
            angles = self.start_rad + self.step_rad * np.arange(n + 1)
            if abs(angles[-1] - self.stop_rad) > 1e-9:
                angles = np.append(angles, self.stop_rad)
        if body is not None:
            for q in (angles.min(), angles.max()):
                body.check_joint(float(q))
        return angles

    def __str__(self) -> str:
        return (
            f"{math.degrees(self.start_rad):g}:{math.degrees(self.stop_rad):g}:"
            f"{math.degrees(self.step_rad):g} deg, {self.settle_s * 1e3:g} ms settling"
        )
