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

import dataclasses
import functools
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from triscan.agent.stripe_band import band_fast, predict, seed_agree, seed_rows
from triscan.agent.stripe_pairs import fit_two_lines, parted
from triscan.agent.stripe_signal import BACKGROUNDS, SIGNALS, line_signal, resolve_modes

log = logging.getLogger(__name__)

__all__ = [
    "CHANNELS",
    "METHODS",
    "Stripe",
    "StripeConfig",
    "StripeTracker",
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
    candidates : int
        Peaks looked at in a column whose first peak is doubtful (it fails the line tests, or
        something else in the column is bright): 1 keeps only the brightest peak of each
        column; 3 (default) lets the line be found under a speck, a glint or a second line.
    competing_px : float
        Two line-like peaks whose centres lie within this distance of each other, or equally
        consistent with the line's neighbours, make the column *competing*: it gives no point
        (``Stripe.competing``), px.
    reference_reach_px : int
        How far (columns) a doubtful column looks for reliable neighbours of the line to
        choose among its peaks by continuity.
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
    candidates: int = 3
    competing_px: float = 3.0
    reference_reach_px: int = 16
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
        _check_int("candidates", self.candidates, low=1)
        if self.candidates > 8:
            raise ValueError(f"expected candidates <= 8, got {self.candidates}")
        _check_number("competing_px", self.competing_px, low=0.0, high=64.0)
        _check_int("reference_reach_px", self.reference_reach_px, low=1)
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
    competing : np.ndarray
        (W,) bool, two line-like peaks competed in the column and neither was chosen (no
        point there); all False when not given.
    reexamined : int
        Columns whose first peak was doubtful and where further candidates were measured.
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
    competing: np.ndarray | None = None
    reexamined: int = 0

    def __post_init__(self) -> None:
        if self.competing is None:
            object.__setattr__(self, "competing", np.zeros(self.labels.shape, dtype=bool))

    @functools.cached_property
    def n_found(self) -> int:
        """Number of columns with a centre."""
        return int(np.count_nonzero(self.labels >= 0))

    @property
    def n_competing(self) -> int:
        """Number of columns where two line-like peaks competed (they give no point)."""
        assert self.competing is not None
        return int(np.count_nonzero(self.competing))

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
    return _sample_noise(diff[::step], step, peak_row, exclude_px)


def _sample_noise(
    sample: np.ndarray, step: int, peak_row: np.ndarray | None = None, exclude_px: int = 0
) -> float:
    """:func:`estimate_noise` of the rows ``0, step, 2·step, …`` of a difference, given as (n, W)."""
    mask = None
    if peak_row is not None and exclude_px > 0:
        rows = _arange(sample.shape[0], step).astype(np.int16)[:, None]
        far = np.abs(rows - peak_row.astype(np.int16)) > exclude_px
        mask = far.view(np.uint8)
    top = 256 if sample.dtype == np.uint8 else 4096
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


def _block_maxima(s: np.ndarray, block: int = _BLOCK) -> np.ndarray:
    """Maxima of blocks of ``block`` rows of a C-contiguous (H, W) image.

    Returns
    -------
    np.ndarray
        (ceil(H / B), W), same dtype; block ``b`` covers rows ``[b·B, min((b+1)·B, H))``.
    """
    h, w = s.shape
    nb = h // block
    if nb < 1:
        return s.max(axis=0, keepdims=True)
    blocks = s[: nb * block].reshape(nb, block, w).max(axis=1)
    if nb * block < h:
        blocks = np.vstack([blocks, s[nb * block :].max(axis=0, keepdims=True)])
    return blocks


def _pair_maxima(fine: np.ndarray) -> np.ndarray:
    """Blocks of :data:`_BLOCK` rows from blocks of half that, (ceil(n/2), W)."""
    n = fine.shape[0]
    out = np.maximum(fine[0 : n - 1 : 2], fine[1:n:2])
    if n % 2:
        out = np.vstack([out, fine[-1:]])
    return out


def _coarse_to_fine_argmax(s: np.ndarray, blocks: np.ndarray | None = None) -> np.ndarray:
    """Argmax along axis 0 of a C-contiguous (H, W) image, fast.

    ``np.argmax(axis=0)`` walks the strided axis and costs ~330 µs on 640x480; the maximum
    of blocks of rows is a SIMD reduction across columns, so: block maxima, the argmax of
    the (H/B, W) block image, then the argmax inside the winning block of each column.

    Parameters
    ----------
    s : np.ndarray
        (H, W) uint8 or uint16.
    blocks : np.ndarray, optional
        ``_block_maxima(s)`` when the caller has it already.

    Returns
    -------
    np.ndarray
        (W,) intp, a row of the maximum of each column (the first one for uint8 frames).
    """
    h, w = s.shape
    nb = h // _BLOCK
    if nb < 2:
        return np.asarray(s.argmax(axis=0))
    blocks = _block_maxima(s) if blocks is None else blocks
    small = s.dtype == np.uint8 and blocks.shape[0] <= 256
    argmax0 = _first_argmax_small if small else (lambda a: np.asarray(a.argmax(axis=0)))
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
    return np.where(np.isnan(width), np.float32(np.inf), width).astype(np.float32)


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
    return np.where(np.isnan(off), 0.0, off).astype(np.float64)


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


class _OnChannel:
    """Saturation lookups in the ON frame's selected channel, in profile coordinates.

    Parameters
    ----------
    on1 : np.ndarray
        (H, W) the ON frame's channel, image layout.
    vertical : bool
        Profiles run along image rows (one centre per row) when True.
    level : int
        Saturation level, grey levels.
    """

    def __init__(self, on1: np.ndarray, vertical: bool, level: int) -> None:
        self.flat = on1.ravel()
        self.vertical = vertical
        self.level = level
        h, w = on1.shape
        self.n_prof, self.n_lines = (w, h) if vertical else (h, w)

    def saturated(self, row: np.ndarray, lines: np.ndarray) -> np.ndarray:
        """(L,) bool: the ON frame clips at ``row`` or next to it (a flat top spans pixels).

        Parameters
        ----------
        row : np.ndarray
            (L,) intp, profile coordinate (image row, or column if vertical).
        lines : np.ndarray
            (L,) intp, line index (image column, or row if vertical).
        """
        r = np.minimum(np.maximum(row, 1), self.n_prof - 2)
        if self.vertical:
            at, step = lines * self.n_prof + r, 1
        else:
            at, step = r * self.n_lines + lines, self.n_lines
        f = self.flat
        return np.maximum(np.maximum(f[at - step], f[at]), f[at + step]) >= self.level


@dataclass(frozen=True, eq=False)
class _Peaks:
    """One candidate peak per column, measured (all (L,), in the profile coordinates of the diff)."""

    centers: np.ndarray  # float64, px
    peak: np.ndarray  # float32, smoothed peak, grey levels
    width_px: np.ndarray  # float32, FWHM, px
    good: np.ndarray  # bool, passes the line tests
    saturated: np.ndarray  # bool
    is_peak: np.ndarray  # bool, a local maximum of the smoothed profile
    raw: np.ndarray  # (2·reach_1+1, L) float32, the first-pass windows


def _measure(
    diff: np.ndarray,
    row: np.ndarray,
    lines: np.ndarray,
    config: StripeConfig,
    threshold: float,
    sat: _OnChannel,
    row0: np.ndarray | int = 0,
) -> _Peaks:
    """Sub-pixel centre, width and the line tests of the peak at ``row`` of every column.

    Parameters
    ----------
    diff : np.ndarray
        (n, L) uint8 or uint16, C-contiguous, profiles along axis 0.
    row : np.ndarray
        (L,) intp, the integer peak of each column in ``diff``.
    lines : np.ndarray
        (L,) intp, the frame's line index of each column of ``diff`` (for the ON lookup).
    threshold : float
        Minimum smoothed peak, grey levels.
    sat : _OnChannel
        The ON frame, for the saturation test.
    row0 : int or np.ndarray
        Profile coordinate of ``diff``'s row 0 in the frame (a band), scalar or (L,).
    """
    n_prof = diff.shape[0]
    reach = _window_reach(config)
    # Two passes: every column in a window for lines up to first_pass_width_px, then only the
    # columns whose line does not fall off inside it (near the camera, the line is wide) again
    # in the full window for max_width_px. Most lines are narrow, so the wide window costs little.
    reach_1 = min(reach, _window_reach(config, config.first_pass_width_px))
    raw = _gather_windows(diff, row, reach_1)  # (2R+1, L)
    r_s = config.smooth_radius_px
    mat = _smoothing_matrix(config.smooth_sigma_px, r_s, 3)
    smooth3 = mat @ raw[reach_1 - 1 - r_s : reach_1 + 2 + r_s]  # (3, L) at offsets -1, 0, 1
    peak = smooth3[1]
    is_peak = (peak >= smooth3[0]) & (peak >= smooth3[2])
    offset, curvature = _subpixel_offset(
        smooth3, config.method, raw, reach_1, config.window_px // 2
    )
    width_px = _curvature_width(curvature, config.smooth_sigma_px)
    half = np.float32(0.5) * raw[reach_1]
    contained = np.maximum(raw[0], raw[-1]) < half
    # a narrow line falls to half within its core on both sides, whatever lies at the window's
    # edge (another line 8-12 px away, a glint): measured as itself, not with its neighbour
    core = min(_core_px(config), reach_1)
    fell_lo = raw[reach_1 - core : reach_1].min(axis=0) < half
    contained |= fell_lo & (raw[reach_1 + 1 : reach_1 + core + 1].min(axis=0) < half)
    saturated = sat.saturated(row + row0, lines)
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
    return _Peaks(centers, peak, width_px, good, saturated, is_peak, raw)


#: a narrow line's fit whose centre lies farther than this from the raw maximum is measured
#: again around the pixel nearest that centre, px
_RECENTRE_PX = 1.0


def _recentre(
    diff: np.ndarray, row: np.ndarray, first: _Peaks, eligible: np.ndarray, lines: np.ndarray,
    config: StripeConfig, threshold: float, sat: _OnChannel, row0: np.ndarray | int, rounds: int = 2,
) -> tuple[np.ndarray, _Peaks]:
    """Measure again, around the line, the columns whose raw maximum was a speck beside it.

    A speck in a narrow line's flank (one bright pixel 2–4 px from its centre) takes the raw
    maximum; the three smoothed samples around it then hold the speck and one flank, and the
    fit's vertex is pulled towards the speck or clipped at 1.5 px (measured on the hard cases:
    1–2 px errors in 7 of 5100 columns, half their squared error). Where a narrow,
    unsaturated peak's raw maximum is a spike (twice as bright as both its neighbours) and
    its centre lies more than :data:`_RECENTRE_PX` from it, the spike is levelled to the
    brighter of its neighbours and the column measured again (window, fit, width, tests)
    around the maximum of its window smoothed, and again if the new centre is still off its
    pixel, up to ``rounds`` times. Only the centre, width and
    peak of a column already decided as line change (the caller's choice), so the candidates
    and the competition test see what they saw before.

    Parameters
    ----------
    eligible : np.ndarray
        (L,) bool, the columns whose first candidate was chosen as line.

    Returns
    -------
    at : np.ndarray
        (M,) intp, the columns measured again.
    again : _Peaks
        Their new measurement (``again.good``: it passes the line tests).
    """
    n_prof = diff.shape[0]
    mid = (first.raw.shape[0] - 1) // 2
    with np.errstate(invalid="ignore"):
        off = eligible & (np.abs(first.centers - row) > _RECENTRE_PX)
        off &= (first.width_px <= config.wide_width_px) & ~first.saturated
    off &= first.raw[mid] > np.float32(2.0) * np.maximum(first.raw[mid - 1], first.raw[mid + 1])
    at = np.flatnonzero(off)
    again = first
    if at.size == 0:
        return at, again
    raw, new_row = first.raw[:, at], row[at]
    # the speck itself levelled to the brighter of its neighbours, in a copy of these columns
    sub = np.ascontiguousarray(diff[:, at])
    spike = np.clip(row[at], 1, n_prof - 2)
    j = _arange(at.size)
    sub[spike, j] = np.maximum(sub[spike - 1, j], sub[spike + 1, j])
    raw = raw.copy()
    raw[mid] = np.maximum(raw[mid - 1], raw[mid + 1])
    for k in range(rounds):
        if k == 0:  # the smoothed maximum of the window (a speck, smoothed, falls below the line)
            r_s = min(config.smooth_radius_px, mid - 1)
            sm = _smoothing_matrix(config.smooth_sigma_px, r_s, raw.shape[0] - 2 * r_s) @ raw
            new_row = new_row + sm.argmax(axis=0) - (mid - r_s)
        else:  # still off its pixel: the pixel nearest the centre
            moved = np.abs(again.centers - new_row) > _RECENTRE_PX
            if not moved.any():
                break
            new_row = np.where(moved, np.rint(again.centers), new_row).astype(np.intp)
        new_row = np.clip(new_row, 0, n_prof - 1)
        r0: np.ndarray | int = row0 if isinstance(row0, int) else row0[at]
        again = _measure(sub, new_row, lines[at], config, threshold, sat, r0)
    return at, again


def _core_px(config: StripeConfig) -> int:
    """Rows from its peak within which a narrow line (FWHM up to ``wide_width_px``) falls to half, px."""
    return math.floor(config.wide_width_px / 2) + 1


def _exclusion_px(width_px: np.ndarray, config: StripeConfig) -> np.ndarray:
    """(L,) intp half height around a peak that further candidates must lie beyond, px.

    Half the peak's width plus one pixel (its own flanks are no second line), at least
    ``competing_px − 1`` so that two lines ``competing_px`` apart are both looked at.
    """
    w = np.where(np.isfinite(width_px), np.minimum(width_px, 1024.0), 0.0)
    floor = max(1, math.ceil(config.competing_px) - 1)
    return np.maximum(np.ceil(0.5 * w).astype(np.intp) + 1, floor)


#: rows of the blocks of the doubt test (half a coarse-argmax block)
_DOUBT_BLOCK = _BLOCK // 2
#: a peak elsewhere in the column counts from this fraction of the first peak
_OTHER_FRACTION = 0.5


def _doubtful(
    first: _Peaks, row: np.ndarray, fine_blocks: np.ndarray, threshold: float, config: StripeConfig
) -> tuple[np.ndarray, np.ndarray]:
    """The columns where further candidates must be looked at.

    A column is doubtful when its brightest peak is bright but fails the line tests (a speck,
    a glint, a crossing); when its first-pass window holds a second peak beyond the first's
    flanks; or when an 8-row block clear of the first peak's flanks reaches the threshold and
    :data:`_OTHER_FRACTION` of that peak (a second line, a glint elsewhere in the column).

    Returns
    -------
    doubtful : np.ndarray
        (L,) bool.
    crowded : np.ndarray
        (L,) bool, a second peak lies inside the first-pass window: a width or centre
        measured over the whole window (wide and saturated lines) took both in.
    """
    doubt = (first.peak >= threshold) & ~first.good
    raw = first.raw
    reach_1 = (raw.shape[0] - 1) // 2
    e = _exclusion_px(first.width_px, config)
    cols = _arange(raw.shape[1])
    bar = np.maximum(np.float32(threshold), np.float32(_OTHER_FRACTION) * raw[reach_1])
    offs = np.abs(_arange(2 * reach_1 + 1) - reach_1)[:, None]
    outer = np.where(offs > e, raw, np.float32(0.0)).max(axis=0)
    # (narrow lines only: a wide line fills its window, and a real one is lumpy with speckle)
    crowded = (outer >= np.maximum(bar, np.float32(0.5) * raw[reach_1])) & (first.width_px <= config.wide_width_px)
    # two narrow lines 4-8 px apart: one window, one "wide" line measured between them
    # (asked where the line was measured wide, and of a saturated line, flat-topped, where it is
    # narrow: a wide one glows lumpy around its core)
    wide = ~(first.width_px <= config.wide_width_px)
    merged = np.flatnonzero((first.peak >= threshold) & ~crowded & np.where(
        first.saturated, first.width_px <= 2 * config.wide_width_px, wide))
    if merged.size:
        crowded[merged] |= _two_peaked(raw[:, merged], reach_1, threshold, config)
    doubt |= crowded
    nb = fine_blocks.shape[0]
    if nb > 1:  # (a band passes no blocks: nothing outside it is looked for)
        b_lo = np.maximum((row - e) // _DOUBT_BLOCK, 0)
        b_hi = np.minimum((row + e) // _DOUBT_BLOCK, nb - 1)
        clear = fine_blocks.copy()
        for k in range(int((2 * e.max()) // _DOUBT_BLOCK) + 2):  # the blocks the flanks touch
            clear[np.minimum(b_lo + k, b_hi), cols] = 0
        doubt |= clear.max(axis=0) >= bar
    return doubt, crowded


def _two_peaked(raw: np.ndarray, reach: int, threshold: float, config: StripeConfig) -> np.ndarray:
    """(L,) bool, the window holds a second narrow line beside the first, a clear dip between.

    Two narrow lines a few pixels apart share the first-pass window: measured as one line, their
    peak is wider than ``wide_width_px`` (the area takes both), so the width test of the crowded
    columns does not see them, and the centre lands between the two (a crossing's branches, 4-7 px
    apart, took the other line for ours). The raw profile tells: going out from the peak it falls
    by at least the threshold (and a fifth of each peak) and rises again to a local maximum of
    half the peak that is a line (a neighbour half as bright: no lone speck), while on the other
    side the first peak falls to half within ``wide_width_px / 2`` + 1 px (its own core is narrow:
    a wide real line, lumpy with speckle, is no two lines).

    Parameters
    ----------
    raw : np.ndarray
        (2·reach+1, L) float32, the first-pass windows, the peak at row ``reach``.
    """
    n_lines = raw.shape[1]
    out = np.zeros(n_lines, dtype=bool)
    if reach < 3:
        return out
    top = raw[reach]
    bar = np.maximum(np.float32(threshold), np.float32(0.5) * top)
    core = _core_px(config)
    thr = np.float32(threshold)
    for side in (1, -1):
        v = raw[reach + 1 :] if side > 0 else raw[reach - 1 :: -1]  # (R, L) outward from the peak
        far = raw[reach - side * np.arange(1, core + 1)]  # (core, L) the other side's first core px
        narrow = (far < np.float32(0.5) * top).any(axis=0)
        dip = np.minimum.accumulate(v, axis=0)[:-2]  # min strictly between the peak and offset j + 2
        mid = v[1:-1]
        is_max = (mid >= v[:-2]) & (mid >= v[2:])
        liney = np.maximum(v[:-2], v[2:]) >= np.float32(0.5) * mid
        deep = mid - dip >= np.maximum(thr, np.float32(0.2) * mid)
        deep &= top - dip >= np.maximum(thr, np.float32(0.2) * top)
        out |= narrow & (is_max & liney & deep & (mid >= bar)).any(axis=0)
    return out


def _more_candidates(
    diff: np.ndarray,
    cols: np.ndarray,
    first_row: np.ndarray,
    first_width: np.ndarray,
    first_good: np.ndarray,
    config: StripeConfig,
    threshold: float,
    sat: _OnChannel,
    lines: np.ndarray,
    row0: np.ndarray | int,
    prior: np.ndarray | None = None,
    prior_tol_px: float = math.inf,
    first_center: np.ndarray | None = None,
) -> list[_Peaks]:
    """Candidates 2..K of the doubtful columns: the brightest peaks clear of those before.

    Parameters
    ----------
    diff : np.ndarray
        (n, L) the difference, profiles along axis 0.
    cols : np.ndarray
        (S,) intp, the doubtful columns of ``diff``.
    first_row, first_width, first_good : np.ndarray
        (S,) the first candidate's integer row, width (px) and whether it is a line; a
        third candidate is looked for only where the first two did not give exactly one, or
        where the one they gave lies off the prior.
    prior : np.ndarray, optional
        (S,) float64 expected centre of the line in the columns (NaN: unknown), px, within
        ``prior_tol_px``; ``first_center`` (S,) the first candidate's centre, px.

    Returns
    -------
    list of _Peaks
        One per further candidate, each over the S columns; a candidate that is not a local
        maximum above the threshold is marked not good.
    """
    sub = np.ascontiguousarray(diff[:, cols])
    masked = sub.copy()
    n_prof = sub.shape[0]
    n = cols.size
    active = _arange(n)  # the columns still looked at, indices into cols
    prev_row, prev_e = first_row, _exclusion_px(first_width, config)
    n_good = first_good.astype(np.intp)
    # a line on the prior found: a lone line elsewhere (another robot's, with a glint above ours)
    # still asks for the next candidate
    off_prior = np.zeros(n, dtype=bool)
    if prior is not None and first_center is not None:
        with np.errstate(invalid="ignore"):
            off_prior = np.isfinite(prior) & ~(first_good & (np.abs(first_center - prior) <= prior_tol_px))
    out: list[_Peaks] = []
    for k in range(config.candidates - 1):
        if k > 0:  # a further peak only where the ones so far did not give exactly one line (on the prior)
            keep = (n_good[active] != 1) | off_prior[active]
            active, prev_row, prev_e = active[keep], prev_row[keep], prev_e[keep]
            if active.size == 0:
                break
            masked_a = np.ascontiguousarray(masked[:, active])
            sub_a = np.ascontiguousarray(sub[:, active])
        else:
            masked_a, sub_a = masked, sub
        # the rows within prev_e of the peak before: a (2E+1, S) index (rows farther than a
        # column's own e point at its peak row, zeroed anyway)
        e_max = min(int(prev_e.max()), n_prof)
        offs = _arange(2 * e_max + 1)[:, None] - e_max
        near = np.where(np.abs(offs) <= prev_e, offs, 0) + prev_row
        masked_a[np.clip(near, 0, n_prof - 1), _arange(active.size)] = 0
        r = _coarse_to_fine_argmax(masked_a)
        here = masked_a[r, _arange(active.size)] >= threshold
        if not here.any():
            break
        at = cols[active]
        r0: np.ndarray | int = row0 if isinstance(row0, int) else row0[at]
        pk = _measure(sub_a, r, lines[at], config, threshold, sat, r0)
        # a flank of the peak before, at the mask's edge, rises towards it: its centre
        # lands a pixel or more off; a peak that noise moved by one pixel does not
        good = pk.good & here & (pk.is_peak | (np.abs(pk.centers - r) < 1.0))
        full = _Peaks(
            np.full(n, np.nan), np.zeros(n, np.float32), np.full(n, np.nan, np.float32),
            np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool), np.zeros((1, n), np.float32),
        )
        full.centers[active], full.peak[active], full.width_px[active] = pk.centers, pk.peak, pk.width_px
        full.good[active], full.saturated[active], full.is_peak[active] = good, pk.saturated, pk.is_peak
        out.append(full)
        n_good[active] += good
        if prior is not None:
            with np.errstate(invalid="ignore"):
                off_prior[active] &= ~(good & (np.abs(pk.centers - prior[active]) <= prior_tol_px))
        if k > 0:  # the masks so far, for the next round
            masked[:, active] = masked_a
        prev_row, prev_e = r, _exclusion_px(pk.width_px, config)
    return out


def _reference(
    centers: np.ndarray, reliable: np.ndarray, at: np.ndarray, config: StripeConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the line is expected in columns ``at`` from its reliable neighbours.

    Parameters
    ----------
    centers : np.ndarray
        (L,) float64 centres, px (used where ``reliable``).
    reliable : np.ndarray
        (L,) bool, columns whose line is beyond doubt.
    at : np.ndarray
        (M,) intp, the columns to predict.

    Returns
    -------
    ref : np.ndarray
        (M,) float64 expected centre, px; NaN where no reliable neighbour lies within
        ``reference_reach_px``.
    tol : np.ndarray
        (M,) float64, how far from ``ref`` the line may lie, px (``max_jump_px`` per column
        to the nearest neighbour).
    both : np.ndarray
        (M,) bool, ``ref`` interpolates reliable neighbours on both sides (else it extends
        one side's, or is NaN).
    """
    ref = np.full(at.size, np.nan)
    tol = np.full(at.size, np.nan)
    labels = _label_segments(
        centers, reliable, config.max_jump_px, config.max_gap_px, config.min_segment_px
    )
    idx = np.flatnonzero(labels >= 0)
    if idx.size == 0:
        return ref, tol, np.zeros(at.size, dtype=bool)
    c = centers[idx]
    left = np.searchsorted(idx, at, side="right") - 1
    right = np.searchsorted(idx, at, side="left")
    has_l = left >= 0
    has_r = right < idx.size
    li, ri = np.maximum(left, 0), np.minimum(right, idx.size - 1)
    dl = np.where(has_l, at - idx[li], np.iinfo(np.intp).max)
    dr = np.where(has_r, idx[ri] - at, np.iinfo(np.intp).max)
    reach = config.reference_reach_px
    ok_l, ok_r = dl <= reach, dr <= reach
    both = ok_l & ok_r
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(both, dl / np.maximum(dl + dr, 1), 0.0)
    ref = np.where(both, c[li] + w * (c[ri] - c[li]), np.where(ok_l, c[li], np.where(ok_r, c[ri], np.nan)))
    d = np.minimum(np.where(ok_l, dl, reach + 1), np.where(ok_r, dr, reach + 1))
    tol = np.where(ok_l | ok_r, config.max_jump_px * np.maximum(d, 1), np.nan)
    return ref, tol, both


def _expected(
    at: np.ndarray, prior: np.ndarray | None, prior_tol_px: float, centers: np.ndarray, reliable: np.ndarray,
    config: StripeConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the line is expected in columns ``at``: the prior where known, else :func:`_reference`.

    Returns
    -------
    ref, tol : np.ndarray
        (M,) float64 expected centre and how far from it the line may lie, px (NaN: unknown).
    both : np.ndarray
        (M,) bool, ``ref`` is the prior or interpolates reliable neighbours on both sides.
    """
    ref = np.full(at.size, np.nan) if prior is None else prior[at].astype(np.float64)
    tol = np.where(np.isfinite(ref), prior_tol_px, np.nan)
    both = np.isfinite(ref)
    need = ~both
    if need.any():
        ref[need], tol[need], both[need] = _reference(centers, reliable, at[need], config)
    return ref, tol, both


def _choose(
    cands: list[_Peaks],
    cols: np.ndarray,
    n_lines: int,
    config: StripeConfig,
    prior: np.ndarray | None,
    prior_tol_px: float,
    strict: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which candidate is the line in each column.

    Parameters
    ----------
    cands : list of _Peaks
        ``cands[0]`` over all L columns, the others over the doubtful columns ``cols``.
    prior : np.ndarray or None
        (L,) float64 expected centre (NaN: unknown), px, e.g. from the previous frame.
    strict : bool
        No candidate farther than ``prior_tol_px`` from a known prior is the line (a band:
        a line that jumped is searched for in the whole frame).

    Returns
    -------
    choice : np.ndarray
        (L,) intp candidate index, -1 for none.
    competing : np.ndarray
        (L,) bool, two candidates competed and neither was chosen.
    two_lines : np.ndarray
        (L,) bool, two or more line-like candidates were seen (chosen between or not).
    """
    first = cands[0]
    doubtful = np.zeros(n_lines, dtype=bool)
    doubtful[cols] = True
    good0 = first.good
    if strict and prior is not None:
        with np.errstate(invalid="ignore"):
            good0 = good0 & ~(np.abs(first.centers - prior) > prior_tol_px)
    choice = np.where(good0, 0, -1).astype(np.intp)
    competing = np.zeros(n_lines, dtype=bool)
    two_lines = np.zeros(n_lines, dtype=bool)
    if len(cands) == 1 or cols.size == 0:
        return choice, competing, two_lines
    k = len(cands)
    c = np.full((k, cols.size), np.nan)
    c[0] = np.where(good0[cols], first.centers[cols], np.nan)
    for i, pk in enumerate(cands[1:], start=1):
        c[i] = np.where(pk.good, pk.centers, np.nan)
    if strict and prior is not None:
        with np.errstate(invalid="ignore"):
            c[np.abs(c - prior[cols][None, :]) > prior_tol_px] = np.nan
    ok = np.isfinite(c)
    n_ok = ok.sum(axis=0)
    sub_choice = np.where(n_ok == 1, ok.argmax(axis=0), -1)
    multi = np.flatnonzero(n_ok >= 2)
    if multi.size:
        at = cols[multi]
        two_lines[at] = True
        # a second LINE (two line-like candidates over a run of columns, not a glint's few): where
        # it forks from ours, the branches leave one side's neighbours alike, so only neighbours
        # on both sides of the run, or a prior, tell them apart (a crossing's other branch, 4-7 px
        # from ours, was taken for it from one side)
        run = _label_segments(
            np.zeros(n_lines), two_lines, 0.0, config.max_gap_px, config.min_segment_px
        ) >= 0
        reliable = first.good & ~doubtful
        ref, tol, both = _expected(at, prior, prior_tol_px, first.centers, reliable, config)
        one_sided = run[at] & ~both
        single = np.flatnonzero((n_ok == 1) & run[cols])
        if single.size:  # one candidate inside such a run: either line, unless both sides say ours
            s_at = cols[single]
            s_ref, s_tol, s_both = _expected(s_at, prior, prior_tol_px, first.centers, reliable, config)
            s_ref = np.where(s_both, s_ref, np.nan)
            s_c = c[sub_choice[single], single]
            with np.errstate(invalid="ignore"):
                lost = ~(np.abs(s_c - s_ref) <= np.minimum(s_tol, config.competing_px))
            sub_choice[single[lost]] = -1
            competing[s_at[lost]] = True
        cm = c[:, multi]
        dist = np.where(np.isfinite(cm), np.abs(cm - ref[None, :]), np.inf)
        order = np.argsort(dist, axis=0)
        near, second = order[0], order[1]
        j = _arange(multi.size)
        d_near, d_second = dist[near, j], dist[second, j]
        gap = np.abs(cm[near, j] - cm[second, j])
        decided = (
            np.isfinite(ref)
            & (d_near <= tol)
            & (d_second - d_near > config.competing_px)
            & (gap > config.competing_px)
            & (~one_sided | (d_second > tol))  # one side's neighbours: the runner-up out of reach
        )
        sub_choice[multi] = np.where(decided, near, -1)
        competing[at[~decided]] = True
    choice[cols] = sub_choice
    return choice, competing, two_lines


def _merge_candidates(
    cands: list[_Peaks], cols: np.ndarray, more: list[_Peaks], extra: np.ndarray
) -> tuple[np.ndarray, list[_Peaks]]:
    """The candidates of two disjoint sets of columns as one list over ``cols ∪ extra``.

    Parameters
    ----------
    cands : list of _Peaks
        ``cands[0]`` over all columns, ``cands[1:]`` over ``cols`` (S,).
    more : list of _Peaks
        Further candidates over ``extra`` (E,), disjoint from ``cols``.

    Returns
    -------
    cols : np.ndarray
        (S + E,) intp, sorted.
    cands : list of _Peaks
        ``cands[0]`` unchanged, then ``max(len(cands) - 1, len(more))`` candidates over the
        new ``cols``; a candidate one set lacks is not good there.
    """
    both = np.concatenate([cols, extra])
    order = np.argsort(both, kind="stable")
    n = max(len(cands) - 1, len(more))

    def pad(group: list[_Peaks], k: int, size: int) -> _Peaks:
        if k < len(group):
            return group[k]
        z = np.zeros(size, dtype=bool)
        f = np.full(size, np.nan)
        return _Peaks(f, f.astype(np.float32), f.astype(np.float32), z, z, z, np.zeros((1, size), np.float32))

    merged: list[_Peaks] = [cands[0]]
    for k in range(n):
        a, b = pad(cands[1:], k, cols.size), pad(more, k, extra.size)
        merged.append(_Peaks(
            np.concatenate([a.centers, b.centers])[order],
            np.concatenate([a.peak, b.peak])[order],
            np.concatenate([a.width_px, b.width_px])[order],
            np.concatenate([a.good, b.good])[order],
            np.concatenate([a.saturated, b.saturated])[order],
            np.concatenate([a.is_peak, b.is_peak])[order],
            np.zeros((1, both.size), np.float32),
        ))
    return both[order], merged


def _chosen(
    cands: list[_Peaks], cols: np.ndarray, choice: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Centres (NaN where none), peaks, widths and saturation of the chosen candidates, (L,) each."""
    first = cands[0]
    centers = np.where(choice == 0, first.centers, np.nan)
    peak, width_px, saturated = first.peak.copy(), first.width_px.copy(), first.saturated.copy()
    for i, pk in enumerate(cands[1:], start=1):
        pick = choice[cols] == i
        if pick.any():
            at = cols[pick]
            centers[at] = pk.centers[pick]
            peak[at], width_px[at], saturated[at] = pk.peak[pick], pk.width_px[pick], pk.saturated[pick]
    return centers, peak, width_px, saturated


def _find_line(
    diff: np.ndarray,
    config: StripeConfig,
    sat: _OnChannel,
    lines: np.ndarray,
    threshold_fn: Callable[[np.ndarray], tuple[float, float]],
    prior: np.ndarray | None = None,
    prior_tol_px: float = math.inf,
    row0: np.ndarray | int = 0,
    band: bool = False,
    chain: bool = True,
    prior_width_px: np.ndarray | None = None,
    part: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, float, float]:
    """The line in a difference image with profiles along axis 0: candidates, choice, chaining.

    Parameters
    ----------
    prior_width_px : np.ndarray, optional
        (L,) FWHM of the line where it was expected (the last pair's), px: a chosen line much
        wider than it holds two lines merged (:func:`_too_wide`) and competes — before the
        two-line fit, which may part them.
    part : bool
        Give competing columns with a prior to the two-line fit (:func:`_part_close`).
    band : bool
        ``diff`` is a band of rows around the expected line (:class:`StripeTracker`):
        nothing outside it is looked for.
    chain : bool
        Chain the chosen centres into segments (False: ``diff`` holds scattered columns;
        every chosen centre gets label 0 and the caller chains).

    Returns
    -------
    centers, peak, width_px, labels, saturated, competing, reexamined, threshold, noise
        As in :class:`Stripe`, centres in ``diff``'s row coordinates.
    """
    if band and diff.dtype == np.uint8 and diff.shape[0] <= 256:
        fine = diff[:0]
        row = _first_argmax_small(diff)
    else:
        fine = _block_maxima(diff, _DOUBT_BLOCK)
        row = _coarse_to_fine_argmax(diff, _pair_maxima(fine))  # (L,) integer peak of the raw difference
    threshold, noise = threshold_fn(row)
    first = _measure(diff, row, lines, config, threshold, sat, row0)
    cols = np.zeros(0, dtype=np.intp)
    crowded = np.zeros(diff.shape[1], dtype=bool)
    cands: list[_Peaks] = [first]
    if config.candidates > 1:
        doubt, crowded = _doubtful(first, row, fine, threshold, config)
        cols = np.flatnonzero(doubt)
        if cols.size:
            cands += _more_candidates(
                diff, cols, row[cols], first.width_px[cols], first.good[cols], config, threshold, sat,
                lines, row0, None if prior is None else prior[cols], prior_tol_px, first.centers[cols],
            )
    choice, competing, two_lines = _choose(cands, cols, diff.shape[1], config, prior, prior_tol_px, band)
    centers, peak, width_px, saturated = _chosen(cands, cols, choice)
    if not chain:
        labels = np.where(choice >= 0, 0, -1).astype(np.int32)
        return centers, peak, width_px, labels, saturated, competing | two_lines, int(cols.size), threshold, noise
    labels = _label_segments(
        centers, choice >= 0, config.max_jump_px, config.max_gap_px, config.min_segment_px
    )
    if config.candidates > 1:
        # second round: a first peak that passed the tests but is no part of a line (a
        # glint brighter than the line), or lies off the prior, hides the line beneath it
        again = (choice == 0) & (labels < 0)
        if prior is not None:
            with np.errstate(invalid="ignore"):
                again |= (choice == 0) & (np.abs(first.centers - prior) > prior_tol_px)
        again[cols] = False
        if again.any():
            extra = np.flatnonzero(again)
            more = _more_candidates(
                diff, extra, row[extra], first.width_px[extra], first.good[extra], config, threshold,
                sat, lines, row0, None if prior is None else prior[extra], prior_tol_px, first.centers[extra],
            )
            cols, cands = _merge_candidates(cands, cols, more, extra)
            choice, competing, two_lines = _choose(cands, cols, diff.shape[1], config, prior, prior_tol_px, band)
            centers, peak, width_px, saturated = _chosen(cands, cols, choice)
            labels = _label_segments(
                centers, choice >= 0, config.max_jump_px, config.max_gap_px, config.min_segment_px
            )
    if config.candidates > 1:
        labels, competing = _settle_competition(
            centers, width_px, labels, competing, two_lines, crowded, config, _spread(cands, cols, diff.shape[1]),
            prior,
        )
    if prior_width_px is not None and chain:
        wide = _too_wide(width_px, labels >= 0, prior_width_px)
        if wide.any():
            competing = competing | wide
            labels = _label_segments(
                centers, (labels >= 0) & ~wide, config.max_jump_px, config.max_gap_px, config.min_segment_px
            )
    if part and prior is not None and config.candidates > 1:
        centers, width_px, peak, labels, competing = _part_close(
            diff, centers, width_px, peak, labels, competing, saturated, prior, config, threshold, noise
        )
    found = labels >= 0
    if config.method != "com":  # the line's columns decided: a speck's pull on their centre undone
        at, again = _recentre(diff, row, first, found & (choice == 0), lines, config, threshold, sat, row0)
        if at.size:
            keep = again.good
            centers, width_px, peak = centers.copy(), width_px.copy(), peak.copy()
            centers[at[keep]], width_px[at[keep]], peak[at[keep]] = (
                again.centers[keep], again.width_px[keep], again.peak[keep]
            )
    centers = np.where(found, centers, np.nan)
    width_px = np.where(found, width_px, np.float32(np.nan))
    return centers, peak, width_px, labels, saturated, competing, int(cols.size), threshold, noise


def _settle_competition(
    centers: np.ndarray, width_px: np.ndarray, labels: np.ndarray, competing: np.ndarray,
    two_lines: np.ndarray, crowded: np.ndarray, config: StripeConfig, spread: np.ndarray | None = None,
    prior: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Columns where two lines are too close to part give no point; labels and flags after.

    Where a second line was seen (``two_lines``: two line-like candidates in a column), the
    columns around it whose peak is much wider than the line beside it hold the two lines
    merged, as do those whose window holds a second peak (``crowded``), and the few columns
    between such evidence — where the two lines cross — are flagged too. Two candidates
    over fewer than ``min_segment_px`` columns are a glint, and a crowded or wide column
    far from a second line is a real line's lumps (speckle, glow): neither is evidence.

    With ``spread``, a crossing however shallow: where the second line comes within the
    first-pass window of ours on both sides of a stretch, and is nowhere seen apart from ours
    in it, it runs merged with ours through the stretch (or vanished there, which one pair
    cannot tell from that): the stretch is flagged.

    Parameters
    ----------
    spread : np.ndarray, optional
        (L,) float64 least distance between two line-like candidates of a column, px (NaN
        where fewer than two).
    prior : np.ndarray, optional
        (L,) float64 expected centre (NaN: unknown), px: a column between two-line columns that
        shows one line keeps it only where it lies within ``competing_px`` of where ours is
        expected (this, else reliable neighbours on both sides).

    Returns
    -------
    labels : np.ndarray
        (L,) int32, chained again without the competing columns.
    competing : np.ndarray
        (L,) bool.
    """
    found = labels >= 0
    flagged = competing.copy()
    # a column whose window holds a second peak and whose centre leaves the line its clear
    # neighbours draw: the brighter of two lines there may be the other one
    odd = np.flatnonzero(crowded & found)
    if odd.size:
        ref, _, _ = _reference(centers, found & ~crowded, odd, config)
        with np.errstate(invalid="ignore"):
            flagged[odd[np.abs(centers[odd] - ref) > config.competing_px]] = True
    # a second LINE: two line-like candidates over a run of columns (a glint or a speck is
    # a few columns wide)
    strong = _label_segments(
        np.zeros(labels.shape), competing | two_lines, 0.0, config.max_gap_px, config.min_segment_px
    ) >= 0
    if strong.any():
        # crowded or too-wide columns joined to a second line by runs of such columns, each
        # within _WIDTH_REACH of the next: where two lines converge, they merge
        weak = _merged(width_px, labels) | crowded
        runs = _label_segments(
            np.zeros(labels.shape), strong | weak, 0.0, _WIDTH_REACH, 1
        )
        joined = np.isin(runs, np.unique(runs[strong])) & (runs >= 0)
        decided = two_lines & ~competing  # two lines far enough apart, one chosen: kept
        # the columns between such evidence are filled, not those between decided columns: there
        # the second line runs apart from ours, and a column where a speck took its candidate's
        # place (so it shows one line) is no sign of the two merging
        merging = joined & ~decided
        flagged |= (merging | _between(merging, _WIDTH_REACH)) & found & ~decided
        # ... where it showed one line there, that line is ours only where ours is expected (the prior, or
        # neighbours on both sides): else it may be the other one, ours unseen in the column
        aside = (joined | _between(joined, _WIDTH_REACH)) & found & ~decided & ~flagged
        if aside.any():
            at = np.flatnonzero(aside)
            ref, _, both = _expected(at, prior, math.inf, centers, found & ~aside & ~flagged, config)
            with np.errstate(invalid="ignore"):
                agree = both & (np.abs(centers[at] - ref) <= config.competing_px)
            flagged[at[~agree]] = True
        if spread is not None:
            with np.errstate(invalid="ignore"):
                near = spread <= _window_reach(config, config.first_pass_width_px)
            close = joined & (crowded | (two_lines & near))
            apart = _label_segments(  # the lines seen apart over a run of columns (a glint is a few)
                np.zeros(labels.shape), two_lines & ~near, 0.0, config.max_gap_px, config.min_segment_px
            ) >= 0
            flagged |= _bridged(close, apart) & found & ~decided
    if not flagged.any():
        return labels, competing
    labels = _label_segments(
        centers, found & ~flagged, config.max_jump_px, config.max_gap_px, config.min_segment_px
    )
    return labels, competing | flagged


#: a competing column's profile is fitted over this many rows either side of the prior, px
_PART_HALF_PX = 10


def _near_width(width_px: np.ndarray, found: np.ndarray, at: np.ndarray) -> np.ndarray:
    """(M,) float64 mean FWHM of the line over the found columns within ``_WIDTH_REACH`` of each of ``at``
    (over all found columns where none is that near; NaN where none is found), px."""
    w = np.concatenate([[0.0], np.cumsum(np.where(found, np.nan_to_num(width_px), 0.0))])
    c = np.concatenate([[0], np.cumsum(found)])
    lo, hi = np.maximum(at - _WIDTH_REACH, 0), np.minimum(at + _WIDTH_REACH + 1, found.size)
    n_near = c[hi] - c[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n_near > 0, (w[hi] - w[lo]) / np.maximum(n_near, 1), w[-1] / c[-1] if c[-1] else np.nan)


def _part_close(
    diff: np.ndarray, centers: np.ndarray, width_px: np.ndarray, peak: np.ndarray, labels: np.ndarray,
    competing: np.ndarray, saturated: np.ndarray, prior: np.ndarray, config: StripeConfig, threshold: float,
    noise: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Competing columns where a two-line fit parts our line from the other one (:mod:`~triscan.agent.stripe_pairs`).

    Also the columns that gave no point although their profile peaks above the threshold (another
    line 5-12 px away, or a speck, spoils the single line's shape tests there: within the crossing
    sweeps' lines, gaps of 1-9 such columns were the most lost columns once the rest was parted).
    Only with a prior (a sweep's tracker: where our line was, moved by its last step), and only
    unsaturated columns; our line's width in the fit is its mean over the found columns within
    ``_WIDTH_REACH`` (over all found columns where none is that near). A column is given our
    line's fitted centre where :func:`~triscan.agent.stripe_pairs.parted` accepts the fit (ours
    near the prior, the other more than ``competing_px`` away inside the fitted rows, both
    above the threshold, the residual at the noise level); the rest stay competing.

    Returns
    -------
    centers, width_px, peak, labels, competing
        As given, with the parted columns found (labels chained again: a run holding a parted
        column is kept however short) and no longer competing.
    """
    found = labels >= 0
    n_prof = diff.shape[0]
    k = 2 * _PART_HALF_PX + 1
    gap = ~found & ~competing & (peak >= threshold)  # bright, yet no line measured: a shoulder, a speck
    at = np.flatnonzero((competing | gap) & np.isfinite(prior) & ~saturated)
    if at.size == 0 or not found.any() or n_prof < k:
        return centers, width_px, peak, labels, competing
    fwhm = _near_width(width_px, found, at)
    top = np.clip(np.round(prior[at]).astype(np.intp) - _PART_HALF_PX, 0, n_prof - k)
    start = prior[at] - top
    fit = fit_two_lines(diff[top[None, :] + _arange(k)[:, None], at[None, :]].T.astype(np.float64), start,
                        fwhm / _FWHM_PER_SIGMA)
    level = noise if math.isfinite(noise) and noise > 0 else threshold / config.threshold_sigmas
    ok = parted(fit, start, k, config.competing_px, threshold, level)
    if not ok.any():
        return centers, width_px, peak, labels, competing
    cols = at[ok]
    centers, width_px, peak, competing = centers.copy(), width_px.copy(), peak.copy(), competing.copy()
    centers[cols] = top[ok] + fit.ours[ok]
    width_px[cols] = fwhm[ok]
    peak[cols] = fit.ours_amplitude[ok]
    found[cols] = True
    # chained as before, except that a run holding a parted column is kept however short: between
    # columns whose lines lie within 3 px (no point), a run 4-9 px apart is often a few columns long,
    # and the fit near the prior is the evidence the segment length stands for elsewhere
    short = _label_segments(centers, found, config.max_jump_px, config.max_gap_px, 1)
    size = np.bincount(short[short >= 0], minlength=1)
    has = np.zeros(size.size, dtype=bool)
    has[short[cols][short[cols] >= 0]] = True
    keep = (size >= config.min_segment_px) | has
    kept = (short >= 0) & keep[np.maximum(short, 0)]
    labels = np.where(kept, (np.cumsum(keep) - 1)[np.maximum(short, 0)], -1).astype(np.int32)
    competing[cols[labels[cols] >= 0]] = False
    return centers, width_px, peak, labels, competing


def _bridged(ends: np.ndarray, breaks: np.ndarray) -> np.ndarray:
    """(L,) bool, columns strictly between two consecutive ``ends`` columns with no ``breaks`` column between."""
    idx = np.flatnonzero(ends)
    out = np.zeros(ends.shape, dtype=bool)
    if idx.size < 2:
        return out
    cb = np.concatenate([[0], np.cumsum(breaks)])
    a, b = idx[:-1], idx[1:]
    ok = (b - a > 1) & (cb[b] - cb[a + 1] == 0)
    if ok.any():
        mark = np.zeros(ends.size + 1, dtype=np.int32)
        np.add.at(mark, a[ok] + 1, 1)
        np.add.at(mark, b[ok], -1)
        out = np.cumsum(mark[:-1]) > 0
    return out


def _spread(cands: list[_Peaks], cols: np.ndarray, n_lines: int) -> np.ndarray:
    """(L,) float64 least distance between two line-like candidates of each column, px (NaN: fewer)."""
    out = np.full(n_lines, np.nan)
    if len(cands) < 2 or cols.size == 0:
        return out
    c = np.stack([np.where(cands[0].good[cols], cands[0].centers[cols], np.nan)]
                 + [np.where(pk.good, pk.centers, np.nan) for pk in cands[1:]])
    c = np.sort(c, axis=0)  # NaN last
    with np.errstate(invalid="ignore"):
        gaps = np.diff(c, axis=0)
    gaps = np.where(np.isfinite(gaps), gaps, np.inf).min(axis=0)
    out[cols] = np.where(np.isfinite(gaps), gaps, np.nan)
    return out


#: a column whose line is this much wider than along its segment holds two merged lines
_MERGED_WIDTH_RATIO = 1.3
#: half length of the run of columns a width is compared with
_WIDTH_REACH = 12


def _too_wide(width_px: np.ndarray, found: np.ndarray, last_width: np.ndarray) -> np.ndarray:
    """(L,) bool found columns whose line is more than :data:`_MERGED_WIDTH_RATIO` times as wide
    as ``last_width`` (px; NaN: no comparison) — two lines merged in one peak."""
    with np.errstate(invalid="ignore"):
        return found & (width_px > np.float32(_MERGED_WIDTH_RATIO) * last_width)


def _wider_than_before(stripe: Stripe, last_width: np.ndarray, config: StripeConfig) -> Stripe:
    """A tracked full search's answer without the columns whose line is much wider than in the last pair.

    Two lines closer than their widths (another robot's line converging on ours) make one peak
    wider than either, centred between them; where they stay that close over a long run, the
    widths along the line (:func:`_merged`) hold no narrower reference, but the last pair's width
    in the same column does (a line's width changes little from one joint step to the next).
    Such columns give no point and are flagged competing.

    Parameters
    ----------
    last_width : np.ndarray
        (L,) float32 FWHM of the last pair per column, px (NaN where it found no line).
    """
    wide = _too_wide(stripe.width_px, stripe.valid, last_width)
    if not wide.any():
        return stripe
    keep = stripe.valid & ~wide
    labels = _label_segments(stripe.centers, keep, config.max_jump_px, config.max_gap_px, config.min_segment_px)
    found = labels >= 0
    assert stripe.competing is not None
    return dataclasses.replace(
        stripe, centers=np.where(found, stripe.centers, np.nan),
        width_px=np.where(found, stripe.width_px, np.float32(np.nan)), labels=labels,
        competing=stripe.competing | wide,
    )


def _distance_to(mask: np.ndarray) -> np.ndarray:
    """(L,) intp distance in columns to the nearest ``mask`` column (L + 1 if there is none)."""
    idx = np.flatnonzero(mask)
    n = mask.size
    if idx.size == 0:
        return np.full(n, n + 1, dtype=np.intp)
    at = _arange(n)
    left = np.searchsorted(idx, at, side="right") - 1
    right = np.searchsorted(idx, at, side="left")
    dl = np.where(left >= 0, at - idx[np.maximum(left, 0)], n + 1)
    dr = np.where(right < idx.size, idx[np.minimum(right, idx.size - 1)] - at, n + 1)
    return np.minimum(dl, dr)


def _between(mask: np.ndarray, reach: int) -> np.ndarray:
    """(L,) bool, columns with a ``mask`` column within ``reach`` on each side (or on it).

    Where another line crosses ours, the columns either side of the crossing compete; the
    few between them, where the two lines are too close to part, do too.
    """
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return np.zeros(mask.shape, dtype=bool)
    at = _arange(mask.size)
    left = np.searchsorted(idx, at, side="right") - 1
    right = np.searchsorted(idx, at, side="left")
    dl = np.where(left >= 0, at - idx[np.maximum(left, 0)], reach + 1)
    dr = np.where(right < idx.size, idx[np.minimum(right, idx.size - 1)] - at, reach + 1)
    return (dl <= reach) & (dr <= reach)


def _merged(width_px: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(L,) bool, columns whose line is much wider than the line around it.

    Two lines closer than their widths (another robot's line crossing ours) make one peak
    that is wider than either: the centre of such a peak lies between the two lines. The
    width is compared with the mean width of the found columns within ±``_WIDTH_REACH``
    (the line's width changes slowly along it, with distance).
    """
    ok = (labels >= 0) & np.isfinite(width_px)
    wz = np.where(ok, width_px, 0.0).astype(np.float64)
    cs = np.concatenate([[0.0], np.cumsum(wz)])
    cn = np.concatenate([[0], np.cumsum(ok)])
    at = _arange(labels.size)
    lo = np.maximum(at - _WIDTH_REACH, 0)
    hi = np.minimum(at + _WIDTH_REACH + 1, labels.size)
    total, count = cs[hi] - cs[lo] - wz, cn[hi] - cn[lo] - ok
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / count
    return ok & (count >= 3) & (wz > _MERGED_WIDTH_RATIO * mean)


def extract_stripe(
    on: np.ndarray,
    off: np.ndarray | None,
    config: StripeConfig | None = None,
    prior: np.ndarray | None = None,
    prior_tol_px: float = 6.0,
    prior_width_px: np.ndarray | None = None,
    part_close: bool = True,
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
    prior : np.ndarray, optional
        (W,) float64 where the line is expected in each column (row per column; column per
        row if vertical), px, NaN where unknown — e.g. the previous frame of a sweep. Used
        only to choose among competing peaks of a column.
    prior_tol_px : float
        How far from ``prior`` the line may lie, px.
    prior_width_px : np.ndarray, optional
        (W,) FWHM of the line where it was expected (the previous frame's), px, NaN where
        unknown: a column whose line is 1.3× wider holds two lines merged, competes, and is
        given to the two-line fit (with ``prior``) that may part them.
    part_close : bool
        Fit two lines to the competing columns that have a prior, and keep ours where the fit
        parts them (:mod:`~triscan.agent.stripe_pairs`). The fit takes the line nearer the
        prior for ours: give False where the prior may be a joint step off (a sweep's second
        pair, predicted without a step), as another line a few pixels away may then be nearer.

    Returns
    -------
    Stripe
        One entry per column (per row if ``config.vertical``).

    Raises
    ------
    ValueError
        On frames of the wrong type, dtype, shape or size, or a prior of the wrong shape.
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
    n_lines = diff.shape[1]
    prior = _check_prior(prior, n_lines)
    prior_width = _check_prior(prior_width_px, n_lines, "prior_width_px")
    reach = _window_reach(config)

    def threshold_of(row: np.ndarray) -> tuple[float, float]:
        if config.threshold is not None:
            return float(config.threshold), math.nan
        noise = estimate_noise(diff, row, 3 * reach)
        return max(config.min_threshold, config.threshold_sigmas * noise), noise

    sat = _OnChannel(on1, config.vertical, config.saturation_level)
    centers, peak, width_px, labels, saturated, competing, reexamined, threshold, noise = _find_line(
        diff, config, sat, _arange(n_lines), threshold_of, prior, prior_tol_px, prior_width_px=prior_width,
        part=part_close,
    )
    if log.isEnabledFor(logging.DEBUG):
        log.debug(
            "stripe: %d/%d profiles, threshold %.1f, %d reexamined, %d competing",
            int((labels >= 0).sum()), n_lines, threshold, reexamined, int(competing.sum()),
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
        competing=competing,
        reexamined=reexamined,
    )


def _check_prior(prior: object, n_lines: int, name: str = "prior") -> np.ndarray | None:
    if prior is None:
        return None
    a = np.asarray(prior, dtype=np.float64)
    if a.shape != (n_lines,):
        raise ValueError(f"expected {name} of shape ({n_lines},), got {a.shape}")
    return a


@dataclass(frozen=True)
class _Layout:
    """Where profile coordinate ``p`` of line ``l`` lies in a frame's flat pixel array.

    ``flat = p · prof_step + l · line_step``: a horizontal line (one centre per column) has
    ``(prof_step, line_step) = (W, 1)``, a vertical one ``(1, W)``. The band is gathered from
    the frames as they come, so a vertical line costs no transposition.
    """

    n_prof: int
    n_lines: int
    prof_step: int
    line_step: int
    vertical: bool

    @staticmethod
    def of(shape: tuple[int, ...], vertical: bool) -> _Layout:
        h, w = shape[0], shape[1]
        return _Layout(w, h, 1, w, True) if vertical else _Layout(h, w, w, 1, False)

    def index(self, n_band: int, lines: np.ndarray) -> np.ndarray:
        """(n_band, K) intp flat index of rows 0..n_band-1 of ``lines`` (K,)."""
        return _arange(n_band, self.prof_step)[:, None] + lines * self.line_step


@dataclass(frozen=True, eq=False)
class _BandPlan:
    """What a tracker's band reads in frames of one size.

    Attributes
    ----------
    layout : _Layout
    half : int
        Half height of the fast path's band, px (:func:`_fast_half`).
    half_out : int
        Half height of the band whose pixels do not count as "outside", px: ``band_px`` plus
        the window of the lines measured (the full window for wide lines).
    wide : bool
        Planned for lines wider than ``first_pass_width_px``: the fast path's band holds the
        full search's full window around every row it searches.
    """

    layout: _Layout
    half: int
    half_out: int
    wide: bool = False

    @staticmethod
    def of(shape: tuple[int, ...], config: StripeConfig, band_px: float, wide: bool) -> _BandPlan | None:
        """The plan, or None when the band would cover more than half the profile."""
        layout = _Layout.of(shape, config.vertical)
        reach = _window_reach(config)
        reach_1 = min(reach, _window_reach(config, config.first_pass_width_px))
        half_out = math.ceil(band_px) + (reach if wide else reach_1)
        half = _fast_half(config, band_px)
        if wide:  # the full window around every row the maximum is looked for in (_fast_peaks)
            half = max(half, min(math.ceil(config.competing_px) + 1, math.ceil(band_px)) - 1 + reach)
        if 2 * max(half, half_out) + 1 > layout.n_prof // 2:
            return None
        return _BandPlan(layout, half, half_out, wide)


def _band_top(pred: np.ndarray, half: int, n_prof: int) -> np.ndarray:
    """(L,) intp first profile row of a band of ``2·half + 1`` rows centred on ``pred`` (NaN: row 0)."""
    centre = np.fmin(np.fmax(pred, float(half)), float(n_prof - 1 - half))  # fmax: NaN -> half
    return (centre + (0.5 - half)).astype(np.intp)  # rounded (the argument is >= 0.5)


def _gather_band(
    on_flat: np.ndarray, off_flat: np.ndarray, index: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The ON band and the ON − OFF band (saturating at 0) at a flat ``index``, (n, L) each."""
    on_b = on_flat.take(index)
    return on_b, cv2.subtract(on_b, off_flat.take(index))


@dataclass(frozen=True, eq=False)
class _Fast:
    """The fast path's answer per column of a band (all (L,), profile coordinates of the frame)."""

    centers: np.ndarray  # float64 px (NaN where not good)
    peak: np.ndarray  # float32 grey levels
    width_px: np.ndarray  # float32 px (NaN where not good)
    saturated: np.ndarray  # bool
    good: np.ndarray  # bool, answered
    bright: np.ndarray  # bool, something above the threshold near the prediction
    crowded: np.ndarray  # bool, a second peak in the band beyond a narrow line's flanks
    rest: np.ndarray  # bool, bright and expected but not answered
    labels: np.ndarray  # int32, 0 where good, -1 elsewhere


@functools.lru_cache(maxsize=16)
def _column_kernel(sigma_px: float) -> np.ndarray:
    """(2r+1,) float32 unit-sum Gaussian kernel, r = 3 sigma (one sample if sigma is 0)."""
    if sigma_px <= 0:
        return _frozen(np.ones(1, dtype=np.float32))
    r = math.ceil(3.0 * sigma_px)
    x = np.arange(-r, r + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma_px) ** 2)
    return _frozen((k / k.sum()).astype(np.float32))


def _fast_half(config: StripeConfig, band_px: float) -> int:
    """Half height of the fast path's band, px: the centre's rows, the smoothing and the flanks."""
    return math.ceil(band_px) + max(1 + config.smooth_radius_px, _contained_reach(config))


def _contained_reach(config: StripeConfig) -> int:
    """How far from the peak a narrow line must have fallen below half its peak, px."""
    return math.ceil(config.wide_width_px / 2.0) + 2


def _fast_peaks(
    on1: np.ndarray, off1: np.ndarray, plan: _BandPlan, pred: np.ndarray, width_limit: np.ndarray,
    exclude: np.ndarray, config: StripeConfig, threshold: float, band_px: float,
    wide_limit: np.ndarray | None = None,
) -> _Fast:
    """The line in a band where it is expected, one compiled pass per column (:mod:`.stripe_band`).

    The band of ``2·plan.half + 1`` rows around the prediction is read from the frames and
    smoothed along its columns, the smoothed maximum is taken within ``competing_px + 1``
    rows of the prediction, and a 3-point log-parabola gives the sub-pixel centre and the
    width. A column is answered only when its line is narrow (FWHM from ``min_width_px`` to
    ``wide_width_px`` and ``width_limit``), unsaturated, falls off within
    :func:`_contained_reach`, its maximum is inside the rows searched, and it lies within
    ``competing_px`` of the prediction — or, wider than ``wide_width_px`` (near the camera,
    the 4 mm line is ~7 px wide), measured as the full search measures it (area width,
    centre of mass above 20 % of the peak, in its first window) where the line falls below
    half its maximum inside that window, up to ``wide_limit``; everything else (a speck,
    a glint, a second line, a saturated line, a jump) is left to the full candidate
    machinery. A column is *crowded* when the band beyond its
    narrow line's flanks holds a second peak (specks, one pixel high, removed by the smaller
    of two vertical neighbours) of half the line's peak: over a run of columns, another line
    beside ours (a glint is a few columns wide).

    Parameters
    ----------
    on1, off1 : np.ndarray
        (H, W) the frames' channel (C-contiguous), image layout.
    pred : np.ndarray
        (L,) float64 predicted centre, frame rows (NaN: unknown, never answered), px.
    width_limit : np.ndarray
        (L,) float32 largest FWHM answered here, px (``wide_width_px``, less where the line
        was narrower in the last pair: two merged lines are wider).
    exclude : np.ndarray
        (L,) bool, columns never answered here (near where another line competed).
    wide_limit : np.ndarray, optional
        (L,) float32 largest FWHM of a wide line answered here, px (0: none; only where the
        last pair measured the line wide).
    threshold : float
        Minimum smoothed peak, grey levels.
    band_px : float
        Half height of the band's rows where the centre may lie, px (caps the rows searched).
    """
    n = 2 * plan.half + 1
    mid = plan.half
    # the maximum is looked for within competing_px (+1) of the prediction, all an answer may
    # be: a brighter glint a few pixels off does not hide the line, and a line that moved
    # farther puts the maximum on the rows' edge (no answer: the candidates search the band)
    kc = min(math.ceil(config.competing_px) + 1, math.ceil(band_px))
    lo, hi = max(1, mid - kc), min(n - 1, mid + kc + 1)
    # wide lines in the full search's first window (and its full one where the plan is for wide
    # lines), where the band holds it around every row searched
    wide_reach = _window_reach(config, config.first_pass_width_px)
    wide_reach_2 = _window_reach(config) if plan.wide else 0
    if lo + 1 - wide_reach < 0 or hi - 2 + wide_reach > n - 1:
        wide_reach = 0
    if lo + 1 - wide_reach_2 < 0 or hi - 2 + wide_reach_2 > n - 1 or wide_reach_2 <= wide_reach:
        wide_reach_2 = 0
    layout = plan.layout
    return _Fast(*band_fast(
        on1.ravel(), off1.ravel(), layout.prof_step, layout.line_step, layout.n_prof, pred,
        width_limit, exclude, _column_kernel(config.smooth_sigma_px), plan.half, lo, hi,
        _contained_reach(config), float(threshold), config.min_width_px, config.wide_width_px,
        config.competing_px, config.smooth_sigma_px, config.saturation_level, _FWHM_PER_SIGMA, wide_reach,
        wide_limit, wide_reach_2,
    ))


#: no column (read only)
_NO_INDEX = _frozen(np.zeros(0, dtype=np.intp))


@functools.lru_cache(maxsize=8)
def _no_lines(n_lines: int) -> np.ndarray:
    """(L,) bool, all False (read only)."""
    return _frozen(np.zeros(n_lines, dtype=bool))


@functools.lru_cache(maxsize=8)
def _no_width(n_lines: int) -> np.ndarray:
    """(L,) float32, all 0: no wide line answered (read only)."""
    return _frozen(np.zeros(n_lines, dtype=np.float32))


def _filled(width_px: np.ndarray) -> np.ndarray:
    """(L,) float32 widths with NaN columns taken from their nearest neighbours' (linear between); all NaN stays."""
    ok = np.isfinite(width_px)
    if ok.all() or not ok.any():
        return width_px
    idx = np.arange(width_px.size)
    return np.interp(idx, idx[ok], width_px[ok]).astype(np.float32)


def _bright_run(bright: np.ndarray, config: StripeConfig) -> bool:
    """Whether ``bright`` (L,) bool holds a run of ``min_segment_px`` columns (gaps up to ``max_gap_px``)."""
    if np.count_nonzero(bright) < config.min_segment_px:
        return False
    runs = _label_segments(np.zeros(bright.shape), bright, 0.0, config.max_gap_px, config.min_segment_px)
    return bool((runs >= 0).any())


def _outside_maxima(profiles: np.ndarray) -> np.ndarray:
    """(L,) column maxima of (n, L) profiles with single-pixel specks removed.

    The smaller of each two vertical neighbours: a speck is one pixel high, a line more.
    """
    return np.minimum(profiles[:-1], profiles[1:]).max(axis=0)


def _line_outside(
    diff: np.ndarray, flat: np.ndarray, threshold: float, config: StripeConfig, look: np.ndarray
) -> bool:
    """Whether something line-like lies outside a band, over the whole frame.

    The whole difference with the band's pixels set to 0 and single-pixel specks removed,
    its maximum per column, and the columns where it reaches the threshold: a run of
    ``min_segment_px`` of them (a glint is a few columns wide) is a part of the line that
    moved off the track (a new surface, a jump), or another line.

    Parameters
    ----------
    diff : np.ndarray
        (n, L) the whole difference, profiles along axis 0; its band pixels are set to 0.
    flat : np.ndarray
        (m, K) intp flat indices of the band's pixels in ``diff`` in the K columns where the
        line was expected (elsewhere the whole column is outside).
    look : np.ndarray
        (L,) bool, the columns to look at.
    """
    diff.ravel()[flat] = 0
    return _bright_run((_outside_maxima(diff) >= threshold) & look, config)


def _line_outside_lines(
    on1: np.ndarray, off1: np.ndarray, layout: _Layout, lines: np.ndarray, top: np.ndarray,
    n_band: int, threshold: float, config: StripeConfig,
) -> bool:
    """:func:`_line_outside` over the whole profiles of a few lines only, read from the frames.

    Parameters
    ----------
    on1, off1 : np.ndarray
        (H, W) the frames' channel, image layout.
    lines : np.ndarray
        (K,) intp sorted line indices to look at (where the band gave no answer).
    top : np.ndarray
        (K,) intp first profile row of the band left out of each, -1 for none (the line was
        not expected there: the whole profile counts).
    n_band : int
        Rows of the band left out.
    """
    if lines.size < config.min_segment_px:
        return False
    axis = 0 if layout.vertical else 1  # vertical lines: profiles are image rows
    diff = cv2.subtract(on1.take(lines, axis=axis), off1.take(lines, axis=axis))
    prof = diff.T if axis == 0 else diff  # (n_prof, K), profiles along axis 0
    banded = np.flatnonzero(top >= 0)
    if banded.size:
        rows = top[banded] + _arange(n_band)[:, None]
        prof[rows, banded] = 0
    bright = np.zeros(layout.n_lines, dtype=bool)
    bright[lines] = _outside_maxima(prof) >= threshold
    return _bright_run(bright, config)


#: a pair whose difference stays below this fraction of the threshold everywhere holds no line (the
#: margin covers the tracker's noise estimate differing from a full search's, which leaves other rows out)
_EMPTY_FRACTION = 0.8

#: every how many pairs the tracker also reads the columns the last full search judged
#: bright but lineless (a lit patch there would send every pair to the full search)
_LINELESS_EVERY = 3


class StripeTracker:
    """Follows the laser line through the frame pairs of a sweep.

    From one joint step to the next the line moves predictably, so a pair is searched only in
    a band of rows around where the line is expected (its previous centre plus its last
    per-column motion), answered by a fast whole-band path where the line is plainly there and
    by the full candidate machinery, with the prediction as a strict prior, where it is not.
    Columns the band gives no answer for — where the line left the band or was not expected —
    are looked at over their whole profile (those the last full search judged bright but
    lineless every third pair); the whole frame is searched instead, with the prediction as
    the prior, when the band cannot hold the whole line: no prediction yet; something
    line-like in those columns outside the band (a part of the line on a new surface);
    another line beside ours in the band that meets it where the band gave no answer (a
    crossing: the full search's competition test flags where the two are too close); the
    last prediction missed; the last pair had competing columns; the band found the line in
    fewer than ``min_found_fraction`` of the columns the last pair did, or lost more than
    ``max_dropped + min_segment_px`` of them; and, every ``full_every`` pairs, when the whole
    frame outside the band (every column) holds something line-like. Pure maths: it holds
    arrays between calls, no I/O.

    Parameters
    ----------
    config : StripeConfig, optional
        Extraction settings (the band also honours ``vertical``).
    band_px : float
        Half height of the band around the prediction where the line's centre may lie, px.
    min_found_fraction : float
        The band's result is kept when it found the line in at least this fraction of the
        columns the last pair found it in; otherwise the pair is searched in full.
    full_every : int
        Every this many pairs the whole frame outside the band is looked at (0: never), and
        the pair searched in full when it holds a line part, so parts of the line that appear
        where the band does not reach, even in columns judged lineless, are found.
    max_dropped : int
        Up to this many columns of a band that the fast path cannot answer (a speck or a
        glint on the line) give no point instead of paying for the full candidate search;
        more go through it.
    seed_first : bool
        Answer a pair with no prediction (a sweep's first, or the line lost in the pair
        before) from a band around a cheap guess when that guess holds the whole line, and
        a pair whose difference nowhere nears the threshold as empty (:meth:`_seeded`);
        else it is searched in full.

    Attributes
    ----------
    pairs, tracked, fallbacks, refreshes, dropped : int
        Pairs extracted, pairs answered from the band, pairs the band could not answer
        (searched in full although a prediction existed), pairs searched in full because the
        look at the whole frame every ``full_every`` pairs found a line part outside the band,
        and band columns given up under ``max_dropped``.
    seeded, seed_misses, empty : int
        Pairs with no prediction (a sweep's first, or the line lost in the pair before)
        answered from the band around the guess, those whose guess did not hold the line
        (searched in full), and those found to hold no line at all (no pixel of the
        difference reaches :data:`_EMPTY_FRACTION` of the threshold).
    rescued : int
        Pairs the band could not answer (counted in ``fallbacks``) answered by the guess's band
        or found empty instead of a full search.
    unprimed : int
        Columns of the last pair that competed where it had no prior (all of a sweep's first
        pair's; mid-sweep, columns where the pair before competed):
        :class:`~triscan.agent.stripe_lookback.LookBack` has a later pair decide them.
    """

    def __init__(
        self,
        config: StripeConfig | None = None,
        band_px: float = 8.0,
        min_found_fraction: float = 0.9,
        full_every: int = 12,
        max_dropped: int = 12,
        seed_first: bool = True,
    ) -> None:
        self.config = StripeConfig() if config is None else config
        _check_number("band_px", band_px, low=1.0, high=256.0)
        _check_number("min_found_fraction", min_found_fraction, low=0.0, high=1.0)
        self.band_px = float(band_px)
        self.noise_every = 8
        _check_int("max_dropped", max_dropped, low=0)
        self.max_dropped = int(max_dropped)
        _check_int("full_every", full_every, low=0)
        self.full_every = int(full_every)
        self.min_found_fraction = float(min_found_fraction)
        self.seed_first = bool(seed_first)
        self.seeded = 0
        self.seed_misses = 0
        self.empty = 0
        self.rescued = 0
        self.pairs = 0
        self.tracked = 0
        self.fallbacks = 0
        self.refreshes = 0
        self.dropped = 0
        self.reset()

    def reset(self) -> None:
        """Forget the line (a new sweep, another scanner, a moved robot)."""
        self.unprimed = 0
        self._last: np.ndarray | None = None
        self._before: np.ndarray | None = None
        self._n_last = 0
        self._wide = False
        self._since_full = 0
        self._last_competing = 0
        self._off_track = False
        self._lineless = np.zeros(0, dtype=bool)
        self._any_lineless = False
        self._near_competing: np.ndarray | None = None
        self._last_width = np.zeros(0, dtype=np.float32)
        self._any_wide_last = False
        self._noise = math.nan
        self._noise_age = 0
        self._plan_key: tuple[int, int, bool] | None = None
        self._plan_cached: _BandPlan | None = None

    def forget_noise(self) -> None:
        """Estimate the noise again at the next pair (the exposure or gain changed)."""
        self._noise = math.nan

    def prediction(self) -> np.ndarray | None:
        """(L,) float64 where the line is expected in the next pair, px; None without a track.

        The last centres moved on by their last per-column step (the mean step where a
        column has none); columns without a centre take the interpolation of their
        neighbours' across gaps up to ``max_gap_px + 1`` columns, NaN elsewhere.
        """
        last = self._last
        if last is None or self._n_last < self.config.min_segment_px:
            return None
        before = self._before
        # only short gaps are bridged: across a long one the line may be anywhere (another
        # robot's line, where ours competed, must not be taken for ours)
        return predict(last, last if before is None else before, before is not None,
                       self.config.max_gap_px + 1)

    def extract(self, on: np.ndarray, off: np.ndarray | None) -> Stripe:
        """The line of one pair of the sweep (see :func:`extract_stripe` for the frames).

        The band serves the plain ON − OFF difference; an ON-only frame (the colour
        contrast of :mod:`triscan.agent.stripe_signal`) is searched in full, with the prior.
        """
        config = self.config
        self.pairs += 1
        pred = self.prediction()
        banded = resolve_modes(config.signal, config.background, off) == ("difference", "none")
        if not banded:
            pred_full = pred
            pred = None
        else:
            pred_full = None
        stripe = None
        self._since_full += 1
        stepped = self._before is not None  # the prediction moved the line on by its last step
        if pred is None and banded and self.seed_first:
            stripe, how = self._seeded(on, off)  # a sweep's first pair, or the line was lost
            self.seeded += how == "seeded"
            self.empty += how == "empty"
            self.seed_misses += how == "miss"
        elif pred is not None and self._last_competing >= config.min_segment_px:
            self.fallbacks += 1  # another line competed: the track has holes only a full search fills
        elif pred is not None and self._off_track:
            self.fallbacks += 1  # the last prediction missed: the line does not move as predicted
        elif pred is not None:
            # now and then the whole frame outside the band: line parts the band cannot see
            look_all = bool(self.full_every) and self._since_full >= self.full_every
            stripe, outside = self._band(on, off, pred, look_all)
            if look_all:
                self._since_full = 0
            expected = self._n_last
            missing = expected - (stripe.n_found if stripe is not None else 0)
            if (
                stripe is not None
                and stripe.n_found >= self.min_found_fraction * expected
                and missing <= self.max_dropped + config.min_segment_px
            ):
                self.tracked += 1
            else:
                if outside and look_all:
                    self.refreshes += 1
                else:
                    self.fallbacks += 1
                stripe = None
        if stripe is None and pred is not None and self.seed_first:
            # the band could not answer: the guess may hold the whole line on its own (a line that
            # moved farther than the band, left part of the view, or jumped onto another surface)
            stripe, how = self._seeded(on, off)
            if stripe is not None:
                self.rescued += 1
                if self._last_width.shape == stripe.width_px.shape:
                    stripe = _wider_than_before(stripe, self._last_width, config)
        if stripe is None:
            prior = pred if pred is not None else pred_full
            last_width = self._last_width if prior is not None and self._last_width.shape == prior.shape else None
            # a prediction without a step (the sweep's second pair) may be a joint step off: it
            # chooses among candidates, but does not tell two lines a few pixels apart
            stripe = extract_stripe(on, off, config, prior=prior, prior_tol_px=self.band_px,
                                    prior_width_px=last_width, part_close=stepped)
            self._noise, self._noise_age = stripe.noise_sigma, 0
            self._looked_whole(stripe, (stripe.peak >= stripe.threshold) & ~stripe.valid)
            if pred is not None and stripe.n_found:
                with np.errstate(invalid="ignore"):
                    far = int(np.count_nonzero(np.abs(stripe.centers - pred) > self.band_px))
                # (a prediction without a step yet, the sweep's second pair, misses a line that moves)
                self._off_track = stepped and far > 0.02 * stripe.n_found + config.min_segment_px
        # competing columns that had no prior: a later pair's line may tell which is ours (stripe_lookback)
        known = pred if pred is not None else pred_full
        assert stripe.competing is not None
        unknown = stripe.competing if known is None else stripe.competing & ~np.isfinite(known)
        self.unprimed = int(np.count_nonzero(unknown))
        # a band's answers lie within competing_px of the prediction: never off the track
        self._before, self._last, self._n_last = self._last, stripe.centers, stripe.n_found
        self._last_width = stripe.width_px
        self._any_wide_last = bool(np.count_nonzero(stripe.width_px > config.wide_width_px))
        self._last_competing = stripe.n_competing
        self._near_competing = None
        if self._last_competing:
            assert stripe.competing is not None
            self._near_competing = _distance_to(stripe.competing) <= _WIDTH_REACH
        return stripe

    def _seeded(self, on_in: np.ndarray, off_in: np.ndarray | None) -> tuple[Stripe | None, str]:
        """A pair with no prediction from the band around a cheap guess, or empty; None: search it in full.

        No pixel of the difference at :data:`_EMPTY_FRACTION` of the threshold: no line
        (:meth:`_empty`).

        The guess is each column's strongest ridge of the whole difference
        (:func:`~triscan.agent.stripe_band.seed_rows`: a speck scores its own value, a line
        three times its peak), kept where it scores twice the threshold and agrees with most
        of its ``min_segment_px - 1`` neighbours on each side to half the band
        (:func:`~triscan.agent.stripe_band.seed_agree`: a glint is a few columns wide), gaps
        up to ``2·min_segment_px`` bridged (a glint brighter than the line, near the frame's
        edge, leaves the line's last columns without agreeing neighbours). The band around it
        is searched as a tracked pair is, with the look at the whole frame outside it, and kept
        only where the track's own tests pass and no second line runs beside it in the band
        (``strict``): anything line-like the guess left out — a part of the line on another
        surface, a second robot's line, a steep stretch — sends the pair to the full search,
        which alone tells lines apart.
        """
        config = self.config
        on, off = _check_frames(on_in, off_in)
        on1 = select_channel(on, config.channel)
        off1 = select_channel(off, config.channel)
        plan = self._plan(on1.shape)
        if plan is None:
            return None, "miss"
        layout = plan.layout
        diff = cv2.subtract(on1, off1)
        rows, score, top = seed_rows(cv2.transpose(diff) if config.vertical else diff)
        threshold, noise = self._threshold(on1, off1, layout, rows.astype(np.float64))
        if int(top.max()) < _EMPTY_FRACTION * threshold:
            return self._empty(on1, layout, rows, top, threshold, noise), "empty"
        seg = config.min_segment_px
        guess = seed_agree(rows, score >= 2.0 * threshold, seg - 1, 0.5 * self.band_px, seg)
        n_guess = int(np.count_nonzero(np.isfinite(guess)))
        stripe = None
        if n_guess >= seg:
            # gaps bridged farther than a track's: a band put where the line is not finds
            # nothing there, and the look outside it sends the pair to the full search
            guess = predict(guess, guess, False, 2 * seg)
            last_width = self._last_width
            if last_width.shape != (layout.n_lines,):
                # no last pair: any narrow width the fast path takes, no wide one (a fit widened by a
                # speck beside a narrow line would be taken for a wide line: the full search must see it)
                self._last_width = np.full(layout.n_lines, np.nan, dtype=np.float32)
            stripe, _ = self._band(on, off, guess, look_all=True, strict=True)
            self._last_width = last_width
            if stripe is not None and (
                stripe.n_found < self.min_found_fraction * n_guess
                or n_guess - stripe.n_found > self.max_dropped + seg
            ):
                stripe = None
        if stripe is None:
            return None, "miss"
        # bright but lineless, as a full search judges it: a ridge there, no line kept
        self._looked_whole(stripe, (score >= 2.0 * threshold) & ~stripe.valid)
        return stripe, "seeded"

    def _looked_whole(self, stripe: Stripe, lineless: np.ndarray) -> None:
        """What the track keeps from a pair whose whole frame was looked at (full search, guess, empty).

        ``lineless`` (L,) bool: the columns judged bright but lineless.
        """
        self._since_full = 0
        # wide lines (near the camera) need wider bands
        n_wide = int(np.count_nonzero(np.nan_to_num(stripe.width_px) > self.config.first_pass_width_px))
        self._wide = n_wide > 0.05 * max(stripe.n_found, 1)
        self._lineless = lineless
        self._any_lineless = bool(lineless.any())
        self._off_track = False

    def _empty(
        self, on1: np.ndarray, layout: _Layout, rows: np.ndarray, top: np.ndarray, threshold: float, noise: float
    ) -> Stripe:
        """A pair with no line anywhere: no pixel of its difference reaches the threshold's margin.

        A smoothing with a unit-sum kernel of positive weights never exceeds the greatest
        difference it averages, so no column's smoothed peak can reach the threshold a full
        search applies: it would find no line either. ``peak`` holds that greatest difference
        (a bound from above of the smoothed peak), ``saturated`` the ON frame at the seed's row.
        """
        config = self.config
        n = layout.n_lines
        lines = _arange(n)
        stripe = Stripe(
            centers=np.full(n, np.nan),
            peak=top.astype(np.float32),
            width_px=np.full(n, np.nan, dtype=np.float32),
            labels=np.full(n, -1, dtype=np.int32),
            saturated=_OnChannel(on1, config.vertical, config.saturation_level).saturated(rows, lines),
            axis="rows" if config.vertical else "columns",
            image_size=(on1.shape[1], on1.shape[0]),
            threshold=float(threshold),
            noise_sigma=noise,
            competing=np.zeros(n, dtype=bool),
        )
        self._looked_whole(stripe, np.zeros(n, dtype=bool))  # no column reaches the threshold
        return stripe

    def _band(
        self, on_in: np.ndarray, off_in: np.ndarray | None, pred: np.ndarray, look_all: bool,
        strict: bool = False,
    ) -> tuple[Stripe | None, bool]:
        """The line searched in the band around ``pred``.

        ``strict``: also None where a second line runs beside it in the band over
        ``min_segment_px`` columns, answered or not (a guess has not told the two apart).

        Returns
        -------
        stripe : Stripe or None
            None when the band cannot be cut or something line-like lies outside it.
        outside : bool
            Something line-like lies outside the band.
        """
        config = self.config
        on, off = _check_frames(on_in, off_in)
        height, width = on.shape[:2]
        on1 = select_channel(on, config.channel)
        off1 = select_channel(off, config.channel)
        plan = self._plan(on1.shape)
        if plan is None or pred.shape != (plan.layout.n_lines,):
            return None, False
        layout = plan.layout
        n_prof, n_lines = layout.n_prof, layout.n_lines
        on_flat, off_flat = on1.ravel(), off1.ravel()
        threshold, noise = self._threshold(on1, off1, layout, pred)
        # where a second line was, the full machinery
        exclude = self._near_competing if self._near_competing is not None else _no_lines(n_lines)
        # the fast path answers lines up to wide_width_px, and none much wider than in the last pair
        # (two lines merged); wide ones up to the full search's first window where the last pair
        # measured them wide
        width_limit = np.fmin(self._last_width * np.float32(_MERGED_WIDTH_RATIO), np.float32(config.wide_width_px))
        wide_limit = _no_width(layout.n_lines)
        if self._any_wide_last:
            # a column without a last width (a point dropped) takes its neighbours': a line's width
            # changes slowly along it, and without one a wide column would never be answered again
            near = _filled(self._last_width)
            with np.errstate(invalid="ignore"):
                cap = config.max_width_px if plan.wide else config.first_pass_width_px
                wide_grown = np.fmin(near * np.float32(_MERGED_WIDTH_RATIO), np.float32(cap))
                wide_limit = np.where(near > config.wide_width_px, wide_grown, np.float32(0.0)).astype(np.float32)
        fast = _fast_peaks(on1, off1, plan, pred, width_limit, exclude, config, threshold, self.band_px,
                           wide_limit)
        good = fast.good
        known = np.isfinite(pred)
        if strict and _bright_run(fast.crowded & known, config):
            return None, False
        unanswered = ~good
        # where the band gave no answer, the line may have left it: look at the whole profile
        # (where none was expected, what the last full search judged bright but lineless only
        # every _LINELESS_EVERY pairs)
        half_out = plan.half_out
        if look_all:
            whole = cv2.subtract(on1, off1)
            if config.vertical:
                whole = cv2.transpose(whole)
            zero_top = _band_top(pred[known], half_out, n_prof)
            zero = (_arange(2 * half_out + 1, n_lines)[:, None]
                    + (zero_top * n_lines + np.flatnonzero(known)))
            outside = _line_outside(whole, zero, threshold, config, np.ones(n_lines, dtype=bool))
        else:
            look = unanswered
            if self._any_lineless and self.pairs % _LINELESS_EVERY and self._lineless.shape == known.shape:
                look = unanswered & (known | ~self._lineless)
            outside = False
            # counted first: most band pairs answer nearly every column (flatnonzero ~3x a count)
            if np.count_nonzero(look) >= config.min_segment_px:
                lines = np.flatnonzero(look)
                kl = known[lines]
                zero_top = np.where(kl, _band_top(np.where(kl, pred[lines], 0.0), half_out, n_prof), -1)
                outside = _line_outside_lines(
                    on1, off1, layout, lines, zero_top, 2 * half_out + 1, threshold, config
                )
        if outside:
            return None, True  # a part of the line the band does not hold: search in full
        # the columns the fast path could not answer: the whole candidate machinery, on them only
        rest = np.flatnonzero(fast.rest) if np.count_nonzero(fast.rest) else _NO_INDEX
        crowded = fast.crowded & known if rest.size else known[:0]
        if rest.size and _bright_run(crowded, config) and (_distance_to(crowded)[rest] <= _WIDTH_REACH).any():
            # another line runs beside ours and meets it where the band could not answer (a
            # crossing): the full search's competition test flags where the two are too close
            return None, False
        centers, peak, width_px, saturated = fast.centers, fast.peak, fast.width_px, fast.saturated
        competing = np.zeros(n_lines, dtype=bool)
        if rest.size <= self.max_dropped:  # a speck or two in the band: those columns give no point
            self.dropped += int(rest.size)
            rest = rest[:0]
        if rest.size:
            r_half = half_out
            r_top = _band_top(pred[rest], r_half, n_prof)
            _, sub = _gather_band(on_flat, off_flat,
                                  layout.index(2 * r_half + 1, rest) + r_top * layout.prof_step)
            sat = _OnChannel(on1, config.vertical, config.saturation_level)
            c2, p2, w2, l2, s2, k2, _, _, _ = _find_line(
                sub, config, sat, rest, lambda _r: (threshold, noise), pred[rest] - r_top,
                config.competing_px, r_top, band=True, chain=False,
            )
            good = good.copy()
            good[rest] = l2 >= 0
            centers, peak, width_px, saturated = centers.copy(), peak.copy(), width_px.copy(), saturated.copy()
            centers[rest] = c2 + r_top
            peak[rest], width_px[rest], saturated[rest], competing[rest] = p2, w2, s2, k2
        if rest.size:  # the fast answers follow the track already; the others are chained
            centers = np.where(good, centers, np.nan)
            labels = _label_segments(
                centers, good, config.max_jump_px, config.max_gap_px, config.min_segment_px
            )
            if config.candidates > 1:
                labels, competing = _settle_competition(
                    centers, width_px, labels, competing, competing, np.zeros_like(competing), config, prior=pred
                )
            found = labels >= 0
            centers, width_px = np.where(found, centers, np.nan), np.where(found, width_px, np.float32(np.nan))
        else:  # the fast answers alone: NaN where not answered already
            labels = fast.labels
        stripe = Stripe(
            centers=centers,
            peak=peak,
            width_px=width_px,
            labels=labels,
            saturated=saturated,
            axis="rows" if config.vertical else "columns",
            image_size=(width, height),
            threshold=float(threshold),
            noise_sigma=noise,
            competing=competing,
            reexamined=int(rest.size),
        )
        return stripe, False

    def _plan(self, shape: tuple[int, ...]) -> _BandPlan | None:
        """The band's rows and flat index for frames of ``shape`` (cached); None if it cannot be cut."""
        key = (shape[0], shape[1], self._wide)
        if self._plan_key != key:
            self._plan_key, self._plan_cached = key, _BandPlan.of(shape, self.config, self.band_px, self._wide)
        return self._plan_cached

    def _threshold(
        self, on1: np.ndarray, off1: np.ndarray, layout: _Layout, pred: np.ndarray
    ) -> tuple[float, float]:
        """The peak threshold and the noise sigma (grey levels), the noise measured every few pairs.

        The noise comes from every :data:`_NOISE_STEP`-th profile row of the difference, the
        rows near the predicted line left out, as :func:`extract_stripe` measures it.
        """
        config = self.config
        if config.threshold is not None:
            return float(config.threshold), math.nan
        if self._noise_age < self.noise_every and math.isfinite(self._noise):
            self._noise_age += 1
            noise = self._noise
        else:  # every few pairs (and after every full search): the sparse rows again
            if layout.vertical:  # profile rows are image columns
                on_s = np.ascontiguousarray(on1[:, ::_NOISE_STEP].T)
                off_s = np.ascontiguousarray(off1[:, ::_NOISE_STEP].T)
            else:
                on_s, off_s = on1[::_NOISE_STEP], off1[::_NOISE_STEP]
            peak_row = np.fmax(np.rint(pred), 0.0).astype(np.intp)  # NaN: row 0
            noise = _sample_noise(cv2.subtract(on_s, off_s), _NOISE_STEP, peak_row, 3 * _window_reach(config))
            self._noise, self._noise_age = noise, 0
        return max(config.min_threshold, config.threshold_sigmas * noise), noise
