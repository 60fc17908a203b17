"""Cubic Hermite segments: hand-computed values, derivatives, exact acceleration bound."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from racbotd.motion import HermiteSegment


def test_hand_computed_quarter_turn():
    # p0 = (0, 0), v0 = (1, 0) -> p1 = (1, 1), v1 = (0, 1) in T = 2 s:
    # c = (3*(1, 1) - (2*(1, 0) + (0, 1))*2) / 4 = (-0.25, 0.25), d = 0, so
    # p(tau) = (tau - tau^2/4, tau^2/4), p' = (1 - tau/2, tau/2), p'' = (-1/2, 1/2).
    seg = HermiteSegment(0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0, 2.0)
    assert (seg.cx, seg.cy, seg.dx, seg.dy) == pytest.approx((-0.25, 0.25, 0.0, 0.0))
    assert seg.position(0.0) == pytest.approx((0.0, 0.0))
    assert seg.position(2.0) == pytest.approx((1.0, 1.0))
    assert seg.velocity(0.0) == pytest.approx((1.0, 0.0))
    assert seg.velocity(2.0) == pytest.approx((0.0, 1.0))
    # At tau = 1: p = (0.75, 0.25), p' = (0.5, 0.5): h = pi/4, v = sqrt(0.5);
    # w = (x'y'' - y'x'') / v^2 = (0.25 + 0.25) / 0.5 = 1; dv = p'.p''/v = 0; dw = 0.
    x, y, h, v, w, dv, dw = seg.reference(1.0)
    assert (x, y) == pytest.approx((0.75, 0.25))
    assert h == pytest.approx(math.pi / 4)
    assert v == pytest.approx(math.sqrt(0.5))
    assert w == pytest.approx(1.0)
    assert dv == pytest.approx(0.0, abs=1e-12)
    assert dw == pytest.approx(0.0, abs=1e-12)
    assert seg.max_accel_mps2() == pytest.approx(math.sqrt(0.5))


def test_straight_constant_acceleration_is_reproduced_exactly():
    # 1 -> 0.2 m/s over 1.2 m: T = 2 L / (v0 + v1) = 2 s makes the cubic the quadratic of
    # constant deceleration 0.4 m/s^2 (d = 0).
    seg = HermiteSegment(0.0, 0.0, 1.0, 0.0, 1.2, 0.0, 0.2, 0.0, 2.0)
    assert seg.dx == pytest.approx(0.0, abs=1e-12)
    for tau in (0.0, 0.5, 1.3, 2.0):
        _, y, h, v, w, dv, _ = seg.reference(tau)
        assert (y, h, w) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
        assert v == pytest.approx(1.0 - 0.4 * tau)
        assert dv == pytest.approx(-0.4)


coord = st.floats(-2.0, 2.0)
vel = st.floats(-1.0, 1.0)


@settings(max_examples=200, deadline=None)
@given(coord, coord, vel, vel, coord, coord, vel, vel, st.floats(0.2, 5.0), st.floats(0.05, 0.95))
def test_endpoints_heading_curvature_and_derivatives(x0, y0, vx0, vy0, x1, y1, vx1, vy1, t, s):
    seg = HermiteSegment(x0, y0, vx0, vy0, x1, y1, vx1, vy1, t)
    assert seg.position(0.0) == pytest.approx((x0, y0), abs=1e-9)
    assert seg.position(t) == pytest.approx((x1, y1), abs=1e-9)
    assert seg.velocity(0.0) == pytest.approx((vx0, vy0), abs=1e-9)
    assert seg.velocity(t) == pytest.approx((vx1, vy1), abs=1e-9)
    tau = s * t
    xd, yd = seg.velocity(tau)
    if math.hypot(xd, yd) < 0.05:
        return  # near a cusp the finite differences below are ill-conditioned
    _, _, h, v, w, dv, dw = seg.reference(tau)
    assert h == pytest.approx(math.atan2(yd, xd))  # eq. (2) with atan2
    assert v == pytest.approx(math.hypot(xd, yd))
    xdd, ydd = seg.acceleration(tau)
    assert w == pytest.approx((xd * ydd - yd * xdd) / (xd * xd + yd * yd))
    # The twist and its derivatives agree with central differences of the reference.
    e = 1e-6 * t
    a, b = seg.reference(tau - e), seg.reference(tau + e)
    assert math.remainder(b[2] - a[2], math.tau) / (2 * e) == pytest.approx(w, rel=1e-4, abs=1e-4)
    assert (b[3] - a[3]) / (2 * e) == pytest.approx(dv, rel=1e-4, abs=1e-4)
    assert (b[4] - a[4]) / (2 * e) == pytest.approx(dw, rel=1e-3, abs=1e-3)
    # Unicycle kinematics (3): p' = v (cos h, sin h).
    assert (xd, yd) == pytest.approx((v * math.cos(h), v * math.sin(h)), abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(coord, coord, vel, vel, coord, coord, vel, vel, st.floats(0.2, 5.0))
def test_max_accel_is_exact(x0, y0, vx0, vy0, x1, y1, vx1, vy1, t):
    seg = HermiteSegment(x0, y0, vx0, vy0, x1, y1, vx1, vy1, t)
    dense = max(math.hypot(*seg.acceleration(t * i / 1000)) for i in range(1001))
    assert dense <= seg.max_accel_mps2() * (1 + 1e-12) + 1e-12
    assert dense == pytest.approx(seg.max_accel_mps2(), rel=1e-9)
