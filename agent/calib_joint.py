"""Joint calibration of the rear scanner's bending joint, pure functions.

:func:`fit_joint`: a sweep of the bending joint against a flat wall at a known distance; the
encoder zero error (and, with walls at ≥ 2 distances, the hinge offset) by Gauss–Newton least
squares of the points' distances from the wall, with Huber weights. It returns a frozen
:class:`JointFit` with residuals and one-sigma uncertainties, or refuses
(:class:`~triscan.agent.calib_common.CalibrationError`, saying what to do) when the sweep cannot
support it. :func:`cam2base_corrected` is the camera-to-base transform with the fitted
corrections applied, as the calibration file uses it.

Frames follow REP 103: the camera optical frame (x right, y down, z forward) and base_link.
SI units throughout; no file or device I/O.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from triscan.agent.calib_common import CalibrationError
from triscan.agent.kinematics import RobotBody, cam2joint, make_transform, rot_y
from triscan.agent.optics import LaserPlane, ScannerGeometry
from triscan.protocol.checks import check_finite, check_points
from triscan.protocol.geometry import transform_points

log = logging.getLogger(__name__)

__all__ = [
    "JointFit",
    "JointFitSettings",
    "SweepSample",
    "cam2base_corrected",
    "fit_joint",
    "wall_plane_base",
]


def cam2base_corrected(
    geometry: ScannerGeometry,
    joint_rad: float,
    joint_offset_rad: float = 0.0,
    hinge_offset_m: np.ndarray | Sequence[float] = (0.0, 0.0),
    body: RobotBody = RobotBody(),
) -> np.ndarray:
    """Rear camera to base_link with a calibrated joint: (4, 4).

    The true joint angle is ``joint_rad - joint_offset_rad``: the offset is the encoder's zero
    error, what it reads when the joint is truly at zero (the agent's convention: it commands
    ``q + offset`` to reach ``q``); the hinge axis sits ``hinge_offset_m = (Δx, Δz)`` (base_link,
    metres) from the nominal ``body.hinge_base`` while the camera's mounting at zero angle is
    unchanged. The
    joint range is not checked (a reading at the end stop corrected by an offset may pass it).
    """
    dx, dz = _hinge2(hinge_offset_m)
    b = replace(body, hinge_inset_m=body.hinge_inset_m + dx, hinge_height_m=body.hinge_height_m + dz)
    q = check_finite("joint_rad", joint_rad) - check_finite("joint_offset_rad", joint_offset_rad)
    return make_transform(rot_y(q), b.hinge_base) @ cam2joint(geometry, b)


def _hinge2(hinge_offset_m: np.ndarray | Sequence[float]) -> tuple[float, float]:
    h = np.asarray(hinge_offset_m, dtype=np.float64).ravel()
    if h.shape != (2,) or not np.all(np.isfinite(h)):
        raise ValueError(f"hinge_offset_m: expected (dx, dz) finite metres, shape (2,), got {h.tolist()}")
    return float(h[0]), float(h[1])


def wall_plane_base(distance_m: float, geometry: ScannerGeometry, body: RobotBody = RobotBody()) -> LaserPlane:
    """A wall facing the scanner's face at ``distance_m`` from it, as a plane in base_link."""
    D = check_finite("distance_m", distance_m, positive=True)
    if geometry.mount == "rear":
        return LaserPlane(np.array([-1.0, 0.0, 0.0]), body.cube_m / 2 + D)
    return LaserPlane(np.array([1.0, 0.0, 0.0]), body.cube_m / 2 + D)


@dataclass(frozen=True, eq=False)
class SweepSample:
    """One step of a joint sweep.

    Attributes
    ----------
    joint_rad : float
        The encoder's reading.
    points_cam : ndarray, shape (N, 3)
        Stripe points triangulated with the calibrated camera and laser plane, camera frame, m.
    wall_base : LaserPlane
        The wall the stripe lies on, in base_link (:func:`wall_plane_base`).
    """

    joint_rad: float
    points_cam: np.ndarray
    wall_base: LaserPlane


@dataclass(frozen=True)
class JointFitSettings:
    """Settings of :func:`fit_joint`.

    Attributes
    ----------
    fit_hinge : bool
        Also fit the hinge offset (Δx, Δz); needs walls at >= 2 distances.
    min_samples : int
        Fewest sweep steps with a stripe.
    min_span_rad : float
        Least range of joint angles covered.
    huber_m : float
        Huber threshold of the robust weights, metres.
    max_rms_m : float
        Largest RMS residual accepted, metres.
    max_correlation : float
        Largest |correlation| between fitted parameters before refusing as inseparable.
    gate_m : float
        Points farther than this from their wall with the nominal joint are dropped before the
        fit (the stripe on the floor or another object), metres.
    floor_margin_m : float
        Points lower than this above the floor (base_link z, nominal joint) are dropped: where
        the beam meets the floor near the wall's foot, the floor's stripe lies as close to the
        wall plane as the wall's own, metres.
    """

    fit_hinge: bool = False
    min_samples: int = 5
    min_span_rad: float = math.radians(15.0)
    huber_m: float = 1.0e-3
    max_rms_m: float = 2.0e-3
    max_correlation: float = 0.995
    gate_m: float = 0.015
    floor_margin_m: float = 0.008


@dataclass(frozen=True, eq=False)
class JointFit:
    """Result of :func:`fit_joint`.

    Attributes
    ----------
    joint_offset_rad : float
        Encoder zero error: the true angle is the reading minus this.
    hinge_offset_m : ndarray, shape (2,)
        (Δx, Δz) of the hinge axis in base_link, metres (zeros unless fitted).
    joint_offset_std_rad : float
    hinge_offset_std_m : ndarray, shape (2,)
        One-sigma uncertainties (NaN where not fitted).
    rms_m : float
        RMS distance of the swept points from the wall after the fit, metres.
    rms_before_m : float
        The same with the nominal joint (no offsets), metres.
    joint_rad : ndarray, shape (N,)
        Encoder reading of each point.
    residual_m : ndarray, shape (N,)
        Signed distance of each point from its wall after the fit, metres.
    residual_before_m : ndarray, shape (N,)
    """

    joint_offset_rad: float
    hinge_offset_m: np.ndarray
    joint_offset_std_rad: float
    hinge_offset_std_m: np.ndarray
    rms_m: float
    rms_before_m: float
    joint_rad: np.ndarray = field(repr=False)
    residual_m: np.ndarray = field(repr=False)
    residual_before_m: np.ndarray = field(repr=False)


def _joint_residuals(
    params: np.ndarray, samples: Sequence[SweepSample], geometry: ScannerGeometry, body: RobotBody, fit_hinge: bool
) -> np.ndarray:
    e = float(params[0])
    h = (float(params[1]), float(params[2])) if fit_hinge else (0.0, 0.0)
    out = []
    for s in samples:
        T = cam2base_corrected(geometry, s.joint_rad, e, h, body)
        out.append(s.wall_base.signed_distance(transform_points(T, s.points_cam)))
    return np.concatenate(out)


def fit_joint(
    samples: Sequence[SweepSample],
    geometry: ScannerGeometry,
    body: RobotBody = RobotBody(),
    settings: JointFitSettings = JointFitSettings(),
) -> JointFit:
    """Fit the joint's encoder zero (and hinge offset) from a sweep against flat walls.

    Gauss–Newton on the points' signed distances from their wall with Huber weights (IRLS),
    numerical Jacobian; the model is :func:`cam2base_corrected`.

    Parameters
    ----------
    samples : sequence of SweepSample
    geometry : ScannerGeometry
        The rear scanner's mounting (camera height, mount).
    body : RobotBody
        Nominal body (hinge position).
    settings : JointFitSettings

    Raises
    ------
    CalibrationError
        Too few steps, too small a sweep, inseparable parameters or too large a residual.
    """
    if geometry.mount != "rear":
        raise ValueError(f"joint calibration: expected the rear scanner (it has the joint), got {geometry.mount!r}")
    kept = []
    for s in samples:
        P = check_points(s.points_cam, "points_cam", finite=False)
        P = P[np.isfinite(P).all(axis=1)]
        if len(P):
            P_base = transform_points(cam2base_corrected(geometry, s.joint_rad, body=body), P)
            d = s.wall_base.signed_distance(P_base)
            P = P[(np.abs(d) <= settings.gate_m) & (P_base[:, 2] >= settings.floor_margin_m)]
        if len(P) >= 3:
            kept.append(replace(s, points_cam=P))
    if len(kept) < len(samples):
        log.info("joint fit: %d of %d sweep steps have the stripe on the wall", len(kept), len(samples))
    samples = kept
    q = np.array([s.joint_rad for s in samples])
    if len(samples) < settings.min_samples or np.ptp(q) < settings.min_span_rad:
        span = math.degrees(float(np.ptp(q))) if len(q) else 0.0
        raise CalibrationError(
            "joint", f"stripe on the wall at {len(samples)} joint angles spanning {span:.1f} deg",
            f"sweep >= {settings.min_samples} angles over >= {math.degrees(settings.min_span_rad):.0f} deg "
            "with the stripe on the wall (move the wall closer if the beam leaves it)",
        )
    walls = np.unique(np.round([s.wall_base.offset_m for s in samples], 4))
    if settings.fit_hinge and walls.size < 2:
        raise CalibrationError(
            "joint", "the hinge offset cannot be told from the joint offset with the wall at one distance",
            "sweep against the wall at >= 2 distances differing by >= 100 mm, or fit the joint offset only",
        )
    n_par = 3 if settings.fit_hinge else 1
    p = np.zeros(n_par)
    r0 = _joint_residuals(np.zeros(3), samples, geometry, body, False)
    w = np.ones_like(r0)
    step = 1e-6
    for _ in range(20):
        r = _joint_residuals(p, samples, geometry, body, settings.fit_hinge)
        J = np.empty((len(r), n_par))
        for k in range(n_par):
            dp = np.zeros(n_par)
            dp[k] = step
            J[:, k] = (_joint_residuals(p + dp, samples, geometry, body, settings.fit_hinge)
                       - _joint_residuals(p - dp, samples, geometry, body, settings.fit_hinge)) / (2 * step)
        a = np.abs(r)
        w = np.where(a <= settings.huber_m, 1.0, settings.huber_m / np.maximum(a, 1e-15))
        JW = J * w[:, None]
        delta = np.linalg.lstsq(JW.T @ J, -(JW.T @ r), rcond=None)[0]
        p = p + delta
        if np.max(np.abs(delta)) < 1e-10:
            break
    r = _joint_residuals(p, samples, geometry, body, settings.fit_hinge)
    inl = np.abs(r) <= 3 * settings.huber_m
    dof = max(int(inl.sum()) - n_par, 1)
    cov = float(r[inl] @ r[inl]) / dof * np.linalg.pinv(J[inl].T @ J[inl])
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    if n_par > 1:
        corr = cov / np.outer(std, std)
        worst = float(np.max(np.abs(corr - np.eye(n_par))))
        if worst > settings.max_correlation:
            raise CalibrationError(
                "joint", f"joint and hinge offsets correlated {worst:.4f}",
                "sweep against walls at more distances (and over the whole joint range) to separate them, "
                "or fit the joint offset only",
            )
    rms = float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else math.inf
    if rms > settings.max_rms_m:
        raise CalibrationError(
            "joint", f"wall residual RMS {rms * 1e3:.2f} mm > {settings.max_rms_m * 1e3:.2f} mm after the fit",
            "check the wall distance and flatness and calibrate the laser plane first",
        )
    hinge = np.array([p[1], p[2]]) if settings.fit_hinge else np.zeros(2)
    hinge_std = np.array([std[1], std[2]]) if settings.fit_hinge else np.full(2, math.nan)
    qs = np.concatenate([np.full(len(s.points_cam), s.joint_rad) for s in samples])
    log.info("joint fit: offset %+.3f deg, hinge (%+.2f, %+.2f) mm, RMS %.3f mm (before %.3f mm)",
             math.degrees(p[0]), hinge[0] * 1e3, hinge[1] * 1e3, rms * 1e3,
             float(np.sqrt(np.mean(r0**2))) * 1e3)
    return JointFit(float(p[0]), hinge, float(std[0]), hinge_std, rms, float(np.sqrt(np.mean(r0**2))),
                    qs, r, r0)
