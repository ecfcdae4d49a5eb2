"""The glue between the Fuser and the fleet alignment: which voxels take part, and which corrections to keep.

:func:`align_views` takes every robot's raised voxels as its odometry placed them (the fuser drops
those on robots' bodies first, :func:`off_robot_bodies`), keeps those on near-vertical surfaces
(:func:`vertical_surfaces`), solves the whole fleet at once (:func:`triscan.fusion.align.align_fleet`)
and refuses corrections larger than odometry errs or fitting poorly (:func:`plausible`), solving
again without the worst refused robot. It is pure: the :class:`~triscan.fusion.fuser.Fuser` runs
it in a worker process (see there why).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from triscan.fusion.align import Correction, FleetAlignSettings, align_fleet, follow_links, reference_normals
from triscan.fusion.obstacles import ObstacleSettings, on_robots
from triscan.fusion.settings import FusionSettings
from triscan.protocol.geometry import transform_points

#: how far above its base a robot's cameras look from, m (orients the normals of what it saw)
ORIGIN_HEIGHT_M = 0.04


def odometry_covariance(pose_covariance: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The (3, 3) covariance of x (m), y (m), yaw (rad) out of a Profile's (6, 6) pose covariance.

    The Profile's rows and columns follow :meth:`Pose.as_tuple`: x, y, z, yaw, pitch, roll.
    """
    c6 = np.asarray(pose_covariance, dtype=np.float64).reshape(36)
    return c6[_XY_YAW].reshape(3, 3)  # fancy indexing copies


#: the flat indices of rows and columns x, y, yaw (0, 1, 3) of a (6, 6) covariance
_XY_YAW = np.array([6 * i + j for i in (0, 1, 3) for j in (0, 1, 3)])


def raised_points(points: npt.NDArray[np.float64], min_height_m: float) -> npt.NDArray[np.float64]:
    """The points (K, 3) at least ``min_height_m`` off the floor plane z = 0 (of (N, 3)).

    Above (obstacle faces) and below (pit walls): both are surfaces the floor is not, and a pit's
    walls are often the only surfaces a robot looking along it sees across its view.
    """
    return points[np.abs(points[:, 2]) >= min_height_m]


def off_robot_bodies(raised: Mapping[str, npt.NDArray[np.float64]], bodies: npt.ArrayLike,
                     settings: ObstacleSettings) -> dict[str, npt.NDArray[np.float64]]:
    """Each robot's points (K, 3) without those on a robot's body where one stood (``bodies``: (S, 3)
    x_m, y_m, yaw_rad), within the cube's half edge plus ``robot_margin_m``, as the summaries drop them.

    A robot seen by another is in that robot's view only: nobody else's view has a surface there
    to match it to, so it pulls the alignment towards whatever lies nearest (on the arena with
    exposure control the far robots' bodies, 0.9 m off, made the per-robot correction worse than
    odometry, and narrowed the gateway between them 145 → 126 mm).
    """
    q = np.asarray(bodies, dtype=np.float64).reshape(-1, 3)
    if not len(q):
        return dict(raised)
    half = settings.crossing.cube_m / 2 + settings.robot_margin_m
    return {rid: pts[~on_robots(pts, q, half)] for rid, pts in raised.items()}


def vertical_surfaces(points: npt.NDArray[np.float64], neighbours: int = 12,
                      max_abs_nz: float = 0.7) -> npt.NDArray[np.float64]:
    """The points (K, 3) of (N, 3) on near-vertical surfaces: local normal ``|n_z| <= max_abs_nz``.

    Only such surfaces constrain x, y and yaw; box tops and the floor (normals along z) add
    nothing to a floor-plane alignment but weight.
    """
    if len(points) < max(neighbours, 3):
        return points[:0]
    nz = np.abs(reference_normals(points, neighbours)[:, 2])
    return points[nz <= max_abs_nz]


@dataclass(frozen=True)
class AlignResult:
    """What :func:`align_views` decided.

    Attributes
    ----------
    corrections : dict of str to numpy.ndarray, each (4, 4)
        ``odom_map2map`` per robot (identity for robots not aligned).
    results : dict of str to Correction
        Per robot: its correction's quality, and why it was refused when it was.
    placed : tuple of str
        The robots whose correction was accepted.
    constrained : dict of str to tuple of str
        Which of ``x``, ``y``, ``yaw`` each robot's overlaps constrained (the rest is odometry).
    vertical : dict of str to int
        Near-vertical surface voxels per robot (what took part).
    attempts : int
        Fleet solves run (one, plus one per robot refused and left out).
    """

    corrections: dict[str, npt.NDArray[np.float64]]
    results: dict[str, Correction]
    placed: tuple[str, ...]
    constrained: dict[str, tuple[str, ...]]
    vertical: dict[str, int]
    attempts: int


def align_views(raised: dict[str, npt.NDArray[np.float64]], settings: FusionSettings,
                origins: Mapping[str, npt.ArrayLike] | None = None,
                priors: Mapping[str, npt.ArrayLike] | None = None,
                links: Mapping[tuple[str, str], npt.ArrayLike] | None = None) -> AlignResult:
    """Corrections of every robot from its raised voxels (K_r, 3) m in ``map`` as odometry placed them.

    All robots at once (:func:`~triscan.fusion.align.align_fleet`): their near-vertical
    surfaces are matched pairwise where views overlap, each robot held to its odometry by a
    prior, so overlapping robots come out at the consensus of their odometries and directions
    no overlap constrains stay at odometry. A robot whose correction fails :func:`plausible`
    (shift, yaw, fit) is left at odometry and the rest solved again without it.

    ``origins`` (robot id to (x, y[, z]) m in ``map``) says where each robot looked from (its
    last pose); a robot without one is taken to have looked from its view's centre. ``priors``
    (robot id to the (3, 3) covariance of x, y, yaw it reported) holds each robot to its odometry;
    robots without one get ``align_prior_xy_m`` and ``align_prior_yaw_rad``. ``links`` (pairs of
    views to the covariance of the odometry between them) makes it a pose graph over a robot's
    stops fed as views of their own (:func:`~triscan.fusion.align.align_fleet`); a link to a
    refused view is dropped with it.

    Pure (no state; picklable arguments), so it can run in a worker process: Open3D's normal
    estimation and nearest-neighbour search hold the GIL, and would stall ingest and summaries
    for the whole alignment if run in a thread of the service. See :meth:`triscan.fusion.fuser.Fuser.realign`.
    """
    s = settings
    views = {rid: vertical_surfaces(pts) for rid, pts in raised.items()}
    priors = dict(priors or {})
    origins = dict(origins or {})
    for rid, v in views.items():
        if rid not in origins:
            origins[rid] = v.mean(axis=0) if len(v) else np.zeros(3)
    cfg = FleetAlignSettings(max_dist_m=(s.align_max_dist_m, s.align_refine_dist_m),
                             prior_xy_m=s.align_prior_xy_m, prior_yaw_rad=s.align_prior_yaw_rad,
                             min_correspondences=s.align_min_overlap)
    refused: dict[str, Correction] = {}
    attempts = 0
    while True:
        live = {rid: v for rid, v in views.items() if rid not in refused and len(v) >= 50}
        fleet = align_fleet(live, {rid: origins[rid] for rid in live}, cfg,
                            {rid: priors[rid] for rid in live if rid in priors},
                            {pair: c for pair, c in (links or {}).items() if pair[0] in live and pair[1] in live})
        attempts += 1
        checks = {rid: plausible(c, live[rid].mean(axis=0), s) for rid, c in fleet.results.items() if c.converged}
        bad = {rid: c for rid, c in checks.items() if not c.converged}
        if not bad:
            break
        worst = max(bad, key=lambda rid: float(np.abs(fleet.corrections[rid][:2, 3]).max()))
        refused[worst] = bad[worst]
    results: dict[str, Correction] = {**refused}
    corrections = {rid: np.eye(4) for rid in views}
    for rid, c in fleet.results.items():
        results[rid] = c
        if c.converged:
            corrections[rid] = c.transform
    for rid, v in views.items():
        results.setdefault(rid, Correction(np.eye(4), float("nan"), 0.0, False,
                                           reason=f"too few vertical surface voxels ({len(v)})"))
    placed_set = {rid for rid, c in results.items() if c.converged and rid not in refused}
    if links:  # a stop with too few surfaces of its own moves with its chain (the graph's answer there)
        live_links = {pair: c for pair, c in links.items() if pair[0] in views and pair[1] in views
                      and pair[0] not in refused and pair[1] not in refused}
        for rid, T in follow_links(corrections, placed_set, live_links, origins, priors).items():
            corrections[rid] = T
            results[rid] = Correction(T, float("nan"), 0.0, True,
                                      reason="moved with its odometry chain (too few surfaces of its own)")
            placed_set.add(rid)
    placed = tuple(sorted(placed_set))
    return AlignResult(corrections, results, placed, {rid: fleet.constrained.get(rid, ()) for rid in views},
                       {r: len(v) for r, v in views.items()}, attempts)


def plausible(corr: Correction, centre: npt.NDArray[np.float64], s: FusionSettings) -> Correction:
    """Refuse a correction larger than odometry errs, or one whose matches fit poorly.

    The shift is that of the robot's view centre ``centre`` (3,) m, not of the map origin, so a
    small yaw of a robot far from the origin is not mistaken for a large shift.
    """
    if not corr.converged:
        return corr
    moved = transform_points(corr.transform, centre[None, :])[0] - centre
    shift = float(np.hypot(moved[0], moved[1]))
    why = ""
    if shift > s.align_max_shift_m:
        why = f"shift {1e3 * shift:.0f} mm > {1e3 * s.align_max_shift_m:.0f} mm"
    elif abs(corr.yaw_rad) > s.align_max_yaw_rad:
        why = f"yaw {math.degrees(corr.yaw_rad):.1f} deg > {math.degrees(s.align_max_yaw_rad):.1f} deg"
    elif corr.rmse_m > s.align_max_rmse_m:
        why = f"rmse {1e3 * corr.rmse_m:.1f} mm > {1e3 * s.align_max_rmse_m:.1f} mm"
    return replace(corr, converged=False, reason=f"implausible: {why}") if why else corr
