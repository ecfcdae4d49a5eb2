"""PLY, obstacles.json and top view outputs, read back with Open3D, trimesh, plyfile and our reader."""

from __future__ import annotations

import json
import pathlib
from dataclasses import asdict, dataclass, field

import numpy as np
import open3d as o3d
import plyfile
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shared_data import CICLOP, needs_ciclop

from triscan.fusion.export import (
    PlyError,
    colors_by_height,
    colors_by_label,
    obstacles_document,
    palette,
    read_ply,
    write_obstacles_json,
    write_ply,
    write_topview,
)

HORUS_PLY = CICLOP / "laser-pc.ply"


@pytest.fixture(scope="module")
def cloud():
    rng = np.random.default_rng(11)
    n = 3000
    points = rng.uniform(-2.0, 2.0, (n, 3))
    robot = rng.integers(0, 4, n)
    extra = {
        "count": rng.integers(1, 100, n).astype(np.uint32),
        "obstacle": rng.integers(-1, 5, n),
        "intensity": rng.uniform(0, 255, n).astype(np.float32),
        "seen_twice": rng.random(n) > 0.5,
    }
    return points, robot, ["r00", "robot one", "r-02", "ünï"], extra


def test_ply_round_trip_with_every_reader(cloud, tmp_path):
    points, robot, ids, extra = cloud
    path = write_ply(tmp_path / "fused.ply", points, robot_index=robot, robot_ids=ids, extra=extra)
    expected_rgb = colors_by_label(robot)
    f32 = points.astype(np.float32).astype(np.float64)

    ours = read_ply(path)
    np.testing.assert_array_equal(ours.points, f32)
    np.testing.assert_array_equal(ours.colors, expected_rgb)
    np.testing.assert_array_equal(ours.robot_index, robot)
    assert ours.robot_ids == ids
    np.testing.assert_array_equal(ours.extras["count"], extra["count"])
    np.testing.assert_array_equal(ours.extras["obstacle"], extra["obstacle"])
    np.testing.assert_array_equal(ours.extras["intensity"], extra["intensity"])
    np.testing.assert_array_equal(ours.extras["seen_twice"], extra["seen_twice"].astype(np.uint8))

    pcd = o3d.io.read_point_cloud(str(path))
    np.testing.assert_allclose(np.asarray(pcd.points), f32, atol=0)
    np.testing.assert_allclose(np.asarray(pcd.colors) * 255.0, expected_rgb, atol=1e-6)
    tpcd = o3d.t.io.read_point_cloud(str(path))
    np.testing.assert_array_equal(tpcd.point["robot"].numpy()[:, 0], robot)
    np.testing.assert_array_equal(tpcd.point["count"].numpy()[:, 0], extra["count"])

    tm = trimesh.load(path)
    assert isinstance(tm, trimesh.PointCloud)
    np.testing.assert_allclose(tm.vertices, f32, atol=0)
    np.testing.assert_array_equal(np.asarray(tm.colors)[:, :3], expected_rgb)

    ply = plyfile.PlyData.read(str(path))
    assert ply.text is False and ply.byte_order == "<"
    v = ply["vertex"].data
    np.testing.assert_array_equal(v["robot"], robot)
    np.testing.assert_array_equal(v["obstacle"], extra["obstacle"])
    assert any(c.startswith("triscan robot_ids ") for c in ply.comments)
    assert json.loads(ply.comments[-1].split(" ", 2)[2]) == ids


def test_ply_colour_by_obstacle_and_empty_cloud(tmp_path):
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    obstacle = np.array([-1, 0, 1])
    path = write_ply(tmp_path / "o.ply", pts, colors=colors_by_label(obstacle),
                     extra={"obstacle": obstacle})
    back = read_ply(path)
    assert tuple(back.colors[0]) == (150, 150, 150)  # the floor, in no obstacle
    assert tuple(back.colors[1]) != tuple(back.colors[2])
    assert back.robot_index is None and back.robot_ids == []
    empty = write_ply(tmp_path / "empty.ply", np.zeros((0, 3)))
    assert read_ply(empty).points.shape == (0, 3)
    assert len(plyfile.PlyData.read(str(empty))["vertex"].data) == 0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"points": np.zeros(3)}, r"points: expected shape \(N, 3\), got \(3,\)"),
        ({"colors": np.zeros((2, 3))}, r"expected colors of shape \(3, 3\), got \(2, 3\)"),
        ({"colors": np.full((3, 3), 300)}, r"expected colors in 0..255"),
        ({"colors": np.full((3, 3), 0.5)}, r"expected uint8 colors"),
        ({"robot_index": [0, 1, 2], "robot_ids": ["a"]}, r"expected robot_index in -1..0"),
        ({"extra": {"x": np.zeros(3)}}, r"property name, got 'x'"),
        ({"extra": {"bad name": np.zeros(3)}}, r"property name"),
        ({"extra": {"c": np.zeros(2)}}, r"expected extra 'c' of shape \(3,\)"),
        ({"extra": {"c": np.array(["a", "b", "c"])}}, r"expected a numeric extra 'c'"),
        ({"extra": {"c": np.array([2**40, 0, 0])}}, r"within int32"),
        ({"robot_ids": ["a\nb"], "robot_index": [0, 0, 0]}, r"without line breaks"),
        ({"points": np.array([[np.nan, 0, 0]] * 3)}, r"expected finite points"),
    ],
)
def test_write_ply_validation(tmp_path, kwargs, match):
    args = {"points": np.zeros((3, 3))} | kwargs
    with pytest.raises(ValueError, match=match):
        write_ply(tmp_path / "bad.ply", **args)
    assert not list(tmp_path.iterdir())  # nothing half-written left behind


@needs_ciclop
def test_real_horus_ply_through_every_reader():
    """A PLY another program wrote: binary little-endian, RGB, an empty face list."""
    ours = read_ply(HORUS_PLY)
    assert ours.points.shape == (5975, 3)
    assert ours.colors is not None and ours.colors.shape == (5975, 3)
    assert ours.comments == ["Generated by Horus software"]
    assert ours.robot_index is None and ours.extras == {}
    assert np.isfinite(ours.points).all()

    ply = plyfile.PlyData.read(str(HORUS_PLY))
    v = ply["vertex"].data
    np.testing.assert_array_equal(ours.points, np.column_stack([v["x"], v["y"], v["z"]]))
    np.testing.assert_array_equal(ours.colors, np.column_stack([v["red"], v["green"], v["blue"]]))
    pcd = o3d.io.read_point_cloud(str(HORUS_PLY))
    np.testing.assert_allclose(np.asarray(pcd.points), ours.points, rtol=1e-6)
    tm = trimesh.load(HORUS_PLY)
    np.testing.assert_allclose(np.asarray(tm.vertices), ours.points, rtol=1e-6)


def test_read_ply_ascii_and_big_endian(tmp_path):
    rng = np.random.default_rng(12)
    pts = rng.uniform(-1, 1, (20, 3)).astype(np.float32)
    vertex = np.empty(20, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("robot", "i4")])
    vertex["x"], vertex["y"], vertex["z"], vertex["robot"] = *pts.T, np.arange(20)
    el = plyfile.PlyElement.describe(vertex, "vertex")
    for text, order in ((True, "="), (False, ">")):
        path = tmp_path / f"p{text}.ply"
        plyfile.PlyData([el], text=text, byte_order=order).write(str(path))
        back = read_ply(path)
        np.testing.assert_allclose(back.points, pts, rtol=1e-6)
        np.testing.assert_array_equal(back.robot_index, np.arange(20))


def test_read_ply_errors_name_the_file(tmp_path, cloud):
    points, robot, ids, _ = cloud
    good = write_ply(tmp_path / "good.ply", points, robot_index=robot, robot_ids=ids).read_bytes()
    cases = {
        "truncated.ply": (good[: len(good) - 100], r"truncated: element 'vertex' needs"),
        "notply.ply": (b"hello world", r"not a PLY file"),
        "noend.ply": (b"ply\nformat ascii 1.0\nelement vertex 1\n", r"no end_header"),
        "novertex.ply": (b"ply\nformat ascii 1.0\nelement face 0\nend_header\n", r"no vertex"),
        "fmt.ply": (b"ply\nformat binary_middle_endian 1.0\nend_header\n", r"unsupported format"),
    }
    for name, (data, match) in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(PlyError, match=match) as info:
            read_ply(tmp_path / name)
        assert name in str(info.value)
    with pytest.raises(PlyError, match="cannot read"):
        read_ply(tmp_path / "missing.ply")


def test_palette_is_stable_and_distinct():
    p8, p64 = palette(8), palette(64)
    assert p64.dtype == np.uint8 and p64.shape == (64, 3)
    np.testing.assert_array_equal(p8, p64[:8])  # colour i does not depend on n
    assert len({tuple(c) for c in p64}) == 64
    # neighbouring robots differ clearly
    assert (np.abs(np.diff(p64.astype(int), axis=0)).sum(axis=1) > 60).all()
    assert palette(0).shape == (0, 3)
    ramp = colors_by_height([0.0, 0.5, 1.0])
    assert tuple(ramp[0]) == (0, 0, 255) and tuple(ramp[2]) == (255, 0, 0)
    with pytest.raises(ValueError, match=r"integer labels of shape \(N,\)"):
        colors_by_label(np.zeros((2, 2), int))


@dataclass
class FakeObstacle:
    """Stands for fusion.obstacles.Obstacle: the same attributes and to_dict()."""

    id: str
    kind: str
    x_m: float
    y_m: float
    height_mm: float
    width_mm: float
    length_mm: float
    robots_needed: int | None
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("extra")
        return d | self.extra


OBSTACLES = [
    FakeObstacle("o1", "step", 0.5, 0.2, 62.0, 300.0, 150.0, 2,
                 {"feasible": True, "observed_by": ["r00", "r01"], "points": np.int64(812),
                  "confidence": np.float32(0.9), "top_depth_known": False}),
    FakeObstacle("o2", "trench", -0.4, 0.6, 40.0, 120.0, 800.0, None,
                 {"feasible": False, "bridge_robots": None, "confidence": float("nan")}),
    {"id": "g1", "kind": "gateway", "x_m": 0.0, "y_m": -0.5, "height_mm": 200.0,
     "width_mm": 90.0, "length_mm": 30.0, "robots_needed": 1, "heading_deg": 30.0},
]


def test_obstacles_json(tmp_path):
    path = write_obstacles_json(tmp_path / "obstacles.json", OBSTACLES)
    doc = json.loads(path.read_text())
    assert list(doc) == ["format", "fleet", "frame_id", "stamp_ns", "seq", "obstacles"]
    assert (doc["format"], doc["frame_id"]) == (2, "map")
    obs = doc["obstacles"]
    assert [o["id"] for o in obs] == ["o1", "o2", "g1"]
    assert obs[0]["points"] == 812 and obs[0]["observed_by"] == ["r00", "r01"]
    assert obs[0]["confidence"] == pytest.approx(0.9)
    assert obs[1]["robots_needed"] is None and obs[1]["confidence"] is None  # NaN -> null
    assert obs[2]["heading_deg"] == 30.0
    empty = obstacles_document([], fleet="f1", stamp_ns=5, seq=2)
    assert empty == {"format": 2, "fleet": "f1", "frame_id": "map", "stamp_ns": 5, "seq": 2, "obstacles": []}
    with pytest.raises(ValueError, match=r"mapping or an object with .to_json\(\), got int"):
        write_obstacles_json(tmp_path / "bad.json", [3])


def test_topview_png(tmp_path):
    rng = np.random.default_rng(13)
    floor = np.column_stack([rng.uniform(-1, 1, (4000, 2)), rng.normal(0, 0.001, 4000)])
    box = np.column_stack([rng.uniform(0.4, 0.6, (500, 2)), np.full(500, 0.062)])
    cents = np.concatenate([floor, box])
    path = write_topview(tmp_path / "topview.png", cents, None, OBSTACLES,
                         robot_positions=[[0.0, 0.0], [-0.5, -0.5]], robot_ids=["r00", "r01"])
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image as mpimg

    img = mpimg.imread(path)
    assert img.shape[0] > 600 and img.shape[1] > 600
    # the picture is not blank: many distinct colours (height map, labels)
    assert len(np.unique(img[..., :3].reshape(-1, 3), axis=0)) > 50
    empty = write_topview(tmp_path / "empty.png", np.zeros((0, 3)), None)
    assert empty.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match=r"expected heights of shape \(4500,\), got \(3,\)"):
        write_topview(tmp_path / "bad.png", cents, np.zeros(3))
    from triscan.fusion.export import _footprint

    corners = _footprint(1.0, 2.0, 0.2, 0.1, np.pi / 2)  # width along +y, length along x
    np.testing.assert_allclose(np.ptp(corners, axis=0), [0.1, 0.2], atol=1e-12)
    np.testing.assert_allclose(corners.mean(axis=0), [1.0, 2.0])
    with pytest.raises(ValueError, match=r"robot_positions of shape \(R, 2\) or \(R, 3\)"):
        write_topview(tmp_path / "bad.png", cents, None, robot_positions=[1.0, 2.0])


def test_topview_draws_the_paths_robots_drove_stop_to_stop(tmp_path):
    """A robot that stood in several places (``tracks``) has its path drawn in red across the map; one
    that stood in one place draws nothing more."""
    import matplotlib.image as mpimg

    floor = np.column_stack([np.random.default_rng(2).uniform(-1, 1, (3000, 2)), np.zeros(3000)])
    path = np.array([[-0.8, -0.8, 0.0], [-0.8, 0.8, 0.0], [0.8, 0.8, 0.0]])
    still = write_topview(tmp_path / "still.png", floor, None, tracks={"r1": path[:1]})
    drove = write_topview(tmp_path / "drove.png", floor, None, tracks={"r1": path, "r2": path[:1, :2]})

    def reddish(p: pathlib.Path) -> int:
        img = mpimg.imread(p)[..., :3]
        return int(np.sum((img[..., 0] > 0.7) & (img[..., 1] < 0.35) & (img[..., 2] < 0.35)))

    assert reddish(drove) > reddish(still) + 500  # two legs of 1.6 m each, dashed
    with pytest.raises(ValueError, match=r"track of r1 of shape \(S, 2\) or \(S, 3\)"):
        write_topview(tmp_path / "bad.png", floor, None, tracks={"r1": [1.0, 2.0]})


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    n=st.integers(0, 50),
    ids=st.lists(st.text(min_size=1, max_size=8).filter(lambda s: "\n" not in s and "\r" not in s),
                 min_size=1, max_size=5),
    dtypes=st.lists(st.sampled_from(["u1", "i1", "i2", "u2", "i4", "f4", "f8"]), max_size=4),
    seed=st.integers(0, 2**16),
)
def test_property_ply_round_trip(tmp_path, n, ids, dtypes, seed):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-100, 100, (n, 3))
    robot = rng.integers(-1, len(ids), n)
    extra = {f"p{i}": (rng.uniform(-100, 100, n) if dt.startswith("f")
                       else rng.integers(0, 100, n)).astype(dt) for i, dt in enumerate(dtypes)}
    path = write_ply(tmp_path / "p.ply", pts, robot_index=robot, robot_ids=ids, extra=extra)
    back = read_ply(path)
    np.testing.assert_array_equal(back.points, pts.astype(np.float32))
    np.testing.assert_array_equal(back.robot_index, robot)
    assert back.robot_ids == ids
    for name, arr in extra.items():
        assert back.extras[name].dtype == arr.dtype
        np.testing.assert_array_equal(back.extras[name], arr)
    v = plyfile.PlyData.read(str(path))["vertex"].data
    assert len(v) == n


def test_read_ply_of_files_open3d_and_trimesh_wrote(tmp_path):
    rng = np.random.default_rng(14)
    pts = rng.uniform(-1, 1, (100, 3))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.colors = o3d.utility.Vector3dVector(rng.uniform(0, 1, (100, 3)))
    pcd.estimate_normals()
    o3d_path = tmp_path / "o3d.ply"
    assert o3d.io.write_point_cloud(str(o3d_path), pcd, write_ascii=False)
    back = read_ply(o3d_path)
    np.testing.assert_allclose(back.points, pts, rtol=1e-12)
    assert back.colors is not None and {"nx", "ny", "nz"} <= set(back.extras)
    tm_path = tmp_path / "trimesh.ply"
    trimesh.PointCloud(pts).export(tm_path)
    np.testing.assert_allclose(read_ply(tm_path).points, pts, rtol=1e-6)


def test_topview_labels_say_what_cannot_be_done() -> None:
    from triscan.fusion.export import _label

    base = {"id": 1, "height_mm": 80.0, "width_mm": 60.0, "robots_needed": None}
    assert _label({**base, "kind": "obstacle"}).endswith("cannot be climbed: go round")
    assert _label({**base, "kind": "gateway"}).endswith("impassable")
    assert _label({**base, "kind": "trench"}).splitlines()[1:] == ["depth 80 mm, w 60 mm", "too wide to cross"]
    assert _label({**base, "kind": "step", "robots_needed": 3}).endswith("robots 3")


def test_an_export_archive_cannot_write_outside_its_folder(tmp_path: pathlib.Path) -> None:
    import io
    import zipfile

    from triscan.fusion.bundle import BundleError, pack, unpack

    (tmp_path / "a.json").write_text("{}")
    (tmp_path / "b.png").write_bytes(b"\x89PNG")
    paths = unpack(pack({"obstacles": tmp_path / "a.json", "topview": tmp_path / "b.png"}), tmp_path / "out")
    assert paths == {"obstacles": tmp_path / "out" / "a.json", "topview": tmp_path / "out" / "b.png"}
    assert (tmp_path / "out" / "b.png").read_bytes() == b"\x89PNG"
    for evil in ("../escape.txt", "/etc/escape.txt", "sub/dir.txt"):
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as z:
            z.writestr(evil, "x")
            z.writestr("index.txt", f"ply\t{evil}\n")
        with pytest.raises(BundleError, match="plain file names"):
            unpack(buf.getvalue(), tmp_path / "out2")
    with pytest.raises(BundleError, match="not a zip"):
        unpack(b"PLY garbage", tmp_path / "out3")
    assert not (tmp_path / "escape.txt").exists() and not (tmp_path / "out2").exists()
