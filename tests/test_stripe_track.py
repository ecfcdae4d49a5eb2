"""The tracker's band through a sweep: what it answers, and when it must search the whole frame.

Frames are drawn by ``triscan.tools.stripe_cases`` (a Gaussian line integrated over the pixels,
textured background, sensor noise), edited where a case needs a line part elsewhere, a lit
patch, a glint or a second line. Each test holds the tracker to the full search's answer or
to the truth, never to a time.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from triscan.agent.stripe import StripeConfig, StripeTracker, extract_stripe
from triscan.tools.stripe_cases import StripeCase, draw_case, line_image, render_case, score, sweep_sequence

CLEAN = StripeCase(noise=2.5, specks_per_column=0.0, glints=0, curve_px=20.0)


def _sweep(n: int, seed: int, case: StripeCase = CLEAN, step_px: float = 1.5) -> list:
    return sweep_sequence(case, np.random.default_rng(seed), n_pairs=n, step_px=step_px)


def _to8(a: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(a), 0, 255).astype(np.uint8)


def _add_light(on: np.ndarray, light: np.ndarray) -> np.ndarray:
    return _to8(on.astype(np.float64) + light)


def test_band_answers_agree_with_the_truth_as_closely_as_the_full_search():
    tracker = StripeTracker()
    err_t: list[np.ndarray] = []
    err_f: list[np.ndarray] = []
    for on, off, truth, _ in _sweep(16, 1):
        s = tracker.extract(on, off)
        f = extract_stripe(on, off)
        ok = np.isfinite(truth)
        assert np.isfinite(s.centers[ok]).mean() > 0.995
        err_t.append((s.centers - truth)[np.isfinite(s.centers)])
        err_f.append((f.centers - truth)[np.isfinite(f.centers)])
        assert s.width_px[s.valid] == pytest.approx(2.3548 * CLEAN.sigma_px, abs=0.6)
    assert tracker.tracked == 15 and tracker.fallbacks == 0 and tracker.refreshes == 0
    rms_t = float(np.sqrt(np.mean(np.concatenate(err_t) ** 2)))
    rms_f = float(np.sqrt(np.mean(np.concatenate(err_f) ** 2)))
    assert rms_t <= rms_f + 0.005


def test_a_line_part_that_leaves_the_band_in_a_few_columns_is_searched_for():
    # 16 columns of the line move 50 px (a new surface): too few for the band's count of lost
    # columns to notice (624 of 640 found), but those columns are read whole and hold a line
    rng = np.random.default_rng(2)
    seq = sweep_sequence(CLEAN, rng, n_pairs=5, step_px=1.0)
    tracker = StripeTracker(full_every=0)
    for on, off, _, _ in seq[:4]:
        tracker.extract(on, off)
    assert tracker.fallbacks == 0
    truth = seq[3][2] + 1.0
    truth[300:316] += 50.0
    on, off, _, _ = render_case(CLEAN, rng, truth)
    s = tracker.extract(on, off)
    assert tracker.fallbacks == 1
    assert np.isfinite(s.centers[300:316]).all()
    assert np.abs(s.centers - truth)[np.isfinite(s.centers)].max() < 0.5


def _lineless_frames(line_from: int) -> list:
    """A sweep whose line ends at column 420; a lit patch (no line: far too wide) in columns
    480-560 of the first pair, then, from pair ``line_from`` on, a line part there instead."""
    case = CLEAN
    rng = np.random.default_rng(3)
    h, w = case.height, case.width
    patch = np.zeros((h, w))
    patch[60:140, 480:560] = 70.0
    frames = []
    for k, (_, _, truth, _) in enumerate(sweep_sequence(case, rng, n_pairs=10, step_px=1.0)):
        truth = truth.copy()
        truth[420:] = np.nan
        on, off, _, _ = render_case(case, rng, truth)
        part = np.full(w, np.nan)
        part[480:560] = 100.0 + 0.5 * k
        extra = line_image(h, w, part, case.amplitude, case.sigma_px) if k >= line_from else patch
        frames.append((_add_light(on, extra), off, part))
    return frames


def test_line_parts_in_columns_judged_lineless_are_found_within_a_few_pairs():
    # the lit patch's columns are judged lineless; a line part that appears there lies outside
    # every band and in no column where a line was expected
    frames = _lineless_frames(line_from=1)
    tracker = StripeTracker(full_every=0)
    for on, off, _ in frames[:4]:
        s = tracker.extract(on, off)
    part = frames[3][2]
    ok = np.isfinite(s.centers[480:560])
    assert ok.mean() > 0.95
    assert np.abs(s.centers[480:560] - part[480:560])[ok].max() < 0.5


def test_a_lasting_lit_patch_costs_a_full_search_only_every_few_pairs():
    frames = _lineless_frames(line_from=99)
    tracker = StripeTracker(full_every=0)
    for on, off, _ in frames:
        s = tracker.extract(on, off)
        assert not s.valid[450:].any()
    assert tracker.fallbacks <= 4 and tracker.tracked >= 5


def test_the_whole_frame_is_looked_at_every_full_every_pairs():
    # another line 60 px off ours in columns where ours is found: no column is unanswered,
    # so only the look at the whole frame outside the band sees it (and the full search then
    # decides between the two by the prediction)
    seq = _sweep(9, 9)
    found = {}
    for every in (0, 4):
        tracker = StripeTracker(full_every=every)
        for k, (on, off, truth, _) in enumerate(seq):
            if k >= 5:
                part = np.full(CLEAN.width, np.nan)
                part[100:140] = truth[100:140] + 60.0
                on = _add_light(on, line_image(CLEAN.height, CLEAN.width, part, CLEAN.amplitude, CLEAN.sigma_px))
            tracker.extract(on, off)
        found[every] = (tracker.refreshes, tracker.fallbacks)
    assert found[0] == (0, 0)  # the band answers every column: nothing looks beyond it
    assert found[4][0] == 1  # the periodic look saw the part outside the band: one full search


def _tracked_five(seed: int) -> tuple[StripeTracker, np.ndarray, np.ndarray, np.ndarray]:
    """A tracker that followed the first 5 pairs of a clean sweep, and the 6th pair with its truth."""
    seq = _sweep(6, seed)
    tracker = StripeTracker(full_every=0)
    for on, off, _, _ in seq[:5]:
        tracker.extract(on, off)
    on, off, truth, _ = seq[5]
    return tracker, on, off, truth


def _with_line(on: np.ndarray, centers: np.ndarray, amplitude: float = CLEAN.amplitude) -> np.ndarray:
    """``on`` with another laser line at ``centers`` (NaN: absent) added."""
    return _add_light(on, line_image(CLEAN.height, CLEAN.width, centers, amplitude, CLEAN.sigma_px))


def test_a_line_running_beside_ours_in_the_band_is_not_taken_for_it():
    # 9 px below ours, inside the band but beyond its flanks: the band keeps our line (the full
    # search, whose wide-line window holds both, would centre the two as one line between them)
    tracker, on, off, truth = _tracked_five(4)
    other = np.full(CLEAN.width, np.nan)
    other[100:300] = truth[100:300] + 9.0
    on = _with_line(on, other)
    s = tracker.extract(on, off)
    assert tracker.tracked == 5 and tracker.fallbacks == 0
    ok = np.isfinite(s.centers)
    assert np.abs(s.centers - truth)[ok].max() < 0.5  # never the other line, nor between the two
    assert ok[100:300].mean() > 0.97


def test_a_line_crossing_ours_sends_the_pair_to_the_full_search_which_flags_the_crossing():
    tracker, on, off, truth = _tracked_five(8)
    x = np.arange(CLEAN.width, dtype=np.float64)
    other = np.where(np.abs(x - 320) < 120, truth[320] + 0.6 * (x - 320), np.nan)
    on = _with_line(on, other, 1.2 * CLEAN.amplitude)
    pred = tracker.prediction()
    last_width = tracker._last_width.copy()
    s = tracker.extract(on, off)
    assert tracker.fallbacks == 1  # beside ours and meeting it: the competition test decides
    full = extract_stripe(on, off, prior=pred, prior_tol_px=tracker.band_px)
    # the full search's answer, but where the line is 1.3x wider than in the last pair (two
    # lines 3-6 px apart, measured as one that the other pulls): those columns compete and go to
    # the two-line fit, which parts them around the prediction, else no point
    differ = ~((s.centers == full.centers) | (np.isnan(s.centers) & np.isnan(full.centers)))
    assert 3 <= differ.sum() <= 12
    assert (full.width_px[differ] > 1.3 * last_width[differ]).any()
    parted = differ & s.valid
    assert (s.competing | parted)[differ].all() and parted.sum() >= 0.5 * differ.sum()
    assert np.abs(s.centers - truth)[parted].max() < 0.3
    close = np.abs(other - truth) <= 3.0
    assert close.sum() >= 8
    assert (s.competing | ~s.valid)[close].all()  # too close to part: no point
    ok = s.valid & ~close
    assert np.abs(s.centers - truth)[ok].max() < 3.0  # no point on the other line
    assert ok[np.isfinite(truth)].mean() > 0.8


def test_a_line_that_stays_4_px_from_ours_is_parted_or_gives_no_point_never_one_between():
    # another robot's line 4.5 px from ours over 200 columns (and crossing it at one end): the
    # two merge into one wide peak between them, along the whole run, so the widths along the
    # line hold no narrower reference; the last pair's width in each column does, and the
    # two-line fit parts them where the prediction says which is ours
    tracker, on, off, truth = _tracked_five(9)
    x = np.arange(CLEAN.width, dtype=np.float64)
    other = np.where((x >= 150) & (x < 350), truth + 4.5, np.nan)
    other[330:350] = truth[330:350] + np.linspace(4.5, -6.0, 20)  # and crosses it
    on = _with_line(on, other)
    s = tracker.extract(on, off)
    assert tracker.fallbacks == 1  # the band's widths say two lines: the full search, then the widths
    ok = s.valid
    assert np.abs(s.centers - truth)[ok].max() < 3.0  # no point between the two lines, nor on the other
    assert ok[160:320].mean() > 0.4  # parted where the fit is sure (0 of those columns before it)
    assert np.abs(s.centers - truth)[160:320][ok[160:320]].max() < 0.3  # ours, not between the two
    assert ok[np.isfinite(truth) & ~np.isfinite(other)].mean() > 0.95  # the rest of the line is kept


def test_a_glint_beside_the_line_costs_no_column():
    tracker, on, off, truth = _tracked_five(5)
    glint = np.zeros((CLEAN.height, CLEAN.width))
    r = round(truth[200]) + 8
    glint[r : r + 4, 198:202] = 180.0
    s = tracker.extract(_add_light(on, glint), off)
    assert tracker.tracked == 5 and tracker.fallbacks == 0
    assert np.isfinite(s.centers[190:210]).all()
    assert np.abs(s.centers - truth)[s.valid].max() < 0.5


def test_a_line_at_the_frame_edge_is_not_fitted_beyond_the_rows_searched():
    # the band is cut short by the frame's top: the line's maximum can lie on the edge of the
    # rows searched, where a 3-point fit would extrapolate
    case = StripeCase(noise=2.5, specks_per_column=0.0, glints=0, curve_px=3.0, base_row=12.0)
    rng = np.random.default_rng(6)
    seq = sweep_sequence(case, rng, n_pairs=8, step_px=-1.0)
    tracker = StripeTracker(full_every=0)
    for on, off, truth, _ in seq:
        s = tracker.extract(on, off)
        ok = np.isfinite(s.centers)
        assert np.abs(s.centers - truth)[ok].max() < 0.3  # (a fit beyond the rows: 0.73 px)
        assert ok[np.isfinite(truth)].mean() > 0.95
    assert tracker.tracked >= 2  # then the line leaves the frame: fewer columns, full searches


def test_the_band_reads_vertical_lines_without_transposing_and_agrees_with_rows():
    seq = _sweep(6, 7)
    across = StripeTracker()
    along = StripeTracker(StripeConfig(vertical=True))
    for on, off, _, _ in seq:
        a = across.extract(on, off)
        b = along.extract(np.ascontiguousarray(on.T), np.ascontiguousarray(off.T))
        assert b.axis == "rows"
        np.testing.assert_allclose(b.centers, a.centers, atol=1e-9, equal_nan=True)
    assert along.tracked == across.tracked == 5


def test_wide_lines_near_the_camera_are_followed_by_the_candidates_in_the_band():
    # FWHM ~19 px: the fast path answers none (a wide line fills its own band, which must not
    # read as a second line beside it), the candidates measure them in the band
    case = StripeCase(noise=2.5, specks_per_column=0.0, glints=0, curve_px=20.0, sigma_px=8.0)
    tracker = StripeTracker(full_every=0)
    err_t: list[np.ndarray] = []
    err_f: list[np.ndarray] = []
    for on, off, truth, _ in _sweep(8, 10, case):
        s = tracker.extract(on, off)
        f = extract_stripe(on, off)
        ok = np.isfinite(s.centers)
        assert ok[np.isfinite(truth)].mean() > 0.98
        err_t.append((s.centers - truth)[ok])
        err_f.append((f.centers - truth)[np.isfinite(f.centers)])
    assert tracker.tracked == 7
    rms_t = float(np.sqrt(np.mean(np.concatenate(err_t) ** 2)))
    rms_f = float(np.sqrt(np.mean(np.concatenate(err_f) ** 2)))
    assert rms_t <= rms_f + 0.01


def _first_pair(seed: int, second: str = "none") -> tuple:
    rng = np.random.default_rng(seed)
    return render_case(draw_case(rng, second=second, noise=3.0), rng)


@pytest.mark.parametrize("seed", range(6))
def test_a_sweeps_first_pair_is_answered_around_a_guess_as_well_as_in_full(seed):
    # generated cases: specks, glints, curves, widths and brightness drawn over the ranges
    on, off, truth, other = _first_pair(100 + seed)
    tracker = StripeTracker()
    s = tracker.extract(on, off)
    f = extract_stripe(on, off)
    assert (tracker.seeded, tracker.seed_misses) == (1, 0)
    got, full = score(s.centers, truth, other, s.competing), score(f.centers, truth, other, f.competing)
    assert got["false_points"] == 0
    assert got["found"] >= full["found"] - 0.005 * full["columns"]
    rms = math.sqrt(got["sq_err_px2"] / got["true_points"])
    assert rms <= math.sqrt(full["sq_err_px2"] / full["true_points"]) + 0.01


@pytest.mark.parametrize("second", ["crossing", "parallel"])
@pytest.mark.parametrize("seed", range(3))
def test_a_first_pair_with_a_second_line_is_searched_in_full(second, seed):
    # the guess cannot tell two lines apart: only the full search's competition may
    on, off, _, other = _first_pair(200 + seed, second)
    assert np.isfinite(other).sum() > 100
    tracker = StripeTracker()
    s = tracker.extract(on, off)
    f = extract_stripe(on, off)
    assert (tracker.seeded, tracker.seed_misses) == (0, 1)
    assert np.array_equal(s.centers, f.centers, equal_nan=True)
    assert np.array_equal(s.competing, f.competing)


def test_lines_that_jump_rise_steeply_or_wave_are_answered_as_well_as_in_full():
    # cases the seed was not drawn for: two surfaces, a steep ramp its neighbours do not agree
    # on (bridged), a line waving faster than the band can follow (searched in full)
    rng = np.random.default_rng(7)
    base = 240.0 + 15.0 * np.sin(np.linspace(0, 3, 640))
    jumped = base.copy()
    jumped[320:] -= 60.0
    steep = base.copy()
    steep[300:340] += 3.0 * np.arange(40)
    steep[340:] += 120.0
    waving = base.copy()
    waving[200:440] += 25.0 * np.sin(np.arange(240) * 2 * np.pi / 24.0)
    seeded = []
    for centers in (jumped, steep, waving):
        on, off, truth, other = render_case(CLEAN, rng, centers=centers)
        tracker = StripeTracker()
        s = tracker.extract(on, off)
        seeded.append(tracker.seeded)
        got = score(s.centers, truth, other, s.competing)
        full = score(extract_stripe(on, off).centers, truth, other)
        assert got["false_points"] == 0
        assert got["found"] >= full["found"] - 0.005 * full["columns"]
    assert seeded == [1, 1, 0]


def test_without_the_seed_the_first_pair_is_the_full_search():
    on, off, _, _ = _first_pair(101)
    tracker = StripeTracker(seed_first=False)
    s = tracker.extract(on, off)
    assert (tracker.seeded, tracker.seed_misses) == (0, 0)
    assert np.array_equal(s.centers, extract_stripe(on, off).centers, equal_nan=True)


def test_a_pair_with_no_line_is_found_empty_only_where_a_full_search_finds_none():
    rng = np.random.default_rng(11)
    no_line = np.full(640, np.nan)
    quiet = StripeCase(noise=0.5, specks_per_column=0.0, glints=0)  # a camera's difference, laser out of view
    for case, empty in ((quiet, 1), (StripeCase(noise=3.0, specks_per_column=0.05, glints=2), 0)):
        on, off, _, _ = render_case(case, rng, centers=no_line)
        tracker = StripeTracker()
        s = tracker.extract(on, off)
        f = extract_stripe(on, off)
        assert tracker.empty == empty and s.n_found == f.n_found == 0
        if empty:  # every column's peak bounds the smoothed one from above, below the threshold
            assert (s.peak < s.threshold).all() and (f.peak <= s.peak + 1e-3).all()
            assert not s.competing.any() and s.labels.max() == -1


def test_a_dim_line_is_never_taken_for_an_empty_pair():
    # a line whose peak lies just over the threshold: its pixels reach the empty margin
    rng = np.random.default_rng(12)
    for amplitude in (10.0, 12.0, 16.0):
        case = StripeCase(noise=0.5, specks_per_column=0.0, glints=0, amplitude=amplitude, sigma_px=1.5)
        on, off, truth, other = render_case(case, rng)
        tracker = StripeTracker()
        s = tracker.extract(on, off)
        f = extract_stripe(on, off)
        assert tracker.empty == 0
        assert score(s.centers, truth, other)["found"] >= score(f.centers, truth, other)["found"] - 3


def test_a_line_that_leaves_the_view_and_comes_back_is_followed_as_in_full():
    # pairs 3-5 hold no line (the laser points past the view), then it returns elsewhere
    rng = np.random.default_rng(13)
    quiet = StripeCase(noise=0.5, specks_per_column=0.0, glints=0, curve_px=20.0)
    base = 200.0 + 10.0 * np.sin(np.linspace(0, 4, 640))
    rows = [base + 1.5 * i for i in range(3)] + [np.full(640, np.nan)] * 3 + [base + 90.0 + 1.5 * i for i in range(3)]
    seeded, full = StripeTracker(), StripeTracker(seed_first=False)
    for centers in rows:
        on, off, truth, other = render_case(quiet, rng, centers=centers)
        s, f = seeded.extract(on, off), full.extract(on, off)
        got, ref = score(s.centers, truth, other), score(f.centers, truth, other)
        assert got["false_points"] == ref["false_points"] == 0
        assert got["found"] >= ref["found"] - 0.005 * max(ref["columns"], 1)
    # the first pair without the line still had a prediction (a fallback); the two after it none
    assert seeded.fallbacks == 1 and seeded.empty == 2 and seeded.seeded == 2  # the first pair, the return


@pytest.mark.parametrize("sigma_px", [3.0, 10.0])
def test_a_sweep_of_wide_lines_is_answered_from_the_band_as_well_as_in_full(sigma_px):
    # the 4 mm line near the camera is ~7 px wide, on a face close to it ~24: past the narrow fit
    # (and past the full search's first window), measured as the full search does
    wide = StripeCase(noise=2.5, specks_per_column=0.0, glints=0, curve_px=20.0, sigma_px=sigma_px, amplitude=120.0)
    tracker = StripeTracker()
    err_t, err_f = [], []
    for i, (on, off, truth, _) in enumerate(_sweep(8, 21, wide)):
        s = tracker.extract(on, off)
        f = extract_stripe(on, off)
        if i >= 2:  # the last pair measured the line wide: (almost) no column left to the candidates
            assert s.reexamined <= 0.05 * s.n_found
        err_t.append((s.centers - truth)[s.valid])
        err_f.append((f.centers - truth)[f.valid])
        assert s.n_found >= f.n_found - 3
    assert tracker.tracked == 7 and tracker.fallbacks == 0
    rms_t = float(np.sqrt(np.mean(np.concatenate(err_t) ** 2)))
    rms_f = float(np.sqrt(np.mean(np.concatenate(err_f) ** 2)))
    assert rms_t <= rms_f + 0.005


def test_a_line_that_moves_past_the_band_is_answered_from_the_guess_not_a_full_search():
    # a 30 px jump between two joint steps (a nearer surface over the whole view): the band finds
    # nothing, the guess holds the whole line; the pair after it is tracked again
    rng = np.random.default_rng(14)
    base = 220.0 + 12.0 * np.sin(np.linspace(0, 3, 640))
    rows = [base + 1.5 * i for i in range(4)] + [base + 36.0 + 1.5 * i for i in range(3)]
    tracker = StripeTracker()
    for centers in rows:
        on, off, truth, other = render_case(CLEAN, rng, centers=centers)
        s = tracker.extract(on, off)
        got = score(s.centers, truth, other)
        assert got["false_points"] == 0 and got["found"] >= 0.99 * got["columns"]
    # the pair after the jump predicts another (the step it knows): rescued too, then tracked
    assert (tracker.fallbacks, tracker.rescued) == (2, 2) and tracker.tracked == 4


def test_the_sweeps_second_pair_missed_without_a_step_does_not_force_a_third_full_search():
    # the line moves 11 px a pair from the start: the second pair's prediction (no step known yet)
    # misses it; the third pair's has the step and the band answers it
    rng = np.random.default_rng(15)
    base = 150.0 + 10.0 * np.sin(np.linspace(0, 3, 640))
    tracker = StripeTracker(seed_first=False)
    for i in range(5):
        on, off, _, _ = render_case(CLEAN, rng, centers=base + 11.0 * i)
        tracker.extract(on, off)
    assert tracker.fallbacks == 1 and tracker.tracked == 3


def test_on_only_frames_are_never_seeded_nor_banded():
    # without an OFF frame the line comes from the ON frame's colour contrast: the full search's alone
    on, _, _, _ = _first_pair(101)
    bgr = np.dstack([np.zeros_like(on), np.zeros_like(on), on])  # a red line on black: BGR
    tracker = StripeTracker()
    s = tracker.extract(bgr, None)
    assert np.array_equal(s.centers, extract_stripe(bgr, None).centers, equal_nan=True) and s.n_found > 600
    tracker.extract(bgr, None)
    assert (tracker.seeded, tracker.empty, tracker.seed_misses, tracker.tracked) == (0, 0, 0, 0)


@pytest.mark.parametrize("scene_name", ["arena", "corridor"])
def test_a_rendered_sweep_is_tracked_without_a_false_point_and_as_accurately_as_in_full(scene_name):
    # the simulator's frames: the 4 mm line 7-20 px wide near the camera, pairs without a line,
    # the line meeting a wall — what the drawn cases do not hold; the agent's 1 degree steps
    from triscan.sim_scenes.render import Renderer
    from triscan.sim_scenes.scene import load_scene

    scene = load_scene(scene_name)
    renderer = Renderer(scene, scene.robots[0].id, "rear", seed=1)
    tracker = StripeTracker()
    err_t, err_f, found_t, found_f = [], [], 0, 0
    for joint_deg in range(-30, 16):
        pair = renderer.render_pair(math.radians(joint_deg))
        truth = pair.truth.rows_px
        s = tracker.extract(pair.on, pair.off)
        f = extract_stripe(pair.on, pair.off)
        for st, errs in ((s, err_t), (f, err_f)):
            e = np.abs(st.centers - truth)[st.valid]
            assert not (e > 3.0).any()  # no false point
            errs.append(e)
        found_t += s.n_found
        found_f += f.n_found
    assert tracker.tracked > 10 and tracker.empty + tracker.rescued > 0  # the band, the guess, empty pairs
    # the tracker's merged-lines rule (a column 1.3x wider than in the last pair gives no point)
    # costs columns a single pair keeps where the line jumps onto a nearer surface or meets a wall
    # (docs/stripe.md): 2-4 % of the sweep's
    assert found_t >= 0.95 * found_f
    rms_t = float(np.sqrt(np.mean(np.concatenate(err_t) ** 2)))
    rms_f = float(np.sqrt(np.mean(np.concatenate(err_f) ** 2)))
    assert rms_t <= rms_f + 0.01
