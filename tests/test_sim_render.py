"""The renderer: determinism, ground truth, the view limit, occlusion, sensor effects, the pipeline."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from triscan.agent.camera import CameraSource
from triscan.agent.measure import measure_profile
from triscan.agent.optics import min_distance
from triscan.agent.stripe import StripeConfig, extract_stripe
from triscan.sim_scenes.camera import SimCamera
from triscan.sim_scenes.render import Renderer
from triscan.sim_scenes.scene import Scene, load_scene
from triscan.sim_scenes.world import World


def wall_scene(D_m: float, extra: str = "") -> Scene:
    """range_wall with the wall's face at ``D_m`` from the front camera (x = 50 mm)."""
    base = load_scene("range_wall")
    wall = base.objects[0]
    moved = dataclasses.replace(wall, x_m=0.05 + D_m + wall.size_m[0] / 2)
    return dataclasses.replace(base, objects=(moved, *base.objects[1:]))


def with_objects(scene: Scene, *objects: object) -> Scene:
    return dataclasses.replace(scene, objects=(*scene.objects, *objects))


def test_same_seed_same_frames_other_seed_other_noise() -> None:
    scene = load_scene("paper_table1")
    world = World(scene)
    a = Renderer(scene, "r1", seed=7, world=world).render_pair()
    b = Renderer(scene, "r1", seed=7, world=world).render_pair()
    c = Renderer(scene, "r1", seed=8, world=world).render_pair()
    assert a.on.dtype == np.uint8 and a.on.shape == (480, 640)
    assert np.array_equal(a.on, b.on) and np.array_equal(a.off, b.off)
    assert not np.array_equal(a.off, c.off)
    assert np.array_equal(a.truth.rows_px, c.truth.rows_px, equal_nan=True)


def test_truth_rows_agree_with_projection_and_geometry() -> None:
    D = 0.300
    r = Renderer(wall_scene(D), "r1", seed=1)
    pair = r.render_pair()
    t = pair.truth
    assert t.valid.sum() > 600  # the wall fills the view
    cam, g = r.geometry.camera, r.geometry
    uv = cam.project(t.points_cam[t.valid])
    cols = np.flatnonzero(t.valid)
    assert np.allclose(uv[:, 0], cols, atol=0.02)
    assert np.allclose(uv[:, 1], t.rows_px[t.valid], atol=1e-6)
    # analytic: the laser on a wall facing the camera at D: y = d - D tan(theta), row = cy + f y / D
    row = cam.cy + cam.fy * (g.baseline_m - D * math.tan(g.tilt_rad)) / D
    assert np.allclose(t.rows_px[t.valid], row, atol=0.01)
    assert np.allclose(t.points_cam[t.valid, 2], D, atol=1e-6)
    assert np.allclose(t.points_base[t.valid, 0], 0.05 + D, atol=1e-6)
    # the agent's extractor finds the line where the truth says
    stripe = extract_stripe(pair.on, pair.off)
    ok = stripe.valid & t.valid
    assert ok.sum() > 500
    assert np.median(np.abs(stripe.centers[ok] - t.rows_px[ok])) < 0.1


def test_line_leaves_the_view_below_d_min() -> None:
    d_min = min_distance(load_scene("range_wall").robot("r1").geometry())
    assert math.isclose(d_min, 0.0854, abs_tol=0.0005)
    near = Renderer(wall_scene(d_min - 0.0015), "r1", seed=2).render_pair()
    far = Renderer(wall_scene(d_min + 0.0015), "r1", seed=2).render_pair()
    assert not near.truth.valid.any()
    assert far.truth.valid.sum() > 600
    assert np.nanmax(far.truth.rows_px) > 465  # at the bottom edge of the view
    assert extract_stripe(near.on, near.off).valid.sum() == 0


def test_laser_shadow_of_an_object() -> None:
    scene = wall_scene(0.400)
    box = dataclasses.replace(scene.objects[0], kind="box", name="blocker", x_m=0.05 + 0.150 + 0.01,
                              y_m=0.0, size_m=(0.02, 0.04, 0.10))
    r = Renderer(with_objects(scene, box), "r1", seed=3)
    _amb, las, t = r.expected_dn()
    W = r.width_px
    labels = [t.labels[i] if i >= 0 else None for i in t.object_id]
    assert labels[W // 2] == "blocker" and labels[5] == "wall"
    # where the box shadows the wall, the wall's line row carries no laser light
    wall_row = round(float(np.nanmedian(t.rows_px[np.array([x == "wall" for x in labels])])))
    c = W // 2
    assert las[wall_row, c] < 0.01 * las[wall_row, 5]


def test_camera_occlusion_hides_a_lit_point() -> None:
    scene = wall_scene(0.300)
    # a lintel: spans 35..65 mm at D = 150 mm; the laser passes under it (28 mm) but the camera
    # (50 mm) looks through it at the lit wall
    lintel = dataclasses.replace(scene.objects[0], kind="box", name="lintel", x_m=0.05 + 0.150 + 0.005,
                                 y_m=0.0, size_m=(0.01, 0.06, 0.03), z_m=0.035)
    open_ = Renderer(scene, "r1", seed=4).expected_dn()
    hidden = Renderer(with_objects(scene, lintel), "r1", seed=4).expected_dn()
    c = 320
    assert np.isfinite(open_[2].rows_px[c]) and math.isnan(hidden[2].rows_px[c])
    assert hidden[1][:, c].max() < 0.01 * open_[1][:, c].max()
    assert np.isfinite(hidden[2].rows_px[5])  # beside the lintel the wall's line is seen


def test_saturation_and_noise() -> None:
    scene = load_scene("sunlight")
    r = Renderer(scene, "r1", seed=5)
    pair = r.render_pair()
    assert (pair.on == 255).any(), "the white box at 150 mm in sunlight saturates"
    r2 = Renderer(scene, "r1", seed=6, world=r.world)
    off2 = r2.render_pair(laser_on=False).off
    diff = pair.off.astype(np.float64) - off2.astype(np.float64)
    amb = r.ambient_dn(r.cam2map())
    flat = (amb > 20) & (amb < 200)
    sigma = np.std(diff[flat]) / math.sqrt(2.0)
    s = r.sensor
    e = float(np.median(amb[flat])) * s.full_well_e / 255.0
    expected = math.sqrt(e + s.read_noise_e**2) / s.e_per_dn
    assert sigma == pytest.approx(math.hypot(expected, 1 / math.sqrt(12)), rel=0.25)


def test_motion_between_on_and_off_leaves_edges() -> None:
    scene = load_scene("paper_table1")
    world = World(scene)
    still = Renderer(scene, "r1", seed=9, world=world).render_pair(laser_on=False)
    moving = Renderer(scene, "r1", seed=9, world=world).render_pair(laser_on=False, speed_m_s=0.2)

    def edges(p: object) -> int:
        d = np.abs(p.on.astype(int) - p.off.astype(int))  # type: ignore[attr-defined]
        return int((d > 8).sum())

    assert edges(moving) > 50 * max(edges(still), 1)


def test_bgr_frames_have_the_line_in_red_only() -> None:
    r = Renderer(wall_scene(0.2), "r1", seed=10)
    p = r.render_pair(color="bgr")
    assert p.on.shape == (480, 640, 3)
    d = p.on.astype(int) - p.off.astype(int)
    row = round(float(np.nanmedian(p.truth.rows_px)))
    assert d[row, :, 2].mean() > 30 and abs(d[row, :, 0].mean()) < 1.0


class _Blink:
    """A world state: the laser on every other frame, the joint fixed."""

    def __init__(self, period_ns: int) -> None:
        self.period_ns = period_ns

    def laser_on(self, scanner: str, t_ns: int) -> bool:
        return (t_ns // self.period_ns) % 2 == 0

    def laser_power_mw(self, scanner: str, t_ns: int) -> float:
        return 1.0

    def joint_rad(self, t_ns: int) -> float:
        return math.radians(-10.0)


def test_sim_camera_is_a_camera_source() -> None:
    scene = load_scene("floor_hole")
    cam = SimCamera(Renderer(scene, "r1", seed=11), _Blink(round(1e9 / 30)))
    assert isinstance(cam, CameraSource)
    assert (cam.width_px, cam.height_px) == (640, 480)
    f1, f2 = cam.grab(), cam.grab()
    assert f2.t_ns - f1.t_ns == round(1e9 / 30) and f2.index == f1.index + 1
    assert cam.last_truth is None  # f2 was laser OFF
    stripe = extract_stripe(f1.image, f2.image)
    assert stripe.valid.sum() > 300  # the floor line at joint -10 deg
    cam.flush(2)
    f3 = cam.grab()
    assert f3.t_ns == f1.t_ns + 4 * cam.period_ns
    cam.close()


def test_pipeline_finds_table1_objects_at_their_distances() -> None:
    scene = load_scene("paper_table1")
    r = Renderer(scene, "r1", seed=12)
    pair = r.render_pair()
    stripe = extract_stripe(pair.on, pair.off, StripeConfig(max_width_px=48.0))
    m = measure_profile(stripe, r.geometry, joint_rad=0.0)
    found = [f.distance_m * 1000 for f in m.faces if f.width_m > 0.01]
    for name, tol in (("A", 1.0), ("B", 1.0), ("C", 1.5), ("D", 3.0)):
        true = scene.truth[f"D_{name}_mm"]
        assert min(abs(d - true) for d in found) < tol, (name, found)


def test_cli_render_and_scan(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from triscan.tools import sim_render, sim_scan

    assert sim_render.main(["paper_table1", "--robot", "r1", "--out", str(tmp_path), "--mesh"]) == 0
    for name in ("on.png", "off.png", "truth.json", "scene.ply"):
        assert (tmp_path / name).is_file()
    truth = json.loads((tmp_path / "truth.json").read_text())
    assert len(truth["rows_px"]) == 640 and "D" in truth["object"]
    capsys.readouterr()
    assert sim_scan.main(["paper_table1", "--robot", "r1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"faces", "gateways", "holes"}
    assert {"distance_mm", "left_mm", "right_mm", "width_mm", "height_mm", "angle_deg"} <= set(out["faces"][0])
    bad = Path(__file__).parent / "data" / "scenes" / "unknown_key.toml"
    assert sim_scan.main([str(bad), "--robot", "r1"]) == 2
    err = capsys.readouterr().err
    assert "unknown_key.toml" in err and "yaw_degrees" in err and "Traceback" not in err
    assert sim_render.main(["paper_table1", "--robot", "r9"]) == 2
    assert "r9" in capsys.readouterr().err


def test_sim_camera_follows_pose_fn() -> None:
    scene = wall_scene(0.300)
    speed = 0.3  # m/s towards the wall

    def pose(t_ns: int) -> tuple[float, float, float]:
        return (speed * t_ns * 1e-9, 0.0, 0.0)

    cam = SimCamera(Renderer(scene, "r1", seed=13), _Blink(round(1e9 / 30)), pose_fn=pose)
    cam.grab()
    first = cam.last_truth
    cam.flush(1)
    cam.grab()
    second = cam.last_truth
    assert first is not None and second is not None
    moved = speed * 2 * cam.period_ns * 1e-9
    closer = np.nanmedian(first.points_cam[:, 2]) - np.nanmedian(second.points_cam[:, 2])
    assert closer == pytest.approx(moved, abs=1e-6)
    assert second.base2map[0, 3] == pytest.approx(moved)


def test_pipeline_finds_the_floor_hole_with_the_joint_down() -> None:
    scene = load_scene("floor_hole")
    r = Renderer(scene, "r1", seed=14)
    joint = math.radians(-10.0)
    pair = r.render_pair(joint)
    assert "pit" in {pair.truth.labels[i] for i in pair.truth.object_id[pair.truth.valid]}
    m = measure_profile(extract_stripe(pair.on, pair.off, StripeConfig(max_width_px=48.0)), r.geometry, joint)
    assert len(m.holes) == 1
    assert m.holes[0].width_m * 1000 == pytest.approx(scene.truth["hole_width_mm"], abs=1.5)


def test_distorted_camera_bends_the_line_and_truth_follows() -> None:
    from triscan.agent.optics import CameraModel

    base = CameraModel.from_sensor()
    cam = CameraModel.from_matrix(base.K, np.array([-0.25, 0.08, 0.0, 0.0, 0.0]), 640, 480)
    scene = wall_scene(0.150)
    straight = Renderer(scene, "r1", seed=15).render_pair().truth
    r = Renderer(scene, "r1", seed=15, camera=cam)
    pair = r.render_pair()
    t = pair.truth
    assert np.ptp(straight.rows_px[straight.valid]) < 0.01
    assert np.nanmax(t.rows_px) - np.nanmin(t.rows_px) > 3.0  # barrel distortion bends the line
    uv = cam.project(t.points_cam[t.valid])
    assert np.allclose(uv[:, 0], np.flatnonzero(t.valid), atol=0.02)
    stripe = extract_stripe(pair.on, pair.off)
    ok = stripe.valid & t.valid
    assert ok.sum() > 500 and np.median(np.abs(stripe.centers[ok] - t.rows_px[ok])) < 0.1
