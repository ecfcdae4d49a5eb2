"""The tracker's band, compiled: one pass per column over the rows where the line is expected.

:class:`triscan.agent.stripe.StripeTracker` answers most columns of a sweep's pairs from a
band of rows around the predicted line. In numpy that pass is some 60 whole-array calls on
640-element rows, each costing more in its call than in its arithmetic; here it is one
loop per column, compiled by Numba (``cache=True``: compiled once per machine, loaded from
the cache afterwards). Pure maths: arrays in, arrays out.

The functions mirror, column by column, what the numpy code they replace computed (the
prediction of :meth:`StripeTracker.prediction`, the band's gather, the fast path and the
crowded test) or add to it (the guess a sweep's first pair is banded around: :func:`seed_rows`,
:func:`seed_agree`); ``tests/test_stripe_band.py`` compares them with plain numpy written apart.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def predict(last: np.ndarray, before: np.ndarray, has_before: bool, reach: int) -> np.ndarray:
    """(L,) float64 where the line is expected next, px, NaN where unknown.

    The last centres moved on by their last per-column step (the mean step of the columns
    that have one where a column has none); columns without a centre take the linear
    interpolation of their neighbours' predictions, only within ``reach`` columns of a
    column with one (across a long gap the line may be anywhere); beyond the first and last
    such column the end value is held (as ``np.interp``).

    Parameters
    ----------
    last, before : np.ndarray
        (L,) float64 centres of the last pair and of the one before it, px (NaN: none).
    has_before : bool
        Whether ``before`` holds a pair (else the prediction is ``last`` itself).
    reach : int
        Columns a known column's prediction reaches across a gap.
    """
    n = last.size
    if before.size != n or reach < 0:
        raise ValueError("predict: expected last and before of one size and reach >= 0")
    pred = np.empty(n)
    n_step = 0
    step_sum = 0.0
    if has_before:
        for i in range(n):
            s = last[i] - before[i]
            if not math.isnan(s):
                n_step += 1
                step_sum += s
    mean_step = step_sum / n_step if n_step else 0.0
    n_known = 0
    for i in range(n):
        v = last[i]
        if math.isnan(v):
            pred[i] = math.nan
            continue
        n_known += 1
        if has_before and n_step:
            s = v - before[i]
            pred[i] = v + (s if not math.isnan(s) else mean_step)
        else:
            pred[i] = v
    if n_known == n or n_known == 0:
        return pred
    # gaps: interpolate between the known neighbours, held beyond the ends, within reach only
    prev = -1
    for i in range(n):
        if math.isnan(last[i]):
            continue
        if prev < 0:
            for j in range(i):
                pred[j] = pred[i] if i - j <= reach else math.nan
        else:
            gap = i - prev
            for j in range(prev + 1, i):
                if j - prev <= reach or i - j <= reach:
                    t = (j - prev) / gap
                    pred[j] = pred[prev] + t * (pred[i] - pred[prev])
        prev = i
    for j in range(prev + 1, n):
        pred[j] = pred[prev] if j - prev <= reach else math.nan
    return pred


@njit(cache=True, nogil=True)
def band_fast(
    on: np.ndarray, off: np.ndarray, prof_step: int, line_step: int, n_prof: int,
    pred: np.ndarray, width_limit: np.ndarray, exclude: np.ndarray, kernel: np.ndarray,
    half: int, lo: int, hi: int, reach: int,
    threshold: float, min_width_px: float, wide_width_px: float, competing_px: float,
    smooth_sigma_px: float, saturation_level: int, fwhm_per_sigma: float, wide_reach: int = 0,
    wide_limit: np.ndarray | None = None, wide_reach_2: int = 0,
) -> tuple[np.ndarray, ...]:
    """The fast path of every column of a band around ``pred``.

    Per column: the band of ``2·half + 1`` rows centred on the prediction (row 0 where it
    is NaN; clipped to the frame), its ON − OFF difference saturating at 0, smoothed along
    the rows with ``kernel`` (the band's end rows repeated), the smoothed maximum within
    band rows ``lo .. hi - 1``, the 3-point log-parabola centre and the FWHM with the
    smoothing removed. A column is *good* (answered) when it is *bright* (smoothed peak ≥ ``threshold``), its FWHM
    lies in ``[min_width_px, width_limit]``, the raw difference ``reach`` rows either side is
    below half the peak's, the maximum is not on the searched rows' edge, the centre lies
    within ``competing_px`` of the prediction, the ON pixel there is not *saturated* and the
    column is not excluded. A line whose fit is wider than ``wide_width_px`` is measured as
    the full search measures it (:func:`triscan.agent.stripe._measure`), around the band's raw
    maximum: its width from the area above 10 % of that maximum (``1.1801·area / max``), its
    centre the mass above 20 % of the smoothed peak there, over ``wide_reach`` rows either
    side (the full search's first window, else ``wide_reach_2`` rows: its full window, where the
    line is not contained in the first); it is good when that window lies inside the band, the
    difference at its ends is below half the maximum (the line contained in it, as the full
    search tests it), the width lies in
    ``[min_width_px, wide_limit]`` and the centre within ``competing_px`` of the prediction,
    unsaturated and not excluded (``wide_reach`` 0 or ``wide_limit`` 0: never). The *rest* are the bright
    columns with a prediction that are not good;
    *crowded* when a narrow line's band holds, beyond its flanks, a second peak (two
    vertically adjacent pixels) of at least half its peak and the threshold.

    Parameters
    ----------
    on, off : np.ndarray
        The frames' channel, flat (H·W,), uint8 or uint16.
    prof_step, line_step : int
        Flat index steps along a profile and between lines (``(W, 1)`` for a horizontal
        line, ``(1, W)`` for a vertical one).
    n_prof : int
        Length of a profile, px.
    pred : np.ndarray
        (L,) float64 predicted centre, px (NaN: unknown, never good).
    width_limit : np.ndarray
        (L,) float32 largest FWHM answered, px.
    exclude : np.ndarray
        (L,) bool, columns never answered here (near where another line competed).
    kernel : np.ndarray
        (2r+1,) float32 unit-sum smoothing kernel.
    half, lo, hi : int
        The band's half height, and its rows searched for the maximum (``lo .. hi - 1``,
        ``1 <= lo``, ``hi <= 2·half``), px.
    reach : int
        How far from the maximum a narrow line has fallen below half its peak, px.
    wide_reach : int
        Half window of a wide line's area and centre of mass, px (``lo - 1 >= wide_reach``,
        ``hi - 2 + wide_reach <= 2·half``; 0: wide lines are left to the rest).
    wide_limit : np.ndarray, optional
        (L,) float32 largest width of a wide line answered, px (0: none; where the last pair
        measured the line wide: a narrow line's fit is wide only beside a speck or a second
        line, which the full search must see).
    wide_reach_2 : int
        The full search's full window, px, for a wide line not contained in ``wide_reach``
        (0: none; the same bounds as ``wide_reach``).

    Returns
    -------
    centers : np.ndarray
        (L,) float64 centre, profile px (NaN where not good).

    Raises
    ------
    ValueError
        When the arguments would read outside the frames or the arrays (compiled code checks no
        index itself).
    peak, width_px : np.ndarray
        (L,) float32 smoothed peak (grey levels) and FWHM (px, 0 where narrower than the
        smoothing; NaN where not good).
    saturated, good, bright, crowded, rest : np.ndarray
        (L,) bool.
    labels : np.ndarray
        (L,) int32, 0 where good, -1 elsewhere (the good columns as one segment).
    """
    n = 2 * half + 1
    n_lines = pred.size
    # compiled code does not check its indices: the arguments must keep every read inside the frame
    if not (half >= 0 and 1 <= lo < hi <= n - 1 and lo >= reach and hi - 1 + reach <= n - 1):
        raise ValueError("band_fast: expected 1 <= lo < hi <= 2*half and reach <= lo, hi - 1 + reach <= 2*half")
    for reach_w in (wide_reach, wide_reach_2):
        if not (reach_w >= 0 and lo + 1 - reach_w >= 0 and hi - 2 + reach_w <= n - 1):
            raise ValueError("band_fast: expected 0 <= wide_reach(_2) <= lo + 1 and hi - 2 + wide_reach(_2) <= 2*half")
    if not (n_prof >= n and on.size == off.size and width_limit.size == n_lines and exclude.size == n_lines
            and kernel.size % 2 == 1 and n_lines > 0
            and (n_prof - 1) * prof_step + (n_lines - 1) * line_step < on.size):
        raise ValueError("band_fast: expected frames holding n_prof x L pixels and (L,) arrays of one size")
    kr = (kernel.size - 1) // 2
    if wide_limit is None:
        wide_limit = np.zeros(n_lines, dtype=np.float32)
    if wide_limit.size != n_lines:
        raise ValueError("band_fast: expected wide_limit of L values")
    f2 = np.float32(fwhm_per_sigma * fwhm_per_sigma)
    smooth2 = np.float32((fwhm_per_sigma * smooth_sigma_px) ** 2)
    c_hi = float(n_prof - 1 - half)
    # flat indices unsigned: a signed index costs a wrap-around test per read (the gather was 40 %
    # of the band's time, 20 % less with them unsigned)
    base = np.empty(n_lines, dtype=np.uint64)
    top = np.empty(n_lines, dtype=np.int64)
    for col in range(n_lines):
        p = pred[col]
        centre = float(half) if math.isnan(p) else min(max(p, float(half)), c_hi)
        top[col] = int(centre + (0.5 - half))
        base[col] = np.uint64(top[col] * prof_step + col * line_step)
    # every step row by row over all lines: neighbouring lines' pixels lie side by side
    diff = np.empty((n, n_lines), dtype=on.dtype)
    for r in range(n):
        off_r = np.uint64(r * prof_step)
        for col in range(n_lines):
            k = base[col] + off_r
            v_on, v_off = on[k], off[k]
            diff[r, col] = v_on - v_off if v_on > v_off else 0
    # smoothed only where the maximum and its neighbours may lie
    sm = np.zeros((n, n_lines), dtype=np.float32)
    for r in range(lo - 1, hi + 1):
        for j in range(kernel.size):
            rr = min(max(r + j - kr, 0), n - 1)
            w = kernel[j]
            for col in range(n_lines):
                sm[r, col] += w * np.float32(diff[rr, col])
    best = sm[lo].copy()
    at = np.full(n_lines, lo, dtype=np.int64)
    for r in range(lo + 1, hi):
        for col in range(n_lines):
            if sm[r, col] > best[col]:
                best[col] = sm[r, col]
                at[col] = r
    centers = np.empty(n_lines)
    widths = np.empty(n_lines, dtype=np.float32)
    half_peak = np.empty(n_lines, dtype=np.float32)
    saturated = np.empty(n_lines, dtype=np.bool_)
    good = np.zeros(n_lines, dtype=np.bool_)
    bright = np.empty(n_lines, dtype=np.bool_)
    for col in range(n_lines):
        a = np.uint64(at[col])  # unsigned, as the flat indices above
        # the log-parabola through the three samples (two logarithms of ratios)
        sm_m = max(sm[a - np.uint64(1), col], np.float32(1e-2))
        sm_0 = max(best[col], np.float32(1e-2))
        sm_p = max(sm[a + np.uint64(1), col], np.float32(1e-2))
        q0 = np.float32(0.5 * math.log(sm_m / sm_p))
        curv = min(np.float32(math.log((sm_m / sm_0) * (sm_p / sm_0))), np.float32(-1e-6))
        c = float(q0 / curv) + (at[col] + top[col])
        w2 = -f2 / curv - smooth2
        width = np.float32(math.sqrt(w2)) if w2 > 0 else np.float32(0.0)
        hp = np.float32(diff[a, col]) * np.float32(0.5)
        sat = on[base[col] + a * np.uint64(prof_step)] >= saturation_level
        centers[col], widths[col], half_peak[col], saturated[col] = c, width, hp, sat
        bright[col] = best[col] >= threshold
        if width <= wide_width_px or wide_reach == 0:
            good[col] = (
                bright[col]
                and width >= min_width_px
                and width <= width_limit[col]
                and max(diff[at[col] - reach, col], diff[at[col] + reach, col]) < hp
                and lo + 1 <= at[col] <= hi - 2
                and abs(c - pred[col]) <= competing_px
                and not sat
                and not exclude[col]
            )
        elif bright[col] and wide_limit[col] > 0 and not exclude[col] and not math.isnan(pred[col]):
            # a wide line: the full search's area width and thresholded centre of mass
            ra = 0
            raw_max = diff[0, col]
            for r in range(1, n):  # the band's first raw maximum, as the full search takes it
                if diff[r, col] > raw_max:
                    raw_max = diff[r, col]
                    ra = r
            if raw_max > 0:
                t10 = np.float32(0.1) * np.float32(raw_max)
                half_max = np.float32(0.5) * np.float32(raw_max)
                sat_w = on[base[col] + np.uint64(ra) * np.uint64(prof_step)] >= saturation_level
                # the full search's first window, else its full one (a line not contained in the first),
                # around the raw maximum — or around the smoothed one, where a wide line's flat top put
                # the raw maximum too near the band's edge for the window (a contained line's area and
                # mass do not depend on where the window lies around it)
                w_reach = 0
                wc = ra
                for reach_w in (wide_reach, wide_reach_2):
                    if reach_w == 0:
                        continue
                    wc = ra if reach_w <= ra <= n - 1 - reach_w else at[col]
                    if reach_w <= wc <= n - 1 - reach_w:  # the window inside the band
                        edge = max(np.float32(diff[wc - reach_w, col]), np.float32(diff[wc + reach_w, col]))
                        if edge < half_max:
                            w_reach = reach_w
                            break
                if w_reach > 0 and not sat_w:
                    s_peak = np.float32(0.0)
                    for j in range(kernel.size):
                        s_peak += kernel[j] * np.float32(diff[min(max(wc + j - kr, 0), n - 1), col])
                    t20 = np.float32(0.2) * s_peak
                    area = np.float32(0.0)
                    mass = np.float32(0.0)
                    moment = np.float32(0.0)
                    for r in range(wc - w_reach, wc + w_reach + 1):
                        v = np.float32(diff[r, col])
                        if v > t10:
                            area += v - t10
                        if v > t20:
                            mass += v - t20
                            moment += (v - t20) * np.float32(r - wc)
                    w_area = np.float32(1.1801) * area / np.float32(raw_max)
                    c_w = float(wc + top[col]) + (float(moment / mass) if mass > 0 else 0.0)
                    if min_width_px <= w_area <= wide_limit[col] and abs(c_w - pred[col]) <= competing_px:
                        good[col] = True
                        centers[col], widths[col], saturated[col] = c_w, w_area, sat_w
    # a second peak (two vertically adjacent pixels) beyond a narrow line's flanks
    need = np.empty(n_lines, dtype=np.float32)
    for col in range(n_lines):  # (a wide line fills the band itself: never crowded)
        need[col] = max(half_peak[col], np.float32(threshold)) if widths[col] <= wide_width_px else np.inf
    crowded = np.zeros(n_lines, dtype=np.bool_)
    for r in range(n - 1):
        for col in range(n_lines):
            a = at[col]
            far = (r > a + reach) | (r + 1 < a - reach)
            m = np.float32(min(diff[r, col], diff[r + 1, col]))
            crowded[col] |= far & (m >= need[col])
    rest = np.empty(n_lines, dtype=np.bool_)
    labels = np.empty(n_lines, dtype=np.int32)
    for col in range(n_lines):
        g = good[col]
        rest[col] = bright[col] and not g and not math.isnan(pred[col])
        labels[col] = 0 if g else -1
        if not g:
            centers[col] = math.nan
            widths[col] = np.nan
    return centers, best, widths, saturated, good, bright, crowded, rest, labels


@njit(cache=True, nogil=True)
def seed_rows(diff: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per line, the profile row of the strongest ridge of a whole difference, its score, and the maximum.

    The score of row ``p`` is ``d[p] + 2·min(d[p-1], d[p+1])`` (rows 1 … n−2): a laser line,
    some pixels high, scores about three times its peak, a one-pixel speck only its own value.
    One pass over the rows, every line at once (the first greatest row wins).

    Parameters
    ----------
    diff : np.ndarray
        (n, L) uint8 ON − OFF difference saturating at 0, profiles along axis 0
        (C-contiguous).

    Returns
    -------
    rows : np.ndarray
        (L,) int64 row of the greatest score (0 where every score is 0).
    score : np.ndarray
        (L,) int64 that score, grey levels.
    maximum : np.ndarray
        (L,) int64 the greatest difference anywhere in the line (every row), grey levels: a
        bound from above of any smoothing of it with a unit-sum kernel of positive weights.
    """
    n, n_lines = diff.shape
    best = np.zeros(n_lines, dtype=np.uint16)
    arg = np.zeros(n_lines, dtype=np.uint16)
    if n < 3 or n > 65535:
        raise ValueError("seed_rows: expected 3 to 65535 profile rows")
    top = np.empty(n_lines, dtype=np.uint16)
    for i in range(n_lines):
        top[i] = max(diff[0, i], diff[n - 1, i])
    for p in range(1, n - 1):
        above, here, below = diff[p - 1], diff[p], diff[p + 1]
        row = np.uint16(p)
        for i in range(n_lines):  # branch-free: compiled to vector selects
            a = np.uint16(above[i])
            c = np.uint16(below[i])
            h = np.uint16(here[i])
            s = h + np.uint16(2) * (a if a < c else c)
            top[i] = h if h > top[i] else top[i]
            more = s > best[i]
            best[i] = s if more else best[i]
            arg[i] = row if more else arg[i]
    return arg.astype(np.int64), best.astype(np.int64), top.astype(np.int64)


@njit(cache=True, nogil=True)
def seed_agree(rows: np.ndarray, ok: np.ndarray, reach: int, tol_px: float, min_agree: int) -> np.ndarray:
    """(L,) float64 the rows of the lines whose neighbours agree with them, NaN elsewhere.

    A line keeps its row when ``ok`` and at least ``min_agree`` lines within ``reach`` of it
    (itself included) are ``ok`` with a row within ``tol_px`` of its own: a line is continuous
    over many columns, a glint over a few, a speck over one.

    Parameters
    ----------
    rows : np.ndarray
        (L,) int64 rows (:func:`seed_rows`).
    ok : np.ndarray
        (L,) bool, the lines whose score is a line's.
    reach : int
        Lines on each side looked at.
    tol_px : float
        Largest row difference that agrees, px.
    min_agree : int
        Agreeing lines needed, the line itself included.
    """
    n = rows.size
    if ok.size != n or reach < 0:
        raise ValueError("seed_agree: expected rows and ok of one size and reach >= 0")
    out = np.full(n, np.nan)
    for i in range(n):
        if not ok[i]:
            continue
        agree = 0
        for j in range(max(0, i - reach), min(n, i + reach + 1)):
            if ok[j] and abs(rows[j] - rows[i]) <= tol_px:
                agree += 1
        if agree >= min_agree:
            out[i] = rows[i]
    return out
