"""``triscan-bench stripe``: stripe extraction speed and sub-pixel accuracy.

Measures, in the same run and on one core (``cv2.setNumThreads(1)``, single-threaded BLAS
asked for through the environment before numpy loads):

- profiles/s of :func:`triscan.agent.stripe.extract_stripe` on single-channel 640x480 uint8
  ON/OFF pairs, against a naive baseline written here (per column: argmax, then centre of
  mass over the whole thresholded column — the paper's approach);
- the sub-pixel RMS error of both against the known centres of synthetic stripes at a
  realistic noise level (and a few harder conditions);
- the real Ciclop pair (960x1280 BGR, vertical line): extraction time, with the colour
  channel extraction timed apart;
- the paper's pipeline (``tools/paper_pipeline.py``) on the same pairs, for reference;
- the hard cases of issue 14 (``robust``: specks, glints, a crossing or parallel line; one
  candidate per column against the default), again over ten other seeds (``robust_wide``), the
  sweep tracker (``tracking``) and the simulator's facing robots (``facing``).

The synthetic renderer :func:`render_pair` is also used by the tests.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from triscan.agent.stripe import Stripe, StripeConfig, StripeTracker, extract_stripe, select_channel  # noqa: E402
from triscan.agent.stripe_lookback import LookBack  # noqa: E402
from triscan.agent.sweep import SweepPlan  # noqa: E402
from triscan.protocol.cli import examples  # noqa: E402
from triscan.sim_scenes.facing import facing_pairs  # noqa: E402
from triscan.tools.realstripe import REALSTRIPE_DIR  # noqa: E402
from triscan.tools.shared_data import CICLOP_DIR as _CICLOP  # noqa: E402
from triscan.tools.stripe_cases import draw_case, render_case, score, sweep_sequence  # noqa: E402

#: the real pair from the Ciclop scanner (vertical line)
CICLOP_DIR = _CICLOP / "laser"
#: the figures of the real pair (None, with ``real_pair_missing`` saying why, where it is absent)
REAL_PAIR_KEYS = ("real_pair_ms", "real_colour_split_ms", "real_pair_bgr_ms", "real_baseline_ms", "real_found_rows")


@dataclass(frozen=True)
class SyntheticStripe:
    """Settings of a synthetic ON/OFF pair with a horizontal Gaussian laser line.

    Attributes
    ----------
    width, height : int
        Frame size, px.
    amplitude : float
        Peak of the laser's added light, grey levels (before pixel integration).
    sigma_px : float
        Gaussian sigma of the line profile, px (FWHM = 2.355 sigma).
    noise : float
        Sigma of the independent Gaussian noise of EACH frame, grey levels.
    ambient : float
        Mean ambient level, grey levels; a texture of ±``ambient / 3`` is added.
    curve_px : float
        Amplitude of the line's sinusoidal bend across the frame, px.
    """

    width: int = 640
    height: int = 480
    amplitude: float = 120.0
    sigma_px: float = 1.5
    noise: float = 2.0
    ambient: float = 60.0
    curve_px: float = 40.0


def _erf(x: np.ndarray) -> np.ndarray:
    """Error function of an array (``math.erf`` per element; the band is small)."""
    return np.vectorize(math.erf, otypes=[np.float64])(x)


def render_pair(
    spec: SyntheticStripe, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render an ON/OFF pair with a known sub-pixel line centre in every column.

    The line profile is a Gaussian integrated over each pixel (pixel ``r`` covers rows
    ``[r-0.5, r+0.5]``), added to a textured ambient; each frame gets its own noise and is
    clipped to [0, 255] and rounded, so bright lines saturate as a real sensor does.

    Parameters
    ----------
    spec : SyntheticStripe
        What to render.
    rng : numpy.random.Generator
        Source of the random centre offset, texture and noise.

    Returns
    -------
    on, off : np.ndarray
        (H, W) uint8 frames, grey levels.
    centers : np.ndarray
        (W,) float64 true line row per column, px.
    """
    w, h = spec.width, spec.height
    x = np.arange(w)
    phase = rng.uniform(0, 2 * np.pi)
    centers = (
        h * 0.5
        + rng.uniform(-0.5, 0.5)
        + spec.curve_px * np.sin(2 * np.pi * x / w * 1.3 + phase)
        + 0.01 * (x - w / 2)
    )
    rows = np.arange(h, dtype=np.float64)[:, None]
    band = np.abs(rows - centers[None, :]) < 8 * spec.sigma_px + 2
    s2 = math.sqrt(2.0) * spec.sigma_px
    laser = np.zeros((h, w))
    r, c = np.nonzero(band)
    lo = (r - 0.5 - centers[c]) / s2
    hi = (r + 0.5 - centers[c]) / s2
    # integral over the pixel of amplitude * exp(-(y - c)^2 / (2 sigma^2))
    laser[r, c] = spec.amplitude * spec.sigma_px * math.sqrt(math.pi / 2) * (_erf(hi) - _erf(lo))
    yy, xx = np.mgrid[0:h, 0:w]
    texture = spec.ambient * (
        1.0 + (np.sin(xx / 17.0) * np.cos(yy / 23.0) + 0.5 * np.sin((xx + yy) / 7.0)) / 4.5
    )
    off = texture + rng.normal(0.0, spec.noise, (h, w))
    on = texture + laser + rng.normal(0.0, spec.noise, (h, w))
    to8 = lambda a: np.clip(np.rint(a), 0, 255).astype(np.uint8)  # noqa: E731
    return to8(on), to8(off), centers


#: the naive baseline's fixed threshold, grey levels: ~7 sigma of the realistic difference
#: noise (a lower one lets noise pixels into the column's centre of mass)
NAIVE_THRESHOLD = 20.0


def naive_stripe(
    on: np.ndarray, off: np.ndarray, threshold: float = NAIVE_THRESHOLD
) -> np.ndarray:
    """The naive baseline: per column argmax, then centre of mass over the whole column.

    Parameters
    ----------
    on, off : np.ndarray
        (H, W) uint8 frames, grey levels.
    threshold : float
        Grey level below which difference pixels are ignored (and a column with a smaller
        maximum has no line).

    Returns
    -------
    np.ndarray
        (W,) float64 row of the line per column, px, NaN where no line.
    """
    diff = on.astype(np.float32) - off.astype(np.float32)
    peak = diff.max(axis=0)
    diff[diff < threshold] = 0.0
    rows = np.arange(diff.shape[0], dtype=np.float32)[:, None]
    mass = diff.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = (diff * rows).sum(axis=0) / mass
    return np.where(peak >= threshold, c, np.nan).astype(np.float64)


def rms_error(found: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """RMS of the found-minus-true centres where found, and the fraction found.

    Parameters
    ----------
    found, truth : np.ndarray
        (W,) float64, px; ``found`` NaN where no line.

    Returns
    -------
    rms_px : float
        Root mean square error, px (NaN if nothing was found).
    found_fraction : float
        Fraction of columns with a centre.
    """
    ok = np.isfinite(found)
    if not ok.any():
        return math.nan, 0.0
    return float(np.sqrt(np.mean((found[ok] - truth[ok]) ** 2))), float(ok.mean())


def _best_time_s(fn: Callable[[], object], min_total_s: float = 0.5, repeat: int = 7) -> float:
    """Best-of-``repeat`` mean CPU time of one call, s.

    CPU time of this process (``time.process_time``: all its threads, so a multi-threaded
    kernel is not flattered), not wall time: on a shared machine the wall clock also counts
    the time other processes held the core. The best repeat is the least disturbed one; each
    repeat runs enough calls to last about ``min_total_s / repeat``.
    """
    return _best_times_in_turns_s((fn,), min_total_s, repeat)[0]


def _best_times_in_turns_s(fns: Sequence[Callable[[], object]], min_total_s: float = 0.5,
                           repeat: int = 7) -> list[float]:
    """:func:`_best_time_s` of several functions, their repeats taken in turns (A B C A B C ...).

    Each is called twice first (warm-up, and the length of one call).

    A ratio of two such times then compares runs from the same stretches of the machine's
    speed, which drifts on a shared machine between one function's repeats and the next's.
    """
    clock = time.process_time
    numbers = []
    for fn in fns:
        fn()
        t0 = time.perf_counter()
        fn()
        one = max(time.perf_counter() - t0, 1e-6)
        numbers.append(max(1, int(min_total_s / repeat / one)))
    best = [math.inf] * len(fns)
    for _ in range(repeat):
        for i, (fn, number) in enumerate(zip(fns, numbers, strict=True)):
            t0 = clock()
            for _ in range(number):
                fn()
            best[i] = min(best[i], (clock() - t0) / number)
    return best


#: accuracy conditions: name -> spec; "realistic" is the headline figure
CONDITIONS: dict[str, SyntheticStripe] = {
    "realistic": SyntheticStripe(),
    "narrow": SyntheticStripe(sigma_px=0.8),
    "wide": SyntheticStripe(sigma_px=3.0),
    "noisy": SyntheticStripe(noise=5.0, amplitude=80.0),
    "dim": SyntheticStripe(amplitude=30.0),
    "saturated": SyntheticStripe(amplitude=400.0, ambient=80.0),
}


def accuracy(
    extractor: Callable[[np.ndarray, np.ndarray], np.ndarray],
    spec: SyntheticStripe,
    n_pairs: int = 8,
    seed: int = 1,
) -> tuple[float, float]:
    """RMS error, px, and found fraction of an extractor over ``n_pairs`` synthetic pairs."""
    rng = np.random.default_rng(seed)
    errs: list[np.ndarray] = []
    found = 0
    total = 0
    for _ in range(n_pairs):
        on, off, truth = render_pair(spec, rng)
        c = extractor(on, off)
        ok = np.isfinite(c)
        errs.append(c[ok] - truth[ok])
        found += int(ok.sum())
        total += c.size
    e = np.concatenate(errs)
    return (float(np.sqrt(np.mean(e**2))) if e.size else math.nan), found / total


def run(n_pairs: int = 8, time_s: float = 0.5) -> dict[str, object]:
    """Run the whole benchmark and return its figures (see the module docstring).

    Parameters
    ----------
    n_pairs : int
        Synthetic pairs per accuracy condition.
    time_s : float
        Seconds spent on each timing (best of 7 repeats).
    """
    timed = lambda fn: _best_time_s(fn, time_s)  # noqa: E731
    from triscan.tools.paper_pipeline import paper_stripe

    cv2.setNumThreads(1)
    cfg = StripeConfig()
    ours = lambda a, b: extract_stripe(a, b, cfg).centers  # noqa: E731
    paper = lambda a, b: paper_stripe(a, b).centers  # noqa: E731
    rng = np.random.default_rng(0)
    on, off, _ = render_pair(SyntheticStripe(), rng)
    t_ours = timed(lambda: extract_stripe(on, off, cfg))
    t_naive = timed(lambda: naive_stripe(on, off))
    t_paper = timed(lambda: paper_stripe(on, off))
    on_bgr, off_bgr = cv2.merge([on, on, on]), cv2.merge([off, off, off])
    t_split = timed(lambda: (select_channel(on_bgr, "red"), select_channel(off_bgr, "red")))

    acc: dict[str, dict[str, float]] = {}
    for name, spec in CONDITIONS.items():
        row: dict[str, float] = {}
        for label, fn in (("ours", ours), ("baseline", naive_stripe), ("paper", paper)):
            rms, frac = accuracy(fn, spec, n_pairs=n_pairs)
            row[f"{label}_rms_px"] = rms
            row[f"{label}_found"] = frac
        acc[name] = row
    methods: dict[str, float] = {}
    for method in ("gauss", "parabola", "com"):
        mcfg = StripeConfig(method=method)
        fn = lambda a, b, c=mcfg: extract_stripe(a, b, c).centers  # noqa: E731
        methods[method] = accuracy(fn, CONDITIONS["realistic"], n_pairs=n_pairs)[0]

    result: dict[str, object] = {
        "frame": "640x480 uint8 single channel",
        "clock": "process CPU time, best of 7, cv2 threads 1",
        "pair_us": t_ours * 1e6,
        "profiles_per_s": 1.0 / t_ours,
        "baseline_pair_us": t_naive * 1e6,
        "baseline_profiles_per_s": 1.0 / t_naive,
        "speedup": t_naive / t_ours,
        "paper_profiles_per_s": 1.0 / t_paper,
        "colour_split_us": t_split * 1e6,
        "rms_px": acc["realistic"]["ours_rms_px"],
        "baseline_rms_px": acc["realistic"]["baseline_rms_px"],
        "paper_rms_px": acc["realistic"]["paper_rms_px"],
        "realistic": CONDITIONS["realistic"].__dict__,
        "conditions": acc,
        "methods_rms_px": methods,
    }
    on_path, off_path = CICLOP_DIR / "laser_on.png", CICLOP_DIR / "laser_off.png"
    if on_path.exists() and off_path.exists():
        con, coff = cv2.imread(str(on_path)), cv2.imread(str(off_path))
        vcfg = StripeConfig(vertical=True)
        ron, roff = select_channel(con, "red"), select_channel(coff, "red")
        result["real_pair_ms"] = timed(lambda: extract_stripe(ron, roff, vcfg)) * 1e3
        result["real_colour_split_ms"] = timed(
            lambda: (select_channel(con, "red"), select_channel(coff, "red"))
        ) * 1e3
        result["real_pair_bgr_ms"] = timed(lambda: extract_stripe(con, coff, vcfg)) * 1e3
        rb_on, rb_off = cv2.transpose(ron), cv2.transpose(roff)
        result["real_baseline_ms"] = timed(lambda: naive_stripe(rb_on, rb_off)) * 1e3
        result["real_found_rows"] = int(np.isfinite(extract_stripe(ron, roff, vcfg).centers).sum())
    else:  # a clone without shared/ beside it: the keys stay, saying these figures were not measured
        result.update(dict.fromkeys(REAL_PAIR_KEYS))
        result["real_pair_missing"] = f"not measured: the real Ciclop pair is not in {CICLOP_DIR} " \
                                      "(shared/ beside the repository, or $TRISCAN_SHARED)"
    if REALSTRIPE_DIR.is_dir():  # the eight real frames of other scanners, and the ON-only cost
        result["realstripe"] = _realstripe(timed)
    else:
        result["realstripe"] = f"not measured: the real frames of other scanners are not in {REALSTRIPE_DIR}"
    result["robust"] = robust(n_cases=max(4, n_pairs))
    # the same over ten other seeds: rules fitted to the headline's eight pairs would show here
    result["robust_wide"] = robust(n_cases=max(4, n_pairs), seeds=WIDE_SEEDS)
    tracked = tracking(time_s=time_s)
    result["tracking"] = tracked
    result["tracked_profiles_per_s"] = tracked["tracked_profiles_per_s"]
    result["tracked_rms_px"] = tracked["tracked_rms_px"]
    result["tracked_speedup"] = float(tracked["tracked_profiles_per_s"]) / float(  # type: ignore[arg-type]
        tracked["baseline_profiles_per_s"]  # type: ignore[arg-type]
    )
    result["tracked_speedup_default_sweep"] = tracked["default_sweep_speedup"]
    result["tracked_speedup_other_cases_min"] = min(tracked["other_case_speedups"])  # type: ignore[call-overload]
    result["sim_sweeps"] = sims = sim_sweeps(time_s=time_s)
    result["tracked_speedup_sim_sweeps_min"] = min(float(v["speedup"]) for v in sims.values())  # type: ignore[index]
    result["facing"] = facing()
    return result


#: the hard cases' noise for the headline figures, grey levels per frame (the issue's goal)
ROBUST_NOISE = 3.0


def _add(tot: dict[str, float], sc: dict[str, float]) -> None:
    for k, v in sc.items():
        tot[k] = tot.get(k, 0.0) + v


def _figures(tot: dict[str, float], competing: float, pairs: int) -> dict[str, float]:
    return {
        "coverage": tot["found"] / max(tot["columns"], 1.0),
        "rms_px": math.sqrt(tot["sq_err_px2"] / tot["true_points"]) if tot["true_points"] else math.nan,
        "false_points": tot["false_points"],
        "competing_per_pair": competing / pairs,
        "close_columns": tot["close_columns"],
        "close_flagged": tot["close_flagged"],
    }


#: seeds of the wider set of hard cases (``robust_wide``): none of the headline's, nor the tests'
WIDE_SEEDS = tuple(range(100, 110))


def robust(n_cases: int = 8, seed: int = 7, seeds: Sequence[int] | None = None
           ) -> dict[str, dict[str, dict[str, float]]]:
    """Specks, glints and a second line (``tools/stripe_cases.py``), before and after.

    "before" is one candidate per column (``candidates=1``: the brightest peak, what the
    extractor did until issue 14); "after" the default. Noise sigma 3 grey levels per frame,
    the rest drawn from the issue's ranges; every kind sees the same frames in both.

    Returns
    -------
    dict
        kind (``none``, ``crossing``, ``parallel``) -> ``before``/``after`` -> coverage of
        the columns where our line is (and no other within 3 px), RMS px of the true
        points, false points (> 3 px from our line), competing columns per pair, and the
        columns with two lines within 3 px and how many of them gave no point.
    """
    out: dict[str, dict[str, dict[str, float]]] = {}
    for kind in ("none", "crossing", "parallel"):
        frames = []
        for one in (seed,) if seeds is None else seeds:
            rng = np.random.default_rng(one)
            frames += [render_case(draw_case(rng, second=kind, noise=ROBUST_NOISE), rng) for _ in range(n_cases)]
        row: dict[str, dict[str, float]] = {}
        for label, cfg in (("before", StripeConfig(candidates=1)), ("after", StripeConfig())):
            tot: dict[str, float] = {}
            competing = 0.0
            for on, off, truth, other in frames:
                s = extract_stripe(on, off, cfg)
                _add(tot, score(s.centers, truth, other, s.competing))
                competing += s.n_competing
            row[label] = _figures(tot, competing, len(frames))
        out[kind] = row
    return out


#: seeds of the other lines whose sweeps the tracker's speed-up is also timed on (``tracking``)
OTHER_TRACKING_SEEDS = (21, 22, 23, 24, 25)


def _track_sweep(tracker: StripeTracker, pairs: Sequence[tuple[np.ndarray, ...]]) -> None:
    """One sweep's pairs (ON, OFF first in each) through the tracker, as the agent sweeps: the look-back too."""
    tracker.reset()
    look: LookBack[None] = LookBack(tracker)
    for on, off, *_ in pairs:
        look.push(on, off, None)
    look.flush()


def _naive_sweep(pairs: Sequence[tuple[np.ndarray, ...]]) -> None:
    """One sweep's pairs through the naive baseline."""
    for on, off, *_ in pairs:
        naive_stripe(on, off)


def tracking(time_s: float = 0.5, seed: int = 3, n_pairs: int = 24) -> dict[str, object]:
    """Sweep sequences: the tracker against the full-frame search and the naive baseline.

    Three sweeps of ``n_pairs`` pairs at noise sigma 3: specks and glints only, and with
    another robot's crossing or parallel line in about half of the pairs. Speed is timed
    on the first (the usual sweep), accuracy summed over all three; the speed also on a sweep
    of the agent's default length (:class:`~triscan.agent.sweep.SweepPlan`: −30° … +30° in 1°
    steps, 61 pairs), tracker and baseline in turns — a sweep's first pair has no prediction
    (answered from a band around a cheap guess where that guess holds the whole line, else
    searched in full: ``first_seeded``), so the tracker's rate grows with the sweep's length;
    and the speed-up on sweeps of five other drawn lines (``other_case_speedups``, seeds
    :data:`OTHER_TRACKING_SEEDS`, ``other_case_first_seeded``); the tracker's counts of
    pairs it answered from the band, fell back on, and searched in full because the look at the
    whole frame every ``full_every`` pairs found a line part outside the band are reported. The
    pairs go through :class:`~triscan.agent.stripe_lookback.LookBack` as in the agent's sweeps
    (``held``: pairs held for a later one to decide, ``decided_later``: the columns it decided).
    """
    rng = np.random.default_rng(seed)
    cases, seqs = {}, {}
    for kind in ("none", "crossing", "parallel"):
        cases[kind] = draw_case(rng, second=kind, noise=ROBUST_NOISE)
        seqs[kind] = sweep_sequence(cases[kind], rng, n_pairs=n_pairs)
    clean = seqs["none"]
    # the first sweep's case (its line's width, brightness, specks) on a new curve, drawn after the
    # three above so that theirs stay the pairs they were
    default_pairs = len(SweepPlan().angles_rad())
    long_sweep = sweep_sequence(cases["none"], rng, n_pairs=default_pairs)
    tracker = StripeTracker()
    run_tracker = partial(_track_sweep, tracker)

    def run_full() -> None:
        for on, off, _, _ in clean:
            extract_stripe(on, off)

    # in turns: the speed-up is a ratio, and the machine's speed drifts (x2.5-3.9 in runs of one day
    # when each was timed apart)
    t_tracked, t_full, t_naive = (t / n_pairs for t in _best_times_in_turns_s(
        (partial(run_tracker, clean), run_full, partial(_naive_sweep, clean)), time_s))

    t_long, t_naive_long = (t / default_pairs for t in _best_times_in_turns_s(
        (partial(run_tracker, long_sweep), partial(_naive_sweep, long_sweep)), time_s))
    # the same speed-up on sweeps of other drawn lines (widths, brightness, specks, curves): one
    # case's ratio is no figure of the tracker (a wider line's band costs more, its ratio was x2.0)
    other_speedups: list[float] = []
    other_seeded: list[bool] = []  # whether each sweep's first pair was answered from the seed's band
    for case_seed in OTHER_TRACKING_SEEDS:
        crng = np.random.default_rng(case_seed)
        other = sweep_sequence(draw_case(crng, second="none", noise=ROBUST_NOISE), crng, n_pairs=n_pairs)
        t_o, t_n = _best_times_in_turns_s((partial(run_tracker, other), partial(_naive_sweep, other)), time_s)
        other_speedups.append(t_n / t_o)
        tracker.reset()
        seeds_before = tracker.seeded
        tracker.extract(other[0][0], other[0][1])
        other_seeded.append(tracker.seeded > seeds_before)
    per_kind: dict[str, dict[str, object]] = {}
    for kind, seq in seqs.items():
        tr = StripeTracker()
        look: LookBack[int] = LookBack(tr)
        tot_t: dict[str, float] = {}
        tot_f: dict[str, float] = {}
        comp_t = comp_f = 0.0
        done: list[tuple[Stripe, int]] = []
        for i, (on, off, truth, other) in enumerate(seq):
            done += look.push(on, off, i)[1]
            sf = extract_stripe(on, off)
            _add(tot_f, score(sf.centers, truth, other, sf.competing))
            comp_f += sf.n_competing
        for st, i in done + look.flush():
            _add(tot_t, score(st.centers, seq[i][2], seq[i][3], st.competing))
            comp_t += st.n_competing
        per_kind[kind] = {
            "tracked": _figures(tot_t, comp_t, len(seq)),
            "full": _figures(tot_f, comp_f, len(seq)),
            "pairs": tr.pairs, "band": tr.tracked, "fallbacks": tr.fallbacks, "refreshes": tr.refreshes,
            "first_seeded": bool(tr.seeded),
            "held": look.held_pairs, "decided_later": look.decided_columns,
        }
    none_t = per_kind["none"]["tracked"]
    assert isinstance(none_t, dict)
    return {
        "tracked_profiles_per_s": 1.0 / t_tracked,
        "full_profiles_per_s": 1.0 / t_full,
        "baseline_profiles_per_s": 1.0 / t_naive,
        "tracked_rms_px": none_t["rms_px"],
        "default_sweep_pairs": default_pairs,
        "default_sweep_tracked_profiles_per_s": 1.0 / t_long,
        "default_sweep_baseline_profiles_per_s": 1.0 / t_naive_long,
        "default_sweep_speedup": t_naive_long / t_long,
        "other_case_seeds": list(OTHER_TRACKING_SEEDS),
        "other_case_speedups": other_speedups,
        "other_case_first_seeded": other_seeded,
        "kinds": per_kind,
    }


#: shipped scenes whose first robot's rear sweep the tracker is also timed on (rendered frames:
#: the lines there are as wide as the 4 mm laser makes them, not the drawn cases' 2-5 px)
SIM_SWEEP_SCENES = ("arena", "corridor", "floor_hole")


def sim_sweeps(time_s: float = 0.5, scenes: Sequence[str] = SIM_SWEEP_SCENES) -> dict[str, object]:
    """The tracker against the naive baseline on the simulator's own sweeps.

    Each scene's first robot sweeps its rear scanner over the agent's default plan
    (:class:`~triscan.agent.sweep.SweepPlan`, 61 pairs; frames rendered by
    :class:`~triscan.sim_scenes.render.Renderer`, seed 1), tracker (through the look-back, as
    the agent sweeps) and baseline timed in turns. Per scene: both rates and their ratio, and
    how the tracker answered the pairs — from the band, falling back, or with no prediction
    (the first pair, or the line absent or too short in the pair before), and of those how many
    were seeded, found empty, or searched in full (``seed_misses``); ``rescued``: fallbacks the
    guess's band answered instead of a full search — and the
    median FWHM of the line's columns (the band's fast path answers lines up to
    ``wide_width_px``; wider ones go through the candidate search column by column).
    """
    from triscan.sim_scenes.render import Renderer
    from triscan.sim_scenes.scene import load_scene

    angles = SweepPlan().angles_rad()
    out: dict[str, object] = {}
    for name in scenes:
        scene = load_scene(name)
        renderer = Renderer(scene, scene.robots[0].id, "rear", seed=1)
        pairs: list[tuple[np.ndarray, ...]] = [(p.on, p.off) for p in (renderer.render_pair(float(a)) for a in angles)]
        t_t, t_n = (t / len(pairs) for t in _best_times_in_turns_s(
            (partial(_track_sweep, StripeTracker(), pairs), partial(_naive_sweep, pairs)), time_s))
        counted = StripeTracker()
        widths = []
        for on, off in pairs:
            st = counted.extract(on, off)
            widths.append(st.width_px[st.valid])
        predicted = counted.tracked + counted.fallbacks + counted.refreshes
        all_widths = np.concatenate(widths) if widths else np.zeros(0)
        out[name] = {
            "pairs": len(pairs),
            "tracked_profiles_per_s": 1.0 / t_t,
            "baseline_profiles_per_s": 1.0 / t_n,
            "speedup": t_n / t_t,
            "band": counted.tracked, "fallbacks": counted.fallbacks, "refreshes": counted.refreshes,
            "no_prediction": counted.pairs - predicted, "seeded": counted.seeded, "empty": counted.empty,
            "seed_misses": counted.seed_misses, "rescued": counted.rescued,
            "line_fwhm_px_median": float(np.median(all_widths)) if all_widths.size else math.nan,
        }
    return out


def facing(seed: int = 0) -> dict[str, float]:
    """The simulator's two facing robots: false points and coverage of robot A's line.

    Summed over the pairs where B's line survives A's subtraction (B on in A's ON frame and
    off in its OFF frame), single pairs against the tracker through the sweep (and the
    look-back, as the agent sweeps).
    """
    fp = facing_pairs(seed=seed)
    look: LookBack[int] = LookBack(StripeTracker())
    final: dict[int, Stripe] = {}
    for i, pair in enumerate(fp.pairs):
        final.update((j, st) for st, j in look.push(pair.on, pair.off, i)[1])
    final.update((j, st) for st, j in look.flush())
    out = {"pairs_with_other_line": 0.0, "single_false_points": 0.0, "tracked_false_points": 0.0,
           "single_coverage": 0.0, "tracked_coverage": 0.0}
    cols = 0.0
    for i, pair in enumerate(fp.pairs):
        single = extract_stripe(pair.on, pair.off)
        tracked = final[i]
        on_on, on_off = fp.b_on[i]
        if not (on_on and not on_off):
            continue
        ok = np.isfinite(pair.truth.rows_px)
        out["pairs_with_other_line"] += 1
        out["single_false_points"] += float(fp.false_line_points(i, single.centers).sum())
        out["tracked_false_points"] += float(fp.false_line_points(i, tracked.centers).sum())
        out["single_coverage"] += float(np.isfinite(single.centers[ok]).sum())
        out["tracked_coverage"] += float(np.isfinite(tracked.centers[ok]).sum())
        cols += float(ok.sum())
    for k in ("single_coverage", "tracked_coverage"):
        out[k] = out[k] / cols if cols else math.nan
    return out


def _realstripe(timed: Callable[[Callable[[], object]], float]) -> dict[str, object]:
    """The real frames scored now and before, and the cost of an ON-only 640x480 frame."""
    from triscan.agent.stripe_signal import line_signal
    from triscan.tools.realstripe import CASES, MAX_WIDTH_PX, evaluate

    floor = next(c for c in CASES if c.name.endswith("img0040"))  # a 640x480 BGR robot frame
    on = cv2.imread(str(floor.on_path(REALSTRIPE_DIR)), cv2.IMREAD_COLOR)
    cfg = StripeConfig(max_width_px=MAX_WIDTH_PX)
    return {
        "frames": evaluate(REALSTRIPE_DIR),
        "on_only_signal_us": timed(lambda: line_signal(on, None, max_width_px=MAX_WIDTH_PX)) * 1e6,
        "on_only_frame_us": timed(lambda: extract_stripe(on, None, cfg)) * 1e6,
    }


def _print_human(r: dict[str, object]) -> None:
    print(f"stripe extraction, {r['frame']}, one core")
    print(
        f"  ours     {r['pair_us']:8.1f} us/pair  {r['profiles_per_s']:8.0f} profiles/s  "
        f"RMS {r['rms_px']:.4f} px"
    )
    print(
        f"  baseline {r['baseline_pair_us']:8.1f} us/pair  "
        f"{r['baseline_profiles_per_s']:8.0f} profiles/s  RMS {r['baseline_rms_px']:.4f} px"
        "  (argmax + centre of mass over the column)"
    )
    print(f"  speed-up {r['speedup']:.1f}x; paper pipeline {r['paper_profiles_per_s']:.0f} profiles/s,"
          f" RMS {r['paper_rms_px']:.4f} px")
    print(f"  a BGR camera adds {r['colour_split_us']:.1f} us/pair for the red channel split"
          " (timed apart)")
    print("  RMS px (found fraction) per condition:   ours          baseline       paper")
    conds = r["conditions"]
    assert isinstance(conds, dict)
    for name, row in conds.items():
        print(
            f"    {name:<10} {row['ours_rms_px']:10.4f} ({row['ours_found']:.2f})"
            f" {row['baseline_rms_px']:10.4f} ({row['baseline_found']:.2f})"
            f" {row['paper_rms_px']:10.4f} ({row['paper_found']:.2f})"
        )
    methods = r["methods_rms_px"]
    assert isinstance(methods, dict)
    print("  sub-pixel method at realistic noise: "
          + ", ".join(f"{k} {v:.4f} px" for k, v in methods.items()))
    if r.get("real_pair_ms") is None:
        print(f"  real Ciclop pair: {r.get('real_pair_missing', 'not measured')}")
    else:
        print(
            f"  real Ciclop pair 960x1280: {r['real_pair_ms']:.2f} ms red channel, "
            f"+{r['real_colour_split_ms']:.2f} ms channel split (BGR in: "
            f"{r['real_pair_bgr_ms']:.2f} ms); baseline {r['real_baseline_ms']:.2f} ms; "
            f"{r['real_found_rows']} rows with a line"
        )
    rob = r["robust"]
    assert isinstance(rob, dict)
    print(f"  hard cases (noise {ROBUST_NOISE:g} grey, specks, glints; tools/stripe_cases.py), "
          "one candidate per column -> default:")
    for kind, row in rob.items():
        b, a = row["before"], row["after"]
        print(f"    {kind:<9} coverage {b['coverage']:.3f} -> {a['coverage']:.3f}   RMS {b['rms_px']:.3f} -> "
              f"{a['rms_px']:.3f} px   false points {b['false_points']:.0f} -> {a['false_points']:.0f}   "
              f"competing {a['competing_per_pair']:.0f}/pair   lines within 3 px: "
              f"{a['close_flagged']:.0f}/{a['close_columns']:.0f} columns without a point")
    wide = r["robust_wide"]
    assert isinstance(wide, dict)
    head = f"  the same over seeds {WIDE_SEEDS[0]}-{WIDE_SEEDS[-1]} ({len(WIDE_SEEDS)} x the pairs per kind): "
    print(head + "; ".join(
        f"{kind} false points {row['before']['false_points']:.0f} -> {row['after']['false_points']:.0f}, coverage "
        f"{row['after']['coverage']:.3f}, RMS {row['after']['rms_px']:.3f} px, within 3 px "
        f"{row['after']['close_flagged']:.0f}/{row['after']['close_columns']:.0f}" for kind, row in wide.items()))
    tr = r["tracking"]
    assert isinstance(tr, dict)
    print(f"  sweep tracking: {tr['tracked_profiles_per_s']:.0f} profiles/s tracked, "
          f"{tr['full_profiles_per_s']:.0f} full frame, {tr['baseline_profiles_per_s']:.0f} baseline "
          f"(x{r['tracked_speedup']:.2f} of the baseline); RMS {tr['tracked_rms_px']:.4f} px; on a sweep of the "
          f"agent's default {tr['default_sweep_pairs']} pairs {tr['default_sweep_tracked_profiles_per_s']:.0f} "
          f"against {tr['default_sweep_baseline_profiles_per_s']:.0f} profiles/s "
          f"(x{r['tracked_speedup_default_sweep']:.2f}); on {len(tr['other_case_speedups'])} other lines' sweeps "
          f"x{', x'.join(f'{v:.2f}' for v in tr['other_case_speedups'])}")
    for kind, row in tr["kinds"].items():
        t, f = row["tracked"], row["full"]
        first = "seeded" if row["first_seeded"] else "in full"
        print(f"    {kind:<9} band {row['band']}/{row['pairs']} pairs (first {first}), fallbacks {row['fallbacks']}, "
              f"refreshes {row['refreshes']}, held {row['held']} ({row['decided_later']} columns decided by a "
              f"later pair); coverage {t['coverage']:.3f} (full {f['coverage']:.3f}), "
              f"false {t['false_points']:.0f} (full {f['false_points']:.0f}), RMS {t['rms_px']:.3f} px")
    sims = r["sim_sweeps"]
    assert isinstance(sims, dict)
    for name, row in sims.items():
        print(f"    simulator sweep {name:<10} tracked {row['tracked_profiles_per_s']:6.0f} profiles/s, baseline "
              f"{row['baseline_profiles_per_s']:6.0f} (x{row['speedup']:.2f}); {row['pairs']} pairs: "
              f"band {row['band']}, fallbacks {row['fallbacks']}, refreshes {row['refreshes']}, "
              f"no prediction {row['no_prediction']} (seeded {row['seeded']}, empty {row['empty']}, "
              f"in full {row['seed_misses']}), fallbacks rescued by the guess {row['rescued']}; "
              f"line FWHM {row['line_fwhm_px_median']:.1f} px (median)")
    fc = r["facing"]
    assert isinstance(fc, dict)
    print(f"  facing robots ({fc['pairs_with_other_line']:.0f} pairs with B's line): coverage single "
          f"{fc['single_coverage']:.3f}, tracked {fc['tracked_coverage']:.3f}; false points single "
          f"{fc['single_false_points']:.0f}, tracked {fc['tracked_false_points']:.0f}")
    real = r.get("realstripe")
    if isinstance(real, str):
        print(f"  real frames of other scanners: {real}")
    if isinstance(real, dict):
        print(f"  real frames of other scanners (ON only: {real['on_only_frame_us']:.0f} us per 640x480 "
              f"BGR frame, {real['on_only_signal_us']:.0f} us of it the signal); coverage, median, p90 px:")
        for f in real["frames"]:
            now, old = f["now"], f["before"]
            print(f"    {f['name']:<30} {now['coverage']:.3f} {now['median_px']:.2f} {now['p90_px']:.2f}"
                  f"   (before {old['coverage']:.3f} {old['median_px']:.2f} {old['p90_px']:.2f})")


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``triscan-bench stripe``."""
    parser = argparse.ArgumentParser(
        prog="triscan-bench stripe",
        description="Stripe extraction: profiles/s (one core) and sub-pixel RMS (px) against "
        "a naive argmax + centre-of-mass baseline measured in the same run.",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--pairs", type=int, default=8, help="synthetic pairs per accuracy condition (default 8)"
    )
    parser.add_argument(
        "--time-s", type=float, default=0.5,
        help="seconds spent on each timing, best of 7 repeats (default 0.5)",
    )
    examples(parser, "triscan-bench stripe --pairs 4 --json")
    args = parser.parse_args(argv)
    result = run(n_pairs=args.pairs, time_s=args.time_s)
    if args.json:
        print(json.dumps(result))
    else:
        _print_human(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
