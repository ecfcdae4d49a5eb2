"""The C reference firmware's host build (``firmware/``) as a simulated robot's microcontroller.

:class:`HostFirmware` runs ``triscan-fw-host`` (``make -C firmware host``) behind a real
pseudo-terminal: this process opens the pty and keeps both ends; the firmware process gets the
master end (``--fd``), the agent opens the slave path with pyserial as it would a UART. Killing
and restarting the process (:meth:`HostFirmware.kill`, :meth:`HostFirmware.restart`) is a power
cut and a power-on: the port stays, the agent sees silence and then a BOOT notice.

The firmware writes what its simulated hardware does to a side channel (``--state FILE``, one
text line per event; ``firmware/src/host.c`` documents the lines). :class:`HostFirmware` reads it
and answers the same views as :class:`~triscan.sim_scenes.mcu_sim.SimFirmware` — ``laser_on``,
``laser_power_mw``, ``joint_rad``, ``true_pose``, ``next_frame_ns`` ... — so the simulated camera
renders what the C firmware does. A question about time ``t`` waits until the firmware has
reported the frame boundary at or after ``t`` (its ``F`` line), so a laser change applied at that
boundary is never missed.
"""

from __future__ import annotations

import bisect
import logging
import math
import os
import shutil
import subprocess
import threading
import time
import tty
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

from triscan.agent import mcu_protocol as mp
from triscan.sim_scenes.mcu_sim import FirmwareSettings, FrameGrid, LaserChange

log = logging.getLogger(__name__)

#: where ``make -C firmware`` puts the host build, relative to the repository
DEFAULT_BINARY = Path(__file__).resolve().parents[1] / "firmware" / "build" / "host" / "triscan-fw-host"
#: environment variable naming another host build
BINARY_ENV = "TRISCAN_FIRMWARE_HOST"
#: keep this many laser changes, joint moves and track segments (older ones are forgotten)
_HISTORY = 4096
#: longest a view waits for the firmware to report a frame boundary, s
_VIEW_WAIT_S = 0.5


def find_binary(binary: str | os.PathLike[str] | None = None) -> Path:
    """The host build to run: ``binary``, else ``$TRISCAN_FIRMWARE_HOST``, else the repository's build.

    Raises
    ------
    FileNotFoundError
        Naming the path tried and how to build it.
    """
    path = Path(binary or os.environ.get(BINARY_ENV) or DEFAULT_BINARY)
    if not path.is_file() and shutil.which(str(path)) is None:
        raise FileNotFoundError(f"no firmware host build at {path}: run `make -C firmware host`"
                                f" (or set {BINARY_ENV})")
    return path


@dataclass(frozen=True, slots=True)
class FirmwareCounts:
    """The C firmware's counters since its process started (its ``C`` lines), all boots together."""

    commands: int = 0
    executed: int = 0
    duplicates: int = 0
    nacks: int = 0
    bad_frames: int = 0
    injected: int = 0


@dataclass(frozen=True, slots=True)
class _JointMove:
    start_ns: int
    start_rad: float
    target_rad: float
    speed_rad_s: float


@dataclass(frozen=True, slots=True)
class _Tracks:
    start_ns: int
    x_m: float
    y_m: float
    yaw_rad: float
    v_m_s: float
    omega_rad_s: float


def settings_args(settings: FirmwareSettings) -> list[str]:
    """Command-line options of ``triscan-fw-host`` for what it shares with :class:`FirmwareSettings`.

    Fault injection by rate and schedule maps too, except ``reset_at``: a spontaneous reset is
    ``--hang-at`` (the main loop stops and the watchdog restarts the firmware).
    """
    s, j, f = settings, settings.joint, settings.faults
    args = [
        "--frame-period-ns", str(round(s.frame_period_s * 1e9)),
        "--seed", str(s.seed), "--boot-ms", f"{s.boot_time_s * 1e3:g}",
        "--joint-rad", f"{j.initial_rad:.9g}", "--joint-speed-dps", f"{math.degrees(j.speed_rad_s):.9g}",
        "--settle-ms", str(round(j.settle_s * 1e3)),
        "--laser-uw", str(round(s.laser_power_mw * 1000)), "--laser-max-uw", str(round(s.laser_max_power_mw * 1000)),
        "--max-v", f"{s.odometry.max_v_m_s:g}", "--max-omega", f"{s.odometry.max_omega_rad_s:g}",
        "--pose", f"{s.initial_x_m:.9g},{s.initial_y_m:.9g},{s.initial_yaw_rad:.9g}",
        "--sigma", ",".join(f"{e:.9g}" for e in s.initial_sigma),
        "--battery-v", f"{s.battery_v:g}", "--battery-drain-v-s", f"{s.battery_drain_v_s:g}",
        "--low-battery-v", f"{s.low_battery_v:g}", "--temperature-c", f"{s.temperature_c:g}",
        "--noise-bytes", str(f.noise_bytes), "--delay-ms", f"{f.delay_s * 1e3:g}",
    ]  # fmt: skip
    if s.frame_epoch_ns is not None:
        args += ["--frame-epoch-ns", str(int(s.frame_epoch_ns))]
    for kind, flag in (("drop", "--drop-at"), ("noise", "--noise-at"), ("truncate", "--truncate-at"),
                       ("delay", "--delay-at"), ("reset", "--hang-at")):
        at = getattr(f, f"{kind}_at")
        if at:
            args += [flag, ",".join(str(i) for i in sorted(at))]
    for kind in ("drop", "noise", "truncate"):
        rate = getattr(f, f"{kind}_rate")
        if rate:
            args += [f"--{kind}-rate", f"{rate:g}"]
    if f.delay_rate or f.reset_rate:
        raise ValueError("the C firmware injects delays and resets by schedule only (delay_at, reset_at)")
    return args


class HostFirmware(FrameGrid):
    """``triscan-fw-host`` behind a pseudo-terminal, with the views a simulated camera asks.

    Parameters
    ----------
    state_dir : path
        Folder for the side-channel file (``mcu-state.txt``).
    settings : FirmwareSettings, optional
        Behaviour shared with the Python simulated firmware (see :func:`settings_args`).
    binary : path, optional
        The host build (see :func:`find_binary`).
    extra_args : sequence of str
        More ``triscan-fw-host`` options (e.g. ``["--watchdog-ms", "60"]``).
    """

    def __init__(self, state_dir: str | os.PathLike[str], settings: FirmwareSettings | None = None, *,
                 binary: str | os.PathLike[str] | None = None, extra_args: tuple[str, ...] | list[str] = ()) -> None:
        self.settings = settings or FirmwareSettings()
        self.binary = find_binary(binary)
        self.extra_args = list(extra_args)
        self.state_path = Path(state_dir) / "mcu-state.txt"
        self.state_path.write_bytes(b"")
        self._master, self._slave = os.openpty()
        tty.setraw(self._master)
        tty.setraw(self._slave)
        #: the slave path the agent opens
        self.port = os.ttyname(self._slave)
        self._lock = threading.RLock()
        self._offset = 0
        self._partial = b""
        self._epoch_ns = 0
        self._period_ns = max(1, round(self.settings.frame_period_s * 1e9))
        self._reported_ns = -1
        self._lasers: dict[int, list[LaserChange]] = {0: [], 1: []}
        self._joint: list[_JointMove] = [_JointMove(0, self.settings.joint.initial_rad,
                                                    self.settings.joint.initial_rad, 1.0)]
        s0 = self.settings
        self._tracks: list[_Tracks] = [_Tracks(0, s0.initial_x_m, s0.initial_y_m, s0.initial_yaw_rad, 0.0, 0.0)]
        self._wheel_base_m = 0.08
        self._boots: list[tuple[int, int, int]] = []  # (t_ns, boot_id, reason)
        self._counts = FirmwareCounts()
        self._proc: subprocess.Popen[bytes] | None = None
        try:
            self._spawn([])
        except BaseException:
            self.close()
            raise

    # ----------------------------------------------------------------- process

    def _spawn(self, more: list[str]) -> None:
        boots = len(self._boots)
        args = [str(self.binary), "--fd", str(self._master), "--state", str(self.state_path),
                *settings_args(self.settings), *self.extra_args, *more]
        self._proc = subprocess.Popen(args, pass_fds=(self._master,), stdin=subprocess.DEVNULL,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 10.0
        while len(self._boots) == boots:
            self._read()
            if self._proc.poll() is not None:
                err = self._proc.stderr.read().decode(errors="replace") if self._proc.stderr else ""
                code, self._proc = self._proc.returncode, None
                raise RuntimeError(f"{self.binary} exited with {code}: {err.strip()}")
            if time.monotonic() > deadline:
                self.kill()
                raise RuntimeError(f"{self.binary} sent no BOOT within 10 s")
            time.sleep(0.005)
        log.info("C firmware (pid %d) serving on %s", self._proc.pid, self.port)

    @property
    def pid(self) -> int:
        """The firmware process's id."""
        return self._proc.pid if self._proc is not None else -1

    def kill(self) -> None:
        """Cut the power: the process dies at once (SIGKILL); its outputs go dark."""
        if self._proc is None:
            return
        self._proc.kill()
        self._proc.wait(5.0)
        if self._proc.stderr:
            self._proc.stderr.close()
        self._proc = None
        now = time.monotonic_ns()
        with self._lock:
            self._read()
            for history in self._lasers.values():  # an unpowered driver: dark
                _append(history, LaserChange(now, now, False, self.settings.laser_power_mw))
            self._add_tracks(now, 0.0, 0.0)

    def restart(self, *more_args: str) -> None:
        """Power on again (after :meth:`kill`): same port, same camera frame grid, joint where it stopped."""
        if self._proc is not None:
            self.kill()
        now = time.monotonic_ns()
        self._spawn(["--frame-epoch-ns", str(self._epoch_ns), "--joint-rad", f"{self.joint_rad(now):.9f}",
                     *more_args])

    def close(self) -> None:
        """Stop the process and close the pseudo-terminal."""
        if self._proc is not None:
            self._proc.terminate()
            try:
                self._proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(5.0)
            if self._proc.stderr:
                self._proc.stderr.close()
            self._proc = None
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
        self._master = self._slave = -1

    def __enter__(self) -> HostFirmware:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # ----------------------------------------------------------------- side channel

    def _read(self) -> None:
        with self._lock:
            with open(self.state_path, "rb") as f:
                f.seek(self._offset)
                data = f.read()
            self._offset += len(data)
            lines = (self._partial + data).split(b"\n")
            self._partial = lines.pop()
            for line in lines:
                self._line(line.decode("ascii", errors="replace").split())

    def _line(self, w: list[str]) -> None:
        if not w:
            return
        kind, t = w[0], int(w[1])
        if kind == "H":
            self._epoch_ns, self._period_ns, self._wheel_base_m = t, int(w[2]), float(w[3])
        elif kind == "F":
            self._reported_ns = max(self._reported_ns, t)
        elif kind == "L":
            power_mw = int(w[4]) / 1000.0
            _append(self._lasers[int(w[2])], LaserChange(t, t, w[3] == "1", power_mw))
        elif kind == "J":
            _append(self._joint, _JointMove(t, float(w[2]), float(w[3]), float(w[4])))
        elif kind == "D":
            left, right = float(w[2]), float(w[3])
            self._add_tracks(t, 0.5 * (left + right), (right - left) / self._wheel_base_m)
        elif kind == "B":
            self._boots.append((t, int(w[2]), int(w[3])))
        elif kind == "C":
            self._counts = FirmwareCounts(*(int(v) for v in w[2:8]))

    def _add_tracks(self, t: int, v: float, omega: float) -> None:
        x, y, yaw = _integrate(self._tracks[-1], t)
        _append(self._tracks, _Tracks(t, x, y, yaw, v, omega))

    def _wait_for(self, t_ns: int) -> None:
        """Read until the firmware has reported the frame boundary at or after ``t_ns``."""
        self._read()
        deadline = time.monotonic() + _VIEW_WAIT_S + max(0.0, (t_ns - time.monotonic_ns()) * 1e-9)
        while self._reported_ns < t_ns and self._proc is not None and time.monotonic() < deadline:
            time.sleep(0.001)
            self._read()

    # ----------------------------------------------------------------- views (as SimFirmware's)

    def now_ns(self) -> int:
        """The firmware clock (CLOCK_MONOTONIC, as ``time.monotonic_ns``), ns."""
        return time.monotonic_ns()

    def laser_history(self, scanner: mp.Scanner | str) -> list[LaserChange]:
        """The laser outputs of ``scanner`` the firmware reported, oldest first (boots included)."""
        self._read()
        with self._lock:
            return list(self._lasers[int(mp.Scanner.parse(scanner))])

    def _laser_at(self, scanner: mp.Scanner | str, t_ns: int) -> LaserChange | None:
        self._wait_for(t_ns)
        with self._lock:
            history = self._lasers[int(mp.Scanner.parse(scanner))]
            i = bisect.bisect_right(history, t_ns, key=lambda c: c.effective_ns) - 1
            return history[i] if i >= 0 else None

    def laser_on(self, scanner: mp.Scanner | str, t_ns: int) -> bool:
        """Whether ``scanner``'s laser is lit at ``t_ns``."""
        change = self._laser_at(scanner, t_ns)
        return change is not None and change.on

    def laser_power_mw(self, scanner: mp.Scanner | str, t_ns: int) -> float:
        """Emitted power at ``t_ns``, mW (0 when off)."""
        change = self._laser_at(scanner, t_ns)
        return change.power_mw if change is not None and change.on else 0.0

    def joint_rad(self, t_ns: int) -> float:
        """True joint angle at ``t_ns`` (the simulated servo's), rad."""
        self._read()
        with self._lock:
            i = bisect.bisect_right(self._joint, t_ns, key=lambda m: m.start_ns) - 1
            move = self._joint[max(i, 0)]
        travel = move.speed_rad_s * max(0, t_ns - move.start_ns) * 1e-9
        delta = move.target_rad - move.start_rad
        return move.target_rad if abs(delta) <= travel else move.start_rad + math.copysign(travel, delta)

    def true_pose(self, t_ns: int) -> tuple[float, float, float]:
        """Where the tracks really took the robot at ``t_ns``: (x m, y m, yaw rad) in ``odom``."""
        self._read()
        with self._lock:
            i = bisect.bisect_right(self._tracks, t_ns, key=lambda s: s.start_ns) - 1
            seg = self._tracks[max(i, 0)]
        return _integrate(seg, t_ns)

    def _caught_up(self) -> None:
        """Read until the side channel has reported a frame boundary after now: what the firmware did
        before this call (a reply the caller already holds, a BOOT notice) is then written."""
        self._wait_for(time.monotonic_ns())

    @property
    def boot_id(self) -> int:
        """Boot id of the firmware's last BOOT notice."""
        self._caught_up()
        return self._boots[-1][1]

    @property
    def boots(self) -> list[tuple[int, int, int]]:
        """Every BOOT notice so far: (t_ns, boot_id, reason)."""
        self._caught_up()
        return list(self._boots)

    @property
    def counters(self) -> FirmwareCounts:
        """The firmware's own counters (commands, executed, duplicates, ...)."""
        self._caught_up()
        return self._counts


def _append(history: list, item: object) -> None:
    history.append(item)
    if len(history) > _HISTORY:
        del history[: len(history) - _HISTORY]


def _integrate(seg: _Tracks, t_ns: int) -> tuple[float, float, float]:
    dt = max(0, t_ns - seg.start_ns) * 1e-9
    v, w, yaw = seg.v_m_s, seg.omega_rad_s, seg.yaw_rad
    if abs(w) < 1e-9:
        return seg.x_m + v * dt * math.cos(yaw), seg.y_m + v * dt * math.sin(yaw), yaw
    yaw1 = yaw + w * dt
    r = v / w
    return seg.x_m + r * (math.sin(yaw1) - math.sin(yaw)), seg.y_m - r * (math.cos(yaw1) - math.cos(yaw)), yaw1
