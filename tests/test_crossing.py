"""The crossing model of CROSSING.md: its worked numbers and its properties."""

from __future__ import annotations

import math

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from triscan.fusion.crossing import (
    CrossingSettings,
    cross_gap,
    cross_step,
    max_heading_error_rad,
    pass_gateway,
)

DEFAULT = CrossingSettings()

lengths = st.floats(min_value=0.0, max_value=0.6, allow_nan=False)
settings_st = st.builds(
    CrossingSettings,
    cube_m=st.floats(0.05, 0.2),
    mass_kg=st.floats(0.2, 3.0),
    solo_step_m=st.floats(0.0, 0.03),
    moment_limit_nm=st.floats(0.5, 20.0),
    friction=st.floats(0.3, 1.5),
    safety=st.floats(1.0, 3.0),
    step_clearance_m=st.floats(0.0, 0.03),
    edge_margin_m=st.floats(0.0, 0.02),
    side_clearance_m=st.floats(0.0, 0.03),
)


# -- worked numbers (CROSSING.md, defaults) ---------------------------------------------------


def test_cantilever_with_defaults_is_about_20_cm() -> None:
    assert DEFAULT.cantilever_m == pytest.approx(0.202, abs=0.001)


@pytest.mark.parametrize(
    ("height_mm", "robots"), [(6, 1), (30, 3), (80, 3), (150, 5), (250, None)]
)
def test_step_table(height_mm: int, robots: int | None) -> None:
    r = cross_step(height_mm / 1e3, None, DEFAULT)
    assert r.robots_needed == robots
    assert r.feasible is (robots is not None)
    assert r.top_depth_known is False


def test_step_250_mm_needs_6_6_newton_metres() -> None:
    r = cross_step(0.250)
    assert "6.6 N·m" in r.rule
    assert r.overhang_m == pytest.approx(0.300)


@pytest.mark.parametrize(("width_mm", "robots"), [(30, 1), (50, 2), (150, 4), (250, None)])
def test_gap_table(width_mm: int, robots: int | None) -> None:
    r = cross_gap(width_mm / 1e3, DEFAULT)
    assert r.robots_needed == robots
    assert r.feasible is (robots is not None)
    assert r.bridge_robots == math.ceil(width_mm / 100) + 2


@pytest.mark.parametrize(
    ("width_mm", "robots", "organism"), [(110, None, None), (150, 1, 1), (250, 1, 2)]
)
def test_gateway_table(width_mm: int, robots: int | None, organism: int | None) -> None:
    r = pass_gateway(width_mm / 1e3, DEFAULT)
    assert r.robots_needed == robots
    assert r.organism_width == organism
    assert r.feasible is (robots is not None)


def test_rules_carry_their_numbers() -> None:
    assert "n_up" in cross_step(0.08).rule and "N = 3" in cross_step(0.08).rule
    assert "N = max(2" in cross_gap(0.15).rule and "= 4" in cross_gap(0.15).rule
    assert "impassable" in pass_gateway(0.11).rule and "120 mm" in pass_gateway(0.11).rule


# -- top depth --------------------------------------------------------------------------------


def test_known_shallow_top_is_infeasible_and_deep_top_feasible() -> None:
    shallow = cross_step(0.08, 0.15)  # needs n_b·L = 200 mm
    assert not shallow.feasible and shallow.robots_needed is None
    assert shallow.top_depth_known is True and "top depth 150 mm < n_b*L = 200 mm" in shallow.rule
    deep = cross_step(0.08, 0.20)
    assert deep.feasible and deep.robots_needed == 3 and deep.top_depth_known is True


# -- properties -------------------------------------------------------------------------------


def _n_up(h: float, s: CrossingSettings) -> int:
    """CROSSING.md's n_up = ceil((h + c)/L), computed apart: at least 1 above h_solo (the model's
    ceil forgives 1e-9 of float noise, which must not round a tiny step down to no robot)."""
    return max(1, math.ceil((h + s.step_clearance_m) / s.cube_m - 1e-9))


@given(settings_st, lengths, lengths)
@example(CrossingSettings(cube_m=0.125, solo_step_m=0.0, moment_limit_nm=1.0, friction=1.0, safety=1.0,
                          step_clearance_m=0.0), 0.0, 1.3e-49)  # a step just above h_solo lifts one robot
def test_step_monotone(s: CrossingSettings, h1: float, h2: float) -> None:
    lo, hi = sorted((h1, h2))
    a, b = cross_step(lo, None, s), cross_step(hi, None, s)
    if not a.feasible:
        assert not b.feasible
    elif b.feasible:
        assert a.robots_needed is not None and b.robots_needed is not None
        assert b.robots_needed >= a.robots_needed


@given(settings_st, lengths, lengths)
def test_gap_monotone(s: CrossingSettings, w1: float, w2: float) -> None:
    lo, hi = sorted((w1, w2))
    a, b = cross_gap(lo, s), cross_gap(hi, s)
    if not a.feasible:
        assert not b.feasible
    elif b.feasible:
        assert a.robots_needed is not None and b.robots_needed is not None
        assert b.robots_needed >= a.robots_needed
    assert b.bridge_robots is not None and a.bridge_robots is not None
    assert b.bridge_robots >= a.bridge_robots


@given(settings_st, st.floats(0.0, 1.0))
def test_one_robot_at_and_below_single_limits(s: CrossingSettings, f: float) -> None:
    assert cross_step(f * s.solo_step_m, None, s).robots_needed == 1
    assert cross_step(s.solo_step_m, 0.0, s).robots_needed == 1
    solo_gap = max(0.0, s.cube_m / 2 - s.edge_margin_m)
    assert cross_gap(f * solo_gap, s).robots_needed == 1
    assert cross_gap(solo_gap, s).robots_needed == 1


@given(settings_st, lengths)
def test_step_infeasible_exactly_where_overhang_exceeds_cantilever(
    s: CrossingSettings, h: float
) -> None:
    r = cross_step(h, None, s)
    if h <= s.solo_step_m:
        assert r.feasible
        return
    n_up = _n_up(h, s)
    assert r.feasible is (n_up * s.cube_m <= s.cantilever_m)
    assert r.overhang_m == pytest.approx(n_up * s.cube_m)


@given(settings_st, lengths, lengths)
def test_step_infeasible_exactly_where_known_top_too_shallow(
    s: CrossingSettings, h: float, depth: float
) -> None:
    unknown, known = cross_step(h, None, s), cross_step(h, depth, s)
    if not unknown.feasible or h <= s.solo_step_m:
        assert known.feasible is unknown.feasible
        return
    n_up = _n_up(h, s)
    assert unknown.robots_needed is not None
    n_b = unknown.robots_needed - n_up
    assert known.feasible is (depth >= n_b * s.cube_m - 1e-9)


@given(settings_st, lengths)
def test_gap_infeasible_exactly_where_width_exceeds_cantilever(
    s: CrossingSettings, w: float
) -> None:
    r = cross_gap(w, s)
    if w <= s.cube_m / 2 - s.edge_margin_m:
        assert r.feasible
    else:
        assert r.feasible is (w <= s.cantilever_m)


@given(settings_st, lengths)
def test_gap_with_unit_safety_reduces_to_half_pitch_per_robot(
    s: CrossingSettings, w: float
) -> None:
    s1 = CrossingSettings(**{**s.__dict__, "safety": 1.0})
    r = cross_gap(w, s1)
    if r.feasible and w > s1.cube_m / 2 - s1.edge_margin_m:
        n = r.robots_needed
        assert n is not None
        assert w <= n * s1.cube_m / 2 + 1e-9
        assert n == 2 or w > (n - 1) * s1.cube_m / 2


@given(settings_st, lengths, st.floats(1.0, 2.0))
def test_step_with_unit_safety_and_grip_counterweight_equals_lifted(
    s: CrossingSettings, h: float, mu: float
) -> None:
    s1 = CrossingSettings(**{**s.__dict__, "safety": 1.0, "friction": mu})
    r = cross_step(h, None, s1)
    if r.feasible and h > s1.solo_step_m:
        n_up = _n_up(h, s1)
        assert r.robots_needed == 2 * n_up


def test_casarez_fearing_two_robots_climb_0_65_l() -> None:
    s = CrossingSettings(safety=1.0, friction=1.0)
    r = cross_step(0.65 * s.cube_m, None, s)
    assert r.robots_needed == 2 and r.feasible


@given(settings_st, lengths)
def test_gateway_organism_width_fits(s: CrossingSettings, g: float) -> None:
    r = pass_gateway(g, s)
    if g < s.cube_m + 2 * s.side_clearance_m - 1e-9:
        assert r.robots_needed is None and not r.feasible and r.organism_width is None
    else:
        assert r.robots_needed == 1 and r.organism_width is not None
        w = r.organism_width
        assert w * s.cube_m + 2 * s.side_clearance_m <= g + 1e-9
        assert (w + 1) * s.cube_m + 2 * s.side_clearance_m > g


@given(settings_st, st.floats(0.05, 1.0), st.integers(1, 20))
def test_heading_limit_is_where_the_line_touches(s: CrossingSettings, g: float, n: int) -> None:
    psi = max_heading_error_rad(g, n, s)
    free = g - 2 * s.side_clearance_m
    if psi < 0:
        assert free < s.cube_m
        return

    def swept(p: float) -> float:
        return s.cube_m * math.cos(p) + n * s.cube_m * math.sin(p)

    assert swept(psi) <= free + 1e-9
    if psi < math.pi / 2:
        assert swept(min(math.pi / 2, psi + 1e-4)) > free - 1e-9


# -- settings ---------------------------------------------------------------------------------


def test_from_mapping_reads_the_crossing_table() -> None:
    s = CrossingSettings.from_mapping({"mass_kg": 2.0, "cube_m": 0.12})
    assert s.mass_kg == 2.0 and s.cube_m == 0.12 and s.safety == 1.5


def test_from_mapping_names_unknown_keys() -> None:
    with pytest.raises(ValueError, match=r"unknown \[crossing\] keys \['mass', 'width'\]"):
        CrossingSettings.from_mapping({"mass": 2.0, "width": 1, "cube_m": 0.1})


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [("safety", 0.5, "safety: expected >= 1"), ("cube_m", 0.0, "cube_m: expected > 0"),
     ("mass_kg", "1", "mass_kg: expected a number")],
)
def test_settings_reject_bad_values(field: str, value: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        CrossingSettings.from_mapping({field: value})


@pytest.mark.parametrize("bad", [-0.01, math.nan, "0.1"])
def test_lengths_are_validated(bad: float) -> None:
    with pytest.raises(ValueError, match="expected"):
        cross_step(bad)
    with pytest.raises(ValueError, match="expected"):
        cross_gap(bad)


@settings(max_examples=50)
@given(lengths)
def test_gateway_monotone_in_width(g: float) -> None:
    a, b = pass_gateway(g), pass_gateway(g + 0.05)
    if a.feasible:
        assert b.feasible and (b.organism_width or 0) >= (a.organism_width or 0)
