"""``triscan-bench explore``: do robots that go and look decide what one sweep left unknown?

Each generated arena (``triscan-sim generate``, seeds ``--seed`` … ``--seed + scenes - 1``) is
explored in process (:func:`triscan.tools.explore.explore_scene`: the ideal ray-cast scanner, the
fusion core through the wire's codec, the planner of :mod:`triscan.fusion.planner`, the simulator's
motion with odometry drift) and scored against :mod:`triscan.tools.truth` as
``triscan-bench obstacles`` scores (:func:`~triscan.tools.bench_obstacles.score_scene`), once
after the first sweep (the baseline, in the same run) and once at the end:

- ``unknown_before``, ``unknown_after``: the fraction of covering entries left ``unknown``, mean
  over the arenas; ``unknown_before_ge_0_3`` / ``unknown_after_ge_0_3`` the same over the arenas
  where it was at least 0.3 before (the issue's goal: ≤ 0.05 after);
- ``false_safe``, ``false_free_cells`` (summed; must stay 0), ``decided_correct`` (pooled, after),
  ``wrong_decided`` (the decided entries whose verdict or robots differ from the truth's, after),
  ``unsafe_bounds`` (the end of an interval a verdict takes that excludes the truth, after, as
  ``triscan-bench obstacles`` says);
- ``falls``: times a robot's body touched an object, a pit it cannot drive across or another
  robot on the truth, whatever the map said (must be 0); ``distance_m`` driven per arena (mean),
  ``time_to_decide_s``: simulated time (driving at 20 mm/s, sweeping at 15 Profiles/s, robots in
  parallel within a round) until the last round that decided something (mean);
- ``rms_per_robot_mm``: RMS distance of the fused map's voxels (robots' bodies left out) to the true
  surfaces with one rigid correction per robot (the fleet alignment); ``rms_odometry_mm`` the same
  Profiles fused without alignment; ``rms_graph_mm`` the same Profiles fused as a pose graph over
  the stops (:func:`triscan.tools.explore.fuse_stops`: a correction per stop, odometry edges
  between a robot's stops); ``stops`` per arena (mean).

``--drift-mm-per-m`` and ``--drift-deg-per-m`` set the odometry's drift per metre driven (default
10 mm and 1°, the simulated firmware's order): the graph matters where a robot's error differs
from stop to stop. ``--robots K`` generates arenas of K robots (default: 2–4 drawn).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from typing import Any

import numpy as np

from triscan.protocol.cli import examples, plain

log = logging.getLogger("triscan.bench.explore")


def _rms_mm(scene: Any, f: Any) -> float | None:
    """RMS (mm) of the fused voxels, those on the robots' bodies wherever they stood left out, to the
    arena's true surfaces (its robots removed: they moved)."""
    import dataclasses

    from triscan.fusion.obstacles import on_robots
    from triscan.tools.truth import cloud_distance_m

    c, _, _ = f.fused()
    if not len(c):
        return None
    stops = f.robot_stops()
    keep = ~on_robots(c, stops, 0.05 + 0.01) if len(stops) else np.ones(len(c), dtype=bool)
    d = cloud_distance_m(dataclasses.replace(scene, robots=()), c[keep])
    return float(1e3 * np.sqrt(np.mean(d ** 2))) if len(d) else None


def run_arena(seed: int, rounds: int, drift_m_per_m: float = 0.01, drift_rad_per_m: float = 0.017453292519943295,
              robots: int | None = None) -> dict[str, Any]:
    """Explore one generated arena and score it before and after (module docstring)."""
    from triscan.fusion.settings import FusionSettings
    from triscan.tools.arena_gen import generate_scene
    from triscan.tools.bench_obstacles import lit_object, score_scene
    from triscan.tools.explore import ExploreSettings, explore_scene, fuse_stops
    from triscan.tools.fleetscan import deciding_observed, fuse_through_wire

    scene = generate_scene(seed, robots)
    t0 = time.perf_counter()
    res = explore_scene(scene, seed=seed, settings=ExploreSettings(rounds=rounds, drift_m_per_m=drift_m_per_m,
                                                                   drift_rad_per_m=drift_rad_per_m))
    scan = res.scan

    def observed(t: Any) -> bool:
        return lit_object(scan, t)

    def deciding(t: Any) -> bool:
        return deciding_observed(scan, t, extractable_only=True)

    before = score_scene(seed, scene, res.before, res.grid_before, observed, deciding)
    after = score_scene(seed, scene, res.after, res.fuser.grid(), observed, deciding)
    odo = fuse_through_wire([*scan.profiles, *scan.sweeps], FusionSettings(fleet="explore", align=False))
    graph = fuse_stops(list(scan.profiles), list(scan.sweeps), FusionSettings(fleet="explore"))

    def unknown(sc: Any) -> float:
        return sc.unknown_entries / sc.covering_entries if sc.covering_entries else 0.0

    return {
        "seed": seed, "unknown_before": unknown(before), "unknown_after": unknown(after),
        "false_safe": after.false_safe, "false_safe_before": before.false_safe,
        "false_free_cells": after.false_free_cells, "decided_entries": after.decided_entries,
        "decided_correct": after.decided_correct, "falls": len(res.falls), "fall_list": res.falls,
        "distance_m": float(sum(leg.length_m for leg in res.legs)), "legs": len(res.legs),
        "rounds": res.rounds_run, "time_to_decide_s": res.decided_time_s,
        "rms_per_robot_mm": _rms_mm(scene, res.fuser), "rms_odometry_mm": _rms_mm(scene, odo),
        "rms_graph_mm": _rms_mm(scene, graph), "stops": len({(p.robot_id, p.boot_id) for p in scan.profiles}),
        "unsafe": after.unsafe, "wrong_decided": after.wrong_decided, "unsafe_bounds": after.unsafe_bounds,
        "seconds": time.perf_counter() - t0,
    }


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The figures over all arenas."""
    def mean(key: str, sel: list[dict[str, Any]] | None = None) -> float | None:
        vals = [r[key] for r in (rows if sel is None else sel) if r[key] is not None]
        return float(np.mean(vals)) if vals else None

    hard = [r for r in rows if r["unknown_before"] >= 0.3]
    decided = sum(r["decided_entries"] for r in rows)
    return {
        "scenes": len(rows), "unknown_before": mean("unknown_before"), "unknown_after": mean("unknown_after"),
        "scenes_unknown_ge_0_3": len(hard), "unknown_before_ge_0_3": mean("unknown_before", hard),
        "unknown_after_ge_0_3": mean("unknown_after", hard),
        "false_safe": sum(r["false_safe"] for r in rows), "false_free_cells": sum(r["false_free_cells"] for r in rows),
        "decided_correct": sum(r["decided_correct"] for r in rows) / decided if decided else None,
        "falls": sum(r["falls"] for r in rows), "distance_m": mean("distance_m"),
        "time_to_decide_s": mean("time_to_decide_s"), "rms_graph_mm": mean("rms_graph_mm"), "stops": mean("stops"),
        "rms_per_robot_mm": mean("rms_per_robot_mm"), "rms_odometry_mm": mean("rms_odometry_mm"),
        "s_per_scene": mean("seconds"),
        "falls_list": [f"seed {r['seed']}: {x}" for r in rows for x in r["fall_list"]],
        "unsafe": [f"seed {r['seed']}: {x}" for r in rows for x in r["unsafe"]],
        "wrong_decided": [f"seed {r['seed']}: {x}" for r in rows for x in r["wrong_decided"]],
        "unsafe_bounds": [f"seed {r['seed']}: {x}" for r in rows for x in r["unsafe_bounds"]],
        "false_free_by_seed": {str(r["seed"]): r["false_free_cells"] for r in rows if r["false_free_cells"]},
    }


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``triscan-bench explore``."""
    p = argparse.ArgumentParser(prog="triscan-bench explore", description=plain(__doc__.split("\n\n")[0]))
    p.add_argument("--scenes", type=int, default=20, help="generated arenas (default 20)")
    p.add_argument("--seed", type=int, default=1, help="seed of the first arena (default 1)")
    p.add_argument("--rounds", type=int, default=30, help="rounds of plan, drive and sweep (default 30)")
    p.add_argument("--drift-mm-per-m", type=float, default=10.0,
                   help="odometry drift per metre driven, mm (default 10)")
    p.add_argument("--drift-deg-per-m", type=float, default=1.0,
                   help="odometry heading drift per metre driven, degrees (default 1)")
    p.add_argument("--robots", type=int, default=None,
                   help="robots per arena (default: the generator draws 2-4)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    examples(p, "triscan-bench explore --scenes 5 --json", "triscan-bench explore --scenes 10 --drift-mm-per-m 50",
             "triscan-bench explore --scenes 10 --robots 8")
    args = p.parse_args(argv)
    if args.robots is not None and not 1 <= args.robots <= 16:
        p.error(f"--robots: expected 1 .. 16, got {args.robots}")
    for name in ("drift_mm_per_m", "drift_deg_per_m"):
        value = getattr(args, name)
        if not (math.isfinite(value) and 0 <= value <= 1000):
            p.error(f"--{name.replace('_', '-')}: expected 0 .. 1000, got {value}")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s explore: %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("triscan").setLevel(logging.WARNING)
    log.setLevel(logging.INFO)
    rows = []
    for k in range(args.scenes):
        r = run_arena(args.seed + k, args.rounds, args.drift_mm_per_m * 1e-3, math.radians(args.drift_deg_per_m),
                      args.robots)
        rows.append(r)
        log.info("arena %d/%d (seed %d): unknown %.2f -> %.2f, %d legs, %.2f m, %d falls, %d false safe (%.1f s)",
                 k + 1, args.scenes, r["seed"], r["unknown_before"], r["unknown_after"], r["legs"], r["distance_m"],
                 r["falls"], r["false_safe"], r["seconds"])
    out = summary(rows)
    if args.json:
        print(json.dumps(out))
        return 0

    def f(x: Any, fmt: str = ".3f") -> str:
        return "-" if x is None else format(x, fmt)

    print(f"explore benchmark: {out['scenes']} generated arenas, ray-cast scanner, {f(out['s_per_scene'], '.1f')} s "
          f"per arena")
    print(f"unknown: {f(out['unknown_before'])} after one sweep -> {f(out['unknown_after'])} after exploring; "
          f"over the {out['scenes_unknown_ge_0_3']} arenas at >= 0.3: {f(out['unknown_before_ge_0_3'])} -> "
          f"{f(out['unknown_after_ge_0_3'])} (goal <= 0.05)")
    print(f"false safe {out['false_safe']} (goal 0), false free cells {out['false_free_cells']} (goal 0), "
          f"decided correct {f(out['decided_correct'])}, falls {out['falls']} (goal 0)")
    print(f"driven {f(out['distance_m'], '.2f')} m per arena, time to decide {f(out['time_to_decide_s'], '.0f')} s "
          f"(simulated)")
    print(f"cloud RMS to the truth: pose graph over the stops {f(out['rms_graph_mm'], '.2f')} mm "
          f"({f(out['stops'], '.1f')} stops per arena), one correction per robot "
          f"{f(out['rms_per_robot_mm'], '.2f')} mm, odometry alone {f(out['rms_odometry_mm'], '.2f')} mm")
    for x in out["falls_list"]:
        print(f"  fall: {x}")
    for x in out["unsafe"]:
        print(f"  unsafe: {x}")
    for x in out["wrong_decided"]:
        print(f"  decided, not the truth's verdict: {x}")
    for x in out["unsafe_bounds"]:
        print(f"  a bound on its unsafe side excludes the truth: {x}")
    for seed, n in out["false_free_by_seed"].items():
        print(f"  false free cells: seed {seed}: {n}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
