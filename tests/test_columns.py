"""The per-column extremes equal numpy's axis-0 reductions (fusion/columns.py)."""

import numpy as np
import pytest

from triscan.fusion.columns import col_max, col_min


@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.int64, np.int32])
@pytest.mark.parametrize("shape", [(1, 2), (7, 3), (1000, 2), (5, 1)])
def test_col_min_max_equal_numpy(dtype: type, shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(shape[0])
    a = (rng.normal(size=shape) * 1000).astype(dtype)
    for mine, ref in ((col_min(a), a.min(axis=0)), (col_max(a), a.max(axis=0))):
        assert mine.dtype == ref.dtype and np.array_equal(mine, ref)


def test_nan_propagates_and_empty_refused_as_numpy() -> None:
    a = np.array([[1.0, 2.0], [np.nan, 0.5]])
    assert np.isnan(col_min(a)[0]) and col_min(a)[1] == 0.5 and np.isnan(col_max(a)[0])
    with pytest.raises(ValueError):
        col_min(np.zeros((0, 2)))
