"""Bounded-memory sparse voxel map: the fused cloud of every robot, one entry per occupied voxel.

Each occupied voxel keeps the sum of the points that fell in it (so their mean), how many
points fell in it, which robots saw it (a ``uint64`` bit mask, bit ``r`` for robot index ``r``)
and, when intensities are given, their mean. Memory grows with the number of OCCUPIED voxels,
never with the number of points received: a robot that keeps scanning the same surface only
increments counts.

Storage is sparse and flat: voxel indices ``(i, j, k) = floor(p / voxel_m)`` are packed into one
``int64`` key (21 bits per axis, so ±1,048,575 voxels per axis: ±5.2 km at 5 mm). The map holds
key-sorted arrays; a batch is reduced with one sort (``argsort`` + ``reduceat``), its voxels
already in the map are found with ``searchsorted`` and updated in place, and its new voxels are
appended to a pending list that is merged into the sorted arrays lazily — when the pending part
grows past a fraction of the map, or when the map is read. Merges copy the map, so their cost is
amortised over many inserts.

The class is not thread-safe: a service that inserts from one thread and reads from another
holds a lock around both.
"""

from __future__ import annotations

import logging
import math
import os
import zipfile
from pathlib import Path

import numpy as np
import numpy.typing as npt

from triscan.fusion.summary_kernel import sum_sorted
from triscan.protocol.atomic import atomic_write
from triscan.protocol.checks import check_points
from triscan.protocol.errors import TriscanError

log = logging.getLogger(__name__)

#: bits per axis in a packed voxel key
KEY_BITS = 21
_KEY_BIAS = 1 << (KEY_BITS - 1)
_KEY_MASK = (1 << KEY_BITS) - 1
#: largest voxel index magnitude per axis a key can hold
MAX_VOXEL_INDEX = _KEY_BIAS - 1
#: version of the checkpoint layout written by :meth:`VoxelMap.to_npz`
CHECKPOINT_VERSION = 1
_Batch = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]
#: pending voxels below this are never merged early (merging tiny pieces costs more than it saves)
_MERGE_MIN = 1 << 16
#: points held back by :meth:`VoxelMap.insert` before they are reduced to voxels in one go: a
#: 640-point Profile's reduction is mostly fixed cost (sorts, reductions, a search of the sorted
#: part), so a batch of several costs little more than one (every read reduces what is held first)
_RAW_BATCH = 8192


class CheckpointError(TriscanError):
    """A map checkpoint could not be read: missing, truncated, corrupt or of another version.

    Attributes
    ----------
    path : pathlib.Path
        The checkpoint file.
    """

    def __init__(self, path: str | os.PathLike[str], reason: str) -> None:
        self.path = Path(path)
        super().__init__(f"map checkpoint {self.path}: {reason}")


def pack_keys(indices: npt.ArrayLike) -> npt.NDArray[np.int64]:
    """Pack integer voxel indices into sortable ``int64`` keys.

    Parameters
    ----------
    indices : array_like, shape (N, 3), int
        Voxel indices ``(i, j, k)``, each within ``±MAX_VOXEL_INDEX``.

    Returns
    -------
    numpy.ndarray, shape (N,), int64
        Keys; sorting them sorts by ``i``, then ``j``, then ``k``.

    Raises
    ------
    ValueError
        If the shape is wrong or an index does not fit in ``KEY_BITS`` bits.
    """
    ijk = np.asarray(indices)
    if ijk.ndim != 2 or ijk.shape[1] != 3:
        raise ValueError(f"expected voxel indices of shape (N, 3), got {ijk.shape}")
    ijk = ijk.astype(np.int64, copy=False)
    if ijk.size and (ijk.min() < -MAX_VOXEL_INDEX or ijk.max() > MAX_VOXEL_INDEX):
        raise ValueError(
            f"expected voxel indices within ±{MAX_VOXEL_INDEX}, "
            f"got range [{ijk.min()}, {ijk.max()}]"
        )
    b = ijk + _KEY_BIAS
    return (b[:, 0] << (2 * KEY_BITS)) | (b[:, 1] << KEY_BITS) | b[:, 2]


def unpack_keys(keys: npt.ArrayLike) -> npt.NDArray[np.int64]:
    """Inverse of :func:`pack_keys`.

    Parameters
    ----------
    keys : array_like, shape (N,), int64
        Packed keys.

    Returns
    -------
    numpy.ndarray, shape (N, 3), int64
        Voxel indices ``(i, j, k)``.
    """
    k = np.asarray(keys, dtype=np.int64).reshape(-1)
    out = np.empty((k.size, 3), dtype=np.int64)
    out[:, 0] = (k >> (2 * KEY_BITS)) & _KEY_MASK
    out[:, 1] = (k >> KEY_BITS) & _KEY_MASK
    out[:, 2] = k & _KEY_MASK
    out -= _KEY_BIAS
    return out


class VoxelMap:
    """Sparse voxel accumulator of map-frame points from up to ``max_robots`` robots.

    Parameters
    ----------
    voxel_m : float
        Edge length of a voxel, m (default 5 mm).
    max_robots : int
        Number of distinct robot indices, 1..64 (one bit each in a ``uint64`` mask).

    Notes
    -----
    Memory per occupied voxel: 8 B key + 24 B point sum + 4 B count + 8 B robot mask = 44 B,
    plus 12 B (intensity sum and count) once intensities have been inserted. ``nbytes`` reports
    the arrays actually held, pending part included.
    """

    def __init__(self, voxel_m: float = 0.005, max_robots: int = 64) -> None:
        voxel_m = float(voxel_m)
        if not np.isfinite(voxel_m) or voxel_m <= 0.0:
            raise ValueError(f"expected voxel_m > 0 (m), got {voxel_m}")
        if not 1 <= int(max_robots) <= 64:
            raise ValueError(f"expected max_robots in 1..64, got {max_robots}")
        self.voxel_m = voxel_m
        self.max_robots = int(max_robots)
        self._robot_ids: list[str] = []
        # sorted, merged part
        self._keys = np.empty(0, dtype=np.int64)
        self._sums = np.empty((0, 3), dtype=np.float64)
        self._counts = np.empty(0, dtype=np.uint32)
        self._masks = np.empty(0, dtype=np.uint64)
        self._isums: npt.NDArray[np.float64] | None = None
        self._icounts: npt.NDArray[np.uint32] | None = None
        # pending part: (keys, sums, counts, masks, isums | None, icounts | None) per batch;
        # keys unique within a batch and absent from the sorted part, but possibly repeated
        # across batches
        self._pending: list[_Batch] = []
        self._pending_n = 0
        # raw part: (points (N, 3), robot index or (N,) indices, intensity (N,) | None) per insert,
        # validated but not yet reduced to voxels
        self._raw: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]] = []
        self._raw_n = 0
        self.points_inserted = 0
        self.points_rejected = 0

    # ------------------------------------------------------------------ robots
    @property
    def robot_ids(self) -> list[str]:
        """Robot ids in index order, as registered with :meth:`robot_index`."""
        return list(self._robot_ids)

    def robot_index(self, robot_id: str) -> int:
        """Index (mask bit) of ``robot_id``, registering it on first use.

        Raises
        ------
        ValueError
            If ``max_robots`` robots are already registered.
        """
        try:
            return self._robot_ids.index(robot_id)
        except ValueError:
            pass
        if len(self._robot_ids) >= self.max_robots:
            raise ValueError(
                f"expected at most {self.max_robots} robots, got a new one: {robot_id!r}"
            )
        self._robot_ids.append(robot_id)
        return len(self._robot_ids) - 1

    # ------------------------------------------------------------------ insert
    def insert(
        self,
        points_map: npt.ArrayLike,
        robot_index: int | npt.ArrayLike,
        intensity: npt.ArrayLike | None = None,
    ) -> int:
        """Accumulate map-frame points into their voxels.

        Parameters
        ----------
        points_map : array_like, shape (N, 3), float
            Points in the ``map`` frame, m. Rows with a non-finite coordinate are skipped
            (profiles mark columns without a stripe that way) and counted in
            ``points_rejected``.
        robot_index : int or array_like, shape (N,), int
            The robot that measured the points (one for all, or one per point), 0..max_robots-1.
        intensity : array_like, shape (N,), float, optional
            Per-point intensity (any unit, e.g. stripe peak grey level); averaged per voxel.

        Returns
        -------
        int
            Number of points accumulated.

        Raises
        ------
        ValueError
            On a wrong shape, a robot index out of range, or a point beyond the key range.
        """
        pts = check_points(points_map, "points_map", finite=False)  # non-finite rows: dropped and counted below
        n = pts.shape[0]
        if isinstance(robot_index, (int, np.integer)) and not isinstance(robot_index, bool):
            # one robot for all points (the fusion's case, once per Profile): checked without arrays
            if not 0 <= int(robot_index) < self.max_robots:
                raise ValueError(
                    f"expected robot_index in 0..{self.max_robots - 1}, got range [{robot_index}, {robot_index}]"
                )
            robots = np.asarray(int(robot_index))
        else:
            robots = np.asarray(robot_index)
            if robots.ndim not in (0, 1) or (robots.ndim == 1 and robots.shape[0] != n):
                raise ValueError(f"expected robot_index an int or of shape ({n},), got {robots.shape}")
            if not np.issubdtype(robots.dtype, np.integer):
                raise ValueError(f"expected an integer robot_index, got dtype {robots.dtype}")
            if robots.size and (robots.min() < 0 or robots.max() >= self.max_robots):
                raise ValueError(
                    f"expected robot_index in 0..{self.max_robots - 1}, "
                    f"got range [{robots.min()}, {robots.max()}]"
                )
        inten = None
        if intensity is not None:
            inten = np.asarray(intensity, dtype=np.float64)
            if inten.shape != (n,):
                raise ValueError(f"expected intensity of shape ({n},), got {inten.shape}")
        if n == 0:
            return 0

        pmin, pmax = float(pts.min()), float(pts.max())
        if not (math.isfinite(pmin) and math.isfinite(pmax)):  # the extremes are finite only when all are
            good = np.isfinite(pts).all(axis=1)
            self.points_rejected += int(n - good.sum())
            pts = pts[good]
            if robots.ndim == 1:
                robots = robots[good]
            if inten is not None:
                inten = inten[good]
            n = pts.shape[0]
            if n == 0:
                return 0
            pmin, pmax = float(pts.min()), float(pts.max())

        lo, hi = math.floor(pmin / self.voxel_m), math.floor(pmax / self.voxel_m)
        if lo < -MAX_VOXEL_INDEX or hi > MAX_VOXEL_INDEX:
            lim = MAX_VOXEL_INDEX * self.voxel_m
            raise ValueError(
                f"expected points within ±{lim:.1f} m of the map origin, "
                f"got coordinates in [{pmin:.1f}, {pmax:.1f}] m"
            )
        # held until the batch is reduced: copies of what the caller may reuse
        self._raw.append((pts.copy() if np.may_share_memory(pts, points_map) else pts, robots.copy(),
                          None if inten is None else inten.copy() if np.may_share_memory(inten, intensity) else inten))
        self._raw_n += n
        self.points_inserted += n
        if self._raw_n >= _RAW_BATCH:
            self._absorb()
        return n

    def _absorb(self) -> None:
        """Reduce the points held back by :meth:`insert` to voxels, in one batch."""
        if not self._raw:
            return
        raw, self._raw, self._raw_n = self._raw, [], 0
        pts = np.concatenate([r[0] for r in raw]) if len(raw) > 1 else raw[0][0]
        n = pts.shape[0]
        if all(r[1].ndim == 0 for r in raw) and len({int(r[1]) for r in raw}) == 1:
            robots = raw[0][1]
        else:
            robots = np.concatenate([np.broadcast_to(r[1], (len(r[0]),)) for r in raw])
        inten = None
        if any(r[2] is not None for r in raw):
            inten = np.concatenate([r[2] if r[2] is not None else np.full(len(r[0]), np.nan) for r in raw])
        ijk = np.floor(pts / self.voxel_m)
        b = ijk.astype(np.int64) + _KEY_BIAS
        keys = (b[:, 0] << (2 * KEY_BITS)) | (b[:, 1] << KEY_BITS) | b[:, 2]

        # reduce the batch to unique voxels
        order = np.argsort(keys)
        sk = keys[order]
        first = np.empty(n, dtype=bool)
        first[0] = True
        np.not_equal(sk[1:], sk[:-1], out=first[1:])
        starts = np.flatnonzero(first)
        ukeys = sk[starts]
        usums = sum_sorted(np.ascontiguousarray(pts, dtype=np.float64), order, starts)  # reduceat's sums, compiled
        ucounts = np.diff(np.append(starts, n)).astype(np.uint32)
        if robots.ndim == 0:
            umasks = np.full(ukeys.size, np.uint64(1) << np.uint64(int(robots)), dtype=np.uint64)
        else:
            bits = np.left_shift(np.uint64(1), robots.astype(np.uint64))
            umasks = np.bitwise_or.reduceat(bits[order], starts)
        uisums = uicounts = None
        if inten is not None:
            finite = np.isfinite(inten)
            uisums = sum_sorted(np.where(finite, inten, 0.0)[:, None], order, starts)[:, 0]
            uicounts = np.add.reduceat(finite[order].astype(np.uint32), starts)
            if self._isums is None:
                self._isums = np.zeros(self._keys.size, dtype=np.float64)
                self._icounts = np.zeros(self._keys.size, dtype=np.uint32)

        # voxels already in the sorted part: update in place (ukeys unique -> no collisions)
        m = self._keys.size
        if m:
            pos = np.searchsorted(self._keys, ukeys)
            hit = pos < m
            hit[hit] = self._keys[pos[hit]] == ukeys[hit]
            if hit.any():
                p = pos[hit]
                self._sums[p] += usums[hit]
                self._counts[p] += ucounts[hit]
                self._masks[p] |= umasks[hit]
                if uisums is not None and uicounts is not None:
                    assert self._isums is not None and self._icounts is not None
                    self._isums[p] += uisums[hit]
                    self._icounts[p] += uicounts[hit]
                new = ~hit
                if not new.any():
                    return
                ukeys, usums, ucounts, umasks = ukeys[new], usums[new], ucounts[new], umasks[new]
                if uisums is not None and uicounts is not None:
                    uisums, uicounts = uisums[new], uicounts[new]
        self._pending.append((ukeys, usums, ucounts, umasks, uisums, uicounts))
        self._pending_n += ukeys.size
        if self._pending_n > max(_MERGE_MIN, m // 2):
            self._merge()

    def _merge(self) -> None:
        """Fold the held-back points and the pending voxels into the sorted arrays."""
        self._absorb()
        if not self._pending:
            return
        with_i = self._isums is not None
        pk = np.concatenate([p[0] for p in self._pending])
        ps = np.concatenate([p[1] for p in self._pending])
        pc = np.concatenate([p[2] for p in self._pending])
        pm = np.concatenate([p[3] for p in self._pending])
        if with_i:
            pis = np.concatenate(
                [p[4] if p[4] is not None else np.zeros(p[0].size) for p in self._pending]
            )
            pic = np.concatenate(
                [
                    p[5] if p[5] is not None else np.zeros(p[0].size, dtype=np.uint32)
                    for p in self._pending
                ]
            )
        self._pending = []
        self._pending_n = 0
        # the same new voxel may have arrived in several batches
        order = np.argsort(pk)
        sk = pk[order]
        first = np.empty(sk.size, dtype=bool)
        first[0] = True
        np.not_equal(sk[1:], sk[:-1], out=first[1:])
        starts = np.flatnonzero(first)
        nk = sk[starts]
        if starts.size == sk.size:
            ns, nc, nm = ps[order], pc[order], pm[order]
            if with_i:
                nis, nic = pis[order], pic[order]
        else:
            ns = np.add.reduceat(ps[order], starts, axis=0)
            nc = np.add.reduceat(pc[order], starts).astype(np.uint32)
            nm = np.bitwise_or.reduceat(pm[order], starts)
            if with_i:
                nis = np.add.reduceat(pis[order], starts)
                nic = np.add.reduceat(pic[order], starts).astype(np.uint32)
        # pending keys are absent from the sorted part: a stable insert keeps it sorted
        at = np.searchsorted(self._keys, nk)
        self._keys = np.insert(self._keys, at, nk)
        self._sums = np.insert(self._sums, at, ns, axis=0)
        self._counts = np.insert(self._counts, at, nc)
        self._masks = np.insert(self._masks, at, nm)
        if with_i:
            assert self._isums is not None and self._icounts is not None
            self._isums = np.insert(self._isums, at, nis)
            self._icounts = np.insert(self._icounts, at, nic)

    # ------------------------------------------------------------------ read
    def __len__(self) -> int:
        """Number of occupied voxels."""
        self._merge()
        return int(self._keys.size)

    @property
    def nbytes(self) -> int:
        """Bytes held by the map's arrays (sorted and pending parts)."""
        total = self._keys.nbytes + self._sums.nbytes + self._counts.nbytes + self._masks.nbytes
        if self._isums is not None and self._icounts is not None:
            total += self._isums.nbytes + self._icounts.nbytes
        for p in self._pending:
            total += sum(a.nbytes for a in p if a is not None)
        for r in self._raw:
            total += sum(a.nbytes for a in r if a is not None)
        return int(total)

    def keys(self) -> npt.NDArray[np.int64]:
        """Packed voxel keys, shape (M,), int64, sorted; the order of every other accessor."""
        self._merge()
        return self._keys.copy()

    def voxel_indices(self) -> npt.NDArray[np.int64]:
        """Voxel indices ``(i, j, k)``, shape (M, 3), int64; voxel ``i`` spans
        ``[i * voxel_m, (i + 1) * voxel_m)`` on its axis."""
        self._merge()
        return unpack_keys(self._keys)

    def centroids(self) -> npt.NDArray[np.float64]:
        """Mean of the points in each voxel, shape (M, 3), m, ``map`` frame."""
        self._merge()
        out = np.empty_like(self._sums)
        for k in range(3):  # per column: numpy 2.4 broadcasts (M, 1) over (M, 3) element by element
            np.divide(self._sums[:, k], self._counts, out=out[:, k])
        return out

    def counts(self) -> npt.NDArray[np.uint32]:
        """Points accumulated per voxel, shape (M,), uint32."""
        self._merge()
        return self._counts.copy()

    def robot_masks(self) -> npt.NDArray[np.uint64]:
        """Robots that saw each voxel, shape (M,), uint64: bit ``r`` set for robot index ``r``."""
        self._merge()
        return self._masks.copy()

    def seen_by(self, robot_index: int) -> npt.NDArray[np.bool_]:
        """Whether robot ``robot_index`` saw each voxel, shape (M,), bool."""
        if not 0 <= int(robot_index) < self.max_robots:
            raise ValueError(f"expected robot_index in 0..{self.max_robots - 1}, got {robot_index}")
        self._merge()
        bit = np.uint64(1) << np.uint64(int(robot_index))
        return (self._masks & bit) != 0

    def robots_per_voxel(self) -> npt.NDArray[np.uint8]:
        """How many distinct robots saw each voxel, shape (M,), uint8."""
        self._merge()
        return np.bitwise_count(self._masks).astype(np.uint8)

    def mean_intensity(self) -> npt.NDArray[np.float64]:
        """Mean intensity per voxel, shape (M,); NaN where no intensity was inserted."""
        self._merge()
        if self._isums is None or self._icounts is None:
            return np.full(self._keys.size, np.nan)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self._icounts > 0, self._isums / self._icounts, np.nan)

    # ------------------------------------------------------------------ checkpoints
    def to_npz(self, path: str | os.PathLike[str]) -> Path:
        """Write a checkpoint atomically: a temporary file in the same folder, then a rename.

        A reader never sees a half-written checkpoint: it finds the previous one or the new one.

        Returns
        -------
        pathlib.Path
            The checkpoint path written.
        """
        self._merge()
        path = Path(path)
        arrays: dict[str, np.ndarray] = {
            "version": np.array(CHECKPOINT_VERSION, dtype=np.int64),
            "voxel_m": np.array(self.voxel_m),
            "max_robots": np.array(self.max_robots, dtype=np.int64),
            "robot_ids": np.array(self._robot_ids, dtype=np.str_).reshape(-1),
            "points_inserted": np.array(self.points_inserted, dtype=np.int64),
            "points_rejected": np.array(self.points_rejected, dtype=np.int64),
            "keys": self._keys,
            "sums": self._sums,
            "counts": self._counts,
            "masks": self._masks,
        }
        if self._isums is not None and self._icounts is not None:
            arrays["isums"] = self._isums
            arrays["icounts"] = self._icounts
        with atomic_write(path) as f:
            np.savez(f, allow_pickle=False, **arrays)
        log.debug("checkpoint %s: %d voxels, %d B", path, self._keys.size, path.stat().st_size)
        return path

    @classmethod
    def from_npz(cls, path: str | os.PathLike[str]) -> VoxelMap:
        """Restore a map from a checkpoint written by :meth:`to_npz`.

        Raises
        ------
        CheckpointError
            If the file is missing, truncated, corrupt, of another version or inconsistent.
        """
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {name: z[name] for name in z.files}
        except FileNotFoundError:
            raise CheckpointError(path, "no such file") from None
        except (zipfile.BadZipFile, OSError, EOFError, ValueError, KeyError) as exc:
            raise CheckpointError(path, f"not a readable checkpoint ({exc})") from exc
        required = {"version", "voxel_m", "max_robots", "robot_ids", "keys", "sums", "counts",
                    "masks"}
        missing = required - data.keys()
        if missing:
            raise CheckpointError(path, f"missing arrays {sorted(missing)}")
        version = int(data["version"])
        if version != CHECKPOINT_VERSION:
            raise CheckpointError(
                path, f"expected checkpoint version {CHECKPOINT_VERSION}, got {version}"
            )
        try:
            vmap = cls(float(data["voxel_m"]), int(data["max_robots"]))
        except ValueError as exc:
            raise CheckpointError(path, str(exc)) from exc
        keys, sums, counts, masks = data["keys"], data["sums"], data["counts"], data["masks"]
        m = keys.shape[0] if keys.ndim == 1 else -1
        if (
            m < 0
            or keys.dtype != np.int64
            or sums.shape != (m, 3)
            or counts.shape != (m,)
            or masks.shape != (m,)
            or masks.dtype != np.uint64
        ):
            raise CheckpointError(
                path,
                f"inconsistent arrays: keys {keys.shape}, sums {sums.shape}, "
                f"counts {counts.shape}, masks {masks.shape}",
            )
        if m > 1 and not (keys[1:] > keys[:-1]).all():
            raise CheckpointError(path, "voxel keys are not strictly increasing")
        if m and counts.min() == 0:
            raise CheckpointError(path, "a voxel has a zero count")
        vmap._keys = keys.astype(np.int64)
        vmap._sums = sums.astype(np.float64)
        vmap._counts = counts.astype(np.uint32)
        vmap._masks = masks.astype(np.uint64)
        if "isums" in data:
            if data["isums"].shape != (m,) or data.get("icounts", np.empty(0)).shape != (m,):
                raise CheckpointError(path, "intensity arrays do not match the voxels")
            vmap._isums = data["isums"].astype(np.float64)
            vmap._icounts = data["icounts"].astype(np.uint32)
        ids = [str(s) for s in data["robot_ids"].reshape(-1)]
        if len(ids) > vmap.max_robots:
            raise CheckpointError(path, f"{len(ids)} robot ids for max_robots {vmap.max_robots}")
        vmap._robot_ids = ids
        vmap.points_inserted = int(data.get("points_inserted", 0))
        vmap.points_rejected = int(data.get("points_rejected", 0))
        return vmap
