"""The line signal image the stripe extractor searches: from an ON/OFF pair, or from ON alone.

:func:`extract_stripe <triscan.agent.stripe.extract_stripe>` finds, per profile, the peak of
one single-channel image, the *line signal*. This module makes that image:

``"difference"``
    ``ON − OFF`` of the selected channel, saturating at 0 — the classic pair, where the OFF
    frame takes the scene away.
``"contrast"``
    ON alone (no OFF frame, or an all-black one: a robot that moves sees its floor in
    daylight without a clean OFF frame). The laser channel minus the stronger of the other
    two (``R − max(G, B)`` for a red laser) is 0 on white and grey things however bright
    they are in the laser channel, and small on warm surfaces. Where the laser channel
    saturates, the line's core turns white (the other channels clip too) and its contrast
    drops to 0, so a saturated pixel with laser-coloured pixels on both sides along the
    profile counts as line: the halo's contrast nearby plus 4× how far ``max(G, B)`` rose
    above its nearby floor — continuous where only R clips, and above a saturated halo or
    glow, where only the white core marks the line. The signal is then smoothed along the
    line (a Gaussian across the profiles, ``along_sigma_px``): a single frame's texture and
    JPEG chroma noise are its noise, and averaging a few neighbouring profiles lifts the
    line above them. Grey frames have no colour: their signal is the frame itself.

and, optionally, a **local background removal along the profile** (``"opening"``): the
signal minus its grey opening with a flat 1-D element of ``2·max_width_px + 1`` px along
the profile (a top-hat), then minus the median of what is left. It takes away ambient light,
texture broader than a line and a broad glow pedestal — light the laser scatters inside an
object — and keeps a line up to ``max_width_px`` FWHM: a flat element of twice the FWHM
reaches 6 % of a Gaussian's peak on both sides, so the opening under the line is the
pedestal, not the line. The opening runs on blocks of ``element/8`` samples (the minima of
each block, opened, interpolated back): a pedestal has no detail finer than that, and it
costs a third of the exact opening.

``signal="auto"`` takes ``"contrast"`` when OFF is ``None`` or all black and
``"difference"`` otherwise; ``background="auto"`` removes the background for ``"contrast"``
(a single frame carries the whole scene) and not for ``"difference"`` (the OFF frame already
took it away), so ordinary pairs give exactly the classic difference.
``docs/stripe.md`` ("Real data") has the measurements behind these choices.

Pure maths: arrays in, arrays out; whole-array OpenCV/numpy operations, no loop over pixels.
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Sequence
from types import ModuleType
from typing import NamedTuple

import cv2
import numpy as np

log = logging.getLogger(__name__)

__all__ = [
    "BACKGROUNDS",
    "SIGNALS",
    "LineSignal",
    "background_element_px",
    "is_black",
    "line_signal",
    "remove_background",
    "resolve_modes",
]

#: line-signal modes (``StripeConfig.signal``)
SIGNALS: tuple[str, ...] = ("auto", "difference", "contrast")
#: background removals along the profile (``StripeConfig.background``)
BACKGROUNDS: tuple[str, ...] = ("auto", "none", "opening")

#: a saturated pixel counts as the line's white core when a pixel within this fraction of
#: ``max_width_px`` on each side along the profile is laser-coloured
_CORE_REACH = 0.5
#: laser-coloured: the laser channel exceeds the stronger other one by this fraction of the
#: saturation level
_COLOUR_LEVEL = 1.0 / 8.0
#: where the laser channel clips, each grey level the other channels rose counts this many in
#: the laser channel: a red line reaches G and B at about 0.1–0.25 of its R response (the
#: unclipped flanks of the real frames), so 4 is the low end (closest to continuity)
_CROSSTALK_GAIN = 4.0
#: saturated, for the white core: within this fraction of the saturation level (JPEG rings)
_SATURATED = 0.99
#: every how many lines the background level (median of the top-hat) samples
_MEDIAN_STRIDE = 8


class LineSignal(NamedTuple):
    """The image the extractor searches, and how it was made (a tuple: cheap to make per pair).

    Attributes
    ----------
    on1 : np.ndarray
        (H, W) the selected channel of the ON frame, same dtype as ON, grey levels (the
        saturation test reads it).
    signal : np.ndarray
        (H, W) uint8 or uint16 line signal, grey levels of the laser channel; C-contiguous,
        image layout (not transposed for vertical lines).
    mode : str
        ``"difference"`` or ``"contrast"``, what ``"auto"`` resolved to.
    background : str
        ``"none"`` or ``"opening"``, what ``"auto"`` resolved to.
    """

    on1: np.ndarray
    signal: np.ndarray
    mode: str
    background: str


def is_black(frame: np.ndarray | None) -> bool:
    """Whether a frame is absent or holds no light at all (every pixel 0).

    Real OFF frames hold ambient light almost everywhere, so their middle line decides them
    in about a µs; only a frame whose middle line is all 0 is checked in full.

    Parameters
    ----------
    frame : np.ndarray or None
        (H, W) or (H, W, 3) uint8/uint16 frame.
    """
    if frame is None:
        return True
    if np.count_nonzero(frame[frame.shape[0] // 2]):
        return False
    return not np.count_nonzero(frame)


def resolve_modes(signal: str, background: str, off: np.ndarray | None) -> tuple[str, str]:
    """What ``"auto"`` means for this OFF frame.

    Parameters
    ----------
    signal, background : str
        One of :data:`SIGNALS`, one of :data:`BACKGROUNDS`.
    off : np.ndarray or None
        The OFF frame, or ``None``.

    Returns
    -------
    tuple of str
        ``(mode, background)``: ``"contrast"`` when OFF is absent or black, else
        ``"difference"``; ``"opening"`` for ``"contrast"``, else ``"none"``, unless forced.
    """
    if signal not in SIGNALS:
        raise ValueError(f"expected signal in {list(SIGNALS)}, got {signal!r}")
    if background not in BACKGROUNDS:
        raise ValueError(f"expected background in {list(BACKGROUNDS)}, got {background!r}")
    mode = signal
    if mode == "auto":
        mode = "contrast" if is_black(off) else "difference"
    bg = background
    if bg == "auto":
        bg = "opening" if mode == "contrast" else "none"
    return mode, bg


def background_element_px(max_width_px: float) -> int:
    """Length of the flat element of the background opening, px (odd).

    ``2·max_width_px + 1``: the widest accepted line (FWHM ``max_width_px``) falls to 6 % of
    its peak within half of it on each side, so the opening passes under the line.
    """
    return 2 * math.ceil(max_width_px) + 1


def _median_level(image: np.ndarray) -> int:
    """Median of every :data:`_MEDIAN_STRIDE`-th line of a uint8/uint16 image (histogram)."""
    counts = np.bincount(image[::_MEDIAN_STRIDE].reshape(-1))
    return int(np.searchsorted(np.cumsum(counts), 0.5 * counts.sum()))


def _opening_exact(signal: np.ndarray, element_px: int, vertical: bool) -> np.ndarray:
    """Grey opening along the profile with a flat element of ``element_px`` samples."""
    shape = (1, element_px) if vertical else (element_px, 1)
    kernel = np.ones(shape, dtype=np.uint8)
    return cv2.morphologyEx(signal, cv2.MORPH_OPEN, kernel, borderType=cv2.BORDER_REPLICATE)


def _opening_blocks(signal: np.ndarray, element_px: int, vertical: bool) -> np.ndarray:
    """Grey opening along the profile on blocks of ``element_px // 8`` samples.

    The minima of blocks of ``B`` samples along the profile, opened with ``ceil(element_px /
    B)`` blocks and interpolated back linearly: the same broad background at an eighth of
    the cost of the exact opening (a broad pedestal has no detail finer than a block).
    """
    block = max(1, element_px // 8)
    if block == 1:
        return _opening_exact(signal, element_px, vertical)
    x = signal.T if vertical else signal  # profiles along axis 0 (a view)
    n_prof, n_lines = x.shape
    nb = -(-n_prof // block)
    if nb * block != n_prof:  # pad the last block with its last sample
        x = np.concatenate([x, np.repeat(x[-1:], nb * block - n_prof, axis=0)])
    mins = x.reshape(nb, block, n_lines).min(axis=1)
    k = np.ones((-(-element_px // block), 1), dtype=np.uint8)
    small = cv2.morphologyEx(mins, cv2.MORPH_OPEN, k, borderType=cv2.BORDER_REPLICATE)
    # block k's value belongs to its centre, sample k·B + (B−1)/2
    up = cv2.resize(small, (n_lines, nb * block), interpolation=cv2.INTER_LINEAR)[:n_prof]
    return np.ascontiguousarray(up.T) if vertical else up


def remove_background(signal: np.ndarray, element_px: int, vertical: bool) -> np.ndarray:
    """Signal minus its grey opening along the profile, minus the median that leaves.

    The opening (erosion then dilation with a flat 1-D element) passes under every structure
    narrower than the element and follows everything broader — ambient light, texture
    wider than a line, a glow pedestal — so ``signal − opening`` keeps the line on a floor
    of noise. Since the opening runs along the lower envelope of the noise, that floor
    sits a few sigma above 0; its median (a sparse sample) is subtracted too, so the noise
    is centred on 0 as in an ON−OFF difference and the automatic threshold reads it the same.

    Parameters
    ----------
    signal : np.ndarray
        (H, W) uint8 or uint16, grey levels.
    element_px : int
        Length of the flat structuring element along the profile, px; structures narrower
        than it survive, broader ones (ambient, glow) are removed.
    vertical : bool
        ``False``: profiles run along image columns (axis 0); ``True``: along rows.

    Returns
    -------
    np.ndarray
        (H, W) same dtype, ``max(signal − opening(signal) − median, 0)``.
    """
    hat = cv2.subtract(signal, _opening_blocks(signal, element_px, vertical))
    level = _median_level(hat)
    return hat - np.minimum(hat, level) if level > 0 else hat


def _colour_contrast(
    planes: Sequence[np.ndarray],
    index: int,
    max_width_px: float,
    saturation_level: int,
    vertical: bool,
) -> np.ndarray:
    """Laser-channel excess over the stronger other channel, the white saturated core as line.

    Parameters
    ----------
    planes : tuple of np.ndarray
        The three (H, W) uint8/uint16 planes of the BGR ON frame, grey levels.
    index : int
        Plane of the laser (2 = red).
    max_width_px : float
        Widest accepted line, px: a saturated pixel is core if laser-coloured pixels lie within
        ``max_width_px / 2`` of it on both sides along the profile.
    saturation_level : int
        Saturated value of the laser channel, grey levels.
    vertical : bool
        Profiles run along image rows.

    Returns
    -------
    np.ndarray
        (H, W) ``L − max(A, B)`` (0 where negative), grey levels; on the white core the
        halo's contrast plus :data:`_CROSSTALK_GAIN` × the rise of ``max(A, B)`` above its
        floor within the reach. The planes' dtype when there is no core, else uint16
        (clipped at 65535).
    """
    lc = planes[index]
    a, b = (planes[i] for i in range(3) if i != index)
    other = cv2.max(a, b)
    excess = cv2.subtract(lc, other)  # saturates at 0
    saturated = (lc >= math.ceil(_SATURATED * saturation_level)).view(np.uint8)
    if not saturated.any():
        return excess
    coloured = (excess >= math.ceil(_COLOUR_LEVEL * saturation_level)).view(np.uint8)
    reach = max(1, math.ceil(_CORE_REACH * max_width_px))
    # laser-coloured somewhere in [x - reach, x] and somewhere in [x, x + reach] (profile axis)
    if vertical:
        k, before, both = np.ones((1, reach + 1), np.uint8), (reach, 0), np.ones((1, 2 * reach + 1), np.uint8)
    else:
        k, before, both = np.ones((reach + 1, 1), np.uint8), (0, reach), np.ones((2 * reach + 1, 1), np.uint8)
    left = cv2.dilate(coloured, k, anchor=before, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    right = cv2.dilate(coloured, k, anchor=(0, 0), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    core = cv2.findNonZero(cv2.bitwise_and(cv2.bitwise_and(saturated, left), right))
    if core is None:
        return excess
    xs, ys = np.asarray(core, dtype=np.intp).reshape(-1, 2).T  # (N, 1, 2) or (N, 2) by OpenCV version
    # the halo's contrast where the laser channel clips, plus how far the other channels rose
    # above their floor nearby, scaled to the laser channel (the light it no longer shows)
    halo = cv2.dilate(excess, both, borderType=cv2.BORDER_REPLICATE)
    floor = cv2.erode(other, both, borderType=cv2.BORDER_REPLICATE)
    rise = (other[ys, xs] - floor[ys, xs]).astype(np.float32)
    value = halo[ys, xs].astype(np.float32) + np.float32(_CROSSTALK_GAIN) * rise
    out = excess.astype(np.uint16)
    out[ys, xs] = np.minimum(value, 65535.0).astype(np.uint16)
    return out


def _smooth_along_line(signal: np.ndarray, sigma_px: float, vertical: bool) -> np.ndarray:
    """1-D Gaussian across the profiles (along the line), 3-sigma kernel, same dtype."""
    size = 2 * math.ceil(3.0 * sigma_px) + 1
    if vertical:  # profiles along rows: the line runs down the image
        return cv2.GaussianBlur(signal, (1, size), sigmaX=0.1, sigmaY=sigma_px)
    return cv2.GaussianBlur(signal, (size, 1), sigmaX=sigma_px, sigmaY=0.1)


@functools.cache
def _stripe_module() -> ModuleType:
    """:mod:`triscan.agent.stripe` (its channel names and selection), imported on first use:
    it imports this module."""
    from triscan.agent import stripe

    return stripe


def line_signal(
    on: np.ndarray,
    off: np.ndarray | None,
    *,
    channel: str = "red",
    signal: str = "auto",
    background: str = "auto",
    max_width_px: float = 48.0,
    saturation_level: int = 255,
    vertical: bool = False,
    along_sigma_px: float = 2.0,
) -> LineSignal:
    """The image in which the extractor looks for the line, from ON and (maybe) OFF.

    Parameters
    ----------
    on : np.ndarray
        (H, W) grey or (H, W, 3) BGR ON frame, uint8 or uint16, grey levels (checked by the
        caller).
    off : np.ndarray or None
        OFF frame of the same shape and dtype, or ``None`` (ON-only).
    channel : str
        Laser channel, a key of :data:`triscan.agent.stripe.CHANNELS`; ``"grey"`` (luma)
        has no colour contrast: ``"contrast"`` then uses luma with the background removal.
    signal : str
        One of :data:`SIGNALS`.
    background : str
        One of :data:`BACKGROUNDS`.
    max_width_px : float
        Widest accepted line (FWHM), px: sets the background element and the core's reach.
    saturation_level : int
        ON value at which a pixel is saturated, grey levels.
    vertical : bool
        The line is vertical: profiles run along image rows.
    along_sigma_px : float
        Sigma of the Gaussian along the line (across profiles) applied to a ``"contrast"``
        signal, px; 0 = off. A single frame's texture and chroma noise are its noise, and
        a few neighbouring profiles averaged raise the line above them.

    Returns
    -------
    LineSignal
        The ON channel, the signal and the modes ``"auto"`` resolved to.

    Raises
    ------
    ValueError
        On an unknown mode, or ``signal="difference"`` without an OFF frame.
    """
    stripe = _stripe_module()
    if signal == "auto" and background == "auto" and not is_black(off):
        # the common case, a real pair: the classic difference and nothing more
        on1 = stripe.select_channel(on, channel)
        return LineSignal(on1, cv2.subtract(on1, stripe.select_channel(off, channel)), "difference", "none")
    select_channel = stripe.select_channel
    mode, bg = resolve_modes(signal, background, off)
    index = stripe.CHANNELS[channel] if on.ndim == 3 else None
    if mode == "difference":
        if off is None:
            raise ValueError("expected an OFF frame for signal 'difference', got None")
        on1 = select_channel(on, channel)
        out = cv2.subtract(on1, select_channel(off, channel))
    elif index is None:  # grey frames, or luma: no colour to contrast
        on1 = out = select_channel(on, channel)
    else:
        planes = [np.asarray(p) for p in cv2.split(on)]
        on1 = planes[index]
        out = _colour_contrast(planes, index, max_width_px, saturation_level, vertical)
    if mode == "contrast" and along_sigma_px > 0:
        out = _smooth_along_line(out, along_sigma_px, vertical)
    if bg == "opening":
        out = remove_background(out, background_element_px(max_width_px), vertical)
    if log.isEnabledFor(logging.DEBUG):
        log.debug("line signal: %s, background %s, %s", mode, bg, out.dtype)
    return LineSignal(on1=on1, signal=np.ascontiguousarray(out), mode=mode, background=bg)
