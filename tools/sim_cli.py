"""``triscan-sim``: the simulator's command line, one module per subcommand.

``triscan-sim render|scan|mcu ...`` runs ``triscan.tools.sim_<name>.main(argv)``.
"""

from __future__ import annotations

import importlib
import sys

SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "render": ("triscan.tools.sim_render", "render a laser ON/OFF pair of a robot's camera, with ground truth"),
    "scan": ("triscan.tools.sim_scan", "render one pair and run the agent's stripe and 2-D measurements"),
    "mcu": ("triscan.tools.sim_mcu", "run a robot's simulated microcontroller on a pseudo-terminal"),
}


def _usage() -> str:
    lines = ["usage: triscan-sim COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<8} {desc}" for name, (_, desc) in SUBCOMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``argv[0]`` to its subcommand module."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in {"-h", "--help"}:
        print(_usage())
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name not in SUBCOMMANDS:
        print(f"triscan-sim: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(SUBCOMMANDS[name][0])
    return int(module.main(rest))


if __name__ == "__main__":
    sys.exit(main())
