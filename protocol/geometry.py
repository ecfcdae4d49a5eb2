"""Rigid transforms applied to points (numpy only): the one place every package does it.

Frames follow REP 103; a transform ``A2B`` (4, 4) takes coordinates in frame A to frame B.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from triscan.protocol.checks import check_points

__all__ = ["transform_points"]


def transform_points(A2B: npt.ArrayLike, P_A: npt.ArrayLike, name: str = "P_A") -> npt.NDArray[np.float64]:
    """Apply ``A2B`` to points ``P_A``: ``P_B = P_A · Rᵀ + t``.

    Parameters
    ----------
    A2B : array_like, shape (4, 4)
        Transform from frame A to frame B (rotation ``R = A2B[:3, :3]``, translation
        ``t = A2B[:3, 3]``, m). Not checked for rigidity here (that is
        :func:`triscan.protocol.checks.check_transform`'s, once, where it is made).
    P_A : array_like, shape (N, 3)
        Points in frame A, m. NaN rows stay NaN.
    name : str
        What the caller calls the points, for the error message.

    Returns
    -------
    ndarray, shape (N, 3), float64
        The points in frame B, m.

    Raises
    ------
    ValueError
        When ``P_A`` is not (N, 3) or ``A2B`` not (4, 4).
    """
    T = np.asarray(A2B, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"A2B: expected shape (4, 4), got {T.shape}")
    P = check_points(P_A, name, finite=False)
    if len(P) < _PER_COLUMN_ROWS:
        return P @ T[:3, :3].T + T[:3, 3]
    out = P @ T[:3, :3].T
    for k in range(3):  # the same sums, per column: numpy 2.4 broadcasts a (3,) row over (N, 3)
        out[:, k] += T[k, 3]  # element by element, 4x slower on 424,000 points (15 vs 3.6 ms)
    return out


#: from this many points on, :func:`transform_points` adds the translation column by column (below,
#: the three calls cost more than the broadcast)
_PER_COLUMN_ROWS = 4096
