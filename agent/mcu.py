"""The link to the robot's microcontroller: the :class:`McuLink` interface and its pyserial implementation.

The agent codes against :class:`McuLink`; :class:`SerialMcuLink` speaks the framed protocol of
:mod:`triscan.agent.mcu_protocol` (COBS, CRC-16/CCITT-FALSE, sequence numbers, ACK/NACK) over
anything ``serial.serial_for_url`` opens: a UART (``/dev/ttyUSB0``), a pseudo-terminal such as
the simulated firmware's, or ``loop://``. Each command is sent, its reply awaited for
``timeout_s`` and sent again (same sequence number, so the firmware answers a repeat from its
cache instead of acting twice) up to ``retries`` times; then :class:`LinkTimeout` names the port
and the command. A NACK raises :class:`CommandRejected`. Noise, cut frames and bad CRCs are
skipped by the packetizer and counted in :attr:`SerialMcuLink.counters`.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from types import TracebackType
from typing import Protocol, runtime_checkable

import serial

from triscan.agent import mcu_protocol as mp
from triscan.agent.mcu_protocol import McuStatus, OdometryPose, Scanner
from triscan.protocol.errors import TriscanError

log = logging.getLogger(__name__)

__all__ = [
    "JOINT_TOLERANCE_RAD",
    "CommandRejected",
    "LinkCounters",
    "LinkError",
    "LinkTimeout",
    "McuLink",
    "McuStatus",
    "OdometryPose",
    "Scanner",
    "SerialMcuLink",
]

#: default tolerance of :meth:`McuLink.move_joint`: one encoder count (0.1°, SCANNER.md), rad
JOINT_TOLERANCE_RAD = math.radians(0.1)
#: longest a read blocks while waiting for a reply, s
_POLL_S = 0.005


class LinkError(TriscanError):
    """The microcontroller link failed.

    Attributes
    ----------
    port : str
        The port the link was opened on.
    command : str
        The last command sent (its type name), or ``"open"``.
    """

    def __init__(self, message: str, *, port: str, command: str) -> None:
        super().__init__(f"{port}: {command}: {message}")
        self.port = port
        self.command = command


class LinkTimeout(LinkError):
    """No valid reply after every retry.

    Attributes
    ----------
    attempts : int
        How many times the command was sent.
    """

    def __init__(self, message: str, *, port: str, command: str, attempts: int) -> None:
        super().__init__(message, port=port, command=command)
        self.attempts = attempts


class CommandRejected(LinkError):
    """The firmware answered NACK.

    Attributes
    ----------
    code : mp.NackCode | int
        Its error code.
    """

    def __init__(self, message: str, *, port: str, command: str, code: mp.NackCode | int) -> None:
        super().__init__(message, port=port, command=command)
        self.code = code


@dataclass(frozen=True, slots=True)
class LinkCounters:
    """Health of a link since it was opened (for RobotStatus and logs).

    Attributes
    ----------
    commands : int
        Commands issued (each counted once, however often it was sent).
    retries : int
        Extra sends after a timeout or a BUSY NACK.
    timeouts : int
        Waits for a reply that ran out.
    nacks : int
        NACKs received.
    crc_errors : int
        Received frames with a bad CRC.
    resyncs : int
        Times the receiver dropped bytes (noise, cut frames, bad CRC, overlong runs) and
        resynchronised at the next delimiter.
    bytes_skipped : int
        Received bytes thrown away.
    stale_replies : int
        Valid replies that answered an older command (after a delay) or made no sense, ignored.
    resets : int
        Unexpected firmware restarts (BOOT notices not caused by :meth:`McuLink.reset`).
    """

    commands: int = 0
    retries: int = 0
    timeouts: int = 0
    nacks: int = 0
    crc_errors: int = 0
    resyncs: int = 0
    bytes_skipped: int = 0
    stale_replies: int = 0
    resets: int = 0


@runtime_checkable
class McuLink(Protocol):
    """What the agent needs from the robot's microcontroller. Angles in rad, speeds in SI."""

    def set_laser(self, scanner: Scanner | str, on: bool, power_mw: float | None = None) -> None:
        """Switch ``scanner``'s laser (``"front"``/``"rear"``); it changes at the next camera frame."""
        ...

    def set_joint(self, angle_rad: float) -> None:
        """Command the bending joint; returns at once (see :meth:`move_joint`)."""
        ...

    def read_joint(self) -> float:
        """Encoder reading of the bending joint, rad."""
        ...

    def move_joint(self, angle_rad: float, settle_s: float = 0.05, timeout_s: float = 2.0) -> float:
        """Command the joint, poll the encoder until it has settled there; return the reading, rad."""
        ...

    def drive(self, v_m_s: float, omega_rad_s: float) -> None:
        """Drive at ``v_m_s`` forward and ``omega_rad_s`` about z (left positive)."""
        ...

    def stop(self) -> None:
        """Stop the tracks."""
        ...

    def read_odometry(self) -> OdometryPose:
        """The firmware's dead-reckoned pose with its covariance."""
        ...

    def read_status(self) -> McuStatus:
        """Battery voltage, temperature, faults, uptime."""
        ...

    def reset(self) -> None:
        """Restart the firmware and wait until it is back."""
        ...

    def close(self) -> None:
        """Release the link."""
        ...

    @property
    def counters(self) -> LinkCounters:
        """Retries, CRC errors, resyncs ... since the link was opened."""
        ...


class SerialMcuLink:
    """:class:`McuLink` over pyserial.

    Parameters
    ----------
    port : str
        Anything ``serial.serial_for_url`` opens: a device path, a pty path, ``loop://``.
    baudrate : int
        Bits per second (ignored by ptys).
    timeout_s : float
        Wait for each reply, s.
    retries : int
        Extra sends of a command before :class:`LinkTimeout`.
    boot_timeout_s : float
        Wait for the BOOT notice after :meth:`reset`, s.

    Raises
    ------
    LinkError
        If the port cannot be opened.
    """

    def __init__(
        self,
        port: str,
        baudrate: int = 115200,
        timeout_s: float = 0.1,
        retries: int = 3,
        *,
        boot_timeout_s: float = 1.0,
    ) -> None:
        if not timeout_s > 0:
            raise ValueError(f"expected timeout_s > 0, got {timeout_s}")
        if retries < 0:
            raise ValueError(f"expected retries >= 0, got {retries}")
        self.port = port
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.boot_timeout_s = float(boot_timeout_s)
        self._lock = threading.RLock()
        self._packetizer = mp.Packetizer()
        self._seq = int.from_bytes(os.urandom(2), "little")
        self._counts = dict.fromkeys(("commands", "retries", "timeouts", "nacks", "stale_replies", "resets"), 0)
        self._boot_count = 0
        #: the last BOOT notice received, if any
        self.last_boot: mp.Boot | None = None
        try:
            # reads wake at least every _POLL_S so a wait ends close to its deadline; a byte that
            # arrives ends a read at once, so this costs no latency
            self._serial = serial.serial_for_url(
                port, baudrate=baudrate, timeout=min(_POLL_S, self.timeout_s), write_timeout=max(1.0, self.timeout_s)
            )
            self._serial.reset_input_buffer()
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkError(f"cannot open the port: {exc}", port=port, command="open") from exc
        log.info("MCU link open on %s at %d Bd", port, baudrate)

    # ----------------------------------------------------------------- McuLink

    def set_laser(self, scanner: Scanner | str, on: bool, power_mw: float | None = None) -> None:
        self._transact(mp.SetLaser(Scanner.parse(scanner), on, power_mw))

    def set_joint(self, angle_rad: float) -> None:
        self._transact(mp.SetJoint(angle_rad))

    def read_joint(self) -> float:
        return self.read_joint_state().angle_rad

    def read_joint_state(self) -> mp.JointState:
        """Encoder reading, target and the moving flag of the joint."""
        return self._body(self._transact(mp.ReadJoint()), mp.JointState)

    def move_joint(
        self,
        angle_rad: float,
        settle_s: float = 0.05,
        timeout_s: float = 2.0,
        *,
        tolerance_rad: float = JOINT_TOLERANCE_RAD,
        poll_s: float = 0.01,
    ) -> float:
        """Command the joint, then poll until it reads within ``tolerance_rad`` of the target,
        reports not moving, and stays so for ``settle_s``.

        Returns
        -------
        float
            The settled encoder reading, rad.

        Raises
        ------
        LinkTimeout
            If it has not settled after ``timeout_s``.
        """
        with self._lock:
            ack = self._transact(mp.SetJoint(angle_rad))
            target = ack.body.target_rad if isinstance(ack.body, mp.JointState) else angle_rad
            deadline = time.monotonic() + timeout_s
            stable_since: float | None = None
            state = self.read_joint_state()
            while True:
                now = time.monotonic()
                if not state.moving and abs(state.angle_rad - target) <= tolerance_rad:
                    stable_since = now if stable_since is None else stable_since
                    if now - stable_since >= settle_s:
                        return state.angle_rad
                else:
                    stable_since = None
                if now >= deadline:
                    raise LinkTimeout(
                        f"joint did not settle at {math.degrees(target):.2f} deg within {timeout_s} s"
                        f" (last reading {math.degrees(state.angle_rad):.2f} deg, moving={state.moving})",
                        port=self.port,
                        command="MOVE_JOINT",
                        attempts=1,
                    )
                time.sleep(poll_s)
                state = self.read_joint_state()

    def drive(self, v_m_s: float, omega_rad_s: float) -> None:
        self._transact(mp.Drive(v_m_s, omega_rad_s))

    def stop(self) -> None:
        self._transact(mp.Stop())

    def read_odometry(self) -> OdometryPose:
        return self._body(self._transact(mp.ReadOdometry()), OdometryPose)

    def read_status(self) -> McuStatus:
        return self._body(self._transact(mp.ReadStatus()), McuStatus)

    def reset(self) -> None:
        """Restart the firmware; waits up to ``boot_timeout_s`` for its BOOT notice."""
        with self._lock:
            boots = self._boot_count
            self._transact(mp.Reset(), boot_expected=True)
            deadline = time.monotonic() + self.boot_timeout_s
            while self._boot_count == boots and time.monotonic() < deadline:
                self._await(None, 0, deadline, boot_expected=True)
            if self._boot_count == boots:
                log.warning("%s: no BOOT notice within %.2f s of RESET", self.port, self.boot_timeout_s)

    def close(self) -> None:
        with self._lock:
            if self._serial.is_open:
                self._serial.close()
                log.info("MCU link on %s closed", self.port)

    @property
    def counters(self) -> LinkCounters:
        stats = self._packetizer.stats
        return LinkCounters(
            crc_errors=stats.crc_errors,
            resyncs=stats.resyncs,
            bytes_skipped=stats.bytes_skipped,
            **self._counts,
        )

    def __enter__(self) -> SerialMcuLink:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # ----------------------------------------------------------------- request / reply

    def _transact(self, command: mp.Command, *, boot_expected: bool = False) -> mp.Ack:
        name = mp.MsgType(command.msg_type).name
        with self._lock:
            if not self._serial.is_open:
                raise LinkError("the link is closed", port=self.port, command=name)
            self._seq = (self._seq + 1) % mp.SEQ_MODULO
            seq = self._seq
            wire = mp.encode_command(command, seq)
            self._counts["commands"] += 1
            attempts = 0
            while attempts <= self.retries:
                if attempts:
                    self._counts["retries"] += 1
                attempts += 1
                self._write(wire, name)
                boots = self._boot_count
                deadline = time.monotonic() + self.timeout_s
                reply = self._await(seq, int(command.msg_type), deadline, name=name, boot_expected=boot_expected)
                if reply is None:
                    if boot_expected and self._boot_count > boots:  # the reset happened, its ACK was lost
                        return mp.Ack(seq, int(command.msg_type))
                    self._counts["timeouts"] += 1
                    log.debug("%s: %s seq %d: no reply (attempt %d)", self.port, name, seq, attempts)
                    continue
                if isinstance(reply, mp.Nack):
                    self._counts["nacks"] += 1
                    if reply.code == mp.NackCode.BUSY and attempts <= self.retries:
                        time.sleep(self.timeout_s / 4)
                        continue
                    code = reply.code
                    code_name = code.name if isinstance(code, mp.NackCode) else str(code)
                    raise CommandRejected(
                        f"rejected by the firmware ({code_name})", port=self.port, command=name, code=code
                    )
                return reply
            raise LinkTimeout(
                f"no valid reply after {attempts} attempts of {self.timeout_s} s"
                f" (resyncs {self._packetizer.stats.resyncs}, resets {self._counts['resets']})",
                port=self.port,
                command=name,
                attempts=attempts,
            )

    def _body(self, ack: mp.Ack, kind: type[mp.ReplyBodyT]) -> mp.ReplyBodyT:
        if not isinstance(ack.body, kind):
            name = mp.MsgType(ack.command_type).name
            raise LinkError(f"expected a {kind.__name__} in the ACK, got {ack.body!r}", port=self.port, command=name)
        return ack.body

    def _write(self, wire: bytes, name: str) -> None:
        try:
            self._serial.write(wire)
            self._serial.flush()
        except (serial.SerialException, OSError) as exc:
            raise LinkError(f"write failed: {exc}", port=self.port, command=name) from exc

    def _await(
        self,
        seq: int | None,
        command_type: int,
        deadline: float,
        *,
        name: str = "RESET",
        boot_expected: bool = False,
    ) -> mp.Ack | mp.Nack | None:
        """Read until the reply to ``seq`` comes (returned) or ``deadline`` passes (None).

        BOOT notices are recorded and counted as resets, unless ``boot_expected``: then the wait
        ends at the BOOT (None). Replies to other commands are counted stale and dropped.
        """
        ser = self._serial
        while True:
            if time.monotonic() >= deadline:
                return None
            try:
                data = ser.read(max(1, ser.in_waiting))
            except (serial.SerialException, OSError) as exc:
                raise LinkError(f"read failed: {exc}", port=self.port, command=name) from exc
            for frame in self._packetizer.feed(data):
                try:
                    reply = mp.decode_reply(frame)
                except mp.FrameError as exc:
                    self._counts["stale_replies"] += 1
                    log.debug("%s: ignoring a frame that is no reply: %s", self.port, exc)
                    continue
                if isinstance(reply, mp.Boot):
                    self._boot_count += 1
                    self.last_boot = reply
                    if not boot_expected:
                        self._counts["resets"] += 1
                        log.warning(
                            "%s: the MCU restarted (%s, boot id %08x) while waiting for %s",
                            self.port, getattr(reply.reason, "name", reply.reason), reply.boot_id, name,
                        )  # fmt: skip
                    else:
                        return None
                    continue
                if reply.seq == seq and reply.command_type == command_type:
                    return reply
                self._counts["stale_replies"] += 1
                log.debug("%s: stale reply seq %d (waiting for %s)", self.port, reply.seq, seq)
