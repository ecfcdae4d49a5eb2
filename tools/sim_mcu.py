"""``triscan-sim mcu``: a robot's simulated microcontroller on a pseudo-terminal.

Prints the pty path (one line, flushed), serves the firmware until SIGINT or SIGTERM, exits 0::

    triscan-sim mcu --scene paper_table1 --robot r1 --fault-noise 0.05 --seed 7
    /dev/pts/5

Point the agent (``triscan-agent --serial /dev/pts/5``) or any serial tool at that path.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import threading
from types import FrameType

from triscan.protocol.cli import add_log_level, examples
from triscan.protocol.errors import TriscanError
from triscan.sim_scenes.mcu_sim import (
    FaultSettings,
    FirmwareSettings,
    JointSettings,
    OdometrySettings,
    PtyFirmware,
    SimFirmware,
)

log = logging.getLogger(__name__)


def _rate(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a rate in 0..1, got {text}")
    return value


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="triscan-sim mcu",
        description="Run a robot's simulated microcontroller on a pseudo-terminal; prints the port path.",
    )
    p.add_argument("--scene", help="scene name or TOML path: the robot's initial odometry pose comes from it")
    p.add_argument("--robot", help="robot id in the scene")
    p.add_argument("--x-m", type=float, help="initial x in odom, m (overrides the scene)")
    p.add_argument("--y-m", type=float, help="initial y in odom, m (overrides the scene)")
    p.add_argument("--yaw-deg", type=float, help="initial yaw, degrees counter-clockwise (overrides the scene)")
    p.add_argument("--seed", type=int, default=0, help="seed of odometry noise, fault rates, boot ids (default 0)")
    p.add_argument("--frame-period-s", type=float, default=1 / 30,
                   help="camera frame period, s; laser changes land on its boundaries (default 1/30)")  # fmt: skip
    p.add_argument("--joint-speed-deg-s", type=float, default=60.0, help="joint speed, deg/s (default 60)")
    p.add_argument("--odometry-noise", type=float, default=0.02,
                   help="odometry speed and turn-rate noise, fraction of the command (default 0.02)")  # fmt: skip
    p.add_argument("--fault-noise", type=_rate, default=0.0, metavar="RATE", help="noise bytes in a reply, per command")
    p.add_argument("--fault-drop", type=_rate, default=0.0, metavar="RATE", help="reply dropped, per command")
    p.add_argument("--fault-truncate", type=_rate, default=0.0, metavar="RATE", help="reply cut short, per command")
    p.add_argument("--fault-delay", type=_rate, default=0.0, metavar="RATE", help="reply delayed, per command")
    p.add_argument("--fault-delay-s", type=float, default=0.3, help="delay of a delayed reply, s (default 0.3)")
    p.add_argument("--fault-reset", type=_rate, default=0.0, metavar="RATE", help="spontaneous reset, per command")
    p.add_argument("--link", metavar="PATH", help="also make a symlink PATH -> the pty (removed at exit)")
    add_log_level(p, "WARNING")
    p.add_argument("-v", "--verbose", action="store_true", help="log to stderr (--log-level INFO)")
    return examples(p, "triscan-sim mcu --scene paper_table1 --robot r1 --fault-noise 0.05 --seed 7")


def _initial_pose(args: argparse.Namespace) -> tuple[float, float, float]:
    """(x m, y m, yaw rad) from the scene, then the explicit overrides."""
    x_m, y_m, yaw_deg = 0.0, 0.0, 0.0
    if args.scene is not None:
        if args.robot is None:
            raise ValueError("expected --robot ID with --scene")
        from triscan.sim_scenes.scene import load_scene  # the scene loader is only needed here

        robot = load_scene(args.scene).robot(args.robot)
        x_m, y_m, yaw_deg = float(robot.x_m), float(robot.y_m), float(robot.yaw_deg)
    x_m = x_m if args.x_m is None else args.x_m
    y_m = y_m if args.y_m is None else args.y_m
    yaw_deg = yaw_deg if args.yaw_deg is None else args.yaw_deg
    return x_m, y_m, math.radians(yaw_deg)


def settings_from_args(args: argparse.Namespace) -> FirmwareSettings:
    """The firmware settings the command line asks for."""
    x_m, y_m, yaw_rad = _initial_pose(args)
    return FirmwareSettings(
        frame_period_s=args.frame_period_s,
        initial_x_m=x_m,
        initial_y_m=y_m,
        initial_yaw_rad=yaw_rad,
        seed=args.seed,
        joint=JointSettings(speed_rad_s=math.radians(args.joint_speed_deg_s)),
        odometry=OdometrySettings(v_noise_frac=args.odometry_noise, omega_noise_frac=args.odometry_noise),
        faults=FaultSettings(
            noise_rate=args.fault_noise,
            drop_rate=args.fault_drop,
            truncate_rate=args.fault_truncate,
            delay_rate=args.fault_delay,
            delay_s=args.fault_delay_s,
            reset_rate=args.fault_reset,
        ),
    )


def main(argv: list[str] | None = None) -> int:
    """Serve until SIGINT/SIGTERM; 0 on a clean stop, 2 on bad arguments or scene."""
    args = _parser().parse_args(argv)
    level = "INFO" if args.verbose and args.log_level == "WARNING" else args.log_level
    logging.basicConfig(level=getattr(logging, level), stream=sys.stderr)
    try:
        settings = settings_from_args(args)
    except (ValueError, TriscanError, ImportError, KeyError) as exc:
        print(f"triscan-sim mcu: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def _on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, _on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with PtyFirmware(SimFirmware(settings)) as pty:
            if args.link:
                if os.path.lexists(args.link):
                    os.unlink(args.link)
                os.symlink(pty.port, args.link)
            print(pty.port, flush=True)
            try:
                while not stop.wait(0.5):
                    pass
            finally:
                if args.link and os.path.islink(args.link):
                    os.unlink(args.link)
            c = pty.firmware.counters
            log.info("served %d commands (%d duplicates, %d resets, faults %s)",
                     c.commands, c.duplicates, c.resets, c.injected)  # fmt: skip
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


if __name__ == "__main__":
    sys.exit(main())
