"""The floor plane: the search (``fit_floor``) and the refit after the map's points moved a little
(``refine_floor``, what the fuser does after new corrections), on synthetic maps with raised
objects that hold more points than the floor does in places."""

from __future__ import annotations

import math

import numpy as np
import pytest

from triscan.fusion.floor import fit_floor, refine_floor


def _map(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A slightly tilted floor (0.3 deg, 2 mm up) and two boxes' tops and faces, voxel-like points."""
    floor = np.column_stack([rng.uniform(-0.6, 0.6, 6000), rng.uniform(-0.6, 0.6, 6000), np.zeros(6000)])
    floor[:, 2] = 0.002 + math.tan(math.radians(0.3)) * floor[:, 0] + rng.normal(0, 0.0008, len(floor))
    top = np.column_stack([rng.uniform(0.1, 0.3, 3000), rng.uniform(-0.1, 0.1, 3000), np.full(3000, 0.045)])
    face = np.column_stack([np.full(2000, -0.2), rng.uniform(-0.2, 0.2, 2000), rng.uniform(0.0, 0.12, 2000)])
    p = np.vstack([floor, top, face])
    return p, rng.integers(1, 20, len(p)).astype(np.uint32)


def _moved(p: np.ndarray, dz: float, tilt_deg: float) -> np.ndarray:
    a = math.radians(tilt_deg)
    r = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    return p @ r.T + [0.003, -0.002, dz]


@pytest.mark.parametrize("seed", range(3))
def test_the_refit_of_a_map_moved_a_little_finds_the_plane_the_search_finds(seed: int) -> None:
    rng = np.random.default_rng(seed)
    p, n = _map(rng)
    before = fit_floor(p, n)
    moved = _moved(p, 0.0015, 0.2)
    searched, refit = fit_floor(moved, n), refine_floor(moved, n, before)
    assert refit.normal @ searched.normal > math.cos(math.radians(0.05))
    assert refit.offset_m == pytest.approx(searched.offset_m, abs=3e-4)
    assert np.array_equal(refit.inliers, searched.inliers) or (refit.inliers != searched.inliers).mean() < 0.01
    # the moved floor, not the old one: 1.5 mm higher at the origin
    assert -refit.offset_m - (-before.offset_m) == pytest.approx(0.0015, abs=5e-4)


def test_a_floor_that_moved_farther_than_the_inlier_band_is_searched_for_again() -> None:
    rng = np.random.default_rng(7)
    p, n = _map(rng)
    before = fit_floor(p, n)
    moved = _moved(p, 0.03, 0.0)  # 30 mm: the old plane holds none of the floor now
    with pytest.raises(ValueError, match="floor"):
        refine_floor(moved, n, before)
    again = fit_floor(moved, n)
    assert -again.offset_m == pytest.approx(0.032, abs=1e-3)


def test_the_refit_checks_its_input_as_the_search_does() -> None:
    rng = np.random.default_rng(1)
    p, n = _map(rng)
    before = fit_floor(p, n)
    with pytest.raises(ValueError, match="counts"):
        refine_floor(p, n[:-1], before)
    with pytest.raises(ValueError):
        refine_floor(p[:, :2], None, before)
