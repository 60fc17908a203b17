"""The odometry calibration's core: UMBmark squares, rests, the least-squares fit, UMBmark.

Synthetic runs: a true differential-drive robot (its own radii and wheelbase) driven along
:func:`square_program` at 1 kHz, standing still at every corner; the encoders' travel is its
true wheel angle (whole counts) times the *configured* radius; a 60 Hz camera sees the true
pose with Gaussian noise (3 mm, 1.5 deg) and 80 ms latency.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import protocol
from racbotd.calibration import CalibrationError, calibrate_odometry, square_program
from racbotd.calibration.odometry import (
    REST_HOLD_S,
    RestOptions,
    dead_reckon,
    find_rests,
    fit_odometry,
    segment_run,
    umbmark,
)
from racbotd.config import RacbotdConfig, RobotGeometryConfig
from racbotd.config_file import parse_config
from racbotd.control.interfaces import Pose
from racbotd.flight.format import Recording, VisionRecord
from racbotd.realtime.odometry import CorrectedOdometry

GEOMETRY = RobotGeometryConfig()  # 30 mm wheels, 0.15 m wheelbase: what the daemon uses
COUNTS_PER_WHEEL_REV = 2048 * 3.71  # the default encoder through the default gear
DT_S = 0.001
START = (0.4, -0.3, 3.0)  # the headings cross +-pi on the way
ISSUE = (0.985, 1.015, 1.02)  # radii 3 % apart, wheelbase 2 % off (k_l, k_r, b factor)


# --- the synthetic run ------------------------------------------------------------------------
@dataclass(frozen=True)
class TrueRobot:
    """The robot as built: its radii and wheelbase over the configured ones."""

    k_left: float = 1.0
    k_right: float = 1.0
    wheelbase_factor: float = 1.0


def _trapezoid(distance: float, v_max: float, a_max: float) -> np.ndarray:
    """Per-tick increments of a rest-to-rest trapezoidal (or triangular) profile."""
    d = abs(distance)
    t_acc = min(v_max / a_max, math.sqrt(d / a_max))
    v_peak = a_max * t_acc
    t_cruise = (d - a_max * t_acc**2) / v_peak if v_peak > 0 else 0.0
    total = 2 * t_acc + t_cruise
    t = np.arange(1, math.ceil(total / DT_S) + 1) * DT_S
    t = np.minimum(t, total)

    def s(t: np.ndarray) -> np.ndarray:
        a = 0.5 * a_max * np.minimum(t, t_acc) ** 2
        c = v_peak * np.clip(t - t_acc, 0.0, t_cruise)
        tail = np.clip(t - t_acc - t_cruise, 0.0, t_acc)
        return a + c + v_peak * tail - 0.5 * a_max * tail**2

    pos = s(t) * (d / s(np.array([total]))[0])
    return np.diff(np.concatenate(([0.0], pos))) * math.copysign(1.0, distance)


def simulate_run(
    robot: TrueRobot = TrueRobot(),
    *,
    seed: int = 0,
    side_m: float = 1.0,
    squares: int = 2,
    start: tuple[float, float, float] = START,
    geometry: RobotGeometryConfig = GEOMETRY,
    xy_noise_m: float = 0.003,
    heading_noise_rad: float = math.radians(1.5),
    latency_s: float = 0.08,
    hold_s: float = REST_HOLD_S + 0.1,
    hold_jitter_m: float = 2e-4,
    leg_wobble_rad: float = 0.01,
    quantise: bool = True,
    t0_s: float = 1000.0,
    program: list[protocol.SetPoint] | None = None,
) -> tuple[Recording, np.ndarray]:
    """A UMBmark run of ``robot`` (or ``program``'s moves: legs of ``side_m`` along the
    heading, turns in place) and its true poses (n, 3) after each tick."""
    rng = np.random.default_rng(seed)
    b_true = geometry.wheelbase_m * robot.wheelbase_factor
    dd_parts, dh_parts = [], []

    def rest() -> None:
        n = round(hold_s / DT_S)
        u = np.arange(1, n + 1) / n
        # A hold's corrections: each wheel back and forth a fraction of a millimetre.
        wl = hold_jitter_m * np.sin(math.pi * u) ** 2 * np.sin(2 * math.pi * 3.0 * u + 1.0)
        wr = hold_jitter_m * np.sin(math.pi * u) ** 2 * np.sin(2 * math.pi * 2.0 * u)
        sl, sr = np.diff(np.concatenate(([0.0], wl))), np.diff(np.concatenate(([0.0], wr)))
        dd_parts.append(0.5 * (sl + sr))
        dh_parts.append((sr - sl) / b_true)

    rest()
    h = start[2]
    moves = program if program is not None else square_program(side_m, squares, start)
    for target in moves:
        turn = math.remainder(target.heading_rad - h, math.tau)
        if abs(turn) > 1e-9:  # a turn in place
            dh = _trapezoid(turn, 2.0, 8.0)
            dd_parts.append(np.zeros_like(dh))
            dh_parts.append(dh)
        else:  # a leg, with a closed loop's small S-shaped heading wobble
            dd = _trapezoid(side_m, 0.5, 1.0)
            u = np.cumsum(dd) / side_m
            theta = leg_wobble_rad * np.sin(2 * math.pi * u)
            dd_parts.append(dd)
            dh_parts.append(np.diff(np.concatenate(([0.0], theta))))
        h = target.heading_rad
        rest()
    dd, dh = np.concatenate(dd_parts), np.concatenate(dh_parts)
    n = len(dd)
    time_s = t0_s + np.arange(1, n + 1) * DT_S
    heading = start[2] + np.cumsum(dh)
    h_mid = heading - 0.5 * dh
    chord = dd * np.sinc(dh / (2 * math.pi))  # exact arc of each tick
    truth = np.column_stack(
        (
            start[0] + np.cumsum(chord * np.cos(h_mid)),
            start[1] + np.cumsum(chord * np.sin(h_mid)),
            heading,
        )
    )
    # The encoders: true wheel angle, read in whole counts, times the configured radius.
    d_true = (dd - 0.5 * b_true * dh, dd + 0.5 * b_true * dh)
    travel = []
    for s, k, r_conf in zip(
        d_true,
        (robot.k_left, robot.k_right),
        (geometry.radius_left_m, geometry.radius_right_m),
        strict=True,
    ):
        angle = np.cumsum(s) / (k * r_conf)
        if quantise:
            counts = np.floor(angle * COUNTS_PER_WHEEL_REV / math.tau + rng.uniform())
            angle = counts * math.tau / COUNTS_PER_WHEEL_REV
        travel.append(np.diff(np.concatenate(([0.0], angle))) * r_conf)
    # The camera: 60 Hz, noisy, late.
    capture = np.arange(time_s[0] + rng.uniform(0, 1 / 60), time_s[-1] - latency_s, 1 / 60)
    x = np.interp(capture, time_s, truth[:, 0]) + rng.normal(0, xy_noise_m, len(capture))
    y = np.interp(capture, time_s, truth[:, 1]) + rng.normal(0, xy_noise_m, len(capture))
    hh = np.interp(capture, time_s, truth[:, 2]) + rng.normal(0, heading_noise_rad, len(capture))
    hh = np.remainder(hh + math.pi, math.tau) - math.pi
    receive = capture + latency_s + rng.uniform(0.0, 0.003, len(capture))
    vision = [
        VisionRecord(float(r), {"capture_time_s": float(c)}, (float(a), float(b_), float(g)))
        for r, c, a, b_, g in zip(receive, capture, x, y, hh, strict=True)
    ]
    config = RacbotdConfig().model_dump(mode="json")
    config["control"]["geometry"] = geometry.model_dump(mode="json")
    ticks = {
        "time_s": time_s,
        "d_left_m": travel[0],
        "d_right_m": travel[1],
        "mode": np.full(n, 5, dtype=np.int64),
    }
    return Recording(header={"config": config}, files=[], ticks=ticks, vision=vision), truth


def _errors(result, robot: TrueRobot, geometry: RobotGeometryConfig = GEOMETRY):
    """Relative errors of (r_l, r_r, b) and the same in units of their reported sigma."""
    truth = (
        geometry.radius_left_m * robot.k_left,
        geometry.radius_right_m * robot.k_right,
        geometry.wheelbase_m * robot.wheelbase_factor,
    )
    values = (result.wheel_radius_left_m, result.wheel_radius_right_m, result.wheelbase_m)
    sigmas = (
        result.wheel_radius_left_sigma_m,
        result.wheel_radius_right_sigma_m,
        result.wheelbase_sigma_m,
    )
    rel = [v / t - 1.0 for v, t in zip(values, truth, strict=True)]
    z = [(v - t) / s for v, t, s in zip(values, truth, sigmas, strict=True)]
    return rel, z


_RUNS: dict[tuple, tuple[Recording, np.ndarray]] = {}


def cached_run(robot: TrueRobot, seed: int) -> tuple[Recording, np.ndarray]:
    """simulate_run with its defaults, computed once per (robot, seed) for the whole file."""
    key = (robot, seed)
    if key not in _RUNS:
        _RUNS[key] = simulate_run(robot, seed=seed)
    return _RUNS[key]


_RESULTS: dict[tuple, object] = {}


def cached_result(robot: TrueRobot, seed: int):
    """calibrate_odometry of cached_run(robot, seed), computed once for the whole file."""
    key = (robot, seed)
    if key not in _RESULTS:
        _RESULTS[key] = calibrate_odometry(cached_run(robot, seed)[0])
    return _RESULTS[key]


def _truth_alpha_beta(robot: TrueRobot, side_m: float = 1.0) -> tuple[float, float]:
    """UMBmark's alpha and beta of ``robot`` (module docstring of the calibration): what
    the configured odometry adds per 90-degree turn, and loses per leg of ``side_m``."""
    b_c = GEOMETRY.wheelbase_m
    mean_inverse = 0.5 * (1.0 / robot.k_left + 1.0 / robot.k_right)
    alpha = 0.5 * math.pi * (robot.wheelbase_factor * mean_inverse - 1.0)
    beta = side_m * (1.0 / robot.k_left - 1.0 / robot.k_right) / b_c
    return alpha, beta


# --- the program ------------------------------------------------------------------------------
def test_the_program_drives_clockwise_then_counter_clockwise_squares_back_to_the_start():
    start = (0.4, -0.3, 3.0)
    moves = square_program(1.0, 2, start, first_seq=7)
    assert len(moves) == 2 * 2 * 8
    assert all(isinstance(m, protocol.SetPoint) for m in moves)
    assert [m.seq for m in moves] == list(range(7, 7 + 32))
    assert all(-math.pi < m.heading_rad <= math.pi for m in moves)
    h = start[2]
    x, y = start[:2]
    for i, m in enumerate(moves):
        sign = -1.0 if i < 16 else 1.0  # CW first
        if i % 2 == 0:  # a leg: 1 m along the heading in force, arriving with it
            assert math.hypot(m.x_m - x, m.y_m - y) == pytest.approx(1.0)
            assert math.atan2(m.y_m - y, m.x_m - x) == pytest.approx(h, abs=1e-9) or (
                abs(abs(h) - math.pi) < 1e-9
            )
            assert m.heading_rad == pytest.approx(h)
        else:  # a turn in place
            assert (m.x_m, m.y_m) == (x, y)
            assert math.remainder(m.heading_rad - h - sign * math.pi / 2, math.tau) == (
                pytest.approx(0.0, abs=1e-12)
            )
        x, y, h = m.x_m, m.y_m, m.heading_rad
        if i % 8 == 7:  # every square ends at the start, exactly
            assert (m.x_m, m.y_m) == start[:2]
            assert m.heading_rad == pytest.approx(start[2])
    assert REST_HOLD_S > 0.5  # enough frames per rest


def test_the_program_refuses_a_side_or_a_count_that_makes_no_square():
    with pytest.raises(ValueError, match="side_m"):
        square_program(0.0)
    with pytest.raises(ValueError, match="squares_per_direction"):
        square_program(1.0, 0)


# --- dead reckoning ---------------------------------------------------------------------------
def test_dead_reckoning_is_the_daemons_midpoint_rule():
    rng = np.random.default_rng(3)
    d_l, d_r = rng.normal(4e-4, 3e-4, 2000), rng.normal(4e-4, 3e-4, 2000)
    odometry = CorrectedOdometry(0.153)
    odometry.reset(Pose(0.2, -1.0, 3.1), 0.0)
    odometry.set_correction(odometry.correction, 0.99, 1.02)
    for a, b in zip(d_l, d_r, strict=True):
        pose = odometry.propagate(float(a), float(b), 0.0)
    ours = dead_reckon(
        d_l, d_r, (0.2, -1.0, 3.1), scale_left=0.99, scale_right=1.02, wheelbase_m=0.153
    )
    assert ours == pytest.approx(tuple(pose), abs=1e-9)


def test_the_analytic_jacobian_is_the_derivative_of_the_dead_reckoning():
    from racbotd.calibration.odometry import _reckon

    rng = np.random.default_rng(4)
    d_l, d_r = rng.normal(5e-4, 5e-4, 3000), rng.normal(5e-4, 5e-4, 3000)
    starts, lengths = np.array([0, 1000, 1700]), np.array([1000, 700, 1300])
    poses = np.array([[0.0, 0.0, 3.0], [1.0, -2.0, -3.1], [0.5, 0.5, 0.0]])
    params = (0.98, 1.03, 0.151)
    _, jac = _reckon(d_l, d_r, starts, lengths, poses, params, True)
    for j, step in enumerate((1e-6, 1e-6, 1e-7)):
        up, down = list(params), list(params)
        up[j] += step
        down[j] -= step
        e_up, _ = _reckon(d_l, d_r, starts, lengths, poses, tuple(up), False)
        e_down, _ = _reckon(d_l, d_r, starts, lengths, poses, tuple(down), False)
        numeric = (e_up - e_down) / (2 * step)
        assert jac[:, :, j] == pytest.approx(numeric, rel=1e-5, abs=1e-8)


# --- rests and segments -----------------------------------------------------------------------
def test_rests_are_found_at_every_corner_despite_the_holds_corrections():
    rec, truth = cached_run(TrueRobot(*ISSUE), 0)
    run = segment_run(rec, GEOMETRY)
    assert len(run.rests) == 33  # the start, then after each of the 32 moves
    assert len(run.segments) == 32
    for r in run.rests:
        assert r.stop_s - r.start_s > REST_HOLD_S - 0.1
        # still within the rest's definition: the last or first millimetre of a move at most
        still = truth[r.start_index : r.stop_index]
        assert np.ptp(still[:, 0]) < 2e-3 and np.ptp(still[:, 1]) < 2e-3
        assert np.ptp(still[:, 2]) < 2 * 2e-3 / GEOMETRY.wheelbase_m
        assert r.frames > 35 and r.rejected_frames == 0
        true_pose = truth[r.reference_index]  # within 5 sigma of the camera's mean
        error_m = math.hypot(r.pose[0] - true_pose[0], r.pose[1] - true_pose[1])
        assert error_m < 5 * 0.003 / math.sqrt(r.frames)
        error_rad = abs(math.remainder(r.pose[2] - true_pose[2], math.tau))
        assert error_rad < 5 * math.radians(1.5) / math.sqrt(r.frames)
    assert run.vision_sigma_xy_m == pytest.approx(0.003, rel=0.1)
    assert run.vision_sigma_heading_rad == pytest.approx(math.radians(1.5), rel=0.1)
    # ticks of the segments: every tick between the first and the last rest, once
    first, last = run.segments[0].start_index, run.segments[-1].stop_index
    assert sum(len(s.d_left_m) for s in run.segments) == last - first


def test_a_rest_pose_is_the_pose_at_its_reference_tick_whatever_the_hold_does():
    """Noise-free camera, a hold moving each wheel +-0.4 mm: every frame is moved to the
    reference tick by the odometry's own motion, so the mean is the pose then (without that
    move, 0.2 mm and 3 mrad off), and no frame captured before the robot stopped is used."""
    rec, truth = simulate_run(
        TrueRobot(*ISSUE),
        xy_noise_m=0.0,
        heading_noise_rad=0.0,
        hold_jitter_m=4e-4,
        quantise=False,
    )
    run = segment_run(rec, GEOMETRY)
    assert len(run.rests) == 33
    for r in run.rests:
        true_pose = truth[r.reference_index]
        assert math.hypot(r.pose[0] - true_pose[0], r.pose[1] - true_pose[1]) < 1e-5
        assert abs(math.remainder(r.pose[2] - true_pose[2], math.tau)) < 3e-4


def test_find_rests_keeps_a_counter_dither_at_rest_and_a_slow_move_in_motion():
    t = np.arange(3000) * DT_S
    step = 2 * math.pi * GEOMETRY.wheel_radius_m / COUNTS_PER_WHEEL_REV
    dither = step * np.where(np.arange(3000) % 2 == 0, 1.0, -1.0)  # one count back and forth
    slow = np.full(3000, 0.02 * DT_S)  # 2 cm/s
    d = np.concatenate((dither[:1000], slow[:1000], dither[:1000]))
    (a0, b0), (a1, b1) = find_rests(t, d, d.copy())
    assert a0 == 0 and 1000 <= b0 < 1030 and 1970 < a1 <= 2000 and b1 == 3000  # 0.5 mm in
    assert find_rests(t, slow, slow) == []


def test_a_rest_the_camera_missed_joins_its_two_segments():
    robot = TrueRobot(*ISSUE)
    rec, _ = cached_run(robot, 1)
    rests = segment_run(rec, GEOMETRY).rests
    blind = rests[5]  # the camera loses the robot during this rest
    vision = [
        v if not blind.start_s <= v.receive_s <= blind.stop_s + 0.1 else replace(v, pose=None)
        for v in rec.vision
    ]
    blinded = replace(rec, vision=vision)
    run = segment_run(blinded, GEOMETRY)
    assert run.rests[5].pose is None and run.rests[5].frames == 0
    assert len(run.segments) == 31
    rel, z = _errors(calibrate_odometry(blinded), robot)
    assert max(map(abs, rel)) < 0.003 and max(map(abs, z)) < 4.0


def test_camera_outliers_in_a_rest_are_left_out():
    robot = TrueRobot(*ISSUE)
    rec, _ = cached_run(robot, 2)
    rng = np.random.default_rng(9)
    vision = list(rec.vision)
    for i in rng.choice(len(vision), 100, replace=False):  # another robot's pose, say
        x, y, h = vision[i].pose
        vision[i] = replace(vision[i], pose=(x + 0.3, y - 0.2, h + 1.0))
    noisy = replace(rec, vision=vision)
    run = segment_run(noisy, GEOMETRY)
    assert sum(r.rejected_frames for r in run.rests) > 30
    assert run.vision_sigma_xy_m == pytest.approx(0.003, rel=0.1)
    rel, z = _errors(calibrate_odometry(noisy), robot)
    assert max(map(abs, rel)) < 0.003 and max(map(abs, z)) < 4.0


# --- the least-squares fit --------------------------------------------------------------------
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_issues_geometry_is_recovered_within_0p3_percent(seed):
    """Issue 20: radii 3 % apart, the wheelbase 2 % off: each recovered within 0.3 %."""
    robot = TrueRobot(*ISSUE)
    result = cached_result(robot, seed)
    rel, z = _errors(result, robot)
    assert max(map(abs, rel)) < 0.003, rel
    assert max(map(abs, z)) < 4.0, z
    assert result.scale_right / result.scale_left == pytest.approx(1.015 / 0.985, rel=1e-3)
    assert result.segments == 32 and result.rests == 33 and result.frames > 32 * 35
    assert 0.5 < result.residual_scale < 2.0
    assert result.residual_rms_position_m < 0.005
    assert result.residual_rms_heading_rad < math.radians(0.5)


def test_radii_whose_mean_is_off_and_a_short_wheelbase_are_recovered():
    robot = TrueRobot(1.0, 1.03, 0.98)
    rel, z = _errors(calibrate_odometry(simulate_run(robot, seed=4)[0]), robot)
    assert max(map(abs, rel)) < 0.003, rel
    assert max(map(abs, z)) < 4.0, z


def test_the_reported_sigma_matches_the_error_across_seeds():
    """Over ten camera-noise seeds every error is within 4 sigma, the errors' spread is the
    sigma's (RMS of error/sigma about 1), and the sigma is small enough to mean something."""
    robot = TrueRobot(*ISSUE)
    zs, sigmas = [], []
    for seed in range(10):
        result = cached_result(robot, seed)
        zs.append(_errors(result, robot)[1])
        sigmas.append(
            (
                result.wheel_radius_left_sigma_rel,
                result.wheel_radius_right_sigma_rel,
                result.wheelbase_sigma_rel,
            )
        )
    zs = np.array(zs)
    assert np.abs(zs).max() < 4.0
    rms = np.sqrt(np.mean(zs**2, axis=0))
    assert ((rms > 0.5) & (rms < 1.6)).all(), rms
    assert np.max(sigmas) < 5e-4  # 4 sigma is well inside the issue's 0.3 %


def test_a_correct_geometry_gives_unit_scales():
    result = calibrate_odometry(simulate_run(seed=5)[0])
    for k, sigma in (
        (result.scale_left, result.wheel_radius_left_sigma_rel),
        (result.scale_right, result.wheel_radius_right_sigma_rel),
        (result.wheelbase_factor, result.wheelbase_sigma_rel),
    ):
        assert abs(k - 1.0) < 5e-4 and abs(k - 1.0) < 4 * sigma
    assert result.umbmark.e_d == pytest.approx(1.0, abs=5e-4)
    assert result.umbmark.e_b == pytest.approx(1.0, abs=5e-4)


def test_per_wheel_configured_radii_are_the_reference_of_the_scales():
    geometry = RobotGeometryConfig(
        wheel_radius_m=0.03, wheel_radius_left_m=0.0296, wheel_radius_right_m=0.0305
    )
    robot = TrueRobot(1.01, 0.99, 1.01)
    result = calibrate_odometry(simulate_run(robot, seed=6, geometry=geometry)[0])
    assert result.configured_radius_left_m == 0.0296
    rel, z = _errors(result, robot, geometry)
    assert max(map(abs, rel)) < 0.003 and max(map(abs, z)) < 4.0


@settings(
    max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)
@given(
    k_left=st.floats(0.95, 1.05),
    k_right=st.floats(0.95, 1.05),
    wheelbase_factor=st.floats(0.95, 1.05),
    heading=st.floats(-math.pi, math.pi),
)
def test_any_geometry_within_5_percent_is_recovered_from_a_noise_free_camera(
    k_left, k_right, wheelbase_factor, heading
):
    """Whatever the start heading (the headings wrap on the way) and the geometry error."""
    robot = TrueRobot(k_left, k_right, wheelbase_factor)
    rec, _ = simulate_run(
        robot,
        seed=0,
        side_m=0.6,
        squares=1,
        start=(-1.0, 2.0, heading),
        xy_noise_m=0.0,
        heading_noise_rad=0.0,
    )
    rel, _ = _errors(calibrate_odometry(rec), robot)
    assert max(map(abs, rel)) < 0.003 * 0.1, rel  # a tenth of the issue's bound


# --- UMBmark ----------------------------------------------------------------------------------
def test_umbmarks_single_pass_is_accurate_to_its_first_order():
    """alpha and beta of one pass are off by less than phi^2, phi = |alpha| + |beta| the
    per-corner heading error (the neglected terms are of second and third order in it): with
    the issue's 3 % between the radii (beta 0.2 rad on 1 m legs) that is ~0.05 rad."""
    robot = TrueRobot(*ISSUE)
    u = cached_result(robot, 1).umbmark
    alpha, beta = _truth_alpha_beta(robot)
    phi = abs(alpha) + abs(beta)
    assert u.squares_cw == 2 and u.squares_ccw == 2
    assert u.side_m == pytest.approx(1.0, abs=0.002)
    assert abs(u.alpha_rad - alpha) < phi**2
    assert abs(u.beta_rad - beta) < phi**2
    # ... and no better than first order: the x and y estimates differ by the second order
    assert abs(u.alpha_from_x_rad - u.alpha_from_y_rad) > 0.5 * beta**2
    assert u.e_d_single_pass == pytest.approx(1.015 / 0.985, abs=GEOMETRY.wheelbase_m * phi**2)
    assert u.e_b_single_pass == pytest.approx(1.02, abs=2 / math.pi * phi**2)


def test_umbmarks_single_pass_agrees_with_the_truth_for_small_errors():
    robot = TrueRobot(0.9985, 1.0015, 1.002)  # a tenth of the issue's errors
    u = calibrate_odometry(simulate_run(robot, seed=7)[0]).umbmark
    alpha, beta = _truth_alpha_beta(robot)
    bound = (abs(alpha) + abs(beta)) ** 2 + 5e-4  # first order, and the camera's noise
    assert abs(u.alpha_rad - alpha) < bound and abs(u.beta_rad - beta) < bound
    assert u.e_d_single_pass == pytest.approx(1.0015 / 0.9985, abs=3e-4)
    assert u.e_b_single_pass == pytest.approx(1.002, abs=5e-4)


@pytest.mark.parametrize("robot", [TrueRobot(*ISSUE), TrueRobot(1.0, 1.03, 0.98)])
def test_umbmark_iterated_gives_e_d_and_e_b_over_the_mean_wheel_scale(robot):
    """Iterated, UMBmark's figures close the squares: E_d is the radii's ratio; E_b the
    wheelbase's over the mean wheel scale, which no closed square can see."""
    result = cached_result(robot, 2)
    u = result.umbmark
    k_mean = 0.5 * (robot.k_left + robot.k_right)
    assert u.iterations < 20
    assert result.umbmark_e_d == u.e_d == pytest.approx(robot.k_right / robot.k_left, abs=3e-4)
    assert result.umbmark_e_b == u.e_b == pytest.approx(robot.wheelbase_factor / k_mean, abs=5e-4)
    assert 0.5 * (u.wheel_radius_left_m + u.wheel_radius_right_m) == pytest.approx(0.03)
    assert u.wheelbase_m == pytest.approx(u.e_b * GEOMETRY.wheelbase_m)
    # the least squares' figures agree
    assert result.scale_right / result.scale_left == pytest.approx(u.e_d, abs=5e-4)


def test_umbmark_needs_squares_in_both_directions():
    rec, _ = cached_run(TrueRobot(*ISSUE), 0)
    run = segment_run(rec, GEOMETRY)
    cw_only = replace(run, segments=run.segments[:16])
    assert umbmark(cw_only, GEOMETRY) is None
    assert umbmark(run, GEOMETRY) is not None


# --- the result -------------------------------------------------------------------------------
def test_the_toml_fragment_is_a_valid_control_geometry_section():
    result = cached_result(TrueRobot(*ISSUE), 1)
    fragment = result.toml_fragment()
    data = tomllib.loads(fragment)
    assert list(data) == ["control"] and list(data["control"]) == ["geometry"]
    assert set(data["control"]["geometry"]) == {
        "wheel_radius_left_m",
        "wheel_radius_right_m",
        "wheelbase_m",
    }
    geometry = parse_config(data).control.geometry  # six significant digits each
    assert geometry.radius_left_m == float(f"{result.wheel_radius_left_m:.6g}")
    assert geometry.radius_right_m == float(f"{result.wheel_radius_right_m:.6g}")
    assert geometry.wheelbase_m == float(f"{result.wheelbase_m:.6g}")
    assert geometry.wheelbase_m == pytest.approx(result.wheelbase_m, rel=5e-6)
    # whole values stay floats (strict config: an integer would be refused)
    whole = replace(result, wheelbase_m=1.0)
    assert parse_config(tomllib.loads(whole.toml_fragment())).control.geometry.wheelbase_m == 1.0


def test_the_result_is_json_ready_and_readable():
    result = cached_result(TrueRobot(*ISSUE), 1)
    d = json.loads(json.dumps(result.as_dict(), allow_nan=False))
    assert d["wheel_radius_left_m"] == result.wheel_radius_left_m
    assert d["umbmark"]["e_d"] == result.umbmark_e_d
    assert len(d["covariance"]) == 3 and len(d["umbmark"]["return_errors_cw_m"]) == 2
    lines = result.summary_lines()
    assert any("wheelbase_m" in line and "+/-" in line for line in lines)
    assert any(line.startswith("UMBmark") for line in lines)


# --- what the calibration refuses -------------------------------------------------------------
def _straight_run(legs: int) -> Recording:
    """A run of ``legs`` straight legs of 1 m along +x, resting between them: no turn."""
    moves = [
        protocol.SetPoint(seq=i, stamp_s=0.0, x_m=float(i + 1), y_m=0.0, heading_rad=0.0)
        for i in range(legs)
    ]
    return simulate_run(TrueRobot(*ISSUE), seed=8, start=(0.0, 0.0, 0.0), program=moves)[0]


def test_errors_say_what_where_and_why():
    rec, _ = cached_run(TrueRobot(*ISSUE), 0)
    t = rec.ticks["time_s"]
    zeros = np.zeros_like(t)
    with pytest.raises(CalibrationError, match="never moved"):
        calibrate_odometry(replace(rec, ticks={"time_s": t, "d_left_m": zeros, "d_right_m": zeros}))
    moving = np.full_like(t, 3e-4)
    with pytest.raises(CalibrationError, match=r"0 rest\(s\) found.*stop at the corners"):
        calibrate_odometry(
            replace(rec, ticks={"time_s": t, "d_left_m": moving, "d_right_m": moving})
        )
    with pytest.raises(CalibrationError, match="none with this robot's pose"):
        calibrate_odometry(replace(rec, vision=[replace(v, pose=None) for v in rec.vision]))
    run = segment_run(rec, GEOMETRY)
    in_rest = np.zeros(len(rec.vision), dtype=bool)
    receive = np.array([v.receive_s for v in rec.vision])
    for r in run.rests:
        in_rest |= (receive >= r.start_s) & (receive <= r.stop_s + 0.2)
    moving_only = [v for v, rest in zip(rec.vision, in_rest, strict=True) if not rest]
    with pytest.raises(CalibrationError, match="none of the 33 rests"):
        calibrate_odometry(replace(rec, vision=moving_only))
    with pytest.raises(CalibrationError, match="no tick column 'd_left_m'"):
        calibrate_odometry(replace(rec, ticks={"time_s": t}))
    with pytest.raises(CalibrationError, match="pass the geometry"):
        calibrate_odometry(replace(rec, header={}))


def test_too_few_segments_are_refused():
    one_leg = _straight_run(1)
    with pytest.raises(CalibrationError, match="1 segment"):
        calibrate_odometry(one_leg, GEOMETRY)


def test_legs_without_turns_leave_the_wheelbase_undetermined():
    with pytest.raises(CalibrationError, match=r"not determined.*legs and turns"):
        calibrate_odometry(_straight_run(3), GEOMETRY)


def test_an_implausible_solution_is_refused():
    rec, _ = cached_run(TrueRobot(*ISSUE), 0)
    ticks = dict(rec.ticks)  # counts converted with a 40 % too large resolution, say
    ticks["d_left_m"], ticks["d_right_m"] = 1.4 * ticks["d_left_m"], 1.4 * ticks["d_right_m"]
    with pytest.raises(CalibrationError, match=r"k_l = 0\.70\d+, outside the sane 0\.8-1\.25"):
        calibrate_odometry(replace(rec, ticks=ticks))


def test_a_fit_that_does_not_converge_is_refused():
    rec, _ = cached_run(TrueRobot(*ISSUE), 0)
    with pytest.raises(CalibrationError, match=r"did not converge after \d evaluations"):
        calibrate_odometry(rec, max_evaluations=1)


def test_rest_options_change_what_counts_as_a_rest():
    rec, _ = cached_run(TrueRobot(*ISSUE), 0)
    strict = RestOptions(min_rest_s=5.0)  # no corner holds that long
    with pytest.raises(CalibrationError, match="rest"):
        calibrate_odometry(rec, options=strict)
    fit = fit_odometry(segment_run(rec, GEOMETRY), GEOMETRY, shared_rests=False)
    assert fit.params[2] == pytest.approx(0.153, rel=0.003)  # each segment alone: less precise
