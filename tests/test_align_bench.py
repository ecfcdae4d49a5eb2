"""``triscan-bench align`` runs and its figures hold: the aligned map beats odometry alone."""

from __future__ import annotations

import json

import pytest

from triscan.tools.bench import main as bench_main


def test_align_benchmark_reports_json_and_beats_odometry(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench_main(["align", "--robots", "4", "--trials", "1", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    (row,) = doc["rows"]
    assert row["robots"] == 4 and row["robots_aligned"] == 4
    assert row["aligned_rms_mm"] < 0.5 * row["odometry_rms_mm"]
    assert row["ratio"] == pytest.approx(row["odometry_rms_mm"] / row["aligned_rms_mm"])
    assert {"solve_ms", "worse_trials", "aligned_rms_max_mm"} <= set(row)


def test_align_benchmark_rejects_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        bench_main(["align", "--robots", "two"])
    assert exc.value.code == 2 and "--robots" in capsys.readouterr().err
