"""Which robots saw each voxel of the fused map: a sparse membership, for any number of robots.

Voxel ``v`` of a merged map was seen by the robots ``robot[offsets[v]:offsets[v + 1]]`` (CSR
layout): their indices (``Fuser.robot_ids`` order), ascending and unique. The merge of the
robots' maps (:func:`triscan.fusion.fuser.merge_voxels`) builds it in the sort it already does
(:meth:`VoxelRobots.from_sorted_rows`).

Memory follows what was seen, not the fleet's size: 8 bytes per voxel (its offset) plus 4 bytes
per (voxel, robot) pair — 12 bytes for a voxel one robot saw, 20 for one three robots saw. A
``uint64`` bit mask was 8 bytes per voxel whatever saw it, and stopped at 64 robots.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
import numpy.typing as npt


class VoxelRobots:
    """The robots that saw each of M voxels, as CSR arrays.

    Parameters
    ----------
    offsets : ArrayLike, (M + 1,)
        Voxel ``v``'s robots are ``robot[offsets[v]:offsets[v + 1]]``; ``offsets[0] == 0``,
        non-decreasing, ``offsets[-1] == len(robot)``. Stored as int64.
    robot : ArrayLike, (P,)
        Robot indices (>= 0), ascending and unique within each voxel. Stored as int32.
    check : bool
        Check the layout (``ValueError`` saying what is wrong); builders that make it
        correct by construction skip this.
    """

    __slots__ = ("_by_robot", "offsets", "robot")

    def __init__(self, offsets: npt.ArrayLike, robot: npt.ArrayLike, *, check: bool = True) -> None:
        self.offsets: npt.NDArray[np.int64] = np.ascontiguousarray(offsets, dtype=np.int64)
        self.robot: npt.NDArray[np.int32] = np.ascontiguousarray(robot, dtype=np.int32)
        self._by_robot: tuple[npt.NDArray[np.int64], npt.NDArray[np.int32]] | None = None  # see _robot_major
        if check:
            self._check()

    def _check(self) -> None:
        o, r = self.offsets, self.robot
        if o.ndim != 1 or len(o) == 0 or o[0] != 0:
            raise ValueError(f"offsets: expected shape (M + 1,) starting at 0, got shape {o.shape}"
                             + (f" starting at {o[0]}" if o.ndim == 1 and len(o) else ""))
        if r.ndim != 1 or o[-1] != len(r):
            raise ValueError(f"robot: expected shape ({o[-1]},) (offsets[-1]), got {r.shape}")
        if np.any(np.diff(o) < 0):
            raise ValueError("offsets: expected non-decreasing values")
        if len(r) and int(r.min()) < 0:
            raise ValueError(f"robot: expected robot indices >= 0, got {int(r.min())}")
        if len(r) > 1:
            ok = r[1:] > r[:-1]
            inner = o[1:-1]
            ok[inner[(inner > 0) & (inner < len(r))] - 1] = True  # a voxel's first robot may be any
            if not ok.all():
                v = int(np.searchsorted(o, int(np.flatnonzero(~ok)[0]) + 1, side="right")) - 1
                raise ValueError(f"robot: expected ascending unique robot indices within each voxel, "
                                 f"got {r[o[v]:o[v + 1]].tolist()} for voxel {v}")

    # -- builders

    @classmethod
    def empty(cls, m: int = 0) -> VoxelRobots:
        """``m`` voxels no robot saw."""
        return cls(np.zeros(m + 1, np.int64), np.empty(0, np.int32), check=False)

    @classmethod
    def from_sorted_rows(cls, starts: npt.ArrayLike, robot: npt.ArrayLike) -> VoxelRobots:
        """The membership of rows sorted by voxel and, within a voxel, by robot (a robot may repeat).

        Parameters
        ----------
        starts : ArrayLike, (M,)
            The first row of each voxel, ascending, ``starts[0] == 0`` (when there are rows).
        robot : ArrayLike, (N,)
            Each row's robot index.
        """
        s = np.asarray(starts, dtype=np.intp)
        r = np.asarray(robot, dtype=np.int32)
        if len(r) == 0:
            return cls.empty(len(s))
        new = np.empty(len(r), dtype=bool)  # the row starts a voxel or names another robot than the last
        new[0] = True
        np.not_equal(r[1:], r[:-1], out=new[1:])
        new[s] = True
        kept = np.cumsum(new)
        offsets = np.empty(len(s) + 1, dtype=np.int64)
        offsets[:-1] = kept[s] - 1
        offsets[-1] = kept[-1]
        return cls(offsets, r[new], check=False)

    @classmethod
    def from_masks(cls, masks: npt.ArrayLike) -> VoxelRobots:
        """From ``uint64`` bit masks (M,): bit ``r`` set for robot index ``r``."""
        m = np.asarray(masks).astype(np.uint64).ravel()
        if not len(m):
            return cls.empty(0)
        top = int(np.bitwise_or.reduce(m)).bit_length()
        bits = np.zeros((len(m), top), dtype=bool)
        for b in range(top):
            bits[:, b] = (m >> np.uint64(b)) & np.uint64(1)
        voxel, robot = np.nonzero(bits)  # row-major: by voxel, robots ascending
        offsets = np.zeros(len(m) + 1, dtype=np.int64)
        np.cumsum(np.bincount(voxel, minlength=len(m)), out=offsets[1:])
        return cls(offsets, robot, check=False)

    @classmethod
    def from_sets(cls, sets: Sequence[Iterable[str]], robot_ids: Sequence[str], name: str = "sets") -> VoxelRobots:
        """From one set of robot ids per voxel; robot index ``r`` is ``robot_ids[r]``.

        Raises
        ------
        ValueError
            For an id not in ``robot_ids`` (``name`` is the argument the message names).
        """
        index = {r: i for i, r in enumerate(robot_ids)}
        lens = np.zeros(len(sets), dtype=np.int64)
        flat: list[int] = []
        for k, ids in enumerate(sets):
            seen = set()
            for r in ids:
                if r not in index:
                    raise ValueError(f"{name}[{k}]: robot {r!r} not in robot_ids")
                seen.add(index[r])
            flat.extend(sorted(seen))
            lens[k] = len(seen)
        offsets = np.zeros(len(sets) + 1, dtype=np.int64)
        np.cumsum(lens, out=offsets[1:])
        return cls(offsets, np.array(flat, dtype=np.int32), check=False)

    # -- queries

    def __len__(self) -> int:
        """M, the voxels."""
        return len(self.offsets) - 1

    @property
    def nbytes(self) -> int:
        """Bytes held: 8 per voxel plus 4 per (voxel, robot) pair."""
        return int(self.offsets.nbytes + self.robot.nbytes)

    def count(self) -> npt.NDArray[np.int32]:
        """How many robots saw each voxel, (M,)."""
        return np.diff(self.offsets).astype(np.int32)

    def first(self) -> npt.NDArray[np.int32]:
        """The lowest robot index that saw each voxel, (M,); -1 for a voxel no robot saw."""
        out = np.full(len(self), -1, dtype=np.int32)
        starts = self.offsets[:-1]
        seen = self.offsets[1:] > starts
        out[seen] = self.robot[starts[seen]]
        return out

    def of(self, voxel: int) -> npt.NDArray[np.int32]:
        """The robot indices (ascending) that saw one voxel (a view, not a copy)."""
        v = int(voxel)
        if not 0 <= v < len(self):
            raise IndexError(f"voxel: expected 0..{len(self) - 1}, got {voxel}")
        return self.robot[self.offsets[v]:self.offsets[v + 1]]

    def voxels_of(self, robot: int) -> npt.NDArray[np.int32]:
        """The voxels robot index ``robot`` saw, ascending, (K,) (a read-only view).

        The first call sorts the (voxel, robot) pairs by robot once (kept with the object), so
        asking for every robot in turn costs one pass over the pairs, not one per robot.
        """
        bounds, voxels = self._robot_major()
        r = int(robot)
        if not 0 <= r < len(bounds) - 1:
            return np.empty(0, dtype=np.int32)
        return voxels[bounds[r]:bounds[r + 1]]

    def seen_by(self, robot: int) -> npt.NDArray[np.bool_]:
        """Whether robot index ``robot`` saw each voxel, (M,) bool."""
        out = np.zeros(len(self), dtype=bool)
        out[self.voxels_of(robot)] = True
        return out

    def _robot_major(self) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int32]]:
        """The pairs by robot: robot ``r``'s voxels are ``voxels[bounds[r]:bounds[r + 1]]``, ascending."""
        if self._by_robot is None:
            voxel = np.repeat(np.arange(len(self), dtype=np.int32), np.diff(self.offsets))
            top = int(self.robot.max()) + 1 if len(self.robot) else 0
            # a stable sort keeps each robot's voxels ascending; int16 keys sort by radix, in one pass
            key = self.robot.astype(np.int16) if top <= np.iinfo(np.int16).max else self.robot
            order = np.argsort(key, kind="stable")
            bounds = np.zeros(top + 1, dtype=np.int64)
            np.cumsum(np.bincount(self.robot, minlength=top), out=bounds[1:])
            voxels = voxel[order]
            voxels.setflags(write=False)  # handed out as views
            self._by_robot = (bounds, voxels)
        return self._by_robot

    def union(self, voxels: npt.ArrayLike) -> npt.NDArray[np.int32]:
        """The robot indices (sorted, unique) that saw any of ``voxels`` (indices (K,), or an (M,) bool mask)."""
        rows = self._rows(self._indices(voxels))
        if not len(rows):
            return np.empty(0, dtype=np.int32)
        return np.flatnonzero(np.bincount(self.robot[rows])).astype(np.int32)

    def subset(self, voxels: npt.ArrayLike) -> VoxelRobots:
        """The membership of ``voxels`` only (indices (K,) in the order given, or an (M,) bool mask)."""
        keep = np.asarray(voxels)
        lens = np.diff(self.offsets)
        if keep.dtype == bool:
            if keep.shape != (len(self),):
                raise ValueError(f"voxels: expected a mask of shape ({len(self)},), got {keep.shape}")
            robot = self.robot[np.repeat(keep, lens)]
            new_lens = lens[keep]
        else:
            idx = self._indices(keep)
            robot = self.robot[self._rows(idx)]
            new_lens = lens[idx]
        offsets = np.zeros(len(new_lens) + 1, dtype=np.int64)
        np.cumsum(new_lens, out=offsets[1:])
        return VoxelRobots(offsets, robot, check=False)

    def _indices(self, voxels: npt.ArrayLike) -> npt.NDArray[np.intp]:
        v = np.asarray(voxels)
        if v.dtype == bool:
            if v.shape != (len(self),):
                raise ValueError(f"voxels: expected a mask of shape ({len(self)},), got {v.shape}")
            return np.flatnonzero(v)
        if v.size and not np.issubdtype(v.dtype, np.integer):
            raise ValueError(f"voxels: expected integer indices or a bool mask, got dtype {v.dtype}")
        idx = v.astype(np.intp).ravel()
        if idx.size and (int(idx.min()) < 0 or int(idx.max()) >= len(self)):
            raise IndexError(f"voxels: expected indices in 0..{len(self) - 1}, got {int(idx.min())}..{int(idx.max())}")
        return idx

    def _rows(self, idx: npt.NDArray[np.intp]) -> npt.NDArray[np.intp]:
        """The rows of ``robot`` that belong to voxels ``idx``, voxel by voxel."""
        starts = self.offsets[idx]
        lens = self.offsets[idx + 1] - starts
        total = int(lens.sum())
        if total == 0:
            return np.empty(0, dtype=np.intp)
        return (np.repeat(starts - (np.cumsum(lens) - lens), lens) + np.arange(total)).astype(np.intp)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, VoxelRobots):
            return NotImplemented
        return np.array_equal(self.offsets, other.offsets) and np.array_equal(self.robot, other.robot)

    __hash__ = None  # type: ignore[assignment]  # mutable arrays

    def __repr__(self) -> str:
        robots = int(self.robot.max()) + 1 if len(self.robot) else 0
        return f"VoxelRobots({len(self)} voxels, {len(self.robot)} (voxel, robot) pairs, robot indices < {robots})"
