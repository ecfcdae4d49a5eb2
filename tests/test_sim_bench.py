"""The simulator's benchmarks run end to end and print what they promise (tiny sizes)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from triscan.tools import bench_accuracy, bench_render


def test_bench_render_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench_render.main(["--json", "--pairs", "3", "--baseline-pairs", "1"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["width_px"] == 640 and res["height_px"] == 480
    assert res["pairs_per_s"] > 0 and res["baseline_pairs_per_s"] > 0
    assert res["ratio"] == pytest.approx(res["pairs_per_s"] / res["baseline_pairs_per_s"], rel=0.02)


def test_bench_accuracy_json_and_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plot = tmp_path / "fig7.png"
    assert bench_accuracy.main(["--json", "--repeats", "1", "--step-mm", "500", "--plot", str(plot)]) == 0
    res = json.loads(capsys.readouterr().out)
    names = [i["name"] for i in res["items"]]
    assert names == ["D_A", "D_B", "D_C", "D_D", "W_AB", "W_CD", "h2_A", "h2_B", "h2_C", "h2_D",
                     "theta_1", "theta_2"]
    for item in res["items"]:
        assert set(item) >= {"name", "unit", "true", "error", "baseline_error", "paper_error"}
    d = {i["name"]: i for i in res["items"]}
    assert d["D_A"]["error"] < 1.0 and d["theta_2"]["error"] < 1.5
    # 100 and 600 mm are within both pipelines' reach, 1100 mm within neither
    assert res["range_mm"] == 600.0 and res["baseline_range_mm"] == 600.0
    assert plot.stat().st_size > 10_000


def test_reach_needs_no_gap() -> None:
    rows = [{"distance_mm": d, "k": k} for d, k in ((100, 20), (200, 19), (300, 5), (400, 20))]
    assert bench_accuracy.reach_mm(rows, "k", 19) == 200
    assert bench_accuracy.reach_mm([{"distance_mm": 100, "k": 0}], "k", 19) is None
