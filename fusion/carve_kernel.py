"""The ray samples' reduction to cells, compiled: one pass over the samples instead of a sort of them.

:func:`triscan.fusion.carving.carve_cells` samples each ray every ``step_m`` and keeps, per 2-D cell,
the lowest sample, how many samples passed and how many passed below the floor. In numpy that is a
grid of every ray's samples, five whole-array passes over it and one sort of the packed samples
(half of ingest's time at 100 robots: ``docs/evidence-map.md``). Here it is one loop over the samples
into dense per-cell counters over the batch's cells (a robot's batch of rays spans at most a few
metres: tens of thousands of cells), compiled by Numba (``cache=True``, ``nogil=True``: ingest's
carving does not hold the interpreter). The arithmetic is the numpy version's, in float32, sample
for sample, so the cells and their values are equal (``tests/test_carving.py`` compares them).
Pure maths: arrays in, arrays out.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def reduce_samples(base: np.ndarray, unit: np.ndarray, first: np.ndarray, last: np.ndarray, spanx: int,
                   spany: int, z_mask: int, below_q: int
                   ) -> tuple[bool, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-cell lowest quantised height, samples and samples below the floor of the rays' samples.

    Sample ``k`` (``first[i] < k <= last[i]``) of ray ``i`` lies at ``base[i] + unit[i] * k`` (float32,
    in cells along x and y from the batch's corner and in height quanta): its cell is the floor of x
    and y, its height quantum the ceiling of z, clipped to ``[0, z_mask]``.

    Parameters
    ----------
    base, unit : np.ndarray
        (R, 3) float32 each ray's origin and step, cells / quanta.
    first, last : np.ndarray
        (R,) int64 the samples of each ray are ``first + 1 .. last``.
    spanx, spany : int
        The batch's cells along x and y.
    z_mask : int
        The largest height quantum.
    below_q : int
        Samples whose quantum is below this passed below the floor.

    Returns
    -------
    ok : bool
        False when a sample fell outside the batch's cells (rounding at an edge): then nothing else
        is meaningful, and the caller reduces the samples its own way.
    cells : np.ndarray
        (C,) int64 local cells ``x * spany + y`` that samples fell in, ascending.
    zmin, count, below : np.ndarray
        (C,) int64 each cell's lowest height quantum, samples, and samples below the floor.
    """
    size = spanx * spany
    zmin = np.full(size, z_mask + 1, np.int64)
    count = np.zeros(size, np.int64)
    below = np.zeros(size, np.int64)
    for i in range(base.shape[0]):
        bx, by, bz = base[i, 0], base[i, 1], base[i, 2]
        ux, uy, uz = unit[i, 0], unit[i, 1], unit[i, 2]
        for kk in range(first[i] + 1, last[i] + 1):
            k = np.float32(kk)
            fx = math.floor(bx + ux * k)
            fy = math.floor(by + uy * k)
            if fx < 0 or fx >= spanx or fy < 0 or fy >= spany:
                e = np.zeros(0, np.int64)
                return False, e, e, e, e
            fz = math.ceil(bz + uz * k)
            q = 0 if fz < 0 else (z_mask if fz > z_mask else fz)
            c = fx * spany + fy
            count[c] += 1
            if q < zmin[c]:
                zmin[c] = q
            if q < below_q:
                below[c] += 1
    m = 0
    for c in range(size):
        if count[c] > 0:
            m += 1
    cells = np.empty(m, np.int64)
    zo = np.empty(m, np.int64)
    co = np.empty(m, np.int64)
    bo = np.empty(m, np.int64)
    j = 0
    for c in range(size):
        if count[c] > 0:
            cells[j] = c
            zo[j] = zmin[c]
            co[j] = count[c]
            bo[j] = below[c]
            j += 1
    return True, cells, zo, co, bo


@njit(cache=True, nogil=True)
def first_in_cubes(points: np.ndarray, counts: np.ndarray, spacing_m: float) -> np.ndarray:
    """Indices (R,) ascending of the first point of each Profile in each cube of ``spacing_m`` it reaches.

    ``points`` (N, 3) float64 m are the batch's Profiles one after the other, ``counts`` (B,) int64 how
    many each has. A point is kept when no earlier point of its Profile lies in its cube
    (``floor(p / spacing_m)`` per axis): what ``np.unique`` of the Profile-and-cube keys with
    ``return_index`` gives, sorted — one open-addressing table per Profile instead of a sort of all.
    """
    n = points.shape[0]
    q = np.empty((n, 3), np.int64)
    for i in range(n):
        for a in range(3):
            q[i, a] = math.floor(points[i, a] / spacing_m)
    out = np.empty(n, np.int64)
    m = 0
    start = 0
    for b in range(counts.shape[0]):
        c = counts[b]
        size = 16
        while size < 2 * c:
            size *= 2
        used = np.zeros(size, np.bool_)
        kx = np.empty(size, np.int64)
        ky = np.empty(size, np.int64)
        kz = np.empty(size, np.int64)
        for i in range(start, start + c):
            x, y, z = q[i, 0], q[i, 1], q[i, 2]
            h = ((x * 73856093) ^ (y * 19349663) ^ (z * 83492791)) & (size - 1)
            while used[h] and not (kx[h] == x and ky[h] == y and kz[h] == z):
                h = (h + 1) & (size - 1)
            if not used[h]:
                used[h] = True
                kx[h], ky[h], kz[h] = x, y, z
                out[m] = i
                m += 1
        start += c
    return out[:m]


def warm_up() -> None:
    """Compile (the first time on a machine, seconds) or load (from Numba's cache) the kernels now,
    not at the first Profile: a service calls it as it starts."""
    first_in_cubes(np.zeros((2, 3)), np.array([2], np.int64), 0.01)
    prepare_rays(np.zeros((1, 3)), np.ones((1, 3)), np.zeros(1), True, 0.9, 0.01, 3.0, 0.01, 0.01, 0.0005, 2)
    fan_rays(np.zeros((1, 3)), np.zeros(1, np.int64), np.zeros(1, np.int64), np.zeros(1, np.int64),
             np.zeros((1, 1, 3)), np.zeros((1, 1)), 0.01)
    reduce_samples(np.zeros((1, 3), np.float32), np.zeros((1, 3), np.float32), np.zeros(1, np.int64),
                   np.ones(1, np.int64), 1, 1, 1, 0)


@njit(cache=True, nogil=True)
def prepare_rays(o: np.ndarray, ends: np.ndarray, begins: np.ndarray, has_begins: bool, keep_fraction: float,
                 margin_m: float, max_ray_m: float, step_m: float, cell_m: float, z_quantum_m: float, z_bias: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The rays of a batch ready for :func:`reduce_samples`: what :func:`triscan.fusion.carving.carve_cells`
    computed in numpy before its reduction, operation for operation (the same float64 arithmetic, the
    same float32 rounding), in one pass instead of a dozen (R, 3) temporaries.

    Parameters
    ----------
    o, ends : np.ndarray
        (R, 3) float64 each ray's start and end, m.
    begins : np.ndarray
        (R,) float64 where each ray starts to be carved, m (read only when ``has_begins``).
    keep_fraction, margin_m, max_ray_m, step_m, cell_m : float
        ``1 - margin_fraction`` and :class:`~triscan.fusion.carving.CarveSettings`' others.
    z_quantum_m : float
    z_bias : int

    Returns
    -------
    base, unit : np.ndarray
        (K, 3) float32 the K carved rays' origins and steps in cells from the batch's corner and in
        height quanta.
    first, last : np.ndarray
        (K,) int64 the samples ``first + 1 .. last`` of each.
    lo, hi : np.ndarray
        (2,) int64 the batch's cells along x and y (K == 0: nothing to carve, the rest meaningless).
    """
    r = o.shape[0]
    dx = np.empty((r, 3))
    n = np.empty(r, np.int64)
    f = np.empty(r, np.int64)
    keep = np.zeros(r, np.bool_)
    length = np.empty(r)
    k = 0
    for i in range(r):
        for a in range(3):
            dx[i, a] = ends[i, a] - o[i, a]
        ln = math.sqrt(dx[i, 0] * dx[i, 0] + dx[i, 1] * dx[i, 1] + dx[i, 2] * dx[i, 2])
        length[i] = ln
        usable = ln * keep_fraction - margin_m
        if ln > max_ray_m or not math.isfinite(ln):
            usable = 0.0
        n[i] = np.int64(math.floor(usable / step_m))
        f[i] = max(0, math.ceil(begins[i] / step_m) - 1) if has_begins else 0
        if n[i] > f[i]:
            keep[i] = True
            k += 1
    lo = np.zeros(2, np.int64)
    hi = np.zeros(2, np.int64)
    base = np.empty((k, 3), np.float32)
    unit = np.empty((k, 3), np.float32)
    first = np.empty(k, np.int64)
    last = np.empty(k, np.int64)
    if k == 0:
        return base, unit, first, last, lo, hi
    mn = np.full(2, np.inf)
    mx = np.full(2, -np.inf)
    for i in range(r):
        if keep[i]:
            for a in range(2):
                e = o[i, a] + dx[i, a]
                mn[a] = min(mn[a], min(o[i, a], e))
                mx[a] = max(mx[a], max(o[i, a], e))
    for a in range(2):
        lo[a] = np.int64(math.floor(mn[a] / cell_m))
        hi[a] = np.int64(math.floor(mx[a] / cell_m))
    s0 = 1.0 / cell_m
    s2 = 1.0 / z_quantum_m
    step_scale = (s0 * step_m, s0 * step_m, s2 * step_m)
    scale = (s0, s0, s2)
    shift = (float(lo[0]), float(lo[1]), float(-z_bias))
    j = 0
    for i in range(r):
        if keep[i]:
            for a in range(3):
                unit[j, a] = np.float32(dx[i, a] * (step_scale[a] / length[i]))
                base[j, a] = np.float32(o[i, a] * scale[a] - shift[a])
            first[j] = f[i]
            last[j] = n[i]
            j += 1
    return base, unit, first, last, lo, hi


@njit(cache=True, nogil=True)
def fan_rays(pts: np.ndarray, first: np.ndarray, rpid: np.ndarray, start: np.ndarray, origins: np.ndarray,
             alpha: np.ndarray, cell_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rays of a batch of Profiles' fans: what :func:`triscan.fusion.carving.batch_rays` built from
    its per-Profile angles, value for value, in one pass.

    Parameters
    ----------
    pts : np.ndarray
        (N, 3) float64 the batch's points, m; ``first`` (R,) int64 the ray ends among them, ``rpid``
        (R,) int64 the Profile of each, ``start`` (B,) int64 each Profile's first ray.
    origins : np.ndarray
        (B, O, 3) float64 each Profile's ray origins, m.
    alpha : np.ndarray
        (B, O) float64 each fan's mean angle between neighbouring rays, rad (0: carve whole).
    cell_m : float

    Returns
    -------
    starts, ends : np.ndarray
        (O·R, 3) float64, origin by origin, m.
    begins : np.ndarray
        (O·R,) float64 where each ray starts to be carved, m: ray ``j`` of its fan from
        ``cell_m / (α·m)``, ``m`` the largest power of two dividing ``j`` (ray 0 from 2³⁰).
    """
    r = first.shape[0]
    n_o = origins.shape[1]
    starts = np.empty((n_o * r, 3))
    ends = np.empty((n_o * r, 3))
    begins = np.empty(n_o * r)
    for k in range(n_o):
        for i in range(r):
            p = rpid[i]
            j = i - start[p]
            m = float(1 << 30) if j == 0 else float(j & -j)
            q = k * r + i
            for a in range(3):
                starts[q, a] = origins[p, k, a]
                ends[q, a] = pts[first[i], a]
            al = alpha[p, k]
            begins[q] = cell_m / (max(al, 1e-12) * m) if al > 1e-9 else 0.0
    return starts, ends, begins
