"""What a robot's hardware is to the agent, and where simulated hardware plugs in.

The agent never imports the simulator. A simulator registers a factory under the entry-point
group ``triscan.agent.sim`` (name ``sim``); ``triscan-agent --sim SCENE`` calls it and gets an
object that hands over a serial port path (the simulated MCU on a pseudo-terminal, spoken to
through pyserial exactly like a UART) and camera sources, as a real robot would.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Protocol

from triscan.agent.camera import CameraSource
from triscan.agent.optics import ScannerGeometry
from triscan.protocol.errors import TriscanError

SIM_ENTRY_POINT_GROUP = "triscan.agent.sim"


class SimulatedRobot(Protocol):
    """Hardware of one simulated robot."""

    @property
    def serial_port(self) -> str:
        """Path of the pseudo-terminal the simulated MCU serves."""
        ...

    @property
    def scanners(self) -> tuple[str, ...]:
        """Scanners the robot carries ("rear", "front")."""
        ...

    def camera(self, scanner: str) -> CameraSource:
        """The (rendered) camera of a scanner."""
        ...

    def geometry(self, scanner: str) -> ScannerGeometry:
        """The scanner's nominal mounting (what the robot's configuration says)."""
        ...

    def close(self) -> None: ...


class PluginError(TriscanError):
    """No simulator is installed, or it failed to start."""


def load_sim_factory() -> Callable[..., SimulatedRobot]:
    """The installed simulator's factory ``f(scene, robot_id, **options) -> SimulatedRobot``."""
    found = [ep for ep in entry_points(group=SIM_ENTRY_POINT_GROUP) if ep.name == "sim"]
    if not found:
        raise PluginError(
            f"no simulator installed (entry point group {SIM_ENTRY_POINT_GROUP!r}, name 'sim'): "
            "install triscan with its sim_scenes package"
        )
    factory: Callable[..., SimulatedRobot] = found[0].load()
    return factory
