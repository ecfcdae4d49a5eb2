"""Arrays through shared memory between real processes (a spawned process pool, as the summary worker)."""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np
import pytest

from triscan.fusion.sharedarrays import Layout, SharedBlock, nbytes_of, plan, read_views, write_arrays


def _double_into(rows: Layout, out: str) -> tuple[Layout, float]:
    """In the other process: read the arrays, write their doubles back, return the layout and a checksum."""
    a = read_views(rows)
    return write_arrays(out, {k: 2 * v for k, v in a.items()}), float(sum(float(v.sum()) for v in a.values()))


@pytest.fixture(scope="module")
def pool() -> Any:
    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as ex:
        yield ex


def test_arrays_go_to_another_process_and_back_and_a_grown_block_is_a_new_one(pool: Any) -> None:
    rng = np.random.default_rng(0)
    rows, out = SharedBlock(), SharedBlock()
    try:
        names = []
        for m in (10, 1000, 400_000):  # the last needs a larger block than the first two
            parts = [rng.random((k, 3)) for k in (m, m // 2 + 1, 3)]
            counts = [rng.integers(0, 100, len(p)).astype(np.uint32) for p in parts]
            flags = rng.random(7) > 0.5
            layout = rows.write_parts({"c": parts, "n": counts}, {"c": np.float64, "n": np.uint32}, {"flags": flags})
            names.append(layout.block)
            out.reserve(layout.nbytes * 2)
            back, checksum = pool.submit(_double_into, layout, out.name).result()
            got = out.read(back)
            c, n = np.concatenate(parts), np.concatenate(counts)
            assert np.array_equal(got["c"], 2 * c) and got["c"].shape == (len(c), 3)
            assert np.array_equal(got["n"], 2 * n) and got["n"].dtype == np.uint32
            assert np.array_equal(got["flags"], 2 * flags)
            assert checksum == pytest.approx(float(c.sum()) + float(n.sum()) + float(flags.sum()))
        assert names[0] == names[1] != names[2]  # reused while it fits, replaced when it does not
    finally:
        rows.close()
        out.close()
    assert rows.name == "" and rows.size == 0


def test_a_block_too_small_or_of_another_layout_is_a_clear_error(pool: Any) -> None:
    small = SharedBlock()
    try:
        small.reserve(1)
        big = {"c": np.zeros((300_000, 3))}  # 7.2 MB > the 1 MiB least block
        with pytest.raises(ValueError, match="expected at least"):
            write_arrays(small.name, big)
        with pytest.raises(ValueError, match="expected a layout of"):
            small.read(plan("another", {"c": (np.float64, (3,))}))
    finally:
        small.close()
    assert nbytes_of({"a": (np.float64, (3,)), "b": (np.int32, (5,))}) == 64 + 20  # the second starts aligned
