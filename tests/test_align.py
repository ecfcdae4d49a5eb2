"""Per-robot alignment on synthetic scenes: odometry errors of a robot's view are undone."""

from __future__ import annotations

import numpy as np
import pytest

from triscan.fusion.align import (
    AlignSettings,
    align_fleet,
    estimate_correction,
    floor_to_z,
    follow_links,
    se2_transform,
)
from triscan.protocol.checks import check_transform
from triscan.protocol.geometry import transform_points

# boxes: centre x, y (m), size x, y, z (m), yaw (rad)
BOXES = [
    (0.30, 0.20, 0.20, 0.10, 0.08, 0.0),
    (-0.25, 0.35, 0.12, 0.30, 0.15, 0.5),
    (0.05, -0.40, 0.40, 0.06, 0.05, -0.3),
    (-0.40, -0.15, 0.10, 0.10, 0.20, 0.9),
]


def sample_scene(rng: np.random.Generator, density_per_m2: float, half_m: float = 0.7) -> np.ndarray:
    """Points on a floor square of side 2 * half_m and on the visible faces of BOXES, m."""
    parts = []
    n_floor = int(density_per_m2 * (2 * half_m) ** 2)
    floor = np.column_stack([rng.uniform(-half_m, half_m, (n_floor, 2)), np.zeros(n_floor)])
    parts.append(floor)
    for cx, cy, sx, sy, sz, yaw in BOXES:
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s], [s, c]])
        faces = [  # (axis fixed, value) for the 4 sides and the top, in box coordinates
            ("x", +sx / 2), ("x", -sx / 2), ("y", +sy / 2), ("y", -sy / 2), ("z", sz),
        ]
        for axis, val in faces:
            if axis == "z":
                area = sx * sy
                n = int(density_per_m2 * area)
                u = np.column_stack([rng.uniform(-sx / 2, sx / 2, n), rng.uniform(-sy / 2, sy / 2, n)])
                z = np.full(n, sz)
            else:
                extent = sy if axis == "x" else sx
                area = extent * sz
                n = int(density_per_m2 * area)
                along = rng.uniform(-extent / 2, extent / 2, n)
                u = (np.column_stack([np.full(n, val), along]) if axis == "x"
                     else np.column_stack([along, np.full(n, val)]))
                z = rng.uniform(0, sz, n)
            xy = u @ rot.T + [cx, cy]
            parts.append(np.column_stack([xy, z]))
    return np.concatenate(parts)


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(7)
    reference = sample_scene(rng, 40_000)
    view = sample_scene(rng, 15_000)
    view = view[view[:, 0] > -0.5]  # the robot sees most, not all, of the scene
    view = view + rng.normal(0.0, 0.001, view.shape)  # 1 mm scanner noise
    return reference, view


@pytest.mark.parametrize(
    ("dx_m", "dy_m", "dyaw_deg"),
    [(0.015, 0.0, 2.0), (-0.010, 0.012, -2.0), (0.0, -0.015, 1.0), (0.02, 0.02, 0.0)],
)
def test_odometry_error_is_undone(scene, dx_m, dy_m, dyaw_deg):
    reference, view = scene
    error = se2_transform(dx_m, dy_m, np.radians(dyaw_deg))
    corr = estimate_correction(transform_points(error, view), reference, max_dist_m=0.05)
    assert corr.converged, corr.reason
    residual = corr.transform @ error  # identity if the error is fully undone
    assert np.linalg.norm(residual[:3, 3]) < 0.002
    yaw_err = np.degrees(np.arctan2(residual[1, 0], residual[0, 0]))
    assert abs(yaw_err) < 0.3
    # height, roll and pitch untouched
    np.testing.assert_allclose(corr.transform[2], [0, 0, 1, 0], atol=1e-12)
    assert corr.rmse_m < 0.003
    assert corr.fitness > 0.8
    check_transform(corr.transform)


def test_initial_guess_is_composed_and_its_height_kept(scene):
    reference, view = scene
    error = se2_transform(0.012, -0.008, np.radians(1.5))
    guess = se2_transform(-0.010, 0.006, np.radians(-1.0))  # most of the way back
    corr = estimate_correction(transform_points(error, view), reference, initial=guess)
    assert corr.converged, corr.reason
    residual = corr.transform @ error
    assert np.linalg.norm(residual[:3, 3]) < 0.002
    # a height in the initial guess is the floor fit's business: kept as it came
    lifted = guess.copy()
    lifted[2, 3] = 0.004
    corr_z = estimate_correction(transform_points(error, view), reference, initial=lifted, max_dist_m=0.05)
    assert corr_z.transform[2, 3] == pytest.approx(0.004)


def test_tilted_floor_normal_rotates_about_that_normal(scene):
    reference, view = scene
    tilt = np.eye(4)
    tilt[:3, :3] = floor_to_z([0.0, 0.2, 1.0]).T  # map whose floor normal is (0, .2, 1)
    normal = tilt[:3, :3] @ [0.0, 0.0, 1.0]
    error = tilt @ se2_transform(0.01, -0.01, np.radians(1.5)) @ tilt.T
    ref_t = transform_points(tilt, reference)
    corr = estimate_correction(transform_points(error @ tilt, view), ref_t, floor_normal=normal)
    assert corr.converged, corr.reason
    residual = corr.transform @ error
    assert np.linalg.norm(residual[:3, 3]) < 0.002
    # the correction moves nothing along the floor normal
    assert abs(normal @ corr.transform[:3, 3]) < 1e-9


def test_refuses_without_overlap(scene):
    reference, view = scene
    far = transform_points(se2_transform(3.0, 0.0, 0.0), view)
    corr = estimate_correction(far, reference)
    assert not corr.converged
    assert "overlap" in corr.reason
    np.testing.assert_array_equal(corr.transform, np.eye(4))


def test_refuses_small_overlap(scene):
    reference, view = scene
    part = view[view[:, 0] > 0.15]  # a part of the scene ...
    other = part + np.array([1.6, 0.0, 0.0])  # ... plus much the reference never saw
    mixed = np.concatenate([part, other, other + np.array([0.5, 0, 0]), other + np.array([1.0, 0, 0])])
    corr = estimate_correction(mixed, reference, settings=AlignSettings(min_fitness=0.5))
    assert not corr.converged
    assert "fitness" in corr.reason, corr.reason


def test_refuses_floor_only_view():
    rng = np.random.default_rng(8)
    floor = np.column_stack([rng.uniform(-1, 1, (20_000, 2)), rng.normal(0, 5e-4, 20_000)])
    view = floor[:5000] + np.array([0.01, 0.0, 0.0])
    corr = estimate_correction(view, floor)
    assert not corr.converged
    assert "degenerate" in corr.reason


def test_validation_errors():
    pts = np.zeros((200, 3))
    with pytest.raises(ValueError, match=r"robot_points_map: expected shape \(N, 3\), got \(3,\)"):
        estimate_correction(np.zeros(3), pts)
    with pytest.raises(ValueError, match=r"initial: expected shape \(4, 4\), got \(3, 3\)"):
        estimate_correction(pts, pts, initial=np.eye(3))
    with pytest.raises(ValueError, match=r"orthonormal"):
        estimate_correction(pts, pts, initial=np.diag([2.0, 1, 1, 1]))
    with pytest.raises(ValueError, match=r"max_dist_m > 0"):
        estimate_correction(pts, pts, max_dist_m=0.0)
    with pytest.raises(ValueError, match=r"non-zero floor_normal"):
        floor_to_z([0, 0, 0])
    corr = estimate_correction(pts[:10], pts)
    assert not corr.converged and "too few points" in corr.reason


def test_floor_to_z_maps_normal_to_z():
    for n in ([0, 0, 1], [0, 0, -1], [1, 2, 3], [1, 0, 0]):
        r = floor_to_z(n)
        np.testing.assert_allclose(r @ (np.array(n) / np.linalg.norm(n)), [0, 0, 1], atol=1e-12)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)


def test_against_voxel_map_centroids(scene):
    """The service aligns to the fused map's 5 mm voxel centroids, not to raw points."""
    from triscan.fusion.voxelmap import VoxelMap

    reference, view = scene
    rng = np.random.default_rng(9)
    vmap = VoxelMap(0.005)
    vmap.insert(reference + rng.normal(0.0, 0.001, reference.shape), 0)
    error = se2_transform(0.03, -0.02, np.radians(3.0))
    corr = estimate_correction(transform_points(error, view), vmap.centroids())
    assert corr.converged, corr.reason
    residual = corr.transform @ error
    assert np.linalg.norm(residual[:3, 3]) < 0.002
    assert abs(np.degrees(np.arctan2(residual[1, 0], residual[0, 0]))) < 0.3


# -- the whole fleet at once -----------------------------------------------------------------


def wall_points(rng: np.random.Generator, x0: float, y0: float, x1: float, y1: float, height_m: float,
                n: int, noise_m: float = 0.0005) -> np.ndarray:
    """Points on a vertical wall segment (x0, y0)-(x1, y1), 0..height_m high, m."""
    t = rng.uniform(0, 1, n)
    z = rng.uniform(0.0, height_m, n)
    p = np.column_stack([x0 + t * (x1 - x0), y0 + t * (y1 - y0), z])
    return p + rng.normal(0.0, noise_m, p.shape)


def corner_view(rng: np.random.Generator) -> np.ndarray:
    """A corner of two walls facing +x and +y: constrains x, y and yaw."""
    return np.concatenate([wall_points(rng, 0.0, 0.0, 0.0, 0.4, 0.1, 1500),
                           wall_points(rng, 0.0, 0.0, 0.4, 0.0, 0.1, 1500)])


SURE_COV = np.diag([1e-8, 1e-8, 1e-8])
UNSURE_COV = np.diag([1e-4, 1e-4, np.radians(1.0) ** 2])


def test_fleet_undoes_the_unsure_robots_error_against_the_sure_one() -> None:
    rng = np.random.default_rng(1)
    error = se2_transform(0.006, -0.004, np.radians(0.8))
    views = {"a": corner_view(rng), "b": transform_points(error, corner_view(rng))}
    origins = {"a": (0.3, 0.3, 0.04), "b": (0.3, 0.3, 0.04)}
    fleet = align_fleet(views, origins, priors={"a": SURE_COV, "b": UNSURE_COV})
    assert fleet.results["b"].converged and fleet.constrained["b"] == ("x", "y", "yaw")
    assert np.allclose(fleet.corrections["b"] @ error, np.eye(4), atol=5e-4)
    assert np.allclose(fleet.corrections["a"], np.eye(4), atol=1e-4)
    assert fleet.pairs[("a", "b")] > 1000 and fleet.results["b"].rmse_m < 0.002


def test_fleet_corrects_only_what_the_overlap_constrains() -> None:
    # both see one straight wall facing +x, b a stretch in the middle of what a sees: b's error
    # across it (x) is undone, its error along it (y) cannot be seen and stays at odometry
    rng = np.random.default_rng(2)
    error = se2_transform(0.006, 0.008, 0.0)
    views = {"a": wall_points(rng, 0.0, 0.0, 0.0, 0.4, 0.1, 2000),
             "b": transform_points(error, wall_points(rng, 0.0, 0.1, 0.0, 0.3, 0.1, 1000))}
    origins = {"a": (0.3, 0.2, 0.04), "b": (0.3, 0.2, 0.04)}
    fleet = align_fleet(views, origins, priors={"a": SURE_COV, "b": UNSURE_COV})
    t = fleet.corrections["b"][:2, 3]
    assert "x" in fleet.constrained["b"] and "y" not in fleet.constrained["b"]
    assert t[0] == pytest.approx(-0.006, abs=5e-4) and abs(t[1]) < 5e-4


def test_fleet_never_matches_a_face_to_the_back_of_its_wall() -> None:
    # a and b stand on either side of a 20 mm thick wall: each sees its own face; the faces are
    # 20 mm apart with parallel normals, but they face opposite robots, so they do not match
    rng = np.random.default_rng(3)
    views = {"a": wall_points(rng, 0.0, 0.0, 0.0, 0.4, 0.1, 2000),
             "b": wall_points(rng, 0.02, 0.0, 0.02, 0.4, 0.1, 2000)}
    origins = {"a": (-0.3, 0.2, 0.04), "b": (0.3, 0.2, 0.04)}
    fleet = align_fleet(views, origins)
    assert not fleet.pairs
    assert not fleet.results["a"].converged and "no overlap" in fleet.results["a"].reason
    assert all(np.array_equal(c, np.eye(4)) for c in fleet.corrections.values())


def test_fleet_rejects_bad_views() -> None:
    with pytest.raises(ValueError, match="views"):
        align_fleet({"a": np.zeros((5, 2))}, {"a": (0, 0)})
    with pytest.raises(ValueError, match="no origin"):
        align_fleet({"a": np.zeros((5, 3))}, {})
    with pytest.raises(ValueError, match="origins"):
        align_fleet({"a": np.zeros((5, 3))}, {"a": (0, 0, 0, 0)})


def test_an_odometry_link_carries_a_stop_nobody_else_saw_with_the_robot_s_chain() -> None:
    """A pose graph's odometry edge (``links``): robot b's first stop overlaps robot a (sure) and is
    corrected against it; b's second stop, 1 m on, sees a corner nobody else saw. Without the link
    it stays at odometry, 7 mm off; with it, it moves with the first stop and keeps only the drift
    the odometry made between the two."""
    rng = np.random.default_rng(7)
    first = se2_transform(0.006, -0.004, np.radians(0.8))
    drift = se2_transform(0.001, 0.0005, np.radians(0.05))
    second = drift @ first
    far = transform_points(se2_transform(1.0, 0.0, 0.0), corner_view(rng))
    views = {"a": corner_view(rng), "b1": transform_points(first, corner_view(rng)),
             "b2": transform_points(second, far)}
    origins = {"a": (0.3, 0.3, 0.04), "b1": (0.3, 0.3, 0.04), "b2": (1.3, 0.3, 0.04)}
    priors = {"a": SURE_COV, "b1": UNSURE_COV, "b2": UNSURE_COV}
    here = np.array([[1.2, 0.2, 0.05]])

    def off_mm(T: np.ndarray) -> float:
        return float(1e3 * np.linalg.norm(transform_points(T @ second, here) - here))

    alone = align_fleet(views, origins, priors=priors)
    assert not alone.results["b2"].converged and "no overlap" in alone.results["b2"].reason
    assert off_mm(alone.corrections["b2"]) > 6.0
    link = {("b1", "b2"): np.diag([0.0015**2, 0.0015**2, np.radians(0.1) ** 2])}
    graph = align_fleet(views, origins, priors=priors, links=link)
    assert graph.results["b2"].converged and graph.results["b2"].reason == "moved with its odometry chain"
    assert np.allclose(graph.corrections["b1"] @ first, np.eye(4), atol=1e-3)  # b1 still fits a
    assert off_mm(graph.corrections["b2"]) < 2.5  # what is left: the drift between the stops
    with pytest.raises(ValueError, match="pair of two views"):
        align_fleet(views, origins, links={("b1", "b1"): np.eye(3)})
    with pytest.raises(ValueError, match="finite"):
        align_fleet(views, origins, links={("b1", "b2"): np.full((3, 3), np.nan)})


def test_a_stop_with_no_surfaces_of_its_own_takes_the_graphs_answer_from_its_link() -> None:
    """``follow_links``: a view no overlap placed, linked to a placed one, gets the information-
    weighted mean of its prior (identity) and its neighbour's correction at its position."""
    nb = se2_transform(-0.006, 0.004, np.radians(-0.8))
    pos = np.array([1.0, 0.5])
    tight = np.diag([1e-6, 1e-6, np.radians(0.05) ** 2])
    got = follow_links({"b1": nb}, {"b1"}, {("b1", "b2"): tight}, {"b2": (1.0, 0.5, 0.04)},
                       {"b2": UNSURE_COV})
    here = np.append(pos, 0.0)[None, :]
    # a tight link next to a loose prior: b2 moves (almost) as b1 does where b2 stands
    assert np.allclose(transform_points(got["b2"], here), transform_points(nb, here), atol=2e-4)
    loose = follow_links({"b1": nb}, {"b1"}, {("b1", "b2"): UNSURE_COV}, {"b2": pos}, {"b2": UNSURE_COV})
    # link and prior equally sure: half way
    half = (transform_points(nb, here) + here) / 2
    assert np.allclose(transform_points(loose["b2"], here), half, atol=1e-4)
    assert follow_links({"b1": nb}, {"b1"}, {}, {"b2": pos}, {}) == {}  # nothing links it: it stays out


def test_robot_bodies_are_left_out_of_the_views() -> None:
    """A point within the cube's half edge plus the margin of a place a robot stood (in its own x
    and y, yaw included) leaves every view; the rest stay, in order."""
    from triscan.fusion.fleet_align import off_robot_bodies
    from triscan.fusion.obstacles import ObstacleSettings

    s = ObstacleSettings()
    half = s.crossing.cube_m / 2 + s.robot_margin_m
    bodies = np.array([[0.5, 0.0, np.radians(45.0)], [-0.4, 0.3, 0.0]])
    # along the first robot's diagonal its square reaches half * sqrt(2): inside; along x, beyond half: out
    inside = np.array([[0.5 + 0.99 * half, 0.0, 0.03], [-0.4 + 0.9 * half, 0.3 - 0.9 * half, 0.05]])
    outside = np.array([[0.5 + 1.01 * half * np.sqrt(2), 0.0, 0.03], [-0.4 + 1.05 * half, 0.3, 0.05],
                        [0.0, 0.0, 0.04]])
    views = {"a": np.concatenate([outside[:2], inside, outside[2:]]), "b": outside.copy()}
    got = off_robot_bodies(views, bodies, s)
    assert np.array_equal(got["a"], outside) and np.array_equal(got["b"], outside)
    assert off_robot_bodies(views, np.zeros((0, 3)), s)["a"] is views["a"]
