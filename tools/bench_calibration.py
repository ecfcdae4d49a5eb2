"""``triscan-bench calibration``: distance errors with nominal vs calibrated vs true parameters.

A simulated robot's true scanner is perturbed from its nominal geometry (baseline, tilt, joint
zero; see :class:`triscan.tools.calibrate.Perturbation`). ``triscan-calibrate``'s laser (plane
method) and joint steps calibrate it from rendered frames. Then fresh frames (another noise
seed) are measured three times, with the same stripes and only the parameters changed:

* **fixture**: a flat wall facing the scanner at 120 … 500 mm, joint at its true zero; the error
  is the triangulated distance along the optical axis minus the true one, per stripe column;
* **sweep**: the joint swept with the wall at 300 mm; the error is the point's distance from the
  wall in base_link (what the map sees), which the joint offset corrupts.

The errors with the *true* parameters are the floor set by the stripe extraction; the goal is
that after calibration they are within 10 % of it. The baseline of the run is the nominal
parameters (the ratio nominal / calibrated says what calibration buys).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import Any

import numpy as np

from triscan.agent.calibration import Calibration
from triscan.protocol.cli import examples, plain
from triscan.protocol.geometry import transform_points
from triscan.tools.calibrate import (
    DEFAULT_PLANE_DISTANCES_MM,
    DEFAULT_TWO_DISTANCES_MM,
    Perturbation,
    SimRig,
    json_safe,
    sim_laser,
    sim_laser_and_joint,
    stripe_uv,
)

FIXTURE_MM = (120.0, 160.0, 200.0, 250.0, 300.0, 350.0, 400.0, 450.0, 500.0)
SWEEP_WALL_MM = 300.0
GOAL_RATIO = 1.10


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan


def _fixture_errors(rig: SimRig, cals: dict[str, Calibration], distances_mm: tuple[float, ...]) -> dict[str, Any]:
    per: dict[str, list[float]] = {k: [] for k in cals}
    allerr: dict[str, list[np.ndarray]] = {k: [] for k in cals}
    for d in distances_mm:
        fp = rig.fixture_pair(d * 1e-3)
        uv = stripe_uv(fp.on, fp.off)
        cols = uv[:, 0].astype(int)
        z_true = fp.truth.points_cam[cols, 2]
        ok = np.isfinite(z_true)
        for k, cal in cals.items():
            err = cal.triangulate(uv[ok])[:, 2] - z_true[ok]
            err = err[np.isfinite(err)]
            per[k].append(_rms(err) * 1e3)
            allerr[k].append(err)
    return {"distances_mm": list(distances_mm), "rms_mm": per,
            "overall_rms_mm": {k: _rms(np.concatenate(v)) * 1e3 for k, v in allerr.items()}}


def _sweep_errors(rig: SimRig, cals: dict[str, Calibration], wall_mm: float, step_deg: float) -> dict[str, Any]:
    errs: dict[str, list[np.ndarray]] = {k: [] for k in cals}
    wall = None
    n = 0
    for q in rig.sweep_readings_rad(step_deg):
        fp = rig.sweep_pair(wall_mm * 1e-3, float(q))
        uv = stripe_uv(fp.on, fp.off)
        cols = uv[:, 0].astype(int)
        on_wall = fp.truth.object_id[cols] == fp.truth.labels.index("target")
        if on_wall.sum() < 10:
            continue
        n += 1
        uv = uv[on_wall]
        true_base = fp.truth.points_base[cols[on_wall]]
        for k, cal in cals.items():
            P = transform_points(cal.cam2base(float(q)), cal.triangulate(uv))
            # Error along the wall's normal (base x): the measured distance minus the true one.
            e = np.abs(P[:, 0]) - np.abs(true_base[:, 0])
            errs[k].append(e[np.isfinite(e)])
        wall = wall_mm
    return {"wall_mm": wall, "steps": n,
            "rms_mm": {k: _rms(np.concatenate(v)) * 1e3 if v else math.nan for k, v in errs.items()}}


def run(scene: str = "paper_table1", robot: str = "r1", seed: int = 0, random_perturbation: bool = False,
        step_deg: float = 2.0) -> dict[str, Any]:
    """Calibrate a perturbed simulated robot and measure the three parameter sets (dict of figures)."""
    from triscan.sim_scenes.scene import load_scene

    sc = load_scene(scene)
    pert = Perturbation.random(seed) if random_perturbation else Perturbation()
    rig = SimRig(sc, robot, pert, seed)
    t0 = time.perf_counter()
    base = Calibration.from_geometry(rig.nominal)
    distances = [d * 1e-3 for d in DEFAULT_PLANE_DISTANCES_MM]
    joint: dict[str, Any] = {}
    if rig.mount == "rear":
        _, jf, cal = sim_laser_and_joint(rig, base, distances, [0.25], step_deg)
        joint = {"fit_deg": math.degrees(jf.joint_offset_rad), "truth_deg": math.degrees(pert.joint_offset_rad),
                 "std_deg": math.degrees(jf.joint_offset_std_rad)}
    else:
        cal = sim_laser(rig, base, "plane", distances).calibration
    t_cal = time.perf_counter() - t0
    # The paper's method (near and far target, equation (4)) for comparison, with the same joint.
    paper = sim_laser(rig, base, "two-distance", [d * 1e-3 for d in DEFAULT_TWO_DISTANCES_MM]).calibration
    paper = paper.updated(joint_offset_rad=cal.joint_offset_rad)
    cals = {
        "nominal": base,
        "two-distance": paper,
        "calibrated": cal,
        "true": Calibration.from_geometry(rig.truth, joint_offset_rad=rig.perturbation.joint_offset_rad,
                                          hinge_offset_m=np.array(rig.perturbation.hinge_offset_m)),
    }
    test_rig = SimRig(sc, robot, pert, seed + 1000)  # fresh noise for the measurement
    fixture = _fixture_errors(test_rig, cals, FIXTURE_MM)
    sweep = _sweep_errors(test_rig, cals, SWEEP_WALL_MM, 4.0) if rig.mount == "rear" else {}
    o = fixture["overall_rms_mm"]
    ratios = {
        "fixture_calibrated_over_true": o["calibrated"] / o["true"],
        "fixture_nominal_over_calibrated": o["nominal"] / o["calibrated"],
        "fixture_two_distance_over_true": o["two-distance"] / o["true"],
    }
    if sweep:
        s = sweep["rms_mm"]
        ratios["sweep_calibrated_over_true"] = s["calibrated"] / s["true"]
        ratios["sweep_nominal_over_calibrated"] = s["nominal"] / s["calibrated"]
    goal = all(v <= GOAL_RATIO for k, v in ratios.items() if k.endswith("calibrated_over_true"))
    return {
        "benchmark": "calibration", "scene": scene, "robot": robot, "mount": rig.mount, "seed": seed,
        "perturbation": {"baseline_mm": pert.baseline_m * 1e3, "tilt_deg": math.degrees(pert.tilt_rad),
                         "joint_deg": math.degrees(rig.perturbation.joint_offset_rad)},
        "recovered": {
            "baseline_mm": {"fit": cal.baseline_m * 1e3, "truth": rig.truth.baseline_m * 1e3,
                            "nominal": rig.nominal.baseline_m * 1e3},
            "tilt_deg": {"fit": math.degrees(cal.tilt_rad), "truth": math.degrees(rig.truth.tilt_rad),
                         "nominal": math.degrees(rig.nominal.tilt_rad)},
            "joint_offset_deg": joint,
        },
        "calibration_s": t_cal,
        "fixture": fixture, "sweep": sweep, "ratios": ratios,
        "goal": f"calibrated errors <= {GOAL_RATIO:.2f} x the errors with the true parameters",
        "goal_met": goal,
    }


def _print(r: dict[str, Any]) -> None:
    p, rec = r["perturbation"], r["recovered"]
    print(f"triscan-bench calibration: {r['scene']} robot {r['robot']} ({r['mount']} scanner), seed {r['seed']}")
    print(f"  true geometry = nominal {p['baseline_mm']:+.2f} mm baseline, {p['tilt_deg']:+.2f} deg tilt, "
          f"{p['joint_deg']:+.2f} deg joint zero")
    b, t = rec["baseline_mm"], rec["tilt_deg"]
    print(f"  recovered: baseline {b['fit']:.3f} mm (truth {b['truth']:.3f}), tilt {t['fit']:+.4f} deg "
          f"(truth {t['truth']:+.4f})", end="")
    j = rec["joint_offset_deg"]
    print(f", joint offset {j['fit_deg']:+.3f} deg (truth {j['truth_deg']:+.3f})" if j else "")
    print(f"  calibration took {r['calibration_s']:.1f} s (rendering, stripe extraction and fits)")
    print()
    f = r["fixture"]
    print("  distance error along the optical axis, RMS (mm), target facing the scanner:")
    print(f"  {'D (mm)':>8} {'nominal':>10} {'two-distance':>13} {'calibrated':>11} {'true':>8}")
    for i, d in enumerate(f["distances_mm"]):
        print(f"  {d:>8.0f} {f['rms_mm']['nominal'][i]:>10.3f} {f['rms_mm']['two-distance'][i]:>13.3f} "
              f"{f['rms_mm']['calibrated'][i]:>11.3f} {f['rms_mm']['true'][i]:>8.3f}")
    o = f["overall_rms_mm"]
    print(f"  {'all':>8} {o['nominal']:>10.3f} {o['two-distance']:>13.3f} {o['calibrated']:>11.3f} "
          f"{o['true']:>8.3f}")
    print("  (calibrated = the plane method over 5 distances; two-distance = the paper's, 100 and 400 mm)")
    if r["sweep"]:
        s = r["sweep"]
        print(f"  joint sweep against the wall at {s['wall_mm']:.0f} mm ({s['steps']} steps), error of the wall "
              f"distance in base_link, RMS (mm):")
        print(f"  {'sweep':>8} {s['rms_mm']['nominal']:>10.3f} {s['rms_mm']['two-distance']:>13.3f} "
              f"{s['rms_mm']['calibrated']:>11.3f} {s['rms_mm']['true']:>8.3f}")
    print()
    for k, v in r["ratios"].items():
        print(f"  {k:<34} {v:6.3f}")
    print(f"  goal ({r['goal']}): {'met' if r['goal_met'] else 'NOT met'}")


def main(argv: list[str] | None = None) -> int:
    """``triscan-bench calibration [--json] [--scene S --robot ID --seed N --random-perturbation]``."""
    ap = argparse.ArgumentParser(prog="triscan-bench calibration", description=plain(__doc__.split("\n")[0]))
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--scene", default="paper_table1", help="scene name or file")
    ap.add_argument("--robot", default="r1", help="robot id")
    ap.add_argument("--seed", type=int, default=0, help="noise (and perturbation) seed")
    ap.add_argument("--random-perturbation", action="store_true", help="draw the perturbation from --seed")
    ap.add_argument("--step-deg", type=float, default=2.0, help="joint calibration sweep step, degrees")
    examples(ap, "triscan-bench calibration --scene paper_table1")
    args = ap.parse_args(argv)
    r = run(args.scene, args.robot, args.seed, args.random_perturbation, args.step_deg)
    if args.json:
        print(json.dumps(json_safe(r)))
    else:
        _print(r)
    return 0 if r["goal_met"] else 1
