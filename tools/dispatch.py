"""One way for a command to hand its first argument to a subcommand module.

``triscan-bench NAME ...`` and ``triscan-sim COMMAND ...`` each keep a table of names to modules;
the module's ``main(argv) -> int`` runs with the remaining arguments, so one subcommand's imports
cost nothing to the others.
"""

from __future__ import annotations

import importlib
import sys


def usage(prog: str, what: str, table: dict[str, tuple[str, str]]) -> str:
    """The usage text listing every subcommand with its description."""
    width = max(len(name) for name in table) + 2
    lines = [f"usage: {prog} {what.upper()} [options]", "", f"{what}s:"]
    lines += [f"  {name:<{width}} {desc}" for name, (_, desc) in table.items()]
    return "\n".join(lines)


def dispatch(prog: str, what: str, table: dict[str, tuple[str, str]], argv: list[str] | None) -> int:
    """Run ``table[argv[0]]``'s module ``main(argv[1:])``; usage on ``-h`` or a bad name (exit 2)."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in {"-h", "--help"}:
        print(usage(prog, what, table))
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name not in table:
        print(f"{prog}: unknown {what} {name!r}\n\n{usage(prog, what, table)}", file=sys.stderr)
        return 2
    module_name = table[name][0]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name != module_name:
            raise
        print(f"{prog}: {what} {name!r} is not installed ({module_name})", file=sys.stderr)
        return 2
    return int(module.main(rest))
