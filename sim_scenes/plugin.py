"""The simulator as the agent's hardware: ``triscan-agent --sim SCENE`` loads :func:`open_sim`.

For one robot of a scene it starts the simulated microcontroller on a pseudo-terminal (the
agent speaks to it through pyserial, as to a UART) and gives one rendered camera per scanner.
The cameras run on the firmware's clock at 30 frames/s in real time: a frame is exposed at a
frame boundary, and what it shows (laser on or off, joint angle) is what the firmware says at
that instant, so the agent's laser switching and frame flushing are exercised as on hardware.

The robot does not know its pose exactly: the firmware's odometry starts from the scene's pose
plus a seeded error (``odometry_error`` = σ of x and y in metres, σ of yaw in radians), which
the fusion service's per-robot alignment is there to remove.

The robot drives: the firmware moves it on DRIVE (within its tracks' acceleration, odometry
drifting with wheel slip) and the cameras render from its true pose at every frame
(:meth:`SimRobot.true_pose`). Its body bumps into what it cannot drive over and falls into pits
(:mod:`~triscan.sim_scenes.contact`; the firmware's BUMP and FALL faults), and into the other
robots: those simulated in the same process (:meth:`SimRobot.see_lasers_of`) where they truly
are, the scene's other robots where the scene put them. Other robots' cubes are rendered where
the scene put them; their lasers where they truly are (in process). The C firmware drives the
cameras too but knows no contacts.

Tests and benchmarks shape the firmware through ``firmware_settings`` (any
:class:`~triscan.sim_scenes.mcu_sim.FirmwareSettings`; its pose and seed are replaced by the
scene's) and ``faults`` (a :class:`~triscan.sim_scenes.mcu_sim.FaultSettings`, or a dict of
its fields, e.g. ``{"noise_rate": 0.05, "reset_at": {40}}``).

``firmware="c"`` runs the C reference firmware's host build (``firmware/``, see
:mod:`triscan.sim_scenes.c_firmware`) instead of the Python one: the agent speaks to the C code
on the pty and the cameras render what its side channel says the lasers and joint do.
``triscan-agent --sim`` takes it from the environment: ``TRISCAN_SIM_FIRMWARE=c`` (or the path
of a host build).
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import tempfile
import time
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np

from triscan.agent.camera import Exposure, Frame
from triscan.agent.odometry import compose, inverse
from triscan.agent.optics import ScannerGeometry
from triscan.sim_scenes.c_firmware import HostFirmware
from triscan.sim_scenes.camera import SimCamera
from triscan.sim_scenes.contact import Contact, ContactModel, body_shape
from triscan.sim_scenes.mcu_sim import FaultSettings, FirmwareSettings, PtyFirmware, SimFirmware
from triscan.sim_scenes.other_lasers import LaserAt, RobotLaser
from triscan.sim_scenes.render import Renderer
from triscan.sim_scenes.scene import load_scene
from triscan.sim_scenes.shapes import Shape
from triscan.sim_scenes.world import World

log = logging.getLogger(__name__)

#: environment variable choosing the simulated robots' firmware: "python" (default), "c" or a host build's path
FIRMWARE_ENV = "TRISCAN_SIM_FIRMWARE"

#: default odometry error at start: 10 mm in x and y, 1 degree in yaw (1 σ)
DEFAULT_ODOMETRY_ERROR = (0.004, 0.004, math.radians(0.4))


class FirmwareClockCamera:
    """A :class:`~triscan.agent.camera.CameraSource` exposing frames on the firmware's clock.

    Each grab waits for the next frame boundary of the firmware (``realtime``) and renders
    the world as the firmware has it then; ``flush(n)`` lets ``n`` frames pass unseen. A frame
    of an exposure longer than the period takes whole periods; frames that went by while nobody
    grabbed count towards the exposure latency (the sensor streams on).
    """

    def __init__(self, camera: SimCamera, firmware: SimFirmware | HostFirmware, realtime: bool = True) -> None:
        self.camera = camera
        self.firmware = firmware
        self.realtime = realtime
        self._next_ns = firmware.next_frame_ns(firmware.now_ns())

    @property
    def width_px(self) -> int:
        return self.camera.width_px

    @property
    def height_px(self) -> int:
        return self.camera.height_px

    def _catch_up(self) -> None:
        """Count the frames the sensor read out while nobody grabbed (they age an exposure change)."""
        fw = self.firmware
        skipped = (fw.next_frame_ns(fw.now_ns()) - self._next_ns) // fw.frame_period_ns
        if skipped > 0:
            self.camera.pass_frames(int(skipped))
            self._next_ns += int(skipped) * fw.frame_period_ns

    def _advance(self) -> int:
        fw = self.firmware
        self._catch_up()
        t = max(self._next_ns, fw.next_frame_ns(fw.now_ns()))
        if self.realtime:
            wait = (t - fw.now_ns()) / 1e9
            if wait > 0:
                time.sleep(wait)
        self._next_ns = t + self.camera.frame_periods_of(self.camera.next_exposure()) * fw.frame_period_ns
        return t

    def resync(self) -> None:
        """Realign to the firmware's clock: the next frame is the next boundary from now.

        A camera run with ``realtime=False`` gets ahead of the wall clock; call this before
        switching it back to real time.
        """
        self._next_ns = self.firmware.next_frame_ns(self.firmware.now_ns())

    def grab(self) -> Frame:
        self.camera.t_ns = self._advance()
        return self.camera.grab()

    def flush(self, n: int = 1) -> None:
        for _ in range(max(0, int(n))):
            self._advance()
            self.camera.pass_frames(1)
            self.camera.index += 1

    @property
    def exposure(self) -> Exposure | None:
        return self.camera.exposure

    @property
    def exposure_latency_frames(self) -> int:
        return self.camera.exposure_latency_frames

    def set_exposure(self, exposure: Exposure) -> Exposure:
        self._catch_up()  # the frames before the change do not count towards its latency
        return self.camera.set_exposure(exposure)

    def close(self) -> None:
        self.camera.close()


def fault_settings(faults: FaultSettings | Mapping[str, Any] | None) -> FaultSettings:
    """A :class:`FaultSettings` from itself, a dict of its fields, or None (no faults).

    Raises
    ------
    ValueError
        For an unknown field name, naming the known ones.
    """
    if faults is None:
        return FaultSettings()
    if isinstance(faults, FaultSettings):
        return faults
    known = set(FaultSettings.__dataclass_fields__)
    bad = set(faults) - known
    if bad:
        raise ValueError(f"faults: unknown field(s) {sorted(bad)}; expected some of {sorted(known)}")
    return FaultSettings(**dict(faults))


class SimRobot:
    """One simulated robot: its MCU on a pty and its rendered cameras.

    Parameters
    ----------
    scene : str
        A scene path or a shipped scene name.
    robot_id : str
        The robot of the scene.
    seed : int
        Seeds the odometry error, the firmware (noise, faults) and the renderer.
    realtime : bool
        Cameras wait for the firmware's frame boundaries (30 frames/s); False renders at once.
    odometry_error : (float, float, float)
        σ of the start pose's error: x, y in m, yaw in rad.
    firmware_settings : FirmwareSettings, optional
        Firmware behaviour (joint speed, boot time, ...); pose and seed come from the scene.
    faults : FaultSettings or dict, optional
        Faults to inject; overrides ``firmware_settings.faults``.
    firmware : "python" or "c"
        The simulated firmware (``mcu_sim``) or the C reference firmware's host build.
    firmware_binary : path, optional
        The host build for ``firmware="c"`` (default: ``$TRISCAN_FIRMWARE_HOST`` or the repository's).
    firmware_args : sequence of str
        More ``triscan-fw-host`` options for ``firmware="c"`` (e.g. ``("--watchdog-ms", "60")``).
    firmware_state_dir : path, optional
        Folder for the C firmware's side-channel file; None: a temporary folder, removed at close.
    """

    def __init__(self, scene: str, robot_id: str, *, seed: int = 0, realtime: bool = True,
                 odometry_error: tuple[float, float, float] = DEFAULT_ODOMETRY_ERROR,
                 firmware_settings: FirmwareSettings | None = None,
                 faults: FaultSettings | Mapping[str, Any] | None = None, firmware: str = "python",
                 firmware_binary: str | None = None, firmware_args: tuple[str, ...] = (),
                 firmware_state_dir: str | os.PathLike[str] | None = None) -> None:
        self.scene = load_scene(scene)
        self.robot = self.scene.robot(robot_id)
        rng = np.random.default_rng([seed, 17])
        ex, ey, eyaw = (float(e) * float(rng.standard_normal()) for e in odometry_error)
        self.odometry_offset = (ex, ey, eyaw)
        r = self.robot
        base = firmware_settings or FirmwareSettings()
        settings = replace(
            base, initial_x_m=r.x_m + ex, initial_y_m=r.y_m + ey,
            initial_sigma=(float(odometry_error[0]), float(odometry_error[1]), float(odometry_error[2])),
            initial_yaw_rad=math.atan2(math.sin(r.yaw_rad + eyaw), math.cos(r.yaw_rad + eyaw)), seed=seed,
            faults=fault_settings(faults) if faults is not None else base.faults,
        )  # fmt: skip
        # the firmware integrates the true motion from where it believes it starts (odom); the
        # world needs it in map: map_T_odom takes the believed start pose to the scene's
        self._map_T_odom = compose((r.x_m, r.y_m, r.yaw_rad), inverse(
            (settings.initial_x_m, settings.initial_y_m, settings.initial_yaw_rad)))
        self._peers: list[SimRobot] = []
        self.contacts = ContactModel(self.scene)
        self._state_dir: str | None = None
        self._pty: PtyFirmware | None = None
        self.firmware: SimFirmware | HostFirmware
        if firmware == "c":
            if firmware_state_dir is None:
                self._state_dir = tempfile.mkdtemp(prefix="triscan-mcu-")  # removed at close
            state_dir = firmware_state_dir if firmware_state_dir is not None else self._state_dir
            assert state_dir is not None
            self.firmware = HostFirmware(state_dir, settings, binary=firmware_binary, extra_args=firmware_args)
            port = self.firmware.port
        elif firmware == "python":
            self.firmware = SimFirmware(settings, contact=self._contact_at)  # the world's part of its physics
            self._pty = PtyFirmware(self.firmware).start()
            port = self._pty.port
        else:
            raise ValueError(f"firmware: expected 'python' or 'c', got {firmware!r}")
        self._port = port
        self._world = World(self.scene)
        self._seed = seed
        self._realtime = realtime
        self._cameras: dict[str, FirmwareClockCamera] = {}
        self._other_lasers: list[LaserAt] = []
        log.info("simulated %s in %s: %s MCU on %s, odometry off by (%.1f mm, %.1f mm, %.2f deg)", r.id,
                 self.scene.name, firmware, port, ex * 1e3, ey * 1e3, math.degrees(eyaw))

    @property
    def serial_port(self) -> str:
        return self._port

    @property
    def scanners(self) -> tuple[str, ...]:
        return tuple(self.robot.scanners)

    def geometry(self, scanner: str) -> ScannerGeometry:
        return self.robot.geometry(scanner)

    @property
    def pty(self) -> PtyFirmware:
        """The pseudo-terminal serving the Python firmware (its thread, its overrun count)."""
        if self._pty is None:
            raise RuntimeError("this robot runs the C firmware: see .firmware (a HostFirmware)")
        return self._pty

    def renderer(self, scanner: str) -> Renderer:
        """A renderer of ``scanner``'s camera in this robot's world (seeded like the camera's)."""
        return Renderer(self.scene, self.robot.id, scanner, seed=self._seed + (0 if scanner == "rear" else 1),
                        world=self._world)

    def true_pose(self, t_ns: int) -> tuple[float, float, float]:
        """Where the robot truly is at ``t_ns`` (firmware clock): (x_m, y_m, yaw_rad) of base_link in map."""
        return compose(self._map_T_odom, self.firmware.true_pose(t_ns))

    def pose_now(self, t_ns: int) -> tuple[float, float, float]:
        """:meth:`true_pose` without waiting for the firmware's lock (what other robots' contact checks
        ask: two robots checking each other at once must not wait for each other)."""
        fw = self.firmware
        return compose(self._map_T_odom, fw.pose_now(t_ns) if isinstance(fw, SimFirmware) else fw.true_pose(t_ns))

    def _others(self, t_ns: int) -> list[tuple[str, Shape]]:
        """The other robots' bodies at ``t_ns``: the peers in this process where they truly are, the
        rest of the scene's robots where the scene put them (another process's robot is not known)."""
        live = {p.robot.id: p for p in self._peers}
        out = []
        for spec in self.scene.robots:
            if spec.id == self.robot.id:
                continue
            pose = live[spec.id].pose_now(t_ns) if spec.id in live else (spec.x_m, spec.y_m, spec.yaw_rad)
            out.append((f"robot:{spec.id}", body_shape(pose, self.contacts.settings.half_side_m)))
        return out

    def _contact_at(self, odom_pose: tuple[float, float, float]) -> Contact | None:
        """The firmware's contact hook: what the body touches at a true pose in odom."""
        pose = compose(self._map_T_odom, odom_pose)
        return self.contacts.at_pose(pose, self._others(self.firmware.now_ns()))

    def camera(self, scanner: str) -> FirmwareClockCamera:
        if scanner not in self._cameras:
            sim = SimCamera(self.renderer(scanner), self.firmware, t0_ns=self.firmware.now_ns(),
                            other_lasers=self._other_lasers, pose_fn=self.true_pose)
            self._cameras[scanner] = FirmwareClockCamera(sim, self.firmware, self._realtime)
        return self._cameras[scanner]

    def see_lasers_of(self, *robots: SimRobot) -> None:
        """Let this robot's cameras see the lasers of other simulated robots of the same scene in
        this process: every scanner's laser as that robot's MCU switches it, moves its joint and
        drives it (the MCUs share the process's monotonic clock); and let its body bump into theirs
        where they truly are."""
        for other in robots:
            if other is self:
                continue
            self._peers.append(other)
            for scanner in other.scanners:
                self._other_lasers.append(RobotLaser.from_world_state(self.scene, other.robot.id, other.firmware,
                                                                      scanner, pose=other.true_pose))
        for cam in self._cameras.values():
            cam.camera.other_lasers = list(self._other_lasers)

    def close(self) -> None:
        for cam in self._cameras.values():
            cam.close()
        if self._pty is not None:
            self._pty.close()
        else:
            self.firmware.close()
        if self._state_dir is not None:
            shutil.rmtree(self._state_dir, ignore_errors=True)


def open_sim(scene: str, robot_id: str, **options: object) -> SimRobot:
    """Entry point ``triscan.agent.sim:sim``: the simulated hardware of ``robot_id`` in ``scene``."""
    choice = os.environ.get(FIRMWARE_ENV, "")
    if choice and "firmware" not in options:
        if choice == "c" or choice == "python":
            options["firmware"] = choice
        else:  # the path of a host build
            options["firmware"], options["firmware_binary"] = "c", choice
    return SimRobot(scene, robot_id, **options)  # type: ignore[arg-type]
