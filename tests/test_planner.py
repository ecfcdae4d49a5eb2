"""The planner of robots that go and look (:mod:`triscan.fusion.planner`): pure arrays, hand-made maps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from triscan.fusion.planner import (
    PlannerSettings,
    Target,
    assign,
    clearance,
    distance_field,
    drivable,
    footprint_mask,
    geodesic,
    path_to,
    snap,
    step_towards,
)

CELL = 0.010
S = PlannerSettings()


def lines(shape: tuple[int, int], every: int) -> np.ndarray:
    """Floor seen as lines across j, one every ``every`` cells along i (a sweep's floor lines)."""
    floor = np.zeros(shape, dtype=bool)
    floor[::every, :] = True
    return floor


def test_floor_lines_join_across_gaps_a_robot_drives_over_and_nothing_else() -> None:
    shape = (40, 30)
    floor = lines(shape, 2)  # lines 20 mm apart: one clear cell between
    clear = ~floor
    got = drivable(floor, clear, np.zeros(shape, dtype=bool), CELL, S)
    assert got[2:-2, 2:-2].all()
    # the same gaps never seen at all (unknown) stay undrivable: a closing fills an object's corner too
    got = drivable(floor, np.zeros(shape, dtype=bool), np.zeros(shape, dtype=bool), CELL, S)
    assert not got[1::2, :].any()
    # a 60 mm stretch crossed low without finding the floor (a pit's mouth) is not a gap to drive over
    floor = lines(shape, 2)
    floor[10:16, :] = False
    got = drivable(floor, ~floor, np.zeros(shape, dtype=bool), CELL, S)
    assert not got[11:15, 5:25].any() and got[20:30, 5:25].all()
    # nor anything near a pit: floor registered a few millimetres into its mouth makes gaps look narrow,
    # and the floor seen beside it may be its rim, a cell or two into it (robots fell there)
    floor = lines(shape, 2)
    pit = np.zeros(shape, dtype=bool)
    pit[20, 15] = True
    got = drivable(floor, ~floor & ~pit, pit, CELL, S, pit=pit)
    r = round(S.mouth_m / CELL)
    assert not got[20 - r:21 + r, 15 - r:16 + r].any()  # floor lines too, within mouth_m of it
    assert got[30:38, 5:25].all() and got[20 - r - 2, 5:25].all()  # farther on, the floor is floor again
    # nothing beside a cell seen occupied
    occupied = np.zeros(shape, dtype=bool)
    occupied[30, 15] = True
    got = drivable(lines(shape, 1), np.zeros(shape, dtype=bool), occupied, CELL, S)
    assert not got[29:32, 14:17].any() and got[27, 15] and got[30, 12]


def test_the_shortest_way_keeps_the_body_off_everything_not_proven() -> None:
    shape = (60, 100)
    ground = np.ones(shape, dtype=bool)
    ground[20:40, 20:80] = False  # a block in the middle, 200 mm of ground either side of it
    room = clearance(ground, np.zeros(shape, dtype=bool), CELL)
    ok = room > S.drive_clearance_m
    start, goal = (10, 50), (50, 50)
    dist, prev = distance_field(ok, start)
    assert math.isfinite(dist[goal])
    path = path_to(prev, shape, goal)
    assert tuple(path[0]) == start and tuple(path[-1]) == goal
    assert np.all(np.abs(np.diff(path, axis=0)) <= 1)  # 8-connected steps
    assert ok[path[:, 0], path[:, 1]].all()  # every cell of the way keeps its clearance
    assert (room[path[:, 0], path[:, 1]] > S.drive_clearance_m).all()
    assert dist[goal] * CELL > 0.60  # round the block, longer than straight through
    # a gap narrower than the robot is no way: nothing reaches the far side
    ground[20:40, :] = False
    ground[20:40, 45:55] = True  # 100 mm: as wide as the robot, no room to spare
    ok = clearance(ground, np.zeros(shape, dtype=bool), CELL) > S.drive_clearance_m
    dist, _ = distance_field(ok, start)
    assert not math.isfinite(dist[goal])


def test_other_robots_are_kept_off() -> None:
    shape = (40, 80)
    ground = np.ones(shape, dtype=bool)
    other = footprint_mask(shape, np.array([[20, 40]]), 7.1)
    room = clearance(ground, other, CELL)
    assert room[20, 40] == 0.0 and room[20, 40 + 8] < S.drive_clearance_m
    assert room[20, 15] > S.drive_clearance_m


def test_a_viewpoint_out_of_reach_is_approached_by_the_frontier_that_leaves_the_way_on_seen() -> None:
    shape = (100, 40)
    ground = np.zeros(shape, dtype=bool)
    ground[0:45, :] = True  # seen drivable up to i = 44; the goal lies beyond, at i = 90
    room = clearance(ground, np.zeros(shape, dtype=bool), CELL)
    start, goal = (10, 20), (90, 20)
    dist, _ = distance_field(room > S.drive_clearance_m, start)
    to_goal = geodesic(np.ones(shape, dtype=bool), goal)
    stop = room > S.turn_clearance_m
    got = step_towards(dist, stop, start, to_goal, ground, CELL)
    assert got is not None
    (i, j), way = got
    assert i > start[0] + 3 and math.isfinite(dist[i, j]) and stop[i, j]
    assert way[0] > 0.9  # on towards the goal
    # the strip behind it, the way on (60-120 mm from its centre), is seen drivable already: it can move
    # on after sweeping
    assert ground[i + 6:i + 13, j].all()
    assert i + 12 <= 44
    # from a stop that far already, no nearer cell leaves the way on seen: none
    assert step_towards(dist, stop, (i, j), to_goal, ground, CELL) is None
    # a goal nothing leads to (walled in) gives no step
    walled = np.ones(shape, dtype=bool)
    walled[80, :] = walled[:, 10] = walled[:, 30] = False
    walled[80:, :] = False
    walled[90, 20] = True
    assert step_towards(dist, stop, start, geodesic(walled, goal), ground, CELL) is None


def test_assignment_sends_the_nearest_robot_and_each_once() -> None:
    shape = (80, 80)
    ok = np.ones(shape, dtype=bool)
    fields = []
    for start in ((10, 10), (70, 70)):
        dist, prev = distance_field(ok, start)
        fields.append((dist, prev, ok))
    near_a = Target(1, "far edge", (15, 15), 0.0, (-5.0, 5.0))
    near_b = Target(2, "top depth", (65, 60), 1.0, (0.0, 10.0))
    also_b = Target(2, "top height", (60, 65), 1.0, (0.0, 10.0))
    moves = assign(fields, [near_b, also_b, near_a], CELL, S)
    assert sorted((m.robot, m.target.obstacle_id) for m in moves) == [(0, 1), (1, 2)]
    for m in moves:
        assert tuple(m.path[-1]) == m.target.cell and m.length_m == pytest.approx(
            fields[m.robot][0][m.target.cell] * CELL)
    # a viewpoint on a cell it may not stop on is moved to the nearest it may, within snap_m
    stop = ok.copy()
    stop[14:17, 14:17] = False
    (m,) = assign([(fields[0][0], fields[0][1], stop)], [near_a], CELL, S)
    assert m.target.cell != (15, 15) and stop[m.target.cell]
    assert snap(stop, (15, 15), S.snap_m / CELL) == m.target.cell
    # beyond snap_m: out of reach
    stop[:, :] = False
    stop[79, 79] = True
    assert assign([(fields[0][0], fields[0][1], stop)], [near_a], CELL, S) == []


def test_the_way_on_points_where_the_goal_gets_nearer() -> None:
    from triscan.fusion.planner import way_on

    shape = (60, 60)
    hopeful = np.ones(shape, dtype=bool)
    hopeful[30, 10:50] = False  # a wall across, open at both ends
    to_goal = geodesic(hopeful, (50, 30))
    way = way_on(to_goal, (10, 30), CELL)
    assert way is not None and way[0] > 0.5  # towards the goal, round the wall
    assert way_on(to_goal, (50, 30), CELL) is None  # at the goal nothing is nearer
