"""Hard synthetic stripe cases: specks, glints and a second laser line over a textured scene.

A generator over ranges, not one image: every case draws its settings from the ranges of
issue 14 with a seeded generator, so the tests and ``triscan-bench stripe`` see many
different frames and the same ones on every run:

- sensor noise sigma 2–4 grey levels per frame on a textured background;
- isolated bright pixels (+100…+150, hot pixels and dust) at about one per 10–20 columns, in
  the ON frame only;
- glint blobs of 3×3 to 6×6 px (shiny objects), ON frame only;
- a curved line of sigma 1–2 px and amplitude 80–160 grey levels;
- optionally a second laser line (another robot's: the same 650 nm) crossing the first or
  running parallel to it, present in the ON frame only (its laser was on during our ON
  frame and off during our OFF frame, the case that survives the subtraction).

:func:`sweep_sequence` renders the pairs of a sweep, where the line moves a few pixels per
joint step, for the tracking benchmark. Pure maths (arrays out); used by tests and tools.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["StripeCase", "draw_case", "render_case", "score", "sweep_sequence"]


@dataclass(frozen=True)
class StripeCase:
    """Settings of one synthetic pair (all lengths px, intensities grey levels).

    Attributes
    ----------
    width, height : int
        Frame size.
    noise : float
        Sigma of each frame's Gaussian noise.
    ambient : float
        Mean background level; a texture of about ±ambient/3 is added.
    amplitude, sigma_px : float
        Peak and Gaussian sigma of the line.
    curve_px, base_row : float
        Amplitude of the line's bend and its mean row.
    specks_per_column : float
        Expected isolated bright pixels per column (0.05–0.1 = one per 10–20 columns).
    speck_range : tuple of float
        Brightness added by a speck, low and high.
    glints : int
        Number of glint blobs, each 3×3 to 6×6 px and 120–250 bright.
    second : str
        ``"none"``, ``"crossing"`` or ``"parallel"``: another laser line in the ON frame.
    second_offset_px : float
        Mean row offset of the second line from the first (parallel), px.
    """

    width: int = 640
    height: int = 480
    noise: float = 3.0
    ambient: float = 60.0
    amplitude: float = 120.0
    sigma_px: float = 1.5
    curve_px: float = 40.0
    base_row: float = 240.0
    specks_per_column: float = 0.07
    speck_range: tuple[float, float] = (100.0, 150.0)
    glints: int = 2
    second: str = "none"
    second_offset_px: float = 40.0


def draw_case(rng: np.random.Generator, second: str = "none", **over: float) -> StripeCase:
    """A case with settings drawn from the ranges of the module docstring.

    Parameters
    ----------
    rng : numpy.random.Generator
    second : str
        ``"none"``, ``"crossing"`` or ``"parallel"``.
    **over
        Fields to fix instead of drawing (e.g. ``noise=3.0``).
    """
    drawn = dict(
        noise=rng.uniform(2.0, 4.0),
        ambient=rng.uniform(30.0, 90.0),
        amplitude=rng.uniform(80.0, 160.0),
        sigma_px=rng.uniform(1.0, 2.0),
        curve_px=rng.uniform(10.0, 60.0),
        base_row=rng.uniform(150.0, 330.0),
        specks_per_column=1.0 / rng.uniform(10.0, 20.0),
        glints=int(rng.integers(1, 4)),
        second_offset_px=float(rng.choice([-1.0, 1.0]) * rng.uniform(12.0, 80.0)),
    )
    drawn.update(over)
    return StripeCase(second=second, **drawn)  # type: ignore[arg-type]


def erf(x: np.ndarray) -> np.ndarray:
    """Error function of an array (``math.erf`` per element; the bands are small)."""
    return np.vectorize(math.erf, otypes=[np.float64])(x)


def line_image(h: int, w: int, centers: np.ndarray, amplitude: float, sigma_px: float) -> np.ndarray:
    """Light of a Gaussian line integrated over each pixel's rows.

    Parameters
    ----------
    h, w : int
        Frame size, px.
    centers : np.ndarray
        (W,) float64 line row per column, px; NaN where the line is absent.
    amplitude, sigma_px : float
        Peak (grey levels) and sigma (px) of the profile before pixel integration.

    Returns
    -------
    np.ndarray
        (H, W) float64, grey levels.
    """
    out = np.zeros((h, w))
    ok = np.isfinite(centers)
    c = np.where(ok, centers, -1e6)
    rows = np.arange(h, dtype=np.float64)[:, None]
    r, col = np.nonzero(np.abs(rows - c[None, :]) < 8 * sigma_px + 2)
    s2 = math.sqrt(2.0) * sigma_px
    lo = (r - 0.5 - c[col]) / s2
    hi = (r + 0.5 - c[col]) / s2
    out[r, col] = amplitude * sigma_px * math.sqrt(math.pi / 2) * (erf(hi) - erf(lo))
    return out


def _texture(h: int, w: int, ambient: float, phase: float) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    return ambient * (
        1.0 + (np.sin(xx / 17.0 + phase) * np.cos(yy / 23.0) + 0.5 * np.sin((xx + yy) / 7.0 + phase)) / 4.5
    )


def _curve(case: StripeCase, rng: np.random.Generator) -> np.ndarray:
    x = np.arange(case.width)
    phase = rng.uniform(0, 2 * np.pi)
    return (
        case.base_row
        + rng.uniform(-0.5, 0.5)
        + case.curve_px * np.sin(2 * np.pi * x / case.width * rng.uniform(0.6, 1.6) + phase)
        + rng.uniform(-0.03, 0.03) * (x - case.width / 2)
    )


def _second_line(case: StripeCase, first: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(W,) rows of the other robot's line, NaN where it is absent."""
    w, h = case.width, case.height
    x = np.arange(w, dtype=np.float64)
    if case.second == "parallel":
        other = first + case.second_offset_px + 3.0 * np.sin(x / w * 3.0 + rng.uniform(0, 6))
        span = int(rng.integers(w // 3, w + 1))
        start = int(rng.integers(0, w - span + 1))
        keep = (x >= start) & (x < start + span)
    elif case.second == "crossing":
        mid = int(rng.integers(w // 4, 3 * w // 4))
        slope = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.15, 0.6))
        other = first[mid] + slope * (x - mid)
        half = int(rng.integers(w // 6, w // 3))
        keep = np.abs(x - mid) < half
    else:
        return np.full(w, np.nan)
    keep &= (other > 10) & (other < h - 10)
    return np.where(keep, other, np.nan)


def render_case(
    case: StripeCase, rng: np.random.Generator, centers: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Render one ON/OFF pair of a case.

    Parameters
    ----------
    case : StripeCase
    rng : numpy.random.Generator
        Source of the curve, texture phase, specks, glints and noise.
    centers : np.ndarray, optional
        (W,) float64 rows of the line to draw instead of a random curve (sweeps).

    Returns
    -------
    on, off : np.ndarray
        (H, W) uint8 frames.
    truth : np.ndarray
        (W,) float64 true row of OUR line per column, px.
    other : np.ndarray
        (W,) float64 row of the second line, px, NaN where there is none.
    """
    h, w = case.height, case.width
    truth = _curve(case, rng) if centers is None else np.asarray(centers, dtype=np.float64)
    other = _second_line(case, truth, rng)
    texture = _texture(h, w, case.ambient, rng.uniform(0, 6))
    light = line_image(h, w, truth, case.amplitude, case.sigma_px)
    if np.isfinite(other).any():
        light += line_image(h, w, other, rng.uniform(0.7, 1.3) * case.amplitude, rng.uniform(1.0, 2.0))
    n_specks = rng.poisson(case.specks_per_column * w)
    sr = rng.integers(0, h, n_specks)
    sc = rng.integers(0, w, n_specks)
    light[sr, sc] += rng.uniform(*case.speck_range, n_specks)
    for _ in range(case.glints):
        gh, gw = (int(v) for v in rng.integers(3, 7, 2))
        gr, gc = int(rng.integers(0, h - gh)), int(rng.integers(0, w - gw))
        yy, xx = np.mgrid[0:gh, 0:gw]
        blob = np.exp(-(((yy - (gh - 1) / 2) / (gh / 2.5)) ** 2 + ((xx - (gw - 1) / 2) / (gw / 2.5)) ** 2))
        light[gr : gr + gh, gc : gc + gw] += rng.uniform(120.0, 250.0) * blob
    off = texture + rng.normal(0.0, case.noise, (h, w))
    on = texture + light + rng.normal(0.0, case.noise, (h, w))
    return _to8(on), _to8(off), truth, other


def _to8(a: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(a), 0, 255).astype(np.uint8)


def sweep_sequence(
    case: StripeCase, rng: np.random.Generator, n_pairs: int = 30, step_px: float = 2.0,
    second_fraction: float = 0.5,
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """The pairs of a sweep: the line moves about ``step_px`` rows per joint step.

    The motion differs per column (nearer surfaces move more), as a joint step does to a
    line on a scene of several depths. The second line of ``case`` (if any) shows in a
    pair with probability ``second_fraction``: another robot's laser, on its own clock,
    survives our subtraction only in the pairs where it was on for our ON frame and off for
    our OFF frame (a quarter of them for an independent 50 % blink; the simulator's facing
    robots show 2 in 8). Returns :func:`render_case` tuples, in order.
    """
    first = _curve(case, rng)
    x = np.arange(case.width)
    gain = 1.0 + 0.4 * np.sin(2 * np.pi * x / case.width + rng.uniform(0, 6))
    out = []
    for k in range(n_pairs):
        centers = first + k * step_px * gain
        centers = np.where((centers > 5) & (centers < case.height - 6), centers, np.nan)
        shown = case if rng.uniform() < second_fraction else dataclasses.replace(case, second="none")
        out.append(render_case(shown, rng, centers))
    return out


def score(
    found: np.ndarray, truth: np.ndarray, other: np.ndarray, competing: np.ndarray | None = None,
    false_px: float = 3.0,
) -> dict[str, float]:
    """How an extractor did on one pair.

    Parameters
    ----------
    found : np.ndarray
        (W,) float64 centres found, px, NaN where none.
    truth, other : np.ndarray
        (W,) float64 our line and the second line, px (NaN where absent).
    competing : np.ndarray, optional
        (W,) bool columns the extractor flagged as competing.
    false_px : float
        A centre farther than this from our line is a false point, px.

    Returns
    -------
    dict
        ``columns`` (where our line is and no other line lies within 3 px of it: a column
        with two lines that close must be flagged, not measured), ``found`` of those,
        ``sq_err_px2`` summed over found true points, ``true_points``, ``false_points``
        (found centres more than ``false_px`` from our line), ``close_columns`` and
        ``close_flagged``.
    """
    has = np.isfinite(truth)
    with np.errstate(invalid="ignore"):
        close = has & np.isfinite(other) & (np.abs(other - truth) <= 3.0)
    ok = np.isfinite(found)
    with np.errstate(invalid="ignore"):
        err = np.abs(found - truth)
    false = ok & ~(err <= false_px)
    true = ok & (err <= false_px)
    cols = has & ~close
    flagged = np.zeros_like(has) if competing is None else np.asarray(competing, dtype=bool)
    return {
        "columns": float(cols.sum()),
        "found": float((cols & true).sum()),
        "sq_err_px2": float(np.sum(err[true & cols] ** 2)),
        "true_points": float((true & cols).sum()),
        "false_points": float(false.sum()),
        "close_columns": float(close.sum()),
        "close_flagged": float((close & (flagged | ~ok)).sum()),
    }
