"""The tracker's compiled band (``triscan.agent.stripe_band``) against plain numpy written here.

The references below follow the documented rules column by column in the plainest numpy
(``np.convolve`` on an edge-padded profile, ``np.interp`` across gaps), apart from the
compiled loops; the frames are drawn by ``triscan.tools.stripe_cases`` with specks, glints and
a second line, so every rule (bright, narrow, contained, on the edge, off the prediction,
saturated, crowded) is met and missed somewhere.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from triscan.agent.stripe import StripeConfig
from triscan.agent.stripe_band import band_fast, predict, seed_agree, seed_rows
from triscan.tools.stripe_cases import StripeCase, render_case

FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))


def _kernel(sigma: float) -> np.ndarray:
    r = math.ceil(3.0 * sigma)
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    return (k / k.sum()).astype(np.float32)


def _reference(on, off, pred, width_limit, exclude, cfg, threshold, half, lo, hi, reach, vertical):
    """Per column, the band's answer as the docstring of ``band_fast`` states it."""
    if vertical:
        on, off = on.T, off.T
    n_prof, n_lines = on.shape
    kernel = _kernel(cfg.smooth_sigma_px)
    kr = (kernel.size - 1) // 2
    n = 2 * half + 1
    out = {k: [] for k in ("c", "peak", "w", "sat", "good", "bright", "crowded")}
    for col in range(n_lines):
        p = pred[col]
        centre = half if np.isnan(p) else min(max(p, half), n_prof - 1 - half)
        top = math.floor(centre - half + 0.5)
        d = np.clip(on[top:top + n, col].astype(int) - off[top:top + n, col].astype(int), 0, None)
        sm = np.convolve(np.pad(d.astype(np.float64), kr, mode="edge"), kernel[::-1], mode="valid")
        a = lo + int(np.argmax(sm[lo:hi]))
        ls = np.log(np.maximum(sm[a - 1:a + 2], 1e-2))
        curv = min(ls[0] - 2 * ls[1] + ls[2], -1e-6)
        c = 0.5 * (ls[0] - ls[2]) / curv + a + top
        w = math.sqrt(max(-FWHM_PER_SIGMA**2 / curv - (FWHM_PER_SIGMA * cfg.smooth_sigma_px) ** 2, 0.0))
        hp = d[a] / 2
        sat = on[top + a, col] >= cfg.saturation_level
        bright = sm[a] >= threshold
        good = (bright and cfg.min_width_px <= w <= width_limit[col] and max(d[a - reach], d[a + reach]) < hp
                and lo + 1 <= a <= hi - 2 and abs(c - p) <= cfg.competing_px and not sat and not exclude[col])
        pairs = np.minimum(d[:-1], d[1:])
        far = np.array([r > a + reach or r + 1 < a - reach for r in range(n - 1)])
        crowded = w <= cfg.wide_width_px and bool((pairs[far] >= max(hp, threshold)).any())
        for k, v in zip(out, (c, sm[a], w, sat, good, bright, crowded), strict=True):
            out[k].append(v)
    return {k: np.array(v) for k, v in out.items()}


@pytest.mark.parametrize("vertical", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_band_fast_answers_each_column_as_the_plain_rules_do(seed, vertical):
    rng = np.random.default_rng(seed)
    case = StripeCase(noise=3.0, specks_per_column=0.08, glints=4, curve_px=25.0, second="crossing")
    on, off, truth, _ = render_case(case, rng)
    on[200:204, 100:140] = 255  # a saturated patch, part of it on the line
    if vertical:
        on, off, n_lines = np.ascontiguousarray(on.T), np.ascontiguousarray(off.T), on.shape[1]
    else:
        n_lines = on.shape[1]
    pred = truth + rng.normal(0.0, 1.5, n_lines)  # a prediction a step off, and some far off
    pred[rng.random(n_lines) < 0.05] += 6.0
    pred[50:60] = np.nan
    width_limit = np.full(n_lines, 6.0, dtype=np.float32)
    width_limit[rng.random(n_lines) < 0.2] = 2.0
    exclude = np.zeros(n_lines, dtype=bool)
    exclude[400:420] = True
    cfg = StripeConfig()
    half, lo, hi, reach, threshold = 14, 10, 19, 5, 12.0
    h, w = on.shape
    prof_step, line_step, n_prof = (1, w, w) if vertical else (w, 1, h)
    got = band_fast(on.ravel(), off.ravel(), prof_step, line_step, n_prof, pred, width_limit, exclude,
                    _kernel(cfg.smooth_sigma_px), half, lo, hi, reach, threshold, cfg.min_width_px,
                    cfg.wide_width_px, cfg.competing_px, cfg.smooth_sigma_px, cfg.saturation_level,
                    FWHM_PER_SIGMA)
    ref = _reference(on, off, pred, width_limit, exclude, cfg, threshold, half, lo, hi, reach, vertical)
    centers, peak, width_px, saturated, good, bright, crowded, rest, labels = got
    for name, mine, theirs in (("saturated", saturated, ref["sat"]), ("good", good, ref["good"]),
                               ("bright", bright, ref["bright"]), ("crowded", crowded, ref["crowded"])):
        assert np.array_equal(mine, theirs), (name, np.flatnonzero(mine != theirs))
    assert peak == pytest.approx(ref["peak"], rel=1e-5, abs=1e-4)
    assert centers[good] == pytest.approx(ref["c"][good], abs=1e-3)
    assert width_px[good] == pytest.approx(ref["w"][good], abs=1e-3)
    assert np.isnan(centers[~good]).all() and np.isnan(width_px[~good]).all()
    assert np.array_equal(labels, np.where(good, 0, -1))
    assert np.array_equal(rest, ref["bright"] & ~ref["good"] & np.isfinite(pred))
    assert not good[exclude].any() and bright[exclude].any()
    # every rule is met and missed somewhere: the case is not one the rules all pass
    for flags in (good, bright, saturated, crowded):
        assert 0 < np.count_nonzero(flags) < n_lines
    assert np.nanmedian(np.abs(centers[good] - truth[good])) < 0.2


def _reference_predict(last, before, reach):
    pred = last.copy()
    if before is not None:
        step = last - before
        both = np.isfinite(step)
        if both.any():
            pred = last + np.where(both, step, step[both].mean())
    known = np.flatnonzero(np.isfinite(last))
    full = np.interp(np.arange(last.size), known, pred[known])
    dist = np.abs(np.arange(last.size)[:, None] - known[None, :]).min(axis=1)
    return np.where(dist <= reach, full, np.nan)


@pytest.mark.parametrize("seed", range(4))
def test_the_prediction_moves_each_column_on_and_bridges_short_gaps_only(seed):
    rng = np.random.default_rng(seed)
    last = 200.0 + np.cumsum(rng.normal(0, 0.5, 640))
    before = last - rng.normal(2.0, 0.3, 640)
    last[rng.random(640) < 0.1] = np.nan
    last[300:340] = np.nan  # a long gap: unknown in its middle
    last[:3] = np.nan  # the ends are held within reach
    before[rng.random(640) < 0.1] = np.nan
    for b in (before, None):
        got = predict(last, last if b is None else b, b is not None, 4)
        ref = _reference_predict(last, b, 4)
        assert np.array_equal(np.isnan(got), np.isnan(ref))
        assert got[np.isfinite(got)] == pytest.approx(ref[np.isfinite(ref)], abs=1e-9)
    assert np.isnan(got[310:330]).all() and np.isfinite(got[:3]).all()
    with pytest.raises(ValueError, match="predict"):
        predict(last, before[:-1], True, 4)


def test_band_fast_refuses_arguments_that_would_read_outside_the_frame():
    on = np.zeros((48, 32), dtype=np.uint8)
    pred = np.full(32, 20.0)
    ones = np.ones(32, dtype=np.float32)
    no = np.zeros(32, dtype=bool)
    kernel = _kernel(1.5)
    ok = (on.ravel(), on.ravel(), 32, 1, 48, pred, ones, no, kernel, 14, 10, 19, 5, 12.0, 1.5, 6.0, 3.0, 1.5, 255,
          FWHM_PER_SIGMA)
    band_fast(*ok)  # a band that fits
    for i, bad in ((4, 60), (9, 30), (11, 29), (12, 12), (5, np.full(33, 20.0)), (7, np.zeros(3, dtype=bool))):
        args = list(ok)
        args[i] = bad
        with pytest.raises(ValueError, match="band_fast"):
            band_fast(*args)
    with pytest.raises(ValueError, match="band_fast"):
        band_fast(on.ravel()[:100], *ok[1:])


def _reference_seed_rows(diff):
    d = diff.astype(np.int64)
    score = d[1:-1] + 2 * np.minimum(d[:-2], d[2:])  # rows 1 .. n-2
    best = score.max(axis=0)
    return np.where(best > 0, score.argmax(axis=0) + 1, 0), best, d.max(axis=0)


@pytest.mark.parametrize("seed", range(4))
def test_the_seed_takes_each_columns_strongest_ridge_as_plain_numpy_does(seed):
    rng = np.random.default_rng(seed)
    diff = rng.integers(0, 30, (60, 47)).astype(np.uint8)
    diff[rng.integers(0, 60, 40), rng.integers(0, 47, 40)] = 255  # specks, some at the edges
    diff[:, :3] = 0  # columns with no ridge at all: row 0, score 0
    diff[-1, 5] = 254  # the maximum counts the first and last rows too
    rows, score, top = seed_rows(diff)
    ref_rows, ref_score, ref_top = _reference_seed_rows(diff)
    assert np.array_equal(rows, ref_rows) and np.array_equal(score, ref_score) and np.array_equal(top, ref_top)
    assert (rows[:3] == 0).all() and (score[:3] == 0).all() and top[5] >= 254
    with pytest.raises(ValueError, match="seed_rows"):
        seed_rows(np.zeros((2, 5), dtype=np.uint8))


def test_the_seed_scores_a_dim_line_above_a_bright_speck():
    # a speck of +150 (the brightest) against a line of peak 80 and sigma 1 px
    diff = np.zeros((40, 6), dtype=np.uint8)
    profile = 80.0 * np.exp(-0.5 * (np.arange(40) - 25.0) ** 2)
    diff[:] = np.clip(np.rint(profile), 0, 255).astype(np.uint8)[:, None]
    diff[8, :] = 150
    rows, _, _ = seed_rows(diff)
    assert (rows == 25).all()


def _reference_seed_agree(rows, ok, reach, tol, min_agree):
    idx = np.arange(rows.size)
    near = np.abs(idx[:, None] - idx[None, :]) <= reach
    agree = near & ok[None, :] & (np.abs(rows[:, None] - rows[None, :]) <= tol)
    keep = ok & (agree.sum(axis=1) >= min_agree)
    return np.where(keep, rows.astype(np.float64), np.nan)


@pytest.mark.parametrize("seed", range(4))
def test_the_seed_keeps_rows_most_of_their_neighbours_agree_with_as_plain_numpy_does(seed):
    rng = np.random.default_rng(seed)
    rows = (200 + np.cumsum(rng.integers(-1, 2, 300))).astype(np.int64)
    rows[rng.random(300) < 0.08] += 90  # specks and glints: far off the line
    rows[100:106] = 20  # a glint six columns wide agrees with itself only
    ok = rng.random(300) > 0.1
    got = seed_agree(rows, ok, 7, 4.0, 8)
    ref = _reference_seed_agree(rows, ok, 7, 4.0, 8)
    assert np.array_equal(np.isnan(got), np.isnan(ref))
    assert np.array_equal(got[np.isfinite(got)], ref[np.isfinite(ref)])
    assert np.isnan(got[100:106]).all() and np.isfinite(got).mean() > 0.6
    with pytest.raises(ValueError, match="seed_agree"):
        seed_agree(rows, ok[:-1], 7, 4.0, 8)


def _wide_args(on, off, pred, half):
    """``band_fast``'s arguments up to ``wide_reach`` (10: the full search's first window) for a
    horizontal line, the rows searched the 9 around the band's middle row ``half``."""
    cfg = StripeConfig()
    n_lines = on.shape[1]
    return (on.ravel(), off.ravel(), on.shape[1], 1, on.shape[0], pred, np.full(n_lines, 6.0, dtype=np.float32),
            np.zeros(n_lines, dtype=bool), _kernel(cfg.smooth_sigma_px), half, half - 4, half + 5, 5, 12.0,
            cfg.min_width_px, cfg.wide_width_px, cfg.competing_px, cfg.smooth_sigma_px, cfg.saturation_level,
            FWHM_PER_SIGMA, 10)


@pytest.mark.parametrize(("sigma_px", "answered"), [(2.8, 0.98), (3.5, 0.98), (4.5, 0.98)])
def test_band_fast_measures_a_wide_line_as_the_full_search_does(sigma_px, answered):
    # FWHM 6.6-10.6 px (the 4 mm line near the camera is ~7): the full search's area width and
    # centre of mass, from the band, where the last pair measured it wide; left to the rest
    # where not, and where the line does not fall to half its maximum inside the 10-row window
    from triscan.agent.stripe import extract_stripe

    rng = np.random.default_rng(int(sigma_px * 10))
    case = StripeCase(noise=2.0, specks_per_column=0.0, glints=0, curve_px=20.0, sigma_px=sigma_px, amplitude=120.0)
    on, off, truth, _ = render_case(case, rng)
    on[int(truth[300]) - 10:int(truth[300]) - 8, 300] = 255  # bright at the window's edge: not contained
    full = extract_stripe(on, off)
    n_lines = on.shape[1]
    args = _wide_args(on, off, truth + rng.normal(0.0, 1.0, n_lines), half=14)
    wide_limit = np.full(n_lines, 16.0, dtype=np.float32)
    wide_limit[:40] = 0.0  # the last pair measured these narrow
    centers, _, width_px, _, good, _, _, rest, _ = band_fast(*args, wide_limit)
    assert good[40:].mean() > answered and not good[:40].any() and rest[:40].all()
    assert not good[300]
    both = good & full.valid
    assert np.abs(centers[both] - full.centers[both]).max() < 0.02
    assert np.abs(width_px[both] - full.width_px[both]).max() < 0.05
    assert np.median(np.abs(centers[good] - truth[good])) < 0.1
    assert not band_fast(*args)[4].any()  # no wide_limit: no wide answers
    with pytest.raises(ValueError, match="wide_reach"):
        band_fast(*args[:-1], 12, wide_limit)


def test_band_fast_measures_a_line_wider_than_the_first_window_in_the_full_one():
    # FWHM ~24 px (a face close to the camera): not contained in the full search's first window
    # (10 rows: above half its maximum there), measured in its full one (26) where the band is
    # planned for wide lines
    from triscan.agent.stripe import extract_stripe

    rng = np.random.default_rng(8)
    case = StripeCase(noise=2.0, specks_per_column=0.0, glints=0, curve_px=15.0, sigma_px=10.0, amplitude=120.0)
    on, off, truth, _ = render_case(case, rng)
    full = extract_stripe(on, off)
    n_lines = on.shape[1]
    wide_limit = np.full(n_lines, 48.0, dtype=np.float32)
    args = (*_wide_args(on, off, truth + rng.normal(0.0, 1.0, n_lines), half=29), wide_limit)
    centers, _, width_px, _, good, _, _, _, _ = band_fast(*args, 26)
    assert good.mean() > 0.95  # (the raw maximum of so wide a top strays past the rows searched in a few)
    both = good & full.valid
    assert np.abs(centers[both] - full.centers[both]).max() < 0.02
    assert np.abs(width_px[both] - full.width_px[both]).max() < 0.05
    assert band_fast(*args)[4].mean() < 0.05  # the first window alone holds almost none of it
