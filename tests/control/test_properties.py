"""Property tests (hypothesis): Lyapunov decrease, saturation invariants, round trips."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from racbotd.config import ControlConfig, MotorConfig
from racbotd.control import (
    TorqueToDuty,
    counter_delta,
    direct_kinematics,
    inverse_kinematics,
    kanayama_law,
    pose_error,
)

CFG = ControlConfig()
finite = st.floats(-1e3, 1e3, allow_nan=False)


def _lyapunov(x_e: float, y_e: float, h_e: float, k_y: float) -> float:
    """Eq. (11) with Kanayama's 1/K_y weight on the heading term (K_y = 1 is (11) as printed)."""
    return 0.5 * (x_e * x_e + y_e * y_e) + (1.0 - math.cos(h_e)) / k_y


def _closed_loop_rhs(s, v_r, w_r, gains, scaled):
    x, y, h, xr, yr, hr = s
    x_e, y_e, h_e = pose_error(x, y, h, xr, yr, hr)
    v, w = kanayama_law(x_e, y_e, h_e, v_r, w_r, *gains, scaled)
    return (v * math.cos(h), v * math.sin(h), w, v_r * math.cos(hr), v_r * math.sin(hr), w_r)


@settings(max_examples=60, deadline=None)
@given(
    x_e=st.floats(-0.5, 0.5),
    y_e=st.floats(-0.5, 0.5),
    h_e=st.floats(-2.5, 2.5),
    v_r=st.floats(0.2, 1.0),
    w_r=st.floats(-1.5, 1.5),
    k_y=st.sampled_from([1.0, 10.0, 40.0]),
    scaled=st.booleans(),
    backwards=st.booleans(),
)
@pytest.mark.slow
def test_kanayama_lyapunov_never_increases_and_error_converges(
    x_e, y_e, h_e, v_r, w_r, k_y, scaled, backwards
):
    # Both forms also track a reference driving backwards (a setPoint's approach may).
    v_r = -v_r if backwards else v_r
    # K_h for critical damping of the linearised lateral loop (s^2 + K_h' s + K_y v_r^2).
    k_h = 2.0 * math.sqrt(k_y) * (1.0 if scaled else abs(v_r))
    gains = (4.0, k_y, k_h)
    # Robot at the origin heading 0; place the reference so that the error is (x_e, y_e, h_e).
    s = (0.0, 0.0, 0.0, x_e, y_e, h_e)
    dt, n = 0.02, 2000
    v_prev = _lyapunov(x_e, y_e, h_e, k_y)
    v0 = v_prev
    for _ in range(n):
        k1 = _closed_loop_rhs(s, v_r, w_r, gains, scaled)
        k2 = _closed_loop_rhs(
            [a + 0.5 * dt * d for a, d in zip(s, k1, strict=True)], v_r, w_r, gains, scaled
        )
        k3 = _closed_loop_rhs(
            [a + 0.5 * dt * d for a, d in zip(s, k2, strict=True)], v_r, w_r, gains, scaled
        )
        k4 = _closed_loop_rhs(
            [a + dt * d for a, d in zip(s, k3, strict=True)], v_r, w_r, gains, scaled
        )
        s = [
            a + dt / 6 * (p + 2 * q + 2 * r + u)
            for a, p, q, r, u in zip(s, k1, k2, k3, k4, strict=True)
        ]
        v_now = _lyapunov(*pose_error(*s), k_y)
        assert v_now <= v_prev + 1e-9 * (1.0 + v0)  # RK4 local error is far below this
        v_prev = v_now
    x_f, y_f, h_f = pose_error(*s)
    assert v_prev < 1e-3 * v0 + 1e-9
    assert abs(x_f) < 0.01 and abs(y_f) < 0.01 and abs(h_f) < 0.01


adversarial = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-1e6, 1e6),
    st.floats(-5.0, 5.0),
    st.just(0.0),
)


@settings(max_examples=400, deadline=None)
@given(
    tau_l=adversarial,
    tau_r=adversarial,
    om_l=st.one_of(st.floats(-400.0, 400.0), st.floats(allow_nan=True, allow_infinity=True)),
    om_r=st.floats(-400.0, 400.0),
    comp=st.booleans(),
    p_max=st.sampled_from([4.8, 2.0, 0.5]),
)
@pytest.mark.slow
def test_motor_never_exceeds_duty_current_or_power(tau_l, tau_r, om_l, om_r, comp, p_max):
    mcfg = MotorConfig(back_emf_compensation=comp, max_power_w=p_max)
    mc = TorqueToDuty(mcfg, CFG.drivetrain).command(tau_l, tau_r, om_l, om_r)
    tol = 1.0 + 1e-9
    for duty, cur, word in (
        (mc.duty_left, mc.current_left_a, mc.word_left),
        (mc.duty_right, mc.current_right_a, mc.word_right),
    ):
        assert math.isfinite(duty) and math.isfinite(cur)
        assert abs(duty) <= 1.0
        assert -32767 <= word <= 32767
        assert abs(cur) <= mcfg.max_current_a * tol
        assert abs(duty * mcfg.supply_voltage_v * cur) <= p_max * tol
    values = (tau_l, tau_r, om_l, om_r)
    if not all(math.isfinite(v) for v in values):
        if not comp and math.isfinite(tau_l) and math.isfinite(tau_r):
            return  # speeds are ignored without compensation
        assert mc.fault and mc.word_left == 0 and mc.word_right == 0
        return
    if not mc.fault and min(abs(mc.current_left_a), abs(mc.current_right_a)) > 1e-200:
        # One common factor: the torque ratio (the commanded turn) is kept.
        assert math.isclose(mc.current_left_a / mc.current_right_a, tau_l / tau_r, rel_tol=1e-9)


@settings(max_examples=300, deadline=None)
@given(old=st.integers(0, 2**32 - 1), delta=st.integers(-(2**31) + 1, 2**31 - 1))
def test_counter_delta_inverts_modular_addition(old, delta):
    assert counter_delta((old + delta) % 2**32, old) == delta


@settings(max_examples=300, deadline=None)
@given(v=finite, w=finite, b=st.floats(0.05, 0.5))
def test_inverse_direct_kinematics_round_trip(v, w, b):
    v2, w2 = direct_kinematics(*inverse_kinematics(v, w, b), b)
    assert math.isclose(v2, v, rel_tol=1e-9, abs_tol=1e-9)
    assert math.isclose(w2, w, rel_tol=1e-9, abs_tol=1e-6)
