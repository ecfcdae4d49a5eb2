"""A sweep's first pair whose line competed with another robot's, decided by a later pair (stripe_lookback)."""

from __future__ import annotations

import numpy as np
import pytest

from triscan.agent.stripe import StripeTracker
from triscan.agent.stripe_lookback import LookBack, back_prior
from triscan.tools.stripe_cases import draw_case, score, sweep_sequence


def _sweep(seed: int, kind: str = "parallel", n: int = 12) -> list[tuple[np.ndarray, ...]]:
    """A sweep of ``n`` pairs at noise 3; with a second line, the first seed from ``seed`` on whose
    first pair shows it (as in a sweep that begins while a neighbour's line is in view)."""
    while True:
        rng = np.random.default_rng(seed)
        seq = sweep_sequence(draw_case(rng, second=kind, noise=3.0), rng, n_pairs=n)
        if kind == "none" or np.isfinite(seq[0][3]).any():
            return seq
        seed += 1000


@pytest.mark.parametrize("seed", [7, 11, 40])
def test_the_first_pair_of_a_parallel_sweep_is_decided_by_the_next(seed):
    pairs = _sweep(seed)
    plain = StripeTracker()
    first = plain.extract(pairs[0][0], pairs[0][1])
    lines = np.isfinite(pairs[0][3])
    assert lines.any() and first.competing[lines].mean() > 0.5  # alone, the two lines compete
    tracker = StripeTracker()
    look: LookBack[int] = LookBack(tracker)
    out: list[tuple[object, int]] = []
    for i, (on, off, _, _) in enumerate(pairs):
        stripe, ready = look.push(on, off, i)
        assert stripe is not None
        out += ready
    out += look.flush()
    assert [i for _, i in out] == list(range(len(pairs)))  # every pair, in order
    assert 1 <= look.held_pairs <= 6 and look.decided_columns > 0.5 * int(lines.sum())
    tot: dict[str, float] = {}
    for stripe, i in out:
        sc = score(stripe.centers, pairs[i][2], pairs[i][3], stripe.competing)
        assert sc["false_points"] == 0, i
        for k, v in sc.items():
            tot[k] = tot.get(k, 0.0) + v
    s0 = out[0][0]
    assert np.isfinite(s0.centers[lines]).mean() > 0.9
    assert np.nanmax(np.abs(s0.centers - pairs[0][2])) < 1.0
    assert tot["found"] / tot["columns"] > 0.98


def test_a_pair_with_a_track_or_no_other_line_is_not_held():
    pairs = _sweep(3, kind="none", n=6)
    look: LookBack[int] = LookBack(StripeTracker())
    for i, (on, off, _, _) in enumerate(pairs):
        stripe, ready = look.push(on, off, i)
        assert [j for _, j in ready] == [i] and ready[0][0] is stripe
    assert look.held_pairs == 0 and look.flush() == []


def test_a_sweep_that_ends_on_a_held_pair_gives_it_as_it_was():
    pairs = _sweep(7)
    look: LookBack[str] = LookBack(StripeTracker())
    stripe, ready = look.push(pairs[0][0], pairs[0][1], "first")
    assert ready == [] and look.held_pairs == 1
    rest = look.flush()
    assert len(rest) == 1 and rest[0][0] is stripe and rest[0][1] == "first"
    assert look.flush() == []


def test_at_most_max_held_pairs_wait_the_oldest_goes_on_as_it_is():
    pairs = _sweep(7)  # the other line in its first five pairs
    look: LookBack[int] = LookBack(StripeTracker(), max_held=2)
    order: list[int] = []
    for i, (on, off, _, _) in enumerate(pairs):
        _, ready = look.push(on, off, i)
        order += [j for _, j in ready]
        assert len(look._held) <= 2
    order += [j for _, j in look.flush()]
    assert order == list(range(len(pairs)))


def test_mid_sweep_pairs_of_a_crossing_are_decided_later_without_merged_points():
    # crossing sweeps: a pair competing where the pair before it competed has no prior there either
    gained = held = 0
    for seed in (11, 12):
        rng = np.random.default_rng(seed)
        seq = sweep_sequence(draw_case(rng, second="crossing", noise=3.0), rng, n_pairs=24)
        plain, tracker = StripeTracker(), StripeTracker()
        look: LookBack[int] = LookBack(tracker)
        before = [plain.extract(on, off) for on, off, _, _ in seq]
        out: list[tuple[object, int]] = []
        for i, (on, off, _, _) in enumerate(seq):
            out += look.push(on, off, i)[1]
        out += look.flush()
        assert [i for _, i in out] == list(range(len(seq)))
        held += look.held_pairs
        for stripe, i in out:
            _, _, truth, other = seq[i]
            a = score(stripe.centers, truth, other, stripe.competing)
            b = score(before[i].centers, truth, other, before[i].competing)
            assert a["false_points"] <= b["false_points"] and a["close_flagged"] == b["close_flagged"], (seed, i)
            gained += int(a["found"] - b["found"])
    assert held > 4 and gained > 800  # 697 and 622 columns more than the tracker alone


def test_the_held_pairs_prior_is_the_later_line_moved_back_by_its_step():
    # the step differs per column (nearer surfaces move more) and is measured where both hold the line
    x = np.arange(640, dtype=np.float64)
    held = 200.0 + 0.05 * x
    step = 2.0 * (1.0 + 0.4 * np.sin(2 * np.pi * x / 640))
    later = held + step
    seen = held.copy()
    seen[300:360] = np.nan  # where the held pair's line competed
    seen[::37] += 2.5  # a few centres pulled by a speck: the running median keeps them out
    prior = back_prior(seen, later)
    assert np.abs(prior - held)[300:360].max() < 0.05
    assert np.abs(prior - held).max() < 0.2
    assert np.array_equal(back_prior(np.full(640, np.nan), later), later)  # nothing in common: as it is


def test_crossing_sweeps_lose_few_columns_and_give_no_false_point():
    # the held pairs' prior moved back by the step, the width test before the two-line fit and its
    # acceptance by the fit's covariance: 0.973 of these sweeps' columns before them, 0.981 with
    # them, 0.984 with bright columns inside the line that gave no point fitted too (seeds 11 and
    # 12); one false point before and after (a first pair's column)
    tot: dict[str, float] = {}
    for seed in (11, 12):
        rng = np.random.default_rng(seed)
        seq = sweep_sequence(draw_case(rng, second="crossing", noise=3.0), rng, n_pairs=24)
        look: LookBack[int] = LookBack(StripeTracker())
        out: list[tuple[object, int]] = []
        for i, (on, off, _, _) in enumerate(seq):
            out += look.push(on, off, i)[1]
        out += look.flush()
        for stripe, i in out:
            for k, v in score(stripe.centers, seq[i][2], seq[i][3], stripe.competing).items():
                tot[k] = tot.get(k, 0.0) + v
    assert tot["false_points"] <= 1
    assert tot["found"] / tot["columns"] > 0.983
