"""``triscan-sim``: the simulator's command line, one module per subcommand.

``triscan-sim render|scan|mcu|generate ...`` runs the module's ``main(argv)`` (``triscan.tools.sim_<name>``;
``generate``: :mod:`triscan.tools.arena_gen`).
"""

from __future__ import annotations

import sys

from triscan.tools.dispatch import dispatch

SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "render": ("triscan.tools.sim_render", "render a laser ON/OFF pair of a robot's camera, with ground truth"),
    "scan": ("triscan.tools.sim_scan", "render one pair and run the agent's stripe and 2-D measurements"),
    "mcu": ("triscan.tools.sim_mcu", "run a robot's simulated microcontroller on a pseudo-terminal"),
    "generate": ("triscan.tools.arena_gen", "write a random arena whose sizes straddle the crossing thresholds"),
}


def main(argv: list[str] | None = None) -> int:
    """Run the command named by ``argv[0]`` with the remaining arguments."""
    return dispatch("triscan-sim", "command", SUBCOMMANDS, argv,
                    ("triscan-sim render --scene paper_table1 --robot r1 --out pair/",
                     "triscan-sim mcu --scene paper_table1 --robot r1"))


if __name__ == "__main__":
    sys.exit(main())
