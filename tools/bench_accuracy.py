"""``triscan-bench accuracy``: the paper's Table I procedure and range sweep, both pipelines.

On simulated frames (``triscan.sim_scenes``) with the same physics for both:

- **project**: ``triscan.agent.stripe.extract_stripe`` + ``triscan.agent.measure.measure_profile``
  (ray–plane triangulation with the nominal geometry);
- **baseline** (the paper's): ``triscan.tools.paper_pipeline.paper_stripe`` (difference, Gaussian,
  fixed threshold, particles, binary centroid) + equations (4)–(6) with the nominal parameters.

Table I: 20 repeats (seeds 0..19) of ``paper_table1`` (D_A..D_D, ΔW_AB, ΔW_CD, h2A..h2D) and
``corridor`` (θ1, θ2); errors are the mean absolute error over the repeats (a repeat that finds
nothing counts as an error equal to the true value). Range: the wall of ``range_wall`` (front
scanner) moved 100..1200 mm; the range is the farthest distance, reached without a gap from the
nearest, measured within 2 % in at least 19 of 20 repeats. The plot is the paper's Fig. 7.

Exposure (``triscan.tools.bench_exposure``), fixed against controlled in the same run: the floor
range (rear scanner, bare grey floor, office light and sunlight: the distance to which >= 90 % of
the floor columns are found, over the agent's default sweep, with its duration in frame periods
and seconds) and the white range (the range above with the wall swept to 1500 mm, the front
scanner's controller running from shot to shot).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from triscan.agent.measure import measure_profile
from triscan.agent.optics import ScannerGeometry, distance_eq4, spot_height_eq6
from triscan.agent.stripe import Stripe, extract_stripe
from triscan.protocol.cli import examples, plain
from triscan.sim_scenes.render import FramePair, Renderer
from triscan.sim_scenes.scene import Scene, load_scene
from triscan.sim_scenes.world import World
from triscan.tools.paper_pipeline import paper_stripe
from triscan.tools.sim_scan import STRIPE_CONFIG

#: The project's extractor as ``triscan-sim scan`` runs it (widest line 48 px, as the paper pipeline).
PROJECT_STRIPE = STRIPE_CONFIG

#: SCANNER.md, Table I: published errors (mm, deg).
PAPER_ERRORS: dict[str, float] = {
    "D_A": 1.0, "D_B": 2.0, "D_C": 3.0, "D_D": 6.0, "W_AB": 3.0, "W_CD": 2.0,
    "h2_A": 2.0, "h2_B": 2.5, "h2_C": 2.5, "h2_D": 3.0, "theta_1": 2.0, "theta_2": 3.0,
}
PAPER_RANGE_MM = 600.0
#: the range wall is swept to this distance, mm
WALL_MAX_MM = 1500.0
OBJECTS = ("A", "B", "C", "D")


@dataclass(frozen=True)
class Part:
    """What one pipeline measured of one object (metres, radians)."""

    distance_m: float
    left_m: float
    right_m: float
    height_m: float
    angle_rad: float


def _majority(labels: np.ndarray, cols: np.ndarray, names: tuple[str, ...]) -> str | None:
    ids = labels[cols]
    ids = ids[ids >= 0]
    if ids.size == 0:
        return None
    return names[int(np.bincount(ids).argmax())]


def project_parts(pair: FramePair, geometry: ScannerGeometry, joint_rad: float = 0.0) -> dict[str, list[Part]]:
    """Faces measured by the project's pipeline, grouped by the true object they lie on."""
    stripe = extract_stripe(pair.on, pair.off, PROJECT_STRIPE)
    m = measure_profile(stripe, geometry, joint_rad=joint_rad)
    out: dict[str, list[Part]] = {}
    for f in m.faces:
        cols = np.arange(f.first_index, f.last_index + 1)
        name = _majority(pair.truth.object_id, cols, pair.truth.labels)
        if name is not None:
            out.setdefault(name, []).append(Part(f.distance_m, f.left_m, f.right_m, f.height_m, f.angle_rad))
    return out


def baseline_parts(pair: FramePair, geometry: ScannerGeometry) -> dict[str, list[Part]]:
    """The paper's pipeline: particles of ``paper_stripe``, equations (4), (5), (6), line angle."""
    stripe: Stripe = paper_stripe(pair.on, pair.off)
    cam = geometry.camera
    f, p = cam.focal_m or 2.56e-3, cam.pixel_pitch_m or 2.36e-3 / 640
    out: dict[str, list[Part]] = {}
    for k in range(int(stripe.labels.max()) + 1 if stripe.labels.size else 0):
        cols = np.flatnonzero((stripe.labels == k) & np.isfinite(stripe.centers))
        if cols.size < 3:
            continue
        name = _majority(pair.truth.object_id, cols, pair.truth.labels)
        if name is None:
            continue
        u = (stripe.centers[cols] - cam.cy) * p  # image-plane offset below the centre line, m
        D = distance_eq4(u, f, geometry.laser_offset_m, geometry.tilt_rad)
        v = (cols - cam.cx) * p  # image-plane offset right of the centre, m
        lateral = v * D / f  # eq. (5) with S2 = f: camera x
        sign = 1.0 if geometry.mount == "rear" else -1.0  # camera x is base_link +y (rear), -y (front)
        y = sign * lateral
        good = np.isfinite(D) & (D > 0)
        if good.sum() < 3:
            continue
        D, y = D[good], y[good]
        lat_c, D_c = lateral[good] - lateral[good].mean(), D - D.mean()
        _, _, vt = np.linalg.svd(np.column_stack([lat_c, D_c]), full_matrices=False)
        angle = math.atan2(abs(vt[0][0]), abs(vt[0][1]))
        h2 = float(spot_height_eq6(geometry.laser_height_m, float(np.mean(D)), geometry.tilt_rad))
        out.setdefault(name, []).append(Part(float(np.mean(D)), float(y.max()), float(y.min()), h2, angle))
    return out


def _front_part(parts: list[Part]) -> Part | None:
    """The object's face towards the camera: the part of widest lateral extent."""
    return max(parts, key=lambda q: q.left_m - q.right_m) if parts else None


def table1_values(parts: dict[str, list[Part]]) -> dict[str, float]:
    """D_*, h2_* (mm) and the gateway widths W_AB, W_CD (mm) from measured parts (NaN if missing)."""
    vals: dict[str, float] = {}
    front = {n: _front_part(parts.get(n, [])) for n in OBJECTS}
    for n in OBJECTS:
        q = front[n]
        vals[f"D_{n}"] = q.distance_m * 1000 if q else math.nan
        vals[f"h2_{n}"] = q.height_m * 1000 if q else math.nan

    def edge(name: str, side: str) -> float:
        ps = parts.get(name, [])
        if not ps:
            return math.nan
        return max(q.left_m for q in ps) if side == "left" else min(q.right_m for q in ps)

    vals["W_AB"] = (edge("B", "right") - edge("A", "left")) * 1000
    vals["W_CD"] = (edge("D", "right") - edge("C", "left")) * 1000
    return vals


def corridor_values(parts: dict[str, list[Part]]) -> dict[str, float]:
    """θ1 (wall10), θ2 (wall30) in degrees: the angle of the longest part on each wall."""
    out = {}
    for key, wall in (("theta_1", "wall10"), ("theta_2", "wall30")):
        ps = parts.get(wall, [])
        q = max(ps, key=lambda q: abs(q.left_m - q.right_m)) if ps else None
        out[key] = math.degrees(q.angle_rad) if q else math.nan
    return out


def _mae(values: list[float], true: float) -> float:
    errs = [abs(v - true) if math.isfinite(v) else abs(true) for v in values]
    return float(np.mean(errs))


def _mae_found(values: list[float], true: float) -> float | None:
    errs = [abs(v - true) for v in values if math.isfinite(v)]
    return round(float(np.mean(errs)), 3) if errs else None


def _repeat(scene: Scene, robot: str, repeats: int, fn: Callable[[FramePair, Renderer], dict[str, float]]
            ) -> list[dict[str, float]]:
    world = World(scene)
    out = []
    for seed in range(repeats):
        r = Renderer(scene, robot, seed=seed, world=world)
        out.append(fn(r.render_pair(), r))
    return out


def table1(repeats: int = 20) -> list[dict[str, Any]]:
    """The Table I items for both pipelines."""
    t1 = load_scene("paper_table1")
    cor = load_scene("corridor")
    truth = dict(t1.truth)
    true = {f"D_{n}": truth[f"D_{n}_mm"] for n in OBJECTS}
    true |= {f"h2_{n}": truth[f"h2_{n}_mm"] for n in OBJECTS}
    true |= {"W_AB": truth["W_AB_mm"], "W_CD": truth["W_CD_mm"],
             "theta_1": cor.truth["theta_1_deg"], "theta_2": cor.truth["theta_2_deg"]}
    proj = _repeat(t1, "r1", repeats, lambda p, r: table1_values(project_parts(p, r.geometry)))
    base = _repeat(t1, "r1", repeats, lambda p, r: table1_values(baseline_parts(p, r.geometry)))
    proj_c = _repeat(cor, "r1", repeats, lambda p, r: corridor_values(project_parts(p, r.geometry)))
    base_c = _repeat(cor, "r1", repeats, lambda p, r: corridor_values(baseline_parts(p, r.geometry)))
    items = []
    for name in PAPER_ERRORS:
        pv = [d[name] for d in (proj_c if name.startswith("theta") else proj)]
        bv = [d[name] for d in (base_c if name.startswith("theta") else base)]
        err, berr = _mae(pv, true[name]), _mae(bv, true[name])
        items.append({
            "name": name, "unit": "deg" if name.startswith("theta") else "mm", "true": true[name],
            "error": round(err, 3), "baseline_error": round(berr, 3), "paper_error": PAPER_ERRORS[name],
            "found": sum(math.isfinite(v) for v in pv), "baseline_found": sum(math.isfinite(v) for v in bv),
            "goal_met": err <= PAPER_ERRORS[name] / 2,
        })
    return items


def wall_at(base: Scene, D_m: float) -> Scene:
    """``range_wall`` with the wall's face ``D_m`` in front of the front camera (x = 50 mm)."""
    wall = base.objects[0]
    moved = dataclasses.replace(wall, x_m=0.05 + D_m + wall.size_m[0] / 2)
    return dataclasses.replace(base, objects=(moved, *base.objects[1:]))


def range_sweep(distances_mm: list[float], repeats: int = 20) -> list[dict[str, Any]]:
    """Per distance: distance error (mean absolute, mm) and repeats within 2 %, both pipelines."""
    base = load_scene("range_wall")
    rows = []
    for D_mm in distances_mm:
        scene = wall_at(base, D_mm / 1000)
        world = World(scene)
        pe: list[float] = []
        be: list[float] = []
        for seed in range(repeats):
            r = Renderer(scene, "r1", seed=seed, world=world)
            pair = r.render_pair()
            for parts, acc in ((project_parts(pair, r.geometry), pe), (baseline_parts(pair, r.geometry), be)):
                q = _front_part(parts.get("wall", []))
                acc.append(q.distance_m * 1000 if q else math.nan)
        rows.append({
            "distance_mm": D_mm,
            "error_mm": round(_mae(pe, D_mm), 3), "baseline_error_mm": round(_mae(be, D_mm), 3),
            "found": sum(math.isfinite(v) for v in pe), "baseline_found": sum(math.isfinite(v) for v in be),
            "error_found_mm": _mae_found(pe, D_mm), "baseline_error_found_mm": _mae_found(be, D_mm),
            "within_2pct": sum(math.isfinite(v) and abs(v - D_mm) <= 0.02 * D_mm for v in pe),
            "baseline_within_2pct": sum(math.isfinite(v) and abs(v - D_mm) <= 0.02 * D_mm for v in be),
        })
    return rows


def reach_mm(rows: list[dict[str, Any]], key: str, need: int) -> float | None:
    """Farthest distance reached without a gap from the first good one (``key`` >= ``need``)."""
    best = None
    for row in rows:
        if row[key] >= need:
            best = row["distance_mm"]
        elif best is not None:
            break
    return best


def plot(path: Path, sweep: list[dict[str, Any]], items: list[dict[str, Any]], repeats: int) -> None:
    """The paper's Fig. 7: distance error against distance, both pipelines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    d = [r["distance_mm"] for r in sweep]

    def curve(key: str, found: str) -> list[float]:
        # only where the line is found in at least half the repeats
        return [r[key] if r[key] is not None and 2 * r[found] >= repeats else math.nan for r in sweep]

    ax.plot(d, curve("error_found_mm", "found"), "o-", label="project (range_wall, front)")
    ax.plot(d, curve("baseline_error_found_mm", "baseline_found"), "s--",
            label="paper's pipeline (range_wall, front)")
    t1 = [i for i in items if i["name"].startswith("D_")]
    ax.plot([i["true"] for i in t1], [i["error"] for i in t1], "^", ms=9, label="project, Table I (rear)")
    ax.plot([i["true"] for i in t1], [i["baseline_error"] for i in t1], "v", ms=9, label="paper's pipeline, Table I")
    ax.plot([i["true"] for i in t1], [i["paper_error"] for i in t1], "kx", ms=9, label="published (Table I)")
    ax.set_xlabel("distance D (mm)")
    ax.set_ylabel("mean absolute error (mm)")
    ax.set_yscale("log")
    ax.set_title(f"Distance error vs distance ({repeats} repeats; drawn where the line is found)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(repeats: int = 20, step_mm: float = 50.0, floor_repeats: int = 2) -> dict[str, Any]:
    from triscan.tools.bench_exposure import floor_ranges, white_sweep

    items = table1(repeats)
    distances = [float(x) for x in np.arange(100.0, WALL_MAX_MM + 1e-9, step_mm)]
    sweep = range_sweep(distances, repeats)
    need = math.ceil(0.95 * repeats)
    white = white_sweep(distances, repeats)
    floor = floor_ranges(floor_repeats)
    office, office_fixed = floor["office_control"], floor["office_fixed"]
    sun, sun_fixed = floor["sunlight_control"], floor["sunlight_fixed"]
    white_range = reach_mm(white, "within_2pct", need)
    return {
        "repeats": repeats, "items": items,
        "range_mm": reach_mm(sweep, "within_2pct", need),
        "baseline_range_mm": reach_mm(sweep, "baseline_within_2pct", need),
        "paper_range_mm": PAPER_RANGE_MM, "range_sweep": sweep,
        "white_range_mm": white_range, "fixed_white_range_mm": reach_mm(sweep, "within_2pct", need),
        "white_sweep": white,
        "floor_range_mm": office["floor_range_mm"], "fixed_floor_range_mm": office_fixed["floor_range_mm"],
        "floor_range_sunlight_mm": sun["floor_range_mm"], "fixed_floor_range_sunlight_mm": sun_fixed["floor_range_mm"],
        "sweep_frame_periods": office["sweep_frame_periods"], "fixed_sweep_frame_periods":
            office_fixed["sweep_frame_periods"],
        "sweep_s": office["sweep_s"], "fixed_sweep_s": office_fixed["sweep_s"],
        "long_flush_sweep_frame_periods": floor["office_control_long_flush"]["sweep_frame_periods"],
        "long_flush_sweep_s": floor["office_control_long_flush"]["sweep_s"],
        "long_flush_floor_range_mm": floor["office_control_long_flush"]["floor_range_mm"],
        "sweep_sunlight_s": sun["sweep_s"], "fixed_sweep_sunlight_s": sun_fixed["sweep_s"],
        "exposure_wait_frames": office["exposure_wait_frames"] + sun["exposure_wait_frames"],
        "floor": floor, "floor_repeats": floor_repeats,
        "goals": {"items_half_paper": all(i["goal_met"] for i in items),
                  "range_900": (reach_mm(sweep, "within_2pct", need) or 0) >= 900,
                  "floor_400": (office["floor_range_mm"] or 0) >= 400,
                  "white_1200": (white_range or 0) >= 1200,
                  "sweep_no_longer": office["sweep_s"] <= office_fixed["sweep_s"]},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="triscan-bench accuracy", description=plain(__doc__.splitlines()[0]))
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--plot", type=Path, default=None, help="write the error-vs-distance plot (PNG)")
    ap.add_argument("--repeats", type=int, default=20, help="repeats per item and distance (default 20)")
    ap.add_argument("--step-mm", type=float, default=50.0, help="range sweep step, mm (default 50)")
    ap.add_argument("--floor-repeats", type=int, default=2, help="floor sweeps per light and mode (default 2)")
    ap.add_argument("--quick", action="store_true", help="5 repeats, 100 mm steps, 1 floor sweep (about 20 s)")
    examples(ap, "triscan-bench accuracy --json")
    args = ap.parse_args(argv)
    if args.quick:
        args.repeats, args.step_mm, args.floor_repeats = 5, 100.0, 1
    if args.repeats < 1 or not args.step_mm > 0 or args.floor_repeats < 1:
        print("triscan-bench accuracy: expected --repeats >= 1, --step-mm > 0 and --floor-repeats >= 1",
              file=sys.stderr)
        return 2
    res = run(args.repeats, args.step_mm, args.floor_repeats)
    if args.plot is not None:
        plot(args.plot, res["range_sweep"], res["items"], res["repeats"])
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"Table I procedure, {res['repeats']} repeats (mean absolute error)")
    print(f"  {'item':<8} {'true':>8} {'project':>9} {'paper pipe':>11} {'published':>10}  goal (<= half published)")
    for i in res["items"]:
        print(f"  {i['name']:<8} {i['true']:8.1f} {i['error']:9.2f} {i['baseline_error']:11.2f} "
              f"{i['paper_error']:10.1f}  {'met' if i['goal_met'] else 'NOT met'} {i['unit']}")
    print(f"range (within 2 % in >= 19/20): project {res['range_mm']} mm, paper's pipeline "
          f"{res['baseline_range_mm']} mm, published {PAPER_RANGE_MM:.0f} mm")
    for row in res["range_sweep"]:
        print(f"  D {row['distance_mm']:6.0f} mm: project {row['error_mm']:8.2f} mm ({row['within_2pct']:2d}/"
              f"{res['repeats']}), paper's pipeline {row['baseline_error_mm']:8.2f} mm "
              f"({row['baseline_within_2pct']:2d}/{res['repeats']})")
    print(f"white range (wall to {WALL_MAX_MM:.0f} mm, within 2 %): fixed exposure {res['fixed_white_range_mm']} mm, "
          f"exposure control {res['white_range_mm']} mm")
    print(f"floor range (grey floor, >= 90 % of its columns): office {res['fixed_floor_range_mm']} -> "
          f"{res['floor_range_mm']} mm, sunlight {res['fixed_floor_range_sunlight_mm']} -> "
          f"{res['floor_range_sunlight_mm']} mm (fixed -> control)")
    print(f"sweep -30:30:1 (office): {res['fixed_sweep_frame_periods']} -> {res['sweep_frame_periods']} frame periods, "
          f"{res['fixed_sweep_s']} -> {res['sweep_s']} s with 50 ms settling per step; "
          f"{res['exposure_wait_frames']} frames waited for exposure changes; flushed frames at the pair's "
          f"exposure (before): {res['long_flush_sweep_frame_periods']} frame periods, {res['long_flush_sweep_s']} s, "
          f"floor {res['long_flush_floor_range_mm']} mm")
    if args.plot is not None:
        print(f"plot: {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
