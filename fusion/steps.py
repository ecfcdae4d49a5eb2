"""Raised obstacles — steps, platforms, walls, blocks — measured from what was seen of them.

A raised region is a set of ``RAISED`` cells (hits above the floor) joined with its neighbours
within ``merge_gap_m``, and with parts within ``fragment_gap_m`` that have nothing proven between
them (no floor, no free space, no pit: one object seen from two sides, its inside unseen). Each
region is measured, never guessed:

- **height**: the highest hit (98th percentile of its voxels) is a lower bound; a ray that passed
  over the top cells just above their highest hit closes it (the top was seen, or the sheet's
  next line went over it) — then the height is measured, the uncertainty half the gap; otherwise
  the height is ``≥`` the highest hit (or within ``[hit, lowest pass]``);
- **width** (the rectangle's short axis) and **length** (its long axis): per row across the axis,
  the span of the region's voxels is a lower bound, and the nearest point beyond each end that is
  proven not to be the object — floor hit there, a ray passed below its top, a pit — an upper
  bound (:mod:`triscan.fusion.extent`). A face seen from one side only has a thickness ``≥`` a
  voxel and an unknown depth: the unseen-top rule holds whatever the region is called;
- **top depth** along the climb: the long side when the top is proven at least ``step_min_side_m``
  wide (an organism climbs along a step), the short side when proven narrower (crossing over it),
  otherwise anything between the two.

Kinds are descriptive: ``step`` when proven wide, ``wall`` when proven long and thin, else
``obstacle``. The verdict comes from :func:`triscan.fusion.rules.step_verdict`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from triscan.fusion.columns import col_max, col_min, quantiles
from triscan.fusion.extent import Interval, axis_extent, tighten
from triscan.fusion.heightgrid import CellState, HeightGrid
from triscan.fusion.incremental import SummaryCache, digest
from triscan.fusion.regions import Rect, components, dense, edge_heading, groups, heading_off, join_parts, rect_of
from triscan.fusion.sparsecells import unique_cells
from triscan.fusion.summary_kernel import trimmed_span


@dataclass(frozen=True)
class RaisedSettings:
    """How raised regions are formed and measured. Lengths in metres.

    Attributes
    ----------
    min_voxels : int
        Fewest voxels of a region.
    merge_gap_m : float
        Parts closer than this are one region (a sparse scan's gaps).
    fragment_gap_m : float
        Parts closer than this with nothing proven between them are one object seen from two sides.
    flat_tol_m : float
        Height tolerance of a top.
    top_seen_min_m : float
        A height is measured only where the object was seen at least this far along each side that
        nothing bounds: over less, the flatness test (half the cells within ``flat_tol_m`` of the
        top) cannot tell a slope (a 0.25 slope rises 2 · ``flat_tol_m`` over 80 mm), and the rays
        over the part seen close only that part.
    flat_fraction : float
        A top is flat when at least this fraction of the region's cells reach within ``flat_tol_m``
        of it; a sloped one (a ramp) is climbed along whichever side it rises, so its top depth is
        at least its shorter side and at most its longer.
    bracket_m : float
        A ray passing at most this far above a top cell's highest hit brackets the top there.
    tight_m : float
        An extent whose bounds lie within this of each other is measured.
    reach_m : float
        How far beyond an end a bounding observation is looked for.
    step_min_side_m : float
        A top proven this wide is a step (an organism climbs along its longer side).
    wall_aspect : float
        A region proven this many times longer than wide, and at least ``step_min_side_m`` long, is a wall.
    voxel_m : float
        The map's voxel edge (uncertainty floor of a measured size).
    registration_m : float
        How much farther apart than they are two robots may place two faces of one object: the
        registration error between them after alignment, or without it (their views do not overlap)
        their odometry's (:func:`_registered`). Measured over 50 generated arenas: up to 8.6 mm (as
        :attr:`triscan.fusion.pits.PitSettings.rim_margin_m`).
    aligned_registration_m : float
        The same where every robot that saw the region was aligned to the others (its correction
        from matching its views, :mod:`triscan.fusion.fleet_align`): the ray-cast arenas keep every
        trusted bound with 5 mm and lose one with none; the shipped arena, aligned to a cloud 1.1 mm
        RMS from the truth, lost its step's climb to the 10 mm (158.8 mm seen, "at least 148.8",
        under the 150 mm an organism needs to climb along it; true 160).
    """

    min_voxels: int = 8
    merge_gap_m: float = 0.015
    fragment_gap_m: float = 0.06
    flat_tol_m: float = 0.010
    flat_fraction: float = 0.5
    top_seen_min_m: float = 0.080
    bracket_m: float = 0.015
    tight_m: float = 0.025
    reach_m: float = 0.5
    step_min_side_m: float = 0.150
    wall_aspect: float = 4.0
    voxel_m: float = 0.005
    registration_m: float = 0.010
    aligned_registration_m: float = 0.005


@dataclass
class RaisedRegion:
    """One raised obstacle, measured. Lengths in metres, in the floor frame."""

    voxels: NDArray[np.int64]
    cells: NDArray[np.int64]
    rect: Rect
    height: Interval
    width: Interval
    length: Interval
    top_depth: Interval
    kind: str

    @property
    def centre(self) -> NDArray[np.float64]:
        return self.rect.centre


def raised_regions(g: HeightGrid, s: RaisedSettings, cache: SummaryCache | None = None,
                   registration: Callable[[NDArray[np.int64]], float] | None = None) -> list[RaisedRegion]:
    """Every raised region of the grid, measured (a region whose inputs are in ``cache`` is not measured again);
    ``registration(vox)``: how much farther apart the robots that saw voxels ``vox`` may have placed them than
    they are, m (0 for one robot; :func:`measure_raised`)."""
    raised = g.h > g.settings.raised_min_m
    idx = np.flatnonzero(raised)
    if len(idx) < s.min_voxels:
        return []
    img = (g.state == CellState.RAISED).astype(np.uint8)
    n, lab = components(img)
    vlab = lab[g.ij[idx, 0], g.ij[idx, 1]].astype(np.int64)
    parts = groups(vlab, n)
    members = [g.ab[idx[m]] for m in parts]
    # parts of a sparse scan within merge_gap_m are one region; within fragment_gap_m too when
    # nothing is proven between them (floor, free space, a pit)
    proven = g.mask(CellState.FLOOR, CellState.CLEAR, CellState.PIT)
    near = join_parts(lab, n, members, s.merge_gap_m, np.zeros_like(proven), g)
    lab2 = np.where(lab > 0, near[lab] + 1, 0).astype(np.int32)
    n2 = int(lab2.max()) + 1
    parts2 = groups(lab2[g.ij[idx, 0], g.ij[idx, 1]].astype(np.int64), n2)
    members2 = [g.ab[idx[m]] for m in parts2]
    far = join_parts(lab2, n2, members2, s.fragment_gap_m, proven, g)
    final = np.where(lab2 > 0, far[lab2] + 1, 0).astype(np.int32)
    nf = int(final.max()) + 1
    out = []
    for m in groups(final[g.ij[idx, 0], g.ij[idx, 1]].astype(np.int64), nf):
        vox = idx[m]
        if len(vox) >= s.min_voxels:
            margin = 0.0 if registration is None else float(registration(vox))
            out.append(measure_raised(g, vox, s, margin) if cache is None else _measured(g, vox, s, cache, margin))
    return out


def _measured(g: HeightGrid, vox: NDArray[np.int64], s: RaisedSettings, cache: SummaryCache,
              registration_m: float = 0.0) -> RaisedRegion:
    """:func:`measure_raised`, or its result for the same inputs in ``cache`` (:mod:`triscan.fusion.incremental`)."""
    ab = g.ab[vox]
    (i0, j0), (i1, j1) = g.cells_of(np.stack([col_min(ab) - s.reach_m, col_max(ab) + s.reach_m]))
    i0, j0 = max(int(i0), 0), max(int(j0), 0)
    i1, j1 = min(int(i1), g.shape[0] - 1), min(int(j1), g.shape[1] - 1)
    win = (slice(i0, i1 + 1), slice(j0, j1 + 1))
    # cells by their place on the floor frame's lattice, not by index from the grid's corner: a map
    # that grows moves the corner by whole cells, and its regions keep their measurements
    at = np.round(g.origin / g.cell_m).astype(np.int64)
    key = digest(np.array([i0, j0, i1, j1]) + np.tile(at, 2), ab, g.h[vox], g.counts[vox], g.ij[vox] + at,
                 g.state[win], g.hit_max[win], g.pass_min[win], np.array([registration_m]))
    hit = cache.get(key)
    if hit is not None:
        return replace(hit, voxels=vox, cells=unique_cells(g.ij[vox]))
    region = measure_raised(g, vox, s, registration_m)
    cache.put(key, region)
    return region


def measure_raised(g: HeightGrid, vox: NDArray[np.int64], s: RaisedSettings,
                   registration_m: float = 0.0) -> RaisedRegion:
    """Measure one raised region from its voxels ``vox`` (indices into the grid's voxels); its sides' lower ends
    less ``registration_m`` (m: the registration error of the robots that saw it, :func:`_registered`)."""
    dv = dense(vox, g.counts)
    member_ab = g.ab[dv]  # the dense members' floor coordinates (K, 2), m
    rect = rect_of(member_ab, trim=0.005)
    h = g.h[vox]
    top = float(quantiles(h, [0.98])[0])
    cells = unique_cells(g.ij[vox])
    height = _height(g, cells, top, s)
    # points proven not to be this object at its height: floor hits, rays below its top, pits;
    # looked for only within reach of it (a whole-grid mask per region cost O(cells) each)
    ab_vox = g.ab[vox]
    lo = col_min(ab_vox) - s.reach_m
    hi = col_max(ab_vox) + s.reach_m
    bij = _cells_in_box(g, lo, hi)
    st = g.state[bij[:, 0], bij[:, 1]]
    not_it = (st == CellState.FLOOR) | (st == CellState.PIT) | (
        (st != CellState.RAISED) & (g.pass_min[bij[:, 0], bij[:, 1]] < top - s.flat_tol_m))
    if len(bij):  # not its own cells
        i0, j0 = bij[0]
        own = np.zeros((int(bij[-1, 0] - i0) + 1, int(bij[-1, 1] - j0) + 1), dtype=bool)
        mine = cells[(cells[:, 0] >= i0) & (cells[:, 0] < i0 + own.shape[0])
                     & (cells[:, 1] >= j0) & (cells[:, 1] < j0 + own.shape[1])]
        own[mine[:, 0] - i0, mine[:, 1] - j0] = True
        not_it &= ~own[bij[:, 0] - i0, bij[:, 1] - j0]
    bij = np.compress(not_it, bij, axis=0)  # (a boolean index of (K, 2) rows takes 4x as long)
    bounds = g.centres(bij)
    slack = g.cell_m / 2
    least, diameter = _spans(member_ab)
    width = _extent(rect, member_ab, bounds, 0, slack, s, least)
    length = _extent(rect, member_ab, bounds, 1, slack, s)
    # the long side from the diameter and the short side's upper end (_spans); both sides' intervals
    # hold the short side, so it is at most the lesser of their upper ends
    short_max = min(width.hi, length.hi)
    long_least = max(diameter / math.sqrt(2.0),
                     math.sqrt(max(diameter**2 - short_max**2, 0.0)) if math.isfinite(short_max) else 0.0)
    # along the rectangle's long axis the members' extent is a lower end of the long side only where that
    # axis is the object's: where the sides the voxels hug turn from it (an L), the diameter's bound
    if long_least < length.lo and heading_off(rect, edge_heading(member_ab)) > math.radians(_HEADING_TOL_DEG):
        length = tighten(long_least, length.hi, s.tight_m, s.voxel_m)
    if registration_m > 0:  # before the kind and the top depth are chosen from them
        width, length = _registered(width, registration_m, s), _registered(length, registration_m, s)
    if height.measured and any(not math.isfinite(iv.hi) and iv.lo < s.top_seen_min_m for iv in (width, length)):
        # the rays over the top seen close the part seen; a part seen shallower than the flatness
        # test can tell a slope over, where nothing bounds the object, may be a ramp's low end
        # (seen: a 70.6 mm ramp "measured" 14.9 mm high from its first 18 mm)
        height = Interval.bound(height.lo)
    short_lo, short_hi = min(width.lo, length.lo), min(width.hi, length.hi)
    long_hi = max(width.hi, length.hi)
    long_lo = max(width.lo, length.lo)
    cmax = g.hit_max[cells[:, 0], cells[:, 1]]
    flat = float(np.mean(cmax >= top - s.flat_tol_m)) >= s.flat_fraction
    if not flat:  # a sloped top (a ramp) may rise along either side: the shorter is all it surely has,
        # the longer all it may have (an upper end at the shorter side's made a ramp that rises along its
        # 334 mm side "impassable, top depth at most 210 mm", true climb 5: explored arena 7) — unless its
        # slope was seen rising along the shorter side — and it may rise higher where nobody saw it
        rise = _rise_axis(g, cells, rect, s)
        along_short = rise is not None and (width, length)[rise].hi <= (width, length)[1 - rise].hi
        top_depth = Interval.bound(short_lo, short_hi if along_short else long_hi)
        height = Interval.bound(height.lo)
    elif short_lo >= s.step_min_side_m:  # proven wide: climbed along its longer side
        top_depth = _longer(width, length)
    elif short_hi < s.step_min_side_m:  # proven narrow: crossed over its shorter side
        top_depth = _shorter(width, length)
    else:
        top_depth = Interval.bound(short_lo, long_hi)
    if short_lo >= s.step_min_side_m and flat:
        kind = "step"
    elif long_lo >= s.step_min_side_m and long_lo >= s.wall_aspect * short_hi:
        kind = "wall"
    else:
        kind = "obstacle"
    return RaisedRegion(vox, cells, rect, height, width, length, top_depth, kind)


#: a sloped top's rise is read from its cells' highest hits when a plane fits them this well (R²), over
#: at least this many cells, its gradient within this angle of one of the rectangle's axes (degrees)
_RISE_R2 = 0.9
_RISE_MIN_CELLS = 40
_RISE_AXIS_DEG = 10.0


def _rise_axis(g: HeightGrid, cells: NDArray[np.int64], rect: Rect, s: RaisedSettings) -> int | None:
    """The rectangle's axis (0: u, 1: v) a sloped top rises along, from a plane fitted to its cells'
    (K, 2) highest hits; None when the fit does not tell (too few cells, no plane, no clear axis).

    Used only to keep a ramp's top depth to its shorter side when the slope was seen to rise along
    that side: a wrong answer there asks for more robots, never fewer.
    """
    if len(cells) < _RISE_MIN_CELLS:
        return None
    z = g.hit_max[cells[:, 0], cells[:, 1]].astype(np.float64)
    loc = rect.local(g.centres(cells))
    a = np.column_stack([loc, np.ones(len(loc))])
    coef, *_ = np.linalg.lstsq(a, z, rcond=None)
    spread = float(np.sum((z - z.mean()) ** 2))
    if spread <= 0 or 1.0 - float(np.sum((z - a @ coef) ** 2)) / spread < _RISE_R2:
        return None
    slope = math.hypot(coef[0], coef[1])
    if slope * float(np.ptp(loc, axis=0).max()) < 2 * s.flat_tol_m:
        return None  # no rise across it to speak of
    ang = math.degrees(math.atan2(abs(coef[1]), abs(coef[0])))  # 0: along u
    if ang <= _RISE_AXIS_DEG:
        return 0
    if ang >= 90.0 - _RISE_AXIS_DEG:
        return 1
    return None


def _registered(iv: Interval, margin_m: float, s: RaisedSettings) -> Interval:
    """A side of a region several robots saw: its lower end less ``margin_m`` (their registration error).

    Each robot's hits lie where its own pose puts them: two faces of one object seen by two robots
    lie as far apart as the object is, give or take the registration error between the robots. The
    span between them is then no lower end of the object's side until that error is taken off (a
    43.2 mm block seen from both sides spanned 51.6 mm; ray-cast arena 30): a top depth too deep lets
    fewer robots climb, and a side too wide makes a step of a block. Upper ends are left: a side
    measured short asks for more robots, never fewer.
    """
    return tighten(max(0.0, iv.lo - margin_m), iv.hi, s.tight_m, s.voxel_m)


def _cells_in_box(g: HeightGrid, lo: NDArray[np.float64], hi: NDArray[np.float64]) -> NDArray[np.int64]:
    (i0, j0), (i1, j1) = g.cells_of(np.stack([lo, hi]))
    i0, j0 = max(int(i0), 0), max(int(j0), 0)
    i1, j1 = min(int(i1), g.shape[0] - 1), min(int(j1), g.shape[1] - 1)
    if i1 < i0 or j1 < j0:
        return np.zeros((0, 2), dtype=np.int64)
    ii, jj = np.meshgrid(np.arange(i0, i1 + 1), np.arange(j0, j1 + 1), indexing="ij")
    return np.stack([ii.ravel(), jj.ravel()], axis=1)


def _height(g: HeightGrid, cells: NDArray[np.int64], top: float, s: RaisedSettings) -> Interval:
    """The height of a region whose highest hits reach ``top`` (m), bracketed by rays over it."""
    cmax = g.hit_max[cells[:, 0], cells[:, 1]].astype(np.float64)
    pmin = g.pass_min[cells[:, 0], cells[:, 1]].astype(np.float64)
    at_top = np.isfinite(cmax) & (cmax >= top - s.flat_tol_m)
    gap = pmin[at_top] - cmax[at_top]
    over = np.isfinite(gap) & (gap >= -0.002)
    bracketed = over & (gap <= s.bracket_m)
    if bracketed.sum() >= max(2, 0.2 * at_top.sum()):
        half = float(np.median(np.maximum(gap[bracketed], 0.0))) / 2
        return Interval.measure(top + half, max(half, s.voxel_m / 2))
    # a ray over one cell bounds that cell only: the top may rise where no ray passed
    return Interval.bound(top)


def _shorter(a: Interval, b: Interval) -> Interval:
    """The shorter of two sides known as ``a`` and ``b``: ``[min(lo), min(hi)]``; one side's own interval
    only where it is the shorter at both ends. (The side with the lower upper end alone is no answer: a
    block whose width was bounded only below, 58 mm, and whose length was measured 140 mm had its top
    depth "measured" 140 mm; true 69.5, ray-cast arena 28.)"""
    for x, y in ((a, b), (b, a)):
        if x.lo <= y.lo and x.hi <= y.hi:
            return x
    return Interval.bound(min(a.lo, b.lo), min(a.hi, b.hi))


def _longer(a: Interval, b: Interval) -> Interval:
    """The longer of two sides known as ``a`` and ``b``: ``[max(lo), max(hi)]`` (as :func:`_shorter`)."""
    for x, y in ((a, b), (b, a)):
        if x.lo >= y.lo and x.hi >= y.hi:
            return x
    return Interval.bound(max(a.lo, b.lo), max(a.hi, b.hi))


def _extent(rect: Rect, member_ab: NDArray[np.float64], bound_ab: NDArray[np.float64], axis: int,
            slack: float, s: RaisedSettings, least_m: float = math.inf) -> Interval:
    """Extent of the members along the rectangle's ``axis`` (0: u, 1: v), bounded by ``bound_ab`` (B, 2);
    its lower end at most ``least_m`` (:func:`_spans`)."""
    loc = rect.local(member_ab)
    bl = rect.local(bound_ab) if len(bound_ab) else np.zeros((0, 2))
    other = 1 - axis
    seen, upper = axis_extent(loc[:, axis], loc[:, other], bl[:, axis], bl[:, other], 0.010, s.reach_m,
                              bounded_fraction=_BOUNDED_FRACTION)
    return tighten(min(seen, least_m), upper + 2 * slack, s.tight_m, s.voxel_m)


#: the fraction of a raised region's rows that must be bounded on both sides for its extent to have an
#: upper end: a row left open may hold the object's widest part (a cylinder seen at its front, of whose
#: two rows only the narrower was bounded, was "measured" 84.2 +- 6.4 mm across, true 99.6: ray-cast
#: arena 50; with half, 11 upper ends of 50 arenas lay below the truth, with three quarters 8, and no
#: decision where observable was lost)
_BOUNDED_FRACTION = 0.75


#: a rectangle whose axes lie farther than this (degrees) from the sides its voxels hug
#: (:func:`~triscan.fusion.regions.edge_heading`) may be turned from the object's
_HEADING_TOL_DEG = 10.0
#: directions over which a region's extents are taken (:func:`_spans`), degrees apart
_SPAN_STEP_DEG = 2.5
#: fraction of the points trimmed off each end of a span (as :func:`~triscan.fusion.extent.axis_extent`)
_SPAN_TRIM = 0.005
#: at most about this many of a region's voxels are looked at for its spans
_SPAN_MAX_POINTS = 1500


def _spans(member_ab: NDArray[np.float64]) -> tuple[float, float]:
    """The least and the greatest extent of the members (K, 2) over all directions, m.

    What was seen of a solid spans no more than the solid does in any direction. A rectangle's least
    extent is its short side, so the least extent of the seen points is a lower end of the short
    side, whatever the rectangle fitted to them; the greatest, D, is at most the diagonal, so the
    long side is at least ``sqrt(D² - short²)`` and ``D / sqrt(2)``. Along a fitted rectangle's own
    axes the extents are no such bounds where it is turned from the object: a ramp seen from two
    sides, its minimum-area rectangle turned a few degrees, had its 146.9 mm width "measured"
    158 ± 5 mm (ray-cast arena 46); a platform seen on two faces, an L whose minimum-area
    rectangle is as small along its hypotenuse as along its sides, turned 38°, had its 294.4 mm
    depth "at least 321.7 mm" (arena 13), where n_b·L = 300 mm decides the climb.
    """
    if len(member_ab) < 2:
        return math.inf, math.inf
    phi = np.radians(np.arange(0.0, 180.0, _SPAN_STEP_DEG))
    pts = member_ab[:: max(1, len(member_ab) // _SPAN_MAX_POINTS)]  # a region's voxels are dense: a subset spans it
    # np.quantile(..., [_SPAN_TRIM, 1 - _SPAN_TRIM], axis=0) of the projections, its numbers (compiled)
    lo, hi = trimmed_span(np.ascontiguousarray(pts @ np.stack([np.cos(phi), np.sin(phi)])), _SPAN_TRIM)
    ext = hi - lo
    return float(ext.min()), float(ext.max())
