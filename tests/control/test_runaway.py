"""The runaway and stall monitor alone (racbotd/control/runaway.py), on a synthetic wheel.

One wheel at 1 kHz: a saturating velocity loop commands a current, the wheel accelerates
at 1.3 m/s^2 per full current (what one wheel gives the simulated robot), its position is
read as whole counts (24.8 um each, optionally jittering a count) and tracked by the
control step's own alpha-beta tracker. Wired right the loop converges; with the lead or the
encoder reversed its feedback is positive and the wheel runs away. What the user relies on:
a runaway is named after ``runaway_time_s`` and not before, a held wheel after
``stall_time_s`` and not during the paper's 0.4 s blocks; braking, coasting, a push the
motors can hold and random driving with noisy counts never trip; a restored monitor goes on
bit for bit. The lock-step tests (tests/realtime/test_runaway_lockstep.py) run it in the
daemon's tick on the simulated robot.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable
from dataclasses import dataclass

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from racbotd.config import ControlConfig, SafetyConfig
from racbotd.control.encoders import AlphaBetaTracker
from racbotd.control.interfaces import StepMode, StepOutput
from racbotd.control.runaway import OK, RUNAWAY, STALL, WINDOW_S, RunawayMonitor, WheelWatch

DT = 0.001
SAFETY = SafetyConfig()
CONTROL = ControlConfig()
I_MAX = CONTROL.motor.max_current_a
NM_PER_A = CONTROL.drivetrain.gear_ratio / CONTROL.motor.current_per_torque_a_per_nm
M_PER_COUNT = (
    2.0
    * math.pi
    * CONTROL.geometry.wheel_radius_m
    / (CONTROL.encoder.counts_per_motor_rev * CONTROL.drivetrain.gear_ratio)
)
FULL_ACCEL_MPS2 = 1.3  # one wheel at max current, the simulated robot (1.1-1.4 measured)
GAIN_A_PER_MPS = I_MAX / 0.07  # full current at 7 cm/s of error (k_v m r / 2 k_i, ~)
FRICTION_PER_S = 0.3


def _monitor() -> RunawayMonitor:
    return RunawayMonitor(SAFETY, CONTROL)


_TEMPLATE = StepOutput(
    **dict(
        {name: 0.0 for name in StepOutput._fields},
        pwm_word_left=0,
        pwm_word_right=0,
        mode=StepMode.TRACK,
        dt_s=DT,
    )
)
"""A step's output going straight ahead (w_d = 0), both wheels at rest, nothing commanded."""


def _left(
    monitor: RunawayMonitor,
    current_a: float,
    speed_mps: float,
    desired_mps: float,
    travel_m: float,
    dt_s: float = DT,
) -> int:
    """One tick of the left wheel (the right one at rest, not driven): what the monitor
    says as OK, RUNAWAY or STALL (-1: something about the right wheel)."""
    out = _TEMPLATE._replace(
        dt_s=dt_s,
        current_left_a=current_a,
        torque_left_nm=current_a * NM_PER_A,
        wheel_speed_left_mps=speed_mps,
        v_d_mps=desired_mps,
    )
    reason = monitor.check(out, travel_m, 0.0)
    if reason is None:
        return OK
    if reason.startswith("wheel_runaway_left: "):
        return RUNAWAY
    return STALL if reason.startswith("encoder_stalled_left: ") else -1


@dataclass
class Trip:
    """Where a synthetic run ended: the first non-OK code and its time (None: none)."""

    code: int
    time_s: float | None
    watch: WheelWatch  # the left wheel's
    final_speed_mps: float


def _drive(
    desired: Callable[[float], float],
    duration_s: float,
    *,
    lead: float = 1.0,
    encoder: float = 1.0,
    push_mps2: Callable[[float], float] = lambda _t: 0.0,
    blocked: Callable[[float], bool] = lambda _t: False,
    driven: Callable[[float], bool] = lambda _t: True,
    jitter_counts: int = 0,
    seed: int = 0,
    monitor: RunawayMonitor | None = None,
) -> Trip:
    """Run the synthetic wheel (module docstring) until the monitor reports or the time is
    up. ``lead``/``encoder`` -1: that one reversed; ``driven`` False: the bridge is off
    (the command still computed, nothing applied, and the current reported zero)."""
    rng = random.Random(seed)
    monitor = monitor if monitor is not None else _monitor()
    watch = monitor.left
    tracker = AlphaBetaTracker(CONTROL.encoder.speed_filter_time_constant_s)
    position = speed = 0.0
    old_counts = 0
    for k in range(1, round(duration_s / DT) + 1):
        t = k * DT
        counts = math.floor(encoder * position / M_PER_COUNT)
        if jitter_counts:
            counts += rng.randint(-jitter_counts, jitter_counts)
        measured = tracker.update(float(counts), DT) * M_PER_COUNT
        travel = (counts - old_counts) * M_PER_COUNT
        old_counts = counts
        wanted = desired(t)
        current = max(-I_MAX, min(I_MAX, GAIN_A_PER_MPS * (wanted - measured)))
        if not driven(t):
            current = 0.0
        code = _left(monitor, current, measured, wanted, travel)
        if code != OK:
            return Trip(code, t, watch, speed)
        if blocked(t):
            speed = 0.0
        else:
            accel = lead * FULL_ACCEL_MPS2 * current / I_MAX - FRICTION_PER_S * speed
            speed += (accel + push_mps2(t)) * DT
            position += speed * DT
    return Trip(OK, None, watch, speed)


def _steps(*segments: tuple[float, float]) -> Callable[[float], float]:
    """Desired speed: (until_s, speed) segments, the last one held."""

    def desired(t: float) -> float:
        for until, value in segments:
            if t < until:
                return value
        return segments[-1][1]

    return desired


# --- runaway -----------------------------------------------------------------------------------


def test_a_reversed_lead_runs_away_and_is_named_after_runaway_time_not_before():
    trip = _drive(lambda _t: 0.3, 1.0, lead=-1.0)
    assert trip.code == RUNAWAY
    assert trip.time_s is not None
    # The conditions hold from the first window (the wheel accelerates backwards at once),
    # then must hold runaway_time_s of windows at a stretch.
    assert SAFETY.runaway_time_s <= trip.time_s <= SAFETY.runaway_time_s + 2 * WINDOW_S
    assert trip.watch.runaway_s >= SAFETY.runaway_time_s
    assert trip.final_speed_mps < -0.2  # it was running away backwards, at full current


def test_a_reversed_encoder_runs_away_too():
    trip = _drive(lambda _t: -0.3, 1.0, encoder=-1.0)
    assert trip.code == RUNAWAY
    assert trip.time_s is not None
    assert SAFETY.runaway_time_s <= trip.time_s <= SAFETY.runaway_time_s + 2 * WINDOW_S
    assert trip.final_speed_mps < -0.2  # the wheel really drives the wanted way, too fast


def test_a_runaway_shorter_than_runaway_time_is_not_named():
    # Reversed only for the first 0.2 s, then the lead is right again (the bridge off for a
    # moment lets the loop recover): the timer reached 0.2 s and restarted.
    monitor = _monitor()
    first = _drive(lambda _t: 0.3, 0.2, lead=-1.0, monitor=monitor)
    assert first.code == OK
    watch = monitor.left
    assert 0.15 < watch.runaway_s < SAFETY.runaway_time_s
    monitor.reset()
    assert watch.runaway_s == 0.0 and watch.peak_runaway_s > 0.15  # the peak is the run's
    assert _drive(lambda _t: 0.3, 2.0, monitor=monitor).code == OK


def test_braking_reversing_and_coasting_never_trip():
    profile = _steps((0.5, 0.6), (1.0, 0.0), (1.5, -0.6), (2.0, 0.6), (2.5, 0.0), (3.0, 0.3))
    braking = _drive(profile, 3.0)
    assert braking.code == OK
    # A reversal of the torque ends the window's steady drive: the timer never starts.
    assert braking.watch.peak_runaway_s < 0.1 * SAFETY.runaway_time_s
    # The bridge off from 1 s (the command still asks for 0.6 m/s): the wheel coasts down
    # against the wanted speed, its error growing, but it is not driven.
    coasting = _drive(_steps((3.0, 0.6)), 3.0, driven=lambda t: t < 1.0)
    assert coasting.code == OK and coasting.watch.peak_runaway_s == 0.0
    # The same profile with the lead reversed is named (the watch was on all along).
    assert _drive(profile, 3.0, lead=-1.0).code == RUNAWAY


def test_a_push_the_motors_can_hold_does_not_trip_one_that_overpowers_them_does():
    # 1 m/s^2 against the wheel (below the motor's 1.3): held, never a runaway.
    held = _drive(lambda _t: 0.3, 2.0, push_mps2=lambda t: -1.0 if 0.5 <= t < 1.5 else 0.0)
    assert held.code == OK and held.watch.peak_runaway_s < 0.05
    # 2.2 m/s^2 against it for 1 s: the wheel is driven backwards at full current, 0.9 m/s^2
    # net against its torque. Indistinguishable from a runaway, named as one.
    overpowered = _drive(lambda _t: 0.3, 2.0, push_mps2=lambda t: -2.2 if 0.5 <= t < 1.5 else 0.0)
    assert overpowered.code == RUNAWAY
    assert overpowered.time_s is not None and overpowered.time_s > 0.5 + SAFETY.runaway_time_s


# --- stall -------------------------------------------------------------------------------------


def test_a_held_wheel_stalls_after_stall_time_not_during_a_04_s_block():
    # The paper's block (setvelocity-disturbed): 0.4 s, then the wheel runs again.
    block = _drive(lambda _t: 0.3, 3.0, blocked=lambda t: 1.0 <= t < 1.4)
    assert block.code == OK
    assert 0.3 < block.watch.peak_stall_s <= 0.4
    # Held from 1 s on: named stall_time_s after the first window wholly without motion.
    held = _drive(lambda _t: 0.3, 3.0, blocked=lambda t: t >= 1.0)
    assert held.code == STALL
    assert held.time_s is not None
    assert 1.0 + SAFETY.stall_time_s <= held.time_s <= 1.0 + SAFETY.stall_time_s + 2 * WINDOW_S


def test_a_dead_encoder_stalls_whatever_its_tracker_reads():
    # A frozen counter while the wheel is driven: the encoder's travel is exactly zero. The
    # speed the step reports is the tracker's, fed the model's expected acceleration, so it
    # drifts (30 mm/s in the lock-step run): the stall is judged on the count travels.
    monitor = _monitor()
    codes = [_left(monitor, I_MAX, 0.03, 0.3, 0.0) for _ in range(1500)]
    first = next(i for i, code in enumerate(codes, 1) if code != OK)
    # The first tick opens the first window: stall_time_s of windows end one tick later.
    assert codes[first - 1] == STALL and first == round(SAFETY.stall_time_s / DT) + 1


def test_a_wheel_moving_slowly_while_driven_hard_is_not_stalled():
    # Driven at full current while creeping at 1 cm/s (twice the stall speed): a wheel
    # against a heavy load, not a stopped one.
    monitor = _monitor()
    for _ in range(3000):
        assert _left(monitor, I_MAX, 0.01, 0.3, 0.01 * DT) == OK
    assert monitor.left.peak_stall_s < 0.1
    # At 2 mm/s it is stopped, as far as a wheel driven at full current goes.
    codes = [_left(monitor, I_MAX, 0.002, 0.3, 0.002 * DT) for _ in range(1100)]
    assert STALL in codes


def test_a_wheel_held_still_on_purpose_is_not_stalled():
    # Holding a point against a pull: driven hard, no motion, but asked for a few cm/s at
    # most (the velocity loop's share of the force); the same asked 0.3 m/s is a stall.
    monitor = _monitor()
    for _ in range(3000):
        assert _left(monitor, 0.75 * I_MAX, 0.0, 0.04, 0.0) == OK
    assert monitor.left.peak_stall_s == 0.0
    codes = [_left(monitor, 0.75 * I_MAX, 0.0, 0.3, 0.0) for _ in range(1100)]
    assert STALL in codes


# --- random driving ------------------------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(
    speeds=st.lists(st.floats(-1.0, 1.0), min_size=1, max_size=5),
    segment_s=st.floats(0.1, 0.4),
    push=st.floats(-1.0, 1.0),
    push_start_s=st.floats(0.0, 2.0),
    jitter=st.integers(0, 1),
    seed=st.integers(0, 2**16),
)
def test_random_normal_driving_with_noisy_counts_never_trips(
    speeds, segment_s, push, push_start_s, jitter, seed
):
    """Speed steps of either sign (full-current accelerations and brakings), a push the
    motors can hold, counts jittering by a count: no runaway and no stall, ever; the same
    driving with the lead reversed (any speed asked for: positive feedback diverges from any
    error) is named a runaway."""
    profile = _steps(*((segment_s * (i + 1), v) for i, v in enumerate(speeds)))

    def push_mps2(t: float) -> float:
        return push if push_start_s <= t < push_start_s + 0.5 else 0.0

    duration = segment_s * len(speeds) + 0.5
    trip = _drive(profile, duration, push_mps2=push_mps2, jitter_counts=jitter, seed=seed)
    assert trip.code == OK, trip
    assert trip.watch.peak_runaway_s < 0.5 * SAFETY.runaway_time_s
    assert trip.watch.peak_stall_s < 0.5 * SAFETY.stall_time_s
    if max(abs(v) for v in speeds) >= 0.1:
        reversed_lead = _drive(
            profile, duration + 1.0, lead=-1.0, push_mps2=push_mps2, jitter_counts=jitter, seed=seed
        )
        assert reversed_lead.code == RUNAWAY


# --- the monitor of both wheels ------------------------------------------------------------------


def _output(**values: float) -> StepOutput:
    return _TEMPLATE._replace(**values)


def test_the_reason_names_the_wheel_and_what_was_seen():
    """Straight ahead at 0.3 m/s wanted; the right wheel held (stall), then the left one
    reversed (runaway): each named with its wheel, the name first."""
    monitor = _monitor()
    reasons = []
    for k in range(1, 1200):
        out = _output(
            time_s=k * DT,
            v_d_mps=0.3,
            current_left_a=0.1,
            current_right_a=I_MAX,
            torque_right_nm=I_MAX * NM_PER_A,
            wheel_speed_left_mps=0.3,
        )
        reason = monitor.check(out, 0.3 * DT, 0.0)
        if reason is not None:
            reasons.append((k, reason))
            break
    assert len(reasons) == 1 and reasons[0][0] == round(SAFETY.stall_time_s / DT) + 1
    assert reasons[0][1].startswith("encoder_stalled_right: commanded +0.400 A (100% of max)")
    monitor.reset()
    speed = 0.3
    ticks = 0
    for _ in range(1000):
        ticks += 1
        speed -= 1.2 * DT  # accelerating backwards under a forward torque
        out = _output(
            v_d_mps=0.3,
            current_left_a=I_MAX,
            torque_left_nm=I_MAX * NM_PER_A,
            current_right_a=0.1,
            wheel_speed_left_mps=speed,
            wheel_speed_right_mps=0.3,
        )
        reason = monitor.check(out, speed * DT, 0.3 * DT)
        if reason is not None:
            break
    assert reason is not None and reason.startswith("wheel_runaway_left: commanded torque +0.0305")
    assert "accelerated at -1.20 m/s^2" in reason and "hw-check" in reason
    assert ticks * DT >= SAFETY.runaway_time_s
    peaks = monitor.peaks()
    assert 1.0 <= peaks["runaway_left"] <= 1.0 + WINDOW_S / SAFETY.runaway_time_s
    assert peaks["stall_right"] == pytest.approx(1.0)
    assert peaks["runaway_right"] == 0.0
    assert peaks["stall_left"] < 0.1  # the left wheel's speed passing through zero


def test_a_fault_tick_restarts_the_filters_and_timers():
    """The step's FAULT and INIT ticks report NaN speeds (and dt 0 on INIT): the monitor
    starts again from the next good tick instead of differencing across the gap."""
    monitor = _monitor()
    watch = monitor.left
    for _ in range(500):
        _left(monitor, I_MAX, 0.0, 0.3, 0.0)
    assert watch.stall_s > 0.4
    assert _left(monitor, 0.0, math.nan, 0.0, 0.0) == OK  # a FAULT tick
    assert watch.stall_s == 0.0 and not monitor.primed
    assert _left(monitor, I_MAX, 0.0, 0.3, 0.0, dt_s=0.0) == OK  # INIT: dt 0
    assert not monitor.primed
    for _ in range(500):
        _left(monitor, I_MAX, 0.0, 0.3, 0.0)
    assert 0.45 < watch.stall_s < 0.5 and watch.peak_stall_s > 0.48  # from the good tick


def test_a_restored_monitor_continues_bit_for_bit():
    def run(restore_at: int | None) -> list[tuple[str | None, list[object]]]:
        monitor = _monitor()
        seen = []
        speed = 0.0
        for k in range(1, 600):
            if k == restore_at:
                data = msgpack.packb(monitor.state())
                monitor = _monitor()
                monitor.restore(msgpack.unpackb(data))
            speed -= 1.3 * DT if k > 100 else -0.5 * DT
            out = _output(
                v_d_mps=0.3,
                current_left_a=I_MAX,
                torque_left_nm=I_MAX * NM_PER_A,
                wheel_speed_left_mps=speed,
            )
            seen.append((monitor.check(out, speed * DT, 0.0), monitor.state()))
        return seen

    straight = run(None)
    assert any(reason is not None for reason, _ in straight)
    assert run(restore_at=237) == straight
