"""The eight real frames of other scanners (``shared/data/realstripe``), scored against their references.

Each folder holds ``laser_on.jpg`` (and ``laser_off.jpg`` where the camera gave one), and
``reference.npy``: the line centre per column (per row for the vertical line), made apart
from this project, NaN where it holds no reliable line (the folder READMEs say how). The
frames are read from ``shared/`` beside the repository (or ``$TRISCAN_SHARED``), never copied
into it. ``triscan-bench stripe`` reports :func:`evaluate`; ``tests/test_stripe_realstripe.py``
asserts the goals on the same cases.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from triscan.agent.stripe import StripeConfig, extract_stripe
from triscan.tools.shared_data import REALSTRIPE_DIR

log = logging.getLogger(__name__)

__all__ = ["CASES", "MAX_WIDTH_PX", "REALSTRIPE_DIR", "RealFrame", "Score", "evaluate", "score"]

#: the stripe width limit a user sets for these cameras (``--max-width-px 40``): their lines
#: are up to ~20 px half-width (the references' own limit)
MAX_WIDTH_PX = 40.0


@dataclass(frozen=True)
class RealFrame:
    """One real frame: its folder under :data:`REALSTRIPE_DIR` and its line's direction."""

    name: str
    vertical: bool = False

    def on_path(self, root: Path) -> Path:
        """The ON image."""
        return root / self.name / "laser_on.jpg"

    def off_path(self, root: Path) -> Path | None:
        """The OFF image, or ``None`` where the camera gave none."""
        p = root / self.name / "laser_off.jpg"
        return p if p.is_file() else None

    def reference(self, root: Path) -> np.ndarray:
        """(N,) float64 reference centre per column (per row if vertical), px, NaN = none."""
        return np.asarray(np.load(root / self.name / "reference.npy"), dtype=np.float64)


#: the eight frames, in the order of the folder README's table
CASES: tuple[RealFrame, ...] = (
    RealFrame("fabscanpi/scan_1_1_000"),
    RealFrame("fabscanpi/calib_072"),
    RealFrame("laser-range-finder/sample2"),
    RealFrame("laser-range-finder/sample4"),
    RealFrame("laser-range-finder/sample5"),
    RealFrame("lindner-3d_scanner/frame", vertical=True),
    RealFrame("laser_line_striping/img0020"),
    RealFrame("laser_line_striping/img0040"),
)


@dataclass(frozen=True)
class Score:
    """How found centres compare with a reference, over the reference's columns.

    Attributes
    ----------
    coverage : float
        Fraction of the reference's columns (non-NaN entries) where a centre was found.
    median_px, p90_px : float
        Median and 90th percentile of ``|found − reference|`` where both exist, px (NaN if
        none).
    n_reference : int
        Number of reference columns.
    """

    coverage: float
    median_px: float
    p90_px: float
    n_reference: int


def score(centers: np.ndarray, reference: np.ndarray) -> Score:
    """Score found centres against a reference.

    Parameters
    ----------
    centers, reference : np.ndarray
        (N,) float, px, NaN where none; same length.

    Returns
    -------
    Score

    Raises
    ------
    ValueError
        If the lengths differ.
    """
    centers = np.asarray(centers, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.float64)
    if centers.shape != reference.shape:
        raise ValueError(f"expected centers of shape {reference.shape}, got {centers.shape}")
    ref = np.isfinite(reference)
    both = ref & np.isfinite(centers)
    err = np.abs(centers[both] - reference[both])
    n = int(ref.sum())
    return Score(
        coverage=float(both.sum() / n) if n else float("nan"),
        median_px=float(np.median(err)) if err.size else float("nan"),
        p90_px=float(np.percentile(err, 90)) if err.size else float("nan"),
        n_reference=n,
    )


def evaluate(root: Path = REALSTRIPE_DIR) -> list[dict[str, object]]:
    """Every frame as a user runs it, today's signal and the difference of old beside it.

    "now": ``StripeConfig(max_width_px=40, vertical=...)`` with the OFF frame where there is
    one and none otherwise (the automatic signal). "before": what the extractor gave before
    the ON-only signal, with an all-black OFF frame where there is none
    (``signal="difference"``).

    Parameters
    ----------
    root : Path
        The ``realstripe`` folder.

    Returns
    -------
    list of dict
        Per frame: ``name``, ``n_reference``, and ``coverage``, ``median_px``, ``p90_px`` for
        ``"now"`` and ``"before"``.
    """
    rows: list[dict[str, object]] = []
    for case in CASES:
        on = cv2.imread(str(case.on_path(root)), cv2.IMREAD_COLOR)
        off_p = case.off_path(root)
        off = None if off_p is None else cv2.imread(str(off_p), cv2.IMREAD_COLOR)
        if on is None or (off_p is not None and off is None):
            raise FileNotFoundError(f"cannot read the frames of {case.name} in {root}")
        ref = case.reference(root)
        cfg = StripeConfig(max_width_px=MAX_WIDTH_PX, vertical=case.vertical)
        now = score(extract_stripe(on, off, cfg).centers, ref)
        old_cfg = StripeConfig(max_width_px=MAX_WIDTH_PX, vertical=case.vertical, signal="difference")
        old_off = np.zeros_like(on) if off is None else off
        before = score(extract_stripe(on, old_off, old_cfg).centers, ref)
        rows.append(
            {
                "name": case.name,
                "n_reference": now.n_reference,
                "now": {k: round(v, 3) for k, v in _figures(now).items()},
                "before": {k: round(v, 3) for k, v in _figures(before).items()},
            }
        )
        log.debug("%s: %s (before %s)", case.name, now, before)
    return rows


def _figures(s: Score) -> dict[str, float]:
    return {"coverage": s.coverage, "median_px": s.median_px, "p90_px": s.p90_px}
