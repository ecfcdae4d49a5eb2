"""How many robots it takes to cross an obstacle: the crossing model of CROSSING.md.

A docked line of robots is treated as a uniform beam of cubes of edge ``L`` (the docking pitch)
and mass ``m``. A length ``a`` overhanging a supporting edge loads it with
``M(a) = m·g·a²/(2L)``; the chain does not tip while the length still supported is at least
``√s·a`` and does not break while ``s·M(a) ≤ M_lim``, i.e. while the overhang stays within

    L_cant = √(2·M_lim·L / (s·m·g))        (≈ 0.20 m with the defaults).

Three rules use it:

* :func:`cross_step` — a step of height ``h``: ``n_up = ⌈(h + c)/L⌉`` robots are held up at
  once, ``n_b = max(⌈√s·n_up⌉, ⌈n_up/μ⌉)`` stay behind as counterweight (tipping and traction),
  ``N = n_up + n_b``; feasible only if ``n_up·L ≤ L_cant`` and the top is at least ``n_b·L`` deep.
* :func:`cross_gap` — a gap, trench or hole of width ``w``: one robot drives across if
  ``w ≤ L/2 − δ``, else ``N = max(2, ⌈(1 + √s)·w/L⌉)``, feasible only if ``w ≤ L_cant``; a
  bridge supported at both ends takes ``⌈w/L⌉ + 2`` robots.
* :func:`pass_gateway` — a gateway of free width ``g``: an organism ``n_w`` robots wide passes
  if ``g ≥ n_w·L + 2e``; nothing passes below ``L + 2e``.

Every result carries the rule that decided, with its numbers, so a user can check it by hand.
All lengths are metres, masses kilograms, moments newton-metres.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)

#: Standard gravity (m/s²).
G_MPS2 = 9.80665

#: Slack on ceilings so that a ratio that is an integer up to rounding (0.1/0.1) is not rounded up.
_CEIL_EPS = 1e-9


def _ceil(x: float) -> int:
    """Ceiling that treats ``k + 1e-9`` as ``k`` (floating-point ratios of round numbers)."""
    return math.ceil(x - _CEIL_EPS)


@dataclass(frozen=True)
class CrossingSettings:
    """Parameters of the crossing model (CROSSING.md), SI units.

    Attributes
    ----------
    cube_m : float
        L, the cube edge = docking pitch = robot width (m).
    mass_kg : float
        m, the mass of one robot (kg).
    solo_step_m : float
        h_solo, the highest step one robot climbs alone (m).
    moment_limit_nm : float
        M_lim, the lesser of the hinge torque and the dock's bending capacity (N·m).
    friction : float
        μ, the tracks' friction coefficient (dimensionless, > 0).
    safety : float
        s, the safety factor on moments (≥ 1).
    step_clearance_m : float
        c, the clearance over a step's edge (m).
    edge_margin_m : float
        δ, the margin keeping a lone robot's centre of mass off an edge (m).
    side_clearance_m : float
        e, the side clearance per side in a gateway (m).
    """

    cube_m: float = 0.100
    mass_kg: float = 1.0
    solo_step_m: float = 0.006
    moment_limit_nm: float = 3.0
    friction: float = 0.8
    safety: float = 1.5
    step_clearance_m: float = 0.010
    edge_margin_m: float = 0.010
    side_clearance_m: float = 0.010

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{f.name}: expected a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"{f.name}: expected a finite number, got {value!r}")
        for name in ("cube_m", "mass_kg", "moment_limit_nm", "friction"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)!r}")
        for name in ("solo_step_m", "step_clearance_m", "edge_margin_m", "side_clearance_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected >= 0, got {getattr(self, name)!r}")
        if self.safety < 1:
            raise ValueError(f"safety: expected >= 1, got {self.safety!r}")

    @classmethod
    def from_mapping(cls, table: Mapping[str, Any]) -> CrossingSettings:
        """Build settings from the ``[crossing]`` table of ``fusion.toml``.

        Parameters
        ----------
        table : Mapping[str, Any]
            Keys are the field names with their units (``cube_m``, ``mass_kg``, ...); missing
            keys take the defaults.

        Raises
        ------
        ValueError
            On unknown keys (all of them are named) or values out of range.
        """
        if not isinstance(table, Mapping):
            raise ValueError(f"expected a mapping (the [crossing] table), got {type(table).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(str(k) for k in table if k not in known)
        if unknown:
            raise ValueError(
                f"unknown [crossing] keys {unknown}; expected some of {sorted(known)}"
            )
        return cls(**{k: table[k] for k in table})

    @property
    def cantilever_m(self) -> float:
        """L_cant = √(2·M_lim·L/(s·m·g)), the longest overhang the chain holds (m)."""
        return math.sqrt(
            2.0 * self.moment_limit_nm * self.cube_m / (self.safety * self.mass_kg * G_MPS2)
        )

    def moment_nm(self, overhang_m: float) -> float:
        """s·M(a) = s·m·g·a²/(2L), the factored moment an overhang ``a`` (m) puts on an edge (N·m)."""
        return self.safety * self.mass_kg * G_MPS2 * overhang_m**2 / (2.0 * self.cube_m)


@dataclass(frozen=True)
class CrossingResult:
    """How many robots cross one obstacle, and why.

    Attributes
    ----------
    robots_needed : int | None
        N, the robots that must assemble; None where infeasible or impassable.
    feasible : bool
        Whether the model lets any organism cross.
    rule : str
        The rule that decided, with its numbers, in words a user can check by hand.
    bridge_robots : int | None
        Robots in a bridge supported at both ends (gaps only, else None).
    top_depth_known : bool | None
        Steps only: whether the top's depth was known and checked (else None).
    organism_width : int | None
        Gateways only: the widest organism (in robots) that passes; None if nothing passes.
    cantilever_m : float
        L_cant of the settings used (m).
    overhang_m : float
        The overhang the rule needs (m); 0 when one robot crosses alone.
    """

    robots_needed: int | None
    feasible: bool
    rule: str
    bridge_robots: int | None = None
    top_depth_known: bool | None = None
    organism_width: int | None = None
    cantilever_m: float = 0.0
    overhang_m: float = 0.0


def _check_length(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name}: expected a length in metres, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"{name}: expected a finite length >= 0 m, got {value!r}")
    return v


def _mm(x_m: float) -> str:
    return f"{x_m * 1e3:.0f} mm"


def cross_step(
    height_m: float, top_depth_m: float | None = None, s: CrossingSettings | None = None
) -> CrossingResult:
    """Robots needed to climb a step (CROSSING.md, "Step of height h").

    Parameters
    ----------
    height_m : float
        h, the step's height above the floor (m).
    top_depth_m : float | None
        Depth of the step's top along the climb (m); None when not observed — N is kept and
        ``top_depth_known`` is False.
    s : CrossingSettings | None
        Model parameters (defaults when None).

    Returns
    -------
    CrossingResult
    """
    s = s or CrossingSettings()
    h = _check_length("height_m", height_m)
    depth = None if top_depth_m is None else _check_length("top_depth_m", top_depth_m)
    known = depth is not None
    L, lc = s.cube_m, s.cantilever_m
    if h <= s.solo_step_m:
        return CrossingResult(
            1, True, f"step {_mm(h)} <= single-robot step h_solo {_mm(s.solo_step_m)}: one robot",
            top_depth_known=known, cantilever_m=lc,
        )
    # above h_solo at least one robot is lifted, however little (h + c)/L rounds up to
    n_up = max(1, _ceil((h + s.step_clearance_m) / L))
    n_tip = _ceil(math.sqrt(s.safety) * n_up)
    n_trac = _ceil(n_up / s.friction)
    n_b = max(n_tip, n_trac)
    n = n_up + n_b
    overhang = n_up * L
    head = (
        f"step {_mm(h)}: n_up = ceil((h + c {_mm(s.step_clearance_m)})/L {_mm(L)}) = {n_up}, "
        f"n_b = max(ceil(sqrt(s={s.safety:g})*n_up) = {n_tip}, ceil(n_up/mu={s.friction:g}) = "
        f"{n_trac}) = {n_b}, N = {n}"
    )
    if overhang > lc:
        return CrossingResult(
            None, False,
            f"{head}; infeasible: overhang n_up*L = {_mm(overhang)} > L_cant {_mm(lc)} "
            f"(needs {s.moment_nm(overhang):.1f} N·m factored, limit {s.moment_limit_nm:g} N·m)",
            top_depth_known=known, cantilever_m=lc, overhang_m=overhang,
        )
    need_depth = n_b * L
    if depth is not None and depth < need_depth - _CEIL_EPS:
        return CrossingResult(
            None, False,
            f"{head}; infeasible: top depth {_mm(depth)} < n_b*L = {_mm(need_depth)}",
            top_depth_known=True, cantilever_m=lc, overhang_m=overhang,
        )
    tail = (
        f"top depth {_mm(depth)} >= n_b*L {_mm(need_depth)}" if depth is not None
        else f"top depth unknown (needs >= n_b*L {_mm(need_depth)})"
    )
    return CrossingResult(
        n, True, f"{head}; overhang {_mm(overhang)} <= L_cant {_mm(lc)}; {tail}",
        top_depth_known=known, cantilever_m=lc, overhang_m=overhang,
    )


def cross_gap(width_m: float, s: CrossingSettings | None = None) -> CrossingResult:
    """Robots needed to cross a gap, trench or hole (CROSSING.md, "Gap ... of width w").

    Parameters
    ----------
    width_m : float
        w, the gap's width along the crossing (m).
    s : CrossingSettings | None
        Model parameters (defaults when None).

    Returns
    -------
    CrossingResult
        With ``bridge_robots`` = ⌈w/L⌉ + 2 (for a bridge others drive over).
    """
    s = s or CrossingSettings()
    w = _check_length("width_m", width_m)
    L, lc = s.cube_m, s.cantilever_m
    bridge = _ceil(w / L) + 2
    solo = L / 2.0 - s.edge_margin_m
    if w <= solo:
        return CrossingResult(
            1, True, f"gap {_mm(w)} <= L/2 - delta = {_mm(solo)}: one robot drives across",
            bridge_robots=bridge, cantilever_m=lc,
        )
    n = max(2, _ceil((1.0 + math.sqrt(s.safety)) * w / L))
    head = (
        f"gap {_mm(w)} > L/2 - delta {_mm(solo)}: N = max(2, ceil((1 + sqrt(s={s.safety:g}))"
        f"*w/L {_mm(L)})) = {n}"
    )
    if w > lc:
        return CrossingResult(
            None, False,
            f"{head}; infeasible: w {_mm(w)} > L_cant {_mm(lc)} "
            f"(needs {s.moment_nm(w):.1f} N·m factored, limit {s.moment_limit_nm:g} N·m); "
            f"bridge ceil(w/L) + 2 = {bridge}",
            bridge_robots=bridge, cantilever_m=lc, overhang_m=w,
        )
    return CrossingResult(
        n, True, f"{head}; w <= L_cant {_mm(lc)}; bridge ceil(w/L) + 2 = {bridge}",
        bridge_robots=bridge, cantilever_m=lc, overhang_m=w,
    )


def pass_gateway(width_m: float, s: CrossingSettings | None = None) -> CrossingResult:
    """Whether robots pass a gateway of free width ``g`` (CROSSING.md, "Gateway of width g").

    Parameters
    ----------
    width_m : float
        g, the free width between the gateway's sides (m).
    s : CrossingSettings | None
        Model parameters (defaults when None).

    Returns
    -------
    CrossingResult
        ``robots_needed`` 1 when one robot passes (``organism_width`` the widest organism,
        in robots, with ``g ≥ n_w·L + 2e``), None when nothing passes (``g < L + 2e``).
    """
    s = s or CrossingSettings()
    g = _check_length("width_m", width_m)
    L, e, lc = s.cube_m, s.side_clearance_m, s.cantilever_m
    least = L + 2.0 * e
    if g < least - _CEIL_EPS:
        return CrossingResult(
            None, False, f"gateway {_mm(g)} < L + 2e = {_mm(least)}: impassable", cantilever_m=lc,
        )
    n_w = max(1, math.floor((g - 2.0 * e) / L + _CEIL_EPS))
    psi = max_heading_error_rad(g, 5, s)
    return CrossingResult(
        1, True,
        f"gateway {_mm(g)} >= n_w*L + 2e with n_w = floor((g - 2e {_mm(2 * e)})/L {_mm(L)}) = "
        f"{n_w}: one robot passes, organisms up to {n_w} wide; a line of 5 needs heading error "
        f"<= {math.degrees(psi):.1f} deg",
        organism_width=n_w, cantilever_m=lc,
    )


def max_heading_error_rad(width_m: float, n_robots: int, s: CrossingSettings | None = None) -> float:
    """Largest heading error ψ for a line of N robots through a gateway of width ``g``.

    Solves ``L·cos ψ + N·L·sin ψ ≤ g − 2e`` for the first ψ ≥ 0 where it fails.

    Parameters
    ----------
    width_m : float
        g, the gateway's free width (m).
    n_robots : int
        N, robots in the line (≥ 1).
    s : CrossingSettings | None
        Model parameters (defaults when None).

    Returns
    -------
    float
        ψ_max in radians, in [0, π/2]; -1.0 when even a straight line does not fit (g − 2e < L).
    """
    s = s or CrossingSettings()
    g = _check_length("width_m", width_m)
    if isinstance(n_robots, bool) or not isinstance(n_robots, int) or n_robots < 1:
        raise ValueError(f"n_robots: expected an integer >= 1, got {n_robots!r}")
    free = g - 2.0 * s.side_clearance_m
    L = s.cube_m
    if free < L - _CEIL_EPS:
        return -1.0
    amp = L * math.hypot(1.0, n_robots)  # L·cos ψ + N·L·sin ψ = amp·sin(ψ + φ)
    if free >= amp:
        return math.pi / 2
    phi = math.atan2(1.0, n_robots)
    return max(0.0, math.asin(min(1.0, free / amp)) - phi)
