"""Obstacle segmentation and summaries from the voxelised map.

Input is the fused map as voxel centroids in ``map`` (up to ~1e6 of them), the raw point count
behind each voxel and which robots saw it. The pipeline is pure array maths:

1. fit the floor (:func:`triscan.fusion.floor.fit_floor`) and express every voxel in a
   floor-aligned frame: horizontal coordinates ``(a, b)`` on the floor, height ``h`` above it;
2. rasterise onto a 2-D grid of ``cell_m`` cells: per cell whether it holds raised voxels
   (``h > raised_min_m``), below-floor voxels (``h < -pit_min_m``), floor voxels, or nothing
   (unobserved);
3. raised regions = connected components of raised cells (after a 1-cell closing); each is an
   **obstacle**, a **wall** (long and thin) or a **step** (a flat top wide and deep enough for a
   robot to stand on), sized by a minimum-area rectangle of its voxels;
4. pits = below-floor cells plus the *enclosed* unobserved cells next to them (the near rim's
   shadow); a pit is only ever seeded by voxels seen below the floor, so an area nobody observed
   is never a hole. Widths are measured between the floor rims, row by row. A pit is a **hole**
   or, when elongated, a **trench**;
5. **gateways** = the free width between two raised regions, where it is narrower than
   ``gateway_max_m``, the two sides overlap across the gap and nothing else stands in it;
6. each gets its :class:`~triscan.fusion.crossing.CrossingResult`: the step rule for raised
   regions, the gap rule for pits, the gateway rule for gateways.

Partial views (scanners see fronts and tops, never backs) are expected: a raised region's
footprint comes from its top and the faces seen; a step's top depth counts as known only where
both of its far edges were seen to drop (else its measured depth is a lower bound).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from triscan.fusion.crossing import (
    CrossingResult,
    CrossingSettings,
    cross_gap,
    cross_step,
    pass_gateway,
)
from triscan.fusion.floor import FloorPlane, FloorSettings, check_points, fit_floor
from triscan.fusion.membership import VoxelRobots

log = logging.getLogger(__name__)

KINDS = ("obstacle", "wall", "step", "hole", "trench", "gateway")

#: Keys of one obstacles.json entry (issue 6), in order.
JSON_KEYS = (
    "id", "kind", "x_m", "y_m", "height_mm", "width_mm", "length_mm", "robots_needed",
    "feasible", "rule", "bridge_robots", "top_depth_known", "observed_by", "points", "confidence",
)

_MAX_CELLS = 16_000_000  # 40 m x 40 m at 10 mm


@dataclass(frozen=True)
class ObstacleSettings:
    """How obstacles are segmented and classified. Lengths in metres.

    Attributes
    ----------
    crossing : CrossingSettings
        The crossing model's parameters.
    floor : FloorSettings
        The floor fit's parameters.
    voxel_m : float
        Edge of the map's voxels (m); extents are corrected by the centroids' inset.
    cell_m : float
        Edge of the height-map cells (m), at least the voxel edge.
    raised_min_m : float
        Height above the floor from which a voxel is raised (m).
    pit_min_m : float
        Depth below the floor from which a voxel is evidence of a pit (m).
    min_voxels : int
        Fewest voxels of a raised region or (below the floor) of a pit.
    merge_gap_m : float
        Raised voxels closer than this (m) belong to one region (a sparse scan's gaps); two
        obstacles closer than this are one.
    fragment_gap_m : float
        Raised parts closer than this (m) with no floor seen between them are one object seen
        from different sides: a low step's near top and its far face, its middle never seen
        (0 = off). Two real obstacles this close, the floor between them in shadow, are merged
        too; the default (60 mm) is narrower than anything a robot passes through (L + 2e), so
        no gateway is lost.
    wall_aspect : float
        A raised region that is not a step, at least ``step_min_side_m`` long and at least this
        many times longer than wide, is a wall.
    step_min_side_m : float
        A raised region whose shorter side is at least this long and whose top is flat is a step
        (default 1.5 robot widths: an organism's front robot stands on it with margin).
    step_flat_fraction : float
        Fraction of a step's cells whose top lies within ``flat_tol_m`` of the step's height.
    step_min_top_m : float
        A flat-topped region whose shorter side was not seen to end (no drop seen behind it) is
        still a step when its top was seen this deep and its longer side is a step's (m).
    flat_tol_m : float
        Height tolerance of a flat top (m).
    trench_aspect : float
        A pit at least this many times longer than wide is a trench, else a hole.
    gateway_min_seen : float
        Fraction of a gateway's middle half over which ground (floor or pit) must have been seen.
    gateway_min_m : float
        Narrowest free gap reported as a gateway (m): narrower ones (half a robot) are cracks
        between obstacles, not passages.
    gateway_max_m : float
        Widest free gap between two raised regions reported as a gateway (m).
    gateway_facing_fraction : float
        The two sides of a gateway must face each other over at least this fraction of the
        smaller side's extent across the gap (else robots pass round a corner, not through).
    edge_search_m : float
        How far beyond a step's edge a drop is looked for (m).
    max_fill_m2 : float
        Largest enclosed unobserved area joined to a pit (m²).
    pit_fill_m : float
        How far from the cells seen below the floor unobserved cells are joined to a pit (m):
        the reach of a near rim's shadow.
    pit_join_m : float
        Farthest apart (centre to centre, m) two pit walls may be joined into one pit when the
        ground between them is unobserved (a trench seen along its length: its end walls).
    pit_join_floor_fraction : float
        Largest fraction of floor cells on the line between two pit walls that are joined
        (seen floor from sweeps of laser lines covers about half the cells; a trench's unseen
        inside shows a few cells of misregistered floor from the rims).
    robot_margin_m : float
        Margin around a robot's cube within which voxels are its body, not obstacles (m).
    """

    crossing: CrossingSettings = field(default_factory=CrossingSettings)
    floor: FloorSettings = field(default_factory=FloorSettings)
    voxel_m: float = 0.005
    cell_m: float = 0.010
    raised_min_m: float = 0.012
    pit_min_m: float = 0.008
    min_voxels: int = 8
    merge_gap_m: float = 0.015
    fragment_gap_m: float = 0.06
    wall_aspect: float = 4.0
    step_min_side_m: float = 0.150
    step_flat_fraction: float = 0.5
    step_min_top_m: float = 0.040
    flat_tol_m: float = 0.010
    trench_aspect: float = 3.0
    gateway_min_m: float = 0.050
    gateway_min_seen: float = 0.15
    gateway_max_m: float = 0.400
    gateway_facing_fraction: float = 0.75
    edge_search_m: float = 0.050
    max_fill_m2: float = 0.25
    pit_fill_m: float = 0.15
    pit_join_m: float = 0.50
    pit_join_floor_fraction: float = 0.25
    robot_margin_m: float = 0.025

    def __post_init__(self) -> None:
        for name in ("voxel_m", "cell_m", "raised_min_m", "pit_min_m", "flat_tol_m",
                     "gateway_min_m", "gateway_max_m", "edge_search_m", "step_min_side_m",
                     "step_min_top_m", "max_fill_m2", "pit_fill_m", "pit_join_m", "robot_margin_m",
                     "merge_gap_m"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a finite number > 0, got {v!r}")
        if self.cell_m < self.voxel_m:
            raise ValueError(
                f"cell_m: expected >= voxel_m ({self.voxel_m} m), got {self.cell_m!r}"
            )
        for name in ("wall_aspect", "trench_aspect"):
            if not getattr(self, name) >= 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)!r}")
        if not 0 <= self.step_flat_fraction <= 1:
            raise ValueError(
                f"step_flat_fraction: expected in [0, 1], got {self.step_flat_fraction!r}"
            )
        if not (math.isfinite(self.fragment_gap_m) and self.fragment_gap_m >= 0):
            raise ValueError(f"fragment_gap_m: expected a finite number >= 0, got {self.fragment_gap_m!r}")
        if self.min_voxels < 1:
            raise ValueError(f"min_voxels: expected >= 1, got {self.min_voxels!r}")


@dataclass(frozen=True)
class Obstacle:
    """One summarised obstacle, floor-relative, in the ``map`` frame.

    Attributes
    ----------
    id : int
        Index in the summary (1-based, ordered by x then y).
    kind : str
        One of :data:`KINDS`.
    x_m, y_m : float
        Centre on the floor in ``map`` (m); a gateway's is the centre of its gap.
    height_mm : float
        Top above the floor (mm); for holes and trenches the deepest point seen below it.
    width_mm : float
        Extent across which a robot crosses (mm): the shorter side; a gateway's free gap.
    length_mm : float
        The other horizontal extent (mm).
    heading_rad : float
        Direction in ``map`` (angle from x about z, rad) along which ``width_mm`` is measured.
    crossing : CrossingResult
        Robots needed and the rule that decided.
    observed_by : tuple[str, ...]
        Sorted ids of the robots that saw it.
    points : int
        Raw points behind its voxels.
    voxels : int
        Its voxels.
    confidence : float
        0..1, grows with the voxels seen and the robots that saw them.
    top_depth_mm : float | None
        Steps: measured depth of the top along the climb (mm); a lower bound unless
        ``crossing.top_depth_known``.
    """

    id: int
    kind: str
    x_m: float
    y_m: float
    height_mm: float
    width_mm: float
    length_mm: float
    heading_rad: float
    crossing: CrossingResult
    observed_by: tuple[str, ...]
    points: int
    voxels: int
    confidence: float
    top_depth_mm: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """The obstacles.json entry: the keys of :data:`JSON_KEYS`, then extras."""
        c = self.crossing
        return {
            "id": self.id,
            "kind": self.kind,
            "x_m": round(self.x_m, 4),
            "y_m": round(self.y_m, 4),
            "height_mm": round(self.height_mm, 1),
            "width_mm": round(self.width_mm, 1),
            "length_mm": round(self.length_mm, 1),
            "robots_needed": c.robots_needed,
            "feasible": c.feasible,
            "rule": c.rule,
            "bridge_robots": c.bridge_robots if self.kind in ("hole", "trench") else None,
            "top_depth_known": c.top_depth_known if self.kind == "step" else None,
            "observed_by": list(self.observed_by),
            "points": self.points,
            "confidence": round(self.confidence, 3),
            "heading_deg": round(math.degrees(self.heading_rad), 1),
            "voxels": self.voxels,
            "top_depth_mm": None if self.top_depth_mm is None else round(self.top_depth_mm, 1),
            "organism_width": c.organism_width if self.kind == "gateway" else None,
        }


# ---------------------------------------------------------------------------- input checks


def _robot_membership(
    robot_mask: VoxelRobots | ArrayLike | Sequence[Iterable[str]], robot_ids: Sequence[str], m: int
) -> VoxelRobots:
    """Normalise per-voxel robots to a :class:`VoxelRobots` (robot index r = ``robot_ids[r]``)."""
    if isinstance(robot_mask, VoxelRobots):
        if len(robot_mask) != m:
            raise ValueError(f"robot_mask: expected {m} voxels, got {len(robot_mask)}")
        return robot_mask
    if isinstance(robot_mask, np.ndarray) and np.issubdtype(robot_mask.dtype, np.integer):
        if robot_mask.shape != (m,):
            raise ValueError(f"robot_mask: expected shape ({m},), got {robot_mask.shape}")
        return VoxelRobots.from_masks(robot_mask)
    sets: list[Iterable[str]] = list(robot_mask)  # type: ignore[arg-type]
    if len(sets) != m:
        raise ValueError(f"robot_mask: expected {m} robot sets, got {len(sets)}")
    return VoxelRobots.from_sets(sets, robot_ids, name="robot_mask")


def _robots_of(members: VoxelRobots, voxels: NDArray[np.intp], robot_ids: Sequence[str]) -> tuple[str, ...]:
    return tuple(sorted(robot_ids[i] for i in members.union(voxels) if i < len(robot_ids)))


def _confidence(voxels: int, robots: int) -> float:
    """0..1: saturates with the voxels seen (scale 50), and counts a second robot's view."""
    return float((1.0 - math.exp(-voxels / 50.0)) * (0.6 + 0.4 * min(1.0, robots / 2.0)))


# ---------------------------------------------------------------------------- geometry helpers


@dataclass(frozen=True)
class _Rect:
    """An oriented rectangle on the floor: centre, unit axes, extents (m)."""

    centre: NDArray[np.float64]  # (2,)
    u: NDArray[np.float64]  # (2,) short axis
    v: NDArray[np.float64]  # (2,) long axis
    lo: NDArray[np.float64]  # (2,) min (along u, along v) relative to centre
    hi: NDArray[np.float64]  # (2,)

    @property
    def extent(self) -> NDArray[np.float64]:
        return self.hi - self.lo

    def local(self, ab: NDArray[np.float64]) -> NDArray[np.float64]:
        """Floor points (K, 2) → rectangle coordinates (K, 2) (along u, along v)."""
        d = ab - self.centre
        return np.stack([d @ self.u, d @ self.v], axis=1)


def _rect_of(ab: NDArray[np.float64], trim: float = 0.0) -> _Rect:
    """Minimum-area rectangle of floor points (K, 2), short axis first.

    The orientation is the minimum-area rectangle's; the extents are the ``trim`` and
    ``1 - trim`` quantiles of the points along its axes (robust to the noise of a few voxels).
    """
    (_cx, _cy), _, angle = cv2.minAreaRect(ab.astype(np.float32))
    t = math.radians(angle)
    e1 = np.array([math.cos(t), math.sin(t)])
    e2 = np.array([-math.sin(t), math.cos(t)])
    c0 = ab.mean(axis=0)
    p = np.stack([(ab - c0) @ e1, (ab - c0) @ e2], axis=1)
    lo, hi = np.quantile(p, [trim, 1.0 - trim], axis=0)
    if hi[0] - lo[0] > hi[1] - lo[1]:
        e1, e2 = e2, -e1
        lo, hi = np.array([lo[1], -hi[0]]), np.array([hi[1], -lo[0]])
    if e1[0] < 0 or (e1[0] == 0 and e1[1] < 0):  # a canonical heading in (-90°, 90°]
        e1, e2 = -e1, -e2
        lo, hi = -hi, -lo
    mid = (lo + hi) / 2
    centre = c0 + mid[0] * e1 + mid[1] * e2
    half = (hi - lo) / 2
    return _Rect(centre=centre, u=e1, v=e2, lo=-half, hi=half)


def _reframe(rect: _Rect, ab: NDArray[np.float64], pad: float) -> _Rect:
    """``rect``'s axes, re-fitted to enclose floor points (K, 2) plus ``pad`` (m), short first."""
    u, v = rect.u, rect.v
    loc = np.stack([ab @ u, ab @ v], axis=1)
    lo, hi = loc.min(axis=0) - pad, loc.max(axis=0) + pad
    if hi[0] - lo[0] > hi[1] - lo[1]:
        u, v = v, -u
        lo, hi = np.array([lo[1], -hi[0]]), np.array([hi[1], -lo[0]])
    if u[0] < 0 or (u[0] == 0 and u[1] < 0):
        u, v = -u, -v
        lo, hi = -hi, -lo
    mid = (lo + hi) / 2
    half = (hi - lo) / 2
    return _Rect(centre=mid[0] * u + mid[1] * v, u=u, v=v, lo=-half, hi=half)


def _heading(u: NDArray[np.float64], floor2map: NDArray[np.float64]) -> float:
    d = floor2map @ np.array([u[0], u[1], 0.0])
    return float(math.atan2(d[1], d[0]))


# ---------------------------------------------------------------------------- the map


@dataclass(frozen=True)
class _Grid:
    """Voxels in the floor frame and their height-map cells."""

    ab: NDArray[np.float64]  # (M, 2) floor coordinates (m)
    h: NDArray[np.float64]  # (M,) height above the floor (m)
    ij: NDArray[np.int64]  # (M, 2) cell of each voxel
    counts: NDArray[np.float64]  # (M,) raw points per voxel
    origin: NDArray[np.float64]  # (2,) floor coordinates of cell (0, 0)'s corner
    shape: tuple[int, int]
    cell_m: float
    order: NDArray[np.int64]  # (M,) voxels sorted by flat cell index
    sorted_flat: NDArray[np.int64]  # (M,) their flat cell indices, ascending

    def within(self, lo: NDArray[np.float64], hi: NDArray[np.float64]) -> NDArray[np.int64]:
        """Voxels whose floor coordinates lie in the box [lo, hi] (2,) m, by cell rows."""
        (i0, j0), (i1, j1) = self.cells_of(np.stack([lo, hi]))
        i0, j0 = max(int(i0), 0), max(int(j0), 0)
        i1, j1 = min(int(i1), self.shape[0] - 1), min(int(j1), self.shape[1] - 1)
        if i1 < i0 or j1 < j0:
            return np.zeros(0, dtype=np.int64)
        rows = np.arange(i0, i1 + 1) * self.shape[1]
        a = np.searchsorted(self.sorted_flat, rows + j0, side="left")
        b = np.searchsorted(self.sorted_flat, rows + j1, side="right")
        idx = np.concatenate([self.order[x:y] for x, y in zip(a, b, strict=True)])
        inside = np.all((self.ab[idx] >= lo) & (self.ab[idx] <= hi), axis=1)
        return idx[inside]

    def centres(self, ij: NDArray[np.int64]) -> NDArray[np.float64]:
        return self.origin + (ij + 0.5) * self.cell_m

    def cells_of(self, ab: NDArray[np.float64]) -> NDArray[np.int64]:
        return np.floor((ab - self.origin) / self.cell_m).astype(np.int64)


def _dense(idx: NDArray[np.int64], counts: NDArray[np.float64]) -> NDArray[np.int64]:
    """Drop sparse voxels: those with fewer than a quarter of the median count of ``idx``.

    At a surface's edge a voxel may catch only the tail of the noise (a few points pushed
    past the edge); its centroid then lies beyond the edge. Edges are measured without them.
    """
    if len(idx) == 0:
        return idx
    c = counts[idx]
    return idx[c >= 0.25 * float(np.median(c))]


def _grid(
    p: NDArray[np.float64], counts: NDArray[np.float64], plane: FloorPlane, cell_m: float
) -> _Grid:
    r = plane.floor2map()
    ab = np.dot(p, np.ascontiguousarray(r[:, :2]))  # np.dot: BLAS; `@` is slow for (M,3)@(3,2)
    h = p @ plane.normal + plane.offset_m
    origin = ab.min(axis=0) - cell_m
    ij = np.floor((ab - origin) / cell_m).astype(np.int64)
    shape = (int(ij[:, 0].max()) + 2, int(ij[:, 1].max()) + 2)
    if shape[0] * shape[1] > _MAX_CELLS:
        raise ValueError(
            f"map too large for cell_m {cell_m} m: expected at most {_MAX_CELLS} cells, "
            f"got {shape[0]}x{shape[1]}"
        )
    flat = ij[:, 0] * shape[1] + ij[:, 1]
    order = np.argsort(flat, kind="stable")
    return _Grid(ab=ab, h=h, ij=ij, counts=counts, origin=origin, shape=shape, cell_m=cell_m,
                 order=order, sorted_flat=flat[order])


def _occupancy(g: _Grid, sel: NDArray[np.bool_]) -> NDArray[np.uint8]:
    img = np.zeros(g.shape, dtype=np.uint8)
    img[g.ij[sel, 0], g.ij[sel, 1]] = 1
    return img


def _close(img: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Morphological closing with a 3×3 square (joins parts up to two cells apart)."""
    out = cv2.morphologyEx(img, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    return np.asarray(out, dtype=np.uint8)


def _floor_cells(g: _Grid, s: ObstacleSettings) -> NDArray[np.uint8]:
    """Cells holding voxels on the floor (neither raised nor below it), shape of the grid."""
    return _occupancy(g, (g.h <= s.raised_min_m) & (g.h >= -s.pit_min_m))


def _floor_between(
    g: _Grid, floor_img: NDArray[np.uint8], lab: NDArray[np.int32], p: NDArray[np.float64],
    q: NDArray[np.float64], keep: tuple[int, int],
) -> bool:
    """Whether floor was seen on the segment p → q (floor points (2,)), outside regions ``keep``."""
    n = max(2, int(np.linalg.norm(q - p) / (g.cell_m / 2)) + 2)
    line = p[None, :] + np.linspace(0.0, 1.0, n)[:, None] * (q - p)[None, :]
    cij = g.cells_of(line)
    inside = (cij >= 0).all(axis=1) & (cij < np.array(g.shape)).all(axis=1)
    cij = cij[inside]
    own = np.isin(lab[cij[:, 0], cij[:, 1]], keep)
    return bool(np.any(floor_img[cij[:, 0], cij[:, 1]][~own] > 0))


def _components_bridging(
    img: NDArray[np.uint8], g: _Grid, idx: NDArray[np.int64], s: ObstacleSettings
) -> tuple[int, NDArray[np.int32]]:
    """8-connected components of ``img``, with the parts of one partly seen object merged.

    Two components are one region when their voxels ``idx`` lie within ``merge_gap_m`` (the gaps
    of a sparse scan), or within ``fragment_gap_m`` with no floor seen between them (faces of
    one object seen from different sides, its unseen inside between them). A closing would join
    obstacles 25 mm apart on 10 mm cells.
    """
    n, lab = _components(img)
    if n <= 2:
        return n, lab
    vlab = lab[g.ij[idx, 0], g.ij[idx, 1]].astype(np.int64)
    members = [g.ab[idx[m]] for m in _groups(vlab, n)]
    boxes = np.array([[*m.min(axis=0), *m.max(axis=0)] for m in members])
    floor_img = _floor_cells(g, s)
    root = np.arange(n)

    def find(k: int) -> int:
        while root[k] != k:
            root[k] = root[root[k]]
            k = int(root[k])
        return k

    for a_ in range(1, n):
        sep = np.maximum(0.0, np.maximum(boxes[a_ - 1, :2] - boxes[a_:, 2:],
                                         boxes[a_:, :2] - boxes[a_ - 1, 2:]))
        reach = max(s.merge_gap_m, s.fragment_gap_m)
        for off in np.flatnonzero(np.hypot(sep[:, 0], sep[:, 1]) <= reach):
            b_ = a_ + 1 + int(off)
            if find(a_) == find(b_):
                continue
            d, ia, ib = _closest(members[a_ - 1], members[b_ - 1])
            if d <= s.merge_gap_m or (d <= s.fragment_gap_m and not _floor_between(
                    g, floor_img, lab, members[a_ - 1][ia], members[b_ - 1][ib], (a_, b_))):
                ra, rb = find(a_), find(b_)
                root[max(ra, rb)] = min(ra, rb)
    final = np.array([find(k) for k in range(n)])
    _, dense = np.unique(final, return_inverse=True)
    return int(dense.max()) + 1, dense.ravel()[lab].astype(np.int32)


def _components(img: NDArray[np.uint8], connectivity: int = 8) -> tuple[int, NDArray[np.int32]]:
    n, lab = cv2.connectedComponents(img, connectivity=connectivity, ltype=cv2.CV_32S)
    return int(n), np.asarray(lab, dtype=np.int32)


def _groups(labels: NDArray[np.int64], n: int) -> list[NDArray[np.int64]]:
    """Indices of each label 1..n-1 (label 0 dropped), one array per label."""
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(n + 1))
    return [order[bounds[k]:bounds[k + 1]] for k in range(1, n)]


# ---------------------------------------------------------------------------- segments


@dataclass
class _Segment:
    kind: str
    centre_ab: NDArray[np.float64]
    height_m: float
    width_m: float
    length_m: float
    u: NDArray[np.float64]
    crossing: CrossingResult
    voxels: NDArray[np.int64]  # indices into the input
    top_depth_m: float | None = None
    rect: _Rect | None = None
    cells: NDArray[np.int64] | None = None  # (K, 2) for raised regions
    extra_voxels: NDArray[np.int64] | None = None


def _drop_seen(
    g: _Grid, near: NDArray[np.int64], rect: _Rect, axis: int, sign: int, top_m: float,
    s: ObstacleSettings,
) -> bool:
    """Whether, past one edge of a raised region, voxels were seen lower than its top."""
    loc = rect.local(g.ab[near])
    other = 1 - axis
    edge = rect.hi[axis] if sign > 0 else rect.lo[axis]
    along = (loc[:, axis] - edge) * sign
    across = np.abs(loc[:, other] - (rect.lo[other] + rect.hi[other]) / 2)
    band = (along >= -s.cell_m) & (along <= s.edge_search_m)
    band &= across <= 0.4 * rect.extent[other] + s.cell_m
    band &= g.h[near] < top_m - max(s.flat_tol_m, s.raised_min_m)
    return int(band.sum()) >= 3


def _raised(g: _Grid, s: ObstacleSettings) -> list[_Segment]:
    raised = g.h > s.raised_min_m
    idx = np.flatnonzero(raised)
    # parts of a sparse scan within merge_gap_m of each other are one region
    n, lab = _components_bridging(_occupancy(g, raised), g, idx, s)
    vlab = lab[g.ij[idx, 0], g.ij[idx, 1]].astype(np.int64)
    out: list[_Segment] = []
    for members in _groups(vlab, n):
        vox = idx[members]
        if len(vox) < s.min_voxels:
            continue
        ab, h = g.ab[vox], g.h[vox]
        rect = _rect_of(g.ab[_dense(vox, g.counts)], trim=0.005)
        # no inset correction: an edge voxel's centroid sits inside the edge (a quarter voxel
        # on average) about as much as the noise pushes the outermost dense voxels out
        width, length = rect.extent
        top = float(np.percentile(h, 98))
        cells, inv = np.unique(g.ij[vox], axis=0, return_inverse=True)
        cell_top = np.full(len(cells), -np.inf)
        np.maximum.at(cell_top, inv.ravel(), h)
        flat = float(np.mean(cell_top >= top - s.flat_tol_m)) >= s.step_flat_fraction
        lo = ab.min(axis=0) - s.edge_search_m - s.cell_m
        hi = ab.max(axis=0) + s.edge_search_m + s.cell_m
        near = g.within(lo, hi)
        seen = [
            all(_drop_seen(g, near, rect, axis, sign, top, s) for sign in (-1, 1))
            for axis in (0, 1)
        ]
        top_vox = vox[h >= top - s.flat_tol_m]
        top_depth = float(np.ptp(rect.local(g.ab[top_vox])[:, 0])) if len(top_vox) else 0.0
        # a flat top running into the unseen (no drop seen behind it) may be a partly seen step
        partial_step = (not seen[0] and length >= s.step_min_side_m
                        and top_depth >= s.step_min_top_m)
        if flat and (width >= s.step_min_side_m or partial_step):
            kind = "step"
        elif length >= s.step_min_side_m and length >= s.wall_aspect * width:
            kind = "wall"
        else:
            kind = "obstacle"
        depth: float | None = None
        if kind == "step":
            extent = rect.extent
            longest = float(extent.max())
            if cross_step(top, longest, s.crossing).feasible or all(seen):
                # a measured depth is a lower bound: known enough when it suffices, or when
                # both edges were seen to drop
                crossing = cross_step(top, longest, s.crossing)
            else:
                crossing = cross_step(top, None, s.crossing)
            depth = longest
        elif seen[0]:
            # not a step, but seen to drop on both sides across it: its top is known to be no
            # deeper than its width (the truth's rule too), too shallow to hold the counterweight
            crossing = cross_step(top, float(width), s.crossing)
        else:
            crossing = cross_step(top, None, s.crossing)
        out.append(_Segment(
            kind=kind, centre_ab=rect.centre, height_m=top, width_m=float(width),
            length_m=float(length), u=rect.u, crossing=crossing, voxels=vox, top_depth_m=depth,
            rect=rect, cells=cells,
        ))
    return out


def _rim_gap(
    ab_floor: NDArray[np.float64], ab_below: NDArray[np.float64], ab_pit: NDArray[np.float64],
    rect: _Rect, axis: int, s: ObstacleSettings,
) -> tuple[float, float] | None:
    """Median free width and centre between the floor rims of a pit, row by row, along ``axis``.

    Rows are ``cell_m`` slices across ``axis``; the rows holding below-floor voxels (or, when
    fewer than three do, the pit's cells) cross it. In each, the pit's span (its cells and
    below-floor voxels) splits the floor voxels into the near and the far rim.

    Parameters
    ----------
    ab_floor : NDArray[np.float64]
        Floor voxels near the pit in rectangle coordinates, shape (K, 2) (m).
    ab_below : NDArray[np.float64]
        The pit's below-floor voxels in rectangle coordinates, shape (B, 2) (m).
    ab_pit : NDArray[np.float64]
        Below-floor voxels and the centres of the pit's cells, shape (P, 2) (m).
    """
    other = 1 - axis
    lo_o = rect.lo[other]
    nrow = math.ceil((rect.hi[other] - lo_o) / s.cell_m) + 1

    def row_of(ab: NDArray[np.float64]) -> NDArray[np.int64]:
        return np.floor((ab[:, other] - lo_o) / s.cell_m).astype(np.int64)

    rp = row_of(ab_pit)
    okp = (rp >= 0) & (rp < nrow)

    def interior(r: NDArray[np.int64]) -> NDArray[np.bool_]:
        # rows holding r, less the first and last: they straddle the pit's ends, where the
        # floor beyond an end lies across the row
        has = np.zeros(nrow, dtype=bool)
        has[r[(r >= 0) & (r < nrow)]] = True
        rows = np.flatnonzero(has)
        if len(rows) > 2:
            has[rows.min()] = has[rows.max()] = False
        return has

    # rows through the pit: those holding voxels seen below the floor; if only its end walls
    # were seen (a trench seen along its length), those holding its cells
    has_pit = interior(row_of(ab_below))
    if has_pit.sum() < 3:
        has_pit = interior(rp)
    span_lo = np.full(nrow, np.inf)
    span_hi = np.full(nrow, -np.inf)
    np.minimum.at(span_lo, rp[okp], ab_pit[okp, axis])
    np.maximum.at(span_hi, rp[okp], ab_pit[okp, axis])
    band = s.edge_search_m + s.cell_m
    rf = row_of(ab_floor)
    okf = (rf >= 0) & (rf < nrow)
    rf, a = rf[okf], ab_floor[okf, axis]
    keep = has_pit[rf] & (a >= span_lo[rf] - band) & (a <= span_hi[rf] + band)
    rf, a = rf[keep], a[keep]
    if len(a) == 0:
        return None
    mid = (span_lo[rf] + span_hi[rf]) / 2
    near = np.full(nrow, -np.inf)
    far = np.full(nrow, np.inf)
    side = a < mid
    np.maximum.at(near, rf[side], a[side])
    np.minimum.at(far, rf[~side], a[~side])
    ok = np.isfinite(near) & np.isfinite(far)
    if ok.sum() < 2:
        return None
    widths = far[ok] - near[ok]
    centres = (far[ok] + near[ok]) / 2
    return float(np.median(widths)), float(np.median(centres))


def _join_facing_pits(
    pit: NDArray[np.uint8], bimg: NDArray[np.uint8], fimg: NDArray[np.uint8], s: ObstacleSettings
) -> NDArray[np.uint8]:
    """Join pit parts whose convex hull holds (almost) no floor seen: one pit's walls.

    A trench seen only along its length shows its two end walls going down, with nothing seen
    between them (the bottom in the rims' shadow). Both walls are evidence that the floor is
    missing; when the ground between them is unobserved — never seen floor — they bound one pit.
    """
    n, lab = _components(pit)
    if n <= 2:
        return pit
    cells = [np.argwhere(lab == k) for k in range(1, n)]
    walls = [int(bimg[c[:, 0], c[:, 1]].sum()) >= 2 for c in cells]
    centres = np.array([c.mean(axis=0) for c in cells]) * 1.0
    reach = s.pit_join_m / s.cell_m
    out = pit.copy()
    for a in range(len(cells)):
        for b in range(a + 1, len(cells)):
            if not (walls[a] and walls[b]) or np.linalg.norm(centres[a] - centres[b]) > reach:
                continue
            both = np.vstack([cells[a], cells[b]])
            lo, hi = both.min(axis=0), both.max(axis=0) + 1
            hull = cv2.convexHull((both - lo)[:, ::-1].astype(np.int32))
            mask = np.zeros(tuple(hi - lo), dtype=np.uint8)
            cv2.fillConvexPoly(mask, hull, 1)
            sub = (slice(lo[0], hi[0]), slice(lo[1], hi[1]))
            # judge the ground on the line between the walls' centres (the hull's edge rows are
            # the pit's rims, where floor is seen)
            k = max(2, int(np.linalg.norm(centres[b] - centres[a]) * 2) + 2)
            line = np.rint(centres[a][None, :] + np.linspace(0, 1, k)[:, None]
                           * (centres[b] - centres[a])[None, :]).astype(np.int64)
            between = out[line[:, 0], line[:, 1]] == 0
            if not between.any():
                continue
            if float((fimg[line[between, 0], line[between, 1]] > 0).mean()) <= (
                    s.pit_join_floor_fraction):
                out[sub] |= (mask & (1 - fimg[sub])).astype(np.uint8)
    return out


def _pits(g: _Grid, s: ObstacleSettings) -> list[_Segment]:
    below = g.h < -s.pit_min_m
    if int(below.sum()) < s.min_voxels:
        return []
    floorish = ~below & (g.h <= s.raised_min_m)
    observed = _occupancy(g, np.ones(len(g.h), dtype=bool))
    bimg = _occupancy(g, below)
    fimg = _occupancy(g, floorish) & (1 - bimg)
    # enclosed unobserved areas next to below-floor evidence: the shadow of a pit's near rim
    n_u, lab_u = _components((1 - observed).astype(np.uint8), connectivity=4)
    border = np.unique(np.concatenate([lab_u[0], lab_u[-1], lab_u[:, 0], lab_u[:, -1]]))
    area = np.bincount(lab_u.ravel(), minlength=n_u) * g.cell_m**2
    grown = cv2.dilate(bimg, np.ones((3, 3), np.uint8))
    touching = np.unique(lab_u[(grown > 0) & (observed == 0)])
    fill_ids = [k for k in touching if k != 0 and k not in set(border.tolist())
                and area[k] <= s.max_fill_m2]
    pit = bimg.copy()
    if fill_ids:
        reach = 2 * math.ceil(s.pit_fill_m / g.cell_m) + 1  # only as far as a rim's shadow
        near_b = cv2.dilate(bimg, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (reach, reach)))
        pit |= (np.isin(lab_u, fill_ids) & (near_b > 0)).astype(np.uint8)
    pit = _close(pit) & (1 - fimg)
    pit |= bimg
    pit = _join_facing_pits(pit, bimg, fimg, s)
    n, lab = _components(pit)
    idx = np.flatnonzero(below)
    vlab = lab[g.ij[idx, 0], g.ij[idx, 1]].astype(np.int64)
    out: list[_Segment] = []
    for k, members in enumerate(_groups(vlab, n), start=1):
        vox = idx[members]
        if len(vox) < s.min_voxels:
            continue
        cells = np.argwhere(lab == k)
        # oriented by what was seen below the floor, sized by the pit's cells
        rect = _reframe(_rect_of(g.ab[vox]), g.centres(cells), g.cell_m / 2)
        lo = rect.centre - np.linalg.norm(rect.extent) / 2 - s.edge_search_m - 2 * s.cell_m
        hi = rect.centre + np.linalg.norm(rect.extent) / 2 + s.edge_search_m + 2 * s.cell_m
        box = g.within(lo, hi)
        fl = _dense(box[floorish[box]], g.counts)
        loc = rect.local(g.ab[fl])
        loc_below = rect.local(g.ab[vox])
        loc_pit = np.vstack([loc_below, rect.local(g.centres(cells))])
        sizes = [float(x) for x in rect.extent]
        centre = np.zeros(2)
        for axis in (0, 1):
            gap = _rim_gap(loc, loc_below, loc_pit, rect, axis, s)
            if gap is not None:
                sizes[axis], centre[axis] = gap
            else:
                centre[axis] = (rect.lo[axis] + rect.hi[axis]) / 2
        width, length = min(sizes), max(sizes)
        if width < 2 * s.cell_m:
            # floor seen on both sides within two cells: below-floor voxels amid seen floor are
            # noise or a misregistered patch, not a pit
            log.debug("pit at %s dropped: floor seen across it (%.1f mm)", rect.centre, width * 1e3)
            continue
        u = rect.u if sizes[0] <= sizes[1] else rect.v
        centre_ab = rect.centre + centre[0] * rect.u + centre[1] * rect.v
        depth = float(-np.percentile(g.h[vox], 2))
        kind = "trench" if length >= s.trench_aspect * width else "hole"
        out.append(_Segment(
            kind=kind, centre_ab=centre_ab, height_m=depth, width_m=width, length_m=length,
            u=u, crossing=cross_gap(width, s.crossing), voxels=vox, rect=rect,
        ))
    return out


def _boundary(cells: NDArray[np.int64], shape: tuple[int, int]) -> NDArray[np.int64]:
    img = np.zeros(shape, dtype=np.uint8)
    img[cells[:, 0], cells[:, 1]] = 1
    inner = cv2.erode(img, np.ones((3, 3), np.uint8))
    return np.argwhere((img > 0) & (inner == 0))


def _closest(
    a: NDArray[np.float64], b: NDArray[np.float64], chunk: int = 2048
) -> tuple[float, int, int]:
    """Closest pair between point sets (Ka, 2) and (Kb, 2): distance, index in a, index in b."""
    best = (math.inf, 0, 0)
    for start in range(0, len(a), chunk):
        d2 = ((a[start:start + chunk, None, :] - b[None, :, :]) ** 2).sum(axis=2)
        k = int(np.argmin(d2))
        i, j = divmod(k, d2.shape[1])
        if d2[i, j] < best[0] ** 2:
            best = (float(math.sqrt(d2[i, j])), start + i, j)
    return best


def _directions(
    closest: NDArray[np.float64], a: _Segment, b: _Segment, towards: NDArray[np.float64]
) -> list[NDArray[np.float64]]:
    """Candidate directions across a gap: the closest pair's and both sides' rectangle axes."""
    cands = [closest]
    for seg in (a, b):
        if seg.rect is not None:
            cands += [seg.rect.u, seg.rect.v]
    out = []
    for c in cands:
        n = float(np.linalg.norm(c))
        if n < 1e-9:
            continue
        c = c / n
        out.append(c if c @ towards >= 0 else -c)
    return out


def _profile(
    ab_i: NDArray[np.float64], ab_j: NDArray[np.float64], d: NDArray[np.float64],
    s: ObstacleSettings,
) -> tuple[float, float, NDArray[np.float64]] | None:
    """Free width between two sides facing each other across direction ``d``.

    Slices the overlap of the sides (along ``t``, perpendicular to ``d``) into bins and takes
    side i's nearest face and side j's nearest face in each. The sides face each other when at
    least half the bins are within tolerance of the narrowest one (parallel faces), not only
    near one corner.

    Parameters
    ----------
    ab_i, ab_j : NDArray[np.float64]
        Floor coordinates of the two sides' voxels, shapes (Ki, 2) and (Kj, 2) (m).
    d : NDArray[np.float64]
        Unit direction from side i to side j, shape (2,).

    Returns
    -------
    tuple | None
        (free width m, length of the facing part m, centre of the gap (2,) m), or None.
    """
    t = np.array([-d[1], d[0]])
    ti, di = ab_i @ t, ab_i @ d
    tj, dj = ab_j @ t, ab_j @ d
    t0, t1 = max(ti.min(), tj.min()), min(ti.max(), tj.max())
    if t1 - t0 < s.cell_m:
        return None
    nb = max(4, int((t1 - t0) / s.cell_m))
    bw = (t1 - t0) / nb
    near = np.full(nb, -np.inf)
    far = np.full(nb, np.inf)
    si = (ti >= t0) & (ti <= t1)
    sj = (tj >= t0) & (tj <= t1)
    np.maximum.at(near, np.minimum(((ti[si] - t0) / bw).astype(np.int64), nb - 1), di[si])
    np.minimum.at(far, np.minimum(((tj[sj] - t0) / bw).astype(np.int64), nb - 1), dj[sj])
    ok = np.isfinite(near) & np.isfinite(far)
    if ok.sum() < 2:
        return None
    w = far - near
    wmin = float(w[ok].min())
    if wmin <= 0:
        return None
    face = ok & (w <= wmin + max(2 * s.cell_m, 0.1 * wmin))
    if face.sum() < 0.5 * ok.sum():
        return None
    bins = np.flatnonzero(face)
    width = float(np.median(w[face]))
    length = float((bins.max() - bins.min() + 1) * bw)
    smaller = min(float(np.ptp(ti)), float(np.ptp(tj)))
    if length < s.gateway_facing_fraction * smaller:
        return None
    along = float(np.median((near[face] + far[face]) / 2))
    across = t0 + (bins.min() + bins.max() + 1) / 2 * bw
    return width, length, along * d + across * t


def _sight_crosses(
    eye_ab: NDArray[np.float64], seen_ab: NDArray[np.float64], a: NDArray[np.float64], b: NDArray[np.float64],
) -> bool:
    """Whether any line of sight from ``eye_ab`` (2,) to the points ``seen_ab`` (K, 2) crosses the
    segment ``a``-``b`` (2,): a robot saw something through that opening, so it is open."""
    if len(seen_ab) == 0:
        return False

    def cross(o: NDArray[np.float64], p: NDArray[np.float64], q: NDArray[np.float64]) -> NDArray[np.float64]:
        return (p[..., 0] - o[..., 0]) * (q[..., 1] - o[..., 1]) - (p[..., 1] - o[..., 1]) * (q[..., 0] - o[..., 0])

    d1 = cross(a, b, eye_ab)
    d2 = cross(a, b, seen_ab)
    d3 = cross(eye_ab, seen_ab, a)
    d4 = cross(eye_ab, seen_ab, b)
    return bool(np.any((d1 * d2 < 0) & (d3 * d4 < 0)))


def _gateways(g: _Grid, raised: list[_Segment], s: ObstacleSettings,
              sight: list[tuple[NDArray[np.float64], NDArray[np.float64]]] | None = None) -> list[_Segment]:
    """Gateways between raised regions; ``sight`` lists (eye (2,), points it saw (K, 2)) in floor
    coordinates, the robots' lines of sight, which prove a passage open where its floor was not seen."""
    if len(raised) < 2:
        return []
    lab = np.zeros(g.shape, dtype=np.int32)
    # ground seen in a passage: a sparse scan leaves stripes of floor a few cells apart, so a cell
    # counts as seen when floor was seen within two cells of it
    seen_img = cv2.dilate(_occupancy(g, g.h <= s.raised_min_m), np.ones((5, 5), np.uint8))
    bounds: list[NDArray[np.float64]] = []
    for k, seg in enumerate(raised, start=1):
        assert seg.cells is not None
        lab[seg.cells[:, 0], seg.cells[:, 1]] = k
        bounds.append(g.centres(_boundary(seg.cells, g.shape)))
    boxes = [(g.ab[seg.voxels].min(axis=0), g.ab[seg.voxels].max(axis=0)) for seg in raised]
    out: list[_Segment] = []
    reach = s.gateway_max_m + 2 * s.cell_m
    for i in range(len(raised)):
        for j in range(i + 1, len(raised)):
            (lo_i, hi_i), (lo_j, hi_j) = boxes[i], boxes[j]
            sep = np.maximum(0.0, np.maximum(lo_i - hi_j, lo_j - hi_i))
            if float(np.hypot(*sep)) > reach:
                continue
            d_cell, ci, cj = _closest(bounds[i], bounds[j])
            if d_cell > reach:
                continue
            p_i, p_j = bounds[i][ci], bounds[j][cj]
            ab_i = g.ab[_dense(raised[i].voxels, g.counts)]
            ab_j = g.ab[_dense(raised[j].voxels, g.counts)]
            towards = ab_j.mean(axis=0) - ab_i.mean(axis=0)
            best: tuple[float, float, NDArray[np.float64], NDArray[np.float64]] | None = None
            for d in _directions(p_j - p_i, raised[i], raised[j], towards):
                prof = _profile(ab_i, ab_j, d, s)
                if prof is not None and (best is None or prof[0] < best[0]):
                    best = (prof[0], prof[1], prof[2], d)
            if best is None:
                continue
            gap, length, centre, d = best
            if not s.gateway_min_m <= gap <= s.gateway_max_m:
                continue
            # nothing else may stand in the gap
            steps = np.linspace(-0.5, 0.5, max(3, int(gap / (s.cell_m / 2)) + 2))[1:-1]
            line = centre[None, :] + steps[:, None] * gap * d[None, :]
            cij = g.cells_of(line)
            inside = (cij >= 0).all(axis=1) & (cij < np.array(g.shape)).all(axis=1)
            hit = lab[cij[inside, 0], cij[inside, 1]]
            if np.any((hit != 0) & (hit != i + 1) & (hit != j + 1)):
                continue
            # a passage is ground seen between the sides (floor, or a pit in it), not the
            # unseen inside of one object: some of its middle half must have been seen (a low
            # robot sees a far passage's floor in a few sparse stripes)
            middle = np.abs(steps[inside]) <= 0.25
            free = (hit == 0) & middle
            seen = seen_img[cij[inside, 0], cij[inside, 1]][free] > 0
            if seen.size == 0 or seen.mean() < s.gateway_min_seen:
                # ...or a robot saw something beyond it through its middle half
                half = 0.25 * gap * d
                if not sight or not any(_sight_crosses(eye, pts, centre - half, centre + half) for eye, pts in sight):
                    continue
            out.append(_Segment(
                kind="gateway", centre_ab=centre,
                height_m=min(raised[i].height_m, raised[j].height_m), width_m=gap,
                length_m=length, u=d, crossing=pass_gateway(gap, s.crossing),
                voxels=raised[i].voxels, extra_voxels=raised[j].voxels,
            ))
    return out


def _on_robots(p: NDArray[np.float64], poses: ArrayLike, half_m: float) -> NDArray[np.bool_]:
    """Which points (M, 3) lie within ``half_m`` of a robot's centre in its own x and y."""
    q = np.asarray(poses, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 3 or not np.all(np.isfinite(q)):
        raise ValueError(f"robot_poses: expected finite shape (R, 3) (x_m, y_m, yaw_rad), got {q.shape}")
    out = np.zeros(len(p), dtype=bool)
    for x, y, yaw in q:
        dx, dy = p[:, 0] - x, p[:, 1] - y
        c, s_ = math.cos(yaw), math.sin(yaw)
        out |= (np.abs(c * dx + s_ * dy) <= half_m) & (np.abs(-s_ * dx + c * dy) <= half_m)
    return out


def summarise(
    points_map: ArrayLike,
    robot_mask: VoxelRobots | ArrayLike | Sequence[Iterable[str]],
    counts: ArrayLike,
    robot_ids: Sequence[str],
    settings: ObstacleSettings | None = None,
    floor: FloorPlane | None = None,
    robot_poses: ArrayLike | None = None,
) -> list[Obstacle]:
    """Segment the voxelised map into floor-relative obstacles and summarise each.

    Parameters
    ----------
    points_map : ArrayLike
        Voxel centroids in ``map``, shape (M, 3), metres.
    robot_mask : VoxelRobots, ArrayLike or sequence of sets
        Which robots saw each voxel: a :class:`~triscan.fusion.membership.VoxelRobots` of M
        voxels (robot index r for ``robot_ids[r]``, as the fused map keeps it), a ``uint64``
        bit mask of shape (M,) (bit r for ``robot_ids[r]``, as
        :class:`~triscan.fusion.voxelmap.VoxelMap` keeps it), or M sets of robot ids.
    counts : ArrayLike
        Raw points behind each voxel, shape (M,).
    robot_ids : Sequence[str]
        Robot ids in index (bit) order.
    settings : ObstacleSettings | None
        Segmentation and crossing parameters (defaults when None).
    floor : FloorPlane | None
        A floor already fitted to these points; fitted here when None.
    robot_poses : ArrayLike | None
        Poses of the fleet's robots in ``map``, shape (R, 3): x_m, y_m, yaw_rad. Voxels on a
        robot's body (its cube footprint, edge ``crossing.cube_m``, plus ``robot_margin_m``)
        are left out, so robots that see each other do not report each other as obstacles.

    Returns
    -------
    list[Obstacle]
        Ordered by x then y, ids from 1.

    Raises
    ------
    ValueError
        On malformed input, or when no floor is found.
    """
    s = settings or ObstacleSettings()
    p = check_points(points_map)
    m = len(p)
    cnt = np.asarray(counts)
    if cnt.shape != (m,):
        raise ValueError(f"counts: expected shape ({m},), got {cnt.shape}")
    members = _robot_membership(robot_mask, robot_ids, m)
    if robot_poses is not None:
        keep = ~_on_robots(p, robot_poses, s.crossing.cube_m / 2 + s.robot_margin_m)
        p, cnt, members = p[keep], cnt[keep], members.subset(keep)
        m = len(p)
    if m == 0:
        raise ValueError("no floor: expected map points, got none")
    plane = floor if floor is not None else fit_floor(p, cnt, s.floor)
    g = _grid(p, cnt.astype(np.float64), plane, s.cell_m)
    raised = _raised(g, s)
    sight = None
    if robot_poses is not None and len(np.asarray(robot_poses)) == len(robot_ids):
        poses = np.asarray(robot_poses, dtype=np.float64)
        ab_of = plane.floor2map()[:, :2]
        sight = []
        for k in range(min(len(poses), len(robot_ids))):
            saw = members.voxels_of(k)
            if len(saw) > 4000:
                saw = saw[:: len(saw) // 4000 + 1]
            eye = np.array([poses[k, 0], poses[k, 1], 0.0]) @ ab_of
            sight.append((eye, g.ab[saw]))
    segments = raised + _pits(g, s) + _gateways(g, raised, s, sight)
    floor2map = plane.floor2map()
    rows = []
    for seg in segments:
        vox = seg.voxels if seg.extra_voxels is None else np.concatenate(
            [seg.voxels, seg.extra_voxels])
        robots = _robots_of(members, vox, robot_ids)
        xyz = floor2map @ np.array([seg.centre_ab[0], seg.centre_ab[1], 0.0])
        xyz = xyz - plane.offset_m * plane.normal
        rows.append((float(xyz[0]), float(xyz[1]), seg, robots, vox))
    rows.sort(key=lambda r: (round(r[0], 4), round(r[1], 4), r[2].kind))
    out = []
    for k, (x, y, seg, robots, vox) in enumerate(rows, start=1):
        out.append(Obstacle(
            id=k, kind=seg.kind, x_m=x, y_m=y, height_mm=seg.height_m * 1e3,
            width_mm=seg.width_m * 1e3, length_mm=seg.length_m * 1e3,
            heading_rad=_heading(seg.u, floor2map), crossing=seg.crossing, observed_by=robots,
            points=int(cnt[vox].sum()), voxels=len(vox),
            confidence=_confidence(len(vox), len(robots)),
            top_depth_mm=None if seg.top_depth_m is None else seg.top_depth_m * 1e3,
        ))
    log.debug("summarise: %d voxels -> %d obstacles", m, len(out))
    return out


def to_json_dict(obstacles: Sequence[Obstacle]) -> dict[str, Any]:
    """The obstacles.json document ``{"obstacles": [...]}``."""
    return {"obstacles": [o.to_dict() for o in obstacles]}
