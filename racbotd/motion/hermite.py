"""Cubic Hermite segments and their time parametrisation (setTrajectory, MOTION.md).

A segment joins p0 (velocity v0) to p1 (velocity v1) in T seconds. In the local time
tau = t - t0 in [0, T]::

    p(tau)   = p0 + v0 tau + c tau^2 + d tau^3
    c = (3 (p1 - p0) - (2 v0 + v1) T) / T^2,   d = (-2 (p1 - p0) + (v0 + v1) T) / T^3

so p(0) = p0, p'(0) = v0, p(T) = p1, p'(T) = v1. The reference at tau follows the unicycle
kinematics (3): h = atan2(y', x') (eq. (2) with atan2), v = |p'|,
w = (x' y'' - y' x'') / v^2, dv = p'.p'' / v, dw = (x' y''' - y' x''') / v^2 - 2 w dv / v.

Duration rule (:func:`choose_duration`): T is the first value of the geometric grid
T_lo * factor^k (k = 0, 1, ...) for which the segment satisfies, with the planning limits:
|p''| <= a_max exactly (p'' is affine in tau, so its norm peaks at an end), a rigorous speed
bound max_i |p'(tau_i)| + (dtau / 2) max |p''| <= v_max over the check samples, and at the
samples with v >= v_min: |w| <= w_max, v + |w| b / 2 <= wheel_max, |dw| <= alpha_max; the
speed may fall below v_min only next to an end whose velocity is zero (hand-over to a point
target there), never inside (a cusp). T_lo = max(|p1 - p0| / v_max, |v1 - v0| / a_max) is a
true lower bound (the chord cannot be covered faster, the velocity change not made sooner).
"""

from __future__ import annotations

import math
from typing import NamedTuple

__all__ = ["HermiteSegment", "PlanLimits", "SegmentCheck", "check_segment", "choose_duration"]

_sqrt = math.sqrt
_atan2 = math.atan2
_hypot = math.hypot


class PlanLimits(NamedTuple):
    """The limits a planned reference must respect (already scaled by limit_fraction)."""

    speed_mps: float
    accel_mps2: float
    angular_speed_radps: float
    angular_accel_radps2: float
    wheel_speed_mps: float
    half_wheelbase_m: float
    min_tracking_speed_mps: float


class HermiteSegment:
    """One cubic Hermite segment with its coefficients precomputed (no allocation per call)."""

    __slots__ = (
        "cx",
        "cy",
        "duration_s",
        "dx",
        "dy",
        "vx0",
        "vx1",
        "vy0",
        "vy1",
        "x0",
        "x1",
        "y0",
        "y1",
    )

    def __init__(
        self,
        x0_m: float,
        y0_m: float,
        vx0_mps: float,
        vy0_mps: float,
        x1_m: float,
        y1_m: float,
        vx1_mps: float,
        vy1_mps: float,
        duration_s: float,
    ) -> None:
        t = duration_s
        ex = x1_m - x0_m
        ey = y1_m - y0_m
        self.x0, self.y0, self.x1, self.y1 = x0_m, y0_m, x1_m, y1_m
        self.vx0, self.vy0, self.vx1, self.vy1 = vx0_mps, vy0_mps, vx1_mps, vy1_mps
        self.duration_s = t
        self.cx = (3.0 * ex - (2.0 * vx0_mps + vx1_mps) * t) / (t * t)
        self.cy = (3.0 * ey - (2.0 * vy0_mps + vy1_mps) * t) / (t * t)
        self.dx = (-2.0 * ex + (vx0_mps + vx1_mps) * t) / (t * t * t)
        self.dy = (-2.0 * ey + (vy0_mps + vy1_mps) * t) / (t * t * t)

    def position(self, tau_s: float) -> tuple[float, float]:
        """p(tau) [m]."""
        return (
            self.x0 + tau_s * (self.vx0 + tau_s * (self.cx + tau_s * self.dx)),
            self.y0 + tau_s * (self.vy0 + tau_s * (self.cy + tau_s * self.dy)),
        )

    def velocity(self, tau_s: float) -> tuple[float, float]:
        """p'(tau) [m/s]."""
        return (
            self.vx0 + tau_s * (2.0 * self.cx + 3.0 * self.dx * tau_s),
            self.vy0 + tau_s * (2.0 * self.cy + 3.0 * self.dy * tau_s),
        )

    def acceleration(self, tau_s: float) -> tuple[float, float]:
        """p''(tau) [m/s^2]."""
        return 2.0 * self.cx + 6.0 * self.dx * tau_s, 2.0 * self.cy + 6.0 * self.dy * tau_s

    def max_accel_mps2(self) -> float:
        """Exact max over [0, T] of |p''|: p'' is affine in tau, its norm is convex."""
        ax0, ay0 = self.acceleration(0.0)
        ax1, ay1 = self.acceleration(self.duration_s)
        return max(_hypot(ax0, ay0), _hypot(ax1, ay1))

    def reference(self, tau_s: float) -> tuple[float, float, float, float, float, float, float]:
        """(x, y, h, v, w, dv, dw) at tau; requires v > 0 (callers hand over before v = 0)."""
        cx, cy, dx, dy = self.cx, self.cy, self.dx, self.dy
        x = self.x0 + tau_s * (self.vx0 + tau_s * (cx + tau_s * dx))
        y = self.y0 + tau_s * (self.vy0 + tau_s * (cy + tau_s * dy))
        xd = self.vx0 + tau_s * (2.0 * cx + 3.0 * dx * tau_s)
        yd = self.vy0 + tau_s * (2.0 * cy + 3.0 * dy * tau_s)
        xdd = 2.0 * cx + 6.0 * dx * tau_s
        ydd = 2.0 * cy + 6.0 * dy * tau_s
        v2 = xd * xd + yd * yd
        v = _sqrt(v2)
        w = (xd * ydd - yd * xdd) / v2
        dv = (xd * xdd + yd * ydd) / v
        dw = 6.0 * (xd * dy - yd * dx) / v2 - 2.0 * w * dv / v
        return x, y, _atan2(yd, xd), v, w, dv, dw


class SegmentCheck(NamedTuple):
    """Result of :func:`check_segment`: ``ok``, the binding limit otherwise, and the local
    times [s] where the speed first rises above / last falls below v_min (hand-overs)."""

    ok: bool
    violation: str
    handover_start_s: float
    handover_end_s: float


def check_segment(
    seg: HermiteSegment, limits: PlanLimits, samples: int, start_stop: bool, end_stop: bool
) -> SegmentCheck:
    """Check ``seg`` against ``limits`` (see the module docstring for the rule).

    ``start_stop`` / ``end_stop``: that end has zero velocity, so the speed may be below
    v_min next to it (the planner holds a point target there instead of tracking).
    """
    t = seg.duration_s
    a_max = seg.max_accel_mps2()
    if a_max > limits.accel_mps2:
        return SegmentCheck(
            False, f"acceleration {a_max:.3g} > {limits.accel_mps2:.3g} m/s^2", 0.0, t
        )
    v_min = limits.min_tracking_speed_mps
    dtau = t / samples
    speeds = []
    for i in range(samples + 1):
        vx, vy = seg.velocity(i * dtau)
        speeds.append(_hypot(vx, vy))
    v_bound = max(speeds) + 0.5 * dtau * a_max
    if v_bound > limits.speed_mps:
        return SegmentCheck(False, f"speed {v_bound:.3g} > {limits.speed_mps:.3g} m/s", 0.0, t)
    first = 0
    if start_stop:
        while first <= samples and speeds[first] < v_min:
            first += 1
    last = samples
    if end_stop:
        while last >= first and speeds[last] < v_min:
            last -= 1
    if first > last:
        return SegmentCheck(False, f"speed never reaches {v_min:.3g} m/s", 0.0, t)
    hb = limits.half_wheelbase_m
    for i in range(first, last + 1):
        if speeds[i] < v_min:
            return SegmentCheck(False, f"speed falls to {speeds[i]:.3g} m/s inside (cusp)", 0.0, t)
        _, _, _, v, w, _, dw = seg.reference(i * dtau)
        if abs(w) > limits.angular_speed_radps:
            return SegmentCheck(
                False,
                f"angular speed {abs(w):.3g} > {limits.angular_speed_radps:.3g} rad/s",
                0.0,
                t,
            )
        if v + abs(w) * hb > limits.wheel_speed_mps:
            return SegmentCheck(
                False,
                f"wheel speed {v + abs(w) * hb:.3g} > {limits.wheel_speed_mps:.3g} m/s",
                0.0,
                t,
            )
        if abs(dw) > limits.angular_accel_radps2:
            return SegmentCheck(
                False,
                f"angular acceleration {abs(dw):.3g} > {limits.angular_accel_radps2:.3g} rad/s^2",
                0.0,
                t,
            )
    start = _speed_crossing(seg, v_min, (first - 1) * dtau, first * dtau) if first > 0 else 0.0
    end = _speed_crossing(seg, v_min, (last + 1) * dtau, last * dtau) if last < samples else t
    return SegmentCheck(True, "", start, end)


def _speed_crossing(seg: HermiteSegment, v_min: float, below_s: float, above_s: float) -> float:
    """Bisect for the time between ``below_s`` (speed < v_min) and ``above_s`` (>= v_min)
    where the speed crosses v_min; returns a time on the ``above`` side."""
    for _ in range(40):
        mid = 0.5 * (below_s + above_s)
        vx, vy = seg.velocity(mid)
        if _hypot(vx, vy) >= v_min:
            above_s = mid
        else:
            below_s = mid
    return above_s


def choose_duration(
    p0: tuple[float, float],
    v0: tuple[float, float],
    p1: tuple[float, float],
    v1: tuple[float, float],
    limits: PlanLimits,
    factor: float,
    steps: int,
    samples: int,
) -> tuple[HermiteSegment | None, SegmentCheck]:
    """The first segment on the duration grid that passes :func:`check_segment`.

    Returns ``(None, last failed check)`` when none of the ``steps`` candidates passes.
    """
    chord = _hypot(p1[0] - p0[0], p1[1] - p0[1])
    dv = _hypot(v1[0] - v0[0], v1[1] - v0[1])
    t_lo = max(chord / limits.speed_mps, dv / limits.accel_mps2, 1e-3)
    start_stop = v0[0] == 0.0 and v0[1] == 0.0
    end_stop = v1[0] == 0.0 and v1[1] == 0.0
    check = SegmentCheck(False, "no candidate duration", 0.0, 0.0)
    t = t_lo
    for _ in range(steps):
        seg = HermiteSegment(*p0, *v0, *p1, *v1, t)
        if seg.max_accel_mps2() <= limits.accel_mps2:  # O(1) pre-check before sampling
            check = check_segment(seg, limits, samples, start_stop, end_stop)
            if check.ok:
                return seg, check
        else:
            check = SegmentCheck(
                False,
                f"acceleration {seg.max_accel_mps2():.3g} > {limits.accel_mps2:.3g} m/s^2",
                0.0,
                t,
            )
        t *= factor
    return None, check
