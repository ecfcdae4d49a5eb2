"""The shared validators and the one points transform: what they accept, and every error's words."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from triscan.protocol.checks import check_finite, check_points, check_transform, check_uv
from triscan.protocol.geometry import transform_points

unit = st.floats(-1.0, 1.0, allow_nan=False)


def rotation(q: tuple[float, float, float, float]) -> np.ndarray:
    """Rotation matrix (3, 3) of the quaternion ``q`` (w, x, y, z), normalised here."""
    w, x, y, z = np.asarray(q) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def test_check_points_returns_float64_n_by_3() -> None:
    out = check_points([[1, 2, 3], [4, 5, 6]])
    assert out.dtype == np.float64 and out.shape == (2, 3)
    np.testing.assert_array_equal(out, [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    assert check_points(np.empty((0, 3))).shape == (0, 3)


@pytest.mark.parametrize(("bad", "got"), [
    (np.zeros(3), r"\(3,\)"), (np.zeros((4, 2)), r"\(4, 2\)"), (np.zeros((2, 3, 1)), r"\(2, 3, 1\)"),
    (5.0, r"\(\)"),
])
def test_check_points_names_the_array_and_the_shape(bad: object, got: str) -> None:
    with pytest.raises(ValueError, match=rf"^points_map: expected shape \(N, 3\), got {got}$"):
        check_points(bad, "points_map")  # type: ignore[arg-type]


def test_check_points_refuses_nan_and_inf_unless_told() -> None:
    pts = np.zeros((100, 3))
    pts[3, 1] = np.nan
    pts[7, 2] = -np.inf
    with pytest.raises(ValueError, match=r"^views\['a'\]: expected finite coordinates, got 2 NaN or infinite of 300$"):
        check_points(pts, "views['a']")
    kept = check_points(pts, "P_cam", finite=False)  # NaN rows mean "no point" there
    assert np.isnan(kept[3, 1]) and np.isinf(kept[7, 2])
    with pytest.raises(ValueError, match=r"^P: expected numbers of shape \(N, 3\), got list \[\['a', 'b', 'c'\]\]$"):
        check_points([["a", "b", "c"]], "P")
    with pytest.raises(ValueError, match=r"^points: expected numbers of shape \(N, 3\), got list"):
        check_points([[1.0, 2.0, 3.0], [1.0, 2.0]])  # ragged
    with pytest.raises(ValueError, match=r"^transform: expected numbers of shape \(4, 4\), got str 'eye'$"):
        check_transform("eye")


def test_check_uv() -> None:
    assert check_uv([[1.0, float("nan")]]).shape == (1, 2)  # NaN allowed by default: no stripe there
    with pytest.raises(ValueError, match=r"^uv: expected shape \(N, 2\), got \(4,\)$"):
        check_uv(np.zeros(4))
    with pytest.raises(ValueError, match=r"^corners: expected finite coordinates, got 1 NaN or infinite of 2$"):
        check_uv([[1.0, float("nan")]], "corners", finite=True)


def test_check_finite() -> None:
    assert check_finite("focal_m", "0.004") == 0.004
    with pytest.raises(ValueError, match=r"^focal_m: expected a number, got None$"):
        check_finite("focal_m", None)
    with pytest.raises(ValueError, match=r"^focal_m: expected a finite number, got inf$"):
        check_finite("focal_m", math.inf)
    with pytest.raises(ValueError, match=r"^focal_m: expected a number > 0, got 0.0$"):
        check_finite("focal_m", 0, positive=True)


def test_check_transform_errors() -> None:
    T = np.eye(4)
    T[:3, :3] = rotation((0.9, 0.1, -0.3, 0.2))
    T[:3, 3] = [1.0, -2.0, 0.5]
    np.testing.assert_array_equal(check_transform(T), T)
    with pytest.raises(ValueError, match=r"^initial: expected shape \(4, 4\), got \(3, 3\)$"):
        check_transform(np.eye(3), "initial")
    nan = T.copy()
    nan[0, 3] = np.nan
    with pytest.raises(ValueError, match=r"^A2B: expected finite values, got"):
        check_transform(nan, "A2B")
    with pytest.raises(ValueError, match=r"^transform: expected an orthonormal right-handed rotation"):
        check_transform(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match=r"^transform: expected an orthonormal right-handed rotation"):
        check_transform(np.diag([1.0, -1.0, 1.0, 1.0]))  # a mirror is orthonormal but not a rotation
    row = T.copy()
    row[3] = [0.0, 0.0, 0.1, 1.0]
    with pytest.raises(ValueError, match=r"^transform: expected the bottom row 0 0 0 1, got \[0.0, 0.0, 0.1, 1.0\]$"):
        check_transform(row)


@settings(max_examples=60, deadline=None)
@given(st.tuples(unit, unit, unit, unit).filter(lambda q: np.linalg.norm(q) > 0.1),
       st.tuples(unit, unit, unit), st.integers(0, 20), st.integers(0, 2**32 - 1))
def test_transform_points_rotates_then_translates(q: tuple[float, float, float, float],
                                                  t: tuple[float, float, float], n: int, seed: int) -> None:
    R = rotation(q)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    P = np.random.default_rng(seed).uniform(-5.0, 5.0, (n, 3))
    out = transform_points(T, P)
    assert out.shape == (n, 3)
    for p, o in zip(P, out, strict=True):  # one point at a time, as the definition says
        np.testing.assert_allclose(o, R @ p + np.asarray(t), atol=1e-12)
    if n:  # distances between points are kept (rigid)
        np.testing.assert_allclose(np.linalg.norm(out - out[0], axis=1), np.linalg.norm(P - P[0], axis=1), atol=1e-9)
    # and the inverse brings them back
    back = np.eye(4)
    back[:3, :3], back[:3, 3] = R.T, -R.T @ np.asarray(t)
    np.testing.assert_allclose(transform_points(back, out), P, atol=1e-9)


def test_transform_points_keeps_nan_rows_and_names_bad_shapes() -> None:
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    out = transform_points(T, [[0.0, 0.0, 0.0], [np.nan, np.nan, np.nan]])
    np.testing.assert_array_equal(out[0], [1.0, 2.0, 3.0])
    assert np.isnan(out[1]).all()
    with pytest.raises(ValueError, match=r"^P_cam: expected shape \(N, 3\), got \(3,\)$"):
        transform_points(T, np.zeros(3), "P_cam")
    with pytest.raises(ValueError, match=r"^A2B: expected shape \(4, 4\), got \(3, 4\)$"):
        transform_points(T[:3], np.zeros((1, 3)))


def test_the_fusion_apply_is_the_shared_transform() -> None:
    """``triscan.fusion.fuser.apply`` stays importable under its documented name."""
    from triscan.fusion.fuser import apply

    assert apply is transform_points


def test_the_shared_modules_need_only_the_standard_library_and_numpy() -> None:
    """Agent, fusion and tools import these; a robot's install (the agent extra) must carry them."""
    import subprocess
    import sys

    code = ("import sys; before = set(sys.modules); "
            "import triscan.protocol.atomic, triscan.protocol.checks, triscan.protocol.geometry; "
            "print(' '.join(sorted(set(sys.modules) - before)))")
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert "triscan.protocol.geometry" in loaded  # the probe itself worked
    outside = sorted({m.split(".")[0] for m in loaded} - set(sys.stdlib_module_names) - {"numpy", "triscan"})
    assert outside == []
    assert not [m for m in loaded if m.startswith(("triscan.agent", "triscan.fusion", "triscan.sim_scenes"))]
