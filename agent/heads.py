"""A robot's scan heads: each scanner's camera and the model that turns its stripe into points.

:class:`ScanHead` joins a camera source, its geometry, camera model and laser plane (nominal or
calibrated); :func:`make_heads` builds them for the agent, :func:`profile_arrays` and
:func:`ray_origins` are the pure step from a stripe to a Profile's arrays in ``base_link``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from triscan.agent.camera import CameraSource
from triscan.agent.kinematics import RobotBody, cam2base
from triscan.agent.measure import points_from_stripe
from triscan.agent.optics import CameraModel, LaserPlane, ScannerGeometry
from triscan.agent.stripe import Stripe

log = logging.getLogger(__name__)


@dataclass
class ScanHead:
    """One scanner of the robot: its camera and the model that turns pixels into points."""

    scanner: str
    camera: CameraSource
    geometry: ScannerGeometry
    camera_model: CameraModel
    plane_cam: LaserPlane
    joint_offset_rad: float = 0.0
    calibration_id: str = "nominal"
    #: the calibration, when one refines this scanner (its hinge offset moves the joint's axis)
    calibration: Any = None

    def cam2base(self, joint_rad: float, body: RobotBody) -> np.ndarray:
        """Camera optical frame to base_link (4, 4) at the true joint angle, calibration applied."""
        if self.calibration is not None:
            return np.asarray(self.calibration.cam2base(joint_rad + self.joint_offset_rad if self.scanner == "rear"
                                                        else 0.0, body))
        return cam2base(self.geometry, joint_rad, body)


def profile_arrays(
    stripe: Stripe, head: ScanHead, joint_rad: float, body: RobotBody, cam2base: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points in base_link (N, 3) float32, intensity (N,) uint8 and quality (N,) uint8 of a stripe.

    Quality is 255 for a clean sub-pixel centre, lower for saturated peaks (the centre is
    biased where the sensor clipped) and for widths far from the median. ``cam2base`` (4, 4) is
    ``head.cam2base(joint_rad, body)`` when the caller has it already.
    """
    T = head.cam2base(joint_rad, body) if cam2base is None else cam2base
    index, _, P_base = points_from_stripe(stripe, head.camera_model, head.plane_cam, T)
    peak = np.asarray(stripe.peak, dtype=np.float64)[index]
    intensity = np.clip(np.nan_to_num(peak), 0, 255).astype(np.uint8)
    quality = np.full(len(index), 255, dtype=np.uint8)
    quality[np.asarray(stripe.saturated, dtype=bool)[index]] = 128
    width = np.asarray(stripe.width_px, dtype=np.float64)[index]
    if len(width) and np.isfinite(width).any():
        med = float(np.nanmedian(width))
        odd = np.isfinite(width) & (np.abs(width - med) > max(2.0, 0.75 * med))
        quality[odd] = np.minimum(quality[odd], 96)
    return P_base.astype(np.float32), intensity, quality


def ray_origins(
    head: ScanHead, joint_rad: float, body: RobotBody, cam2base: np.ndarray | None = None
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Where a Profile's rays start: the camera's optical centre and the laser's exit, base_link, m.

    Parameters
    ----------
    head : ScanHead
        The scanner (its calibration applies, as for the points).
    joint_rad : float
        The true joint angle, radians (0 for the front scanner).
    body : RobotBody
    cam2base : numpy.ndarray, shape (4, 4), optional
        ``head.cam2base(joint_rad, body)`` when the caller has it already (the transform
        :func:`profile_arrays` places the points with).

    Returns
    -------
    camera_origin_m, laser_origin_m : tuple of 3 float
        The camera origin is the translation of cam2base. The laser origin is the nominal laser
        exit (``head.geometry.laser_origin_cam``) moved to the closest point of the laser plane
        the points were triangulated with (``head.plane_cam``; the nominal exit lies on the
        nominal plane already), then mapped by cam2base; it moves with the joint as the points do.
    """
    T = head.cam2base(joint_rad, body) if cam2base is None else np.asarray(cam2base, dtype=np.float64)
    plane = head.plane_cam
    o = np.asarray(head.geometry.laser_origin_cam, dtype=np.float64)
    o = o - (float(plane.normal @ o) - plane.offset_m) * plane.normal
    c = T[:3, 3]
    laser = T[:3, :3] @ o + c
    return (float(c[0]), float(c[1]), float(c[2])), (float(laser[0]), float(laser[1]), float(laser[2]))


def make_heads(
    scanners: tuple[str, ...], cameras: dict[str, CameraSource], geometries: dict[str, ScannerGeometry],
    calibration_path: Path | None,
) -> dict[str, ScanHead]:
    """Scan heads with the nominal model, or the calibrated one for the calibrated scanner."""
    cal = None
    if calibration_path is not None:
        from triscan.agent.calibration import load_calibration

        cal = load_calibration(calibration_path)
    heads = {}
    for s in scanners:
        g = geometries[s]
        head = ScanHead(s, cameras[s], g, g.camera, g.laser_plane_cam())
        if cal is not None and getattr(cal, "mount", s) == s:
            head.camera_model, head.plane_cam = cal.camera, cal.plane_cam
            head.joint_offset_rad = float(getattr(cal, "joint_offset_rad", 0.0))
            head.calibration_id = str(cal.id)
            head.calibration = cal
        heads[s] = head
    return heads
