"""The paper's stripe pipeline (section III-B), as the baseline the accuracy benchmarks beat.

1. Image A (laser ON) minus image B (laser OFF).
2. Gaussian filter, then a fixed grey threshold: a binary image of the laser lines.
3. "Particle filtering": 2-D connected components (8-connected); components below the
   length, area or thickness thresholds, or thicker than a line can be, are removed.
4. The binary line's centroid in every column (row for a vertical line): the mean row of
   the remaining line pixels, unweighted — the paper stores the lines in binary format.

It returns the same :class:`~triscan.agent.stripe.Stripe` as the project's extractor, so
benchmarks compare the two on equal terms. This is a faithful, reasonable rendering of a
pipeline the paper only outlines (LabView, no code); the thresholds are its free choices.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from triscan.agent.stripe import Stripe, select_channel

log = logging.getLogger(__name__)

__all__ = ["PaperConfig", "paper_stripe"]


@dataclass(frozen=True)
class PaperConfig:
    """Settings of :func:`paper_stripe`; lengths in px, intensities in grey levels.

    Attributes
    ----------
    channel : str
        ``"red"``, ``"green"``, ``"blue"`` or ``"grey"``; grey frames ignore it.
    vertical : bool
        ``True``: the line runs vertically, one centroid per image row.
    blur_ksize : int
        Odd size of the square Gaussian filter kernel, px.
    blur_sigma_px : float
        Sigma of the Gaussian filter, px.
    threshold : float
        Fixed grey threshold on the filtered difference.
    min_length_px : int
        A particle must extend at least this far along the line direction.
    min_area_px : int
        A particle must cover at least this many pixels.
    min_thickness_px, max_thickness_px : float
        Accepted mean thickness (area / length) of a particle.
    saturation_level : int
        ON-frame value counted as saturated.
    """

    channel: str = "red"
    vertical: bool = False
    blur_ksize: int = 5
    blur_sigma_px: float = 1.0
    threshold: float = 20.0
    min_length_px: int = 8
    min_area_px: int = 20
    min_thickness_px: float = 1.0
    max_thickness_px: float = 48.0
    saturation_level: int = 255

    def __post_init__(self) -> None:
        if self.blur_ksize < 1 or self.blur_ksize % 2 != 1:
            raise ValueError(f"expected an odd blur_ksize >= 1, got {self.blur_ksize}")
        for name in ("blur_sigma_px", "threshold", "min_thickness_px", "max_thickness_px"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"expected {name} finite and >= 0, got {value}")


def paper_stripe(on: np.ndarray, off: np.ndarray, config: PaperConfig | None = None) -> Stripe:
    """Extract the laser line the way the paper does.

    Parameters
    ----------
    on, off : np.ndarray
        (H, W) grey or (H, W, 3) BGR frames, uint8, grey levels; same shape.
    config : PaperConfig, optional
        Thresholds; the defaults suit 8-bit 640x480 frames.

    Returns
    -------
    Stripe
        ``centers`` = the binary line's centroid per column (per row if vertical), NaN
        where no particle survives; ``width_px`` = line pixels in the column; ``labels`` =
        the particle (0..K-1, ordered along the scan) holding most of the column's pixels.

    Raises
    ------
    ValueError
        On frames of a different shape or dtype, or that are not 2-D/3-channel.
    """
    config = PaperConfig() if config is None else config
    if not isinstance(on, np.ndarray) or not isinstance(off, np.ndarray):
        raise ValueError(f"expected numpy arrays, got {type(on).__name__}, {type(off).__name__}")
    if on.shape != off.shape or on.dtype != off.dtype:
        raise ValueError(
            f"expected frames of the same shape and dtype, got {on.shape} {on.dtype} "
            f"and {off.shape} {off.dtype}"
        )
    if on.ndim not in (2, 3) or on.size == 0:
        raise ValueError(f"expected (H, W) or (H, W, 3) frames, got {on.shape}")
    height, width = on.shape[:2]
    on1, off1 = select_channel(on, config.channel), select_channel(off, config.channel)
    if config.vertical:
        on1, off1 = cv2.transpose(on1), cv2.transpose(off1)
    n_prof, n_lines = on1.shape

    diff = cv2.subtract(on1, off1)
    blurred = cv2.GaussianBlur(diff, (config.blur_ksize, config.blur_ksize), config.blur_sigma_px)
    binary = (blurred >= config.threshold).astype(np.uint8)
    n_comp, comp, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    length = stats[:, cv2.CC_STAT_WIDTH]  # extent along the line (columns)
    area = stats[:, cv2.CC_STAT_AREA]
    with np.errstate(divide="ignore", invalid="ignore"):
        thickness = area / np.maximum(length, 1)
    keep = (
        (length >= config.min_length_px)
        & (area >= config.min_area_px)
        & (thickness >= config.min_thickness_px)
        & (thickness <= config.max_thickness_px)
    )
    keep[0] = False  # background
    mask = keep[comp]

    rows = np.arange(n_prof, dtype=np.float64)[:, None]
    count = mask.sum(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        centers = (mask * rows).sum(axis=0) / count
    found = count > 0
    centers = np.where(found, centers, np.nan)

    # label of each kept particle, ordered by its first column
    kept_ids = np.flatnonzero(keep)
    order = kept_ids[np.argsort(stats[kept_ids, cv2.CC_STAT_LEFT], kind="stable")]
    relabel = np.full(n_comp, -1, dtype=np.int32)
    relabel[order] = np.arange(order.size, dtype=np.int32)
    kept_comp = np.where(mask, comp, 0)
    labels = np.full(n_lines, -1, dtype=np.int32)
    if order.size:
        # the particle with most pixels in each column
        counts = np.stack([(kept_comp == c).sum(axis=0) for c in order])  # (K, L)
        labels = np.where(found, relabel[order[counts.argmax(axis=0)]], -1).astype(np.int32)

    lines = np.arange(n_lines)
    r = np.clip(np.nan_to_num(np.rint(centers), nan=0).astype(np.intp), 0, n_prof - 1)
    saturated = found & (on1[r, lines] >= config.saturation_level)
    log.debug("paper pipeline: %d particles kept of %d", order.size, n_comp - 1)
    return Stripe(
        centers=np.clip(centers, 0.0, n_prof - 1.0),
        peak=blurred.max(axis=0).astype(np.float32),
        width_px=np.where(found, count, np.nan).astype(np.float32),
        labels=labels,
        saturated=saturated,
        axis="rows" if config.vertical else "columns",
        image_size=(width, height),
        threshold=float(config.threshold),
    )
