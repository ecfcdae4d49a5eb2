"""Design figures of a scanner geometry: measurement range, minimum height, resolution curve.

Pure functions over :class:`~triscan.agent.optics.ScannerGeometry`; ``triscan-design`` prints
and plots them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from triscan.agent.optics import ScannerGeometry, floor_intercept, spot_height_eq6, visible_range


@dataclass(frozen=True, eq=False)
class DesignSummary:
    """Figures of one geometry (metres, radians).

    Attributes
    ----------
    d_min_m, h_min_m : float
        Corrected equations (7) and (9): nearest distance in view and the laser's height there.
    d_max_m : float
        Farthest distance where the laser is still in view (``inf`` when it never leaves).
    floor_intercept_m : float or None
        Where a down-tilted laser meets the floor.
    distances_m, resolution_m_per_px : ndarray, shape (K,)
        The resolution curve, equation (8) per pixel: ``D² / (f_px · d)``.
    """

    geometry: ScannerGeometry
    d_min_m: float
    h_min_m: float
    d_max_m: float
    floor_intercept_m: float | None
    distances_m: np.ndarray
    resolution_m_per_px: np.ndarray

    def to_json_dict(self) -> dict[str, object]:
        g = self.geometry
        return {
            "mount": g.mount,
            "baseline_mm": round(g.baseline_m * 1e3, 4),
            "tilt_deg": round(math.degrees(g.tilt_rad), 4),
            "laser_height_mm": round(g.laser_height_m * 1e3, 4),
            "camera_height_mm": round(g.camera_height_m * 1e3, 4),
            "vertical_fov_deg": round(math.degrees(g.camera.vertical_fov_rad()), 3),
            "horizontal_fov_deg": round(math.degrees(g.camera.horizontal_fov_rad()), 3),
            "d_min_mm": round(self.d_min_m * 1e3, 3),
            "h_min_mm": round(self.h_min_m * 1e3, 3),
            "d_max_mm": None if math.isinf(self.d_max_m) else round(self.d_max_m * 1e3, 3),
            "floor_intercept_mm": None if self.floor_intercept_m is None else round(self.floor_intercept_m * 1e3, 3),
            "resolution": [
                {"distance_mm": round(float(d) * 1e3, 3), "mm_per_px": round(float(r) * 1e3, 5)}
                for d, r in zip(self.distances_m, self.resolution_m_per_px, strict=True)
            ],
        }


def resolution_m_per_px(geometry: ScannerGeometry, distance_m: np.ndarray | float) -> np.ndarray:
    """Depth change per pixel of line displacement at distance D: ``D² / (f_px · d)`` (eq. 8), metres."""
    D = np.asarray(distance_m, dtype=np.float64)
    return D * D / (geometry.camera.fy * geometry.baseline_m)


def design_summary(
    geometry: ScannerGeometry, max_distance_m: float = 0.600, step_m: float = 0.010
) -> DesignSummary:
    """Range, minimum height and the resolution curve from D_min to ``max_distance_m``.

    The curve starts at D_min, then follows every multiple of ``step_m`` up to
    ``max(max_distance_m, D_min)`` (and stops where the laser leaves the view).
    """
    if not (math.isfinite(step_m) and step_m > 0):
        raise ValueError(f"step: expected a finite step > 0 m, got {step_m}")
    if not (math.isfinite(max_distance_m) and max_distance_m > 0):
        raise ValueError(f"max distance: expected a finite distance > 0 m, got {max_distance_m}")
    d_min, d_max = visible_range(geometry)
    stop = min(max(max_distance_m, d_min), d_max)
    grid = np.arange(math.ceil(d_min / step_m - 1e-9) * step_m, stop + 1e-9, step_m)
    distances = np.unique(np.concatenate([[d_min], grid[grid > d_min + 1e-12]]))
    return DesignSummary(
        geometry=geometry,
        d_min_m=d_min,
        h_min_m=float(spot_height_eq6(geometry.laser_height_m, d_min, geometry.tilt_rad)),
        d_max_m=d_max,
        floor_intercept_m=floor_intercept(geometry),
        distances_m=distances,
        resolution_m_per_px=resolution_m_per_px(geometry, distances),
    )
