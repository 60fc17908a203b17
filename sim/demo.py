"""Lock-step demo: a scripted brain drives the daemon's code on the simulated robot.

Everything on the robot's side is the real code: the brain's commands are encoded to frames,
cut into small chunks and decoded by the sans-IO codec, executed by the daemon's soft core
and each answered with an encoded ``Ack`` or ``Error``; the daemon's hard core ticks at
1 kHz on the real HOSTMOT-4 driver over the simulated card, whose outputs drive the motor
plant, and the soft core's EKF fuses a noisy, 80 ms late camera (:class:`sim.lockstep
.Lockstep`: the same wiring as the live daemon, in one process). The true robot is 20 %
heavier and has 25 % more inertia than the configuration says, so the adaptive layer has
work to do. No sockets and no wall clock: the run is deterministic (seeded) and faster than
real time. ``racbot-sim demo`` runs the same code as separate processes on loopback.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import protocol
from racbotd.config import RacbotdConfig
from racbotd.control import Pose
from racbotd.daemon.core import COMMAND_TYPES
from racbotd.motion import Accepted, KickPulse
from racbotd.realtime.records import TickRecord
from sim.lockstep import Lockstep
from sim.plant import PlantState
from sim.plant_config import plant_config_from_control
from sim.vision_model import VisionModel

DEMO_TICK_HZ = 1000.0
"""Control rate of the demo [Hz]: the daemon's 1 kHz target."""
DEMO_START = Pose(-1.0, -0.6, 0.3)
"""Where the simulated robot starts on the field [m, m, rad]."""
DEMO_MASS_FACTOR = 1.2
DEMO_INERTIA_FACTOR = 1.25
"""True mass and inertia relative to the configured nominal values."""
DEMO_CAMERA_LATENCY_S = 0.08
"""Camera latency [s]: the issue's 40-100 ms range."""
CHUNK_BYTES = 7
"""The brain's bytes reach the decoder in chunks this small, as a slow link would cut them."""
PROGRESS_PERIOD_TICKS = 1000


@dataclass(frozen=True)
class ScriptedCommand:
    """One command of the brain's script, sent at ``at_s`` of simulated time."""

    at_s: float
    build: Callable[[int, float], protocol.Command]  # (seq, stamp_s) -> message


def _set_velocity(angle_rad: float, speed_mps: float) -> Callable[[int, float], protocol.Command]:
    return lambda s, t: protocol.SetVelocity(
        seq=s, stamp_s=t, angle_rad=angle_rad, speed_mps=speed_mps
    )


DEMO_TRAJECTORY = (
    protocol.Waypoint(x_m=-0.25, y_m=0.25, vx_mps=-0.3, vy_mps=0.0),
    protocol.Waypoint(x_m=-0.5, y_m=0.05, vx_mps=0.0, vy_mps=-0.3),
    protocol.Waypoint(x_m=-0.25, y_m=-0.05, vx_mps=0.0, vy_mps=0.0),
)
"""A left-hand loop with the velocity vector prescribed at each point, ending at rest west of
the setPoint goal."""

DEMO_SCRIPT: tuple[ScriptedCommand, ...] = (
    ScriptedCommand(0.5, _set_velocity(0.0, 0.3)),
    ScriptedCommand(3.0, _set_velocity(1.3, 0.3)),
    ScriptedCommand(4.5, lambda s, t: protocol.Halt(seq=s, stamp_s=t)),
    ScriptedCommand(4.8, lambda s, t: protocol.Kick(seq=s, stamp_s=t, power=0.8)),
    ScriptedCommand(
        5.2,
        lambda s, t: protocol.SetTrajectory(seq=s, stamp_s=t, waypoints=list(DEMO_TRAJECTORY)),
    ),
    ScriptedCommand(
        10.0,
        lambda s, t: protocol.SetPoint(seq=s, stamp_s=t, x_m=0.0, y_m=0.0, heading_rad=0.0),
    ),
)
"""setVelocity along +x, then at 1.3 rad (the paper's Fig. 8 angle), Halt, Kick, a
setTrajectory through three points, setPoint (0, 0)."""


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
    estimate_error_max_m: float = 0.0
    vision_frames_fused: int = 0
    max_abs_duty: float = 0.0
    saturated_ticks: int = 0
    faults: int = 0
    final_mass_estimate_kg: float = math.nan
    true_mass_kg: float = math.nan
    sim_speed_x: float = math.nan
    kicker_pulses: list[tuple[float, float]] = field(default_factory=list)  # (start, end) [s]
    progress: list[str] = field(default_factory=list)


def run_demo(
    duration_s: float = 16.0,
    config: RacbotdConfig | None = None,
    seed: int = 1,
    on_progress: Callable[[str], None] | None = None,
) -> DemoSummary:
    """Run the scripted demo for ``duration_s`` of simulated time and summarise it."""
    config = config if config is not None else RacbotdConfig()
    plant = plant_config_from_control(
        config.control, mass_factor=DEMO_MASS_FACTOR, inertia_factor=DEMO_INERTIA_FACTOR
    )
    summary = DemoSummary(
        duration_s=duration_s,
        ticks=round(duration_s * DEMO_TICK_HZ),
        true_mass_kg=plant.body.mass_kg,
    )
    camera = VisionModel(seed, latency_s=DEMO_CAMERA_LATENCY_S)
    robot_decoder, brain_decoder = protocol.FrameDecoder(), protocol.FrameDecoder()
    pending = list(DEMO_SCRIPT)
    robot_seq = 0
    last_point: protocol.SetPoint | None = None

    def on_tick(tick: int, record: TickRecord, truth: PlantState) -> None:
        nonlocal robot_seq, last_point
        out = record.output
        now = record.inputs.time_s
        sample, _ = camera.observe(now, truth.x_m, truth.y_m, truth.h_rad)
        if sample is not None:
            summary.vision_frames_fused += 1
            sim.fuse(sample)
        summary.max_abs_duty = max(summary.max_abs_duty, abs(out.duty_left), abs(out.duty_right))
        summary.saturated_ticks += out.saturated
        summary.faults += out.fault
        error = math.hypot(out.x_m - truth.x_m, out.y_m - truth.y_m)
        summary.estimate_error_max_m = max(summary.estimate_error_max_m, error)
        # Brain -> robot: encode due commands, deliver their bytes in small chunks.
        while pending and pending[0].at_s <= now:
            command = pending.pop(0).build(summary.commands_sent, now)
            summary.commands_sent += 1
            frame = protocol.encode_frame(command)
            for offset in range(0, len(frame), CHUNK_BYTES):
                robot_decoder.feed(frame[offset : offset + CHUNK_BYTES])
                while (received := robot_decoder.next_message()) is not None:
                    assert isinstance(received, COMMAND_TYPES)
                    result = sim.command(received)
                    if isinstance(result, Accepted | KickPulse):
                        if isinstance(received, protocol.SetPoint):
                            last_point = received
                        reply: protocol.Ack | protocol.Error = protocol.Ack(
                            seq=robot_seq, in_reply_to=received.seq
                        )
                    else:
                        reply = protocol.Error(
                            seq=robot_seq,
                            in_reply_to=received.seq,
                            code=result.code,
                            reason=result.reason,
                        )
                    robot_seq += 1
                    brain_decoder.feed(protocol.encode_frame(reply))
        while (answer := brain_decoder.next_message()) is not None:
            if isinstance(answer, protocol.Ack):
                summary.commands_acked += 1
            else:
                summary.errors += 1
        if tick % PROGRESS_PERIOD_TICKS == 0:
            line = (
                f"t={now:5.1f} s  {out.mode.name:8s} true=({truth.x_m:+.3f}, "
                f"{truth.y_m:+.3f}, {math.remainder(truth.h_rad, math.tau):+.2f})  "
                f"est.err={error * 1000:4.1f} mm  v={truth.v_mps:.2f} m/s  "
                f"m_hat={out.mass_kg:.2f} kg"
            )
            summary.progress.append(line)
            if on_progress is not None:
                on_progress(line)

    sim = Lockstep(config, plant=plant, start=DEMO_START, seed=seed, on_tick=on_tick)
    result = sim.run(duration_s, record=False)
    truth = result.final_truth
    estimate = sim.soft.estimator.pose
    summary.sim_speed_x = result.sim_speed_x
    summary.kicker_pulses = result.kicker_pulses
    summary.estimate_error_m = math.hypot(estimate.x_m - truth.x_m, estimate.y_m - truth.y_m)
    summary.final_mass_estimate_kg = sim.hard.step.dynamics.m_hat
    if last_point is not None:
        summary.final_pose_error_m = math.hypot(
            truth.x_m - last_point.x_m, truth.y_m - last_point.y_m
        )
        if last_point.heading_rad is not None:
            summary.final_heading_error_rad = abs(
                math.remainder(truth.h_rad - last_point.heading_rad, math.tau)
            )
    return summary
