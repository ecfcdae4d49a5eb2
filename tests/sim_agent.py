"""A simulated robot and its agent in the test's process: the tests that drive a robot over Zenoh share it."""

from __future__ import annotations

import threading
from pathlib import Path

from triscan.agent.heads import make_heads
from triscan.agent.mcu import SerialMcuLink
from triscan.agent.node import Agent
from triscan.agent.settings import AgentSettings
from triscan.agent.sweep import SweepPlan
from triscan.protocol.session import client_config, open_session
from triscan.sim_scenes.plugin import SimRobot


class SimAgent:
    """Robot ``rid`` of ``scene`` (no start error; its MCU on a pseudo-terminal, pyserial on the agent's
    side) and its agent, a Zenoh client of ``endpoint``, serving commands in a thread.

    ``sweep``: the agent's sweep plan (``FROM:TO:STEP`` degrees; None: its default).
    """

    def __init__(self, scene: str, rid: str, fleet: str, endpoint: str, spool: Path, seed: int,
                 sweep: str | None = None) -> None:
        self.sim = SimRobot(scene, rid, seed=seed, odometry_error=(0.0, 0.0, 0.0))
        self.mcu = SerialMcuLink(self.sim.serial_port)
        extra = {} if sweep is None else {"sweep": SweepPlan.parse(sweep)}
        settings = AgentSettings(robot_id=rid, fleet=fleet, spool_dir=spool, status_period_s=60.0, **extra)
        heads = make_heads(("rear",), {"rear": self.sim.camera("rear")}, {"rear": self.sim.geometry("rear")}, None)
        self.session = open_session(client_config([endpoint]))
        self.agent = Agent(settings, self.session, self.mcu, heads)
        self.runner = threading.Thread(target=self.agent.run, args=(False,))
        self.runner.start()

    def pose(self) -> tuple[float, float, float]:
        """The firmware's true pose now (map: x, y m, yaw rad)."""
        return self.sim.true_pose(self.sim.firmware.now_ns())

    def close(self) -> None:
        self.agent.stop()
        self.runner.join(timeout=10)
        self.agent.close(drain_s=2.0)
        self.session.close()
        self.mcu.close()
        self.sim.close()
