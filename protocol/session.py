"""Zenoh sessions for every triscan CLI: one set of flags, one way to open, publish and watch.

Every CLI calls :func:`add_zenoh_args` on its parser and :func:`open_session` on the parsed
arguments; the fusion service opens its embedded router with :func:`router_config`.
Sessions are context managers (``with open_session(args) as session:``) and must be closed:
an open Zenoh session keeps the process from exiting.

Multicast scouting is Zenoh's default and finds peers on a robot LAN; ``--no-multicast``
turns it off (tests and the demo do: scouting packets leave the machine), and the explicit
``--connect``/``--listen`` endpoints are then the only way sessions meet.
"""

from __future__ import annotations

import argparse
import json
import logging
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Literal

import zenoh

from triscan.protocol.errors import KeyExprError
from triscan.protocol.keys import alive_key, all_robots_key, parse_key

log = logging.getLogger(__name__)

Mode = Literal["peer", "client", "router"]
MODES: Final[tuple[Mode, ...]] = ("peer", "client", "router")
#: the fusion service's default listen endpoint (Zenoh's well-known port)
DEFAULT_ROUTER_ENDPOINT: Final = "tcp/0.0.0.0:7447"


@dataclass(frozen=True, slots=True)
class ZenohSettings:
    """How to open a Zenoh session.

    Attributes
    ----------
    mode : {"peer", "client", "router"}, optional
        Zenoh mode; ``None`` keeps the config file's (or Zenoh's default, peer).
    connect : tuple of str
        Endpoints to connect to, e.g. ``("tcp/127.0.0.1:7447",)``.
    listen : tuple of str
        Endpoints to listen on.
    config_path : pathlib.Path, optional
        A Zenoh JSON5 configuration file, applied first; the other fields override it.
    multicast : bool, optional
        Multicast scouting on/off; ``None`` keeps the config file's (Zenoh's default: on).
    shared_memory : bool, optional
        Zenoh's shared-memory transport between sessions on one host: off by default, over a
        config file's setting too (``None`` keeps the file's; Zenoh's own default is on; the CLIs'
        ``--shared-memory`` turns it on). Zenoh 1.10.2 copies every put over 3 KiB into a shared
        pool when both ends are on one host, and under CPU load (its watchdog logs "timer
        overrun") it delivered corrupt and misrouted payloads and lost others: 10,000 Profiles
        from 4 publishers through a router, on a 2-core machine with three busy loops beside it,
        failed in 7 of 70 runs — a Profile of robot r1 arriving on r3's key, frames zeroed, up to
        34 % missing — all with RELIABLE and BLOCK; with it off, 0 of 40. Robots and the base
        station are different hosts in the field, where it is never used; on one machine (the
        simulated fleet, the tests) loopback TCP is as fast as the codec needs.
    """

    mode: Mode | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_path: Path | None = None
    multicast: bool | None = None
    shared_memory: bool | None = False

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise ValueError(f"mode: expected one of {MODES}, got {self.mode!r}")
        for name in ("connect", "listen"):
            value = getattr(self, name)
            if isinstance(value, str) or not all(isinstance(e, str) and e for e in value):
                raise ValueError(f"{name}: expected a sequence of endpoint strings, got {value!r}")
            object.__setattr__(self, name, tuple(value))

    def to_config(self) -> zenoh.Config:
        """The :class:`zenoh.Config` these settings describe."""
        config = zenoh.Config.from_file(self.config_path) if self.config_path else zenoh.Config()
        if self.mode is not None:
            config.insert_json5("mode", json.dumps(self.mode))
        if self.connect:
            config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.listen:
            config.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.multicast is not None:
            config.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast))
        if self.shared_memory is not None:
            config.insert_json5("transport/shared_memory/enabled", json.dumps(self.shared_memory))
        return config


def add_zenoh_args(parser: argparse.ArgumentParser, *, default_mode: Mode | None = None) -> argparse.ArgumentParser:
    """Add the shared Zenoh flags to ``parser`` (in their own argument group).

    ``--mode``, ``--connect ENDPOINT`` (repeatable), ``--listen ENDPOINT`` (repeatable),
    ``--config FILE`` (Zenoh JSON5), ``--multicast/--no-multicast`` (scouting) and
    ``--shared-memory``.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The CLI's parser.
    default_mode : {"peer", "client", "router"}, optional
        The CLI's mode when ``--mode`` is not given (``None``: the config file's or peer).
    """
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--mode", choices=MODES, default=default_mode,
        help=f"zenoh mode (default: {default_mode or 'from --config, else peer'})",
    )  # fmt: skip
    group.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable)",
    )  # fmt: skip
    group.add_argument(
        "--listen", action="append", default=[], metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)",
    )  # fmt: skip
    group.add_argument(
        "--config", type=Path, default=None, metavar="FILE",
        help="zenoh JSON5 configuration file; the flags above override it",
    )  # fmt: skip
    group.add_argument(
        "--shared-memory", action="store_true",
        help="zenoh's shared-memory transport between processes on one host (default: off: "
        "zenoh 1.10 corrupted payloads through it under CPU load)",
    )  # fmt: skip
    group.add_argument(
        "--multicast", action=argparse.BooleanOptionalAction, default=None,
        help="multicast scouting (default: on, as zenoh); --no-multicast keeps discovery "
        "to the --connect/--listen endpoints",
    )  # fmt: skip
    return parser


def settings_from_args(args: argparse.Namespace) -> ZenohSettings:
    """The :class:`ZenohSettings` of arguments parsed with :func:`add_zenoh_args`."""
    return ZenohSettings(
        mode=args.mode,
        connect=tuple(args.connect or ()),
        listen=tuple(args.listen or ()),
        config_path=args.config,
        multicast=args.multicast,
        shared_memory=bool(getattr(args, "shared_memory", False)),
    )


def router_config(
    listen_endpoints: Sequence[str] = (DEFAULT_ROUTER_ENDPOINT,), *, multicast: bool = False
) -> ZenohSettings:
    """Settings of an embedded Zenoh router listening on ``listen_endpoints``.

    The fusion service opens it with :func:`open_session`; agents connect to it as clients.
    Multicast scouting is off unless asked for.
    """
    if isinstance(listen_endpoints, str):
        listen_endpoints = (listen_endpoints,)
    return ZenohSettings(mode="router", listen=tuple(listen_endpoints), multicast=multicast)


def client_config(connect_endpoints: Sequence[str], *, multicast: bool = False) -> ZenohSettings:
    """Settings of a client connecting to ``connect_endpoints`` (multicast off by default)."""
    if isinstance(connect_endpoints, str):
        connect_endpoints = (connect_endpoints,)
    return ZenohSettings(mode="client", connect=tuple(connect_endpoints), multicast=multicast)


def open_session(
    settings: argparse.Namespace | ZenohSettings | zenoh.Config | None = None,
) -> zenoh.Session:
    """Open a Zenoh session; use it as a context manager so it is closed.

    Parameters
    ----------
    settings : argparse.Namespace, ZenohSettings or zenoh.Config, optional
        Parsed :func:`add_zenoh_args` flags, settings, or a ready config (used as it is);
        ``None`` opens with Zenoh's defaults but shared memory off (:class:`ZenohSettings`).

    Returns
    -------
    zenoh.Session
        Closed by ``with ... :`` or by ``session.close()``.
    """
    if isinstance(settings, argparse.Namespace):
        settings = settings_from_args(settings)
    if isinstance(settings, ZenohSettings):
        log.info(
            "opening zenoh session: mode=%s connect=%s listen=%s multicast=%s config=%s",
            settings.mode, list(settings.connect), list(settings.listen), settings.multicast,
            settings.config_path,
        )  # fmt: skip
        config = settings.to_config()
    elif settings is None:
        config = ZenohSettings().to_config()  # Zenoh's defaults, shared memory off
    else:
        config = settings
    return zenoh.open(config)


def data_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Declare a publisher for data that must not be lost: RELIABLE, congestion control BLOCK.

    Zenoh's default put DROPs when the transmission queue is full, which loses Profiles
    under load; BLOCK makes the publisher wait instead (back-pressure to the agent).
    """
    return session.declare_publisher(
        key,
        reliability=zenoh.Reliability.RELIABLE,
        congestion_control=zenoh.CongestionControl.BLOCK,
    )


def wait_for_subscribers(publisher: zenoh.Publisher, timeout_s: float = 5.0) -> bool:
    """Wait until a subscriber matches ``publisher``; return whether one did in time.

    Samples put before any subscriber matches reach nobody; a publisher that must not lose
    its first samples (tests, benchmarks, the first Profile of a run) waits here first.
    """
    deadline = time.monotonic() + timeout_s
    while not publisher.matching_status:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


def first_reply(session: zenoh.Session, selector: str, timeout_s: float, retry_s: float = 0.1) -> zenoh.Reply | None:
    """The first reply to ``selector`` within ``timeout_s``, or ``None`` if nobody answered.

    A queryable declared on another session reaches the router a moment after its
    ``declare_queryable`` returns, and a get that finds no queryable ends at once with no
    reply; so a get that ends empty is repeated every ``retry_s`` until the deadline. Safe for
    commands that are not idempotent: an empty get reached nobody.

    Parameters
    ----------
    session : zenoh.Session
        The session to query from.
    selector : str
        Key expression with optional ``?parameters``.
    timeout_s : float
        Overall deadline, seconds (an answer that is slow to compute counts against it too).
    retry_s : float
        Pause between empty attempts, seconds.

    Returns
    -------
    zenoh.Reply or None
        The first reply (``ok`` or ``err``), or ``None`` when no queryable answered in time.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return None
        for reply in session.get(selector, timeout=remaining):
            return reply
        time.sleep(min(retry_s, max(0.0, deadline - time.monotonic())))


def declare_alive(session: zenoh.Session, fleet: str, robot: str) -> zenoh.LivelinessToken:
    """Declare the robot's liveliness token ``triscan/<fleet>/robot/<robot>/alive``.

    The token lives as long as the session (or until ``undeclare()``); the fusion service
    sees it appear and vanish with :func:`watch_alive`.
    """
    return session.liveliness().declare_token(alive_key(fleet, robot))


def watch_alive(session: zenoh.Session, fleet: str, on_change: Callable[[str, bool], Any]) -> zenoh.Subscriber[None]:
    """Call ``on_change(robot_id, alive)`` when a robot of ``fleet`` appears or vanishes.

    Robots already present are reported at once (liveliness history). Keys that do not parse
    as a robot's ``alive`` key are logged and skipped.
    """
    pattern = all_robots_key(fleet, "alive")

    def callback(sample: zenoh.Sample) -> None:
        try:
            parts = parse_key(sample.key_expr)
        except KeyExprError as exc:
            log.warning("liveliness on %s ignored: %s", sample.key_expr, exc)
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        log.info("robot %s %s", parts.robot, "alive" if alive else "gone")
        try:
            on_change(str(parts.robot), alive)
        except Exception:
            log.exception("liveliness handler failed for %s", parts.robot)

    return session.liveliness().declare_subscriber(pattern, callback, history=True)


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that was free a moment ago (for tests, benchmarks, the demo)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def local_endpoint(port: int | None = None) -> str:
    """``tcp/127.0.0.1:<port>``, on a free port when ``port`` is ``None``."""
    return f"tcp/127.0.0.1:{free_tcp_port() if port is None else port}"
