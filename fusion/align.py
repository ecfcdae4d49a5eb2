"""Odometry corrections from overlapping views, the floor as a constraint.

On a flat floor a robot's odometry drifts in ``x``, ``y`` and yaw; its height, roll and pitch are
fixed by its wheels standing on the floor (and the floor plane is measured directly). So a
correction here has three degrees of freedom: a translation in the floor plane and a rotation
about the floor normal. Two solvers share the maths:

* :func:`align_fleet` (what the fusion service runs): every robot's correction at once, from
  point-to-plane matches between every pair of overlapping views and a prior per robot from the
  covariance of its odometry — no anchor, each robot moved only where its overlaps constrain it;
* :func:`estimate_correction`: one view against a fixed reference (a map known to be right),
  point-to-plane ICP with a 3-DOF least-squares step:

for source point ``p`` (current estimate) matched to reference point ``q`` with normal ``n``,
the residual ``r = n · (p - q)`` is linearised in ``(t_x, t_y, θ)`` about the source centroid
``c``: ``∂r/∂t = (n_x, n_y)``, ``∂r/∂θ = n · (ẑ × (p - c))``. Each iteration solves the weighted
normal equations (Tukey weights against outliers) and composes the increment.

Points on the floor have normals along ``ẑ`` and add nothing to the three unknowns, so a view that
sees only floor (or one straight wall) is degenerate; :func:`estimate_correction` refuses it
(``converged=False``) as it refuses a view with too little overlap with the reference. The
returned transform is then the initial one.

Nearest neighbours and reference normals come from Open3D (tensor ``NearestNeighborSearch``,
legacy ``estimate_normals``); everything else is numpy.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from triscan.fusion.columns import col_max, col_min
from triscan.protocol.checks import check_points, check_transform
from triscan.protocol.geometry import transform_points

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AlignSettings:
    """Settings of :func:`estimate_correction`.

    Attributes
    ----------
    max_iterations : int
        ICP iterations at most.
    normal_neighbours : int
        Reference neighbours used to estimate each reference normal.
    min_fitness : float
        Fraction of source points that must find a reference point within ``max_dist_m``.
    min_correspondences : int
        Matched points needed at the least.
    min_constraint : float
        Smallest eigenvalue of the normalised 3x3 normal matrix (unit-free: translation in m,
        yaw scaled by the source's radius of gyration) below which the view is degenerate.
    tol_translation_m : float
        Convergence: translation increment below this, m.
    tol_rotation_rad : float
        Convergence: rotation increment below this, rad.
    max_points : int
        Source points used at most (a seeded random subset above this).
    """

    max_iterations: int = 40
    normal_neighbours: int = 12
    min_fitness: float = 0.3
    min_correspondences: int = 100
    min_constraint: float = 1e-3
    tol_translation_m: float = 1e-5
    tol_rotation_rad: float = 1e-5
    max_points: int = 20_000


@dataclass(frozen=True)
class Correction:
    """Result of :func:`estimate_correction`.

    Attributes
    ----------
    transform : numpy.ndarray, shape (4, 4)
        ``odom_map2map``: maps the robot's points as placed by its odometry onto the fused map.
        The initial transform when not converged.
    rmse_m : float
        Root mean square point-to-plane distance of the matched points after alignment, m.
    fitness : float
        Fraction of the source points matched within ``max_dist_m`` after alignment.
    converged : bool
        True when the correction is trustworthy: enough overlap, well-constrained and converged.
    iterations : int
        ICP iterations run.
    correspondences : int
        Matched source points at the end.
    reason : str
        Why the correction was refused, empty when ``converged``.
    """

    transform: npt.NDArray[np.float64]
    rmse_m: float
    fitness: float
    converged: bool
    iterations: int = 0
    correspondences: int = 0
    reason: str = ""

    @property
    def translation_m(self) -> npt.NDArray[np.float64]:
        """Translation of :attr:`transform`, shape (3,), m."""
        return self.transform[:3, 3].copy()

    @property
    def yaw_rad(self) -> float:
        """Rotation of :attr:`transform` about the map ``z`` axis, rad."""
        return float(np.arctan2(self.transform[1, 0], self.transform[0, 0]))


def floor_to_z(floor_normal: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Rotation taking the unit ``floor_normal`` to ``+z``, shape (3, 3).

    Parameters
    ----------
    floor_normal : array_like, shape (3,)
        Upward floor normal in the ``map`` frame (need not be unit length).
    """
    n = np.asarray(floor_normal, dtype=np.float64).reshape(-1)
    if n.shape != (3,) or not np.isfinite(n).all() or np.linalg.norm(n) < 1e-9:
        raise ValueError(f"expected a non-zero floor_normal of shape (3,), got {n}")
    n = n / np.linalg.norm(n)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(n, z)
    s, c = np.linalg.norm(v), float(n @ z)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * ((1 - c) / s**2)


def se2_transform(tx_m: float, ty_m: float, yaw_rad: float) -> npt.NDArray[np.float64]:
    """4x4 transform of a translation ``(tx, ty, 0)`` m and a rotation ``yaw_rad`` about ``z``."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    t = np.eye(4)
    t[:2, :2] = [[c, -s], [s, c]]
    t[0, 3], t[1, 3] = tx_m, ty_m
    return t


def reference_normals(reference: npt.NDArray[np.float64], neighbours: int) -> npt.NDArray[np.float64]:
    """Unit surface normals of a reference cloud from its ``neighbours`` nearest points.

    Parameters
    ----------
    reference : numpy.ndarray, shape (M, 3)
        Reference points, m.
    neighbours : int
        Neighbourhood size for the local plane fit.

    Returns
    -------
    numpy.ndarray, shape (M, 3)
        Unit normals (sign arbitrary: point-to-plane residuals do not depend on it).
    """
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(reference))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(int(neighbours)))
    return np.asarray(pcd.normals, dtype=np.float64)


def se2_rows(normals: npt.NDArray[np.float64], arm: npt.NDArray[np.float64],
             radius: float) -> npt.NDArray[np.float64]:
    """Jacobian rows (N, 3) of point-to-plane residuals in (t_x, t_y, θ · radius).

    ``normals`` (N, 3) unit, ``arm`` (N, 3) m from the point the rotation is about; the yaw column
    is scaled by ``radius`` (m) so translation and rotation are comparable.
    """
    n = normals
    return np.column_stack([n[:, 0], n[:, 1], (n[:, 1] * arm[:, 0] - n[:, 0] * arm[:, 1]) / radius])


def tukey_weights(residuals: npt.NDArray[np.float64], min_scale_m: float) -> tuple[npt.NDArray[np.float64], float]:
    """Tukey biweights (N,) in [0, 1] of ``residuals`` (N,) m, and the robust scale used (m).

    The scale is 1.4826 × the median absolute residual, at least ``min_scale_m``; residuals
    beyond 4.685 scales weigh nothing.
    """
    scale = max(1.4826 * float(np.median(np.abs(residuals))), min_scale_m)
    u = residuals / (4.685 * scale)
    return np.where(np.abs(u) < 1.0, (1.0 - u**2) ** 2, 0.0), scale


class NearestNeighbours:
    """Nearest reference point of each query point (Open3D tensor KNN on the CPU)."""

    def __init__(self, reference: npt.NDArray[np.float64]) -> None:
        import open3d as o3d

        self._o3d = o3d
        ref = o3d.core.Tensor(np.ascontiguousarray(reference))  # type: ignore[call-overload]
        self._nns = o3d.core.nns.NearestNeighborSearch(ref)
        self._nns.knn_index()

    def query(
        self, points: npt.NDArray[np.float64]
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        """Indices (N,) and distances (N,), m, of the nearest reference points."""
        query = self._o3d.core.Tensor(np.ascontiguousarray(points))  # type: ignore[call-overload]
        idx, dist2 = self._nns.knn_search(query, 1)
        return idx.numpy()[:, 0].astype(np.int64), np.sqrt(dist2.numpy()[:, 0])


def estimate_correction(
    robot_points_map: npt.ArrayLike,
    reference_points: npt.ArrayLike,
    initial: npt.ArrayLike | None = None,
    max_dist_m: float = 0.05,
    floor_normal: npt.ArrayLike = (0.0, 0.0, 1.0),
    settings: AlignSettings | None = None,
    reference_normals_map: npt.ArrayLike | None = None,
) -> Correction:
    """Estimate the floor-plane correction (x, y, yaw) of one robot's view against the map.

    Parameters
    ----------
    robot_points_map : array_like, shape (N, 3)
        The robot's points in the ``map`` frame as its odometry placed them, m.
    reference_points : array_like, shape (M, 3)
        The fused map to align to (e.g. voxel centroids seen by other robots), m.
    initial : array_like, shape (4, 4), optional
        Initial ``odom_map2map`` guess (identity by default). Its height, roll and pitch are kept.
    max_dist_m : float
        Correspondences farther apart than this are ignored, m. Must exceed the expected
        odometry error (e.g. 50 mm for errors of 15 mm and 2° within 1 m).
    floor_normal : array_like, shape (3,)
        Upward normal of the floor in ``map``: the rotation axis and the normal of the plane the
        translation stays in.
    settings : AlignSettings, optional
        Iteration and acceptance settings.
    reference_normals_map : array_like, shape (M, 3), optional
        Reference normals if already known (estimated from the reference otherwise).

    Returns
    -------
    Correction
        The transform to apply to the robot's points, with its quality figures.

    Raises
    ------
    ValueError
        On wrong shapes, a non-rigid ``initial`` or ``max_dist_m <= 0``.
    """
    cfg = settings or AlignSettings()
    src = check_points(robot_points_map, "robot_points_map")
    ref = check_points(reference_points, "reference_points")
    init = check_transform(np.eye(4) if initial is None else initial, "initial")
    if not max_dist_m > 0:
        raise ValueError(f"expected max_dist_m > 0, got {max_dist_m}")
    if ref.shape[0] < cfg.normal_neighbours or src.shape[0] < cfg.min_correspondences:
        return Correction(
            init, float("nan"), 0.0, False,
            reason=f"too few points: {src.shape[0]} source, {ref.shape[0]} reference",
        )
    if reference_normals_map is None:
        normals = reference_normals(ref, cfg.normal_neighbours)
    else:
        normals = check_points(reference_normals_map, "reference_normals_map")
        if normals.shape != ref.shape:
            raise ValueError(f"expected reference_normals_map of shape {ref.shape}, got {normals.shape}")

    # work in a frame whose z is the floor normal ("floor frame")
    rot_f = floor_to_z(floor_normal)
    if src.shape[0] > cfg.max_points:
        pick = np.random.default_rng(0).choice(src.shape[0], cfg.max_points, replace=False)
        src = src[pick]
    src_f = transform_points(init, src) @ rot_f.T
    ref_f = ref @ rot_f.T
    nrm_f = normals @ rot_f.T
    nns = NearestNeighbours(ref_f)

    delta = np.eye(4)  # accumulated correction in the floor frame
    cur = src_f
    converged = False
    it = 0
    matched = np.zeros(src_f.shape[0], dtype=bool)
    for it in range(1, cfg.max_iterations + 1):
        idx, dist = nns.query(cur)
        matched = dist < max_dist_m
        if matched.sum() < cfg.min_correspondences:
            break
        p, q, n = cur[matched], ref_f[idx[matched]], nrm_f[idx[matched]]
        r = ((p - q) * n).sum(axis=1)
        # rotate about the matched points' centroid, yaw scaled by their radius of gyration,
        # so translation and rotation are decoupled and comparable
        centre = p.mean(axis=0)
        radius = float(np.sqrt(((p[:, :2] - centre[:2]) ** 2).sum(axis=1).mean())) or 1.0
        arm = p - centre
        jac = se2_rows(n, arm, radius)
        w, _ = tukey_weights(r, 1e-4)
        jw = jac * w[:, None]
        h = jw.T @ jac / max(float(w.sum()), 1e-12)
        g = jw.T @ r / max(float(w.sum()), 1e-12)
        eig = np.linalg.eigvalsh(h)
        if eig[0] < cfg.min_constraint:
            return Correction(
                init, float("nan"), float(matched.mean()), False, it, int(matched.sum()),
                reason=f"degenerate view: x, y, yaw not all constrained (eigenvalues {eig})",
            )
        x = -np.linalg.solve(h, g)
        tx, ty, yaw = float(x[0]), float(x[1]), float(x[2] / radius)
        step = se2_transform(tx, ty, yaw)
        # rotate about the centroid: p' = R (p - c) + c + t
        step[:2, 3] += centre[:2] - step[:2, :2] @ centre[:2]
        delta = step @ delta
        cur = transform_points(delta, src_f)
        if np.hypot(tx, ty) < cfg.tol_translation_m and abs(yaw) < cfg.tol_rotation_rad:
            converged = True
            break

    idx, dist = nns.query(cur)
    matched = dist < max_dist_m
    n_match = int(matched.sum())
    fitness = float(matched.mean())
    if n_match:
        r = ((cur[matched] - ref_f[idx[matched]]) * nrm_f[idx[matched]]).sum(axis=1)
        rmse = float(np.sqrt(np.mean(r**2)))
    else:
        rmse = float("nan")
    reason = ""
    if n_match < cfg.min_correspondences:
        reason = f"too little overlap: {n_match} points within {max_dist_m} m"
    elif fitness < cfg.min_fitness:
        reason = f"too little overlap: fitness {fitness:.2f} < {cfg.min_fitness}"
    elif not converged:
        reason = f"not converged in {cfg.max_iterations} iterations"
    if reason:
        log.debug("alignment refused: %s", reason)
        return Correction(init, rmse, fitness, False, it, n_match, reason)
    # back to map: odom_map2map = R_fᵀ Δ R_f · initial
    conj = np.eye(4)
    conj[:3, :3] = rot_f
    transform = conj.T @ delta @ conj @ init
    return Correction(transform, rmse, fitness, True, it, n_match)


# ----------------------------------------------------------------------------- the whole fleet at once


@dataclass(frozen=True)
class FleetAlignSettings:
    """Settings of :func:`align_fleet`.

    Attributes
    ----------
    max_dist_m : tuple of float
        Correspondence distance of each pass, coarse to fine, m (the first above the odometry error).
    iterations : int
        Gauss-Newton iterations per pass at most.
    prior_xy_m, prior_yaw_rad : float
        1-σ odometry error of a robot's position (m) and heading (rad): the prior that holds a
        robot where its odometry put it in directions its overlaps do not constrain.
    noise_m : float
        Smallest 1-σ point-to-plane noise assumed for the data, m (the robust scale is used when larger).
    min_correspondences : int
        Matched points a pair of robots needs for its overlap to count.
    normal_neighbours : int
        Neighbours of each point used to estimate its surface normal.
    min_normal_dot : float
        Least ``n_i · n_j`` of matched points' normals, each oriented towards the robot that saw it:
        a block's front face never matches its back face.
    min_constraint : float
        Smallest eigenvalue of a robot's data information per matched point (unit noise; yaw
        scaled by the fleet's radius) for a direction to count as constrained by its overlaps.
        Noisy normals on one straight wall give its along-wall direction a few 0.001: a robot
        moves only in its constrained directions (the others stay at odometry).
    tol_m : float
        Convergence: largest increment of any robot (translation, or yaw times the fleet's radius), m.
    """

    max_dist_m: tuple[float, ...] = (0.05, 0.010)
    iterations: int = 30
    prior_xy_m: float = 0.01
    prior_yaw_rad: float = math.radians(1.0)
    noise_m: float = 0.001
    min_correspondences: int = 50
    normal_neighbours: int = 12
    min_normal_dot: float = 0.7
    min_constraint: float = 0.01
    tol_m: float = 1e-5


@dataclass(frozen=True)
class FleetAlignment:
    """Result of :func:`align_fleet`.

    Attributes
    ----------
    corrections : dict of str to numpy.ndarray, each (4, 4)
        ``odom_map2map`` of every robot (identity for a robot no overlap constrained).
    results : dict of str to Correction
        Per robot: its transform, the point-to-plane RMS of its matched points (m), the fraction
        of its points matched, ``converged`` when some overlap constrained it, and a reason.
    constrained : dict of str to tuple of str
        Which of ``"x"``, ``"y"``, ``"yaw"`` (in the robot's own frame of the map axes) its
        overlaps constrained; the rest stayed at its odometry (the prior).
    pairs : dict of tuple of str to int
        Matched points of each overlapping pair in the last pass.
    iterations : int
        Iterations run over all passes.
    """

    corrections: dict[str, npt.NDArray[np.float64]]
    results: dict[str, Correction]
    constrained: dict[str, tuple[str, ...]]
    pairs: dict[tuple[str, str], int]
    iterations: int


def _oriented_normals(points: npt.NDArray[np.float64], origin: npt.NDArray[np.float64],
                      neighbours: int) -> npt.NDArray[np.float64]:
    """Unit normals (N, 3) of ``points`` (N, 3) turned to face ``origin`` (3,), the robot that saw them."""
    n = reference_normals(points, neighbours)
    flip = ((origin[None, :] - points) * n).sum(axis=1) < 0
    n[flip] *= -1.0
    return n


def align_fleet(
    views: Mapping[str, npt.ArrayLike],
    origins: Mapping[str, npt.ArrayLike],
    settings: FleetAlignSettings | None = None,
    priors: Mapping[str, npt.ArrayLike] | None = None,
    links: Mapping[tuple[str, str], npt.ArrayLike] | None = None,
) -> FleetAlignment:
    """Corrections (x, y, yaw on the floor) of every robot at once, from the overlaps of their views.

    One least-squares problem for the whole fleet: for each pair of robots whose views overlap,
    point-to-plane residuals between matched points of the two (each robot's correction moves its
    own points), and for each robot a prior that its odometry is right within ``prior_xy_m`` and
    ``prior_yaw_rad``. Solved by Gauss-Newton with Tukey weights, coarse to fine. No robot is
    the anchor: where overlaps tie robots together their corrections come out as the consensus
    of their odometries (independent errors average out); a direction no overlap constrains (a
    pair that sees only faces across x cannot tell y) stays at odometry, and a robot whose view
    overlaps nobody's is not moved.

    Parameters
    ----------
    views : dict of str to array_like, each (K_r, 3)
        Each robot's points on near-vertical surfaces in ``map`` as its odometry placed them, m.
    origins : dict of str to array_like, each (3,) or (2,)
        Where each robot saw them from (its camera, or its base), ``map``, m: orients the normals
        and centres the prior. ``z`` defaults to 0.
    settings : FleetAlignSettings, optional
    priors : dict of str to array_like, each (3, 3), optional
        Covariance of each robot's odometry (x m, y m, yaw rad), as the robot reports it with its
        pose; a robot without one, or with one that is not positive definite (a firmware that
        reports zeros), gets ``prior_xy_m`` and ``prior_yaw_rad``.
    links : dict of (str, str) to array_like, each (3, 3), optional
        Odometry edges of a pose graph: views ``a`` and ``b`` are two stops of one robot, and the
        odometry's increment between them is right within this covariance (x m, y m, yaw rad; the
        growth of the covariance the robot reported between the two). Each link holds the two
        corrections together (their difference at ``b``'s position, weighted by its inverse): a
        robot's stops move as a chain, bent only as much as its odometry may have drifted, so a
        stop that overlaps nobody follows the stops that do. A linked view moves in every
        direction (the chain holds what its own overlaps do not), and counts as placed when a
        view of its chain is constrained by an overlap. Views ``b`` and ``a`` need origins;
        covariances that are not positive definite get a floor of 1 mm and 0.1°.

    Returns
    -------
    FleetAlignment

    Raises
    ------
    ValueError
        On a view that is not (K, 3) finite, or a robot without an origin.
    """
    cfg = settings or FleetAlignSettings()
    ids = sorted(views)
    pts: dict[str, npt.NDArray[np.float64]] = {}
    org: dict[str, npt.NDArray[np.float64]] = {}
    for rid in ids:
        pts[rid] = check_points(views[rid], f"views[{rid!r}]")
        if rid not in origins:
            raise ValueError(f"no origin for robot {rid!r}")
        o = np.asarray(origins[rid], dtype=np.float64).reshape(-1)
        if o.shape not in ((2,), (3,)) or not np.isfinite(o).all():
            raise ValueError(f"expected origins[{rid!r}] of shape (2,) or (3,), got {o}")
        org[rid] = np.append(o, 0.0) if o.shape == (2,) else o
    default_w = np.diag([cfg.prior_xy_m**-2, cfg.prior_xy_m**-2, cfg.prior_yaw_rad**-2])
    prior_w = {rid: default_w for rid in ids}
    for rid, cov in (priors or {}).items():
        c = np.asarray(cov, dtype=np.float64)
        if rid in prior_w and c.shape == (3, 3) and np.isfinite(c).all() and np.allclose(c, c.T):
            if np.linalg.eigvalsh(c)[0] > 0:
                prior_w[rid] = np.linalg.inv(c)
    usable = [rid for rid in ids if len(pts[rid]) >= cfg.normal_neighbours]
    link_w = _link_weights(links or {}, set(usable))
    linked = {rid for pair in link_w for rid in pair}
    nrm = {rid: _oriented_normals(pts[rid], org[rid], cfg.normal_neighbours) for rid in usable}
    idx = {rid: k for k, rid in enumerate(usable)}
    n_rob = len(usable)
    # work about the fleet's centroid, yaw scaled by its radius: unknowns in metres alike
    allp = np.concatenate([pts[r] for r in usable]) if usable else np.zeros((0, 3))
    centre = allp.mean(axis=0) if len(allp) else np.zeros(3)
    radius = float(np.sqrt(((allp[:, :2] - centre[:2]) ** 2).sum(axis=1).mean())) if len(allp) else 1.0
    radius = radius or 1.0
    # state: each robot's SE(2) correction about the origin of map, as (4, 4)
    corr = {rid: np.eye(4) for rid in ids}
    boxes = {r: (col_min(pts[r][:, :2]), col_max(pts[r][:, :2])) for r in usable}
    iterations = 0
    pair_counts: dict[tuple[str, str], int] = {}
    geo: dict[str, npt.NDArray[np.float64]] = {}  # per robot: Σ t·J Jᵀ of its matches (Tukey weights t)
    geo_w: dict[str, float] = {}
    stats: dict[str, list[float]] = {}
    matched_of = {r: np.zeros(len(pts[r]), dtype=bool) for r in usable}
    for max_dist in cfg.max_dist_m if n_rob else ():
        for _it in range(cfg.iterations):
            iterations += 1
            cur = {r: transform_points(corr[r], pts[r]) for r in usable}
            cur_n = {r: nrm[r] @ corr[r][:3, :3].T for r in usable}
            h = np.zeros((3 * n_rob, 3 * n_rob))
            g = np.zeros(3 * n_rob)
            geo = {r: np.zeros((3, 3)) for r in usable}
            geo_w = dict.fromkeys(usable, 0.0)
            pair_counts = {}
            stats = {r: [] for r in usable}
            matched_of = {r: np.zeros(len(pts[r]), dtype=bool) for r in usable}
            for a_k, a in enumerate(usable):
                tree = None
                for b in usable[a_k + 1:]:
                    lo = np.maximum(boxes[a][0], boxes[b][0]) - max_dist - 0.05
                    hi = np.minimum(boxes[a][1], boxes[b][1]) + max_dist + 0.05
                    if (lo > hi).any():
                        continue
                    if tree is None:
                        tree = NearestNeighbours(cur[a])
                    j, dist = tree.query(cur[b])
                    ok = dist < max_dist
                    ok &= (cur_n[a][j] * cur_n[b]).sum(axis=1) >= cfg.min_normal_dot
                    if int(ok.sum()) < cfg.min_correspondences:
                        continue
                    p, q = cur[b][ok], cur[a][j[ok]]
                    n = cur_n[a][j[ok]]
                    r = ((p - q) * n).sum(axis=1)
                    arm = (p + q) / 2 - centre
                    row = se2_rows(n, arm, radius)
                    tukey, scale = tukey_weights(r, cfg.noise_m)
                    w = tukey / scale**2
                    jw = row * w[:, None]
                    blk = jw.T @ row
                    shape = (row * tukey[:, None]).T @ row
                    for rid in (a, b):
                        geo[rid] += shape
                        geo_w[rid] += float(tukey.sum())
                    ia, ib = slice(3 * idx[a], 3 * idx[a] + 3), slice(3 * idx[b], 3 * idx[b] + 3)
                    # r depends on +δ_b (moves p) and −δ_a (moves q)
                    h[ib, ib] += blk
                    h[ia, ia] += blk
                    h[ib, ia] -= blk
                    h[ia, ib] -= blk
                    g[ib] += jw.T @ r
                    g[ia] -= jw.T @ r
                    pair_counts[(a, b)] = int(ok.sum())
                    for rid in (a, b):
                        stats[rid].extend((r[w > 0] ** 2).tolist())
                    matched_of[b][ok] = True
                    matched_of[a][j[ok]] = True
            # the odometry prior of each robot: its position and heading moved as little as can be
            hp = np.zeros_like(h)
            gp = np.zeros_like(g)
            for rid in usable:
                k = 3 * idx[rid]
                pos = org[rid][:2]
                jp = _arm_jacobian(pos, centre, radius)
                wp = prior_w[rid]
                e = _moved(corr[rid], pos)
                hp[k:k + 3, k:k + 3] += jp.T @ wp @ jp
                gp[k:k + 3] += jp.T @ wp @ e
            # the odometry edges: two stops of a robot keep their relative pose within its drift
            for (a, b), wl in link_w.items():
                ka, kb = 3 * idx[a], 3 * idx[b]
                pos = org[b][:2]
                jp = _arm_jacobian(pos, centre, radius)
                e = _moved(corr[b], pos) - _moved(corr[a], pos)
                e[2] = math.atan2(math.sin(e[2]), math.cos(e[2]))
                blk = jp.T @ wl @ jp
                hp[kb:kb + 3, kb:kb + 3] += blk
                hp[ka:ka + 3, ka:ka + 3] += blk
                hp[ka:ka + 3, kb:kb + 3] -= blk
                hp[kb:kb + 3, ka:ka + 3] -= blk
                gp[kb:kb + 3] += jp.T @ wl @ e
                gp[ka:ka + 3] -= jp.T @ wl @ e
            step = -np.linalg.solve(h + hp, g + gp)
            # move each robot only in the directions its overlaps constrain (noise in the normals
            # must not steer an unconstrained one); a linked view moves with its chain
            for rid in usable:
                if rid in linked:
                    continue
                k = 3 * idx[rid]
                proj = _constrained_projector(geo[rid], geo_w[rid], cfg)
                step[k:k + 3] = proj @ step[k:k + 3]
            for rid in usable:
                k = 3 * idx[rid]
                tx, ty, yaw = step[k], step[k + 1], step[k + 2] / radius
                inc = se2_transform(tx, ty, yaw)
                inc[:2, 3] += centre[:2] - inc[:2, :2] @ centre[:2]  # rotate about the centre
                corr[rid] = inc @ corr[rid]
            if float(np.abs(step).max()) < cfg.tol_m:
                break
    results: dict[str, Correction] = {}
    constrained: dict[str, tuple[str, ...]] = {}
    chains = _chains(usable, link_w)
    held = {rid for chain in chains for rid in chain
            if any(_constrained_projector(geo.get(o, np.zeros((3, 3))), geo_w.get(o, 0.0), cfg).trace() > 0.5
                   for o in chain)}
    for rid in ids:
        if rid not in idx:
            results[rid] = Correction(corr[rid], float("nan"), 0.0, False, iterations, 0,
                                      f"too few points: {len(pts[rid])}")
            constrained[rid] = ()
            continue
        n_pts = _pair_points(pair_counts, rid)
        proj = _constrained_projector(geo.get(rid, np.zeros((3, 3))), geo_w.get(rid, 0.0), cfg)
        dirs = tuple(name for name, d in zip(("x", "y", "yaw"), np.diag(proj), strict=True) if d > 0.5)
        constrained[rid] = dirs
        sq = stats.get(rid, [])
        rmse = float(np.sqrt(np.mean(sq))) if sq else float("nan")
        fit = float(matched_of[rid].mean()) if n_pts else 0.0
        if not dirs and rid in linked and rid in held:
            constrained[rid] = ("x", "y", "yaw")
            results[rid] = Correction(corr[rid], rmse, fit, True, iterations, n_pts,
                                      "moved with its odometry chain")
        elif not dirs:
            results[rid] = Correction(corr[rid], rmse, fit, False, iterations, n_pts,
                                      "no overlap with another robot's view" if not n_pts
                                      else "overlaps constrain nothing")
        else:
            results[rid] = Correction(corr[rid], rmse, fit, True, iterations, n_pts)
    return FleetAlignment(corr, results, constrained, pair_counts, iterations)


def _arm_jacobian(pos: npt.NDArray[np.float64], centre: npt.NDArray[np.float64], radius: float
                  ) -> npt.NDArray[np.float64]:
    """d(shift at ``pos``, yaw) / d(increment about ``centre``, yaw scaled by ``radius``): (3, 3)."""
    arm = pos - centre[:2]
    return np.array([[1.0, 0.0, -arm[1] / radius], [0.0, 1.0, arm[0] / radius], [0.0, 0.0, 1.0 / radius]])


def _moved(corr: npt.NDArray[np.float64], pos: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """(dx, dy, yaw) a correction (4, 4) gives a floor position ``pos`` (2,): its shift there and its yaw."""
    moved = transform_points(corr, np.append(pos, 0.0)[None, :])[0, :2] - pos
    return np.array([moved[0], moved[1], math.atan2(corr[1, 0], corr[0, 0])])


#: floor of an odometry link's 1-σ (x, y m; yaw rad) where its covariance is not positive definite
_LINK_FLOOR = (0.001, math.radians(0.1))


def _link_weights(links: Mapping[tuple[str, str], npt.ArrayLike],
                  usable: set[str]) -> dict[tuple[str, str], npt.NDArray[np.float64]]:
    """The information (3, 3) of every link between two usable views (module :func:`align_fleet`).

    Raises
    ------
    ValueError
        On a link that is not a pair of two different views, or a covariance not (3, 3) finite.
    """
    floor = np.diag([_LINK_FLOOR[0] ** 2, _LINK_FLOOR[0] ** 2, _LINK_FLOOR[1] ** 2])
    out: dict[tuple[str, str], npt.NDArray[np.float64]] = {}
    for pair, cov in links.items():
        if len(pair) != 2 or pair[0] == pair[1]:
            raise ValueError(f"links: expected a pair of two views, got {pair!r}")
        c = np.asarray(cov, dtype=np.float64)
        if c.shape != (3, 3) or not np.isfinite(c).all():
            raise ValueError(f"links[{pair!r}]: expected a finite (3, 3) covariance, got {c.tolist()}")
        if pair[0] not in usable or pair[1] not in usable:
            continue
        c = (c + c.T) / 2
        if np.linalg.eigvalsh(c)[0] <= 0:
            c = c + floor
        out[(pair[0], pair[1])] = np.asarray(np.linalg.inv(c), dtype=np.float64)
    return out


def _chains(views: list[str], links: Mapping[tuple[str, str], object]) -> list[set[str]]:
    """The views tied together by links (connected components), each linked view in one set."""
    parent = {v: v for v in views}

    def root(v: str) -> str:
        while parent[v] != v:
            parent[v] = parent[parent[v]]
            v = parent[v]
        return v

    for a, b in links:
        parent[root(a)] = root(b)
    groups: dict[str, set[str]] = {}
    for a, b in links:
        groups.setdefault(root(a), set()).update((a, b))
    return list(groups.values())


def follow_links(corrections: Mapping[str, npt.NDArray[np.float64]], placed: set[str],
                 links: Mapping[tuple[str, str], npt.ArrayLike], positions: Mapping[str, npt.ArrayLike],
                 priors: Mapping[str, npt.ArrayLike]) -> dict[str, npt.NDArray[np.float64]]:
    """Corrections (4, 4) for views no overlap placed but a link ties to a placed one: what the pose
    graph gives a node with no data of its own.

    Out from the placed views along the links, each such view takes the correction at its position
    that its odometry prior (identity, ``priors[v]``) and the link to the view it is reached from
    (that view's correction, the link's covariance) agree on — the information-weighted mean of
    the two (x, y, yaw at its position). Views reached from none stay out.

    Parameters
    ----------
    corrections : dict of str to (4, 4)
        The solved corrections of the placed views.
    placed : set of str
        The views whose corrections count.
    links : dict of (str, str) to (3, 3)
        Covariance of the odometry between two views (either order).
    positions : dict of str to (2,) or (3,)
        Where each view was seen from, ``map``, m.
    priors : dict of str to (3, 3)
        Each view's odometry covariance (x, y, yaw); missing: 10 mm and 1°.

    Returns
    -------
    dict of str to (4, 4)
        The corrections of the views reached (not those in ``placed``).
    """
    default = np.diag([0.01**2, 0.01**2, math.radians(1.0) ** 2])
    floor = np.diag([_LINK_FLOOR[0] ** 2, _LINK_FLOOR[0] ** 2, _LINK_FLOOR[1] ** 2])
    nbrs: dict[str, list[tuple[str, npt.NDArray[np.float64]]]] = {}
    for (a, b), cov in links.items():
        c = np.asarray(cov, dtype=np.float64)
        c = (c + c.T) / 2
        if np.linalg.eigvalsh(c)[0] <= 0:
            c = c + floor
        nbrs.setdefault(a, []).append((b, c))
        nbrs.setdefault(b, []).append((a, c))
    known = {v: np.asarray(corrections[v], dtype=np.float64) for v in placed if v in corrections}
    out: dict[str, npt.NDArray[np.float64]] = {}
    frontier = sorted(known)
    while frontier:
        a = frontier.pop(0)
        for b, cov in nbrs.get(a, []):
            if b in known or b not in positions:
                continue
            pos = np.asarray(positions[b], dtype=np.float64).reshape(-1)[:2]
            prior = np.asarray(priors.get(b, default), dtype=np.float64)
            if prior.shape != (3, 3) or np.linalg.eigvalsh((prior + prior.T) / 2)[0] <= 0:
                prior = default
            wl, wp = np.linalg.inv(cov), np.linalg.inv(prior)
            e = np.linalg.solve(wp + wl, wl @ _moved(known[a], pos))
            T = se2_transform(0.0, 0.0, float(e[2]))
            T[:2, 3] = pos - T[:2, :2] @ pos + e[:2]  # turn about its position, then shift
            known[b] = out[b] = T
            frontier.append(b)
    return out


def _pair_points(pair_counts: dict[tuple[str, str], int], rid: str) -> int:
    """Matched points of the pairs ``rid`` is part of."""
    return sum(c for pair, c in pair_counts.items() if rid in pair)


def _constrained_projector(shape: npt.NDArray[np.float64], weight: float,
                           cfg: FleetAlignSettings) -> npt.NDArray[np.float64]:
    """Projector (3, 3) onto the directions a robot's matches constrain.

    ``shape`` (3, 3) is the sum of its matches' ``t · J Jᵀ`` (Tukey weights t, yaw scaled by the
    fleet's radius), ``weight`` the sum of their t: per weighted match, unit-free.
    """
    if weight <= 0:
        return np.zeros((3, 3))
    ev, vec = np.linalg.eigh(shape / weight)
    strong = vec[:, ev >= cfg.min_constraint]
    return np.asarray(strong @ strong.T, dtype=np.float64)
