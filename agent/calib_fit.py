"""Calibration maths of the scanner (paper section III-C and its generalisations), pure functions.

Three fits, each returning a frozen result with its residuals and one-sigma uncertainties, and
each refusing (:class:`CalibrationError`, saying what to do) when its data cannot support it:

* **Intrinsics** (:func:`fit_intrinsics`): chessboard corners (OpenCV, refined to sub-pixel) →
  camera matrix and distortion, with the views rejected and why.
* **Laser plane**, two ways:

  - :func:`fit_two_distance`, the paper's method: equation (4), ``D = f·d / (f·tan θ + u)``,
    rearranged as ``u = (f·d)·(1/D) − f·tan θ``, is linear in ``1/D``; the image offset ``u`` of
    the stripe on a flat target at two (or more) distances gives ``f·d`` and ``f·tan θ`` and,
    with f known, the baseline d and the tilt θ.
  - :func:`fit_laser_plane`, the general method: stripe pixels on a flat target at ≥ 3 known
    distances are triangulated against the *target* plane (ray ∩ target plane), and a plane is
    fitted to those points with RANSAC and a least-squares refit on the inliers.

* **Joint** (:func:`fit_joint`): a sweep of the bending joint against a flat wall at a known
  distance; the encoder zero error (and, with walls at ≥ 2 distances, the hinge offset) by
  Gauss–Newton least squares of the points' distances from the wall, with Huber weights.

Frames follow REP 103: the camera optical frame (x right, y down, z forward) and base_link.
SI units throughout. No file or device I/O here: images arrive as arrays.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from triscan.agent.kinematics import RobotBody, cam2joint, make_transform, rot_y
from triscan.agent.optics import CameraModel, LaserPlane, ScannerGeometry
from triscan.protocol.checks import check_finite, check_points, check_uv
from triscan.protocol.errors import TriscanError
from triscan.protocol.geometry import transform_points

log = logging.getLogger(__name__)

__all__ = [
    "CalibrationError",
    "CharucoSpec",
    "IntrinsicsFit",
    "JointFit",
    "JointFitSettings",
    "PlaneFit",
    "PlaneFitSettings",
    "SweepSample",
    "TargetView",
    "TwoDistanceFit",
    "board_plane_cam",
    "cam2base_corrected",
    "find_board_corners",
    "find_board_in_color",
    "find_charuco_corners",
    "fit_intrinsics",
    "fit_joint",
    "fit_laser_plane",
    "fit_plane_ransac",
    "fit_two_distance",
    "inside_polygon",
    "plane_to_baseline_tilt",
    "stripe_image_offset",
    "stripe_on_target",
    "wall_plane_base",
]


class CalibrationError(TriscanError, ValueError):
    """Calibration data that cannot support the fit asked for.

    Parameters
    ----------
    step : str
        ``"intrinsics"``, ``"laser"`` or ``"joint"``.
    reason : str
        What was found, with the numbers.
    advice : str
        What to do about it ("move the far target farther", ...).
    """

    def __init__(self, step: str, reason: str, advice: str) -> None:
        super().__init__(f"{step} calibration refused: {reason}; {advice}")
        self.step = step
        self.reason = reason
        self.advice = advice

    def __reduce__(self) -> tuple[type[CalibrationError], tuple[str, str, str]]:
        return (type(self), (self.step, self.reason, self.advice))


# --- intrinsics --------------------------------------------------------------------------------

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)


def find_board_corners(gray: np.ndarray, board: tuple[int, int]) -> tuple[np.ndarray | None, str]:
    """Find a chessboard's inner corners in a grey image, refined to sub-pixel.

    The classic detector (fast) is tried first, the sector-based ``findChessboardCornersSB``
    (robust to blur and glare) when it fails; ``cornerSubPix`` refines the result.

    Parameters
    ----------
    gray : ndarray, shape (H, W), uint8
        Grey image.
    board : (int, int)
        Inner corners ``(columns, rows)``, e.g. ``(11, 6)``.

    Returns
    -------
    corners : ndarray, shape (columns·rows, 2), float32, or None
        Corner pixels ``(column, row)``; None when the board was not found.
    how : str
        The detector that found it (``"classic"``, ``"sb"``) or why none did.
    """
    g = np.asarray(gray)
    if g.ndim != 2 or g.dtype != np.uint8:
        raise ValueError(f"gray: expected a (H, W) uint8 image, got shape {g.shape} dtype {g.dtype}")
    cols, rows = _check_board(board)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    ok, corners = cv2.findChessboardCorners(g, (cols, rows), flags=flags)
    how = "classic"
    if not ok:
        ok, corners = cv2.findChessboardCornersSB(g, (cols, rows), flags=cv2.CALIB_CB_EXHAUSTIVE)
        how = "sb"
    if not ok:  # dark or low-contrast views (laser exposures): equalise locally and retry
        g = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(g)
        ok, corners = cv2.findChessboardCornersSB(g, (cols, rows), flags=cv2.CALIB_CB_EXHAUSTIVE)
        how = "sb-clahe"
    if not ok or corners is None:
        return None, f"no {cols}x{rows} chessboard found (classic, SB and SB after CLAHE)"
    # Window half-size from the corner spacing: big enough to converge, small enough not to reach
    # the neighbouring corner.
    c = corners.reshape(-1, 2).astype(np.float32)
    spacing = float(np.median(np.linalg.norm(np.diff(c.reshape(rows, cols, 2), axis=1), axis=2)))
    win = int(np.clip(spacing / 4.0, 2, 11))
    refined = cv2.cornerSubPix(g, c.reshape(-1, 1, 2).copy(), (win, win), (-1, -1), _SUBPIX_CRITERIA)
    return refined.reshape(-1, 2), how


def _check_board(board: tuple[int, int]) -> tuple[int, int]:
    try:
        cols, rows = (int(board[0]), int(board[1]))
    except (TypeError, ValueError, IndexError):
        raise ValueError(f"board: expected (columns, rows) of inner corners, got {board!r}") from None
    if cols < 3 or rows < 3 or len(board) != 2:
        raise ValueError(f"board: expected >= 3 x 3 inner corners, got {board!r}")
    return cols, rows


def board_object_points(board: tuple[int, int], square_m: float) -> np.ndarray:
    """The board's inner corners in its own frame (z = 0), shape (columns·rows, 3), metres.

    Ordered row by row as OpenCV returns the image corners.
    """
    cols, rows = _check_board(board)
    s = check_finite("square_m", square_m, positive=True)
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * s
    return np.column_stack([grid, np.zeros(len(grid))]).astype(np.float32)


@dataclass(frozen=True)
class CharucoSpec:
    """A ChArUco board (chessboard with ArUco markers in its white squares).

    Corners are identified by the markers, so partly hidden or cropped boards still count.

    Attributes
    ----------
    squares : (int, int)
        Squares ``(columns, rows)`` (not inner corners).
    square_m, marker_m : float
        Square and marker edges, metres.
    dictionary : str
        OpenCV ArUco dictionary name, e.g. ``"DICT_5X5_100"``.
    min_corners : int
        Fewest identified corners for a view to count.
    """

    squares: tuple[int, int]
    square_m: float
    marker_m: float
    dictionary: str = "DICT_5X5_100"
    min_corners: int = 8

    def __post_init__(self) -> None:
        cols, rows = _check_board(self.squares)
        check_finite("square_m", self.square_m, positive=True)
        check_finite("marker_m", self.marker_m, positive=True)
        if not self.marker_m < self.square_m:
            raise ValueError(f"marker_m: expected < square_m ({self.square_m}), got {self.marker_m}")
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            raise ValueError(f"dictionary: expected an OpenCV ArUco dictionary like 'DICT_5X5_100', "
                             f"got {self.dictionary!r}")
        if (cols - 1) * (rows - 1) < self.min_corners:
            raise ValueError(f"squares: expected a board with >= {self.min_corners} inner corners, got {cols}x{rows}")

    def board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV board object."""
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(tuple(self.squares), self.square_m, self.marker_m, d)


def find_charuco_corners(gray: np.ndarray, spec: CharucoSpec) -> tuple[np.ndarray | None, np.ndarray | None, str]:
    """Identify a ChArUco board's corners in a grey image (OpenCV refines them to sub-pixel).

    Returns
    -------
    object_points : ndarray, shape (M, 3), float32, or None
        The identified corners in the board's frame, metres.
    image_points : ndarray, shape (M, 2), float32, or None
        Their pixels ``(column, row)``.
    how : str
        ``"charuco"`` or why the view does not count.
    """
    g = np.asarray(gray)
    if g.ndim != 2 or g.dtype != np.uint8:
        raise ValueError(f"gray: expected a (H, W) uint8 image, got shape {g.shape} dtype {g.dtype}")
    board = spec.board()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(g)
    n = 0 if ids is None else len(ids)
    if corners is None or ids is None or n < spec.min_corners:
        return None, None, f"{n} ChArUco corners identified, need >= {spec.min_corners} ({spec.dictionary})"
    obj, img = board.matchImagePoints(corners, ids)  # type: ignore[call-overload]
    return obj.reshape(-1, 3).astype(np.float32), img.reshape(-1, 2).astype(np.float32), "charuco"


@dataclass(frozen=True, eq=False)
class IntrinsicsFit:
    """Result of :func:`fit_intrinsics`.

    Attributes
    ----------
    camera : CameraModel
        The calibrated camera (pixels; ``focal_m`` only when a pixel pitch was given).
    rms_px : float
        RMS reprojection error over the views used, px.
    std_px : dict of str to float
        One-sigma uncertainties of ``fx, fy, cx, cy`` (px) from OpenCV's covariance.
    views_used : tuple of str
        Names of the views in the final fit.
    rejected : tuple of (str, str)
        ``(name, reason)`` of every view left out.
    per_view_rms_px : dict of str to float
        RMS reprojection error of each view used, px.
    residuals_px : dict of str to ndarray, shape (M, 2)
        Reprojection residual (detected − projected) of each corner, px.
    corners_px : dict of str to ndarray, shape (M, 2)
        Detected corners of each view used, px.
    """

    camera: CameraModel
    rms_px: float
    std_px: dict[str, float]
    views_used: tuple[str, ...]
    rejected: tuple[tuple[str, str], ...]
    per_view_rms_px: dict[str, float]
    residuals_px: dict[str, np.ndarray] = field(repr=False)
    corners_px: dict[str, np.ndarray] = field(repr=False)

    def summary(self) -> dict[str, object]:
        """The public JSON summary (``fx, fy, cx, cy, dist, rms_px, views_used`` and more)."""
        cam = self.camera
        return {
            "fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy,
            "dist": [float(x) for x in cam.dist],
            "rms_px": self.rms_px,
            "views_used": len(self.views_used),
            "width_px": cam.width_px, "height_px": cam.height_px,
            "std_px": dict(self.std_px),
            "views": list(self.views_used),
            "rejected": [{"view": n, "reason": r} for n, r in self.rejected],
            "per_view_rms_px": dict(self.per_view_rms_px),
        }


def fit_intrinsics(
    views: Sequence[tuple[str, np.ndarray]],
    board: tuple[int, int] | CharucoSpec,
    square_m: float | None = None,
    *,
    pixel_pitch_m: float | None = None,
    outlier_factor: float = 3.0,
    min_views: int = 3,
) -> IntrinsicsFit:
    """Calibrate a camera from chessboard or ChArUco views (``cv2.calibrateCamera``).

    A view is rejected when the board is not found, its size differs from the first view's, or
    its RMS reprojection error exceeds ``outlier_factor`` × the median (and 1 px) after a first
    fit; the camera is then refitted on the rest.

    Parameters
    ----------
    views : sequence of (str, ndarray)
        ``(name, image)``; images (H, W) grey or (H, W, 3) BGR, uint8.
    board : (int, int) or CharucoSpec
        A chessboard's inner corners ``(columns, rows)``, or a ChArUco board.
    square_m : float
        The chessboard's square edge, metres (it scales the extrinsics only, not the
        intrinsics); a ChArUco board carries its own.
    pixel_pitch_m : float, optional
        Sensor pixel pitch; when given the camera's ``focal_m`` is ``fy · pitch``.
    outlier_factor : float
        Rejection threshold on a view's RMS, in multiples of the median view RMS.
    min_views : int
        Fewest views the fit accepts.

    Raises
    ------
    CalibrationError
        Fewer than ``min_views`` usable views.
    """
    if isinstance(board, CharucoSpec):
        cols, rows = board.squares
        what = f"{cols}x{rows}-square ChArUco board ({board.dictionary})"
        check = "check --charuco counts SQUARES (columns x rows) and the dictionary"
    else:
        cols, rows = _check_board(board)
        if square_m is None:
            raise ValueError("square_m: expected the chessboard's square edge in metres, got None")
        obj = board_object_points((cols, rows), square_m)
        what = f"{cols}x{rows}-corner board"
        check = "check --board counts INNER corners (columns x rows)"
    rejected: list[tuple[str, str]] = []
    found: dict[str, np.ndarray] = {}
    found_obj: dict[str, np.ndarray] = {}
    size: tuple[int, int] | None = None
    for name, image in views:
        img = np.asarray(image)
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
        if gray.dtype != np.uint8:
            rejected.append((name, f"expected an 8-bit image, got dtype {gray.dtype}"))
            continue
        wh = (gray.shape[1], gray.shape[0])
        if size is None:
            size = wh
        elif wh != size:
            rejected.append((name, f"image size {wh[0]}x{wh[1]} differs from the first view's {size[0]}x{size[1]}"))
            continue
        if isinstance(board, CharucoSpec):
            obj_v, corners, how = find_charuco_corners(gray, board)
        else:
            corners, how = find_board_corners(gray, (cols, rows))
            obj_v = obj
        if corners is None or obj_v is None:
            rejected.append((name, how))
            log.info("view %s rejected: %s", name, how)
            continue
        log.info("view %s: %d corners (%s detector)", name, len(corners), how)
        found[name] = corners
        found_obj[name] = obj_v
    advice = f"take >= {min_views} sharp views of the whole {what} at varied tilts, {check}"
    if size is None or len(found) < min_views:
        raise CalibrationError("intrinsics", f"board found in {len(found)} of {len(views)} views", advice)

    def calibrate(names: list[str]) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        assert size is not None
        img_pts = [found[n].reshape(-1, 1, 2) for n in names]
        rms, K, dist, rvecs, tvecs, std_int, _, _ = cv2.calibrateCameraExtended(
            [found_obj[n] for n in names], img_pts, size, None, None  # type: ignore[call-overload]
        )
        res = {}
        for n, r, t in zip(names, rvecs, tvecs, strict=True):
            proj, _ = cv2.projectPoints(found_obj[n], r, t, K, dist)
            res[n] = found[n] - proj.reshape(-1, 2)
        return float(rms), K, dist.ravel(), np.asarray(std_int).ravel(), res

    names = list(found)
    rms, K, dist, std_int, res = calibrate(names)
    view_rms = {n: float(np.sqrt(np.mean(np.sum(r**2, axis=1)))) for n, r in res.items()}
    limit = max(outlier_factor * float(np.median(list(view_rms.values()))), 1.0)
    outliers = [n for n in names if view_rms[n] > limit]
    if outliers and len(names) - len(outliers) >= min_views:
        for n in outliers:
            rejected.append((n, f"reprojection RMS {view_rms[n]:.2f} px > {limit:.2f} px (outlier after first fit)"))
            log.info("view %s rejected: reprojection RMS %.2f px", n, view_rms[n])
        names = [n for n in names if n not in outliers]
        rms, K, dist, std_int, res = calibrate(names)
        view_rms = {n: float(np.sqrt(np.mean(np.sum(r**2, axis=1)))) for n, r in res.items()}
    camera = CameraModel(K, dist, size[0], size[1])
    if pixel_pitch_m is not None:
        pitch = check_finite("pixel_pitch_m", pixel_pitch_m, positive=True)
        camera = replace(camera, focal_m=camera.fy * pitch, pixel_pitch_m=pitch)
    std = {k: float(v) for k, v in zip(("fx", "fy", "cx", "cy"), std_int[:4], strict=True)}
    log.info("intrinsics: fx %.1f fy %.1f cx %.1f cy %.1f px, RMS %.3f px over %d views",
             camera.fx, camera.fy, camera.cx, camera.cy, rms, len(names))
    return IntrinsicsFit(camera, rms, std, tuple(names), tuple(rejected), view_rms, res,
                         {n: found[n] for n in names})


def find_board_in_color(image: np.ndarray, board: tuple[int, int]) -> tuple[np.ndarray | None, str]:
    """:func:`find_board_corners` on a grey or BGR image, trying luma then each colour channel.

    A laser exposure is often dark except in one channel; the board may only show there.

    Returns
    -------
    corners : ndarray, shape (columns·rows, 2), float32, or None
    how : str
        ``"<channel>/<detector>"`` or why none was found.
    """
    img = np.asarray(image)
    if img.ndim == 2:
        return find_board_corners(img, board)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image: expected (H, W) or (H, W, 3), got shape {img.shape}")
    tries = [("grey", cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)), ("red", img[:, :, 2]), ("green", img[:, :, 1]),
             ("blue", img[:, :, 0])]
    for name, g in tries:
        corners, how = find_board_corners(np.ascontiguousarray(g), board)
        if corners is not None:
            return corners, f"{name}/{how}"
    return None, f"no {board[0]}x{board[1]} chessboard found in the grey, red, green or blue channel"


def board_plane_cam(
    camera: CameraModel, corners_px: np.ndarray, board: tuple[int, int], square_m: float
) -> tuple[LaserPlane, float]:
    """The plane of a chessboard in the camera optical frame, from its corners (``cv2.solvePnP``).

    Parameters
    ----------
    camera : CameraModel
        Calibrated intrinsics.
    corners_px : ndarray, shape (columns·rows, 2)
        The board's corners as :func:`find_board_corners` returns them, px.
    board : (int, int)
        Inner corners ``(columns, rows)``.
    square_m : float

    Returns
    -------
    plane : LaserPlane
        The board plane ``n · X = o`` with ``o > 0`` (normal pointing away from the camera), m.
    rms_px : float
        Reprojection RMS of the pose, px.
    """
    obj = board_object_points(board, square_m)
    img = np.asarray(corners_px, dtype=np.float64).reshape(-1, 2)
    if len(img) != len(obj):
        raise ValueError(f"corners_px: expected {len(obj)} corners for a {board[0]}x{board[1]} board, got {len(img)}")
    ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, camera.dist)
    if not ok:
        raise CalibrationError("laser", "the board's pose could not be solved", "check the camera intrinsics")
    R = cv2.Rodrigues(rvec)[0]
    n, t = R[:, 2], tvec.ravel()
    o = float(n @ t)
    if o < 0:
        n, o = -n, -o
    proj, _ = cv2.projectPoints(obj, rvec, tvec, camera.K, camera.dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    return LaserPlane(n, o), rms


def inside_polygon(uv: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Which pixels lie inside the convex hull of ``polygon``.

    Parameters
    ----------
    uv : ndarray, shape (N, 2)
        Pixels ``(column, row)``.
    polygon : ndarray, shape (K, 2)
        Points whose convex hull bounds the region (e.g. a board's corners), px.

    Returns
    -------
    ndarray, shape (N,), bool
    """
    pts = check_uv(uv)
    hull = cv2.convexHull(np.asarray(polygon, dtype=np.float32).reshape(-1, 1, 2)).reshape(-1, 2).astype(np.float64)
    a, b = hull, np.roll(hull, -1, axis=0)
    cross = (b[:, 0] - a[:, 0])[None, :] * (pts[:, 1:2] - a[:, 1][None, :]) - (b[:, 1] - a[:, 1])[None, :] * (
        pts[:, 0:1] - a[:, 0][None, :])
    return np.asarray((cross >= 0).all(axis=1) | (cross <= 0).all(axis=1))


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


# --- joint calibration -------------------------------------------------------------------------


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
