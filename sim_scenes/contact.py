"""What a simulated robot's body touches as it drives: objects it bumps into, pits it falls into, other robots.

This is the simulator's physics, not the fusion's model of it. A robot drives over a raised
object whose top is no higher than ``step_m`` (h_solo of CROSSING.md, 6 mm) and across a pit no
wider than ``gap_m`` in its narrower direction (L/2 − δ = 40 mm: a track always keeps ground under
it). Anything else its body touches stops it: a raised object or another robot is a bump (the
firmware's BUMP fault, the robot stays where it touched), a pit is a fall (FALL: it moves no more).
A body touching a pit's outline falls: the model is strict on purpose, a robot that needs luck to
stay up has fallen.

The body is the cube's square (``half_side_m`` = 50 mm) at its pose; along a path, the squares
heading along each step and the turning circle at both ends (it turns on the spot there). All in
the map frame (REP 103), metres and radians; pure geometry on arrays.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from triscan.sim_scenes.shapes import Shape, object_shape

#: points per side of the sampled body square (every 10 mm on a 100 mm side)
_SIDE_POINTS = 11


@dataclass(frozen=True)
class ContactSettings:
    """The robot's body and what it drives over.

    Attributes
    ----------
    half_side_m : float
        Half the cube's side, m (the body square is 2 × this wide).
    step_m : float
        Highest top a robot drives over alone, m (h_solo).
    gap_m : float
        Widest pit (its narrower side) a robot drives across, m (L/2 − δ).
    """

    half_side_m: float = 0.05
    step_m: float = 0.006
    gap_m: float = 0.040

    def __post_init__(self) -> None:
        for name in ("half_side_m", "step_m", "gap_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected a finite value >= 0, got {value!r}")

    @property
    def turn_radius_m(self) -> float:
        """Radius of the circle the body sweeps turning on the spot (its half-diagonal), m."""
        return self.half_side_m * math.sqrt(2.0)


@dataclass(frozen=True)
class Contact:
    """What a body touched: ``kind`` "bump" or "fall", ``what`` an object's name or ``robot:<id>``,
    ``depth_m`` how far the body's outline reaches into it (m)."""

    kind: str
    what: str
    depth_m: float = 0.0

    def describe(self) -> str:
        """``"fell into trench1"`` / ``"bumped into robot:r2"``."""
        return f"{'fell into' if self.kind == 'fall' else 'bumped into'} {self.what}"


def _square(half_m: float) -> NDArray[np.float64]:
    side = np.linspace(-half_m, half_m, _SIDE_POINTS)
    return np.concatenate([np.stack([side, np.full(_SIDE_POINTS, e)], axis=1) for e in (-half_m, half_m)]
                          + [np.stack([np.full(_SIDE_POINTS, e), side], axis=1) for e in (-half_m, half_m)])


def _rotate(pts: NDArray[np.float64], yaw_rad: float) -> NDArray[np.float64]:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.asarray(pts @ np.array([[c, s], [-s, c]]))


def body_outline(pose: tuple[float, float, float], half_side_m: float = 0.05) -> NDArray[np.float64]:
    """Points (44, 2) m on the outline of a robot's square at ``pose`` = (x_m, y_m, yaw_rad)."""
    x, y, yaw = pose
    return _rotate(_square(half_side_m), yaw) + np.array([x, y])


def body_shape(pose: tuple[float, float, float], half_side_m: float = 0.05) -> Shape:
    """The square a robot covers at ``pose``, as a :class:`~.shapes.Shape`."""
    x, y, yaw = pose
    h = half_side_m
    corners = _rotate(np.array([[-h, -h], [h, -h], [h, h], [-h, h]]), yaw) + np.array([x, y])
    return Shape(corners, np.array([x, y], dtype=np.float64))


def path_outline(path_xy: NDArray[np.float64], settings: ContactSettings = ContactSettings()) -> NDArray[np.float64]:
    """Points (K, 2) m on a robot's outline along a path (P, 2): its square heading along each step,
    and its turning circle at both ends, where it turns on the spot."""
    path = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
    square = _square(settings.half_side_m)
    out = []
    for k in range(len(path) - 1):
        d = path[k + 1] - path[k]
        out.append(_rotate(square, math.atan2(float(d[1]), float(d[0]))) + path[k + 1])
    ring = np.linspace(0.0, 2 * math.pi, 24, endpoint=False)
    circle = settings.turn_radius_m * np.stack([np.cos(ring), np.sin(ring)], axis=1)
    out += [circle + path[0], circle + path[-1]]
    return np.concatenate(out)


class ContactModel:
    """The objects of a scene a robot's body cannot enter, and the test whether it did.

    Parameters
    ----------
    scene : Scene
        Its ``objects`` (kind, pose, size, ``z_m``).
    settings : ContactSettings
    """

    def __init__(self, scene: Any, settings: ContactSettings = ContactSettings()) -> None:
        self.settings = settings
        #: (name, footprint, "bump" | "fall") of every object a robot cannot drive over or across
        self.blocking: list[tuple[str, Shape, str]] = [
            (o.name, object_shape(o), "fall" if o.kind == "hole" else "bump")
            for o in scene.objects if not self.drives_over(o)
        ]

    def drives_over(self, obj: Any) -> bool:
        """Whether one robot drives over (a raised object) or across (a pit) ``obj`` unhindered."""
        sx, sy, sz = obj.size_m
        if obj.kind == "hole":
            return bool(min(sx, sy) <= self.settings.gap_m)
        return bool(sz + float(getattr(obj, "z_m", 0.0)) <= self.settings.step_m)

    def touches(self, outline: NDArray[np.float64], others: Sequence[tuple[str, Shape]] = (),
                body: Shape | None = None) -> Contact | None:
        """The first thing a body's ``outline`` (K, 2) m touches: a blocking object, then another robot.

        Parameters
        ----------
        outline : ndarray, shape (K, 2)
            Points on the body's outline (:func:`body_outline`, :func:`path_outline`), m.
        others : sequence of (name, Shape)
            Other robots' bodies (:func:`body_shape`, or a disc).
        body : Shape, optional
            The body itself: then another robot's corner inside it counts too (squares that cross
            between the outline's samples).

        Returns
        -------
        Contact or None
        """
        pts = np.asarray(outline, dtype=np.float64).reshape(-1, 2)
        for name, shape, kind in self.blocking:
            d = float(shape.signed_distance(pts).min())
            if d < 0.0:
                return Contact(kind, name, -d)
        for name, shape in others:
            d = float(shape.signed_distance(pts).min())
            if body is not None and not shape.is_disc:
                d = min(d, float(body.signed_distance(shape.corners).min()))
            if d <= 0.0:
                return Contact("bump", name, -d)
        return None

    def at_pose(self, pose: tuple[float, float, float],
                others: Sequence[tuple[str, Shape]] = ()) -> Contact | None:
        """What the body square at ``pose`` (x_m, y_m, yaw_rad) touches, or None."""
        h = self.settings.half_side_m
        return self.touches(body_outline(pose, h), others, body_shape(pose, h))
