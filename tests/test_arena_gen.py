"""The arena generator: determinism, the 5-20 mm rule around every threshold, placement, the scene
file round trip, the command line, and that generated scenes render."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from triscan.sim_scenes.render import Renderer
from triscan.sim_scenes.scene import Scene, list_scenes, load_scene
from triscan.sim_scenes.world import World
from triscan.tools import arena_gen, sim_cli
from triscan.tools.arena_gen import ArenaSettings, audit, generate_scene, scene_to_toml, thresholds
from triscan.tools.truth import Shape, expected_obstacles, object_shape, shape_gap

S = ArenaSettings()
SEEDS = range(24)


@pytest.fixture(scope="module")
def scenes() -> dict[int, Scene]:
    return {seed: generate_scene(seed) for seed in SEEDS}


def test_same_seed_same_scene_other_seed_other_scene() -> None:
    a, b = generate_scene(11), generate_scene(11)
    assert a == b and scene_to_toml(a) == scene_to_toml(b)
    assert generate_scene(12) != a
    # --robots K with the K drawn gives the same arena; another K another one
    assert generate_scene(11, robots=len(a.robots)) == a
    other = generate_scene(11, robots=len(a.robots) % 4 + 1 if len(a.robots) < 4 else 2)
    assert len(other.robots) != len(a.robots)


def test_every_size_keeps_its_distance_from_every_threshold(scenes: dict[int, Scene]) -> None:
    ths = thresholds(S)
    by_dim: dict[str, list[float]] = {}
    for t in ths:
        by_dim.setdefault(t.dimension, []).append(t.value_m)

    def dist(dim: str, v: float) -> float:
        return min(abs(v - t) for t in by_dim[dim])

    straddled = set()
    for seed, scene in scenes.items():
        assert audit(scene, S) == [], seed
        kinds = {o.name: o.kind for o in scene.objects}
        for t in expected_obstacles(scene):
            sizes = []
            if t.family == "raised":
                sizes = [("height", t.height_m), ("step_depth", t.depth_m)]
                if kinds[t.name] != "ramp":
                    sizes.append(("step_side", t.width_m))
                assert t.height_m >= 0.005, (seed, t.name)
            elif t.family == "pit":
                sizes = [("pit_width", t.width_m)]
            else:
                sizes = [("gateway_width", t.width_m)]
            for dim, v in sizes:
                assert dist(dim, v) >= 0.005 - 1e-6, (seed, t.name, dim, v)
        true = {t.name: t for t in expected_obstacles(scene)}
        for name, item in scene.truth["items"].items():
            if "straddles" not in item:
                continue
            objs = item["objects"]
            t = true[f"{objs[0]}|{objs[1]}"] if item["item"] == "gateway" else true[objs[0]]
            value = {"height": t.height_m, "step_depth": t.depth_m}.get(item["dimension"], t.width_m)
            th = next(x for x in ths if x.name == item["straddles"] and x.dimension == item["dimension"])
            d = value - th.value_m
            assert 0.005 - 1e-6 <= abs(d) <= 0.020 + 1e-6, (seed, name, item)
            assert (d > 0) == (item["side"] == "above"), (seed, name, item)
            assert item["value_mm"] == pytest.approx(value * 1e3, abs=1e-3)
            assert item["threshold_mm"] == pytest.approx(th.value_m * 1e3, abs=1e-3)
            straddled.add(item["dimension"])
    assert straddled >= {"height", "pit_width", "gateway_width", "step_depth"}


def test_straddled_sizes_over_many_draws() -> None:
    """The size draws alone, many times (fast): every straddled value 5-20 mm from its threshold,
    clear of the others; nothing below 5 mm high (so h_solo is straddled from above only)."""
    rng = np.random.default_rng(0)
    draw = arena_gen._Draw(rng, S)
    sides: set[tuple[str, str]] = set()
    for i in range(600):
        kind = arena_gen.ITEMS[i % len(arena_gen.ITEMS)]
        it = arena_gen._draw_item(kind, f"x{i}", draw, small=i % 3 == 0)
        if "straddles" not in it.intent:
            continue
        th = next(t for t in thresholds(S) if t.name == it.intent["straddles"])
        v = it.intent["value_mm"] / 1e3
        assert 0.005 - 1e-9 <= abs(v - th.value_m) <= 0.020 + 1e-9
        assert all(abs(v - t.value_m) >= 0.005 - 1e-9 for t in thresholds(S) if t.dimension == th.dimension)
        if th.dimension == "height":
            assert v >= 0.005
        sides.add((th.name, it.intent["side"]))
    assert ("h_solo", "below") not in sides and ("h_solo", "above") in sides
    for name in ("camera height", "L - c", "2L - c", "L/2 - delta", "gap N 2->3", "L_cant", "L + 2e", "2L + 2e"):
        assert {(name, "below"), (name, "above")} <= sides, name


def test_placement_rules(scenes: dict[int, Scene]) -> None:
    cube, margin = 0.1, 0.03
    n_robots, views = set(), set()
    for seed, scene in scenes.items():
        fx, fy = scene.floor_size_m
        assert 1.5 <= fx <= 2.5 and 1.5 <= fy <= 2.5
        assert 2 <= len(scene.robots) <= 4
        n_robots.add(len(scene.robots))
        assert 3 <= len(scene.truth["items"]) <= 6
        shapes = {o.name: object_shape(o) for o in scene.objects}
        group = {n: k for k, it in scene.truth["items"].items() for n in it["objects"]}
        for i, a in enumerate(scene.objects):
            for b in scene.objects[i + 1:]:
                gap = shape_gap(shapes[a.name], shapes[b.name])[0]
                assert gap > 0 and (group[a.name] == group[b.name] or gap >= 0.13 - 1e-6), (seed, a.name, b.name)
        for r in scene.robots:
            assert r.scanner == "rear" and r.scanners == ("rear",)
            c, s = math.cos(r.yaw_rad), math.sin(r.yaw_rad)
            h = cube / 2 + margin
            corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]]) @ np.array([[c, s], [-s, c]]) + [r.x_m, r.y_m]
            assert (np.abs(corners) <= [fx / 2, fy / 2]).all(), (seed, r.id)
            grown = Shape(corners, np.array([r.x_m, r.y_m]))
            for o in scene.objects:
                assert shape_gap(grown, shapes[o.name])[0] > 0, (seed, r.id, o.name)
            for q in scene.robots:
                if q.id != r.id:
                    assert math.hypot(q.x_m - r.x_m, q.y_m - r.y_m) > cube + margin, (seed, r.id, q.id)
            # the rear camera (base_link -x) is turned towards something it was placed for
            cam = np.array([r.x_m - 0.05 * c, r.y_m - 0.05 * s])
            bearings = []
            for it in scene.truth["items"].values():
                centre = np.mean([shapes[n].center for n in it["objects"]], axis=0)
                bearings.append(math.atan2(r.y_m - centre[1], r.x_m - centre[0]))
            assert min(abs(math.remainder(b - r.yaw_rad, 2 * math.pi)) for b in bearings) < math.radians(0.05)
            del cam
        for name, it in scene.truth["items"].items():
            views.add(it["views"])
            seers = it["seen_by"]
            assert 1 <= len(seers) <= 3 * len(it["objects"]), (seed, name)
            for o in it["objects"]:
                # 100-500 mm from some viewer's rear camera to the nearest face
                ds = []
                for rid in seers:
                    r = scene.robot(rid)
                    cam = np.array([r.x_m - 0.05 * math.cos(r.yaw_rad), r.y_m - 0.05 * math.sin(r.yaw_rad)])
                    ds.append(float(shapes[o].signed_distance(cam[None])[0]))
                assert any(0.1 - 1e-6 <= d <= 0.5 + 1e-6 for d in ds), (seed, name, ds)
    assert n_robots == {2, 3, 4} and views == {"one side", "two sides"}


def test_robots_override_and_bad_arguments() -> None:
    assert len(generate_scene(5, robots=3).robots) == 3
    with pytest.raises(ValueError, match="seed"):
        generate_scene(-1)
    with pytest.raises(ValueError, match="robots"):
        generate_scene(1, robots=0)


def test_scene_files_round_trip_through_load_scene(tmp_path: Path, scenes: dict[int, Scene]) -> None:
    for name in [*list(SEEDS)[:6], *list_scenes()]:
        scene = scenes[name] if isinstance(name, int) else load_scene(name)
        path = tmp_path / f"{name}.toml"
        path.write_text(scene_to_toml(scene), encoding="utf-8")
        back = load_scene(path)
        assert dataclasses.replace(back, source=scene.source) == scene, name
        assert scene_to_toml(back) == scene_to_toml(scene)


def test_truth_table_says_why_each_size_was_chosen(scenes: dict[int, Scene]) -> None:
    scene = scenes[3]
    assert scene.truth["generator_seed"] == 3 and scene.truth["generator"] == "triscan.tools.arena_gen"
    true = {t.name: t for t in expected_obstacles(scene)}
    for item in scene.truth["items"].values():
        objs = item["objects"]
        t = true[f"{objs[0]}|{objs[1]}"] if item["item"] == "gateway" else true[objs[0]]
        assert item["kind"] == t.kind and item["verdict"] == t.verdict
        assert item.get("robots_needed") == t.robots_needed
        if "straddles" in item:
            assert {"dimension", "threshold_mm", "value_mm", "side", "distance_mm", "why"} <= set(item)


def test_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert sim_cli.main(["generate", "--seed", "7"]) == 0
    out = capsys.readouterr().out
    assert out == scene_to_toml(generate_scene(7))
    path = tmp_path / "a.toml"
    assert arena_gen.main(["--seed", "7", "--robots", "3", "--out", str(path)]) == 0
    assert "wrote" in capsys.readouterr().err
    assert load_scene(path) == dataclasses.replace(generate_scene(7, robots=3), source=str(path))
    with pytest.raises(SystemExit):
        arena_gen.main(["--help"])
    text = capsys.readouterr().out
    assert "--seed" in text and "--robots" in text and "--out" in text and "mm" in text and "metres" in text
    with pytest.raises(SystemExit) as exc:
        arena_gen.main(["--seed", "-3"])
    assert exc.value.code == 2
    assert "generate" in sim_cli.SUBCOMMANDS


def test_generated_scenes_render(scenes: dict[int, Scene]) -> None:
    for seed in (0, 1, 2):
        scene = scenes[seed]
        world = World(scene)
        lit = 0
        for r in scene.robots:
            pair = Renderer(scene, r.id, seed=seed, world=world).render_pair(math.radians(-10.0))
            assert pair.on.shape == (480, 640) and pair.on.dtype == np.uint8
            lit += int(pair.truth.valid.sum())
        assert lit > 0, seed
