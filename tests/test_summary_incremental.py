"""The summary's cost with many robots, and its incremental form: the same answers as a full recompute.

- robot bodies are left out by a tiled test (O(points · robots near each point)), equal to the test
  of every point against every robot on random fleets, overlapping robots included;
- a summary reuses the measurement of every region whose evidence did not change
  (:mod:`triscan.fusion.incremental`) and gives, summary after summary while the Profiles of
  generated arenas arrive, exactly what a full recompute gives.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from triscan.fusion.fuser import Fuser
from triscan.fusion.obstacles import on_robots
from triscan.fusion.settings import FusionSettings
from triscan.protocol import Profile, SweepDone
from triscan.tools.arena_gen import generate_scene
from triscan.tools.bench_fusion import Box, ScanSettings, SyntheticRobot, SyntheticScene, sweep
from triscan.tools.fleetscan import raycast_scene


def _every_pair(p: np.ndarray, poses: np.ndarray, half_m: float) -> np.ndarray:
    out = np.zeros(len(p), dtype=bool)
    for x, y, yaw in poses:
        dx, dy = p[:, 0] - x, p[:, 1] - y
        c, s = math.cos(yaw), math.sin(yaw)
        out |= (np.abs(c * dx + s * dy) <= half_m) & (np.abs(-s * dx + c * dy) <= half_m)
    return out


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), robots=st.integers(1, 120), spread=st.floats(0.05, 5.0),
       half=st.floats(0.01, 0.2))
def test_robot_bodies_found_by_tiles_equal_every_pair(seed: int, robots: int, spread: float, half: float) -> None:
    rng = np.random.default_rng(seed)
    poses = np.column_stack([rng.uniform(-spread, spread, (robots, 2)), rng.uniform(-math.pi, math.pi, robots)])
    pts = rng.uniform(-spread - 0.3, spread + 0.3, (5000, 3))
    # points on and just around the robots' square edges, where the tiles must not lose any
    k = rng.integers(0, robots, 3000)
    local = rng.uniform(-1.2 * half, 1.2 * half, (3000, 2))
    c, s = np.cos(poses[k, 2]), np.sin(poses[k, 2])
    edge = np.column_stack([poses[k, 0] + c * local[:, 0] - s * local[:, 1],
                            poses[k, 1] + s * local[:, 0] + c * local[:, 1], np.zeros(3000)])
    p = np.vstack([pts, edge])
    got = on_robots(p, poses, half)
    assert np.array_equal(got, _every_pair(p, poses, half))
    assert got[len(pts):].any()


def test_robot_bodies_with_no_robots_or_points() -> None:
    assert not on_robots(np.zeros((3, 3)), np.zeros((0, 3)), 0.06).any()
    assert on_robots(np.zeros((0, 3)), np.zeros((2, 3)), 0.06).shape == (0,)


# ---------------------------------------------------------------------------- incremental summaries

def _feed(messages: list, every: int, incremental: bool) -> tuple[list[list[dict]], Fuser]:
    """The summaries of a Fuser fed ``messages`` one by one, one summary per ``every`` messages and at the end."""
    f = Fuser(FusionSettings(fleet="bench", incremental_summaries=incremental))
    out = []
    for k, msg in enumerate(messages, start=1):
        if isinstance(msg, Profile):
            f.ingest(msg)
        elif isinstance(msg, SweepDone):
            f.end_sweep(msg)
        if k % every == 0 or k == len(messages):
            out.append([o.to_json() for o in f.obstacles()])
    f.realign()  # the corrections move every robot's voxels: every region is new
    out.append([o.to_json() for o in f.obstacles()])
    return out, f


@pytest.mark.parametrize("seed", [3, 6, 22])
def test_incremental_summaries_equal_a_full_recompute_profile_by_profile(seed: int) -> None:
    # a generated arena swept by its fleet, summarised as the Profiles arrive (the service's loop)
    # with and without reusing the regions whose evidence did not change; then aligned
    messages = raycast_scene(generate_scene(seed), seed=seed).messages
    full, _ = _feed(messages, 15, incremental=False)
    inc, f = _feed(messages, 15, incremental=True)
    assert len(full) == len(inc) > 5
    for k, (a, b) in enumerate(zip(full, inc, strict=True)):
        assert a == b, f"summary {k} of seed {seed} differs"
    cache = f.summary_cache
    assert cache is not None and cache.total_hits > 0 and cache.total_misses > 0
    assert sum(len(s) for s in inc) > 0


def test_a_region_is_measured_again_when_its_evidence_changes() -> None:
    # two boxes far apart; more points on one: it is measured again, the other reused
    scene = SyntheticScene((Box(0.45, 0.0, 0.12, 0.12, 0.05, 0.0), Box(-0.45, 0.0, 0.12, 0.12, 0.05, 0.0)))
    rng = np.random.default_rng(4)
    scan = ScanSettings(profiles=40)
    a = sweep(scene, SyntheticRobot("a", 0.15, 0.0, 0.0), rng, scan)
    b = sweep(scene, SyntheticRobot("b", -0.15, 0.0, math.pi), rng, scan, first_seq=0)
    f = Fuser(FusionSettings(fleet="bench", align=False))
    for p in a.profiles + b.profiles:
        f.ingest(p)
    first = f.obstacles()
    cache = f.summary_cache
    assert cache is not None and cache.misses >= 2 and cache.hits == 0
    again = sweep(scene, SyntheticRobot("a", 0.15, 0.0, 0.0), rng, scan, first_seq=len(a.profiles))
    for p in again.profiles[10:30]:  # robot a looks again at its box only (the grid's extent unchanged)
        f.ingest(p)
    second = f.obstacles()
    assert cache.hits >= 1 and cache.misses >= 1
    full = Fuser(FusionSettings(fleet="bench", align=False, incremental_summaries=False))
    for p in a.profiles + b.profiles + again.profiles[10:30]:
        full.ingest(p)
    assert [o.to_json() for o in second] == [o.to_json() for o in full.obstacles()]
    assert len(first) >= 2


def test_a_map_that_grows_past_its_corner_keeps_its_regions() -> None:
    # the grid's cells lie on the floor frame's lattice: a robot far off at lower x moves the grid's
    # corner by whole cells, and the regions whose reach it did not touch are reused (the same as a
    # full recompute; before the lattice every region was measured again)
    scene = SyntheticScene((Box(0.45, 0.0, 0.12, 0.12, 0.05, 0.0), Box(-0.45, 0.0, 0.12, 0.12, 0.05, 0.0),
                            Box(-1.6, 0.0, 0.12, 0.12, 0.05, 0.0)))
    rng = np.random.default_rng(4)
    scan = ScanSettings(profiles=40)
    a = sweep(scene, SyntheticRobot("a", 0.15, 0.0, 0.0), rng, scan)
    b = sweep(scene, SyntheticRobot("b", -0.15, 0.0, math.pi), rng, scan, first_seq=0)
    c = sweep(scene, SyntheticRobot("c", -1.3, 0.0, math.pi), rng, scan, first_seq=0)
    f = Fuser(FusionSettings(fleet="bench", align=False))
    for p in a.profiles + b.profiles:
        f.ingest(p)
    f.obstacles()
    g0, cache = f.grid(), f.summary_cache
    assert g0 is not None and cache is not None
    for p in c.profiles[:8]:  # a few of c's Profiles: the map reaches past its lowest x
        f.ingest(p)
    second = f.obstacles()
    g1 = f.grid()
    assert g1 is not None and g1.origin[0] < g0.origin[0] - 0.5
    # the box at +x is reused; the one at -x had its reach clipped by the old corner, so it is new
    assert cache.hits >= 1, (cache.hits, cache.misses)
    full = Fuser(FusionSettings(fleet="bench", align=False, incremental_summaries=False))
    for p in a.profiles + b.profiles + c.profiles[:8]:
        full.ingest(p)
    assert [o.to_json() for o in second] == [o.to_json() for o in full.obstacles()]


# ---------------------------------------------------------------------------- the summary worker


def test_summaries_in_a_worker_process_equal_those_made_here_and_survive_its_death() -> None:
    import multiprocessing
    import os
    import signal
    from concurrent.futures import ProcessPoolExecutor

    messages = raycast_scene(generate_scene(3), seed=3).messages
    here = Fuser(FusionSettings(fleet="bench"))
    there = Fuser(FusionSettings(fleet="bench"))
    pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))
    there.summary_executor = pool
    try:
        half = len(messages) // 2
        for part in (messages[:half], messages[half:]):
            for f in (here, there):
                for msg in part:
                    if isinstance(msg, Profile):
                        f.ingest(msg)
                    elif isinstance(msg, SweepDone):
                        f.end_sweep(msg)
            a, b = here.obstacles(), there.obstacles()
            assert [o.to_json() for o in a] == [o.to_json() for o in b] and len(a) > 0
            ga, gb = here.grid(), there.grid()
            assert ga is not None and gb is not None
            assert np.array_equal(ga.occupancy(), gb.occupancy()) and np.array_equal(ga.origin, gb.origin)
            assert len(gb.ab) == 0  # the cells come back, the voxels stay in the map
            # the worker merged the map (through shared memory): the same as merged here
            merged, mine = there.last_fused(), here.fused()
            assert merged is not None and there.merge_seconds > 0
            assert np.array_equal(merged[0], mine[0]) and np.array_equal(merged[1], mine[1])
            assert np.array_equal(merged[2].offsets, mine[2].offsets) and np.array_equal(merged[2].robot, mine[2].robot)
        assert there.summary_cache is not None and there.summary_cache.total_misses > 0  # counted from the worker
        # the worker dies (killed, out of memory): the next summary is made here, the same
        (pid,) = list(pool._processes)  # the one worker of the pool
        os.kill(pid, signal.SIGKILL)
        extra = sweep(SyntheticScene((Box(0.3, 0.3, 0.1, 0.1, 0.05, 0.0),)), SyntheticRobot("z", 0.0, 0.3, 0.0),
                      np.random.default_rng(5), ScanSettings(profiles=20))
        for f in (here, there):
            for p in extra.profiles:
                f.ingest(p)
        assert [o.to_json() for o in here.obstacles()] == [o.to_json() for o in there.obstacles()]
        assert there.summary_executor is None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def test_an_engine_with_summaries_starts_its_worker_at_once_and_summarises_there() -> None:
    from triscan.fusion.service import FusionEngine
    from triscan.protocol import encode, keys

    got: list = []
    f = Fuser(FusionSettings(fleet="bench", align=False))
    engine = FusionEngine(f, align_in_background=False, on_summary=got.append)
    try:
        assert engine.wait_ready(60.0) and f.summary_executor is not None
        sw = sweep(SyntheticScene((Box(0.4, 0.0, 0.1, 0.1, 0.05, 0.0),)), SyntheticRobot("a", 0.0, 0.0, 0.0),
                   np.random.default_rng(2), ScanSettings(profiles=20))
        for p in sw.profiles:
            engine.submit(keys.profile_key("bench", "a"), encode(p))
        assert engine.wait_idle(60.0)
        for _ in range(600):  # the summary loop's first summaries, made in the worker
            if f.summary_cache is not None and f.summary_cache.total_misses > 0 and got and got[-1]:
                break
            time.sleep(0.05)
        assert got and got[-1] and f.summary_cache is not None and f.summary_cache.total_misses > 0
    finally:
        engine.close()
    assert f.summary_executor is None
    plain = FusionEngine(Fuser(FusionSettings(fleet="bench")), align_in_background=False)
    try:
        assert plain.wait_ready(0.0)  # no summaries, no worker
    finally:
        plain.close()


def test_the_alignment_worker_runs_below_ingest_and_the_summaries() -> None:
    """At 100 robots an alignment took a core for seconds, and the summaries behind it fell behind:
    its worker is niced (ALIGN_NICE), the summary worker is not."""
    import os

    from triscan.fusion.service import ALIGN_NICE, FusionEngine

    mine = os.nice(0)
    engine = FusionEngine(Fuser(FusionSettings(fleet="bench")), on_summary=lambda _: None)
    try:
        assert engine._align_pool is not None and engine._summary_pool is not None
        assert engine._align_pool.submit(os.nice, 0).result(60) == min(19, mine + ALIGN_NICE)
        assert engine._summary_pool.submit(os.nice, 0).result(60) == mine
    finally:
        engine.close()
