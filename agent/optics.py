"""Optics of a laser-line triangulation scanner: camera model, laser plane, triangulation.

Frames follow REP 103 / 105. The camera optical frame has x right, y down, z forward (along
the optical axis); every distance ``D`` is measured from the camera's optical centre along z.
All values are SI (metres, radians) unless a name says otherwise.

The general method is ray–plane intersection (:func:`triangulate`), exact for any calibrated
camera and laser plane. For the paper's geometry (a level camera and a laser displaced
vertically by the baseline ``d`` and tilted by ``θ``) it reduces to the paper's equation (4),
:func:`distance_eq4`; equations (5), (6), (8) and the corrected (7) and (9) are given as the
functions :func:`lateral_width_eq5`, :func:`spot_height_eq6`, :func:`depth_resolution_eq8`,
:func:`min_distance` and :func:`min_height`. The paper's printed (7) and (9) are misprinted
(see ``docs/optics.md``): the corrected forms are ``D_min = d / (tan θ + tan(γ/2))`` and
``H_min = h1 + D_min · tan θ``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal

import cv2
import numpy as np

from triscan.protocol.checks import check_finite, check_points, check_uv

Mount = Literal["front", "rear"]

#: OmniVision OV7670 with the paper's lens: f = 2.56 mm, 2.36 mm / 640 px = 3.6875 µm pitch.
OV7670_FOCAL_M = 2.56e-3
OV7670_PIXEL_PITCH_M = 2.36e-3 / 640
OV7670_WIDTH_PX = 640
OV7670_HEIGHT_PX = 480


@dataclass(frozen=True, eq=False)
class CameraModel:
    """A pinhole camera with OpenCV (Brown–Conrady) distortion.

    Parameters
    ----------
    K : ndarray, shape (3, 3)
        Camera matrix in pixels (``fx, fy, cx, cy``); pixel centres at integer coordinates.
    dist : ndarray, shape (k,)
        OpenCV distortion coefficients ``(k1, k2, p1, p2[, k3[, k4, k5, k6]])``; zeros for none.
    width_px, height_px : int
        Image size in pixels.
    focal_m, pixel_pitch_m : float or None
        Physical focal length and square pixel pitch when known (design tools use them).
    """

    K: np.ndarray
    dist: np.ndarray
    width_px: int
    height_px: int
    focal_m: float | None = None
    pixel_pitch_m: float | None = None
    _has_dist: bool = field(init=False, repr=False)

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"camera matrix: expected shape (3, 3), got {K.shape}")
        if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"camera matrix: expected finite fx, fy > 0, got {K.tolist()}")
        dist = np.asarray(self.dist, dtype=np.float64).ravel()
        if dist.size not in (0, 4, 5, 8):
            raise ValueError(f"distortion: expected 0, 4, 5 or 8 coefficients, got {dist.size}")
        if not np.all(np.isfinite(dist)):
            raise ValueError(f"distortion: expected finite coefficients, got {dist.tolist()}")
        if int(self.width_px) <= 0 or int(self.height_px) <= 0:
            raise ValueError(
                f"image size: expected positive width and height, got {self.width_px}x{self.height_px}"
            )
        K.setflags(write=False)
        dist.setflags(write=False)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "width_px", int(self.width_px))
        object.__setattr__(self, "height_px", int(self.height_px))
        object.__setattr__(self, "_has_dist", bool(dist.size and np.any(dist != 0)))

    @classmethod
    def from_sensor(
        cls,
        focal_m: float = OV7670_FOCAL_M,
        pixel_pitch_m: float = OV7670_PIXEL_PITCH_M,
        width_px: int = OV7670_WIDTH_PX,
        height_px: int = OV7670_HEIGHT_PX,
    ) -> CameraModel:
        """Ideal camera from focal length, square pixel pitch and image size (OV7670 defaults).

        The principal point is the image centre, ``((W - 1) / 2, (H - 1) / 2)``.
        """
        check_finite("focal_m", focal_m, positive=True)
        check_finite("pixel_pitch_m", pixel_pitch_m, positive=True)
        f_px = focal_m / pixel_pitch_m
        K = np.array(
            [[f_px, 0.0, (width_px - 1) / 2.0], [0.0, f_px, (height_px - 1) / 2.0], [0.0, 0.0, 1.0]]
        )
        return cls(K, np.zeros(5), width_px, height_px, focal_m, pixel_pitch_m)

    @classmethod
    def from_matrix(
        cls, K: np.ndarray, dist: np.ndarray | None, width_px: int, height_px: int
    ) -> CameraModel:
        """Calibrated camera from an OpenCV camera matrix and distortion vector."""
        return cls(np.asarray(K), np.zeros(5) if dist is None else np.asarray(dist), width_px, height_px)

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    def pixels_to_rays(self, uv: np.ndarray) -> np.ndarray:
        """Back-project pixels to viewing rays in the camera optical frame.

        Parameters
        ----------
        uv : ndarray, shape (N, 2)
            Pixel coordinates ``(column, row)``, sub-pixel allowed.

        Returns
        -------
        ndarray, shape (N, 3)
            Ray directions ``(x, y, 1)`` (normalised image coordinates, not unit length),
            distortion removed.
        """
        uv = check_uv(uv)
        if self._has_dist:
            xy = _undistort(uv, self.K, self.dist)
        else:
            xy = np.empty_like(uv)
            xy[:, 0] = (uv[:, 0] - self.cx) / self.fx
            xy[:, 1] = (uv[:, 1] - self.cy) / self.fy
        return np.column_stack([xy, np.ones(len(uv))])

    def project(self, P_cam: np.ndarray) -> np.ndarray:
        """Project points in the camera optical frame to pixels (with distortion).

        Parameters
        ----------
        P_cam : ndarray, shape (N, 3)
            Points in metres, camera optical frame.

        Returns
        -------
        ndarray, shape (N, 2)
            Pixel coordinates ``(column, row)``; NaN for points at or behind the camera.
        """
        P_cam = check_points(P_cam, "P_cam", finite=False)
        z = P_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(z > 0, P_cam[:, 0] / z, np.nan)
            y = np.where(z > 0, P_cam[:, 1] / z, np.nan)
        if self._has_dist:
            x, y = _distort(x, y, self.dist)
        return np.column_stack([self.fx * x + self.cx, self.fy * y + self.cy])

    def edge_tangents(self) -> tuple[float, float, float, float]:
        """Tangents of the view edges ``(left, right, top, bottom)`` at the pixel boundaries.

        ``top`` is negative (y points down); evaluated through the principal point's row and
        column, distortion removed.
        """
        W, H = self.width_px, self.height_px
        uv = np.array([[-0.5, self.cy], [W - 0.5, self.cy], [self.cx, -0.5], [self.cx, H - 0.5]])
        r = self.pixels_to_rays(uv)
        return float(r[0, 0]), float(r[1, 0]), float(r[2, 1]), float(r[3, 1])

    def vertical_fov_rad(self) -> float:
        """Vertical angle of view γ in radians."""
        _, _, top, bottom = self.edge_tangents()
        return math.atan(bottom) - math.atan(top)

    def horizontal_fov_rad(self) -> float:
        """Horizontal angle of view in radians."""
        left, right, _, _ = self.edge_tangents()
        return math.atan(right) - math.atan(left)


def _distort(x: np.ndarray, y: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply OpenCV's distortion model to normalised coordinates (arrays of equal shape)."""
    k = np.zeros(8)
    k[: dist.size] = dist
    k1, k2, p1, p2, k3, k4, k5, k6 = k
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def _undistort(uv: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Normalised undistorted coordinates (N, 2) of pixels ``uv`` (N, 2), to ~1e-12.

    OpenCV's ``undistortPoints`` iterates a fixed number of times (~1e-6 residual); two Newton
    steps on the distortion model polish its answer so triangulation is exact.
    """
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, dist).reshape(-1, 2).astype(np.float64)
    target = np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]])
    h = 1e-7
    for _ in range(3):
        x, y = xy[:, 0], xy[:, 1]
        fx, fy = _distort(x, y, dist)
        rx, ry = fx - target[:, 0], fy - target[:, 1]
        ax, ay = _distort(x + h, y, dist)
        bx, by = _distort(x, y + h, dist)
        j11, j21 = (ax - fx) / h, (ay - fy) / h
        j12, j22 = (bx - fx) / h, (by - fy) / h
        det = j11 * j22 - j12 * j21
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = (j22 * rx - j12 * ry) / det
            dy = (-j21 * rx + j11 * ry) / det
        good = np.isfinite(dx) & np.isfinite(dy)
        xy[good, 0] -= dx[good]
        xy[good, 1] -= dy[good]
    return xy


@dataclass(frozen=True, eq=False)
class LaserPlane:
    """The laser's light sheet as a plane ``normal · X = offset_m`` in some frame.

    Parameters
    ----------
    normal : ndarray, shape (3,)
        Unit normal (normalised on construction).
    offset_m : float
        Signed distance of the plane from the frame's origin along ``normal``.
    """

    normal: np.ndarray
    offset_m: float

    def __post_init__(self) -> None:
        n = np.asarray(self.normal, dtype=np.float64).reshape(-1)
        if n.shape != (3,) or not np.all(np.isfinite(n)) or np.linalg.norm(n) == 0:
            raise ValueError(f"laser plane normal: expected a finite non-zero 3-vector, got {n}")
        check_finite("laser plane offset_m", self.offset_m)
        norm = float(np.linalg.norm(n))
        n = n / norm
        n.setflags(write=False)
        object.__setattr__(self, "normal", n)
        object.__setattr__(self, "offset_m", float(self.offset_m) / norm)

    def transformed(self, A2B: np.ndarray) -> LaserPlane:
        """The same plane expressed in frame B, given the rigid transform ``A2B`` (4, 4)."""
        R, t = A2B[:3, :3], A2B[:3, 3]
        n_b = R @ self.normal
        return LaserPlane(n_b, self.offset_m + float(n_b @ t))

    def signed_distance(self, P: np.ndarray) -> np.ndarray:
        """Signed distance in metres of points ``P`` (N, 3) from the plane, shape (N,)."""
        return check_points(P, finite=False) @ self.normal - self.offset_m


def triangulate(camera: CameraModel, plane_cam: LaserPlane, uv: np.ndarray) -> np.ndarray:
    """Intersect the viewing rays of pixels with the laser plane.

    Parameters
    ----------
    camera : CameraModel
    plane_cam : LaserPlane
        The laser plane in the camera optical frame.
    uv : ndarray, shape (N, 2)
        Pixel coordinates ``(column, row)``; NaN rows give NaN points.

    Returns
    -------
    ndarray, shape (N, 3)
        Points in the camera optical frame, metres; NaN where the ray is parallel to the plane
        or meets it behind the camera.
    """
    rays = camera.pixels_to_rays(uv)
    denom = rays @ plane_cam.normal
    with np.errstate(divide="ignore", invalid="ignore"):
        t = plane_cam.offset_m / denom
    t = np.where((np.abs(denom) > 1e-12) & (t > 0), t, np.nan)
    return rays * t[:, None]


@dataclass(frozen=True, eq=False)
class ScannerGeometry:
    """The paper's scanner geometry: a level camera and a laser on the same face.

    The laser exit sits ``baseline_m`` vertically from the camera's optical centre — below it on
    the ``front`` mounting (configuration 1), above it on the ``rear`` (configuration 2) — and
    its fan is tilted by ``tilt_rad`` about the camera's x axis (+ up, − down).

    Parameters
    ----------
    baseline_m : float
        d, camera optical centre to laser exit, metres (> 0).
    tilt_rad : float
        θ, signed laser tilt relative to the optical axis (+ up), |θ| < 90°.
    laser_height_m : float
        h1, laser exit height above the floor, metres.
    mount : "front" or "rear"
    camera : CameraModel
    """

    baseline_m: float = 0.040
    tilt_rad: float = math.radians(7.0)
    laser_height_m: float = 0.010
    mount: Mount = "front"
    camera: CameraModel = field(default_factory=CameraModel.from_sensor)

    def __post_init__(self) -> None:
        check_finite("baseline_m", self.baseline_m, positive=True)
        check_finite("tilt_rad", self.tilt_rad)
        check_finite("laser_height_m", self.laser_height_m)
        if self.mount not in ("front", "rear"):
            raise ValueError(f"mount: expected 'front' or 'rear', got {self.mount!r}")
        if not abs(self.tilt_rad) < math.pi / 2:
            raise ValueError(
                f"tilt: expected |tilt| < 90 deg, got {math.degrees(self.tilt_rad):.3f} deg"
            )
        if self.camera_height_m < 0:
            raise ValueError(
                f"camera height: expected >= 0 m, got {self.camera_height_m:.4f} m "
                f"(laser {self.laser_height_m:.4f} m, baseline {self.baseline_m:.4f} m, {self.mount})"
            )
        # Raises ValueError when the laser never enters the camera's view.
        visible_range(self)

    @classmethod
    def default(cls, mount: Mount = "front", **overrides: object) -> ScannerGeometry:
        """The project's default mounting (SCANNER.md): front +7°, h1 = 10 mm; rear −7°, h1 = 70 mm."""
        if mount == "front":
            base = cls(0.040, math.radians(7.0), 0.010, "front")
        elif mount == "rear":
            base = cls(0.040, math.radians(-7.0), 0.070, "rear")
        else:
            raise ValueError(f"mount: expected 'front' or 'rear', got {mount!r}")
        return replace(base, **overrides) if overrides else base  # type: ignore[arg-type]

    @property
    def laser_offset_m(self) -> float:
        """Signed y of the laser exit in the camera optical frame (y down): +d front, −d rear."""
        return self.baseline_m if self.mount == "front" else -self.baseline_m

    @property
    def camera_height_m(self) -> float:
        """Camera optical centre above the floor: h1 + d (front) or h1 − d (rear)."""
        return self.laser_height_m + self.laser_offset_m

    @property
    def laser_origin_cam(self) -> np.ndarray:
        """Laser exit in the camera optical frame, shape (3,), metres."""
        return np.array([0.0, self.laser_offset_m, 0.0])

    @property
    def laser_direction_cam(self) -> np.ndarray:
        """Unit direction of the fan's central ray in the camera optical frame, shape (3,)."""
        return np.array([0.0, -math.sin(self.tilt_rad), math.cos(self.tilt_rad)])

    def laser_plane_cam(self) -> LaserPlane:
        """The laser plane in the camera optical frame (contains the x axis direction)."""
        n = np.array([0.0, math.cos(self.tilt_rad), math.sin(self.tilt_rad)])
        return LaserPlane(n, float(n @ self.laser_origin_cam))

    def height_above_floor(self, P_cam: np.ndarray) -> np.ndarray:
        """Height above the floor (m) of points in the (level) camera optical frame, shape (N,)."""
        return self.camera_height_m - check_points(P_cam, "P_cam", finite=False)[:, 1]


# --- the paper's equations ------------------------------------------------------------------


def distance_eq4(u_m: np.ndarray | float, focal_m: float, baseline_m: float, tilt_rad: float) -> np.ndarray:
    """Equation (4): ``D = f·d / (f·tan θ + u)``.

    Parameters
    ----------
    u_m : array_like
        Image-plane offset of the laser point below the image centre line, metres (positive
        downwards). For the rear mounting pass ``baseline_m`` negative (laser above camera).
    focal_m, baseline_m, tilt_rad : float

    Returns
    -------
    ndarray
        Distance D along the optical axis, metres (same shape as ``u_m``).
    """
    u = np.asarray(u_m, dtype=np.float64)
    return focal_m * baseline_m / (focal_m * math.tan(tilt_rad) + u)


def lateral_width_eq5(
    v1_m: np.ndarray | float, D1_m: np.ndarray | float, v2_m: np.ndarray | float,
    D2_m: np.ndarray | float, s2_m: float,
) -> np.ndarray:
    """Equation (5): ``Δw = |v1·D1 − v2·D2| / S2`` with S2 ≈ f (all metres)."""
    return np.abs(np.asarray(v1_m) * np.asarray(D1_m) - np.asarray(v2_m) * np.asarray(D2_m)) / s2_m


def spot_height_eq6(laser_height_m: float, D_m: np.ndarray | float, tilt_rad: float) -> np.ndarray:
    """Equation (6): ``h2 = h1 + D·tan θ`` (θ signed, + up), metres."""
    return laser_height_m + np.asarray(D_m, dtype=np.float64) * math.tan(tilt_rad)


def depth_resolution_eq8(
    D_m: np.ndarray | float, focal_m: float, baseline_m: float, pixel_pitch_m: float
) -> np.ndarray:
    """Equation (8) per pixel: ``|dD/du|·p = D²·p / (f·d)``, metres of depth per pixel."""
    D = np.asarray(D_m, dtype=np.float64)
    return D * D * pixel_pitch_m / (focal_m * abs(baseline_m))


def visible_range(geometry: ScannerGeometry) -> tuple[float, float]:
    """Distances ``(D_min, D_max)`` in metres along the optical axis where the laser is in view.

    The laser's central ray ``y = y_L − z·tan θ`` (camera frame, y down) is in view while
    ``top ≤ y/z ≤ bottom`` (the view edges' tangents). ``D_max`` is ``inf`` when the ray's
    vanishing direction is inside the view.

    Raises
    ------
    ValueError
        If the laser never enters the camera's view (an impossible tilt for the mounting).
    """
    _, _, top, bottom = geometry.camera.edge_tangents()
    yL, tt = geometry.laser_offset_m, math.tan(geometry.tilt_rad)
    # y/z = yL/z - tan θ must lie in [top, bottom]; yL/z has the sign of yL.
    lo, hi = top + tt, bottom + tt  # admissible range of yL/z
    if yL > 0:
        if hi <= 0:
            raise _impossible(geometry)
        d_min = yL / hi
        d_max = yL / lo if lo > 0 else math.inf
    else:
        if lo >= 0:
            raise _impossible(geometry)
        d_min = yL / lo
        d_max = yL / hi if hi < 0 else math.inf
    return d_min, d_max


def _impossible(geometry: ScannerGeometry) -> ValueError:
    return ValueError(
        f"tilt {math.degrees(geometry.tilt_rad):+.2f} deg with the laser "
        f"{'below' if geometry.mount == 'front' else 'above'} the camera ({geometry.mount} mount): "
        f"expected a laser plane that enters the camera's "
        f"{math.degrees(geometry.camera.vertical_fov_rad()):.1f} deg vertical view, got one that never does"
    )


def min_distance(geometry: ScannerGeometry) -> float:
    """Corrected equation (7): ``D_min = d / (tan θ + tan(γ/2))`` for a centred camera, metres."""
    return visible_range(geometry)[0]


def min_height(geometry: ScannerGeometry) -> float:
    """Corrected equation (9): ``H_min = h1 + D_min·tan θ``, metres above the floor."""
    return float(spot_height_eq6(geometry.laser_height_m, min_distance(geometry), geometry.tilt_rad))


def floor_intercept(geometry: ScannerGeometry) -> float | None:
    """Distance (m) where a down-tilted laser meets the floor, ``h1 / tan|θ|``; None if it never does."""
    if geometry.tilt_rad >= 0 or geometry.laser_height_m <= 0:
        return None
    return geometry.laser_height_m / math.tan(-geometry.tilt_rad)
