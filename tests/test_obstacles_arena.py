"""Obstacles of the shipped ``arena`` scene, scanned the way its robots scan it.

Each robot's rear scanner sweeps its laser sheet with the bending joint; a point is measured
where the sheet meets the scene (Open3D ray casting over the simulator's own world mesh, each
robot's own cube left out) and the camera sees it within 0.6 m. Points get 1 mm of noise
along the camera's ray and are voxelised at 5 mm, as the fusion map keeps them. This checks
``summarise`` against the scene's truth on the low, grazing, partial views the real fleet gets,
without the image pipeline in between (that is the demo's end-to-end test).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from triscan.agent.kinematics import base2map, cam2base
from triscan.fusion.crossing import cross_gap, cross_step, pass_gateway
from triscan.fusion.obstacles import Obstacle, summarise
from triscan.sim_scenes.scene import load_scene
from triscan.sim_scenes.world import World

VOXEL_M = 0.005
RANGE_M = 0.6


def sweep_points(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str], object]:
    scene = load_scene("arena")
    world = World(scene)
    rng = np.random.default_rng(seed)
    pts, bots = [], []
    ids = [r.id for r in scene.robots]
    for k, robot in enumerate(scene.robots):
        geom = robot.geometry()
        caster = world.caster(exclude_robot=robot.id)
        half = geom.camera.horizontal_fov_rad() / 2
        alpha = np.linspace(-half, half, 400)
        fan_cam = np.stack(
            [np.sin(alpha), np.full_like(alpha, geom.laser_direction_cam[1]) * np.cos(alpha),
             np.full_like(alpha, geom.laser_direction_cam[2]) * np.cos(alpha)], axis=1)
        for joint_deg in np.arange(-30.0, 30.01, 0.75):
            cam2map = base2map(robot.x_m, robot.y_m, robot.yaw_rad) @ cam2base(
                geom, math.radians(joint_deg))
            r, t = cam2map[:3, :3], cam2map[:3, 3]
            laser = r @ geom.laser_origin_cam + t
            d = fan_cam @ r.T
            hits = caster.cast(laser, d)
            ok = hits.hit
            p = laser + d[ok] * hits.t_m[ok, None]
            view = p - t
            dist = np.linalg.norm(view, axis=1)
            back = caster.cast(t, view / dist[:, None])
            seen = (back.t_m >= dist - 1e-3) & (dist <= RANGE_M)
            p_cam = (p[seen] - t) @ r  # camera frame: z forward
            inside = (p_cam[:, 2] > 0) & (
                np.abs(p_cam[:, 1] / p_cam[:, 2]) < math.tan(geom.camera.vertical_fov_rad() / 2))
            p, v = p[seen][inside], view[seen][inside] / dist[seen][inside, None]
            p = p + v * rng.normal(0.0, 0.001, (len(p), 1))
            pts.append(p)
            bots.append(np.full(len(p), k))
    p = np.concatenate(pts)
    robot_idx = np.concatenate(bots)
    key = np.floor(p / VOXEL_M).astype(np.int64) + (1 << 20)
    key = (key[:, 0] << 42) | (key[:, 1] << 21) | key[:, 2]
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    sums = np.stack([np.bincount(inv, p[:, a], len(counts)) for a in range(3)], axis=1)
    masks = np.zeros(len(counts), np.uint64)
    np.bitwise_or.at(masks, inv, np.left_shift(np.uint64(1), robot_idx.astype(np.uint64)))
    return sums / counts[:, None], masks, counts, ids, scene


@pytest.fixture(scope="module")
def arena() -> tuple[list[Obstacle], object]:
    pts, masks, counts, ids, scene = sweep_points()
    robots = np.array([[r.x_m, r.y_m, r.yaw_rad] for r in scene.robots])  # type: ignore[attr-defined]
    return summarise(pts, masks, counts, ids, robot_poses=robots), scene


def _near(obs: list[Obstacle], kinds: tuple[str, ...], x: float, y: float,
          tol: float = 0.03) -> Obstacle:
    hits = [o for o in obs if o.kind in kinds and math.hypot(o.x_m - x, o.y_m - y) < tol]
    assert len(hits) == 1, f"expected one {kinds} at ({x}, {y}), got {[o.to_dict() for o in obs]}"
    return hits[0]


def test_gateway(arena: tuple[list[Obstacle], object]) -> None:
    obs, _ = arena
    gw = _near(obs, ("gateway",), 0.10, 0.0)
    assert gw.width_mm == pytest.approx(150, abs=6)
    assert gw.crossing.robots_needed == pass_gateway(0.15).robots_needed == 1


def test_trench(arena: tuple[list[Obstacle], object]) -> None:
    obs, _ = arena
    # r3 sees the trench along its length, up to 0.6 m away: its south part, as a pit that
    # is shorter than the trench (its north end was out of every robot's reach)
    tr = _near(obs, ("hole", "trench"), -0.12, 0.0, tol=0.12)
    assert tr.width_mm == pytest.approx(60, abs=6)
    assert 100 <= tr.length_mm <= 310
    assert tr.crossing.robots_needed == cross_gap(0.06).robots_needed == 2


def test_step(arena: tuple[list[Obstacle], object]) -> None:
    obs, _ = arena
    # only r2 sees it, its south face and the top's first 60 mm: the step's top runs into the
    # unseen, so it is a step of unknown depth, found off-centre
    st = _near(obs, ("step",), 0.0, 0.27, tol=0.12)
    assert st.crossing.top_depth_known is False
    assert st.height_mm == pytest.approx(30, abs=5)
    assert st.crossing.robots_needed == cross_step(0.03, 0.3).robots_needed == 3


def test_box_and_cylinder(arena: tuple[list[Obstacle], object]) -> None:
    obs, _ = arena
    box = _near(obs, ("obstacle",), -0.12, -0.25, tol=0.06)  # one face seen: off-centre
    assert box.height_mm == pytest.approx(120, abs=5)
    cyl = _near(obs, ("obstacle",), 0.05, -0.20, tol=0.02)
    assert cyl.height_mm == pytest.approx(100, abs=5)


def test_robots_are_not_obstacles(arena: tuple[list[Obstacle], object]) -> None:
    obs, scene = arena
    for r in scene.robots:  # type: ignore[attr-defined]
        assert all(math.hypot(o.x_m - r.x_m, o.y_m - r.y_m) > 0.08 for o in obs), r.id


def test_no_holes_anywhere_else(arena: tuple[list[Obstacle], object]) -> None:
    obs, _ = arena
    assert len([o for o in obs if o.kind in ("hole", "trench")]) == 1

