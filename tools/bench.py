"""``triscan-bench``: one command for every benchmark, each in its own module.

Each benchmark module ``triscan.tools.bench_<name>`` exposes ``main(argv) -> int``; this
dispatcher only picks the module, so a benchmark's imports cost nothing to the others.
Every benchmark prints its figures with units and compares against a baseline measured in
the same run (a ratio); ``--json`` prints one JSON object.
"""

from __future__ import annotations

import importlib
import sys

#: benchmark name -> (module, one-line description)
BENCHMARKS: dict[str, tuple[str, str]] = {
    "stripe": ("triscan.tools.bench_stripe", "stripe extraction: profiles/s and sub-pixel RMS vs the paper's baseline"),
    "render": ("triscan.tools.bench_render", "simulator: rendered ON/OFF pairs per second at 640x480"),
    "accuracy": ("triscan.tools.bench_accuracy", "Table I procedure and range sweep vs the paper's pipeline"),
    "protocol": ("triscan.tools.bench_protocol", "message encode/decode rates and Zenoh loopback throughput/latency"),
    "agent": ("triscan.tools.bench_agent", "robot node: profiles/s, capture->publish latency, CPU share"),
    "fusion": ("triscan.tools.bench_fusion", "fusion service: ingest points/s, summary latency, peak memory"),
    "calibration": ("triscan.tools.bench_calibration", "distance errors with nominal vs calibrated vs true parameters"),
}


def _usage() -> str:
    lines = ["usage: triscan-bench NAME [--json] [options]", "", "benchmarks:"]
    lines += [f"  {name:<12} {desc}" for name, (_, desc) in BENCHMARKS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark named by ``argv[0]`` with the remaining arguments."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in {"-h", "--help"}:
        print(_usage())
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name not in BENCHMARKS:
        print(f"triscan-bench: unknown benchmark {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name = BENCHMARKS[name][0]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name != module_name:
            raise
        print(f"triscan-bench: benchmark {name!r} is not built yet ({module_name})", file=sys.stderr)
        return 2
    return int(module.main(rest))


if __name__ == "__main__":
    sys.exit(main())
