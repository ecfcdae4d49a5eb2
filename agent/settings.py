"""The agent's settings: :class:`AgentSettings`, and the ``agent.toml`` and command line that make them.

Every number of the ``[agent]`` table has a checked range (:data:`AGENT_RANGES`); an unknown key
is an error naming it (:func:`load_agent_config`); :func:`settings_from` joins the file and the
flags (flags win).
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from triscan.agent.exposure import ExposureSettings
from triscan.agent.spool import default_spool_dir
from triscan.agent.stripe import StripeConfig
from triscan.agent.sweep import SweepPlan
from triscan.protocol import keys
from triscan.protocol.settings_file import check_range, split_config
from triscan.protocol.site import Site, load_site

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class AgentSettings:
    """What an agent does (``agent.toml`` ``[agent]`` table; CLI flags override it).

    Parameters
    ----------
    robot_id, fleet : str
        Names in the key expressions ``triscan/<fleet>/robot/<robot>/...``.
    scanners : tuple of str
        Scanners this robot runs ("rear" sweeps with the joint, "front" takes single shots).
    sweep : SweepPlan
    spool_dir : Path
        Where unsent messages wait (bounded by ``spool_max_bytes``), ``SPOOL_DIR/<robot>/``; by
        default the user's state folder (:func:`~triscan.agent.spool.default_spool_dir`:
        ``$XDG_STATE_HOME/triscan/spool`` or ``~/.local/state/triscan/spool``), never the current one.
    resend_keep : int
        Profiles kept in memory after they were sent, for the fusion service's ``cmd/resend``.
    reoffer_s : float
        A message the fusion service has not acknowledged this long after it was sent is offered
        again, s (``SPOOL_DIR/<robot>/unacked`` holds them until acknowledged).
    ack_wait_s : float
        On stopping, wait this long for the acknowledgement of what was sent (when the service
        acknowledges), s; what stays unacknowledged is offered first at the next start.
    status_period_s : float
        RobotStatus period.
    flush_frames : int
        Frames discarded after each laser change (stale frames still show the old state).
    laser_power_mw : float or None
        Laser power set at start (None: the MCU's default).
    camera_width_px, camera_height_px : int or None
        Frame size asked of a real camera (None: the device's).
    camera_exposure, camera_gain : float or None
        Manual exposure and gain in the driver's units; an exposure locks auto exposure off
        (auto white balance is always switched off where the device allows).
    exposure_control : bool
        Choose the exposure pair by pair (:mod:`triscan.agent.exposure`) where the camera has
        exposure control; False (the default for now: the far points it brings in, other
        robots' bodies 0.9 m off among them, carry the scanner's range error at that distance
        and weigh like near points in the fused cloud — 3.26 mm RMS on the arena demo against
        0.95 mm; a per-point weight from range is the missing part, docs/optics.md): the
        exposure stays as set at start. Profiles carry the exposure either way.
    exposure_max_us : float or None
        Longest exposure the control may choose, µs (None: 4 frames at 30 frames/s, 133 333 µs;
        one frame, 33 333 µs, keeps every frame one period and the sweep as long as without).
    exposure_max_gain : float or None
        Largest analog gain the control may choose (None: 2).
    exposure_short_flush : bool
        With exposure control, ask the frames flushed after a laser switch at most one frame
        period while the pair's exposure is longer (:mod:`triscan.agent.capture`: they would
        stretch to its periods too); True by default. Off for a camera whose exposure latency
        is not known (a short frame read as a kept one is caught only if the camera reports
        each frame's exposure).
    unmatched_warn_s : float
        When no subscriber has matched the Profiles for this long (a wrong fleet name, a wrong
        address, no fusion service), say so at WARNING with the fleet and endpoint in use, s.
    site : Site or None
        The site's regions (``--site site.toml``, ``[agent] site``; :mod:`triscan.protocol.site`):
        each Profile's key names the regions whose services need it (:mod:`triscan.agent.routing`).
        None: one fusion service for the fleet.
    off_both_sides : bool
        While the tracks turn, take a laser-OFF frame before the ON frame as well as after it and
        subtract their per-pixel maximum: the background moves between the frames, and a pixel lit
        in the ON frame by an edge sliding past was lit in one of the two OFF frames (for motion in
        one direction), so the slide leaves no false line (``triscan-bench driving``). One frame
        more per pair, only while driving.
    laser_slot : (int, int) or None
        ``(slot, slots)``: light the laser only in this robot's time slots (:mod:`triscan.protocol.slots`;
        ``cmd/laser_slot`` changes it); None: whenever it captures.
    slot_frames : int
        Camera frames per laser slot (3 … 100).
    """

    robot_id: str
    fleet: str = "default"
    scanners: tuple[str, ...] = ("rear",)
    sweep: SweepPlan = field(default_factory=SweepPlan)
    spool_dir: Path = field(default_factory=default_spool_dir)
    spool_max_bytes: int = 64 * 1024 * 1024
    resend_keep: int = 1024
    reoffer_s: float = 5.0
    ack_wait_s: float = 30.0
    status_period_s: float = 1.0
    flush_frames: int = 1
    laser_power_mw: float | None = None
    stripe: StripeConfig = field(default_factory=StripeConfig)
    camera_width_px: int | None = None
    camera_height_px: int | None = None
    camera_exposure: float | None = None
    camera_gain: float | None = None
    exposure_control: bool = False
    exposure_max_us: float | None = None
    exposure_max_gain: float | None = None
    exposure_short_flush: bool = True
    unmatched_warn_s: float = 10.0
    site: Site | None = None
    off_both_sides: bool = True
    laser_slot: tuple[int, int] | None = None
    slot_frames: int = 4

    def exposure_settings(self) -> ExposureSettings:
        """The exposure control's settings with this agent's limits."""
        base = ExposureSettings()
        return replace(base, max_us=base.max_us if self.exposure_max_us is None else float(self.exposure_max_us),
                       max_gain=base.max_gain if self.exposure_max_gain is None else float(self.exposure_max_gain))


_AGENT_KEYS = {"fleet", "scanners", "sweep", "settle_ms", "spool_dir", "spool_max_mb", "status_period_s",
               "reoffer_s", "ack_wait_s",
               "flush_frames", "laser_power_mw", "camera_width_px", "camera_height_px", "camera_exposure",
               "camera_gain", "resend_keep", "exposure_control", "exposure_max_us", "exposure_max_gain",
               "exposure_short_flush", "unmatched_warn_s", "site", "off_both_sides", "laser_slot", "slot_frames"}


#: the range of every number in ``[agent]`` (inclusive); out of it is an error naming file, key and range
AGENT_RANGES: dict[str, tuple[float, float]] = {
    "settle_ms": (0.0, 5000.0),
    "spool_max_mb": (0.01, 1_000_000.0),
    "status_period_s": (0.05, 3600.0),
    "resend_keep": (0, 1_000_000),
    "reoffer_s": (0.5, 3600.0),
    "ack_wait_s": (0.0, 3600.0),
    "flush_frames": (0, 100),
    "laser_power_mw": (0.0, 5.0),
    "camera_width_px": (16, 8192),
    "camera_height_px": (16, 8192),
    "camera_exposure": (-20.0, 100_000.0),
    "camera_gain": (0.0, 1000.0),
    "exposure_max_us": (100.0, 1e7),
    "exposure_max_gain": (1.0, 16.0),
    "unmatched_warn_s": (0.5, 86400.0),
    "slot_frames": (3, 100),
}


def load_agent_config(path: Path | None, data: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The ``[agent]`` and ``[stripe]`` tables of an agent.toml (unknown keys are errors)."""
    if path is None:
        return {}, {}
    unknown_tables = set(data) - {"agent", "stripe"}
    if unknown_tables:
        raise ValueError(f"{path}: unknown table(s) {sorted(unknown_tables)}: expected [agent] and [stripe]")
    agent, stripe = dict(data.get("agent", {})), dict(data.get("stripe", {}))
    bad = set(agent) - _AGENT_KEYS
    if bad:
        raise ValueError(f"{path}: unknown key(s) in [agent]: {sorted(bad)}; expected {sorted(_AGENT_KEYS)}")
    for key, (lo, hi) in AGENT_RANGES.items():
        if key in agent:
            try:
                check_range(f"[agent] {key}", agent[key], lo, hi)
            except ValueError as exc:
                raise ValueError(f"{path}: {exc}") from None
    if "scanners" in agent and (not isinstance(agent["scanners"], list)
                                or not set(agent["scanners"]) <= {"rear", "front"} or not agent["scanners"]):
        raise ValueError(f"{path}: [agent] scanners: expected a non-empty list of 'rear' and 'front', "
                         f"got {agent['scanners']!r}")
    stripe_fields = {f.name for f in fields(StripeConfig)}
    bad = set(stripe) - stripe_fields
    if bad:
        raise ValueError(f"{path}: unknown key(s) in [stripe]: {sorted(bad)}; expected {sorted(stripe_fields)}")
    return agent, stripe


def settings_from(args: argparse.Namespace, carried: tuple[str, ...]) -> AgentSettings:
    """Merge agent.toml and the flags (flags win)."""
    path, tables = split_config(args)
    agent, stripe = load_agent_config(path, tables)
    settle_s = (args.settle_ms if args.settle_ms is not None else agent.get("settle_ms", 50.0)) / 1e3
    sweep_text = args.sweep or agent.get("sweep")
    plan = SweepPlan.parse(sweep_text, settle_s) if sweep_text else replace(SweepPlan(), settle_s=settle_s)
    if args.scanner == "both":
        scanners: tuple[str, ...] = ("rear", "front")
    elif args.scanner:
        scanners = (args.scanner,)
    elif "scanners" in agent:
        scanners = tuple(agent["scanners"])
    else:
        scanners = carried
    spool_mb = args.spool_max_mb if args.spool_max_mb is not None else agent.get("spool_max_mb", 64.0)
    check_range("--spool-max-mb", spool_mb, *AGENT_RANGES["spool_max_mb"])
    return AgentSettings(
        robot_id=keys.check_name(args.robot, "robot id"),
        fleet=keys.check_name(args.fleet or agent.get("fleet", "default"), "fleet"),
        scanners=scanners,
        sweep=plan,
        spool_dir=_spool_dir(args.spool_dir, agent.get("spool_dir"), path),
        spool_max_bytes=int(spool_mb * 1024 * 1024),
        status_period_s=float(agent.get("status_period_s", 1.0)),
        resend_keep=int(agent.get("resend_keep", 1024)),
        reoffer_s=float(agent.get("reoffer_s", 5.0)),
        ack_wait_s=float(agent.get("ack_wait_s", 30.0)),
        flush_frames=int(agent.get("flush_frames", 1)),
        unmatched_warn_s=float(agent.get("unmatched_warn_s", 10.0)),
        site=_site(getattr(args, "site", None), agent.get("site"), path),
        laser_power_mw=agent.get("laser_power_mw"),
        stripe=StripeConfig(**stripe),
        **{k: agent[k] for k in ("camera_width_px", "camera_height_px", "camera_exposure", "camera_gain",
                                 "exposure_max_us", "exposure_max_gain") if k in agent},
        exposure_control=_check_bool("[agent] exposure_control", agent.get("exposure_control", False)),
        exposure_short_flush=_check_bool("[agent] exposure_short_flush", agent.get("exposure_short_flush", True)),
        off_both_sides=_check_bool("[agent] off_both_sides", agent.get("off_both_sides", True)),
        laser_slot=_laser_slot(agent.get("laser_slot")),
        slot_frames=int(agent.get("slot_frames", 4)),
    )


def _spool_dir(flag: Path | None, configured: object, config_path: Path | None) -> Path:
    """``--spool-dir``, else ``[agent] spool_dir`` (relative to the agent.toml's folder), else the default."""
    if flag is not None:
        return Path(flag)
    if configured is None:
        return default_spool_dir()
    if not isinstance(configured, str) or not configured:
        raise ValueError(f"{config_path}: [agent] spool_dir: expected a folder path, got {configured!r}")
    folder = Path(configured).expanduser()
    return folder if folder.is_absolute() or config_path is None else Path(config_path).parent / folder


def _site(flag: Path | None, configured: object, config_path: Path | None) -> Site | None:
    """``--site``, else ``[agent] site`` (relative to the agent.toml's folder), read; None without either."""
    if flag is not None:
        return load_site(flag)
    if configured is None:
        return None
    if not isinstance(configured, str) or not configured:
        raise ValueError(f"{config_path}: [agent] site: expected a site file's path, got {configured!r}")
    file = Path(configured).expanduser()
    return load_site(file if file.is_absolute() or config_path is None else Path(config_path).parent / file)


def _laser_slot(value: object) -> tuple[int, int] | None:
    """``[agent] laser_slot = [SLOT, SLOTS]`` checked (None when absent)."""
    if value is None:
        return None
    if (not isinstance(value, list) or len(value) != 2 or not all(isinstance(v, int) for v in value)
            or not 0 <= value[0] < value[1] <= 64):
        raise ValueError(f"[agent] laser_slot: expected [SLOT, SLOTS] with 0 <= SLOT < SLOTS <= 64, got {value!r}")
    return int(value[0]), int(value[1])


def _check_bool(name: str, value: object) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{name}: expected true or false, got {value!r}")
    return value
