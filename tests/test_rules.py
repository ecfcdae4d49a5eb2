"""The crossing rules on intervals: decided verdicts are never less than the truth inside them."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from triscan.fusion.crossing import CrossingSettings, cross_gap, cross_step, pass_gateway
from triscan.fusion.extent import Interval, tighten
from triscan.fusion.rules import gap_verdict, gateway_verdict, step_verdict

S = CrossingSettings()
INF = math.inf


def need(c: object) -> float:
    """Robots a result needs, infinity when it cannot be crossed."""
    return INF if c.robots_needed is None else c.robots_needed  # type: ignore[attr-defined]


def interval_around(truth: float, below: float, above: float, measured: bool) -> Interval:
    if measured:
        return Interval.measure(truth + (above - below) / 2, (above + below) / 2)
    return Interval.bound(max(0.0, truth - below), truth + above if above < 1.0 else INF)


sizes = st.floats(0.0, 0.4)
margins = st.floats(0.0, 0.3)


@settings(max_examples=400, deadline=None)
@given(sizes, sizes, margins, margins, margins, margins, st.booleans(), st.booleans())
def test_step_verdict_is_never_less_than_any_truth_it_allows(h: float, t: float, hb: float, ha: float, tb: float,
                                                            ta: float, hm: bool, tm: bool) -> None:
    height = interval_around(h, hb, ha, hm)
    depth = interval_around(t, tb, ta, tm)
    v = step_verdict(height, depth, S)
    truth = cross_step(h, t, S)
    if v.verdict == "unknown":
        assert v.robots_needed is None and v.feasible is None
        if v.robots_needed_min is not None:
            assert v.robots_needed_min <= need(truth)
        return
    if v.verdict == "impassable":
        return  # never a false "safe": it says go round
    # decided and crossable: the truth is crossable too, with no more robots
    assert truth.feasible and truth.robots_needed is not None and v.robots_needed is not None
    assert v.robots_needed >= truth.robots_needed
    if v.verdict == "drive":
        assert truth.robots_needed == 1


@settings(max_examples=400, deadline=None)
@given(sizes, margins, margins, st.booleans())
def test_gap_verdict_is_never_less_than_any_truth_it_allows(w: float, below: float, above: float,
                                                           measured: bool) -> None:
    v = gap_verdict(interval_around(w, below, above, measured), S)
    truth = cross_gap(w, S)
    if v.verdict in ("unknown", "impassable"):
        if v.robots_needed_min is not None:
            assert v.robots_needed_min <= need(truth)
        return
    assert truth.robots_needed is not None and v.robots_needed is not None
    assert v.robots_needed >= truth.robots_needed
    if v.verdict == "drive":
        assert truth.robots_needed == 1


@settings(max_examples=400, deadline=None)
@given(sizes, margins, margins, st.booleans(), st.booleans())
def test_gateway_pass_only_when_every_allowed_width_passes(g: float, below: float, above: float, measured: bool,
                                                           seen_open: bool) -> None:
    v = gateway_verdict(interval_around(g, below, above, measured), seen_open, S)
    truth = pass_gateway(g, S)
    if v.verdict == "pass":
        assert seen_open and truth.feasible
    if v.verdict == "impassable" and not measured:
        assert not truth.feasible


def test_worked_cases() -> None:
    # a measured 20 +- 2.5 mm step with a top at least 235 mm deep: 3 robots, decided
    v = step_verdict(Interval.measure(0.020, 0.0025), Interval.bound(0.235), S)
    assert (v.verdict, v.robots_needed) == ("climb", 3)
    # the same step, its top's depth unseen: unknown, at least 3, and it says what is missing
    v = step_verdict(Interval.measure(0.020, 0.0025), Interval.bound(0.002), S)
    assert (v.verdict, v.robots_needed, v.robots_needed_min) == ("unknown", None, 3)
    assert v.undecided == ("top_depth",) and "needs top depth" in v.rule
    # a face never seen from above, known only to be >= 2 mm thick: never "infeasible: top depth 2 mm"
    v = step_verdict(Interval.bound(0.08), Interval.bound(0.002), S)
    assert v.verdict == "unknown" and v.feasible is None
    # a block seen all round, its top at most 130 mm deep: too shallow for any height's counterweight
    v = step_verdict(Interval.bound(0.079), Interval.bound(0.06, 0.13), S)
    assert v.verdict == "impassable" and v.feasible is False
    # a wall at least 200 mm high cannot be climbed whatever its depth
    assert step_verdict(Interval.bound(0.2), Interval.bound(0.0), S).verdict == "impassable"
    # a trench's width measured 60 +- 3 mm: 2 robots at its unsafe end (63 mm)
    v = gap_verdict(Interval.measure(0.060, 0.003), S)
    assert (v.verdict, v.robots_needed) == ("bridge", 2)
    # a trench seen only from its near rim, >= 31 mm: never "one robot drives across"
    v = gap_verdict(Interval.bound(0.031), S)
    assert v.verdict == "unknown" and v.robots_needed_min == 1
    # a gateway measured 149 +- 5 mm and seen open passes one robot; not seen open it is unknown
    assert gateway_verdict(Interval.measure(0.149, 0.005), True, S).verdict == "pass"
    assert gateway_verdict(Interval.measure(0.149, 0.005), False, S).verdict == "unknown"
    # at most 110 mm wide: nothing passes
    assert gateway_verdict(Interval.bound(0.0, 0.110), False, S).verdict == "impassable"


def test_tighten_measures_only_close_bounds() -> None:
    assert tighten(0.058, 0.062, 0.025, 0.005).measured
    assert not tighten(0.058, 0.2, 0.025, 0.005).measured
    assert tighten(0.058, INF, 0.025, 0.005).known == "min"
    assert Interval.bound(0.0, 0.13).known == "max"
    assert Interval.bound(0.0).known == "unknown"


def test_view_angles_round_inside_their_range() -> None:
    # a need's yaw of exactly pi once rounded to 3.1416 and the whole summary was refused
    from triscan.fusion.views import round_angle as _round_angle
    from triscan.protocol import Need

    for a in (math.pi, -math.pi, math.pi - 1e-9, 3 * math.pi, -2.5 * math.pi, 0.0, 1.23456789):
        r = _round_angle(a)
        assert -math.pi <= r <= math.pi and abs(math.remainder(r - a, 2 * math.pi)) < 2e-4
        Need("far edge", 0.0, 0.0, r, -10.0, 0.0)
