"""``triscan-design``: the design figures of a laser-line triangulation scanner.

Prints D_min, H_min (corrected equations (7) and (9)), the farthest distance in view, the floor
intercept of a down-tilted laser and the resolution curve (equation (8)); ``--json`` prints one
object; ``--plot`` draws resolution vs distance and D_min / H_min vs tilt for a few baselines.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from triscan.agent.design import DesignSummary, design_summary, resolution_m_per_px
from triscan.agent.optics import (
    OV7670_FOCAL_M,
    OV7670_HEIGHT_PX,
    OV7670_PIXEL_PITCH_M,
    OV7670_WIDTH_PX,
    CameraModel,
    ScannerGeometry,
    visible_range,
)
from triscan.protocol.cli import add_log_level, configure_logging, examples


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="triscan-design",
        description="Design figures of a laser-line triangulation scanner (paper equations 4-9, corrected).",
    )
    p.add_argument("--mount", choices=["front", "rear"], default="front",
                   help="front: laser below the camera, tilted up (default); rear: laser above, tilted down")
    p.add_argument("--baseline-mm", type=float, default=None, help="camera-to-laser distance d in mm (default 40)")
    p.add_argument("--tilt-deg", type=float, default=None,
                   help="laser tilt in degrees, + up (default +7 front, -7 rear)")
    p.add_argument("--laser-height-mm", type=float, default=None,
                   help="laser exit height above the floor in mm (default 10 front, 70 rear)")
    cam = p.add_argument_group("camera (OV7670 defaults)")
    cam.add_argument("--focal-mm", type=float, default=OV7670_FOCAL_M * 1e3, help="focal length in mm (2.56)")
    cam.add_argument("--pixel-um", type=float, default=OV7670_PIXEL_PITCH_M * 1e6,
                     help="square pixel pitch in micrometres (3.6875)")
    cam.add_argument("--width-px", type=int, default=OV7670_WIDTH_PX, help="image width in pixels (640)")
    cam.add_argument("--height-px", type=int, default=OV7670_HEIGHT_PX, help="image height in pixels (480)")
    p.add_argument("--max-distance-mm", type=float, default=600.0, help="resolution curve up to this distance (600)")
    p.add_argument("--step-mm", type=float, default=10.0, help="resolution curve sampling step in mm (10)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", type=Path, metavar="FILE.png", help="draw the design curves into a PNG")
    add_log_level(p, "WARNING")
    return examples(p, "triscan-design --mount rear --baseline-mm 40 --tilt-deg -7 --plot design.png")


def geometry_from_args(args: argparse.Namespace) -> ScannerGeometry:
    """The geometry the flags describe (mount defaults where a flag is absent)."""
    camera = CameraModel.from_sensor(args.focal_mm * 1e-3, args.pixel_um * 1e-6, args.width_px, args.height_px)
    base = ScannerGeometry.default(args.mount)
    return ScannerGeometry(
        baseline_m=base.baseline_m if args.baseline_mm is None else args.baseline_mm * 1e-3,
        tilt_rad=base.tilt_rad if args.tilt_deg is None else math.radians(args.tilt_deg),
        laser_height_m=base.laser_height_m if args.laser_height_mm is None else args.laser_height_mm * 1e-3,
        mount=args.mount,
        camera=camera,
    )


def format_summary(s: DesignSummary) -> str:
    """The human-readable report."""
    g = s.geometry
    lines = [
        f"scanner: {g.mount} mount, baseline d = {g.baseline_m * 1e3:.2f} mm, tilt = "
        f"{math.degrees(g.tilt_rad):+.2f} deg, laser at {g.laser_height_m * 1e3:.1f} mm, "
        f"camera at {g.camera_height_m * 1e3:.1f} mm",
        f"camera: f = {g.camera.fx:.2f} px, {g.camera.width_px}x{g.camera.height_px} px, view "
        f"{math.degrees(g.camera.horizontal_fov_rad()):.1f} x {math.degrees(g.camera.vertical_fov_rad()):.1f} deg",
        f"D_min (7, corrected)  = {s.d_min_m * 1e3:8.2f} mm",
        f"H_min (9, corrected)  = {s.h_min_m * 1e3:8.2f} mm",
        "D_max (line in view)  = " + ("     inf" if math.isinf(s.d_max_m) else f"{s.d_max_m * 1e3:8.2f} mm"),
    ]
    if s.floor_intercept_m is not None:
        lines.append(f"floor intercept       = {s.floor_intercept_m * 1e3:8.2f} mm (the laser meets the floor)")
    lines.append("resolution (8):   distance_mm   mm_per_px")
    picks = [0] + [i for i, d in enumerate(s.distances_m) if round(d * 1e3) % 100 == 0 and i > 0]
    if len(s.distances_m) - 1 not in picks:
        picks.append(len(s.distances_m) - 1)
    for i in picks:
        lines.append(f"                  {s.distances_m[i] * 1e3:11.1f}   {s.resolution_m_per_px[i] * 1e3:9.4f}")
    return "\n".join(lines)


def plot_design(s: DesignSummary, path: Path) -> None:
    """Resolution vs distance, and D_min / H_min vs tilt, for the geometry and a few baselines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = s.geometry
    baselines = sorted({20e-3, 40e-3, 60e-3, g.baseline_m})
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.8))
    for d in baselines:
        gd = ScannerGeometry(d, g.tilt_rad, g.laser_height_m, g.mount, g.camera)
        d_min = visible_range(gd)[0]
        D = np.linspace(d_min, max(0.6, s.distances_m[-1]), 200)
        ax1.plot(D * 1e3, resolution_m_per_px(gd, D) * 1e3, lw=2.5 if d == g.baseline_m else 1.2,
                 label=f"d = {d * 1e3:.0f} mm")
    ax1.axvline(s.d_min_m * 1e3, color="grey", ls=":", label=f"D_min = {s.d_min_m * 1e3:.1f} mm")
    ax1.set(xlabel="distance D (mm)", ylabel="depth resolution (mm/px)", yscale="log",
            title=f"Resolution vs distance (tilt {math.degrees(g.tilt_rad):+.1f} deg)")
    ax1.grid(True, which="both", alpha=0.3)
    ax1.legend()
    sign = 1.0 if g.mount == "front" else -1.0
    tilts = np.radians(np.linspace(0.5, 60, 120)) * sign
    for d in baselines:
        dmin, hmin = [], []
        for t in tilts:
            try:
                gd = ScannerGeometry(d, float(t), g.laser_height_m, g.mount, g.camera)
            except ValueError:
                dmin.append(np.nan)
                hmin.append(np.nan)
                continue
            dm = visible_range(gd)[0]
            dmin.append(dm * 1e3)
            hmin.append((g.laser_height_m + dm * math.tan(t)) * 1e3)
        (line,) = ax2.plot(np.degrees(np.abs(tilts)), dmin, label=f"D_min, d = {d * 1e3:.0f} mm")
        ax2.plot(np.degrees(np.abs(tilts)), hmin, ls="--", color=line.get_color(), label=f"H_min, d = {d * 1e3:.0f} mm")
    ax2.axvline(abs(math.degrees(g.tilt_rad)), color="grey", ls=":")
    ax2.set(xlabel="|tilt| (deg)", ylabel="mm", title="D_min (solid) and H_min (dashed) vs tilt")
    ax2.grid(True, alpha=0.3)
    ax2.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``triscan-design``."""
    args = build_parser().parse_args(argv)
    configure_logging(args.log_level)
    try:
        geometry = geometry_from_args(args)
        summary = design_summary(geometry, args.max_distance_mm * 1e-3, args.step_mm * 1e-3)
    except ValueError as exc:
        print(f"triscan-design: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(summary.to_json_dict()))
    else:
        print(format_summary(summary))
    if args.plot:
        plot_design(summary, args.plot)
        if not args.json:
            print(f"plot written to {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
