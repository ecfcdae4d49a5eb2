"""``triscan-bench align``: how much the fleet alignment corrects the robots' odometry.

Robots stand on a ring around a cluster of boxes, each looking at it, and sweep once
(:func:`triscan.tools.bench_fusion.sweep`: points in ``base_link`` of the true pose, published
with a pose off by a seeded odometry error of ``--sigma-mm`` / ``--sigma-deg`` (1 σ), which
each robot also reports as its covariance). The fused map is built twice from the same
Profiles: on odometry alone (the baseline of the run) and with the fleet alignment
(:meth:`triscan.fusion.fuser.Fuser.realign`). The figure is the RMS distance of the raised voxels
(≥ 10 mm above the floor, where odometry errors show) to the true surfaces, and the ratio
odometry / aligned; the solve's wall time is reported with it.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from typing import Any

import numpy as np

from triscan.fusion.fuser import Fuser
from triscan.fusion.settings import FusionSettings
from triscan.protocol.cli import examples, plain
from triscan.tools.bench_fusion import Box, ScanSettings, SyntheticRobot, SyntheticScene, sweep

log = logging.getLogger(__name__)

#: boxes of several sizes and headings around the map origin
SCENE = SyntheticScene((Box(0.05, 0.08, 0.10, 0.14, 0.08, 0.3), Box(-0.10, -0.06, 0.06, 0.12, 0.12, -0.5),
                        Box(0.12, -0.12, 0.07, 0.07, 0.06, 0.9), Box(-0.04, 0.20, 0.12, 0.05, 0.10, 0.1)))
RING_M = 0.45
SCAN = ScanSettings(profiles=40, points=500, near_m=0.15, far_m=0.75)


def ring(n: int, rng: np.random.Generator, sigma: tuple[float, float, float]) -> list[SyntheticRobot]:
    """``n`` robots on a ring of radius ``RING_M`` facing its centre, odometry off by N(0, ``sigma``)."""
    out = []
    for k in range(n):
        a = 2 * math.pi * k / n + 0.3
        err = tuple(float(s * rng.standard_normal()) for s in sigma)
        yaw = math.atan2(-math.sin(a), -math.cos(a))  # facing the centre
        out.append(SyntheticRobot(f"r{k + 1}", RING_M * math.cos(a), RING_M * math.sin(a), yaw,
                                  odom_error=(err[0], err[1], err[2]), boot_id=k + 1, odom_sigma=sigma))
    return out


def raised_rms_mm(fuser: Fuser) -> float:
    """RMS distance (mm) of the fused voxels ≥ 10 mm above the floor to the true surfaces."""
    c = fuser.fused()[0]
    c = c[c[:, 2] > 0.01]
    return 1e3 * float(np.sqrt(np.mean(SCENE.distance(c) ** 2)))


def trial(n: int, seed: int, sigma: tuple[float, float, float]) -> dict[str, float]:
    """One fleet of ``n`` robots: RMS on odometry and aligned (mm), and the solve's time (ms)."""
    rng = np.random.default_rng([seed, n])
    sweeps = [sweep(SCENE, r, rng, SCAN) for r in ring(n, rng, sigma)]
    out: dict[str, float] = {}
    for align in (False, True):
        fuser = Fuser(FusionSettings(align=align))
        for sw in sweeps:
            for p in sw.profiles:
                fuser.ingest(p)
            assert sw.done is not None
            fuser.end_sweep(sw.done)
        t0 = time.perf_counter()
        fuser.realign()
        if align:
            out["solve_ms"] = 1e3 * (time.perf_counter() - t0)
            out["aligned_robots"] = float(sum(r.settled for r in fuser.robots.values()))
        out["aligned_mm" if align else "odometry_mm"] = raised_rms_mm(fuser)
    return out


def run(robots: list[int], trials: int, sigma_mm: float, sigma_deg: float) -> dict[str, Any]:
    """Every fleet size ``trials`` times; means and ranges per size."""
    sigma = (sigma_mm * 1e-3, sigma_mm * 1e-3, math.radians(sigma_deg))
    rows = []
    for n in robots:
        res = [trial(n, seed, sigma) for seed in range(trials)]
        odo = np.array([r["odometry_mm"] for r in res])
        ali = np.array([r["aligned_mm"] for r in res])
        ms = np.array([r["solve_ms"] for r in res])
        rows.append({
            "robots": n, "trials": trials,
            "odometry_rms_mm": float(odo.mean()), "aligned_rms_mm": float(ali.mean()),
            "aligned_rms_max_mm": float(ali.max()), "ratio": float(odo.mean() / ali.mean()),
            "worse_trials": int((ali > odo).sum()),
            "solve_ms": float(np.median(ms)), "robots_aligned": float(np.mean([r["aligned_robots"] for r in res])),
        })
        log.info("%d robots: odometry %.2f mm, aligned %.2f mm RMS (%.1fx), solve %.0f ms", n,
                 rows[-1]["odometry_rms_mm"], rows[-1]["aligned_rms_mm"], rows[-1]["ratio"], rows[-1]["solve_ms"])
    return {"sigma_mm": sigma_mm, "sigma_deg": sigma_deg, "rows": rows}


def main(argv: list[str] | None = None) -> int:
    """``triscan-bench align [--robots 2,4,8] [--trials N] [--sigma-mm S] [--sigma-deg A] [--json]``."""
    p = argparse.ArgumentParser(prog="triscan-bench align", description=plain(__doc__.splitlines()[0]))
    p.add_argument("--robots", default="2,4,8", help="fleet sizes, comma-separated (default 2,4,8)")
    p.add_argument("--trials", type=int, default=5, help="seeded fleets per size (default 5)")
    p.add_argument("--sigma-mm", type=float, default=4.0, help="odometry error, 1 sigma in x and y (default 4 mm)")
    p.add_argument("--sigma-deg", type=float, default=0.4, help="odometry error, 1 sigma in yaw (default 0.4 deg)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    examples(p, "triscan-bench align --json")
    args = p.parse_args(argv)
    try:
        robots = [int(x) for x in args.robots.split(",") if x.strip()]
    except ValueError:
        p.error(f"--robots: expected integers separated by commas, got {args.robots!r}")
    if not robots or min(robots) < 1 or args.trials < 1:
        p.error("--robots and --trials must be at least 1")
    logging.basicConfig(level=logging.WARNING if args.json else logging.INFO, format="%(asctime)s %(message)s",
                        datefmt="%H:%M:%S")
    logging.getLogger("triscan.fusion").setLevel(logging.WARNING)
    result = run(robots, args.trials, args.sigma_mm, args.sigma_deg)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"fleet alignment, odometry error {args.sigma_mm:g} mm / {args.sigma_deg:g} deg (1 sigma), "
          f"{args.trials} fleets per size; RMS of raised voxels to the true surfaces:")
    heads = ("robots", 6), ("odometry mm", 12), ("aligned mm", 11), ("ratio", 6), ("worse", 6), ("solve ms", 9), \
        ("aligned", 8)
    print(" ".join(f"{h:>{w}}" for h, w in heads))
    for r in result["rows"]:
        print(f"{r['robots']:>6} {r['odometry_rms_mm']:>12.2f} {r['aligned_rms_mm']:>11.2f} {r['ratio']:>5.1f}x "
              f"{r['worse_trials']:>6} {r['solve_ms']:>9.0f} {r['robots_aligned']:>8.1f}")
    return 0
