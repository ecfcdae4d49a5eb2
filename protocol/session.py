"""Zenoh sessions for every triscan CLI: one set of flags, one way to open, publish and watch.

Every CLI calls :func:`add_zenoh_args` on its parser and :func:`open_session` on the parsed
arguments; the fusion service opens its embedded router with :func:`router_config`.
Sessions are context managers (``with open_session(args) as session:``) and must be closed:
an open Zenoh session keeps the process from exiting.

Secured by default (``docs/security.md``): a CLI loads its key folder (``--keys DIR/ID``, else
:func:`~triscan.protocol.pki.default_keys_dir`) and its links are mutual TLS (``tls/`` endpoints,
certificates of the fleet CA); the fusion service's router adds access control generated from
its roster (:mod:`triscan.protocol.acl`). ``--insecure`` is plain TCP that anyone can join, and
says so at start.

Multicast scouting is Zenoh's default and finds peers on a robot LAN; ``--no-multicast``
turns it off (tests and the demo do: scouting packets leave the machine), and the explicit
``--connect``/``--listen`` endpoints are then the only way sessions meet. With keys it is off.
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
from triscan.protocol.pki import KeyFolder, KeyFolderError, Role, default_keys_dir

log = logging.getLogger(__name__)

Mode = Literal["peer", "client", "router"]
MODES: Final[tuple[Mode, ...]] = ("peer", "client", "router")
#: the fusion service's default listen endpoint (Zenoh's well-known port)
DEFAULT_ROUTER_ENDPOINT: Final = "tcp/0.0.0.0:7447"
#: the port of the fleet's router when an endpoint is made from a host name
DEFAULT_PORT: Final = 7447
INSECURE_WARNING: Final = ("INSECURE: plain TCP without keys: anyone who can reach these endpoints can join the fleet, "
                           "forge any robot's data, command the robots and read the map (docs/security.md)")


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
    identity : KeyFolder, optional
        Mutual TLS with this identity's certificate and key, trusting only its fleet CA; a
        listener requires clients to present a certificate of that CA and closes links whose
        certificate expires. ``None``: whatever the config file says (plain TCP by default).
    access_control : dict, optional
        Zenoh's ``access_control`` section (:func:`triscan.protocol.acl.access_control`).
    """

    mode: Mode | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_path: Path | None = None
    multicast: bool | None = None
    shared_memory: bool | None = False
    identity: KeyFolder | None = None
    access_control: dict[str, Any] | None = None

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
        if self.identity is not None:
            kf = self.identity
            tls = {"root_ca_certificate": str(kf.ca), "enable_mtls": True, "verify_name_on_connect": True,
                   "close_link_on_expiration": True,
                   "connect_certificate": str(kf.cert), "connect_private_key": str(kf.key)}
            if self.listen or self.mode == "router":
                tls |= {"listen_certificate": str(kf.cert), "listen_private_key": str(kf.key)}
            config.insert_json5("transport/link/tls", json.dumps(tls))
        if self.access_control is not None:
            config.insert_json5("access_control", json.dumps(self.access_control))
        return config


def add_zenoh_args(parser: argparse.ArgumentParser, *, default_mode: Mode | None = None,
                   roles: tuple[Role, ...] = ()) -> argparse.ArgumentParser:
    """Add the shared Zenoh flags to ``parser`` (in their own argument group).

    ``--mode``, ``--connect ENDPOINT`` (repeatable), ``--listen ENDPOINT`` (repeatable),
    ``--config FILE`` (Zenoh JSON5), ``--multicast/--no-multicast`` (scouting),
    ``--shared-memory``, and, when ``roles`` is given, ``--keys DIR`` and ``--insecure``.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The CLI's parser.
    default_mode : {"peer", "client", "router"}, optional
        The CLI's mode when ``--mode`` is not given (``None``: the config file's or peer).
    roles : tuple of str
        The identities this CLI runs as (``("robot",)`` for the agent); empty: no security
        flags (the session is what the flags and config file say).
    """
    group = parser.add_argument_group("zenoh")
    if roles:
        group.add_argument(
            "--keys", type=Path, default=None, metavar="DIR",
            help=f"this {'/'.join(roles)}'s key folder from triscan-keys (default: $TRISCAN_KEYS, else "
            "~/.config/triscan/keys); links are then mutual TLS (tls/ endpoints)",
        )  # fmt: skip
        group.add_argument(
            "--insecure", action="store_true",
            help="plain TCP without keys: anyone who can reach the endpoints joins the fleet (a first try on a LAN)",
        )  # fmt: skip
        parser.set_defaults(zenoh_roles=tuple(roles))
    group.add_argument(
        "--mode", choices=MODES, default=None,
        help=f"zenoh mode (default: from --config, else {default_mode or 'peer'})",
    )  # fmt: skip
    parser.set_defaults(zenoh_default_mode=default_mode)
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
    """The :class:`ZenohSettings` of arguments parsed with :func:`add_zenoh_args`.

    For a CLI with roles, the key folder is loaded and checked (:func:`secure`), unless
    ``--insecure``; ``args.fleet`` (when the CLI has it and it is unset) becomes the folder's fleet.

    Raises
    ------
    KeyFolderError
        No usable key folder (and no ``--insecure``), or flags that contradict it.
    """
    from triscan.protocol.settings_file import split_config

    split_config(args)  # a program's settings.toml given as --config names its Zenoh file (or none)
    mode = args.mode
    if mode is None and not file_sets(args.config, "mode"):
        mode = getattr(args, "zenoh_default_mode", None)
    plain = ZenohSettings(
        mode=mode,
        connect=tuple(args.connect or ()),
        listen=tuple(args.listen or ()),
        config_path=args.config,
        multicast=args.multicast,
        shared_memory=bool(getattr(args, "shared_memory", False)),
    )
    roles = getattr(args, "zenoh_roles", ())
    if not roles:
        return plain
    if args.insecure:
        if getattr(args, "keys", None) is not None:
            raise KeyFolderError("--keys and --insecure contradict each other: give one")
        log.warning("%s", INSECURE_WARNING)
        return plain
    folder = args.keys if args.keys is not None else default_keys_dir()
    if args.keys is None and not (Path(folder) / "cert.pem").exists():
        raise KeyFolderError(
            f"no key folder given and none at {folder} (the default; $TRISCAN_KEYS moves it): pass --keys DIR/ID "
            f"(made by triscan-keys issue), or --insecure for plain TCP that anyone can join")
    kf = KeyFolder.load(Path(folder))
    if hasattr(args, "fleet"):
        if args.fleet is None:
            args.fleet = kf.fleet
        elif args.fleet != kf.fleet:
            raise KeyFolderError(f"--fleet {args.fleet} but {kf.dir} is an identity of fleet {kf.fleet}")
    return secure(plain, kf, roles)


def file_sets(config_path: Path | None, key: str) -> bool:
    """Whether the Zenoh config file at ``config_path`` sets ``key`` (``"mode"``, ``"listen/endpoints"``)
    to something else than Zenoh's default: a CLI's own default then gives way to the file's."""
    if config_path is None:
        return False
    try:
        return bool(zenoh.Config.from_file(str(config_path)).get_json(key) != zenoh.Config().get_json(key))
    except zenoh.ZError:
        return False  # an unreadable file is reported when the session opens


def configured_endpoints(settings: ZenohSettings, which: Literal["connect", "listen"]) -> tuple[str, ...]:
    """The endpoints a session made of ``settings`` connects to (or listens on): the flags', else
    its Zenoh config file's (empty: neither names one; multicast scouting may still find peers)."""
    flags: tuple[str, ...] = settings.connect if which == "connect" else settings.listen
    if flags or settings.config_path is None:
        return flags
    try:
        found = json.loads(zenoh.Config.from_file(str(settings.config_path)).get_json(f"{which}/endpoints"))
    except (zenoh.ZError, ValueError):
        return ()
    return tuple(str(e) for e in found) if isinstance(found, list) else ()


def _tls_endpoint(endpoint: str, what: str) -> str:
    scheme, sep, rest = endpoint.partition("/")
    if not sep or scheme not in ("tcp", "tls"):
        raise KeyFolderError(f"{what} {endpoint}: with keys every link is TLS: give tls/HOST:PORT (or tcp/, "
                             f"which becomes tls/)")
    return f"tls/{rest}"


def secure(settings: ZenohSettings, identity: KeyFolder, roles: tuple[Role, ...] = ()) -> ZenohSettings:
    """``settings`` made mutual TLS with ``identity``: the rules of a secured fleet applied.

    Endpoints become ``tls/`` (``tcp/`` is rewritten, other schemes refused); a router listens
    by default on the base station's first host (never 0.0.0.0) with access control from its
    roster; a client connects by default to the first base host its folder knows; peer mode
    is refused (a peer would bypass the router's access control); multicast scouting is off.

    Raises
    ------
    KeyFolderError
        The identity's role is not one of ``roles``, a peer mode, an endpoint that cannot be TLS,
        or no endpoint to connect to.
    """
    from dataclasses import replace

    if roles and identity.role not in roles:
        raise KeyFolderError(f"{identity.dir} is a {identity.role}'s key folder; this program runs as "
                             f"{' or '.join(roles)}")
    mode = settings.mode or "client"
    if mode == "peer":
        raise KeyFolderError("peer mode would bypass the router's access control: secured sessions are clients of "
                             "the base station's router (use --insecure for peer mode)")
    if settings.multicast:
        raise KeyFolderError("multicast scouting stays off with keys: give --connect/--listen endpoints")
    connect = tuple(_tls_endpoint(e, "--connect") for e in settings.connect)
    listen = tuple(_tls_endpoint(e, "--listen") for e in settings.listen)
    acl = None
    if mode == "router":
        if not listen:
            if not identity.hosts:
                raise KeyFolderError(f"{identity.dir}: no host to listen on (issue-base --host) and no --listen")
            listen = (f"tls/{_host_port(identity.hosts[0])}",)
        from triscan.protocol.acl import access_control

        try:
            acl = access_control(identity.roster())
        except KeyFolderError as exc:
            raise KeyFolderError(f"{exc}: a router's key folder is a base station's (issue-base)") from None
    elif not connect:
        if not identity.base_hosts:
            raise KeyFolderError(f"{identity.dir} knows no base station (issued before any issue-base): give "
                                 f"--connect tls/HOST:{DEFAULT_PORT}")
        connect = (f"tls/{_host_port(identity.base_hosts[0])}",)
    log.info("secured: %s %s of fleet %s, certificate valid until %s", identity.role, identity.name, identity.fleet,
             f"{identity.not_after:%Y-%m-%d}")
    return replace(settings, mode=mode, connect=connect, listen=listen, multicast=False, identity=identity,
                   access_control=acl)


def _host_port(host: str) -> str:
    return f"[{host}]:{DEFAULT_PORT}" if ":" in host else f"{host}:{DEFAULT_PORT}"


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


def client_config(connect_endpoints: Sequence[str], *, multicast: bool = False,
                  identity: KeyFolder | None = None) -> ZenohSettings:
    """Settings of a client connecting to ``connect_endpoints`` (multicast off by default);
    with ``identity``, mutual TLS as that identity (:func:`secure`)."""
    if isinstance(connect_endpoints, str):
        connect_endpoints = (connect_endpoints,)
    plain = ZenohSettings(mode="client", connect=tuple(connect_endpoints), multicast=multicast)
    return plain if identity is None else secure(plain, identity)


def secure_router_config(identity: KeyFolder, listen_endpoints: Sequence[str] = ()) -> ZenohSettings:
    """Settings of a fleet's router as base station ``identity``: mTLS, access control from its roster."""
    if isinstance(listen_endpoints, str):
        listen_endpoints = (listen_endpoints,)
    return secure(ZenohSettings(mode="router", listen=tuple(listen_endpoints), multicast=False), identity, ("base",))


def init_zenoh_log(default: str = "error") -> None:
    """Let Zenoh's own log through to stderr: ``RUST_LOG`` if set, else ``default`` (CLIs only).

    ``RUST_LOG=info`` shows a link whose certificate names no identity of the roster ("did not
    match any configured ACL subject"), ``warn`` refused TLS handshakes, and
    ``zenoh::net::routing::interceptor::access_control=trace`` every message access control
    denies (``docs/security.md``).
    """
    try:
        zenoh.init_log_from_env_or(default)
    except Exception as exc:  # already initialised in this process
        log.debug("zenoh log: %s", exc)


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
