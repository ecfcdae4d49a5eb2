"""Per-robot alignment: correct a robot's odometry against the fused map, the floor as a constraint.

On a flat floor a robot's odometry drifts in ``x``, ``y`` and yaw; its height, roll and pitch are
fixed by its wheels standing on the floor (and the floor plane is measured directly). So the
correction here has three degrees of freedom: a translation in the floor plane and a rotation
about the floor normal, found by point-to-plane ICP with a 3-DOF least-squares step:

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
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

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


def check_points(points: npt.ArrayLike, name: str) -> npt.NDArray[np.float64]:
    """Return ``points`` as a finite float64 array of shape (N, 3).

    Raises
    ------
    ValueError
        ``"expected {name} of shape (N, 3), got ..."`` or on non-finite values.
    """
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"expected {name} of shape (N, 3), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"expected finite {name}, got {int((~np.isfinite(arr)).sum())} non-finite")
    return arr


def check_transform(transform: npt.ArrayLike, name: str = "transform") -> npt.NDArray[np.float64]:
    """Return ``transform`` as a (4, 4) rigid transform, checking its rotation is orthonormal.

    Raises
    ------
    ValueError
        On a wrong shape, a non-orthonormal rotation or a bottom row other than ``(0, 0, 0, 1)``.
    """
    t = np.asarray(transform, dtype=np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"expected {name} of shape (4, 4), got {t.shape}")
    r = t[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise ValueError(f"expected {name} with an orthonormal right-handed rotation, got {r}")
    if not np.allclose(t[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"expected {name} bottom row (0, 0, 0, 1), got {t[3]}")
    return t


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


class _NearestNeighbours:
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
    src_f = (src @ init[:3, :3].T + init[:3, 3]) @ rot_f.T
    ref_f = ref @ rot_f.T
    nrm_f = normals @ rot_f.T
    nns = _NearestNeighbours(ref_f)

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
        # columns: t_x, t_y, θ · radius
        jac = np.column_stack([n[:, 0], n[:, 1], (n[:, 1] * arm[:, 0] - n[:, 0] * arm[:, 1]) / radius])
        scale = max(1.4826 * float(np.median(np.abs(r))), 1e-4)
        u = r / (4.685 * scale)
        w = np.where(np.abs(u) < 1.0, (1.0 - u**2) ** 2, 0.0)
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
        cur = src_f @ delta[:3, :3].T + delta[:3, 3]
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
