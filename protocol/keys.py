"""Key expressions of triscan on Zenoh: builders that validate names, and a parser.

Layout (``ARCHITECTURE.md``)::

    triscan/<fleet>/robot/<robot>/profile     Profile messages
    triscan/<fleet>/robot/<robot>/status      RobotStatus
    triscan/<fleet>/robot/<robot>/sweep       SweepDone
    triscan/<fleet>/robot/<robot>/alive       liveliness token (presence)
    triscan/<fleet>/robot/<robot>/cmd/**      commands to the robot
    triscan/<fleet>/fusion/obstacles          ObstacleSummary
    triscan/<fleet>/fusion/cloud              fused cloud (queryable)
    triscan/<fleet>/fusion/status             FusionStatus
    triscan/<fleet>/fusion/explore            what the explorer did, JSON (queryable; --explore)
    triscan/<fleet>/fusion/points             the fused cloud, ROS 2 sensor_msgs/msg/PointCloud2 (CDR)
    triscan/<fleet>/fusion/ack/<robot>        FusionAck: what the service holds durably of that robot
    triscan/<fleet>/fusion/alive              the service's liveliness token (it acknowledges)

A site of several regions, one fusion service each (``docs/sites.md``), adds the regions after the
topic — always after the per-robot prefix that access control relies on::

    triscan/<fleet>/robot/<robot>/profile/<region>[/<region>...]   a Profile for these regions' services
    triscan/<fleet>/robot/<robot>/sweep/<region>[/<region>...]     a SweepDone (every region of the site)
    triscan/<fleet>/fusion/<topic>/<region>       a regional service's obstacles, status, cloud, points, export
    triscan/<fleet>/fusion/ack/<robot>/<region>   its FusionAcks

A region's service subscribes to ``robot/*/profile/**/<region>/**`` (:func:`region_subscription`),
so the routers forward a Profile only to the regions its key names; one service for the whole
fleet subscribes to ``robot/*/profile/**``, which takes the keys without regions too.

Fleet and robot names are one key chunk each: 1 to 64 characters of ``A-Z a-z 0-9 _ - .``,
starting with a letter or digit, so no name can smuggle a wildcard (``*``, ``**``), a separator
(``/``), Zenoh's reserved ``$``, ``?``, ``#``, ``@`` or white space into a key.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Final, Literal

from triscan.protocol.errors import KeyExprError

ROOT: Final = "triscan"
#: the topics a robot publishes (``cmd`` is a sub-tree, see :func:`cmd_key`)
ROBOT_TOPICS: Final = ("profile", "status", "sweep", "alive")
#: the topics the fusion service publishes or answers
FUSION_TOPICS: Final = ("obstacles", "cloud", "status", "alive", "points")
NAME_MAX_LEN: Final = 64

RobotTopic = Literal["profile", "status", "sweep", "alive"]
FusionTopic = Literal["obstacles", "cloud", "status", "alive", "points"]
#: robot topics whose keys may carry regions (:func:`region_key`)
REGION_TOPICS: Final = ("profile", "sweep")
#: fusion topics a regional service publishes or answers under ``fusion/<topic>/<region>``
REGION_FUSION_TOPICS: Final = ("obstacles", "cloud", "status", "points", "export", "explore")

_NAME_RE: Final = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}")


def check_name(name: object, what: str = "name") -> str:
    """Return ``name`` if it is a valid fleet/robot/command chunk, else raise.

    Parameters
    ----------
    name : object
        The candidate name.
    what : str
        What the name is (``"robot_id"``, ``"fleet"``), for the error message.

    Raises
    ------
    KeyExprError
        If ``name`` is not a str of 1–64 characters from ``A-Z a-z 0-9 _ - .`` starting with
        a letter or digit.
    """
    if not isinstance(name, str):
        raise KeyExprError(f"{what}: expected str, got {type(name).__name__}")
    if _NAME_RE.fullmatch(name) is None:
        raise KeyExprError(
            f"{what}: expected 1-{NAME_MAX_LEN} characters of A-Z a-z 0-9 _ - . starting with a "
            f"letter or digit (no wildcard, separator or space), got {name!r}"
        )
    return name


def is_valid_name(name: object) -> bool:
    """Whether :func:`check_name` would accept ``name``."""
    return isinstance(name, str) and _NAME_RE.fullmatch(name) is not None


def robot_key(fleet: str, robot: str, topic: RobotTopic) -> str:
    """``triscan/<fleet>/robot/<robot>/<topic>`` for one robot's ``topic``."""
    if topic not in ROBOT_TOPICS:
        raise KeyExprError(f"topic: expected one of {ROBOT_TOPICS}, got {topic!r}")
    return f"{ROOT}/{check_name(fleet, 'fleet')}/robot/{check_name(robot, 'robot')}/{topic}"


def profile_key(fleet: str, robot: str) -> str:
    """Key of the robot's Profile messages."""
    return robot_key(fleet, robot, "profile")


def status_key(fleet: str, robot: str) -> str:
    """Key of the robot's RobotStatus messages."""
    return robot_key(fleet, robot, "status")


def sweep_key(fleet: str, robot: str) -> str:
    """Key of the robot's SweepDone messages."""
    return robot_key(fleet, robot, "sweep")


def alive_key(fleet: str, robot: str) -> str:
    """Key of the robot's liveliness token."""
    return robot_key(fleet, robot, "alive")


def cmd_key(fleet: str, robot: str, *path: str) -> str:
    """``triscan/<fleet>/robot/<robot>/cmd/<path...>``; without ``path`` the ``cmd/**`` wildcard.

    Each element of ``path`` is validated like a name (one chunk, no wildcard).
    """
    base = f"{ROOT}/{check_name(fleet, 'fleet')}/robot/{check_name(robot, 'robot')}/cmd"
    if not path:
        return base + "/**"
    return base + "/" + "/".join(check_name(p, "cmd path") for p in path)


def fusion_key(fleet: str, topic: FusionTopic) -> str:
    """``triscan/<fleet>/fusion/<topic>``."""
    if topic not in FUSION_TOPICS:
        raise KeyExprError(f"topic: expected one of {FUSION_TOPICS}, got {topic!r}")
    return f"{ROOT}/{check_name(fleet, 'fleet')}/fusion/{topic}"


def ack_key(fleet: str, robot: str, region: str | None = None) -> str:
    """``triscan/<fleet>/fusion/ack/<robot>[/<region>]``: the service's FusionAcks for one robot (a
    regional service's with its region: they cover only what was sent to it)."""
    base = f"{ROOT}/{check_name(fleet, 'fleet')}/fusion/ack/{check_name(robot, 'robot')}"
    return base if region is None else f"{base}/{check_name(region, 'region')}"


def region_key(fleet: str, robot: str, topic: Literal["profile", "sweep"], regions: Iterable[str]) -> str:
    """``triscan/<fleet>/robot/<robot>/<topic>/<region>/...``: a message for these regions' services.

    The regions are sorted (one key per set) and checked like names; none at all gives the key
    without regions (:func:`robot_key`), which only a service for the whole fleet takes.
    """
    if topic not in REGION_TOPICS:
        raise KeyExprError(f"topic: expected one of {REGION_TOPICS}, got {topic!r}")
    names = sorted({check_name(r, "region") for r in regions})
    base = robot_key(fleet, robot, topic)
    return base if not names else base + "/" + "/".join(names)


def region_subscription(fleet: str, topic: Literal["profile", "sweep"], region: str | None = None) -> str:
    """What a service subscribes to: ``robot/*/<topic>/**/<region>/**`` for a region's service (the keys
    naming its region), ``robot/*/<topic>/**`` for the whole fleet's (every key, with or without regions)."""
    if topic not in REGION_TOPICS:
        raise KeyExprError(f"topic: expected one of {REGION_TOPICS}, got {topic!r}")
    base = f"{ROOT}/{check_name(fleet, 'fleet')}/robot/*/{topic}/**"
    return base if region is None else f"{base}/{check_name(region, 'region')}/**"


def regional_fusion_key(fleet: str, topic: str, region: str | None) -> str:
    """``triscan/<fleet>/fusion/<topic>[/<region>]`` (:data:`REGION_FUSION_TOPICS`); no region: the fleet's key."""
    if topic not in REGION_FUSION_TOPICS:
        raise KeyExprError(f"topic: expected one of {REGION_FUSION_TOPICS}, got {topic!r}")
    base = f"{ROOT}/{check_name(fleet, 'fleet')}/fusion/{topic}"
    return base if region is None else f"{base}/{check_name(region, 'region')}"


def all_robots_key(fleet: str, topic: RobotTopic | None = None) -> str:
    """Wildcard over every robot of ``fleet``: ``.../robot/*/<topic>``, or ``.../robot/**``.

    Parameters
    ----------
    fleet : str
        The fleet name.
    topic : str, optional
        One of :data:`ROBOT_TOPICS`; ``None`` subscribes to everything robots publish.
    """
    fleet = check_name(fleet, "fleet")
    if topic is None:
        return f"{ROOT}/{fleet}/robot/**"
    if topic not in ROBOT_TOPICS:
        raise KeyExprError(f"topic: expected one of {ROBOT_TOPICS}, got {topic!r}")
    return f"{ROOT}/{fleet}/robot/*/{topic}"


@dataclass(frozen=True, slots=True)
class KeyParts:
    """A parsed concrete triscan key.

    Attributes
    ----------
    fleet : str
        Fleet name.
    kind : {"robot", "fusion"}
        Which side published under the key.
    topic : str
        ``profile``/``status``/``sweep``/``alive``/``cmd`` for robots,
        ``obstacles``/``cloud``/``status`` for fusion.
    robot : str or None
        Robot id for robot keys and ``fusion/ack/<robot>``, ``None`` for other fusion keys.
    rest : tuple of str
        The chunks after ``cmd`` (empty for other topics).
    regions : tuple of str
        The regions a ``profile``/``sweep`` key names, or the one region of a regional service's
        ``fusion/<topic>/<region>`` and ``fusion/ack/<robot>/<region>`` (empty: none).
    """

    fleet: str
    kind: Literal["robot", "fusion"]
    topic: str
    robot: str | None = None
    rest: tuple[str, ...] = ()
    regions: tuple[str, ...] = ()


def parse_key(key: object) -> KeyParts:
    """Split a concrete triscan key into its parts, validating every name.

    Parameters
    ----------
    key : str or zenoh.KeyExpr
        E.g. ``"triscan/lab/robot/r1/profile"``; ``str(key)`` is parsed.

    Raises
    ------
    KeyExprError
        If the key is not one of the layouts in this module's docstring.
    """
    text = str(key)
    chunks = text.split("/")
    if len(chunks) < 4 or chunks[0] != ROOT:
        raise KeyExprError(f"key: expected '{ROOT}/<fleet>/robot|fusion/...', got {text!r}")
    fleet = check_name(chunks[1], "fleet")
    if chunks[2] == "fusion":
        if len(chunks) in (5, 6) and chunks[3] == "ack":
            region = (check_name(chunks[5], "region"),) if len(chunks) == 6 else ()
            return KeyParts(fleet=fleet, kind="fusion", topic="ack", robot=check_name(chunks[4], "robot"),
                            regions=region)
        if len(chunks) == 5 and chunks[3] in REGION_FUSION_TOPICS:
            return KeyParts(fleet=fleet, kind="fusion", topic=chunks[3], regions=(check_name(chunks[4], "region"),))
        if len(chunks) != 4 or chunks[3] not in FUSION_TOPICS:
            raise KeyExprError(f"key: expected '{ROOT}/<fleet>/fusion/<one of {FUSION_TOPICS}>', got {text!r}")
        return KeyParts(fleet=fleet, kind="fusion", topic=chunks[3])
    if chunks[2] == "robot" and len(chunks) >= 5:
        robot = check_name(chunks[3], "robot")
        topic = chunks[4]
        if topic == "cmd" and len(chunks) >= 6:
            rest = tuple(check_name(c, "cmd path") for c in chunks[5:])
            return KeyParts(fleet=fleet, kind="robot", topic="cmd", robot=robot, rest=rest)
        if topic in ROBOT_TOPICS and len(chunks) == 5:
            return KeyParts(fleet=fleet, kind="robot", topic=topic, robot=robot)
        if topic in REGION_TOPICS and len(chunks) <= 5 + MAX_KEY_REGIONS:
            regions = tuple(check_name(c, "region") for c in chunks[5:])
            if list(regions) != sorted(set(regions)):
                raise KeyExprError(f"key: expected the regions sorted and each once, got {text!r}")
            return KeyParts(fleet=fleet, kind="robot", topic=topic, robot=robot, regions=regions)
    raise KeyExprError(f"key: expected '{ROOT}/<fleet>/robot/<robot>/<one of {ROBOT_TOPICS} or cmd/...>', got {text!r}")


#: most regions one key names (a site's regions: :data:`triscan.protocol.site.MAX_REGIONS`)
MAX_KEY_REGIONS = 64


#: most sequence numbers one ``seqs`` selector parameter may name (``cmd/resend``; protocol/limits.py)
MAX_SEQS = 10_000


def format_seqs(seqs: Iterable[int]) -> str:
    """Sequence numbers as ranges for a selector parameter: ``[1, 2, 3, 7]`` → ``"1-3,7"``."""
    out: list[str] = []
    run: list[int] = []
    for s in sorted(set(int(x) for x in seqs)):
        if run and s == run[-1] + 1:
            run.append(s)
            continue
        if run:
            out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
        run = [s]
    if run:
        out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
    return ",".join(out)


def parse_seqs(text: str) -> list[int]:
    """Inverse of :func:`format_seqs`; ``ValueError`` naming what is wrong (negative, reversed, too many)."""
    seqs: set[int] = set()
    for part in (p.strip() for p in str(text).split(",")):
        if not part:
            continue
        lo_s, sep, hi_s = part.partition("-")
        try:
            lo, hi = int(lo_s), int(hi_s) if sep else int(lo_s)
        except ValueError:
            raise ValueError(f"seqs: expected numbers or ranges like 3-7, got {part!r}") from None
        if lo < 0 or hi < lo:
            raise ValueError(f"seqs: expected 0 <= first <= last, got {part!r}")
        if len(seqs) + hi - lo + 1 > MAX_SEQS:
            raise ValueError(f"seqs: at most {MAX_SEQS} sequence numbers at once")
        seqs.update(range(lo, hi + 1))
    if not seqs:
        raise ValueError("seqs: expected at least one sequence number, e.g. seqs=3-7,9")
    return sorted(seqs)
