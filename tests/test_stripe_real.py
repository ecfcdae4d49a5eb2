"""The stripe extractor on the real Ciclop ON/OFF pairs (960x1280 BGR, vertical laser line)."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
from shared_data import CICLOP as CICLOP_DATA
from shared_data import needs_ciclop

from triscan.agent.stripe import StripeConfig, extract_stripe
from triscan.tools.paper_pipeline import PaperConfig, paper_stripe

pytestmark = needs_ciclop
DATA = CICLOP_DATA / "laser"
# the Ciclop line is ~10-13 px wide at this resolution, wider than the OV7670 default allows
CICLOP = StripeConfig(vertical=True, max_width_px=24.0)


def _load(name: str) -> tuple[np.ndarray, np.ndarray]:
    on = cv2.imread(str(DATA / f"{name}_on.png"))
    off = cv2.imread(str(DATA / f"{name}_off.png"))
    if on is None or off is None:
        pytest.fail(f"real pair {name} not found in {DATA}: shared/ must lie beside the repository")
    return on, off


def _assert_smooth_segments(s, max_jump_px: float) -> None:
    """Every found centre belongs to a segment of >= min_segment_px whose steps are small."""
    assert s.valid.sum() > 0
    for seg in s.segments():
        idx = np.flatnonzero(np.isfinite(s.centers[seg])) + seg.start
        assert idx.size >= CICLOP.min_segment_px  # no isolated points
        steps = np.abs(np.diff(s.centers[idx])) / np.diff(idx)
        assert steps.max() <= max_jump_px


def test_bust_line_found_along_the_object_without_outliers():
    on, off = _load("laser")
    s = extract_stripe(on, off, CICLOP)
    assert s.axis == "rows" and s.image_size == (960, 1280)
    c = s.centers
    # the line runs down the bust from row ~50 to ~1120 (the turntable base below)
    body = slice(60, 1100)
    assert np.isfinite(c[body]).mean() > 0.85
    # it stays on the object: columns 500..610 in these frames
    found = c[body][np.isfinite(c[body])]
    assert found.min() > 500 and found.max() < 610
    _assert_smooth_segments(s, CICLOP.max_jump_px)
    # no outliers: every centre within 3 px of the running median of its neighbours
    idx = np.flatnonzero(np.isfinite(c))
    med = np.array([np.median(c[idx[max(0, i - 4) : i + 5]]) for i in range(idx.size)])
    assert np.abs(c[idx] - med).max() < 3.0
    # nothing found in the empty top rows above the helmet
    assert not np.isfinite(c[:40]).any()


def test_bust_centres_lie_on_the_red_line():
    on, off = _load("laser")
    s = extract_stripe(on, off, CICLOP)
    diff = cv2.subtract(on, off)[..., 2].astype(np.float64)
    rows = np.flatnonzero(s.valid)
    cols = np.rint(s.centers[rows]).astype(int)
    # the difference at the centre is near its row maximum, far above the noise
    ratio = diff[rows, cols] / diff[rows].max(axis=1)
    assert np.median(ratio) > 0.9
    assert (diff[rows, cols] > 5 * s.noise_sigma).mean() > 0.98


def test_default_config_finds_most_of_the_line_too():
    on, off = _load("laser")
    s = extract_stripe(on, off, StripeConfig(vertical=True))
    assert np.isfinite(s.centers[60:1100]).mean() > 0.7
    _assert_smooth_segments(s, StripeConfig().max_jump_px)


def test_chessboard_pair_two_lines_compete_and_a_prior_decides():
    on, off = _load("pattern_laser")
    # two laser lines cross the board, near columns ~275 and ~590, in the same rows: without
    # anything to tell them apart, the rows where both are seen compete and give no point
    s = extract_stripe(on, off, CICLOP)
    assert s.n_competing > 100
    assert not np.isfinite(s.centers[s.competing]).any()
    _assert_smooth_segments(s, CICLOP.max_jump_px)
    for seg in s.segments():  # what is given lies on one of the two lines, never between
        c = s.centers[seg]
        mid = np.nanmedian(c)
        assert abs(mid - 275) < 15 or abs(mid - 590) < 30, mid
        assert np.nanmax(c) - np.nanmin(c) < 12  # a straight line over the flat board
    # the brightest peak per row (one candidate) jumps between the lines
    one = extract_stripe(on, off, replace(CICLOP, candidates=1))
    mids = {round(float(np.nanmedian(one.centers[g])), -2) for g in one.segments()}
    assert mids == {300.0, 600.0}
    # where the line at 275 was expected, the rows that competed give that line
    prior = np.full(on.shape[0], 275.0)
    p = extract_stripe(on, off, CICLOP, prior=prior, prior_tol_px=15.0)
    decided = p.centers[s.competing]
    decided = decided[np.isfinite(decided)]
    assert decided.size > 20
    assert np.all(np.abs(decided - 275) < 15)


def test_paper_pipeline_runs_on_the_real_pair():
    on, off = _load("laser")
    s = paper_stripe(on, off, PaperConfig(vertical=True))
    c = s.centers[60:1100]
    assert np.isfinite(c).mean() > 0.8
    ours = extract_stripe(on, off, CICLOP).centers[60:1100]
    both = np.isfinite(c) & np.isfinite(ours)
    # the two pipelines agree on where the line is, within its width
    assert np.median(np.abs(c[both] - ours[both])) < 3.0
