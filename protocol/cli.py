"""What every triscan command line shares beside the Zenoh flags (:func:`~triscan.protocol.session.add_zenoh_args`).

One way to set verbosity, ``--log-level LEVEL`` (any case; an unknown level is an argparse error,
exit 2), and help that is plain text ending with example lines (:func:`examples`).
"""

from __future__ import annotations

import argparse
import logging
import re
from typing import Final

__all__ = ["LOG_LEVELS", "HelpFormatter", "add_log_level", "configure_logging", "examples", "log_level", "plain",
           "pop_log_level"]

#: the levels ``--log-level`` takes
LOG_LEVELS: Final = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def log_level(text: str) -> str:
    """``--log-level``'s type: the level's name in capitals; anything else is an argparse error."""
    name = str(text).strip().upper()
    if name not in LOG_LEVELS:
        raise argparse.ArgumentTypeError(f"expected one of {', '.join(LOG_LEVELS)} (any case), got {text!r}")
    return name


def add_log_level(parser: argparse.ArgumentParser | argparse._ArgumentGroup, default: str = "INFO") -> None:
    """Add ``--log-level LEVEL`` (default ``default``)."""
    parser.add_argument("--log-level", type=log_level, default=log_level(default), metavar="LEVEL",
                        help=f"logging: {', '.join(LOG_LEVELS[:4])} (default {default})")


def configure_logging(level: str, fmt: str = "%(asctime)s %(levelname)s %(name)s: %(message)s") -> None:
    """Configure the root logger once, as a CLI does (library code never does)."""
    logging.basicConfig(level=getattr(logging, log_level(level)), format=fmt)


def pop_log_level(argv: list[str]) -> tuple[str | None, list[str]]:
    """Take ``--log-level LEVEL`` / ``--log-level=LEVEL`` out of ``argv`` (a dispatcher's, before it
    hands the rest to a subcommand); returns the level (checked) or None, and the other arguments.

    Raises
    ------
    ValueError
        An unknown level, or the flag without a value.
    """
    level, rest, i = None, [], 0
    while i < len(argv):
        arg = argv[i]
        if arg == "--log-level" or arg.startswith("--log-level="):
            if arg == "--log-level":
                if i + 1 >= len(argv):
                    raise ValueError("--log-level: expected a level")
                value, i = argv[i + 1], i + 2
            else:
                value, i = arg.split("=", 1)[1], i + 1
            try:
                level = log_level(value)
            except argparse.ArgumentTypeError as exc:
                raise ValueError(f"--log-level: {exc}") from None
            continue
        rest.append(arg)
        i += 1
    return level, rest


class HelpFormatter(argparse.HelpFormatter):
    """argparse's formatter, but text with line breaks (the examples) is kept as written."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        if "\n" in text:
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)


def examples(parser: argparse.ArgumentParser, *lines: str) -> argparse.ArgumentParser:
    """End ``parser``'s help with ``example:`` lines (plain text, kept as written)."""
    parser.formatter_class = HelpFormatter
    text = "example:\n" if len(lines) == 1 else "examples:\n"
    parser.epilog = (parser.epilog + "\n\n" if parser.epilog else "") + text + "\n".join(f"  {x}" for x in lines)
    return parser


_ROLE = re.compile(r":(?:func|class|mod|meth|data|attr|exc):`~?([^`]+)`")


def plain(text: str) -> str:
    """A docstring as plain help text: reST roles become their name (``:func:`~a.b``` → ``b``), inline
    literals lose their double back-quotes."""
    text = _ROLE.sub(lambda m: m.group(1).rsplit(".", 1)[-1] if m.group(0).count("~") else m.group(1), text)
    return text.replace("``", "")
