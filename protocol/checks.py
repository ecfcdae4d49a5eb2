"""Validators at the boundary of triscan's maths (numpy only): each returns the normalised value or
raises ``ValueError`` saying what was expected and what came, in one format for every package::

    {name}: expected {what was expected}, got {what came}

The agent, the fusion service, the simulator and the tools all check points, pixels and transforms
here, so a bad array reads the same wherever it was caught.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

__all__ = ["check_finite", "check_points", "check_transform", "check_uv"]


def check_finite(name: str, value: object, *, positive: bool = False) -> float:
    """Return ``value`` as a float, raising ``ValueError`` if it is not finite (or not > 0)."""
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{name}: expected a finite number, got {x}")
    if positive and x <= 0:
        raise ValueError(f"{name}: expected a number > 0, got {x}")
    return x


def _check_columns(values: npt.ArrayLike, name: str, columns: int, finite: bool) -> npt.NDArray[np.float64]:
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):  # text, None, ragged lists
        raise ValueError(f"{name}: expected numbers of shape (N, {columns}), got {_describe(values)}") from None
    if arr.ndim != 2 or arr.shape[1] != columns:
        raise ValueError(f"{name}: expected shape (N, {columns}), got {arr.shape}")
    if finite:
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        if bad:
            raise ValueError(f"{name}: expected finite coordinates, got {bad} NaN or infinite of {arr.size}")
    return arr


def _describe(values: object) -> str:
    text = repr(values)
    return f"{type(values).__name__} {text if len(text) <= 60 else text[:57] + '...'}"


def check_points(points: npt.ArrayLike, name: str = "points", *, finite: bool = True) -> npt.NDArray[np.float64]:
    """Return ``points`` as a float64 array of shape (N, 3).

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Points, m (N may be 0).
    name : str
        What the caller calls them, for the error message.
    finite : bool
        Refuse NaN and infinite coordinates (default). ``False`` where NaN means "no point" and
        the caller filters (triangulated stripe rows without a stripe).

    Raises
    ------
    ValueError
        ``"{name}: expected shape (N, 3), got (3,)"``,
        ``"{name}: expected finite coordinates, got 2 NaN or infinite of 300"``, or
        ``"{name}: expected numbers of shape (N, 3), got list [['a', 'b', 'c']]"``.
    """
    return _check_columns(points, name, 3, finite)


def check_uv(uv: npt.ArrayLike, name: str = "uv", *, finite: bool = False) -> npt.NDArray[np.float64]:
    """Return ``uv`` as a float64 array of shape (N, 2) (pixel column, row).

    NaN is allowed by default (a row without a stripe); ``finite=True`` refuses it as
    :func:`check_points` does.
    """
    return _check_columns(uv, name, 2, finite)


def check_transform(A2B: npt.ArrayLike, name: str = "transform") -> npt.NDArray[np.float64]:
    """Return ``A2B`` as a (4, 4) float64 rigid transform.

    Raises
    ------
    ValueError
        On a shape other than (4, 4), a NaN or infinite entry, a rotation that is not orthonormal
        and right-handed (to 1e-6), or a bottom row other than ``0 0 0 1``.
    """
    try:
        T = np.asarray(A2B, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected numbers of shape (4, 4), got {_describe(A2B)}") from None
    if T.shape != (4, 4):
        raise ValueError(f"{name}: expected shape (4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: expected finite values, got {T.tolist()}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"{name}: expected an orthonormal right-handed rotation, got {R.tolist()}")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{name}: expected the bottom row 0 0 0 1, got {T[3].tolist()}")
    return T
