"""Free space carved along the rays: what light crossing the scene proves empty.

A measured point was seen by the camera and lit by the laser, so the camera ray from the optical
centre to the point and the laser ray from the laser's exit to the point both crossed free space.
Every Profile (wire version 2) says where its rays started (``camera_origin_m``,
``laser_origin_m``); this module samples both rays of a subset of its points and keeps, per 2-D
floor cell, the **lowest height any ray passed at** (so whatever stands there is lower than that),
how many ray samples passed, and how many passed **below the floor plane** — a ray that goes under
the floor proves the floor absent where it went (a pit). Columns without a stripe carry no ray
and prove nothing by themselves: a missing line may be dark, grazing, shadowed or out of range.

One absence is counted apart, as weak evidence (``n_gap``, :func:`floor_gaps`): a **gap in a laser
line's floor**. Every point of a Profile lies in its laser plane, so its floor points lie on the
line where that plane meets the floor. Where the floor points of one Profile leave a gap along that
line — floor lit on both sides, in the same frame, at about the same range, and nothing above the
floor in the columns between — the laser crossed the floor plane in between and the camera saw no
floor there: typically the floor is missing (a hole whose near part
the camera cannot see into), but a dark patch or a shadow from the camera gives the same. The
summary uses it only where being wrong needs more robots, never fewer: to extend a pit that rays
already proved towards the floor seen around it (:mod:`triscan.fusion.pits`).

Two choices keep this conservative and cheap:

- each ray is **truncated** before its end by ``margin_m`` plus ``margin_fraction`` of its length
  (the measured point's error lies along the camera ray; a floor point measured a little long
  must not carve below the floor), and samples start one step from the origin;
- rays are **sampled** every ``step_m`` (one cell) rather than traversed exactly: a sample skips
  a cell the ray only clips, and a sample's height is at least the ray's lowest in its cell, so
  sampling can only under-state free space, never over-state it. Points are decimated to one ray
  per ``ray_spacing_m`` (neighbouring columns 1 mm apart cross the same cells).

Per cell the evidence is 16 bytes (``zmin`` float32, ``n``, ``n_below`` and ``n_gap`` uint32) plus
the 8-byte key; memory follows the cells rays crossed, not the points received
(:class:`~triscan.fusion.sparsecells.SparseCells`). Heights are ``map`` z (on a robot's map the
floor is level at z = 0; the summary measures them from the fitted floor plane).
"""

from __future__ import annotations

import math
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from triscan.fusion.carve_kernel import fan_rays, first_in_cubes, prepare_rays, reduce_samples
from triscan.fusion.columns import col_max, col_min
from triscan.fusion.sparsecells import Field, SparseCells, pack_cells, unpack_cells
from triscan.fusion.voxelmap import CheckpointError
from triscan.protocol.atomic import atomic_write
from triscan.protocol.geometry import transform_points

#: version of the clearance checkpoint layout (2: ``n_gap``; version 1 files are read with none)
CHECKPOINT_VERSION = 2

#: the per-cell fields of the clearance evidence
CLEARANCE_FIELDS = {
    "zmin": Field(np.float32, "min", math.inf),
    "n": Field(np.uint32, "sum"),
    "n_below": Field(np.uint32, "sum"),
    "n_gap": Field(np.uint32, "sum"),
}


@dataclass(frozen=True)
class CarveSettings:
    """How rays are carved. Lengths in metres.

    Attributes
    ----------
    cell_m : float
        Edge of the 2-D cells (the height grid's cell).
    step_m : float
        Spacing of the samples along a ray (default: one cell).
    ray_spacing_m : float
        Points closer than this (3-D grid) share one ray.
    margin_m, margin_fraction : float
        A ray stops ``margin_m + margin_fraction * length`` short of its point.
    below_floor_m : float
        A sample lower than ``-below_floor_m`` (map z) counts as below the floor.
    max_ray_m : float
        Rays longer than this are not carved (a wrong range would carve through real surfaces).
    floor_band_m : float
        Points within this of the floor plane are floor for :func:`floor_gaps`; higher ones stand
        in front of the floor, lower ones let the light through.
    gap_min_m : float
        Shorter gaps in a line's floor are not counted (an extractor drops a few columns with a
        speck or a glint: up to 12, a few millimetres of floor).
    gap_margin_m : float
        A gap's samples keep this far from the floor points that bound it (the floor points skipped
        by ``gap_stride`` lie closer: 640 columns across the view are under a millimetre apart
        within 0.6 m).
    gap_stride : int
        Every this many points of a line are looked at for gaps (a gap is centimetres; the cost
        is per point looked at).
    gap_step_m : float
        Spacing of a gap's samples along the line.
    """

    cell_m: float = 0.010
    step_m: float = 0.010
    ray_spacing_m: float = 0.010
    margin_m: float = 0.005
    margin_fraction: float = 0.01
    below_floor_m: float = 0.002
    max_ray_m: float = 1.5
    floor_band_m: float = 0.003
    gap_min_m: float = 0.015
    gap_margin_m: float = 0.005
    gap_step_m: float = 0.0025
    gap_stride: int = 4

    def __post_init__(self) -> None:
        for name in ("cell_m", "step_m", "ray_spacing_m", "max_ray_m", "floor_band_m", "gap_min_m", "gap_step_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a finite number > 0, got {v!r}")
        if not (isinstance(self.gap_stride, int) and self.gap_stride >= 1):
            raise ValueError(f"gap_stride: expected an integer >= 1, got {self.gap_stride!r}")
        for name in ("margin_m", "margin_fraction", "below_floor_m", "gap_margin_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected a finite number >= 0, got {v!r}")


def ray_ends(points: npt.NDArray[np.float64], spacing_m: float) -> npt.NDArray[np.int64]:
    """Indices (R,) of the points (N, 3) to carve rays to: one per ``spacing_m`` cube they fall in, ascending.

    A Profile's points run along its laser line, a millimetre apart: neighbours cross the same cells,
    and one ray per cube of the cell's size carves the same free space.
    """
    if len(points) <= 2:
        return np.arange(len(points), dtype=np.int64)
    q = np.floor(points / spacing_m).astype(np.int64)
    q -= col_min(q)
    span = col_max(q) + 1
    key = (q[:, 0] * span[1] + q[:, 1]) * span[2] + q[:, 2]
    _, first = np.unique(key, return_index=True)
    return np.sort(first)


def ray_samples(origins: npt.ArrayLike, ends: npt.NDArray[np.float64],
                s: CarveSettings) -> npt.NDArray[np.float64]:
    """Samples (S, 3) m of the free part of the rays from each origin (O, 3) to each end (R, 3).

    Sample k of a ray lies ``(k + 1) * step_m`` from its origin, up to the ray's length less the
    truncation margin; rays longer than ``max_ray_m`` give none.
    """
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 1, 3)
    d = (ends[None, :, :] - o).reshape(-1, 3)
    starts = np.broadcast_to(o, (o.shape[0], len(ends), 3)).reshape(-1, 3)
    length = np.sqrt(np.einsum("ij,ij->i", d, d))
    usable = length * (1.0 - s.margin_fraction) - s.margin_m
    usable[(length > s.max_ray_m) | ~np.isfinite(length)] = 0.0
    k_max = int(usable.max(initial=0.0) / s.step_m)
    if k_max <= 0:
        return np.zeros((0, 3))
    dist = np.arange(1, k_max + 1) * s.step_m
    valid = dist[None, :] <= usable[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = dist[None, :] / length[:, None]
    ray, k = np.nonzero(valid)
    return starts[ray] + d[ray] * t[ray, k][:, None]


#: quantum of the heights packed with the cell in one sort key (m)
_Z_QUANTUM_M = 0.0005
_Z_BITS = 22
_Z_BIAS = 1 << (_Z_BITS - 1)
_Z_MASK = (1 << _Z_BITS) - 1
_LOCAL_MAX = 1 << (62 - _Z_BITS)


def carve_cells(starts: npt.NDArray[np.float64], ends: npt.NDArray[np.float64],
                s: CarveSettings, begins: npt.NDArray[np.float64] | None = None, dense: bool = True
                ) -> tuple[npt.NDArray[np.int64], dict[str, npt.NDArray]]:
    """Per-cell evidence of the rays from ``starts`` (R, 3) to ``ends`` (R, 3), all in metres.

    The rays are sampled as :func:`ray_samples` says. Returns cell keys (C,) (:func:`pack_cells`
    of ``floor(xy / cell_m)``) and per cell ``zmin`` (lowest sample, rounded up to 0.5 mm, so
    never below a sample's true height), ``n`` (samples) and ``n_below`` (samples below
    ``-below_floor_m``). ``begins`` (R,) m: where each ray starts to be carved (from the origin
    when None). With ``dense`` (and a batch of at most ``_DENSE_MAX_CELLS`` cells), one compiled
    pass of the samples into per-cell counters (:func:`~triscan.fusion.carve_kernel.reduce_samples`);
    else one ``np.sort`` of int64 values that hold the cell (relative to the batch's corner) in the
    high bits and the quantised height in the low bits: each cell's run starts with its lowest
    sample. Both give the same cells and values.
    """
    o = np.ascontiguousarray(starts, dtype=np.float64)
    e = np.ascontiguousarray(ends, dtype=np.float64)
    b = np.zeros(len(o)) if begins is None else np.ascontiguousarray(begins, dtype=np.float64)
    # length, samples, the batch's cells, each ray's origin and step: compiled, numpy's arithmetic
    base, unit, first, n, lo, hi = prepare_rays(o, e, b, begins is not None, 1.0 - s.margin_fraction, s.margin_m,
                                                s.max_ray_m, s.step_m, s.cell_m, _Z_QUANTUM_M, _Z_BIAS)
    if not len(n):
        return np.zeros(0, dtype=np.int64), {k: np.zeros(0, f.dtype) for k, f in CLEARANCE_FIELDS.items()}
    spanx, spany = (hi - lo + 1).tolist()
    if spanx * spany >= _LOCAL_MAX:
        raise ValueError(f"rays span {spanx} x {spany} cells: expected less than {_LOCAL_MAX} (check max_ray_m)")
    below_q = math.ceil(-s.below_floor_m / _Z_QUANTUM_M) + _Z_BIAS  # samples with zq < this are below
    if dense and spanx * spany <= _DENSE_MAX_CELLS:  # one compiled pass into per-cell counters
        ok, uc, zq, counts, below = reduce_samples(base, unit, first, n, spanx, spany, _Z_MASK, below_q)
        if ok:
            return _cells_out(uc, zq, counts, below, lo, spany)
    # samples first+1 .. n of each ray: the grid is as wide as the longest carved part
    k = first[:, None].astype(np.float32) + np.arange(1, int((n - first).max()) + 1, dtype=np.float32)[None, :]
    valid = k <= n[:, None]
    fx = np.floor(base[:, 0:1] + unit[:, 0:1] * k)
    fy = np.floor(base[:, 1:2] + unit[:, 1:2] * k)
    fz = np.ceil(base[:, 2:3] + unit[:, 2:3] * k)
    local = (fx[valid].astype(np.int64) * spany + fy[valid].astype(np.int64)) << _Z_BITS
    packed = np.sort(local | np.clip(fz[valid], 0, _Z_MASK).astype(np.int64))
    cell = packed >> _Z_BITS
    first = np.empty(len(packed), dtype=bool)
    first[0] = True
    np.not_equal(cell[1:], cell[:-1], out=first[1:])
    run = np.flatnonzero(first)
    uc = cell[run]
    counts = np.diff(np.append(run, len(packed)))
    below = np.searchsorted(packed, (uc << _Z_BITS) | below_q) - run
    return _cells_out(uc, packed[run] & _Z_MASK, counts, below, lo, spany)


def _cells_out(uc: npt.NDArray[np.int64], zq: npt.NDArray[np.int64], counts: npt.NDArray[np.int64],
               below: npt.NDArray[np.int64], lo: npt.NDArray[np.int64], spany: int
               ) -> tuple[npt.NDArray[np.int64], dict[str, npt.NDArray]]:
    """:func:`carve_cells`' answer from the local cells (C,) ascending, their lowest height quanta and counts."""
    zmin = (zq - _Z_BIAS) * _Z_QUANTUM_M
    cij = np.stack([uc // spany + lo[0], uc % spany + lo[1]], axis=1)
    return pack_cells(cij), {"zmin": zmin.astype(np.float32), "n": counts.astype(np.uint32),
                             "n_below": below.astype(np.uint32), "n_gap": np.zeros(len(uc), np.uint32)}


#: batches whose cells are at most this many are reduced by :func:`~triscan.fusion.carve_kernel.reduce_samples`
#: (24 bytes of counters per cell: 96 MB at most; a robot's batch spans tens of thousands); larger ones by
#: one sort of the packed samples
_DENSE_MAX_CELLS = 4_000_000


def floor_gaps(points: list[npt.NDArray[np.float64]], s: CarveSettings) -> npt.NDArray[np.float64]:
    """Samples (S, 2) m (x, y on the floor plane z = 0) of the gaps in a batch of laser lines' floor.

    ``points[i]`` (N_i, 3) are Profile i's points in line order (the camera's columns), in a frame
    whose floor is the plane z = 0 (a robot's ``odom``). A Profile's floor points (within
    ``floor_band_m`` of the plane) all lie on the line where its laser plane meets the floor; two
    consecutive ones farther apart than ``gap_min_m``, with only points below the floor between
    them (the light went on through the floor plane) or none, bound a gap of that line. Anything
    above the floor between them (it stands in front of the floor, or its laser shadow is the gap)
    leaves no gap. Samples every ``gap_step_m`` keep ``gap_margin_m`` from the two floor points. Every
    ``gap_stride``-th point of a line is looked at. The whole batch in a few array operations (see
    the module docstring for what a gap proves).
    """
    if s.gap_stride > 1:  # neighbouring columns lie a millimetre apart: gaps of centimetres survive
        points = [p[:: s.gap_stride] for p in points]
    counts = np.array([len(p) for p in points], dtype=np.int64)
    if len(points) == 0 or counts.sum() < 2:
        return np.zeros((0, 2))
    pts = np.concatenate(points)
    z = pts[:, 2]
    keep = np.flatnonzero(z >= -s.floor_band_m)  # below the floor lets the light through
    if len(keep) < 2:
        return np.zeros((0, 2))
    floor = z[keep] <= s.floor_band_m
    step = np.diff(pts[keep, :2], axis=0)
    wide = floor[1:] & floor[:-1] & (np.einsum("ij,ij->i", step, step) > s.gap_min_m**2)
    pair = np.flatnonzero(wide)
    if len(pair):  # both ends on the same line
        ends = np.cumsum(counts)
        line = np.searchsorted(ends, keep[pair], side="right")
        pair = pair[line == np.searchsorted(ends, keep[pair + 1], side="right")]
    if len(pair) == 0:
        return np.zeros((0, 2))
    a, b = pts[keep[pair], :2], pts[keep[pair + 1], :2]
    length = np.sqrt(np.einsum("ij,ij->i", b - a, b - a))
    n = np.maximum(np.floor((length - 2 * s.gap_margin_m) / s.gap_step_m).astype(np.int64) + 1, 0)
    seg = np.repeat(np.arange(len(a)), n)
    k = np.arange(len(seg)) - np.repeat(np.cumsum(n) - n, n)
    t = (s.gap_margin_m + k * s.gap_step_m) / length[seg]  # from the gap's first floor point
    return a[seg] + (b - a)[seg] * t[:, None]


def gap_cells(samples: npt.NDArray[np.float64], s: CarveSettings
              ) -> tuple[npt.NDArray[np.int64], dict[str, npt.NDArray]]:
    """Cell keys (C,) and fields of the floor-gap samples (S, 2) m: ``n_gap`` counts, nothing passed."""
    ij = np.floor(samples / s.cell_m).astype(np.int64)
    keys, n = np.unique(pack_cells(ij), return_counts=True)
    return keys, {"zmin": np.full(len(keys), np.inf, np.float32), "n": np.zeros(len(keys), np.uint32),
                  "n_below": np.zeros(len(keys), np.uint32), "n_gap": n.astype(np.uint32)}


def batch_rays(origins: list[npt.NDArray[np.float64]], points: list[npt.NDArray[np.float64]],
               s: CarveSettings) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """The rays to carve for a batch of Profiles: starts (R, 3), ends (R, 3) and where each begins (R,), m.

    ``origins[i]`` (O, 3) are Profile i's ray origins (the same O for the batch), ``points[i]`` (N_i, 3)
    its points in line order. Per Profile, one ray end per ``ray_spacing_m`` cube (as :func:`ray_ends`),
    and each origin's fan thinned near the origin — for the whole batch in a few array operations
    (numpy's cost per call outweighs a single Profile's work).

    Near its origin a Profile's rays lie closer together than a cell: they cross the same cells, and
    carving all of them there only repeats samples. Ray ``j`` of a fan (in line order) whose index is
    divisible by ``m`` (a power of two) is carved from the distance where rays ``m`` apart are a cell
    apart, ``cell_m / (α·m)`` (α: the fan's mean angle between neighbouring rays); ray 0 from the
    origin. At any distance the rays carved there are about a cell apart, so the fan covers the same
    cells with about a third of the samples.
    """
    counts = np.array([len(p) for p in points], dtype=np.int64)
    pts = np.concatenate(points)
    first = first_in_cubes(pts, counts, float(s.ray_spacing_m))  # by Profile, then in line order
    rpid = np.repeat(np.arange(len(points)), counts)[first]
    n_rays = np.bincount(rpid, minlength=len(points))
    start = np.cumsum(n_rays) - n_rays
    o_all = np.ascontiguousarray(np.stack(origins), dtype=np.float64)  # (B, O, 3)
    head, tail = pts[first[start]], pts[first[start + np.maximum(n_rays - 1, 0)]]  # each fan's first and last ray
    alpha = np.empty(o_all.shape[:2])
    for k in range(o_all.shape[1]):  # per Profile (B values): numpy's arccos, as ever
        o = o_all[:, k, :]
        a, b = head - o, tail - o
        cos = np.einsum("ij,ij->i", a, b) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
        alpha[:, k] = np.arccos(np.clip(cos, -1.0, 1.0)) / np.maximum(n_rays - 1, 1)
    alpha[n_rays < 3] = 0.0  # too few rays to thin: carve them whole
    # per ray (O x R of them): compiled, the same values
    return fan_rays(pts, first, rpid, start, o_all, alpha, float(s.cell_m))


class ClearanceGrid:
    """One robot's free-space evidence on 2-D cells, in the frame its points were placed in.

    Rays are queued by :meth:`carve` and carved in batches (one sort for many Profiles: numpy's
    cost per call, not per sample, dominates a single Profile's few thousand samples); every read
    carves what is queued first.

    Parameters
    ----------
    settings : CarveSettings
    batch_rays : int
        Queued rays that trigger a carve.
    """

    def __init__(self, settings: CarveSettings | None = None, batch_rays: int = 4096) -> None:
        self.settings = settings or CarveSettings()
        self.cells = SparseCells(CLEARANCE_FIELDS)
        self.batch_rays = int(batch_rays)
        self._queue: list[tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], bool]] = []
        self._queued = 0
        self.rays = 0
        self.samples = 0
        self.gap_samples = 0

    def carve(self, origins_map: npt.ArrayLike, points_map: npt.NDArray[np.float64], gaps: bool = False) -> int:
        """Queue the rays from each origin (O, 3) m to the points (N, 3) m of one Profile (in line order).

        ``gaps``: count the gaps in the line's floor too (:func:`floor_gaps`; the frame's floor must
        be the plane z = 0).

        Returns
        -------
        int
            Points queued (their rays are decimated and carved at the next :meth:`flush`).
        """
        pts = np.asarray(points_map, dtype=np.float64)
        o = np.asarray(origins_map, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0 or len(o) == 0:
            return 0
        self._queue.append((o, pts, bool(gaps)))
        self._queued += len(pts) * len(o) // 8  # about one ray per eight points survives decimation
        if self._queued >= self.batch_rays:
            self.flush()
        return len(pts)

    def flush(self) -> None:
        """Carve every queued Profile's rays: all Profiles of the batch decimated and carved in one go."""
        if not self._queue:
            return
        queue, self._queue, self._queued = self._queue, [], 0
        by_origins: dict[int, list[tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]]] = {}
        for o, pts, _ in queue:
            by_origins.setdefault(len(o), []).append((o, pts))
        for group in by_origins.values():
            starts, ends, begins = batch_rays([g[0] for g in group], [g[1] for g in group], self.settings)
            keys, vals = carve_cells(starts, ends, self.settings, begins)
            self.rays += len(ends)
            if len(keys):
                self.cells.insert(keys, vals)
                self.samples += int(vals["n"].sum())
        lines = [pts for _, pts, gaps in queue if gaps]
        if lines:
            gaps = floor_gaps(lines, self.settings)
            if len(gaps):
                self.cells.insert(*gap_cells(gaps, self.settings))
                self.gap_samples += len(gaps)

    def __len__(self) -> int:
        self.flush()
        return len(self.cells)

    @property
    def nbytes(self) -> int:
        """Bytes held (queued rays included)."""
        return self.cells.nbytes + sum(o.nbytes + p.nbytes for o, p, _ in self._queue)

    def to_npz(self, path: str | os.PathLike[str]) -> Path:
        """Write the cells to a checkpoint file atomically (uncompressed ``.npz``)."""
        self.flush()
        arrays = {**self.cells.arrays(), "version": np.array(CHECKPOINT_VERSION), "cell_m": np.array(
            self.settings.cell_m), "rays": np.array(self.rays), "samples": np.array(self.samples)}
        with atomic_write(path) as f:
            np.savez(f, allow_pickle=False, **arrays)
        return Path(path)

    @classmethod
    def from_npz(cls, path: str | os.PathLike[str], settings: CarveSettings | None = None) -> ClearanceGrid:
        """Read what :meth:`to_npz` wrote.

        Raises
        ------
        CheckpointError
            Naming the file, when it is missing, damaged, of another version or cell size.
        """
        grid = cls(settings)
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
            version = int(data["version"])
            if version not in (1, CHECKPOINT_VERSION):
                raise CheckpointError(path, f"expected clearance version 1 to {CHECKPOINT_VERSION}, "
                                            f"got {version}")
            if version == 1:  # before floor gaps were counted: none
                data["n_gap"] = np.zeros(len(data["keys"]), np.uint32)
            if abs(float(data["cell_m"]) - grid.settings.cell_m) > 1e-12:
                raise CheckpointError(path, f"cell size {float(data['cell_m'])} m differs from "
                                            f"{grid.settings.cell_m} m")
            grid.cells.load(data)
            grid.rays, grid.samples = int(data["rays"]), int(data["samples"])
        except CheckpointError:
            raise
        except FileNotFoundError:
            raise CheckpointError(path, "no such file") from None
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            raise CheckpointError(path, f"not a readable clearance checkpoint ({exc})") from None
        return grid

    def placed(self, T: npt.NDArray[np.float64] | None = None
               ) -> tuple[npt.NDArray[np.float64], dict[str, npt.NDArray]]:
        """The cells under the transform ``T`` (4, 4): centres (M, 3) m (x, y, zmin) and the fields.

        ``T`` is a robot's correction (``odom_map2map``); its rotation is applied to the cell
        centres, whose re-binning into the fused grid moves evidence by at most half a cell. A cell
        no ray passed (only floor gaps) keeps z = +inf: it is placed as if at the floor.
        """
        keys, vals = self.raw()
        return place_cells(keys, vals, self.settings.cell_m, T)

    def raw(self) -> tuple[npt.NDArray[np.int64], dict[str, npt.NDArray]]:
        """The cells as the robot's odometry placed them: keys (M,) (:func:`pack_cells`) and the fields (copies)."""
        self.flush()
        return self.cells.keys(), {name: self.cells.values(name) for name in CLEARANCE_FIELDS}


def place_cells(keys: npt.NDArray[np.int64], vals: dict[str, npt.NDArray], cell_m: float,
                T: npt.NDArray[np.float64] | None = None) -> tuple[npt.NDArray[np.float64], dict[str, npt.NDArray]]:
    """Cells (keys (M,) of ``cell_m`` cells and their fields) under the transform ``T`` (4, 4): centres
    (M, 3) m (x, y, zmin) and the fields (:meth:`ClearanceGrid.placed`)."""
    c = np.empty((len(keys), 3))
    _cell_centres(keys, cell_m, c)
    passed = np.isfinite(vals["zmin"])
    c[:, 2] = np.where(passed, vals["zmin"], 0.0)
    if T is not None:
        c = transform_points(T, c)
    c[~passed, 2] = np.inf
    return c, vals


def _cell_centres(keys: npt.NDArray[np.int64], cell_m: float, out: npt.NDArray[np.float64]) -> None:
    """Write the x, y centres of cells ``keys`` (M,) of ``cell_m`` into ``out[:, :2]`` (M, >= 2), m; per
    column (numpy 2.4 runs (M, 2) arrays element by element)."""
    ij = unpack_cells(keys)
    for k in range(2):
        out[:, k] = (ij[:, k] + 0.5) * cell_m


def merge_clearance(parts: list[tuple[npt.NDArray[np.float64], dict[str, npt.NDArray]]],
                    cell_m: float) -> tuple[npt.NDArray[np.float64], dict[str, npt.NDArray]]:
    """Merge placed clearance cells of several robots (:meth:`ClearanceGrid.placed`) on ``cell_m`` cells.

    Returns cell centres (M, 3) (x, y, lowest zmin: +inf where no ray passed) and the merged fields
    (min of ``zmin``, sums of the counts), in key order.
    """
    parts = [p for p in parts if len(p[0])]
    if not parts:
        return np.zeros((0, 3)), {name: np.zeros(0, f.dtype) for name, f in CLEARANCE_FIELDS.items()}
    c = np.concatenate([p[0] for p in parts])
    vals = {name: np.concatenate([p[1][name] for p in parts]) for name in CLEARANCE_FIELDS}
    ij = np.empty((len(c), 2), np.int64)
    for k in range(2):  # per column (see place_cells)
        ij[:, k] = np.floor(c[:, k] / cell_m)
    table = SparseCells(CLEARANCE_FIELDS)
    table.insert(pack_cells(ij), {**vals, "zmin": c[:, 2]})
    keys = table.keys()
    out = np.empty((len(keys), 3))
    _cell_centres(keys, cell_m, out)
    merged = {name: table.values(name) for name in CLEARANCE_FIELDS}
    out[:, 2] = merged["zmin"]
    return out, merged
