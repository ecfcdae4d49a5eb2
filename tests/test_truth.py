"""The scene truth: kinds, verdicts and robots needed on each side of every threshold, what decides
them, and the filled grid against brute-force sampling."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from triscan.fusion.crossing import CrossingSettings, cross_gap, cross_step, pass_gateway
from triscan.sim_scenes.scene import ObjectSpec, Scene
from triscan.tools.arena_gen import ArenaSettings, thresholds
from triscan.tools.truth import (
    Comparison,
    compare_to_truth,
    expected_obstacles,
    filled_cells,
    format_comparison,
    infeasible_height_m,
    object_shape,
    shape_gap,
)

CS = CrossingSettings()
TH = {(t.dimension, t.name): t.value_m for t in thresholds(ArenaSettings())}


def scene_of(*objects: ObjectSpec) -> Scene:
    return Scene(name="t", ambient=60.0, floor_reflectivity=0.5, robots=(), objects=tuple(objects))


def box(name: str, sx: float, sy: float, sz: float, x: float = 0.0, y: float = 0.0, yaw: float = 0.0,
        kind: str = "box", z: float = 0.0) -> ObjectSpec:
    return ObjectSpec(kind=kind, x_m=x, y_m=y, yaw_deg=yaw, size_m=(sx, sy, sz), name=name, z_m=z)


def one(o: ObjectSpec):
    (t,) = expected_obstacles(scene_of(o))
    return t


def test_thresholds_come_from_the_crossing_rules() -> None:
    h = [v for (d, _), v in TH.items() if d == "height"]
    assert TH[("height", "h_solo")] == pytest.approx(CS.solo_step_m)
    assert TH[("height", "L - c")] == pytest.approx(CS.cube_m - CS.step_clearance_m)
    assert TH[("height", "2L - c")] == pytest.approx(2 * CS.cube_m - CS.step_clearance_m)
    assert TH[("height", "camera height")] == pytest.approx(0.030)
    assert len(h) == 4
    assert TH[("pit_width", "L/2 - delta")] == pytest.approx(CS.cube_m / 2 - CS.edge_margin_m)
    assert TH[("pit_width", "L_cant")] == pytest.approx(CS.cantilever_m)
    for name, n in (("gap N 2->3", 2), ("gap N 3->4", 3), ("gap N 4->5", 4)):
        assert TH[("pit_width", name)] == pytest.approx(n * CS.cube_m / (1 + math.sqrt(CS.safety)), abs=1e-8)
    assert TH[("gateway_width", "L + 2e")] == pytest.approx(CS.cube_m + 2 * CS.side_clearance_m)
    assert TH[("gateway_width", "2L + 2e")] == pytest.approx(2 * CS.cube_m + 2 * CS.side_clearance_m)
    assert TH[("step_depth", "n_b*L (N=3)")] == pytest.approx(0.2)
    assert TH[("step_depth", "n_b*L (N=5)")] == pytest.approx(0.3)


@pytest.mark.parametrize(("h_mm", "verdict", "robots"), [
    (5.0, "drive", 1), (7.0, "climb", 3), (89.0, "climb", 3), (91.0, "climb", 5), (189.0, "climb", 5),
    (191.0, "impassable", None),
])
def test_step_heights_either_side_of_each_threshold(h_mm: float, verdict: str, robots: int | None) -> None:
    t = one(box("p", 0.30, 0.40, h_mm / 1e3))  # deep enough for any organism: the height decides
    assert t.kind == "step" and t.depth_m == pytest.approx(0.40) and t.depth_axis == "y"
    assert (t.verdict, t.robots_needed) == (verdict, robots)
    assert t.robots_needed == cross_step(h_mm / 1e3, 0.40).robots_needed
    assert t.crossing.rule == cross_step(h_mm / 1e3, 0.40).rule


@pytest.mark.parametrize(("h_mm", "depth_mm", "verdict", "robots"), [
    (50.0, 195.0, "impassable", None), (50.0, 205.0, "climb", 3),
    (150.0, 295.0, "impassable", None), (150.0, 305.0, "climb", 5),
])
def test_platform_depths_either_side_of_nb_L(h_mm: float, depth_mm: float, verdict: str, robots: int | None) -> None:
    t = one(box("p", depth_mm / 1e3, 0.16, h_mm / 1e3, yaw=30.0))
    assert t.kind == "step" and t.depth_m == pytest.approx(depth_mm / 1e3) and t.depth_axis == "x"
    assert (t.verdict, t.robots_needed) == (verdict, robots)


def test_kinds_and_the_depth_each_uses() -> None:
    narrow = one(box("n", 0.149, 0.40, 0.05))  # not a step: crossed over its 149 mm, too short a top
    assert (narrow.kind, narrow.depth_m, narrow.verdict) == ("obstacle", pytest.approx(0.149), "impassable")
    wide = one(box("w", 0.151, 0.40, 0.05))  # a step: climbed along its 400 mm
    assert (wide.kind, wide.depth_m, wide.verdict, wide.robots_needed) == ("step", pytest.approx(0.40), "climb", 3)
    assert one(box("l", 0.03, 0.50, 0.10)).kind == "wall"  # long and thin
    assert one(box("s", 0.03, 0.10, 0.10)).kind == "obstacle"  # 4x but shorter than 150 mm
    assert one(box("k", 0.05, 0.10, 0.10, kind="wall")).kind == "wall"  # the scene says so
    stacked = one(box("z", 0.06, 0.06, 0.04, z=0.05))
    assert stacked.height_m == pytest.approx(0.09)


def test_ramps_are_steps_of_their_height_as_deep_as_they_are_long() -> None:
    ramp = one(box("r", 0.25, 0.16, 0.02, kind="ramp"))
    assert ramp.kind == "obstacle" and ramp.depth_m == pytest.approx(0.25)  # never a step
    assert (ramp.verdict, ramp.robots_needed) == ("climb", 3)
    assert one(box("r", 0.15, 0.30, 0.02, kind="ramp")).verdict == "impassable"  # 150 mm < n_b*L
    assert one(box("r", 0.15, 0.30, 0.005, kind="ramp")).verdict == "drive"


def test_cylinders() -> None:
    low = one(ObjectSpec("cylinder", 0.0, 0.0, 0.0, (0.1, 0.1, 0.005), name="c"))
    assert (low.kind, low.verdict, low.width_m) == ("obstacle", "drive", pytest.approx(0.1))
    tall = one(ObjectSpec("cylinder", 0.0, 0.0, 0.0, (0.1, 0.1, 0.05), name="c"))
    assert tall.verdict == "impassable"  # its 100 mm top holds no counterweight


def test_pit_widths_either_side_of_every_boundary() -> None:
    bounds = sorted(v for (d, _), v in TH.items() if d == "pit_width")
    for b in bounds:
        for w in (b - 0.001, b + 0.001):
            t = one(box("h", w, 2.5 * w, 0.04, kind="hole", yaw=15.0))
            res = cross_gap(w)
            assert t.kind == "hole" and t.width_m == pytest.approx(w) and t.height_m == pytest.approx(0.04)
            assert t.robots_needed == res.robots_needed and t.crossing.bridge_robots == res.bridge_robots
            want = "impassable" if res.robots_needed is None else "drive" if res.robots_needed == 1 else "bridge"
            assert t.verdict == want
    assert one(box("h", 0.039, 0.08, 0.04, kind="hole")).verdict == "drive"
    assert one(box("h", 0.041, 0.08, 0.04, kind="hole")).robots_needed == 2
    assert one(box("h", 0.203, 0.3, 0.04, kind="hole")).verdict == "impassable"
    assert one(box("t", 0.06, 0.18, 0.04, kind="hole")).kind == "trench"  # 3x exactly
    assert one(box("t", 0.06, 0.17, 0.04, kind="hole")).kind == "hole"


@pytest.mark.parametrize(("gap_mm", "verdict", "width"), [(119.0, "impassable", None), (121.0, "pass", 1),
                                                         (219.0, "pass", 1), (221.0, "pass", 2)])
def test_gateway_widths(gap_mm: float, verdict: str, width: int | None) -> None:
    g = gap_mm / 1e3
    a = box("a", 0.06, 0.06, 0.08, y=g / 2 + 0.03)
    b = box("b", 0.06, 0.06, 0.08, y=-g / 2 - 0.03)
    gw = [t for t in expected_obstacles(scene_of(a, b)) if t.kind == "gateway"]
    assert len(gw) == 1 and gw[0].name == "a|b" and gw[0].parts == ("a", "b")
    assert gw[0].width_m == pytest.approx(g) and gw[0].length_m == pytest.approx(0.06)
    assert (gw[0].verdict, gw[0].crossing.organism_width) == (verdict, width)
    assert gw[0].robots_needed == pass_gateway(g).robots_needed
    # a pass needs the floor in the gap seen; one too narrow is shown so by its two faces
    assert gw[0].deciding == (frozenset({"a:-y", "b:+y"} | ({"floor"} if verdict == "pass" else set())),)
    assert (gw[0].x_m, gw[0].y_m) == (pytest.approx(0.0), pytest.approx(0.0))


def test_gateways_measure_cylinders_as_discs_and_stop_at_gateway_max() -> None:
    c = ObjectSpec("cylinder", 0.0, 0.0, 0.0, (0.1, 0.1, 0.1), name="c")
    b = box("b", 0.06, 0.06, 0.08, x=0.05 + 0.15 + 0.03, yaw=0.0)
    (gw,) = [t for t in expected_obstacles(scene_of(c, b)) if t.kind == "gateway"]
    assert gw.width_m == pytest.approx(0.15) and gw.verdict == "pass"
    assert gw.deciding == (frozenset({"floor", "c:side+x", "b:-x"}),)
    far = box("f", 0.06, 0.06, 0.08, x=0.05 + 0.401 + 0.03)
    assert not [t for t in expected_obstacles(scene_of(c, far)) if t.kind == "gateway"]
    touching = box("t", 0.06, 0.06, 0.08, x=0.05 + 0.03)
    assert not [t for t in expected_obstacles(scene_of(c, touching)) if t.kind == "gateway"]
    assert shape_gap(object_shape(c), object_shape(touching))[0] == 0.0


def test_deciding_surfaces() -> None:
    low = one(box("p", 0.30, 0.40, 0.005))
    assert frozenset({"top"}) in low.deciding and all(len(a) == 1 for a in low.deciding)  # height alone
    tall = one(box("w", 0.30, 0.40, 0.25))  # too high for any organism: the height alone
    assert set(tall.deciding) == {frozenset({"top"}), frozenset({"face above"})}
    assert tall.face_above_m == pytest.approx(infeasible_height_m(CrossingSettings()))
    assert not cross_step(tall.face_above_m + 1e-6).feasible and cross_step(tall.face_above_m - 1e-6).feasible
    step = one(box("p", 0.30, 0.40, 0.05))  # climbed along y: both ends along y and the height
    assert frozenset({"top", "+y", "-y"}) in step.deciding
    assert frozenset({"top", "top@+y", "-y"}) in step.deciding
    assert all(any(s in alt for s in ("+y", "top@+y")) and any(s in alt for s in ("-y", "top@-y"))
               for alt in step.deciding)
    # climbable: a face lit up to its top edge bounds the height from below only, and a higher top
    # would need more robots; the top itself must be seen
    assert all("top" in alt for alt in step.deciding) and step.face_above_m is None
    block = one(box("b", 0.06, 0.10, 0.08))  # crossed over its 60 mm along x: too shallow for any organism
    assert frozenset({"+x@top", "+x", "-x"}) in block.deciding  # so a lower bound on its height decides
    ramp = one(box("r", 0.25, 0.16, 0.02, kind="ramp"))
    assert set(ramp.deciding) == {frozenset({"top@+x", "top@-x"})}
    cyl = one(ObjectSpec("cylinder", 0.0, 0.0, 0.0, (0.1, 0.1, 0.05), name="c"))
    assert frozenset({"top", "opposite sides"}) in cyl.deciding
    assert frozenset({"side@top", "top@+y", "top@-y"}) in cyl.deciding  # 100 mm deep: too shallow
    pit = one(box("h", 0.30, 0.06, 0.04, kind="hole"))  # crossed along y: both rims, and below the floor
    assert set(pit.deciding) == {frozenset({"rim+y", "rim-y", below})
                                 for below in ("wall+x", "wall-x", "wall+y", "wall-y", "bottom")}


def inside_brute(o: ObjectSpec, p: np.ndarray) -> np.ndarray:
    """Point-in-footprint in the object's own frame (independent of the module's geometry)."""
    c, s = math.cos(o.yaw_rad), math.sin(o.yaw_rad)
    d = p - [o.x_m, o.y_m]
    u, v = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    if o.kind == "cylinder":
        return np.hypot(u, v) <= o.size_m[0] / 2 + 1e-9
    inside = (np.abs(u) <= o.size_m[0] / 2 + 1e-9) & (np.abs(v) <= o.size_m[1] / 2 + 1e-9)
    if o.kind == "ramp":  # filled only where its slope rises above h_solo (6 mm): its foot is ground
        height = (u + o.size_m[0] / 2) / o.size_m[0] * o.size_m[2]
        inside &= height >= CS.solo_step_m - 1e-9
    return inside


def test_filled_cells_against_brute_force_sampling() -> None:
    rng = np.random.default_rng(4)
    objs = []
    for i, kind in enumerate(["box", "box", "cylinder", "hole", "wall", "ramp", "hole", "cylinder"]):
        d = float(rng.uniform(0.03, 0.2))
        size = (d, d, 0.05) if kind == "cylinder" else (float(rng.uniform(0.02, 0.25)), float(rng.uniform(0.02, 0.25)),
                                                        0.05)
        objs.append(ObjectSpec(kind, float(rng.uniform(-0.25, 0.25)), float(rng.uniform(-0.25, 0.25)),
                               float(rng.uniform(-180, 180)), size, name=f"o{i}"))
    scene = scene_of(*objs)
    origin, cell, shape = (-0.4, -0.37), 0.01, (80, 75)
    got = filled_cells(scene, origin, shape, cell)
    assert got.shape == shape and got.dtype == bool and 50 < got.sum() < got.size / 2
    k = np.linspace(0.0, 1.0, 7)  # 7 x 7 points per cell, corners included
    fu, fv = np.meshgrid(k, k, indexing="ij")
    want = np.zeros(shape, dtype=bool)
    for i in range(shape[0]):
        for j in range(shape[1]):
            p = np.column_stack([origin[0] + (i + fu.ravel()) * cell, origin[1] + (j + fv.ravel()) * cell])
            want[i, j] = any(inside_brute(o, p).all() for o in objs)
    assert (got == want).all(), np.argwhere(got != want)[:5]
    # a cell straddling two touching boxes is filled by neither
    a, b = box("a", 0.05, 0.05, 0.05, x=0.025, y=0.025), box("b", 0.05, 0.05, 0.05, x=0.075, y=0.025)
    assert filled_cells(scene_of(a, b), (0.0, 0.0), (10, 5), 0.01).sum() == 25 + 25
    assert filled_cells(scene_of(a, b), (0.045, 0.0), (1, 1), 0.01).sum() == 0
    assert not filled_cells(scene_of(), (0.0, 0.0), (3, 3), 0.01).any()
    # a ramp 60 mm high over 200 mm: its first 20 mm are no higher than one robot drives over, not filled
    ramp = box("r", 0.20, 0.10, 0.06, x=0.10, y=0.05, kind="ramp")
    got = filled_cells(scene_of(ramp), (0.0, 0.0), (20, 10), 0.01)
    assert not got[:2].any() and got[2:].all()
    assert filled_cells(scene_of(ramp), (0.0, 0.0), (20, 10), 0.01, drive_over_m=0.0)[:2].all()


def test_verdicts_of_fused_obstacles_and_the_comparison_table(tmp_path: Path) -> None:
    import open3d as o3d

    scene = scene_of(box("p", 0.30, 0.40, 0.05), box("h", 0.06, 0.30, 0.04, x=0.5, kind="hole"))
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.array([[0.0, 0.0, 0.05], [0.1, 0.1, 0.05], [0.8, 0.8, 0.0]]))
    o3d.io.write_point_cloud(tmp_path / "fused.ply", pcd)
    fused = [
        {"id": 1, "kind": "step", "x_m": 0.01, "y_m": 0.0, "height_mm": 51.0, "width_mm": 298.0, "robots_needed": 3},
        {"id": 2, "kind": "trench", "x_m": 0.5, "y_m": 0.02, "height_mm": 38.0, "width_mm": 58.0, "robots_needed": 2},
        {"id": 3, "kind": "obstacle", "x_m": 2.0, "y_m": 2.0, "height_mm": 20.0, "width_mm": 50.0,
         "robots_needed": None, "feasible": None, "verdict": "unknown"},
    ]
    comp = compare_to_truth(scene, tmp_path / "fused.ply", fused)
    assert isinstance(comp, Comparison) and comp.cloud_points == 3 and comp.spurious == [3] and not comp.missed
    rows = {r["truth"]: r for r in comp.rows}
    assert (rows["p"]["verdict"], rows["p"]["true_verdict"]) == ("climb", "climb")
    assert (rows["h"]["verdict"], rows["h"]["true_verdict"], rows["h"]["true_robots_needed"]) == ("bridge", "bridge", 2)
    assert rows["p"]["height_error_mm"] == pytest.approx(1.0)
    text = format_comparison(comp)
    assert "verdict" in text and "climb" in text and "ids 3" in text
