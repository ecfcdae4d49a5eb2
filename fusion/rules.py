"""The crossing rules applied to what is known: a verdict only where the evidence decides it.

:mod:`triscan.fusion.crossing` gives the robots needed for exact sizes. Here each size is an
:class:`~triscan.fusion.extent.Interval`. A **measured** size is used at its unsafe end (a gap's or a
step's value + its uncertainty, a gateway's value − its uncertainty, a top's depth − its
uncertainty). A **bound** leaves the size anywhere in ``[lo, hi]``: the rule is evaluated at the
best case (fewest robots) and the worst case (most robots, or infeasible) of the interval, which
bracket every case in between because each rule is monotone (a higher step or a wider gap never
needs fewer robots; a deeper top never makes a step harder). The verdict is **decided** only when
both cases agree; otherwise it is ``unknown``, with ``robots_needed_min`` from the best case and the
dimension that would decide it named, so a robot can go and look.

Verdicts: ``drive`` (one robot drives over, across or through), ``climb`` (an organism of N climbs
a step), ``bridge`` (a chain of N crosses a gap), ``pass`` (a gateway one robot passes),
``impassable`` (cannot be crossed at all: go round), ``unknown``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from triscan.fusion.crossing import CrossingResult, CrossingSettings, cross_gap, cross_step, pass_gateway
from triscan.fusion.extent import Interval

#: every verdict a summary gives (the protocol's ``VERDICTS``)
VERDICTS = ("drive", "climb", "bridge", "pass", "impassable", "unknown")


@dataclass(frozen=True)
class Verdict:
    """What to do about one obstacle, and why.

    Attributes
    ----------
    verdict : str
        One of :data:`VERDICTS`.
    robots_needed : int | None
        Set only when the verdict is decided and something can cross.
    robots_needed_min : int | None
        The fewest robots any size within the evidence needs (undecided verdicts), or the decided N.
    feasible : bool | None
        None when unknown.
    rule : str
        The rule that decided, with its numbers; for an unknown verdict both cases and what is missing.
    crossing : CrossingResult
        The rule's result at the size the verdict rests on (the unsafe end, or the best case).
    undecided : tuple[str, ...]
        The dimensions whose bounds left the verdict open (``"height"``, ``"top_depth"``, ``"width"``...).
    """

    verdict: str
    robots_needed: int | None
    robots_needed_min: int | None
    feasible: bool | None
    rule: str
    crossing: CrossingResult
    undecided: tuple[str, ...] = field(default_factory=tuple)


def _unsafe_hi(x: Interval) -> float:
    """The larger end that a verdict must assume: value + sigma when measured, else the upper bound."""
    return x.value + x.sigma if x.measured else x.hi


def _unsafe_lo(x: Interval) -> float:
    return max(0.0, x.value - x.sigma) if x.measured else x.lo


def _outcome(c: CrossingResult) -> tuple[bool, int | None]:
    return (c.feasible, c.robots_needed)


def _mm(x: float) -> str:
    return "inf" if not math.isfinite(x) else f"{1e3 * x:.0f} mm"


def _interval_text(name: str, x: Interval) -> str:
    if x.measured:
        return f"{name} {1e3 * x.value:.0f} ± {1e3 * x.sigma:.0f} mm"
    return f"{name} in [{_mm(x.lo)}, {_mm(x.hi)}]"


def step_verdict(height: Interval, top_depth: Interval, s: CrossingSettings) -> Verdict:
    """Verdict for a raised obstacle of ``height`` whose top is ``top_depth`` deep along the climb."""
    if height.measured:  # measured: its unsafe end, both ways
        h_best = h_worst = _unsafe_hi(height)
    else:
        h_best, h_worst = height.lo, height.hi
    if top_depth.measured:
        t_best = t_worst = _unsafe_lo(top_depth)
    else:
        t_best, t_worst = top_depth.hi, top_depth.lo
    worst = cross_step(h_worst, t_worst, s) if math.isfinite(h_worst) else None
    best = cross_step(h_best, t_best if math.isfinite(t_best) else None, s)
    if worst is None:  # no upper bound on the height: infeasible at its worst
        worst = CrossingResult(None, False, "height unbounded")
    facts = f"{_interval_text('height', height)}, {_interval_text('top depth', top_depth)}"
    if _outcome(best) == _outcome(worst):
        c = worst
        if not c.feasible:
            return Verdict("impassable", None, None, False, f"{facts}: {c.rule}", c)
        verdict = "drive" if c.robots_needed == 1 else "climb"
        return Verdict(verdict, c.robots_needed, c.robots_needed, True, f"{facts}: {c.rule}", c)
    undecided = []
    if not height.measured and not (best.robots_needed == 1):
        undecided.append("height")
    if not top_depth.measured and not (math.isfinite(top_depth.hi) and top_depth.hi - top_depth.lo < 1e-9):
        undecided.append("top_depth")
    if not undecided:
        undecided = ["height"] if not height.measured else ["top_depth"]
    rule = (f"{facts}: unknown; at best {best.rule}; at worst {worst.rule}; "
            f"needs {' and '.join(u.replace('_', ' ') for u in undecided)}")
    # the fewest robots the evidence allows: measured sizes at their favourable end too
    least = cross_step(_unsafe_lo(height), t_best if math.isfinite(t_best) else None, s)
    return Verdict("unknown", None, least.robots_needed if least.feasible else None, None, rule, best,
                   tuple(undecided))


def gap_verdict(width: Interval, s: CrossingSettings) -> Verdict:
    """Verdict for a hole or trench of ``width`` (across the way a robot crosses it)."""
    w_worst = _unsafe_hi(width)
    w_best = w_worst if width.measured else width.lo
    best = cross_gap(w_best, s)
    facts = _interval_text("width", width)
    if math.isfinite(w_worst):
        worst = cross_gap(w_worst, s)
    else:
        worst = CrossingResult(None, False, "width unbounded", bridge_robots=None)
    if _outcome(best) == _outcome(worst):
        c = worst
        if not c.feasible:
            return Verdict("impassable", None, None, False, f"{facts}: {c.rule}", c)
        verdict = "drive" if c.robots_needed == 1 else "bridge"
        return Verdict(verdict, c.robots_needed, c.robots_needed, True, f"{facts}: {c.rule}", c)
    rule = f"{facts}: unknown; at best {best.rule}; at worst {worst.rule}; needs far edge"
    least = cross_gap(_unsafe_lo(width), s)
    return Verdict("unknown", None, least.robots_needed if least.feasible else None, None, rule, best, ("width",))


def gateway_verdict(width: Interval, open_confirmed: bool, s: CrossingSettings) -> Verdict:
    """Verdict for a gateway whose free width is ``width``; ``pass`` needs the passage confirmed open."""
    g_worst = _unsafe_lo(width)  # narrow is bad
    g_best = g_worst if width.measured else width.hi
    worst = pass_gateway(g_worst, s)
    best = pass_gateway(g_best, s) if math.isfinite(g_best) else pass_gateway(10.0, s)
    facts = _interval_text("free width", width)
    if not best.feasible:
        return Verdict("impassable", None, None, False, f"{facts}: {best.rule}", best)
    if worst.feasible and open_confirmed:
        return Verdict("pass", worst.robots_needed, worst.robots_needed, True, f"{facts}: {worst.rule}", worst)
    why = "not confirmed open (no floor seen in it, no ray through it)" if worst.feasible else (
        f"at worst {worst.rule}")
    return Verdict("unknown", None, best.robots_needed, None, f"{facts}: unknown; {why}; needs floor in the gap",
                   best, ("width",) if not worst.feasible else ("open",))
