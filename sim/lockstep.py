"""Deterministic lock-step runner: the real driver and control step on the simulated robot.

Per tick (period dt, tick k at t = k dt)::

    robot.advance(dt)                      # physics with last tick's PWM, watchdog counts
    vision = observe(t, truth, step)       # optional hook: a vision model (or None)
    counts = driver.latch_and_read_counts()
    out = step.step(*counts, t, reference(t), vision=vision)
    driver.write_pwm(out.pwm_word_left, out.pwm_word_right)
    driver.reload_watchdog()
    on_tick(k, out, truth)                 # optional recording hook

``driver`` is the daemon's :class:`~racbotd.fpga.hostmot4.Hostmot4Driver` over the robot's
:class:`~sim.hostmot4_model.SimulatedHostmot4`, exactly as the daemon would run it over the
real card. No wall clock except to report the wall time of :meth:`LockstepSim.run`; no I/O.
The seed draws the counters' power-up values (so runs cross the 32-bit wrap at different
points) and is handed to the observation hook's owner via :attr:`LockstepSim.rng`; the same
seed gives bit-identical runs.
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from racbotd.config import ControlConfig, FpgaConfig
from racbotd.control import ControlStep
from racbotd.control.interfaces import (
    ORIGIN,
    Pose,
    PoseEstimator,
    Reference,
    ReferenceSource,
    StepOutput,
    VisionSample,
)
from racbotd.control.references import circular_arc
from racbotd.fpga.hostmot4 import Hostmot4Driver
from sim.disturbances import Disturbance
from sim.plant import PlantState
from sim.plant_config import PlantConfig, plant_config_from_control
from sim.robot import RobotWiring, SimulatedRobot

__all__ = ["LockstepResult", "LockstepSim", "measure_sim_speed_x"]

TickCallback = Callable[[int, StepOutput, PlantState], None]
"""on_tick(tick, step output, ground truth after the tick's physics)."""
ObservationHook = Callable[[float, PlantState, ControlStep], VisionSample | None]
"""observe(time_s, ground truth, control step) -> the camera pose that arrived this tick
(or None); it is passed to ``ControlStep.step(..., vision=...)`` (the EKF estimator uses it)."""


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


class LockstepSim:
    """A seeded, deterministic closed loop of the daemon's code on the simulated robot.

    Args:
        reference: a :class:`ReferenceSource` or a callable ``time_s -> Reference``.
        control: the daemon's control configuration (default ``ControlConfig()``).
        plant: the true robot (default: built from ``control``, no mismatch).
        fpga: the daemon's FPGA configuration (default ``FpgaConfig()``).
        wiring: the robot's real wiring (default: what ``fpga`` describes).
        schedule: disturbances.
        start: true start pose; the estimator starts there too.
        seed: drives the counters' power-up values; exposed as :attr:`rng`.
        tick_hz: control rate [Hz].
        estimator: a :class:`PoseEstimator` for the step (dead reckoning when None).
        observe: optional hook called each tick before the step; its return value (a
            ``VisionSample`` or None) goes to the step's ``vision`` argument.
        on_tick: optional recording hook called after each tick.
    """

    def __init__(
        self,
        reference: ReferenceSource | Callable[[float], Reference],
        control: ControlConfig | None = None,
        plant: PlantConfig | None = None,
        fpga: FpgaConfig | None = None,
        wiring: RobotWiring | None = None,
        schedule: Sequence[Disturbance] = (),
        start: Pose = ORIGIN,
        seed: int = 0,
        tick_hz: float = 1000.0,
        estimator: PoseEstimator | None = None,
        observe: ObservationHook | None = None,
        on_tick: TickCallback | None = None,
    ) -> None:
        self.control = control if control is not None else ControlConfig()
        self.fpga = fpga if fpga is not None else FpgaConfig()
        self.rng = random.Random(seed)
        mask = (1 << self.control.encoder.counter_bits) - 1
        power_up = (self.rng.getrandbits(32) & mask, self.rng.getrandbits(32) & mask)
        self.robot = SimulatedRobot(
            plant if plant is not None else plant_config_from_control(self.control),
            wiring if wiring is not None else RobotWiring.matching(self.fpga),
            schedule,
            start.x_m,
            start.y_m,
            start.h_rad,
            power_up,
        )
        self.driver = Hostmot4Driver(self.robot.card, self.fpga)
        self.step = ControlStep(self.control, estimator)
        sample = getattr(reference, "sample", None)
        self._reference: Callable[[float], Reference] = (
            sample if callable(sample) else reference  # type: ignore[assignment]
        )
        self._observe = observe
        self._on_tick = on_tick
        self.dt_s = 1.0 / tick_hz
        self.tick = 0
        self.driver.configure()
        self.step.reset(*self.driver.latch_and_read_counts(), 0.0, pose=start)

    @property
    def time_s(self) -> float:
        """Simulated time of the last tick [s]."""
        return self.tick * self.dt_s

    def run(self, duration_s: float, record: bool = True) -> LockstepResult:
        """Run ``duration_s`` more of simulated time; ``record`` keeps every tick's output
        and true pose (off for benchmarks)."""
        n = round(duration_s / self.dt_s)
        dt = self.dt_s
        robot, driver, step = self.robot, self.driver, self.step
        advance = robot.advance
        latch = driver.latch_and_read_counts
        write_pwm = driver.write_pwm
        reload = driver.reload_watchdog
        control = step.step
        ref = self._reference
        observe, on_tick = self._observe, self._on_tick
        plant = robot.plant
        outputs: list[StepOutput] = []
        truth: list[tuple[float, float, float, float]] = []
        k0 = self.tick
        wall0 = time.perf_counter()
        for k in range(k0 + 1, k0 + n + 1):
            t = k * dt
            advance(dt)
            c_l, c_r = latch()
            if observe is None:
                out = control(c_l, c_r, t, ref(t))
            else:
                out = control(c_l, c_r, t, ref(t), vision=observe(t, plant.state, step))
            write_pwm(out.pwm_word_left, out.pwm_word_right)
            reload()
            if record:
                outputs.append(out)
                truth.append((t, *plant.pose()))
            if on_tick is not None:
                on_tick(k, out, plant.state)
        wall = time.perf_counter() - wall0
        self.tick = k0 + n
        return LockstepResult(
            n, n * dt, wall, plant.state, outputs, truth, list(robot.kicker_pulses)
        )


def measure_sim_speed_x(duration_s: float = 10.0, seed: int = 0) -> float:
    """Simulated seconds per wall second of a 1 kHz lock-step run with the full control step
    (dead reckoning), the real driver over the register model and the full plant (4 kHz
    sub-steps) on a 0.5 m arc at 0.3 m/s. Not a test: depends on the machine."""
    sim = LockstepSim(circular_arc(Pose(0.0, 0.0, 0.0), 0.3, 0.5), seed=seed)
    return sim.run(duration_s, record=False).sim_speed_x
