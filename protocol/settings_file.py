"""One ``--config`` flag for both kinds of configuration file.

Every CLI shares the Zenoh flags of :func:`triscan.protocol.session.add_zenoh_args`, whose
``--config`` names a Zenoh JSON5 file; ``triscan-agent`` and ``triscan-fusion`` also take their
own settings (``agent.toml``, ``fusion.toml``) with ``--config``. The suffix decides: a ``.toml``
file is the program's settings, and may name the Zenoh file in a ``[zenoh]`` table
(``config = "zenoh.json5"``, relative to the TOML file); anything else is the Zenoh file.
"""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path
from typing import Any


def split_config(args: argparse.Namespace) -> tuple[Path | None, dict[str, Any]]:
    """Separate the program's TOML settings from the Zenoh config in parsed arguments.

    Returns the TOML path (or None) and its parsed tables without ``[zenoh]``; on return
    ``args.config`` is the Zenoh JSON5 path (or None), as ``open_session`` expects.

    Calling it again on the same ``args`` returns the first answer.

    Raises
    ------
    ValueError
        A TOML file that cannot be read or parsed, or a ``[zenoh]`` table with unknown keys,
        naming the file.
    """
    done = getattr(args, "_split_config", None)
    if done is not None:
        return done
    result = _split(args)
    args._split_config = result
    return result


def _split(args: argparse.Namespace) -> tuple[Path | None, dict[str, Any]]:
    path = getattr(args, "config", None)
    if path is None or Path(path).suffix.lower() != ".toml":
        return None, {}
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the settings file ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None
    zenoh_table = data.pop("zenoh", {})
    if not isinstance(zenoh_table, dict) or set(zenoh_table) - {"config"}:
        raise ValueError(f"{path}: [zenoh] accepts only the key 'config' (a Zenoh JSON5 file)")
    zcfg = zenoh_table.get("config")
    args.config = None if zcfg is None else (path.parent / str(zcfg))
    return path, data


def check_range(name: str, value: object, lo: float, hi: float, *, integer: bool = False) -> None:
    """Raise ValueError naming ``name`` and the range unless ``value`` is a number in ``[lo, hi]``
    (an integer with ``integer``; never a bool; NaN fails the comparison too). The one range check
    of the settings files (``fusion.toml``, ``agent.toml``) and their flags."""
    kinds = int if integer else (int, float)
    if isinstance(value, bool) or not isinstance(value, kinds) or not lo <= value <= hi:
        kind = "an integer" if integer else "a number"
        raise ValueError(f"{name}: expected {kind} in [{lo:g}, {hi:g}], got {value!r}")

