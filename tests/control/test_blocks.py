"""Each block of Fig. 3 against hand-computed values."""

from __future__ import annotations

import math

import pytest
from pydantic import ValidationError

from racbotd.config import (
    AdaptiveConfig,
    ControlConfig,
    DynamicsConfig,
    KinematicControllerConfig,
    MotorConfig,
    PointStabilisationConfig,
)
from racbotd.control import (
    AlphaBetaTracker,
    DeadReckoning,
    Pose,
    PoseEstimator,
    TorqueToDuty,
    VelocityLimiter,
    WheelEncoders,
    aicardi_law,
    angle_diff,
    counter_delta,
    direct_kinematics,
    displacement,
    duty_to_pwm_word,
    integrate_midpoint,
    inverse_kinematics,
    kanayama_law,
    paper_duty_percent,
    polar_coordinates,
    pose_error,
    wrap_angle,
)

CFG = ControlConfig()


# -- conventions and configuration -------------------------------------------------------


def test_wrap_angle_half_open_interval():
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-0.1) == -0.1
    assert wrap_angle(2 * math.pi + 0.25) == pytest.approx(0.25)
    assert wrap_angle(-2 * math.pi - 0.25) == pytest.approx(-0.25)
    assert math.isnan(wrap_angle(math.inf))
    assert angle_diff(-math.pi + 0.1, math.pi - 0.1) == pytest.approx(0.2)


def test_config_paper_values_and_validators():
    m = CFG.motor
    # The paper's k_i = 0.487 read as A/(N*cm); k_e = k_t = 1 / k_i in SI.
    assert (m.current_per_torque_a_per_nm, m.max_current_a, m.supply_voltage_v) == (
        48.7,
        0.4,
        12.0,
    )
    assert m.back_emf_v_per_radps == pytest.approx(0.020534, rel=1e-4)
    assert m.max_power_w == 4.8 and m.back_emf_compensation is False
    assert CFG.encoder.counts_per_motor_rev == 2048 and CFG.drivetrain.gear_ratio == 3.71
    with pytest.raises(ValidationError):
        ControlConfig(dynamics=DynamicsConfig(mass_kg=10.0))  # outside projection bounds
    with pytest.raises(ValidationError):
        AdaptiveConfig(mass_min_kg=3.0, mass_max_kg=2.0)
    with pytest.raises(ValidationError):
        PointStabilisationConfig(arrive_radius_m=0.05, leave_radius_m=0.03)
    with pytest.raises(ValidationError):
        MotorConfig(max_current_a=-1.0)
    with pytest.raises(ValidationError):
        MotorConfig(unknown_field=1.0)
    with pytest.raises(ValidationError):
        CFG.motor.max_current_a = 1.0  # frozen


# -- pose error (10) and Kanayama (15)-(16) ----------------------------------------------


def test_pose_error_hand_values():
    x_e, y_e, h_e = pose_error(1.0, 2.0, math.pi / 2, 1.0, 3.0, math.pi)
    assert (x_e, y_e, h_e) == pytest.approx((1.0, 0.0, math.pi / 2), abs=1e-12)
    # Reference to the robot's right and behind, across the +-pi seam.
    x_e, y_e, h_e = pose_error(0.0, 0.0, math.pi - 0.1, 1.0, 1.0, -math.pi + 0.1)
    c, s = math.cos(math.pi - 0.1), math.sin(math.pi - 0.1)
    assert x_e == pytest.approx(c + s) and y_e == pytest.approx(-s + c)
    assert h_e == pytest.approx(0.2)


def test_kanayama_hand_values_both_forms():
    v, w = kanayama_law(0.1, 0.05, 0.2, 0.3, 0.5, 4.0, 40.0, 4.0)
    assert v == pytest.approx(0.3 * math.cos(0.2) + 0.4)  # + K_x x_e: corrected sign of (15)
    assert w == pytest.approx(0.5 + 40 * 0.3 * 0.05 + 4 * math.sin(0.2))  # printed (16)
    _, w_k = kanayama_law(0.1, 0.05, 0.2, 0.3, 0.5, 4.0, 40.0, 4.0, True)
    assert w_k == pytest.approx(0.5 + 0.3 * (40 * 0.05 + 4 * math.sin(0.2)))  # Kanayama 1990
    # Target ahead -> speed up; target to the left -> turn left.
    assert kanayama_law(0.1, 0, 0, 0.3, 0, 4, 40, 4)[0] > 0.3
    assert kanayama_law(0, 0.1, 0, 0.3, 0, 4, 40, 4)[1] > 0.0


def test_limiter_keeps_curvature_on_speed_and_accel_limits():
    kin = KinematicControllerConfig(
        max_speed_mps=1.0,
        max_angular_speed_radps=50.0,
        max_wheel_speed_mps=50.0,
        max_accel_mps2=2.0,
        max_angular_accel_radps2=100.0,
    )
    lim = VelocityLimiter(kin, CFG.geometry)
    lim.reset(0.0, 0.0)
    v, w, dv, dw, limited = lim.limit(3.0, 6.0, 0.001)  # far outside: accel-limited
    assert limited and w / v == pytest.approx(2.0)
    assert abs(dv) <= 2.0 + 1e-9 and abs(dw) <= 100.0 + 1e-9
    for _ in range(2000):
        v, w, dv, dw, limited = lim.limit(3.0, 6.0, 0.001)
        assert w / v == pytest.approx(2.0) and abs(dv) <= 2.0 + 1e-9
    assert v == pytest.approx(1.0) and w == pytest.approx(2.0)  # speed-limited, same curvature
    # Wheel-speed limit, also by a common factor.
    lim2 = VelocityLimiter(
        KinematicControllerConfig(max_accel_mps2=1e6, max_angular_accel_radps2=1e6), CFG.geometry
    )
    v, w, *_ = lim2.limit(0.9, 6.0, 0.001)
    s = CFG.kinematic.max_wheel_speed_mps / (0.9 + 6.0 * 0.075)
    assert (v, w) == pytest.approx((0.9 * s, 6.0 * s))


# -- point stabilisation ------------------------------------------------------------------


def test_aicardi_hand_values():
    rho, alpha, theta = polar_coordinates(0.0, 0.0, 0.0, 1.0, 1.0, math.pi / 2)
    assert (rho, alpha, theta) == pytest.approx((math.sqrt(2), math.pi / 4, -math.pi / 4))
    v, w = aicardi_law(rho, alpha, theta, 1.5, 4.0, 1.5)
    ca, sa = math.cos(math.pi / 4), math.sin(math.pi / 4)
    assert v == pytest.approx(1.5 * math.sqrt(2) * ca)
    assert w == pytest.approx(
        4 * math.pi / 4 + 1.5 * ca * sa / (math.pi / 4) * (math.pi / 4 - 1.5 * math.pi / 4)
    )
    assert aicardi_law(0.5, 0.0, 0.0, 1.5, 4.0, 1.5) == (0.75, 0.0)


# -- motor (21)-(27) and PWM words -------------------------------------------------------


def test_duty_eq_27_hand_value_and_driver_agree():
    # DC = k_ap k_i tau = (100 / 0.4) * 48.7 * 0.005 N*m (motor shaft) = 60.875 %.
    assert paper_duty_percent(0.005, 48.7, 0.4) == pytest.approx(60.875)
    drv = TorqueToDuty(CFG.motor, CFG.drivetrain)
    mc = drv.command(0.005 * 3.71, -0.0025 * 3.71)  # wheel torques for 5 and -2.5 mN*m
    assert mc.current_left_a == pytest.approx(0.2435)
    assert mc.duty_left == pytest.approx(0.60875) and mc.duty_right == pytest.approx(-0.304375)
    assert mc.word_left == round(0.60875 * 32767) == 19947
    assert not mc.saturated and mc.scale == 1.0


def test_saturation_hand_values_keep_ratio():
    drv = TorqueToDuty(CFG.motor, CFG.drivetrain)
    mc = drv.command(10.0, 5.0)
    assert mc.saturated
    assert mc.current_left_a == pytest.approx(0.4) and mc.current_right_a == pytest.approx(0.2)
    assert mc.duty_left == pytest.approx(1.0) and mc.duty_left <= 1.0
    assert mc.word_left == 32767 and abs(mc.word_right - 0.5 * 32767) <= 0.5


def test_back_emf_compensation_hand_value():
    drv = TorqueToDuty(MotorConfig(back_emf_compensation=True), CFG.drivetrain)
    # 5 mN*m at the motor shaft -> I = 48.7 * 0.005 = 0.2435 A; wheel speeds +-10 rad/s.
    mc = drv.command(0.005 * 3.71, 0.0, 10.0, -10.0)
    emf = (1.0 / 48.7) * 3.71 * 10.0
    assert mc.current_left_a == pytest.approx(0.2435)
    assert mc.duty_left == pytest.approx((30.0 * 0.2435 + emf) / 12.0)
    assert mc.duty_right == pytest.approx(-emf / 12.0)
    off = TorqueToDuty(CFG.motor, CFG.drivetrain).command(0.005 * 3.71, 0.0, 10.0, -10.0)
    assert off.duty_right == 0.0  # switch off reproduces the paper: no speed term


def test_duty_to_pwm_word():
    assert duty_to_pwm_word(1.0) == 32767 and duty_to_pwm_word(-1.0) == -32767
    assert duty_to_pwm_word(5.0) == 32767 and duty_to_pwm_word(-math.inf) == -32767
    assert duty_to_pwm_word(math.nan) == 0 and duty_to_pwm_word(0.0) == 0


# -- binary interpreter (28) ---------------------------------------------------------------


def test_counter_wraparound_both_directions():
    assert counter_delta(5, 2**32 - 3) == 8  # forward across the wrap
    assert counter_delta(2**32 - 3, 5) == -8  # backward across the wrap
    assert counter_delta(100, 40) == 60 and counter_delta(40, 100) == -60
    enc = WheelEncoders(CFG.encoder, CFG.drivetrain, CFG.geometry)
    enc.reset(2**32 - 10, 10)
    d_l, d_r, _, _ = enc.update(20, 2**32 - 20, 0.001)
    m = 2 * math.pi * 0.03 / (2048 * 3.71)
    assert enc.metres_per_count == pytest.approx((m, m))
    assert d_l == pytest.approx(30 * m) and d_r == pytest.approx(-30 * m)


def test_speed_estimate_noise_far_below_one_tick_quantisation():
    enc = WheelEncoders(CFG.encoder, CFG.drivetrain, CFG.geometry)
    m = enc.metres_per_count[0]
    speed = 0.3  # about 12.1 counts per 1 ms tick
    enc.reset(0, 0)
    raw, est = [], []
    for k in range(1, 3001):
        c = math.floor(speed * k * 0.001 / m)
        d_l, _, s_l, _ = enc.update(c, c, 0.001)
        raw.append(d_l / 0.001)
        est.append(s_l)
    raw, est = raw[500:], est[500:]

    def std(a: list[float]) -> float:
        mu = sum(a) / len(a)
        return math.sqrt(sum((x - mu) ** 2 for x in a) / len(a))

    assert std(raw) > 0.2 * m / 0.001  # raw jitters by a sizeable part of one count per tick
    assert std(est) < 0.05 * std(raw)
    assert sum(est) / len(est) == pytest.approx(speed, abs=2e-4)


def test_alpha_beta_known_input_removes_lag():
    plain, informed = AlphaBetaTracker(0.01), AlphaBetaTracker(0.01)
    a, dt = 2.0, 0.001
    for k in range(1, 2001):
        t = k * dt
        plain.update(0.5 * a * t * t, dt)
        informed.update(0.5 * a * t * t, dt, a)
    assert abs(plain.omega - a * 2.0) > 0.02  # lag bias ~ a * (alpha/beta) dt
    assert informed.omega == pytest.approx(a * 2.0, abs=1e-6)


# -- direct kinematics (29), displacement (30)-(31), dead reckoning (32)-(34) -------------


def test_kinematics_hand_values():
    assert direct_kinematics(0.2, 0.4, 0.15) == pytest.approx((0.3, 0.2 / 0.15))
    assert inverse_kinematics(0.3, 0.2 / 0.15, 0.15) == pytest.approx((0.2, 0.4))
    dd, dh = displacement(0.01, 0.02, 0.15)
    assert (dd, dh) == pytest.approx((0.015, 0.01 / 0.15))  # right wheel further -> CCW
    x, y, h = integrate_midpoint(1.0, 0.0, math.pi / 2, 0.1, 0.2)
    assert (x, y, h) == pytest.approx(
        (
            1 + 0.1 * math.cos(math.pi / 2 + 0.1),
            0.1 * math.sin(math.pi / 2 + 0.1),
            math.pi / 2 + 0.2,
        )
    )


def test_dead_reckoning_closes_a_circle():
    b = 0.15
    dr = DeadReckoning(b)
    assert isinstance(dr, PoseEstimator)
    dr.reset(Pose(0.5, 0.0, math.pi / 2), 0.0)
    n, radius = 1000, 0.5
    for _ in range(n):
        dtheta = 2 * math.pi / n  # wheels at radius -+ b/2 of the circle's centre
        dr.propagate((radius - b / 2) * dtheta, (radius + b / 2) * dtheta, 0.0)
    x, y, h = dr.pose
    assert math.hypot(x - 0.5, y) < 1e-5 and abs(angle_diff(h, math.pi / 2)) < 1e-9


def test_calibrated_radii_convert_each_wheels_counts_with_its_own_radius():
    geometry = CFG.geometry.model_copy(
        update={"wheel_radius_left_m": 0.0297, "wheel_radius_right_m": 0.0306}
    )
    enc = WheelEncoders(CFG.encoder, CFG.drivetrain, geometry)
    enc.reset(0, 0)
    d_l, d_r, _, _ = enc.update(1000, 1000, 0.1)  # 0.25 m/s
    per_rev = 2048 * 3.71
    assert d_l == pytest.approx(1000 * 2 * math.pi * 0.0297 / per_rev)
    assert d_r == pytest.approx(1000 * 2 * math.pi * 0.0306 / per_rev)
    assert geometry.mean_radius_m == pytest.approx(0.03015)
