"""``triscan-bench obstacles``: are the verdicts safe, and how much do they decide, over generated arenas?

Each arena comes from ``triscan-sim generate`` (:func:`triscan.tools.arena_gen.generate_scene`, seeds
``--seed`` … ``--seed + scenes - 1``). Its fleet sweeps it — by default through the image pipeline
(:func:`triscan.tools.fleetscan.scan_scene`: the simulator renders each ON/OFF pair, the agent's own
stripe extraction and triangulation make the Profiles, each robot reporting its pose with a seeded
odometry error; ``--exposure-control``: each pair's exposure chosen as the agent's
``exposure_control = true`` does), or with ``--scanner raycast`` the ideal ray-cast scanner
(:mod:`triscan.sim_scenes.raycast`, ten times faster). The fusion runs **in process**: every
message is encoded and decoded (the wire) and fed to the service's core,
:class:`~triscan.fusion.fuser.Fuser` (ingest, ray carving, end of sweep, the fleet alignment, the
summary) — the engine and Zenoh add transport, not decisions. The summary is scored against
:mod:`triscan.tools.truth`:

- an entry **covers** a true object of its family (raised, pit) when its rectangle reaches within
  10 mm of the object's footprint; a gateway entry covers a true gateway when its centre lies within
  40 mm of the gap's middle, or between the two objects (outside both footprints, its distances to them
  adding up to at most the gap plus 30 mm: the entry describes a passage between those two where the
  map saw only part of their facing sides). An object is **lit** when some robot's laser lit at
  least 3 points of it in its camera's view where it differs from the floor (a pit's walls or bottom
  more than 8 mm down, a raised object more than 5 mm up: a pit's wall lit only at its top
  millimetres looks like floor to any scanner), points the agent's extractor can have found (a line
  at least 1.5 times as bright as the threshold it applied to that frame, at least 3 px inside the
  image, on a segment of at least its 8 columns:
  :meth:`~triscan.tools.fleetscan.LitSurfaces.extractable`); a gateway when both sides are.
  ``recall`` is the fraction of the lit objects an entry covers; ``spurious`` counts entries that
  cover nothing;
- ``false_safe`` counts decided verdicts that need fewer robots than the truth of an object they
  cover, or say ``drive``/``pass`` where the truth does not — plus lit objects no entry covers;
- ``false_free_cells``: cells the floor occupancy grid calls free that lie entirely inside a raised
  object or a pit (:func:`~triscan.tools.truth.filled_cells`); ``free_cells``: all it calls free
  (the hits-only baseline calls free only floor it hit);
- ``decided``: the fraction of covered objects whose covering entry (the one nearest its centre)
  is decided; ``decided_observable`` the same among the objects whose deciding surfaces some
  laser lit where the extractor can have found them
  (:func:`~triscan.tools.fleetscan.deciding_observed`); ``decided_correct`` the fraction of
  decided entries whose verdict and robots equal their object's truth; ``unknown`` the fraction
  of covering entries left unknown;
- ``measured_fraction``: of the covered raised objects and pits, the heights (depths) and widths
  that are measured rather than bounded; ``height_err_p95_mm``, ``width_err_p95_mm``: the 95th
  percentile of |error| of the measured ones (``length_err_p95_mm`` the same for the other side);
  ``wrong_measured``: the measured heights, widths and lengths whose error
  exceeds their uncertainty by more than a voxel (a verdict trusts the measured interval);
  ``unsafe_bounds``: covering entries whose interval, on the end a verdict takes (a gap's width at
  most, a gateway's at least, a height at most, a top depth at least), excludes the truth;
  ``wrong_decided``: the decided covering entries whose verdict or robots differ from the truth's
  (the safe ones ask for more robots or say impassable; the unsafe ones are in ``unsafe`` too);
- ``decided_observable_by_family``: for raised objects, pits and gateways, how many were
  observable and how many of those decided;
- ``unknown_needs``: what the unknown covering entries say would decide them, counted by the true
  object's kind; ``unknown_observable_needs`` the same for the objects whose deciding surfaces were
  lit (where the map had the evidence and did not use it).

Goals (issue 10): ``false_safe`` = 0 and ``false_free_cells`` = 0 over 50 arenas;
``decided_correct`` ≥ 0.95; ``decided_observable`` ≥ 0.7; ``recall`` ≥ 0.95; ≥ 80 % of heights and
widths measured, within ±5 mm and ±8 mm at p95. The baseline in the same run is the same fusion
without ray carving (``--no-baseline`` skips it): hits alone, nothing known free.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from triscan.protocol.cli import examples, plain

log = logging.getLogger("triscan.bench.obstacles")

FAMILY = {"obstacle": "raised", "wall": "raised", "step": "raised", "hole": "pit", "trench": "pit",
          "gateway": "gateway"}
#: how close an entry's rectangle must come to a footprint to cover it, m
COVER_M = 0.010
#: how close a gateway entry's centre must be to the true gap's middle, m
GATEWAY_MATCH_M = 0.040
#: ... or how little longer than the gap the way from its centre to the two objects' footprints may be, m
GATEWAY_BETWEEN_M = 0.030


@dataclass
class SceneScore:
    """What one arena scored (counts; fractions are taken over all arenas)."""

    seed: int
    objects: int = 0
    lit: int = 0
    found: int = 0
    spurious: int = 0
    false_safe: int = 0
    false_free_cells: int = 0
    free_cells: int = 0
    covered: int = 0
    decided: int = 0
    observable: int = 0
    observable_decided: int = 0
    decided_entries: int = 0
    decided_correct: int = 0
    unknown_entries: int = 0
    covering_entries: int = 0
    dims: int = 0
    dims_measured: int = 0
    height_err_mm: list[float] = field(default_factory=list)
    width_err_mm: list[float] = field(default_factory=list)
    length_err_mm: list[float] = field(default_factory=list)
    observable_by: Counter[str] = field(default_factory=Counter)
    observable_decided_by: Counter[str] = field(default_factory=Counter)
    unknown_why: Counter[str] = field(default_factory=Counter)
    unknown_observable_why: Counter[str] = field(default_factory=Counter)
    unsafe: list[str] = field(default_factory=list)
    wrong_measured: list[str] = field(default_factory=list)
    unsafe_bounds: list[str] = field(default_factory=list)
    wrong_decided: list[str] = field(default_factory=list)
    seconds: float = 0.0


def _between(ob: Any, t: Any, shapes: dict[str, Any]) -> bool:
    """Whether gateway entry ``ob``'s centre lies in the passage between true gateway ``t``'s objects."""
    xy = np.array([[ob.x_m, ob.y_m]])
    da, db = (float(shapes[n].signed_distance(xy)[0]) for n in t.parts)
    return da > 0 and db > 0 and da + db <= t.width_m + GATEWAY_BETWEEN_M


def _rect_points(ob: Any) -> np.ndarray:
    """Nine points (9, 2) of an entry's rectangle (centre, corners, edge middles), map m."""
    h = math.radians(ob.heading_deg)
    u = np.array([math.cos(h), math.sin(h)]) * ob.width_mm / 2e3
    v = np.array([-math.sin(h), math.cos(h)]) * ob.length_mm / 2e3
    c = np.array([ob.x_m, ob.y_m])
    return np.array([c + a * u + b * v for a in (-1, 0, 1) for b in (-1, 0, 1)])


def _need(robots: int | None) -> float:
    return math.inf if robots is None else float(robots)


def unsafe(entry: Any, truth: Any) -> str:
    """Why a decided entry is a false "safe" for this true object ('' if it is not)."""
    if entry.verdict in ("unknown", "impassable"):
        return ""
    if _need(entry.robots_needed) < _need(truth.robots_needed):
        return f"{entry.verdict} {entry.robots_needed} < truth {truth.verdict} {truth.robots_needed}"
    if entry.verdict in ("drive", "pass") and truth.verdict != entry.verdict:
        return f"{entry.verdict} where the truth says {truth.verdict}"
    return ""


def unsafe_bound(entry: Any, truth: Any) -> str:
    """Why the entry's interval on the side a verdict trusts excludes the truth ('' if it does not).

    A verdict takes a gap's width at its upper end, a gateway's at its lower end, a raised
    object's height at its upper end and its top depth at its lower end (a deeper top lets fewer
    robots climb, or makes a climb of one too shallow to stand on): a bound there on the wrong side
    of the truth can make a verdict need fewer robots than the truth (whether or not this one was
    decided).
    """
    b = entry.to_json().get("bounds_mm") or {}
    fam = FAMILY[truth.kind]
    if fam == "gateway":
        lo = (b.get("width") or [None, None])[0]
        if lo is not None and lo > 1e3 * truth.width_m + BOUND_SLACK_MM:
            return f"{truth.name} width at least {lo} mm, true {1e3 * truth.width_m:.1f} mm"
        return ""
    if fam == "raised" and truth.depth_m is not None:
        lo = (b.get("top_depth") or [None, None])[0]
        if lo is not None and lo > 1e3 * truth.depth_m + BOUND_SLACK_MM:
            return f"{truth.name} top depth at least {lo} mm, true {1e3 * truth.depth_m:.1f} mm"
    name, true_mm = ("width", 1e3 * truth.width_m) if fam == "pit" else ("height", 1e3 * truth.height_m)
    hi = (b.get(name) or [None, None])[1]
    if hi is not None and hi < true_mm - BOUND_SLACK_MM:
        return f"{truth.name} {name} at most {hi} mm, true {true_mm:.1f} mm"
    return ""


def score_scene(seed: int, scene: Any, obstacles: list[Any], grid: Any, observed: Any, deciding: Any) -> SceneScore:
    """Score one arena's summary against its truth.

    ``observed(t)`` says whether some laser lit the true obstacle ``t`` in view, ``deciding(t)``
    whether its deciding surfaces were.
    """
    from triscan.tools.truth import expected_obstacles, filled_cells, object_shape

    sc = SceneScore(seed)
    truths = expected_obstacles(scene)
    shapes = {o.name: object_shape(o) for o in scene.objects}
    covers: dict[int, list[Any]] = {}
    for k, t in enumerate(truths):
        fam = FAMILY[t.kind]
        cands = [o for o in obstacles if FAMILY.get(o.kind) == fam]
        if fam == "gateway":
            got = [o for o in cands if math.hypot(o.x_m - t.x_m, o.y_m - t.y_m) <= GATEWAY_MATCH_M
                   or _between(o, t, shapes)]
        else:
            shape = shapes[t.name]
            got = [o for o in cands if float(shape.signed_distance(_rect_points(o)).min()) <= COVER_M]
        covers[k] = sorted(got, key=lambda o: math.hypot(o.x_m - t.x_m, o.y_m - t.y_m))
    used = {o.id for got in covers.values() for o in got}
    sc.spurious = sum(1 for o in obstacles if o.id not in used)
    for k, t in enumerate(truths):
        sc.objects += 1
        lit = bool(observed(t))
        sc.lit += lit
        got = covers[k]
        if not got:
            if lit and t.kind != "gateway":  # a lit object nothing covers: a robot would drive into it
                sc.false_safe += 1
                sc.unsafe.append(f"{t.name}: lit, no entry")
            continue
        sc.found += lit
        for o in got:
            why = unsafe(o, t)
            if why:
                sc.false_safe += 1
                sc.unsafe.append(f"{t.name}: {why}")
        best = got[0]
        why_bound = unsafe_bound(best, t)
        if why_bound:
            sc.unsafe_bounds.append(why_bound)
        sc.covered += 1
        sc.covering_entries += 1
        decided = best.verdict != "unknown"
        sc.decided += decided
        if deciding(t):
            sc.observable += 1
            sc.observable_decided += decided
            sc.observable_by[FAMILY[t.kind]] += 1
            sc.observable_decided_by[FAMILY[t.kind]] += decided
        if decided:
            sc.decided_entries += 1
            right = (best.verdict, best.robots_needed) == (t.verdict, t.robots_needed)
            sc.decided_correct += right
            if not right:
                sc.wrong_decided.append(f"{t.name} ({t.kind}): {best.verdict} {best.robots_needed}, "
                                        f"true {t.verdict} {t.robots_needed}")
        else:
            sc.unknown_entries += 1
            for n in best.needs:
                sc.unknown_why[f"{t.kind}: {n.what}"] += 1
                if deciding(t):
                    sc.unknown_observable_why[f"{t.kind}: {n.what}"] += 1
        if t.kind != "gateway":
            dims = best.to_json()["dimensions"]
            hname = "depth" if FAMILY[t.kind] == "pit" else "height"
            for name, true_mm, errs in ((hname, 1e3 * t.height_m, sc.height_err_mm),
                                        ("width", 1e3 * t.width_m, sc.width_err_mm),
                                        ("length", 1e3 * t.length_m, sc.length_err_mm)):
                sc.dims += name != "length"  # measured_fraction counts heights and widths, as issue 10's goal
                d = dims.get(name) or {}
                if d.get("known") == "measured":
                    sc.dims_measured += name != "length"
                    err = abs(float(d["value_mm"]) - true_mm)
                    errs.append(err)
                    if err > float(d.get("uncertainty_mm") or 0.0) + MEASURED_SLACK_MM:
                        sc.wrong_measured.append(f"{t.name} {name}: measured {d['value_mm']} ± "
                                                 f"{d.get('uncertainty_mm')} mm, true {true_mm:.1f} mm")
                        log.debug("seed %d %s", seed, sc.wrong_measured[-1])
    if grid is not None:
        origin = grid.map_xy(grid.origin[None, :])[0]
        filled = filled_cells(scene, (float(origin[0]), float(origin[1])), grid.shape, grid.cell_m)
        free = grid.occupancy() == 0
        sc.false_free_cells = int(np.count_nonzero(filled & free))
        sc.free_cells = int(np.count_nonzero(free))
    return sc


def fuse_messages(messages: list[Any], carve: bool = True) -> tuple[list[Any], Any]:
    """Encode, decode and fuse a fleet's messages in process; returns the summary and its height grid."""
    from triscan.fusion.settings import FusionSettings
    from triscan.tools.fleetscan import fuse_through_wire

    f = fuse_through_wire(messages, FusionSettings(fleet="bench", carve_rays=carve))
    return f.obstacles(), f.grid()


#: a measured size may miss the truth by its uncertainty and this much (a voxel) before it counts as
#: wrong (``wrong_measured``): a verdict takes the unsafe end of the measured interval, so a size
#: measured outside it can decide wrongly
MEASURED_SLACK_MM = 5.0
#: rounding of the bounds in ``bounds_mm`` (0.1 mm), for ``unsafe_bounds``
BOUND_SLACK_MM = 0.05

#: lit points on an object, away from the floor's level, that make it lit for recall and false safe
LIT_POINTS = 3
#: how far from the floor's level a lit point must be to show an object (m): below for pits (the depth at
#: which truth counts a pit's wall seen, :data:`~triscan.tools.truth.PIT_LIT_BELOW_M`), above else
LIT_ABOVE_M = 0.005


def lit_object(result: Any, t: Any) -> bool:
    """Whether some robot's laser lit true obstacle ``t`` in its camera's view, where it differs from floor.

    A pit counts when at least :data:`LIT_POINTS` lit points lie on its walls or bottom more than
    8 mm below the floor (twice the map's threshold: where the 4 mm line crosses a rim its centre is
    half on the floor), a raised object when they lie on it more than 5 mm above (the thresholds
    at which the map tells either from the floor); a gateway when both its sides do. A lit point
    counts only where the agent's extractor can have found it
    (:meth:`~triscan.tools.fleetscan.LitSurfaces.extractable`: bright enough, inside the image,
    on a segment long enough).
    """
    from triscan.tools.truth import PIT_LIT_BELOW_M

    lit = result.lit_points()
    z = lit.points_map[:, 2]
    bright = lit.extractable()
    for part in t.parts:
        on = (lit.label == part) & bright
        kind = next(o.kind for o in result.scene.objects if o.name == part)
        away = (z < -PIT_LIT_BELOW_M) if kind == "hole" else (z > LIT_ABOVE_M)
        if int((on & away).sum()) < LIT_POINTS:
            return False
    return True


def scan(scene: Any, seed: int, scanner: str, exposure_control: bool = False) -> tuple[list[Any], Any, Any]:
    """The fleet's messages, and ``observed(t)``/``deciding(t)`` from what the lasers lit."""
    from triscan.tools import fleetscan

    if scanner == "raycast":
        result = fleetscan.raycast_scene(scene, seed=seed)
    else:
        result = fleetscan.scan_scene(scene, seed=seed, exposure_control=exposure_control)
    return (result.messages, lambda t: lit_object(result, t),
            lambda t: fleetscan.deciding_observed(result, t, extractable_only=True))


def summary(scores: list[SceneScore]) -> dict[str, Any]:
    """The figures over all arenas."""
    tot = {f: sum(getattr(s, f) for s in scores) for f in (
        "objects", "lit", "found", "spurious", "false_safe", "false_free_cells", "free_cells", "covered", "decided",
        "observable",
        "observable_decided", "decided_entries", "decided_correct", "unknown_entries", "covering_entries", "dims",
        "dims_measured")}
    he = [e for s in scores for e in s.height_err_mm]
    we = [e for s in scores for e in s.width_err_mm]
    le = [e for s in scores for e in s.length_err_mm]
    why: Counter[str] = Counter()
    why_observable: Counter[str] = Counter()
    obs_by: Counter[str] = Counter()
    obs_decided_by: Counter[str] = Counter()
    for s in scores:
        why.update(s.unknown_why)
        why_observable.update(s.unknown_observable_why)
        obs_by.update(s.observable_by)
        obs_decided_by.update(s.observable_decided_by)

    def frac(a: str, b: str) -> float | None:
        return tot[a] / tot[b] if tot[b] else None

    return {
        "scenes": len(scores), "objects": tot["objects"], "lit": tot["lit"],
        "recall": frac("found", "lit"), "spurious": tot["spurious"], "false_safe": tot["false_safe"],
        "false_free_cells": tot["false_free_cells"], "free_cells": tot["free_cells"],
        "decided": frac("decided", "covered"),
        "decided_observable": frac("observable_decided", "observable"),
        "decided_observable_by_family": {fam: {"observable": obs_by[fam], "decided": obs_decided_by[fam]}
                                         for fam in ("raised", "pit", "gateway")},
        "decided_correct": frac("decided_correct", "decided_entries"),
        "unknown": frac("unknown_entries", "covering_entries"), "measured_fraction": frac("dims_measured", "dims"),
        "height_err_p95_mm": float(np.percentile(he, 95)) if he else None,
        "width_err_p95_mm": float(np.percentile(we, 95)) if we else None,
        "length_err_p95_mm": float(np.percentile(le, 95)) if le else None,
        "s_per_scene": float(np.mean([s.seconds for s in scores])) if scores else None,
        "unknown_needs": dict(why.most_common()),
        "unknown_observable_needs": dict(why_observable.most_common()),
        "unsafe": [f"seed {s.seed}: {u}" for s in scores for u in s.unsafe],
        "wrong_measured": [f"seed {s.seed}: {u}" for s in scores for u in s.wrong_measured],
        "unsafe_bounds": [f"seed {s.seed}: {u}" for s in scores for u in s.unsafe_bounds],
        "wrong_decided": [f"seed {s.seed}: {u}" for s in scores for u in s.wrong_decided],
    }


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``triscan-bench obstacles``."""
    p = argparse.ArgumentParser(prog="triscan-bench obstacles", description=plain(__doc__.split("\n\n")[0]))
    p.add_argument("--scenes", type=int, default=50, help="generated arenas (default 50)")
    p.add_argument("--seed", type=int, default=1, help="seed of the first arena (default 1)")
    p.add_argument("--scanner", choices=("render", "raycast"), default="render",
                   help="the image pipeline (default) or the ideal ray-cast scanner")
    p.add_argument("--no-baseline", action="store_true", help="skip the fusion without ray carving")
    p.add_argument("--exposure-control", action="store_true",
                   help="the image pipeline with the agent's exposure control (exposure_control = true)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    examples(p, "triscan-bench obstacles --json")
    args = p.parse_args(argv)
    # progress goes to stderr in both modes (--json keeps stdout for the one JSON object)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s obstacles: %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("triscan").setLevel(logging.WARNING)
    log.setLevel(logging.INFO)
    from triscan.tools.arena_gen import generate_scene

    scores, base = [], []
    t_all = time.perf_counter()
    for k in range(args.scenes):
        seed = args.seed + k
        t0 = time.perf_counter()
        scene = generate_scene(seed)
        messages, observed, deciding = scan(scene, seed, args.scanner, args.exposure_control)
        obstacles, grid = fuse_messages(messages)
        sc = score_scene(seed, scene, obstacles, grid, observed, deciding)
        sc.seconds = time.perf_counter() - t0
        scores.append(sc)
        if not args.no_baseline:
            b_obs, b_grid = fuse_messages(messages, carve=False)
            base.append(score_scene(seed, scene, b_obs, b_grid, observed, deciding))
        log.info("arena %d/%d (seed %d): %d objects, %d lit, %d entries, %d false safe, %d decided of %d covered "
                 "(%.1f s)", k + 1, args.scenes, seed, sc.objects, sc.lit, len(obstacles), sc.false_safe, sc.decided,
                 sc.covered, sc.seconds)
    result = summary(scores)
    result["scanner"] = args.scanner
    result["exposure_control"] = bool(args.exposure_control)
    result["seconds"] = time.perf_counter() - t_all
    if base:
        result["baseline_no_carving"] = {k: v for k, v in summary(base).items()
                                         if k not in ("unsafe", "wrong_measured", "unsafe_bounds", "wrong_decided",
                                                      "unknown_needs", "unknown_observable_needs",
                                                      "decided_observable_by_family")}
    if args.json:
        print(json.dumps(result))
        return 0
    _print(result)
    return 0


def _print(r: dict[str, Any]) -> None:
    def f(x: Any, fmt: str = ".3f") -> str:
        return "-" if x is None else format(x, fmt)

    b = r.get("baseline_no_carving", {})
    print(f"obstacles benchmark: {r['scenes']} generated arenas, {r['objects']} true obstacles ({r['lit']} lit), "
          f"scanner {r['scanner']}, {f(r['s_per_scene'], '.1f')} s per arena")
    print(f"{'figure':<22} {'evidence map':>13} {'hits only':>10}  goal")
    rows = [("false_safe", "d", "0"), ("false_free_cells", "d", "0"), ("free_cells", "d", ""),
            ("recall", ".3f", ">= 0.95"), ("spurious", "d", ""), ("decided", ".3f", ""),
            ("decided_observable", ".3f", ">= 0.7"),
            ("decided_correct", ".3f", ">= 0.95"), ("unknown", ".3f", ""), ("measured_fraction", ".3f", ">= 0.8"),
            ("height_err_p95_mm", ".1f", "<= 5"), ("width_err_p95_mm", ".1f", "<= 8")]
    for name, fmt, goal in rows:
        print(f"{name:<22} {f(r[name], fmt):>13} {f(b.get(name), fmt):>10}  {goal}")
    print("decided where observable, by family: " + ", ".join(
        f"{fam} {d['decided']}/{d['observable']}" for fam, d in r["decided_observable_by_family"].items()))
    if r["unknown_needs"]:
        print("still unknown, by what would decide it: " + ", ".join(f"{k} {v}" for k, v in r["unknown_needs"].items()))
    if r["unknown_observable_needs"]:
        print("unknown although the deciding surfaces were lit: "
              + ", ".join(f"{k} {v}" for k, v in r["unknown_observable_needs"].items()))
    for u in r["unsafe"]:
        print(f"  unsafe: {u}")
    for u in r["wrong_measured"]:
        print(f"  measured outside its uncertainty: {u}")
    for u in r["unsafe_bounds"]:
        print(f"  a bound on its unsafe side excludes the truth: {u}")
    for u in r["wrong_decided"]:
        print(f"  decided, not the truth's verdict: {u}")


if __name__ == "__main__":
    sys.exit(main())
