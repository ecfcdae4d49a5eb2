"""Obstacle segmentation on synthetic scans of known geometry.

Scenes are trimesh boxes (obstacles, walls, steps) on a floor slab with rectangular pits cut
into it. Each "robot" scans them by Open3D ray casting from its scanner's position, keeping only
points its laser also reaches (triangulation needs both), so views are partial like the real ones:
fronts and tops, never backs, with shadows. Points get 1 mm of noise and are voxelised at 5 mm
with counts and robot bit masks, as the fusion map keeps them.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from triscan.fusion.crossing import CrossingSettings, cross_gap, cross_step, pass_gateway
from triscan.fusion.floor import FloorSettings, fit_floor
from triscan.fusion.obstacles import (
    JSON_KEYS,
    KINDS,
    Obstacle,
    ObstacleSettings,
    summarise,
    to_json_dict,
)

VOXEL_M = 0.005


@dataclass(frozen=True)
class Box:
    """Axis-aligned box standing on the floor: centre (x, y), size (sx, sy, height) in metres."""

    x: float
    y: float
    sx: float
    sy: float
    h: float


@dataclass(frozen=True)
class Pit:
    """Axis-aligned rectangular pit: centre (x, y), size (sx, sy), depth (m)."""

    x: float
    y: float
    sx: float
    sy: float
    depth: float


@dataclass(frozen=True)
class Scanner:
    """A robot's scanner: camera at (x, y, z), laser 60 mm beside it, scanning a floor window."""

    robot: str
    x: float
    y: float
    z: float
    window: tuple[float, float, float, float]  # x0, x1, y0, y1 of the floor area swept (m)


def scene_mesh(boxes: list[Box], pits: list[Pit], extent: float = 1.6) -> trimesh.Trimesh:
    """Floor slab (top at z = 0) with pits cut out, pit bottoms, and boxes."""
    xs = {-extent, extent}
    ys = {-extent, extent}
    for p in pits:
        xs |= {p.x - p.sx / 2, p.x + p.sx / 2}
        ys |= {p.y - p.sy / 2, p.y + p.sy / 2}
    gx, gy = sorted(xs), sorted(ys)
    parts = []
    for x0, x1 in itertools.pairwise(gx):
        for y0, y1 in itertools.pairwise(gy):
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            inside = any(abs(cx - p.x) < p.sx / 2 and abs(cy - p.y) < p.sy / 2 for p in pits)
            if not inside:
                parts.append(_box(cx, cy, x1 - x0, y1 - y0, -0.2, 0.0))
    for p in pits:
        parts.append(_box(p.x, p.y, p.sx, p.sy, -0.2, -p.depth))
    for b in boxes:
        parts.append(_box(b.x, b.y, b.sx, b.sy, 0.0, b.h))
    mesh = trimesh.util.concatenate(parts)
    assert isinstance(mesh, trimesh.Trimesh)
    return mesh


def _box(cx: float, cy: float, sx: float, sy: float, z0: float, z1: float) -> trimesh.Trimesh:
    t = np.eye(4)
    t[:3, 3] = [cx, cy, (z0 + z1) / 2]
    return trimesh.creation.box(extents=[sx, sy, z1 - z0], transform=t)


def scan(
    mesh: trimesh.Trimesh, scanners: list[Scanner], seed: int = 0, spacing_m: float = 0.0025,
    drop: tuple[float, float, float, float] | None = None,
    keep_fn: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Ray-cast every scanner, add 1 mm noise, voxelise at 5 mm.

    Returns voxel centroids (M, 3) m, robot bit masks (M,) uint64, counts (M,), robot ids.
    ``drop`` = (x0, x1, y0, y1) removes every point there (an area nobody observed); ``keep_fn``
    maps points (N, 3) to the mask of those kept.
    """
    rng = np.random.default_rng(seed)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor.from_numpy(np.asarray(mesh.vertices, np.float32)),
        o3d.core.Tensor.from_numpy(np.asarray(mesh.faces, np.uint32)),
    )
    pts, bots = [], []
    ids = [sc.robot for sc in scanners]
    for r, sc in enumerate(scanners):
        x0, x1, y0, y1 = sc.window
        gx, gy = np.meshgrid(np.arange(x0, x1, spacing_m), np.arange(y0, y1, spacing_m))
        target = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
        origin = np.array([sc.x, sc.y, sc.z])
        d = target - origin
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        rays = np.hstack([np.repeat(origin[None], len(d), 0), d]).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor.from_numpy(rays))["t_hit"].numpy()
        ok = np.isfinite(t)
        hit = origin + d[ok] * t[ok, None]
        laser = origin + np.array([0.0, 0.06, 0.0])  # triangulation: the laser must reach it too
        dl = hit - laser
        dist = np.linalg.norm(dl, axis=1)
        lrays = np.hstack([np.repeat(laser[None], len(hit), 0), dl / dist[:, None]])
        tl = scene.cast_rays(o3d.core.Tensor.from_numpy(lrays.astype(np.float32)))["t_hit"].numpy()
        hit = hit[tl >= dist - 1e-3]
        hit = hit + rng.normal(0.0, 0.001, hit.shape)
        pts.append(hit)
        bots.append(np.full(len(hit), r))
    p = np.concatenate(pts)
    robot = np.concatenate(bots)
    if drop is not None:
        x0, x1, y0, y1 = drop
        keep = ~((p[:, 0] > x0) & (p[:, 0] < x1) & (p[:, 1] > y0) & (p[:, 1] < y1))
        p, robot = p[keep], robot[keep]
    if keep_fn is not None:
        mask = keep_fn(p)
        p, robot = p[mask], robot[mask]
    k = np.floor(p / VOXEL_M).astype(np.int64) + (1 << 20)
    keys = (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]
    _, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    sums = np.stack([np.bincount(inv, p[:, a], len(counts)) for a in range(3)], axis=1)
    masks = np.zeros(len(counts), np.uint64)
    np.bitwise_or.at(masks, inv, np.left_shift(np.uint64(1), robot.astype(np.uint64)))
    return sums / counts[:, None], masks, counts, ids


def three_robots(z: float = 0.25, window: tuple[float, float, float, float] = (
        0.1, 2.0, -0.6, 0.6)) -> list[Scanner]:
    """Three robots on the -x side, their rear scanners looking +x across the scene."""
    return [
        Scanner("r1", -0.1, -0.4, z, window),
        Scanner("r2", -0.1, 0.0, z, window),
        Scanner("r3", -0.1, 0.4, z, window),
    ]


def run(boxes: list[Box], pits: list[Pit], scanners: list[Scanner] | None = None,
        **kw: object) -> list[Obstacle]:
    mesh = scene_mesh(boxes, pits)
    pts, masks, counts, ids = scan(mesh, scanners or three_robots(), **kw)  # type: ignore[arg-type]
    return summarise(pts, masks, counts, ids, ObstacleSettings(voxel_m=VOXEL_M))


def of_kind(obs: list[Obstacle], kind: str) -> list[Obstacle]:
    return [o for o in obs if o.kind == kind]


# -- raised regions ---------------------------------------------------------------------------


def test_box_60x60x40() -> None:
    obs = run([Box(0.5, 0.05, 0.06, 0.06, 0.04)], [])
    assert [o.kind for o in obs] == ["obstacle"]
    o = obs[0]
    assert o.x_m == pytest.approx(0.5, abs=0.01) and o.y_m == pytest.approx(0.05, abs=0.01)
    assert o.height_mm == pytest.approx(40, abs=5)
    assert o.width_mm == pytest.approx(60, abs=5) and o.length_mm == pytest.approx(60, abs=5)
    # seen to drop on both sides: its top is known to be 60 mm deep, too shallow for the
    # counterweight of CROSSING.md's step rule (n_b*L = 200 mm): nobody climbs it, go round
    assert o.crossing.robots_needed is None and not o.crossing.feasible
    assert cross_step(0.04, 0.06, CrossingSettings()).robots_needed is None
    assert "top depth" in o.crossing.rule
    assert o.observed_by == ("r1", "r2", "r3")


def test_wall_is_long_and_thin() -> None:
    obs = run([Box(0.5, 0.0, 0.02, 0.5, 0.1)], [])
    assert [o.kind for o in obs] == ["wall"]
    o = obs[0]
    assert o.width_mm == pytest.approx(20, abs=5) and o.length_mm == pytest.approx(500, abs=5)
    assert o.height_mm == pytest.approx(100, abs=5)
    assert o.x_m == pytest.approx(0.5, abs=0.01) and o.y_m == pytest.approx(0.0, abs=0.01)
    # the width is measured across the wall: along map x
    assert abs(math.cos(o.heading_rad)) == pytest.approx(1.0, abs=0.01)
    assert o.crossing.robots_needed == cross_step(0.1).robots_needed


@pytest.mark.parametrize("height_m", [0.03, 0.08, 0.15])
def test_wide_platform_is_a_step(height_m: float) -> None:
    obs = run([Box(0.6, 0.0, 0.3, 0.4, height_m)], [], three_robots(z=0.3))  # tops in view
    assert [o.kind for o in obs] == ["step"]
    o = obs[0]
    assert o.height_mm == pytest.approx(height_m * 1e3, abs=5)
    assert o.width_mm == pytest.approx(300, abs=6) and o.length_mm == pytest.approx(400, abs=6)
    assert o.x_m == pytest.approx(0.6, abs=0.01) and o.y_m == pytest.approx(0.0, abs=0.01)
    truth = cross_step(height_m, 0.4)
    assert o.crossing.robots_needed == truth.robots_needed
    assert o.crossing.feasible == truth.feasible
    assert o.to_dict()["top_depth_known"] in (True, False)
    assert o.top_depth_mm is not None and o.top_depth_mm >= 390


def test_step_seen_from_both_sides_knows_its_depth() -> None:
    window = (-0.3, 1.5, -0.6, 0.6)
    scanners = [*three_robots(window=window), Scanner("r4", 1.5, 0.0, 0.35, window)]
    obs = run([Box(0.6, 0.0, 0.3, 0.4, 0.08)], [], scanners)
    (o,) = of_kind(obs, "step")
    assert o.crossing.top_depth_known is True and o.crossing.robots_needed == 3


# -- pits -------------------------------------------------------------------------------------


def test_trench_60_wide_300_long_40_deep() -> None:
    scanners = [*three_robots(), Scanner("r4", 0.3, 0.0, 0.3, (0.35, 0.7, -0.3, 0.3))]
    obs = run([], [Pit(0.5, 0.0, 0.06, 0.3, 0.04)], scanners)
    assert [o.kind for o in obs] == ["trench"]
    o = obs[0]
    assert o.x_m == pytest.approx(0.5, abs=0.01) and o.y_m == pytest.approx(0.0, abs=0.01)
    assert o.width_mm == pytest.approx(60, abs=5) and o.length_mm == pytest.approx(300, abs=8)
    assert o.height_mm == pytest.approx(40, abs=5)
    truth = cross_gap(0.06)
    assert o.crossing.robots_needed == truth.robots_needed == 2
    assert o.crossing.bridge_robots == truth.bridge_robots
    d = o.to_dict()
    assert d["bridge_robots"] == 3 and d["top_depth_known"] is None


def test_trench_seen_from_afar_only_its_far_wall() -> None:
    # from 0.6 m away at 0.25 m height the bottom is in the near rim's shadow
    obs = run([], [Pit(0.5, 0.0, 0.06, 0.3, 0.04)])
    (o,) = obs
    assert o.kind == "trench"
    assert o.width_mm == pytest.approx(60, abs=5)
    assert 15 <= o.height_mm <= 45  # the deepest point seen: a lower bound
    assert o.crossing.robots_needed == cross_gap(0.06).robots_needed


def test_square_hole() -> None:
    scanners = [*three_robots(), Scanner("r4", 0.3, 0.0, 0.35, (0.35, 0.8, -0.3, 0.3))]
    obs = run([], [Pit(0.55, 0.0, 0.15, 0.15, 0.05)], scanners)
    (o,) = obs
    assert o.kind == "hole"
    assert o.width_mm == pytest.approx(150, abs=5) and o.length_mm == pytest.approx(150, abs=5)
    assert o.crossing.robots_needed == cross_gap(0.15).robots_needed == 4


def test_unobserved_floor_is_never_a_hole() -> None:
    obs = run([Box(0.5, 0.3, 0.06, 0.06, 0.04)], [], drop=(0.4, 0.7, -0.2, 0.1))
    assert of_kind(obs, "hole") == [] and of_kind(obs, "trench") == []
    assert [o.kind for o in obs] == ["obstacle"]


# -- gateways ---------------------------------------------------------------------------------


def test_gateway_of_150_mm_between_two_boxes() -> None:
    boxes = [Box(0.5, -0.125, 0.1, 0.1, 0.08), Box(0.5, 0.125, 0.1, 0.1, 0.08)]
    obs = run(boxes, [])
    assert sorted(o.kind for o in obs) == ["gateway", "obstacle", "obstacle"]
    (gw,) = of_kind(obs, "gateway")
    assert gw.width_mm == pytest.approx(150, abs=5)
    assert gw.x_m == pytest.approx(0.5, abs=0.01) and gw.y_m == pytest.approx(0.0, abs=0.01)
    truth = pass_gateway(0.15)
    assert (gw.crossing.robots_needed, gw.crossing.organism_width) == (1, 1)
    assert gw.crossing.feasible is truth.feasible
    assert gw.crossing.robots_needed == 1 and gw.crossing.organism_width == 1
    assert gw.length_mm == pytest.approx(100, abs=8)


def test_gap_in_a_wall_narrower_than_a_robot_is_impassable() -> None:
    boxes = [Box(0.5, -0.305, 0.02, 0.5, 0.1), Box(0.5, 0.305, 0.02, 0.5, 0.1)]
    obs = run(boxes, [])
    (gw,) = of_kind(obs, "gateway")
    assert gw.width_mm == pytest.approx(110, abs=5)
    assert gw.crossing.robots_needed is None and not gw.crossing.feasible


def test_far_apart_boxes_make_no_gateway() -> None:
    boxes = [Box(0.5, -0.4, 0.06, 0.06, 0.05), Box(0.5, 0.4, 0.06, 0.06, 0.05)]
    obs = run(boxes, [])
    assert [o.kind for o in obs] == ["obstacle", "obstacle"]


# -- everything at once -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def arena() -> list[Obstacle]:
    boxes = [
        Box(0.45, -0.45, 0.06, 0.06, 0.04),  # obstacle
        Box(0.5, -0.125, 0.1, 0.1, 0.08),  # gateway of 150 mm between these two
        Box(0.5, 0.125, 0.1, 0.1, 0.08),
        Box(0.95, 0.35, 0.3, 0.4, 0.08),  # step
    ]
    pits = [Pit(0.8, -0.35, 0.06, 0.3, 0.04)]  # trench
    window = (0.1, 2.5, -0.75, 0.75)
    scanners = [Scanner("r1", -0.1, -0.5, 0.3, window), Scanner("r2", -0.1, 0.0, 0.3, window),
                Scanner("r3", -0.1, 0.5, 0.3, window)]
    return run(boxes, pits, scanners)


def test_arena_kinds(arena: list[Obstacle]) -> None:
    assert sorted(o.kind for o in arena) == sorted(
        ["obstacle", "obstacle", "obstacle", "gateway", "step", "trench"])


def test_arena_dimensions(arena: list[Obstacle]) -> None:
    (step,) = of_kind(arena, "step")
    assert step.height_mm == pytest.approx(80, abs=5)
    assert step.crossing.robots_needed == cross_step(0.08, 0.4).robots_needed
    (trench,) = of_kind(arena, "trench")
    assert trench.width_mm == pytest.approx(60, abs=5)
    assert (trench.x_m, trench.y_m) == pytest.approx((0.8, -0.35), abs=0.01)
    (gw,) = of_kind(arena, "gateway")
    assert gw.width_mm == pytest.approx(150, abs=5)


def test_json_entries_have_the_issue_keys(arena: list[Obstacle]) -> None:
    doc = to_json_dict(arena)
    import json

    back = json.loads(json.dumps(doc))
    assert [o["id"] for o in back["obstacles"]] == list(range(1, len(arena) + 1))
    for entry in back["obstacles"]:
        assert list(entry)[: len(JSON_KEYS)] == list(JSON_KEYS)
        assert entry["kind"] in KINDS
        assert 0.0 <= entry["confidence"] <= 1.0
        assert entry["observed_by"] == sorted(entry["observed_by"])
        assert isinstance(entry["points"], int) and entry["points"] > 0
        assert (entry["bridge_robots"] is None) == (entry["kind"] not in ("hole", "trench"))
        assert (entry["top_depth_known"] is None) == (entry["kind"] != "step")


# -- inputs -----------------------------------------------------------------------------------


def test_robot_sets_equal_bit_masks() -> None:
    mesh = scene_mesh([Box(0.5, 0.0, 0.06, 0.06, 0.04)], [])
    pts, masks, counts, ids = scan(mesh, three_robots(), spacing_m=0.004)
    sets = [{r for i, r in enumerate(ids) if int(m) >> i & 1} for m in masks]
    a = summarise(pts, masks, counts, ids)
    b = summarise(pts, sets, counts, ids)
    assert [o.to_dict() for o in a] == [o.to_dict() for o in b]


@pytest.mark.parametrize(
    ("points", "mask", "counts", "match"),
    [
        (np.zeros((4,)), np.zeros(4, np.uint64), np.ones(4), r"expected shape \(N, 3\), got \(4,\)"),
        (np.zeros((4, 3)), np.zeros(3, np.uint64), np.ones(4), r"robot_mask: expected shape \(4,\)"),
        (np.zeros((4, 3)), np.zeros(4, np.uint64), np.ones(5), r"counts: expected shape \(4,\)"),
    ],
)
def test_bad_input(points: np.ndarray, mask: np.ndarray, counts: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        summarise(points, mask, counts, ["r1"])


def test_unknown_robot_in_sets() -> None:
    with pytest.raises(ValueError, match="robot 'r9' not in robot_ids"):
        summarise(np.zeros((2, 3)), [{"r1"}, {"r9"}], np.ones(2), ["r1"])


def test_settings_validate() -> None:
    with pytest.raises(ValueError, match="cell_m: expected >= voxel_m"):
        ObstacleSettings(voxel_m=0.01, cell_m=0.005)


# -- floor ------------------------------------------------------------------------------------


def test_floor_fit_on_tilted_floor_with_clutter() -> None:
    rng = np.random.default_rng(3)
    xy = rng.uniform(-1, 1, (20000, 2))
    tilt = math.radians(2.0)
    z = 0.01 + xy[:, 0] * math.tan(tilt) + rng.normal(0, 0.001, len(xy))
    clutter = np.column_stack([rng.uniform(-0.2, 0.2, (3000, 2)), rng.uniform(0.02, 0.1, 3000)])
    pts = np.vstack([np.column_stack([xy, z]), clutter])
    plane = fit_floor(pts)
    assert plane.tilt_rad == pytest.approx(tilt, abs=math.radians(0.1))
    assert plane.inliers[:20000].mean() > 0.99 and plane.inliers[20000:].mean() < 0.05
    assert plane.height_m([[0.0, 0.0, 0.01]])[0] == pytest.approx(0.0, abs=0.0005)
    assert plane.rms_m < 0.0015


def test_floor_prefers_the_large_plane_over_a_step_top() -> None:
    mesh = scene_mesh([Box(0.6, 0.0, 0.3, 0.4, 0.03)], [])
    pts, _, counts, _ = scan(mesh, three_robots(), spacing_m=0.004)
    plane = fit_floor(pts, counts)
    assert abs(plane.offset_m) < 0.002 and plane.tilt_rad < math.radians(0.3)


def test_no_floor_raises() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="no floor"):
        fit_floor(rng.uniform(0.2, 0.5, (1000, 3)))
    with pytest.raises(ValueError, match="no floor"):
        fit_floor(np.column_stack([rng.uniform(-1, 1, (500, 2)), rng.uniform(-0.04, 0.04, 500)]),
                  settings=FloorSettings(min_inlier_fraction=0.5))


def test_heights_are_floor_relative_on_a_tilted_offset_floor() -> None:
    mesh = scene_mesh([Box(0.5, 0.0, 0.06, 0.06, 0.04)], [])
    tilt = trimesh.transformations.rotation_matrix(math.radians(1.5), [0, 1, 0])
    tilt[2, 3] = 0.008
    mesh.apply_transform(tilt)
    pts, masks, counts, ids = scan(mesh, three_robots())
    (o,) = summarise(pts, masks, counts, ids)
    assert o.kind == "obstacle"
    assert o.height_mm == pytest.approx(40, abs=5)
    centre = tilt[:3, :3] @ np.array([0.5, 0.0, 0.0]) + tilt[:3, 3]
    assert (o.x_m, o.y_m) == pytest.approx((centre[0], centre[1]), abs=0.01)


def test_observed_by_names_only_the_robots_that_saw_it() -> None:
    boxes = [Box(0.5, -0.5, 0.06, 0.06, 0.04), Box(0.5, 0.5, 0.06, 0.06, 0.04)]
    scanners = [Scanner("left", -0.1, 0.5, 0.25, (0.1, 1.2, 0.2, 0.8)),
                Scanner("right", -0.1, -0.5, 0.25, (0.1, 1.2, -0.8, -0.2))]
    obs = run(boxes, [], scanners)
    assert [(o.kind, o.observed_by) for o in sorted(obs, key=lambda o: o.y_m)] == [
        ("obstacle", ("right",)), ("obstacle", ("left",))]
    assert all(0 < o.confidence < 1 for o in obs)


def test_a_floor_fitted_once_can_be_passed_in() -> None:
    mesh = scene_mesh([Box(0.5, 0.0, 0.06, 0.06, 0.04)], [])
    pts, masks, counts, ids = scan(mesh, three_robots(), spacing_m=0.004)
    plane = fit_floor(pts, counts)
    a = summarise(pts, masks, counts, ids, floor=plane)
    b = summarise(pts, masks, counts, ids)
    assert [o.to_dict() for o in a] == [o.to_dict() for o in b]


def test_robot_bodies_are_left_out_when_their_poses_are_given() -> None:
    mesh = scene_mesh([Box(0.5, 0.0, 0.1, 0.1, 0.1), Box(0.5, 0.4, 0.06, 0.06, 0.04)], [])
    pts, masks, counts, ids = scan(mesh, three_robots())
    assert len(of_kind(summarise(pts, masks, counts, ids), "obstacle")) == 2
    (o,) = summarise(pts, masks, counts, ids, robot_poses=[[0.5, 0.0, 0.0]])
    assert o.y_m == pytest.approx(0.4, abs=0.01)
    # a robot elsewhere leaves the box's far part: only its own footprint is left out
    shifted = summarise(pts, masks, counts, ids, robot_poses=[[0.5, 0.09, math.radians(30.0)]])
    assert len(of_kind(shifted, "obstacle")) == 2
    with pytest.raises(ValueError, match=r"robot_poses: expected finite shape \(R, 3\)"):
        summarise(pts, masks, counts, ids, robot_poses=[0.5, 0.0])


def test_stray_voxels_make_no_obstacle_and_no_hole() -> None:
    mesh = scene_mesh([Box(0.5, 0.0, 0.06, 0.06, 0.04)], [])
    pts, masks, counts, ids = scan(mesh, three_robots())
    rng = np.random.default_rng(7)
    stray = np.column_stack([rng.uniform(0.2, 1.8, (60, 2)) * [1, 0.6] + [0, -0.3],
                             rng.choice([-0.03, -0.015, 0.03, 0.08], 60)])
    obs = summarise(np.vstack([pts, stray]), np.concatenate([masks, np.ones(60, np.uint64)]),
                    np.concatenate([counts, np.ones(60, np.int64)]), ids)
    assert [o.kind for o in obs] == ["obstacle"]


@settings(max_examples=25, deadline=None)
@given(st.floats(0.0, 8.0), st.floats(0.0, 2 * math.pi), st.floats(-0.03, 0.03),
       st.integers(0, 2**31))
def test_floor_fit_recovers_any_plane_within_its_limits(
    tilt_deg: float, azimuth: float, offset_m: float, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    n = np.array([math.sin(math.radians(tilt_deg)) * math.cos(azimuth),
                  math.sin(math.radians(tilt_deg)) * math.sin(azimuth),
                  math.cos(math.radians(tilt_deg))])
    xy = rng.uniform(-0.5, 0.5, (4000, 2))
    z = (-offset_m - n[0] * xy[:, 0] - n[1] * xy[:, 1]) / n[2] + rng.normal(0, 0.001, len(xy))
    clutter = np.column_stack([rng.uniform(-0.5, 0.5, (1500, 2)), rng.uniform(-0.05, 0.15, 1500)])
    plane = fit_floor(np.vstack([np.column_stack([xy, z]), clutter]))
    assert math.degrees(math.acos(min(1.0, float(plane.normal @ n)))) < 0.3
    assert plane.offset_m == pytest.approx(offset_m, abs=0.0015)


def test_no_gateway_over_ground_nobody_saw() -> None:
    boxes = [Box(0.5, -0.125, 0.1, 0.1, 0.08), Box(0.5, 0.125, 0.1, 0.1, 0.08)]
    obs = run(boxes, [], drop=(0.3, 0.7, -0.074, 0.074))  # only the gap's floor is unseen
    assert of_kind(obs, "gateway") == [] and len(of_kind(obs, "obstacle")) == 2


def test_fragments_with_unseen_ground_between_merge_unless_told_not_to() -> None:
    # two boxes 40 mm apart, the floor between them never seen: by default one object seen
    # from two sides (no robot fits through 40 mm anyway), two with fragment_gap_m = 0
    mesh = scene_mesh([Box(0.5, -0.05, 0.06, 0.06, 0.05), Box(0.5, 0.05, 0.06, 0.06, 0.05)], [])
    pts, masks, counts, ids = scan(mesh, three_robots(), drop=(0.3, 0.7, -0.021, 0.021))
    assert len(of_kind(summarise(pts, masks, counts, ids, ObstacleSettings(fragment_gap_m=0.0)), "obstacle")) == 2
    (o,) = of_kind(summarise(pts, masks, counts, ids), "obstacle")
    assert o.length_mm == pytest.approx(160, abs=5)


def test_fragments_with_floor_seen_between_stay_apart() -> None:
    # the same boxes with the floor between them seen: two obstacles whatever fragment_gap_m
    mesh = scene_mesh([Box(0.5, -0.05, 0.06, 0.06, 0.05), Box(0.5, 0.05, 0.06, 0.06, 0.05)], [])
    pts, masks, counts, ids = scan(mesh, three_robots())
    assert len(of_kind(summarise(pts, masks, counts, ids, ObstacleSettings(fragment_gap_m=0.2)), "obstacle")) == 2


@pytest.mark.parametrize("fill_m", [0.15, 0.01])
def test_trench_seen_only_by_its_end_walls(fill_m: float) -> None:
    # two robots look along a trench from both ends, low, so its bottom and side walls are in
    # the rims' shadow: only the two end walls are seen going down, 300 mm apart. The unseen
    # inside is joined by the rims' shadow fill, or (fill_m 0.01) by joining the facing walls
    pit = Pit(0.8, 0.0, 0.3, 0.06, 0.04)

    def end_walls_only(p: np.ndarray) -> np.ndarray:
        inside = (np.abs(p[:, 0] - pit.x) < pit.sx / 2 - 0.006) & (np.abs(p[:, 1]) < 0.032)
        return ~(inside & (p[:, 2] < -0.002))

    window = (0.3, 1.3, -0.3, 0.3)
    scanners = [Scanner("east", 1.45, 0.0, 0.2, window), Scanner("west", 0.15, 0.0, 0.2, window)]
    mesh = scene_mesh([], [pit])
    pts, masks, counts, ids = scan(mesh, scanners, keep_fn=end_walls_only)
    (o,) = summarise(pts, masks, counts, ids, ObstacleSettings(pit_fill_m=fill_m))
    assert o.kind == "trench"
    assert (o.x_m, o.y_m) == pytest.approx((0.8, 0.0), abs=0.01)
    assert o.width_mm == pytest.approx(60, abs=5) and o.length_mm == pytest.approx(300, abs=10)
    assert o.crossing.robots_needed == 2
