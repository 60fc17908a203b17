"""Runaway and stall protection in the control loop's tick, on a mis-wired simulated robot.

Both cores in lock-step (:class:`sim.lockstep.Lockstep`) on a robot wired wrongly by
``sim.wiring_faults`` whatever the daemon's fpga section believes: a motor lead reversed
(``pwm_inverted_*``), an encoder reversed (``counter_inverted_*``), a dead encoder, the
channels swapped. What the user relies on: the daemon names the fault (``wheel_runaway_<wheel>``,
``encoder_stalled_<wheel>``) within a second of the command, the PWM at the card's outputs
is zero from the tick that found it, the robot gets a few centimetres (not across the
field), the name reaches the soft side's mode, faults and Telemetry, a new command clears
the fault and the watch starts again, and a recording of all this replays bit for bit. A
correctly wired robot under the paper's wheel blocks and the gain-tradeoff's push never
trips. Measured figures: ``python -m sim.runaway_margins`` (CONTROL.md, "Runaway and stall
protection").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import pytest

import protocol
from racbotd.config import ControlConfig, KinematicControllerConfig, RacbotdConfig
from racbotd.config_file import parse_config
from racbotd.control.runaway import WINDOW_S
from racbotd.ctl.format import telemetry_lines
from racbotd.flight.recorder import record_lockstep
from racbotd.flight.replay import replay_recording
from sim.disturbances import ExternalForce
from sim.lockstep import Lockstep
from sim.runaway_margins import scenario_margins, watch_lockstep_runs
from sim.scenarios_lib import gain_tradeoff
from sim.scenarios_lib._runner import CameraSettings, one_command_config, run_lockstep

DT = 0.001
SAFETY = RacbotdConfig().safety


def _config(*wiring_faults: str, **safety: Any) -> RacbotdConfig:
    return parse_config(
        {
            "estimator": {"clock": {"mode": "fixed", "offset_s": 0.0}},
            "sim": {"wiring_faults": list(wiring_faults)},
            "safety": {"command_timeout_s": 60.0, **safety},  # one command for the run
        }
    )


def _velocity(seq: int = 1, angle_rad: float = 0.0) -> protocol.SetVelocity:
    return protocol.SetVelocity(seq=seq, stamp_s=0.0, angle_rad=angle_rad, speed_mps=0.3)


@dataclass
class Watched:
    """A lock-step run ticked by hand: the first fault, and what the card did after it."""

    sim: Lockstep
    start_s: float = 0.0
    fault_s: float | None = None
    fault_event: list[Any] | None = None
    max_travel_m: float = 0.0
    duty_after_fault: list[float] = field(default_factory=lambda: [0.0, 0.0])
    duty_in_fault_tick: list[float] | None = None
    duty_before_fault: list[float] = field(default_factory=lambda: [0.0, 0.0])

    def duties(self) -> list[float]:
        """|duty| at the card's outputs (what the H-bridges see), left and right."""
        card, wiring = self.sim.robot.card, self.sim.robot.wiring
        return [
            abs(card.pwm_output(channel)[0])
            for channel in (wiring.pwm_channel_left, wiring.pwm_channel_right)
        ]

    def run(self, duration_s: float) -> None:
        sim = self.sim
        x0, y0, _ = sim.robot.plant.pose()
        hard = sim.hard
        for _ in range(round(duration_s / DT)):
            had_fault = hard.fault_reason is not None
            events = list(hard.events)  # what the tick adds (Lockstep drains them after)
            sim.tick()
            x, y, _ = sim.robot.plant.pose()
            self.max_travel_m = max(self.max_travel_m, math.hypot(x - x0, y - y0))
            duties = self.duties()
            if self.fault_s is None and hard.fault_reason is not None and not had_fault:
                self.fault_s = sim.time_s - self.start_s
                self.duty_in_fault_tick = duties
                del events
            elif self.fault_s is None:
                self.duty_before_fault = [
                    max(a, b) for a, b in zip(self.duty_before_fault, duties, strict=True)
                ]
            else:
                self.duty_after_fault = [
                    max(a, b) for a, b in zip(self.duty_after_fault, duties, strict=True)
                ]


def _watched(config: RacbotdConfig, command: protocol.Command, duration_s: float) -> Watched:
    sim = Lockstep(config, seed=1)
    events: list[list[Any]] = []
    on_event = sim.soft.on_event

    def keep(event: list[Any]) -> None:
        events.append(event)
        on_event(event)

    sim.soft.on_event = keep  # type: ignore[method-assign]
    sim.run(0.05)
    sim.command(command)
    watched = Watched(sim, start_s=sim.time_s)
    watched.run(duration_s)
    faults = [e for e in events if e[0] == "fault"]
    watched.fault_event = faults[0] if faults else None
    return watched


@pytest.mark.parametrize(
    ("wiring_fault", "angle_rad", "name"),
    [
        ("pwm_inverted_left", 0.0, "wheel_runaway_left"),
        ("counter_inverted_right", 0.0, "wheel_runaway_right"),
        ("pwm_channels_swapped", 1.0, "wheel_runaway_left"),  # shows only when turning
    ],
)
def test_a_reversed_wheel_is_named_within_a_second_and_its_pwm_is_zero_from_that_tick(
    wiring_fault, angle_rad, name
):
    run = _watched(_config(wiring_fault), _velocity(angle_rad=angle_rad), 2.0)
    assert run.fault_event is not None, "no fault"
    reason = run.fault_event[2]
    assert reason.startswith(name + ": commanded torque "), reason
    assert run.fault_event[4] is True  # a new fault
    assert run.fault_s is not None and SAFETY.runaway_time_s < run.fault_s < 0.5
    # Driven before, zero at the bridges in the very tick that found it, and after.
    assert max(run.duty_before_fault) > 0.5
    assert run.duty_in_fault_tick == [0.0, 0.0]
    assert run.duty_after_fault == [0.0, 0.0]
    # Where the robot got to, coasting after the PWM went to zero included (0.5-4 cm when the
    # fault came, up to 21 cm in all).
    assert run.max_travel_m < 0.3
    # The name reaches the soft side: mode, faults, Telemetry, `racbotctl monitor`'s lines.
    soft = run.sim.soft
    assert soft.mode == "fault" and soft.faults == [reason]
    assert soft.counters.faults == 1
    telemetry = soft.telemetry(7, run.sim.time_s, None)
    assert telemetry is not None and telemetry.mode == "fault"
    assert telemetry.pwm == [0, 0] and telemetry.faults == [reason]
    assert any(name in line for line in telemetry_lines(telemetry, "/run/racbotd.sock"))
    peak = run.sim.hard.runaway.peaks()["runaway_" + name.rsplit("_", 1)[1]]
    assert 1.0 <= peak <= 1.0 + WINDOW_S / SAFETY.runaway_time_s


def test_a_dead_encoder_is_a_stall_after_stall_time():
    """A frozen counter: the controller drives that wheel at full current while it reads
    no motion (the robot spins about it); named stall_time_s after the drive began."""
    run = _watched(_config("encoder_dead_left"), _velocity(), 2.0)
    assert run.fault_event is not None, "no fault"
    reason = run.fault_event[2]
    assert reason.startswith("encoder_stalled_left: commanded +0.400 A (100% of max)"), reason
    assert run.fault_s is not None
    assert SAFETY.stall_time_s < run.fault_s < SAFETY.stall_time_s + 0.1
    assert run.duty_in_fault_tick == [0.0, 0.0] and run.duty_after_fault == [0.0, 0.0]
    assert run.max_travel_m < 0.4  # 27 cm: the wheel at full power for a second


def test_without_the_protection_the_same_robot_runs_away():
    run = _watched(_config("pwm_inverted_left", runaway_protection=False), _velocity(), 1.5)
    assert run.fault_event is None and run.sim.soft.mode == "velocity"
    assert abs(run.sim.robot.state.w_radps) > 5.0  # spinning on the spot, at full current
    assert max(run.duty_after_fault + run.duty_before_fault) > 0.9


def test_a_new_command_clears_the_fault_and_the_watch_starts_again():
    run = _watched(_config("pwm_inverted_left"), _velocity(), 1.0)
    assert run.fault_s is not None
    sim = run.sim
    hard = sim.hard
    held = hard.runaway.state()
    sim.run(0.1)
    assert hard.runaway.state() == held  # not watched while the fault holds
    assert hard.runaway.left.runaway_s >= SAFETY.runaway_time_s
    sim.command(_velocity(seq=2))
    sim.tick()
    assert hard.fault_reason is None and sim.soft.mode == "velocity"
    # Reset when the fault was cleared (the restarted step's first tick opens no window).
    assert not hard.runaway.primed and hard.runaway.left.runaway_s == 0.0
    again = Watched(sim, start_s=sim.time_s)
    again.run(1.0)
    assert again.fault_s is not None and SAFETY.runaway_time_s < again.fault_s < 0.5
    assert sim.soft.faults[0].startswith("wheel_runaway_left: ")
    assert sim.soft.counters.faults == 2


def test_a_recording_with_a_runaway_replays_bit_for_bit_and_a_file_opened_mid_runaway_alone(
    tmp_path,
):
    sim = Lockstep(_config("pwm_inverted_left"), seed=1)
    tap = record_lockstep(sim)
    sim.run(0.05)
    sim.command(_velocity())
    sim.run(0.2)  # the runaway under way: the timers run
    assert sim.hard.runaway.left.runaway_s > 0.05 and sim.hard.fault_reason is None
    tap.begin_file()  # the second file starts from a snapshot holding the running timers
    sim.run(0.5)
    assert sim.soft.faults[0].startswith("wheel_runaway_left: ")
    sim.command(_velocity(seq=2))  # clears it; it runs away again
    sim.run(0.6)
    assert sim.soft.counters.faults == 2
    paths = tap.save(str(tmp_path))
    assert len(paths) == 2
    whole = replay_recording(str(tmp_path))
    assert whole.identical, whole.summary()
    second = replay_recording(paths[1])
    assert second.identical, second.summary()


def test_the_papers_wheel_blocks_never_trip_and_the_margin_is_kept():
    """setvelocity-disturbed (its scenario run as is): the left wheel held twice for 0.4 s at
    0.3 m/s. Each block registers on both timers (so the watch is on) but stays below half
    their times: measured 0.16 of runaway_time_s (the block's sudden stop: two windows) and
    0.38 of stall_time_s."""
    [margin] = scenario_margins("setvelocity-disturbed")
    assert margin.faults == []
    peaks = margin.peaks
    assert 0.05 < peaks["runaway_left"] < 0.5
    assert 0.3 < peaks["stall_left"] < 0.5
    assert peaks["runaway_right"] < 0.1 and peaks["stall_right"] < 0.1


@pytest.mark.parametrize("desired_floor_mps", [None, 0.001])
def test_a_setpoint_held_against_a_strong_pull_is_not_a_stall(desired_floor_mps):
    """A setPoint reached, then pulled back with 1.6 N (the motors give 2 N): both wheels
    driven hard at zero speed for seconds, but asked to stand still. Not a stall with the
    default safety.stall_desired_speed_mps; without that condition (a floor of 1 mm/s) it
    would be named one."""
    safety = one_command_config().safety
    if desired_floor_mps is not None:
        safety = safety.model_copy(update={"stall_desired_speed_mps": desired_floor_mps})
    config = one_command_config().model_copy(update={"safety": safety})
    goal = protocol.SetPoint(seq=0, stamp_s=0.1, x_m=0.3, y_m=0.0, heading_rad=0.0)
    pull = ExternalForce(3.0, 1e6, -1.6, 0.0, frame="world")
    with watch_lockstep_runs() as runs:
        trace = run_lockstep(
            5.5, 1, script=[(0.1, goal)], config=config, schedule=[pull], camera=CameraSettings()
        )
    [sim] = runs
    if desired_floor_mps is None:
        assert sim.soft.counters.faults == 0, sim.soft.faults
        assert abs(trace.x_m[-1] - 0.3) < 0.03  # held, the motors near their limit
    else:
        assert sim.soft.counters.faults == 1
        assert sim.soft.faults[0].startswith("encoder_stalled_")


def test_the_gain_tradeoffs_push_that_overpowers_the_motors_does_not_trip():
    """The 3 N push of gain-tradeoff (1.5-1.8 s, lateral at 6 cm ahead: 0.18 N*m, more than
    the motors' 0.15 N*m) at its hardest gain, K_y = 320, with the camera: the wheels are
    driven backwards against their torque, but by 0.4 m/s^2 at most, below
    runaway_accel_mps2 (measured peak 0.16 of runaway_time_s over the six K_y)."""
    config = one_command_config(
        RacbotdConfig(control=ControlConfig(kinematic=KinematicControllerConfig(k_y_per_m2=320.0)))
    )
    message = protocol.SetVelocity(seq=0, stamp_s=0.1, angle_rad=0.0, speed_mps=0.3)
    with watch_lockstep_runs() as runs:
        trace = run_lockstep(
            3.0,
            50,
            script=[(0.1, message)],
            config=config,
            schedule=[gain_tradeoff.PUSH],
            camera=CameraSettings(),
        )
    [sim] = runs
    assert trace.faults == 0 and sim.soft.counters.faults == 0
    assert float(max(abs(trace.y_m))) > 0.02  # the push did push
    peaks = sim.hard.runaway.peaks()
    assert 0.05 < max(peaks["runaway_left"], peaks["runaway_right"]) < 0.5
