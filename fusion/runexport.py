"""A run in the viewers' formats: an MCAP with Foxglove schemas beside the triscan messages, a rosbag2.

:func:`export_run` replays a recording (``triscan-fusion --record``) through a fresh
:class:`~triscan.fusion.fuser.Fuser` and writes, for what went in:

``run.mcap`` (:class:`McapRun`, protobuf messages of the Foxglove schemas, written with the
message classes of ``foxglove-sdk`` into our own :class:`~triscan.fusion.recording.Recorder`)

- the triscan messages themselves on their keys (``triscan/1``, with their schemas), so the file
  replays and decodes like the service's own recording;
- ``/triscan/<robot>/points`` (``foxglove.PointCloud``, frame ``map``): each Profile's points
  placed with the pose it carried, stamped with its capture time;
- ``/tf`` (``foxglove.FrameTransform``): ``map`` → ``<robot>/base_link`` at each Profile's capture time;
- at each summary: ``/triscan/fused_cloud`` (``foxglove.PointCloud``, the fused voxels in ``map``,
  coloured by robot, with a ``robot`` index field) and ``/triscan/obstacles``
  (``foxglove.SceneUpdate``: one box per obstacle, labelled with kind, verdict and robots needed).

a rosbag2 folder (:class:`RosbagRun`, MCAP storage, CDR, written with ``rosbags``)

- ``/tf`` (``tf2_msgs/msg/TFMessage``), as above;
- at each summary: ``/triscan/fused_cloud`` (``sensor_msgs/msg/PointCloud2``: x, y, z float32, ``robot``
  and ``count`` uint32), ``/triscan/<robot>/cloud`` (the voxels each robot saw, x, y, z),
  ``/triscan/obstacles`` (``visualization_msgs/msg/MarkerArray``: a cube and a text per obstacle)
  and ``/map`` (``nav_msgs/msg/OccupancyGrid``, the floor grid of ``occupancy.pgm``).

A *summary* of a replay is taken at each SweepDone (where the live service realigns the robots)
after the alignment, and at the end if messages came after the last one. From a checkpoint
(:func:`export_state`) there is one summary, with each robot's last corrected pose on ``/tf``, and
no per-Profile channels (a checkpoint keeps the
map, not the Profiles).

Frames per REP 103: ``map`` (x east/forward, z up), a robot's ``base_link`` under ``<robot>/``.
Topic names use robot ids made ROS-safe (:func:`ros_name`); frame ids keep them as they are.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from triscan.fusion.obstacles import obstacle_label
from triscan.protocol import DecodeError, Obstacle, Profile, SweepDone, decode

if TYPE_CHECKING:
    from triscan.fusion.fuser import Fuser
    from triscan.fusion.settings import FusionSettings

log = logging.getLogger(__name__)

#: the ROS 2 distribution whose message definitions the bag and the live cloud use
ROS_DISTRO = "jazzy"
#: topics (ROS names, also the MCAP's derived topics)
FUSED_TOPIC = "/triscan/fused_cloud"
OBSTACLES_TOPIC = "/triscan/obstacles"
TF_TOPIC = "/tf"
MAP_TOPIC = "/map"
MAP_FRAME = "map"

#: verdict → RGBA colour of its box (0..1)
VERDICT_COLORS: dict[str, tuple[float, float, float, float]] = {
    "drive": (0.2, 0.8, 0.2, 0.5), "climb": (1.0, 0.65, 0.0, 0.5), "bridge": (0.2, 0.5, 1.0, 0.5),
    "pass": (0.3, 0.9, 0.9, 0.4), "impassable": (0.9, 0.1, 0.1, 0.6), "unknown": (0.6, 0.6, 0.6, 0.5),
}
#: per-robot colours of the fused cloud (robot index modulo the table), RGB 0..255
ROBOT_COLORS = np.array([(230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180),
                         (70, 240, 240), (240, 50, 230), (210, 245, 60)], dtype=np.uint8)


def ros_name(name: str) -> str:
    """A robot or fleet name as one ROS name token: characters other than ``[A-Za-z0-9_]`` become
    ``_``, and a leading digit gets an ``r`` before it (ROS names start with a letter)."""
    out = "".join(c if (c.isascii() and (c.isalnum() or c == "_")) else "_" for c in name)
    return out if out and out[0].isalpha() else f"r{out}"


def points_topic(robot: str) -> str:
    """``/triscan/<robot>/points``: the robot's Profiles in ``map`` (MCAP)."""
    return f"/triscan/{ros_name(robot)}/points"


def robot_cloud_topic(robot: str) -> str:
    """``/triscan/<robot>/cloud``: the fused voxels the robot saw (rosbag)."""
    return f"/triscan/{ros_name(robot)}/cloud"


def base_frame(robot: str) -> str:
    """``<robot>/base_link``: the robot's body frame (REP 103, a prefix per robot)."""
    return f"{robot}/base_link"


def yaw_quaternion(yaw_rad: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw_rad`` about z."""
    return 0.0, 0.0, math.sin(yaw_rad / 2), math.cos(yaw_rad / 2)


def matrix_quaternion(R: npt.NDArray[np.float64]) -> tuple[float, float, float, float]:
    """(x, y, z, w), w ≥ 0, of a (3, 3) rotation matrix."""
    m = np.asarray(R, dtype=np.float64)
    t = float(np.trace(m))
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s)
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = math.sqrt(max(0.0, 1.0 + m[i, i] - m[j, j] - m[k, k])) * 2
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (m[j, i] + m[i, j]) / s
        v[k] = (m[k, i] + m[i, k]) / s
        q = (v[0], v[1], v[2], (m[k, j] - m[j, k]) / s)
    x, y, z, w = (float(c) for c in q)
    if w < 0:
        x, y, z, w = -x, -y, -z, -w
    n = math.sqrt(x * x + y * y + z * z + w * w)
    return x / n, y / n, z / n, w / n


@dataclass(frozen=True)
class Snapshot:
    """What a summary shows: the map at one moment.

    Attributes
    ----------
    time_ns : int
        Stamp, ns since the Unix epoch.
    centroids : numpy.ndarray, shape (N, 3), float64
        Fused voxel centroids in ``map``, m.
    robot_index : numpy.ndarray, shape (N,), int32
        The lowest index (into ``robot_ids``) of the robots that saw each voxel.
    counts : numpy.ndarray, shape (N,), uint32
        Points in each voxel.
    per_robot : dict of str to numpy.ndarray of shape (M, 3)
        The voxel centroids each robot saw, m.
    robot_ids : list of str
        Robot ids by index.
    obstacles : list of Obstacle
        The summary's obstacles (positions in ``map``).
    floor_z_m : float
        Height of the floor in ``map`` at the origin, m.
    grid : tuple or None
        ``(occupancy (nx, ny) int8, (x0, y0) m, cell m)``: the floor grid, or None before one exists.
    """

    time_ns: int
    centroids: npt.NDArray[np.float64]
    robot_index: npt.NDArray[np.int32]
    counts: npt.NDArray[np.uint32]
    per_robot: dict[str, npt.NDArray[np.float64]]
    robot_ids: list[str]
    obstacles: list[Obstacle]
    floor_z_m: float
    grid: tuple[npt.NDArray[np.int8], tuple[float, float], float] | None


def snapshot(fuser: Fuser, time_ns: int) -> Snapshot:
    """The map of ``fuser`` now, stamped ``time_ns``."""
    obstacles = list(fuser.obstacles())  # first: it brings the floor and the grid up to date
    c, n, m = fuser.fused()
    ids = list(fuser.robot_ids)
    per_robot = {rid: np.asarray(c[m.seen_by(i)], dtype=np.float64) for i, rid in enumerate(ids)}
    floor = fuser.floor()
    floor_z = 0.0 if floor is None else float(-floor.offset_m / floor.normal[2])
    grid = fuser.grid()
    ground = None
    if grid is not None:
        origin = grid.map_xy(grid.origin[None, :])[0]
        ground = (grid.occupancy(), (float(origin[0]), float(origin[1])), float(grid.cell_m))
    return Snapshot(time_ns=int(time_ns), centroids=np.asarray(c, dtype=np.float64),
                    robot_index=np.asarray(m.first(), dtype=np.int32), counts=np.asarray(n, dtype=np.uint32),
                    per_robot=per_robot, robot_ids=ids, obstacles=obstacles, floor_z_m=floor_z,
                    grid=ground)


def profile_points_map(profile: Profile) -> npt.NDArray[np.float32]:
    """A Profile's points (N, 3) in ``map``, m, placed with the pose it carries."""
    T = profile.pose.to_matrix()
    p = np.asarray(profile.points, dtype=np.float64)
    return (p @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


Vec3 = tuple[float, float, float]


def obstacle_box(ob: Obstacle, floor_z_m: float) -> tuple[Vec3, Vec3, float]:
    """``(centre m, size m, yaw rad)`` of an obstacle's box in ``map``: x along ``heading_deg`` (the
    width), y along the length, z its height above the floor (holes and trenches: its depth below).
    A size of 0 (a gateway's height) is drawn 10 mm thick."""
    h = abs(ob.height_mm) / 1e3
    below = ob.kind in ("hole", "trench")
    zc = floor_z_m - h / 2 if below else floor_z_m + h / 2
    size = tuple(max(v, 0.01) for v in (ob.width_mm / 1e3, ob.length_mm / 1e3, h))
    return (ob.x_m, ob.y_m, zc), (size[0], size[1], size[2]), math.radians(ob.heading_deg)


def fused_records(centroids: npt.NDArray[np.float64], robot_index: npt.ArrayLike,
                  counts: npt.ArrayLike) -> npt.NDArray[np.void]:
    """Fused voxels (N, 3) m, their robot index and point count (N,) as packed records of 20 bytes:
    x, y, z float32 (m), robot, count uint32."""
    rec = np.zeros(len(centroids), dtype=FUSED_DTYPE)
    rec["x"], rec["y"], rec["z"] = (np.asarray(centroids)[:, i].astype(np.float32) for i in range(3))
    rec["robot"] = np.asarray(robot_index, dtype=np.uint32)
    rec["count"] = np.asarray(counts, dtype=np.uint32)
    return rec


def fused_cloud_bytes(snap: Snapshot) -> npt.NDArray[np.void]:
    """A snapshot's fused cloud as :func:`fused_records`."""
    return fused_records(snap.centroids, snap.robot_index, snap.counts)


FUSED_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("robot", "<u4"), ("count", "<u4")])


# ----------------------------------------------------------------------------- MCAP (Foxglove)


class McapRun:
    """Writes a run's MCAP: the triscan messages, and the derived channels in Foxglove schemas.

    Parameters
    ----------
    path : pathlib.Path
        The ``.mcap`` file (replaced).
    fleet : str
        Stored in the metadata record.
    """

    def __init__(self, path: Path, fleet: str) -> None:
        from triscan.fusion.recording import Recorder

        self.path = Path(path)
        self.rec = Recorder(self.path, overwrite=True, metadata={"fleet": fleet, "frame": MAP_FRAME})
        self._channels: dict[str, int] = {}

    def _channel(self, topic: str, message_class: Any) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            s = message_class.get_schema()
            ch = self._channels[topic] = self.rec.add_channel(topic, "protobuf", (s.name, s.encoding, bytes(s.data)))
        return ch

    def raw(self, key: str, time_ns: int, payload: bytes) -> None:
        """A triscan message as received (its key, receive time)."""
        self.rec.append(key, payload, time_ns)

    def profile(self, profile: Profile, log_ns: int) -> None:
        """The Profile's points in ``map`` and its robot's pose."""
        import foxglove.messages as fm

        stamp = _fox_time(profile.capture_time_ns)
        pts = profile_points_map(profile)
        rec = np.zeros(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "u1"),
                                        ("quality", "u1"), ("pad", "u1", 2)])
        rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        rec["intensity"], rec["quality"] = profile.intensity, profile.quality
        F = fm.PackedElementFieldNumericType
        cloud = fm.PointCloud(timestamp=stamp, frame_id=MAP_FRAME, pose=_fox_pose((0, 0, 0), (0, 0, 0, 1)),
                              point_stride=16, data=rec.tobytes(),
                              fields=[fm.PackedElementField(name="x", offset=0, type=F.Float32),
                                      fm.PackedElementField(name="y", offset=4, type=F.Float32),
                                      fm.PackedElementField(name="z", offset=8, type=F.Float32),
                                      fm.PackedElementField(name="intensity", offset=12, type=F.Uint8),
                                      fm.PackedElementField(name="quality", offset=13, type=F.Uint8)])
        self.rec.write(self._channel(points_topic(profile.robot_id), fm.PointCloud), cloud.encode(), log_ns,
                       profile.capture_time_ns)
        T = profile.pose.to_matrix()
        tf = fm.FrameTransform(timestamp=stamp, parent_frame_id=MAP_FRAME, child_frame_id=base_frame(profile.robot_id),
                               translation=fm.Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                               rotation=_fox_quat(matrix_quaternion(T[:3, :3])))
        self.rec.write(self._channel(TF_TOPIC, fm.FrameTransform), tf.encode(), log_ns, profile.capture_time_ns)

    def robot_pose(self, robot_id: str, pose: tuple[float, float, float], stamp_ns: int, log_ns: int) -> None:
        """``map`` → ``<robot>/base_link`` from a corrected pose ``(x_m, y_m, yaw_rad)`` on the floor."""
        import foxglove.messages as fm

        tf = fm.FrameTransform(timestamp=_fox_time(stamp_ns), parent_frame_id=MAP_FRAME,
                               child_frame_id=base_frame(robot_id),
                               translation=fm.Vector3(x=float(pose[0]), y=float(pose[1]), z=0.0),
                               rotation=_fox_quat(yaw_quaternion(float(pose[2]))))
        self.rec.write(self._channel(TF_TOPIC, fm.FrameTransform), tf.encode(), log_ns, stamp_ns)

    def summary(self, snap: Snapshot, log_ns: int) -> None:
        """The fused cloud (coloured by robot) and the obstacles' labelled boxes."""
        import foxglove.messages as fm

        stamp = _fox_time(snap.time_ns)
        base = fused_cloud_bytes(snap)
        rgba = np.zeros(len(base), dtype=[("r", "u1"), ("g", "u1"), ("b", "u1"), ("a", "u1")])
        col = ROBOT_COLORS[snap.robot_index % len(ROBOT_COLORS)] if len(base) else np.zeros((0, 3), np.uint8)
        rgba["r"], rgba["g"], rgba["b"], rgba["a"] = col[:, 0], col[:, 1], col[:, 2], 255
        packed = np.zeros(len(base), dtype=[("base", FUSED_DTYPE), ("rgba", rgba.dtype)])
        packed["base"], packed["rgba"] = base, rgba
        F = fm.PackedElementFieldNumericType
        fields = [fm.PackedElementField(name=n, offset=o, type=t) for n, o, t in (
            ("x", 0, F.Float32), ("y", 4, F.Float32), ("z", 8, F.Float32), ("robot", 12, F.Uint32),
            ("count", 16, F.Uint32), ("red", 20, F.Uint8), ("green", 21, F.Uint8), ("blue", 22, F.Uint8),
            ("alpha", 23, F.Uint8))]
        cloud = fm.PointCloud(timestamp=stamp, frame_id=MAP_FRAME, pose=_fox_pose((0, 0, 0), (0, 0, 0, 1)),
                              point_stride=packed.dtype.itemsize, fields=fields, data=packed.tobytes())
        self.rec.write(self._channel(FUSED_TOPIC, fm.PointCloud), cloud.encode(), log_ns, snap.time_ns)
        entities = []
        for ob in snap.obstacles:
            centre, size, yaw = obstacle_box(ob, snap.floor_z_m)
            color = fm.Color(**dict(zip("rgba", VERDICT_COLORS.get(ob.verdict, VERDICT_COLORS["unknown"]),
                                        strict=True)))
            top = (centre[0], centre[1], centre[2] + size[2] / 2 + 0.03)
            entities.append(fm.SceneEntity(
                timestamp=stamp, frame_id=MAP_FRAME, id=f"obstacle-{ob.id}",
                metadata=[fm.KeyValuePair(key=k, value=v) for k, v in (
                    ("kind", ob.kind), ("verdict", ob.verdict),
                    ("robots_needed", "" if ob.robots_needed is None else str(ob.robots_needed)),
                    ("label", obstacle_label(ob)))],
                cubes=[fm.CubePrimitive(pose=_fox_pose(centre, yaw_quaternion(yaw)),
                                        size=fm.Vector3(x=size[0], y=size[1], z=size[2]), color=color)],
                texts=[fm.TextPrimitive(pose=_fox_pose(top, (0, 0, 0, 1)), billboard=True, font_size=14.0,
                                        scale_invariant=True, color=fm.Color(r=1.0, g=1.0, b=1.0, a=1.0),
                                        text=obstacle_label(ob))]))
        clear = fm.SceneEntityDeletion(timestamp=stamp, type=fm.SceneEntityDeletionType.All)
        update = fm.SceneUpdate(deletions=[clear], entities=entities)
        self.rec.write(self._channel(OBSTACLES_TOPIC, fm.SceneUpdate), update.encode(), log_ns, snap.time_ns)

    def close(self) -> None:
        """Finish the file."""
        self.rec.close()


def _fox_time(ns: int) -> Any:
    import foxglove.messages as fm

    return fm.Timestamp(int(ns) // 1_000_000_000, int(ns) % 1_000_000_000)


def _fox_quat(q: tuple[float, float, float, float]) -> Any:
    import foxglove.messages as fm

    return fm.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])


def _fox_pose(p: tuple[float, float, float], q: tuple[float, float, float, float]) -> Any:
    import foxglove.messages as fm

    return fm.Pose(position=fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])), orientation=_fox_quat(q))


# ----------------------------------------------------------------------------- ROS 2


def typestore() -> Any:
    """The ``rosbags`` type store of :data:`ROS_DISTRO`."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(getattr(Stores, f"ROS2_{ROS_DISTRO.upper()}"))


def _ros_time(ts: Any, ns: int) -> Any:
    return ts.types["builtin_interfaces/msg/Time"](sec=int(ns) // 1_000_000_000, nanosec=int(ns) % 1_000_000_000)


def _header(ts: Any, ns: int, frame: str = MAP_FRAME) -> Any:
    return ts.types["std_msgs/msg/Header"](stamp=_ros_time(ts, ns), frame_id=frame)


def _ros_pose(ts: Any, p: tuple[float, float, float], q: tuple[float, float, float, float]) -> Any:
    t = ts.types
    return t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]),
                                                                            z=float(p[2])),
                                       orientation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))


def pointcloud2(ts: Any, stamp_ns: int, records: npt.NDArray[Any], frame: str = MAP_FRAME) -> Any:
    """A ``sensor_msgs/msg/PointCloud2`` of packed numpy records (float32 and uint32 fields, little-endian)."""
    PF = ts.types["sensor_msgs/msg/PointField"]
    kinds = {np.dtype("<f4"): PF.FLOAT32, np.dtype("<u4"): PF.UINT32, np.dtype("u1"): PF.UINT8}
    layout: Mapping[str, Any] = records.dtype.fields or {}
    fields = [PF(name=n, offset=int(layout[n][1]), datatype=kinds[layout[n][0]], count=1)
              for n in records.dtype.names or ()]
    step = records.dtype.itemsize
    data = np.frombuffer(np.ascontiguousarray(records).tobytes(), dtype=np.uint8)
    return ts.types["sensor_msgs/msg/PointCloud2"](header=_header(ts, stamp_ns, frame), height=1, width=len(records),
                                                   fields=fields, is_bigendian=False, point_step=step,
                                                   row_step=step * len(records), data=data, is_dense=True)


def fused_cloud_cdr(fuser: Fuser, stamp_ns: int, ts: Any | None = None, fused: Any | None = None) -> bytes:
    """The fused cloud of ``fuser`` as a CDR-serialized ``sensor_msgs/msg/PointCloud2``
    (:data:`ROS_DISTRO`'s definition, frame ``map``, fields as :func:`fused_records`); ``fused``: the
    map already merged (:meth:`Fuser.last_fused`), None: merged now."""
    ts = typestore() if ts is None else ts
    c, n, m = fuser.fused() if fused is None else fused
    msg = pointcloud2(ts, stamp_ns, fused_records(c, m.first(), n))
    return bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))


class RosbagRun:
    """Writes a run's rosbag2 folder (MCAP storage, CDR) with ``rosbags``.

    Parameters
    ----------
    path : pathlib.Path
        The bag folder; it must not exist (``rosbags`` creates it).
    """

    def __init__(self, path: Path) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path = Path(path)
        self.ts = typestore()
        self.writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self.writer.open()
        self._conns: dict[str, Any] = {}

    def _write(self, topic: str, msgtype: str, msg: Any, ns: int) -> None:
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._conns[topic] = self.writer.add_connection(topic, msgtype, typestore=self.ts)
        self.writer.write(conn, int(ns), self.ts.serialize_cdr(msg, msgtype))

    def raw(self, key: str, time_ns: int, payload: bytes) -> None:
        """(The triscan messages stay in the MCAP; the bag holds ROS messages only.)"""

    def profile(self, profile: Profile, log_ns: int) -> None:
        """``map`` → ``<robot>/base_link`` at the Profile's capture time, on ``/tf``."""
        t = self.ts.types
        T = profile.pose.to_matrix()
        q = matrix_quaternion(T[:3, :3])
        tf = t["geometry_msgs/msg/TransformStamped"](
            header=_header(self.ts, profile.capture_time_ns), child_frame_id=base_frame(profile.robot_id),
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                rotation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))
        self._write(TF_TOPIC, "tf2_msgs/msg/TFMessage", t["tf2_msgs/msg/TFMessage"](transforms=[tf]),
                    profile.capture_time_ns)

    def robot_pose(self, robot_id: str, pose: tuple[float, float, float], stamp_ns: int, log_ns: int) -> None:
        """``map`` → ``<robot>/base_link`` from a corrected pose ``(x_m, y_m, yaw_rad)`` on the floor."""
        t = self.ts.types
        q = yaw_quaternion(float(pose[2]))
        tf = t["geometry_msgs/msg/TransformStamped"](
            header=_header(self.ts, stamp_ns), child_frame_id=base_frame(robot_id),
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](x=float(pose[0]), y=float(pose[1]), z=0.0),
                rotation=t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))
        self._write(TF_TOPIC, "tf2_msgs/msg/TFMessage", t["tf2_msgs/msg/TFMessage"](transforms=[tf]), stamp_ns)

    def summary(self, snap: Snapshot, log_ns: int) -> None:
        """Fused and per-robot clouds, obstacle markers and the floor grid."""
        t = self.ts.types
        ns = snap.time_ns
        self._write(FUSED_TOPIC, "sensor_msgs/msg/PointCloud2", pointcloud2(self.ts, ns, fused_cloud_bytes(snap)), ns)
        for rid, pts in snap.per_robot.items():
            rec = np.zeros(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
            rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
            self._write(robot_cloud_topic(rid), "sensor_msgs/msg/PointCloud2", pointcloud2(self.ts, ns, rec), ns)
        Marker = t["visualization_msgs/msg/Marker"]
        empty = {"lifetime": t["builtin_interfaces/msg/Duration"](sec=0, nanosec=0), "frame_locked": False,
                 "points": [], "colors": [], "texture_resource": "",
                 "texture": t["sensor_msgs/msg/CompressedImage"](header=_header(self.ts, ns), format="",
                                                                  data=np.zeros(0, np.uint8)),
                 "uv_coordinates": [], "mesh_resource": "",
                 "mesh_file": t["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
                 "mesh_use_embedded_materials": False}

        def marker(ns_: str, mid: int, kind: int, action: int, pose: Any, scale: tuple[float, float, float],
                   rgba: tuple[float, float, float, float], text: str = "") -> Any:
            return Marker(header=_header(self.ts, ns), ns=ns_, id=mid, type=kind, action=action, pose=pose,
                          scale=t["geometry_msgs/msg/Vector3"](x=scale[0], y=scale[1], z=scale[2]),
                          color=t["std_msgs/msg/ColorRGBA"](r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]), text=text,
                          **empty)

        ident = _ros_pose(self.ts, (0, 0, 0), (0, 0, 0, 1))
        markers = [marker("", 0, Marker.CUBE, Marker.DELETEALL, ident, (1, 1, 1), (0, 0, 0, 0))]
        for ob in snap.obstacles:
            centre, size, yaw = obstacle_box(ob, snap.floor_z_m)
            color = VERDICT_COLORS.get(ob.verdict, VERDICT_COLORS["unknown"])
            markers.append(marker("obstacles", ob.id, Marker.CUBE, Marker.ADD,
                                  _ros_pose(self.ts, centre, yaw_quaternion(yaw)), size, color))
            top = (centre[0], centre[1], centre[2] + size[2] / 2 + 0.03)
            markers.append(marker("labels", ob.id, Marker.TEXT_VIEW_FACING, Marker.ADD,
                                  _ros_pose(self.ts, top, (0, 0, 0, 1)), (0.03, 0.03, 0.03), (1, 1, 1, 1),
                                  obstacle_label(ob)))
        self._write(OBSTACLES_TOPIC, "visualization_msgs/msg/MarkerArray",
                    t["visualization_msgs/msg/MarkerArray"](markers=markers), ns)
        if snap.grid is not None:
            occ, (x0, y0), cell = snap.grid
            info = t["nav_msgs/msg/MapMetaData"](map_load_time=_ros_time(self.ts, ns), resolution=float(cell),
                                                 width=int(occ.shape[0]), height=int(occ.shape[1]),
                                                 origin=_ros_pose(self.ts, (x0, y0, snap.floor_z_m), (0, 0, 0, 1)))
            grid = t["nav_msgs/msg/OccupancyGrid"](header=_header(self.ts, ns), info=info,
                                                   data=np.ascontiguousarray(occ.T).reshape(-1).astype(np.int8))
            self._write(MAP_TOPIC, "nav_msgs/msg/OccupancyGrid", grid, ns)

    def close(self) -> None:
        """Finish the bag (its metadata.yaml)."""
        self.writer.close()


# ----------------------------------------------------------------------------- drivers


def _open_sinks(fleet: str, mcap: Path | None, rosbag: Path | None) -> list[Any]:
    if rosbag is not None and Path(rosbag).exists():
        raise FileExistsError(f"rosbag folder {rosbag} exists (rosbags writes a new bag only): remove it or "
                              "choose another")
    sinks: list[Any] = []
    try:
        if mcap is not None:
            sinks.append(McapRun(Path(mcap), fleet))
        if rosbag is not None:
            sinks.append(RosbagRun(Path(rosbag)))
    except BaseException:
        for s in sinks:
            s.close()
        raise
    return sinks


def export_run(recording: Path, settings: FusionSettings, *, mcap: Path | None = None,
               rosbag: Path | None = None) -> dict[str, Any]:
    """Replay ``recording`` and write the run as MCAP (``mcap``) and/or rosbag2 (``rosbag``).

    Parameters
    ----------
    recording : pathlib.Path
        An MCAP recording of the triscan messages (``triscan-fusion --record``, or a run MCAP).
    settings : FusionSettings
        The fusion's settings (fleet, voxel, alignment), as the service had them.
    mcap, rosbag : pathlib.Path, optional
        The run MCAP file (replaced) and the rosbag2 folder (must not exist).

    Returns
    -------
    dict
        ``messages``, ``profiles``, ``summaries`` written, ``undecodable`` (messages on a triscan
        channel that did not decode: kept in the MCAP, left out of the derived channels) and the
        paths (``mcap``, ``rosbag``).

    A damaged or truncated recording is exported up to the damage (a warning says where).
    """
    from triscan.fusion.fuser import Fuser
    from triscan.fusion.recording import RecordingError, iter_recording
    from triscan.fusion.service import FusionEngine

    if mcap is not None and Path(mcap).resolve() == Path(recording).resolve():
        raise ValueError(f"--mcap {mcap} is the recording being read: choose another file")
    sinks = _open_sinks(settings.fleet, mcap, rosbag)
    fuser = Fuser(settings)
    engine = FusionEngine(fuser, align_in_background=False)
    stats: dict[str, Any] = {"messages": 0, "profiles": 0, "summaries": 0, "undecodable": 0}
    last_ns = 0
    since_summary = 0  # messages after the last summary

    def summary(ns: int) -> None:
        nonlocal since_summary
        since_summary = 0
        engine.wait_idle(600.0)
        engine.align_now()
        snap = snapshot(fuser, ns)
        for s in sinks:
            s.summary(snap, ns)
        stats["summaries"] += 1

    try:
        try:
            for key, t_ns, payload in iter_recording(recording, strict=True):
                stats["messages"] += 1
                since_summary += 1
                last_ns = max(last_ns, t_ns)
                engine.submit(key, payload)
                for s in sinks:
                    s.raw(key, t_ns, payload)
                try:
                    msg = decode(payload)
                except DecodeError:
                    stats["undecodable"] += 1
                    continue
                if isinstance(msg, Profile):
                    stats["profiles"] += 1
                    for s in sinks:
                        s.profile(msg, t_ns)
                elif isinstance(msg, SweepDone):
                    summary(t_ns)
        except RecordingError as exc:
            if stats["messages"] == 0:
                raise
            log.warning("%s; exporting the %d messages before the damage", exc, stats["messages"])
        if since_summary or not stats["summaries"]:  # the end, unless the last SweepDone was the end
            summary(last_ns or time.time_ns())
    finally:
        engine.close()
        for s in sinks:
            s.close()
    stats.update({"mcap": None if mcap is None else str(mcap), "rosbag": None if rosbag is None else str(rosbag)})
    return stats


def export_state(fuser: Fuser, *, mcap: Path | None = None, rosbag: Path | None = None,
                 time_ns: int | None = None, align: bool = True) -> dict[str, Any]:
    """Write one summary of a map (a restored checkpoint, or a running service's) as MCAP and/or
    rosbag2 (see :func:`export_run`); ``align=False`` when the caller's engine aligned it already."""
    ns = time.time_ns() if time_ns is None else int(time_ns)
    sinks = _open_sinks(fuser.settings.fleet, mcap, rosbag)
    try:
        if align and fuser.alignment_stale():
            fuser.realign()
        snap = snapshot(fuser, ns)
        poses, ids = fuser.robot_poses()  # where each robot was last, under its correction
        for s in sinks:
            for rid, pose in zip(ids, poses, strict=True):
                s.robot_pose(rid, (float(pose[0]), float(pose[1]), float(pose[2])), ns, ns)
            s.summary(snap, ns)
    finally:
        for s in sinks:
            s.close()
    return {"messages": 0, "profiles": 0, "summaries": 1, "undecodable": 0,
            "mcap": None if mcap is None else str(mcap), "rosbag": None if rosbag is None else os.fspath(rosbag)}
