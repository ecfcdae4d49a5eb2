"""Deterministic example messages: golden files, tests, benchmarks and docs use the same ones.

:func:`example_messages` returns one valid message of each type, fixed forever for each
version of the wire format: ``example_messages(1)`` are what ``tests/data/protocol/<type>.bin``
decode to (version 1, frozen: :func:`~triscan.protocol.encode` no longer writes it),
``example_messages(2)`` the messages ``tests/data/protocol/v2/<type>.bin`` hold, and so on for
``v3`` and ``v4`` (the version :func:`~triscan.protocol.encode` writes). Change them
only with a version bump. :func:`random_profile` makes seeded Profiles of any size.

Write the golden files of the current version (only with a version bump, into a new directory)::

    .venv/bin/python -m triscan.protocol.samples tests/data/protocol/v4
"""

from __future__ import annotations

import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from triscan.protocol.codec import VERSION, VERSIONS, encode
from triscan.protocol.messages import (
    AnyMessage,
    Dimension,
    FusionAck,
    FusionStatus,
    Need,
    Obstacle,
    ObstacleSummary,
    Pose,
    Profile,
    RobotStatus,
    Scanner,
    SweepDone,
    Vec3,
)

#: capture time of the examples: 2026-12-13T12:00:00Z, ns since the Unix epoch
EXAMPLE_TIME_NS = 1_797_163_200_000_000_000


def random_profile(
    rng: np.random.Generator,
    n_points: int = 640,
    *,
    robot_id: str = "r1",
    boot_id: int = 0x1234_5678_9ABC_DEF0,
    seq: int = 0,
    sweep_id: int = 0,
    scanner: Scanner = "rear",
    origins: bool = True,
) -> Profile:
    """A plausible Profile: points on a 0.1–0.6 m arc in front of the robot.

    Parameters
    ----------
    rng : numpy.random.Generator
        Seeded generator (``np.random.default_rng(seed)``).
    n_points : int
        Number of points N.
    origins : bool
        Give the ray origins of the nominal mounting at joint 0 (:data:`NOMINAL_ORIGINS_M`:
        rear camera (-0.05, 0, 0.03) m and laser (-0.05, 0, 0.07) m; front (0.05, 0, 0.05) and
        (0.05, 0, 0.01)); False: none. They use no random numbers, so the other fields are the
        same either way.

    Returns
    -------
    Profile
        ``points`` shape (N, 3) float32 metres in ``base_link``; random intensity/quality.
    """
    u = np.linspace(-0.4, 0.4, n_points)
    r = rng.uniform(0.1, 0.6, n_points)
    points = np.stack([r * np.cos(u), r * np.sin(u), rng.uniform(0.0, 0.2, n_points)], axis=1)
    cov = np.diag([1e-4, 1e-4, 1e-6, 1e-3, 1e-5, 1e-5])
    return Profile(
        robot_id=robot_id,
        boot_id=boot_id,
        seq=seq,
        sweep_id=sweep_id,
        capture_time_ns=EXAMPLE_TIME_NS + seq * 33_333_333,
        joint_rad=float(rng.uniform(-math.pi / 6, math.pi / 6)),
        scanner=scanner,
        points=points.astype(np.float32),
        intensity=rng.integers(0, 256, n_points, dtype=np.uint8),
        quality=rng.integers(0, 256, n_points, dtype=np.uint8),
        pose=Pose(
            float(rng.uniform(-2, 2)), float(rng.uniform(-2, 2)), 0.0, float(rng.uniform(-math.pi, math.pi)), 0.0, 0.0
        ),
        pose_covariance=cov,
        calibration_id="cal-r1-2026-12-01",
        camera_origin_m=NOMINAL_ORIGINS_M[scanner][0] if origins else None,
        laser_origin_m=NOMINAL_ORIGINS_M[scanner][1] if origins else None,
    )


#: (camera_origin_m, laser_origin_m) of each nominal scanner at joint 0, base_link, metres
NOMINAL_ORIGINS_M: dict[Scanner, tuple[Vec3, Vec3]] = {
    "rear": ((-0.05, 0.0, 0.03), (-0.05, 0.0, 0.07)),
    "front": ((0.05, 0.0, 0.05), (0.05, 0.0, 0.01)),
}


def example_messages(version: int = VERSION) -> dict[str, AnyMessage]:
    """One valid message of each type, keyed by the golden file stem (``profile``...).

    Parameters
    ----------
    version : {1, 2, 3, 4}
        The wire version whose golden files hold them: 1, the messages version-1 files decode
        to (a Profile without origins, obstacles with the verdicts version 1 maps to); 2, the
        messages of the version-2 files, with ray origins and obstacles that use every field of
        version 2; 3, version 2's and a FusionAck; 4 (the default, what
        :func:`~triscan.protocol.encode` writes), version 3's with the Profile's exposure
        (8 333.25 µs at gain 1.5).
    """
    if version not in VERSIONS:
        raise ValueError(f"version: expected one of {VERSIONS}, got {version!r}")
    n = 8
    points = np.array([[0.10 + 0.01 * i, -0.02 + 0.005 * i, 0.001 * i] for i in range(n)], dtype=np.float32)
    cov = np.diag([1e-4, 2e-4, 1e-6, 3e-3, 1e-5, 1e-5]).astype(np.float64)
    cov[0, 1] = cov[1, 0] = 5e-5
    profile = Profile(
        robot_id="r1", boot_id=0x0123_4567_89AB_CDEF, seq=42, sweep_id=3,
        capture_time_ns=EXAMPLE_TIME_NS, joint_rad=-0.5, scanner="rear",
        points=points, intensity=np.arange(0, 8 * 30, 30, dtype=np.uint8),
        quality=np.arange(255, 255 - 8, -1, dtype=np.uint8),
        pose=Pose(1.25, -0.5, 0.0, math.pi / 4, 0.01, -0.02), pose_covariance=cov,
        calibration_id="cal-r1-2026-12-01",
    )  # fmt: skip
    if version >= 2:  # the rear face pitched to -0.5 rad about the hinge (-25 mm, 50 mm high)
        profile = replace(profile, camera_origin_m=(-0.0374, 0.0, 0.0205), laser_origin_m=(-0.0565, 0.0, 0.0556))
    sweep = SweepDone(
        robot_id="r1", boot_id=0x0123_4567_89AB_CDEF, sweep_id=3, scanner="rear",
        first_seq=0, last_seq=60, profiles=61, points=39_040, frames_dropped=1,
        start_time_ns=EXAMPLE_TIME_NS - 3_050_000_000, duration_s=3.05,
        joint_start_rad=-math.pi / 6, joint_end_rad=math.pi / 6,
    )  # fmt: skip
    status = RobotStatus(
        robot_id="r1", boot_id=0x0123_4567_89AB_CDEF, time_ns=EXAMPLE_TIME_NS,
        frame_rate_hz=29.5, frames_dropped=2, profiles_sent=61, laser_on=True,
        joint_rad=0.25, battery_v=7.4, battery_fraction=0.8, temperature_c=41.5,
        last_errors=("mcu: timeout after 0.2 s", "camera: frame 17 dropped"),
    )  # fmt: skip
    summary = _summary_v1() if version == 1 else _summary_v2()
    fusion = FusionStatus(
        fleet="lab", time_ns=EXAMPLE_TIME_NS, uptime_s=93.5, robots_alive=("r1", "r2", "r3"),
        profiles_accepted=10_000, profiles_rejected=3, profiles_duplicate=12,
        points_received=6_400_000, voxels=250_000, obstacles=3,
    )  # fmt: skip
    out: dict[str, AnyMessage] = {
        "profile": profile,
        "sweep_done": sweep,
        "robot_status": status,
        "obstacle_summary": summary,
        "fusion_status": fusion,
    }
    if version >= 3:
        out["fusion_status"] = replace(fusion, state_errors=2)
        out["fusion_ack"] = FusionAck(fleet="lab", robot_id="r1", boot_id=0x0123_4567_89AB_CDEF,
                                      time_ns=EXAMPLE_TIME_NS, profiles_through=61, sweeps_through=3)
    if version >= 4:
        out["profile"] = replace(profile, exposure_us=8333.25, gain=1.5)
    return out


def _summary_v1() -> ObstacleSummary:
    """The version-1 summary: the verdicts are those decoding version 1 derives (v1_verdict)."""
    gate = Obstacle(
        id=1, kind="gateway", x_m=1.5, y_m=0.25, height_mm=120.0, width_mm=85.0,
        length_mm=40.0, robots_needed=1, feasible=True,
        rule="gateway 85 mm >= robot width 60 mm: one robot passes",
        observed_by=("r1", "r2"), points=812, confidence=0.9, verdict="pass",
    )  # fmt: skip
    trench = Obstacle(
        id=2, kind="trench", x_m=-0.75, y_m=1.0, height_mm=35.5, width_mm=150.0,
        length_mm=900.0, robots_needed=3, feasible=True,
        rule="trench 150 mm wide: a chain of 3 robots bridges it", bridge_robots=3,
        observed_by=("r2",), points=2048, confidence=0.75, verdict="bridge", extra={"floor_seen": True},
    )  # fmt: skip
    step = Obstacle(
        id=3, kind="step", x_m=0.0, y_m=-1.5, height_mm=260.0, width_mm=600.0,
        length_mm=300.0, robots_needed=None, feasible=False,
        rule="step 260 mm > 4 robots' reach: infeasible", top_depth_known=False,
        observed_by=("r1", "r2", "r3"), points=4096, confidence=0.6, verdict="impassable",
    )  # fmt: skip
    return ObstacleSummary(fleet="lab", seq=7, time_ns=EXAMPLE_TIME_NS, obstacles=(gate, trench, step))


def _summary_v2() -> ObstacleSummary:
    """The version-2 summary: between them its obstacles set every field of version 2."""
    gate = Obstacle(
        id=1, kind="gateway", x_m=1.5, y_m=0.25, height_mm=120.0, width_mm=85.0,
        length_mm=40.0, robots_needed=1, feasible=True,
        rule="gateway 85 mm >= robot width 60 mm: one robot passes",
        observed_by=("r1", "r2"), points=812, confidence=0.9, verdict="pass",
        robots_needed_min=1, heading_deg=90.0, voxels=406, organism_width=1, open_confirmed=True,
        dimensions=(Dimension("width", "measured", 85.0, 2.5),),
    )  # fmt: skip
    trench = Obstacle(
        id=2, kind="trench", x_m=-0.75, y_m=1.0, height_mm=35.5, width_mm=150.0,
        length_mm=900.0, robots_needed=3, feasible=True,
        rule="trench 150 mm wide: a chain of 3 robots bridges it", bridge_robots=3,
        observed_by=("r2",), points=2048, confidence=0.75, verdict="bridge",
        heading_deg=-30.0, voxels=1024,
        dimensions=(Dimension("width", "measured", 150.0, 4.0), Dimension("depth", "min", 35.5)),
        needs=(Need("far edge", -0.75, 0.45, 1.5, -20.0, 5.0),),
        extra={"floor_seen": True},
    )  # fmt: skip
    step = Obstacle(
        id=3, kind="step", x_m=0.0, y_m=-1.5, height_mm=79.2, width_mm=600.0,
        length_mm=300.0, robots_needed=None, feasible=None,
        rule="step 79 mm: at least 3 robots; its top depth decides the rest", top_depth_known=False,
        observed_by=("r1", "r3"), points=4096, confidence=0.6, verdict="unknown",
        robots_needed_min=3, heading_deg=180.0, voxels=2048,
        dimensions=(
            Dimension("height", "measured", 79.2, 3.5), Dimension("width", "min", 600.0),
            Dimension("length", "max", 300.0), Dimension("top_depth", "unknown"),
        ),
        needs=(Need("top depth", 0.0, -1.2, -1.5, 0.0, 30.0), Need("top height", 0.25, -1.25, -2.5, 10.0, 10.0)),
    )  # fmt: skip
    wall = Obstacle(
        id=4, kind="wall", x_m=2.0, y_m=-0.5, height_mm=400.0, width_mm=20.0, length_mm=1200.0,
        robots_needed=None, feasible=False, rule="wall 400 mm > 4 robots' reach: impassable",
        observed_by=("r3",), points=3000, confidence=0.95, verdict="impassable",
        heading_deg=0.0, voxels=1500, top_depth_mm=20.0,
        dimensions=(Dimension("height", "min", 400.0),),
    )  # fmt: skip
    return ObstacleSummary(fleet="lab", seq=7, time_ns=EXAMPLE_TIME_NS, obstacles=(gate, trench, step, wall),
                           frame_id="map")  # fmt: skip


def write_golden(directory: Path) -> list[Path]:
    """Write ``<stem>.bin`` for each of ``example_messages(VERSION)`` into ``directory``.

    Only the current version can be written (version-1 files are frozen as they are).
    """
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for stem, msg in example_messages(VERSION).items():
        path = directory / f"{stem}.bin"
        path.write_bytes(encode(msg))
        written.append(path)
    return written


def main(argv: list[str] | None = None) -> int:
    """``python -m triscan.protocol.samples DIR``: write the golden files of this version into DIR."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        sys.stderr.write("usage: python -m triscan.protocol.samples DIR  (e.g. tests/data/protocol/v2)\n")
        return 2
    for path in write_golden(Path(args[0])):
        sys.stdout.write(f"{path}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
