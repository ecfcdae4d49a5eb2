"""Validators at the boundary of the agent's maths: each returns the normalised value or raises
``ValueError`` saying what was expected and what came."""

from __future__ import annotations

import math

import numpy as np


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


def check_points(P: object, name: str = "points") -> np.ndarray:
    """Return ``P`` as a float64 array of shape (N, 3)."""
    arr = np.asarray(P, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {arr.shape}")
    return arr


def check_uv(uv: object, name: str = "uv") -> np.ndarray:
    """Return ``uv`` as a float64 array of shape (N, 2) (pixel column, row)."""
    arr = np.asarray(uv, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name}: expected shape (N, 2), got {arr.shape}")
    return arr


def check_transform(A2B: object, name: str = "transform") -> np.ndarray:
    """Return ``A2B`` as a (4, 4) float64 rigid transform."""
    T = np.asarray(A2B, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name}: expected shape (4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: expected finite values, got {T.tolist()}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{name}: expected a rigid transform (orthonormal rotation, last row 0 0 0 1)")
    return T
