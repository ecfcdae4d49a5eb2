"""The calibration file: TOML round trip, content id, atomic write, and bad files named by key."""

from __future__ import annotations

import logging
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from triscan.agent.calibration import (
    Calibration,
    CalibrationFileError,
    Uncertainty,
    calibration_text,
    load_calibration,
    save_calibration,
)
from triscan.agent.kinematics import RobotBody, cam2base
from triscan.agent.optics import CameraModel, LaserPlane, ScannerGeometry


def sample_calibration() -> Calibration:
    nom = ScannerGeometry.default("rear")
    K = np.array([[700.1234, 0.0, 321.5], [0.0, 699.87, 238.25], [0.0, 0.0, 1.0]])
    cam = CameraModel(K, np.array([-0.21, 0.05, 1e-4, -2e-4, 0.01]), 640, 480)
    n = np.array([0.001, math.cos(math.radians(-7.4)), math.sin(math.radians(-7.4))])
    plane = LaserPlane(n, -0.0412 * n[1])
    unc = Uncertainty(0.6, 0.61, 0.64, 0.78, 7e-6, math.radians(0.002), 6e-6, math.radians(0.004), (1e-4, 2e-4))
    return Calibration.from_geometry(
        nom, camera=cam, plane_cam=plane, joint_offset_rad=math.radians(0.7), hinge_offset_m=np.array([1e-3, -5e-4]),
        uncertainty=unc, intrinsics_rms_px=0.24, laser_rms_m=1.6e-4, joint_rms_m=5.6e-4,
        intrinsics_method="chessboard", laser_method="plane", joint_method="sweep", source='bench "A" ü',
    )


def test_round_trip_keeps_every_value_and_the_id(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    cal = sample_calibration()
    path = save_calibration(cal, tmp_path / "sub" / "cal.toml")
    with caplog.at_level(logging.WARNING):
        back = load_calibration(path)
    assert not caplog.records  # an unedited file matches its id
    assert back.id == cal.id and back.id.startswith("cal-") and len(back.id) == 20
    assert back.created == cal.created and back.source == cal.source and back.mount == "rear"
    np.testing.assert_allclose(back.camera.K, cal.camera.K, rtol=1e-11)
    np.testing.assert_allclose(back.camera.dist, cal.camera.dist, rtol=1e-11)
    np.testing.assert_allclose(back.plane_cam.normal, cal.plane_cam.normal, atol=1e-11)
    assert back.plane_cam.offset_m == pytest.approx(cal.plane_cam.offset_m, rel=1e-11)
    assert back.joint_offset_rad == pytest.approx(cal.joint_offset_rad, rel=1e-11)
    np.testing.assert_allclose(back.hinge_offset_m, cal.hinge_offset_m, rtol=1e-11)
    for f in ("fx_px", "fy_px", "cx_px", "cy_px", "baseline_m", "tilt_rad", "plane_offset_m", "joint_offset_rad"):
        assert getattr(back.uncertainty, f) == pytest.approx(getattr(cal.uncertainty, f), rel=1e-11)
    assert back.uncertainty.hinge_offset_m == pytest.approx(cal.uncertainty.hinge_offset_m, rel=1e-11)
    assert (back.intrinsics_method, back.laser_method, back.joint_method) == ("chessboard", "plane", "sweep")
    assert back.laser_rms_m == pytest.approx(1.6e-4)
    assert back.nominal is not None and back.nominal.baseline_m == pytest.approx(0.040)
    np.testing.assert_allclose(back.cam2base(0.2), cal.cam2base(0.2), atol=1e-12)
    # Saving what was loaded keeps the id and the values (to the 12th digit).
    again = load_calibration(save_calibration(back, tmp_path / "again.toml"))
    assert again.id == cal.id
    np.testing.assert_allclose(again.plane_cam.normal, cal.plane_cam.normal, atol=1e-11)
    assert sorted(p.name for p in path.parent.iterdir()) == ["cal.toml"]  # no temporary file left


def test_id_is_a_content_hash() -> None:
    cal = sample_calibration()
    same = replace(cal, id="")
    assert same.id == cal.id
    other = cal.updated(joint_offset_rad=0.0)
    assert other.id != cal.id


def test_hand_edit_is_logged(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = save_calibration(sample_calibration(), tmp_path / "cal.toml")
    path.write_text(path.read_text().replace('offset_deg = 0.7', 'offset_deg = 0.8'), encoding="utf-8")
    with caplog.at_level(logging.WARNING):
        cal = load_calibration(path)
    assert math.degrees(cal.joint_offset_rad) == pytest.approx(0.8)
    assert "does not match the content" in caplog.text


def test_nominal_calibration_reproduces_the_geometry() -> None:
    nom = ScannerGeometry.default("rear")
    cal = Calibration.from_geometry(nom)
    g = cal.to_geometry()
    assert g.baseline_m == pytest.approx(nom.baseline_m, abs=1e-12)
    assert g.tilt_rad == pytest.approx(nom.tilt_rad, abs=1e-12)
    assert g.camera_height_m == pytest.approx(nom.camera_height_m, abs=1e-12)
    np.testing.assert_allclose(cal.cam2base(0.3), cam2base(nom, 0.3), atol=1e-12)
    assert cal.joint_true_rad(0.1) == 0.1
    front = Calibration.from_geometry(ScannerGeometry.default("front"))
    with pytest.raises(ValueError, match="expected joint angle 0"):
        front.cam2base(0.1)


def test_calibrated_body_moves_the_hinge() -> None:
    cal = sample_calibration()
    body = cal.body(RobotBody())
    assert body.hinge_inset_m == pytest.approx(0.026)
    assert body.hinge_height_m == pytest.approx(0.0495)


def test_the_baseline_follows_the_plane() -> None:
    cal = sample_calibration()
    assert cal.baseline_m == pytest.approx(0.0412, abs=1e-9)
    assert math.degrees(cal.tilt_rad) == pytest.approx(-7.4, abs=1e-3)
    assert cal.laser_offset_m < 0  # rear: the laser above the camera
    g = cal.to_geometry()
    assert g.camera_height_m == pytest.approx(ScannerGeometry.default("rear").camera_height_m)
    assert g.laser_height_m == pytest.approx(0.030 + 0.0412, abs=1e-9)


def test_minimal_hand_written_file(tmp_path: Path) -> None:
    path = tmp_path / "min.toml"
    path.write_text(
        'format = 1\nid = "mine"\nmount = "front"\n'
        "[camera]\nwidth_px = 640\nheight_px = 480\nfx_px = 694.2\nfy_px = 694.2\ncx_px = 319.5\ncy_px = 239.5\n"
        "dist = []\n[laser]\nnormal = [0, 0.99, 0.12]\noffset_mm = 39.7\n",
        encoding="utf-8",
    )
    cal = load_calibration(path)
    assert cal.id == "mine" and cal.mount == "front" and cal.nominal is None
    assert cal.joint_offset_rad == 0.0 and cal.laser_method == "nominal"
    assert cal.baseline_m == pytest.approx(0.0397 / 0.99)  # y_L = offset / n_y


BAD = [
    ("missing", None, r"cannot read"),
    ("garbage", "this is = = not toml", r"expected a TOML file"),
    ("version", "format = 2", r"format: expected 1, got 2"),
    ("no_laser", "drop:[laser]", r"laser: missing"),
    ("normal_len", "normal = [0.0, 1.0]", r"laser\.normal: expected 3 numbers, got 2"),
    ("normal_type", 'normal = "up"', r"laser\.normal: expected an array of numbers"),
    ("fx_text", 'fx_px = "big"', r"camera\.fx_px: expected a number, got 'big'"),
    ("fx_negative", "fx_px = -5.0", r"camera: camera matrix: expected finite fx, fy > 0"),
    ("width", "width_px = 0", r"camera\.width_px: expected a positive integer"),
    ("mount", 'mount = "side"', r"mount: expected one of \['front', 'rear'\], got 'side'"),
    ("unknown", "offsett_mm = 3.0", r"laser\.offsett_mm: unknown key"),
    ("plane_y", "normal = [1.0, 0.0, 0.0]", r"laser\.normal: laser plane: expected a normal with a y component"),
    ("hinge", "hinge_offset_mm = [1.0]", r"joint\.hinge_offset_mm: expected 2 numbers, got 1"),
]


@pytest.mark.parametrize(("name", "edit", "message"), BAD, ids=[b[0] for b in BAD])
def test_bad_files_name_the_file_and_the_key(tmp_path: Path, name: str, edit: str | None, message: str) -> None:
    good = calibration_text(sample_calibration())
    path = tmp_path / f"{name}.toml"
    if edit is not None:
        if edit.startswith("drop:"):
            head, _, rest = good.partition(edit[5:] + "\n")
            text = head + rest[rest.index("\n[") + 1:]
        elif "=" in edit and not edit.startswith("this"):
            key = edit.split("=")[0].strip()
            lines = good.splitlines()
            idx = [i for i, line in enumerate(lines) if line.startswith(key + " =")]
            if idx:
                lines[idx[0]] = edit
            else:  # a new (unknown) key in [laser]
                lines.insert(lines.index("[laser]") + 1, edit)
            text = "\n".join(lines) + "\n"
        else:
            text = edit
        path.write_text(text, encoding="utf-8")
    with pytest.raises(CalibrationFileError, match=message) as info:
        load_calibration(path)
    assert str(path) in str(info.value)


def test_save_replaces_an_existing_file(tmp_path: Path) -> None:
    path = tmp_path / "cal.toml"
    path.write_text("old", encoding="utf-8")
    cal = sample_calibration()
    save_calibration(cal, path)
    assert load_calibration(path).id == cal.id


def test_calibration_validates_its_fields() -> None:
    nom = ScannerGeometry.default("rear")
    with pytest.raises(ValueError, match=r"hinge_offset_m: expected \(dx, dz\)"):
        Calibration.from_geometry(nom, hinge_offset_m=np.zeros(3))
    with pytest.raises(ValueError, match="mount: expected 'front' or 'rear'"):
        Calibration(nom.camera, nom.laser_plane_cam(), "side")


def test_joint_offset_is_the_encoder_zero_error() -> None:
    """The agent commands q + offset to reach q: the true angle is the reading minus the offset."""
    nom = ScannerGeometry.default("rear")
    cal = Calibration.from_geometry(nom, joint_offset_rad=math.radians(0.7))
    reading = math.radians(10.0)
    assert cal.joint_true_rad(reading) == pytest.approx(math.radians(9.3))
    np.testing.assert_allclose(cal.cam2base(reading), cam2base(nom, math.radians(9.3)), atol=1e-12)
