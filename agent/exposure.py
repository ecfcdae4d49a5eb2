"""Exposure per sweep step: short where the line is near and bright, long where it grazes far floor.

The agent feeds back what the last frame pair showed (:func:`pair_levels`: the OFF frame's
ambient level, the line's level in the ON frame and its faintest found part against the
extractor's threshold) and :class:`ExposureController` chooses the next pair's exposure. The
signal scale ``s = exposure_us · gain`` is chosen first, then split into time and gain:

- **target**: the faintest tenth of the found line at ``faint_margin`` × the threshold, and
  never less than a full frame at unity gain (which costs no time);
- **caps**: the OFF frame's high percentile below ``ambient_limit_dn`` and the line's ON level
  below ``line_limit_dn`` (both scale linearly with ``s`` above the black level), and
  ``max_us · max_gain``;
- **no line**: the exposure rises by ``max_step`` per pair for ``probe_pairs`` pairs (the line
  faded as the sweep reached farther floor; no line at the cap ends it at once), then falls back
  to a full frame at unity gain until a line is found again (what is not there does not cost
  long frames);
- **out of reach**: a line that still wants more at the cap, or that lost three quarters of
  its columns there since the last pair, is given up — a full frame at unity gain, no probing
  — until a line is found that the cap can serve (farther floor in the same sweep would only
  be fainter);
- **whole periods**: an exposure a sliver (``period_slack``) past whole frame periods is cut
  to them, one that takes a further period fills it (within the caps): a frame is stretched
  to whole periods, so the time is paid in periods;
- **split**: exposure time up to one frame period (free), then gain up to ``max_gain`` (free in
  time, but it amplifies the noise with the signal), then time up to ``max_us`` (a frame longer
  than the period stretches it: this is what costs sweep time).

It rises by at most ``max_step`` per pair and falls at once (a saturated line is worse than a
faint one). Pure: arrays in, numbers out; no camera, no I/O.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from triscan.agent.camera import NOMINAL_EXPOSURE_US, Exposure

log = logging.getLogger(__name__)

__all__ = ["ExposureController", "ExposureSettings", "PairLevels", "pair_levels", "split_signal", "whole_periods"]


@dataclass(frozen=True)
class ExposureSettings:
    """Bounds and targets of the exposure control (``[agent]`` ``exposure_*`` keys set some).

    Attributes
    ----------
    frame_period_us : float
        The camera's frame period, µs; an exposure up to it costs no time.
    min_us, max_us : float
        Shortest and longest exposure time, µs. ``max_us`` above the frame period lets far,
        faint lines stretch frames (sweep time); equal to it keeps every frame one period.
    max_gain : float
        Largest analog gain (≥ 1).
    ambient_limit_dn : float
        The OFF frame's ``ambient_quantile`` is kept below this, grey levels.
    ambient_quantile : float
        Quantile (0..1) of the OFF frame taken as its ambient level.
    line_limit_dn : float
        The ON frame at the line (its 95th percentile over the found columns) is kept below
        this, grey levels (saturation biases the centre).
    faint_margin : float
        The faintest tenth of the found line is wanted at this multiple of the threshold.
    max_step : float
        Largest rise of ``exposure_us · gain`` from one pair to the next, a factor > 1.
    probe_pairs : int
        Pairs without a line during which the exposure keeps rising before falling back.
    min_found : int
        Fewer found columns than this count as no line.
    black_level_dn : float
        The sensor's black level, grey levels (what does not scale with exposure).
    period_slack : float
        An exposure longer than the frame period by less than this fraction of a period over
        whole periods is cut to them (a frame stretched by a sliver costs a whole period);
        one that takes a further period is lengthened to fill it, within the caps (the time
        is spent anyway). 0 keeps the exposure asked for.
    """

    frame_period_us: float = NOMINAL_EXPOSURE_US
    min_us: float = 100.0
    max_us: float = 4.0 * NOMINAL_EXPOSURE_US
    max_gain: float = 2.0
    ambient_limit_dn: float = 200.0
    ambient_quantile: float = 0.995
    line_limit_dn: float = 230.0
    faint_margin: float = 2.0
    max_step: float = 2.0
    probe_pairs: int = 3
    min_found: int = 16
    black_level_dn: float = 2.0
    period_slack: float = 0.15

    def __post_init__(self) -> None:
        for name in ("frame_period_us", "min_us", "max_us", "ambient_limit_dn", "line_limit_dn", "faint_margin"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"exposure {name}: expected a number > 0, got {v!r}")
        if not self.min_us <= self.max_us:
            raise ValueError(f"exposure min_us: expected <= max_us ({self.max_us} µs), got {self.min_us}")
        if not (math.isfinite(self.max_gain) and self.max_gain >= 1):
            raise ValueError(f"exposure max_gain: expected >= 1, got {self.max_gain!r}")
        if not (math.isfinite(self.max_step) and self.max_step > 1):
            raise ValueError(f"exposure max_step: expected > 1, got {self.max_step!r}")
        if not 0 < self.ambient_quantile <= 1:
            raise ValueError(f"exposure ambient_quantile: expected 0 < q <= 1, got {self.ambient_quantile!r}")
        if self.probe_pairs < 0 or self.min_found < 1:
            raise ValueError(f"exposure probe_pairs >= 0 and min_found >= 1 expected, got {self.probe_pairs}, "
                             f"{self.min_found}")
        if not 0 <= self.black_level_dn < min(self.ambient_limit_dn, self.line_limit_dn):
            raise ValueError(f"exposure black_level_dn: expected 0 .. the limits, got {self.black_level_dn!r}")
        if not (math.isfinite(self.period_slack) and 0 <= self.period_slack < 1):
            raise ValueError(f"exposure period_slack: expected 0 <= slack < 1, got {self.period_slack!r}")

    @property
    def free_signal(self) -> float:
        """``exposure_us · gain`` of a full frame at unity gain: the most that costs no time, µs."""
        return min(self.frame_period_us, self.max_us)


@dataclass(frozen=True)
class PairLevels:
    """What a frame pair says about its exposure (grey levels of the 8-bit frames).

    Attributes
    ----------
    ambient_dn : float
        The OFF frame's ``ambient_quantile``.
    line_on_dn : float
        95th percentile of the ON frame at the found line centres; NaN where no line.
    line_faint_dn : float
        10th percentile of the found columns' ON−OFF peak; NaN where no line.
    threshold_dn : float
        The extractor's peak threshold for the pair.
    found : int
        Columns where the line was found.
    """

    ambient_dn: float
    line_on_dn: float
    line_faint_dn: float
    threshold_dn: float
    found: int


#: at the cap, a line found in fewer than this fraction of the last pair's columns is given up
_SHRUNK_FRACTION = 0.25


def _grey(frame: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(frame)
    if a.ndim == 3 and a.shape[2] == 3:
        return a.max(axis=2)  # the brightest channel saturates first
    if a.ndim != 2:
        raise ValueError(f"{name}: expected shape (H, W) or (H, W, 3), got {a.shape}")
    return a


def pair_levels(
    on: np.ndarray, off: np.ndarray, centers_px: np.ndarray, peak_dn: np.ndarray, threshold_dn: float,
    ambient_quantile: float = 0.995,
) -> PairLevels:
    """The levels of a pair that the exposure control feeds back.

    Parameters
    ----------
    on, off : ndarray, shape (H, W) or (H, W, 3), uint8
        The laser-ON and laser-OFF frames (colour: the brightest channel).
    centers_px : ndarray, shape (W,)
        Sub-pixel row of the line per column, NaN where none (``Stripe.centers``).
    peak_dn : ndarray, shape (W,)
        Peak of the smoothed ON−OFF difference per column, grey levels (``Stripe.peak``).
    threshold_dn : float
        The extractor's threshold, grey levels (``Stripe.threshold``).
    ambient_quantile : float
        Quantile of the OFF frame taken as the ambient level.

    Returns
    -------
    PairLevels

    Raises
    ------
    ValueError
        On frames of different shapes or arrays that do not match the frame width.
    """
    on_g, off_g = _grey(on, "on"), _grey(off, "off")
    if on_g.shape != off_g.shape:
        raise ValueError(f"off: expected the shape of on {on_g.shape}, got {off_g.shape}")
    h, w = on_g.shape
    centers = np.asarray(centers_px, dtype=np.float64)
    peak = np.asarray(peak_dn, dtype=np.float64)
    if centers.shape != (w,) or peak.shape != (w,):
        raise ValueError(f"centers_px, peak_dn: expected shape ({w},), got {centers.shape}, {peak.shape}")
    ambient = float(np.quantile(off_g[::4, ::4], ambient_quantile))
    cols = np.flatnonzero(np.isfinite(centers))
    if cols.size == 0:
        return PairLevels(ambient, math.nan, math.nan, float(threshold_dn), 0)
    rows = np.clip(np.rint(centers[cols]).astype(np.int64), 0, h - 1)
    line_on = float(np.percentile(on_g[rows, cols], 95))
    faint = float(np.percentile(peak[cols], 10))
    return PairLevels(ambient, line_on, faint, float(threshold_dn), int(cols.size))


def whole_periods(exposure: Exposure, cap_signal: float, settings: ExposureSettings) -> Exposure:
    """An exposure past the frame period fitted to the whole periods its frame takes.

    A frame longer than the period is stretched to whole periods, so an exposure a sliver
    (under ``period_slack`` of a period) past ``k`` periods is cut to ``k`` (a few % less
    signal, a period less per frame); past that, it is lengthened to the ``k + 1`` periods
    its frame takes anyway, up to ``max_us`` and ``cap_signal / gain``.

    Parameters
    ----------
    exposure : Exposure
        As :func:`split_signal` gives it.
    cap_signal : float
        The largest ``exposure_us · gain`` the ambient and the line allow, µs.
    """
    period = settings.frame_period_us
    if exposure.exposure_us <= period or settings.period_slack <= 0:
        return exposure
    k = max(1, math.ceil(exposure.exposure_us / period - settings.period_slack))
    fitted = k * period
    if fitted > exposure.exposure_us:
        fitted = max(min(fitted, settings.max_us, cap_signal / exposure.gain), exposure.exposure_us)
    return Exposure(fitted, exposure.gain)


def split_signal(signal: float, settings: ExposureSettings) -> Exposure:
    """Split ``exposure_us · gain`` into time and gain: time to a frame, gain, then longer time."""
    frame = settings.free_signal
    if signal <= frame:
        return Exposure(max(signal, settings.min_us), 1.0)
    gain = min(signal / frame, settings.max_gain)
    exposure_us = min(max(signal / gain, frame), settings.max_us)
    return Exposure(exposure_us, gain)


class ExposureController:
    """Chooses the next pair's exposure from the last pair's :class:`PairLevels`.

    Parameters
    ----------
    settings : ExposureSettings
    start : Exposure
        The exposure of the first pair.

    Attributes
    ----------
    conflicts : int
        Pairs where one exposure could not serve the whole line: its bright part needed less
        than half of what its faint part needed (a second exposure would have).
    """

    def __init__(self, settings: ExposureSettings, start: Exposure) -> None:
        self.settings = settings
        self.current = start
        self.misses = 0
        self.conflicts = 0
        self.out_of_reach = False
        self.last_found = 0

    def reset(self, start: Exposure) -> None:
        """Start again from ``start`` (a new sweep)."""
        self.current = start
        self.misses = 0
        self.out_of_reach = False
        self.last_found = 0

    def update(self, levels: PairLevels) -> Exposure:
        """The exposure for the next pair, given what the pair at ``self.current`` showed."""
        cfg = self.settings
        s = self.current.exposure_us * self.current.gain
        black = cfg.black_level_dn
        cap = cfg.max_us * cfg.max_gain
        if levels.ambient_dn > black + 1.0:
            cap = min(cap, s * (cfg.ambient_limit_dn - black) / (levels.ambient_dn - black))
        found = levels.found >= cfg.min_found and math.isfinite(levels.line_faint_dn)
        if found:
            self.misses = 0
            want = s * cfg.faint_margin * levels.threshold_dn / max(levels.line_faint_dn, 1e-3)
            line_cap = s * (cfg.line_limit_dn - black) / max(levels.line_on_dn - black, 1.0)
            if line_cap < 0.5 * want:
                self.conflicts += 1
            cap = min(cap, line_cap)
            at_cap = s >= 0.95 * cap
            # at the cap, the faint part below half the margin, or three quarters of the line
            # lost since the last pair (the floor fading as the sweep reaches farther; repeated
            # shots at the cap vary by up to ~2.5x): farther floor would only be fainter
            shrunk = levels.found < _SHRUNK_FRACTION * self.last_found
            self.out_of_reach = at_cap and (want > 2.0 * cap or shrunk)
            target = cfg.free_signal if self.out_of_reach else max(want, cfg.free_signal)
        elif self.out_of_reach or s >= 0.95 * cap:  # no line even at the cap: nothing to probe for
            self.out_of_reach = True
            target = cfg.free_signal
        elif self.misses < cfg.probe_pairs:
            self.misses += 1
            target = s * cfg.max_step
        else:
            target = cfg.free_signal
        target = min(target, cap, s * cfg.max_step)
        nxt = whole_periods(split_signal(max(target, cfg.min_us), cfg), min(cap, s * cfg.max_step), cfg)
        self.last_found = levels.found if found else 0
        log.debug("exposure %.0f us x%.2f -> %.0f us x%.2f (found %d, faint %.1f, threshold %.1f, ambient %.0f)",
                  self.current.exposure_us, self.current.gain, nxt.exposure_us, nxt.gain, levels.found,
                  levels.line_faint_dn, levels.threshold_dn, levels.ambient_dn)
        self.current = nxt
        return nxt
