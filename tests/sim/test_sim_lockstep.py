"""Lock-step runs of the real driver and ControlStep on the full plant."""

from __future__ import annotations

import itertools
import math
import statistics

from racbotd.control import FixedPointTarget, Mode, Pose, straight_line
from racbotd.control.references import circular_arc
from sim.lockstep import LockstepSim, measure_sim_speed_x


def _canonical(result):
    """Outputs and truth as comparable tuples (NaN telemetry compared by repr)."""
    return repr(result.outputs), result.truth, result.final_truth


def test_same_seed_gives_identical_runs_and_the_seed_matters():
    ref = circular_arc(Pose(0.0, 0.0, 0.0), 0.3, 0.5)
    a = LockstepSim(ref, seed=7).run(1.0)
    b = LockstepSim(ref, seed=7).run(1.0)
    assert _canonical(a) == _canonical(b)
    c = LockstepSim(ref, seed=8)
    assert (
        c.driver.latch_and_read_counts() != LockstepSim(ref, seed=7).driver.latch_and_read_counts()
    )


def test_straight_line_at_0_3_mps_on_the_motor_plant():
    sim = LockstepSim(straight_line(Pose(0.0, 0.0, 0.0), 0.3), seed=1)
    result = sim.run(4.0)
    assert all(o.mode == Mode.TRACK for o in result.outputs)
    truth = result.truth
    speeds = [
        math.hypot(q[1] - p[1], q[2] - p[2]) / (q[0] - p[0])
        for p, q in itertools.pairwise(truth[1500:])
    ]  # after 1.5 s of settling
    assert abs(statistics.fmean(speeds) - 0.3) < 0.05
    assert all(abs(s - 0.3) < 0.05 for s in speeds)
    assert abs(result.final_truth.y_m) < 0.01 and not any(o.fault for o in result.outputs)


def test_fixed_point_target_reached_within_2_cm():
    sim = LockstepSim(FixedPointTarget(0.8, -0.4, math.pi / 2), start=Pose(0.0, 0.0, 0.3))
    result = sim.run(8.0)
    final = result.final_truth
    assert math.hypot(final.x_m - 0.8, final.y_m + 0.4) < 0.02
    assert abs(math.remainder(final.h_rad - math.pi / 2, math.tau)) < 0.05
    assert result.outputs[-1].mode == Mode.ARRIVED


def test_hooks_are_called_every_tick_and_speed_is_measured():
    seen, observed = [], []
    sim = LockstepSim(
        FixedPointTarget(0.1, 0.0),
        on_tick=lambda k, out, truth: seen.append((k, truth.time_s)),
        observe=lambda t, truth, step: observed.append(t),
    )
    sim.run(0.05)
    sim.run(0.05)
    assert [k for k, _ in seen] == list(range(1, 101))
    assert all(abs(t - k * 0.001) < 1e-9 for k, t in seen) and len(observed) == 100
    assert measure_sim_speed_x(0.05) > 0.0
