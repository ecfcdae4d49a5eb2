"""``triscan-bench firmware``: the C reference firmware against the Python simulated one.

Measured in the same run, through the agent's ``SerialMcuLink`` on a real pseudo-terminal:

- command round trips (READ_STATUS, and SET_JOINT + READ_JOINT as a sweep step does them),
  p50/p99 in ms and commands/s, of the C host build (``firmware/``, built into a temporary folder
  unless ``--binary`` names one) against the Python simulated firmware (the baseline, ratio);
- the AVR image's flash and RAM (``avr-size``), when ``avr-gcc`` is installed;
- the AVR image on simavr, when simavr and its library are installed: its round trip, and how
  fast the simulated 16 MHz ATmega328P runs against the wall clock (1.0 = real time).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import tty
from pathlib import Path
from typing import Any

import numpy as np

from triscan.agent.mcu import SerialMcuLink
from triscan.sim_scenes.c_firmware import HostFirmware
from triscan.sim_scenes.mcu_sim import PtyFirmware, SimFirmware

FIRMWARE = Path(__file__).resolve().parents[1] / "firmware"


def _round_trips(link: SerialMcuLink, n: int) -> dict[str, float]:
    status_ms, step_ms = [], []
    for k in range(n):
        t0 = time.perf_counter()
        link.read_status()
        t1 = time.perf_counter()
        link.set_joint(math.radians(k % 20 - 10))
        link.read_joint_state()
        t2 = time.perf_counter()
        status_ms.append((t1 - t0) * 1e3)
        step_ms.append((t2 - t1) * 1e3)
    s = np.asarray(status_ms)
    total_s = float(s.sum() + np.sum(step_ms)) / 1e3
    return {"status_ms_p50": float(np.median(s)), "status_ms_p99": float(np.percentile(s, 99)),
            "step_ms_p50": float(np.median(step_ms)), "commands_per_s": 3 * n / total_s,
            "retries": link.counters.retries}


def _make(build: Path, *targets: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["make", "-C", str(FIRMWARE), f"BUILD={build}", *targets], capture_output=True, text=True,
                          timeout=600)


def _simavr_figures(build: Path, n: int) -> dict[str, Any]:
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    proc = subprocess.Popen([str(build / "simavr" / "triscan-fw-simavr"), str(build / "avr" / "triscan-fw.elf"),
                             "--fd", str(master)], pass_fds=(master,), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        time.sleep(0.3)
        with SerialMcuLink(os.ttyname(slave), timeout_s=0.5) as link:
            t0, up0 = time.monotonic(), link.read_status().uptime_s
            time.sleep(1.0)
            t1, up1 = time.monotonic(), link.read_status().uptime_s
            trips = _round_trips(link, n)
        return {"simavr_speed_vs_real_time": (up1 - up0) / (t1 - t0), "simavr_status_ms_p50": trips["status_ms_p50"]}
    finally:
        proc.kill()
        proc.wait(5)
        os.close(master)
        os.close(slave)


def main(argv: list[str] | None = None) -> int:
    """Run the firmware benchmark; print figures (or one JSON object with ``--json``)."""
    parser = argparse.ArgumentParser(prog="triscan-bench firmware", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="example: triscan-bench firmware --commands 500")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--commands", type=int, default=300, help="round trips of each kind (default 300)")
    parser.add_argument("--binary", help="a built triscan-fw-host (default: build firmware/ into the work folder)")
    parser.add_argument("--work-dir", help="folder for the builds and the side channel (default: a temporary one)")
    args = parser.parse_args(argv)
    if args.commands < 1:
        parser.error(f"--commands: expected at least 1, got {args.commands}")
    result: dict[str, Any] = {"commands": args.commands}
    with tempfile.TemporaryDirectory(prefix="triscan-bench-fw-", dir=args.work_dir) as tmp:
        build = Path(tmp) / "build"
        binary = Path(args.binary) if args.binary else build / "host" / "triscan-fw-host"
        if not args.binary:
            done = _make(build, "host")
            if done.returncode != 0:
                print(f"triscan-bench firmware: make host failed:\n{done.stderr}", file=sys.stderr)
                return 1
        with PtyFirmware(SimFirmware()) as pty, SerialMcuLink(pty.port, timeout_s=0.5) as link:
            result["python"] = _round_trips(link, args.commands)
        with HostFirmware(tmp, binary=binary) as fw, SerialMcuLink(fw.port, timeout_s=0.5) as link:
            result["c_host"] = _round_trips(link, args.commands)
        result["c_vs_python_status_p50"] = result["c_host"]["status_ms_p50"] / result["python"]["status_ms_p50"]
        if shutil.which("avr-gcc") and _make(build, "avr").returncode == 0:
            report = (build / "avr" / "size.txt").read_text()
            flash = re.search(r"Program:\s+(\d+) bytes", report)
            ram = re.search(r"Data:\s+(\d+) bytes", report)
            result["avr_flash_bytes"] = int(flash.group(1)) if flash else None
            result["avr_ram_bytes"] = int(ram.group(1)) if ram else None
            if shutil.which("simavr") and _make(build, "simavr").returncode == 0:
                result.update(_simavr_figures(build, min(args.commands, 50)))
            else:
                result["simavr"] = "not measured: simavr or libsimavr-dev/libelf-dev/pkg-config missing"
        else:
            result["avr"] = "not measured: avr-gcc missing (gcc-avr avr-libc binutils-avr)"
    if args.json:
        sys.stdout.write(json.dumps(result) + "\n")
        return 0
    out = sys.stdout.write
    for name in ("python", "c_host"):
        r = result[name]
        out(f"{name:8s} READ_STATUS round trip p50 {r['status_ms_p50']:.3f} ms, p99 {r['status_ms_p99']:.3f} ms;"
            f" joint step (SET_JOINT + READ_JOINT) p50 {r['step_ms_p50']:.3f} ms; {r['commands_per_s']:.0f} commands/s;"
            f" retries {r['retries']}\n")
    out(f"C / Python round trip (p50): x{result['c_vs_python_status_p50']:.2f}\n")
    if "avr_flash_bytes" in result:
        out(f"AVR image: flash {result['avr_flash_bytes']} bytes of 32768,"
            f" RAM {result['avr_ram_bytes']} bytes of 2048\n")
    if "simavr_speed_vs_real_time" in result:
        out(f"simavr: the 16 MHz ATmega328P runs at x{result['simavr_speed_vs_real_time']:.2f} of real time;"
            f" READ_STATUS round trip p50 {result['simavr_status_ms_p50']:.3f} ms\n")
    for key in ("avr", "simavr"):
        if key in result:
            out(f"{key}: {result[key]}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
