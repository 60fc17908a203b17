"""Closed loop on the lock-step simulator (real driver, full motor plant): the commands of
paper II.A executed by the planner and the control step. ``-s`` prints the figures quoted in
MOTION.md."""

from __future__ import annotations

import itertools
import math
import statistics

import pytest

import protocol
from racbotd.control import Pose, StepMode
from racbotd.motion import Accepted
from tests.motion.harness import heading_settle_time_s, run_commands


def sv(angle: float, speed: float) -> protocol.SetVelocity:
    return protocol.SetVelocity(seq=1, stamp_s=0.0, angle_rad=angle, speed_mps=speed)


def _speeds(truth, t0, t1):
    pts = [q for q in truth if t0 <= q[0] <= t1]
    return [
        math.hypot(b[1] - a[1], b[2] - a[2]) / (b[0] - a[0])
        for a, b in itertools.pairwise(pts[::10])
    ]


def test_set_velocity_0_3_along_x():
    run = run_commands([(0.0, sv(0.0, 0.3))], 5.0)
    truth = run.result.truth
    speeds = _speeds(truth, 1.5, 5.0)  # after 1.5 s of settling
    mean = statistics.fmean(speeds)
    lateral = max(abs(q[2]) for q in truth)
    print(
        f"\nsetVelocity 0.3 @ 0: speed {mean:.3f} m/s (min {min(speeds):.3f}, max "
        f"{max(speeds):.3f}) after 1.5 s, max |y| {lateral * 1000:.1f} mm"
    )
    assert abs(mean - 0.3) < 0.05 and all(abs(s - 0.3) < 0.05 for s in speeds)
    assert all(abs(q[3]) < 0.05 for q in truth[1500:]) and lateral < 0.01
    # From the tick that took the plan (the one after the command's) on.
    assert all(o.mode == StepMode.TRACK for o in run.result.outputs[1:])


def test_sequence_of_set_velocity_commands_is_followed():
    script = [(0.0, sv(0.0, 0.3)), (3.0, sv(1.3, 0.3)), (7.0, sv(-0.6, 0.3))]
    run = run_commands(script, 11.0, ekf=True)
    truth = run.result.truth
    settle_1 = heading_settle_time_s([q for q in truth if q[0] < 7.0], 3.0, 1.3, 0.1)
    settle_2 = heading_settle_time_s(truth, 7.0, -0.6, 0.1)
    s1 = statistics.fmean(_speeds(truth, 3.0 + 3.0, 7.0))
    s2 = statistics.fmean(_speeds(truth, 7.0 + 3.0, 11.0))
    print(
        f"\nsequence (EKF): heading within 0.1 rad {settle_1:.2f} s after the 1.3 rad command, "
        f"{settle_2:.2f} s after the -0.6 rad one; speeds {s1:.3f}, {s2:.3f} m/s"
    )
    assert settle_1 < 2.5 and settle_2 < 2.5  # stated in MOTION.md
    assert abs(s1 - 0.3) < 0.05 and abs(s2 - 0.3) < 0.05
    assert not any(o.fault for o in run.result.outputs)


def test_reversal_stops_turns_in_place_and_goes_back():
    run = run_commands([(0.0, sv(0.0, 0.3)), (3.0, sv(math.pi, 0.3))], 8.0)
    truth = run.result.truth
    settle = heading_settle_time_s(truth, 3.0, math.pi, 0.1)
    x_turn = max(q[1] for q in truth)
    lateral = max(abs(q[2]) for q in truth)
    speed = statistics.fmean(_speeds(truth, 7.0, 8.0))
    print(
        f"\nreversal: heading within 0.1 rad after {settle:.2f} s, overshoot "
        f"{(x_turn - truth[2999][1]) * 1000:.0f} mm, max |y| {lateral * 1000:.0f} mm, "
        f"speed {speed:.3f} m/s"
    )
    assert settle < 3.0 and lateral < 0.03 and abs(speed - 0.3) < 0.05
    # Never driven backwards along the old line: the robot turns, it does not reverse.
    assert min(o.v_mps for o in run.result.outputs) > -0.05


def test_set_trajectory_passes_each_point_near_the_planned_time():
    wps = [(0.5, 0.0, 0.3, 0.0), (1.0, 0.4, 0.0, 0.3), (0.6, 0.8, -0.3, 0.0), (0.2, 0.8, 0.0, 0.0)]
    msg = protocol.SetTrajectory(
        seq=1,
        stamp_s=0.0,
        waypoints=[protocol.Waypoint(x_m=x, y_m=y, vx_mps=vx, vy_mps=vy) for x, y, vx, vy in wps],
    )
    run = run_commands([(0.5, msg)], 11.0, ekf=True)
    assert isinstance(run.answers[0][1], Accepted)
    planned = run.times[0.5]
    truth = run.result.truth
    lines = []
    for (x, y, _, _), t_plan in zip(wps, planned, strict=True):
        dist, t_pass = min((math.hypot(q[1] - x, q[2] - y), q[0]) for q in truth)
        lines.append(f"({x}, {y}): {dist * 1000:.1f} mm at {t_pass:.2f} s (plan {t_plan:.2f})")
        assert dist < 0.01
        if (x, y) != wps[-1][:2]:  # the last one is reached by the point law, later
            assert abs(t_pass - t_plan) < 0.1
    final = math.hypot(truth[-1][1] - 0.2, truth[-1][2] - 0.8)
    print("\nsetTrajectory (EKF): " + "; ".join(lines) + f"; final {final * 1000:.1f} mm")
    assert final < 0.01


def _arrival_s(truth, x, y, h, radius_m=0.01, tol_rad=0.05):
    """First time the true pose is within ``radius_m`` and ``tol_rad`` of (x, y, h)."""
    for t, qx, qy, qh in truth:
        if (
            math.hypot(qx - x, qy - y) < radius_m
            and abs(math.remainder(qh - h, math.tau)) < tol_rad
        ):
            return t
    return math.inf


@pytest.mark.parametrize(
    "goal",
    [(0.6, 0.3, 1.0), (-0.5, 0.1, 0.0)],
    ids=["ahead", "behind"],
)
def test_set_point_arrives_about_when_planned_and_ends_within_2_cm(goal):
    msg = protocol.SetPoint(seq=1, stamp_s=0.0, x_m=goal[0], y_m=goal[1], heading_rad=goal[2])
    run = run_commands([(0.0, msg)], 8.0, start=Pose(0.0, 0.0, 0.0))
    planned = run.answers[0][1].duration_s
    truth = run.result.truth
    q = truth[-1]
    err = math.hypot(q[1] - goal[0], q[2] - goal[1])
    herr = abs(math.remainder(q[3] - goal[2], math.tau))
    arrived = _arrival_s(truth, *goal)
    track = [o for o in run.result.outputs if o.mode == StepMode.TRACK]
    lag = max(math.hypot(o.x_e_m, o.y_e_m) for o in track)
    v_min = min(o.v_mps for o in run.result.outputs)
    print(
        f"\nsetPoint {goal}: planned {planned:.2f} s, within 1 cm and 0.05 rad after "
        f"{arrived:.2f} s, tracking error <= {lag * 1000:.1f} mm, {err * 1000:.1f} mm and "
        f"{herr:.3f} rad after 8 s"
    )
    assert err < 0.02 and herr < 0.1
    assert arrived < planned + 0.5  # the reference is tracked: no slow polar approach
    assert lag < 0.01
    if goal[0] < 0.0:
        assert v_min < -0.3  # it drove backwards, at speed
