"""FPGA backends behind one interface: the real card (``hostmot4``) or the simulator (``sim``).

Either way the daemon gets a :class:`Backend` with a :class:`Hostmot4Driver` over a register
window; the same driver code runs on the robot and in every simulated test (DESIGN.md).

- ``hostmot4``: an ``mmap`` of the card's PCI register window (``fpga.device_path`` at
  ``fpga.window_offset_bytes``). Failing to open it is a :class:`FpgaOpenError` naming the
  path and the cause (missing device, permission) before anything else starts.
- ``sim``: the simulator's :class:`~sim.robot.SimulatedRobot` (plant + register model) lives
  in the daemon's process, as DESIGN.md asks (the card answers register accesses at once).
  Simulated time follows the daemon's clock: :meth:`Backend.sync` integrates the plant up to
  ``now_s`` before every register access that matters (each tick, a Halt), so the PWM held
  over an interval is the one the driver wrote at its start. Optionally the plant's ground
  truth is published for the fake vision (``sim.truth_url``).
"""

from __future__ import annotations

import logging
import random
from typing import TYPE_CHECKING

from racbotd.config import RacbotdConfig
from racbotd.fpga import Hostmot4Driver, MmapRegisterWindow, RegisterWindow

if TYPE_CHECKING:
    from sim.robot import SimulatedRobot
    from sim.truth import TruthPublisher

__all__ = ["MAX_SYNC_STEP_S", "Backend", "open_backend"]

log = logging.getLogger("racbotd.backend")

MAX_SYNC_STEP_S = 1.0
"""Longest interval the simulated plant integrates in one sync [s]: after a longer stall
(a debugger, a suspended process) the plant skips ahead instead of integrating minutes."""


class Backend:
    """A register window, the HOSTMOT-4 driver over it, and what the window needs to live.

    Attributes:
        name: ``hostmot4`` or ``sim``.
        window: the register window.
        driver: the daemon's HOSTMOT-4 driver over ``window``.
        robot: the simulated robot (``sim`` only), None on the real card.
    """

    def __init__(
        self,
        name: str,
        window: RegisterWindow,
        driver: Hostmot4Driver,
        robot: SimulatedRobot | None = None,
        truth_url: str = "",
        truth_rate_hz: float = 250.0,
        robot_id: int = 0,
    ) -> None:
        self.name = name
        self.window = window
        self.driver = driver
        self.robot = robot
        self._truth_url = truth_url
        self._truth_rate_hz = truth_rate_hz
        self._robot_id = robot_id
        self._origin_s: float | None = None
        self.truth: TruthPublisher | None = None
        self._truth_period_s = 0.0
        self._truth_due_s = 0.0

    def sync(self, now_s: float) -> None:
        """Let simulated time reach ``now_s`` (daemon clock); a no-op on the real card."""
        robot = self.robot
        if robot is None:
            return
        if self._origin_s is None:
            self._origin_s = now_s - robot.time_s
        dt = now_s - self._origin_s - robot.time_s
        if dt <= 0.0:
            return
        if dt > MAX_SYNC_STEP_S:
            log.warning("simulated plant %.2f s behind the clock: skipping ahead", dt)
            self._origin_s += dt - MAX_SYNC_STEP_S
            dt = MAX_SYNC_STEP_S
        robot.advance(dt)

    async def start_truth(self) -> None:
        """Start the ground-truth feed (``sim`` with a ``truth_url`` only)."""
        if self.robot is None or not self._truth_url:
            return
        import math
        import time

        import protocol
        from racbotd.daemon.links import parse_link_url
        from sim.truth import TruthPublisher

        url = parse_link_url(self._truth_url)
        robot, robot_id = self.robot, self._robot_id

        def poses_at(_time_s: float) -> list[protocol.Observation]:
            x, y, h = robot.plant.pose()
            h = math.remainder(h, math.tau)
            return [protocol.Observation(robot_id=robot_id, x_m=x, y_m=y, heading_rad=h)]

        self.truth = TruthPublisher(
            poses_at,
            host=url.host,
            port=url.port,
            rate_hz=self._truth_rate_hz,
            clock=time.monotonic,
            self_clocked=False,  # published from the control tick's slack: publish_truth()
        )
        await self.truth.start()
        self._truth_period_s = 1.0 / self._truth_rate_hz

    def truth_due(self, now_s: float) -> bool:
        """A ground-truth frame is due (``sim`` with a truth feed only)."""
        return self.truth is not None and now_s >= self._truth_due_s

    def publish_truth(self, now_s: float) -> None:
        """Publish one ground-truth frame now; the next is due one period later."""
        assert self.truth is not None
        self._truth_due_s = max(self._truth_due_s + self._truth_period_s, now_s)
        self.truth.publish()

    async def close(self) -> None:
        """Stop the truth feed and close the window (after the driver's shutdown)."""
        if self.truth is not None:
            await self.truth.stop()
            self.truth = None
        self.window.close()


def open_backend(config: RacbotdConfig) -> Backend:
    """Open the backend ``config.fpga.backend`` names (nothing is written to the card yet).

    Raises:
        FpgaOpenError: the real card's window cannot be opened (path, cause).
    """
    fpga = config.fpga
    if fpga.backend == "hostmot4":
        window = MmapRegisterWindow(
            fpga.device_path, fpga.window_offset_bytes, fpga.window_size_bytes
        )
        return Backend("hostmot4", window, Hostmot4Driver(window, fpga))
    from sim.plant_config import plant_config_from_control
    from sim.robot import RobotWiring, SimulatedRobot

    simcfg = config.sim
    rng = random.Random(simcfg.seed)
    mask = (1 << config.control.encoder.counter_bits) - 1
    power_up = (rng.getrandbits(32) & mask, rng.getrandbits(32) & mask)
    robot = SimulatedRobot(
        plant_config_from_control(
            config.control,
            mass_factor=simcfg.mass_factor,
            inertia_factor=simcfg.inertia_factor,
        ),
        RobotWiring.matching(fpga),
        (),
        simcfg.start_x_m,
        simcfg.start_y_m,
        simcfg.start_heading_rad,
        power_up,
    )
    return Backend(
        "sim",
        robot.card,
        Hostmot4Driver(robot.card, fpga),
        robot,
        truth_url=simcfg.truth_url,
        truth_rate_hz=simcfg.truth_rate_hz,
        robot_id=config.robot.id,
    )
