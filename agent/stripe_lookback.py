"""A pair whose line competed where nothing said which line is ours, decided by a later pair.

A sweep's first pair has no prior: where another robot's line runs beside ours, the two compete
and the columns give no point (a single pair cannot tell them apart, :mod:`triscan.agent.stripe`);
mid-sweep, the columns where the last pair competed have no prediction either. A later pair often
can tell — the other robot's laser blinks on its own clock, so it is gone from about half of our
pairs — and the line moves only a joint step from one pair to the next. :class:`LookBack`
therefore holds such a pair (its frames and the caller's data for it) until a later pair's line
is there, then searches the held pair again with that line, moved back by the step measured where
both hold the line, as the prior (within the tracker's band), and gives it the line in the columns
that competed (a line much wider than the later one there, two lines merged, goes to the two-line
fit or gives no point); every other column stays as it was. Held pairs are
handed back first, so the order of the pairs is kept; the cost is a few pairs of delay, only for
such pairs.

Pure maths: it holds arrays between calls, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Generic, TypeVar

import numpy as np

from triscan.agent.stripe import Stripe, StripeTracker, _label_segments, extract_stripe

__all__ = ["LookBack", "back_prior", "revisit"]

T = TypeVar("T")


#: the per-column step between two pairs is smoothed by a running median over this many columns,
#: those of them where both hold the line (a column beside another line may hold a pulled centre)
STEP_MEDIAN_COLUMNS = 9


def back_prior(held: np.ndarray, later: np.ndarray, window: int = STEP_MEDIAN_COLUMNS) -> np.ndarray:
    """(L,) float64 where the held pair's line is expected: the later pair's line moved back by its step.

    The line moves a joint step from one pair to the next, by an amount that differs per column
    (nearer surfaces move more) and changes smoothly along the line. Where both pairs hold the
    line, that step is ``later - held``; its running median over the columns within
    ``window // 2`` that hold both is interpolated across the others (held beyond the ends, as
    ``np.interp``), and the later line is moved back by it. Where no column holds both, the
    later line as it is (within the tracker's band of the held one: the sweep's step is smaller
    than the band).

    Parameters
    ----------
    held, later : np.ndarray
        (L,) float centres of the held pair and of the later pair, px (NaN: none).
    window : int
        Columns of the running median (odd; 1: none).

    Returns
    -------
    np.ndarray
        (L,) float64 prior for the held pair, px, NaN where the later pair has no line.
    """
    held = np.asarray(held, dtype=np.float64)
    later = np.asarray(later, dtype=np.float64)
    step = later - held
    cols = np.flatnonzero(np.isfinite(step))
    if cols.size == 0:
        return later.copy()
    half = max(0, int(window) // 2)
    if half:  # over the columns within ``half`` that hold both (never across a gap to its far side)
        near = np.lib.stride_tricks.sliding_window_view(np.pad(step, half, constant_values=np.nan), 2 * half + 1)
        steps = np.nanmedian(near[cols], axis=1)
    else:
        steps = step[cols]
    return later - np.interp(np.arange(later.size), cols, steps)


def revisit(on: np.ndarray, off: np.ndarray | None, held: Stripe, later: Stripe, tracker: StripeTracker) -> Stripe:
    """The held pair's stripe with its competing columns searched again, the later pair's line as the prior.

    Parameters
    ----------
    on, off : np.ndarray
        The held pair's frames (as for :func:`~triscan.agent.stripe.extract_stripe`).
    held : Stripe
        What the tracker gave for them.
    later : Stripe
        The next pair's stripe: where its line is, ours was a joint step before — the prior is
        that line moved back by the step measured where both pairs hold the line
        (:func:`back_prior`), searched within the tracker's ``band_px``.
    tracker : StripeTracker
        Its ``config`` and ``band_px`` are used; its state is not touched.

    Returns
    -------
    Stripe
        ``held`` with the columns that competed there and are decided now given the line
        (chained again), except where the later pair has no width to compare with or the new
        answer is 1.3× wider than it and the two-line fit does not part it (two lines merged);
        the others unchanged.
    """
    assert held.competing is not None
    if not held.n_competing or not np.isfinite(later.centers).any():
        return held
    prior = back_prior(held.centers, later.centers)
    again = extract_stripe(on, off, tracker.config, prior=prior, prior_tol_px=tracker.band_px,
                           prior_width_px=later.width_px)
    take = held.competing & (again.labels >= 0) & np.isfinite(later.width_px)
    if not take.any():
        return held
    config = tracker.config
    centers, width_px, peak = held.centers.copy(), held.width_px.copy(), held.peak.copy()
    centers[take], width_px[take], peak[take] = again.centers[take], again.width_px[take], again.peak[take]
    found = (held.labels >= 0) | take
    labels = _label_segments(centers, found, config.max_jump_px, config.max_gap_px, config.min_segment_px)
    found = labels >= 0
    return replace(
        held, centers=np.where(found, centers, np.nan), width_px=np.where(found, width_px, np.float32(np.nan)),
        peak=peak, labels=labels, saturated=np.where(take, again.saturated, held.saturated),
        competing=held.competing & ~found,
    )


@dataclass
class _Held(Generic[T]):
    on: np.ndarray
    off: np.ndarray | None
    stripe: Stripe
    item: T


class LookBack(Generic[T]):
    """The pairs of a sweep through a tracker, pairs held back where a later one can decide their columns.

    A pair whose line competed, in at least ``min_columns`` columns, where the tracker had no
    prior (:attr:`StripeTracker.unprimed`: a sweep's first pair, or columns where the last pair
    competed) is held. So is each pair after it that competes in those columns
    too (the other robot's line still there, our track broken where it competed); the first
    pair that does not decides them, back to front: the held pair before it is searched again
    with its line as the prior, the one before with that result, and so on. At most
    ``max_held`` pairs wait: the oldest goes on as it is when one more would be held, and a
    sweep that ends hands the held pairs on as they are.

    Parameters
    ----------
    tracker : StripeTracker
        Extracts every pair (the caller resets it at each sweep, as before).
    min_columns : int, optional
        A pair is held when at least this many of its columns competed with no track, or, after
        a held pair, competed where that one did (default: the tracker's ``min_segment_px``).
    max_held : int
        At most this many pairs are held at once (each is a pair of delay: 6 at the default sweep's
        ~0.18 s a pair is ~1.1 s; the other robot's line, on our ON frame in half of our pairs, is
        in 7 pairs running once in 128 sweeps).

    Attributes
    ----------
    held_pairs, decided_columns : int
        Pairs held back so far, and the columns of theirs a later pair decided.
    """

    def __init__(self, tracker: StripeTracker, min_columns: int | None = None, max_held: int = 6) -> None:
        self.tracker = tracker
        self.min_columns = tracker.config.min_segment_px if min_columns is None else int(min_columns)
        self.max_held = max(1, int(max_held))
        self._held: list[_Held[T]] = []
        self.held_pairs = 0
        self.decided_columns = 0

    def push(self, on: np.ndarray, off: np.ndarray | None, item: T) -> tuple[Stripe, list[tuple[Stripe, T]]]:
        """Extract one pair of the sweep.

        Returns
        -------
        stripe : Stripe
            This pair's stripe as the tracker gave it (for what must act on it at once, such as the
            exposure of the next pair).
        ready : list of (Stripe, item)
            The pairs whose stripes are final now, in the order they were pushed: the held ones
            (decided by this pair) and this one, unless this one is held in turn.
        """
        stripe = self.tracker.extract(on, off)
        ready: list[tuple[Stripe, T]] = []
        if self._held:
            assert stripe.competing is not None and self._held[-1].stripe.competing is not None
            still = int(np.count_nonzero(self._held[-1].stripe.competing & stripe.competing))
            if still >= self.min_columns:
                if len(self._held) == self.max_held:  # the oldest waited long enough: on as it is
                    h = self._held.pop(0)
                    ready.append((h.stripe, h.item))
                self._hold(on, off, stripe, item)
                return stripe, ready
            ready = self._decide(stripe)
        if self.tracker.unprimed >= self.min_columns:
            self._hold(on, off, stripe, item)
        else:
            ready.append((stripe, item))
        return stripe, ready

    def flush(self) -> list[tuple[Stripe, T]]:
        """The held pairs as they are (the sweep ended, or stopped, before a later pair decided them)."""
        out = [(h.stripe, h.item) for h in self._held]
        self._held = []
        return out

    def _hold(self, on: np.ndarray, off: np.ndarray | None, stripe: Stripe, item: T) -> None:
        self._held.append(_Held(on, off, stripe, item))
        self.held_pairs += 1

    def _decide(self, later: Stripe) -> list[tuple[Stripe, T]]:
        """The held pairs decided back to front from ``later``, handed on in their order."""
        out: list[tuple[Stripe, T]] = []
        for h in reversed(self._held):
            final = revisit(h.on, h.off, h.stripe, later, self.tracker)
            self.decided_columns += h.stripe.n_competing - final.n_competing
            out.append((final, h.item))
            later = final
        self._held = []
        return out[::-1]
