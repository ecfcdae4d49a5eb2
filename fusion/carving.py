"""Free space carved along the rays: what light crossing the scene proves empty.

A measured point was seen by the camera and lit by the laser, so the camera ray from the optical
centre to the point and the laser ray from the laser's exit to the point both crossed free space.
Every Profile (wire version 2) says where its rays started (``camera_origin_m``,
``laser_origin_m``); this module samples both rays of a subset of its points and keeps, per 2-D
floor cell, the **lowest height any ray passed at** (so whatever stands there is lower than that),
how many ray samples passed, and how many passed **below the floor plane** — a ray that goes under
the floor proves the floor absent where it went (a pit). Columns without a stripe carry no ray
and prove nothing: a missing line may be dark, grazing, shadowed or out of range.

Two choices keep this conservative and cheap:

- each ray is **truncated** before its end by ``margin_m`` plus ``margin_fraction`` of its length
  (the measured point's error lies along the camera ray; a floor point measured a little long
  must not carve below the floor), and samples start one step from the origin;
- rays are **sampled** every ``step_m`` (one cell) rather than traversed exactly: a sample skips
  a cell the ray only clips, and a sample's height is at least the ray's lowest in its cell, so
  sampling can only under-state free space, never over-state it. Points are decimated to one ray
  per ``ray_spacing_m`` (neighbouring columns 1 mm apart cross the same cells).

Per cell the evidence is 12 bytes (``zmin`` float32, ``n`` and ``n_below`` uint32) plus the
8-byte key; memory follows the cells rays crossed, not the points received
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

from triscan.fusion.atomic import atomic_write
from triscan.fusion.sparsecells import Field, SparseCells, pack_cells, unpack_cells
from triscan.fusion.voxelmap import CheckpointError

#: version of the clearance checkpoint layout
CHECKPOINT_VERSION = 1

#: the per-cell fields of the clearance evidence
CLEARANCE_FIELDS = {
    "zmin": Field(np.float32, "min", math.inf),
    "n": Field(np.uint32, "sum"),
    "n_below": Field(np.uint32, "sum"),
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
    """

    cell_m: float = 0.010
    step_m: float = 0.010
    ray_spacing_m: float = 0.010
    margin_m: float = 0.005
    margin_fraction: float = 0.01
    below_floor_m: float = 0.002
    max_ray_m: float = 1.5

    def __post_init__(self) -> None:
        for name in ("cell_m", "step_m", "ray_spacing_m", "max_ray_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a finite number > 0, got {v!r}")
        for name in ("margin_m", "margin_fraction", "below_floor_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected a finite number >= 0, got {v!r}")


def ray_ends(points: npt.NDArray[np.float64], spacing_m: float) -> npt.NDArray[np.int64]:
    """Indices (R,) of the points (N, 3) to carve rays to: one per ``spacing_m`` of path along them.

    A Profile's points run along its laser line, column by column; neighbours a millimetre apart
    cross the same cells, so one ray per ``spacing_m`` of arc length (and the last point) carves
    the same free space.
    """
    n = len(points)
    if n <= 2:
        return np.arange(n, dtype=np.int64)
    d = np.diff(points, axis=0)
    step = np.sqrt(np.einsum("ij,ij->i", d, d))
    arc = np.floor(np.concatenate([[0.0], np.cumsum(step)]) / spacing_m).astype(np.int64)
    keep = np.empty(n, dtype=bool)
    keep[0] = keep[-1] = True
    np.not_equal(arc[1:-1], arc[:-2], out=keep[1:-1])
    return np.flatnonzero(keep)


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
                s: CarveSettings) -> tuple[npt.NDArray[np.int64], dict[str, npt.NDArray]]:
    """Per-cell evidence of the rays from ``starts`` (R, 3) to ``ends`` (R, 3), all in metres.

    The rays are sampled as :func:`ray_samples` says. Returns cell keys (C,) (:func:`pack_cells`
    of ``floor(xy / cell_m)``) and per cell ``zmin`` (lowest sample, rounded up to 0.5 mm, so
    never below a sample's true height), ``n`` (samples) and ``n_below`` (samples below
    ``-below_floor_m``). One ``np.sort`` of int64 values that hold the cell (relative to the
    batch's corner) in the high bits and the quantised height in the low bits: each cell's run
    starts with its lowest sample.
    """
    o = np.asarray(starts, dtype=np.float64)
    d = np.asarray(ends, dtype=np.float64) - o
    length = np.sqrt(np.einsum("ij,ij->i", d, d))
    usable = length * (1.0 - s.margin_fraction) - s.margin_m
    usable[(length > s.max_ray_m) | ~np.isfinite(length)] = 0.0
    n = np.floor(usable / s.step_m).astype(np.int64)
    keep = n > 0
    empty = np.zeros(0, dtype=np.int64), {n: np.zeros(0, f.dtype) for n, f in CLEARANCE_FIELDS.items()}
    if not keep.any():
        return empty
    o, d, length, n = o[keep], d[keep], length[keep], n[keep]
    # cell bounds of the batch from the rays' ends (the samples lie between them)
    lo = np.floor(np.minimum(o[:, :2], o[:, :2] + d[:, :2]).min(axis=0) / s.cell_m).astype(np.int64)
    hi = np.floor(np.maximum(o[:, :2], o[:, :2] + d[:, :2]).max(axis=0) / s.cell_m).astype(np.int64)
    spanx, spany = (hi - lo + 1).tolist()
    if spanx * spany >= _LOCAL_MAX:
        raise ValueError(f"rays span {spanx} x {spany} cells: expected less than {_LOCAL_MAX} (check max_ray_m)")
    scale = np.array([1.0 / s.cell_m, 1.0 / s.cell_m, 1.0 / _Z_QUANTUM_M])
    unit = (d * (scale * s.step_m / length[:, None])).astype(np.float32)  # per step, in cells and z quanta
    base = ((o * scale) - [lo[0], lo[1], -_Z_BIAS]).astype(np.float32)
    k = np.arange(1, int(n.max()) + 1, dtype=np.float32)
    valid = k[None, :] <= n[:, None]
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
    zmin = ((packed[run] & _Z_MASK) - _Z_BIAS) * _Z_QUANTUM_M
    counts = np.diff(np.append(run, len(packed)))
    below_q = math.ceil(-s.below_floor_m / _Z_QUANTUM_M) + _Z_BIAS  # samples with zq < this are below
    below = np.searchsorted(packed, (uc << _Z_BITS) | below_q) - run
    cij = np.stack([uc // spany + lo[0], uc % spany + lo[1]], axis=1)
    return pack_cells(cij), {"zmin": zmin.astype(np.float32), "n": counts.astype(np.uint32),
                             "n_below": below.astype(np.uint32)}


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
        self._queue: list[tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]] = []
        self._queued = 0
        self.rays = 0
        self.samples = 0

    def carve(self, origins_map: npt.ArrayLike, points_map: npt.NDArray[np.float64]) -> int:
        """Queue the rays from each origin (O, 3) m to a decimated subset of ``points_map`` (N, 3) m.

        Returns
        -------
        int
            Rays queued.
        """
        pts = np.asarray(points_map, dtype=np.float64)
        o = np.asarray(origins_map, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0 or len(o) == 0:
            return 0
        ends = pts[ray_ends(pts, self.settings.ray_spacing_m)]
        self._queue.append((o, ends))
        n = len(o) * len(ends)
        self._queued += n
        if self._queued >= self.batch_rays:
            self.flush()
        return n

    def flush(self) -> None:
        """Carve every queued ray."""
        if not self._queue:
            return
        starts = np.concatenate([np.repeat(o, len(e), axis=0) for o, e in self._queue])
        ends = np.concatenate([np.tile(e, (len(o), 1)) for o, e in self._queue])
        self._queue, self._queued = [], 0
        keys, vals = carve_cells(starts, ends, self.settings)
        self.rays += len(ends)
        if len(keys):
            self.cells.insert(keys, vals)
            self.samples += int(vals["n"].sum())

    def __len__(self) -> int:
        self.flush()
        return len(self.cells)

    @property
    def nbytes(self) -> int:
        """Bytes held (queued rays included)."""
        return self.cells.nbytes + sum(o.nbytes + e.nbytes for o, e in self._queue)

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
            if int(data["version"]) != CHECKPOINT_VERSION:
                raise CheckpointError(path, f"expected clearance version {CHECKPOINT_VERSION}, "
                                            f"got {int(data['version'])}")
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
        centres, whose re-binning into the fused grid moves evidence by at most half a cell.
        """
        self.flush()
        keys = self.cells.keys()
        ij = unpack_cells(keys)
        c = np.empty((len(keys), 3))
        c[:, :2] = (ij + 0.5) * self.settings.cell_m
        vals = {name: self.cells.values(name) for name in CLEARANCE_FIELDS}
        c[:, 2] = vals["zmin"]
        if T is not None:
            c = c @ T[:3, :3].T + T[:3, 3]
        return c, vals


def merge_clearance(parts: list[tuple[npt.NDArray[np.float64], dict[str, npt.NDArray]]],
                    cell_m: float) -> tuple[npt.NDArray[np.float64], dict[str, npt.NDArray]]:
    """Merge placed clearance cells of several robots (:meth:`ClearanceGrid.placed`) on ``cell_m`` cells.

    Returns cell centres (M, 3) (x, y, lowest zmin) and the merged fields (min of ``zmin``, sums of
    the counts), in key order.
    """
    parts = [p for p in parts if len(p[0])]
    if not parts:
        return np.zeros((0, 3)), {name: np.zeros(0, f.dtype) for name, f in CLEARANCE_FIELDS.items()}
    c = np.concatenate([p[0] for p in parts])
    vals = {name: np.concatenate([p[1][name] for p in parts]) for name in CLEARANCE_FIELDS}
    ij = np.floor(c[:, :2] / cell_m).astype(np.int64)
    table = SparseCells(CLEARANCE_FIELDS)
    table.insert(pack_cells(ij), {**vals, "zmin": c[:, 2]})
    keys = table.keys()
    out = np.empty((len(keys), 3))
    out[:, :2] = (unpack_cells(keys) + 0.5) * cell_m
    merged = {name: table.values(name) for name in CLEARANCE_FIELDS}
    out[:, 2] = merged["zmin"]
    return out, merged
