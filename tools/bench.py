"""``triscan-bench``: one command for every benchmark, each in its own module.

Each benchmark module ``triscan.tools.bench_<name>`` exposes ``main(argv) -> int``; this
dispatcher only picks the module, so a benchmark's imports cost nothing to the others.
Every benchmark prints its figures with units and compares against a baseline measured in
the same run (a ratio); ``--json`` prints one JSON object.
"""

from __future__ import annotations

import sys

from triscan.tools.dispatch import dispatch

#: benchmark name -> (module, one-line description)
BENCHMARKS: dict[str, tuple[str, str]] = {
    "stripe": ("triscan.tools.bench_stripe", "stripe extraction: profiles/s and sub-pixel RMS vs the paper's baseline"),
    "render": ("triscan.tools.bench_render", "simulator: rendered ON/OFF pairs per second at 640x480"),
    "accuracy": ("triscan.tools.bench_accuracy", "Table I procedure and range sweep vs the paper's pipeline"),
    "protocol": ("triscan.tools.bench_protocol", "message encode/decode rates and Zenoh loopback throughput/latency"),
    "agent": ("triscan.tools.bench_agent", "robot node: profiles/s, capture->publish latency, CPU share"),
    "fusion": ("triscan.tools.bench_fusion", "fusion service: ingest points/s, summary latency, peak memory"),
    "align": ("triscan.tools.bench_align", "fleet alignment: fused RMS to the truth vs odometry alone, solve time"),
    "calibration": ("triscan.tools.bench_calibration", "distance errors with nominal vs calibrated vs true parameters"),
    "obstacles": ("triscan.tools.bench_obstacles", "verdicts over generated arenas: false safe, decided, errors"),
    "faults": ("triscan.tools.bench_faults", "a fault matrix on the real processes: sent, accepted, lost, leaked"),
    "soak": ("triscan.tools.bench_soak", "the running service under a fleet's load for minutes: lost, RSS, latency"),
    "firmware": ("triscan.tools.bench_firmware", "C firmware vs the Python one: pty round trips; AVR size; simavr"),
    "sites": ("triscan.tools.bench_sites", "several base stations: bytes each regional service gets, vs no regions"),
    "explore": ("triscan.tools.bench_explore", "robots that go and look: unknown before and after, falls, distance"),
    "driving": ("triscan.tools.bench_driving", "scanning while driving: pose and point errors at 0-50 mm/s, coverage"),
    "slots": ("triscan.tools.bench_slots", "two facing robots sweeping at once, without and with laser time slots"),
}


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark named by ``argv[0]`` with the remaining arguments."""
    return dispatch("triscan-bench", "benchmark", BENCHMARKS, argv,
                    ("triscan-bench stripe --json", "triscan-bench --log-level WARNING fusion"))


if __name__ == "__main__":
    sys.exit(main())
