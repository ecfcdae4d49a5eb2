"""Gateways: the free width between two raised obstacles, and whether the passage was seen open.

For every pair of raised regions within ``gateway_max_m`` the passage runs across the line joining
their closest points (direction ``d``). It is cut into rows along the passage (across ``d``),
over the part where both sides face each other. In each row:

- the **hit width** is the distance from one side's nearest hit to the other's: the free width
  there is at most that (a seen surface bounds it);
- the row is **proven open** when the cells between the two faces are clear — floor seen, or a
  ray passed lower than a robot and than both sides: nothing a robot would hit stands there — with
  at most one unseen cell: the free width is then the hit width (the issue's rule: rays through
  the gap at robot height, or floor seen in it).

The width is measured when at least ``min_proven`` of the facing rows are proven open and no
row past them can be narrower — the rows see parallel faces or a minimum between rising rows
(:func:`_narrowest_seen`), or the sides were seen to end where the rows end (:func:`_ends_seen`):
a side lit over part of its length may narrow the passage past them. The measured width is the
narrowest hit width over the facing rows (a robot passes where the passage is narrowest; a row
whose face was not lit finds its nearest hit deeper in the object, too wide), from that less
``face_margin_m`` to it plus a voxel. Otherwise it is ``≤`` the narrowest hit width and ``≥`` the
widest strip along the passage clear in every facing row (:func:`_corridor`): a robot going
through needs such a strip, not each row clear from face to face. Sides that do not face each
other in rows bound it by the segment between their closest hits (:func:`_closest_only`).
``open_confirmed`` is true when rays or floor were seen in the middle of the passage.
The verdict (:func:`triscan.fusion.rules.gateway_verdict`): ``pass`` only when the width's safe
end (a measured width less its uncertainty, a bound's lower end) lets one robot through and the
passage was confirmed open;
``impassable`` when even the widest it could be does not; else ``unknown``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

from triscan.fusion.columns import col_max, col_min
from triscan.fusion.extent import Interval
from triscan.fusion.heightgrid import CellState, HeightGrid
from triscan.fusion.regions import closest, dense, line_cells
from triscan.fusion.steps import RaisedRegion


@dataclass(frozen=True)
class GatewaySettings:
    """Lengths in metres.

    Attributes
    ----------
    gateway_min_m, gateway_max_m : float
        Free gaps outside this range are not gateways (a crack; open ground).
    facing_fraction : float
        The sides must face each other over at least this fraction of the smaller one's extent.
    min_proven : float
        Fraction of the facing rows that must be proven open for the width to be measured.
    open_fraction : float
        Fraction of the passage's middle cells seen clear for ``open_confirmed``.
    voxel_m : float
        The map's voxel edge.
    open_height_m : float
        A ray that passed lower than this (a robot's height) and lower than both sides (less
        ``side_tol_m``) shows the passage open there.
    face_margin_m : float
        How much narrower than the narrowest hit width the passage may be: the hits' voxel, and
        the registration error between the robots that saw the two faces (as
        :attr:`triscan.fusion.pits.PitSettings.rim_margin_m`).
    end_spread_m : float
        A width is measured only where the facing rows hold the narrowest (:func:`_narrowest_seen`)
        or the sides whose hits end the facing part were seen to end there: their hits at that end
        spread this far across the gap (:func:`_ends_seen`).
    flat_m : float
        Facing rows whose widths lie within this of each other see parallel faces.
    drift_m : float
        How much farther apart than they are the robots' odometry drift may have placed two hits
        (:data:`triscan.fusion.obstacles.DRIFT_SIGMAS` times the largest drift; 0 while no robot
        drove): a width's lower end is that much less, and a width it widens is a bound, not measured.
        The width from the two faces alone (the narrowest facing row) is widened only by the drift
        of the robots that saw those faces (``face_drift`` of :func:`gateways`); the width of a
        corridor proven clear rests on other robots' rays too, and keeps ``drift_m``.
    """

    gateway_min_m: float = 0.050
    gateway_max_m: float = 0.400
    facing_fraction: float = 0.5
    min_proven: float = 0.5
    open_fraction: float = 0.5
    voxel_m: float = 0.005
    open_height_m: float = 0.100
    side_tol_m: float = 0.005
    face_margin_m: float = 0.010
    end_spread_m: float = 0.020
    flat_m: float = 0.005
    drift_m: float = 0.0


@dataclass
class Gateway:
    """One gateway between raised regions ``a`` and ``b`` (indices into the raised list)."""

    a: int
    b: int
    centre: NDArray[np.float64]  # (2,) floor coordinates of the middle of the gap
    d: NDArray[np.float64]  # (2,) unit direction across the gap (a to b)
    width: Interval
    length_m: float  # the facing part, along the passage
    open_confirmed: bool
    proven_rows: int
    rows: int


def gateways(g: HeightGrid, raised: list[RaisedRegion], s: GatewaySettings,
             face_drift: Callable[[int, int], float] | None = None) -> list[Gateway]:
    """Gateways between every pair of raised regions close enough.

    Parameters
    ----------
    face_drift : callable, optional
        ``face_drift(i, j)``: how much farther apart than they are the odometry drift of the robots
        that saw regions ``i`` and ``j`` may have placed their hits, m (at most ``s.drift_m``);
        None: ``s.drift_m`` for every pair.
    """
    if len(raised) < 2:
        return []
    lab = np.zeros(g.shape, dtype=np.int32)
    for k, r in enumerate(raised, start=1):
        lab[r.cells[:, 0], r.cells[:, 1]] = k
    ground = g.mask(CellState.FLOOR, CellState.CLEAR)
    unknown = g.state == CellState.UNKNOWN
    pts = [g.ab[dense(r.voxels, g.counts)] for r in raised]
    boxes = [(col_min(p), col_max(p)) for p in pts]
    out = []
    for i in range(len(raised)):
        for j in range(i + 1, len(raised)):
            sep = np.maximum(0.0, np.maximum(boxes[i][0] - boxes[j][1], boxes[j][0] - boxes[i][1]))
            if float(np.hypot(*sep)) > s.gateway_max_m:
                continue
            # the direction across the gap from the closest pair (the rows measure the width)
            si, sj = pts[i], pts[j]
            dist, ia, ib = closest(si, sj)
            if not s.gateway_min_m <= dist <= s.gateway_max_m + 0.02 or dist < 1e-6:
                continue
            # open where the floor was seen, or a ray passed lower than both sides (and than a robot):
            # nothing as tall as the sides stands there. A ray just under the lower side's highest hit
            # leaves room for an unseen part of it (a ramp's slope under rays 8-20 mm up, beside a ramp
            # seen only at its 26 mm top: faces 245 mm apart, its foot 137 mm from the block, generated
            # arena 17): the ray must pass below half the lower side's height
            low = min(raised[i].height.lo, raised[j].height.lo, s.open_height_m)
            d = (sj[ib] - si[ia]) / dist
            faces = s.drift_m if face_drift is None else min(face_drift(i, j), s.drift_m)
            gw = _measure(g, lab, ground, unknown, min(low - s.side_tol_m, low / 2), pts[i], pts[j], i, j, d, s,
                          faces)
            if isinstance(gw, str):
                gw = _closest_only(g, lab, si[ia], sj[ib], dist, i, j, d, s)
            if gw is not None:
                out.append(gw)
    return out


def _clear(g: HeightGrid, ground: NDArray[np.bool_], unknown: NDArray[np.bool_], below_m: float,
           cij: NDArray[np.int64]) -> NDArray[np.bool_]:
    """Whether each cell (K, 2) shows nothing a robot would hit: ``ground`` (floor or clear), or
    ``unknown`` where a ray passed lower than ``below_m``."""
    low_ray = g.lookup(g.pass_min, cij, np.inf) < below_m
    return g.lookup(ground, cij, False) | (g.lookup(unknown, cij, False) & low_ray)


def _corridor(g: HeightGrid, lab: NDArray[np.int32], ground: NDArray[np.bool_], unknown: NDArray[np.bool_],
              below_m: float, face_a: NDArray[np.float64], face_b: NDArray[np.float64], tc: NDArray[np.float64],
              facing: NDArray[np.bool_], d: NDArray[np.float64], t: NDArray[np.float64]) -> float:
    """The widest strip along the passage proven clear in every row where the sides face each other, m.

    A robot drives through along the rows' direction ``t``: it needs a strip across ``d`` clear in
    each row it crosses, not each row clear from face to face. The strip lies between the innermost
    faces; every one of its samples (half a cell apart) is floor, clear, or unknown under a low ray
    in every row, and no row between the first and the last facing one may be missing (its sides
    unseen there). A cell less than the samples' span, for a clear cell may be clear in part only.
    0 where there is no such strip.
    """
    rows = np.flatnonzero(facing)
    if len(rows) < 2 or len(rows) != int(rows.max() - rows.min()) + 1:
        return 0.0
    u0, u1 = float(face_a[rows].max()), float(face_b[rows].min())
    step = g.cell_m / 2
    if u1 - u0 < 2 * g.cell_m:
        return 0.0
    u = np.linspace(u0, u1, int((u1 - u0) / step) + 1)[1:-1]  # the faces' own samples are the sides
    ab = u[None, :, None] * d + tc[rows, None, None] * t
    cij = g.cells_of(ab.reshape(-1, 2))
    clear = (g.lookup(lab, cij, 0) == 0) & g.inside(cij) & _clear(g, ground, unknown, below_m, cij)
    along = clear.reshape(len(rows), len(u)).all(axis=0)
    if not along.any():
        return 0.0
    # the longest run of samples clear in every row
    edges = np.diff(np.concatenate([[0], along.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    run = int((ends - starts).max())
    return max(0.0, (run - 1) * float(u[1] - u[0] if len(u) > 1 else step) - g.cell_m)


#: :func:`_measure`'s answer for a pair whose sides do not face each other in rows
UNFACED: Final = "unfaced"


def _closest_only(g: HeightGrid, lab: NDArray[np.int32], a: NDArray[np.float64], b: NDArray[np.float64],
                  dist: float, i: int, j: int, d: NDArray[np.float64], s: GatewaySettings) -> Gateway | None:
    """The gateway of a pair whose sides do not face each other in rows (offset diagonally, or lit
    too little): any way between the two crosses the segment between their closest hits, so its
    width is at most that segment and a voxel — unless another raised region stands on the segment
    (then it is two gaps, each with that region)."""
    cells = line_cells(g, a, b)
    on = lab[cells[:, 0], cells[:, 1]]
    if ((on != 0) & (on != i + 1) & (on != j + 1)).any():
        return None
    return Gateway(i, j, (a + b) / 2, d, Interval.bound(0.0, dist + s.voxel_m), 0.0, False, 0, 0)


def _narrowest_seen(widths: NDArray[np.float64], flat_m: float) -> bool:
    """Whether the facing rows' widths (R,) m, in order along the passage, hold the passage's narrowest.

    Between two convex objects the free width along the passage is a convex function: where the
    rows see it flat (within ``flat_m``: parallel faces) or at a minimum with at least two rows
    rising on each side, no row past them is narrower (a convex function's local minimum is its
    least, and one flat over an interval rises outside it). A minimum at an end of the rows, or with
    one row beside it, may go on falling where the sides were not seen.
    """
    if len(widths) < 2:
        return False
    if float(np.ptp(widths)) <= flat_m:
        return True
    k = int(np.argmin(widths))
    left, right = widths[: k + 1][::-1], widths[k:]
    return len(left) >= 3 and len(right) >= 3 and bool((np.diff(left) > 0).all() and (np.diff(right) > 0).all())


def _ends_seen(ta: NDArray[np.float64], da: NDArray[np.float64], tb: NDArray[np.float64], db: NDArray[np.float64],
               t0: float, t1: float, cell_m: float, spread_m: float) -> bool:
    """Whether the facing part ``[t0, t1]`` ends where a side was seen to end.

    The facing part ends where one side's hits end along the passage. If they end because the side
    was lit over part of its length only, the side goes on unseen and can narrow the passage past
    the rows: two rotated boxes are closest at a corner, and a corner nobody lit made a 159 mm
    gateway "measured" 182 ± 10 mm (ray-cast arena 19). A side seen to end shows it by its hits
    within a cell of that end spreading across the gap's direction by ``spread_m`` or more (its
    end face, or its top to that edge), where a face lit up to an arbitrary point shows a line.
    """
    for end, pick in ((t0, np.min), (t1, np.max)):
        for t_side, d_side in ((ta, da), (tb, db)):
            t_end = float(pick(t_side))
            if abs(t_end - end) > cell_m:
                continue  # this side goes on past the end: the other one ends there
            at_end = np.abs(t_side - t_end) <= cell_m
            if float(np.ptp(d_side[at_end])) < spread_m:
                return False
    return True


def _measure(g: HeightGrid, lab: NDArray[np.int32], ground: NDArray[np.bool_], unknown: NDArray[np.bool_],
             below_m: float, pa: NDArray[np.float64], pb: NDArray[np.float64], i: int, j: int,
             d: NDArray[np.float64], s: GatewaySettings, face_drift_m: float) -> Gateway | str | None:
    """One pair's gateway; :data:`UNFACED` when its sides do not face each other in rows, None when it
    is none (something else stands between, a crack, open ground). Clear is ``ground``, or
    ``unknown`` where a ray passed below ``below_m`` (looked up only where the rows sample, not over
    the whole grid for each pair). ``face_drift_m``: the drift margin of the robots that saw the two
    faces, m (the measured width's; a corridor's is ``s.drift_m``)."""
    t = np.array([-d[1], d[0]])
    ta, da = pa @ t, pa @ d
    tb, db = pb @ t, pb @ d
    t0, t1 = max(ta.min(), tb.min()), min(ta.max(), tb.max())
    smaller = min(float(np.ptp(ta)), float(np.ptp(tb)))
    if t1 - t0 < max(g.cell_m, s.facing_fraction * smaller):
        return UNFACED
    nb = max(2, int((t1 - t0) / g.cell_m))
    edges = np.linspace(t0, t1, nb + 1)
    ra = np.clip(np.searchsorted(edges, ta, side="right") - 1, 0, nb - 1)
    rb = np.clip(np.searchsorted(edges, tb, side="right") - 1, 0, nb - 1)
    ina, inb = (ta >= t0) & (ta <= t1), (tb >= t0) & (tb <= t1)
    face_a = np.full(nb, -np.inf)
    face_b = np.full(nb, np.inf)
    np.maximum.at(face_a, ra[ina], da[ina])
    np.minimum.at(face_b, rb[inb], db[inb])
    ok = np.isfinite(face_a) & np.isfinite(face_b) & (face_b > face_a)
    if ok.sum() < 2:
        return UNFACED
    width_row = np.where(ok, face_b - face_a, 0.0)
    proven = np.zeros(nb, dtype=bool)
    blocked = np.zeros(nb, dtype=bool)
    tc = (edges[:-1] + edges[1:]) / 2
    rows = np.flatnonzero(ok)
    # every row's samples at once: n_s along each row from face to face (half-cell spacing or finer)
    n_s = max(3, int(float(width_row[rows].max()) / (g.cell_m / 2)))
    f = np.linspace(0.0, 1.0, n_s + 2)[1:-1]
    along = face_a[rows, None] + f[None, :] * width_row[rows, None]  # (R, n_s)
    ab = along[..., None] * d + tc[rows, None, None] * t
    cij = g.cells_of(ab.reshape(-1, 2))
    inside = g.inside(cij).reshape(len(rows), n_s)
    other = g.lookup(lab, cij, 0).reshape(len(rows), n_s)
    is_clear = _clear(g, ground, unknown, below_m, cij).reshape(len(rows), n_s)
    blocked[rows] = ((other != 0) & (other != i + 1) & (other != j + 1)).any(axis=1)
    bad = ~(is_clear | (other != 0))
    idx = np.arange(n_s)
    last_good = np.maximum.accumulate(np.where(~bad, idx, -1), axis=1)
    longest = (idx - last_good).max(axis=1)  # the longest run of unseen samples in each row
    proven[rows] = inside.all(axis=1) & (longest <= 2) & ~blocked[rows]  # two half-cell samples: one cell
    middle = (np.abs(f - 0.5) <= 0.25)[None, :] & inside & ~blocked[rows, None]
    has_mid = middle.any(axis=1)
    mid_clear = list(np.where(middle, is_clear, False).sum(axis=1)[has_mid] / middle.sum(axis=1)[has_mid])
    facing = ok & ~blocked
    if blocked.sum() > 0.25 * ok.sum() or facing.sum() < 2:
        return None  # something else stands in the gap: it is two gaps, or none
    narrowest = float(width_row[facing].min())
    if narrowest > s.gateway_max_m or float(np.median(width_row[facing])) < s.gateway_min_m:
        return None
    # a passage nobody looked into is still a gateway (every pair within gateway_max_m): its width is
    # at most the narrowest hit width
    pr = proven & facing
    if pr.sum() >= max(2, s.min_proven * facing.sum()) and (
            _narrowest_seen(width_row[facing], s.flat_m)
            or _ends_seen(ta, da, tb, db, t0, t1, g.cell_m, s.end_spread_m)):
        # a robot passes where the passage is narrowest; a row whose face was not lit finds its nearest
        # hit deeper in the object, so its hit width is too wide (a median over the rows measured a
        # 137 mm gateway 144.5 ± 5 mm). The narrowest facing row, less the faces' margin
        if face_drift_m > 0:  # the drift is no uncertainty of a measurement: a verdict at its end would
            # call impassable what may pass (3 gateways of 50 explored arenas); a bound leaves them unknown
            width = Interval.bound(narrowest - s.face_margin_m - face_drift_m, narrowest + s.voxel_m)
        else:
            width = Interval(max(0.0, narrowest - s.face_margin_m), narrowest + s.voxel_m, True, narrowest,
                             s.face_margin_m)
    else:
        corridor = _corridor(g, lab, ground, unknown, below_m, face_a, face_b, tc, facing, d, t)
        width = Interval.bound(max(0.0, min(corridor, narrowest) - s.drift_m), narrowest + s.voxel_m)
    open_confirmed = bool(mid_clear) and float(np.mean(mid_clear)) >= s.open_fraction
    rows = np.flatnonzero(facing)
    kc = rows[len(rows) // 2]
    centre = (face_a[kc] + face_b[kc]) / 2 * d + float(np.median(tc[facing])) * t
    length = float((rows.max() - rows.min() + 1) * (t1 - t0) / nb)
    return Gateway(i, j, centre, d, width, length, open_confirmed, int(pr.sum()), int(facing.sum()))
