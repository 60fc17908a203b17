"""The daemon's two sans-IO cores (HardCore: the tick; SoftCore: commands, EKF, rules) on
the simulated robot, in simulated time.

No sockets and no wall clock: :class:`sim.lockstep.Lockstep` lets the simulated robot
advance one period at 1 kHz, ticks the hard core, feeds the soft core the tick's record,
and here every 16 ticks (about 60 Hz) a camera frame of the true pose (the estimator's
clock is ``fixed`` with offset 0, so capture time == local time). Commands are handed to
the soft core between two ticks, as the link's receiving callback does. What is asserted is
what the robot's user sees: the true motion of the plant and the PWM at the card's outputs
(``pwm_output``: what the H-bridges see).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import protocol
from racbotd.config_file import parse_config
from racbotd.daemon.core import NOT_LOCALISED, OPERATOR_HALT, SoftCore
from racbotd.fpga import hostmot4 as hm
from racbotd.motion import Accepted, KickPulse, Refused
from racbotd.motion.results import KICKER_RECHARGING
from racbotd.realtime.core import TICK_CARD_DEAD, TICK_OK, TICK_RAISED
from racbotd.realtime.records import TickRecord
from sim.lockstep import Lockstep

DT = 0.001
VISION_EVERY = 16  # ticks between camera frames (~60 Hz)
SPEED = 0.3  # m/s of the setVelocity tests


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


class Rig:
    """Config (default, sim backend) + both cores on the simulated card, lock-step at 1 kHz."""

    def __init__(self, **sections: dict[str, Any]) -> None:
        data = _merge({"estimator": {"clock": {"mode": "fixed", "offset_s": 0.0}}}, sections)
        self.config = parse_config(data)
        self.sim = Lockstep(self.config, seed=self.config.sim.seed, localised=False)
        self.robot = self.sim.robot
        self.card = self.robot.card
        self.core = self.sim.soft
        self.hard = self.sim.hard
        self.seq = 0
        self.vision_id = self.config.robot.id
        self.channels = (self.config.fpga.pwm_channel_left, self.config.fpga.pwm_channel_right)

    # --- time ----------------------------------------------------------------------------
    @property
    def k(self) -> int:
        return self.sim.tick_index

    @property
    def t(self) -> float:
        return self.sim.time_s

    def tick(self, vision: bool = True) -> TickRecord:
        """One period: the robot advances, the hard tick, the soft side; maybe a frame."""
        record = self.sim.tick()
        if vision and self.k % VISION_EVERY == 0:
            self.sim.vision_frame(self.frame(self.t))
        return record

    def run(
        self,
        duration_s: float,
        vision: bool = True,
        repeat: protocol.Command | None = None,
        every_s: float = 0.1,
        check: Callable[[], None] | None = None,
    ) -> None:
        """``duration_s`` of ticks; ``repeat``: re-send that command every ``every_s``
        (as a brain does); ``check`` runs after every tick."""
        n = round(duration_s / DT)
        period = max(round(every_s / DT), 1)
        for i in range(1, n + 1):
            self.tick(vision)
            if check is not None:
                check()
            if repeat is not None and i % period == 0:
                assert isinstance(self.command(repeat), Accepted)

    def stall(self, duration_s: float) -> None:
        """Simulated time passes but the control loop does not tick (a hung loop)."""
        self.sim.stall(duration_s)

    def localise(self) -> None:
        self.run(0.1)
        assert self.core.localised, self.core.estimator.status().reason

    # --- messages ------------------------------------------------------------------------
    def frame(self, t: float, robot_id: int | None = None, dx_m: float = 0.0) -> Any:
        x, y, h = self.robot.plant.pose()
        obs = protocol.Observation(
            robot_id=self.vision_id if robot_id is None else robot_id,
            x_m=x + dx_m,
            y_m=y,
            heading_rad=math.remainder(h, math.tau),
        )
        return protocol.VisionFrame(seq=self.k, frame=self.k, capture_time_s=t, observations=[obs])

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def velocity(self, speed: float = SPEED, angle: float = 0.0) -> protocol.SetVelocity:
        return protocol.SetVelocity(
            seq=self.next_seq(), stamp_s=self.t, angle_rad=angle, speed_mps=speed
        )

    def halt_msg(self) -> protocol.Halt:
        return protocol.Halt(seq=self.next_seq(), stamp_s=self.t)

    def kick_msg(self, power: float) -> protocol.Kick:
        return protocol.Kick(seq=self.next_seq(), stamp_s=self.t, power=power)

    def point_msg(self, x: float, y: float, h: float | None = None) -> protocol.SetPoint:
        return protocol.SetPoint(seq=self.next_seq(), stamp_s=self.t, x_m=x, y_m=y, heading_rad=h)

    def trajectory_msg(self, *points: tuple[float, float]) -> protocol.SetTrajectory:
        wps = [protocol.Waypoint(x_m=x, y_m=y, vx_mps=0.0, vy_mps=0.0) for x, y in points]
        return protocol.SetTrajectory(seq=self.next_seq(), stamp_s=self.t, waypoints=wps)

    def command(self, message: protocol.Command, source: str = "brain") -> Any:
        return self.sim.command(message, source)  # type: ignore[arg-type]

    # --- what the robot does ---------------------------------------------------------------
    def pwm(self) -> list[tuple[float, bool]]:
        """(duty, enabled) of both motor channels as the H-bridges see them."""
        return [self.card.pwm_output(ch) for ch in self.channels]

    def duties(self) -> list[float]:
        return [duty for duty, _ in self.pwm()]

    def assert_pwm_cut(self) -> None:
        for duty, enabled in self.pwm():
            assert duty == 0.0 or not enabled, self.pwm()

    @property
    def x(self) -> float:
        return self.robot.plant.pose()[0]

    @property
    def speed(self) -> float:
        return abs(self.robot.state.v_mps)

    def drive(self, duration_s: float = 1.0) -> None:
        """Localise, then drive along +x at SPEED for ``duration_s`` (commands at 10 Hz)."""
        self.localise()
        assert isinstance(self.command(self.velocity()), Accepted)
        self.run(duration_s, repeat=self.velocity())
        assert self.speed > 0.2 and all(d > 0.0 for d in self.duties()), self.duties()


def _status_frames(core: SoftCore) -> int:
    s = core.estimator.status()
    return (
        s.frames_accepted
        + s.frames_rejected_outlier
        + s.frames_dropped_too_old
        + s.frames_dropped_not_finite
        + s.frames_dropped_future
    )


# --- 1. setVelocity -----------------------------------------------------------------------------


@pytest.mark.slow
def test_set_velocity_drives_the_true_robot_along_x_at_the_commanded_speed():
    rig = Rig()
    rig.localise()
    result = rig.command(rig.velocity(SPEED, 0.0))
    assert isinstance(result, Accepted) and not result.clamped
    rig.run(2.0, repeat=rig.velocity())
    x0 = rig.x
    rig.run(1.0, repeat=rig.velocity())  # 3 s after the command
    x1, y1, h1 = rig.robot.plant.pose()
    assert x1 - x0 == pytest.approx(SPEED, abs=0.05)  # over the last second
    assert rig.robot.state.v_mps == pytest.approx(SPEED, abs=0.05)
    assert abs(y1) < 0.02 and abs(math.remainder(h1, math.tau)) < 0.05
    assert rig.core.mode == "velocity" and rig.core.faults == []


# --- 2. Halt ------------------------------------------------------------------------------------


@pytest.mark.slow
def test_halt_clears_the_pwm_before_any_tick_and_the_robot_comes_to_rest():
    rig = Rig()
    rig.drive(1.0)
    assert isinstance(rig.command(rig.halt_msg(), "brain"), Accepted)
    assert rig.duties() == [0.0, 0.0]  # at once, in the receiving callback
    assert rig.core.mode == "halted" and rig.core.counters.halts == 1
    assert not rig.core.operator_halt  # a brain Halt does not latch
    rig.run(2.0)
    assert rig.speed < 0.02 and abs(rig.robot.state.w_radps) < 0.05
    assert rig.core.mode == "halted" and rig.core.faults == []


# --- 3. deadman ---------------------------------------------------------------------------------


def test_a_setvelocity_stream_accelerates_without_braking_at_each_repeat():
    """Found with the flight recorder: each 10 Hz repeat used to re-anchor the reference at
    the lagging robot; the PWM then flipped sign for ~6 ticks every 0.1 s while
    accelerating."""
    rig = Rig()
    rig.localise()
    assert isinstance(rig.command(rig.velocity()), Accepted)
    words: list[tuple[int, int]] = []

    def check() -> None:
        out = rig.core.last_output
        words.append((out.pwm_word_left, out.pwm_word_right))

    rig.run(0.5, repeat=rig.velocity(), check=check)
    ramp = words[20:300]  # after the first ticks, until the speed is reached
    assert all(left > 0 and right > 0 for left, right in ramp), min(ramp)
    assert rig.speed > 0.25


@pytest.mark.parametrize("time_constant_s", [0.02, 0.0])
def test_camera_corrections_do_not_make_the_pwm_jump(time_constant_s):
    """Found with the flight recorder and the visualiser: each camera correction steps the
    estimate by a millimetre or so, the kinematic command by ~1 mm/s, and its one-tick
    derivative (the dynamic layer's feed-forward) hit the acceleration limit: the PWM words
    jumped by more than half of full scale ~60 times a second. Low-passing the feed-forward
    (control.dynamics.feedforward_time_constant_s) keeps them smooth; 0 is the paper's raw
    difference, kept here to show the test finds the jumps."""
    rig = Rig(control={"dynamics": {"feedforward_time_constant_s": time_constant_s}})
    rig.drive(0.5)
    noise = iter([0.001, -0.001] * 1000)  # camera noise: +-1 mm along x, alternating
    words: list[int] = []
    for _ in range(1000):
        rig.tick(vision=False)
        if rig.k % VISION_EVERY == 0:
            rig.sim.vision_frame(rig.frame(rig.t, dx_m=next(noise)))
        if rig.k % 100 == 0:
            rig.command(rig.velocity())
        words.append(rig.core.last_output.pwm_word_left)
    jumps = sum(abs(b - a) > 16384 for a, b in itertools.pairwise(words))
    if time_constant_s > 0.0:
        assert jumps == 0, jumps
    else:
        assert jumps >= 30  # ~60 frames in the second: most of them kick the PWM


def test_deadman_stops_a_velocity_command_that_is_not_repeated():
    rig = Rig(safety={"command_timeout_s": 0.3})
    rig.localise()
    assert isinstance(rig.command(rig.velocity()), Accepted)
    rig.run(0.25)
    assert rig.core.mode == "velocity" and rig.core.counters.deadman_stops == 0
    rig.run(0.1)  # 0.35 s without a command
    assert rig.core.counters.deadman_stops == 1
    assert rig.core.mode == "halted"
    assert any("deadman" in e for e in rig.core.events)
    rig.run(1.5)
    assert rig.speed < 0.02
    assert rig.core.counters.deadman_stops == 1  # once, not every tick


def test_deadman_does_not_stop_velocity_commands_repeated_in_time():
    rig = Rig(safety={"command_timeout_s": 0.3})
    rig.drive(1.5)  # repeated every 0.1 s
    assert rig.core.counters.deadman_stops == 0
    assert rig.core.mode == "velocity" and rig.speed > 0.2


@pytest.mark.parametrize("kind", ["trajectory", "point"])
def test_deadman_does_not_stop_a_trajectory_or_a_set_point(kind):
    rig = Rig(safety={"command_timeout_s": 0.3})
    rig.localise()
    x0, y0, _ = rig.robot.plant.pose()
    target = (x0 + 0.6, y0)
    msg = rig.trajectory_msg(target) if kind == "trajectory" else rig.point_msg(*target)
    assert isinstance(rig.command(msg), Accepted)
    rig.run(1.2)  # four timeouts without a command
    assert rig.core.counters.deadman_stops == 0
    assert rig.core.mode == kind
    assert rig.x - x0 > 0.15  # still on its way to the target


# --- 4. fault on an exception in the tick ------------------------------------------------------


def test_an_exception_in_the_tick_enters_fault_holds_pwm_at_zero_until_a_new_command(
    monkeypatch,
):
    rig = Rig()
    rig.drive(1.0)
    core = rig.core
    before = core.telemetry(1, rig.t, None)
    assert before is not None and before.mode == "velocity" and before.pwm != [0, 0]
    real_step = rig.hard.step.step
    calls = {"n": 0}

    def failing_once(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("injected step failure")
        return real_step(*args, **kwargs)

    monkeypatch.setattr(rig.hard.step, "step", failing_once)
    assert rig.tick().inputs.status == TICK_RAISED  # does not raise
    assert core.mode == "fault"
    assert len(core.faults) == 1
    assert "RuntimeError" in core.faults[0] and "injected step failure" in core.faults[0]
    assert core.counters.tick_exceptions == 1 and core.counters.faults == 1
    assert rig.duties() == [0.0, 0.0]

    # The step works again, but the PWM is held at zero while the fault lasts.
    records = []
    for _ in range(300):
        records.append(rig.tick())
        assert rig.duties() == [0.0, 0.0]
        assert core.mode == "fault"
    assert calls["n"] == 301 and all(r.inputs.status == TICK_OK for r in records)
    assert all(r.inputs.outputs_held for r in records)
    assert rig.speed < 0.25  # no longer driven
    telemetry = core.telemetry(2, rig.t, None)
    assert telemetry is not None
    assert telemetry.mode == "fault" and telemetry.pwm == [0, 0]
    assert telemetry.faults == core.faults

    # A Halt does not clear the fault; a new accepted motion command does.
    assert isinstance(rig.command(rig.halt_msg()), Accepted)
    assert core.mode == "fault"
    assert isinstance(rig.command(rig.velocity()), Accepted)
    rig.tick()  # the control loop takes the plan at its next tick, clearing the fault
    assert core.mode == "velocity" and core.faults == []
    rig.run(1.5, repeat=rig.velocity())
    assert rig.speed > 0.2 and all(d > 0.0 for d in rig.duties())
    assert core.counters.faults == 1 and core.mode == "velocity"


# --- 5. the card's watchdog tripped -------------------------------------------------------------


def test_a_tripped_watchdog_cuts_the_pwm_and_the_next_tick_enters_fault():
    rig = Rig()
    rig.drive(1.0)
    rig.stall(0.050)  # no tick for 50 ms; the card's watchdog is 20 ms
    assert rig.card.watchdog_tripped
    rig.assert_pwm_cut()
    rig.tick()
    core = rig.core
    assert core.mode == "fault"
    assert "watchdog" in core.faults[0]
    rig.run(0.2)
    rig.assert_pwm_cut()
    assert core.mode == "fault" and not rig.card.watchdog_tripped  # reloaded, still held
    # A new command reconfigures the card and drives again.
    assert isinstance(rig.command(rig.velocity()), Accepted)
    rig.run(1.5, repeat=rig.velocity())
    assert core.mode == "velocity" and rig.speed > 0.2
    assert all(d > 0.0 and en for d, en in rig.pwm())


# --- 6. the card is dead ------------------------------------------------------------------------


def test_a_dead_card_enters_fault_and_is_not_touched_again():
    rig = Rig()
    rig.drive(0.5)
    rig.card.close()  # every access raises RegisterAccessError from now on
    assert rig.tick().inputs.status == TICK_RAISED
    core = rig.core
    assert core.card_dead and core.mode == "fault"
    assert "RegisterAccessError" in core.faults[0]
    accesses = rig.card.access_count
    rig.run(0.1)  # does not raise
    assert rig.card.access_count == accesses
    assert rig.sim.last.inputs.status == TICK_CARD_DEAD
    # Commands neither raise nor touch the card; the fault stays.
    assert isinstance(rig.command(rig.halt_msg()), Accepted)
    for msg in (rig.velocity(), rig.kick_msg(1.0)):
        refused = rig.command(msg)
        assert isinstance(refused, Refused) and refused.code == "fault_active"
    rig.run(0.1)
    assert rig.card.access_count == accesses
    assert core.card_dead and core.mode == "fault"
    # Hands off: the card's own watchdog has cut the bridges.
    assert rig.card.watchdog_tripped
    assert all(not enabled for _, enabled in rig.pwm())
    assert not rig.robot.kicker_on


def test_a_card_access_failing_while_clearing_a_fault_keeps_the_fault_and_does_not_raise():
    rig = Rig()
    rig.drive(0.5)
    core = rig.core
    rig.card.inject_fault("read", hm.REG_WDTIMER)  # the tick's watchdog check raises once
    assert rig.tick().inputs.status == TICK_RAISED
    assert core.mode == "fault" and not core.card_dead
    assert "watchdog_tripped" in core.faults[0]  # the stage that raised
    rig.run(0.05)
    rig.card.inject_fault("write", hm.REG_GMODEREG)  # reconfiguring the card fails once
    # The command is taken (the soft side cannot know); the control loop's attempt to
    # clear the fault at its next tick fails: the fault stays, the plan becomes a halt.
    assert isinstance(rig.command(rig.velocity()), Accepted)
    rig.tick()  # does not raise
    assert core.mode == "fault" and "reconfiguring" in core.faults[0]
    assert any("could not be cleared" in e for e in core.events)
    assert not core.card_dead and rig.hard.plan.mode == "halted"
    rig.run(0.05)
    assert rig.duties() == [0.0, 0.0]
    assert isinstance(rig.command(rig.velocity()), Accepted)  # the card answers again
    rig.tick()
    assert core.mode == "velocity"
    rig.run(1.0, repeat=rig.velocity())
    assert rig.speed > 0.2 and core.counters.faults == 1


# --- 7. operator halt ---------------------------------------------------------------------------


def test_an_operator_halt_latches_until_a_control_command_releases_it():
    rig = Rig()
    rig.localise()
    assert isinstance(rig.command(rig.halt_msg(), "control"), Accepted)
    assert rig.core.operator_halt and rig.core.mode == "halted"
    for msg in (rig.velocity(), rig.point_msg(1.0, 0.0)):
        refused = rig.command(msg, "brain")
        assert isinstance(refused, Refused) and refused.code == OPERATOR_HALT
    kick = rig.command(rig.kick_msg(0.5), "brain")  # no kick into a hand near the robot
    assert isinstance(kick, Refused) and kick.code == OPERATOR_HALT
    assert isinstance(rig.command(rig.halt_msg(), "brain"), Accepted)  # Halt is always taken
    rig.run(0.3)
    assert rig.core.mode == "halted" and rig.speed < 0.01
    assert isinstance(rig.command(rig.velocity(), "control"), Accepted)
    assert not rig.core.operator_halt and rig.core.mode == "velocity"
    assert isinstance(rig.command(rig.velocity(), "brain"), Accepted)
    rig.run(1.0, repeat=rig.velocity())
    assert rig.speed > 0.2
    assert rig.core.counters.refusals == 3


# --- 8. not localised ---------------------------------------------------------------------------


def test_motion_commands_are_refused_until_localised_but_halt_and_kick_are_taken():
    rig = Rig()
    rig.run(0.1, vision=False)
    core = rig.core
    assert not core.localised
    x0, y0, _ = rig.robot.plant.pose()
    for msg in (rig.velocity(), rig.point_msg(x0 + 0.5, y0), rig.trajectory_msg((x0 + 0.5, y0))):
        refused = rig.command(msg)
        assert isinstance(refused, Refused) and refused.code == NOT_LOCALISED
        assert refused.reason == core.estimator.status().reason
        assert "vision" in refused.reason
    assert core.mode == "idle"
    assert isinstance(rig.command(rig.halt_msg()), Accepted)
    assert isinstance(rig.command(rig.kick_msg(0.5)), KickPulse)
    rig.run(0.3, vision=False)
    assert rig.speed < 0.01 and rig.duties() == [0.0, 0.0]
    assert len(rig.robot.kicker_pulses) == 1


def test_without_require_localised_set_velocity_is_accepted_before_vision():
    rig = Rig(safety={"require_localised": False})
    rig.run(0.1, vision=False)
    assert not rig.core.localised
    assert isinstance(rig.command(rig.velocity()), Accepted)
    rig.run(1.0, vision=False, repeat=rig.velocity())
    assert rig.core.mode == "velocity" and rig.speed > 0.1


# --- 9. kicker ----------------------------------------------------------------------------------


@pytest.mark.parametrize("power", [0.0, 0.5, 1.0])
def test_kick_pulses_the_kicker_output_for_the_width_mapped_from_power(power):
    rig = Rig()
    rig.run(0.02, vision=False)
    kcfg = rig.config.kicker
    width = kcfg.min_pulse_s + power * (kcfg.max_pulse_s - kcfg.min_pulse_s)
    t_cmd = rig.t + 0.0004  # between two ticks
    pulse = rig.sim.command(rig.kick_msg(power), "brain", now_s=t_cmd)
    assert isinstance(pulse, KickPulse)
    assert pulse.end_s - pulse.start_s == pytest.approx(width)
    rig.run(0.03, vision=False)
    assert not rig.robot.kicker_on
    [(start, end)] = rig.robot.kicker_pulses
    assert t_cmd <= start + 1e-9 <= t_cmd + DT + 1e-9  # the first tick after the command
    assert end - start == pytest.approx(width, abs=DT + 1e-9)
    assert rig.core.counters.kicks == 1


def test_a_second_kick_during_recharge_is_refused():
    rig = Rig()
    assert isinstance(rig.command(rig.kick_msg(1.0)), KickPulse)
    rig.run(0.5, vision=False)
    refused = rig.command(rig.kick_msg(1.0))
    assert isinstance(refused, Refused) and refused.code == KICKER_RECHARGING
    rig.run(0.1, vision=False)
    assert len(rig.robot.kicker_pulses) == 1 and not rig.robot.kicker_on
    rig.run(rig.config.kicker.recharge_s, vision=False)  # recharged
    assert isinstance(rig.command(rig.kick_msg(1.0)), KickPulse)
    rig.run(0.05, vision=False)
    assert len(rig.robot.kicker_pulses) == 2
    assert rig.core.counters.kicks == 2


def test_a_halt_during_a_kick_pulse_drops_the_kicker_output():
    rig = Rig()
    assert isinstance(rig.command(rig.kick_msg(1.0)), KickPulse)  # 10 ms pulse
    rig.run(0.003, vision=False)
    assert rig.robot.kicker_on
    assert isinstance(rig.command(rig.halt_msg()), Accepted)
    assert not rig.robot.kicker_on  # at once, like the PWM
    rig.run(0.03, vision=False)
    assert not rig.robot.kicker_on
    [(start, end)] = rig.robot.kicker_pulses
    assert end - start < 0.005


# --- 10. vision ---------------------------------------------------------------------------------


def test_frames_are_fused_as_they_arrive_and_the_newest_correction_reaches_the_tick():
    """Each camera frame is fused on the soft side when it arrives (its latency replayed);
    a stale, far-off one is rejected by the gate; the control loop takes only the newest
    correction at its next tick."""
    rig = Rig()
    rig.localise()
    core = rig.core
    frames, samples, processed = (
        core.counters.vision_frames,
        core.counters.vision_samples,
        _status_frames(core),
    )
    accepted = core.estimator.status().frames_accepted
    rejected = core.estimator.status().frames_rejected_outlier
    rig.tick(vision=False)
    t = rig.t
    sent = len(core.outbox)
    rig.sim.vision_frame(rig.frame(t - 0.002, dx_m=0.8))  # stale and far off
    rig.sim.vision_frame(rig.frame(t))  # the newest: the truth
    assert core.counters.vision_frames == frames + 2
    assert core.counters.vision_samples == samples + 2
    status = core.estimator.status()
    assert _status_frames(core) == processed + 2  # both reached the EKF
    assert status.frames_accepted == accepted + 1
    assert status.frames_rejected_outlier == rejected + 1 and status.relocations == 0
    corrections = [m for m in core.outbox[sent:] if m[0] == "correction"]
    assert len(corrections) == 2
    record = rig.tick(vision=False)
    assert record.inputs.correction_id == corrections[-1][1]  # the newest one
    assert abs(record.output.x_m - rig.x) < 0.01


def test_a_frame_for_another_robot_id_does_not_localise():
    rig = Rig()
    rig.vision_id = rig.config.robot.id + 1
    rig.run(0.2)
    core = rig.core
    assert core.counters.vision_frames == round(0.2 / DT) // VISION_EVERY
    assert core.counters.vision_samples == 0
    assert not core.localised
    refused = rig.command(rig.velocity())
    assert isinstance(refused, Refused) and refused.code == NOT_LOCALISED
    rig.vision_id = rig.config.robot.id  # our own id localises
    rig.run(0.1)
    assert core.localised


# --- 11. property: random command sequences --------------------------------------------------

_source = st.sampled_from(["brain", "control"])
_angle = st.floats(-2 * math.pi, 2 * math.pi, allow_nan=False)
_coord = st.floats(-100.0, 100.0, allow_nan=False)
_ticks = st.tuples(st.just("tick"), st.integers(1, 300))
_action = st.one_of(
    _ticks,  # listed thrice: mostly ticking, as the daemon does
    _ticks,
    _ticks,
    st.tuples(st.just("velocity"), _angle, st.floats(0.0, 10.0, allow_nan=False), _source),
    st.tuples(st.just("halt"), _source),
    st.tuples(st.just("kick"), st.floats(0.0, 1.0, allow_nan=False), _source),
    st.tuples(st.just("point"), _coord, _coord, st.none() | _angle, _source),
    st.tuples(st.just("break_step")),  # the next step raises once
    st.tuples(st.just("stall"), st.integers(5, 40)),  # ms without a tick
)


@settings(
    max_examples=30,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(st.lists(_action, min_size=8, max_size=30))
@pytest.mark.slow
def test_random_command_sequences_never_leave_pwm_on_in_fault_or_after_halt(actions):
    rig = Rig()
    rig.localise()
    core = rig.core
    real_step = rig.hard.step.step
    broken = {"armed": False}

    def step(*args, **kwargs):
        if broken["armed"]:
            broken["armed"] = False
            raise RuntimeError("injected")
        return real_step(*args, **kwargs)

    rig.hard.step.step = step  # instance attribute: the core calls self.step.step

    def check_fault_pwm() -> None:
        if core.mode == "fault":
            rig.assert_pwm_cut()
            telemetry = core.telemetry(0, rig.t, None)
            assert telemetry is None or telemetry.pwm == [0, 0]

    for action in actions:
        kind = action[0]
        if kind == "tick":
            for _ in range(action[1]):
                record = rig.tick()
                assert record.inputs.status in (TICK_OK, TICK_RAISED)
                check_fault_pwm()
        elif kind == "stall":
            rig.stall(action[1] * DT)
        elif kind == "break_step":
            broken["armed"] = True
        elif kind == "halt":
            assert isinstance(rig.command(rig.halt_msg(), action[1]), Accepted)
            rig.assert_pwm_cut()
            assert core.mode in ("halted", "fault")
        else:
            if kind == "velocity":
                msg = rig.velocity(action[2], action[1])
            elif kind == "kick":
                msg = rig.kick_msg(action[1])
            else:
                msg = rig.point_msg(action[1], action[2], action[3])
            result = rig.command(msg, action[-1])
            assert isinstance(result, Accepted | KickPulse | Refused)
        check_fault_pwm()
    rig.run(0.05)  # a few more ticks never raise
    check_fault_pwm()
