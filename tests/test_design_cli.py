"""triscan-design: the paper's figures through the command line."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import pytest

from triscan.tools.design import main


def run_json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict[str, object]:
    assert main([*argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_paper_values(capsys: pytest.CaptureFixture[str]) -> None:
    d = run_json(capsys, "--baseline-mm", "40", "--tilt-deg", "7", "--laser-height-mm", "10")
    assert d["d_min_mm"] == pytest.approx(85.4, abs=0.05)
    assert d["h_min_mm"] == pytest.approx(20.5, abs=0.05)
    res = d["resolution"]
    assert isinstance(res, list)
    assert res[0]["distance_mm"] == pytest.approx(85.4, abs=0.05)
    assert res[0]["mm_per_px"] == pytest.approx(0.26, abs=0.01)
    at600 = [r for r in res if r["distance_mm"] == pytest.approx(600.0)]
    assert at600 and at600[0]["mm_per_px"] == pytest.approx(13.0, abs=0.1)
    steps = [b["distance_mm"] - a["distance_mm"] for a, b in itertools.pairwise(res)]
    assert max(steps) <= 10.0 + 1e-9 and res[-1]["distance_mm"] >= 600.0
    assert d["floor_intercept_mm"] is None


def test_rear_mount_reports_floor_intercept(capsys: pytest.CaptureFixture[str]) -> None:
    d = run_json(capsys, "--mount", "rear")
    assert d["tilt_deg"] == pytest.approx(-7.0)
    assert d["floor_intercept_mm"] == pytest.approx(70 / math.tan(math.radians(7)), abs=0.01)


def test_text_and_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "design.png"
    assert main(["--plot", str(out)]) == 0
    text = capsys.readouterr().out
    assert "D_min" in text and "85.38" in text and "H_min" in text
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--tilt-deg", "-30"], "never does"),
        (["--baseline-mm", "nan"], "finite"),
        (["--step-mm", "0"], "step"),
        (["--pixel-um", "-1"], "pixel_pitch_m"),
    ],
)
def test_impossible_geometry_is_an_error_not_a_traceback(
    argv: list[str], match: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    assert match in capsys.readouterr().err
