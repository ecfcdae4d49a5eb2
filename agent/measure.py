"""2-D measurements from one laser line: 3-D points, faces, gateways and holes.

From a :class:`~triscan.agent.stripe.Stripe` and the scanner model, every column with a line
becomes a 3-D point (camera optical frame and ``base_link``). Along the line, points are
classified by their height above the floor: *raised* points form measured **faces** (distance
``D`` along the optical axis, lateral extent, width, spot height (6) and the line's angle to the
optical axis, the paper's corridor angles); gaps between neighbouring faces are **gateways** (5);
and where the line on the floor (the rear, tilted-down scanner) drops below the floor or
vanishes between two floor runs, the gap is a **hole** with its width.

Lateral positions are in ``base_link`` y (+ left): ``left_m`` is a face's most-left point, so
``width_m = left_m - right_m``. All values SI; :meth:`Measurement.to_json_dict` converts to the
public ``*_mm`` / ``*_deg`` keys.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from triscan.agent.kinematics import RobotBody, cam2base
from triscan.agent.optics import CameraModel, LaserPlane, ScannerGeometry, triangulate
from triscan.protocol.geometry import transform_points

if TYPE_CHECKING:
    from triscan.agent.stripe import Stripe


@dataclass(frozen=True)
class MeasureConfig:
    """Settings of the 2-D measurement (SI units).

    Parameters
    ----------
    floor_tolerance_m : float
        Points within this height of the floor are floor.
    min_face_points : int
        Shortest run of raised points kept as a face (shorter runs are particles).
    max_depth_jump_m : float
        A depth step larger than this (relative to the distance) splits a face.
    min_gap_m : float
        Narrowest gateway or hole reported.
    min_front_angle_rad : float
        Faces at least this steep to the optical axis bound gateways (sides seen past a front do not).
    gateway_edge_margin_m : float
        Raised points this close to a gateway's edges belong to its sides, not inside it.
    """

    floor_tolerance_m: float = 0.006
    min_face_points: int = 4
    max_depth_jump_m: float = 0.010
    max_depth_jump_rel: float = 0.04
    min_gap_m: float = 0.002
    min_front_angle_rad: float = math.radians(45.0)
    gateway_edge_margin_m: float = 0.002


@dataclass(frozen=True)
class Face:
    """A surface the line lies on (metres, radians); ``columns`` are image column indices."""

    distance_m: float
    left_m: float
    right_m: float
    height_m: float
    angle_rad: float
    n_points: int
    first_index: int
    last_index: int

    @property
    def width_m(self) -> float:
        return self.left_m - self.right_m


@dataclass(frozen=True)
class Gap:
    """A gateway between two faces, or a hole between two floor runs (metres)."""

    left_m: float
    right_m: float
    distance_m: float
    depth_m: float | None = None  # holes: deepest point seen below the floor, if any

    @property
    def width_m(self) -> float:
        return self.left_m - self.right_m


@dataclass(frozen=True, eq=False)
class Measurement:
    """What one line says about the world.

    Attributes
    ----------
    index : ndarray, shape (N,)
        Column (or row) index of each point.
    P_cam, P_base : ndarray, shape (N, 3)
        The points in the camera optical frame and in base_link, metres.
    kind : ndarray, shape (N,)
        Per point: 1 raised, 0 floor, -1 below the floor.
    """

    index: np.ndarray
    P_cam: np.ndarray
    P_base: np.ndarray
    kind: np.ndarray
    faces: list[Face] = field(default_factory=list)
    gateways: list[Gap] = field(default_factory=list)
    holes: list[Gap] = field(default_factory=list)

    def to_json_dict(self) -> dict[str, Any]:
        """The public JSON form: faces, gateways and holes in mm and degrees."""

        def mm(x: float | None) -> float | None:
            return None if x is None else round(1000.0 * x, 2)

        return {
            "faces": [
                {
                    "distance_mm": mm(f.distance_m),
                    "left_mm": mm(f.left_m),
                    "right_mm": mm(f.right_m),
                    "width_mm": mm(f.width_m),
                    "height_mm": mm(f.height_m),
                    "angle_deg": round(math.degrees(f.angle_rad), 2),
                    "points": f.n_points,
                }
                for f in self.faces
            ],
            "gateways": [
                {"width_mm": mm(g.width_m), "left_mm": mm(g.left_m), "right_mm": mm(g.right_m),
                 "distance_mm": mm(g.distance_m)}
                for g in self.gateways
            ],
            "holes": [
                {"width_mm": mm(h.width_m), "left_mm": mm(h.left_m), "right_mm": mm(h.right_m),
                 "distance_mm": mm(h.distance_m), "depth_mm": mm(h.depth_m)}
                for h in self.holes
            ],
        }


def stripe_pixels(stripe: Stripe) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates of a stripe's valid centres.

    Returns
    -------
    index : ndarray, shape (N,)
        Column index (or row index for a vertical line) of each valid centre.
    uv : ndarray, shape (N, 2)
        ``(column, row)`` pixel coordinates.
    """
    centers = np.asarray(stripe.centers, dtype=np.float64)
    index = np.flatnonzero(np.isfinite(centers))
    c = centers[index]
    if stripe.axis == "rows":
        uv = np.column_stack([c, index.astype(np.float64)])
    else:
        uv = np.column_stack([index.astype(np.float64), c])
    return index, uv


def points_from_stripe(
    stripe: Stripe, camera: CameraModel, plane_cam: LaserPlane, cam2base_T: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate a stripe: ``(index (N,), P_cam (N, 3), P_base (N, 3))`` for the valid centres."""
    index, uv = stripe_pixels(stripe)
    P_cam = triangulate(camera, plane_cam, uv)
    ok = np.all(np.isfinite(P_cam), axis=1)
    index, P_cam = index[ok], P_cam[ok]
    return index, P_cam, transform_points(cam2base_T, P_cam)


def measure_profile(
    stripe: Stripe,
    geometry: ScannerGeometry,
    joint_rad: float = 0.0,
    *,
    body: RobotBody = RobotBody(),
    camera: CameraModel | None = None,
    plane_cam: LaserPlane | None = None,
    config: MeasureConfig = MeasureConfig(),
) -> Measurement:
    """Measure faces, gateways and holes along one laser line.

    Parameters
    ----------
    stripe : Stripe
        The extracted line (one sub-pixel centre per column).
    geometry : ScannerGeometry
        The scanner's mounting (nominal, or the one a calibration refines).
    joint_rad : float
        Bending-joint angle (rear scanner), radians.
    camera, plane_cam : optional
        A calibrated camera and laser plane (camera frame) overriding the nominal ones.
    config : MeasureConfig

    Returns
    -------
    Measurement
    """
    cam = camera if camera is not None else geometry.camera
    plane = plane_cam if plane_cam is not None else geometry.laser_plane_cam()
    index, P_cam, P_base = points_from_stripe(stripe, cam, plane, cam2base(geometry, joint_rad, body))
    z = P_base[:, 2]
    tol = config.floor_tolerance_m
    kind = np.where(z > tol, 1, np.where(z < -tol, -1, 0)).astype(np.int8)
    labels = np.asarray(stripe.labels)[index] if len(index) else np.zeros(0, dtype=np.int32)
    runs = _runs(index, kind, labels, P_cam[:, 2], config)
    faces = [_face(P_cam, P_base, s, e, index) for (k, s, e) in runs if k == 1 and e - s >= config.min_face_points]
    faces.sort(key=lambda f: -f.left_m)
    gateways = _gateways(faces, P_base, P_cam, kind, config)
    holes = _holes(runs, P_base, P_cam, kind, config)
    return Measurement(index, P_cam, P_base, kind, faces, gateways, holes)


def _runs(
    index: np.ndarray, kind: np.ndarray, labels: np.ndarray, depth: np.ndarray, config: MeasureConfig
) -> list[tuple[int, int, int]]:
    """Split the valid points into runs ``(kind, start, stop)`` (point indices, stop exclusive).

    A run breaks where the kind changes, the stripe's segment label changes, the column index
    skips, or the depth jumps.
    """
    n = len(index)
    if n == 0:
        return []
    brk = np.zeros(n, dtype=bool)
    brk[0] = True
    if n > 1:
        jump = np.abs(np.diff(depth)) > np.maximum(config.max_depth_jump_m, config.max_depth_jump_rel * depth[1:])
        brk[1:] = (np.diff(kind) != 0) | (np.diff(labels) != 0) | (np.diff(index) > 1) | jump
    starts = np.flatnonzero(brk)
    stops = np.append(starts[1:], n)
    return [(int(kind[s]), int(s), int(e)) for s, e in zip(starts, stops, strict=True)]


def _face(P_cam: np.ndarray, P_base: np.ndarray, s: int, e: int, index: np.ndarray) -> Face:
    pc, pb = P_cam[s:e], P_base[s:e]
    # The line's direction in the camera's top view (x right, z forward): principal axis.
    xz = pc[:, [0, 2]] - pc[:, [0, 2]].mean(axis=0)
    _, _, vt = np.linalg.svd(xz, full_matrices=False)
    dx, dz = vt[0]
    angle = math.atan2(abs(dx), abs(dz))  # 0: along the optical axis, 90 deg: facing the camera
    return Face(
        distance_m=float(np.median(pc[:, 2])),
        left_m=float(pb[:, 1].max()),
        right_m=float(pb[:, 1].min()),
        height_m=float(np.median(pb[:, 2])),
        angle_rad=angle,
        n_points=e - s,
        first_index=int(index[s]),
        last_index=int(index[e - 1]),
    )


def _gateways(faces: list[Face], P_base: np.ndarray, P_cam: np.ndarray, kind: np.ndarray,
              config: MeasureConfig) -> list[Gap]:
    """Openings between two faces that face the camera: the lateral gap of equation (5).

    Two faces ``a`` (left) and ``b`` (right) bound a gateway when they do not overlap laterally
    and everything raised seen between them is farther than both (the view passes through the
    opening), as the paper's objects A and B with C seen behind them. Faces nearly parallel to
    the optical axis (an object's side seen past its front) bound no gateway.
    """
    out = []
    fronts = sorted((f for f in faces if f.angle_rad >= config.min_front_angle_rad), key=lambda f: -f.left_m)
    y, z = P_base[:, 1], P_cam[:, 2]
    raised = kind == 1
    margin = config.gateway_edge_margin_m
    for a, b in itertools.combinations(fronts, 2):
        gap_left, gap_right = a.right_m, b.left_m
        if gap_left - gap_right < config.min_gap_m:
            continue
        far = max(a.distance_m, b.distance_m)
        inside = raised & (y < gap_left - margin) & (y > gap_right + margin)
        if np.any(z[inside] < far - config.max_depth_jump_m):
            continue
        out.append(Gap(gap_left, gap_right, 0.5 * (a.distance_m + b.distance_m)))
    return out


def _holes(
    runs: list[tuple[int, int, int]], P_base: np.ndarray, P_cam: np.ndarray, kind: np.ndarray,
    config: MeasureConfig,
) -> list[Gap]:
    """Floor runs separated only by below-floor points or by no line at all: holes."""
    floor_runs = [(s, e) for (k, s, e) in runs if k == 0 and e - s >= config.min_face_points]
    out = []
    for (s1, e1), (s2, e2) in itertools.pairwise(floor_runs):
        between = slice(e1, s2)
        if np.any(kind[between] == 1):
            continue  # an object stands between: not a hole
        y1 = P_base[s1:e1, 1]
        y2 = P_base[s2:e2, 1]
        # Ends facing each other, whichever way the columns run.
        if y1.mean() > y2.mean():
            left, right = float(y1.min()), float(y2.max())
        else:
            left, right = float(y2.min()), float(y1.max())
        if left - right < config.min_gap_m:
            continue
        below = P_base[between][kind[between] == -1]
        depth = float(-below[:, 2].min()) if len(below) else None
        dist = float(0.5 * (np.median(P_cam[s1:e1, 2]) + np.median(P_cam[s2:e2, 2])))
        out.append(Gap(left, right, dist, depth))
    return out
