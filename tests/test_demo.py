"""The fleet demo end to end: four agent processes on ptys, the fusion service, Zenoh on 127.0.0.1.

It checks what the Quick start promises a user: the three files, readable by the usual tools, and
the arena's gateway, trench and obstacles found with their sizes and the robots needed that
CROSSING.md's rules give for the true dimensions.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from triscan.fusion.crossing import cross_gap, cross_step, pass_gateway
from triscan.sim_scenes.scene import load_scene
from triscan.tools.truth import compare_to_truth

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("demo")
    proc = subprocess.run([sys.executable, "-m", "triscan.tools.demo", "--out", str(out), "--explore"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    # the Quick start explores: the fusion service had every robot sweep, then found nothing undecided
    # in reach (on the arena every verdict is decided by the first sweeps) and said so
    assert "exploration done" in proc.stderr, proc.stderr[-3000:]
    return out, proc.stdout


def test_files_are_written_and_readable(demo: tuple[Path, str]) -> None:
    import open3d as o3d
    import plyfile
    import trimesh

    out, _ = demo
    ply = out / "fused.ply"
    n = len(o3d.io.read_point_cloud(str(ply)).points)
    assert n > 1000
    assert len(trimesh.load(ply).vertices) == n
    data = plyfile.PlyData.read(str(ply))
    assert data["vertex"].count == n and "robot" in data["vertex"].data.dtype.names
    assert (out / "topview.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads((out / "obstacles.json").read_text())
    keys = {"id", "kind", "x_m", "y_m", "height_mm", "width_mm", "length_mm", "robots_needed", "feasible", "rule",
            "bridge_robots", "top_depth_known", "observed_by", "points", "confidence"}
    assert doc["obstacles"] and all(keys <= set(o) for o in doc["obstacles"])


def _near(obstacles: list[dict], kind: str, x: float, y: float, tol: float) -> dict:
    hits = [o for o in obstacles if o["kind"] == kind and math.hypot(o["x_m"] - x, o["y_m"] - y) <= tol]
    assert hits, f"no {kind} within {tol} m of ({x}, {y}): {obstacles}"
    return min(hits, key=lambda o: math.hypot(o["x_m"] - x, o["y_m"] - y))


def test_arena_obstacles_against_the_truth(demo: tuple[Path, str]) -> None:
    out, stdout = demo
    scene = load_scene("arena")
    obstacles = json.loads((out / "obstacles.json").read_text())["obstacles"]
    objects = {o.name: o for o in scene.objects}
    gn, gs = objects["gate_n"], objects["gate_s"]
    gw = _near(obstacles, "gateway", (gn.x_m + gs.x_m) / 2, (gn.y_m + gs.y_m) / 2, 0.04)
    true_gap_mm = scene.truth["gateway_width_mm"]
    assert gw["width_mm"] == pytest.approx(true_gap_mm, abs=10)
    assert gw["robots_needed"] == pass_gateway(true_gap_mm / 1e3).robots_needed == 1
    for block in (gn, gs):
        ob = _near(obstacles, "obstacle", block.x_m, block.y_m, 0.03)
        assert ob["height_mm"] == pytest.approx(block.size_m[2] * 1e3, abs=5)
        assert len(ob["observed_by"]) >= 2
        # seen all round: its 60 mm top is known too shallow to climb (CROSSING.md), as the truth says
        assert ob["robots_needed"] is None and not ob["feasible"]
        assert cross_step(block.size_m[2], min(block.size_m[:2])).robots_needed is None
    tr = objects["trench"]
    width_mm, _, depth_mm = scene.truth["trench_mm"]
    (trench,) = [o for o in obstacles if o["kind"] == "trench"]
    assert abs(trench["x_m"] - tr.x_m) <= tr.size_m[0] / 2 and abs(trench["y_m"] - tr.y_m) <= 0.02
    assert trench["width_mm"] == pytest.approx(width_mm, abs=10)
    assert trench["height_mm"] == pytest.approx(depth_mm, abs=5)
    assert trench["robots_needed"] == cross_gap(width_mm / 1e3).robots_needed == 2
    step = objects["step"]
    raised = [o for o in obstacles if o["kind"] in ("step", "wall", "obstacle")
              and abs(o["x_m"] - step.x_m) <= step.size_m[0] / 2 and abs(o["y_m"] - step.y_m) <= step.size_m[1] / 2]
    # its near top (seen from the east) and its far face (from the west, through the gateway)
    # are one step: the unseen middle between them joins them
    assert [o["kind"] for o in raised] == ["step"], raised
    (top,) = raised
    sx, sy, _ = scene.truth["step_mm"]
    assert top["height_mm"] == pytest.approx(step.size_m[2] * 1e3, abs=4)
    assert top["width_mm"] == pytest.approx(min(sx, sy), abs=15)
    assert top["length_mm"] == pytest.approx(max(sx, sy), abs=15)
    assert top["robots_needed"] == cross_step(step.size_m[2], max(sx, sy) / 1e3).robots_needed == 3
    assert top["top_depth_known"] is True
    # every object of the scene is matched, with the robots needed that the truth gives
    comparison = compare_to_truth(scene, out / "fused.ply", obstacles)
    matched = {r["truth"]: r for r in comparison.rows}
    assert set(matched) >= {"gate_n", "gate_s", "step", "trench"} and not comparison.missed
    for name, row in matched.items():
        assert row["robots_needed"] == row["true_robots_needed"], (name, row)
    # the demo prints the obstacle table and the errors against the truth
    assert "RMS distance to the true surfaces" in stdout and "gateway" in stdout
    rms = float(stdout.split("RMS distance to the true surfaces")[1].split("mm")[0])
    assert np.isfinite(rms) and rms < 10.0
    # and the same recording fused on odometry alone: the fleet's correction must beat it clearly
    odometry = float(stdout.split("without the per-robot correction (odometry only):")[1].split("mm")[0])
    assert rms < 0.7 * odometry, (rms, odometry)


def test_with_exposure_control_the_arena_keeps_its_verdicts(tmp_path: Path) -> None:
    """Exposure control on: long exposures let each robot see the far robots' bodies, 0.9 m across
    the arena, in nobody else's view; kept in the alignment they pulled it (the gateway measured
    126 mm, "impassable", the trench unknown). The robots' bodies stay out of it now."""
    config = tmp_path / "agent.toml"
    config.write_text("[agent]\nexposure_control = true\n")
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "triscan.tools.demo", "--out", str(out), "--agent-config",
                           str(config)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    scene = load_scene("arena")
    obstacles = json.loads((out / "obstacles.json").read_text())["obstacles"]
    gn, gs = (next(o for o in scene.objects if o.name == n) for n in ("gate_n", "gate_s"))
    gw = _near(obstacles, "gateway", (gn.x_m + gs.x_m) / 2, (gn.y_m + gs.y_m) / 2, 0.04)
    assert gw["width_mm"] == pytest.approx(scene.truth["gateway_width_mm"], abs=10) and gw["verdict"] == "pass"
    comparison = compare_to_truth(scene, out / "fused.ply", obstacles)
    assert {r["truth"] for r in comparison.rows} >= {"gate_n", "gate_s", "step", "trench"}
    for row in comparison.rows:
        assert (row["verdict"], row["robots_needed"]) == (row["true_verdict"], row["true_robots_needed"]), row
    profiles = [p for p in obstacles if p["kind"] == "trench"]
    assert profiles and profiles[0]["width_mm"] == pytest.approx(scene.truth["trench_mm"][0], abs=10)


def test_the_demo_ran_secured(demo: tuple[Path, str]) -> None:
    """Mutual TLS with access control per robot: its throw-away CA, and every link on tls/."""
    from triscan.protocol.pki import KeyFolder

    out, _ = demo
    roster = KeyFolder.load(out / "keys" / "base").roster()
    assert set(roster.robots) == {r.id for r in load_scene("arena").robots}
    fusion_log = (out / "logs" / "fusion.log").read_text()
    assert "listening on tls/127.0.0.1:" in fusion_log and "mTLS as base" in fusion_log
    assert "INSECURE" not in fusion_log
    for rid in roster.robots:
        assert "connect=['tls/127.0.0.1:" in (out / "logs" / f"agent-{rid}.log").read_text()


def test_every_agent_reads_the_agent_config(tmp_path: Path) -> None:
    """`--agent-config` reaches every agent: a wrong setting stops each, saying what and where."""
    bad = tmp_path / "agent.toml"
    bad.write_text('[agent]\nexposure_control = "yes"\n')
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "triscan.tools.demo", "--out", str(out), "--insecure",
                           "--agent-config", str(bad), "--timeout-s", "120"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1
    logs = sorted((out / "logs").glob("agent-*.log"))
    assert len(logs) >= 2 and f"agent {logs[0].stem.split('-', 1)[1]} exited 2" in proc.stderr
    for log_file in logs:
        assert "exposure_control: expected true or false, got 'yes'" in log_file.read_text()


def test_the_run_is_left_as_mcap_and_rosbag_with_schemas(demo: tuple[Path, str]) -> None:
    """``run.mcap``: every channel with a schema, every message decoded by it (triscan's decoder for the
    triscan messages, mcap-protobuf-support's for the Foxglove ones); ``rosbag/``: a ROS 2 bag."""
    from collections import Counter

    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
    from mcap_ros2.decoder import DecoderFactory as Ros2Decoders

    from triscan.protocol import Profile
    from triscan.protocol.recordings import decoder_factory

    out, _ = demo
    robots = [r.id for r in load_scene("arena").robots]
    assert not (out / "profiles.mcap").exists()
    schemas: Counter[tuple[str, str]] = Counter()
    captures: dict[str, set[int]] = {r: set() for r in robots}
    with open(out / "run.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[decoder_factory(), ProtobufDecoders()])
        for schema, ch, _, decoded in reader.iter_decoded_messages(log_time_order=False):
            assert schema is not None and decoded is not None, ch.topic
            schemas[(ch.topic if not ch.topic.startswith("triscan/") else ch.topic.rsplit("/", 1)[1],
                     schema.name)] += 1
            if isinstance(decoded, Profile):
                captures[decoded.robot_id].add(decoded.capture_time_ns)
            elif schema.name == "foxglove.FrameTransform":
                assert decoded.child_frame_id.split("/")[0] in robots and decoded.parent_frame_id == "map"
                # each pose is that of a Profile of the robot, at its capture time
                assert decoded.timestamp.seconds * 10**9 + decoded.timestamp.nanos in captures[
                    decoded.child_frame_id.split("/")[0]]
    assert schemas[("profile", "triscan.Profile")] == sum(len(c) for c in captures.values()) > 0
    assert schemas[("sweep", "triscan.SweepDone")] == len(robots)
    assert schemas[("/tf", "foxglove.FrameTransform")] == schemas[("profile", "triscan.Profile")]
    for rid in robots:
        assert schemas[(f"/triscan/{rid}/points", "foxglove.PointCloud")] == len(captures[rid])
    assert schemas[("/triscan/fused_cloud", "foxglove.PointCloud")] >= 1
    assert schemas[("/triscan/obstacles", "foxglove.SceneUpdate")] >= 1
    (bag,) = (out / "rosbag").glob("*.mcap")
    topics: Counter[str] = Counter()
    with open(bag, "rb") as f:
        for schema, ch, _, decoded in make_reader(f, decoder_factories=[Ros2Decoders()]).iter_decoded_messages():
            assert decoded is not None
            topics[f"{ch.topic} {schema.name}"] += 1
    assert topics["/triscan/fused_cloud sensor_msgs/msg/PointCloud2"] >= 1
    assert topics["/tf tf2_msgs/msg/TFMessage"] == schemas[("profile", "triscan.Profile")]
    assert topics["/triscan/obstacles visualization_msgs/msg/MarkerArray"] >= 1
    assert topics["/map nav_msgs/msg/OccupancyGrid"] >= 1
    assert (out / "rosbag" / "metadata.yaml").exists()
