"""One way for a command to hand its first argument to a subcommand module.

``triscan-bench NAME ...`` and ``triscan-sim COMMAND ...`` each keep a table of names to modules;
the module's ``main(argv) -> int`` runs with the remaining arguments, so one subcommand's imports
cost nothing to the others.
"""

from __future__ import annotations

import importlib
import sys

from triscan.protocol.cli import LOG_LEVELS, configure_logging, pop_log_level


def usage(prog: str, what: str, table: dict[str, tuple[str, str]], examples: tuple[str, ...] = ()) -> str:
    """The usage text listing every subcommand with its description, the shared flag and examples."""
    width = max(len(name) for name in table) + 2
    lines = [f"usage: {prog} {what.upper()} [options]", "", f"{what}s:"]
    lines += [f"  {name:<{width}} {desc}" for name, (_, desc) in table.items()]
    lines += ["", f"every {what}:", f"  {'-h, --help':<{width}} its own options",
              f"  {'--log-level LEVEL':<{width}} logging: {', '.join(LOG_LEVELS[:4])}"]
    if examples:
        lines += ["", "example:" if len(examples) == 1 else "examples:", *(f"  {x}" for x in examples)]
    return "\n".join(lines)


def dispatch(prog: str, what: str, table: dict[str, tuple[str, str]], argv: list[str] | None,
             examples: tuple[str, ...] = ()) -> int:
    """Run ``table[argv[0]]``'s module ``main(argv[1:])``; usage on ``-h`` or a bad name (exit 2).

    ``--log-level LEVEL`` anywhere is taken out and configures logging before the subcommand runs
    (an unknown level: exit 2, saying which levels there are).
    """
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        level, args = pop_log_level(args)
    except ValueError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    if level is not None:
        configure_logging(level)
    if not args or args[0] in {"-h", "--help"}:
        print(usage(prog, what, table, examples))
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name not in table:
        print(f"{prog}: unknown {what} {name!r}\n\n{usage(prog, what, table, examples)}", file=sys.stderr)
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
