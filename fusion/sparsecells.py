"""Sparse per-cell accumulators: key-sorted flat arrays, no dense grid, no Python objects per cell.

A :class:`SparseCells` table holds one row per cell that ever received evidence, each row a set
of named fields combined by a reducer (``"sum"``, ``"min"`` or ``"max"``). An insert reduces its
batch with one sort, updates the cells already in the table in place (``searchsorted``), and
appends new cells to a pending list that is folded into the sorted arrays lazily (when it
outgrows half the table or 65,536 rows, or when the table is read), so the copy cost of merging
is amortised over many inserts. Memory follows the cells observed, never the samples received.

Keys are ``int64``; :func:`pack_cells` packs 2-D cell indices into them (31 bits per axis: keys
stay positive, so they sort by ``i`` then ``j``).
The class is not thread-safe: hold one lock around inserts and reads.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

#: bits per axis of a packed 2-D cell key
CELL_BITS = 31
_CELL_BIAS = 1 << (CELL_BITS - 1)
_CELL_MASK = (1 << CELL_BITS) - 1
#: largest 2-D cell index magnitude a key holds
MAX_CELL_INDEX = _CELL_BIAS - 1
#: pending rows below this are never merged early
_MERGE_MIN = 1 << 13
REDUCERS = ("sum", "min", "max")


def pack_cells(ij: npt.ArrayLike) -> npt.NDArray[np.int64]:
    """Pack 2-D cell indices (N, 2) into sortable int64 keys (N,) (by ``i``, then ``j``; ±2^30 per axis).

    Raises
    ------
    ValueError
        On a wrong shape or an index beyond ±``MAX_CELL_INDEX``.
    """
    a = np.asarray(ij)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"expected cell indices of shape (N, 2), got {a.shape}")
    a = a.astype(np.int64, copy=False)
    if a.size and (a.min() < -MAX_CELL_INDEX or a.max() > MAX_CELL_INDEX):
        raise ValueError(f"expected cell indices within ±{MAX_CELL_INDEX}, got [{a.min()}, {a.max()}]")
    b = a + _CELL_BIAS
    return (b[:, 0] << CELL_BITS) | b[:, 1]


def unique_cells(ij: npt.ArrayLike) -> npt.NDArray[np.int64]:
    """The distinct cells (K, 2) of cell indices (N, 2), sorted by ``i`` then ``j``: ``np.unique(ij, axis=0)``
    through packed keys (×8 faster on 20,000 rows: ``unique`` along an axis sorts rows as byte strings)."""
    return unpack_cells(np.unique(pack_cells(ij)))


def unpack_cells(keys: npt.ArrayLike) -> npt.NDArray[np.int64]:
    """Inverse of :func:`pack_cells`: keys (N,) → cell indices (N, 2)."""
    k = np.asarray(keys, dtype=np.int64).reshape(-1)
    out = np.empty((k.size, 2), dtype=np.int64)
    out[:, 0] = (k >> CELL_BITS) & _CELL_MASK
    out[:, 1] = k & _CELL_MASK
    out -= _CELL_BIAS
    return out


@dataclass(frozen=True)
class Field:
    """One per-cell field: its dtype, how two values combine, and the value of an empty cell."""

    dtype: type
    reducer: str
    fill: float = 0.0

    def __post_init__(self) -> None:
        if self.reducer not in REDUCERS:
            raise ValueError(f"reducer: expected one of {REDUCERS}, got {self.reducer!r}")


def reduce_sorted(values: npt.NDArray, starts: npt.NDArray[np.int64], reducer: str) -> npt.NDArray:
    """Reduce runs of ``values`` (already in key order) starting at ``starts`` with ``reducer``."""
    if reducer == "sum":
        return np.add.reduceat(values, starts, axis=0)
    if reducer == "min":
        return np.minimum.reduceat(values, starts, axis=0)
    return np.maximum.reduceat(values, starts, axis=0)


def _combine(old: npt.NDArray, new: npt.NDArray, reducer: str) -> npt.NDArray:
    if reducer == "sum":
        return old + new
    if reducer == "min":
        return np.minimum(old, new)
    return np.maximum(old, new)


def group_keys(keys: npt.NDArray[np.int64]) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64],
                                                     npt.NDArray[np.int64]]:
    """Sort ``keys`` (N,): returns the sorting order, the start of each run of equal keys, the unique keys."""
    order = np.argsort(keys, kind="stable")
    sk = keys[order]
    first = np.empty(sk.size, dtype=bool)
    if sk.size:
        first[0] = True
        np.not_equal(sk[1:], sk[:-1], out=first[1:])
    starts = np.flatnonzero(first)
    return order, starts, sk[starts]


class SparseCells:
    """A sparse table of per-cell fields keyed by ``int64`` (see the module docstring).

    Parameters
    ----------
    fields : mapping of str to Field
        The per-cell fields.
    """

    def __init__(self, fields: Mapping[str, Field]) -> None:
        if not fields:
            raise ValueError("expected at least one field")
        self.fields = dict(fields)
        self._keys = np.empty(0, dtype=np.int64)
        self._vals: dict[str, npt.NDArray[Any]] = {n: np.empty(0, dtype=f.dtype) for n, f in self.fields.items()}
        self._pending: list[tuple[npt.NDArray[np.int64], dict[str, npt.NDArray]]] = []
        self._pending_n = 0

    # ------------------------------------------------------------------ insert
    def insert(self, keys: npt.ArrayLike, values: Mapping[str, npt.ArrayLike]) -> None:
        """Combine per-sample ``values`` (each (N,)) into the cells ``keys`` (N,) with each field's reducer.

        Raises
        ------
        ValueError
            If a field is missing or a shape disagrees.
        """
        k = np.asarray(keys, dtype=np.int64).reshape(-1)
        n = k.size
        missing = set(self.fields) - set(values)
        if missing:
            raise ValueError(f"expected values for fields {sorted(missing)}")
        vals: dict[str, npt.NDArray[Any]] = {}
        for name, f in self.fields.items():
            v: npt.NDArray[Any] = np.asarray(values[name], dtype=f.dtype).reshape(-1)
            if v.size != n:
                raise ValueError(f"{name}: expected {n} values, got {v.size}")
            vals[name] = v
        if n == 0:
            return
        order, starts, ukeys = group_keys(k)
        uvals = {name: reduce_sorted(v[order], starts, self.fields[name].reducer) for name, v in vals.items()}
        m = self._keys.size
        if m:
            pos = np.searchsorted(self._keys, ukeys)
            hit = pos < m
            hit[hit] = self._keys[pos[hit]] == ukeys[hit]
            if hit.any():
                p = pos[hit]
                for name, v in uvals.items():
                    arr = self._vals[name]
                    arr[p] = _combine(arr[p], v[hit], self.fields[name].reducer)
                new = ~hit
                if not new.any():
                    return
                ukeys = ukeys[new]
                uvals = {name: v[new] for name, v in uvals.items()}
        self._pending.append((ukeys, uvals))
        self._pending_n += ukeys.size
        if self._pending_n > max(_MERGE_MIN, m // 2):
            self._merge()

    def _merge(self) -> None:
        if not self._pending:
            return
        pk = np.concatenate([p[0] for p in self._pending])
        pv = {name: np.concatenate([p[1][name] for p in self._pending]) for name in self.fields}
        self._pending = []
        self._pending_n = 0
        order, starts, nk = group_keys(pk)
        nv = {name: reduce_sorted(v[order], starts, self.fields[name].reducer) for name, v in pv.items()}
        at = np.searchsorted(self._keys, nk)  # pending keys are absent from the sorted part
        self._keys = np.insert(self._keys, at, nk)
        for name in self.fields:
            self._vals[name] = np.insert(self._vals[name], at, nv[name].astype(self.fields[name].dtype))

    # ------------------------------------------------------------------ read
    def __len__(self) -> int:
        """Cells in the table."""
        self._merge()
        return int(self._keys.size)

    @property
    def nbytes(self) -> int:
        """Bytes held by the table's arrays (sorted and pending parts)."""
        total = self._keys.nbytes + sum(v.nbytes for v in self._vals.values())
        for k, v in self._pending:
            total += k.nbytes + sum(a.nbytes for a in v.values())
        return int(total)

    def keys(self) -> npt.NDArray[np.int64]:
        """The cell keys, sorted, shape (M,); the row order of :meth:`values`."""
        self._merge()
        return self._keys.copy()

    def values(self, name: str) -> npt.NDArray:
        """One field of every cell, shape (M,), in key order."""
        self._merge()
        return self._vals[name].copy()

    def arrays(self) -> dict[str, npt.NDArray]:
        """``{"keys": ..., <field>: ...}`` for checkpoints (copies)."""
        self._merge()
        return {"keys": self._keys.copy(), **{n: v.copy() for n, v in self._vals.items()}}

    def load(self, arrays: Mapping[str, npt.NDArray]) -> None:
        """Replace the contents with :meth:`arrays` output.

        Raises
        ------
        ValueError
            If a field is missing, lengths disagree or the keys are not strictly increasing.
        """
        k = np.asarray(arrays["keys"], dtype=np.int64).reshape(-1)
        if k.size > 1 and not (k[1:] > k[:-1]).all():
            raise ValueError("cell keys are not strictly increasing")
        vals: dict[str, npt.NDArray[Any]] = {}
        for name, f in self.fields.items():
            if name not in arrays:
                raise ValueError(f"missing field {name!r}")
            v: npt.NDArray[Any] = np.asarray(arrays[name], dtype=f.dtype).reshape(-1)
            if v.size != k.size:
                raise ValueError(f"{name}: expected {k.size} values, got {v.size}")
            vals[name] = v
        self._keys, self._vals, self._pending, self._pending_n = k, vals, [], 0
