"""Per-column minimum and maximum of narrow arrays: points (N, 2) or (N, 3), cells (N, 2).

numpy (2.4 here) reduces axis 0 of an array only two or three columns wide row by row, its inner
loop two or three elements long: ``a.min(axis=0)`` of 346,000 × 2 floats took 10.7 ms, one
strided pass per column 0.3 ms (35×; ``.sum(axis=0)`` and ``.mean(axis=0)`` 18×). The fusion
takes the extent of point sets everywhere (the height grid's corner, each region's reach, each
batch of rays' cells): at 32 robots the two calls of the height grid alone were 25 ms of a
190 ms summary. Minimum and maximum are exact whatever the order, so these give the same
numbers; sums are left to numpy (a different order rounds differently).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def col_min(a: NDArray) -> NDArray:
    """(k,) the minimum of each column of ``a`` (N, k), N >= 1 (``a.min(axis=0)``, faster for small k)."""
    return np.array([a[:, j].min() for j in range(a.shape[1])], dtype=a.dtype)


def col_max(a: NDArray) -> NDArray:
    """(k,) the maximum of each column of ``a`` (N, k), N >= 1 (``a.max(axis=0)``, faster for small k)."""
    return np.array([a[:, j].max() for j in range(a.shape[1])], dtype=a.dtype)
