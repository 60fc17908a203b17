"""One lock-step run of the daemon's real pieces, recorded for the scenario metrics and plots.

Wiring as :mod:`sim.demo`: timed protocol commands go through the daemon's
:class:`~racbotd.motion.MotionPlanner` (given the step's current estimate and measured twist,
exactly as the daemon calls it), the :class:`~racbotd.control.ControlStep` runs at 1 kHz with
the :class:`~racbotd.estimation.OdometryVisionEKF` fusing a seeded
:class:`~sim.vision_model.VisionModel`, and :class:`~sim.lockstep.LockstepSim` drives the real
HOSTMOT-4 driver over the simulated card and the full motor plant. The codec is not in the
loop here (the demo and the protocol tests cover it); the commands are the protocol's typed
messages.

``open_loop_duty`` is the filter-test's hook: after each tick the step's PWM words are
overwritten (through the same driver) by a fixed duty, so the robot runs on a constant motor
voltage while the step still does odometry and the EKF still fuses vision.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

import protocol
from racbotd.config import RacbotdConfig
from racbotd.control import Pose, StepOutput, VisionSample
from racbotd.control.interfaces import ORIGIN
from racbotd.estimation import OdometryVisionEKF
from racbotd.motion import Accepted, MotionPlanner
from sim.disturbances import Disturbance
from sim.lockstep import LockstepSim
from sim.plant import PlantState
from sim.plant_config import PlantConfig, plant_config_from_control
from sim.vision_model import VisionModel

__all__ = ["TICK_HZ", "CameraSettings", "Trace", "run_lockstep"]

TICK_HZ = 1000.0
"""Control rate [Hz]: the daemon's 1 kHz target."""


@dataclass(frozen=True)
class CameraSettings:
    """The overhead camera of a run (see :class:`~sim.vision_model.VisionModel`)."""

    position_std_m: float = 0.003
    heading_std_rad: float = math.radians(1.5)
    latency_s: float = 0.08
    frame_period_s: float = 1.0 / 60.0
    blackout_s: tuple[float, float] | None = None


@dataclass
class Trace:
    """Every tick of a run as arrays (time [s], true pose, estimate, reference, ...)."""

    t_s: np.ndarray
    x_m: np.ndarray  # true pose
    y_m: np.ndarray
    h_rad: np.ndarray
    v_mps: np.ndarray  # true twist
    w_radps: np.ndarray
    est_x_m: np.ndarray  # the step's estimate (EKF)
    est_y_m: np.ndarray
    est_h_rad: np.ndarray
    ref_x_m: np.ndarray  # the planner's reference (a point target's position in point mode)
    ref_y_m: np.ndarray
    ref_v_mps: np.ndarray
    mass_kg: np.ndarray  # adaptive estimates
    inertia_kgm2: np.ndarray
    vision_t_s: np.ndarray  # capture time of every frame that arrived
    vision_x_m: np.ndarray
    vision_y_m: np.ndarray
    vision_h_rad: np.ndarray
    vision_true_x_m: np.ndarray  # the true pose at each frame's capture
    vision_true_y_m: np.ndarray
    commands_refused: int = 0
    faults: int = 0
    plant: PlantConfig | None = None
    notes: list[str] = field(default_factory=list)


def run_lockstep(
    duration_s: float,
    seed: int,
    *,
    script: Sequence[tuple[float, protocol.Command]] = (),
    start: Pose = ORIGIN,
    config: RacbotdConfig | None = None,
    plant: PlantConfig | None = None,
    schedule: Sequence[Disturbance] = (),
    camera: CameraSettings | None = None,
    open_loop_duty: tuple[float, float] | None = None,
) -> Trace:
    """Run ``duration_s`` of simulated time; ``script`` holds (time [s], command) pairs in
    time order; ``camera=None`` means no vision at all (odometry only)."""
    config = config if config is not None else RacbotdConfig()
    plant = plant if plant is not None else plant_config_from_control(config.control)
    estimator = OdometryVisionEKF(config.estimator, config.control.geometry)
    planner = MotionPlanner(config.motion, config.control.kinematic, config.control.geometry)
    model: VisionModel | None = None
    if camera is not None:
        model = VisionModel(
            seed,
            position_std_m=camera.position_std_m,
            heading_std_rad=camera.heading_std_rad,
            latency_s=camera.latency_s,
            frame_period_s=camera.frame_period_s,
        )
        model.blackout = camera.blackout_s
    pending = list(script)
    rows: list[tuple[float, ...]] = []
    vision: list[tuple[float, float, float, float]] = []
    refused = 0
    faults = 0
    full_scale = config.control.motor.pwm_full_scale_count
    override = (
        None
        if open_loop_duty is None
        else (round(open_loop_duty[0] * full_scale), round(open_loop_duty[1] * full_scale))
    )

    def observe(time_s: float, truth: PlantState, _step: object) -> VisionSample | None:
        if model is None:
            return None
        sample, frames = model.observe(time_s, truth.x_m, truth.y_m, truth.h_rad)
        vision.extend((f.capture_time_s, f.x_m, f.y_m, f.h_rad) for f in frames)
        return sample

    def on_tick(tick: int, out: StepOutput, truth: PlantState) -> None:
        nonlocal refused, faults
        now = tick / TICK_HZ
        faults += out.fault
        while pending and pending[0][0] <= now:
            message = pending.pop(0)[1]
            velocity = (out.v_mps, out.w_radps) if math.isfinite(out.v_mps) else (0.0, 0.0)
            result = planner.command(message, Pose(out.x_m, out.y_m, out.h_rad), now, velocity)
            refused += not isinstance(result, Accepted)
        if override is not None:
            sim.driver.write_pwm(*override)
        rows.append(
            (
                now,
                truth.x_m,
                truth.y_m,
                truth.h_rad,
                truth.v_mps,
                truth.w_radps,
                out.x_m,
                out.y_m,
                out.h_rad,
                out.ref_x_m,
                out.ref_y_m,
                out.ref_v_mps,
                out.mass_kg,
                out.inertia_kgm2,
            )
        )

    sim = LockstepSim(
        planner,
        control=config.control,
        plant=plant,
        fpga=config.fpga,
        schedule=schedule,
        start=start,
        seed=seed,
        tick_hz=TICK_HZ,
        estimator=estimator,
        observe=observe,
        on_tick=on_tick,
    )
    sim.run(duration_s, record=False)
    a = np.asarray(rows, dtype=float)
    vis = np.asarray(vision, dtype=float).reshape(-1, 4)
    # A frame is captured on a tick (observe runs before the step), whose true pose is row k-1.
    idx = np.clip(np.rint(vis[:, 0] * TICK_HZ).astype(int) - 1, 0, len(a) - 1)
    return Trace(
        *(a[:, i] for i in range(a.shape[1])),
        *(vis[:, i] for i in range(4)),
        a[idx, 1],
        a[idx, 2],
        commands_refused=refused,
        faults=faults,
        plant=plant,
    )
