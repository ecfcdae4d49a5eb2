"""``triscan-agent``: the robot node.

It captures laser-ON / laser-OFF frame pairs, extracts the line, sweeps the rear scanner with
the bending joint (the front scanner gives single shots), turns every pair into a
:class:`~triscan.protocol.Profile` in ``base_link`` and publishes it on Zenoh; it declares a
liveliness token, publishes :class:`~triscan.protocol.RobotStatus` at 1 Hz and answers command
queryables under ``triscan/<fleet>/robot/<robot>/cmd/``:

=====================  ==========================================  ============================
key (after ``cmd/``)   parameters                                  reply (JSON)
=====================  ==========================================  ============================
``sweep/start``        ``sweep=FROM:TO:STEP`` (deg), ``scanner=``  ``{"queued": true, ...}``
``sweep/stop``                                                     ``{"stopping": true}``
``shot``               ``scanner=``                                ``{"queued": true}``
``laser``              ``scanner=``, ``power_mw=``                 ``{"power_mw": ...}``
``drive``              ``v_m_s=``, ``omega_rad_s=`` (0, 0 = stop)  ``{"ok": true}``
``goto``               ``x_m=``, ``y_m=`` in odom, ``yaw_rad=`` or  ``{"queued": true, "goal"}``
                       ``yaw_deg=`` (optional), ``speed_m_s=``
``stop``                                                           ``{"stopped": true}``
``status``                                                         the RobotStatus fields, and
                                                                   ``motion`` (the goto's state)
=====================  ==========================================  ============================

``goto`` drives to a pose in the agent's ``odom`` frame — the frame of every Profile's pose
(:mod:`triscan.agent.motion`: turn, drive, turn; it ends ``arrived``, or ``bumped`` / ``fell`` on
the firmware's BUMP / FALL fault, or ``timeout``); a new goto, ``drive`` or ``stop`` replaces it.
``stop`` halts the tracks and the sweep at once. Sweeps run while it drives: each Profile carries
the odometry pose read right after its frame pair.

Nothing scanned is lost: while no subscriber matches the profile key, profiles go to a
bounded on-disk spool, sent in order once one appears (:mod:`triscan.agent.outbox`).

The MCU link retries every command (:class:`~triscan.agent.mcu.SerialMcuLink`); when the
firmware restarts under it (the link counts the BOOT notice in ``counters.resets``) the node
re-applies what the firmware forgot — laser powers and states, the joint target — and captures
the interrupted frame pair again, so a reset costs time, never a wrong or missing profile.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import queue
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np

from triscan.agent.camera import CameraError, CameraSource, Exposure, Frame, OpenCvCamera
from triscan.agent.exposure import ExposureController, ExposureSettings, pair_levels
from triscan.agent.hardware import PluginError, SimulatedRobot, load_sim_factory
from triscan.agent.kinematics import RobotBody, cam2base
from triscan.agent.link import RobotLink
from triscan.agent.mcu import LinkError, LinkTimeout, McuLink, SerialMcuLink
from triscan.agent.mcu_protocol import Fault
from triscan.agent.measure import points_from_stripe
from triscan.agent.motion import Goal, GotoSettings, control, time_limit_s
from triscan.agent.optics import CameraModel, LaserPlane, ScannerGeometry
from triscan.agent.spool import default_spool_dir
from triscan.agent.stripe import Stripe, StripeConfig, StripeTracker
from triscan.agent.sweep import SweepPlan
from triscan.protocol import Pose, Profile, RobotStatus, SweepDone, encode, keys
from triscan.protocol.errors import TriscanError
from triscan.protocol.settings_file import check_range, split_config
from triscan.protocol.site import Site, load_site

log = logging.getLogger(__name__)

#: the joint's settling is awaited in slices this long, so a firmware reset is noticed, s
_JOINT_WAIT_SLICE_S = 0.25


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
        exposure control; False (the default for now: with it on, the arena demo's gateway
        comes out 127 mm wide instead of 150 mm, not yet understood): the exposure stays as set
        at start. Profiles carry the exposure either way.
    exposure_max_us : float or None
        Longest exposure the control may choose, µs (None: 4 frames at 30 frames/s, 133 333 µs;
        one frame, 33 333 µs, keeps every frame one period and the sweep as long as without).
    exposure_max_gain : float or None
        Largest analog gain the control may choose (None: 2).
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
    unmatched_warn_s: float = 10.0
    site: Site | None = None
    off_both_sides: bool = True

    def exposure_settings(self) -> ExposureSettings:
        """The exposure control's settings with this agent's limits."""
        base = ExposureSettings()
        return replace(base, max_us=base.max_us if self.exposure_max_us is None else float(self.exposure_max_us),
                       max_gain=base.max_gain if self.exposure_max_gain is None else float(self.exposure_max_gain))


@dataclass
class ScanHead:
    """One scanner of the robot: its camera and the model that turns pixels into points."""

    scanner: str
    camera: CameraSource
    geometry: ScannerGeometry
    camera_model: CameraModel
    plane_cam: LaserPlane
    joint_offset_rad: float = 0.0
    calibration_id: str = "nominal"
    #: the calibration, when one refines this scanner (its hinge offset moves the joint's axis)
    calibration: Any = None

    def cam2base(self, joint_rad: float, body: RobotBody) -> np.ndarray:
        """Camera optical frame to base_link (4, 4) at the true joint angle, calibration applied."""
        if self.calibration is not None:
            return np.asarray(self.calibration.cam2base(joint_rad + self.joint_offset_rad if self.scanner == "rear"
                                                        else 0.0, body))
        return cam2base(self.geometry, joint_rad, body)


@dataclass
class Counters:
    """Counters for RobotStatus."""

    frames: int = 0
    frames_dropped: int = 0
    profiles: int = 0
    sweeps: int = 0
    capture_errors: int = 0
    mcu_resets: int = 0
    recaptures: int = 0
    #: exposure changes asked of the cameras, frames flushed beyond ``flush_frames`` to wait for
    #: them, and pairs taken again because their two frames had different exposures
    exposure_changes: int = 0
    exposure_wait_frames: int = 0
    exposure_recaptures: int = 0
    #: pairs whose line was found in the band around the tracked line, pairs searched in full
    #: although a track existed, and columns where two lines competed (no point there)
    stripe_tracked: int = 0
    stripe_full: int = 0
    competing_columns: int = 0
    pair_times: deque[float] = field(default_factory=lambda: deque(maxlen=64))
    #: OFF frame captured → profile handed to Zenoh (or the spool), s
    publish_latency_s: deque[float] = field(default_factory=lambda: deque(maxlen=4096))
    last_errors: deque[str] = field(default_factory=lambda: deque(maxlen=5))


# ----------------------------------------------------------------------------- the pure part


def profile_arrays(
    stripe: Stripe, head: ScanHead, joint_rad: float, body: RobotBody, cam2base: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points in base_link (N, 3) float32, intensity (N,) uint8 and quality (N,) uint8 of a stripe.

    Quality is 255 for a clean sub-pixel centre, lower for saturated peaks (the centre is
    biased where the sensor clipped) and for widths far from the median. ``cam2base`` (4, 4) is
    ``head.cam2base(joint_rad, body)`` when the caller has it already.
    """
    T = head.cam2base(joint_rad, body) if cam2base is None else cam2base
    index, _, P_base = points_from_stripe(stripe, head.camera_model, head.plane_cam, T)
    peak = np.asarray(stripe.peak, dtype=np.float64)[index]
    intensity = np.clip(np.nan_to_num(peak), 0, 255).astype(np.uint8)
    quality = np.full(len(index), 255, dtype=np.uint8)
    quality[np.asarray(stripe.saturated, dtype=bool)[index]] = 128
    width = np.asarray(stripe.width_px, dtype=np.float64)[index]
    if len(width) and np.isfinite(width).any():
        med = float(np.nanmedian(width))
        odd = np.isfinite(width) & (np.abs(width - med) > max(2.0, 0.75 * med))
        quality[odd] = np.minimum(quality[odd], 96)
    return P_base.astype(np.float32), intensity, quality


def ray_origins(
    head: ScanHead, joint_rad: float, body: RobotBody, cam2base: np.ndarray | None = None
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Where a Profile's rays start: the camera's optical centre and the laser's exit, base_link, m.

    Parameters
    ----------
    head : ScanHead
        The scanner (its calibration applies, as for the points).
    joint_rad : float
        The true joint angle, radians (0 for the front scanner).
    body : RobotBody
    cam2base : numpy.ndarray, shape (4, 4), optional
        ``head.cam2base(joint_rad, body)`` when the caller has it already (the transform
        :func:`profile_arrays` places the points with).

    Returns
    -------
    camera_origin_m, laser_origin_m : tuple of 3 float
        The camera origin is the translation of cam2base. The laser origin is the nominal laser
        exit (``head.geometry.laser_origin_cam``) moved to the closest point of the laser plane
        the points were triangulated with (``head.plane_cam``; the nominal exit lies on the
        nominal plane already), then mapped by cam2base; it moves with the joint as the points do.
    """
    T = head.cam2base(joint_rad, body) if cam2base is None else np.asarray(cam2base, dtype=np.float64)
    plane = head.plane_cam
    o = np.asarray(head.geometry.laser_origin_cam, dtype=np.float64)
    o = o - (float(plane.normal @ o) - plane.offset_m) * plane.normal
    c = T[:3, 3]
    laser = T[:3, :3] @ o + c
    return (float(c[0]), float(c[1]), float(c[2])), (float(laser[0]), float(laser[1]), float(laser[2]))


def covariance6(cov3: tuple[float, ...]) -> np.ndarray:
    """The 6x6 pose covariance (x, y, z, yaw, pitch, roll) from odometry's 3x3 (x, y, yaw)."""
    c3 = np.asarray(cov3, dtype=np.float64).reshape(3, 3)
    c6 = np.zeros((6, 6))
    idx = [0, 1, 3]
    c6[np.ix_(idx, idx)] = c3
    return c6


def wrap_angle(a: float) -> float:
    """Angle in [-π, π]."""
    return math.atan2(math.sin(a), math.cos(a))


# ----------------------------------------------------------------------------- the node


class Agent:
    """The robot node: owns the MCU link, the scan heads, the Zenoh session and the outbox."""

    def __init__(
        self,
        settings: AgentSettings,
        session: Any,
        mcu: McuLink,
        heads: dict[str, ScanHead],
        body: RobotBody | None = None,
        *,
        endpoint: str = "",
    ) -> None:
        import zenoh

        from triscan.protocol.session import declare_alive

        self.settings = settings
        self.session = session
        self.mcu = mcu
        self.heads = heads
        self.body = body or RobotBody()
        self.boot_id = int.from_bytes(os.urandom(8), "little") >> 1
        self.counters = Counters()
        self._seq = 0
        self._sweep_id = 0
        self._jobs: queue.Queue[tuple[str, dict[str, str]]] = queue.Queue()
        self._stop = threading.Event()
        self._abort_sweep = threading.Event()
        self._laser_state: dict[str, bool] = dict.fromkeys(heads, False)
        self._laser_power_mw: dict[str, float] = {}
        if settings.laser_power_mw is not None:
            self._laser_power_mw = dict.fromkeys(heads, float(settings.laser_power_mw))
        self._joint_rad = 0.0
        self._joint_target_rad: float | None = None
        self._mcu_lock = threading.RLock()
        self._resets_seen = mcu.counters.resets
        self._reset_epoch = 0
        self._odom_offset = (0.0, 0.0, 0.0)  # keeps the pose continuous across MCU resets
        self._last_pose: tuple[float, float, float] | None = None
        self._captured_at = 0.0
        #: per scanner: the exposure control (cameras with exposure control only), the last pair's exposure
        self._exposure_ctl: dict[str, ExposureController] = {}
        self._trackers: dict[str, StripeTracker] = {}
        self._tracked_exposure: dict[str, object] = {}
        self._pair_exposure: dict[str, Exposure | None] = {}
        if settings.exposure_control:
            for name, head in heads.items():
                start = getattr(head.camera, "exposure", None)
                if isinstance(start, Exposure):
                    self._exposure_ctl[name] = ExposureController(settings.exposure_settings(), start)
        s = settings
        spool_dir = Path(s.spool_dir) / s.robot_id
        self.link = RobotLink(session, s.fleet, s.robot_id, self.boot_id, spool_dir,
                              spool_max_bytes=s.spool_max_bytes, resend_keep=s.resend_keep, reoffer_s=s.reoffer_s,
                              site=s.site)
        self.router = self.link.router
        self.outbox = self.link.outbox
        self._profile_key = self.link.profile_key
        self._status_pub = session.declare_publisher(keys.status_key(s.fleet, s.robot_id))
        self._queryable = session.declare_queryable(keys.cmd_key(s.fleet, s.robot_id), self._on_query)
        # the liveliness token last: whoever sees the robot alive can command it at once
        self._token = declare_alive(session, s.fleet, s.robot_id)
        self._zenoh = zenoh
        self._status_thread = threading.Thread(target=self._status_loop, name="status", daemon=True)
        self._status_thread.start()
        #: where the session looks for the fleet (for the "nobody listens" warning)
        self.endpoint = endpoint or "the Zenoh config's endpoints"
        self.unmatched_warnings = 0
        self._match_thread = threading.Thread(target=self._match_loop, name="matching", daemon=True)
        self._match_thread.start()
        self._goto = GotoSettings()
        self._goal: Goal | None = None
        self._driving = False  # a drive command set the tracks moving
        self._goal_id = 0
        self._motion: dict[str, Any] = {"state": "idle", "goal": None, "goal_id": 0}
        self._motion_wake = threading.Event()
        self._motion_thread = threading.Thread(target=self._motion_loop, name="motion", daemon=True)
        self._motion_thread.start()
        log.info("agent %s (fleet %s, boot %x) up: scanners %s", s.robot_id, s.fleet, self.boot_id,
                 ", ".join(heads))

    # -- publishing

    def _listening(self) -> bool:
        return self.link.listening()

    # -- the MCU, with recovery from firmware resets

    def _mcu_call(self, fn: Any, *args: Any) -> Any:
        """Call ``fn(*args)`` on the link; after a firmware reset, re-apply state (and retry once)."""
        with self._mcu_lock:
            for attempt in range(2):
                try:
                    result = fn(*args)
                except LinkError:
                    if attempt or not self._check_reset():
                        raise
                    continue
                self._check_reset()
                return result
        raise AssertionError("unreachable")  # pragma: no cover

    def _check_reset(self) -> bool:
        """Re-apply the state a restarted firmware forgot; True if it had restarted."""
        resets = self.mcu.counters.resets
        if resets == self._resets_seen:
            return False
        while resets != self._resets_seen:
            self.counters.mcu_resets += resets - self._resets_seen
            self._resets_seen = resets
            self._reset_epoch += 1
            boot = getattr(self.mcu, "last_boot", None)
            self._error(f"MCU restarted ({getattr(getattr(boot, 'reason', None), 'name', 'unknown reason')}): "
                        "re-applying laser and joint state")
            with self._mcu_lock:
                for scanner, power in self._laser_power_mw.items():
                    self.mcu.set_laser(scanner, self._laser_state.get(scanner, False), power)
                for scanner, on in self._laser_state.items():
                    if scanner not in self._laser_power_mw:
                        self.mcu.set_laser(scanner, on)
                if self._joint_target_rad is not None:
                    self.mcu.set_joint(self._joint_target_rad)
                if self._last_pose is not None:
                    self._rebase_odometry(self.mcu.read_odometry())
            resets = self.mcu.counters.resets
        return True

    def _rebase_odometry(self, odo: Any) -> None:
        """Choose the offset so the first pose after a reset equals the last one before it."""
        assert self._last_pose is not None
        x0, y0, yaw0 = self._last_pose
        c, s = math.cos(yaw0 - odo.yaw_rad), math.sin(yaw0 - odo.yaw_rad)
        self._odom_offset = (x0 - (c * odo.x_m - s * odo.y_m), y0 - (s * odo.x_m + c * odo.y_m),
                             yaw0 - odo.yaw_rad)

    def _pose(self, odo: Any) -> tuple[float, float, float]:
        """Odometry in the agent's continuous odom frame (offset ∘ firmware odometry)."""
        ox, oy, oyaw = self._odom_offset
        c, s = math.cos(oyaw), math.sin(oyaw)
        pose = (ox + c * odo.x_m - s * odo.y_m, oy + s * odo.x_m + c * odo.y_m, wrap_angle(oyaw + odo.yaw_rad))
        self._last_pose = pose
        return pose

    def _tracks_turning(self) -> bool:
        """Whether the agent has the tracks moving (a ``drive`` not stopped, or a goto on its way)."""
        return self._driving or self._goal is not None

    def _read_odometry(self) -> tuple[int, Any]:
        """READ_ODOMETRY and when it was read (the middle of the round trip, host monotonic ns)."""
        t0 = time.monotonic_ns()
        odo = self._mcu_call(self.mcu.read_odometry)
        return (t0 + time.monotonic_ns()) // 2, odo

    def _pose_at(self, t_ns: int, before: tuple[int, Any] | None, after: tuple[int, Any]) -> tuple[float, float, float]:
        """The odom pose at ``t_ns`` (host monotonic): ``after``'s, or, read on both sides of it while
        driving, the two interpolated to it (a frame pair takes 2–3 frame periods: at 50 mm/s the
        pose read after it is 3–5 mm past where the ON frame was exposed; docs/agent.md)."""
        if before is None:
            return self._pose(after[1])
        (ta, a), (tb, b) = before, after
        pa = self._pose(a)
        pb = self._pose(b)  # the last pose stays the latest (resets rebase on it)
        f = 1.0 if tb <= ta else min(1.0, max(0.0, (t_ns - ta) / (tb - ta)))
        return (pa[0] + f * (pb[0] - pa[0]), pa[1] + f * (pb[1] - pa[1]),
                wrap_angle(pa[2] + f * wrap_angle(pb[2] - pa[2])))

    def _move_joint(self, target_rad: float, settle_s: float, timeout_s: float = 2.0) -> float:
        """Move the joint and wait until it settled; returns the encoder reading, rad.

        The wait runs in slices of :data:`_JOINT_WAIT_SLICE_S` so that a firmware reset (the
        joint then holds where it was) is noticed and the target re-commanded within a slice.
        """
        self._joint_target_rad = target_rad
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            try:
                measured: float = self._mcu_call(self.mcu.move_joint, target_rad, settle_s,
                                                 max(0.01, min(_JOINT_WAIT_SLICE_S, remaining)))
                return measured
            except LinkTimeout as exc:
                if exc.command != "MOVE_JOINT" or time.monotonic() >= deadline:
                    raise

    # -- capture

    def _laser(self, scanner: str, on: bool) -> None:
        self._laser_state[scanner] = on
        power = self._laser_power_mw.get(scanner)
        if power is None:
            self._mcu_call(self.mcu.set_laser, scanner, on)
        else:
            self._mcu_call(self.mcu.set_laser, scanner, on, power)

    def _apply_exposure(self, head: ScanHead) -> int:
        """Set the exposure the control chose for this pair; returns the frames to flush after laser ON."""
        flush = self.settings.flush_frames
        ctl = self._exposure_ctl.get(head.scanner)
        cam = head.camera
        if ctl is None or cam.exposure == ctl.current:
            return flush
        ctl.current = cam.set_exposure(ctl.current)
        self.counters.exposure_changes += 1
        wait = max(0, cam.exposure_latency_frames - flush)  # the flush after laser ON hides the latency
        self.counters.exposure_wait_frames += wait
        return flush + wait

    def capture_pair(self, head: ScanHead) -> tuple[np.ndarray, np.ndarray, int, int]:
        """Grab a laser-ON and a laser-OFF frame; returns (on, off, capture time ns of ON (wall clock),
        the ON frame's time on the camera's monotonic clock, ns).

        With exposure control the exposure chosen for the pair is set first; a pair whose two
        frames came with different exposures (a camera later than it says) is taken again.
        """
        cam = head.camera
        both = self.settings.off_both_sides and self._tracks_turning()
        for attempt in range(3):
            flush_on = self._apply_exposure(head)
            off_before = None
            if both:  # the laser is off (the last pair switched it off and flushed): one frame of it
                if self._laser_state.get(head.scanner, False):
                    self._laser(head.scanner, False)
                    cam.flush(self.settings.flush_frames)
                off_before = cam.grab()
            self._laser(head.scanner, True)
            cam.flush(flush_on)
            on = cam.grab()
            t_on_ns = time.time_ns()
            self._laser(head.scanner, False)
            cam.flush(self.settings.flush_frames)
            off = cam.grab()
            gap = off.index - on.index - 1 - self.settings.flush_frames
            if gap > 0:
                self.counters.frames_dropped += gap
            self.counters.frames += 2 + flush_on + self.settings.flush_frames + (off_before is not None)
            same = on.exposure == off.exposure and (off_before is None or off_before.exposure == on.exposure)
            if same or attempt == 2:
                if off_before is not None and off_before.image.shape == off.image.shape:
                    off = replace(off, image=np.maximum(off_before.image, off.image))
                break
            self.counters.exposure_recaptures += 1
            log.warning("frame pair with two exposures (%s, %s): capturing it again", on.exposure, off.exposure)
        self._pair_exposure[head.scanner] = self._frame_exposure(head, on)
        self._captured_at = time.perf_counter()
        return on.image, off.image, t_on_ns, on.t_ns

    def _frame_exposure(self, head: ScanHead, frame: Frame) -> Exposure | None:
        """What the ON frame was exposed with: the frame's word, else the camera's setting (if controllable)."""
        if isinstance(frame.exposure, Exposure):
            return frame.exposure
        setting = getattr(head.camera, "exposure", None)
        return setting if isinstance(setting, Exposure) else None

    def _feed_exposure(self, head: ScanHead, on: np.ndarray, off: np.ndarray, stripe: Stripe) -> None:
        """Tell the exposure control what this pair showed (it chooses the next pair's exposure)."""
        ctl = self._exposure_ctl.get(head.scanner)
        if ctl is not None:
            ctl.update(pair_levels(on, off, stripe.centers, stripe.peak, stripe.threshold,
                                   ctl.settings.ambient_quantile))

    def _tracker(self, scanner: str) -> StripeTracker:
        """The scanner's line tracker (one per scanner; a sweep starts it afresh)."""
        tracker = self._trackers.get(scanner)
        if tracker is None:
            tracker = self._trackers[scanner] = StripeTracker(self.settings.stripe)
        return tracker

    def capture_profile(self, head: ScanHead, joint_rad: float, sweep_id: int) -> Profile:
        """One frame pair → one Profile at the measured joint angle and odometry pose, with its ray origins.

        A pair during which the MCU restarted (its lasers went off) is captured again, after
        the state was re-applied.
        """
        t0 = time.perf_counter()
        for attempt in range(3):
            epoch = self._reset_epoch
            before = self._read_odometry() if self._tracks_turning() else None
            on, off, t_ns, on_mono_ns = self.capture_pair(head)
            after = self._read_odometry()
            odo = after[1]
            if epoch == self._reset_epoch:
                break
            self.counters.recaptures += 1
            log.warning("the MCU restarted during a frame pair: capturing it again (attempt %d)", attempt + 2)
            if head.scanner == "rear" and self._joint_target_rad is not None:
                self._move_joint(self._joint_target_rad, self.settings.sweep.settle_s)
        x_m, y_m, yaw_rad = self._pose_at(on_mono_ns, before, after)
        exposure = self._pair_exposure.get(head.scanner)
        tracker = self._tracker(head.scanner)
        if exposure != self._tracked_exposure.get(head.scanner):  # a new exposure: a new noise level
            tracker.forget_noise()
            self._tracked_exposure[head.scanner] = exposure
        stripe = tracker.extract(on, off)
        self.counters.competing_columns += stripe.n_competing
        self._feed_exposure(head, on, off, stripe)
        joint_rad = self.body.clip_joint(joint_rad)  # a reading at the stop may be a hair past it
        T = head.cam2base(joint_rad, self.body)
        points, intensity, quality = profile_arrays(stripe, head, joint_rad, self.body, T)
        camera_origin, laser_origin = ray_origins(head, joint_rad, self.body, T)
        profile = Profile(
            robot_id=self.settings.robot_id,
            boot_id=self.boot_id,
            seq=self._seq,
            sweep_id=sweep_id,
            capture_time_ns=t_ns,
            joint_rad=joint_rad,
            scanner=head.scanner,
            points=points,
            intensity=intensity,
            quality=quality,
            pose=Pose(x_m=x_m, y_m=y_m, yaw_rad=yaw_rad),
            pose_covariance=covariance6(odo.covariance),
            calibration_id=head.calibration_id,
            camera_origin_m=camera_origin,
            laser_origin_m=laser_origin,
            exposure_us=None if exposure is None else exposure.exposure_us,
            gain=None if exposure is None else exposure.gain,
        )
        self._seq += 1
        self.counters.pair_times.append(time.perf_counter() - t0)
        return profile

    def publish_profile(self, profile: Profile) -> None:
        """Hand a Profile to the outbox (published now, or spooled while nobody listens)."""
        self.link.publish_profile(profile)
        self.counters.profiles += 1
        if self._captured_at:
            self.counters.publish_latency_s.append(time.perf_counter() - self._captured_at)

    def run_sweep(self, scanner: str, plan: SweepPlan | None = None) -> SweepDone:
        """Sweep ``scanner`` (rear: the joint plan; front: a single shot), publishing as captured."""
        head = self.heads[scanner]
        plan = plan or self.settings.sweep
        angles = plan.angles_rad(self.body) if scanner == "rear" else np.array([0.0])
        self._sweep_id += 1
        sweep_id = self._sweep_id
        first_seq, n_points, n = self._seq, 0, 0
        start_ns, t0 = time.time_ns(), time.monotonic()
        dropped0 = self.counters.frames_dropped
        joint_start = joint_end = 0.0
        self._abort_sweep.clear()
        tracker = self._tracker(scanner)
        tracker.reset()  # the line of the last sweep says nothing of this one's first pair
        tracked0, fallbacks0 = tracker.tracked, tracker.fallbacks + tracker.refreshes
        ctl = self._exposure_ctl.get(scanner)
        if ctl is not None and scanner == "rear":  # a sweep starts near: a full frame at unity gain
            ctl.reset(Exposure(ctl.settings.free_signal, 1.0))
        log.info("sweep %d on %s: %s (%d steps)", sweep_id, scanner,
                 plan if scanner == "rear" else "single shot", len(angles))
        for i, q in enumerate(angles):
            if self._stop.is_set() or self._abort_sweep.is_set():
                log.info("sweep %d stopped after %d of %d steps", sweep_id, i, len(angles))
                break
            if scanner == "rear":
                measured = self._move_joint(float(q) + head.joint_offset_rad, plan.settle_s)
                joint = measured - head.joint_offset_rad
                self._joint_rad = joint
            else:
                joint = 0.0
            if i == 0:
                joint_start = joint
            joint_end = joint
            try:
                profile = self.capture_profile(head, float(np.clip(joint, self.body.joint_min_rad,
                                                                    self.body.joint_max_rad)), sweep_id)
            except CameraError as exc:
                self._error(f"capture failed at step {i}: {exc}")
                raise
            self.publish_profile(profile)
            n += 1
            n_points += profile.n_points
            if (i + 1) % 10 == 0 or i + 1 == len(angles):
                log.info("sweep %d: %d/%d profiles (%d points)", sweep_id, i + 1, len(angles), n_points)
        self.counters.stripe_tracked += tracker.tracked - tracked0
        self.counters.stripe_full += tracker.fallbacks + tracker.refreshes - fallbacks0
        done = SweepDone(
            robot_id=self.settings.robot_id, boot_id=self.boot_id, sweep_id=sweep_id,
            scanner=scanner,
            first_seq=first_seq, last_seq=max(first_seq, self._seq - 1), profiles=n, points=n_points,
            frames_dropped=self.counters.frames_dropped - dropped0, start_time_ns=start_ns,
            duration_s=time.monotonic() - t0, joint_start_rad=joint_start, joint_end_rad=joint_end,
        )
        self.publish_sweep_done(done)
        return done

    def publish_sweep_done(self, done: SweepDone) -> None:
        """Hand a SweepDone to the outbox (to every region of a site: each accounts for its sequence numbers)."""
        self.link.publish_sweep(done)
        self.counters.sweeps += 1

    def park(self) -> None:
        """Laser off and joint to zero (best effort: errors are logged)."""
        for scanner in self.heads:
            try:
                self._laser(scanner, False)
            except (LinkError, OSError) as exc:
                log.warning("could not switch the %s laser off: %s", scanner, exc)
        if "rear" in self.heads:
            try:
                self._move_joint(self.heads["rear"].joint_offset_rad, 0.0)
                self._joint_rad = 0.0
            except (LinkError, OSError) as exc:
                log.warning("could not park the joint: %s", exc)

    # -- status and commands

    def status(self) -> RobotStatus:
        times = list(self.counters.pair_times)
        rate = len(times) / sum(times) if times and sum(times) > 0 else 0.0
        battery_v, temperature_c = 0.0, 25.0
        try:
            st = self._mcu_call(self.mcu.read_status)
            battery_v, temperature_c = st.battery_v, st.temperature_c
        except (LinkError, OSError) as exc:
            self._error(f"status read failed: {exc}")
        errors = tuple(self.counters.last_errors)
        link = self.link_summary()
        if link:
            errors = (*errors, link)
        return RobotStatus(
            robot_id=self.settings.robot_id, boot_id=self.boot_id, time_ns=time.time_ns(),
            frame_rate_hz=rate, frames_dropped=self.counters.frames_dropped,
            profiles_sent=self.counters.profiles, laser_on=any(self._laser_state.values()),
            joint_rad=float(np.clip(self._joint_rad, -math.pi / 2, math.pi / 2)),
            battery_v=max(0.0, battery_v), battery_fraction=float(np.clip((battery_v - 6.0) / 2.4, 0, 1)),
            temperature_c=temperature_c, last_errors=errors,
        )

    def link_counters(self) -> dict[str, int]:
        """The MCU link's counters (retries, timeouts, crc_errors, resyncs, resets ...) and the spool's."""
        c = self.mcu.counters
        out = {f.name: int(getattr(c, f.name)) for f in fields(c)}
        sp = self.outbox.spool.stats
        out.update(spool_entries=len(self.outbox.spool), spool_dropped_oldest=sp.dropped_oldest,
                   spool_dropped_unwritable=sp.dropped_unwritable, spool_write_errors=sp.write_errors,
                   recaptures=self.counters.recaptures)
        return out

    def link_summary(self) -> str:
        """``"link PORT: retries 2, timeouts 2, crc_errors 1, resyncs 3, resets 1, ..."``, or ``""`` if clean.

        RobotStatus has no fields for link health, so it travels as the last ``last_errors`` entry.
        """
        c = self.link_counters()
        shown = ("retries", "timeouts", "nacks", "crc_errors", "resyncs", "bytes_skipped", "stale_replies",
                 "resets", "spool_dropped_oldest", "spool_dropped_unwritable", "spool_write_errors")
        if not any(c[k] for k in shown):
            return ""
        port = getattr(self.mcu, "port", "mcu")
        return f"link {port}: " + ", ".join(f"{k} {c[k]}" for k in shown)

    def _error(self, text: str) -> None:
        log.error("%s", text)
        self.counters.capture_errors += 1
        self.counters.last_errors.append(text[:500])

    def _match_loop(self) -> None:
        """Warn once per episode when no subscriber has matched the Profiles for ``unmatched_warn_s``."""
        limit = self.settings.unmatched_warn_s
        since = time.monotonic()
        warned = False
        while not self._stop.wait(min(1.0, limit / 4)):
            if self._listening():
                if warned:
                    log.info("a subscriber matches the Profiles on %s again", self._profile_key)
                since, warned = time.monotonic(), False
                continue
            if not warned and time.monotonic() - since >= limit:
                warned = True
                self.unmatched_warnings += 1
                log.warning("no subscriber has matched the Profiles on %s for %.0f s (fleet %r, Zenoh via %s): "
                            "is the fusion service running with fleet %r and reachable there? Profiles wait in "
                            "the spool %s", self._profile_key, limit, self.settings.fleet, self.endpoint,
                            self.settings.fleet, self.outbox.spool.directory)

    def _status_loop(self) -> None:
        while not self._stop.wait(self.settings.status_period_s):
            try:
                self._status_pub.put(encode(self.status()))
            except Exception as exc:
                log.warning("status not published: %s", exc)

    def _on_query(self, query: Any) -> None:
        key = str(query.key_expr)
        prefix = keys.cmd_key(self.settings.fleet, self.settings.robot_id)[: -len("**")]
        command = key[len(prefix):].strip("/") if key.startswith(prefix) else key
        params = {str(k): str(v) for k, v in dict(query.parameters).items()}
        try:
            reply = self.command(command, params)
            query.reply(key, json.dumps(reply))
        except (ValueError, TriscanError, KeyError) as exc:
            log.warning("command %s rejected: %s", command, exc)
            query.reply_err(json.dumps({"error": str(exc)}))

    def command(self, command: str, params: dict[str, str]) -> dict[str, Any]:
        """Execute a command (from a queryable); raises ValueError for bad ones."""
        if command == "sweep/start":
            scanner = params.get("scanner", next(iter(self.heads)))
            self._check_scanner(scanner)
            plan = SweepPlan.parse(params["sweep"], self.settings.sweep.settle_s) if "sweep" in params else None
            if plan is not None:
                plan.angles_rad(self.body)
            self._jobs.put(("sweep", {"scanner": scanner, "sweep": params.get("sweep", "")}))
            return {"queued": True, "scanner": scanner, "sweep": str(plan or self.settings.sweep)}
        if command == "sweep/stop":
            self._abort_sweep.set()
            return {"stopping": True}
        if command == "shot":
            scanner = params.get("scanner", next(iter(self.heads)))
            self._check_scanner(scanner)
            self._jobs.put(("shot", {"scanner": scanner}))
            return {"queued": True, "scanner": scanner}
        if command == "laser":
            scanner = params.get("scanner", next(iter(self.heads)))
            self._check_scanner(scanner)
            power = float(params["power_mw"])
            if not (math.isfinite(power) and 0 <= power <= 5):
                raise ValueError(f"power_mw: expected 0..5 mW, got {params['power_mw']}")
            self._laser_power_mw[scanner] = power
            self._mcu_call(self.mcu.set_laser, scanner, self._laser_state.get(scanner, False), power)
            return {"scanner": scanner, "power_mw": power}
        if command == "drive":
            v, w = float(params.get("v_m_s", 0)), float(params.get("omega_rad_s", 0))
            if not (math.isfinite(v) and math.isfinite(w)):
                raise ValueError(f"drive: expected finite v_m_s and omega_rad_s, got {v}, {w}")
            self._end_goto("stopped")
            self._driving = not (v == 0 and w == 0)
            if v == 0 and w == 0:
                self._mcu_call(self.mcu.stop)
            else:
                self._mcu_call(self.mcu.drive, v, w)
            return {"ok": True, "v_m_s": v, "omega_rad_s": w}
        if command == "goto":
            return self._start_goto(Goal.parse(params), params)
        if command == "stop":
            self._abort_sweep.set()
            self._end_goto("stopped")
            self._driving = False
            self._mcu_call(self.mcu.stop)
            return {"stopped": True}
        if command == "status":
            st = self.status()
            reply = {f.name: getattr(st, f.name) if f.name != "last_errors" else list(st.last_errors)
                     for f in fields(st)}
            reply["link"] = self.link_counters()
            reply["spooled"] = len(self.outbox.spool)
            reply["resent"] = self.outbox.resent
            reply["motion"] = self.motion()
            return reply
        if command == "resend":
            return self.link.resend_command(params)
        raise ValueError(f"unknown command {command!r}: expected sweep/start, sweep/stop, shot, laser, drive, goto, "
                         "stop, status, resend")

    # -- driving to a goal (cmd/goto)

    def motion(self) -> dict[str, Any]:
        """The goto's state: ``state`` (:data:`~triscan.agent.motion.STATES`), ``goal``, ``goal_id``,
        ``pose`` (odom, when known), ``distance_m`` left, ``reason`` of how it ended."""
        with self._mcu_lock:
            return dict(self._motion)

    def _start_goto(self, goal: Goal, params: dict[str, str]) -> dict[str, Any]:
        speed = self._goto.speed_m_s
        if "speed_m_s" in params:
            speed = float(params["speed_m_s"])
            if not (math.isfinite(speed) and 0 < speed <= 0.2):
                raise ValueError(f"goto: speed_m_s: expected 0 < speed <= 0.2 m/s, got {params['speed_m_s']}")
        with self._mcu_lock:
            self._goal_id += 1
            self._goal = goal
            self._driving = False  # the goto drives now
            self._goto = replace(self._goto, speed_m_s=speed)
            self._motion = {"state": "turning", "goal": goal.as_dict(), "goal_id": self._goal_id, "reason": ""}
        self._motion_wake.set()
        log.info("goto %d: (%.3f, %.3f) m%s in odom at %.0f mm/s", self._goal_id, goal.x_m, goal.y_m,
                 "" if goal.yaw_rad is None else f", yaw {math.degrees(goal.yaw_rad):.1f} deg", speed * 1e3)
        return {"queued": True, "goal": goal.as_dict(), "goal_id": self._goal_id, "frame_id": "odom"}

    def _end_goto(self, state: str, reason: str = "") -> None:
        with self._mcu_lock:
            if self._goal is not None:
                self._goal = None
                self._motion = {**self._motion, "state": state, "reason": reason}

    def _motion_loop(self) -> None:
        """Drive to the current goal on odometry, one control step per period, until it ends."""
        started = 0.0
        limit = 0.0
        goal_id = 0
        while not self._stop.is_set():
            with self._mcu_lock:
                goal, gid = self._goal, self._goal_id
            if goal is None:
                self._motion_wake.wait(0.2)
                self._motion_wake.clear()
                continue
            try:
                odo = self._mcu_call(self.mcu.read_odometry)
                pose = self._pose(odo)
                if gid != goal_id:  # a new goal: its clock starts now
                    goal_id, started, limit = gid, time.monotonic(), time_limit_s(pose, goal, self._goto)
                faults = self._mcu_call(self.mcu.read_status).faults
                v, w, state = control(pose, goal, self._goto)
                dist = math.hypot(goal.x_m - pose[0], goal.y_m - pose[1])
                ended = ""
                if faults & Fault.FALL:
                    ended, reason = "fell", "the firmware reports FALL"
                elif faults & Fault.BUMP:
                    ended, reason = "bumped", "the firmware reports BUMP"
                elif state == "arrived":
                    ended, reason = "arrived", ""
                elif time.monotonic() - started > limit:
                    ended, reason = "timeout", f"not there after {limit:.0f} s"
                with self._mcu_lock:
                    if self._goal is not goal:
                        continue  # replaced or stopped meanwhile: the new command rules
                    self._motion.update(pose=list(pose), distance_m=dist, state=ended or state)
                    if ended:
                        self._mcu_call(self.mcu.stop)
                        self._goal = None
                        self._motion["reason"] = reason
                        log.log(logging.INFO if ended == "arrived" else logging.WARNING, "goto %d %s at (%.3f, %.3f)"
                                " m, %.1f mm from the goal%s", gid, ended, pose[0], pose[1], dist * 1e3,
                                f": {reason}" if reason else "")
                        continue
                    self._mcu_call(self.mcu.drive, v, w)
            except (LinkError, OSError) as exc:
                self._error(f"goto {gid} failed: {exc}")
                self._end_goto("failed", str(exc))
                try:
                    self._mcu_call(self.mcu.stop)
                except (LinkError, OSError):
                    pass
                continue
            self._stop.wait(self._goto.period_s)

    def _check_scanner(self, scanner: str) -> None:
        if scanner not in self.heads:
            raise ValueError(f"scanner: expected one of {sorted(self.heads)}, got {scanner!r}")

    # -- main loop

    def run(self, once: bool) -> int:
        """Serve commands; with ``once``, run one sweep of every scanner and return."""
        if once:
            for scanner in self.heads:
                if self._stop.is_set():
                    break
                self.run_sweep(scanner)
            return 0
        while not self._stop.is_set():
            try:
                job, params = self._jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                if job == "sweep":
                    plan = SweepPlan.parse(params["sweep"], self.settings.sweep.settle_s) if params["sweep"] else None
                    self.run_sweep(params["scanner"], plan)
                elif job == "shot":
                    head = self.heads[params["scanner"]]
                    self._tracker(head.scanner).reset()  # a single shot: no track to follow
                    self.publish_profile(self.capture_profile(head, self._joint_rad if head.scanner == "rear"
                                                              else 0.0, 0))
            except (LinkError, ValueError) as exc:
                self._error(f"{job} failed: {exc}")
        return 0

    def stop(self) -> None:
        self._stop.set()
        self._abort_sweep.set()

    def close(self, drain_s: float = 5.0) -> None:
        """Park, deliver what can be delivered, wait for the service's acknowledgements (up to
        ``ack_wait_s``), keep the rest on disk, undeclare everything."""
        self._stop.set()
        self._motion_thread.join(timeout=2.0)
        if self._goal is not None:
            self._end_goto("stopped", "the agent closed")
            try:
                self._mcu_call(self.mcu.stop)
            except (LinkError, OSError) as exc:
                log.warning("could not stop the tracks: %s", exc)
        self.park()
        self.link.deliver(drain_s, self.settings.ack_wait_s)
        self.link.close()
        self._status_thread.join(timeout=2.0)
        self._match_thread.join(timeout=2.0)
        for entity in (self._token, self._queryable, self._status_pub):
            try:
                entity.undeclare()
            except Exception as exc:
                log.debug("undeclare: %s", exc)


# ----------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    from triscan.protocol.cli import add_log_level, examples
    from triscan.protocol.session import add_zenoh_args

    p = argparse.ArgumentParser(prog="triscan-agent", description="The triscan robot node: captures laser "
                                "profiles, publishes them on Zenoh, answers commands.")
    p.add_argument("--robot", required=True, help="robot id (a key chunk: letters, digits, - and _)")
    p.add_argument("--fleet", default=None, help="fleet name (default: 'default')")
    p.add_argument("--scene", "--sim", dest="sim", metavar="SCENE",
                   help="simulated hardware: a scene path or a shipped scene name (--sim: the same)")
    p.add_argument("--seed", type=int, default=None, help="simulator seed (default: from the robot id)")
    p.add_argument("--serial", metavar="PORT", help="the MCU's serial port (device, pty path or pyserial URL)")
    p.add_argument("--camera", metavar="DEV", help="rear camera: device index, path, video file or GStreamer pipeline")
    p.add_argument("--camera-front", metavar="DEV", help="front camera, if the robot runs the front scanner")
    p.add_argument("--scanner", choices=["rear", "front", "both"], default=None,
                   help="which scanners to run (default: what the robot carries, else rear)")
    p.add_argument("--calibration", type=Path, metavar="FILE", help="calibration TOML from triscan-calibrate")
    p.add_argument("--sweep", metavar="FROM:TO:STEP", help="sweep plan in degrees (default -30:30:1)")
    p.add_argument("--settle-ms", type=float, default=None, help="joint settling per step in ms (default 50)")
    p.add_argument("--spool-dir", type=Path, default=None,
                   help="where unsent profiles wait (default $XDG_STATE_HOME/triscan/spool, "
                   "else ~/.local/state/triscan/spool)")
    p.add_argument("--spool-max-mb", type=float, default=None, help="spool bound in MB (default 64)")
    p.add_argument("--site", type=Path, default=None, metavar="site.toml",
                   help="the site's regions (one fusion service each, docs/sites.md): each Profile goes to the "
                   "services whose region it falls in (default: one service for the fleet)")
    p.add_argument("--once", action="store_true", help="run one sweep with the plan in force, then exit 0")
    p.add_argument("--wait-subscriber-s", type=float, default=0.0,
                   help="with --once: wait up to this long for a subscriber before scanning into the spool")
    p.add_argument("--connect-timeout-s", type=float, default=None,
                   help="keep trying to reach the router this long at start (default 60 s; with --check 5 s)")
    p.add_argument("--check", action="store_true",
                   help="check the camera(s), the MCU, Zenoh and the fusion service, print each result and exit "
                   "(0: all passed, 1: one failed); nothing moves, no laser goes on")
    add_log_level(p)
    add_zenoh_args(p, default_mode="client", roles=("robot",))
    for action in p._actions:
        if "--config" in action.option_strings:
            action.help = "agent settings (agent.toml: [agent], [stripe], [zenoh] tables) or a Zenoh JSON5 file"
    return examples(
        p,
        "triscan-agent --robot r1 --config agent.toml --keys keys/r1 --serial /dev/ttyACM0 --camera /dev/video0",
        "triscan-agent --robot r1 --config agent.toml --keys keys/r1 --serial /dev/ttyACM0 --camera /dev/video0 "
        "--check",
        "triscan-agent --robot r1 --scene paper_table1 --insecure --connect tcp/127.0.0.1:7447 --once",
    )


_AGENT_KEYS = {"fleet", "scanners", "sweep", "settle_ms", "spool_dir", "spool_max_mb", "status_period_s",
               "reoffer_s", "ack_wait_s",
               "flush_frames", "laser_power_mw", "camera_width_px", "camera_height_px", "camera_exposure",
               "camera_gain", "resend_keep", "exposure_control", "exposure_max_us", "exposure_max_gain",
               "unmatched_warn_s", "site", "off_both_sides"}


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
        off_both_sides=_check_bool("[agent] off_both_sides", agent.get("off_both_sides", True)),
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


def _check_bool(name: str, value: object) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{name}: expected true or false, got {value!r}")
    return value


def make_heads(
    scanners: tuple[str, ...], cameras: dict[str, CameraSource], geometries: dict[str, ScannerGeometry],
    calibration_path: Path | None,
) -> dict[str, ScanHead]:
    """Scan heads with the nominal model, or the calibrated one for the calibrated scanner."""
    cal = None
    if calibration_path is not None:
        from triscan.agent.calibration import load_calibration

        cal = load_calibration(calibration_path)
    heads = {}
    for s in scanners:
        g = geometries[s]
        head = ScanHead(s, cameras[s], g, g.camera, g.laser_plane_cam())
        if cal is not None and getattr(cal, "mount", s) == s:
            head.camera_model, head.plane_cam = cal.camera, cal.plane_cam
            head.joint_offset_rad = float(getattr(cal, "joint_offset_rad", 0.0))
            head.calibration_id = str(cal.id)
            head.calibration = cal
        heads[s] = head
    return heads


def _open_with_retry(open_session: Any, args: Any, timeout_s: float, stop: threading.Event) -> Any:
    """Open the Zenoh session, retrying while the router is not up yet (a client needs one)."""
    import zenoh

    deadline = time.monotonic() + timeout_s
    delay = 0.2
    while True:
        try:
            return open_session(args)
        except zenoh.ZError as exc:
            if time.monotonic() + delay > deadline or stop.is_set():
                raise LinkError(f"no Zenoh router reachable for {timeout_s:.0f} s ({exc})",
                                port=",".join(args.connect) or "zenoh", command="open session") from None
            log.warning("zenoh router not reachable yet (%s); retrying in %.1f s", exc, delay)
            time.sleep(delay)
            delay = min(2.0, delay * 2)


@dataclass(frozen=True)
class CheckResult:
    """One line of ``triscan-agent --check``: what was checked, whether it passed, what was seen."""

    name: str
    ok: bool
    detail: str

    def line(self) -> str:
        return f"{'ok  ' if self.ok else 'FAIL'} {self.name}: {self.detail}"


def run_check(args: argparse.Namespace) -> int:
    """``triscan-agent --check``: the camera(s), the MCU, Zenoh and the fusion service, each reported.

    Every check runs (one failing does not hide the others; what needs a failed one says so), each
    prints one line as it finishes, and the exit status is 0 only when all passed, else 1. It takes
    the flags the agent runs with, so the same command line with ``--check`` tests a set-up.
    """
    results: list[CheckResult] = []

    def report(name: str, ok: bool, detail: str) -> None:
        results.append(CheckResult(name, ok, detail))
        print(results[-1].line(), flush=True)

    timeout_s = 5.0 if args.connect_timeout_s is None else float(args.connect_timeout_s)
    sim: SimulatedRobot | None = None
    settings: AgentSettings | None = None
    zenoh_settings: Any = None
    port: str | None = None
    cameras: dict[str, CameraSource] = {}
    try:
        from triscan.protocol.session import settings_from_args

        try:
            keys.check_name(args.robot, "robot id")
            zenoh_settings = settings_from_args(args)
            if args.sim:
                seed = args.seed if args.seed is not None else sum(args.robot.encode()) * 7919
                sim = load_sim_factory()(args.sim, args.robot, seed=seed)
                port, carried = sim.serial_port, sim.scanners
            else:
                port, carried = args.serial, ("rear",)
            settings = settings_from(args, carried)
            report("settings", True, f"robot {settings.robot_id}, fleet {settings.fleet!r}, scanners "
                   f"{', '.join(settings.scanners)}, spool {settings.spool_dir}")
        except (ValueError, TriscanError, OSError, KeyError) as exc:
            report("settings", False, str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc))
            report("camera", False, "not tried: the settings failed (which scanners run)")
        for scanner in settings.scanners if settings is not None else ():
            assert settings is not None
            dev = {"rear": args.camera, "front": args.camera_front}[scanner]
            name = f"camera {scanner}"
            try:
                if sim is not None:
                    cameras[scanner] = sim.camera(scanner)
                elif not dev:
                    raise CameraError("-", f"no device: give --camera{'-front' if scanner == 'front' else ''}")
                else:
                    cameras[scanner] = OpenCvCamera(str(dev), settings.camera_width_px, settings.camera_height_px,
                                                    settings.camera_exposure, settings.camera_gain)
                frame = cameras[scanner].grab()
                h, w = frame.image.shape[:2]
                report(name, True, f"{dev or 'simulated'}: a {w}x{h} frame")
            except (TriscanError, OSError, ValueError) as exc:
                report(name, False, str(exc))
        _check_mcu(port, report)
        _check_zenoh(zenoh_settings, settings, timeout_s, report)
    finally:
        for cam in cameras.values():
            cam.close()
        if sim is not None:
            sim.close()
    failed = [r.name for r in results if not r.ok]
    print(f"{len(results) - len(failed)} of {len(results)} checks passed" + (f"; failed: {', '.join(failed)}"
                                                                             if failed else ""), flush=True)
    return 1 if failed else 0


def _check_mcu(port: str | None, report: Any) -> None:
    if not port:
        report("MCU", False, "no serial port: give --serial PORT (or --scene SCENE)")
        return
    try:
        with SerialMcuLink(port) as link:
            status = link.read_status()
        report("MCU", True, f"{port}: answers (battery {status.battery_v:.2f} V, up {status.uptime_s:.0f} s, "
               f"faults {status.faults!r})")
    except (TriscanError, OSError, ValueError) as exc:
        report("MCU", False, f"{port}: {exc}")


def _check_zenoh(zs: Any, settings: AgentSettings | None, timeout_s: float, report: Any) -> None:
    if zs is None:
        report("zenoh", False, "not tried: the Zenoh settings failed")
        report("fusion service", False, "not tried: the Zenoh settings failed")
        return
    import zenoh

    from triscan.protocol.session import open_session

    where = describe_endpoints(zs)
    try:
        session = _open_with_retry(open_session, zs, timeout_s, threading.Event())
    except (LinkError, zenoh.ZError) as exc:
        report("zenoh", False, f"no router reachable via {where} within {timeout_s:g} s ({exc})")
        report("fusion service", False, "not tried: no Zenoh session")
        return
    with session:
        info = session.info
        routers, peers = list(info.routers_zid()), list(info.peers_zid())
        if routers or peers:
            report("zenoh", True, f"via {where}: {len(routers)} router(s), {len(peers)} peer(s)")
        else:
            report("zenoh", False, f"a session opened but found no router or peer via {where}")
        if settings is None:
            report("fusion service", False, "not tried: the settings failed (which fleet)")
            return
        key = keys.fusion_key(settings.fleet, "alive")
        alive = [r for r in session.liveliness().get(key, timeout=timeout_s) if r.ok is not None]
        if alive:
            report("fusion service", True, f"fleet {settings.fleet!r} alive ({key})")
        else:
            report("fusion service", False, f"no fusion service of fleet {settings.fleet!r} alive via {where} "
                   f"within {timeout_s:g} s (not started, another fleet name, or its router unreachable)")


def describe_endpoints(zs: Any) -> str:
    """Where the agent's session reaches the fleet, for messages: its connect endpoints, or scouting."""
    from triscan.protocol.session import configured_endpoints

    found = configured_endpoints(zs, "connect")
    return ", ".join(found) if found else "multicast scouting (no --connect endpoint)"


def join_negative_values(argv: list[str], options: tuple[str, ...] = ("--sweep",)) -> list[str]:
    """``["--sweep", "-30:30:1"]`` → ``["--sweep=-30:30:1"]``: argparse takes a value that starts
    with ``-`` and is no plain number for an option, so ``--sweep -30:30:1`` would fail."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        nxt = argv[i + 1] if i + 1 < len(argv) else ""
        if argv[i] in options and nxt[:1] == "-" and nxt[1:2] in set("0123456789."):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
            continue
        out.append(argv[i])
        i += 1
    return out


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``triscan-agent``."""
    args = build_parser().parse_args(join_negative_values(sys.argv[1:] if argv is None else list(argv)))
    from triscan.protocol.cli import configure_logging

    configure_logging(args.log_level, f"%(asctime)s {args.robot} %(levelname)s %(name)s: %(message)s")
    from triscan.protocol.session import INSECURE_WARNING, init_zenoh_log, open_session, settings_from_args

    init_zenoh_log()
    sim: SimulatedRobot | None = None
    mcu: SerialMcuLink | None = None
    cameras: dict[str, CameraSource] = {}
    agent: Agent | None = None
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()
        if agent is not None:
            agent.stop()

    if args.check:
        return run_check(args)
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        keys.check_name(args.robot, "robot id")  # before anything starts
        zenoh_settings = settings_from_args(args)  # the key folder, checked; --fleet from it
        if zenoh_settings.identity is None and args.insecure:
            print(f"triscan-agent: {INSECURE_WARNING}", file=sys.stderr)
        elif zenoh_settings.identity is not None and zenoh_settings.identity.name != args.robot:
            raise ValueError(f"--robot {args.robot} but {zenoh_settings.identity.dir} holds the certificate of "
                             f"{zenoh_settings.identity.name}: a robot speaks only as itself")
        if args.sim:
            seed = args.seed if args.seed is not None else sum(args.robot.encode()) * 7919
            try:
                sim = load_sim_factory()(args.sim, args.robot, seed=seed)
            except KeyError as exc:  # no such robot in the scene
                raise ValueError(str(exc).strip("\"'")) from None
            port, carried = sim.serial_port, sim.scanners
            settings = settings_from(args, carried)
            cameras = {s: sim.camera(s) for s in settings.scanners}
            geometries = {s: sim.geometry(s) for s in settings.scanners}
        else:
            if not args.serial or not args.camera:
                print("triscan-agent: give --sim SCENE, or --serial PORT and --camera DEV", file=sys.stderr)
                return 2
            port = args.serial
            settings = settings_from(args, ("rear",))
            devs = {"rear": args.camera, "front": args.camera_front}
            for s in settings.scanners:
                if not devs[s]:
                    print(f"triscan-agent: the {s} scanner needs --camera{'-front' if s == 'front' else ''}",
                          file=sys.stderr)
                    return 2
                cameras[s] = OpenCvCamera(str(devs[s]), settings.camera_width_px, settings.camera_height_px,
                                          settings.camera_exposure, settings.camera_gain)
            geometries = {s: ScannerGeometry.default(s) for s in settings.scanners}
        heads = make_heads(settings.scanners, cameras, geometries, args.calibration)
        mcu = SerialMcuLink(port)
        connect_timeout_s = 60.0 if args.connect_timeout_s is None else args.connect_timeout_s
        with _open_with_retry(open_session, zenoh_settings, connect_timeout_s, stop) as session:
            agent = Agent(settings, session, mcu, heads, endpoint=describe_endpoints(zenoh_settings))
            try:
                if stop.is_set():
                    agent.stop()
                deadline = time.monotonic() + args.wait_subscriber_s
                while args.once and not agent._listening() and time.monotonic() < deadline and not stop.is_set():
                    time.sleep(0.05)
                rc = agent.run(args.once)
            finally:
                agent.close()
        return rc
    except (ValueError, TriscanError, OSError) as exc:
        if stop.is_set() and isinstance(exc, LinkError) and agent is None:
            log.info("stopped before the router was reached")
            return 0
        log.error("%s", exc)
        print(f"triscan-agent: {exc}", file=sys.stderr)
        return 1 if isinstance(exc, (LinkError, CameraError, PluginError)) else 2
    finally:
        if mcu is not None:
            mcu.close()
        for cam in cameras.values():
            cam.close()
        if sim is not None:
            sim.close()


if __name__ == "__main__":
    sys.exit(main())
