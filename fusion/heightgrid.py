"""The height grid: what the evidence map says about each floor cell, and the state it proves.

The summary works on 2-D cells of ``cell_m`` in the floor's own frame (floor coordinates
``(a, b)`` on the fitted floor plane, height ``h`` above it). Each cell gathers

- from the **hits** (voxel centroids): the highest and lowest height seen, and how many voxels lie
  on the floor (``|h|`` within the floor band), above it (``h > raised_min_m``) and below it
  (``h < -pit_min_m``);
- from the **rays** (:mod:`triscan.fusion.carving`): the lowest height a ray passed at (whatever
  stands in the cell is lower), how many ray samples passed, and how many passed below the floor.

and from them one state per cell (``CellState``):

====================  =========================================================================
``RAISED``            a surface was hit above the floor: something stands there
``PIT``               the floor is proven absent: a surface hit below it, or rays passed under it
``FLOOR``             the floor was hit there and nothing else: free ground a robot drives on
``CLEAR``             rays passed low (below ``raised_min_m``) and nothing was hit: nothing stands
                      there, but the floor itself was not seen
``UNKNOWN``           nothing touched it
====================  =========================================================================

Hits outweigh rays (OctoMap's hit > miss): a cell with a raised hit is ``RAISED`` whatever passed
through its other part. Only ``FLOOR`` is free ground in the occupancy grid: ``CLEAR`` says nothing
stands there, not that there is a floor to stand on.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from triscan.fusion.columns import col_max, col_min
from triscan.fusion.floor import FloorPlane
from triscan.fusion.summary_kernel import cell_evidence

#: most cells of one grid (40 m x 40 m at 10 mm)
MAX_CELLS = 16_000_000


class CellState(enum.IntEnum):
    """What a cell is proven to be (see the module docstring)."""

    UNKNOWN = 0
    FLOOR = 1
    CLEAR = 2
    RAISED = 3
    PIT = 4


@dataclass(frozen=True)
class GridSettings:
    """Thresholds of the cell states. Lengths in metres.

    Attributes
    ----------
    cell_m : float
        Cell edge.
    raised_min_m : float
        A hit this high above the floor is raised.
    pit_min_m : float
        A hit this deep below the floor proves a pit.
    below_samples : int
        Ray samples below the floor (``n_below`` of the carving) that prove a pit in a cell.
    free_max_m : float
        A floor cell is free ground (occupancy 0) only when none of its hits rises above this (the
        step one robot drives over, h_solo).
    """

    cell_m: float = 0.010
    raised_min_m: float = 0.012
    pit_min_m: float = 0.004
    below_samples: int = 2
    free_max_m: float = 0.006


@dataclass
class HeightGrid:
    """Dense per-cell evidence over the map's extent (floor frame), and the voxels behind it.

    Attributes
    ----------
    origin : NDArray[np.float64]
        (2,) floor coordinates of cell (0, 0)'s corner, m.
    cell_m : float
    shape : tuple[int, int]
    hit_max, hit_min : NDArray[np.float32]
        (nx, ny) highest and lowest voxel height above the floor, m; NaN where no hit.
    n_floor, n_raised, n_below : NDArray[np.int32]
        (nx, ny) voxels on, above and below the floor.
    pass_min : NDArray[np.float32]
        (nx, ny) lowest ray passage above the floor, m; +inf where no ray passed.
    n_pass, n_pass_below : NDArray[np.int32]
        (nx, ny) ray samples, and those below the floor.
    n_gap : NDArray[np.int32]
        (nx, ny) samples of gaps in a laser line's floor (:func:`triscan.fusion.carving.floor_gaps`):
        weak evidence that the floor is missing, used only to extend a proven pit.
    state : NDArray[np.uint8]
        (nx, ny) :class:`CellState`.
    ab : NDArray[np.float64]
        (M, 2) voxel floor coordinates, m.
    h : NDArray[np.float64]
        (M,) voxel heights above the floor, m.
    ij : NDArray[np.int64]
        (M, 2) cell of each voxel.
    counts : NDArray[np.float64]
        (M,) points behind each voxel.
    plane : FloorPlane
    """

    origin: NDArray[np.float64]
    cell_m: float
    shape: tuple[int, int]
    hit_max: NDArray[np.float32]
    hit_min: NDArray[np.float32]
    n_floor: NDArray[np.int32]
    n_raised: NDArray[np.int32]
    n_below: NDArray[np.int32]
    pass_min: NDArray[np.float32]
    n_pass: NDArray[np.int32]
    n_pass_below: NDArray[np.int32]
    n_gap: NDArray[np.int32]
    state: NDArray[np.uint8]
    ab: NDArray[np.float64]
    h: NDArray[np.float64]
    ij: NDArray[np.int64]
    counts: NDArray[np.float64]
    plane: FloorPlane
    settings: GridSettings

    # ------------------------------------------------------------------ geometry
    def cells_of(self, ab: NDArray[np.float64]) -> NDArray[np.int64]:
        """Cells (K, 2) of floor points (K, 2) m (may lie outside the grid)."""
        return np.floor((ab - self.origin) / self.cell_m).astype(np.int64)

    def centres(self, ij: NDArray[np.int64]) -> NDArray[np.float64]:
        """Floor coordinates (K, 2) m of cell centres (K, 2)."""
        # per column: numpy broadcasts rows over two-wide arrays element by element (the same values)
        return np.column_stack([self.origin[0] + (ij[:, 0] + 0.5) * self.cell_m,
                                self.origin[1] + (ij[:, 1] + 0.5) * self.cell_m])

    def inside(self, ij: NDArray[np.int64]) -> NDArray[np.bool_]:
        """Which cells (K, 2) lie in the grid."""
        return (ij >= 0).all(axis=1) & (ij[:, 0] < self.shape[0]) & (ij[:, 1] < self.shape[1])

    def lookup(self, arr: NDArray, ij: NDArray[np.int64], fill: float | int) -> NDArray:
        """``arr`` at cells (K, 2), ``fill`` outside the grid."""
        ok = self.inside(ij)
        out = np.full(len(ij), fill, dtype=arr.dtype)
        out[ok] = arr[ij[ok, 0], ij[ok, 1]]
        return out

    def mask(self, *states: CellState) -> NDArray[np.bool_]:
        """(nx, ny) cells in any of ``states``."""
        return np.isin(self.state, [int(s) for s in states])

    def map_xy(self, ab: NDArray[np.float64]) -> NDArray[np.float64]:
        """Floor coordinates (K, 2) → ``map`` x, y (K, 2) on the floor plane."""
        r = self.plane.floor2map()
        xyz = np.column_stack([ab, np.zeros(len(ab))]) @ r.T - self.plane.offset_m * self.plane.normal
        return xyz[:, :2]

    def floor_ab(self, xy: NDArray[np.float64]) -> NDArray[np.float64]:
        """``map`` x, y (K, 2) (on the floor) → floor coordinates (K, 2)."""
        r = self.plane.floor2map()
        xyz = np.column_stack([xy, np.zeros(len(xy))])
        return np.asarray(np.dot(xyz, np.ascontiguousarray(r[:, :2])))

    def direction_map(self, d_ab: NDArray[np.float64]) -> float:
        """Heading in ``map`` (rad about z) of a floor direction (2,)."""
        v = self.plane.floor2map() @ np.array([d_ab[0], d_ab[1], 0.0])
        return float(math.atan2(v[1], v[0]))

    def cells_only(self) -> HeightGrid:
        """This grid without the voxels behind it (``ab``, ``h``, ``ij``, ``counts`` empty): what a
        summary worker sends back (the occupancy grid and the exports read the cells only)."""
        return dataclasses.replace(self, ab=np.zeros((0, 2)), h=np.zeros(0), ij=np.zeros((0, 2), np.int64),
                                   counts=np.zeros(0))

    def occupancy(self) -> NDArray[np.int8]:
        """(nx, ny) ROS occupancy values: 0 free (floor seen), 100 occupied (raised or pit), -1 unknown.

        ``CLEAR`` cells (nothing stands there, floor unseen) are unknown: a robot cannot drive on them.
        Floor cells next to any cell that is not floor (8-neighbours: occupied, unknown or clear), and
        those at the end of a run of floor (fewer than two floor cells among their four neighbours:
        where a laser line on the floor ends), are unknown too: a few millimetres of registration error
        put floor hits across an edge — proven or not — into the neighbouring cell, and an edge is not
        known to better than a cell. A clear neighbour counts: light crossing a pit's mouth at floor
        level makes its cells clear, and floor hits registered a cell into the mouth were called free
        while only occupied and unknown neighbours withheld them (``triscan-bench obstacles``, 50
        arenas: 23 such cells through the renderer, 8 ray cast; none since).
        """
        occupied = (self.state == CellState.RAISED) | (self.state == CellState.PIT)
        # an edge nobody saw is as uncertain as one that was: unknown neighbours withhold a floor cell too,
        # and so do clear ones (light crossed them, but above a floor nobody saw: the mouth of a pit looks so)
        # a floor cell whose hits rise above a step one robot drives over (h_solo) is the foot of something
        # (a ramp's first millimetres, a low step): no free ground, and an edge to its neighbours
        low = np.nan_to_num(self.hit_max, nan=np.inf) <= self.settings.free_max_m
        edge = (self.state != CellState.FLOOR) | ~low
        near = cv2.dilate(edge.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        floor = (self.state == CellState.FLOOR).astype(np.uint8)
        cross = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], np.float32)
        support = cv2.filter2D(floor, cv2.CV_16S, cross, borderType=cv2.BORDER_CONSTANT)
        occ = np.full(self.shape, -1, dtype=np.int8)
        occ[(floor > 0) & (support >= 2) & ~near] = 0
        occ[occupied] = 100
        return occ


def build_grid(points_map: NDArray[np.float64], counts: NDArray[np.float64], plane: FloorPlane,
               s: GridSettings, clearance: tuple[NDArray[np.float64], dict[str, NDArray]] | None = None,
               margin_m: float = 0.0) -> HeightGrid:
    """The height grid of voxels (M, 3) m with point counts (M,) and clearance cells over the floor ``plane``.

    Parameters
    ----------
    points_map : NDArray[np.float64]
        Voxel centroids in ``map``, shape (M, 3), m.
    counts : NDArray[np.float64]
        Points behind each voxel, shape (M,).
    plane : FloorPlane
        The floor; heights are measured from it.
    s : GridSettings
    clearance : tuple, optional
        Fused clearance cells (:func:`~triscan.fusion.carving.merge_clearance`): centres (C, 3) m
        (x, y, lowest passage z, +inf where none passed) and their fields ``zmin``, ``n``, ``n_below``
        and, optionally, ``n_gap``.
    margin_m : float
        Extra border around the voxels' extent, m.

    Raises
    ------
    ValueError
        When the extent needs more than :data:`MAX_CELLS` cells.
    """
    r = plane.floor2map()
    rab = np.ascontiguousarray(r[:, :2])
    ab = np.dot(points_map, rab)  # np.dot: BLAS; `@` is slow for (M,3)@(3,2)
    h = points_map @ plane.normal + plane.offset_m
    cab = np.zeros((0, 2))
    ch = np.zeros(0)
    if clearance is not None and len(clearance[0]):
        passed = np.isfinite(clearance[0][:, 2])  # a cell of floor gaps alone: no ray passed
        c = clearance[0].copy()
        c[~passed, 2] = 0.0
        cab = np.dot(c, rab)
        ch = np.where(passed, c @ plane.normal + plane.offset_m, np.inf)
    if len(ab) + len(cab) == 0:
        raise ValueError("no floor: expected map points, got none")
    cell = s.cell_m
    # cells on a lattice fixed in the floor frame (edges at multiples of cell_m): two maps of the same
    # ground have the same cells, and a map that grows moves the origin by whole cells only (incremental
    # summaries keep their regions); the extent of hits and cells together, each part's own (no stacked copy)
    parts = [a for a in (ab, cab) if len(a)]
    lo_all = np.min(np.stack([col_min(a) for a in parts]), axis=0)
    hi_all = np.max(np.stack([col_max(a) for a in parts]), axis=0)
    origin = (np.floor((lo_all - margin_m) / cell) - 1) * cell
    top = hi_all + cell + margin_m
    shape = (int((top[0] - origin[0]) / cell) + 2, int((top[1] - origin[1]) / cell) + 2)
    if shape[0] * shape[1] > MAX_CELLS:
        raise ValueError(f"map too large for cell_m {cell} m: expected at most {MAX_CELLS} cells, "
                         f"got {shape[0]}x{shape[1]}")
    size = shape[0] * shape[1]
    ij, _, hit_max, hit_min, n_raised, n_below, n_floor = cell_evidence(
        np.ascontiguousarray(ab), np.ascontiguousarray(h), origin, cell, shape[1], size, s.raised_min_m, s.pit_min_m)
    pass_min = np.full(size, np.inf, dtype=np.float32)
    n_pass = np.zeros(size, dtype=np.int32)
    n_pass_below = np.zeros(size, dtype=np.int32)
    n_gap = np.zeros(size, dtype=np.int32)
    if clearance is not None and len(cab):
        # per column (a row broadcast over a two-wide array runs element by element): the same cells
        cflat = (np.floor((cab[:, 0] - origin[0]) / cell).astype(np.int64) * shape[1]
                 + np.floor((cab[:, 1] - origin[1]) / cell).astype(np.int64))
        np.minimum.at(pass_min, cflat, ch.astype(np.float32))
        n_pass = np.bincount(cflat, weights=clearance[1]["n"], minlength=size).astype(np.int32)
        n_pass_below = np.bincount(cflat, weights=clearance[1]["n_below"], minlength=size).astype(np.int32)
        if "n_gap" in clearance[1]:  # (fields written before floor gaps were counted have none)
            n_gap = np.bincount(cflat, weights=clearance[1]["n_gap"], minlength=size).astype(np.int32)
    state = np.zeros(size, dtype=np.uint8)
    is_raised = n_raised > 0
    is_pit = ~is_raised & ((n_below > 0) | (n_pass_below >= s.below_samples))
    is_floor = ~is_raised & ~is_pit & (n_floor > 0)
    is_clear = ~is_raised & ~is_pit & ~is_floor & (pass_min < s.raised_min_m)
    state[is_clear] = CellState.CLEAR
    state[is_floor] = CellState.FLOOR
    state[is_pit] = CellState.PIT
    state[is_raised] = CellState.RAISED

    def grid(a: NDArray) -> NDArray:
        return a.reshape(shape)

    return HeightGrid(
        origin=origin, cell_m=cell, shape=shape, hit_max=grid(hit_max), hit_min=grid(hit_min),
        n_floor=grid(n_floor), n_raised=grid(n_raised), n_below=grid(n_below), pass_min=grid(pass_min),
        n_pass=grid(n_pass), n_pass_below=grid(n_pass_below), n_gap=grid(n_gap), state=grid(state), ab=ab, h=h, ij=ij,
        counts=np.asarray(counts, dtype=np.float64), plane=plane, settings=s,
    )
