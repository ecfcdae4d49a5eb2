"""The summary's inner loops, compiled: the merge, the passes over every voxel, and a region's shape.

A summary first merges every robot's voxels into one map (:func:`triscan.fusion.merge.merge_rows`:
their keys, one sort, each voxel's count-weighted centroid — 46 ms at 32 robots in numpy, whose
``add.reduceat`` over (N, 3) rows and key packing ran narrow arrays element by element), then
touches every voxel of the fused map a few times: which lie on a robot's body
(:func:`triscan.fusion.obstacles.on_robots`), which cell each falls in and what each cell then
holds (:func:`triscan.fusion.heightgrid.build_grid`). In numpy those are whole-array passes over
(M, 2) arrays, and numpy (2.4 here) runs arrays two columns wide element by element — a broadcast
subtraction of 346,000 × 2 floats took 2.2 ms against 0.3 ms per column, ``np.maximum.at`` is a
loop of its own — so the two steps cost 21 and 20 ms of a 157 ms summary at 32 robots. Each
raised region's shape then scores 90 headings over up to 1,000 of its points
(:func:`triscan.fusion.regions.edge_heading`): five (K, 90) temporaries in numpy, one pass here;
and its extent along 72 directions (:func:`triscan.fusion.steps._spans`): trimmed quantiles of a
(K, 72) array, a partition of every column in numpy, the few least and greatest values here.
Ingest reduces each batch of a robot's points to voxels with the same sums
(:meth:`triscan.fusion.voxelmap.VoxelMap.insert`: :func:`sum_sorted`). Each is one loop, compiled
by Numba (``cache=True``, ``nogil=True``), with the numpy version's arithmetic operation for
operation and its order of summation (numpy's pairwise sums reproduced), so the results are equal
bit for bit (``tests/test_summary_kernel.py`` compares them with numpy written apart). Pure maths:
arrays in, arrays out.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def cell_evidence(ab: np.ndarray, h: np.ndarray, origin: np.ndarray, cell_m: float, ny: int, size: int,
                  raised_min_m: float, pit_min_m: float) -> tuple[np.ndarray, ...]:
    """Each voxel's cell and each cell's hits.

    Parameters
    ----------
    ab : np.ndarray
        (M, 2) float64 voxel floor coordinates, m.
    h : np.ndarray
        (M,) float64 voxel heights above the floor, m.
    origin : np.ndarray
        (2,) float64 floor coordinates of cell (0, 0)'s corner, m.
    cell_m : float
    ny, size : int
        Cells per row of the grid, and cells in all; every voxel must fall inside.
    raised_min_m, pit_min_m : float
        A voxel higher than ``raised_min_m`` is raised, lower than ``-pit_min_m`` below the floor;
        the others lie on it.

    Returns
    -------
    ij : np.ndarray
        (M, 2) int64 each voxel's cell, ``floor((ab - origin) / cell_m)``.
    flat : np.ndarray
        (M,) int64 ``i * ny + j``.
    hit_max, hit_min : np.ndarray
        (size,) float32 the highest and lowest ``float32(h)`` per cell, NaN where no voxel.
    n_raised, n_below, n_floor : np.ndarray
        (size,) int32 voxels per cell above, below and on the floor.

    Raises
    ------
    ValueError
        When a voxel falls outside the grid (compiled code checks no index itself).
    """
    m = ab.shape[0]
    ij = np.empty((m, 2), np.int64)
    flat = np.empty(m, np.int64)
    hit_max = np.full(size, -np.inf, np.float32)
    hit_min = np.full(size, np.inf, np.float32)
    n_raised = np.zeros(size, np.int32)
    n_below = np.zeros(size, np.int32)
    n_floor = np.zeros(size, np.int32)
    for k in range(m):
        i = np.int64(math.floor((ab[k, 0] - origin[0]) / cell_m))
        j = np.int64(math.floor((ab[k, 1] - origin[1]) / cell_m))
        c = i * ny + j
        if i < 0 or j < 0 or j >= ny or c >= size:
            raise ValueError("cell_evidence: a voxel falls outside the grid")
        ij[k, 0] = i
        ij[k, 1] = j
        flat[k] = c
        v = np.float32(h[k])
        if v > hit_max[c]:
            hit_max[c] = v
        if v < hit_min[c]:
            hit_min[c] = v
        if h[k] > raised_min_m:
            n_raised[c] += 1
        elif h[k] < -pit_min_m:
            n_below[c] += 1
        else:
            n_floor[c] += 1
    for q in range(size):
        if not math.isfinite(hit_max[q]):
            hit_max[q] = np.nan
        if not math.isfinite(hit_min[q]):
            hit_min[q] = np.nan
    return ij, flat, hit_max, hit_min, n_raised, n_below, n_floor


@njit(cache=True, nogil=True)
def on_robot_tiles(p: np.ndarray, lo: np.ndarray, hi: np.ndarray, tile_m: float, wide: int, tiles: np.ndarray,
                   slots: np.ndarray, qx: np.ndarray, qy: np.ndarray, cos: np.ndarray, sin: np.ndarray,
                   half_m: float) -> np.ndarray:
    """Which points lie within ``half_m`` of a robot's centre in its own x and y.

    Parameters
    ----------
    p : np.ndarray
        (M, >= 2) float64 points, m (x and y are read).
    lo, hi : np.ndarray
        (2,) float64 the box the robots' squares lie in; points outside it are on none, m.
    tile_m : float
        Edge of the tiles the box is cut into, from ``lo``; tile ``(ti, tj)`` has key ``ti * wide + tj``.
    tiles : np.ndarray
        (T,) int64 ascending keys of the tiles some robot's square may touch.
    slots : np.ndarray
        (T, S) int64 the robots (indices into ``qx`` ...) whose squares may touch each tile, -1 past the last.
    qx, qy, cos, sin : np.ndarray
        (R,) float64 each robot's centre, m, and the cosine and sine of its yaw.
    half_m : float

    Returns
    -------
    np.ndarray
        (M,) bool.
    """
    m = p.shape[0]
    out = np.zeros(m, np.bool_)
    n_tiles = tiles.shape[0]
    for k in range(m):
        x = p[k, 0]
        y = p[k, 1]
        if not (x >= lo[0] and x <= hi[0] and y >= lo[1] and y <= hi[1]):
            continue
        key = np.int64(math.floor((x - lo[0]) / tile_m)) * wide + np.int64(math.floor((y - lo[1]) / tile_m))
        at = np.searchsorted(tiles, key)
        if at >= n_tiles or tiles[at] != key:
            continue
        for s in range(slots.shape[1]):
            r = slots[at, s]
            if r < 0:
                break
            dx = x - qx[r]
            dy = y - qy[r]
            if abs(cos[r] * dx + sin[r] * dy) <= half_m and abs(-sin[r] * dx + cos[r] * dy) <= half_m:
                out[k] = True
                break
    return out


@njit(cache=True, nogil=True)
def closeness(c1: np.ndarray, c2: np.ndarray, d0: float) -> np.ndarray:
    """Zhang et al.'s closeness score of each heading (:func:`triscan.fusion.regions.edge_heading`).

    Parameters
    ----------
    c1, c2 : np.ndarray
        (K, T) float64 the K points' coordinates along and across each of T headings, m.
    d0 : float
        The closeness floor, m.

    Returns
    -------
    np.ndarray
        (T,) float64 per heading, the sum over the points (in their order) of ``1 / max(d, d0)``,
        ``d`` a point's distance to the nearest side of that heading's bounding rectangle.
    """
    k, t = c1.shape
    lo1 = c1[0].copy()
    hi1 = c1[0].copy()
    lo2 = c2[0].copy()
    hi2 = c2[0].copy()
    for i in range(1, k):
        for j in range(t):
            v = c1[i, j]
            lo1[j] = min(lo1[j], v)
            hi1[j] = max(hi1[j], v)
            w = c2[i, j]
            lo2[j] = min(lo2[j], w)
            hi2[j] = max(hi2[j], w)
    score = np.zeros(t)
    for i in range(k):
        for j in range(t):
            a = c1[i, j]
            b = c2[i, j]
            d = min(min(hi1[j] - a, a - lo1[j]), min(hi2[j] - b, b - lo2[j]))
            score[j] += 1.0 / max(d, d0)
    return score


@njit(cache=True, nogil=True)
def voxel_keys(c: np.ndarray, voxel_m: float, bias: int, bits: int, max_index: int) -> tuple[np.ndarray, bool]:
    """Packed keys (N,) int64 of the voxels of edge ``voxel_m`` that points (N, 3) m fall in, as
    :func:`triscan.fusion.voxelmap.pack_keys` of ``floor(c / voxel_m)``; False (and keys to ignore)
    when an index lies beyond ``max_index`` (the caller raises ``pack_keys``' error)."""
    n = c.shape[0]
    out = np.empty(n, np.int64)
    for r in range(n):
        k = np.int64(0)
        for a in range(3):
            i = np.int64(math.floor(c[r, a] / voxel_m))
            if i < -max_index or i > max_index:
                return out, False
            k = (k << bits) | (i + bias)
        out[r] = k
    return out, True


@njit(cache=True, nogil=True)
def _pairwise_sum(x: np.ndarray, n: int) -> float:
    """numpy's pairwise summation of ``x[:n]`` (its ``add`` reduction: 8 accumulators up to 128
    elements, halves above), so that a sum here equals numpy's bit for bit."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += x[i]
        return res
    if n <= 128:
        r = x[:8].copy()
        i = 8
        while i < n - (n % 8):
            for j in range(8):
                r[j] += x[i + j]
            i += 8
        res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
        while i < n:
            res += x[i]
            i += 1
        return res
    n2 = n // 2
    n2 -= n2 % 8
    return _pairwise_sum(x[:n2], n2) + _pairwise_sum(x[n2:], n - n2)


@njit(cache=True, nogil=True)
def merge_sorted(c: np.ndarray, n: np.ndarray, order: np.ndarray, sorted_keys: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each voxel's first row, count-weighted centroid and count, from rows sorted by voxel key.

    What ``np.add.reduceat`` of ``c[order] * n[order]`` and of ``n[order]`` at the voxels' first
    rows gives, divided: each sum is the voxel's first row plus numpy's pairwise sum of the others.

    Parameters
    ----------
    c : np.ndarray
        (N, 3) float64 the rows' centroids, m.
    n : np.ndarray
        (N,) float64 their counts.
    order : np.ndarray
        (N,) int64 the rows in key order; ``sorted_keys`` (N,) their keys in that order (N >= 1).

    Returns
    -------
    starts : np.ndarray
        (M,) int64 each voxel's first position in ``order``.
    centroids : np.ndarray
        (M, 3) float64, m.
    counts : np.ndarray
        (M,) float64.
    """
    m = order.shape[0]
    g = 1
    for r in range(1, m):
        if sorted_keys[r] != sorted_keys[r - 1]:
            g += 1
    starts = np.empty(g + 1, np.int64)
    starts[0] = 0
    j = 1
    for r in range(1, m):
        if sorted_keys[r] != sorted_keys[r - 1]:
            starts[j] = r
            j += 1
    starts[g] = m
    cent = np.empty((g, 3))
    tot = np.empty(g)
    buf = np.empty((4, 64))
    for s in range(g):
        lo = starts[s]
        k = starts[s + 1] - lo - 1  # the rows after the first
        o = order[lo]
        t0 = n[o]
        x0, y0, z0 = c[o, 0] * t0, c[o, 1] * t0, c[o, 2] * t0
        if k < 8:  # numpy's pairwise sum of fewer than 8 is the plain sum from 0
            rt = rx = ry = rz = 0.0
            for i in range(lo + 1, lo + 1 + k):
                oi = order[i]
                w = n[oi]
                rt += w
                rx += c[oi, 0] * w
                ry += c[oi, 1] * w
                rz += c[oi, 2] * w
        else:
            if buf.shape[1] < k:
                buf = np.empty((4, 2 * k))
            for i in range(k):
                oi = order[lo + 1 + i]
                w = n[oi]
                buf[0, i] = w
                buf[1, i] = c[oi, 0] * w
                buf[2, i] = c[oi, 1] * w
                buf[3, i] = c[oi, 2] * w
            rt = _pairwise_sum(buf[0], k)
            rx = _pairwise_sum(buf[1], k)
            ry = _pairwise_sum(buf[2], k)
            rz = _pairwise_sum(buf[3], k)
        t = t0 + rt
        tot[s] = t
        cent[s, 0] = (x0 + rx) / t
        cent[s, 1] = (y0 + ry) / t
        cent[s, 2] = (z0 + rz) / t
    return starts[:g], cent, tot


@njit(cache=True, nogil=True)
def _lerp(lo: float, hi: float, t: float) -> float:
    """numpy's ``_lerp`` (its quantiles' interpolation): from the upper end when ``t`` is at least a half."""
    d = hi - lo
    return hi - d * (1.0 - t) if t >= 0.5 else lo + d * t


@njit(cache=True, nogil=True)
def trimmed_span(p: np.ndarray, trim: float) -> tuple[np.ndarray, np.ndarray]:
    """``np.quantile(p, [trim, 1 - trim], axis=0)`` of finite (K, T) float64 ``p``, K >= 2, for small
    ``trim``: the two order statistics either side of each virtual index are found among the column's
    ``r + 2`` least and greatest values (``r`` the lower index), kept sorted as the column is read,
    instead of partitioning it. Returns the lower and the upper quantile, (T,) each."""
    k, t = p.shape
    v_lo = (k - 1) * trim
    v_hi = (k - 1) * (1.0 - trim)
    i_lo = math.floor(v_lo)
    i_hi = math.floor(v_hi)
    g_lo = v_lo - i_lo
    g_hi = v_hi - i_hi
    m = i_lo + 2  # the least values needed: ranks 0 .. i_lo + 1
    m2 = k - i_hi + 1  # the greatest: ranks i_hi - 1 .. k - 1 (one spare)
    least = np.empty(m)
    most = np.empty(m2)
    lo_out = np.empty(t)
    hi_out = np.empty(t)
    for j in range(t):
        n_l = 0
        n_m = 0
        for i in range(k):
            x = p[i, j]
            if n_l < m or x < least[n_l - 1]:  # insertion into the ascending least values
                a = n_l if n_l < m else m - 1
                while a > 0 and least[a - 1] > x:
                    least[a] = least[a - 1]
                    a -= 1
                least[a] = x
                if n_l < m:
                    n_l += 1
            if n_m < m2 or x > most[n_m - 1]:  # insertion into the descending greatest values
                a = n_m if n_m < m2 else m2 - 1
                while a > 0 and most[a - 1] < x:
                    most[a] = most[a - 1]
                    a -= 1
                most[a] = x
                if n_m < m2:
                    n_m += 1
        lo_out[j] = _lerp(least[i_lo], least[min(i_lo + 1, k - 1)], g_lo)
        # rank r from the top is most[k - 1 - r]
        hi_out[j] = _lerp(most[k - 1 - i_hi], most[k - 1 - min(i_hi + 1, k - 1)], g_hi)
    return lo_out, hi_out


@njit(cache=True, nogil=True)
def sum_sorted(x: np.ndarray, order: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """``np.add.reduceat(x[order], starts, axis=0)`` of (N, k) float64 ``x``, bit for bit: per group of
    rows (``starts`` ascending, ``starts[0] == 0``), its first row plus numpy's pairwise sum of the others.
    (G, k) float64. Saves the (N, k) gather and numpy's row-by-row reduction of narrow arrays."""
    n, k = x.shape
    g = starts.shape[0]
    out = np.empty((g, k))
    buf = np.empty(64)
    for s in range(g):
        lo = starts[s]
        hi = starts[s + 1] if s + 1 < g else n
        rest = hi - lo - 1
        o = order[lo]
        for a in range(k):
            if rest < 8:  # numpy's pairwise sum of fewer than 8 is the plain sum from 0
                r = 0.0
                for i in range(lo + 1, hi):
                    r += x[order[i], a]
            else:
                if buf.shape[0] < rest:
                    buf = np.empty(2 * rest)
                for i in range(rest):
                    buf[i] = x[order[lo + 1 + i], a]
                r = _pairwise_sum(buf, rest)
            out[s, a] = x[o, a] + r
    return out


@njit(cache=True, nogil=True)
def row_extents_of(member_u: np.ndarray, member_v: np.ndarray, bound_u: np.ndarray, bound_v: np.ndarray,
                   v_lo: float, row_m: float, n_rows: int, reach_m: float,
                   overlap_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`triscan.fusion.extent.row_extents`' four arrays (``n_rows`` rows), in one pass over
    the members and one over the bounds: the ``np.minimum.at`` / ``np.maximum.at`` of numpy's
    version (a loop of their own, element by element) taken in the same order, so the same values."""
    span_lo = np.full(n_rows, np.inf)
    span_hi = np.full(n_rows, -np.inf)
    for i in range(member_u.shape[0]):
        q = math.floor((member_v[i] - v_lo) / row_m)
        if q >= 0 and q < n_rows:  # NaN and inf fail both, as their int64 casts fail numpy's test
            r = int(q)
            x = member_u[i]
            if x < span_lo[r] or x != x:  # np.minimum: NaN wins
                span_lo[r] = x
            if x > span_hi[r] or x != x:
                span_hi[r] = x
    for r in range(n_rows):
        if not math.isfinite(span_lo[r]):
            span_lo[r] = math.nan
            span_hi[r] = math.nan
    before = np.full(n_rows, -np.inf)
    after = np.full(n_rows, np.inf)
    for j in range(bound_u.shape[0]):
        q = math.floor((bound_v[j] - v_lo) / row_m)
        if not (q >= 0 and q < n_rows):
            continue
        r = int(q)
        lo_r, hi_r, bu = span_lo[r], span_hi[r], bound_u[j]
        if not math.isfinite(lo_r):
            continue
        ov = overlap_m if hi_r - lo_r >= 4 * overlap_m else 0.0
        half = (lo_r + hi_r) / 2
        if bu < lo_r + ov and bu >= lo_r - reach_m and bu <= half and (bu > before[r] or bu != bu):
            before[r] = bu
        if bu > hi_r - ov and bu <= hi_r + reach_m and bu >= half and (bu < after[r] or bu != bu):
            after[r] = bu
    return span_lo, span_hi, before, after
