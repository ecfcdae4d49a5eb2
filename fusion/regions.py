"""Regions of the height grid: connected cells, their rectangles, parts joined across unseen ground.

Shared by the steps (raised regions), the pits and the gateways: 8-connected components of a
cell mask, the minimum-area rectangle of a region's points (short axis first, a canonical
heading), the closest pair between two point sets, and :func:`join_parts`, which joins the parts
of one object seen from different sides: parts within ``gap_m`` of each other with nothing proven
between them (no cell in ``proven_other`` on the line joining their closest points).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from triscan.fusion.align import NearestNeighbours
from triscan.fusion.columns import col_max, col_min, quantiles
from triscan.fusion.heightgrid import HeightGrid
from triscan.fusion.summary_kernel import closeness

#: point pairs above which a closest pair is found through a nearest-neighbour index
_BRUTE_PAIRS = 250_000


@dataclass(frozen=True)
class Rect:
    """An oriented rectangle on the floor: centre (2,), unit axes u (short) and v (long), half extents (m)."""

    centre: NDArray[np.float64]
    u: NDArray[np.float64]
    v: NDArray[np.float64]
    half: NDArray[np.float64]  # (2,) along u, along v

    @property
    def extent(self) -> NDArray[np.float64]:
        return 2 * self.half

    def local(self, ab: NDArray[np.float64]) -> NDArray[np.float64]:
        """Floor points (K, 2) → rectangle coordinates (K, 2) (along u, along v)."""
        # per column: numpy broadcasts a row over a two-wide array element by element (docs/fusion.md,
        # "Narrow arrays"); the same differences
        d = np.column_stack([ab[:, 0] - self.centre[0], ab[:, 1] - self.centre[1]])
        return np.stack([d @ self.u, d @ self.v], axis=1)

    def corners(self) -> NDArray[np.float64]:
        """(4, 2) floor corners."""
        s = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64) * self.half
        return self.centre + s[:, :1] * self.u + s[:, 1:] * self.v


def rect_of(ab: NDArray[np.float64], trim: float = 0.0) -> Rect:
    """Minimum-area rectangle of floor points (K, 2), short axis first, heading in (-90°, 90°].

    The orientation is the minimum-area rectangle's; the extents are the ``trim`` and
    ``1 - trim`` quantiles of the points along its axes.
    """
    if len(ab) < 3:
        c = ab.mean(axis=0) if len(ab) else np.zeros(2)
        return Rect(c, np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.zeros(2))
    (_cx, _cy), _, angle = cv2.minAreaRect(ab.astype(np.float32))
    t = math.radians(angle)
    e1 = np.array([math.cos(t), math.sin(t)])
    e2 = np.array([-math.sin(t), math.cos(t)])
    c0 = ab.mean(axis=0)
    p = np.stack([(ab - c0) @ e1, (ab - c0) @ e2], axis=1)
    lo, hi = np.stack([quantiles(p[:, 0], [trim, 1.0 - trim]), quantiles(p[:, 1], [trim, 1.0 - trim])], axis=1)
    if hi[0] - lo[0] > hi[1] - lo[1]:
        e1, e2 = e2, -e1
        lo, hi = np.array([lo[1], -hi[0]]), np.array([hi[1], -lo[0]])
    if e1[0] < 0 or (e1[0] == 0 and e1[1] < 0):
        e1, e2 = -e1, -e2
        lo, hi = -hi, -lo
    mid = (lo + hi) / 2
    return Rect(c0 + mid[0] * e1 + mid[1] * e2, e1, e2, (hi - lo) / 2)


#: headings tried by :func:`edge_heading` (degrees), the closeness floor (m), the points it looks at
_EDGE_STEP_DEG = 1.0
_EDGE_D0_M = 0.01
_EDGE_MAX_POINTS = 1000


def edge_heading(ab: NDArray[np.float64]) -> float:
    """The heading (rad, in [0, π/2)) of the rectangle whose sides the points (K, 2) lie closest to.

    The closeness criterion of Zhang et al. (2017, "Efficient L-shape fitting for vehicle detection
    using laser scanners", IEEE IV): each heading is scored by Σ 1 / max(d, d0) over the points, d a
    point's distance to the nearest side of the heading's bounding rectangle (d0 = 10 mm); the best
    of 1° steps is kept. A scanner sees an object's faces, and two sides of a box seen at its corner
    make an L, whose minimum-area rectangle is ambiguous: a right triangle's hull has the same least
    area along a leg as along the hypotenuse.
    """
    p = ab[:: max(1, len(ab) // _EDGE_MAX_POINTS)] - ab.mean(axis=0)
    t = np.radians(np.arange(0.0, 90.0, _EDGE_STEP_DEG))
    c1 = p @ np.stack([np.cos(t), np.sin(t)])  # (K, T)
    c2 = p @ np.stack([-np.sin(t), np.cos(t)])
    score = closeness(c1, c2, _EDGE_D0_M)
    return float(t[int(np.argmax(score))])


def heading_off(rect: Rect, heading_rad: float) -> float:
    """How far (rad, in [0, π/4]) a rectangle's axes lie from a heading's, modulo a quarter turn."""
    t = math.atan2(float(rect.u[1]), float(rect.u[0]))
    return abs((heading_rad - t + math.pi / 4) % (math.pi / 2) - math.pi / 4)


def components(img: NDArray[np.uint8]) -> tuple[int, NDArray[np.int32]]:
    """8-connected components of a 0/1 image: (count incl. background 0, labels)."""
    n, lab = cv2.connectedComponents(img, connectivity=8, ltype=cv2.CV_32S)
    return int(n), np.asarray(lab, dtype=np.int32)


def groups(labels: NDArray[np.int64], n: int) -> list[NDArray[np.int64]]:
    """Indices of each label 1..n-1 (label 0 dropped), one array per label."""
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(n + 1))
    return [order[bounds[k]:bounds[k + 1]] for k in range(1, n)]


def closest(a: NDArray[np.float64], b: NDArray[np.float64], chunk: int = 2048) -> tuple[float, int, int]:
    """Closest pair between point sets (Ka, 2) and (Kb, 2): distance, index in a, index in b.

    Large sets go through a nearest-neighbour index (Open3D's KNN); small ones are compared all pairs.
    """
    if len(a) * len(b) > _BRUTE_PAIRS:
        nn = NearestNeighbours(np.column_stack([b, np.zeros(len(b))]))
        idx, dist = nn.query(np.column_stack([a, np.zeros(len(a))]))
        k = int(np.argmin(dist))
        return float(dist[k]), k, int(idx[k])
    best = (math.inf, 0, 0)
    for start in range(0, len(a), chunk):
        d2 = ((a[start:start + chunk, None, :] - b[None, :, :]) ** 2).sum(axis=2)
        k = int(np.argmin(d2))
        i, j = divmod(k, d2.shape[1])
        if d2[i, j] < best[0] ** 2:
            best = (float(math.sqrt(d2[i, j])), start + i, j)
    return best


def dense(idx: NDArray[np.int64], counts: NDArray[np.float64]) -> NDArray[np.int64]:
    """Drop voxels holding under a quarter of the median count of ``idx`` (the noise tail past an edge)."""
    if len(idx) == 0:
        return idx
    c = counts[idx]
    return idx[c >= 0.25 * float(np.median(c))]


def line_cells(g: HeightGrid, p: NDArray[np.float64], q: NDArray[np.float64]) -> NDArray[np.int64]:
    """Cells (K, 2) inside the grid on the segment p → q (floor points (2,)), sampled every half cell."""
    n = max(2, int(np.linalg.norm(q - p) / (g.cell_m / 2)) + 2)
    line = p[None, :] + np.linspace(0.0, 1.0, n)[:, None] * (q - p)[None, :]
    cij = g.cells_of(line)
    return cij[g.inside(cij)]


def join_parts(lab: NDArray[np.int32], n: int, members: list[NDArray[np.float64]], gap_m: float,
               proven_other: NDArray[np.bool_], g: HeightGrid, bridge: NDArray[np.bool_] | None = None,
               bridge_m: float = 0.0) -> NDArray[np.int64]:
    """Union-find over labels 1..n-1: parts within ``gap_m`` with no ``proven_other`` cell between them,
    and parts within ``bridge_m`` with only ``bridge`` cells between them.

    ``members[k - 1]`` are part k's floor points (K, 2). Returns the new label (0-based) of each old
    label 0..n-1 (label 0, the background, maps to -1).
    """
    reach = max(gap_m, bridge_m if bridge is not None else 0.0)
    root = np.arange(n)

    def find(k: int) -> int:
        while root[k] != k:
            root[k] = root[root[k]]
            k = int(root[k])
        return k

    if n > 2 and reach > 0:
        boxes = np.array([[*col_min(m), *col_max(m)] for m in members])
        for a in range(1, n):
            sep = np.maximum(0.0, np.maximum(boxes[a - 1, :2] - boxes[a:, 2:], boxes[a:, :2] - boxes[a - 1, 2:]))
            for off in np.flatnonzero(np.hypot(sep[:, 0], sep[:, 1]) <= reach):
                b = a + 1 + int(off)
                if find(a) == find(b):
                    continue
                ma, mb = members[a - 1], members[b - 1]
                d, ia, ib = closest(ma, mb)
                if d > reach:
                    continue
                cells = line_cells(g, ma[ia], mb[ib])
                own = np.isin(lab[cells[:, 0], cells[:, 1]], (a, b))
                between = cells[~own]
                if (not proven_other[between[:, 0], between[:, 1]].any() if d <= gap_m
                        else bridge is not None and bool(bridge[between[:, 0], between[:, 1]].all())):
                    ra, rb = find(a), find(b)
                    root[max(ra, rb)] = min(ra, rb)
    final = np.array([find(k) for k in range(n)])
    _, dense_lab = np.unique(final, return_inverse=True)
    out = dense_lab.ravel().astype(np.int64) - 1
    return out
