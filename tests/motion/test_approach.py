"""setPoint approach (racbotd/motion/approach.py): a Bezier path at its fastest speed profile.

Limits at dense samples, continuity, the ends, reversing, the plan's wire, the degenerate
case, and the measured duration against a bang-bang reference (MOTION.md, "setPoint, Halt").
"""

from __future__ import annotations

import math
import random
import statistics

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import protocol
from racbotd.config import RacbotdConfig
from racbotd.control import PointTarget, Pose, ReferenceSample, wrap_angle
from racbotd.motion import Accepted, MotionPlanner
from racbotd.motion.approach import (
    Approach,
    approach_overshoot,
    bang_bang_time_s,
)
from racbotd.motion.plan import Hold, PlanError, PlanSampler, decode_plan, encode_plan

CFG = RacbotdConfig()
F = CFG.motion.limit_fraction
K = CFG.control.kinematic
V_MIN = CFG.motion.min_tracking_speed_mps
HALF_B = 0.5 * CFG.control.geometry.wheelbase_m
TOL = 1e-9  # exact limits: speed, tangential acceleration
SAMPLED_TOL = 0.01  # imposed at grid points, checked and retried between them


def planner() -> MotionPlanner:
    return MotionPlanner(CFG.motion, K, CFG.control.geometry)


def set_point(x: float, y: float, h: float | None = None) -> protocol.SetPoint:
    return protocol.SetPoint(seq=1, stamp_s=0.0, x_m=x, y_m=y, heading_rad=h)


def approach_of(p: MotionPlanner) -> Approach:
    phase = p.plan.phases[-1]
    assert isinstance(phase, Approach), p.plan.phases
    return phase


def wrap(a: float) -> float:
    return math.remainder(a, math.tau)


def is_hold(phase: object, target: PointTarget) -> bool:
    return isinstance(phase, Hold) and phase.target == target


# --- limits, continuity, ends ---------------------------------------------------------------

start_pose = st.tuples(
    st.floats(0.0, 1.0), st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi)
)
goal_heading = st.one_of(st.none(), st.floats(-math.pi, math.pi))
speed = st.sampled_from([0.0, 0.0, 0.2, 0.5, -0.3, 0.7])


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(start_pose, goal_heading, speed)
def test_references_respect_the_limits_are_continuous_and_join_the_robot_and_the_goal(
    start, h_goal, v0
):
    r, bearing, h0 = start
    goal = (0.2 + r * math.cos(bearing), -0.1 + r * math.sin(bearing))  # within 1 m
    pose = Pose(0.2, -0.1, h0)
    p = planner()
    answer = p.command(set_point(*goal, h_goal), pose, 5.0, (v0, 0.0))
    assert isinstance(answer, Accepted) and p.mode == "point"
    target = PointTarget(*goal, None if h_goal is None else wrap_angle(h_goal))
    if r < CFG.motion.approach_min_distance_m or not isinstance(p.plan.phases[-1], Approach):
        # Too near for a path, or no path (e.g. a fast robot a few cm short of the goal
        # brakes past it, and no path leaves the stop): the point target, after the stop.
        assert is_hold(p.plan.phases[-1], target) and answer.duration_s is None
        assert r < 0.1 or v0 != 0.0
        return
    ap = approach_of(p)
    last = ap.final()
    # Planned: the reference's end, plus an in-place turn if the path arrives straight (no
    # path arrives with the goal heading: the point law turns at the goal).
    turn = 0.0 if h_goal is None else abs(wrap(h_goal - last.h_rad))
    assert answer.duration_s == pytest.approx(
        ap.end_time_s - 5.0 + turn / CFG.motion.turn_rate_radps, abs=1e-9
    )
    lim = p.limits

    # The start: the robot's pose, at rest or at its own signed speed.
    first = ap.sample(ap.t0)
    if ap.t0 == 5.0:  # no braking first: the approach starts at the robot
        assert (first.x_m, first.y_m) == (pose.x_m, pose.y_m)
        assert wrap(first.h_rad - h0) == pytest.approx(0.0, abs=1e-9)
        assert first.v_mps == pytest.approx(v0 if abs(v0) >= V_MIN else 0.0, abs=1e-12)
    else:  # braked to rest on its heading first, then from rest there
        assert len(p.plan.phases) == 2 and first.v_mps == 0.0
        assert wrap(first.h_rad - h0) == pytest.approx(0.0, abs=1e-9)
    assert p.sample(ap.t0 - 10.0) in (first, p.plan.phases[0].sample(0.0))

    # The end of the profile: at the goal, with its heading (or straight), at rest; then the
    # point target, with the goal's heading.
    assert (last.x_m, last.y_m) == pytest.approx(goal, abs=1e-9)
    assert last.v_mps == pytest.approx(0.0, abs=1e-9)
    if turn > 1e-9:
        arrival = math.atan2(goal[1] - ap.control[3], goal[0] - ap.control[2])  # from P1
        assert abs(wrap(last.h_rad - arrival - (ap.direction < 0) * math.pi)) < 1e-6
    assert p.sample(ap.end_time_s + 0.01) == target
    assert p.sample(ap.t0 + ap.handover_s + 1e-9) == target

    # Dense samples: every limit, continuity between 1 ms steps.
    dt = 0.001
    prev = None
    for k in range(int(ap.handover_s / dt) + 2):
        ref = ap.sample(ap.t0 + k * dt)
        if not isinstance(ref, ReferenceSample):
            assert ref == target
            # Hand-over: the last reference was slower than v_min and near the goal (the
            # stretch below v_min is at most max_handover_distance_m of path).
            assert abs(prev.v_mps) <= V_MIN * (1 + 1e-9) + lim.accel_mps2 * dt
            gap = math.dist((prev.x_m, prev.y_m), goal)
            assert gap <= CFG.motion.max_handover_distance_m + V_MIN * dt
            break
        v, w = abs(ref.v_mps), abs(ref.w_radps)
        assert v <= lim.speed_mps * (1 + TOL)
        assert abs(ref.dv_mps2) <= lim.accel_mps2 * (1 + TOL)
        assert w <= lim.angular_speed_radps * (1 + SAMPLED_TOL)
        assert v + w * HALF_B <= lim.wheel_speed_mps * (1 + SAMPLED_TOL)
        assert abs(ref.dw_radps2) <= lim.angular_accel_radps2 * (1 + SAMPLED_TOL)
        shared = abs(ref.dv_mps2) / lim.accel_mps2 + abs(ref.dw_radps2) / lim.angular_accel_radps2
        assert shared <= (1 + SAMPLED_TOL) / F
        if ap.direction > 0:
            assert ref.v_mps >= 0.0
        else:
            assert ref.v_mps <= 0.0
        # Unicycle kinematics: the robot's heading is the tangent (+ pi when reversing).
        if prev is not None:
            step = math.dist((prev.x_m, prev.y_m), (ref.x_m, ref.y_m))
            assert step <= lim.speed_mps * dt * (1 + 1e-3) + 1e-9
            sampled = dt * (1 + SAMPLED_TOL)
            assert abs(wrap(ref.h_rad - prev.h_rad)) <= lim.angular_speed_radps * sampled
            assert abs(ref.v_mps - prev.v_mps) <= lim.accel_mps2 * dt * (1 + 1e-6)
            assert abs(ref.w_radps - prev.w_radps) <= lim.angular_accel_radps2 * sampled
            if step > 1e-5:  # the displacement is along the (signed) heading
                vx = (ref.x_m - prev.x_m) * math.copysign(1.0, ap.direction)
                vy = (ref.y_m - prev.y_m) * math.copysign(1.0, ap.direction)
                mid_h = prev.h_rad + 0.5 * wrap(ref.h_rad - prev.h_rad)
                assert abs(wrap(math.atan2(vy, vx) - mid_h)) < 0.02
        prev = ref


def test_the_reference_twist_is_the_derivative_of_its_pose():
    p = planner()
    p.command(set_point(0.6, 0.3, 1.0), Pose(0.0, 0.0, 0.0), 0.0)
    ap = approach_of(p)
    e = 1e-6
    for t in (0.2, 0.5, 0.9, 1.3, 1.7):
        a, r, b = ap.sample(t - e), ap.sample(t), ap.sample(t + e)
        speed = math.dist((a.x_m, a.y_m), (b.x_m, b.y_m)) / (2 * e)
        assert speed == pytest.approx(abs(r.v_mps), rel=1e-4)
        assert wrap(b.h_rad - a.h_rad) / (2 * e) == pytest.approx(r.w_radps, rel=1e-3, abs=1e-4)
        assert (b.v_mps - a.v_mps) / (2 * e) == pytest.approx(r.dv_mps2, rel=1e-3, abs=1e-6)
        assert (b.w_radps - a.w_radps) / (2 * e) == pytest.approx(r.dw_radps2, rel=1e-2, abs=1e-3)


# --- reversing, braking, the degenerate case ------------------------------------------------


@pytest.mark.parametrize("h_goal", [0.0, None])
def test_a_goal_straight_behind_is_approached_in_reverse(h_goal):
    p = planner()
    p.command(set_point(-0.5, 0.0, h_goal), Pose(0.0, 0.0, 0.0), 0.0)
    ap = approach_of(p)
    assert ap.direction == -1.0
    refs = [ap.sample(0.01 * k) for k in range(1, int(ap.handover_s / 0.01))]
    assert all(isinstance(r, ReferenceSample) and r.v_mps < 0.0 for r in refs)
    assert all(abs(r.y_m) < 1e-9 and abs(r.h_rad) < 1e-9 for r in refs)  # straight back
    assert max(-r.v_mps for r in refs) > 0.5  # at speed, not crawling
    # Driving backwards with w > 0 turns the robot left, as forwards.
    p.command(set_point(-0.5, -0.3), Pose(0.0, 0.0, 0.0), 0.0)
    ap = approach_of(p)
    assert ap.direction == -1.0
    early = ap.sample(0.3)
    assert early.v_mps < 0.0 and early.h_rad > 0.0 and early.w_radps > 0.0


def test_a_goal_ahead_is_approached_forwards_at_the_limits():
    p = planner()
    answer = p.command(set_point(0.8, 0.0, 0.0), Pose(0.0, 0.0, 0.0), 0.0)
    ap = approach_of(p)
    assert ap.direction == 1.0
    # A straight rest-to-rest move: a triangle at a_max, 2 sqrt(d / a).
    assert answer.duration_s == pytest.approx(2.0 * math.sqrt(0.8 / p.limits.accel_mps2))


def test_a_moving_robot_starts_at_its_speed_or_brakes_first_when_the_goal_is_behind():
    p = planner()
    p.command(set_point(1.0, 0.2), Pose(0.0, 0.0, 0.0), 0.0, (0.5, 0.0))
    ap = approach_of(p)
    assert len(p.plan.phases) == 1 and ap.sample(0.0).v_mps == pytest.approx(0.5)
    # 0.8 m/s towards a goal 0.2 m ahead: it cannot stop there, so it brakes to rest at
    # d = v^2 / (2 a) = 0.4 m, settles, and backs up.
    answer = p.command(set_point(0.2, 0.0), Pose(0.0, 0.0, 0.0), 0.0, (0.8, 0.0))
    a = p.limits.accel_mps2
    stop = PointTarget(0.8**2 / (2 * a), 0.0, None)
    assert is_hold(p.plan.phases[0], stop)
    ap = approach_of(p)
    assert ap.t0 == pytest.approx(0.8 / a + CFG.motion.stop_settle_s)
    assert ap.sample(ap.t0).v_mps == 0.0 and ap.direction == -1.0
    assert answer.duration_s == pytest.approx(ap.end_time_s)
    assert p.sample(100.0) == PointTarget(0.2, 0.0, None)


def test_a_goal_nearer_than_the_threshold_is_the_plain_point_target():
    p = planner()
    d = 0.9 * CFG.motion.approach_min_distance_m
    answer = p.command(set_point(0.1 + d, 0.2, 4.0), Pose(0.1, 0.2, 0.0), 0.0, (0.3, 0.0))
    target = PointTarget(0.1 + d, 0.2, 4.0 - math.tau)  # heading wrapped
    assert answer == Accepted()
    assert len(p.plan.phases) == 1 and is_hold(p.plan.phases[0], target)
    assert p.planned_duration_s is None
    assert p.sample(0.0) == p.sample(10.0) == target


def test_a_goal_no_path_arrives_at_is_arrived_at_straight_then_turned_to():
    # Straight ahead, facing back: every Bezier path with that end heading is a cusp on the
    # line. The path arrives straight; the point target keeps the heading (the point law
    # turns in place), the planned duration counts the turn at turn_rate_radps.
    p = planner()
    answer = p.command(set_point(0.5, 0.0, math.pi), Pose(0.0, 0.0, 0.0), 0.0)
    ap = approach_of(p)
    assert ap.direction == 1.0 and ap.final().h_rad == pytest.approx(0.0, abs=1e-12)
    assert p.sample(ap.end_time_s) == PointTarget(0.5, 0.0, math.pi)
    path_s = 2.0 * math.sqrt(0.5 / p.limits.accel_mps2)
    assert ap.duration_s == pytest.approx(path_s)
    assert answer.duration_s == pytest.approx(path_s + math.pi / CFG.motion.turn_rate_radps)


def test_the_search_yields_between_candidates_so_a_halt_gets_through():
    p = planner()
    p.command(set_point(-0.3, 0.1), Pose(0, 0, 0), 0.0)
    before = p.plan
    job = p.start(set_point(0.6, 0.3, 1.0), Pose(0, 0, 0), 1.0)
    steps = 0
    while not job.advance():
        steps += 1
        if steps == 10:
            job.drop()  # a Halt arrived
    assert steps >= 10 and job.result is None and p.plan is before
    job = p.start(set_point(0.6, 0.3, 1.0), Pose(0, 0, 0), 1.0)
    steps = 0
    while not job.advance():
        steps += 1
    assert steps >= 20  # 2 directions x 9 pairs of lengths, then the fine profiles
    assert isinstance(job.result, Accepted) and isinstance(p.plan.phases[-1], Approach)


def test_the_chosen_profile_is_within_its_limits_between_the_grid_points():
    p = planner()
    for goal, h0 in [((0.6, 0.3, 1.0), 0.0), ((0.3, -0.4, 3.0), 0.0), ((-0.6, 0.2, -2.0), 1.0)]:
        p.command(set_point(*goal), Pose(0.0, 0.0, h0), 0.0)
        r_w, r_wheel, r_alpha = approach_overshoot(approach_of(p), p.limits, 1.0 / F)
        assert max(r_w, r_wheel, r_alpha) <= 1.001


# --- the plan's wire ------------------------------------------------------------------------


def _same(a: object, b: object) -> bool:
    return repr(a) == repr(b)  # bit-exact floats compare by repr


@settings(max_examples=30, deadline=None)
@given(
    start_pose,
    goal_heading,
    speed,
    st.lists(st.floats(-1.0, 6.0, allow_nan=False), min_size=1, max_size=40),
)
def test_a_decoded_approach_samples_bit_identical_references(start, h_goal, v0, times):
    r, bearing, h0 = start
    p = planner()
    p.command(
        set_point(r * math.cos(bearing), r * math.sin(bearing), h_goal),
        Pose(0, 0, h0),
        2.0,
        (v0, 0.0),
    )
    wire = msgpack.unpackb(msgpack.packb(encode_plan(p.plan)), strict_map_key=False)
    decoded = decode_plan(wire)
    assert decoded.duration_s == p.plan.duration_s
    ours, theirs = PlanSampler(p.plan), PlanSampler(decoded)
    for t in times:  # in any order: the cursor bisects when time jumps
        assert _same(ours.sample(2.0 + t), theirs.sample(2.0 + t)), t
    fresh = decode_plan(wire)
    for t in sorted(times):
        assert _same(fresh.sample(2.0 + t), PlanSampler(p.plan).sample(2.0 + t))


def _approach_phase(**change: object) -> list[object]:
    p = planner()
    p.command(set_point(0.4, 0.2, 0.5), Pose(0, 0, 0), 0.0)
    phase = encode_plan(p.plan)[4][0]
    names = ("t0", "control", "dir", "vmin", "knots", "arcs", "speeds", "end")
    fields = dict(zip(names, phase[2:], strict=True))
    fields.update(change)
    return ["point", 0.0, 1.0, [], [[phase[0], 3, *fields.values()]]]


def _replace(key: str, index: int, value: object) -> dict[str, object]:
    data = _approach_phase()
    lst = list(data[4][0][{"knots": 6, "arcs": 7, "speeds": 8, "control": 3}[key]])
    lst[index] = value
    return {key: lst}


@pytest.mark.parametrize(
    "change, what",
    [
        ({"control": [0.0] * 7}, "8 control coordinates"),
        ({"control": "nope"}, "control points must be a list"),
        ({"dir": 0.5}, "direction is \\+1 or -1"),
        ({"vmin": 0.0}, "tracking threshold"),
        ({"knots": [0.0, 1.0]}, "n >= 1 arc lengths"),
        ({"end": None}, "ends at a point target"),
        ({"end": [1.0, "x", None]}, "expected a number"),
        (_replace("knots", 3, 0.0), "knots must increase"),
        (_replace("arcs", 5, -0.1), "arc lengths must be positive"),
        (_replace("speeds", 7, math.inf), "must be finite"),
        (_replace("speeds", 7, "fast"), "expected a number"),
        ({"speeds": [0.0] * 65}, "never two zeros"),
        ({"control": [0.3] * 8}, "degenerate approach path"),
    ],
)
def test_malformed_approach_data_is_refused_with_what_and_where(change, what):
    with pytest.raises(PlanError, match=what) as err:
        decode_plan(_approach_phase(**change))
    assert "phase 0" in str(err.value)


def test_an_approach_with_the_wrong_field_count_is_refused():
    data = _approach_phase()
    data[4][0] = data[4][0][:-1]
    with pytest.raises(PlanError, match="phase 0: unknown kind 3 or wrong field count"):
        decode_plan(data)


# --- how fast -------------------------------------------------------------------------------


def test_bang_bang_reference_time_is_the_slower_of_drive_and_turn():
    full = (K.max_speed_mps, K.max_accel_mps2, K.max_angular_speed_radps)
    alpha = K.max_angular_accel_radps2
    assert bang_bang_time_s(0.5, 0.0, *full, alpha) == pytest.approx(2 * math.sqrt(0.5))  # /\
    assert bang_bang_time_s(2.0, 0.0, *full, alpha) == pytest.approx(2.0 + 1.0)  # trapezoid
    assert bang_bang_time_s(0.0, math.pi, *full, alpha) == pytest.approx(
        2 * math.sqrt(math.pi / 15)
    )
    assert bang_bang_time_s(0.01, -math.pi, *full, alpha) == bang_bang_time_s(
        0.0, math.pi, *full, alpha
    )
    assert bang_bang_time_s(0.0, 0.0, *full, alpha) == 0.0


MEDIAN_RATIO_BOUND = 1.5
"""Measured 1.41 (p90 1.92, worst 2.5) with the default limits; the polar law alone took a
median 2.75."""


def test_planned_duration_is_close_to_the_bang_bang_reference():
    rng = random.Random(20240611)
    p = planner()
    ratios = []
    for _ in range(100):
        r = math.sqrt(rng.random())  # uniform in the unit disc
        bearing = rng.uniform(-math.pi, math.pi)
        h0, h_goal = rng.uniform(-math.pi, math.pi), rng.uniform(-math.pi, math.pi)
        goal = (r * math.cos(bearing), r * math.sin(bearing))
        answer = p.command(set_point(*goal, h_goal), Pose(0.0, 0.0, h0), 0.0)
        reference = bang_bang_time_s(
            r,
            abs(wrap(h_goal - h0)),
            K.max_speed_mps,
            K.max_accel_mps2,
            K.max_angular_speed_radps,
            K.max_angular_accel_radps2,
        )
        planned = answer.duration_s if answer.duration_s is not None else math.inf
        ratios.append(planned / reference)
    ratios.sort()
    median = statistics.median(ratios)
    print(
        f"\nplanned / bang-bang: median {median:.3f}, p90 {ratios[89]:.3f}, worst {ratios[-1]:.3f}"
    )
    assert median < MEDIAN_RATIO_BOUND
    # No faster than the planning fraction's own bang-bang (a triangle in speed or turn rate).
    assert ratios[0] > (1.0 - 1e-3) / math.sqrt(F)
