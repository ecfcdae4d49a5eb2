"""Intrinsics calibration of the camera (paper section III-C), pure functions.

:func:`fit_intrinsics`: chessboard (or ChArUco) corners (OpenCV, refined to sub-pixel) → camera
matrix and distortion, with the views rejected and why, and one-sigma uncertainties; it refuses
(:class:`~triscan.agent.calib_common.CalibrationError`, saying what to do) when the views cannot
support it. The board helpers the laser step also uses live here: :func:`find_board_in_color`,
:func:`board_plane_cam` (the board's plane in the camera frame from its corners) and
:func:`inside_polygon`.

Frames follow REP 103 (camera optical frame: x right, y down, z forward). SI units throughout.
No file or device I/O here: images arrive as arrays.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from triscan.agent.calib_common import CalibrationError
from triscan.agent.optics import CameraModel, LaserPlane
from triscan.protocol.checks import check_finite, check_uv

log = logging.getLogger(__name__)

__all__ = [
    "CharucoSpec",
    "IntrinsicsFit",
    "board_object_points",
    "board_plane_cam",
    "find_board_corners",
    "find_board_in_color",
    "find_charuco_corners",
    "fit_intrinsics",
    "inside_polygon",
]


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
