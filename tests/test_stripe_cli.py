"""``triscan-stripe`` and ``triscan-bench stripe`` through their ``main(argv)``, on real files."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
from shared_data import CICLOP, needs_ciclop

from triscan.agent.stripe import extract_stripe
from triscan.tools import bench_stripe, stripe_cli
from triscan.tools.bench_stripe import SyntheticStripe, render_pair

DATA = CICLOP / "laser"


@pytest.fixture()
def synthetic_pngs(tmp_path):
    on, off, truth = render_pair(SyntheticStripe(), np.random.default_rng(0))
    on_p, off_p = tmp_path / "on.png", tmp_path / "off.png"
    assert cv2.imwrite(str(on_p), on) and cv2.imwrite(str(off_p), off)
    return on_p, off_p, truth


def test_json_gives_one_centre_per_column(synthetic_pngs, capsys):
    on_p, off_p, truth = synthetic_pngs
    assert stripe_cli.main([str(on_p), str(off_p), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["width"] == 640 and out["height"] == 480 and out["axis"] == "columns"
    c = np.array([np.nan if v is None else v for v in out["centers"]])
    assert c.shape == (640,)
    assert np.sqrt(np.nanmean((c - truth) ** 2)) < 0.06


@needs_ciclop
def test_json_on_the_real_vertical_pair_has_nulls_and_rows(capsys):
    on, off = DATA / "laser_on.png", DATA / "laser_off.png"
    assert stripe_cli.main([str(on), str(off), "--vertical", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["axis"] == "rows" and out["width"] == 960 and out["height"] == 1280
    centers = out["centers"]
    assert len(centers) == 1280
    assert centers[0] is None  # nothing above the object
    found = [v for v in centers if v is not None]
    assert len(found) > 700 and all(0 <= v <= 959 for v in found)
    # the same numbers as the library
    lib = extract_stripe(cv2.imread(str(on)), cv2.imread(str(off)),
                         stripe_cli.StripeConfig(vertical=True)).centers
    for a, b in zip(centers, lib, strict=True):
        assert (a is None) == math.isnan(b)
        if a is not None:
            assert a == pytest.approx(b, abs=1e-4)


def test_overlay_is_written_and_marks_the_line(synthetic_pngs, tmp_path, capsys):
    on_p, off_p, truth = synthetic_pngs
    out_p = tmp_path / "overlay.png"
    assert stripe_cli.main([str(on_p), str(off_p), "--overlay", str(out_p)]) == 0
    text = capsys.readouterr().out
    assert "line found in 640/640 columns" in text and str(out_p) in text
    img = cv2.imread(str(out_p))
    assert img is not None and img.shape == (480, 640, 3)
    x = 100
    y = round(truth[x])
    assert tuple(img[y, x]) == (0, 255, 0)  # first segment drawn in green
    assert img[y, x, 0] != img[y, x, 1]  # a colour mark on a grey image


def test_channel_option(tmp_path, capsys):
    on, off, _ = render_pair(SyntheticStripe(), np.random.default_rng(1))
    z = np.zeros_like(on)
    # the line is in the green channel only
    on3, off3 = np.dstack([z, on, z]), np.dstack([z, off, z])
    cv2.imwrite(str(tmp_path / "on.png"), on3)
    cv2.imwrite(str(tmp_path / "off.png"), off3)
    args = [str(tmp_path / "on.png"), str(tmp_path / "off.png"), "--json"]
    assert stripe_cli.main([*args, "--channel", "green"]) == 0
    green = json.loads(capsys.readouterr().out)["centers"]
    assert sum(v is not None for v in green) == 640
    assert stripe_cli.main(args) == 0  # red: no line there
    red = json.loads(capsys.readouterr().out)["centers"]
    assert all(v is None for v in red)


def test_missing_file_exits_2_with_a_message(synthetic_pngs, tmp_path, capsys):
    on_p, _, _ = synthetic_pngs
    assert stripe_cli.main([str(on_p), str(tmp_path / "nope.png")]) == 2
    err = capsys.readouterr().err
    assert "no such file" in err and "nope.png" in err


def test_unreadable_image_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"this is not a png")
    assert stripe_cli.main([str(bad), str(bad)]) == 2
    assert "cannot read an image" in capsys.readouterr().err


def test_size_mismatch_exits_2(synthetic_pngs, tmp_path, capsys):
    on_p, _, _ = synthetic_pngs
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((10, 10), np.uint8))
    assert stripe_cli.main([str(on_p), str(small)]) == 2
    assert "expected off of the same shape" in capsys.readouterr().err


def test_unwritable_overlay_exits_2(synthetic_pngs, tmp_path, capsys):
    on_p, off_p, _ = synthetic_pngs
    target = tmp_path / "no" / "such" / "dir" / "o.png"
    assert stripe_cli.main([str(on_p), str(off_p), "--overlay", str(target)]) == 2
    assert "cannot write the overlay" in capsys.readouterr().err


def test_bench_json_has_the_agreed_keys(capsys):
    # a short run: the figures are not checked against wall time, only their consistency
    assert bench_stripe.main(["--json", "--pairs", "1", "--time-s", "0.02"]) == 0
    r = json.loads(capsys.readouterr().out)
    for key in ("profiles_per_s", "baseline_profiles_per_s", "rms_px", "baseline_rms_px"):
        assert isinstance(r[key], float) and r[key] > 0
    assert r["rms_px"] < 0.1 and r["rms_px"] < r["baseline_rms_px"]
    assert r["profiles_per_s"] == pytest.approx(1e6 / r["pair_us"])
    for name in ("robust", "robust_wide"):  # the hard cases: the headline's pairs, and ten other seeds'
        assert set(r[name]) == {"none", "crossing", "parallel"}
        for row in r[name].values():
            assert row["after"]["false_points"] < row["before"]["false_points"] or row["before"]["false_points"] == 0
    # the tracker also timed on a sweep of the agent's default length, against the baseline in turns
    tr = r["tracking"]
    assert tr["default_sweep_pairs"] == 61
    assert r["tracked_speedup_default_sweep"] == pytest.approx(
        tr["default_sweep_tracked_profiles_per_s"] / tr["default_sweep_baseline_profiles_per_s"])
    # and on the sweeps of other drawn lines, each against the baseline on the same sweep
    assert len(tr["other_case_speedups"]) == len(tr["other_case_seeds"]) == 5
    assert r["tracked_speedup_other_cases_min"] == min(tr["other_case_speedups"]) > 0
    # and on the simulator's own sweeps (rendered frames, the agent's 61 pairs), every pair accounted for
    sims = r["sim_sweeps"]
    assert set(sims) == set(bench_stripe.SIM_SWEEP_SCENES)
    for row in sims.values():
        assert row["pairs"] == 61 and row["seeded"] >= 1  # at least each sweep's first pair, from the guess
        assert row["band"] + row["fallbacks"] + row["refreshes"] + row["no_prediction"] == row["pairs"]
        assert row["seeded"] + row["empty"] + row["seed_misses"] == row["no_prediction"] and row["band"] > 0
        assert row["speedup"] == pytest.approx(row["tracked_profiles_per_s"] / row["baseline_profiles_per_s"])
        assert 1.0 < row["line_fwhm_px_median"] < 48.0
    assert r["tracked_speedup_sim_sweeps_min"] == min(row["speedup"] for row in sims.values())
    if (DATA / "laser_on.png").exists():
        assert r["real_pair_ms"] > 0 and r["real_found_rows"] > 700
    else:
        assert r["real_pair_ms"] is None and "not measured" in r["real_pair_missing"]


def test_bench_without_the_real_data_says_it_was_not_measured(tmp_path):
    """A clone without shared/ beside it: the real-pair keys are there, null, and the text says why."""
    env = {**os.environ, "TRISCAN_SHARED": str(tmp_path / "no-shared")}
    args = [sys.executable, "-m", "triscan.tools.bench_stripe", "--pairs", "1", "--time-s", "0.02"]
    r = json.loads(subprocess.run([*args, "--json"], env=env, capture_output=True, text=True, check=True,
                                  cwd=tmp_path).stdout)
    for key in bench_stripe.REAL_PAIR_KEYS:
        assert key in r and r[key] is None
    assert str(tmp_path / "no-shared") in r["real_pair_missing"]
    assert r["realstripe"].startswith("not measured")
    text = subprocess.run(args, env=env, capture_output=True, text=True, check=True, cwd=tmp_path).stdout
    assert "real Ciclop pair: not measured" in text and "real frames of other scanners: not measured" in text
