"""The extractor against what fools a per-column argmax: specks, glints, another robot's line.

The cases are generated over the ranges of issue 14 (``triscan.tools.stripe_cases``), each
seed a different frame; the simulator's two facing robots add a second laser line rendered
from the other robot's pose, joint and on/off clock.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from triscan.agent.stripe import StripeConfig, StripeTracker, extract_stripe
from triscan.sim_scenes.facing import facing_pairs
from triscan.tools.stripe_cases import StripeCase, draw_case, line_image, render_case, score, sweep_sequence

ONE = StripeConfig(candidates=1)  # the brightest peak per column only: what the extractor was


def _totals(kind: str, config: StripeConfig, seed: int, n: int = 6, **fixed: float) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    tot: dict[str, float] = {}
    for _ in range(n):
        on, off, truth, other = render_case(draw_case(rng, second=kind, **fixed), rng)
        s = extract_stripe(on, off, config)
        for k, v in score(s.centers, truth, other, s.competing).items():
            tot[k] = tot.get(k, 0.0) + v
    return tot


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_specks_and_glints_cost_no_column(seed):
    tot = _totals("none", StripeConfig(), seed)
    before = _totals("none", ONE, seed)
    assert tot["false_points"] == 0
    assert tot["found"] / tot["columns"] >= 0.985
    rms = math.sqrt(tot["sq_err_px2"] / tot["true_points"])
    assert rms < 0.09  # noise 2-4 grey levels, sigma 1-2 px, amplitude 80-160
    # the brightest peak alone loses the columns a speck or a glint outshines
    assert before["found"] < tot["found"]


def test_a_speck_brighter_than_the_line_in_every_tenth_column():
    rng = np.random.default_rng(4)
    case = StripeCase(noise=3.0, specks_per_column=0.0, glints=0, amplitude=90.0)
    on, off, truth, _ = render_case(case, rng)
    cols = np.arange(5, 640, 10)
    rows = (truth[cols] + rng.choice([-1, 1], cols.size) * rng.uniform(30, 150, cols.size)).astype(int)
    rows = np.clip(rows, 0, 479)
    on[rows, cols] = 255  # a hot pixel far brighter than the line's 90
    s = extract_stripe(on, off)
    assert np.isfinite(s.centers[cols]).all()
    assert np.abs(s.centers - truth)[np.isfinite(s.centers)].max() < 0.5
    assert s.reexamined >= cols.size
    one = extract_stripe(on, off, ONE)
    assert np.isnan(one.centers[cols]).sum() > 0.9 * cols.size


@pytest.mark.parametrize("kind", ["crossing", "parallel"])
def test_a_second_line_gives_almost_no_false_point(kind):
    for seed in (21, 22):
        tot = _totals(kind, StripeConfig(), seed, n=5)
        before = _totals(kind, ONE, seed, n=5)
        assert before["false_points"] > 50  # the brightest peak per column takes the other line
        assert tot["false_points"] == 0


def test_the_other_branch_past_a_crossing_is_not_taken_for_ours():
    """The bench's crossing pairs (seed 7): 12 false points before, 4-8 px off, where the two lines
    fork from a crossing and only one side's neighbours were there to choose by."""
    tot = _totals("crossing", StripeConfig(), 7, n=8, noise=3.0)
    assert tot["false_points"] == 0
    assert tot["found"] / tot["columns"] > 0.55  # the rest competes: unknown, not a guess


def _profile(rows: np.ndarray, centres: tuple[float, ...], sigma_px: float, amplitude: float) -> np.ndarray:
    return sum(amplitude * np.exp(-0.5 * ((rows - c) / sigma_px) ** 2) for c in centres)


def test_two_narrow_lines_in_one_window_are_crowded_a_wide_line_is_not():
    from triscan.agent.stripe import _two_peaked

    cfg = StripeConfig()
    rows = np.arange(-10, 11, dtype=np.float64)
    two = _profile(rows, (0.0, 5.0), 1.2, 150.0)  # a crossing's branches 5 px apart
    near = _profile(rows, (0.0, 4.0), 1.2, 150.0)  # 4 px: a shallow dip still
    wide = _profile(rows, (0.0,), 5.0, 150.0) * (1 + 0.15 * np.cos(rows * 1.9))  # lumpy, 12 px FWHM
    one = _profile(rows, (0.0,), 1.5, 150.0)
    raw = np.stack([two, near, wide, one], axis=1).astype(np.float32)
    assert _two_peaked(raw, 10, 20.0, cfg).tolist() == [True, True, False, False]
    # a lone bright pixel beside the line is a speck, not a line
    speck = one.copy()
    speck[16] += 120.0
    assert not _two_peaked(speck[:, None].astype(np.float32), 10, 20.0, cfg)[0]


def test_parallel_lines_without_a_prior_compete():
    rng = np.random.default_rng(8)
    case = draw_case(rng, second="parallel", second_offset_px=40.0, glints=0, specks_per_column=0.0)
    on, off, truth, other = render_case(case, rng)
    s = extract_stripe(on, off)
    both = np.isfinite(other)
    assert s.competing[both].mean() > 0.8  # nothing tells the two apart: unknown, not a guess
    assert not np.isfinite(s.centers[s.competing]).any()
    # a prior (where the line was in the previous frame) decides
    p = extract_stripe(on, off, prior=truth + 0.7, prior_tol_px=6.0)
    assert np.isfinite(p.centers[both]).mean() > 0.85
    assert np.abs(p.centers - truth)[np.isfinite(p.centers)].max() < 1.0


def test_a_speck_beside_a_line_running_apart_from_ours_costs_no_column():
    # a second line 40 px off, and in every tenth column a speck brighter than both: there the speck and
    # our line are the column's candidates, the other line none, so the column shows one line between
    # columns that show two. With a prior it is ours (before, every such column was flagged competing)
    rng = np.random.default_rng(12)
    case = StripeCase(noise=3.0, specks_per_column=0.0, glints=0, amplitude=110.0, second="parallel")
    on, off, truth, other = render_case(case, rng)
    cols = np.arange(5, 640, 10)
    cols = cols[np.isfinite(other[cols])]
    away = np.where(other[cols] > truth[cols], -1, 1) * rng.uniform(30, 120, cols.size)
    on[np.clip((truth[cols] + away).astype(int), 0, 479), cols] = 255
    p = extract_stripe(on, off, prior=truth + 0.5, prior_tol_px=6.0)
    assert np.isfinite(p.centers[cols]).mean() > 0.95
    assert np.abs(p.centers - truth)[np.isfinite(p.centers)].max() < 1.0
    # a prior on the OTHER line: where it runs, ours is never given for it (a speck column included)
    q = extract_stripe(on, off, prior=other + 0.5, prior_tol_px=6.0)
    both = np.isfinite(other)
    assert not (np.abs(q.centers - truth) < 3.0)[both].any()
    assert np.isfinite(q.centers[cols]).mean() > 0.95


def test_lines_within_three_pixels_are_flagged_not_measured():
    tot = _totals("crossing", StripeConfig(), 31, n=8)
    assert tot["close_columns"] > 20
    # a crossing seen on both sides: the stretch between is flagged however shallow (60 % before)
    assert tot["close_flagged"] == tot["close_columns"]


def test_bridged_stretches_end_at_a_break():
    from triscan.agent.stripe import _bridged

    ends = np.zeros(20, dtype=bool)
    ends[[2, 8, 15]] = True
    breaks = np.zeros(20, dtype=bool)
    breaks[11] = True  # the lines seen apart between 8 and 15: no bridge there
    assert np.flatnonzero(_bridged(ends, breaks)).tolist() == [3, 4, 5, 6, 7]


@pytest.mark.parametrize("kind", ["none", "crossing", "parallel"])
def test_the_tracker_follows_the_line_through_a_sweep(kind):
    rng = np.random.default_rng({"none": 41, "crossing": 42, "parallel": 43}[kind])
    tot: dict[str, float] = {}
    full: dict[str, float] = {}
    tracker = StripeTracker()
    for _ in range(2):
        tracker.reset()
        for on, off, truth, other in sweep_sequence(draw_case(rng, second=kind, noise=3.0), rng, 16):
            s = tracker.extract(on, off)
            f = extract_stripe(on, off)
            for k, v in score(s.centers, truth, other, s.competing).items():
                tot[k] = tot.get(k, 0.0) + v
            for k, v in score(f.centers, truth, other, f.competing).items():
                full[k] = full.get(k, 0.0) + v
    # another line outside the band sends the pair to the full search (with the prior)
    assert tracker.tracked > (0.5 if kind == "none" else 0.2) * tracker.pairs
    assert tracker.tracked + tracker.fallbacks + tracker.refreshes + 2 <= tracker.pairs
    assert tot["false_points"] <= 8
    cov = tot["found"] / tot["columns"]
    assert cov >= (0.99 if kind == "none" else 0.9)
    assert cov >= full["found"] / full["columns"] - 0.005  # the prior decides where one pair cannot
    rms = math.sqrt(tot["sq_err_px2"] / tot["true_points"])
    full_rms = math.sqrt(full["sq_err_px2"] / full["true_points"])
    assert rms < full_rms * 2.0 + 0.02  # it keeps more of the columns near a crossing


def test_the_tracker_falls_back_when_the_line_jumps():
    rng = np.random.default_rng(5)
    case = StripeCase(noise=3.0, specks_per_column=0.0, glints=0)
    seq = sweep_sequence(case, rng, n_pairs=6, step_px=1.0)
    tracker = StripeTracker(full_every=0)
    for on, off, _, _ in seq[:4]:
        tracker.extract(on, off)
    assert tracker.fallbacks == 0
    jump = 60.0 + seq[0][2]  # the line 60 px away: a new surface
    on, off, truth, _ = render_case(case, rng, np.clip(jump, 5, 470))
    s = tracker.extract(on, off)
    assert tracker.fallbacks == 1
    assert np.isfinite(s.centers).mean() > 0.95
    assert np.abs(s.centers - truth)[np.isfinite(s.centers)].max() < 0.5


def test_the_tracker_reads_vertical_lines():
    rng = np.random.default_rng(6)
    seq = sweep_sequence(StripeCase(noise=3.0, width=480, height=640), rng, n_pairs=8)
    tracker = StripeTracker(StripeConfig(vertical=True))
    for on, off, truth, _ in seq:
        s = tracker.extract(np.ascontiguousarray(on.T), np.ascontiguousarray(off.T))
        assert s.axis == "rows"
        ok = np.isfinite(s.centers)
        assert ok.mean() > 0.97
        assert np.abs(s.centers[ok] - truth[ok]).max() < 3.0
    assert tracker.tracked >= 4


def test_facing_robots_the_tracker_keeps_our_line_where_one_pair_cannot_tell():
    fp = facing_pairs(seed=0)
    tracker = StripeTracker()
    seen_other = 0
    for i, pair in enumerate(fp.pairs):
        single = extract_stripe(pair.on, pair.off)
        tracked = tracker.extract(pair.on, pair.off)
        assert fp.false_line_points(i, single.centers).sum() == 0
        assert fp.false_line_points(i, tracked.centers).sum() == 0
        on_in_on, on_in_off = fp.b_on[i]
        if on_in_on and not on_in_off and np.isfinite(fp.b_rows_px(i)).sum() > 100:
            seen_other += 1
            truth = pair.truth.rows_px
            ok = np.isfinite(truth)
            # one pair: the other robot's line competes with ours; the sweep's track decides
            assert single.competing[ok].mean() > 0.3
            assert np.isfinite(tracked.centers[ok]).mean() > 0.8
            assert np.abs(tracked.centers - truth)[np.isfinite(tracked.centers) & ok].max() < 1.0
    assert seen_other >= 2


def test_bad_prior_and_settings_are_refused():
    rng = np.random.default_rng(0)
    on, off, _, _ = render_case(StripeCase(), rng)
    with pytest.raises(ValueError, match="prior of shape"):
        extract_stripe(on, off, prior=np.zeros(10))
    with pytest.raises(ValueError, match="candidates"):
        StripeConfig(candidates=0)
    with pytest.raises(ValueError, match="competing_px"):
        StripeConfig(competing_px=-1.0)
    with pytest.raises(ValueError, match="band_px"):
        StripeTracker(band_px=0.0)
    assert replace(StripeConfig(), candidates=1).candidates == 1


@pytest.mark.parametrize("dist_px", [3, 4])
def test_a_speck_in_the_line_flank_does_not_pull_its_centre(dist_px):
    # one bright pixel 3-4 px from a narrow line's centre takes the column's raw maximum; the
    # speck is levelled and the centre measured again around the line (before: 2-3 px off,
    # the fit clipped towards the speck)
    rng = np.random.default_rng(9)
    case = StripeCase(noise=3.0, specks_per_column=0.0, glints=0, amplitude=100.0, sigma_px=1.3)
    on, off, truth, _ = render_case(case, rng)
    cols = np.arange(7, 640, 13)
    rows = np.rint(truth[cols]).astype(int) + dist_px * rng.choice([-1, 1], cols.size)
    on[rows, cols] = np.clip(on[rows, cols].astype(int) + 110, 0, 255).astype(np.uint8)
    for config in (StripeConfig(), ONE):
        s = extract_stripe(on, off, config)
        assert np.isfinite(s.centers[cols]).sum() >= 20
        assert np.nanmax(np.abs(s.centers - truth)[cols]) < 0.4


def test_the_hard_cases_meet_the_rms_goal_at_noise_3():
    # the benchmark's frames (triscan-bench stripe, robust): eight pairs, specks and glints
    tot = _totals("none", StripeConfig(), 7, n=8, noise=3.0)
    assert math.sqrt(tot["sq_err_px2"] / tot["true_points"]) <= 0.06  # issue 14's goal
    assert tot["found"] / tot["columns"] >= 0.998
    assert tot["false_points"] == 0


def test_a_narrow_line_with_another_10_px_away_is_measured_as_itself():
    """Two narrow lines 10 px apart share the first-pass window's edge: each was measured again in
    the wide window, whose area and centre of mass took both (two candidates at one place, between
    them: no column found); each falls to half within its core, so each is itself."""
    rng = np.random.default_rng(5)
    case = StripeCase(noise=3.0, specks_per_column=0.0, glints=0, amplitude=110.0, sigma_px=1.3, curve_px=20.0)
    on, off, truth, _ = render_case(case, rng)
    light = line_image(case.height, case.width, truth + 10.0, 110.0, 1.3)
    on = np.clip(on.astype(np.float64) + light, 0, 255).astype(np.uint8)
    p = extract_stripe(on, off, prior=truth + 0.3, prior_tol_px=4.0)
    ok = np.isfinite(p.centers)
    assert ok.mean() > 0.97
    assert np.abs(p.centers - truth)[ok].max() < 0.4
