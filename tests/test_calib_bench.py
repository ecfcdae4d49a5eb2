"""triscan-bench calibration: after calibration the errors are those of the true parameters."""

from __future__ import annotations

import json

import pytest

from triscan.tools.bench_calibration import main


def test_bench_calibration_meets_its_goal(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["--json", "--step-deg", "4"])
    r = json.loads(capsys.readouterr().out)
    assert code == 0 and r["goal_met"]
    o = r["fixture"]["overall_rms_mm"]
    assert o["calibrated"] <= 1.10 * o["true"]
    assert o["nominal"] > 5 * o["calibrated"]  # the perturbation matters, and calibration removes it
    s = r["sweep"]["rms_mm"]
    assert s["calibrated"] <= 1.10 * s["true"] and s["nominal"] > 5 * s["calibrated"]
    rec = r["recovered"]
    assert abs(rec["baseline_mm"]["fit"] - rec["baseline_mm"]["truth"]) < 0.5
    assert abs(rec["tilt_deg"]["fit"] - rec["tilt_deg"]["truth"]) < 0.1
    assert abs(rec["joint_offset_deg"]["fit_deg"] - rec["joint_offset_deg"]["truth_deg"]) < 0.2
    assert len(r["fixture"]["rms_mm"]["nominal"]) == len(r["fixture"]["distances_mm"]) == 9
