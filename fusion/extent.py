"""How big something is, from what was seen of it and what was seen not to be it.

Every dimension of a summary is an :class:`Interval`: a lower end that the evidence guarantees
(the object's own hits, or the cells proven to be a pit) and an upper end beyond which something
else was seen (floor, free space under its height, another surface) — or infinity where nothing
was. When the two ends lie within a tolerance the dimension is *measured* (value ± uncertainty);
otherwise it is a bound, and a verdict that needs more says so.

:func:`axis_extent` measures an extent along one axis: at least the members' own extent (the object
is one solid); at most, row by row across the axis (:func:`row_extents`), the chord between the
nearest bounding points beyond the row's members on either side — a quantile of the chords, and only
when enough rows agree (a line that cuts a corner gives a short chord).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from triscan.fusion.columns import quantiles
from triscan.fusion.summary_kernel import row_extents_of


@dataclass(frozen=True)
class Interval:
    """A length (m) known to lie in ``[lo, hi]``; ``measured`` when the evidence pins it.

    Attributes
    ----------
    lo, hi : float
        Guaranteed ends, m (``hi`` may be ``inf``; ``lo`` ≥ 0 for lengths).
    measured : bool
        Whether the value is measured: ``value`` ± ``sigma`` then spans ``[lo, hi]``.
    value : float
        Best estimate, m (the lower end for a bound).
    sigma : float
        Uncertainty of a measured value, m (0 for bounds).
    """

    lo: float
    hi: float
    measured: bool = False
    value: float = math.nan
    sigma: float = 0.0

    @classmethod
    def measure(cls, value: float, sigma: float) -> Interval:
        """A measured length ``value`` ± ``sigma`` (m)."""
        return cls(max(0.0, value - sigma), value + sigma, True, value, sigma)

    @classmethod
    def bound(cls, lo: float, hi: float = math.inf) -> Interval:
        """A length known only to lie in ``[lo, hi]`` (m)."""
        return cls(max(0.0, lo), max(hi, lo), False, max(0.0, lo), 0.0)

    @property
    def known(self) -> str:
        """``"measured"``, ``"min"`` (a lower bound), ``"max"`` (an upper bound only) or ``"unknown"``."""
        if self.measured:
            return "measured"
        if self.lo > 0:
            return "min"
        if math.isfinite(self.hi):
            return "max"
        return "unknown"

    @property
    def headline(self) -> float:
        """The number a table shows: the value, the lower bound, or the upper bound when only that is known."""
        if self.measured:
            return self.value
        if self.lo > 0 or not math.isfinite(self.hi):
            return self.lo
        return self.hi

    def to_dimension(self, name: str) -> dict[str, object]:
        """Fields of a ``protocol.Dimension`` (mm)."""
        known = self.known
        value = None if known == "unknown" else round(1e3 * (self.hi if known == "max" else self.headline), 1)
        return {"name": name, "known": known, "value_mm": value,
                "uncertainty_mm": round(1e3 * self.sigma, 1) if self.measured else 0.0}

    def bounds_mm(self) -> list[float | None]:
        """``[lo, hi]`` in mm, ``None`` for an infinite end."""
        return [round(1e3 * self.lo, 1), round(1e3 * self.hi, 1) if math.isfinite(self.hi) else None]


def tighten(lo: float, hi: float, tight_m: float, sigma_floor_m: float) -> Interval:
    """The interval ``[lo, hi]`` m, measured (midpoint ± half-width, at least ``sigma_floor_m``)
    when ``hi - lo <= tight_m``, else a bound."""
    if math.isfinite(hi) and hi - lo <= tight_m:
        mid = (lo + hi) / 2
        return Interval.measure(mid, max((hi - lo) / 2, sigma_floor_m))
    return Interval.bound(lo, hi)


def axis_extent(member_u: NDArray[np.float64], member_v: NDArray[np.float64], bound_u: NDArray[np.float64],
                bound_v: NDArray[np.float64], row_m: float, reach_m: float, trim: float = 0.005,
                chord_quantile: float = 0.75, bounded_fraction: float = 0.5,
                overlap_m: float = 0.0, central_trim: float = 0.15,
                cluster_m: float | None = None, min_chord_m: float = 0.0,
                agree_m: float | None = None) -> tuple[float, float]:
    """How far the member points extend along ``u``: at least, and at most.

    At least: the members' extent along ``u`` (their ``trim`` and ``1 - trim`` quantiles) — the
    object is one solid. At most: in each row across ``v`` (``row_m`` wide) that holds members,
    the object's chord ends before the nearest bounding point beyond the row's members on each
    side (within ``reach_m``); the extent is at most the ``chord_quantile`` of those chords (a
    rectangle's chords are all equal, a convex object's shortest at its sides), provided at least
    ``bounded_fraction`` of the rows are bounded on both sides — else unbounded.

    With ``cluster_m``, the upper end is instead the median of the lowest cluster of chords: the
    chords in ``[c, c + cluster_m]`` for the least chord ``c`` with at least three chords, and more
    than half of the rows bounded on both sides, in that range. Every chord of a row that crosses
    the whole object bounds its width from above, however far beyond its rims the floor was seen
    (rows where it was seen only far beyond give long chords, and no longer spoil the agreement of
    the others); the median of a cluster of agreeing rows is what a corner cut or a stray bound
    cannot make. Chords shorter than ``min_chord_m`` (what is already proven of the extent) cannot
    be a whole crossing and are left out. With every chord in one cluster this is the median rule.
    With ``agree_m`` the lowest cluster is first looked for within ``agree_m`` (rows parallel to the
    object's sides cross it alike): its median; where no such cluster holds enough rows, the
    lowest within ``cluster_m`` gives its **longest** chord instead of its median. Rows at a slant
    to the object's sides cross it short near its corners, and three of them may lie within
    ``cluster_m`` (generated arena 45's 46.1 mm hole, rows 25° off its sides: 22.5, 23.3, 45.5, 48.1
    and 53.1 mm; the median of the first three, 23.3, bounded it "at most 37.7 mm" with the rim's
    margin, decided "drive" with exposure control on): now 45.5, 48.1 and 53.1 agree and give 48.1.

    A row's chord bounds the object within that row only. Without ``cluster_m``, a quantile of the
    chords shorter than the members' own extent shows rows that do not run along the whole object (it
    is turned to them, or each saw a part): the extent is then at most what the rows' bounds span
    together (the least bound before to the greatest after), and unbounded where even that is shorter
    than what was seen. (The quantile, raised to what was seen, made a 436.7 mm wall seen over
    348.8 mm, its rows' chords 143–308 mm, "measured" 353.8 ± 5 mm; cylinders seen on their near
    side, 10–32 mm short.)

    Parameters
    ----------
    member_u, member_v : NDArray[np.float64]
        Member points (N,) along the measured axis and across it, m.
    bound_u, bound_v : NDArray[np.float64]
        Points (B,) proven not to belong, m.

    Returns
    -------
    tuple of float
        ``(at_least, at_most)``, m; ``at_most`` is ``inf`` where unbounded.
    """
    if len(member_u) == 0:
        return 0.0, math.inf
    seen_lo, seen_hi = (float(x) for x in quantiles(member_u, [trim, 1.0 - trim]))
    # rows over the central part only: at an object's sides a row runs along its boundary, where
    # the points that bound it (a pit's side-wall tops, the floor beside a face) lie inside its chord
    v0, v1 = (float(x) for x in quantiles(member_v, [central_trim, 1.0 - central_trim]))
    if v1 - v0 < row_m:
        mid = (v0 + v1) / 2
        v0, v1 = mid - row_m / 2, mid + row_m / 2
    rows = row_extents(member_u, member_v, bound_u, bound_v, v0, v1, row_m, reach_m, overlap_m)
    v = rows.valid
    both = v & np.isfinite(rows.before) & np.isfinite(rows.after)
    seen = seen_hi - seen_lo
    at_most = math.inf
    if cluster_m is not None:
        chords = np.sort(rows.after[both] - rows.before[both])
        chords = chords[chords >= min_chord_m]
        need = max(3, int(both.sum()) // 2 + 1)
        if len(chords) >= need:
            agreeing = _lowest_cluster(chords, agree_m, need) if agree_m is not None else None
            if agreeing is not None:
                at_most = float(np.median(agreeing))
            else:
                cluster = _lowest_cluster(chords, cluster_m, need)
                if cluster is not None:
                    at_most = float(np.median(cluster) if agree_m is None else cluster[-1])
    elif v.any() and both.sum() >= max(1, bounded_fraction * v.sum()):
        chords = rows.after[both] - rows.before[both]
        at_most = float(quantiles(chords, [chord_quantile])[0])
        if at_most < seen:  # the rows do not run along the whole of what was seen: what their bounds span
            at_most = float(rows.after[both].max() - rows.before[both].min())
            if at_most < seen:
                at_most = math.inf
    return max(0.0, seen), max(at_most, seen)


def _lowest_cluster(chords: NDArray[np.float64], width_m: float, need: int) -> NDArray[np.float64] | None:
    """The chords (sorted, (K,)) in ``[c, c + width_m]`` for the least ``c`` with at least ``need``
    of them; None where no such range holds that many."""
    tops = np.searchsorted(chords, chords + width_m, side="right")
    ok = np.flatnonzero(tops - np.arange(len(chords)) >= need)
    return chords[ok[0]:tops[ok[0]]] if len(ok) else None


@dataclass(frozen=True)
class Rows:
    """Per-row extent of members along an axis (each array (K,), m, NaN/inf where none).

    ``span_lo``/``span_hi``: the members' span in the row; ``before``/``after``: the nearest
    bounding point below ``span_lo`` and above ``span_hi`` (``-inf``/``inf`` if none within reach).
    """

    span_lo: NDArray[np.float64]
    span_hi: NDArray[np.float64]
    before: NDArray[np.float64]
    after: NDArray[np.float64]

    @property
    def valid(self) -> NDArray[np.bool_]:
        return np.isfinite(self.span_lo)



def row_extents(member_u: NDArray[np.float64], member_v: NDArray[np.float64], bound_u: NDArray[np.float64],
                bound_v: NDArray[np.float64], v_lo: float, v_hi: float, row_m: float,
                reach_m: float, overlap_m: float = 0.0) -> Rows:
    """Member spans and nearest bounds along ``u``, in rows of ``row_m`` across ``v`` in ``[v_lo, v_hi]``.

    Parameters
    ----------
    member_u, member_v : NDArray[np.float64]
        Coordinates (N,) of the member points along the measured axis and across it, m.
    bound_u, bound_v : NDArray[np.float64]
        The same (B,) for the points proven not to belong (they stop the extent), m.
    reach_m : float
        Bounds farther than this beyond a span do not count (the extent is open there).
    overlap_m : float
        Bounds up to this far inside a span's end count for that end (a pit's wall-top hits lie on
        its rim, level with the wall's own deeper hits) — in rows whose span is at least four times
        that wide: in a narrower one (a wall seen alone) such a bound cannot be told to lie on its
        near or its far side.
    """
    n_rows = max(1, math.ceil((v_hi - v_lo) / row_m))
    # compiled (summary_kernel): numpy's minimum.at / maximum.at here ran element by element, 5 ms of a
    # summary at 32 robots; the same values
    span_lo, span_hi, before, after = row_extents_of(
        np.ascontiguousarray(member_u, dtype=np.float64), np.ascontiguousarray(member_v, dtype=np.float64),
        np.ascontiguousarray(bound_u, dtype=np.float64), np.ascontiguousarray(bound_v, dtype=np.float64),
        float(v_lo), float(row_m), n_rows, float(reach_m), float(overlap_m))
    return Rows(span_lo, span_hi, before, after)
