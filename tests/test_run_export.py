"""A run in the viewers' formats: the run MCAP (Foxglove schemas) and the rosbag2, read back by other readers.

Two synthetic robots sweep boxes on a floor (``tools/bench_fusion``); their messages are recorded
as the service records them, ``triscan-fusion export --recording --mcap --rosbag`` writes the run,
and mcap (with mcap-protobuf-support's and triscan's decoders), rosbags and mcap-ros2-support
read it back. Every value is checked against what went in: each Profile's points placed with its
pose, its stamp, its robot's frame; the fused cloud and the obstacles against an independent replay
of the same recording.
"""

from __future__ import annotations

import math
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from triscan.fusion.obstacles import obstacle_label
from triscan.fusion.recording import Recorder
from triscan.fusion.runexport import ros_name
from triscan.fusion.service import replay
from triscan.fusion.settings import FusionSettings
from triscan.protocol import Profile, SweepDone, encode, keys
from triscan.tools.bench_fusion import Box, ScanSettings, SweepOf, SyntheticRobot, SyntheticScene, sweep

FLEET = "t"
SCENE = SyntheticScene((Box(0.35, 0.05, 0.08, 0.12, 0.08, 0.3), Box(0.45, -0.15, 0.10, 0.06, 0.12, -0.5),
                        Box(0.22, -0.06, 0.07, 0.07, 0.06, 0.9)))
ROBOTS = ("r1", "r2-b.c")  # the second is no ROS name as it is


def _quat_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    rng = np.random.default_rng(5)
    robots = [SyntheticRobot(ROBOTS[0], 0.0, 0.0, 0.0, boot_id=1),
              SyntheticRobot(ROBOTS[1], 0.03, 0.10, -0.2, (0.004, -0.003, math.radians(0.5)), boot_id=2)]
    scan = ScanSettings(profiles=24, points=300)
    sweeps: list[SweepOf] = [sweep(SCENE, r, rng, scan, time_ns=1_797_163_200_000_000_000 + 10**9 * i)
                             for i, r in enumerate(robots)]
    tmp = tmp_path_factory.mktemp("run")
    recording = tmp / "service.mcap"
    t = 1_797_163_300_000_000_000
    sent: list[tuple[str, int, Any]] = []
    with Recorder(recording) as rec:
        for sw in sweeps:
            for p in sw.profiles:
                t += 5_000_000
                sent.append((keys.profile_key(FLEET, p.robot_id), t, p))
            assert sw.done is not None
            t += 5_000_000
            sent.append((keys.sweep_key(FLEET, sw.done.robot_id), t, sw.done))
        for key, stamp, msg in sent:
            rec.append(key, encode(msg), stamp)
    mcap, bag = tmp / "run.mcap", tmp / "bag"
    proc = subprocess.run([sys.executable, "-m", "triscan.fusion.service", "export", "--fleet", FLEET,
                           "--recording", str(recording), "--mcap", str(mcap), "--rosbag", str(bag),
                           "--log-level", "WARNING"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    fuser, engine, _ = replay(recording, FusionSettings(fleet=FLEET))  # the same fusion, run independently
    engine.close()
    return {"sent": sent, "mcap": mcap, "bag": bag, "fuser": fuser, "stdout": proc.stdout, "recording": recording}


def _records(data: bytes, fields: list[tuple[str, int, str]], stride: int) -> np.ndarray:
    dtype = np.dtype({"names": [n for n, _, _ in fields], "formats": [f for _, _, f in fields],
                      "offsets": [o for _, o, _ in fields], "itemsize": stride})
    return np.frombuffer(data, dtype=dtype)


_FOX_TYPES = {1: "u1", 5: "<u4", 7: "<f4", 8: "<f8"}  # foxglove PackedElementField numeric types
_ROS_TYPES = {7: "<f4", 6: "<u4", 2: "u1", 8: "<f8"}  # sensor_msgs/PointField datatypes


def _read_mcap(path: Path) -> dict[str, list[tuple[Any, Any, Any]]]:
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders

    from triscan.protocol.recordings import decoder_factory

    by_topic: dict[str, list[tuple[Any, Any, Any]]] = defaultdict(list)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[decoder_factory(), ProtobufDecoders()])
        summary = reader.get_summary()
        assert summary is not None
        for ch in summary.channels.values():  # every channel declares a schema
            assert ch.schema_id in summary.schemas, ch.topic
        for schema, ch, msg, decoded in reader.iter_decoded_messages(log_time_order=False):
            assert decoded is not None
            by_topic[ch.topic].append((schema, msg, decoded))
    return by_topic


def test_run_mcap_holds_the_triscan_messages_and_the_foxglove_channels(run: dict[str, Any]) -> None:
    topics = _read_mcap(run["mcap"])
    sent = run["sent"]
    # the triscan messages, exactly as recorded, on their keys, decoded by triscan.protocol's factory
    raw = [(k, m.log_time, encode(d)) for k, v in topics.items() if k.startswith("triscan/") for _, m, d in v]
    assert sorted(raw) == sorted((k, t, encode(msg)) for k, t, msg in sent)
    profiles = {(p.robot_id, p.seq): (t, p) for _, t, p in sent if isinstance(p, Profile)}
    # per-Profile points in map, placed with the Profile's pose, stamped with its capture time
    seen = 0
    for rid in ROBOTS:
        clouds = topics[f"/triscan/{ros_name(rid)}/points"]
        mine = sorted((p.capture_time_ns, t, p) for (r, _), (t, p) in profiles.items() if r == rid)
        assert len(clouds) == len(mine)
        for (schema, msg, cloud), (capture, log_t, p) in zip(clouds, mine, strict=True):
            assert schema.name == "foxglove.PointCloud" and schema.encoding == "protobuf"
            assert cloud.frame_id == "map" and msg.log_time == log_t
            assert cloud.timestamp.seconds * 10**9 + cloud.timestamp.nanos == capture
            rec = _records(cloud.data, [(f.name, f.offset, _FOX_TYPES[f.type]) for f in cloud.fields],
                           cloud.point_stride)
            T = p.pose.to_matrix()
            want = p.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
            got = np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
            np.testing.assert_allclose(got, want, atol=2e-6)
            assert np.array_equal(rec["intensity"], p.intensity) and np.array_equal(rec["quality"], p.quality)
            seen += 1
    assert seen == len(profiles)
    # the robots' poses: map -> <robot>/base_link at each capture time
    tfs = topics["/tf"]
    assert len(tfs) == len(profiles)
    by_stamp = {p.capture_time_ns: p for _, p in profiles.values()}
    for schema, _, tf in tfs:
        assert schema.name == "foxglove.FrameTransform"
        p = by_stamp[tf.timestamp.seconds * 10**9 + tf.timestamp.nanos]
        assert tf.parent_frame_id == "map" and tf.child_frame_id == f"{p.robot_id}/base_link"
        T = p.pose.to_matrix()
        np.testing.assert_allclose([tf.translation.x, tf.translation.y, tf.translation.z], T[:3, 3], atol=1e-12)
        q = tf.rotation
        np.testing.assert_allclose(_quat_matrix(q.x, q.y, q.z, q.w), T[:3, :3], atol=1e-9)
    # a summary at each SweepDone (after its alignment), stamped with its arrival
    dones = [t for _, t, m in sent if isinstance(m, SweepDone)]
    fused = topics["/triscan/fused_cloud"]
    scenes = topics["/triscan/obstacles"]
    assert [m.log_time for _, m, _ in fused] == [m.log_time for _, m, _ in scenes] == dones
    _, _, last = fused[-1]
    rec = _records(last.data, [(f.name, f.offset, _FOX_TYPES[f.type]) for f in last.fields], last.point_stride)
    c, _, members = run["fuser"].fused()
    order_got = np.lexsort((rec["z"], rec["y"], rec["x"]))
    order_want = np.lexsort(tuple(c.astype(np.float32).T[::-1]))
    np.testing.assert_array_equal(np.stack([rec["x"], rec["y"], rec["z"]], 1)[order_got],
                                  c.astype(np.float32)[order_want])
    assert np.array_equal(rec["robot"][order_got], members.first()[order_want])
    assert last.frame_id == "map" and {"red", "green", "blue", "alpha"} <= {f.name for f in last.fields}
    # the obstacles as labelled boxes: kind, verdict, robots needed
    obstacles = run["fuser"].obstacles()
    assert obstacles
    _, _, scene = scenes[-1]
    assert len(scene.entities) == len(obstacles) and scene.deletions
    for ent, ob in zip(sorted(scene.entities, key=lambda e: e.id), sorted(obstacles, key=lambda o: f"obstacle-{o.id}"),
                       strict=True):
        meta = {kv.key: kv.value for kv in ent.metadata}
        assert ent.id == f"obstacle-{ob.id}" and ent.frame_id == "map"
        assert meta["kind"] == ob.kind and meta["verdict"] == ob.verdict
        assert meta["robots_needed"] == ("" if ob.robots_needed is None else str(ob.robots_needed))
        label = ent.texts[0].text
        assert label == obstacle_label(ob) and ob.kind in label and ob.verdict in label
        (cube,) = ent.cubes
        assert (cube.pose.position.x, cube.pose.position.y) == pytest.approx((ob.x_m, ob.y_m))
        assert cube.size.x == pytest.approx(max(ob.width_mm / 1e3, 0.01))
    assert "2 summaries" in run["stdout"]


def test_rosbag_reads_back_with_rosbags_and_mcap_ros2(run: dict[str, Any]) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory as Ros2Decoders
    from rosbags.rosbag2 import Reader

    from triscan.fusion.runexport import typestore

    bag: Path = run["bag"]
    ts = typestore()
    got: dict[str, list[tuple[int, Any]]] = defaultdict(list)
    with Reader(bag) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for conn, stamp, raw in reader.messages():
            got[conn.topic].append((stamp, ts.deserialize_cdr(raw, conn.msgtype)))
    assert types["/triscan/fused_cloud"] == "sensor_msgs/msg/PointCloud2"
    assert types["/tf"] == "tf2_msgs/msg/TFMessage"
    assert types["/triscan/obstacles"] == "visualization_msgs/msg/MarkerArray"
    assert types["/map"] == "nav_msgs/msg/OccupancyGrid"
    assert {f"/triscan/{ros_name(r)}/cloud" for r in ROBOTS} <= set(types)
    # the same bytes through the other reader, decoded by the schemas the bag declares
    files = sorted(bag.glob("*.mcap"))
    assert len(files) == 1
    other: dict[str, list[Any]] = defaultdict(list)
    with open(files[0], "rb") as f:
        for schema, ch, msg, decoded in make_reader(f, decoder_factories=[Ros2Decoders()]).iter_decoded_messages():
            assert schema is not None and schema.encoding == "ros2msg" and ch.message_encoding == "cdr"
            other[ch.topic].append((msg.log_time, decoded))
    assert {k: len(v) for k, v in other.items()} == {k: len(v) for k, v in got.items()}
    sent = run["sent"]
    profiles = [p for _, _, p in sent if isinstance(p, Profile)]
    # the poses: one transform per Profile, REP 103 frames, at its capture time
    by_stamp = {p.capture_time_ns: p for p in profiles}
    assert len(got["/tf"]) == len(profiles)
    for (stamp, msg), (stamp2, msg2) in zip(got["/tf"], other["/tf"], strict=True):
        (tf,) = msg.transforms
        p = by_stamp[stamp]
        assert stamp2 == stamp == tf.header.stamp.sec * 10**9 + tf.header.stamp.nanosec
        assert tf.header.frame_id == "map" and tf.child_frame_id == f"{p.robot_id}/base_link"
        assert msg2.transforms[0].child_frame_id == tf.child_frame_id
        T = p.pose.to_matrix()
        tr, q = tf.transform.translation, tf.transform.rotation
        np.testing.assert_allclose([tr.x, tr.y, tr.z], T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(_quat_matrix(q.x, q.y, q.z, q.w), T[:3, :3], atol=1e-9)
    # the fused cloud of the last summary: the independent replay's voxels, with their robots
    fuser = run["fuser"]
    c, n, members = fuser.fused()
    for cloud in (got["/triscan/fused_cloud"][-1][1], other["/triscan/fused_cloud"][-1][1]):
        assert cloud.header.frame_id == "map" and cloud.height == 1 and cloud.width == len(c)
        rec = _records(bytes(cloud.data), [(f.name, f.offset, _ROS_TYPES[f.datatype]) for f in cloud.fields],
                       cloud.point_step)
        order_got = np.lexsort((rec["z"], rec["y"], rec["x"]))
        order_want = np.lexsort(tuple(c.astype(np.float32).T[::-1]))
        np.testing.assert_array_equal(np.stack([rec["x"], rec["y"], rec["z"]], 1)[order_got],
                                      c.astype(np.float32)[order_want])
        assert np.array_equal(rec["robot"][order_got], members.first()[order_want])
        assert np.array_equal(rec["count"][order_got], n[order_want])
    # each robot's cloud: the voxels it saw
    for i, rid in enumerate(fuser.robot_ids):
        cloud = got[f"/triscan/{ros_name(rid)}/cloud"][-1][1]
        assert cloud.width == int(members.seen_by(i).sum())
    # the obstacles: a cube and a text per obstacle, after a DELETEALL
    obstacles = fuser.obstacles()
    markers = got["/triscan/obstacles"][-1][1].markers
    assert markers[0].action == 3
    texts = {m.id: m.text for m in markers if m.ns == "labels"}
    cubes = {m.id: m for m in markers if m.ns == "obstacles"}
    assert texts == {ob.id: obstacle_label(ob) for ob in obstacles}
    for ob in obstacles:
        assert cubes[ob.id].type == 1 and cubes[ob.id].header.frame_id == "map"
        assert (cubes[ob.id].pose.position.x, cubes[ob.id].pose.position.y) == pytest.approx((ob.x_m, ob.y_m))
    # the floor grid, as occupancy.pgm has it: width along x, rows along y
    grid = fuser.grid()
    assert grid is not None
    occ = grid.occupancy()
    stamp, og = got["/map"][-1]
    assert (og.info.width, og.info.height) == occ.shape and og.header.frame_id == "map"
    assert og.info.resolution == pytest.approx(grid.cell_m)
    np.testing.assert_array_equal(np.asarray(og.data).reshape(occ.shape[1], occ.shape[0]).T, occ)
    # stamps: the summaries arrive with the SweepDones that made them
    dones = [t for _, t, m in sent if isinstance(m, SweepDone)]
    assert [s for s, _ in got["/triscan/fused_cloud"]] == dones


def test_a_checkpoint_exports_one_summary_and_bad_requests_are_refused(run: dict[str, Any], tmp_path: Path) -> None:
    from triscan.fusion.service import main

    state = tmp_path / "state"
    run["fuser"].checkpoint(state)
    out = tmp_path / "snap.mcap"
    assert main(["export", "--fleet", FLEET, "--state", str(state), "--mcap", str(out)]) == 0
    topics = _read_mcap(out)
    assert set(topics) == {"/triscan/fused_cloud", "/triscan/obstacles", "/tf"}
    assert len(topics["/triscan/fused_cloud"]) == 1
    # each robot where it was last, under its correction
    poses, ids = run["fuser"].robot_poses()
    tfs = {m[2].child_frame_id: m[2] for m in topics["/tf"]}
    assert set(tfs) == {f"{rid}/base_link" for rid in ids}
    for rid, pose in zip(ids, poses, strict=True):
        assert tfs[f"{rid}/base_link"].translation.x == pytest.approx(pose[0])
        assert tfs[f"{rid}/base_link"].translation.y == pytest.approx(pose[1])
    assert len(topics["/triscan/obstacles"][0][2].entities) == len(run["fuser"].obstacles())
    # a bag folder that exists is not overwritten; with neither source, the running service is asked,
    # and none answering is a clear error
    (tmp_path / "bag").mkdir()
    assert main(["export", "--fleet", FLEET, "--state", str(state), "--rosbag", str(tmp_path / "bag")]) == 2
    from triscan.protocol.session import free_tcp_port

    assert main(["export", "--mcap", str(tmp_path / "x.mcap"), "--insecure", "--no-multicast",
                 "--connect", f"tcp/127.0.0.1:{free_tcp_port()}", "--timeout-s", "1"]) == 2
    assert not (tmp_path / "x.mcap").exists()
    assert main(["export", "--recording", str(tmp_path / "nope.mcap"), "--mcap", str(tmp_path / "y.mcap")]) == 2


def test_the_service_publishes_the_fused_cloud_as_pointcloud2_on_zenoh() -> None:
    """A real router on 127.0.0.1 (multicast off): the service's ``fusion/points`` samples deserialize
    with rosbags as sensor_msgs/msg/PointCloud2 and hold the service's fused voxels."""
    import threading
    import time

    from triscan.fusion.fuser import Fuser
    from triscan.fusion.runexport import typestore
    from triscan.fusion.service import FusionService
    from triscan.protocol.session import (
        client_config,
        data_publisher,
        local_endpoint,
        open_session,
        router_config,
        wait_for_subscribers,
    )

    rng = np.random.default_rng(8)
    sw = sweep(SCENE, SyntheticRobot("r1", 0.0, 0.0, 0.0, boot_id=3), rng, ScanSettings(profiles=12, points=200))
    ts = typestore()
    got: list[Any] = []
    lock = threading.Lock()

    def on_points(sample: Any) -> None:
        msg = ts.deserialize_cdr(sample.payload.to_bytes(), "sensor_msgs/msg/PointCloud2")
        with lock:
            got.append(msg)

    ep = local_endpoint()
    settings = FusionSettings(fleet=FLEET, align=False)
    with open_session(router_config([ep])) as router:
        service = FusionService(Fuser(settings), router, settings)
        try:
            with open_session(client_config([ep])) as client:
                sub = client.declare_subscriber(keys.fusion_key(FLEET, "points"), on_points)
                pub = data_publisher(client, keys.profile_key(FLEET, "r1"))
                assert wait_for_subscribers(pub, 10.0)
                for p in sw.profiles:
                    pub.put(encode(p))
                assert service.engine.wait_idle(30)
                deadline = time.monotonic() + 30
                while time.monotonic() < deadline:  # the map the last sample showed is the map now
                    c, n, _ = service.fuser.fused()
                    with lock:
                        if len(c) and got and got[-1].width == len(c):
                            break
                    time.sleep(0.05)
                sub.undeclare()
                pub.undeclare()
        finally:
            service.close()
    assert keys.fusion_key(FLEET, "points") == "triscan/t/fusion/points"  # ROS topic /triscan/t/fusion/points
    cloud = got[-1]
    assert cloud.header.frame_id == "map" and cloud.width == len(c) > 0 and not cloud.is_bigendian
    rec = _records(bytes(cloud.data), [(f.name, f.offset, _ROS_TYPES[f.datatype]) for f in cloud.fields],
                   cloud.point_step)
    order_got = np.lexsort((rec["z"], rec["y"], rec["x"]))
    order_want = np.lexsort(tuple(c.astype(np.float32).T[::-1]))
    np.testing.assert_array_equal(np.stack([rec["x"], rec["y"], rec["z"]], 1)[order_got],
                                  c.astype(np.float32)[order_want])
    assert np.array_equal(rec["count"][order_got], n[order_want])
    stamp = cloud.header.stamp.sec * 10**9 + cloud.header.stamp.nanosec
    assert abs(stamp - time.time_ns()) < 120 * 10**9  # stamped when published (wall clock)


def test_an_undecodable_message_is_counted_kept_and_left_out_of_the_derived_channels(tmp_path: Path) -> None:
    from triscan.fusion.recording import iter_recording
    from triscan.fusion.runexport import export_run

    rng = np.random.default_rng(2)
    sw = sweep(SCENE, SyntheticRobot("r1", 0.0, 0.0, 0.0, boot_id=4), rng, ScanSettings(profiles=6, points=100))
    rec_path = tmp_path / "in.mcap"
    with Recorder(rec_path) as rec:
        rec.append(keys.profile_key(FLEET, "r1"), encode(sw.profiles[0]), 10)
        rec.append(keys.profile_key(FLEET, "r1"), b"TSCN\x04\x01garbage", 11)
        rec.append(keys.profile_key(FLEET, "r1"), encode(sw.profiles[1]), 12)
    out = tmp_path / "run.mcap"
    stats = export_run(rec_path, FusionSettings(fleet=FLEET, align=False), mcap=out)
    assert (stats["messages"], stats["profiles"], stats["undecodable"], stats["summaries"]) == (3, 2, 1, 1)
    assert [d for _, _, d in iter_recording(out)][1] == b"TSCN\x04\x01garbage"  # kept as received
    from mcap.reader import make_reader

    with open(out, "rb") as f:
        topics = [ch.topic for _, ch, _ in make_reader(f).iter_messages()]
    assert topics.count("/triscan/r1/points") == topics.count("/tf") == 2
    with pytest.raises(ValueError, match="is the recording being read"):
        export_run(rec_path, FusionSettings(fleet=FLEET), mcap=rec_path)
