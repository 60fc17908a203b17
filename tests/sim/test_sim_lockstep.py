"""Lock-step runs of the daemon's two cores and the real driver on the full plant."""

from __future__ import annotations

import itertools
import math
import statistics

import protocol
from racbotd.control import FixedPointTarget, Pose, StepMode, straight_line
from racbotd.control.references import circular_arc
from sim.lockstep import Lockstep, measure_sim_speed_x


def _canonical(result):
    """Outputs and truth as comparable tuples (NaN telemetry compared by repr)."""
    return repr(result.outputs), result.truth, result.final_truth


def test_same_seed_gives_identical_runs_and_the_seed_matters():
    ref = circular_arc(Pose(0.0, 0.0, 0.0), 0.3, 0.5)
    a = Lockstep(reference=ref, seed=7).run(1.0)
    b = Lockstep(reference=ref, seed=7).run(1.0)
    assert _canonical(a) == _canonical(b)
    c = Lockstep(reference=ref, seed=8)
    assert (
        c.driver.latch_and_read_counts()
        != Lockstep(reference=ref, seed=7).driver.latch_and_read_counts()
    )


def test_straight_line_at_0_3_mps_on_the_motor_plant():
    sim = Lockstep(reference=straight_line(Pose(0.0, 0.0, 0.0), 0.3), seed=1)
    result = sim.run(4.0)
    assert all(o.mode == StepMode.TRACK for o in result.outputs)
    truth = result.truth
    speeds = [
        math.hypot(q[1] - p[1], q[2] - p[2]) / (q[0] - p[0])
        for p, q in itertools.pairwise(truth[1500:])
    ]  # after 1.5 s of settling
    assert abs(statistics.fmean(speeds) - 0.3) < 0.05
    assert all(abs(s - 0.3) < 0.05 for s in speeds)
    assert abs(result.final_truth.y_m) < 0.01 and not any(o.fault for o in result.outputs)


def test_fixed_point_target_reached_within_2_cm():
    sim = Lockstep(reference=FixedPointTarget(0.8, -0.4, math.pi / 2), start=Pose(0.0, 0.0, 0.3))
    result = sim.run(8.0)
    final = result.final_truth
    assert math.hypot(final.x_m - 0.8, final.y_m + 0.4) < 0.02
    assert abs(math.remainder(final.h_rad - math.pi / 2, math.tau)) < 0.05
    assert result.outputs[-1].mode == StepMode.ARRIVED


def test_the_hook_is_called_every_tick_and_speed_is_measured():
    seen = []
    sim = Lockstep(
        reference=FixedPointTarget(0.1, 0.0),
        on_tick=lambda k, record, truth: seen.append((k, record.inputs.time_s, truth.time_s)),
    )
    sim.run(0.05)
    sim.run(0.05)
    assert [k for k, _, _ in seen] == list(range(1, 101))
    assert all(abs(t - k * 0.001) < 1e-9 and abs(tt - t) < 1e-9 for k, t, tt in seen)
    assert measure_sim_speed_x(0.05) > 0.0


def test_a_command_takes_effect_at_the_next_tick_and_a_halt_at_once():
    """The live daemon's order: a plan is offered and taken at the start of the next tick;
    a Halt clears the PWM on the card in the call that sends it."""
    sim = Lockstep(start=Pose(0.0, 0.0, 0.0))
    sim.run(0.01)
    before = sim.hard.plan_id
    sim.command(protocol.SetVelocity(seq=1, stamp_s=0.0, angle_rad=0.0, speed_mps=0.3))
    assert sim.hard.plan_id == before and sim.hard.plan.mode == "idle"
    record = sim.tick()
    assert record.inputs.plan_id > before and sim.hard.plan.mode == "velocity"
    sim.run(0.5)
    assert sim.robot.card.peek("pwmval", 0) != 0
    sim.command(protocol.Halt(seq=2, stamp_s=0.0))
    assert sim.robot.card.peek("pwmval", 0) == 0  # before any tick
    assert sim.hard.plan.mode == "halted" and sim.soft.mode == "halted"
