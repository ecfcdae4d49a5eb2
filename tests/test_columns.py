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


@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.int64, np.uint8])
@pytest.mark.parametrize("n", [1, 2, 3, 10, 317, 1500])
def test_quantiles_equal_numpy(dtype: type, n: int) -> None:
    from triscan.fusion.columns import quantiles

    rng = np.random.default_rng(n)
    x = (np.abs(rng.normal(size=n)) * 100).astype(dtype)
    for qs in ([0.005, 0.995], [0.15, 0.85], [0.5], [0.75], [0.98], [0.0, 1.0], [0.02]):
        ref = np.quantile(x, qs)
        got = quantiles(x, qs)
        assert got.dtype == ref.dtype and np.array_equal(got, ref), (qs, got, ref)


def test_quantiles_of_nan_and_of_nothing() -> None:
    from triscan.fusion.columns import quantiles

    assert np.isnan(quantiles(np.array([1.0, np.nan, 2.0]), [0.5])).all()
    with pytest.raises(ValueError):
        quantiles(np.zeros(0), [0.5])
