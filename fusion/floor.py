"""The floor: a robust plane fit to map points (RANSAC, then a least-squares refit).

The floor is the large, near-horizontal plane near ``z = 0`` of the ``map`` frame. Candidate
planes are drawn from points near ``z = 0``, rejected when tilted more than ``max_tilt_rad`` or
offset more than ``max_offset_m``, scored on a subsample by their inliers' weight (voxel counts),
and the winner is refitted by least squares (SVD) on all its inliers, twice.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from triscan.protocol.checks import check_points

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FloorSettings:
    """How the floor is searched for.

    Attributes
    ----------
    inlier_m : float
        Distance to the plane within which a point belongs to the floor (m).
    max_tilt_rad : float
        Largest angle between the floor's normal and the map's +z (rad).
    max_offset_m : float
        Largest height of the floor at the map origin, and height band of the candidates (m).
    min_inlier_fraction : float
        Fewest floor points, as a fraction of all points (weighted by counts).
    min_inliers : int
        Fewest floor points (voxels).
    iterations : int
        RANSAC candidate planes.
    sample_size : int
        Points on which candidates are scored (the refit uses all of them).
    seed : int
        Seed of the random generator (the fit is deterministic).
    """

    inlier_m: float = 0.004
    max_tilt_rad: float = math.radians(10.0)
    max_offset_m: float = 0.05
    min_inlier_fraction: float = 0.05
    min_inliers: int = 50
    iterations: int = 256
    sample_size: int = 20000
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.inlier_m > 0:
            raise ValueError(f"inlier_m: expected > 0, got {self.inlier_m!r}")
        if not 0 < self.max_tilt_rad < math.pi / 2:
            raise ValueError(f"max_tilt_rad: expected in (0, pi/2), got {self.max_tilt_rad!r}")
        if not self.max_offset_m > 0:
            raise ValueError(f"max_offset_m: expected > 0, got {self.max_offset_m!r}")
        if not 0 <= self.min_inlier_fraction <= 1:
            raise ValueError(
                f"min_inlier_fraction: expected in [0, 1], got {self.min_inlier_fraction!r}"
            )
        for name in ("min_inliers", "iterations", "sample_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class FloorPlane:
    """The floor plane ``normal · p + offset_m = 0`` in the ``map`` frame.

    Attributes
    ----------
    normal : NDArray[np.float64]
        Unit normal, shape (3,), pointing up (+z component > 0).
    offset_m : float
        Plane offset (m): the signed height of a point is ``normal · p + offset_m``.
    inliers : NDArray[np.bool_]
        Shape (M,): which input points lie on the floor.
    rms_m : float
        RMS distance of the inliers to the plane (m).
    """

    normal: NDArray[np.float64]
    offset_m: float
    inliers: NDArray[np.bool_]
    rms_m: float

    def height_m(self, points_map: ArrayLike) -> NDArray[np.float64]:
        """Signed height above the floor (m), shape (M,), of points shape (M, 3) in ``map``."""
        p = check_points(points_map, "points_map")
        return p @ self.normal + self.offset_m

    @property
    def tilt_rad(self) -> float:
        """Angle between the floor normal and the map's +z (rad)."""
        return float(math.acos(min(1.0, abs(float(self.normal[2])))))

    def floor2map(self) -> NDArray[np.float64]:
        """Rotation, shape (3, 3), from a floor-aligned frame (z along the normal) to ``map`` (read only).

        The floor frame's x axis is the map's x projected on the floor, so for a level floor
        it is the identity.
        """
        cached = self.__dict__.get("_floor2map")
        if cached is not None:  # a summary asks for it at every obstacle and gateway (~70 times)
            return cached
        z = self.normal
        x = np.array([1.0, 0.0, 0.0]) - z[0] * z
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        r = np.stack([x, y, z], axis=1)
        r.setflags(write=False)
        object.__setattr__(self, "_floor2map", r)  # frozen: the plane's own rotation, kept (read only)
        return r


def _refit(p: NDArray[np.float64], w: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """Weighted least-squares plane through points (M, 3) with weights (M,)."""
    c = np.dot(w, p) / w.sum()
    q = p - c
    cov = np.dot((q * w[:, None]).T, q)  # (3, 3) weighted scatter
    _, vecs = np.linalg.eigh(cov)
    n = vecs[:, 0]  # the direction of least spread
    if n[2] < 0:
        n = -n
    return n, float(-n @ c)


def fit_floor(
    points_map: ArrayLike,
    counts: ArrayLike | None = None,
    settings: FloorSettings | None = None,
) -> FloorPlane:
    """Fit the floor plane to map points.

    Parameters
    ----------
    points_map : ArrayLike
        Points (or voxel centroids) in ``map``, shape (M, 3), metres.
    counts : ArrayLike | None
        Raw points behind each voxel, shape (M,); weights of the fit (ones when None).
    settings : FloorSettings | None
        Search parameters (defaults when None).

    Returns
    -------
    FloorPlane

    Raises
    ------
    ValueError
        When the input is malformed, or no near-horizontal plane near z = 0 has enough inliers.
    """
    s = settings or FloorSettings()
    p = check_points(points_map, "points_map")
    m = len(p)
    if counts is None:
        w = np.ones(m)
    else:
        w = np.asarray(counts, dtype=np.float64)
        if w.shape != (m,):
            raise ValueError(f"counts: expected shape ({m},), got {w.shape}")
        if np.any(w < 0) or not np.all(np.isfinite(w)):
            raise ValueError("counts: expected finite counts >= 0")
    if m < 3:
        raise ValueError(f"no floor: expected at least 3 points, got {m}")
    rng = np.random.default_rng(s.seed)
    near = np.flatnonzero(np.abs(p[:, 2]) <= s.max_offset_m)
    if len(near) < 3:
        raise ValueError(
            f"no floor: {len(near)} points within {s.max_offset_m * 1e3:.0f} mm of z = 0"
        )
    sample = rng.choice(m, size=min(m, s.sample_size), replace=False)
    ps = p[sample]
    tri = p[near[rng.integers(0, len(near), size=(s.iterations, 3))]]  # (K, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-12
    n[ok] /= norm[ok, None]
    n *= np.where(n[:, 2] < 0, -1.0, 1.0)[:, None]
    d = -np.einsum("kj,kj->k", n, tri[:, 0])
    # Level candidates through single points as well: with a tight tilt limit (robots on a level
    # floor) few random triples of a sparse scan pass it, and a level plane is the floor's prior.
    lev = p[near[rng.integers(0, len(near), size=max(32, s.iterations // 4))]]
    n = np.vstack([n, np.tile([0.0, 0.0, 1.0], (len(lev), 1))])
    d = np.concatenate([d, -lev[:, 2]])
    ok = np.concatenate([ok, np.ones(len(lev), dtype=bool)])
    ok &= n[:, 2] >= math.cos(s.max_tilt_rad)
    ok &= np.abs(d) <= s.max_offset_m
    if not ok.any():
        raise ValueError(
            "no floor: no candidate plane within "
            f"{math.degrees(s.max_tilt_rad):.0f} deg of level and {s.max_offset_m * 1e3:.0f} mm of z = 0"
        )
    n, d = n[ok], d[ok]
    dist = np.abs(np.dot(ps, np.ascontiguousarray(n.T)) + d)  # (S, K)
    # Score by voxels, not by the raw points behind them: a surface near a camera gathers many
    # more points per voxel than the far floor, and a dense step top would outvote the floor.
    score = (dist <= s.inlier_m).sum(axis=0)
    best = int(np.argmax(score))
    return _settle(p, w, n[best], float(d[best]), s)


def refine_floor(
    points_map: ArrayLike,
    counts: ArrayLike | None,
    previous: FloorPlane,
    settings: FloorSettings | None = None,
) -> FloorPlane:
    """The floor plane refitted from ``previous`` (the map's points moved a little: new corrections).

    The least-squares refits of :func:`fit_floor` started from the last plane instead of the best of
    its random candidates, with the same checks; about 20× cheaper than the search. Where the floor
    moved farther than ``inlier_m`` — its inliers fall below ``_KEPT_INLIERS`` of the share of the
    points the previous plane held — or the plane fails the checks, it raises: call
    :func:`fit_floor` then.

    Parameters
    ----------
    points_map, counts, settings
        As :func:`fit_floor`.
    previous : FloorPlane
        The plane of the map before its points moved.

    Raises
    ------
    ValueError
        When the input is malformed, or the refitted plane fails :func:`fit_floor`'s checks.
    """
    s = settings or FloorSettings()
    p = check_points(points_map, "points_map")
    w = np.ones(len(p)) if counts is None else np.asarray(counts, dtype=np.float64)
    if w.shape != (len(p),):
        raise ValueError(f"counts: expected shape ({len(p)},), got {w.shape}")
    plane = _settle(p, w, np.asarray(previous.normal, dtype=np.float64), float(previous.offset_m), s)
    share, before = float(plane.inliers.mean()), float(previous.inliers.mean()) if previous.inliers.size else 0.0
    if share < _KEPT_INLIERS * before:
        raise ValueError(f"floor moved: {share:.1%} of the points on the refitted plane, {before:.1%} before")
    return plane


#: a refitted floor (:func:`refine_floor`) must hold at least this share of the points' fraction its
#: previous plane held, else the floor is searched for again
_KEPT_INLIERS = 0.9


def _settle(p: NDArray[np.float64], w: NDArray[np.float64], normal: NDArray[np.float64], offset: float,
            s: FloorSettings) -> FloorPlane:
    """Refine a candidate floor plane on its inliers (twice) and check it (:func:`fit_floor`)."""
    for _ in range(2):
        inl = np.abs(p @ normal + offset) <= s.inlier_m
        if inl.sum() < 3:
            break
        normal, offset = _refit(p[inl], np.ones(int(inl.sum())))  # voxels, not raw points: see the score
    inl = np.abs(p @ normal + offset) <= s.inlier_m
    n_in, w_in = int(inl.sum()), float(w[inl].sum())
    need = max(float(s.min_inliers), s.min_inlier_fraction * float(w.sum()))
    if n_in < s.min_inliers or w_in < need:
        raise ValueError(
            f"no floor: best plane has {n_in} inlier points (weight {w_in:.0f}), "
            f"expected at least {need:.0f}"
        )
    tilt = math.acos(min(1.0, float(normal[2])))
    if tilt > s.max_tilt_rad or abs(offset) > s.max_offset_m:
        raise ValueError(
            f"no floor: refitted plane tilted {math.degrees(tilt):.1f} deg at offset "
            f"{offset * 1e3:.1f} mm, outside the limits"
        )
    rms = float(np.sqrt(np.mean((p[inl] @ normal + offset) ** 2)))
    log.debug("floor: normal %s offset %.4f m, %d inliers, rms %.4f m", normal, offset, n_in, rms)
    return FloorPlane(normal=normal, offset_m=offset, inliers=inl, rms_m=rms)


@dataclass(frozen=True)
class FloorFit:
    """A map's floor plane and what it was fitted to: a summary keeps it until the map changes enough.

    Attributes
    ----------
    plane : FloorPlane | None
        The plane (None: none fitted yet).
    corrections_version : int
        The version of the robots' corrections the fit saw (-1: none).
    voxels : int
        How many voxels the map had then.
    """

    plane: FloorPlane | None = None
    corrections_version: int = -1
    voxels: int = 0


def floor_of_map(points_map: NDArray[np.float64], counts: NDArray, last: FloorFit, corrections_version: int,
                 settings: FloorSettings, refit_growth: float, fit_voxels: int) -> FloorFit:
    """The floor of a fused map (voxel centroids (M, 3) m, counts (M,)): ``last`` while the
    corrections are those it saw and the map is within ``refit_growth`` (a fraction) of its size then;
    refitted from ``last``'s plane (:func:`refine_floor`) after new corrections moved the points a
    little; searched for again (:func:`fit_floor`) when the map grew or shrank more, or the refit
    fails. Fitted to an even subsample of at most about ``fit_voxels`` voxels.

    Raises
    ------
    ValueError
        When no floor is found (:func:`fit_floor`).
    """
    m = len(points_map)
    grown = not (1 - refit_growth) * last.voxels <= m <= (1 + refit_growth) * last.voxels
    if last.plane is not None and last.corrections_version == corrections_version and not grown:
        return last
    step = max(1, m // fit_voxels)
    c, n = points_map[::step], counts[::step]
    plane = None
    if last.plane is not None and not grown:  # new corrections moved the points a little
        try:
            plane = refine_floor(c, n, last.plane, settings)
        except ValueError:  # the floor moved farther: search again
            pass
    return FloorFit(plane if plane is not None else fit_floor(c, n, settings), corrections_version, m)
