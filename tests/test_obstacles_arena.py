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
    """The largest obstacle of ``kinds`` within ``tol`` of (x, y).

    An object seen in patches from different sides may leave a small extra patch (a corner of a
    face 30 mm from the rest, no closer than two obstacles can stand): the object is the
    largest.
    """
    hits = [o for o in obs if o.kind in kinds and math.hypot(o.x_m - x, o.y_m - y) < tol]
    assert hits, f"expected a {kinds} at ({x}, {y}), got {[o.to_dict() for o in obs]}"
    return max(hits, key=lambda o: o.voxels)


def _object(scene: object, name: str) -> tuple[float, float, tuple[float, float, float]]:
    (o,) = [o for o in scene.objects if o.name == name]  # type: ignore[attr-defined]
    return o.x_m, o.y_m, o.size_m


RAISED = ("obstacle", "wall", "step")


def test_gateway(arena: tuple[list[Obstacle], object]) -> None:
    obs, scene = arena
    (xn, yn, _), (xs, ys, _) = _object(scene, "gate_n"), _object(scene, "gate_s")
    gws = [o for o in obs if o.kind == "gateway"
           and math.hypot(o.x_m - (xn + xs) / 2, o.y_m - (yn + ys) / 2) < 0.03]
    assert len(gws) == 1, [o.to_dict() for o in obs]
    gw = gws[0]
    width = scene.truth["gateway_width_mm"]  # type: ignore[attr-defined]
    assert gw.width_mm == pytest.approx(width, abs=6)
    assert gw.crossing.robots_needed == pass_gateway(width / 1e3).robots_needed == 1
    for x, y in ((xn, yn), (xs, ys)):
        block = _near(obs, RAISED, x, y, tol=0.04)
        assert block.height_mm == pytest.approx(80, abs=6)
        # seen all round: the 60 mm top is known too shallow to climb, as the truth's rule says
        assert block.crossing.robots_needed is None is cross_step(0.08, 0.06).robots_needed


def test_trench(arena: tuple[list[Obstacle], object]) -> None:
    # the west pair looks along the trench from either side of its axis (y = +-60 mm): a 58 deg
    # laser fan reaches the far wall (90 mm across) only from 160 mm ahead, so the trench's near
    # part shows no wall going down; it is found shorter and off its true centre, inside its
    # true footprint
    obs, scene = arena
    x, y, size = _object(scene, "trench")
    width, length, depth = scene.truth["trench_mm"]  # type: ignore[attr-defined]
    (tr,) = [o for o in obs if o.kind == "trench"]
    assert abs(tr.x_m - x) <= size[0] / 2 and abs(tr.y_m - y) <= 0.01
    assert tr.width_mm == pytest.approx(width, abs=5)
    assert 3 * width <= tr.length_mm <= length + 10
    assert tr.height_mm == pytest.approx(depth, abs=5)
    truth = cross_gap(width / 1e3)
    assert (tr.crossing.robots_needed, tr.crossing.bridge_robots) == (
        truth.robots_needed, truth.bridge_robots)


def test_step(arena: tuple[list[Obstacle], object]) -> None:
    # seen from the east and, through the gateway, from the west: both edges, so its depth is known
    obs, scene = arena
    x, y, _ = _object(scene, "step")
    sx, sy, h = scene.truth["step_mm"]  # type: ignore[attr-defined]
    st = _near(obs, ("step",), x, y, tol=0.02)
    assert st.height_mm == pytest.approx(h, abs=3)
    assert st.width_mm == pytest.approx(min(sx, sy), abs=10) and st.length_mm == pytest.approx(max(sx, sy), abs=10)
    # climbed along its longer side, the top is deep enough for the counterweight robots
    assert st.crossing.robots_needed == cross_step(h / 1e3, max(sx, sy) / 1e3).robots_needed == 3


def test_robots_are_not_obstacles(arena: tuple[list[Obstacle], object]) -> None:
    obs, scene = arena
    for r in scene.robots:  # type: ignore[attr-defined]
        assert all(math.hypot(o.x_m - r.x_m, o.y_m - r.y_m) > 0.08 for o in obs), r.id


def test_no_pit_but_the_trench(arena: tuple[list[Obstacle], object]) -> None:
    obs, _ = arena
    assert [o.kind for o in obs if o.kind in ("hole", "trench")] == ["trench"]
