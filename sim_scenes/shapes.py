"""Footprints of scene objects on the floor: the convex polygon (or disc) each object covers.

The simulator's contact model (:mod:`.contact`), the truth (``triscan.tools.truth``) and the arena
generator measure distances and overlaps on these; map frame, metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

_EPS = 1e-9


def footprint(obj: Any) -> np.ndarray:
    """The four floor corners (4, 2) of a scene object's footprint, counter-clockwise, m (cylinders: their box)."""
    hx, hy = obj.size_m[0] / 2, obj.size_m[1] / 2
    c, s = math.cos(obj.yaw_rad), math.sin(obj.yaw_rad)
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return local @ np.array([[c, s], [-s, c]]) + [obj.x_m, obj.y_m]


@dataclass(frozen=True, eq=False)
class Shape:
    """A footprint on the floor: a convex polygon, or a disc (a cylinder).

    Attributes
    ----------
    corners : ndarray, shape (M, 2)
        Counter-clockwise corners, m (a disc: its bounding box).
    center : ndarray, shape (2,)
        Centre, m.
    radius_m : float or None
        The disc's radius; None for a polygon.
    """

    corners: np.ndarray
    center: np.ndarray
    radius_m: float | None = None

    @property
    def is_disc(self) -> bool:
        return self.radius_m is not None

    def signed_distance(self, pts: np.ndarray) -> np.ndarray:
        """Signed distance (N,) of floor points ``pts`` (N, 2) to the footprint's outline, m (< 0 inside)."""
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        if self.radius_m is not None:
            return np.asarray(np.linalg.norm(p - self.center, axis=1) - self.radius_m)
        a = self.corners
        b = np.roll(a, -1, axis=0)
        ab = b - a  # (M, 2)
        ap = p[:, None, :] - a[None, :, :]  # (N, M, 2)
        t = np.clip(np.einsum("nmk,mk->nm", ap, ab) / np.maximum(np.einsum("mk,mk->m", ab, ab), 1e-18), 0, 1)
        d = np.linalg.norm(ap - t[..., None] * ab[None], axis=2).min(axis=1)
        cross = ab[None, :, 0] * ap[..., 1] - ab[None, :, 1] * ap[..., 0]
        inside = (cross >= -_EPS).all(axis=1)
        return np.where(inside, -d, d)

    def contains(self, pts: np.ndarray, eps: float = _EPS) -> np.ndarray:
        """(N,) bool: floor points ``pts`` (N, 2) inside the closed footprint (within ``eps``)."""
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        if self.radius_m is not None:
            return np.asarray(np.sum((p - self.center) ** 2, axis=1) <= (self.radius_m + eps) ** 2)
        a = self.corners
        ab = np.roll(a, -1, axis=0) - a
        n = np.linalg.norm(ab, axis=1)
        cross = (ab[None, :, 0] * (p[:, None, 1] - a[None, :, 1]) - ab[None, :, 1] * (p[:, None, 0] - a[None, :, 0]))
        return np.asarray((cross >= -eps * n[None, :]).all(axis=1))


def object_shape(obj: Any) -> Shape:
    """The footprint of a scene object: a disc for a cylinder, its rectangle otherwise."""
    corners = footprint(obj)
    center = np.array([obj.x_m, obj.y_m], dtype=np.float64)
    if obj.kind == "cylinder":
        return Shape(corners, center, obj.size_m[0] / 2)
    return Shape(corners, center)
