"""Robots that go and look, in process (:mod:`triscan.tools.explore`), and what the fusion keeps of
robots that drove: real Profiles from the ray-cast scanner, through the wire's codec, into the Fuser."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from triscan.agent.kinematics import RobotBody
from triscan.fusion.fuser import Fuser
from triscan.fusion.settings import FusionSettings
from triscan.fusion.voxelmap import CheckpointError
from triscan.sim_scenes.raycast import RaycastSettings, robot_sweep
from triscan.sim_scenes.scene import RobotSpec, Scene
from triscan.sim_scenes.world import World
from triscan.tools.arena_gen import generate_scene
from triscan.tools.bench_obstacles import lit_object, score_scene
from triscan.tools.explore import ExploreSettings, explore_scene
from triscan.tools.fleetscan import deciding_observed, feed_through_wire
from triscan.tools.truth import expected_obstacles, object_shape


def feed(f: Fuser, scene: Scene, ids: list[str], boot: int) -> None:
    world = World(scene, RobotBody())
    rng = np.random.default_rng(boot)
    for spec in scene.robots:
        if spec.id in ids:
            feed_through_wire(f, robot_sweep(world, spec, RaycastSettings(), rng, np.zeros(3), RobotBody(), boot))


def test_a_robot_seen_where_it_no_longer_stands_is_no_obstacle(tmp_path: Path) -> None:
    # r1's rear scanner looks along -x at r2's front face; then r2 drives 400 mm away and sweeps there
    r1 = RobotSpec("r1", 0.0, 0.0, 0.0, "rear", ("rear",))
    r2 = RobotSpec("r2", -0.25, 0.0, 0.0, "rear", ("rear",))
    scene = Scene("drove", 60.0, 0.5, (r1, r2), ())
    f = Fuser(FusionSettings(fleet="t", align=False))
    feed(f, scene, ["r1", "r2"], 1)
    old = (r2.x_m, r2.y_m)
    c, _, _ = f.fused()
    on_old = (np.abs(c[:, 0] - old[0]) < 0.06) & (np.abs(c[:, 1] - old[1]) < 0.06) & (c[:, 2] > 0.02)
    assert on_old.sum() > 20  # r1 saw r2's body there
    moved = dataclasses.replace(scene, robots=(r1, dataclasses.replace(r2, y_m=0.4)))
    feed(f, moved, ["r2"], 2)
    stops = f.robot_stops()
    assert len(stops) == 3 and np.allclose(stops[:, :2], [[0.0, 0.0], [-0.25, 0.0], [-0.25, 0.4]], atol=1e-6)
    assert np.allclose(f.robot_poses()[0][:, :2], [[0.0, 0.0], [-0.25, 0.4]], atol=1e-6)
    raised = [o for o in f.obstacles() if o.kind not in ("hole", "trench", "gateway")]
    assert not [o for o in raised if math.hypot(o.x_m - old[0], o.y_m - old[1]) < 0.1], raised
    # the places a robot stood survive a restart of the service
    f.checkpoint(tmp_path / "state")
    back = Fuser.restore(tmp_path / "state", FusionSettings(fleet="t", align=False))
    assert np.allclose(back.robot_stops(), stops)
    # and the covariance each first reported, from which a robot's drift is counted
    for rid, r in f.robots.items():
        assert r.first_pose_cov is not None
        assert np.array_equal(back.robots[rid].first_pose_cov, r.first_pose_cov)
    assert back.drift_m() == f.drift_m()
    # a damaged list of stops is named, not a crash
    meta = json.loads((tmp_path / "state" / "state.json").read_text())
    meta["robots"][0]["stops"] = [[0.1]]
    (tmp_path / "state" / "state.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="stops"):
        Fuser.restore(tmp_path / "state", FusionSettings(fleet="t", align=False))


@pytest.fixture(scope="module")
def explored() -> tuple[object, object]:
    scene = generate_scene(16)
    return scene, explore_scene(scene, seed=16, settings=ExploreSettings(rounds=12))


def test_robots_go_and_look_and_decide_more_without_falling(explored: tuple[object, object]) -> None:
    scene, res = explored
    assert res.legs and res.falls == []  # type: ignore[attr-defined]
    scan = res.scan  # type: ignore[attr-defined]

    def observed(t: object) -> bool:
        return lit_object(scan, t)

    def deciding(t: object) -> bool:
        return deciding_observed(scan, t, extractable_only=True)

    before = score_scene(16, scene, res.before, res.grid_before, observed, deciding)  # type: ignore[attr-defined]
    after = score_scene(16, scene, res.after, res.fuser.grid(), observed, deciding)  # type: ignore[attr-defined]
    assert after.false_safe == 0 and after.false_free_cells == 0
    assert after.unknown_entries / after.covering_entries < before.unknown_entries / before.covering_entries
    assert after.decided_correct == after.decided_entries  # every decided verdict is the truth's
    # every leg's body stays off everything but what one robot drives across, on the truth
    crossable = {t.name for t in expected_obstacles(scene) if t.verdict == "drive"}
    for leg in res.legs:  # type: ignore[attr-defined]
        for o in scene.objects:  # type: ignore[attr-defined]
            if o.name not in crossable:
                assert float(object_shape(o).signed_distance(leg.path_xy).min()) > 0.05
    assert res.sim_time_s >= res.decided_time_s > 0  # type: ignore[attr-defined]


def test_a_robot_never_creeps_towards_ground_nobody_saw_by_the_room_it_stands_in() -> None:
    # generated arena 33: a robot facing a hole's corner with unknown ground between them was sent
    # 10 mm on each round, every stop within the disc round where it stood (counted as ground to turn
    # on), until its corner went over the hole at round 6
    scene = generate_scene(33)
    res = explore_scene(scene, seed=33, settings=ExploreSettings(rounds=8))
    assert res.falls == []
    assert res.legs


def test_the_explore_benchmark_reports_the_issues_keys(capsys: pytest.CaptureFixture[str]) -> None:
    from triscan.tools.bench import main as bench_main

    assert bench_main(["explore", "--scenes", "1", "--seed", "16", "--rounds", "6", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert {"unknown_before", "unknown_after", "false_safe", "false_free_cells", "decided_correct", "falls",
            "distance_m", "time_to_decide_s", "rms_graph_mm", "rms_per_robot_mm", "rms_odometry_mm"} <= set(doc)
    assert doc["scenes"] == 1 and doc["falls"] == 0 and doc["false_safe"] == 0
    assert doc["unknown_after"] < doc["unknown_before"] and doc["distance_m"] > 0
    assert 0.0 < doc["rms_per_robot_mm"] < 10.0 and 0.0 < doc["rms_graph_mm"] < 10.0 and doc["stops"] > 2
    with pytest.raises(SystemExit) as exc:
        bench_main(["explore", "--scenes", "many"])
    assert exc.value.code == 2 and "--scenes" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        bench_main(["explore", "--drift-mm-per-m", "nan"])
    assert exc.value.code == 2 and "--drift-mm-per-m" in capsys.readouterr().err


def test_a_pose_graph_gives_every_stop_a_view_tied_to_the_last_by_odometry() -> None:
    """``fuse_stops``: one view per stop (``<robot>.<boot>``), an odometry edge between a robot's
    consecutive stops whose covariance is what its odometry's σ grew by, and no voxel lost."""
    from triscan.fusion.fleet_align import odometry_covariance
    from triscan.tools.arena_gen import generate_scene
    from triscan.tools.explore import ExploreSettings, explore_scene, fuse_stops

    scene = generate_scene(16)
    res = explore_scene(scene, seed=16, settings=ExploreSettings(rounds=6, drift_m_per_m=0.05))
    profiles, sweeps = list(res.scan.profiles), list(res.scan.sweeps)
    g = fuse_stops(profiles, sweeps)
    stops = sorted({(p.robot_id, p.boot_id) for p in profiles})
    assert sorted(g.robot_ids) == sorted(f"{r}.{b}" for r, b in stops)
    by_robot: dict[str, list[int]] = {}
    for r, b in stops:
        by_robot.setdefault(r, []).append(b)
    want = {(f"{r}.{a}", f"{r}.{b}") for r, boots in by_robot.items() for a, b in itertools.pairwise(boots)}
    assert set(g.view_links) == want and len(want) >= 2
    grew = 0
    for (a, b), cov in g.view_links.items():
        pa = next(p for p in profiles if f"{p.robot_id}.{p.boot_id}" == a)
        pb = next(p for p in profiles if f"{p.robot_id}.{p.boot_id}" == b)
        grown = odometry_covariance(pb.pose_covariance) - odometry_covariance(pa.pose_covariance)
        assert np.allclose(cov, grown, atol=1e-12)  # a turn on the spot: none (the solver's floor holds it)
        grew += bool(np.trace(cov) > 0)
    assert grew >= 1  # some stop drove there: the odometry's σ grew
    assert sum(len(t.voxmap) for t in g.robots.values()) >= len(res.fuser.fused()[0])


def test_trusted_bounds_after_driving_hold_the_truth_though_the_odometry_drifted() -> None:
    # generated arena 26: a robot's stops, placed by its drifting odometry (sigma 6.4 mm at the end),
    # spread a 307.7 mm platform's hits over 322 mm; its top depth was "at least 312.2 mm"
    scene = generate_scene(26)
    res = explore_scene(scene, seed=26)
    scan = res.scan
    sc = score_scene(26, scene, res.after, res.fuser.grid(), lambda t: lit_object(scan, t),
                     lambda t: deciding_observed(scan, t, extractable_only=True))
    assert sc.unsafe_bounds == [] and sc.false_safe == 0
    # the gateway beside its ramp, widened by the drift, is a bound (unknown), not "impassable" at its end
    assert sc.wrong_decided == [] and sc.decided_correct == sc.decided_entries
    assert max(res.fuser.drift_m().values()) > 0.002  # the robots did drive and drift
