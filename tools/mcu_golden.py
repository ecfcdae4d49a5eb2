"""Golden frames of the MCU protocol: one wire file per message kind, written by the Python codec.

``python -m triscan.tools.mcu_golden tests/data/mcu`` (re)writes ``tests/data/mcu/*.bin``; each
file holds the wire bytes of one frame, delimiters included (``00 | COBS(frame) | 00``). The C
firmware's unit test (``make -C firmware test``) decodes and re-encodes the same files byte for
byte against the same values (``firmware/tests/test_fw.c`` holds them too), and
``tests/test_mcu_golden.py`` checks that the files are what this module writes, so neither side
can drift. Sequence numbers are chosen to put a ``0x00`` in the header (COBS blocks), the
largest value, and a frame over 254 bytes for COBS's ``0xFF`` block.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from triscan.agent import mcu_protocol as mp

#: 12.345 s since boot; odometry covariance upper triangle xx, xy, xyaw, yy, yyaw, yawyaw
_COV_UPPER = (1e-4, 2e-6, -3e-5, 4e-4, 5e-6, 6e-3)
_xx, _xy, _xa, _yy, _ya, _aa = _COV_UPPER


def golden_frames() -> dict[str, bytes]:
    """Name → wire bytes of every golden frame."""
    joint10 = math.radians(10.0)
    return {
        "set_laser": mp.encode_command(mp.SetLaser(mp.Scanner.REAR, True, 1.0), 5),
        "set_laser_keep_power": mp.encode_command(mp.SetLaser(mp.Scanner.FRONT, False, None), 0xFFFF),
        "set_joint": mp.encode_command(mp.SetJoint(joint10), 0x0102),
        "read_joint": mp.encode_command(mp.ReadJoint(), 7),
        "drive": mp.encode_command(mp.Drive(0.05, -0.25), 0x1234),
        "stop": mp.encode_command(mp.Stop(), 0x00FE),
        "read_odometry": mp.encode_command(mp.ReadOdometry(), 0x0100),
        "read_status": mp.encode_command(mp.ReadStatus(), 0xABCD),
        "reset": mp.encode_command(mp.Reset(), 0x8000),
        "ack_set_laser": mp.encode_ack(5, mp.MsgType.SET_LASER, mp.LaserState(mp.Scanner.REAR, True, 1.0)),
        "ack_joint": mp.encode_ack(0x0102, mp.MsgType.SET_JOINT, mp.JointState(joint10, joint10, False)),
        "ack_read_joint_moving": mp.encode_ack(7, mp.MsgType.READ_JOINT,
                                               mp.JointState(math.radians(-2.5), math.radians(-30.0), True)),
        "ack_drive": mp.encode_ack(0x1234, mp.MsgType.DRIVE),
        "ack_odometry": mp.encode_ack(0x0100, mp.MsgType.READ_ODOMETRY, mp.OdometryPose(
            12.345, 0.5, -0.25, 0.3, (_xx, _xy, _xa, _xy, _yy, _ya, _xa, _ya, _aa))),
        "ack_status": mp.encode_ack(0xABCD, mp.MsgType.READ_STATUS, mp.McuStatus(
            8.1, 31.5, mp.Fault.LOW_BATTERY | mp.Fault.WATCHDOG_RESET, 3600.5)),
        "nack": mp.encode_nack(0x0103, mp.MsgType.SET_JOINT, mp.NackCode.BAD_VALUE),
        "boot": mp.encode_boot(1, 0xDEADBEEF, mp.BootReason.WATCHDOG),
        "unknown_long": mp.encode_frame(mp.Frame(0x7F, 0x4242, bytes((i % 255) + 1 for i in range(255)))),
    }


def write(folder: Path) -> list[Path]:
    """Write every golden frame into ``folder``; returns the files."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for name, wire in golden_frames().items():
        path = folder / f"{name}.bin"
        path.write_bytes(wire)
        out.append(path)
    return out


def main(argv: list[str] | None = None) -> int:
    """``python -m triscan.tools.mcu_golden DIR``: write the golden frames into DIR."""
    p = argparse.ArgumentParser(prog="mcu_golden", description=__doc__.split("\n\n")[0],
                                epilog="example: python -m triscan.tools.mcu_golden tests/data/mcu")
    p.add_argument("folder", type=Path, help="where to write the .bin files")
    args = p.parse_args(argv)
    files = write(args.folder)
    sys.stdout.write(f"wrote {len(files)} golden frames into {args.folder}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
