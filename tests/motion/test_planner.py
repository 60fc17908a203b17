"""MotionPlanner without the plant: commands -> references, limits, continuity, refusals."""

from __future__ import annotations

import itertools
import math
import pathlib

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import protocol
from racbotd.config import MotionConfig, RacbotdConfig
from racbotd.control import PointTarget, Pose, ReferenceSample
from racbotd.motion import REFUSAL_CODES, Accepted, MotionPlanner, Refused

CFG = RacbotdConfig()
F = CFG.motion.limit_fraction
K = CFG.control.kinematic
V_LIM = F * K.max_speed_mps
A_LIM = F * K.max_accel_mps2
V_MIN = CFG.motion.min_tracking_speed_mps
HALF_B = 0.5 * CFG.control.geometry.wheelbase_m


def planner(motion: MotionConfig | None = None) -> MotionPlanner:
    return MotionPlanner(motion or CFG.motion, K, CFG.control.geometry)


def sv(angle: float, speed: float) -> protocol.SetVelocity:
    return protocol.SetVelocity(seq=1, stamp_s=0.0, angle_rad=angle, speed_mps=speed)


def traj(*points: tuple[float, float, float, float]) -> protocol.SetTrajectory:
    wps = [protocol.Waypoint(x_m=x, y_m=y, vx_mps=vx, vy_mps=vy) for x, y, vx, vy in points]
    return protocol.SetTrajectory(seq=2, stamp_s=0.0, waypoints=wps)


def xy(ref: ReferenceSample | PointTarget) -> tuple[float, float]:
    return ref[0], ref[1]


# --- setVelocity --------------------------------------------------------------------------


def test_set_velocity_ramps_from_the_robot_speed_along_the_commanded_direction():
    p = planner()
    pose = Pose(0.2, -0.1, 0.3)
    assert p.command(sv(0.5, 0.6), pose, 1.0, (0.2, 0.0)) == Accepted()
    assert p.mode == "velocity"
    v_start = 0.2 * math.cos(0.5 - 0.3)  # the robot's speed along the new direction
    r = p.sample(1.0)
    assert xy(r) == pytest.approx((0.2, -0.1))  # anchored at the robot
    assert (r.h_rad, r.v_mps, r.w_radps, r.dv_mps2) == pytest.approx((0.5, v_start, 0, A_LIM))
    t_ramp = (0.6 - v_start) / A_LIM
    r = p.sample(1.0 + t_ramp + 1.0)
    d = 0.5 * (v_start + 0.6) * t_ramp + 0.6
    assert xy(r) == pytest.approx((0.2 + d * math.cos(0.5), -0.1 + d * math.sin(0.5)))
    assert (r.v_mps, r.dv_mps2) == (0.6, 0.0)


def test_set_velocity_from_rest_starts_at_the_minimum_tracking_speed():
    p = planner()
    p.command(sv(0.0, 0.3), Pose(0, 0, 0), 0.0)
    assert p.sample(0.0).v_mps == V_MIN > 0.0  # Kanayama needs v_r > 0
    assert all(p.sample(k * 0.01).v_mps > 0.0 for k in range(100))


def test_set_velocity_re_anchors_at_the_robot_on_every_new_command():
    p = planner()
    for t, pose, angle in [
        (0.0, Pose(0, 0, 0), 0.0),
        (2.0, Pose(0.5, 0.1, 0.1), 1.3),
        (3.5, Pose(0.4, 0.6, 1.2), -0.7),
    ]:
        p.command(sv(angle, 0.3), pose, t, (0.3, 0.0))
        r = p.sample(t)
        assert xy(r) == pytest.approx((pose.x_m, pose.y_m))
        assert r.h_rad == pytest.approx(angle)


def test_re_anchoring_is_continuous_when_the_robot_is_on_the_reference():
    p = planner()
    p.command(sv(0.0, 0.3), Pose(0, 0, 0), 0.0, (0.3, 0.0))
    old = p.sample(2.0)
    p.command(sv(0.4, 0.3), Pose(old.x_m, old.y_m, old.h_rad), 2.0, (old.v_mps, 0.0))
    new = p.sample(2.0)
    assert xy(new) == pytest.approx(xy(old), abs=1e-12)
    assert math.dist(xy(p.sample(2.001)), xy(new)) <= V_LIM * 0.001


def test_a_repeated_set_velocity_continues_the_reference_without_a_step():
    """A brain streams setVelocity at 10 Hz: mid-ramp, the robot lags its reference by a few
    mm and a few cm/s. The repeat must not pull the reference back to the robot (the
    controller would brake every 0.1 s); a robot pushed away is re-anchored."""
    p = planner()
    p.command(sv(0.0, 0.3), Pose(0, 0, 0), 0.0, (0.0, 0.0))
    before = p.sample(0.1)
    assert 0.0 < before.v_mps < 0.3 and before.dv_mps2 > 0.0  # accelerating
    lagging = Pose(before.x_m - 0.003, 0.001, 0.0)
    p.command(sv(0.0, 0.3), lagging, 0.1, (before.v_mps - 0.02, 0.0))
    after = p.sample(0.1)
    assert xy(after) == pytest.approx(xy(before), abs=1e-12)
    assert (after.v_mps, after.dv_mps2) == pytest.approx((before.v_mps, before.dv_mps2))
    # A slight turn continues from the reference point, at its speed along the new line.
    p.command(sv(0.05, 0.3), lagging, 0.1, (before.v_mps - 0.02, 0.0))
    turned = p.sample(0.1)
    assert xy(turned) == pytest.approx(xy(before), abs=1e-12)
    assert turned.v_mps == pytest.approx(before.v_mps * math.cos(0.05))
    # Pushed 5 cm off its reference (> motion.max_handover_distance_m): anchored at the robot.
    pushed = Pose(p.sample(0.2).x_m - 0.05, 0.0, 0.0)
    p.command(sv(0.0, 0.3), pushed, 0.2, (0.1, 0.0))
    assert xy(p.sample(0.2)) == pytest.approx((pushed.x_m, pushed.y_m))


def test_set_velocity_speed_above_the_limit_is_clamped_and_said_so():
    p = planner()
    answer = p.command(sv(0.0, 5.0), Pose(0, 0, 0), 0.0, (0.0, 0.0))
    assert isinstance(answer, Accepted) and answer.clamped and "clamped" in answer.note
    assert p.sample(100.0).v_mps == pytest.approx(V_LIM)


def test_set_velocity_zero_stops_where_braking_ends_and_holds_it():
    p = planner()
    p.command(sv(1.0, 0.0), Pose(1.0, 2.0, 0.5), 0.0, (0.4, 0.0))
    r = p.sample(0.0)
    d = 0.4**2 / (2 * A_LIM)
    assert r == PointTarget(1.0 + d * math.cos(0.5), 2.0 + d * math.sin(0.5), None)
    assert p.sample(10.0) == r and p.mode == "velocity"


def test_a_nearly_opposite_direction_stops_turns_in_place_then_goes():
    p = planner()
    p.command(sv(math.pi, 0.3), Pose(0, 0, 0), 0.0, (0.3, 0.0))
    d = 0.3**2 / (2 * A_LIM)
    first = p.sample(0.0)
    assert first == PointTarget(d, 0.0, None)  # brake to the stopping point
    turn = p.sample(0.3 / A_LIM + CFG.motion.stop_settle_s + 0.01)
    assert turn == PointTarget(d, 0.0, math.pi)  # then turn in place to the new heading
    go = p.sample(20.0)
    assert isinstance(go, ReferenceSample) and go.h_rad == pytest.approx(math.pi)
    assert go.y_m == pytest.approx(0.0, abs=1e-12) and go.x_m < d


# --- setPoint, Halt, other ----------------------------------------------------------------


def test_set_point_is_a_timed_approach_then_the_point_target():
    p = planner()
    msg = protocol.SetPoint(seq=1, stamp_s=0.0, x_m=0.5, y_m=-0.2, heading_rad=4.0)
    answer = p.command(msg, Pose(0, 0, 0), 1.0)
    assert isinstance(answer, Accepted) and p.mode == "point"
    assert answer.duration_s == p.planned_duration_s > 0.0
    start = p.sample(1.0)  # a reference to track, from the robot at rest
    assert isinstance(start, ReferenceSample) and start[:4] == (0.0, 0.0, 0.0, 0.0)
    moving = p.sample(1.0 + 0.5 * answer.duration_s)
    assert isinstance(moving, ReferenceSample) and moving.v_mps > 0.1
    # At the end the point law takes over, at the goal with its (wrapped) heading.
    assert p.sample(1.0 + answer.duration_s) == PointTarget(0.5, -0.2, 4.0 - math.tau)
    assert p.sample(100.0) == PointTarget(0.5, -0.2, 4.0 - math.tau)


def test_halt_returns_none_at_once_and_aborts_a_trajectory():
    p = planner()
    assert p.mode == "idle" and p.sample(0.0) is None
    p.command(traj((1.0, 0.0, 0.3, 0.0), (2.0, 0.5, 0.0, 0.0)), Pose(0, 0, 0), 0.0, (0.3, 0))
    assert isinstance(p.sample(1.0), ReferenceSample)
    assert p.command(protocol.Halt(seq=3, stamp_s=0.0), Pose(0.3, 0, 0), 1.0) == Accepted()
    assert p.sample(1.0) is None  # the very tick of the Halt
    assert all(p.sample(1.0 + 0.5 * k) is None for k in range(40))  # nothing resumes
    assert p.mode == "halted" and p.virtual_points(1.0, 10) == []
    p.command(sv(0.0, 0.3), Pose(0.3, 0, 0), 2.0)
    p.halt(2.5)
    assert p.sample(2.5) is None and p.mode == "halted"


def test_kick_and_non_commands_are_refused_by_the_planner():
    p = planner()
    kick = protocol.Kick(seq=1, stamp_s=0.0, power=0.5)
    assert p.command(kick, Pose(0, 0, 0), 0.0).code == "unsupported_command"
    assert p.command("hello", Pose(0, 0, 0), 0.0).code == "unsupported_command"
    assert p.mode == "idle"


def test_virtual_points_are_spaced_references_ahead():
    p = planner()
    p.command(sv(0.0, 0.3), Pose(0, 0, 0), 0.0, (0.3, 0.0))
    pts = p.virtual_points(1.0, 5)
    assert len(pts) == 5
    gaps = [b.x_m - a.x_m for a, b in itertools.pairwise(pts)]
    assert gaps == pytest.approx([0.3 * CFG.motion.virtual_point_spacing_s] * 4)


# --- setTrajectory ------------------------------------------------------------------------


def test_trajectory_passes_waypoints_with_their_velocities_at_the_planned_times():
    p = planner()
    msg = traj((0.5, 0.0, 0.3, 0.0), (1.0, 0.4, 0.0, 0.3), (0.6, 0.8, -0.3, 0.0))
    answer = p.command(msg, Pose(0, 0, 0), 1.0, (0.0, 0.0))
    assert isinstance(answer, Accepted) and p.mode == "trajectory"
    times = p.waypoint_times_s
    assert len(times) == 3 and answer.duration_s == pytest.approx(times[-1] - 1.0)
    for wp, t in zip(msg.waypoints, times, strict=True):
        r = p.sample(t - 1e-9)
        assert xy(r) == pytest.approx((wp.x_m, wp.y_m), abs=1e-6)
        assert r.v_mps == pytest.approx(math.hypot(wp.vx_mps, wp.vy_mps), abs=1e-6)
        assert r.h_rad == pytest.approx(math.atan2(wp.vy_mps, wp.vx_mps), abs=1e-6)
    # Ends moving: continues straight at the last velocity, like setVelocity.
    r = p.sample(times[-1] + 2.0)
    assert (r.x_m, r.y_m, r.v_mps) == pytest.approx((0.6 - 0.6, 0.8, 0.3))
    assert abs(math.remainder(r.h_rad - math.pi, math.tau)) < 1e-12


def test_zero_velocity_waypoint_hands_over_to_a_point_target_then_continues():
    p = planner()
    msg = traj((0.5, 0.0, 0.0, 0.0), (0.5, 0.5, 0.0, 0.3), (0.5, 1.0, 0.0, 0.0))
    p.command(msg, Pose(0, 0, 0), 0.0, (0.0, 0.0))
    t_stop = p.waypoint_times_s[0]
    arrive = p.sample(t_stop - 1e-6)
    assert arrive == PointTarget(0.5, 0.0, None)
    dwell = p.sample(t_stop + 0.05)  # stop: hold the point, turn to the departure heading
    assert dwell == PointTarget(0.5, 0.0, pytest.approx(math.pi / 2, abs=1e-3))
    later = p.sample(p.waypoint_times_s[1] - 0.01)
    assert isinstance(later, ReferenceSample) and later.v_mps >= V_MIN
    assert p.sample(1e6) == PointTarget(0.5, 1.0, None)  # final stop


def test_start_from_rest_turns_in_place_to_the_departure_heading_first():
    p = planner()
    p.command(traj((0.0, 1.0, 0.0, 0.0)), Pose(0, 0, 0), 0.0)
    first = p.sample(0.0)
    assert first == PointTarget(0.0, 0.0, pytest.approx(math.pi / 2, abs=1e-3))
    assert p.sample(0.5 * math.pi / 2 / CFG.motion.turn_rate_radps) == first


def test_waypoint_faster_than_the_limit_is_refused_and_nothing_changes():
    p = planner()
    p.command(sv(0.0, 0.3), Pose(0, 0, 0), 0.0)
    before = p.sample(1.0)
    answer = p.command(traj((1.0, 0.0, 0.3, 0.0), (2.0, 0.0, 2.0, 0.0)), Pose(0, 0, 0), 0.5)
    assert isinstance(answer, Refused) and answer.code == "exceeds_limit"
    assert "waypoint 1" in answer.reason and "2" in answer.reason
    assert p.mode == "velocity" and p.sample(1.0) == before


def test_impossible_segment_is_refused_with_where_and_why():
    p = planner()
    # Same point as the previous waypoint but the velocity turns around: no duration works.
    answer = p.command(traj((1.0, 0.0, 0.5, 0.0), (1.0, 0.0, -0.5, 0.0)), Pose(0, 0, 0), 0.0)
    assert isinstance(answer, Refused) and answer.code == "infeasible_trajectory"
    assert "segment 1" in answer.reason and "waypoint 0" in answer.reason


def test_a_stop_whose_point_target_would_hand_over_far_away_is_refused():
    # From rest to a point 1 m behind, arriving at 0.031 m/s (just above the tracking
    # threshold) the other way: the slow segment stays under the threshold almost to its end,
    # so the start's point target would hold the robot 1 m from where the reference resumes.
    answer = planner().command(traj((0.0, -1.0, 0.0, 0.03125)), Pose(0, 0, 0), 0.0)
    assert isinstance(answer, Refused) and answer.code == "infeasible_trajectory"
    assert "min_tracking_speed_mps" in answer.reason


def test_too_long_trajectory_is_refused():
    p = planner(MotionConfig(max_trajectory_duration_s=2.0))
    answer = p.command(traj((3.0, 0.0, 0.0, 0.0)), Pose(0, 0, 0), 0.0)
    assert isinstance(answer, Refused) and answer.code == "trajectory_too_long"


def test_refusal_codes_are_documented_in_motion_md():
    text = (pathlib.Path(__file__).parents[2] / "MOTION.md").read_text()
    for code in REFUSAL_CODES:
        assert f"`{code}`" in text, code


waypoint = st.tuples(
    st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(-0.56, 0.56), st.floats(-0.56, 0.56)
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(waypoint, min_size=1, max_size=4),
    st.floats(-math.pi, math.pi),
    st.sampled_from([0.0, 0.2, 0.5]),
)
@pytest.mark.slow
def test_planned_references_respect_the_limits_and_are_continuous(points, h0, v0):
    p = planner()
    answer = p.command(traj(*points), Pose(0.0, 0.0, h0), 0.0, (v0, 0.0))
    if isinstance(answer, Refused):
        assert answer.code in ("infeasible_trajectory", "trajectory_too_long")
        return
    dt = 0.001
    end = answer.duration_s + 0.5
    prev = None
    for k in range(int(end / dt) + 1):
        r = p.sample(k * dt)
        if isinstance(r, ReferenceSample):
            assert 0.0 < r.v_mps <= V_LIM * (1 + 1e-9)  # rigorous bound
            # |p''|^2 = dv^2 + (v w)^2 <= a^2 (exact bound at the ends of each segment)
            assert math.hypot(r.dv_mps2, r.v_mps * r.w_radps) <= A_LIM * (1 + 1e-9)
            # Sampled checks: 2 % between the check samples (MOTION.md).
            assert abs(r.w_radps) <= F * K.max_angular_speed_radps * 1.02
            assert r.v_mps + abs(r.w_radps) * HALF_B <= F * K.max_wheel_speed_mps * 1.02
        if prev is not None and r is not None:
            jump = math.dist(xy(prev), xy(r))
            # Continuous: at most one tick of travel, plus the hand-over distance where the
            # speed is below v_min (<= v_min * t_a, the point target sits at the waypoint).
            assert jump <= V_LIM * dt + 0.01, (k * dt, prev, r)
        prev = r


@pytest.mark.parametrize(
    ("x", "y", "h"), [(1.0, 0.0, 0.0), (0.0, 1.0, math.pi / 2), (0.7, 0.7, 0.0)]
)
def test_a_set_point_a_metre_away_is_planned_no_slower_than_a_trajectory_there(x, y, h):
    start = Pose(0.0, 0.0, 0.0)
    # The trajectory stops at the point with no heading; the setPoint also arrives with one.
    p = planner()
    point = p.command(
        protocol.SetPoint(seq=1, stamp_s=0.0, x_m=x, y_m=y, heading_rad=h), start, 0.0
    )
    stop = protocol.Waypoint(x_m=x, y_m=y, vx_mps=0.0, vy_mps=0.0)
    trajectory = p.command(protocol.SetTrajectory(seq=2, stamp_s=0.0, waypoints=[stop]), start, 0.0)
    assert isinstance(point, Accepted) and isinstance(trajectory, Accepted)
    assert point.duration_s <= trajectory.duration_s
