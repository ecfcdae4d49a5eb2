"""Scene files: every shipped scene loads; bad files give a SceneError naming file and key/line."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from plyfile import PlyData

from triscan.protocol.errors import TriscanError
from triscan.sim_scenes.scene import SceneError, list_scenes, load_scene
from triscan.sim_scenes.world import World

DATA = Path(__file__).parent / "data" / "scenes"
SHIPPED = ["arena", "black_objects", "corridor", "floor_hole", "paper_table1", "range_wall", "steps", "sunlight"]


def test_list_scenes_has_every_shipped_scene() -> None:
    assert set(SHIPPED) <= set(list_scenes())


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scene_loads_and_builds(name: str) -> None:
    scene = load_scene(name)
    assert scene.name == name
    assert scene.robots, "every shipped scene has a robot"
    world = World(scene)
    assert len(world.reflectivity) == len(world.mesh.faces)
    assert set(np.unique(world.object_index)) == set(range(len(world.labels)))
    for r in scene.robots:
        assert scene.robot(r.id) is r
        r.geometry()  # valid mounting


def test_load_by_name_from_any_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert load_scene("paper_table1").name == "paper_table1"


def test_load_by_path(tmp_path: Path) -> None:
    p = tmp_path / "mine.toml"
    p.write_text('[scene]\nname = "mine"\nambient = 42\n[[robots]]\nid = "a"\nx_m = 0\ny_m = 0\n'
                 'scanner = "front"\ntilt_deg = 10.0\nbaseline_mm = 30\n')
    scene = load_scene(p)
    assert scene.ambient == 42.0 and scene.source == str(p)
    g = scene.robot("a").geometry()
    assert g.mount == "front"
    assert math.isclose(g.tilt_rad, math.radians(10.0)) and math.isclose(g.baseline_m, 0.030)
    assert math.isclose(g.laser_height_m, 0.010)  # default kept


def test_paper_table1_truth_matches_objects() -> None:
    scene = load_scene("paper_table1")
    cam_x = -0.05  # rear camera on the rear face
    for obj in scene.objects:
        D = cam_x - (obj.x_m + obj.size_m[0] / 2)
        assert math.isclose(D * 1000, scene.truth[f"D_{obj.name}_mm"], abs_tol=1e-6)
        h2 = 70.0 + D * 1000 * math.tan(math.radians(-7.0))
        assert obj.size_m[2] * 1000 > h2 + 10, "tall enough for the down-tilted laser"


@pytest.mark.parametrize(
    ("file", "where", "what"),
    [
        ("syntax_error.toml", "line 7", "invalid TOML"),
        ("unknown_key.toml", "robots[0].yaw_degrees", "unknown key"),
        ("wrong_type.toml", "objects[0].x_m", "expected a number, got str"),
        ("out_of_range.toml", "objects[0].reflectivity", "<= 1, got 1.7"),
        ("duplicate_robot.toml", "robots[1].id", "duplicate robot id 'r1'"),
        ("bad_kind.toml", "objects[0].kind", "got 'pyramid'"),
        ("bad_ambient.toml", "scene.ambient", "got 'moonlight'"),
        ("bad_size.toml", "objects[0].size_m", "list of 3 numbers"),
        ("missing_scene.toml", "scene", "missing"),
        ("bad_sensor.toml", "sensor.iso", "unknown key"),
    ],
)
def test_bad_scene_names_file_and_key(file: str, where: str, what: str) -> None:
    with pytest.raises(SceneError) as info:
        load_scene(DATA / file)
    msg = str(info.value)
    assert file in msg and where in msg and what in msg, msg
    assert isinstance(info.value, TriscanError)
    assert info.value.where.startswith(where)


def test_unknown_scene_name_lists_shipped() -> None:
    with pytest.raises(SceneError, match="paper_table1"):
        load_scene("no_such_scene")


def test_missing_file() -> None:
    with pytest.raises(SceneError, match="cannot be read"):
        load_scene(DATA / "absent.toml")


def test_export_mesh_ply_carries_reflectivity(tmp_path: Path) -> None:
    world = World(load_scene("floor_hole"))
    path = world.export_mesh(tmp_path / "scene.ply")
    ply = PlyData.read(str(path))
    refl = np.asarray(ply["face"]["reflectivity"])
    assert len(refl) == len(world.mesh.faces)
    assert np.allclose(refl, world.reflectivity)
    mesh = trimesh.load(path, process=False)
    assert len(mesh.faces) == len(world.mesh.faces)


def test_floor_has_the_pit_cut_into_it() -> None:
    scene = load_scene("floor_hole")
    world = World(scene)
    caster = world.caster()
    pit = scene.objects[0]
    # straight down: inside the pit the ray reaches its bottom, outside it stops on the floor
    origins = np.array([[pit.x_m, pit.y_m, 0.5], [pit.x_m, pit.y_m + 0.029, 0.5], [pit.x_m, pit.y_m + 0.031, 0.5]])
    hits = caster.cast(origins, np.tile([0.0, 0.0, -1.0], (3, 1)))
    z = 0.5 - hits.t_m
    assert np.allclose(z, [-0.04, -0.04, 0.0], atol=1e-6)
    assert world.labels[hits.object_id[0]] == "pit" and world.labels[hits.object_id[2]] == "floor"
    # the floor around the pit keeps its area: floor rectangle minus the pit footprint
    floor = world.mesh.faces[world.object_index == 0]
    area = trimesh.Trimesh(world.mesh.vertices, floor, process=False).area
    fx, fy = scene.floor_size_m
    assert math.isclose(area, fx * fy - pit.size_m[0] * pit.size_m[1], rel_tol=1e-9)


def test_arena_every_obstacle_is_seen_by_two_robots() -> None:
    from triscan.sim_scenes.render import Renderer

    scene = load_scene("arena")
    assert len(scene.robots) >= 3
    world = World(scene)
    seen: dict[str, set[str]] = {}
    for robot in scene.robots:
        r = Renderer(scene, robot.id, world=world)
        assert r.scanner == "rear"
        for q in np.radians(np.arange(-30.0, 30.1, 2.0)):
            _, truth = r.laser_dn(r.cam2map(float(q)))
            for i in np.unique(truth.object_id[truth.valid]):
                seen.setdefault(world.labels[i], set()).add(robot.id)
    for obj in scene.objects:
        assert len(seen.get(obj.name, set())) >= 2, (obj.name, seen.get(obj.name))
