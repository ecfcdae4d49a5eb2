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


def _attached() -> list[str]:
    """In the other process: the blocks it holds open."""
    from triscan.fusion import sharedarrays

    return [k.lstrip("/") for k in sharedarrays._ATTACHED._open]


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
        # the other process let go of the replaced block (unlinked: freed once nobody maps it)
        held = pool.submit(_attached).result()
        assert names[2] in held and names[0] not in held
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


def test_a_block_larger_than_the_shared_memory_left_is_an_oserror_not_a_crash() -> None:
    """Its pages are allocated when it is made: without that, a write past the space there is
    (a container's 64 MB /dev/shm) kills the process with SIGBUS."""
    import os
    import shutil

    if not os.path.isdir("/dev/shm") or not hasattr(os, "posix_fallocate"):
        pytest.skip("no /dev/shm here (not Linux): the block's pages are not allocated ahead")
    # more than /dev/shm's whole size: refused before a page is taken (a size between what is free and
    # the whole would take the free pages first, then give them back)
    too_big = shutil.disk_usage("/dev/shm").total + (1 << 30)
    block = SharedBlock()
    with pytest.raises(OSError, match="MB not available"):
        block.reserve(too_big)
    assert block.name == "" and block.size == 0  # nothing made, nothing left behind
    block.reserve(1 << 20)  # and it still works for what fits
    assert block.size >= 1 << 20
    block.close()


def test_blocks_left_by_a_process_that_is_gone_are_removed_and_a_live_ones_kept(tmp_path: Any) -> None:
    """A service killed with its resource tracker leaves its blocks in /dev/shm; the next process that
    makes a block removes those whose creator is gone (real blocks, a real process that exited)."""
    import os
    import subprocess
    from multiprocessing import resource_tracker, shared_memory

    from triscan.fusion import sharedarrays

    if not sharedarrays.SHM_DIR.is_dir():
        pytest.skip("no /dev/shm here (not Linux): blocks are not files to look for")
    gone = subprocess.Popen(["true"])
    gone.wait()
    made = []
    for pid in (gone.pid, os.getppid()):  # one of a process that is gone, one of a live one
        shm = shared_memory.SharedMemory(name=f"{sharedarrays.PREFIX}{pid}_test{len(made)}", create=True, size=4096)
        resource_tracker.unregister(shm._name, "shared_memory")  # as if its tracker had died with it
        shm.close()
        made.append(shm.name)
    try:
        removed = sharedarrays.remove_stale()
        assert made[0] in removed and not (sharedarrays.SHM_DIR / made[0]).exists()
        assert made[1] not in removed and (sharedarrays.SHM_DIR / made[1]).exists()
    finally:
        for name in made:
            (sharedarrays.SHM_DIR / name).unlink(missing_ok=True)
