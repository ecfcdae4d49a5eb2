"""The exposure part of ``triscan-bench accuracy``: floor range and white-object range, fixed
exposure against exposure control (:mod:`triscan.agent.exposure`), in the same run.

- **floor range**: a generated scene (a 3 × 3 m grey floor, reflectivity 0.5, nothing on it;
  office light and sunlight), the rear scanner swept over the agent's default plan −30…+30° in
  1° steps through a :class:`~triscan.sim_scenes.camera.SimCamera`, each pair taken by the
  agent's own :func:`~triscan.agent.capture.capture_pair` (exposure asked, laser ON, flush, ON,
  laser OFF, flush, OFF; a change of exposure waits out the camera's latency; the flushed frames
  of a long exposure asked one period, and, as the baseline of before, not). A step's floor
  columns are the columns whose true line lies on the floor; a column is found when the
  extractor's centre is within 2 px of the true row. The floor range is the farthest distance
  (camera to the floor line, horizontally, the centre column) reached without a gap from the
  nearest step where ≥ 90 % of the floor columns are found, in the mean over the repeats. The
  sweep's duration counts frame periods (a long exposure stretches its frames) and the
  settling of every step.
- **white range**: ``range_wall`` (front scanner, white wall) at 100…1500 mm, ``range_mm``'s
  definition (within 2 % in ≥ 95 % of the repeats); with control the front scanner's shots run
  the controller from shot to shot (``settle_pairs`` shots to settle at each distance, counted).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from triscan.agent.camera import NOMINAL_EXPOSURE_US, Exposure
from triscan.agent.capture import capture_pair
from triscan.agent.exposure import ExposureController, ExposureSettings, pair_levels
from triscan.agent.stripe import StripeConfig, extract_stripe
from triscan.sim_scenes.camera import SimCamera
from triscan.sim_scenes.render import FRAME_PERIOD_S, Renderer
from triscan.sim_scenes.scene import AMBIENT_LEVELS, RobotSpec, Scene
from triscan.sim_scenes.world import FLOOR_LABEL, World

#: the agent's default sweep plan (SweepPlan): -30 .. +30 deg in 1 deg steps, 50 ms settling
SWEEP_DEG = (-30.0, 30.0, 1.0)
SETTLE_S = 0.050
FLUSH_FRAMES = 1  # the agent's default flush_frames
FOUND_PX = 2.0
FLOOR_NEED = 0.9


def floor_scene(ambient: str = "office", reflectivity: float = 0.5) -> Scene:
    """A bare grey floor, 3 × 3 m, the robot at its centre's edge looking over it with the rear scanner."""
    robot = RobotSpec(id="r1", x_m=0.0, y_m=0.0, yaw_deg=0.0, scanner="rear", scanners=("rear",))
    return Scene(name=f"floor_{ambient}", ambient=AMBIENT_LEVELS[ambient], floor_reflectivity=reflectivity,
                 robots=(robot,), objects=(), floor_size_m=(3.0, 3.0), floor_center_m=(-1.4, 0.0))


class _BenchWorld:
    """The world state the camera asks: a laser switched by the capture loop and a joint set per step."""

    def __init__(self) -> None:
        self.on = False
        self.joint = 0.0

    def laser_on(self, scanner: str, t_ns: int) -> bool:
        del scanner, t_ns
        return self.on

    def joint_rad(self, t_ns: int) -> float:
        del t_ns
        return self.joint


def floor_sweep(ambient: str, control: bool, seed: int, settings: ExposureSettings | None = None,
                world: World | None = None, short_flush: bool = True) -> dict[str, Any]:
    """One sweep of the rear scanner over the bare floor: per step distance and coverage, and the time.

    Each pair is taken as the agent takes it (:func:`triscan.agent.capture.capture_pair`); with
    ``short_flush`` (the agent's default) the flushed frames of a long-exposure pair are one period.
    """
    scene = floor_scene(ambient)
    renderer = Renderer(scene, "r1", seed=seed, world=world)
    state = _BenchWorld()
    cam = SimCamera(renderer, state)
    cfg = StripeConfig()
    ctl = ExposureController(settings or ExposureSettings(), cam.exposure) if control else None
    lo, hi, step = SWEEP_DEG

    def laser(on: bool) -> None:
        state.on = on

    angles = np.radians(np.arange(lo, hi + 1e-9, step))
    rows: list[dict[str, Any]] = []
    waits = 0
    for q in angles:
        state.joint = float(q)
        truth = None

        def keep_truth() -> None:  # the ON frame's truth, read after it is grabbed
            nonlocal truth
            truth = cam.last_truth

        pair = capture_pair(cam, laser, flush_frames=FLUSH_FRAMES, exposure=ctl.current if ctl else None,
                            short_flush=short_flush, frame_period_us=ctl.settings.frame_period_us if ctl else
                            NOMINAL_EXPOSURE_US, after_on=keep_truth)
        if ctl is not None and pair.exposure is not None:
            ctl.current = pair.exposure
        waits += pair.wait_frames
        on, off = pair.on, pair.off
        stripe = extract_stripe(on.image, off.image, cfg)
        if ctl is not None:
            ctl.update(pair_levels(on.image, off.image, stripe.centers, stripe.peak, stripe.threshold))
        assert truth is not None and on.exposure is not None
        assert on.exposure == off.exposure, "a pair with two exposures"
        floor = truth.valid & (truth.object_id == truth.labels.index(FLOOR_LABEL))
        n = int(floor.sum())
        row: dict[str, Any] = {"joint_deg": round(math.degrees(q), 3), "floor_columns": n,
                               "exposure_us": round(on.exposure.exposure_us, 1), "gain": round(on.exposure.gain, 3)}
        if n:
            c2b = renderer.cam2base(float(q))
            cols = np.flatnonzero(floor)
            mid = cols[np.argmin(np.abs(cols - renderer.width_px / 2))]
            p = truth.points_base[mid]
            row["distance_mm"] = round(float(math.hypot(p[0] - c2b[0, 3], p[1] - c2b[1, 3])) * 1000, 1)
            ok = floor & np.isfinite(stripe.centers) & (np.abs(stripe.centers - truth.rows_px) <= FOUND_PX)
            row["found"] = round(int(ok.sum()) / n, 4)
        rows.append(row)
    periods = cam.frame_periods
    return {"steps": rows, "frame_periods": periods, "exposure_wait_frames": waits,
            "duration_s": round(periods * FRAME_PERIOD_S + len(angles) * SETTLE_S, 3),
            "conflicts": ctl.conflicts if ctl is not None else 0}


def floor_range_mm(steps: list[list[dict[str, Any]]], need: float = FLOOR_NEED) -> float | None:
    """Farthest floor distance reached without a gap from the nearest step, mean coverage >= ``need``."""
    best = None
    for k, row in enumerate(steps[0]):
        if "distance_mm" not in row:
            continue
        mean = float(np.mean([rep[k].get("found", 0.0) for rep in steps]))
        if mean >= need:
            best = row["distance_mm"]
        elif best is not None:
            break
    return best


def floor_ranges(repeats: int = 2, settings: ExposureSettings | None = None) -> dict[str, Any]:
    """Floor range and sweep duration, fixed exposure vs control, office light and sunlight.

    Keys ``<ambient>_fixed``, ``<ambient>_control`` (the agent's capture, short flushed frames)
    and ``<ambient>_control_long_flush`` (the flushed frames at the pair's exposure, as before
    2026-12-25: the baseline of the short flush, in the same run).
    """
    out: dict[str, Any] = {}
    for ambient in ("office", "sunlight"):
        world = World(floor_scene(ambient))
        for key, control, short in ((f"{ambient}_fixed", False, True), (f"{ambient}_control", True, True),
                                    (f"{ambient}_control_long_flush", True, False)):
            sweeps = [floor_sweep(ambient, control, seed, settings, world, short) for seed in range(repeats)]
            out[key] = {
                "floor_range_mm": floor_range_mm([s["steps"] for s in sweeps]),
                "sweep_frame_periods": sweeps[0]["frame_periods"],
                "sweep_s": sweeps[0]["duration_s"],
                "exposure_wait_frames": sweeps[0]["exposure_wait_frames"],
                "conflicts": sweeps[0]["conflicts"],
                "steps": [{**r, "found": round(float(np.mean([s["steps"][k].get("found", 0.0) for s in sweeps])), 4)}
                          for k, r in enumerate(sweeps[0]["steps"])],
            }
    return out


def _shot(r: Renderer, ctl: ExposureController) -> tuple[Any, Exposure]:
    """One front-scanner shot at the controller's exposure; the controller learns from it."""
    e = ctl.current
    pair = r.render_pair(exposure=e.exposure_us / NOMINAL_EXPOSURE_US, gain=e.gain)
    stripe = extract_stripe(pair.on, pair.off, StripeConfig())
    ctl.update(pair_levels(pair.on, pair.off, stripe.centers, stripe.peak, stripe.threshold))
    return pair, e


def white_sweep(distances_mm: list[float], repeats: int, settle_pairs: int = 3,
                settings: ExposureSettings | None = None) -> list[dict[str, Any]]:
    """``range_wall`` per distance with the controller running from shot to shot (front scanner)."""
    from triscan.sim_scenes.scene import load_scene
    from triscan.tools.bench_accuracy import _front_part, project_parts, wall_at

    base = load_scene("range_wall")
    rows = []
    for D_mm in distances_mm:
        scene = wall_at(base, D_mm / 1000)
        world = World(scene)
        r0 = Renderer(scene, "r1", seed=10_000, world=world)
        ctl = ExposureController(settings or ExposureSettings(),
                                 Exposure(r0.sensor.exposure * NOMINAL_EXPOSURE_US, r0.sensor.gain))
        for _ in range(settle_pairs):
            _shot(r0, ctl)
        found: list[float] = []
        used: list[Exposure] = []
        for seed in range(repeats):
            r = Renderer(scene, "r1", seed=seed, world=world)
            pair, e = _shot(r, ctl)
            used.append(e)
            q = _front_part(project_parts(pair, r.geometry).get("wall", []))
            found.append(q.distance_m * 1000 if q else math.nan)
        rows.append({
            "distance_mm": D_mm,
            "within_2pct": sum(math.isfinite(v) and abs(v - D_mm) <= 0.02 * D_mm for v in found),
            "found": sum(math.isfinite(v) for v in found),
            "exposure_us": round(float(np.median([e.exposure_us for e in used])), 1),
            "gain": round(float(np.median([e.gain for e in used])), 3),
        })
    return rows


def with_max_us(settings: ExposureSettings, max_us: float) -> ExposureSettings:
    """The same settings with another longest exposure."""
    return dataclasses.replace(settings, max_us=max_us)
