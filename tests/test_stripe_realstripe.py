"""ON-only frames and glow: the line signal of ``agent/stripe_signal.py``.

Two kinds of test: the eight real frames of four other scanners (``shared/data/realstripe``,
skipped with where they were looked for when absent), run through ``triscan-stripe`` as a
user runs it and scored against references made apart from this project; and synthetic
ON-only frames generated over a range of parameters (seeded), which run everywhere.
"""

from __future__ import annotations

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest
from shared_data import REALSTRIPE, needs_realstripe

from triscan.agent.stripe import StripeConfig, extract_stripe
from triscan.agent.stripe_signal import (
    background_element_px,
    is_black,
    line_signal,
    remove_background,
    resolve_modes,
)
from triscan.tools import stripe_cli
from triscan.tools.bench_stripe import SyntheticStripe, render_pair
from triscan.tools.realstripe import CASES, MAX_WIDTH_PX, RealFrame, score

# ---------------------------------------------------------------------------------------------
# the eight real frames


def _run_cli(case: RealFrame, capsys: pytest.CaptureFixture[str], black_off: str | None) -> np.ndarray:
    args = [str(case.on_path(REALSTRIPE))]
    off = case.off_path(REALSTRIPE)
    if off is not None:
        args.append(str(off))
    elif black_off is not None:
        args.append(black_off)
    args += ["--json", "--max-width-px", str(MAX_WIDTH_PX)] + (["--vertical"] if case.vertical else [])
    assert stripe_cli.main(args) == 0
    out = json.loads(capsys.readouterr().out)
    return np.array([np.nan if v is None else v for v in out["centers"]], dtype=np.float64)


@needs_realstripe
@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_real_frame_meets_the_goal(case: RealFrame, capsys: pytest.CaptureFixture[str]) -> None:
    """Coverage >= 0.9 of the reference's columns, median <= 1 px, p90 <= 3 px, every frame."""
    centers = _run_cli(case, capsys, black_off=None)
    s = score(centers, case.reference(REALSTRIPE))
    assert s.n_reference > 200
    assert s.coverage >= 0.9, s
    assert s.median_px <= 1.0, s
    assert s.p90_px <= 3.0, s


@needs_realstripe
def test_real_on_only_frame_with_a_black_off_image_is_the_same_as_without(
    capsys: pytest.CaptureFixture[str], tmp_path
) -> None:
    case = next(c for c in CASES if c.name.endswith("img0040"))
    on = cv2.imread(str(case.on_path(REALSTRIPE)))
    black = tmp_path / "black.png"
    assert cv2.imwrite(str(black), np.zeros_like(on))
    without = _run_cli(case, capsys, black_off=None)
    with_black = _run_cli(case, capsys, black_off=str(black))
    np.testing.assert_array_equal(without, with_black)


@needs_realstripe
def test_real_pairs_keep_the_classic_difference() -> None:
    """Frames with a real OFF image are extracted exactly as before (``signal="difference"``)."""
    for case in CASES:
        off_p = case.off_path(REALSTRIPE)
        if off_p is None:
            continue
        on, off = cv2.imread(str(case.on_path(REALSTRIPE))), cv2.imread(str(off_p))
        cfg = StripeConfig(max_width_px=MAX_WIDTH_PX)
        auto = extract_stripe(on, off, cfg).centers
        old = extract_stripe(on, off, StripeConfig(max_width_px=MAX_WIDTH_PX, signal="difference"))
        np.testing.assert_array_equal(auto, old.centers)


# ---------------------------------------------------------------------------------------------
# synthetic ON-only frames


def _line(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """(W,) a curved line's true row per column, px: a random sinusoid, slope <= ~0.7."""
    u = np.arange(width)
    period = rng.uniform(400.0, 900.0)
    amp = rng.uniform(10.0, 40.0)
    return height * rng.uniform(0.4, 0.6) + amp * np.sin(2 * np.pi * u / period + rng.uniform(0, 6.3))


def _gauss(rows: np.ndarray, centre: np.ndarray, sigma: float) -> np.ndarray:
    """(H, W) unit-peak Gaussian across each column, sampled at pixel centres."""
    return np.exp(-0.5 * ((rows[:, None] - centre[None, :]) / sigma) ** 2)


def _texture(rng: np.random.Generator, height: int, width: int, amp: float) -> np.ndarray:
    """(H, W) smooth random texture of about ±amp grey levels (a few oriented sinusoids)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    t = np.zeros((height, width))
    for _ in range(4):
        kx, ky = rng.uniform(-0.08, 0.08, size=2)
        t += np.sin(kx * u + ky * v + rng.uniform(0, 6.3))
    return amp * t / 2.0


def _to_bgr(b: np.ndarray, g: np.ndarray, r: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(np.dstack([b, g, r])), 0, 255).astype(np.uint8)


def render_bright_floor(rng: np.random.Generator, width: int = 640, height: int = 480):
    """A red line on a bright, textured, warm or grey floor, with a white block and noise.

    Returns the (H, W, 3) BGR ON frame, the (W,) true centres and the block's rows.
    """
    rows = np.arange(height, dtype=np.float64)
    truth = _line(rng, width, height)
    base = rng.uniform(110.0, 170.0)
    warm = rng.uniform(0.0, 35.0)  # R above G above B on a warm floor, 0 on a grey one
    tex = _texture(rng, height, width, rng.uniform(10.0, 25.0))
    noise = rng.uniform(3.0, 6.0)
    r = base + warm + tex + rng.normal(0, noise, (height, width))
    g = base + 0.4 * warm + tex + rng.normal(0, noise, (height, width))
    b = base - 0.5 * warm + tex + rng.normal(0, noise, (height, width))
    # a white block far from the line: brighter in R than the laser line itself
    top = int(rng.uniform(0.05, 0.2) * height)
    block = (slice(top, top + 40), slice(int(0.3 * width), int(0.6 * width)))
    for ch in (r, g, b):
        ch[block] = 235.0 + rng.normal(0, noise, ch[block].shape)
    amp = rng.uniform(45.0, 90.0)
    prof = _gauss(rows, truth, rng.uniform(1.0, 2.0))
    r += amp * prof
    g += 0.1 * amp * prof  # a little crosstalk
    b += 0.05 * amp * prof
    return _to_bgr(b, g, r), truth, block[0]


def render_saturated_core(rng: np.random.Generator, width: int = 640, height: int = 480):
    """A line whose core clips white in every channel inside a red halo, on a bright wall."""
    rows = np.arange(height, dtype=np.float64)
    truth = _line(rng, width, height)
    wall = rng.uniform(170.0, 205.0)
    tint = rng.uniform(10.0, 35.0)
    tex = _texture(rng, height, width, 8.0)
    noise = rng.uniform(2.0, 4.0)
    halo = _gauss(rows, truth, rng.uniform(4.0, 7.0))
    core = _gauss(rows, truth, rng.uniform(1.5, 2.5))
    r = wall + tint + tex + rng.uniform(300.0, 500.0) * halo + rng.normal(0, noise, (height, width))
    gb_peak = rng.uniform(250.0, 400.0)
    g = wall + tex + gb_peak * core + rng.normal(0, noise, (height, width))
    b = wall - 0.3 * tint + tex + gb_peak * core + rng.normal(0, noise, (height, width))
    return _to_bgr(b, g, r), truth


def render_glow(rng: np.random.Generator, width: int = 640, height: int = 480):
    """A red line on a broad red pedestal (light scattered inside an object), dark room.

    The pedestal is as bright as the line or brighter, off-centre, and 1.5–2.5 times as broad
    (FWHM) as the background element of :data:`GLOW_CONFIG` (49 px).
    """
    rows = np.arange(height, dtype=np.float64)
    truth = _line(rng, width, height)
    amp = rng.uniform(60.0, 90.0)
    glow = rng.uniform(1.0, 1.5) * amp
    shift = rng.uniform(-12.0, 12.0)  # the glow is not centred on the line
    pedestal = glow * _gauss(rows, truth + shift, rng.uniform(31.0, 52.0))
    line = amp * _gauss(rows, truth, rng.uniform(1.2, 2.0))
    noise = rng.uniform(1.5, 3.0)
    ambient = rng.uniform(3.0, 12.0)
    r = ambient + pedestal + line + rng.normal(0, noise, (height, width))
    g = 0.3 * ambient + 0.05 * pedestal + 0.15 * line + rng.normal(0, noise, (height, width))
    b = 0.3 * ambient + 0.05 * pedestal + 0.2 * line + rng.normal(0, noise, (height, width))
    return _to_bgr(b, g, r), truth


#: a camera whose lines are at most 24 px wide: the opening removes what is broader than 49 px
GLOW_CONFIG = StripeConfig(max_width_px=24.0)


def _errors(found: np.ndarray, truth: np.ndarray) -> tuple[float, float, float]:
    ok = np.isfinite(found)
    if not ok.any():
        return 0.0, float("inf"), float("inf")
    err = np.abs(found[ok] - truth[ok])
    return float(ok.mean()), float(np.sqrt(np.mean(err**2))), float(err.max())


@pytest.mark.parametrize("seed", range(6))
def test_red_line_on_a_bright_textured_floor_without_off(seed: int) -> None:
    on, truth, block_rows = render_bright_floor(np.random.default_rng(100 + seed))
    s = extract_stripe(on, None)
    coverage, rms, worst = _errors(s.centers, truth)
    assert coverage >= 0.97
    assert rms <= 0.15 and worst <= 1.0
    # the red channel alone (what a black OFF frame gave before) finds nothing here
    before = extract_stripe(on, np.zeros_like(on), StripeConfig(signal="difference"))
    assert np.mean(np.abs(before.centers - truth) <= 1.0) < 0.5
    # and nothing is found on the white block
    found = s.centers[s.valid]
    assert not ((found >= block_rows.start - 3) & (found < block_rows.stop + 3)).any()


@pytest.mark.parametrize("seed", range(6))
def test_saturated_white_core_in_a_red_halo(seed: int) -> None:
    on, truth = render_saturated_core(np.random.default_rng(200 + seed))
    assert (on[np.rint(truth).astype(int), np.arange(on.shape[1])] == 255).all(axis=1).mean() > 0.5
    s = extract_stripe(on, None)
    coverage, rms, worst = _errors(s.centers, truth)
    assert coverage >= 0.97
    assert rms <= 0.2 and worst <= 1.0
    assert s.saturated[s.valid].mean() > 0.9


@pytest.mark.parametrize("seed", range(6))
def test_line_on_a_glow_pedestal(seed: int) -> None:
    on, truth = render_glow(np.random.default_rng(300 + seed))
    s = extract_stripe(on, None, GLOW_CONFIG)
    coverage, rms, worst = _errors(s.centers, truth)
    assert coverage >= 0.97
    assert rms <= 0.35 and worst <= 2.0
    # without the background removal the pedestal keeps the profile from falling on both
    # sides of the line, or pulls its centre: what the opening is for
    bare = extract_stripe(on, None, replace(GLOW_CONFIG, background="none"))
    b_cov, b_rms, _ = _errors(bare.centers, truth)
    assert b_cov < 0.5 or b_rms > 2 * rms


def test_white_core_is_the_maximum_of_the_contrast_signal() -> None:
    rng = np.random.default_rng(7)
    on, truth = render_saturated_core(rng)
    sig = line_signal(on, None).signal
    cols = np.arange(on.shape[1])
    # the bare colour contrast R - max(G, B) is ~0 on the white core: the core rule lifts it
    at_line = sig[np.rint(truth).astype(int), cols].astype(np.float64)
    assert np.median(at_line) > 255
    peak = sig.argmax(axis=0)
    assert np.mean(np.abs(peak - truth) <= 3) > 0.95


def test_white_saturated_patch_without_red_around_is_no_line() -> None:
    on = np.full((120, 160, 3), 120, np.uint8)
    on[40:50, 30:130] = 255  # a blown-out white stripe (a window, a glint), grey around
    sig = line_signal(on, None, background="none").signal
    assert sig.max() == 0
    assert not extract_stripe(on, None).valid.any()


@pytest.mark.parametrize("seed", range(3))
def test_vertical_on_only_frame_is_the_transposed_horizontal_one(seed: int) -> None:
    on, _, _ = render_bright_floor(np.random.default_rng(400 + seed), width=480, height=640)
    h = extract_stripe(on, None)
    v = extract_stripe(np.ascontiguousarray(on.transpose(1, 0, 2)), None, StripeConfig(vertical=True))
    np.testing.assert_allclose(v.centers, h.centers, atol=1e-6, equal_nan=True)


def test_grey_on_only_frame_uses_the_frame_with_the_background_removed() -> None:
    rng = np.random.default_rng(11)
    on, _, truth = render_pair(SyntheticStripe(ambient=90.0), rng)
    sig = line_signal(on, None)
    assert sig.mode == "contrast" and sig.background == "opening"
    s = extract_stripe(on, None)
    coverage, rms, _ = _errors(s.centers, truth)
    assert coverage >= 0.95 and rms <= 0.1


# ---------------------------------------------------------------------------------------------
# the automatic choice, the classic path, bad input


def test_black_off_frames_are_recognised() -> None:
    z = np.zeros((48, 64, 3), np.uint8)
    assert is_black(None) and is_black(z)
    one = z.copy()
    one[47, 63, 1] = 1  # off the sparse sample: found by the full check
    assert not is_black(one)
    assert resolve_modes("auto", "auto", None) == ("contrast", "opening")
    assert resolve_modes("auto", "auto", z) == ("contrast", "opening")
    assert resolve_modes("auto", "auto", one) == ("difference", "none")
    assert resolve_modes("contrast", "none", one) == ("contrast", "none")
    assert resolve_modes("difference", "opening", one) == ("difference", "opening")


@pytest.mark.parametrize("seed", range(3))
def test_ordinary_pairs_give_exactly_the_classic_difference(seed: int) -> None:
    on, off, _ = render_pair(SyntheticStripe(), np.random.default_rng(500 + seed))
    sig = line_signal(on, off)
    assert sig.mode == "difference" and sig.background == "none"
    np.testing.assert_array_equal(sig.signal, cv2.subtract(on, off))
    bgr_on, bgr_off = (np.dstack([f // 3, f // 2, f]) for f in (on, off))
    np.testing.assert_array_equal(line_signal(bgr_on, bgr_off).signal, cv2.subtract(on, off))


def test_none_off_equals_a_black_off() -> None:
    on, _, _ = render_bright_floor(np.random.default_rng(3))
    a = extract_stripe(on, None)
    b = extract_stripe(on, np.zeros_like(on))
    np.testing.assert_array_equal(a.centers, b.centers)


def test_background_removal_keeps_a_line_as_wide_as_allowed_and_drops_a_broad_pedestal() -> None:
    rows = np.arange(400, dtype=np.float64)
    centre = np.full(50, 200.3)
    width = 24.0  # FWHM px
    line = 100.0 * _gauss(rows, centre, width / 2.3548)
    pedestal = 80.0 * _gauss(rows, centre + 15.0, 60.0)
    sig = np.rint(line + pedestal + 20.0).astype(np.uint8)
    out = remove_background(sig, background_element_px(width), vertical=False).astype(np.float64)
    col = out[:, 0]
    assert abs(col.max() - 100.0) < 12.0  # the line survives nearly whole
    assert col[:120].max() <= 2 and col[280:].max() <= 2  # the pedestal and the ambient are gone
    assert abs(np.argmax(col) - 200.3) <= 1.0


def test_bad_modes_raise() -> None:
    on = np.zeros((8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match="expected signal in"):
        StripeConfig(signal="ratio")
    with pytest.raises(ValueError, match="expected background in"):
        StripeConfig(background="median")
    with pytest.raises(ValueError, match="along_sigma_px"):
        StripeConfig(along_sigma_px=-1.0)
    with pytest.raises(ValueError, match="expected an OFF frame"):
        extract_stripe(on, None, StripeConfig(signal="difference"))
    with pytest.raises(ValueError, match="expected signal in"):
        line_signal(on, None, signal="x")


def test_cli_without_off_says_on_only(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    on, truth, _ = render_bright_floor(np.random.default_rng(21))
    p = tmp_path / "on.png"
    assert cv2.imwrite(str(p), on)
    assert stripe_cli.main([str(p)]) == 0
    text = capsys.readouterr().out
    assert "signal contrast (ON only)" in text
    assert stripe_cli.main([str(p), "--json"]) == 0
    c = np.array([np.nan if v is None else v for v in json.loads(capsys.readouterr().out)["centers"]])
    assert np.isfinite(c).mean() > 0.95 and np.nanmax(np.abs(c - truth)) < 1.5
    assert stripe_cli.main([str(p), "--signal", "difference"]) == 2
    assert "expected an OFF frame" in capsys.readouterr().err
