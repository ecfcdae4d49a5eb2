"""Obstacles of the shipped ``arena`` scene, scanned the way its robots scan it.

Each robot's rear scanner sweeps its laser sheet with the bending joint (the ideal ray-cast scanner
of ``triscan.sim_scenes.raycast``: the image pipeline is the demo's end-to-end test), the Profiles go
through the wire into the Fuser, which carves their rays and summarises. The arena keeps each of its
five entries' kind, verdict and robots needed, and the summary's inputs are checked.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from evidence import fuse, near

from triscan.fusion.crossing import cross_gap, cross_step, pass_gateway
from triscan.fusion.obstacles import ObstacleSettings, summarise
from triscan.protocol import Obstacle
from triscan.sim_scenes.raycast import RaycastSettings
from triscan.sim_scenes.scene import load_scene

RAISED = ("obstacle", "wall", "step")


@pytest.fixture(scope="module")
def arena() -> tuple[list[Obstacle], object]:
    scene = load_scene("arena")
    obs, _ = fuse(scene, raycast=RaycastSettings(odometry_sigma_m=0.002, odometry_sigma_rad=math.radians(0.2)))
    return obs, scene


def _object(scene: object, name: str) -> tuple[float, float, tuple[float, float, float]]:
    (o,) = [o for o in scene.objects if o.name == name]  # type: ignore[attr-defined]
    return o.x_m, o.y_m, o.size_m


def test_gateway_passes_one_robot(arena: tuple[list[Obstacle], object]) -> None:
    obs, scene = arena
    (gw,) = near(obs, 0.02, 0.0, ("gateway",), 0.03)
    width = scene.truth["gateway_width_mm"]  # type: ignore[attr-defined]
    assert gw.width_mm == pytest.approx(width, abs=8)
    assert (gw.verdict, gw.robots_needed) == ("pass", pass_gateway(width / 1e3).robots_needed)
    assert gw.open_confirmed


def test_gateway_blocks_cannot_be_climbed(arena: tuple[list[Obstacle], object]) -> None:
    obs, scene = arena
    for name in ("gate_n", "gate_s"):
        x, y, size = _object(scene, name)
        block = near(obs, x, y, RAISED, 0.04)[0]
        assert block.verdict == "impassable" and block.robots_needed is None
        assert cross_step(size[2], min(size[:2])).robots_needed is None  # the truth's rule agrees
        assert block.height_mm == pytest.approx(80, abs=5)


def test_trench_needs_a_chain_of_two(arena: tuple[list[Obstacle], object]) -> None:
    obs, scene = arena
    x, y, size = _object(scene, "trench")
    width, length, depth = scene.truth["trench_mm"]  # type: ignore[attr-defined]
    (tr,) = [o for o in obs if o.kind in ("trench", "hole")]
    assert tr.kind == "trench"
    assert abs(tr.x_m - x) <= size[0] / 2 and abs(tr.y_m - y) <= 0.01
    assert tr.width_mm == pytest.approx(width, abs=8)
    assert 3 * width <= tr.length_mm <= length + 10
    assert tr.height_mm == pytest.approx(depth, abs=5)
    truth = cross_gap(width / 1e3)
    assert (tr.verdict, tr.robots_needed, tr.bridge_robots) == ("bridge", truth.robots_needed, truth.bridge_robots)


def test_step_is_climbed_by_three(arena: tuple[list[Obstacle], object]) -> None:
    obs, scene = arena
    x, y, _ = _object(scene, "step")
    sx, sy, h = scene.truth["step_mm"]  # type: ignore[attr-defined]
    st = near(obs, x, y, ("step",), 0.02)[0]
    assert st.height_mm == pytest.approx(h, abs=3)
    assert st.to_json()["dimensions"]["height"]["known"] == "measured"
    assert (st.verdict, st.robots_needed) == ("climb", cross_step(h / 1e3, max(sx, sy) / 1e3).robots_needed)


def test_robots_are_not_obstacles_and_nothing_else_is_reported(arena: tuple[list[Obstacle], object]) -> None:
    obs, scene = arena
    for r in scene.robots:  # type: ignore[attr-defined]
        assert all(math.hypot(o.x_m - r.x_m, o.y_m - r.y_m) > 0.08 for o in obs), r.id
    kinds = sorted(o.kind for o in obs)
    # two blocks, the step, the trench, the gateway, and the two narrow gaps between blocks and step
    assert kinds == ["gateway", "gateway", "gateway", "obstacle", "obstacle", "step", "trench"], kinds


def test_summarise_checks_its_inputs() -> None:
    pts = np.zeros((4, 3))
    with pytest.raises(ValueError, match="counts"):
        summarise(pts, np.zeros(4, np.uint64), np.ones(3), ["r1"])
    with pytest.raises(ValueError, match="robot_mask"):
        summarise(pts, np.zeros(3, np.uint64), np.ones(4), ["r1"])
    with pytest.raises(ValueError, match="no floor"):
        summarise(np.zeros((0, 3)), np.zeros(0, np.uint64), np.ones(0), ["r1"])
    with pytest.raises(ValueError, match="gateway_min_m"):
        ObstacleSettings(gateway_min_m=0.5)
