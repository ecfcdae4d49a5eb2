"""triscan-calibrate end to end: the real Ciclop chessboard views, and a perturbed simulated robot."""

from __future__ import annotations

import glob
import json
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from shared_data import CICLOP as CICLOP_DATA
from shared_data import needs_ciclop

from triscan.agent.calibration import load_calibration
from triscan.tools.calibrate import Perturbation, SimRig, main

CICLOP = CICLOP_DATA / "chessboard"
VIEWS = sorted(glob.glob(str(CICLOP / "frame*.jpg")))


@needs_ciclop
def test_the_real_ciclop_views_are_there() -> None:
    assert len(VIEWS) == 16, f"expected 16 chessboard views in {CICLOP}: shared/ must lie beside the repository"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
LASER = CICLOP.parent / "laser"


@pytest.fixture(scope="module")
def ciclop_camera(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The Ciclop camera calibrated from its 16 real chessboard views (a calibration file)."""
    out = tmp_path_factory.mktemp("ciclop") / "cam.toml"
    assert main(["intrinsics", *VIEWS, "--board", "11x6", "--square-mm", "13", "-q", "--out", str(out)]) == 0
    return out


def run_json(capsys: pytest.CaptureFixture[str], argv: list[str]) -> dict[str, Any]:
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


@needs_ciclop
def test_intrinsics_on_the_real_ciclop_views(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, plot = tmp_path / "cam.toml", tmp_path / "res.png"
    r = run_json(capsys, ["intrinsics", *VIEWS, "--board", "11x6", "--square-mm", "13", "--json", "--quiet",
                          "--out", str(out), "--plot", str(plot)])
    # Measured: fx 1429.7, fy 1430.4, cx 478.0, cy 642.6 px, RMS 0.24 px, 16 of 16 views.
    assert 1400 < r["fx"] < 1500 and 1400 < r["fy"] < 1500
    assert abs(r["fx"] / r["fy"] - 1.0) < 0.01  # square pixels
    assert 430 < r["cx"] < 530 and 590 < r["cy"] < 690  # near the centre of 960 x 1280
    assert r["rms_px"] < 0.5
    assert r["views_used"] >= 10
    assert len(r["dist"]) == 5
    assert (r["width_px"], r["height_px"]) == (960, 1280)
    cal = load_calibration(out)
    assert cal.id == r["id"] and cal.intrinsics_method == "chessboard"
    assert cal.camera.fx == pytest.approx(r["fx"], rel=1e-9)
    assert cal.uncertainty.fx_px == pytest.approx(r["std_px"]["fx"], rel=1e-9) and cal.uncertainty.fx_px < 5
    assert plot.read_bytes()[:8] == PNG_MAGIC


@needs_ciclop
def test_intrinsics_rejects_a_view_without_the_board(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((1280, 960), 90, np.uint8))
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.full((480, 640), 90, np.uint8))
    r = run_json(capsys, ["intrinsics", *VIEWS[:6], str(blank), str(small), "--board", "11x6",
                          "--square-mm", "13", "--json", "-q"])
    reasons = {x["view"]: x["reason"] for x in r["rejected"]}
    assert "no 11x6 chessboard found" in reasons["blank.png"]
    assert "differs from the first view's 960x1280" in reasons["small.png"]
    assert r["views_used"] == 6


@needs_ciclop
def test_intrinsics_with_the_wrong_board_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["intrinsics", VIEWS[0], "--board", "12x6", "--square-mm", "13", "-q"]) == 3
    err = capsys.readouterr().err
    assert "board found in 0 of 1 views" in err and "INNER corners" in err


def test_laser_plane_in_the_simulator(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "laser.toml"
    r = run_json(capsys, ["laser", "--sim", "paper_table1", "--robot", "r1", "--json", "-q", "--out", str(out)])
    # Truth: nominal 40 mm, -7 deg perturbed by +1.2 mm, -0.4 deg.
    assert r["baseline_mm"]["truth"] == pytest.approx(41.2) and r["tilt_deg"]["truth"] == pytest.approx(-7.4)
    assert abs(r["baseline_mm"]["error"]) < 0.5
    assert abs(r["tilt_deg"]["error"]) < 0.1
    assert abs(r["baseline_mm"]["nominal"] - r["baseline_mm"]["truth"]) > 1.0  # the calibration had work to do
    cal = load_calibration(out)
    assert cal.laser_method == "plane" and cal.id == r["id"]
    assert abs(cal.baseline_m - 0.0412) < 0.5e-3
    assert (tmp_path / "laser_laser.png").read_bytes()[:8] == PNG_MAGIC  # plot next to --out


def test_two_distance_in_the_simulator(capsys: pytest.CaptureFixture[str]) -> None:
    r = run_json(capsys, ["laser", "--method", "two-distance", "--sim", "paper_table1", "--robot", "r1",
                          "--json", "-q", "--seed", "3"])
    assert r["method"] == "two-distance"
    assert abs(r["baseline_mm"]["error"]) < 0.5
    assert abs(r["tilt_deg"]["error"]) < 0.1


def test_laser_refuses_targets_too_close_together(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["laser", "--sim", "paper_table1", "--robot", "r1", "--distances-mm", "150", "170", "190", "-q"])
    assert code == 3
    assert "move the far target farther" in capsys.readouterr().err


def test_joint_in_the_simulator(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    laser = tmp_path / "laser.toml"
    assert main(["laser", "--sim", "paper_table1", "--robot", "r1", "-q", "--out", str(laser)]) == 0
    capsys.readouterr()
    out = tmp_path / "cal.toml"
    r = run_json(capsys, ["joint", "--sim", "paper_table1", "--robot", "r1", "--calibration", str(laser),
                          "--step-deg", "4", "--json", "-q", "--out", str(out)])
    assert r["joint_offset_deg"]["truth"] == pytest.approx(0.7)
    assert abs(r["joint_offset_deg"]["error"]) < 0.2
    assert r["rms_mm"] < r["rms_before_mm"]
    cal = load_calibration(out)
    assert cal.joint_method == "sweep" and cal.laser_method == "plane"  # the laser step is kept
    assert math.degrees(cal.joint_offset_rad) == pytest.approx(r["joint_offset_deg"]["fit"])
    assert abs(cal.baseline_m - 0.0412) < 0.5e-3


def test_laser_from_image_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The IMAGES path: rendered pairs written as PNG files, read back like a camera's."""
    from triscan.sim_scenes.scene import load_scene

    rig = SimRig(load_scene("paper_table1"), "r1", Perturbation(-0.8e-3, math.radians(0.3)), seed=5)
    files, dists = [], ["120", "200", "300", "400"]
    for d in dists:
        fp = rig.target_pair(float(d) * 1e-3)
        for tag, img in (("on", fp.on), ("off", fp.off)):
            p = tmp_path / f"t{d}_{tag}.png"
            cv2.imwrite(str(p), img)
            files.append(str(p))
    r = run_json(capsys, ["laser", *files, "--distances-mm", *dists, "--mount", "rear", "--json", "-q"])
    assert abs(r["baseline_mm"]["fit"] - 39.2) < 0.5
    assert abs(r["tilt_deg"]["fit"] - (-6.7)) < 0.1
    assert r["baseline_mm"]["truth"] is None  # real images: no truth to compare with


def test_laser_images_need_one_distance_per_pair(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="expected one --distances-mm per image pair"):
        main(["laser", "a.png", "b.png", "--distances-mm", "100", "200", "-q"])


def test_random_perturbation_is_seeded() -> None:
    a, b = Perturbation.random(4), Perturbation.random(4)
    assert a == b and a != Perturbation.random(5)
    assert abs(a.baseline_m) <= 1.5e-3 and abs(math.degrees(a.joint_offset_rad)) <= 1.0


def test_joint_and_hinge_in_the_simulator(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Without --calibration the laser plane and the joint (with the hinge) are fitted in turn."""
    out = tmp_path / "cal.toml"
    r = run_json(capsys, ["joint", "--sim", "paper_table1", "--robot", "r1", "--out", str(out),
                          "--wall-mm", "150", "350", "--fit-hinge", "--perturb-hinge-mm", "2", "-1.5",
                          "--perturb-joint-deg", "-0.6", "--step-deg", "4", "--json", "-q"])
    assert abs(r["joint_offset_deg"]["error"]) < 0.2
    assert abs(r["baseline_mm"] - 41.2) < 0.5 and abs(r["tilt_deg"] - (-7.4)) < 0.1
    cal = load_calibration(out)
    assert cal.laser_method == "plane" and cal.joint_method == "sweep"
    np.testing.assert_allclose(cal.hinge_offset_m * 1e3, [2.0, -1.5], atol=0.5)
    h = r["hinge_offset_mm"]
    assert h["truth"] == [2.0, -1.5]
    np.testing.assert_allclose(h["fit"], h["truth"], atol=0.5)


def test_joint_refuses_the_hinge_with_one_wall(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["joint", "--sim", "paper_table1", "--robot", "r1", "--fit-hinge", "--step-deg", "6", "-q"])
    assert code == 3
    assert "wall at >= 2 distances" in capsys.readouterr().err


@needs_ciclop
def test_board_target_on_the_real_ciclop_pair(ciclop_camera: Path, capsys: pytest.CaptureFixture[str],
                                              caplog: pytest.LogCaptureFixture) -> None:
    """A real laser exposure of the board: the board's pose is found (in the dark frame's red channel),
    the stripe kept on it, and one pose is refused as too few target distances."""
    import logging

    with caplog.at_level(logging.INFO):
        code = main(["laser", str(LASER / "pattern_laser_on.png"), str(LASER / "pattern_laser_off.png"),
                     "--target-board", "11x6", "--square-mm", "13", "--vertical", "--calibration",
                     str(ciclop_camera)])
    assert code == 3
    assert "need >= 3 target distances" in capsys.readouterr().err
    note = next(r.getMessage() for r in caplog.records if "board (" in r.getMessage())
    distance_mm = float(note.split(" at ")[1].split(" mm")[0])
    assert 200 < distance_mm < 350  # the Ciclop board stands ~26 cm from the camera
    n_on_board = int(note.split(", ")[-1].split(" stripe")[0])
    # both Ciclop lasers lie on the board; the rows where both are seen compete and give no
    # point (a plane fit must not mix the two lasers): 64 rows remain
    assert n_on_board > 50


def test_laser_through_a_distorted_camera(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--calibration supplies the intrinsics; with --sim the robot is rendered through that camera,
    and the stripe is undistorted before either fit (ignoring distortion costs ~2 mm of baseline)."""
    from triscan.agent.calibration import Calibration, save_calibration
    from triscan.agent.optics import CameraModel, ScannerGeometry

    K = np.array([[680.0, 0.0, 316.0], [0.0, 682.0, 243.0], [0.0, 0.0, 1.0]])
    cam = CameraModel(K, np.array([-0.25, 0.08, 0.001, -0.0005, 0.0]), 640, 480)
    start = tmp_path / "cam.toml"
    save_calibration(Calibration.from_geometry(ScannerGeometry.default("rear"), camera=cam,
                                               intrinsics_method="chessboard"), start)
    for method in ("plane", "two-distance"):
        r = run_json(capsys, ["laser", "--sim", "paper_table1", "--robot", "r1", "--calibration", str(start),
                              "--method", method, "--json", "-q"])
        assert abs(r["baseline_mm"]["error"]) < 0.5, method
        assert abs(r["tilt_deg"]["error"]) < 0.1, method


def test_laser_refuses_the_wrong_mounting(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Images of the rear scanner calibrated as a front one: the laser is above the camera, refused."""
    from triscan.sim_scenes.scene import load_scene

    rig = SimRig(load_scene("paper_table1"), "r1", seed=2)
    files, dists = [], ["120", "200", "300"]
    for d in dists:
        fp = rig.target_pair(float(d) * 1e-3)
        for tag, img in (("on", fp.on), ("off", fp.off)):
            p = tmp_path / f"t{d}_{tag}.png"
            cv2.imwrite(str(p), img)
            files.append(str(p))
    assert main(["laser", *files, "--distances-mm", *dists, "--mount", "front", "-q"]) == 3
    assert "which is the rear mounting" in capsys.readouterr().err


def test_joint_from_image_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The IMAGES path of the joint step: a rendered sweep written as PNG pairs with its readings."""
    from triscan.sim_scenes.scene import load_scene

    rig = SimRig(load_scene("paper_table1"), "r1", Perturbation(joint_offset_rad=math.radians(-0.5)), seed=6)
    laser = tmp_path / "laser.toml"
    assert main(["laser", "--sim", "paper_table1", "--robot", "r1", "-q", "--out", str(laser),
                 "--perturb-joint-deg", "-0.5"]) == 0
    files: list[str] = []
    readings: list[str] = []
    for q in rig.sweep_readings_rad(6.0):
        fp = rig.sweep_pair(0.25, float(q))
        for tag, img in (("on", fp.on), ("off", fp.off)):
            p = tmp_path / f"q{len(readings)}_{tag}.png"
            cv2.imwrite(str(p), img)
            files.append(str(p))
        readings.append(f"{math.degrees(q):.4f}")
    capsys.readouterr()
    r = run_json(capsys, ["joint", *files, "--joint-deg", *readings, "--wall-mm", "250",
                          "--calibration", str(laser), "--json", "-q"])
    assert abs(r["joint_offset_deg"]["fit"] - (-0.5)) < 0.2
    assert r["joint_offset_deg"]["truth"] is None


def test_target_plane_follows_the_known_joint_offset() -> None:
    from triscan.agent.calibration import Calibration
    from triscan.agent.optics import ScannerGeometry
    from triscan.tools.calibrate import target_plane_cam

    nominal = Calibration.from_geometry(ScannerGeometry.default("rear"))
    facing = target_plane_cam(nominal, 0.3)
    np.testing.assert_allclose(facing.normal, [0.0, 0.0, 1.0], atol=1e-12)
    assert facing.offset_m == pytest.approx(0.3)
    tilted = target_plane_cam(nominal.updated(joint_offset_rad=math.radians(0.7)), 0.3)
    # At the encoder's zero the camera is pitched by -0.7 deg: the wall's normal tilts by 0.7 deg.
    assert math.degrees(math.acos(tilted.normal[2])) == pytest.approx(0.7, abs=1e-9)
    assert abs(tilted.offset_m - 0.3) < 2e-3
