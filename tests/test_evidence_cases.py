"""The cases the evidence map must get right, each on a scene that makes it (issue 10).

Scenes are written in the documented scene format, swept by the ideal ray-cast scanner and fused
through the wire by the Fuser (``tests/evidence.py``). Every verdict is checked against the
truth's rule: a decided verdict never needs fewer robots than the truth, never says ``drive`` or
``pass`` where the truth does not; where the evidence cannot decide it says ``unknown``, with a
minimum no larger than the truth and a view to go and look from.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from evidence import facing, fuse, near, scene_toml

from triscan.fusion.crossing import cross_gap, cross_step, pass_gateway
from triscan.fusion.heightgrid import CellState
from triscan.protocol import Obstacle


def assert_safe(ob: Obstacle, truth_robots: int | None) -> None:
    """A decided verdict needs at least the truth's robots (None: cannot be crossed)."""
    if ob.verdict == "unknown":
        assert ob.robots_needed is None and ob.feasible is None
        assert ob.needs, f"an unknown verdict says what to observe: {ob.to_json()}"
        if ob.robots_needed_min is not None and truth_robots is not None:
            assert ob.robots_needed_min <= truth_robots
        return
    if ob.verdict == "impassable":
        assert ob.robots_needed is None and ob.feasible is False
        return
    assert truth_robots is not None, f"{ob.verdict} where the truth cannot be crossed: {ob.rule}"
    assert ob.robots_needed is not None and ob.robots_needed >= truth_robots, ob.rule


def test_a_trench_seen_from_one_side_is_never_driven_across(tmp_path: Path) -> None:
    # 110 mm wide, 60 deep, one robot 200 mm from its near rim: the far rim is out of sight
    scene = scene_toml(tmp_path / "s.toml", [dict(kind="hole", x_m=0.0, y_m=0.0, size_m=[0.11, 0.4, 0.06])],
                       [facing(-0.30, 0.0, (0, 0))])
    obs, _ = fuse(scene)
    (pit,) = near(obs, 0.0, 0.0, ("hole", "trench"), 0.1)
    truth = cross_gap(0.11).robots_needed
    assert pit.verdict != "drive" and pit.robots_needed != 1
    assert_safe(pit, truth)


def test_a_trench_seen_from_both_sides_is_bounded_on_both(tmp_path: Path) -> None:
    scene = scene_toml(tmp_path / "s.toml", [dict(kind="hole", x_m=0.0, y_m=0.0, size_m=[0.15, 0.4, 0.10])],
                       [facing(-0.32, 0.05, (0, 0)), facing(0.40, -0.05, (0, 0))])
    obs, _ = fuse(scene)
    (pit,) = near(obs, 0.0, 0.0, ("hole", "trench"), 0.05)
    lo, hi = pit.to_json()["bounds_mm"]["width"]
    assert lo <= 150 <= hi <= 185  # both rims seen: the floor beyond each bounds it
    assert (pit.verdict, pit.robots_needed) == ("bridge", cross_gap(0.15).robots_needed)
    assert pit.bridge_robots == cross_gap(0.15).bridge_robots


def test_a_low_step_seen_from_both_sides_is_never_called_too_shallow(tmp_path: Path) -> None:
    # 25 mm high, 220 mm deep: 30 mm cameras see its near top from each side, never the middle
    scene = scene_toml(tmp_path / "s.toml", [dict(kind="box", x_m=0.0, y_m=0.0, size_m=[0.22, 0.30, 0.025])],
                       [facing(-0.30, 0.0, (0, 0)), facing(0.30, 0.0, (0, 0))])
    obs, _ = fuse(scene)
    truth = cross_step(0.025, 0.30).robots_needed
    parts = [o for o in obs if o.kind in ("step", "obstacle", "wall")]
    assert parts and all(abs(o.x_m) <= 0.12 and abs(o.y_m) <= 0.16 for o in parts)
    for o in parts:
        assert o.verdict != "impassable", o.rule  # its top was never seen to end
        assert_safe(o, truth)
        assert o.to_json()["dimensions"]["height"]["known"] == "measured"
        assert o.height_mm == pytest.approx(25, abs=3)
    # nothing seen between its two halves: at most a gateway too narrow to pass, never a way through
    assert all(o.verdict == "impassable" for o in obs if o.kind == "gateway")


def test_a_face_never_seen_from_above_keeps_its_top_unknown(tmp_path: Path) -> None:
    scene = scene_toml(tmp_path / "s.toml", [dict(kind="box", x_m=0.0, y_m=0.0, size_m=[0.2, 0.2, 0.06])],
                       [facing(-0.35, 0.0, (0, 0))])
    obs, _ = fuse(scene)
    (face,) = near(obs, -0.1, 0.0, ("step", "obstacle", "wall"), 0.05)
    assert face.verdict == "unknown" and face.feasible is None and face.top_depth_known is False
    assert "infeasible" not in face.rule.split("at best")[0]
    assert face.robots_needed_min == cross_step(0.057, None).robots_needed
    (need,) = [n for n in face.needs if n.what == "top depth"]
    assert need.x_m > 0.1  # from behind it, the side nobody saw
    assert math.cos(need.yaw_rad) > 0.9  # the rear camera (its -x) turned back towards it


def test_a_ramp_is_never_called_impassable_from_the_side_it_may_not_rise_along(tmp_path: Path) -> None:
    # 114 mm high, rising along its 334 mm side (+x): climbed with 5 robots over a top that deep. Seen
    # from its low end and both sides, its sloped top gives no hint which side it rises along, so its
    # top depth may be the long side's: "impassable, top depth at most 200 mm" (the short side's) was
    # a decision the evidence did not make
    scene = scene_toml(tmp_path / "s.toml", [dict(kind="ramp", x_m=0.0, y_m=0.0, size_m=[0.334, 0.17, 0.114])],
                       [facing(-0.35, 0.0, (0, 0)), facing(0.0, 0.32, (0, 0)), facing(0.0, -0.32, (0, 0))])
    obs, _ = fuse(scene)
    truth = cross_step(0.114, 0.334).robots_needed
    assert truth == 5
    parts = near(obs, 0.0, 0.0, ("step", "obstacle", "wall"), 0.2)
    assert parts
    for o in parts:
        assert o.verdict != "impassable", o.rule
        assert_safe(o, truth)
        b = o.to_json()["bounds_mm"]
        assert b["top_depth"][1] is None or b["top_depth"][1] >= b["length"][0], b


def test_a_ramp_seen_rising_along_its_short_side_keeps_its_top_depth_to_that_side(tmp_path: Path) -> None:
    # the same ramp turned: it rises along its 170 mm side, too shallow a top for the 5 robots its
    # 114 mm need (n_b·L = 300 mm). Seen from both ends, the hits on its slope rise along that side
    scene = scene_toml(tmp_path / "s.toml", [dict(kind="ramp", x_m=0.0, y_m=0.0, size_m=[0.17, 0.334, 0.114])],
                       [facing(-0.35, 0.0, (0, 0)), facing(0.35, 0.0, (0, 0))])
    obs, _ = fuse(scene)
    assert cross_step(0.114, 0.17).feasible is False
    (ramp,) = near(obs, 0.0, 0.0, ("step", "obstacle", "wall"), 0.05)
    b = ramp.to_json()["bounds_mm"]
    assert b["top_depth"][1] is not None and 170 <= b["top_depth"][1] < 300, b
    assert ramp.verdict == "impassable", ramp.rule


@pytest.mark.parametrize(("gap_m", "expect"), [(0.110, "impassable"), (0.150, "pass")])
def test_two_blocks_make_a_gateway_measured_between_their_faces(tmp_path: Path, gap_m: float, expect: str) -> None:
    y = gap_m / 2 + 0.03
    blocks = [dict(kind="box", x_m=0.0, y_m=s * y, size_m=[0.06, 0.06, 0.08]) for s in (1, -1)]
    scene = scene_toml(tmp_path / "s.toml", blocks, [facing(-0.35, 0.05, (0, 0)), facing(0.35, -0.05, (0, 0))])
    obs, _ = fuse(scene)
    (gw,) = near(obs, 0.0, 0.0, ("gateway",), 0.03)
    assert gw.width_mm == pytest.approx(gap_m * 1e3, abs=6)
    assert gw.verdict == expect
    assert_safe(gw, pass_gateway(gap_m).robots_needed)
    if expect == "pass":
        assert gw.open_confirmed
    for block in near(obs, 0.0, y, ("obstacle", "step", "wall"), 0.03) + near(obs, 0.0, -y, ("obstacle",), 0.03):
        assert block.verdict == "impassable"  # seen on both sides: a 60 mm top holds no counterweight
        assert block.to_json()["dimensions"]["height"]["known"] == "min"  # never seen from above


def test_two_blocks_offset_diagonally_make_a_gateway_bounded_by_their_closest_hits(tmp_path: Path) -> None:
    # 60 mm blocks 120 mm apart along x and 50 mm along y: their faces share no row, yet a robot
    # going between them crosses the segment between their nearest corners, 130 mm long
    gap_m = math.hypot(0.12, 0.05)
    blocks = [dict(kind="box", x_m=0.0, y_m=0.055, size_m=[0.06, 0.06, 0.08]),
              dict(kind="box", x_m=0.18, y_m=-0.055, size_m=[0.06, 0.06, 0.08])]
    scene = scene_toml(tmp_path / "s.toml", blocks, [facing(-0.35, 0.05, (0, 0)), facing(0.45, -0.05, (0.06, 0))])
    obs, _ = fuse(scene)
    gws = near(obs, 0.09, 0.0, ("gateway",), 0.03)
    assert gws, [(o.kind, o.x_m, o.y_m) for o in obs]
    for gw in gws:
        lo, hi = gw.to_json()["bounds_mm"]["width"]
        assert lo == 0 and gap_m * 1e3 <= hi <= gap_m * 1e3 + 10  # at most the closest hits' distance
        assert gw.verdict in ("unknown", "impassable") and not gw.open_confirmed
        assert_safe(gw, pass_gateway(gap_m).robots_needed)


def test_a_wide_gap_nobody_looked_into_is_an_unknown_gateway_with_a_place_to_look(tmp_path: Path) -> None:
    # two 80 mm blocks 200 mm apart along x, each seen only from outside: the gap lies behind both
    blocks = [dict(kind="box", x_m=s * 0.13, y_m=0.0, size_m=[0.06, 0.06, 0.08]) for s in (1, -1)]
    scene = scene_toml(tmp_path / "s.toml", blocks, [facing(-0.45, 0.0, (-0.13, 0)), facing(0.45, 0.0, (0.13, 0))])
    obs, f = fuse(scene)
    (gw,) = near(obs, 0.0, 0.0, ("gateway",), 0.05)
    assert gw.verdict == "unknown" and gw.robots_needed is None and gw.feasible is None
    assert not gw.open_confirmed
    lo, hi = gw.to_json()["bounds_mm"]["width"]
    assert lo == 0 and hi >= 200  # at most the distance between the faces it saw
    assert [n.what for n in gw.needs] == ["floor in the gap"]
    assert gw.robots_needed_min == 1
    grid = f.grid()
    assert grid is not None
    ((i, j),) = grid.cells_of(grid.floor_ab(np.zeros((1, 2))))
    assert grid.occupancy()[i, j] == -1  # and the gap's floor is unknown in the map


def test_ground_nobody_saw_is_unknown_and_no_obstacle(tmp_path: Path) -> None:
    scene = scene_toml(tmp_path / "s.toml", [], [facing(-0.35, 0.05, (0, 0))])
    obs, f = fuse(scene)
    assert obs == []
    grid = f.grid()
    assert grid is not None
    occ = grid.occupancy()
    assert (occ == 0).sum() > 100 and (occ == 100).sum() == 0  # floor seen, nothing on it
    assert (occ == -1).sum() > (occ == 0).sum()  # most of the map was never seen
    # a cell is free only where the floor itself was hit
    assert np.all(grid.n_floor[grid.state == CellState.FLOOR] > 0)


def test_floor_hits_strayed_into_a_pit_mouth_that_light_only_crossed_are_not_free() -> None:
    # floor hits on a 200 x 200 mm patch with a 60 mm square mouth no hit reached, only rays crossing
    # it at floor level (CLEAR cells: the mouth of a pit looks so); a row of floor hits strays a cell
    # into the mouth along its edge, as registration error puts them there. Their cells must not be
    # free: a clear neighbour is an edge nobody saw, as uncertain as an unknown one.
    from triscan.fusion.floor import FloorPlane
    from triscan.fusion.heightgrid import GridSettings, build_grid

    s = GridSettings()
    g = np.arange(-0.1, 0.1, 0.0025)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    pts = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)])
    mouth = (np.abs(pts[:, 0]) < 0.03) & (np.abs(pts[:, 1]) < 0.03)
    stray = mouth & (pts[:, 0] < -0.02) & (np.abs(pts[:, 1]) < 0.02)
    floor = pts[~mouth | stray]
    crossed = pts[mouth & ~stray] + [0.0, 0.0, 0.005]  # lowest passage 5 mm above the floor
    fields = {"zmin": crossed[:, 2], "n": np.full(len(crossed), 3.0), "n_below": np.zeros(len(crossed))}
    plane = FloorPlane(np.array([0.0, 0.0, 1.0]), 0.0, np.ones(len(floor), dtype=bool), 0.0)
    grid = build_grid(floor, np.ones(len(floor)), plane, s, clearance=(crossed, fields))
    ij = np.unique(np.floor((floor[stray[~mouth | stray]][:, :2] - grid.origin) / s.cell_m).astype(int), axis=0)
    assert np.all(grid.state[ij[:, 0], ij[:, 1]] == CellState.FLOOR)  # the strayed hits make their cells floor...
    occ = grid.occupancy()
    assert np.all(occ[ij[:, 0], ij[:, 1]] == -1)  # ...but not free
    assert (grid.state == CellState.CLEAR).sum() >= 16 and np.all(occ[grid.state == CellState.CLEAR] == -1)
    assert (occ == 0).sum() > 200  # the floor away from the mouth is still free


def test_rim_floor_registered_onto_the_pit_side_of_its_wall_does_not_narrow_the_pit() -> None:
    # a 70 mm wide pit (x in [-30, 40] mm) seen from -x: floor up to its near rim, light crossing its
    # mouth just above the floor (clear, not proven pit), its far wall lit from 2 to 20 mm down at
    # x = 39.5 mm, the floor beyond it; then a robot's later stop, registered 6 mm off, puts its line of
    # rim floor at x = 33.5 mm: on the pit's side of the wall hits, in their cells. Each row's chord from
    # that floor to the floor beyond is 8 mm, and made the pit "at most 18 mm" (one robot drives
    # across): floor in a cell of the pit's own wall hits bounds nothing
    from triscan.fusion.crossing import cross_gap
    from triscan.fusion.floor import FloorPlane
    from triscan.fusion.heightgrid import GridSettings, build_grid
    from triscan.fusion.pits import PitSettings, pits

    s = GridSettings()
    ys = np.arange(-0.05, 0.05, 0.0025)
    xs = np.concatenate([np.arange(-0.15, -0.031, 0.0025), np.arange(0.0415, 0.15, 0.0025)])
    xx, yy = np.meshgrid(xs, ys, indexing="ij")
    floor = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)])
    wz, wy = np.meshgrid(np.arange(-0.020, -0.0019, 0.002), ys, indexing="ij")
    wall = np.column_stack([np.full(wz.size, 0.0395), wy.ravel(), wz.ravel()])
    stray = np.column_stack([np.full(len(ys), 0.0335), ys, np.zeros(len(ys))])
    cx, cy = np.meshgrid(np.arange(-0.025, 0.026, 0.005), ys, indexing="ij")
    crossed = np.column_stack([cx.ravel(), cy.ravel(), np.full(cx.size, -0.001)])
    fields = {"zmin": crossed[:, 2], "n": np.full(len(crossed), 3.0), "n_below": np.zeros(len(crossed))}
    plane = FloorPlane(np.array([0.0, 0.0, 1.0]), 0.0, np.ones(len(floor), dtype=bool), 0.0)
    pts = np.vstack([floor, wall, stray])
    grid = build_grid(pts, np.ones(len(pts)), plane, s, clearance=(crossed, fields))
    (pit,) = pits(grid, PitSettings())
    assert pit.width.hi >= 0.070, pit.width  # never narrower than it is: the strayed floor bounds nothing
    assert cross_gap(pit.width.hi).robots_needed != 1


def test_the_floor_missing_from_a_laser_line_extends_a_hole_towards_its_near_rim(tmp_path: Path) -> None:
    # a hole 70 mm across (y) and 60 mm along (x), 50 mm deep, 200 mm in front of one robot: the rays
    # prove only its far part (the camera, 30 mm up, cannot see into the rest), but each laser line
    # that crosses it has floor on both sides and none between: its near part is missing too (weak
    # evidence, which may only raise the lower end of the width)
    from triscan.fusion.settings import FusionSettings

    scene = scene_toml(tmp_path / "s.toml", [dict(kind="hole", x_m=0.0, y_m=0.0, size_m=[0.07, 0.06, 0.05])],
                       [facing(-0.20, 0.0, (0, 0))])
    seen = {}
    for gaps in (False, True):
        obs, f = fuse(scene, FusionSettings(fleet="t", floor_gaps=gaps))
        (pit,) = near(obs, 0.0, 0.0, ("hole", "trench"), 0.05)
        seen[gaps] = pit
        assert_safe(pit, cross_gap(0.06).robots_needed)
        grid = f.grid()
        assert grid is not None and (grid.n_gap.sum() > 0) == gaps
    lo_rays, hi = seen[False].to_json()["bounds_mm"]["width"]
    lo_gaps, hi_gaps = seen[True].to_json()["bounds_mm"]["width"]
    assert hi_gaps == hi and lo_rays < 20.0 < 40.0 < lo_gaps <= 60.0  # never past the truth
    assert seen[True].to_json()["dimensions"]["width"]["known"] == "min"  # a bound, never measured from gaps
    assert (seen[False].verdict, seen[True].verdict) == ("unknown", "bridge")
    assert seen[True].robots_needed == cross_gap(0.06).robots_needed


def test_a_gateway_width_is_measured_only_where_its_sides_were_seen_to_end() -> None:
    # the passage runs along t; side a is a face at d = 0 from t = -0.05 to 0.1 m, side b a face at
    # d = 0.15 m. The facing part ends where b's hits end: a measured width needs b's end seen
    # (its end face: hits spreading away from the gap there), not a face lit up to some point
    from triscan.fusion.gateways import _ends_seen

    t_a = np.linspace(-0.05, 0.1, 61)
    d_a = np.zeros_like(t_a)
    t_b = np.linspace(0.0, 0.06, 25)
    d_b = np.full_like(t_b, 0.15)
    cell = 0.01
    assert not _ends_seen(t_a, d_a, t_b, d_b, 0.0, 0.06, cell, 0.02)  # b may go on, and narrow the way
    end_face = np.linspace(0.15, 0.20, 11)  # b's end face at t = 0.06, lit, and its start at t = 0
    t_b2 = np.concatenate([t_b, np.full(11, 0.06), np.zeros(11)])
    d_b2 = np.concatenate([d_b, end_face, end_face])
    assert _ends_seen(t_a, d_a, t_b2, d_b2, 0.0, 0.06, cell, 0.02)
    # where both sides end (a from t = 0 too), both ends must have been seen
    t_a2, d_a2 = t_a[t_a >= 0], d_a[t_a >= 0]
    assert not _ends_seen(t_a2, d_a2, t_b2, d_b2, 0.0, 0.06, cell, 0.02)
    t_a3 = np.concatenate([t_a2, np.zeros(11)])
    d_a3 = np.concatenate([d_a2, 0.15 - end_face])
    assert _ends_seen(t_a3, d_a3, t_b2, d_b2, 0.0, 0.06, cell, 0.02)


def test_the_facing_rows_hold_a_gateway_s_narrowest_only_flat_or_between_rising_rows() -> None:
    # between convex objects the free width along the passage is convex: flat rows (parallel faces)
    # or a minimum with two rising rows on each side hold its least; a minimum at an end, or with a
    # single row beside it (generated arena 19: 191, 182, 230 mm; 159 mm past the rows), may not
    from triscan.fusion.gateways import _narrowest_seen

    assert _narrowest_seen(np.array([0.2290, 0.2289, 0.2291, 0.2290]), 0.005)
    assert _narrowest_seen(np.array([0.226, 0.212, 0.199, 0.200, 0.212, 0.224]), 0.005)
    assert not _narrowest_seen(np.array([0.191, 0.182, 0.230]), 0.005)
    assert not _narrowest_seen(np.array([0.150, 0.160, 0.170, 0.180]), 0.005)  # falling past the first row
    assert not _narrowest_seen(np.array([0.15]), 0.005)


def test_a_raised_width_s_lower_end_is_its_least_extent_not_its_extent_along_a_turned_rectangle() -> None:
    from triscan.fusion.steps import _spans

    # a 146.9 x 177.2 mm top, seen whole, and a rectangle turned 3.5 degrees from it (a ramp seen from
    # two sides): along the rectangle's short axis the points span ~157 mm, more than the object is wide
    rng = np.random.default_rng(0)
    pts = (rng.random((4000, 2)) - 0.5) * [0.1469, 0.1772]
    t = math.radians(3.5)
    u = np.array([math.cos(t), math.sin(t)])
    assert float(np.ptp(pts @ u)) > 0.155
    least, diameter = _spans(pts)
    assert 0.140 <= least <= 0.1469 + 1e-9
    assert 0.1772 <= diameter <= math.hypot(0.1469, 0.1772) + 1e-9
    # the long side from the diameter and an upper end of the short side 5 mm past it: never past it
    assert math.sqrt(diameter**2 - 0.152**2) <= 0.1772
    # an L: two faces of a 235 x 294 mm platform, whatever rectangle is fitted to it
    s = np.linspace(0.0, 1.0, 400)[:, None]
    l_shape = np.vstack([s * [0.235, 0.0], s * [0.0, 0.294]])
    least, diameter = _spans(l_shape)
    assert least <= 0.235 + 1e-9
    assert diameter <= math.hypot(0.235, 0.294) + 1e-9
    assert max(diameter / math.sqrt(2), math.sqrt(max(diameter**2 - 0.240**2, 0.0))) <= 0.294


@pytest.mark.parametrize("yaw_deg", [0.0, 20.0])
def test_a_platform_seen_at_its_corner_is_never_deeper_than_it_is(tmp_path: Path, yaw_deg: float) -> None:
    # 235 x 294 mm, 121 mm high: seen at a corner its two faces make an L, whose minimum-area rectangle
    # lies along the L's hypotenuse as readily as along its sides; along that turned axis the faces
    # spanned "341-351 mm" and the top depth was as deep: past n_b*L = 300 mm, which decides the climb
    scene = scene_toml(tmp_path / "s.toml",
                       [dict(kind="box", x_m=0.0, y_m=0.0, yaw_deg=yaw_deg, size_m=[0.235, 0.294, 0.121])],
                       [facing(0.45, -0.45, (0, 0))])
    obs, _ = fuse(scene)
    parts = near(obs, 0.0, 0.0, ("step", "obstacle", "wall"), 0.3)
    assert parts
    for o in parts:
        b = o.to_json()["bounds_mm"]
        assert b["top_depth"][0] <= 294.0, b
        assert min(b["width"][0], b["length"][0]) <= 235.0 and max(b["width"][0], b["length"][0]) <= 294.0, b
        assert_safe(o, cross_step(0.121, 0.294).robots_needed)


def test_a_wall_whose_rows_each_saw_a_part_of_it_is_never_measured_at_what_was_seen() -> None:
    # generated arena 48's wall, 436.7 mm long, lit over 348.8 mm by two robots: its two central rows
    # held parts of it (-106..174 mm, and 42..174 mm with a ray below its top at 42 mm: the robots'
    # registrations differ by a few mm) and its far ends lay outside them. The rows' chords (308 and
    # 143 mm) are shorter than what was seen; raised to it, the wall was "measured" 353.8 +- 5 mm.
    from triscan.fusion.extent import axis_extent

    def line(u0: float, u1: float, v: float) -> np.ndarray:
        u = np.arange(u0, u1 + 1e-9, 0.005)
        return np.stack([u, np.full_like(u, v)], axis=1)

    members = np.vstack([line(-0.106, 0.174, -0.008), line(0.042, 0.174, 0.006),  # the central rows
                         line(-0.174, -0.106, -0.030), line(-0.174, -0.106, 0.030)])  # outside them
    bounds = np.array([[-0.125, -0.008], [0.183, -0.008], [0.042, 0.006], [0.185, 0.006]])
    lo, hi = axis_extent(members[:, 0], members[:, 1], bounds[:, 0], bounds[:, 1], 0.010, 0.1)
    assert lo == pytest.approx(0.348, abs=0.003)
    assert hi == math.inf  # what the rows' bounds span together (310 mm) is shorter than what was seen
    # rows that each saw a part, whose bounds together span more than was seen: at most that span
    members2 = np.vstack([line(-0.106, 0.130, -0.008), members[len(line(-0.106, 0.174, 0.0)):]])
    bounds2 = np.array([[-0.180, -0.008], [0.140, -0.008], [0.035, 0.006], [0.185, 0.006]])
    lo, hi = axis_extent(members2[:, 0], members2[:, 1], bounds2[:, 0], bounds2[:, 1], 0.010, 0.1)
    assert lo == pytest.approx(0.344, abs=0.003)
    assert hi == pytest.approx(0.365, abs=1e-6)
    # rows that run along the whole of it: the chords bound it
    full = np.vstack([line(-0.174, 0.174, v) for v in (-0.016, -0.006, 0.004, 0.014)])
    ends = np.array([[u, v] for v in (-0.016, -0.006, 0.004, 0.014) for u in (-0.180, 0.180)])
    lo, hi = axis_extent(full[:, 0], full[:, 1], ends[:, 0], ends[:, 1], 0.010, 0.1)
    assert hi == pytest.approx(0.360, abs=1e-6)


def test_a_cylinder_seen_at_its_front_has_no_upper_end_across_from_the_row_that_was_bounded() -> None:
    # a 100 mm cylinder seen over its front 20 mm: two rows across it, the front one (a 44 mm chord)
    # bounded by the floor beside it, the deeper one (80 mm) in the cylinder's own shadow. The bounded row
    # says nothing of the rows behind, where it is wider (ray-cast arena 50: "measured" 84.2 +- 6.4 mm
    # across, true 99.6)
    from triscan.fusion.obstacles import ObstacleSettings
    from triscan.fusion.regions import rect_of
    from triscan.fusion.steps import _extent

    r = 0.05
    y = np.arange(-0.0495, -0.0295, 0.001)
    x = np.sqrt(r**2 - y**2)
    members = np.vstack([np.column_stack([x, y]), np.column_stack([-x, y])])
    members = np.vstack([members] + [np.column_stack([np.linspace(-xi, xi, 20), np.full(20, yi)])
                                     for xi, yi in zip(x[::4], y[::4], strict=True)])
    # the floor beside the front row, outside the cylinder (61 mm from its axis), as far apart as the
    # cylinder was seen wide
    bounds = np.array([[sx * 0.042, yy] for yy in (-0.045, -0.042) for sx in (-1.0, 1.0)])
    rect = rect_of(members, trim=0.005)
    s = ObstacleSettings().raised
    axis = 0 if abs(float(rect.u[0])) > abs(float(rect.v[0])) else 1  # the rectangle's axis along x
    across = _extent(rect, members, bounds, axis, 0.0025, s)
    assert across.hi >= 2 * r  # unbounded, or no less than the cylinder is wide
    assert not across.measured


def test_a_region_only_robots_aligned_to_each_other_saw_loses_their_smaller_registration_error(
        tmp_path: Path) -> None:
    # two robots see one block's face; its sides' lower ends lose the registration error between them:
    # 10 mm when their views were not matched to each other, 5 mm when both were aligned by matching
    # (the shipped arena, aligned to 1.1 mm RMS, lost its step's climb to the 10 mm)
    from triscan.fusion.obstacles import summarise_map

    scene = scene_toml(tmp_path / "s.toml", [dict(kind="box", x_m=0.0, y_m=0.0, size_m=[0.045, 0.12, 0.05])],
                       [facing(-0.22, -0.08, (0, 0)), facing(-0.22, 0.08, (0, 0))])
    _, f = fuse(scene)
    c, n, m = f.fused()
    args = (c, m, n, f.robot_ids, f.settings.obstacles, None, f.robot_stops(), f.clearance())

    def length_lo(aligned: tuple[str, ...]) -> float:
        (block,) = [o for o in summarise_map(*args, aligned)[0] if o.kind != "gateway"]
        assert block.observed_by == ("r1", "r2")
        return float(block.to_json()["bounds_mm"]["length"][0])

    plain, aligned, one = length_lo(()), length_lo(("r1", "r2")), length_lo(("r1",))
    assert aligned - plain == pytest.approx(5.0, abs=0.05)
    assert one == plain  # one robot not aligned: the larger error
    assert aligned <= 120.0  # never longer than the block


def test_a_robot_that_drove_widens_the_registration_margin_by_its_drift(tmp_path: Path) -> None:
    # the same block; a robot whose odometry drifted 4 mm (1 sigma) since it was placed may have put the
    # hits of two stops 12 mm (3 sigma) farther apart than they are: the sides' lower ends lose that more
    from triscan.fusion.obstacles import DRIFT_SIGMAS, summarise_map

    scene = scene_toml(tmp_path / "s.toml", [dict(kind="box", x_m=0.0, y_m=0.0, size_m=[0.045, 0.12, 0.05])],
                       [facing(-0.22, -0.08, (0, 0)), facing(-0.22, 0.08, (0, 0))])
    _, f = fuse(scene)
    assert f.drift_m() == {"r1": 0.0, "r2": 0.0}  # placed, never moved
    c, n, m = f.fused()
    args = (c, m, n, f.robot_ids, f.settings.obstacles, None, f.robot_stops(), f.clearance(), ())

    def block(drift: dict[str, float]) -> dict[str, list[float | None]]:
        (b,) = [o for o in summarise_map(*args, drift)[0] if o.kind != "gateway"]
        return b.to_json()["bounds_mm"]

    still, drove = block({}), block({"r1": 0.004})
    assert still["length"][0] - drove["length"][0] == pytest.approx(1e3 * DRIFT_SIGMAS * 0.004, abs=0.05)
    assert drove["length"][1] == still["length"][1]  # upper ends are left: short asks for more robots


def test_a_gateway_measured_between_faces_is_widened_only_by_the_drift_of_who_saw_them(tmp_path: Path) -> None:
    # two blocks 150 mm apart, seen by r1 and r2, which never moved; r3 looks at a box far away and drove.
    # The width between the two faces rests on r1's and r2's poses: r3's drift does not make it a bound
    # (before, the largest drift of any robot did: a passable gateway left unknown)
    from triscan.fusion.obstacles import DRIFT_SIGMAS, summarise_map

    gap_m = 0.150
    y = gap_m / 2 + 0.03
    blocks = [dict(kind="box", x_m=0.0, y_m=s * y, size_m=[0.06, 0.06, 0.08]) for s in (1, -1)]
    blocks.append(dict(kind="box", x_m=0.0, y_m=0.9, size_m=[0.06, 0.06, 0.08]))
    robots = [facing(-0.35, 0.05, (0, 0)), facing(0.35, -0.05, (0, 0)), facing(-0.3, 0.9, (0.0, 0.9))]
    scene = scene_toml(tmp_path / "s.toml", blocks, robots)
    _, f = fuse(scene)
    c, n, m = f.fused()
    args = (c, m, n, f.robot_ids, f.settings.obstacles, None, f.robot_stops(), f.clearance(), ())

    def gateway(drift: dict[str, float]) -> Obstacle:
        obs = summarise_map(*args, drift)[0]
        (gw,) = near(obs, 0.0, 0.0, ("gateway",), 0.03)
        assert gw.observed_by == ("r1", "r2")
        assert not near(obs, 0.0, 0.9, ("gateway",), 0.3)  # r3's box stands alone
        return gw

    still, elsewhere, own = gateway({}), gateway({"r3": 0.004}), gateway({"r1": 0.004})
    assert still.verdict == "pass" and still.to_json()["dimensions"]["width"]["known"] == "measured"
    assert elsewhere.to_json() == still.to_json()  # the drift of a robot that saw neither face
    # a robot that saw a face and drove: the width is a bound (still wide enough here), 3 sigma lower
    assert own.to_json()["dimensions"]["width"]["known"] == "min"
    lo_still, lo_own = still.to_json()["bounds_mm"]["width"][0], own.to_json()["bounds_mm"]["width"][0]
    assert lo_still - lo_own == pytest.approx(1e3 * DRIFT_SIGMAS * 0.004, abs=0.05)
    assert_safe(own, pass_gateway(gap_m).robots_needed)


def test_rows_cut_short_by_a_corner_never_bound_a_pit_below_a_whole_crossing() -> None:
    """Rows at a slant to a pit's sides cross it short near its corners. Five rows as generated
    arena 45's 46.1 mm hole gave them 25 degrees off its sides (22.5, 23.3, 45.5, 48.1, 53.1 mm):
    three lie within the cluster's 25 mm, and their median, 23.3 mm, bounded the hole "at most
    37.7 mm" with the rim's margin — decided "drive". A cluster spread wider than ``agree_m`` is
    bounded by its longest chord, a row's whole crossing; rows that agree keep their median."""
    from triscan.fusion.extent import axis_extent
    from triscan.fusion.obstacles import ObstacleSettings

    agree = ObstacleSettings().pit.agree_m
    assert agree == pytest.approx(0.015)

    def upper(chords_m: list[float], agree_m: float | None) -> float:
        chords = np.array(chords_m)
        rows_v = (np.arange(len(chords)) + 0.5) * 0.01  # the middle of each 10 mm row
        # one proven point per row, its chord around it; and the rows' ends, so that the rows are those
        member_v = np.concatenate([[0.0], rows_v, [len(chords) * 0.01]])
        member_u = np.zeros(len(member_v))
        bound_u = np.concatenate([-chords / 2, chords / 2])
        _, at_most = axis_extent(member_u, member_v, bound_u, np.concatenate([rows_v, rows_v]), 0.01, 0.5,
                                 trim=0.0, overlap_m=0.005, cluster_m=0.025, min_chord_m=0.0177, central_trim=0.0,
                                 agree_m=agree_m)
        return at_most

    slanted = [0.0225, 0.0233, 0.0455, 0.0481, 0.0531]
    assert upper(slanted, None) == pytest.approx(0.0233)  # the median rule of before
    assert upper(slanted, agree) == pytest.approx(0.0481)  # 45.5, 48.1 and 53.1 agree within 15 mm
    assert upper(slanted, agree) + 0.010 >= 0.0461
    # no three within 15 mm: the longest chord of the lowest three within 25 mm, not their median
    spread = [0.0225, 0.0233, 0.0455, 0.0610, 0.0800]
    assert upper(spread, None) == pytest.approx(0.0233) and upper(spread, agree) == pytest.approx(0.0455)
    parallel = [0.0451, 0.0460, 0.0468, 0.0472, 0.0620]  # rows along the sides, one seeing floor farther off
    assert upper(parallel, agree) == pytest.approx(0.0464)  # the median of the four that agree


@pytest.mark.slow
def test_generated_arena_45_with_exposure_control_never_drives_across_its_hole() -> None:
    """The image pipeline with the agent's exposure control (``triscan-bench obstacles
    --exposure-control``): the hole, 46.1 x 48.7 mm turned 36.7 degrees, seen by one robot 0.2 m
    off and its far rim's floor by another 0.48 m off, is never one robot's drive (truth: a bridge
    of 2)."""
    from triscan.fusion.settings import FusionSettings
    from triscan.tools import fleetscan
    from triscan.tools.arena_gen import generate_scene

    scene = generate_scene(45)
    hole = next(o for o in scene.objects if o.name == "hole1")
    result = fleetscan.scan_scene(scene, seed=45, exposure_control=True)
    assert any(p.exposure_us is not None and p.exposure_us > 40_000 for p in result.profiles)
    f = fleetscan.fuse_through_wire(result.messages, FusionSettings(fleet="bench"))
    pits = [o for o in f.obstacles() if o.kind in ("hole", "trench")
            and math.hypot(o.x_m - hole.x_m, o.y_m - hole.y_m) < 0.05]
    assert pits, "the hole was seen"
    truth = cross_gap(min(hole.size_m[:2])).robots_needed
    for ob in pits:
        assert ob.verdict != "drive", ob.rule
        assert_safe(ob, truth)
        width = next(d for d in ob.dimensions if d.name == "width")
        if width.known in ("max", "measured"):
            assert width.value_mm + width.uncertainty_mm >= min(hole.size_m[:2]) * 1e3 - 0.1, ob.rule
