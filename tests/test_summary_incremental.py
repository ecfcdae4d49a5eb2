"""The summary's cost with many robots, and its incremental form: the same answers as a full recompute.

- robot bodies are left out by a tiled test (O(points · robots near each point)), equal to the test
  of every point against every robot on random fleets, overlapping robots included.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from triscan.fusion.obstacles import _on_robots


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
    got = _on_robots(p, poses, half)
    assert np.array_equal(got, _every_pair(p, poses, half))
    assert got[len(pts):].any()


def test_robot_bodies_with_no_robots_or_points() -> None:
    assert not _on_robots(np.zeros((3, 3)), np.zeros((0, 3)), 0.06).any()
    assert _on_robots(np.zeros((0, 3)), np.zeros((2, 3)), 0.06).shape == (0,)
