"""The simulated robot microcontroller: firmware behaviour, and a pseudo-terminal to serve it on.

:class:`SimFirmware` answers the frames of :mod:`triscan.agent.mcu_protocol` the way the robot's
firmware does: the bending joint travels at a finite speed (SCANNER.md: 60 °/s, −30 … +30 °,
encoder 0.1 °) and settles, a laser command takes effect at the next camera frame boundary,
odometry integrates drive commands and drifts with seeded noise, and faults (noise bytes,
dropped, truncated or delayed replies, spontaneous resets) are injected by rate or by schedule,
deterministically for a given seed and command sequence.

A simulated camera in the same process asks what the world looks like at a frame time through
the thread-safe views :meth:`SimFirmware.laser_on`, :meth:`SimFirmware.laser_power_mw`,
:meth:`SimFirmware.joint_rad` and :meth:`SimFirmware.true_pose`; every time is in nanoseconds
of the firmware's clock (``time.monotonic_ns`` unless another is given).

:class:`PtyFirmware` opens a pseudo-terminal in raw mode and serves a firmware on its master end
in a thread; its :attr:`PtyFirmware.port` (the slave path) is opened with pyserial exactly like a
UART.
"""

from __future__ import annotations

import bisect
import errno
import heapq
import logging
import math
import os
import select
import struct
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field
from types import TracebackType

import numpy as np

from triscan.agent import mcu_protocol as mp
from triscan.sim_scenes.contact import Contact

log = logging.getLogger(__name__)

_DEG = math.pi / 180.0


@dataclass(frozen=True)
class JointSettings:
    """The bending joint (SCANNER.md defaults).

    Attributes
    ----------
    min_rad, max_rad : float
        Travel limits, rad; a target outside them is NACKed with ``BAD_VALUE``.
    speed_rad_s : float
        Travel speed, rad/s.
    encoder_rad : float
        Encoder resolution, rad; readings are rounded to a multiple of it.
    settle_s : float
        Time after arrival during which the joint still reports ``moving``, s.
    initial_rad : float
        Angle at power-on, rad.
    """

    min_rad: float = -30.0 * _DEG
    max_rad: float = 30.0 * _DEG
    speed_rad_s: float = 60.0 * _DEG
    encoder_rad: float = 0.1 * _DEG
    settle_s: float = 0.02
    initial_rad: float = 0.0

    def __post_init__(self) -> None:
        if not self.min_rad < self.max_rad:
            raise ValueError(f"expected min_rad < max_rad, got {self.min_rad} and {self.max_rad}")
        if not self.min_rad <= self.initial_rad <= self.max_rad:
            raise ValueError(f"expected initial_rad within the range, got {self.initial_rad}")
        for name in ("speed_rad_s", "encoder_rad"):
            if not getattr(self, name) > 0:
                raise ValueError(f"expected {name} > 0, got {getattr(self, name)}")
        if self.settle_s < 0:
            raise ValueError(f"expected settle_s >= 0, got {self.settle_s}")


@dataclass(frozen=True)
class OdometrySettings:
    """Dead reckoning and its drift.

    Attributes
    ----------
    v_noise_frac : float
        Standard deviation of the measured speed, as a fraction of the commanded speed.
    omega_noise_frac : float
        Standard deviation of the measured turn rate, as a fraction of the commanded rate.
    omega_noise_rad_s : float
        Standard deviation of an additive turn-rate noise while moving, rad/s.
    step_s : float
        Integration step, s.
    max_v_m_s, max_omega_rad_s : float
        Largest accepted commands; larger ones are NACKed with ``BAD_VALUE``.
    accel_m_s2, alpha_rad_s2 : float
        How fast the tracks change speed after a DRIVE, m/s² and rad/s² (``inf``: at once). STOP,
        a reset and a bump stop them at once (the brake).
    """

    v_noise_frac: float = 0.02
    omega_noise_frac: float = 0.02
    omega_noise_rad_s: float = 0.002
    step_s: float = 0.01
    max_v_m_s: float = 0.2
    max_omega_rad_s: float = 2.0
    accel_m_s2: float = 0.5
    alpha_rad_s2: float = 5.0

    def __post_init__(self) -> None:
        for name in ("v_noise_frac", "omega_noise_frac", "omega_noise_rad_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"expected {name} >= 0, got {getattr(self, name)}")
        for name in ("step_s", "max_v_m_s", "max_omega_rad_s", "accel_m_s2", "alpha_rad_s2"):
            if not getattr(self, name) > 0:
                raise ValueError(f"expected {name} > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class FaultSettings:
    """Faults the firmware injects into its replies.

    Rates are probabilities per command received (drawn from the seeded generator, so a run is
    repeatable); ``*_at`` are explicit schedules: 0-based indices of the command frames the
    firmware receives (retries count), over its whole life.

    Attributes
    ----------
    noise_rate, noise_at
        Insert ``noise_bytes`` random bytes at a random place in the reply (it may survive if
        they land between frames).
    drop_rate, drop_at
        Execute the command but send no reply.
    truncate_rate, truncate_at
        Send only a random leading part of the reply.
    delay_rate, delay_at
        Send the reply ``delay_s`` late.
    reset_rate, reset_at
        Reset spontaneously on receiving the command (it is not executed, no reply); a BOOT
        notice follows after the boot time.
    status_faults : mp.Fault
        Fault bits always reported by READ_STATUS.
    """

    noise_rate: float = 0.0
    noise_at: frozenset[int] = frozenset()
    noise_bytes: int = 8
    drop_rate: float = 0.0
    drop_at: frozenset[int] = frozenset()
    truncate_rate: float = 0.0
    truncate_at: frozenset[int] = frozenset()
    delay_rate: float = 0.0
    delay_at: frozenset[int] = frozenset()
    delay_s: float = 0.3
    reset_rate: float = 0.0
    reset_at: frozenset[int] = frozenset()
    status_faults: mp.Fault = mp.Fault.NONE

    def __post_init__(self) -> None:
        for kind in _FAULT_KINDS:
            rate = getattr(self, f"{kind}_rate")
            if not 0.0 <= rate <= 1.0:
                raise ValueError(f"expected {kind}_rate in 0..1, got {rate}")
            object.__setattr__(self, f"{kind}_at", frozenset(int(i) for i in getattr(self, f"{kind}_at")))
        if self.noise_bytes < 1:
            raise ValueError(f"expected noise_bytes >= 1, got {self.noise_bytes}")
        if self.delay_s < 0:
            raise ValueError(f"expected delay_s >= 0, got {self.delay_s}")


_FAULT_KINDS = ("noise", "drop", "truncate", "delay", "reset")


@dataclass(frozen=True)
class FirmwareSettings:
    """Everything a :class:`SimFirmware` needs.

    Attributes
    ----------
    frame_period_s : float
        Camera frame period, s; laser commands take effect at the next boundary of this grid.
    frame_epoch_ns : int | None
        Time of one frame boundary, ns of the firmware clock; None: the firmware's creation time.
    initial_x_m, initial_y_m, initial_yaw_rad : float
        Pose of ``base_link`` in ``odom`` at power-on (and after every reset), m and rad.
    initial_sigma : tuple of 3 floats
        1-σ uncertainty of that pose (x m, y m, yaw rad): the odometry covariance starts from it
        (a robot is placed, or localised, only so well) and grows with driving.
    seed : int
        Seed of the generator behind odometry noise, fault rates and boot ids.
    boot_time_s : float
        Time a reset takes; input is ignored meanwhile, s.
    battery_v, battery_drain_v_s, low_battery_v : float
        Battery voltage at boot, its linear fall per second of uptime, the LOW_BATTERY level, V.
    temperature_c : float
        Board temperature, °C.
    laser_power_mw, laser_max_power_mw : float
        Default and largest laser power, mW.
    firmware_version : int
        Build number reported in BOOT notices.
    """

    frame_period_s: float = 1.0 / 30.0
    frame_epoch_ns: int | None = None
    initial_x_m: float = 0.0
    initial_y_m: float = 0.0
    initial_yaw_rad: float = 0.0
    initial_sigma: tuple[float, float, float] = (0.0, 0.0, 0.0)
    seed: int = 0
    boot_time_s: float = 0.05
    battery_v: float = 8.2
    battery_drain_v_s: float = 1e-4
    low_battery_v: float = 6.8
    temperature_c: float = 31.0
    laser_power_mw: float = 1.0
    laser_max_power_mw: float = 5.0
    firmware_version: int = 1
    joint: JointSettings = field(default_factory=JointSettings)
    odometry: OdometrySettings = field(default_factory=OdometrySettings)
    faults: FaultSettings = field(default_factory=FaultSettings)

    def __post_init__(self) -> None:
        if not self.frame_period_s > 0:
            raise ValueError(f"expected frame_period_s > 0, got {self.frame_period_s}")
        if self.boot_time_s < 0:
            raise ValueError(f"expected boot_time_s >= 0, got {self.boot_time_s}")
        if len(self.initial_sigma) != 3 or not all(math.isfinite(e) and e >= 0 for e in self.initial_sigma):
            raise ValueError(f"expected initial_sigma of 3 finite numbers >= 0, got {self.initial_sigma!r}")
        if not 0 < self.laser_power_mw <= self.laser_max_power_mw:
            raise ValueError(
                f"expected 0 < laser_power_mw <= laser_max_power_mw, got {self.laser_power_mw}"
                f" and {self.laser_max_power_mw}"
            )


@dataclass(frozen=True, slots=True)
class LaserChange:
    """One laser command: when it came and when it took effect (ns of the firmware clock)."""

    command_ns: int
    effective_ns: int
    on: bool
    power_mw: float


@dataclass(frozen=True, slots=True)
class Outgoing:
    """Bytes the firmware sends at ``send_at_ns`` (ns of its clock)."""

    send_at_ns: int
    data: bytes


@dataclass(frozen=True, slots=True)
class _JointMove:
    start_ns: int
    start_rad: float
    target_rad: float


@dataclass(frozen=True, slots=True)
class _DriveSegment:
    start_ns: int
    x_m: float
    y_m: float
    yaw_rad: float
    v_m_s: float
    omega_rad_s: float


@dataclass(slots=True)
class FirmwareCounters:
    """What the firmware has seen (for tests and logs)."""

    commands: int = 0
    executed: int = 0
    duplicates: int = 0
    ignored_booting: int = 0
    bad_frames: int = 0
    resets: int = 0
    injected: dict[str, int] = field(default_factory=lambda: dict.fromkeys(_FAULT_KINDS, 0))


def _f32(value: float) -> float:
    """``value`` rounded to float32, as it travels on the wire."""
    return float(struct.unpack("<f", struct.pack("<f", value))[0])


#: payload size of each command with one (the others have none), bytes
_COMMAND_PAYLOAD_BYTES = {mp.MsgType.SET_LASER: 4, mp.MsgType.SET_JOINT: 4, mp.MsgType.DRIVE: 8}

#: keep this many laser changes and joint moves for the views (older ones are forgotten)
_HISTORY = 4096

#: keep this many segments of the true motion (one per odometry step while moving: 160 s at 10 ms)
_MOTION_HISTORY = 16384


class _Refused(ValueError):
    """A command the firmware NACKs with ``code`` (not BAD_VALUE)."""

    def __init__(self, code: mp.NackCode, text: str) -> None:
        super().__init__(text)
        self.code = code


def _integrate(seg: _DriveSegment, dt_s: float) -> tuple[float, float, float]:
    """Exact unicycle motion of ``seg`` after ``dt_s`` seconds: (x m, y m, yaw rad)."""
    v, w, yaw = seg.v_m_s, seg.omega_rad_s, seg.yaw_rad
    if abs(w) < 1e-9:
        return seg.x_m + v * dt_s * math.cos(yaw), seg.y_m + v * dt_s * math.sin(yaw), yaw
    yaw1 = yaw + w * dt_s
    r = v / w
    return seg.x_m + r * (math.sin(yaw1) - math.sin(yaw)), seg.y_m - r * (math.cos(yaw1) - math.cos(yaw)), yaw1


class FrameGrid:
    """The cameras' frame boundaries as a firmware sees them (VSYNC): ``epoch + k · period``.

    Both simulated firmwares (this module's and the C host build's, :mod:`.c_firmware`) keep
    ``_epoch_ns`` and ``_period_ns``; this gives the renderer the same view of either.
    """

    _epoch_ns: int
    _period_ns: int

    @property
    def frame_epoch_ns(self) -> int:
        """One frame boundary, ns of the firmware clock: frames start at epoch + k · period."""
        return self._epoch_ns

    @property
    def frame_period_ns(self) -> int:
        """Camera frame period, ns."""
        return self._period_ns

    def next_frame_ns(self, t_ns: int) -> int:
        """The first frame boundary strictly after ``t_ns``, ns."""
        k = (t_ns - self._epoch_ns) // self._period_ns + 1
        return self._epoch_ns + k * self._period_ns


class SimFirmware(FrameGrid):
    """The robot's microcontroller, simulated.

    Parameters
    ----------
    settings : FirmwareSettings
        Behaviour, noise and faults.
    clock : callable returning int, optional
        Time source in ns; ``time.monotonic_ns`` by default. The camera simulator must use the
        same clock when it asks the views about a frame time.
    contact : callable, optional
        ``contact((x_m, y_m, yaw_rad)) -> Contact | None``: what the body touches at a true pose
        in ``odom`` (the world's part, :class:`~triscan.sim_scenes.contact.ContactModel`); None: an
        empty world. A bump stops the tracks where the body touched and raises the BUMP fault
        (until the next DRIVE or STOP); the robot backs out freely; a fall raises FALL and the
        tracks move it no more (DRIVE is NACKed ``HARDWARE_FAULT``).

    Notes
    -----
    :meth:`receive` takes the bytes that came from the host and returns what to send back and
    when; it is the whole firmware, with no I/O. A retried command (same sequence number and
    type as the last one) is answered from a cache without running it again, as firmware must
    so that a lost ACK does not repeat an action.
    """

    def __init__(self, settings: FirmwareSettings | None = None, clock: Callable[[], int] = time.monotonic_ns,
                 contact: Callable[[tuple[float, float, float]], Contact | None] | None = None):
        self.settings = settings or FirmwareSettings()
        self._clock = clock
        self._lock = threading.RLock()
        self._rng = np.random.default_rng(self.settings.seed)
        self._fault_rng = np.random.default_rng([self.settings.seed, 1])
        self._packetizer = mp.Packetizer()
        self.counters = FirmwareCounters()
        now = clock()
        epoch = self.settings.frame_epoch_ns
        self._epoch_ns = now if epoch is None else int(epoch)
        self._period_ns = max(1, round(self.settings.frame_period_s * 1e9))
        j = self.settings.joint
        self._joint: list[_JointMove] = [_JointMove(now, j.initial_rad, j.initial_rad)]
        self._lasers: dict[mp.Scanner, list[LaserChange]] = {
            s: [LaserChange(now, now, False, self.settings.laser_power_mw)] for s in mp.Scanner
        }
        s0 = self.settings
        #: the true motion: segments of constant track speeds, one per odometry step while moving
        self._drive: list[_DriveSegment] = [
            _DriveSegment(now, s0.initial_x_m, s0.initial_y_m, s0.initial_yaw_rad, 0.0, 0.0)
        ]
        self._drive_ns: list[int] = [now]
        self._open = self._drive[-1]  # the last segment, replaced whole (read without the lock)
        self._motion_ns = now  # the true motion (and odometry) are integrated up to here
        self._cmd = (0.0, 0.0)  # the tracks' commanded (v m/s, omega rad/s)
        self._contact = contact
        self._touching: Contact | None = None  # what the body touches where it stands
        #: what the robot bumped into (BUMP fault until the next DRIVE or STOP) and fell into (FALL, for good)
        self.bumped: Contact | None = None
        self.fallen: Contact | None = None
        self._boot_ns = now
        self._boot_id = 0
        self._boot_faults = mp.Fault.NONE
        self._last_key: tuple[int, int, bytes] | None = None
        self._last_reply: bytes | None = None
        self._odom: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._odom_cov = np.zeros((3, 3))
        self._boot(now, mp.BootReason.POWER_ON)
        self._booting_until_ns = now

    # ----------------------------------------------------------------- views (thread-safe)

    def now_ns(self) -> int:
        """The firmware clock, ns."""
        return self._clock()

    def laser_on(self, scanner: mp.Scanner | str, t_ns: int) -> bool:
        """Whether ``scanner``'s laser is on at time ``t_ns``."""
        return self._laser_at(mp.Scanner.parse(scanner), t_ns).on

    def laser_power_mw(self, scanner: mp.Scanner | str, t_ns: int) -> float:
        """Emitted power of ``scanner``'s laser at ``t_ns``, mW (0 when off)."""
        change = self._laser_at(mp.Scanner.parse(scanner), t_ns)
        return change.power_mw if change.on else 0.0

    def laser_history(self, scanner: mp.Scanner | str) -> list[LaserChange]:
        """The laser changes of ``scanner`` kept so far, oldest first."""
        with self._lock:
            return list(self._lasers[mp.Scanner.parse(scanner)])

    def joint_rad(self, t_ns: int) -> float:
        """True joint angle at ``t_ns``, rad (not quantised; the encoder reading is)."""
        with self._lock:
            return self._joint_angle(self._joint_move_at(t_ns), t_ns)

    def true_pose(self, t_ns: int) -> tuple[float, float, float]:
        """Where the robot really is at ``t_ns``: (x m, y m, yaw rad) of ``base_link`` in ``odom``.

        Commands are followed within the tracks' acceleration and the world's contacts; the
        odometry the firmware reports drifts from this. A time ahead of the clock extrapolates.
        """
        with self._lock:
            self._advance(min(t_ns, self._clock()))
            seg = self._drive[max(0, bisect.bisect_right(self._drive_ns, t_ns) - 1)]
            return _integrate(seg, max(0, t_ns - seg.start_ns) * 1e-9)

    def pose_now(self, t_ns: int) -> tuple[float, float, float]:
        """The true pose at ``t_ns`` from the segment of motion open now, without taking the lock
        (so another robot's contact check can ask while this firmware checks its own): exact for
        any time since the last odometry step, extrapolated beyond."""
        seg = self._open
        return _integrate(seg, max(0, t_ns - seg.start_ns) * 1e-9)

    def tick(self) -> None:
        """Move the world on to now: the tracks, the odometry, bumps and falls (the firmware's own
        control loop; :class:`PtyFirmware` calls it while the robot moves, so a bump happens when it
        does, not when someone next asks)."""
        with self._lock:
            self._advance(self._clock())

    @property
    def moving(self) -> bool:
        """Whether the tracks turn or are commanded to."""
        seg = self._open
        return seg.v_m_s != 0.0 or seg.omega_rad_s != 0.0 or self._cmd != (0.0, 0.0)

    @property
    def boot_id(self) -> int:
        """Random id of the current boot."""
        return self._boot_id

    # ----------------------------------------------------------------- the firmware

    def receive(self, data: bytes, now_ns: int | None = None) -> list[Outgoing]:
        """Handle bytes from the host; return what to send back, in sending order."""
        with self._lock:
            now = self._clock() if now_ns is None else now_ns
            out: list[Outgoing] = []
            before = self._packetizer.stats.resyncs
            for frame in self._packetizer.feed(data):
                out += self._handle(frame, now)
            self.counters.bad_frames += self._packetizer.stats.resyncs - before
            return out

    def _handle(self, frame: mp.Frame, now: int) -> list[Outgoing]:
        if now < self._booting_until_ns:
            self.counters.ignored_booting += 1
            return []
        index = self.counters.commands
        self.counters.commands += 1
        faults = {kind: self._fault(kind, index) for kind in _FAULT_KINDS}
        if faults["reset"]:
            log.info("sim firmware: spontaneous reset on command #%d", index)
            self.counters.injected["reset"] += 1
            return self._reset(now, mp.BootReason.WATCHDOG)
        key = (frame.seq, frame.msg_type, frame.payload)
        if self._last_key == key and self._last_reply is not None:
            self.counters.duplicates += 1
            reply = self._last_reply
            extra: list[Outgoing] = []
        else:
            reply, extra = self._execute(frame, now)
            self._last_key, self._last_reply = key, reply
        sent = self._inject(reply, now, faults)
        return sent + extra

    def _fault(self, kind: str, index: int) -> bool:
        f = self.settings.faults
        draw = self._fault_rng.random()  # always drawn: the sequence stays repeatable
        return index in getattr(f, f"{kind}_at") or draw < getattr(f, f"{kind}_rate")

    def _inject(self, reply: bytes, now: int, faults: dict[str, bool]) -> list[Outgoing]:
        f = self.settings.faults
        if faults["drop"]:
            self.counters.injected["drop"] += 1
            return []
        data = reply
        if faults["truncate"]:
            self.counters.injected["truncate"] += 1
            data = data[: int(self._fault_rng.integers(2, len(data) - 1))]
        if faults["noise"]:
            self.counters.injected["noise"] += 1
            noise = self._fault_rng.integers(0, 256, f.noise_bytes, dtype=np.uint8).tobytes()
            at = int(self._fault_rng.integers(0, len(data) + 1))
            data = data[:at] + noise + data[at:]
        send_at = now
        if faults["delay"]:
            self.counters.injected["delay"] += 1
            send_at += round(f.delay_s * 1e9)
        return [Outgoing(send_at, data)]

    def _execute(self, frame: mp.Frame, now: int) -> tuple[bytes, list[Outgoing]]:
        seq, t = frame.seq, frame.msg_type
        try:
            command = mp.decode_command(frame)
        except mp.FrameError as exc:
            if t not in mp.COMMAND_TYPES:
                code = mp.NackCode.UNKNOWN_TYPE
            elif len(frame.payload) != _COMMAND_PAYLOAD_BYTES.get(t, 0):
                code = mp.NackCode.BAD_LENGTH
            else:  # the right size, values out of range or not finite (scanner 2, a NaN angle)
                code = mp.NackCode.BAD_VALUE
            log.debug("sim firmware: NACK %s: %s", code.name, exc)
            return mp.encode_nack(seq, t, code), []
        try:
            body = self._run(command, now)
        except _Refused as exc:
            log.debug("sim firmware: NACK %s: %s", exc.code.name, exc)
            return mp.encode_nack(seq, t, exc.code), []
        except ValueError as exc:
            log.debug("sim firmware: NACK BAD_VALUE: %s", exc)
            return mp.encode_nack(seq, t, mp.NackCode.BAD_VALUE), []
        self.counters.executed += 1
        reply = mp.encode_ack(seq, t, body)
        if isinstance(command, mp.Reset):
            return reply, self._reset(now, mp.BootReason.COMMAND)
        return reply, []

    def _run(self, command: mp.Command, now: int) -> mp.ReplyBody | None:
        s = self.settings
        if isinstance(command, mp.SetLaser):
            history = self._lasers[command.scanner]
            current = history[-1]
            power = current.power_mw if command.power_mw is None else command.power_mw
            if not 0.0 <= power <= s.laser_max_power_mw:
                raise ValueError(f"expected power within 0..{s.laser_max_power_mw} mW, got {power}")
            change = LaserChange(now, self.next_frame_ns(now), command.on, power)
            self._append(history, change)
            return mp.LaserState(command.scanner, command.on, power)
        if isinstance(command, mp.SetJoint):
            j = s.joint
            if not j.min_rad - 1e-6 <= command.angle_rad <= j.max_rad + 1e-6:
                raise ValueError(f"expected an angle within {j.min_rad}..{j.max_rad} rad, got {command.angle_rad}")
            target = min(max(command.angle_rad, j.min_rad), j.max_rad)
            start = self._joint_angle(self._joint[-1], now)
            self._append(self._joint, _JointMove(now, start, target))
            return self._joint_state(now)
        if isinstance(command, mp.ReadJoint):
            return self._joint_state(now)
        if isinstance(command, mp.Drive):
            o = s.odometry
            # the limits as float32, as the command came: DRIVE at exactly 0.2 m/s is not "above 0.2"
            if abs(command.v_m_s) > _f32(o.max_v_m_s) or abs(command.omega_rad_s) > _f32(o.max_omega_rad_s):
                raise ValueError(f"expected |v| <= {o.max_v_m_s} m/s and |omega| <= {o.max_omega_rad_s} rad/s")
            if self.fallen is not None:
                raise _Refused(mp.NackCode.HARDWARE_FAULT, f"fallen ({self.fallen.describe()}): tracks move nothing")
            self._set_drive(now, command.v_m_s, command.omega_rad_s)
            return None
        if isinstance(command, mp.Stop):
            self._set_drive(now, 0.0, 0.0, brake=True)
            return None
        if isinstance(command, mp.ReadOdometry):
            self._advance(now)
            x, y, yaw = self._odom
            cov = tuple(float(c) for c in self._odom_cov.ravel())
            return mp.OdometryPose((now - self._boot_ns) * 1e-9, x, y, yaw, cov)
        if isinstance(command, mp.ReadStatus):
            uptime = (now - self._boot_ns) * 1e-9
            battery = s.battery_v - s.battery_drain_v_s * uptime
            self._advance(now)
            faults = s.faults.status_faults | self._boot_faults
            if self.bumped is not None:
                faults |= mp.Fault.BUMP
            if self.fallen is not None:
                faults |= mp.Fault.FALL
            if battery < s.low_battery_v:
                faults |= mp.Fault.LOW_BATTERY
            return mp.McuStatus(battery, s.temperature_c, faults, uptime)
        if isinstance(command, mp.Reset):
            return None
        raise ValueError(f"expected a command, got {command!r}")  # pragma: no cover

    # ----------------------------------------------------------------- state helpers

    def _append(self, history: list, item: object) -> None:
        history.append(item)
        if len(history) > _HISTORY:
            del history[: len(history) - _HISTORY]

    def _laser_at(self, scanner: mp.Scanner, t_ns: int) -> LaserChange:
        with self._lock:
            history = self._lasers[scanner]
            i = bisect.bisect_right([c.effective_ns for c in history], t_ns) - 1
            return history[max(i, 0)]

    def _joint_move_at(self, t_ns: int) -> _JointMove:
        i = bisect.bisect_right([m.start_ns for m in self._joint], t_ns) - 1
        return self._joint[max(i, 0)]

    def _joint_angle(self, move: _JointMove, t_ns: int) -> float:
        travel = self.settings.joint.speed_rad_s * max(0, t_ns - move.start_ns) * 1e-9
        delta = move.target_rad - move.start_rad
        if abs(delta) <= travel:
            return move.target_rad
        return move.start_rad + math.copysign(travel, delta)

    def _joint_state(self, now: int) -> mp.JointState:
        j = self.settings.joint
        move = self._joint[-1]
        angle = self._joint_angle(move, now)
        arrive_ns = move.start_ns + abs(move.target_rad - move.start_rad) / j.speed_rad_s * 1e9
        moving = now < arrive_ns + j.settle_s * 1e9
        reading = round(angle / j.encoder_rad) * j.encoder_rad
        return mp.JointState(reading, move.target_rad, moving)

    def _set_drive(self, now: int, v: float, omega: float, brake: bool = False) -> None:
        """Command the tracks from ``now`` on: they ramp there (or stop at once with ``brake``)."""
        self._advance(now)
        if now > self._motion_ns:
            self._step(now)  # a segment ends exactly at the command
        last = self._drive[-1]
        if last.start_ns < now:  # it stood still (no step opened a segment): one starts now
            last = _DriveSegment(now, *_integrate(last, (now - last.start_ns) * 1e-9), last.v_m_s, last.omega_rad_s)
            self._append_drive(last)
        before = self._drive[-2] if len(self._drive) > 1 else last  # the speeds until now
        self._cmd = (float(v), float(omega))
        self.bumped = None
        start = (0.0, 0.0) if brake else (before.v_m_s, before.omega_rad_s)
        speed = (0.0, 0.0) if self.fallen is not None else self._ramp(start, self._cmd)
        self._drive[-1] = self._open = _DriveSegment(last.start_ns, last.x_m, last.y_m, last.yaw_rad, *speed)

    def _ramp(self, speed: tuple[float, float], cmd: tuple[float, float]) -> tuple[float, float]:
        """The track speeds one odometry step after ``speed``, heading for ``cmd`` within the accelerations."""
        o = self.settings.odometry
        dv, dw = o.accel_m_s2 * o.step_s, o.alpha_rad_s2 * o.step_s
        return (speed[0] + min(max(cmd[0] - speed[0], -dv), dv), speed[1] + min(max(cmd[1] - speed[1], -dw), dw))

    def _advance(self, now: int) -> None:
        """Integrate the true motion and the noisy odometry in whole steps up to ``now``."""
        step_ns = round(self.settings.odometry.step_s * 1e9)
        while self._motion_ns + step_ns <= now:
            self._step(self._motion_ns + step_ns)

    def _step(self, t_ns: int) -> None:
        """End the open segment at ``t_ns``: odometry, the body's contacts; open the next segment."""
        seg = self._drive[-1]
        dt = (t_ns - self._motion_ns) * 1e-9
        self._motion_ns = t_ns
        moving = seg.v_m_s != 0.0 or seg.omega_rad_s != 0.0
        if not moving and self._cmd == (0.0, 0.0):
            return  # standing still: the open segment goes on
        if moving:
            self._odometry_step(seg.v_m_s, seg.omega_rad_s, dt)
        pose = _integrate(seg, (t_ns - seg.start_ns) * 1e-9)
        speed = (seg.v_m_s, seg.omega_rad_s)
        if moving and self._contact is not None:
            touch = self._contact(pose)
            if touch is not None and touch.kind == "fall":
                log.info("sim firmware: the robot %s", touch.describe())
                self.fallen, self._touching, speed, self._cmd = touch, touch, (0.0, 0.0), (0.0, 0.0)
            elif touch is not None and (self._touching is None or touch.what != self._touching.what
                                        or touch.depth_m > self._touching.depth_m + 1e-9):
                if self._touching is not None:  # pushing deeper: it does not move
                    pose = (seg.x_m, seg.y_m, seg.yaw_rad)
                    touch = self._touching
                log.info("sim firmware: the robot %s: tracks stopped", touch.describe())
                self.bumped, self._touching, speed, self._cmd = touch, touch, (0.0, 0.0), (0.0, 0.0)
            else:
                self._touching = touch  # clear, or backing out of a contact
        nxt = (0.0, 0.0) if self.fallen is not None else self._ramp(speed, self._cmd)
        self._append_drive(_DriveSegment(t_ns, *pose, *nxt))

    def _append_drive(self, seg: _DriveSegment) -> None:
        self._drive.append(seg)
        self._open = seg
        self._drive_ns.append(seg.start_ns)
        if len(self._drive) > _MOTION_HISTORY:
            del self._drive[: len(self._drive) - _MOTION_HISTORY]
            del self._drive_ns[: len(self._drive_ns) - _MOTION_HISTORY]

    def _odometry_step(self, v: float, w: float, dt: float) -> None:
        """Dead-reckon one step of the tracks at (v, w) for ``dt`` s, with the wheels' noise."""
        o = self.settings.odometry
        x, y, yaw = self._odom
        sv = o.v_noise_frac * abs(v)
        sw = math.hypot(o.omega_noise_frac * abs(w), o.omega_noise_rad_s)
        nv, nw = self._rng.standard_normal(2)
        vm, wm = v + sv * nv, w + sw * nw
        c, s_ = math.cos(yaw), math.sin(yaw)
        self._odom = (x + vm * dt * c, y + vm * dt * s_, yaw + wm * dt)
        jac_x = np.array([[1.0, 0.0, -vm * dt * s_], [0.0, 1.0, vm * dt * c], [0.0, 0.0, 1.0]])
        jac_u = np.array([[dt * c, 0.0], [dt * s_, 0.0], [0.0, dt]])
        q = np.diag([sv * sv, sw * sw])
        self._odom_cov = jac_x @ self._odom_cov @ jac_x.T + jac_u @ q @ jac_u.T

    def _boot(self, now: int, reason: mp.BootReason) -> None:
        s = self.settings
        self._boot_ns = now
        self._boot_id = int(self._rng.integers(0, 1 << 32))
        self._boot_faults = mp.Fault.WATCHDOG_RESET if reason == mp.BootReason.WATCHDOG else mp.Fault.NONE
        self._last_key = None
        self._last_reply = None
        self._odom = (s.initial_x_m, s.initial_y_m, s.initial_yaw_rad)
        self._odom_cov = np.diag(np.square(np.asarray(s.initial_sigma, dtype=np.float64)))

    def _reset(self, now: int, reason: mp.BootReason) -> list[Outgoing]:
        """Restart: lasers off and joint held at once, tracks stopped, odometry re-zeroed."""
        self.counters.resets += 1
        angle = self._joint_angle(self._joint[-1], now)
        self._append(self._joint, _JointMove(now, angle, angle))
        for history in self._lasers.values():
            while len(history) > 1 and history[-1].effective_ns > now:  # pending changes die with it
                history.pop()
            self._append(history, LaserChange(now, now, False, self.settings.laser_power_mw))
        self._set_drive(now, 0.0, 0.0, brake=True)
        done = now + round(self.settings.boot_time_s * 1e9)
        self._booting_until_ns = done
        self._boot(done, reason)
        self._packetizer.reset()
        notice = mp.encode_boot(self.settings.firmware_version, self._boot_id, reason)
        return [Outgoing(done, notice)]


class PtyFirmware:
    """Serve a :class:`SimFirmware` on a pseudo-terminal, in a thread.

    Parameters
    ----------
    firmware : SimFirmware
        The firmware to serve.

    Examples
    --------
    >>> with PtyFirmware(SimFirmware()) as pty:  # doctest: +SKIP
    ...     link = SerialMcuLink(pty.port)
    """

    def __init__(self, firmware: SimFirmware) -> None:
        self.firmware = firmware
        self._master = -1
        self._slave = -1
        self._wake_r = -1
        self._wake_w = -1
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.port = ""
        #: bytes dropped because the host did not read them (like a UART overrun)
        self.overruns = 0

    def start(self) -> PtyFirmware:
        """Open the pseudo-terminal and start serving; returns self."""
        if self._thread is not None:
            raise RuntimeError("PtyFirmware already started")
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        tty.setraw(self._master)
        os.set_blocking(self._master, False)
        self.port = os.ttyname(self._slave)
        self._wake_r, self._wake_w = os.pipe()
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name=f"sim-mcu {self.port}", daemon=True)
        self._thread.start()
        log.info("sim firmware serving on %s", self.port)
        return self

    def close(self) -> None:
        """Stop serving and close the pseudo-terminal."""
        if self._thread is None:
            return
        self._stop.set()
        os.write(self._wake_w, b"x")
        self._thread.join(timeout=5.0)
        self._thread = None
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._master = self._slave = self._wake_r = self._wake_w = -1

    def __enter__(self) -> PtyFirmware:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _serve(self) -> None:
        pending: list[tuple[int, int, bytes]] = []  # (send_at_ns, order, data)
        order = 0
        fw = self.firmware
        while not self._stop.is_set():
            now = fw.now_ns()
            while pending and pending[0][0] <= now:
                self._write(heapq.heappop(pending)[2])
            timeout = 0.2 if not pending else max(0.0, (pending[0][0] - now) * 1e-9)
            if fw.moving:  # the control loop runs every odometry step while the tracks turn
                fw.tick()
                timeout = min(timeout, fw.settings.odometry.step_s)
            readable, _, _ = select.select([self._master, self._wake_r], [], [], timeout)
            if self._master not in readable:
                continue
            try:
                data = os.read(self._master, 4096)
            except BlockingIOError:
                continue
            except OSError as exc:
                if exc.errno == errno.EIO:  # no slave end open: wait for one
                    time.sleep(0.01)
                    continue
                raise
            try:
                outgoing = fw.receive(data)
            except Exception:  # a firmware bug must not silently kill the port
                log.exception("sim firmware: error handling %d bytes", len(data))
                continue
            for item in outgoing:
                heapq.heappush(pending, (item.send_at_ns, order, item.data))
                order += 1

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                n = os.write(self._master, view)
            except BlockingIOError:
                self.overruns += len(view)
                log.debug("sim firmware: host not reading, %d bytes dropped", len(view))
                return
            view = view[n:]
