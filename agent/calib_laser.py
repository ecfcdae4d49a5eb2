"""Laser-plane calibration of the scanner (paper section III-C and its generalisation), pure functions.

Two ways, each returning a frozen result with its residuals and one-sigma uncertainties, and each
refusing (:class:`~triscan.agent.calib_common.CalibrationError`, saying what to do) when its data
cannot support it:

- :func:`fit_two_distance`, the paper's method: equation (4), ``D = f·d / (f·tan θ + u)``,
  rearranged as ``u = (f·d)·(1/D) − f·tan θ``, is linear in ``1/D``; the image offset ``u`` of
  the stripe on a flat target at two (or more) distances gives ``f·d`` and ``f·tan θ`` and,
  with f known, the baseline d and the tilt θ.
- :func:`fit_laser_plane`, the general method: stripe pixels on a flat target at ≥ 3 known
  distances are triangulated against the *target* plane (ray ∩ target plane), and a plane is
  fitted to those points with RANSAC (:func:`fit_plane_ransac`) and a least-squares refit on
  the inliers.

With the stripe geometry helpers :func:`stripe_image_offset`, :func:`stripe_on_target` and
:func:`plane_to_baseline_tilt`. Frames follow REP 103 (camera optical frame). SI units
throughout; no file or device I/O.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from triscan.agent.calib_common import CalibrationError
from triscan.agent.optics import CameraModel, LaserPlane
from triscan.protocol.checks import check_finite, check_points, check_uv

log = logging.getLogger(__name__)

__all__ = [
    "PlaneFit",
    "PlaneFitSettings",
    "TargetView",
    "TwoDistanceFit",
    "fit_laser_plane",
    "fit_plane_ransac",
    "fit_two_distance",
    "plane_to_baseline_tilt",
    "stripe_image_offset",
    "stripe_on_target",
]


# --- stripe geometry helpers ------------------------------------------------------------------


def stripe_image_offset(camera: CameraModel, uv: np.ndarray) -> np.ndarray:
    """Normalised image offset ``u/f`` of stripe pixels below the principal point (distortion removed).

    Parameters
    ----------
    camera : CameraModel
    uv : ndarray, shape (N, 2)
        Stripe pixels ``(column, row)``.

    Returns
    -------
    ndarray, shape (N,)
        ``y/z`` of each pixel's viewing ray (dimensionless, + downwards); multiply by the focal
        length f in metres to get the paper's ``u`` in metres.
    """
    return camera.pixels_to_rays(uv)[:, 1]


def stripe_on_target(
    camera: CameraModel, plane_cam: LaserPlane, target_cam: LaserPlane, n: int = 0
) -> np.ndarray:
    """The pixels where the laser plane meets a flat target, one per image column.

    Used to predict a stripe (tests, benchmarks, residual plots). For each column the viewing
    rays of a few rows are intersected exactly via the ideal (undistorted) normalised
    coordinates, then distortion is applied by projecting the 3-D point.

    Parameters
    ----------
    camera : CameraModel
    plane_cam, target_cam : LaserPlane
        The laser plane and the target's plane, both in the camera optical frame.
    n : int
        Number of samples across the image; 0 means one per pixel column.

    Returns
    -------
    ndarray, shape (M, 2)
        ``(column, row)`` inside the image, px; M may be 0 when the line is out of view.
    """
    # The line L = laser ∩ target: direction = n1 × n2, a point from the 2x2 system.
    n1, n2 = plane_cam.normal, target_cam.normal
    direction = np.cross(n1, n2)
    if np.linalg.norm(direction) < 1e-9:
        return np.empty((0, 2))
    A = np.vstack([n1, n2, direction])
    p0 = np.linalg.solve(A, np.array([plane_cam.offset_m, target_cam.offset_m, 0.0]))
    direction = direction / np.linalg.norm(direction)
    # Sample the line over a wide parameter range and keep what projects into the image.
    depth = max(abs(float(p0[2])), 1e-3)
    half = 4.0 * depth
    m = n if n > 0 else 4 * camera.width_px
    s = np.linspace(-half, half, m)
    P = p0[None, :] + s[:, None] * direction[None, :]
    P = P[P[:, 2] > 1e-6]
    uv = camera.project(P)
    ok = (
        np.isfinite(uv).all(axis=1)
        & (uv[:, 0] >= 0) & (uv[:, 0] <= camera.width_px - 1)
        & (uv[:, 1] >= 0) & (uv[:, 1] <= camera.height_px - 1)
    )
    uv = uv[ok]
    if n == 0 and len(uv) > 1:
        # Resample to integer columns (the extractor's output) by interpolating the row.
        order = np.argsort(uv[:, 0])
        cu, cv = uv[order, 0], uv[order, 1]
        cols = np.arange(math.ceil(cu[0]), math.floor(cu[-1]) + 1, dtype=np.float64)
        uv = np.column_stack([cols, np.interp(cols, cu, cv)])
    return uv


def plane_to_baseline_tilt(plane_cam: LaserPlane) -> tuple[float, float, float]:
    """The paper's parameters of a laser plane in the camera optical frame.

    The plane ``n · X = o`` meets the camera's y axis at ``y_L = o / n_y`` (the laser exit's
    signed offset: + below the camera, front mounting; − above, rear), its tilt is
    ``θ = atan2(n_z, n_y)`` (+ up) and its roll about the optical axis ``asin(n_x)``.

    Returns
    -------
    laser_offset_m, tilt_rad, roll_rad : float
        ``y_L`` (m, signed; the baseline d is its magnitude), θ, roll.

    Raises
    ------
    ValueError
        If the plane is (nearly) parallel to the camera's y axis (not a triangulation plane).
    """
    n = plane_cam.normal
    if n[1] < 0:
        n = -n
        o = -plane_cam.offset_m
    else:
        o = plane_cam.offset_m
    if n[1] < 1e-6:
        raise ValueError(f"laser plane: expected a normal with a y component, got {n.tolist()}")
    return float(o / n[1]), math.atan2(n[2], n[1]), math.asin(float(np.clip(n[0], -1.0, 1.0)))


# --- two-distance fit (paper equation (4)) ------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TwoDistanceFit:
    """Result of :func:`fit_two_distance` (the paper's calibration of equation (4)).

    Attributes
    ----------
    laser_offset_m : float
        Signed laser exit offset ``y_L`` in the camera frame (+ below, front mounting).
    baseline_m, tilt_rad : float
        d = |y_L| and θ (+ up).
    f_d_m2, f_tan_m : float
        The two unknowns of equation (4): ``f·y_L`` (m²) and ``f·tan θ`` (m).
    focal_m : float
        The focal length used (1.0 when working in normalised coordinates).
    baseline_std_m, tilt_std_rad : float
        One-sigma uncertainties (NaN with exactly one sample per distance).
    distances_m, u_m, residual_m : ndarray, shape (N,)
        The samples: target distance, image offset and its residual ``u − model``, metres.
    """

    laser_offset_m: float
    baseline_m: float
    tilt_rad: float
    f_d_m2: float
    f_tan_m: float
    focal_m: float
    baseline_std_m: float
    tilt_std_rad: float
    distances_m: np.ndarray = field(repr=False)
    u_m: np.ndarray = field(repr=False)
    residual_m: np.ndarray = field(repr=False)

    def plane_cam(self) -> LaserPlane:
        """The fitted laser plane in the camera optical frame (no roll)."""
        n = np.array([0.0, math.cos(self.tilt_rad), math.sin(self.tilt_rad)])
        return LaserPlane(n, n[1] * self.laser_offset_m)


def fit_two_distance(
    distances_m: np.ndarray,
    u_m: np.ndarray,
    focal_m: float,
    *,
    min_span_m: float = 0.150,
    min_near_far_ratio: float = 2.0,
) -> TwoDistanceFit:
    """Fit the two unknowns of equation (4) from stripe offsets at known target distances.

    ``u = (f·y_L)·(1/D) − f·tan θ`` is a line in ``1/D``; two distinct distances determine it
    (the paper: 80 and 400 mm; here ≈100 and 400 mm since D_min ≈ 85 mm), more are fitted by
    least squares. Several samples per distance (e.g. one per image column) are welcome: their
    scatter gives the uncertainties.

    Parameters
    ----------
    distances_m : ndarray, shape (N,)
        Distance of the flat target along the optical axis for each sample, metres.
    u_m : ndarray, shape (N,)
        Image-plane offset of the stripe below the image centre line, metres (+ down), i.e.
        ``f`` × the normalised offset of :func:`stripe_image_offset`.
    focal_m : float
        f, metres (pass 1.0 with normalised offsets).
    min_span_m : float
        Least difference between the nearest and farthest distance.
    min_near_far_ratio : float
        Least ratio far/near (what conditions ``1/D``).

    Raises
    ------
    CalibrationError
        Fewer than two distinct distances, or too little spread between them.
    """
    D = np.asarray(distances_m, dtype=np.float64).ravel()
    u = np.asarray(u_m, dtype=np.float64).ravel()
    if D.shape != u.shape:
        raise ValueError(f"distances_m and u_m: expected equal shapes, got {D.shape} and {u.shape}")
    f = check_finite("focal_m", focal_m, positive=True)
    ok = np.isfinite(D) & np.isfinite(u)
    D, u = D[ok], u[ok]
    if np.any(D <= 0):
        raise ValueError(f"distances_m: expected > 0, got min {D.min()}")
    distinct = np.unique(np.round(D, 4))
    if distinct.size < 2:
        raise CalibrationError(
            "laser", f"stripe seen at {distinct.size} target distance(s)",
            "place the flat target at two distances, near (~100 mm) and far (~400 mm)",
        )
    near, far = float(distinct[0]), float(distinct[-1])
    if far - near < min_span_m or far / near < min_near_far_ratio:
        raise CalibrationError(
            "laser",
            f"targets at {near * 1e3:.0f} and {far * 1e3:.0f} mm span {1e3 * (far - near):.0f} mm "
            f"(ratio {far / near:.2f})",
            f"move the far target farther: need a span >= {min_span_m * 1e3:.0f} mm and far/near >= "
            f"{min_near_far_ratio:.1f}",
        )
    A = np.column_stack([1.0 / D, -np.ones_like(D)])
    coef, *_ = np.linalg.lstsq(A, u, rcond=None)
    f_yl, f_tan = float(coef[0]), float(coef[1])
    residual = u - A @ coef
    dof = len(u) - 2
    y_l, tilt = f_yl / f, math.atan(f_tan / f)
    if dof > 0:
        s2 = float(residual @ residual) / dof
        cov = s2 * np.linalg.inv(A.T @ A)
        baseline_std = math.sqrt(cov[0, 0]) / f
        tilt_std = math.sqrt(cov[1, 1]) / f * math.cos(tilt) ** 2
    else:
        baseline_std = tilt_std = math.nan
    log.info("two-distance fit: d %.3f mm, tilt %+.3f deg from %d samples at %d distances",
             abs(y_l) * 1e3, math.degrees(tilt), len(u), distinct.size)
    return TwoDistanceFit(y_l, abs(y_l), tilt, f_yl, f_tan, f, baseline_std, tilt_std, D, u, residual)


# --- general plane fit ---------------------------------------------------------------------------


@dataclass(frozen=True)
class PlaneFitSettings:
    """Settings of :func:`fit_laser_plane`.

    Attributes
    ----------
    min_distances : int
        Fewest distinct target distances.
    min_span_m : float
        Least spread between the nearest and farthest target, metres.
    ransac_threshold_m : float
        Inlier band around a candidate plane, metres.
    ransac_iterations : int
    max_rms_m : float
        Largest RMS of the inliers' distances from the fitted plane, metres.
    min_inlier_fraction : float
        Least share of points that must agree with the plane.
    seed : int
        RANSAC's random generator seed (a fit is reproducible).
    """

    min_distances: int = 3
    min_span_m: float = 0.150
    ransac_threshold_m: float = 2.0e-3
    ransac_iterations: int = 300
    max_rms_m: float = 0.5e-3
    min_inlier_fraction: float = 0.6
    seed: int = 0

    def __post_init__(self) -> None:
        if self.min_distances < 2:
            raise ValueError(f"min_distances: expected >= 2, got {self.min_distances}")
        for name in ("min_span_m", "ransac_threshold_m", "max_rms_m"):
            check_finite(name, getattr(self, name), positive=True)
        if self.ransac_iterations < 1:
            raise ValueError(f"ransac_iterations: expected >= 1, got {self.ransac_iterations}")
        if not 0 < self.min_inlier_fraction <= 1:
            raise ValueError(f"min_inlier_fraction: expected in (0, 1], got {self.min_inlier_fraction}")


@dataclass(frozen=True, eq=False)
class TargetView:
    """One view of a flat target for the plane fit.

    Attributes
    ----------
    target_cam : LaserPlane
        The target's plane in the camera optical frame (``LaserPlane`` is just ``n·X = o``);
        a target facing the camera at distance D is ``LaserPlane((0, 0, 1), D)``.
    uv : ndarray, shape (N, 2)
        Stripe pixels ``(column, row)`` on the target.
    """

    target_cam: LaserPlane
    uv: np.ndarray

    @classmethod
    def facing(cls, distance_m: float, uv: np.ndarray) -> TargetView:
        """A target perpendicular to the optical axis at ``distance_m``."""
        return cls(LaserPlane(np.array([0.0, 0.0, 1.0]), check_finite("distance_m", distance_m, positive=True)),
                   check_uv(uv))

    @property
    def distance_m(self) -> float:
        """Distance of the target plane from the camera's optical centre, metres."""
        return abs(self.target_cam.offset_m)


@dataclass(frozen=True, eq=False)
class PlaneFit:
    """Result of :func:`fit_laser_plane`.

    Attributes
    ----------
    plane_cam : LaserPlane
        The laser plane in the camera optical frame.
    laser_offset_m, baseline_m, tilt_rad, roll_rad : float
        From :func:`plane_to_baseline_tilt`.
    rms_m : float
        RMS distance of the inliers from the plane, metres.
    inlier_fraction : float
    baseline_std_m, tilt_std_rad, offset_std_m : float
        One-sigma uncertainties from the least-squares covariance.
    points_cam : ndarray, shape (N, 3)
        The triangulated target points, metres.
    residual_m : ndarray, shape (N,)
        Their signed distances from the fitted plane, metres.
    inliers : ndarray, shape (N,), bool
    distance_m : ndarray, shape (N,)
        Target distance of each point, metres.
    """

    plane_cam: LaserPlane
    laser_offset_m: float
    baseline_m: float
    tilt_rad: float
    roll_rad: float
    rms_m: float
    inlier_fraction: float
    baseline_std_m: float
    tilt_std_rad: float
    offset_std_m: float
    points_cam: np.ndarray = field(repr=False)
    residual_m: np.ndarray = field(repr=False)
    inliers: np.ndarray = field(repr=False)
    distance_m: np.ndarray = field(repr=False)


def _plane_lsq(P: np.ndarray) -> LaserPlane:
    """Total least-squares plane through points (N, 3): normal = smallest singular vector."""
    c = P.mean(axis=0)
    _, _, vt = np.linalg.svd(P - c, full_matrices=False)
    n = vt[-1]
    if n[1] < 0:
        n = -n
    return LaserPlane(n, float(n @ c))


def fit_plane_ransac(
    points: np.ndarray, threshold_m: float, iterations: int = 300, seed: int = 0
) -> tuple[LaserPlane, np.ndarray]:
    """Robust plane: RANSAC on 3-point samples, then a least-squares refit on the inliers.

    Parameters
    ----------
    points : ndarray, shape (N, 3)
        Metres, N >= 3.
    threshold_m : float
        Inlier band, metres.
    iterations : int
    seed : int

    Returns
    -------
    plane : LaserPlane
        Normal with ``n_y >= 0``.
    inliers : ndarray, shape (N,), bool
    """
    P = check_points(points, finite=False)
    P = P[np.isfinite(P).all(axis=1)] if not np.isfinite(P).all() else P
    if len(P) < 3:
        raise ValueError(f"points: expected >= 3 finite points, got {len(P)}")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(P), size=(iterations, 3))
    a, b, c = P[idx[:, 0]], P[idx[:, 1]], P[idx[:, 2]]
    n = np.cross(b - a, c - a)
    norm = np.linalg.norm(n, axis=1)
    good = norm > 1e-12
    n, a = n[good] / norm[good, None], a[good]
    if len(n) == 0:
        raise ValueError("points: expected points spanning a plane, got collinear or repeated points")
    o = np.einsum("ij,ij->i", n, a)
    # Score all candidates at once in chunks (N x iterations can be large).
    best_count, best = -1, 0
    for start in range(0, len(n), 64):
        d = np.abs(P @ n[start:start + 64].T - o[start:start + 64])
        counts = (d < threshold_m).sum(axis=0)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best_count, best = int(counts[k]), start + k
    inliers = np.abs(P @ n[best] - o[best]) < threshold_m
    plane = _plane_lsq(P[inliers])
    for _ in range(2):  # refit until the inlier set settles
        new = np.abs(plane.signed_distance(P)) < threshold_m
        if new.sum() < 3 or np.array_equal(new, inliers):
            break
        inliers = new
        plane = _plane_lsq(P[inliers])
    return plane, inliers


def fit_laser_plane(
    camera: CameraModel, views: Sequence[TargetView], settings: PlaneFitSettings = PlaneFitSettings()
) -> PlaneFit:
    """Fit the laser plane from the stripe on a flat target at several known distances.

    Each stripe pixel's viewing ray is intersected with its view's target plane; the points all
    lie on the laser plane, which is fitted robustly (:func:`fit_plane_ransac`).

    Parameters
    ----------
    camera : CameraModel
        Calibrated intrinsics.
    views : sequence of TargetView
    settings : PlaneFitSettings

    Raises
    ------
    CalibrationError
        Too few distances, too little spread, too few inliers or too large a residual.
    """
    pts, dist = [], []
    for v in views:
        uv = check_uv(v.uv)
        uv = uv[np.isfinite(uv).all(axis=1)]
        if len(uv) == 0:
            continue
        rays = camera.pixels_to_rays(uv)
        denom = rays @ v.target_cam.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = v.target_cam.offset_m / denom
        P = rays * t[:, None]
        P = P[np.isfinite(P).all(axis=1) & (t > 0)]
        pts.append(P)
        dist.append(np.full(len(P), v.distance_m))
        log.info("target at %.1f mm: %d stripe points", v.distance_m * 1e3, len(P))
    distances = np.unique(np.round([d[0] for d in dist if len(d)], 4))
    need = (
        f"need >= {settings.min_distances} target distances spanning >= {settings.min_span_m * 1e3:.0f} mm"
    )
    if distances.size < settings.min_distances:
        raise CalibrationError(
            "laser", f"stripe seen on the target at {distances.size} distance(s)",
            f"{need}: add target positions (the stripe must be in view at each)",
        )
    span = float(distances[-1] - distances[0])
    if span < settings.min_span_m:
        raise CalibrationError(
            "laser", f"target distances {distances[0] * 1e3:.0f} .. {distances[-1] * 1e3:.0f} mm span "
            f"{span * 1e3:.0f} mm", f"{need}: move the far target farther",
        )
    P = np.vstack(pts)
    D = np.concatenate(dist)
    plane, inliers = fit_plane_ransac(P, settings.ransac_threshold_m, settings.ransac_iterations, settings.seed)
    residual = plane.signed_distance(P)
    frac = float(inliers.mean())
    rms = float(np.sqrt(np.mean(residual[inliers] ** 2)))
    if frac < settings.min_inlier_fraction:
        raise CalibrationError(
            "laser", f"only {frac:.0%} of {len(P)} stripe points lie within "
            f"{settings.ransac_threshold_m * 1e3:.2f} mm of one plane",
            "check that the target is flat and its distances are right, and that no other light "
            "or reflection is taken for the stripe",
        )
    if rms > settings.max_rms_m:
        raise CalibrationError(
            "laser", f"plane residual RMS {rms * 1e3:.3f} mm > {settings.max_rms_m * 1e3:.3f} mm",
            "check the target distances and flatness, and the camera intrinsics (--calibration from the "
            "intrinsics step)",
        )
    y_l, tilt, roll = plane_to_baseline_tilt(plane)
    # Covariance of (roll, tilt, offset) with n = (sin a, cos a cos t, cos a sin t).
    Pi = P[inliers]
    ca, sa, ct, st = math.cos(roll), math.sin(roll), math.cos(tilt), math.sin(tilt)
    J = np.column_stack([
        Pi @ np.array([ca, -sa * ct, -sa * st]),
        Pi @ np.array([0.0, -ca * st, ca * ct]),
        -np.ones(len(Pi)),
    ])
    dof = max(len(Pi) - 3, 1)
    cov = float(residual[inliers] @ residual[inliers]) / dof * np.linalg.pinv(J.T @ J)
    # y_L = o / (cos a cos t): propagate through (a, t, o) at the fitted values.
    o = plane.offset_m
    g = np.array([o * sa / (ca**2 * ct), o * st / (ca * ct**2), 1.0 / (ca * ct)])
    y_std = math.sqrt(max(float(g @ cov @ g), 0.0))
    log.info("plane fit: d %.3f mm, tilt %+.3f deg, roll %+.3f deg, RMS %.3f mm, %.0f%% inliers",
             abs(y_l) * 1e3, math.degrees(tilt), math.degrees(roll), rms * 1e3, 100 * frac)
    return PlaneFit(plane, y_l, abs(y_l), tilt, roll, rms, frac, y_std, math.sqrt(max(cov[1, 1], 0.0)),
                    math.sqrt(max(cov[2, 2], 0.0)), P, residual, inliers, D)
