"""Stripe extraction on synthetic pairs with known sub-pixel centres, and its input checks."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from triscan.agent.stripe import (
    Stripe,
    StripeConfig,
    estimate_noise,
    extract_stripe,
    split_segments,
)
from triscan.tools.bench_stripe import (
    CONDITIONS,
    SyntheticStripe,
    naive_stripe,
    render_pair,
    rms_error,
)
from triscan.tools.paper_pipeline import paper_stripe

REALISTIC = SyntheticStripe()  # 640x480, peak 120, sigma 1.5 px, noise 2 grey per frame


def _pair(spec: SyntheticStripe = REALISTIC, seed: int = 0):
    return render_pair(spec, np.random.default_rng(seed))


# --- accuracy ------------------------------------------------------------------------------


def test_realistic_noise_rms_below_0p06_px_and_every_column_found():
    # noise sigma 2 grey levels per frame (2.8 on the difference), peak 120, FWHM 3.5 px
    errs = []
    for seed in range(3):
        on, off, truth = _pair(seed=seed)
        s = extract_stripe(on, off)
        rms, found = rms_error(s.centers, truth)
        assert found == 1.0
        errs.append(rms)
    assert max(errs) < 0.06, errs


@pytest.mark.parametrize(
    ("name", "bound_px"),
    [("narrow", 0.06), ("wide", 0.15), ("noisy", 0.2), ("dim", 0.25), ("saturated", 0.08)],
)
def test_harder_conditions_stay_sub_pixel(name, bound_px):
    on, off, truth = _pair(CONDITIONS[name], seed=3)
    s = extract_stripe(on, off)
    rms, found = rms_error(s.centers, truth)
    assert found > 0.98
    assert rms < bound_px, (name, rms)


@pytest.mark.parametrize("ambient", [0.0, 20.0, 100.0])
def test_ambient_level_does_not_matter(ambient):
    # ambient 0: the OFF frame's noise clips at 0, so the difference is not symmetric there
    spec = dataclasses.replace(REALISTIC, ambient=ambient)
    on, off, truth = _pair(spec, seed=16)
    rms, found = rms_error(extract_stripe(on, off).centers, truth)
    assert found == 1.0 and rms < 0.06, (ambient, rms)


def test_beats_the_naive_baseline_and_the_paper_pipeline():
    on, off, truth = _pair(seed=5)
    ours = rms_error(extract_stripe(on, off).centers, truth)[0]
    naive = rms_error(naive_stripe(on, off), truth)[0]
    paper = rms_error(paper_stripe(on, off).centers, truth)[0]
    assert ours < paper / 2 and ours < 0.7 * naive, (ours, paper, naive)
    # with more noise the whole-column centre of mass collects stray pixels
    on, off, truth = _pair(CONDITIONS["noisy"], seed=5)
    ours = rms_error(extract_stripe(on, off).centers, truth)[0]
    naive = rms_error(naive_stripe(on, off), truth)[0]
    assert ours < naive / 5, (ours, naive)


@pytest.mark.parametrize("method", ["gauss", "parabola", "com"])
def test_every_method_is_sub_pixel(method):
    on, off, truth = _pair(seed=7)
    rms, found = rms_error(extract_stripe(on, off, StripeConfig(method=method)).centers, truth)
    assert found == 1.0 and rms < 0.08, (method, rms)


def test_no_bias_towards_integer_rows():
    # a flat line swept across one pixel: the error must not depend on the fractional part
    spec = dataclasses.replace(REALISTIC, curve_px=0.0, noise=0.5)
    rng = np.random.default_rng(11)
    worst = 0.0
    for _ in range(6):
        on, off, truth = render_pair(spec, rng)
        err = extract_stripe(on, off).centers - truth
        worst = max(worst, abs(float(np.mean(err))))
    assert worst < 0.03


def test_width_is_the_fwhm():
    for sigma in (1.0, 2.0, 3.0):
        on, off, _ = _pair(dataclasses.replace(REALISTIC, sigma_px=sigma), seed=2)
        s = extract_stripe(on, off)
        # pixel integration adds 1/12 px^2 to the variance
        fwhm = 2.3548 * np.sqrt(sigma**2 + 1 / 12)
        assert np.nanmedian(s.width_px) == pytest.approx(fwhm, rel=0.08)


def test_saturation_is_flagged():
    on, off, _ = _pair(CONDITIONS["saturated"], seed=1)
    assert extract_stripe(on, off).saturated.mean() > 0.9
    on, off, _ = _pair(seed=1)
    assert not extract_stripe(on, off).saturated.any()


def test_vertical_line_gives_the_same_centres_transposed():
    on, off, truth = _pair(seed=4)
    s = extract_stripe(on.T.copy(), off.T.copy(), StripeConfig(vertical=True))
    assert s.axis == "rows" and s.image_size == (480, 640)
    h = extract_stripe(on, off)
    np.testing.assert_allclose(s.centers, h.centers, atol=1e-9)
    assert rms_error(s.centers, truth)[0] < 0.06


@pytest.mark.parametrize(("channel", "index"), [("red", 2), ("green", 1), ("blue", 0)])
def test_colour_frames_use_the_chosen_channel(channel, index):
    on, off, truth = _pair(seed=6)
    on3 = np.zeros((*on.shape, 3), np.uint8)
    off3 = np.zeros_like(on3)
    on3[..., index], off3[..., index] = on, off
    # the other channels carry a decoy line 100 rows away
    decoy = np.roll(on, 100, axis=0)
    for other in {0, 1, 2} - {index}:
        on3[..., other] = decoy
    s = extract_stripe(on3, off3, StripeConfig(channel=channel))
    assert rms_error(s.centers, truth)[0] < 0.06


def test_uint16_frames():
    on, off, truth = _pair(seed=8)
    s = extract_stripe(on.astype(np.uint16) * 16, off.astype(np.uint16) * 16,
                       StripeConfig(saturation_level=4095))
    rms, found = rms_error(s.centers / 1.0, truth)
    assert found == 1.0 and rms < 0.06


# --- what must not be a line ---------------------------------------------------------------


def test_no_line_in_pure_noise():
    rng = np.random.default_rng(0)
    for _ in range(5):
        off = rng.normal(60, 3, (480, 640)).clip(0, 255).astype(np.uint8)
        on = rng.normal(60, 3, (480, 640)).clip(0, 255).astype(np.uint8)
        s = extract_stripe(on, off)
        assert s.valid.sum() == 0, s.valid.sum()
        assert np.isnan(s.centers).all() and (s.labels == -1).all()


def test_identical_frames_have_no_line():
    on, _, _ = _pair()
    s = extract_stripe(on, on.copy())
    assert not s.valid.any()


def test_hot_pixels_and_speckles_are_dropped():
    on, off, truth = _pair(seed=9)
    rng = np.random.default_rng(1)
    cols = rng.choice(640, 60, replace=False)
    rows = (truth[cols] + rng.choice([-1, 1], 60) * rng.uniform(40, 150, 60)).astype(int)
    on[rows.clip(0, 479), cols] = 255  # single-pixel glints, brighter than the line
    s = extract_stripe(on, off)
    ok = s.valid
    assert np.abs(s.centers[ok] - truth[ok]).max() < 0.5  # no glint taken for the line
    assert ok.mean() > 0.85


def test_wide_blob_is_rejected_by_width():
    on, off, truth = _pair(seed=10)
    # a diffuse bright patch (a lamp switched on between the frames), 60 rows tall
    on[300:360, 100:200] = np.clip(on[300:360, 100:200].astype(int) + 200, 0, 255)
    s = extract_stripe(on, off)
    assert not np.isfinite(s.centers[100:200]).any() or np.nanmax(
        np.abs(s.centers[100:200] - truth[100:200])
    ) < 0.5
    assert s.valid[:90].all() and s.valid[210:].all()


def test_gap_splits_and_short_pieces_are_dropped():
    on, off, _ = _pair(seed=12)
    on[:, 300:310] = off[:, 300:310]  # the line is hidden over 10 columns
    on[:, 400:404] = off[:, 400:404]
    on[:, 398:400] = off[:, 398:400]  # a 2-column gap at 398..403 minus nothing: 6 columns
    s = extract_stripe(on, off, StripeConfig(min_segment_px=8))
    assert s.n_segments == 3
    segs = s.segments()
    assert [seg.start for seg in segs] == [0, 310, 404]
    assert [seg.stop for seg in segs] == [300, 398, 640]
    np.testing.assert_array_equal(np.unique(s.labels), [-1, 0, 1, 2])


def test_jump_splits_segments():
    on, off, _ = _pair(dataclasses.replace(REALISTIC, curve_px=0.0), seed=13)
    # move the right half of the line down by 30 rows: a step edge in the scene
    on[:, 320:] = np.roll(on[:, 320:], 30, axis=0)
    s = extract_stripe(on, off)
    assert s.n_segments == 2
    assert s.labels[319] == 0 and s.labels[320] == 1


def test_centres_stay_inside_the_image_at_the_borders():
    spec = dataclasses.replace(REALISTIC, curve_px=0.0)
    for shift in (-240, 239):  # the line centred on row 0 and on row 479
        on, off, _ = _pair(spec, seed=14)
        on = np.roll(on, shift, axis=0)
        off = np.roll(off, shift, axis=0)
        s = extract_stripe(on, off, StripeConfig(max_jump_px=10, min_segment_px=1))
        c = s.centers[s.valid]
        assert c.size > 0
        assert (c >= 0).all() and (c <= 479).all()


@settings(max_examples=40, deadline=None)
@given(
    h=st.integers(2, 40),
    w=st.integers(2, 40),
    seed=st.integers(0, 2**31),
    vertical=st.booleans(),
    method=st.sampled_from(["gauss", "parabola", "com"]),
)
def test_any_frames_give_centres_inside_the_image(h, w, seed, vertical, method):
    rng = np.random.default_rng(seed)
    on = rng.integers(0, 256, (h, w), dtype=np.uint8)
    off = (rng.integers(0, 256, (h, w)) * rng.integers(0, 2, (h, w))).astype(np.uint8)
    s = extract_stripe(on, off, StripeConfig(vertical=vertical, method=method, min_segment_px=1))
    n_prof, n_lines = (w, h) if vertical else (h, w)
    assert s.centers.shape == (n_lines,) and s.centers.dtype == np.float64
    assert s.peak.dtype == np.float32 and s.width_px.dtype == np.float32
    assert s.labels.dtype == np.int32 and s.saturated.dtype == bool
    c = s.centers[~np.isnan(s.centers)]
    assert ((c >= 0) & (c <= n_prof - 1)).all()
    assert (np.isnan(s.centers) == (s.labels < 0)).all()
    assert (np.isnan(s.width_px) == (s.labels < 0)).all()


@settings(max_examples=60, deadline=None)
@given(
    centre=st.floats(20.0, 40.0),
    sigma=st.floats(0.8, 3.0),
    amplitude=st.floats(40.0, 250.0),
)
def test_noise_free_gaussian_found_to_a_few_hundredths(centre, sigma, amplitude):
    import math

    rows = np.arange(64.0)[:, None]
    lo, hi = (rows - 0.5 - centre) / (math.sqrt(2) * sigma), (rows + 0.5 - centre) / (
        math.sqrt(2) * sigma
    )
    erf = np.vectorize(math.erf)
    prof = amplitude * sigma * math.sqrt(math.pi / 2) * (erf(hi) - erf(lo))
    on = np.clip(np.rint(20 + np.repeat(prof, 16, axis=1)), 0, 255).astype(np.uint8)
    off = np.full_like(on, 20)
    s = extract_stripe(on, off, StripeConfig(threshold=10.0))
    assert s.valid.all()
    assert np.abs(s.centers - centre).max() < 0.06  # 8-bit rounding of a dim wide line: 0.053 seen


# --- pieces ------------------------------------------------------------------------------


def test_noise_estimate_matches_the_noise():
    rng = np.random.default_rng(3)
    for sigma in (1.5, 3.0, 6.0):
        on = rng.normal(100, sigma, (480, 640)).round().clip(0, 255).astype(np.uint8)
        off = rng.normal(100, sigma, (480, 640)).round().clip(0, 255).astype(np.uint8)
        est = estimate_noise(cv2.subtract(on, off))
        assert est == pytest.approx(sigma * np.sqrt(2), rel=0.12)


def test_split_segments_rules():
    c = np.array([1, 1.5, 2, np.nan, 2.5, 3, 10, 10.5, 11, 11, np.nan, np.nan, np.nan, 11, 11])
    labels = split_segments(c, max_jump_px=1.0, max_gap_px=2, min_segment_px=3)
    # [0..5] bridged over one NaN; jump 3 -> 10 splits; a 3-NaN gap splits; last piece too short
    np.testing.assert_array_equal(labels, [0, 0, 0, -1, 0, 0, 1, 1, 1, 1, -1, -1, -1, -1, -1])


def test_stripe_helpers():
    on, off, _ = _pair(seed=15)
    s = extract_stripe(on, off)
    assert isinstance(s, Stripe)
    pts = s.points()
    assert pts.shape == (640, 2)
    np.testing.assert_array_equal(pts[:, 0], np.arange(640))
    np.testing.assert_array_equal(pts[:, 1], s.centers)
    assert s.segments() == [slice(0, 640)]


# --- bad input ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("on", "off", "match"),
    [
        (np.zeros((4, 5), np.uint8), np.zeros((4, 6), np.uint8), r"same shape.*got \(4, 6\)"),
        (np.zeros((4, 5), np.uint8), np.zeros((4, 5), np.uint16), "same dtype"),
        (np.zeros((4, 5), np.float32), np.zeros((4, 5), np.float32), "uint8 or uint16, got float32"),
        (np.zeros((0, 5), np.uint8), np.zeros((0, 5), np.uint8), r"at least 2 x 2.*\(0, 5\)"),
        (np.zeros((4, 5, 4), np.uint8), np.zeros((4, 5, 4), np.uint8), r"\(H, W, 3\).*\(4, 5, 4\)"),
        (np.zeros(5, np.uint8), np.zeros(5, np.uint8), r"got \(5,\)"),
        (np.zeros((9, 1), np.uint8), np.zeros((9, 1), np.uint8), r"2 x 2 pixels.*\(9, 1\)"),
        ([[1, 2]], np.zeros((1, 2), np.uint8), "numpy array, got list"),
    ],
)
def test_bad_frames_raise_valueerror(on, off, match):
    with pytest.raises(ValueError, match=match):
        extract_stripe(on, off)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"channel": "infrared"}, "expected channel in"),
        ({"method": "magic"}, "expected method in"),
        ({"smooth_sigma_px": float("nan")}, "smooth_sigma_px finite"),
        ({"smooth_sigma_px": -1.0}, r"smooth_sigma_px finite in \[0.0"),
        ({"threshold": float("nan")}, "threshold finite"),
        ({"threshold": -3.0}, "threshold finite"),
        ({"window_px": 4}, "odd window_px, got 4"),
        ({"window_px": 1}, "window_px >= 3"),
        ({"min_width_px": 5.0, "max_width_px": 2.0}, "max_width_px >= min_width_px"),
        ({"max_jump_px": float("inf")}, "max_jump_px finite"),
        ({"min_segment_px": 0}, "min_segment_px >= 1"),
        ({"min_segment_px": 2.5}, "min_segment_px to be an int, got float"),
        ({"saturation_level": 0}, "saturation_level >= 1"),
        ({"max_gap_px": -1}, "max_gap_px >= 0"),
    ],
)
def test_bad_config_raises_valueerror(kwargs, match):
    with pytest.raises(ValueError, match=match):
        StripeConfig(**kwargs)


def test_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(StripeConfig(), "channel", "green")  # noqa: B010


# --- the paper's pipeline, the benchmarks' baseline ---------------------------------------


def test_paper_pipeline_removes_small_particles_and_finds_the_line():
    on, off, truth = _pair(seed=17)
    rng = np.random.default_rng(2)
    for _ in range(40):  # 3x3 speckles away from the line
        c = int(rng.integers(5, 635))
        r = int(truth[c] + rng.choice([-1, 1]) * rng.uniform(30, 150))
        on[max(r - 1, 0) : r + 2, c - 1 : c + 2] = 255
    s = paper_stripe(on, off)
    assert s.valid.mean() > 0.99
    assert np.nanmax(np.abs(s.centers - truth)) < 1.0  # no speckle pulled a centroid away
    assert s.n_segments == 1


def test_paper_pipeline_rejects_bad_frames():
    with pytest.raises(ValueError, match="same shape and dtype"):
        paper_stripe(np.zeros((4, 5), np.uint8), np.zeros((4, 6), np.uint8))
