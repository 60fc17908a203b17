"""Deterministic lock-step runs: the daemon's two cores on the simulated card, in one process.

The live daemon runs :class:`~racbotd.realtime.core.HardCore` (the tick) in a process of its
own and :class:`~racbotd.daemon.core.SoftCore` (planner, EKF, rules) in the asyncio one;
here both run in this process in simulated time, with the card's register model in-process
too, so a run is bit-identical for a seed. The records between the cores are the live
ones (plans encoded and decoded, corrections, kicks), in the one order the live daemon
follows at best::

    robot.advance(dt)                 # physics with the PWM of the last tick, watchdog
    soft outbox -> hard               # plans, corrections, kicks offered for this tick
    hard.tick(t)                      # takes the offers, latches, steps, writes PWM
    hard events -> soft.on_event      # faults, deadman, halts
    soft.on_tick(record)              # the EKF propagates on the tick's odometry
    on_tick(k, record, truth)         # the caller's hook: camera frames, commands, plots

A camera frame fused in tick k's hook changes the correction the hard side takes at tick
k + 1; a command's plan likewise; a Halt reaches the card in the call that sends it
(:meth:`Lockstep.command`). No wall clock except to report the wall time of a run; no I/O.
The seed draws the counters' power-up values (so runs cross the 32-bit wrap at different
points) and is handed to the caller via :attr:`Lockstep.rng`.
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import protocol
from racbotd.config import RacbotdConfig
from racbotd.control.interfaces import (
    ORIGIN,
    Pose,
    ReferenceSource,
    StepOutput,
    VisionSample,
)
from racbotd.control.references import circular_arc
from racbotd.daemon.core import CommandSource, SoftCore
from racbotd.fpga.hostmot4 import Hostmot4Driver
from racbotd.motion import Accepted, KickPulse, PlanJob, Refused
from racbotd.realtime.core import HardCore
from racbotd.realtime.records import TickRecord, TickTiming
from sim.disturbances import Disturbance
from sim.plant import PlantState
from sim.plant_config import PlantConfig, plant_config_from_control
from sim.robot import RobotWiring, SimulatedRobot

__all__ = ["Lockstep", "LockstepResult", "TickHook", "measure_sim_speed_x"]

TickHook = Callable[[int, TickRecord, PlantState], None]
"""on_tick(tick index, the tick's record, ground truth after the tick's physics)."""


@dataclass
class LockstepResult:
    """What a run produced. ``outputs`` and ``truth`` hold every tick when recorded."""

    ticks: int
    sim_time_s: float
    wall_time_s: float
    final_truth: PlantState
    outputs: list[StepOutput] = field(default_factory=list)
    truth: list[tuple[float, float, float, float]] = field(default_factory=list)  # t, x, y, h
    kicker_pulses: list[tuple[float, float]] = field(default_factory=list)

    @property
    def sim_speed_x(self) -> float:
        """Simulated seconds per wall second."""
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0.0 else math.inf


class Lockstep:
    """A seeded, deterministic closed loop of the daemon's code on the simulated robot.

    Args:
        config: the daemon's configuration (default ``RacbotdConfig()``); its control rate
            is ``scheduler.rate_hz``.
        plant: the true robot (default: built from ``config.control``, no mismatch).
        wiring: the robot's real wiring (default: what ``config.fpga`` describes).
        schedule: disturbances.
        start: true start pose; the EKF starts there, localised (``localised=False``: it
            waits for a camera frame, as a daemon that was just started).
        seed: drives the counters' power-up values; exposed as :attr:`rng`.
        reference: a :class:`ReferenceSource` (or ``time -> Reference``) the control loop
            tracks instead of plans (tests and experiments on the control law).
        on_tick: the hook called after every tick.
    """

    def __init__(
        self,
        config: RacbotdConfig | None = None,
        *,
        plant: PlantConfig | None = None,
        wiring: RobotWiring | None = None,
        schedule: Sequence[Disturbance] = (),
        start: Pose = ORIGIN,
        seed: int = 0,
        localised: bool = True,
        reference: ReferenceSource | Callable[[float], object] | None = None,
        on_tick: TickHook | None = None,
    ) -> None:
        self.config = config = config if config is not None else RacbotdConfig()
        self.rng = random.Random(seed)
        mask = (1 << config.control.encoder.counter_bits) - 1
        power_up = (self.rng.getrandbits(32) & mask, self.rng.getrandbits(32) & mask)
        self.robot = SimulatedRobot(
            plant if plant is not None else plant_config_from_control(config.control),
            wiring
            if wiring is not None
            else RobotWiring.matching(config.fpga).with_faults(config.sim.wiring_faults),
            schedule,
            start.x_m,
            start.y_m,
            start.h_rad,
            power_up,
        )
        self.driver = Hostmot4Driver(self.robot.card, config.fpga)
        self.hard = HardCore(config, self.driver)
        self.soft = SoftCore(config)
        self.dt_s = 1.0 / config.scheduler.rate_hz
        self.tick_index = 0
        self.on_tick = on_tick
        self.last: TickRecord | None = None
        self.hard.start(0.0)
        self.soft.start(0.0, pose=start if localised else None)
        if reference is not None:
            self.hard.track(reference)

    @property
    def time_s(self) -> float:
        """Simulated time of the last tick [s]."""
        return self.tick_index * self.dt_s

    @property
    def truth(self) -> PlantState:
        """The true state of the robot now."""
        return self.robot.state

    # --- between ticks -----------------------------------------------------------------------
    def command(
        self,
        message: protocol.Command,
        source: CommandSource = "brain",
        may_release_halt: bool = True,
        now_s: float | None = None,
    ) -> Accepted | KickPulse | Refused:
        """Execute a command now (after the last tick; ``now_s``: a time before the next
        one): compiled at once, its plan taken by the next tick; a Halt clears the PWM on
        the card before this returns."""
        now = self.time_s if now_s is None else now_s
        result = self.soft.command(message, source, now, may_release_halt)
        if isinstance(result, PlanJob):
            while not result.advance():
                pass
            result = self.soft.finish(result)
        self._deliver(halts_only=True, now_s=now)
        return result

    def fuse(self, sample: VisionSample) -> None:
        """A camera pose (capture time on the local clock) arrives now."""
        self.soft.fuse(sample)

    def vision_frame(self, frame: protocol.VisionFrame) -> None:
        """A camera frame arrives now (through the vision clock, as on the live link)."""
        self.soft.vision_frame(frame, self.time_s)

    # --- ticks --------------------------------------------------------------------------------
    def tick(self) -> TickRecord:
        """One control period: physics, offers, the hard tick, the soft side's update."""
        k = self.tick_index + 1
        t = k * self.dt_s
        self.robot.advance(self.dt_s)
        self.tick_index = k
        hard = self.hard
        self._deliver(halts_only=False, now_s=t)
        hard.soft_alive(t)
        inputs, out = hard.tick(t)
        record = TickRecord(TickTiming(t, 0, math.nan), inputs, out)
        self._events()
        self.soft.on_tick(record)
        self.last = record
        if self.on_tick is not None:
            self.on_tick(k, record, self.robot.state)
        return record

    def run(self, duration_s: float, record: bool = True) -> LockstepResult:
        """Run ``duration_s`` more of simulated time; ``record`` keeps every tick's output
        and true pose (off for benchmarks)."""
        n = round(duration_s / self.dt_s)
        plant = self.robot.plant
        outputs: list[StepOutput] = []
        truth: list[tuple[float, float, float, float]] = []
        tick = self.tick
        wall0 = time.perf_counter()
        for _ in range(n):
            rec = tick()
            if record:
                outputs.append(rec.output)
                truth.append((rec.inputs.time_s, *plant.pose()))
        wall = time.perf_counter() - wall0
        return LockstepResult(
            n, n * self.dt_s, wall, plant.state, outputs, truth, list(self.robot.kicker_pulses)
        )

    def stall(self, duration_s: float) -> None:
        """Simulated time passes and the robot moves, but the control loop does not tick (a
        process held up): the card's watchdog counts down."""
        for _ in range(round(duration_s / self.dt_s)):
            self.robot.advance(self.dt_s)
            self.tick_index += 1

    def _deliver(self, halts_only: bool, now_s: float) -> None:
        """The soft side's messages to the hard side, as the channel carries them."""
        soft, hard = self.soft, self.hard
        if not soft.outbox:
            return
        keep: list[list[object]] = []
        for message in soft.outbox:
            if halts_only and message[0] != "halt":
                keep.append(message)
                continue
            hard.handle(message, now_s)
        soft.outbox[:] = keep
        self._events()

    def _events(self) -> None:
        events = self.hard.events
        if events:
            for event in events:
                self.soft.on_event(event)
            events.clear()


def measure_sim_speed_x(duration_s: float = 10.0, seed: int = 0) -> float:
    """Simulated seconds per wall second of a 1 kHz lock-step run with both cores (the EKF
    propagating, no camera), the real driver over the register model and the full plant on a
    0.5 m arc at 0.3 m/s. Not a test: depends on the machine."""
    sim = Lockstep(seed=seed, reference=circular_arc(Pose(0.0, 0.0, 0.0), 0.3, 0.5))
    return sim.run(duration_s, record=False).sim_speed_x
