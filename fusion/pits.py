"""Holes and trenches: where the floor was proven absent, and how wide that is.

A pit exists only where the floor was seen missing: cells in state ``PIT`` (a surface hit below
the floor — its far wall, its bottom — or rays that passed under the floor plane: a ray that goes
below the floor proves the floor absent where it went). Unobserved ground is never a hole. Parts
of one pit with only unobserved ground between them (``join_m``), or farther apart with only cells
light crossed low without finding floor (``bridge_m``), are one pit: a larger pit needs more robots,
never fewer, and its width is still measured between floors seen.

Sizes (:mod:`triscan.fusion.extent`), along the pit rectangle's axes, row by row across:

- lower bound: the span of the cells and below-floor voxels proven to be pit, extended by the
  cells where a laser line's floor had a gap (:func:`triscan.fusion.carving.floor_gaps`) that join
  the pit without a floor hit: weak evidence (a dark patch or a shadow gives it too), so it only
  raises the lower end — a wider pit needs more robots, never fewer — and never makes a size
  measured;
- upper bound: between the floor voxels seen nearest before and after that span (a pit cannot
  extend under floor that was hit), or a raised surface that bounds it;
- measured when the two agree within ``tight_m``: the rims were seen where the pit was proven to
  begin. The near rim is typically sharp (the floor line ends at it, and the first rays that go
  under the floor cross the plane just past it); the far rim needs its wall or the floor beyond.

The crossing width is the short side (a trench's width); a pit at least ``trench_aspect`` times
longer (by its lower bound) than wide (by its upper bound) is a trench, else a hole. The depth is
the deepest point seen: measured when the bottom was seen over several cells, else ``≥`` it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from triscan.fusion.columns import col_max, col_min, quantiles
from triscan.fusion.extent import Interval, axis_extent, tighten
from triscan.fusion.heightgrid import CellState, HeightGrid
from triscan.fusion.regions import Rect, components, groups, join_parts, rect_of
from triscan.fusion.sparsecells import pack_cells, unique_cells

#: noise of a floor voxel's centroid across a rim, m
_NOISE_M = 0.001


@dataclass(frozen=True)
class PitSettings:
    """How pits are formed and measured. Lengths in metres.

    Attributes
    ----------
    min_cells : int
        Fewest proven cells of a pit.
    join_m : float
        Pit parts closer than this with no floor seen between them are one pit.
    bridge_m : float
        Pit parts closer than this with nothing but clear or pit cells between them (light crossed
        low there and found no floor) are one pit: a trench seen from one side is proven in
        pieces along its length, with the cells between crossed by the rays to its far wall.
    gap_samples : int
        Fewest floor-gap samples that make a cell without floor hits extend a pit's lower bound.
    tight_m : float
        A width whose bounds lie within this of each other is measured.
    reach_m : float
        How far beyond a span a rim is looked for.
    trench_aspect : float
        A pit this many times longer than wide is a trench.
    bottom_tol_m : float
        Below-floor voxels within this of the deepest make up its bottom.
    voxel_m : float
        The map's voxel edge.
    floor_band_m : float
        Voxels within this of the floor plane can be floor that bounds a pit.
    rim_margin_m : float
        How far the floor hits nearest a rim may lie inside it, so the pit reaches at most this far
        past them: half the laser line where it crosses the rim (its centre is pulled over the
        edge), the voxel's centroid, and the robots' registration error after alignment (the
        near rim and the far one are often seen by two robots). Measured over 50 generated
        arenas: up to 6.8 mm; a voxel alone (5 mm) left two holes' widths bounded 0.8 and 1.8 mm
        short of the truth.
    agree_m : float
        Rows' chords within this of each other agree (rows parallel to the pit's sides): the
        median of the lowest such cluster bounds the width; where none holds enough rows, the
        longest chord of the lowest cluster within ``tight_m`` does (rows at a slant cross the
        pit short near its corners: :func:`~triscan.fusion.extent.axis_extent`). Three voxels
        (two left 0.684 of 20 explored arenas' verdicts unknown, against 0.654: real pits' rows
        spread more than that; docs/crossing.md).
    bottom_min_m : float
        A bottom this shallow is never measured, only a bound: where the laser line (≈ 4 mm wide)
        crosses a rim, its centre falls up to its half-width below the floor, and a camera that
        sees only the top of a pit's far wall sees it over an area as the sweep moves the line —
        hits this close to the floor cannot tell a bottom from a rim (seen: a 64.5 mm deep trench
        "measured" 7.6 ± 5 mm deep from such hits).
    """

    min_cells: int = 1
    join_m: float = 0.04
    tight_m: float = 0.025
    reach_m: float = 0.5
    trench_aspect: float = 3.0
    bottom_tol_m: float = 0.005
    voxel_m: float = 0.005
    floor_band_m: float = 0.0015
    bottom_min_m: float = 0.008
    rim_margin_m: float = 0.010
    agree_m: float = 0.015
    bridge_m: float = 0.15
    gap_samples: int = 2


@dataclass
class Pit:
    """One hole or trench, measured. Lengths in metres, in the floor frame."""

    kind: str
    cells: NDArray[np.int64]
    voxels: NDArray[np.int64]
    rect: Rect
    width: Interval  # along rect.u, the crossing
    length: Interval
    depth: Interval
    u: NDArray[np.float64]
    centre: NDArray[np.float64]


def pits(g: HeightGrid, s: PitSettings) -> list[Pit]:
    """Every pit of the grid, measured."""
    img = (g.state == CellState.PIT).astype(np.uint8)
    if int(img.sum()) < s.min_cells:
        return []
    n, lab = components(img)
    cells_all = np.argwhere(lab > 0)
    parts = groups(lab[cells_all[:, 0], cells_all[:, 1]].astype(np.int64), n)
    members = [g.centres(cells_all[m]) for m in parts]
    joined = join_parts(lab, n, members, s.join_m, g.state == CellState.FLOOR, g,
                        bridge=g.mask(CellState.CLEAR, CellState.PIT), bridge_m=s.bridge_m)
    final = np.where(lab > 0, joined[lab] + 1, 0).astype(np.int32)
    below = np.flatnonzero(g.h < -g.settings.pit_min_m)
    # floor hits bound a pit. The top of a wall reaches the floor's band too, but it is the wall: it
    # lies inside the pit's span whichever side it is measured from. A voxel on the floor plane itself
    # (a wall's top voxel sits lower: its points run down the wall) is floor when nothing was hit
    # below the floor in its voxel column, or when it lies on the plane within the noise (a wall's points
    # pull its top voxel lower)
    floorish = np.flatnonzero(np.abs(g.h) <= s.floor_band_m)
    floorish = floorish[g.n_raised[g.ij[floorish, 0], g.ij[floorish, 1]] == 0]
    column = pack_cells(np.floor(g.ab / s.voxel_m).astype(np.int64))
    floorish = floorish[(g.h[floorish] >= -_NOISE_M / 2) | ~np.isin(column[floorish], column[below])]
    # where a cell holds hits below the floor (a pit's wall or bottom), where they lie: floor in that cell
    # bounds a pit only from beyond them (_beyond_walls)
    bkey = pack_cells(g.ij[below])
    wall_keys, inv = np.unique(bkey, return_inverse=True)
    wall_at = np.stack([np.bincount(inv, weights=g.ab[below, k]) for k in (0, 1)], axis=1) / np.bincount(inv)[:, None]
    floorish = _beyond_walls(g, floorish, (wall_keys, wall_at))
    raised = np.flatnonzero(g.h > g.settings.raised_min_m)
    # cells of floor gaps without a floor hit, joined to a pit through each other: its weak extension
    weak = (g.n_gap >= s.gap_samples) & (g.n_floor == 0) & g.mask(CellState.CLEAR, CellState.UNKNOWN)
    _, wlab = components(((final > 0) | weak).astype(np.uint8))
    wij = np.argwhere(weak)
    wl = wlab[wij[:, 0], wij[:, 1]]
    out = []
    for k in range(1, int(final.max()) + 1):
        cells = np.argwhere(final == k)
        if len(cells) < s.min_cells:
            continue
        vox = below[final[g.ij[below, 0], g.ij[below, 1]] == k]
        joined = wij[np.isin(wl, wlab[cells[:, 0], cells[:, 1]])]  # the weak cells of its components
        out.append(_measure(g, cells, vox, floorish, raised, s, joined))
    return out


#: how far on a pit's side of its wall hits a floor voxel must lie to be out of place, m: the
#: scatter of a wall's hits and of the floor's voxels across the rim (the image pipeline's noise put
#: rim floor 1-2 mm on the pit's side of two walls whose pits it then left undecided)
_INNER_TOL_M = 0.003


def _beyond_walls(g: HeightGrid, floor: NDArray[np.int64],
                  walls: tuple[NDArray[np.int64], NDArray[np.float64]]) -> NDArray[np.int64]:
    """The floor voxels ``floor`` that may bound a pit: all but those in a cell of below-floor hits
    (``walls``: cell keys (W,), their hits' mean (W, 2)) that lie on the pit's side of them — the side
    of the cell's neighbours that are not floor (light crossed low, a pit, unknown), against the
    side of its floor neighbours — by more than :data:`_INNER_TOL_M`. Registered a few millimetres
    off (one robot's stops after it drove, or two robots), a far rim's floor lands on the pit's side of
    its wall, in the wall's cells, and every row's chord then runs from that rim to itself (seen: a
    52.7 mm hole "at most 21 mm")."""
    keys, at = walls
    if not len(keys) or not len(floor):
        return floor
    k = pack_cells(g.ij[floor])
    pos = np.clip(np.searchsorted(keys, k), 0, len(keys) - 1)
    in_wall = keys[pos] == k
    if not in_wall.any():
        return floor
    ij = g.ij[floor[in_wall]]
    out = np.zeros((len(ij), 2))  # from the cell's neighbours that are not floor towards those that are
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di == dj == 0:
                continue
            st = g.lookup(g.state, ij + np.array([di, dj]), CellState.UNKNOWN)
            sign = np.where(st == CellState.FLOOR, 1.0, np.where(st == CellState.RAISED, 0.0, -1.0))
            out += sign[:, None] * np.array([di, dj], dtype=np.float64)
    unit = out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-9)
    inner = np.einsum("ij,ij->i", g.ab[floor[in_wall]] - at[pos[in_wall]], unit) < -_INNER_TOL_M
    keep = np.ones(len(floor), dtype=bool)
    keep[np.flatnonzero(in_wall)[inner]] = False
    return floor[keep]


def _measure(g: HeightGrid, cells: NDArray[np.int64], vox: NDArray[np.int64], floorish: NDArray[np.int64],
             raised: NDArray[np.int64], s: PitSettings, weak: NDArray[np.int64] | None = None) -> Pit:
    """One pit's rectangle, sizes and kind; ``weak`` (W, 2): the cells of floor gaps joined to it."""
    # a cell that holds floor hits and rays under the floor is a rim: its floor bounds the pit, it is no member
    pure = cells[g.n_floor[cells[:, 0], cells[:, 1]] == 0]
    members = np.vstack([g.centres(cells), g.ab[vox]])
    rect = rect_of(members)
    lo = col_min(members) - s.reach_m
    hi = col_max(members) + s.reach_m
    near = np.concatenate([floorish, raised])
    near = near[np.all((g.ab[near] >= lo) & (g.ab[near] <= hi), axis=1)]
    bounds = g.ab[near]
    # the width is the pit's least extent: at least the least extent of what was proven pit over all
    # directions, at most the least upper bound any direction gives. The crossing runs along the
    # direction of that least upper bound (the rectangle's short axis while none is bounded)
    turns = [_turned(rect, float(t)) for t in np.radians(np.arange(-_TURN_DEG, _TURN_DEG + 1e-9, _TURN_STEP_DEG))]
    proven = np.vstack([g.centres(pure), g.ab[vox]])
    extended = proven if weak is None or not len(weak) else np.vstack([proven, g.centres(weak)])
    tried: list[tuple[Rect, int, list[Interval]]] = []
    strong_lo: list[float] = []
    for r in turns:
        found = [_extent(r, proven, bounds, axis, g.cell_m, s, extended) for axis in (0, 1)]
        sizes = [f[0] for f in found]
        tried += [(r, axis, sizes) for axis in (0, 1)]
        strong_lo += [f[1] for f in found]
    least_lo = min(strong_lo)
    least_weak = min(sz[axis].lo for _, axis, sz in tried)
    r0, cross, sizes = min(tried, key=lambda t: (_narrow(t[2][t[1]]), t[2][t[1]].lo))
    rect = r0
    best_w = sizes[cross]
    if best_w.measured and best_w.lo <= least_lo + 1e-9:
        width = best_w
    else:
        width = tighten(least_lo, best_w.hi, s.tight_m, s.voxel_m)
        if not width.measured and least_weak > width.lo:  # the floor gaps extend the lower end only
            width = Interval.bound(least_weak, best_w.hi)
    length = sizes[1 - cross]
    u = rect.u if cross == 0 else rect.v
    kind = "trench" if length.lo >= s.trench_aspect * width.hi else "hole"
    depth = _depth(g, vox, u, s)
    loc = rect.local(members)
    mid = (col_min(loc) + col_max(loc)) / 2
    centre = rect.centre + mid[0] * rect.u + mid[1] * rect.v
    return Pit(kind, cells, vox, rect, width, length, depth, u, centre)


#: directions tried across a pit: its rectangle's axes turned by up to this much, in steps of this
_TURN_DEG = 30.0
_TURN_STEP_DEG = 5.0


def _turned(rect: Rect, angle: float) -> Rect:
    c, si = math.cos(angle), math.sin(angle)
    u = np.array([c * rect.u[0] - si * rect.u[1], si * rect.u[0] + c * rect.u[1]])
    return Rect(rect.centre, u, np.array([-u[1], u[0]]), rect.half)


def _narrow(x: Interval) -> float:
    return x.value + x.sigma if x.measured else x.hi if np.isfinite(x.hi) else 1e9 + x.lo


#: fraction of a pit's proven points trimmed off each end of its span (a stray cell is no extent)
_SPAN_TRIM = 0.01


def _proven_span(u: NDArray[np.float64], cell_m: float) -> float:
    """What is proven of the pit's extent along an axis, from its proven points' coordinates ``u``
    (K,) on it: a proven cell may hold the pit in any part of it, so the span of their centres less
    a cell (half a cell at each end), m."""
    if len(u) == 0:
        return 0.0
    lo, hi = (float(x) for x in quantiles(u, [_SPAN_TRIM, 1.0 - _SPAN_TRIM]))
    return max(0.0, hi - lo - cell_m)


def _extent(rect: Rect, members: NDArray[np.float64], bound_ab: NDArray[np.float64],
            axis: int, cell_m: float, s: PitSettings, extended: NDArray[np.float64] | None = None
            ) -> tuple[Interval, float]:
    """Width of the pit along the rectangle's ``axis``: proven span, bounded by the floor seen beyond,
    and the proven span alone (m).

    ``extended`` (E, 2): the members and the floor-gap cells joined to the pit; their span raises
    the lower end of a width that is not measured (never makes one measured).

    A row's chord shorter than what is proven of the pit along ``axis`` is left out: it did not
    cross the whole pit (it ran along an end, or a stray floor voxel lies inside the pit). Along a
    direction turned from the pit's own, a whole crossing of its central rows can be shorter than
    its span and is lost too — that direction is then unbounded, which only loses a bound.
    """
    loc = rect.local(members)
    bl = rect.local(bound_ab) if len(bound_ab) else np.zeros((0, 2))
    other = 1 - axis
    seen = _proven_span(loc[:, axis], cell_m)
    _, chord = axis_extent(loc[:, axis], loc[:, other], bl[:, axis], bl[:, other], cell_m, s.reach_m,
                           trim=_SPAN_TRIM, overlap_m=cell_m / 2, cluster_m=s.tight_m, min_chord_m=seen,
                           agree_m=s.agree_m)
    # the floor bounds the pit: it is no wider than the chord between the floor voxels nearest
    # beyond it, plus rim_margin_m: a rim's floor voxel may sit a little inside the rim (where the
    # laser line crosses a rim its centre is pulled over the edge)
    upper = chord + s.rim_margin_m
    iv = tighten(seen, upper, s.tight_m, s.voxel_m)
    if iv.measured:  # the value a little past the chord, the interval up to its margin
        value = max(seen, chord + s.voxel_m / 4)
        return Interval.measure(value, max(0.75 * s.voxel_m, upper - value)), seen
    if extended is not None and len(extended) > len(members):
        weak = _proven_span(rect.local(extended)[:, axis], cell_m)
        if weak > iv.lo:
            return Interval.bound(weak, upper), seen
    return iv, seen


def _depth(g: HeightGrid, vox: NDArray[np.int64], u: NDArray[np.float64], s: PitSettings) -> Interval:
    """The deepest point seen; measured only where the bottom was seen as a floor (its deepest hits
    spread over two cells or more along both of the pit's axes: a wall's lowest hits are a line)
    at least ``bottom_min_m`` deep (shallower hits may be a rim's)."""
    if len(vox) == 0:  # proven by rays alone: deeper than the lowest ray went
        return Interval.bound(g.settings.pit_min_m)
    deepest = float(-quantiles(g.h[vox], [0.02])[0])
    # a bottom cell holds only hits near the deepest level (a wall's cell holds its whole height)
    cij = g.ij[vox]
    flat = g.hit_max[cij[:, 0], cij[:, 1]] <= -deepest + s.bottom_tol_m
    at_bottom = flat & (g.h[vox] <= -deepest + s.bottom_tol_m)
    bottom = g.ab[vox[at_bottom]]
    # a bottom seen covers a good part of the pit: a wall's lowest hits make a line along it
    spread = len(unique_cells(cij[at_bottom])) >= 0.25 * len(unique_cells(cij))
    if deepest >= s.bottom_min_m and len(bottom) >= 4 and spread:
        v = np.array([-u[1], u[0]])
        if min(float(np.ptp(bottom @ u)), float(np.ptp(bottom @ v))) >= 2 * g.cell_m:
            return Interval.measure(deepest, s.voxel_m)
    return Interval.bound(deepest)
