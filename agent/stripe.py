"""Laser-stripe extraction from a laser-ON / laser-OFF frame pair.

Per image column (or per row when the line is vertical) the extractor finds the laser line's
sub-pixel centre with a fixed number of whole-array numpy/OpenCV operations — no Python loop
over pixels or columns — in about 220 µs for a 640x480 uint8 pair on one core:

1. **Subtraction** ``ON − OFF`` (saturating at 0, ``cv2.subtract``) of the selected channel,
   and the **automatic threshold** from the difference's noise (a robust quantile of a sparse
   sample of rows).
2. **Peak**: the integer argmax of every column, found coarse-to-fine (maxima of blocks of
   rows, then the argmax inside the winning block), because a plain ``argmax`` along the
   strided axis costs more than the whole budget.
3. **Window and smoothing**: a small window around the peak is gathered; a 1-D Gaussian along
   the profile is evaluated only at the three samples the fit needs.
4. **Sub-pixel centre**: 3-point log-parabola (``"gauss"``, the default; ``docs/stripe.md``
   has the measurement against the alternatives), 3-point parabola, or the centre of mass
   in a window (``"com"``). Columns where the ON frame saturates use the midpoint of the
   half-maximum crossings, which a flat top does not bias.
5. **Particle filtering along the line**: the stripe width (FWHM, from the log-parabola's
   curvature with the smoothing removed, or from the area for flat tops) must lie in
   ``[min_width_px, max_width_px]`` and the profile must fall on both sides; valid columns are
   chained into segments, a jump larger than ``max_jump_px`` or a gap longer than
   ``max_gap_px`` splits them, and segments shorter than ``min_segment_px`` are dropped. This
   replaces the paper's 2-D connected components at a fraction of the cost.

Pure maths: arrays in, arrays out; no file or device I/O.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

from triscan.agent.stripe_signal import BACKGROUNDS, SIGNALS, line_signal

log = logging.getLogger(__name__)

__all__ = [
    "CHANNELS",
    "METHODS",
    "Stripe",
    "StripeConfig",
    "estimate_noise",
    "extract_stripe",
    "select_channel",
    "split_segments",
]

#: channel name -> index in a BGR frame (``None`` = luma conversion)
CHANNELS: dict[str, int | None] = {"blue": 0, "green": 1, "red": 2, "grey": None}
#: sub-pixel peak estimators
METHODS: tuple[str, ...] = ("gauss", "parabola", "com")

#: FWHM of a Gaussian in units of its sigma, 2·sqrt(2·ln 2)
_FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))
#: 0.875 quantile of N(0, 1) (= the 0.75 quantile of |X|)
_HALF_NORMAL_Q75 = 1.1503493803760079
#: rows of the coarse argmax block
_BLOCK = 16
#: every how many lines the noise estimate samples
_NOISE_STEP = 40


@dataclass(frozen=True)
class StripeConfig:
    """Settings of :func:`extract_stripe`; all lengths in pixels, intensities in grey levels.

    Attributes
    ----------
    channel : str
        ``"red"`` (default, the 650 nm laser), ``"green"``, ``"blue"`` or ``"grey"`` (luma).
        Colour frames are BGR, as OpenCV loads them; grey frames ignore this field.
    vertical : bool
        ``True`` when the laser line runs vertically: one centre per image ROW (a column
        coordinate). ``False``: one centre per image column (a row coordinate).
    smooth_sigma_px : float
        Sigma of the 1-D Gaussian smoothing along the profile, px; 0 turns smoothing off.
    threshold : float or None
        Minimum peak of the smoothed difference, grey levels; ``None`` = automatic:
        ``max(min_threshold, threshold_sigmas · noise)`` with the noise sigma of the
        difference image estimated per pair.
    threshold_sigmas : float
        Multiple of the difference noise sigma used by the automatic threshold.
    min_threshold : float
        Floor of the automatic threshold, grey levels (guards against a noise-free image).
    method : str
        Sub-pixel estimator: ``"gauss"`` (3-point log-parabola, default), ``"parabola"``
        (3-point parabola) or ``"com"`` (centre of mass in ``window_px``).
    window_px : int
        Odd window of the centre of mass (``"com"``), px.
    wide_width_px : float
        Lines wider than this (FWHM, px) take the centre of mass of the part above 20 % of
        the peak over the whole window instead of a 3-point fit (``"gauss"``/``"parabola"``):
        a 3-point fit on a wide line sees mostly noise; measured better from FWHM ≈ 6 px.
    min_width_px, max_width_px : float
        Accepted stripe width (FWHM of the unsmoothed profile), px. Narrower peaks are
        hot pixels or noise; wider ones are reflections or ambient light changes. The default
        48 px covers the OV7670 with the 4 mm line: about 14 px at the 200 mm focus, 30–35 px
        near D_min.
    first_pass_width_px : float
        Every column is first measured in a window for lines up to this width; only the lines
        that do not fall off inside it are measured again in the window for ``max_width_px``
        (wide windows cost time on every column; wide lines are few).
    min_segment_px : int
        Segments with fewer valid columns are dropped (the paper's particle filter).
    max_jump_px : float
        A centre jump larger than this between neighbouring columns splits segments, px.
    max_gap_px : int
        Up to this many missing columns inside a segment do not split it (the jump allowed
        across a gap grows with its length).
    saturation_level : int
        ON-frame value at or above which a pixel counts as saturated (255 for 8-bit; set
        e.g. 4095 or 65535 for 16-bit frames).
    signal : str
        The image searched for the line (:mod:`triscan.agent.stripe_signal`):
        ``"difference"`` (ON − OFF of ``channel``), ``"contrast"`` (ON only: ``channel``
        minus the stronger other channel, a saturated white core inside a laser-coloured
        halo counted as line) or ``"auto"`` (default): ``"contrast"`` when OFF is ``None``
        or all black, else ``"difference"``.
    background : str
        ``"opening"``: subtract the grey opening along the profile (element
        ``2·max_width_px + 1`` px), which takes away ambient light and a broad glow pedestal
        and keeps lines up to ``max_width_px``; ``"none"``; ``"auto"`` (default):
        ``"opening"`` for ``"contrast"``, ``"none"`` for ``"difference"``.
    along_sigma_px : float
        Sigma of a Gaussian along the line (across profiles) applied to ``"contrast"``
        signals, px; 0 = off. An ON-only frame's texture and chroma noise are its noise;
        averaging a few neighbouring profiles lifts the line above them.
    """

    channel: str = "red"
    vertical: bool = False
    smooth_sigma_px: float = 1.5
    threshold: float | None = None
    threshold_sigmas: float = 5.0
    min_threshold: float = 8.0
    method: str = "gauss"
    window_px: int = 7
    wide_width_px: float = 6.0
    min_width_px: float = 1.5
    max_width_px: float = 48.0
    first_pass_width_px: float = 16.0
    min_segment_px: int = 8
    max_jump_px: float = 2.5
    max_gap_px: int = 2
    saturation_level: int = 255
    signal: str = "auto"
    background: str = "auto"
    along_sigma_px: float = 2.0

    def __post_init__(self) -> None:
        if self.channel not in CHANNELS:
            raise ValueError(f"expected channel in {sorted(CHANNELS)}, got {self.channel!r}")
        if self.method not in METHODS:
            raise ValueError(f"expected method in {list(METHODS)}, got {self.method!r}")
        _check_number("smooth_sigma_px", self.smooth_sigma_px, low=0.0, high=10.0)
        if self.threshold is not None:
            _check_number("threshold", self.threshold, low=0.0)
        _check_number("threshold_sigmas", self.threshold_sigmas, low=0.0)
        _check_number("min_threshold", self.min_threshold, low=0.0)
        _check_int("window_px", self.window_px, low=3)
        if self.window_px % 2 != 1:
            raise ValueError(f"expected an odd window_px, got {self.window_px}")
        _check_number("wide_width_px", self.wide_width_px, low=0.0)
        _check_number("min_width_px", self.min_width_px, low=0.0)
        _check_number("max_width_px", self.max_width_px, low=0.0, high=256.0)
        _check_number("first_pass_width_px", self.first_pass_width_px, low=0.0, high=256.0)
        if self.max_width_px < self.min_width_px:
            raise ValueError(
                f"expected max_width_px >= min_width_px ({self.min_width_px}), "
                f"got {self.max_width_px}"
            )
        _check_int("min_segment_px", self.min_segment_px, low=1)
        _check_number("max_jump_px", self.max_jump_px, low=0.0)
        _check_int("max_gap_px", self.max_gap_px, low=0)
        _check_int("saturation_level", self.saturation_level, low=1)
        if self.signal not in SIGNALS:
            raise ValueError(f"expected signal in {list(SIGNALS)}, got {self.signal!r}")
        if self.background not in BACKGROUNDS:
            raise ValueError(f"expected background in {list(BACKGROUNDS)}, got {self.background!r}")
        _check_number("along_sigma_px", self.along_sigma_px, low=0.0, high=10.0)

    @property
    def smooth_radius_px(self) -> int:
        """Half length of the smoothing kernel, px (3 sigma, 0 when smoothing is off)."""
        return math.ceil(3.0 * self.smooth_sigma_px) if self.smooth_sigma_px > 0 else 0


def _check_number(name: str, value: object, low: float, high: float = math.inf) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"expected {name} to be a number, got {type(value).__name__}")
    if not (math.isfinite(value) and low <= value <= high):
        raise ValueError(f"expected {name} finite in [{low}, {high}], got {value}")


def _check_int(name: str, value: object, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"expected {name} to be an int, got {type(value).__name__}")
    if value < low:
        raise ValueError(f"expected {name} >= {low}, got {value}")


@dataclass(frozen=True, eq=False)
class Stripe:
    """The laser line found in one frame pair, one entry per column (per row if vertical).

    Attributes
    ----------
    centers : np.ndarray
        (W,) float64, sub-pixel row of the line in each column, px (column per row when
        ``axis == "rows"``); NaN where no line. Always inside ``[0, H-1]``.
    peak : np.ndarray
        (W,) float32, peak of the smoothed ON−OFF difference, grey levels (also where the
        column was rejected, for diagnostics).
    width_px : np.ndarray
        (W,) float32, stripe width (FWHM of a Gaussian of the same area above 10 % of the
        peak, measured on the unsmoothed difference), px; NaN where no line.
    labels : np.ndarray
        (W,) int32, segment label 0..K-1 in scan order, -1 where no line.
    saturated : np.ndarray
        (W,) bool, the ON frame reaches ``saturation_level`` at the peak.
    axis : str
        ``"columns"`` (one centre per image column) or ``"rows"`` (vertical line).
    image_size : tuple of int
        (width, height) of the frames, px.
    threshold : float
        Peak threshold that was applied, grey levels.
    noise_sigma : float
        Estimated noise sigma of the ON−OFF difference, grey levels (NaN if not estimated).
    """

    centers: np.ndarray
    peak: np.ndarray
    width_px: np.ndarray
    labels: np.ndarray
    saturated: np.ndarray
    axis: str
    image_size: tuple[int, int]
    threshold: float = math.nan
    noise_sigma: float = math.nan

    @property
    def valid(self) -> np.ndarray:
        """(W,) bool, where a line was found."""
        return self.labels >= 0

    @property
    def n_segments(self) -> int:
        """Number of segments K."""
        return int(self.labels.max()) + 1 if self.labels.size else 0

    def segments(self) -> list[slice]:
        """Index ranges of the segments, in label order.

        Returns
        -------
        list of slice
            ``centers[s]`` is segment k's run of columns, from its first to its last valid
            entry (it may contain up to ``max_gap_px`` NaN entries inside).
        """
        idx = np.flatnonzero(self.labels >= 0)
        if idx.size == 0:
            return []
        lab = self.labels[idx]
        cut = np.flatnonzero(np.diff(lab)) + 1
        starts = idx[np.concatenate([[0], cut])]
        stops = idx[np.concatenate([cut - 1, [idx.size - 1]])] + 1
        return [slice(int(a), int(b)) for a, b in zip(starts, stops, strict=True)]

    def points(self) -> np.ndarray:
        """Image coordinates of the valid centres.

        Returns
        -------
        np.ndarray
            (N, 2) float64, ``(u, v)`` = (column, row) in px, in scan order.
        """
        idx = np.flatnonzero(self.valid).astype(np.float64)
        c = self.centers[self.valid]
        if self.axis == "columns":
            return np.column_stack([idx, c])
        return np.column_stack([c, idx])


def select_channel(frame: np.ndarray, channel: str) -> np.ndarray:
    """Return one contiguous channel of a frame.

    Parameters
    ----------
    frame : np.ndarray
        (H, W) grey or (H, W, 3) BGR frame, uint8 or uint16, grey levels.
    channel : str
        One of :data:`CHANNELS`; ignored for grey frames.

    Returns
    -------
    np.ndarray
        (H, W) contiguous, same dtype as ``frame``.
    """
    if frame.ndim == 2:
        return np.ascontiguousarray(frame)
    index = CHANNELS[channel]
    if index is None:
        return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    return cv2.extractChannel(frame, index)


def _check_frame(name: str, frame: object) -> np.ndarray:
    if not isinstance(frame, np.ndarray):
        raise ValueError(f"expected {name} to be a numpy array, got {type(frame).__name__}")
    return frame


def _check_frames(on_in: object, off_in: object) -> tuple[np.ndarray, np.ndarray]:
    on, off = _check_frame("on", on_in), _check_frame("off", off_in)
    for name, frame in (("on", on), ("off", off)):
        if frame.dtype not in (np.uint8, np.uint16):
            raise ValueError(f"expected {name} dtype uint8 or uint16, got {frame.dtype}")
        if not (frame.ndim == 2 or (frame.ndim == 3 and frame.shape[2] == 3)):
            raise ValueError(f"expected {name} shape (H, W) or (H, W, 3), got {frame.shape}")
        if frame.shape[0] < 2 or frame.shape[1] < 2:
            raise ValueError(f"expected {name} at least 2 x 2 pixels, got shape {frame.shape}")
    if on.shape != off.shape:
        raise ValueError(f"expected off of the same shape as on {on.shape}, got {off.shape}")
    if on.dtype != off.dtype:
        raise ValueError(f"expected off of the same dtype as on ({on.dtype}), got {off.dtype}")
    return on, off


def estimate_noise(
    diff: np.ndarray,
    peak_row: np.ndarray | None = None,
    exclude_px: int = 0,
    step: int = _NOISE_STEP,
) -> float:
    """Robust noise sigma of a laser difference image, from every ``step``-th row.

    ``diff`` is ``ON − OFF`` saturated at 0 (``cv2.subtract``). For noise symmetric about 0
    the clipping leaves the 0.875 quantile alone, and that quantile is 1.1503 sigma. Pixels
    within ``exclude_px`` of each column's peak row are left out, so even a line covering a
    large part of the column does not count as noise; what remains also holds slow scene
    changes between the two frames (flicker, a shifted edge), which a threshold must clear
    too. Integer grey levels are treated as bins of width 1 and interpolated.

    Parameters
    ----------
    diff : np.ndarray
        (H, W) uint8 or uint16 difference image, grey levels, profiles along axis 0.
    peak_row : np.ndarray, optional
        (W,) intp, the row of each column's peak.
    exclude_px : int
        Half height of the band left out around ``peak_row``, px.
    step : int
        Row subsampling.

    Returns
    -------
    float
        Sigma of the difference (not of one frame), grey levels.
    """
    sample = diff[::step]
    mask = None
    if peak_row is not None and exclude_px > 0:
        rows = _arange(sample.shape[0], step).astype(np.int16)[:, None]
        far = np.abs(rows - peak_row.astype(np.int16)) > exclude_px
        mask = far.view(np.uint8)
    top = 256 if diff.dtype == np.uint8 else 4096
    hist = cv2.calcHist([sample], [0], mask, [top], [0, top]).ravel()
    cdf = np.cumsum(hist)
    if cdf[-1] <= 0:
        return 0.0
    target = 0.875 * cdf[-1]
    k = int(np.searchsorted(cdf, target, side="left"))
    if k >= top:
        return float(top)
    below = cdf[k - 1] if k > 0 else 0.0
    frac = (target - below) / max(float(hist[k]), 1.0)
    q = max(k - 0.5 + frac, 0.0)  # bins centred on integers: [k-0.5, k+0.5)
    return float(q / _HALF_NORMAL_Q75)


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@functools.lru_cache(maxsize=64)
def _reversed_index(n: int) -> tuple[int, np.ndarray]:
    """Bits of an index below ``n`` and the (n, 1) uint16 reversed index n-1..0."""
    return max(1, (n - 1).bit_length()), _frozen(np.arange(n - 1, -1, -1, dtype=np.uint16)[:, None])


@functools.lru_cache(maxsize=64)
def _arange(n: int, step: int = 1) -> np.ndarray:
    """Cached read-only ``np.arange(n) * step`` (intp)."""
    return _frozen(np.arange(n) * step)


def _first_argmax_small(a: np.ndarray) -> np.ndarray:
    """Argmax along axis 0 of a short (n <= 256, W) uint8 array, first index on ties.

    The value and the reversed index are packed into one uint16 key so that a single
    SIMD ``max`` along axis 0 finds both (numpy's ``argmax`` along a strided axis copies).

    Parameters
    ----------
    a : np.ndarray
        (n, W) uint8.

    Returns
    -------
    np.ndarray
        (W,) intp.
    """
    n = a.shape[0]
    bits, rev = _reversed_index(n)
    key = (a.astype(np.uint16) << bits) | rev
    return (n - 1) - (key.max(axis=0) & ((1 << bits) - 1)).astype(np.intp)


def _coarse_to_fine_argmax(s: np.ndarray) -> np.ndarray:
    """Argmax along axis 0 of a C-contiguous (H, W) image, fast.

    ``np.argmax(axis=0)`` walks the strided axis and costs ~330 µs on 640x480; the maximum
    of blocks of rows is a SIMD reduction across columns, so: block maxima, the argmax of
    the (H/B, W) block image, then the argmax inside the winning block of each column.

    Parameters
    ----------
    s : np.ndarray
        (H, W) uint8 or uint16.

    Returns
    -------
    np.ndarray
        (W,) intp, a row of the maximum of each column (the first one for uint8 frames).
    """
    h, w = s.shape
    nb = h // _BLOCK
    small = s.dtype == np.uint8 and nb <= 256
    argmax0 = _first_argmax_small if small else (lambda a: np.asarray(a.argmax(axis=0)))
    if nb < 2:
        return np.asarray(s.argmax(axis=0))
    blocks = s[: nb * _BLOCK].reshape(nb, _BLOCK, w).max(axis=1)
    if nb * _BLOCK < h:
        blocks = np.vstack([blocks, s[nb * _BLOCK :].max(axis=0, keepdims=True)])
    start = argmax0(blocks) * _BLOCK
    if nb * _BLOCK < h:  # the last, short block: overlap the one before
        np.minimum(start, h - _BLOCK, out=start)
    flat = _arange(_BLOCK, w)[:, None] + (start * w + _arange(w))
    return np.asarray(start + argmax0(s.ravel()[flat]))


@functools.lru_cache(maxsize=32)
def _smoothing_matrix(sigma_px: float, radius: int, n_out: int) -> np.ndarray:
    """(n_out, n_out + 2·radius) float32: matrix @ raw samples = smoothed samples.

    Row ``k`` holds the unit-sum Gaussian kernel centred on raw sample ``k + radius``.
    """
    if radius == 0:
        return np.eye(n_out, dtype=np.float32)
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    kern = np.exp(-0.5 * (x / sigma_px) ** 2)
    kern /= kern.sum()
    mat = np.zeros((n_out, n_out + 2 * radius), dtype=np.float32)
    for k in range(n_out):
        mat[k, k : k + 2 * radius + 1] = kern
    return mat


def _window_reach(config: StripeConfig, width_px: float | None = None) -> int:
    """Half length of the window gathered around each raw peak, px (for lines up to ``width_px``)."""
    return max(
        math.ceil((config.max_width_px if width_px is None else width_px) / 2.0) + 2,  # width test and area
        1 + config.smooth_radius_px,  # 3 smoothed samples around the peak
        config.window_px // 2 + 1,  # centre of mass, one px of slack
    )


def _gather_windows(diff: np.ndarray, row: np.ndarray, reach: int) -> np.ndarray:
    """Windows of the difference around each column's peak, rows beyond the frame replicated.

    Parameters
    ----------
    diff : np.ndarray
        (H, L) uint8 or uint16, C-contiguous, profiles along axis 0.
    row : np.ndarray
        (L,) intp, the peak row of each column.
    reach : int
        Half window, px.

    Returns
    -------
    np.ndarray
        (2·reach + 1, L) float32, ``win[reach, l]`` is ``diff[row[l], l]``. Windows run
        along axis 0 so that reductions over a window are SIMD across columns.
    """
    n_prof, n_lines = diff.shape
    offs = _arange(2 * reach + 1) - reach
    flat = (_arange(2 * reach + 1, n_lines) - reach * n_lines)[:, None] + (
        row * n_lines + _arange(n_lines)
    )
    edge = np.flatnonzero((row < reach) | (row > n_prof - 1 - reach))
    if edge.size:  # only the few columns near the frame's top or bottom pay for clipping
        rows = np.clip(row[edge] + offs[:, None], 0, n_prof - 1)
        flat[:, edge] = rows * n_lines + edge
    return diff.ravel()[flat].astype(np.float32)


def _subpixel_offset(
    smooth3: np.ndarray, method: str, raw: np.ndarray, reach: int, half_window: int
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel peak position relative to the raw peak, and the log-profile's curvature.

    The 3-point fits use the smoothed samples at offsets -1, 0, 1 of the raw peak. The
    log-parabola is exact for a Gaussian through ANY three samples, so when noise put the
    raw argmax one pixel off the smoothed peak it still lands on the true centre; the
    offset is clipped to ±1.5 px.

    Parameters
    ----------
    smooth3 : np.ndarray
        (3, L) float32, smoothed profile at offsets -1, 0, 1 from the raw peak, grey levels.
    method : str
        One of :data:`METHODS`.
    raw : np.ndarray
        (2·reach+1, L) float32, unsmoothed windows (for ``"com"``).
    reach, half_window : int
        Window half lengths, px.

    Returns
    -------
    offset : np.ndarray
        (L,) float64 peak position relative to the raw peak, px.
    curvature : np.ndarray
        (L,) float32 second difference of the log profile, 1/px² (= -1/sigma² of a
        Gaussian; >= 0 where the samples are no peak).
    """
    y = np.log(np.maximum(smooth3, np.float32(1e-2)))
    curvature = y[0] - 2.0 * y[1] + y[2]
    if method == "com":
        part = raw[reach - half_window : reach + half_window + 1]
        ped = np.minimum(part[0], part[-1])  # a pedestal must not pull towards the middle
        wts = np.maximum(part - ped, 0.0)
        total = wts.sum(axis=0)
        offs = np.arange(-half_window, half_window + 1, dtype=np.float32)
        with np.errstate(invalid="ignore", divide="ignore"):
            off = (offs @ wts) / total
        return np.where(total > 0, off, 0.0).astype(np.float64), curvature
    if method == "parabola":
        y = smooth3
        den = y[0] - 2.0 * y[1] + y[2]
    else:
        den = curvature
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.float32(0.5) * (y[0] - y[2]) / den
    off = np.where(den < 0, np.minimum(np.maximum(off, -1.5), 1.5), 0.0)
    return off.astype(np.float64), curvature


def _curvature_width(curvature: np.ndarray, smooth_sigma_px: float) -> np.ndarray:
    """FWHM of the Gaussian whose log-curvature the smoothed peak has, smoothing removed.

    Parameters
    ----------
    curvature : np.ndarray
        (L,) float32, second difference of the log profile, 1/px².

    Returns
    -------
    np.ndarray
        (L,) float32 FWHM, px; +inf where the samples are no peak.
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        var = np.float32(-1.0) / curvature - np.float32(smooth_sigma_px**2)
    var = np.where(curvature < 0, np.maximum(var, 0.0), np.inf)
    return (np.float32(_FWHM_PER_SIGMA) * np.sqrt(var)).astype(np.float32)


def _area_width(raw: np.ndarray, reach: int) -> np.ndarray:
    """Stripe width from the area above 10 % of the peak (for flat-topped, saturated peaks).

    For a Gaussian of peak P, the area above 0.1·P is 1.9955·sigma·P, so
    FWHM = 2.3548·sigma = 1.1801·area / P; a clipped top only widens the area.

    Parameters
    ----------
    raw : np.ndarray
        (n, S) float32 unsmoothed windows centred on the peak, grey levels.
    reach : int
        Index of the peak (the maximum of each column) in the window.

    Returns
    -------
    np.ndarray
        (S,) float32 width, px.
    """
    top = raw[reach]
    area = np.maximum(raw - np.float32(0.1) * top, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        width = np.float32(1.1801) * area / top
    return np.nan_to_num(width, nan=np.inf).astype(np.float32)


def _thresholded_centre(raw: np.ndarray, reach: int, peak: np.ndarray) -> np.ndarray:
    """Centre of mass of the part above 20 % of the peak, offset from the window centre, px.

    For wide lines (FWHM above ~6 px) this averages over many pixels where a 3-point fit sees
    three nearly equal, noisy samples (measured: 0.08 px against 0.64 px at FWHM 28 px).

    Parameters
    ----------
    raw : np.ndarray
        (n, S) float32 unsmoothed windows, the peak at row ``reach``, grey levels.
    peak : np.ndarray
        (S,) float32 smoothed peak, grey levels.

    Returns
    -------
    np.ndarray
        (S,) float64, px.
    """
    wts = np.maximum(raw - np.float32(0.2) * peak, 0.0)
    offs = _arange(raw.shape[0]).astype(np.float32) - reach
    with np.errstate(invalid="ignore", divide="ignore"):
        off = (offs @ wts) / wts.sum(axis=0)
    return np.nan_to_num(off, nan=0.0).astype(np.float64)


def _saturated_centre(raw: np.ndarray, reach: int) -> np.ndarray:
    """Midpoint of the half-maximum crossings, offset from the window centre, px.

    A saturated stripe has a flat top, so a 3-point fit means nothing there; its two flanks
    still cross half maximum symmetrically about the centre, whatever the plateau's length
    and tilt. The crossings are interpolated linearly between samples.

    Parameters
    ----------
    raw : np.ndarray
        (n, S) float32 unsmoothed windows, the peak at row ``reach``.

    Returns
    -------
    np.ndarray
        (S,) float64, px; 0 where a flank does not cross inside the window.
    """
    n, m = raw.shape
    half = np.float32(0.5) * raw[reach]
    below = raw < half
    cols = np.arange(m)
    # first sample below half on each side of the peak (index 0 = none, since the peak is above)
    r = below[reach:].argmax(axis=0)
    l_ = below[reach::-1].argmax(axis=0)
    ok = (r > 0) & (l_ > 0)
    ri, li = reach + r, reach - l_
    v_out, v_in = raw[ri, cols], raw[np.maximum(ri - 1, 0), cols]
    with np.errstate(invalid="ignore", divide="ignore"):
        right = (ri - 1) + (v_in - half) / (v_in - v_out)
        v_out, v_in = raw[li, cols], raw[np.minimum(li + 1, n - 1), cols]
        left = (li + 1) - (v_in - half) / (v_in - v_out)
        mid = 0.5 * (left + right) - reach
    return np.where(ok & np.isfinite(mid), mid, 0.0).astype(np.float64)


def _chain(
    idx: np.ndarray, c: np.ndarray, max_jump_px: float, max_gap_px: int, min_segment_px: int
) -> tuple[np.ndarray, np.ndarray]:
    """Segment index of each valid entry and which segments are long enough."""
    step = idx[1:] - idx[:-1]
    split = (step > max_gap_px + 1) | (np.abs(c[1:] - c[:-1]) > max_jump_px * step)
    seg_of = np.empty(idx.size, dtype=np.intp)
    seg_of[0] = 0
    np.cumsum(split, out=seg_of[1:])
    return seg_of, np.bincount(seg_of) >= min_segment_px


def split_segments(
    centers: np.ndarray, max_jump_px: float, max_gap_px: int, min_segment_px: int
) -> np.ndarray:
    """Chain valid centres into segments and drop the short ones.

    Two passes: the first finds the pieces and drops those shorter than ``min_segment_px``
    (glints, speckle, a second line crossing); the second chains what is left again, so an
    isolated outlier leaves a bridgeable gap instead of cutting a line in two.

    Parameters
    ----------
    centers : np.ndarray
        (W,) float64 centres, px, NaN where no line.
    max_jump_px : float
        Largest centre step between neighbouring valid entries, px (times the number of
        steps across a gap).
    max_gap_px : int
        Largest run of missing entries bridged inside one segment.
    min_segment_px : int
        Segments with fewer valid entries are dropped.

    Returns
    -------
    np.ndarray
        (W,) int32 labels 0..K-1 in scan order, -1 where no line or dropped.
    """
    return _label_segments(
        centers, ~np.isnan(centers), max_jump_px, max_gap_px, min_segment_px
    )


def _label_segments(
    centers: np.ndarray,
    valid: np.ndarray,
    max_jump_px: float,
    max_gap_px: int,
    min_segment_px: int,
) -> np.ndarray:
    """:func:`split_segments` on the entries where ``valid`` (W,) bool is set."""
    labels = np.full(centers.shape, -1, dtype=np.int32)
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return labels
    c = centers[idx]
    seg_of, keep = _chain(idx, c, max_jump_px, max_gap_px, min_segment_px)
    if not keep.all():
        kept = keep[seg_of]
        idx, c = idx[kept], c[kept]
        if idx.size == 0:
            return labels
        seg_of, keep = _chain(idx, c, max_jump_px, max_gap_px, min_segment_px)
    new_label = (np.cumsum(keep) - 1).astype(np.int32)
    kept = keep[seg_of]
    labels[idx[kept]] = new_label[seg_of[kept]]
    return labels


def extract_stripe(
    on: np.ndarray, off: np.ndarray | None, config: StripeConfig | None = None
) -> Stripe:
    """Find the laser line in a laser-ON / laser-OFF frame pair.

    Parameters
    ----------
    on, off : np.ndarray
        (H, W) grey or (H, W, 3) BGR frames, uint8 or uint16, grey levels; same shape and
        dtype. ``on`` has the laser switched on. ``off`` may be ``None`` or all black (an
        ON-only frame: ``config.signal`` and :mod:`triscan.agent.stripe_signal` say how the
        line signal is then made).
    config : StripeConfig, optional
        Settings; the defaults suit 8-bit 640x480 frames of a red line.

    Returns
    -------
    Stripe
        One entry per column (per row if ``config.vertical``).

    Raises
    ------
    ValueError
        On frames of the wrong type, dtype, shape or size.
    """
    config = StripeConfig() if config is None else config
    on, off_in = _check_frames(on, on if off is None else off)
    height, width = on.shape[:2]
    sig = line_signal(
        on, None if off is None else off_in, channel=config.channel, signal=config.signal,
        background=config.background, max_width_px=config.max_width_px,
        saturation_level=config.saturation_level, vertical=config.vertical,
        along_sigma_px=config.along_sigma_px,
    )
    on1, diff = sig.on1, sig.signal
    if config.vertical:  # profiles run along axis 0 from here on
        diff = cv2.transpose(diff)
    n_prof, n_lines = diff.shape
    lines = _arange(n_lines)

    row = _coarse_to_fine_argmax(diff)  # (L,) integer peak of the raw difference
    reach = _window_reach(config)
    noise = math.nan
    if config.threshold is None:
        noise = estimate_noise(diff, row, 3 * reach)
        threshold = max(config.min_threshold, config.threshold_sigmas * noise)
    else:
        threshold = float(config.threshold)
    # Two passes: every column in a window for lines up to first_pass_width_px, then only the
    # columns whose line does not fall off inside it (near the camera, the line is wide) again
    # in the full window for max_width_px. Most lines are narrow, so the wide window costs little.
    reach_1 = min(reach, _window_reach(config, config.first_pass_width_px))
    raw = _gather_windows(diff, row, reach_1)  # (2R+1, L)
    r_s = config.smooth_radius_px
    mat = _smoothing_matrix(config.smooth_sigma_px, r_s, 3)
    smooth3 = mat @ raw[reach_1 - 1 - r_s : reach_1 + 2 + r_s]  # (3, L) at offsets -1, 0, 1
    peak = smooth3[1]
    offset, curvature = _subpixel_offset(
        smooth3, config.method, raw, reach_1, config.window_px // 2
    )
    width_px = _curvature_width(curvature, config.smooth_sigma_px)
    contained = np.maximum(raw[0], raw[-1]) < np.float32(0.5) * raw[reach_1]

    # saturated: the ON frame clips at the peak or next to it (a flat top spans pixels)
    if config.vertical:
        at, step = lines * n_prof + np.minimum(np.maximum(row, 1), n_prof - 2), 1
    else:
        at, step = np.minimum(np.maximum(row, 1), n_prof - 2) * n_lines + lines, n_lines
    on_flat = on1.ravel()
    saturated = (
        np.maximum(np.maximum(on_flat[at - step], on_flat[at]), on_flat[at + step])
        >= config.saturation_level
    )
    # the 3-point curvature is too noisy for wide lines: measure those by their area, and
    # centre them by their mass above 20 % of the peak
    good = peak >= threshold
    wide = ~(width_px <= config.wide_width_px)
    wide &= good
    redo = np.zeros_like(good)
    if reach_1 < reach:
        redo = good & ~contained
        if redo.any():  # second pass: the wide lines in the full window
            raw_2 = _gather_windows(np.ascontiguousarray(diff[:, redo]), row[redo], reach)
            contained[redo] = np.maximum(raw_2[0], raw_2[-1]) < np.float32(0.5) * raw_2[reach]
            width_px[redo] = _area_width(raw_2, reach)
            sat_2 = saturated[redo]
            if config.method != "com":
                offset[redo] = _thresholded_centre(raw_2, reach, peak[redo])
            if sat_2.any():
                sub = np.flatnonzero(redo)[sat_2]
                offset[sub] = _saturated_centre(raw_2[:, sat_2], reach)
    wide &= ~redo
    if wide.any():
        wide_raw = raw[:, wide]
        width_px[wide] = _area_width(wide_raw, reach_1)
        if config.method != "com":
            offset[wide] = _thresholded_centre(wide_raw, reach_1, peak[wide])
    sat_1 = saturated & ~redo
    if sat_1.any():  # flat tops: centre between the flanks, width from the area
        sat_raw = raw[:, sat_1]
        offset[sat_1] = _saturated_centre(sat_raw, reach_1)
        width_px[sat_1] = _area_width(sat_raw, reach_1)
    centers = np.minimum(np.maximum(row + offset, 0.0), n_prof - 1.0)

    good &= contained
    good &= width_px >= config.min_width_px
    good &= width_px <= config.max_width_px
    labels = _label_segments(
        centers, good, config.max_jump_px, config.max_gap_px, config.min_segment_px
    )
    found = labels >= 0
    centers = np.where(found, centers, np.nan)
    width_px = np.where(found, width_px, np.float32(np.nan))
    if log.isEnabledFor(logging.DEBUG):
        log.debug(
            "stripe: %d/%d profiles, threshold %.1f", int(found.sum()), n_lines, threshold
        )
    return Stripe(
        centers=centers,
        peak=peak,
        width_px=width_px,
        labels=labels,
        saturated=saturated,
        axis="rows" if config.vertical else "columns",
        image_size=(width, height),
        threshold=float(threshold),
        noise_sigma=noise,
    )
