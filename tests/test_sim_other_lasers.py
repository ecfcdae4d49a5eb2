"""Other robots' lasers in a camera's frame (issue 14): where geometry puts them, occlusion, timing."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from triscan.agent.kinematics import base2map, cam2base, invert_transform
from triscan.agent.stripe import StripeConfig, extract_stripe
from triscan.sim_scenes.camera import SimCamera
from triscan.sim_scenes.facing import facing_pairs, facing_scene
from triscan.sim_scenes.other_lasers import Blink, RobotLaser, scene_lasers
from triscan.sim_scenes.render import LaserSource, Renderer
from triscan.sim_scenes.scene import ObjectSpec, Scene, load_scene
from triscan.sim_scenes.world import World

QA = math.radians(-10.0)  # A's joint: its camera looks down at the floor between the robots
QB = math.radians(-10.0)  # B's joint: its line on the floor ~220 mm in front of B


def _scene(*objects: ObjectSpec, distance_m: float = 0.45) -> Scene:
    return replace(facing_scene(0, distance_m=distance_m, objects=0), objects=objects)


def _renderers(scene: Scene, seed: int = 3) -> tuple[Renderer, Renderer]:
    world = World(scene)
    return Renderer(scene, "r1", seed=seed, world=world), Renderer(scene, "r2", seed=seed, world=world)


def _predicted_rows(scene: Scene, a: Renderer) -> np.ndarray:
    """(W,) row of B's laser plane ∩ floor in A's image from the kinematics alone, NaN outside the fan."""
    spec = scene.robot("r2")
    geom = spec.geometry("rear")
    c2m = base2map(spec.x_m, spec.y_m, spec.yaw_rad) @ cam2base(geom, QB)
    R, t = c2m[:3, :3], c2m[:3, 3]
    o, d, n = R @ geom.laser_origin_cam + t, R @ geom.laser_direction_cam, R @ geom.laser_plane_cam().normal
    # the floor line of the plane: points p with p_z = 0 and n·(p − o) = 0, within the 58° fan
    along = np.cross(n, [0.0, 0.0, 1.0])
    along /= np.linalg.norm(along)
    # a point of it: the central ray meets the floor
    p0 = o + d * (-o[2] / d[2])
    s = np.linspace(-0.5, 0.5, 20001)
    pts = p0 + s[:, None] * along
    ray = pts - o
    cos_fan = (ray @ d) / np.linalg.norm(ray, axis=1)
    pts = pts[cos_fan >= math.cos(math.radians(29.0))]
    m2c = invert_transform(a.cam2map(QA))
    P_cam = pts @ m2c[:3, :3].T + m2c[:3, 3]
    uv = a.geometry.camera.project(P_cam[P_cam[:, 2] > 0])
    uv = uv[np.argsort(uv[:, 0])]
    cols = np.arange(a.width_px)
    inside = (cols >= uv[0, 0]) & (cols <= uv[-1, 0])
    return np.where(inside, np.interp(cols, uv[:, 0], uv[:, 1]), np.nan)


def _b_light(scene: Scene, seed: int = 3) -> tuple[np.ndarray, Renderer, LaserSource]:
    """A's frame (own laser off) with B's laser minus the same frame without it (same noise draws), DN."""
    a, b = _renderers(scene, seed)
    a0, _ = _renderers(scene, seed)
    src = b.laser_source(QB)
    lit, _ = a.render_frame(QA, laser_on=False, others=[src])
    dark, _ = a0.render_frame(QA, laser_on=False)
    return lit.astype(np.float64) - dark.astype(np.float64), a, src


def test_other_line_appears_where_the_laser_plane_meets_the_floor() -> None:
    scene = _scene()
    diff, a, src = _b_light(scene)
    want = _predicted_rows(scene, a)
    cols = np.flatnonzero(np.isfinite(want) & (want > 5) & (want < a.height_px - 5))
    assert len(cols) > 400, "the geometry puts B's line across most of A's image"
    peak_row = diff[:, cols].argmax(axis=0)
    err = np.abs(peak_row - want[cols])
    assert np.median(err) < 0.8 and np.percentile(err, 99) < 2.0, (np.median(err), err.max())
    assert np.median(diff[peak_row, cols]) > 10.0, "a line a detector can see"
    # bright pixels nowhere else: 10 px off the predicted row the frames agree
    rows = np.arange(a.height_px)[:, None]
    far = np.abs(rows - want[None, cols]) > 10
    assert np.abs(diff[:, cols][far]).max() <= 2.0
    # the truth of B's line agrees with the geometry
    _amb, _las, truth = a.expected_dn(QA, laser_on=False, others=[src])
    (other,) = truth.others
    assert other.laser == "r2/rear" and not truth.valid.any()
    both = cols[np.isfinite(other.rows_px[cols])]
    assert len(both) > 0.95 * len(cols)
    np.testing.assert_allclose(other.rows_px[both], want[both], atol=0.05)


def test_other_line_hidden_where_the_camera_view_is_blocked() -> None:
    # a low box 50 mm in front of A hides the floor where B's line lies (~230 mm out), yet lies
    # beyond where B's falling laser meets the floor: B lights that floor, A cannot see it
    box = ObjectSpec("box", -0.11, 0.0, 0.0, (0.02, 0.02, 0.03), 0.5, "blind")
    open_diff, a, src = _b_light(_scene())
    diff, a_box, _ = _b_light(_scene(box))
    want = _predicted_rows(_scene(), a)
    # which columns' floor points the box hides, by a slab test of A's sight ray against the box
    c2m = a.cam2map(QA)
    cam_o = c2m[:3, 3]
    ok = np.flatnonzero(np.isfinite(want) & (want > 5) & (want < a.height_px - 5))
    rays = a.geometry.camera.pixels_to_rays(np.column_stack([ok, want[ok]]).astype(float)) @ c2m[:3, :3].T
    t_floor = -cam_o[2] / rays[:, 2]
    lo = np.array([box.x_m - 0.01, -0.01, 0.0]) - cam_o
    hi = np.array([box.x_m + 0.01, 0.01, 0.03]) - cam_o
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = lo / rays, hi / rays
    t_in = np.nanmax(np.minimum(t1, t2), axis=1)
    t_out = np.nanmin(np.maximum(t1, t2), axis=1)
    hidden = (t_in <= t_out) & (t_in > 0) & (t_in < t_floor)
    assert 30 < hidden.sum() < len(ok) - 100, "the box hides part of B's line, not all"
    hid, vis = ok[hidden], ok[~hidden]
    # B's laser does reach those floor points (no shadow): its ray meets them first
    floor_pts = cam_o + rays[hidden] * t_floor[hidden, None]
    v = floor_pts - src.origin_map
    dist = np.linalg.norm(v, axis=1)
    hits = World(_scene(box)).caster(exclude_robot="r2").cast(src.origin_map, v / dist[:, None])
    assert np.all(hits.t_m >= dist - 1e-3)
    band = np.abs(np.arange(a.height_px)[:, None] - want[None, :]) <= 4
    assert np.all((open_diff * band)[:, hid].max(axis=0) > 8.0), "the open scene shows it there"
    assert np.all((diff * band)[:, hid].max(axis=0) <= 2.0), "behind the box: no line"
    keep = vis[(vis < hid.min() - 3) | (vis > hid.max() + 3)]
    assert np.median((diff * band)[:, keep].max(axis=0)) > 10.0, "beside the box it is still there"
    _amb, _las, truth = a_box.expected_dn(QA, laser_on=False, others=[src])
    assert not np.isfinite(truth.others[0].rows_px[hid]).any()


class _OwnOff:
    """A's MCU: laser off, joint at QA."""

    def laser_on(self, scanner: str, t_ns: int) -> bool:
        return False

    def joint_rad(self, t_ns: int) -> float:
        return QA


def test_other_laser_follows_its_own_clock_in_sim_camera() -> None:
    scene = _scene()
    a, _ = _renderers(scene)
    a0, _ = _renderers(scene)
    blink = Blink.frames(2, 3)  # on 2 frames of 5
    b = RobotLaser(scene, "r2", laser_on=blink, joint_rad=QB)
    cam = SimCamera(a, _OwnOff(), other_lasers=[b])
    ref = SimCamera(a0, _OwnOff())
    seen = []
    for _ in range(10):
        t = cam.t_ns
        diff = cam.grab().image.astype(np.float64) - ref.grab().image.astype(np.float64)
        lit = np.isfinite(cam.last_others[0].rows_px).sum() if cam.last_others else 0
        seen.append((blink(t), float(diff.max()), lit))
    assert [s[0] for s in seen] == [True, True, False, False, False] * 2
    for on, peak, lit in seen:
        if on:
            assert peak > 15.0 and lit > 400
        else:
            assert peak == 0.0 and lit == 0, "B off: not a grey level of its light"


def test_other_laser_on_in_both_frames_cancels_in_on_minus_off() -> None:
    scene = _scene()
    a, b = _renderers(scene)
    src = b.laser_source(QB)
    cfg = StripeConfig()
    both = a.render_pair(QA, laser_on=False, others=[src])
    np.testing.assert_array_equal(both.truth.others[0].rows_px, both.others_off[0].rows_px)
    on_only = a.render_pair(QA, laser_on=False, others=[src], others_off=[])
    assert np.isfinite(both.others_off[0].rows_px).sum() > 400
    found_both = np.isfinite(extract_stripe(both.on, both.off, cfg).centers).sum()
    found_on = extract_stripe(on_only.on, on_only.off, cfg).centers
    assert found_both < 10, "on in ON and OFF: ON - OFF cancels it"
    b_rows = on_only.truth.others[0].rows_px
    close = np.abs(found_on - b_rows) < 1.5
    assert close.sum() > 400, "on in ON only: the extractor finds B's line where it is"
    assert on_only.others_off == ()


def test_own_truth_is_unchanged_by_the_other_laser() -> None:
    scene = _scene()
    a, b = _renderers(scene)
    a0, _ = _renderers(scene)
    p = a.render_pair(QA, others=[b.laser_source(math.radians(-14.0))], others_off=[])  # apart from A's
    p0 = a0.render_pair(QA)
    for name in ("rows_px", "points_cam", "points_map", "object_id", "triangle", "amplitude_dn"):
        np.testing.assert_array_equal(getattr(p.truth, name), getattr(p0.truth, name), err_msg=name)
    assert p.truth.laser == "r1/rear" and p.truth.others[0].laser == "r2/rear" and p0.truth.others == ()
    # both lines are in the ON frame, A's at its truth, B's at its own rows
    d = p.on.astype(np.float64) - p0.on.astype(np.float64)
    other = p.truth.others[0].rows_px
    cols = np.flatnonzero(np.isfinite(other) & (np.abs(other - p.truth.rows_px) > 8))
    assert len(cols) > 300
    assert np.median(d[np.rint(other[cols]).astype(int), cols]) > 10.0
    np.testing.assert_array_equal(p.off, p0.off)


def test_laser_off_and_power_scale() -> None:
    scene = _scene()
    a, b = _renderers(scene)
    c2m = a.cam2map(QA)
    full, _ = a.lasers_dn(c2m, [b.laser_source(QB)])
    half, _ = a.lasers_dn(c2m, [b.laser_source(QB, power_mw=0.5)])
    off, (t_off,) = a.lasers_dn(c2m, [b.laser_source(QB, power_mw=0.0)])
    assert full.max() > 10 and not off.any() and not t_off.valid.any()
    np.testing.assert_allclose(half, full / 2, atol=1e-4)
    # a laser fraction of the frame scales its power
    frac = RobotLaser(scene, "r2", laser_on=lambda t: 0.25, joint_rad=QB).source_at(0)
    assert frac is not None and frac.power_mw == pytest.approx(0.25)
    assert RobotLaser(scene, "r2", laser_on=False).source_at(0) is None
    with pytest.raises(ValueError, match="laser_on"):
        RobotLaser(scene, "r2", laser_on=lambda t: 2.0).source_at(0)
    with pytest.raises(ValueError, match="perpendicular"):
        LaserSource(np.zeros(3), np.array([1.0, 0, 0]), np.array([1.0, 0, 0]))
    assert [las.name for las in scene_lasers(scene, "r1")] == ["r2/rear"]


def test_facing_pairs_scenario() -> None:
    fp = facing_pairs(seed=2, distance_m=0.35, yaw_offset_deg=5.0)
    again = facing_pairs(seed=2, distance_m=0.35, yaw_offset_deg=5.0)
    assert len(fp) == 8 and np.array_equal(fp.pairs[3].on, again.pairs[3].on)
    on_codes = ["".join("T" if x else "F" for x in row) for row in fp.b_on]
    assert on_codes == ["TT", "FT", "FT", "FF", "TF", "TF", "TT", "FT"]
    b_spec, a_spec = fp.scene.robot("r2"), fp.scene.robot("r1")
    assert b_spec.x_m == pytest.approx(-(0.35 + 0.1)) and b_spec.yaw_deg == pytest.approx(185.0)
    assert a_spec.x_m == 0.0 and len(fp.scene.objects) == 3
    for i, p in enumerate(fp.pairs):
        b_rows = fp.b_rows_px(i)
        assert p.truth.laser == "r1/rear" and p.truth.valid.sum() > 300
        if not fp.b_on[i, 0]:
            assert not np.isfinite(b_rows).any()
        assert bool(p.others_off) == bool(fp.b_on[i, 1])
    lit = [i for i in range(len(fp)) if np.isfinite(fp.b_rows_px(i)).sum() > 300]
    assert lit, "B's line is in some of A's ON frames"
    i = lit[0]
    b_rows, a_rows = fp.b_rows_px(i), fp.pairs[i].truth.rows_px
    false = fp.false_line_points(i, b_rows)
    apart = np.isfinite(b_rows) & (np.abs(b_rows - a_rows) > 3)
    np.testing.assert_array_equal(false, apart | (np.isfinite(b_rows) & ~np.isfinite(a_rows)))
    assert not fp.false_line_points(i, a_rows).any()


def test_facing_scene_as_a_file_lights_its_robots(tmp_path: Path) -> None:
    from triscan.tools.arena_gen import scene_to_toml

    scene = facing_scene(3, distance_m=0.5, yaw_offset_deg=10.0, lateral_m=0.05)
    path = tmp_path / "facing.toml"
    path.write_text(scene_to_toml(scene), encoding="utf-8")
    back = load_scene(path)
    assert back.robots == scene.robots and back.objects == scene.objects
    (b,) = scene_lasers(back, "r1", joint_rad=QB)
    a = Renderer(back, "r1", seed=1)
    _amb, _las, truth = a.expected_dn(QA, laser_on=False, others=[s for s in [b.source_at(0)] if s])
    assert np.isfinite(truth.others[0].rows_px).sum() > 200
    with pytest.raises(ValueError, match="distance_m"):
        facing_scene(0, distance_m=2.0)


def test_sim_robots_in_one_process_see_each_others_lasers(tmp_path: Path) -> None:
    from triscan.sim_scenes.plugin import SimRobot
    from triscan.tools.arena_gen import scene_to_toml

    path = tmp_path / "facing.toml"
    path.write_text(scene_to_toml(facing_scene(0, distance_m=0.3, objects=0)), encoding="utf-8")
    a = SimRobot(str(path), "r1", realtime=False, odometry_error=(0.0, 0.0, 0.0))
    b = SimRobot(str(path), "r2", realtime=False, odometry_error=(0.0, 0.0, 0.0))
    try:
        # B's MCU as a stub of its views: laser on in every other frame, joint down 15°
        period = b.firmware.frame_period_ns
        b.firmware.laser_on = lambda scanner, t: (t // period) % 2 == 0
        b.firmware.joint_rad = lambda t: math.radians(-15.0)
        b.firmware.laser_power_mw = lambda scanner, t: 1.0
        cam = a.camera("rear")
        a.see_lasers_of(a, b)
        lit = []
        for _ in range(4):
            cam.grab()
            t = cam.camera.t_ns - cam.camera.period_ns
            seen = cam.camera.last_others
            lit.append((b.firmware.laser_on("rear", t), bool(seen) and int(np.isfinite(seen[0].rows_px).sum())))
        assert any(on for on, _ in lit) and any(not on for on, _ in lit)
        for on, n in lit:
            assert (n > 300) if on else not n, lit
    finally:
        a.close()
        b.close()
