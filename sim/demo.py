"""Lock-step demo: a scripted brain drives the real control step on a simulated robot.

Everything on the command path is the real code: the brain's commands are encoded to frames,
cut into chunks and decoded by the sans-IO codec; each command is answered with an encoded
``Ack``; the daemon's ``ControlStep`` runs at the configured rate on the counts of a
simulated robot whose true mass and inertia differ from the configured ones (so the adaptive
layer has work to do). No sockets and no wall clock: the run is deterministic and faster than
real time. The daemon issue turns this into separate processes on loopback.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import protocol
from racbotd.config import ControlConfig
from racbotd.control import ControlStep
from racbotd.control.interfaces import Pose, ReferenceSource
from racbotd.control.references import ConstantTwistReference, FixedPointTarget, HaltReference
from sim.rigid_body import PlantParameters, PlantState, advance, encoder_counts

DEMO_TICK_HZ = 1000.0
"""Control rate of the demo [Hz]: the daemon's 1 kHz target."""
DEMO_START = PlantState(x_m=-1.0, y_m=-0.6, h_rad=0.3)
"""Where the simulated robot starts on the field [m, m, rad]."""
DEMO_TRUE_ROBOT = PlantParameters(mass_kg=1.8, inertia_kgm2=0.0075)
"""The simulated robot: 20 % heavier and 25 % more inertia than the configured nominal."""
COUNTER_POWER_UP = 2**32 - 5000
"""Counter value at power-up: close to 2**32, so the demo crosses the counters' wraparound."""
CHUNK_BYTES = 7
"""The brain's bytes reach the decoder in chunks this small, as a slow link would cut them."""


@dataclass(frozen=True)
class ScriptedCommand:
    """One command of the brain's script, sent at ``at_s`` of simulated time."""

    at_s: float
    build: Callable[[int, float], protocol.Command]  # (seq, stamp_s) -> message


DEMO_SCRIPT: tuple[ScriptedCommand, ...] = (
    ScriptedCommand(
        0.5, lambda s, t: protocol.SetVelocity(seq=s, stamp_s=t, angle_rad=0.0, speed_mps=0.3)
    ),
    ScriptedCommand(
        3.5, lambda s, t: protocol.SetVelocity(seq=s, stamp_s=t, angle_rad=1.3, speed_mps=0.3)
    ),
    ScriptedCommand(6.0, lambda s, t: protocol.Halt(seq=s, stamp_s=t)),
    ScriptedCommand(
        7.0, lambda s, t: protocol.SetPoint(seq=s, stamp_s=t, x_m=0.0, y_m=0.0, heading_rad=0.0)
    ),
)
"""setVelocity along +x, then at 1.3 rad (the paper's Fig. 8 angle), Halt, setPoint (0, 0)."""


@dataclass
class DemoSummary:
    """What the demo reports (also its JSON output)."""

    duration_s: float
    ticks: int
    commands_sent: int = 0
    commands_acked: int = 0
    errors: int = 0
    final_pose_error_m: float | None = None  # None: the run ended before the setPoint
    final_heading_error_rad: float | None = None
    estimate_error_m: float = math.nan
    max_abs_duty: float = 0.0
    faults: int = 0
    final_mass_estimate_kg: float = math.nan
    true_mass_kg: float = DEMO_TRUE_ROBOT.mass_kg
    progress: list[str] = field(default_factory=list)


def _reference_for(command: protocol.Command, pose: Pose, time_s: float) -> ReferenceSource:
    """Turn one command into the reference source the control step follows."""
    if isinstance(command, protocol.SetVelocity):
        # Virtual points along the commanded direction, anchored at the robot (paper II.A).
        start = Pose(pose.x_m, pose.y_m, command.angle_rad)
        return ConstantTwistReference(start, command.speed_mps, 0.0, t0_s=time_s)
    if isinstance(command, protocol.SetPoint):
        return FixedPointTarget(command.x_m, command.y_m, command.heading_rad)
    return HaltReference()


def run_demo(
    duration_s: float = 14.0,
    config: ControlConfig | None = None,
    on_progress: Callable[[str], None] | None = None,
) -> DemoSummary:
    """Run the scripted demo for ``duration_s`` of simulated time and summarise it."""
    config = config if config is not None else ControlConfig()
    dt = 1.0 / DEMO_TICK_HZ
    ticks = round(duration_s * DEMO_TICK_HZ)
    summary = DemoSummary(duration_s=duration_s, ticks=ticks)
    robot_decoder, brain_decoder = protocol.FrameDecoder(), protocol.FrameDecoder()
    step = ControlStep(config)
    plant = DEMO_START
    counts = encoder_counts(DEMO_TRUE_ROBOT, plant, COUNTER_POWER_UP, COUNTER_POWER_UP)
    step.reset(*counts, 0.0, pose=Pose(plant.x_m, plant.y_m, plant.h_rad))
    reference: ReferenceSource = HaltReference()
    pending = list(DEMO_SCRIPT)
    robot_seq = 0
    last_point: protocol.SetPoint | None = None
    for tick in range(1, ticks + 1):
        now = tick * dt
        # Brain -> robot: encode due commands, deliver their bytes in small chunks.
        while pending and pending[0].at_s <= now:
            command = pending.pop(0).build(summary.commands_sent, now)
            summary.commands_sent += 1
            frame = protocol.encode_frame(command)
            for offset in range(0, len(frame), CHUNK_BYTES):
                robot_decoder.feed(frame[offset : offset + CHUNK_BYTES])
                while (received := robot_decoder.next_message()) is not None:
                    reference = _reference_for(received, step.estimator.pose, now)
                    if isinstance(received, protocol.SetPoint):
                        last_point = received
                    reply = protocol.Ack(seq=robot_seq, in_reply_to=received.seq)
                    robot_seq += 1
                    brain_decoder.feed(protocol.encode_frame(reply))
        while (answer := brain_decoder.next_message()) is not None:
            if isinstance(answer, protocol.Ack):
                summary.commands_acked += 1
            else:
                summary.errors += 1
        # Robot: one control tick on the simulated counts, then the plant moves.
        out = step.step(
            *encoder_counts(DEMO_TRUE_ROBOT, plant, COUNTER_POWER_UP, COUNTER_POWER_UP),
            now,
            reference.sample(now),
        )
        summary.max_abs_duty = max(summary.max_abs_duty, abs(out.duty_left), abs(out.duty_right))
        summary.faults += out.fault
        plant = advance(DEMO_TRUE_ROBOT, plant, out.torque_left_nm, out.torque_right_nm, dt)
        if tick % round(DEMO_TICK_HZ) == 0:
            line = (
                f"t={now:5.1f} s  {out.mode.name:8s} true=({plant.x_m:+.3f}, "
                f"{plant.y_m:+.3f}, {math.remainder(plant.h_rad, math.tau):+.2f})  "
                f"v={plant.v_mps:.2f} m/s  m_hat={out.mass_kg:.2f} kg"
            )
            summary.progress.append(line)
            if on_progress is not None:
                on_progress(line)
    estimate = step.estimator.pose
    summary.estimate_error_m = math.hypot(estimate.x_m - plant.x_m, estimate.y_m - plant.y_m)
    summary.final_mass_estimate_kg = step.dynamics.m_hat
    if last_point is not None:
        summary.final_pose_error_m = math.hypot(
            plant.x_m - last_point.x_m, plant.y_m - last_point.y_m
        )
        if last_point.heading_rad is not None:
            summary.final_heading_error_rad = abs(
                math.remainder(plant.h_rad - last_point.heading_rad, math.tau)
            )
    return summary
