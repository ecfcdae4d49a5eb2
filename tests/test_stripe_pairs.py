"""Two lines a few pixels apart: the two-line fit (agent/stripe_pairs.py) and where stripe.py uses it."""

from __future__ import annotations

import numpy as np
import pytest

from triscan.agent.stripe import extract_stripe
from triscan.agent.stripe_pairs import fit_two_lines, parted
from triscan.tools.stripe_cases import draw_case, render_case


def _profiles(rng: np.random.Generator, sep_px: float, m: int = 300) -> tuple[np.ndarray, ...]:
    """M columns of 21 rows: our line near row 10, another ``sep_px`` away, noise sigma 3 (of ON - OFF)."""
    x = np.arange(21.0)[None, :]
    s1, s2 = rng.uniform(1.0, 2.0, m), rng.uniform(1.0, 2.0, m)
    a1 = rng.uniform(80, 160, m)
    a2 = a1 * rng.uniform(0.7, 1.3, m)
    c1 = 10 + rng.uniform(-0.5, 0.5, m)
    c2 = c1 + sep_px * rng.choice([-1, 1], m)
    y = a1[:, None] * np.exp(-0.5 * ((x - c1[:, None]) / s1[:, None]) ** 2)
    y += a2[:, None] * np.exp(-0.5 * ((x - c2[:, None]) / s2[:, None]) ** 2)
    y += rng.normal(0, 3 * np.sqrt(2), y.shape)
    return y, c1, c2, s1


@pytest.mark.parametrize("sep_px", [5.0, 7.0])
def test_the_fit_parts_two_lines_and_centres_ours(sep_px):
    rng = np.random.default_rng(int(sep_px))
    y, c1, c2, s1 = _profiles(rng, sep_px)
    f = fit_two_lines(y, c1 + rng.normal(0, 0.5, c1.size), s1 * rng.uniform(0.85, 1.15, c1.size))
    assert f.converged.mean() > 0.95
    err = (f.ours - c1)[f.converged]
    assert np.sqrt(np.mean(err**2)) < 0.12 and np.abs(err).max() < 0.6
    assert np.median(np.abs(f.other - c2)[f.converged]) < 0.3
    assert np.median(f.rms) < 6.0  # the noise, sqrt(2) x 3
    # the separation's standard error from the fit's covariance: small where the lines stand apart
    assert np.median(f.separation_sigma[f.converged]) < 0.15


def test_lines_closer_than_the_competing_distance_are_not_parted():
    rng = np.random.default_rng(2)
    for sep in (0.0, 1.5, 2.5, 3.0):
        y, c1, _, s1 = _profiles(rng, sep)
        start = c1 + rng.normal(0, 0.5, c1.size)
        f = fit_two_lines(y, start, s1)
        # stripe.py's test before it gives a point (threshold 20 grey levels, the noise sqrt(2) x 3)
        assert not parted(f, start, y.shape[1], 3.0, 20.0, 3 * np.sqrt(2)).any(), sep
    y, c1, _, s1 = _profiles(rng, 6.0)
    start = c1 + rng.normal(0, 0.5, c1.size)
    assert parted(fit_two_lines(y, start, s1), start, y.shape[1], 3.0, 20.0, 3 * np.sqrt(2)).mean() > 0.95


def test_a_crossing_4_to_9_px_from_ours_is_parted_where_a_prior_says_which_is_ours():
    found_prior = found_none = n_mid = 0
    for seed in range(30, 36):
        rng = np.random.default_rng(seed)
        on, off, truth, other = render_case(draw_case(rng, second="crossing", noise=3.0), rng)
        d = np.abs(other - truth)
        mid = (d > 4.5) & (d < 9.0)
        p = extract_stripe(on, off, prior=truth + rng.normal(0, 0.3, truth.size), prior_tol_px=6.0)
        s = extract_stripe(on, off)
        assert not np.isfinite(p.centers[d <= 3.0]).any()  # within 3 px: flagged, never measured
        assert np.nanmax(np.abs(p.centers - truth)[mid]) < 0.6
        found_prior += int(np.isfinite(p.centers[mid]).sum())
        found_none += int(np.isfinite(s.centers[mid]).sum())
        n_mid += int(mid.sum())
    # with the fit 0.64-1.00 of those columns per pair (0.26-0.83 before it); one pair alone cannot tell
    assert found_prior > 0.85 * n_mid
    assert found_none == 0
