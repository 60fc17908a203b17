"""Final approach for setPoint: Aicardi et al. (1995) polar point-stabilisation law.

Why this law: Kanayama's tracker needs v_r > 0 and cannot stop at a point (Brockett: no
smooth time-invariant state feedback stabilises a unicycle at a pose). Aicardi's law is
smooth in polar coordinates (rho, alpha, theta), which are singular only at rho = 0, and has
a strict Lyapunov function there, so it converges without switching and without chattering;
a hysteresis band around rho = 0 hands over to an in-place rotation to the final heading.
A moving virtual point would need its own speed profile and still end in a v_r -> 0 tracker.

With the goal at (x_g, y_g, h_g)::

    rho   = |p_g - p|
    alpha = wrap(atan2(y_g - y, x_g - x) - h)     bearing of the goal seen from the robot
    theta = wrap(atan2(y_g - y, x_g - x) - h_g)   the same bearing in the goal frame
    v = gamma rho cos(alpha)
    w = k alpha + gamma (cos(alpha) sin(alpha) / alpha) (alpha + h theta)

V = (rho^2 + alpha^2 + h theta^2) / 2 has dV/dt = -gamma cos^2(alpha) rho^2 - k alpha^2
(CONTROL.md). dV/dt is linear in (v, w), so the curvature-keeping limiter (a common factor
in (0, 1]) keeps it non-positive. Without a goal heading the theta term is dropped (h = 0).

Both ways: a goal behind the robot (|alpha| > pi/2 when an approach starts) is approached
backwards: the law runs on the reversed robot (heading + pi, goal heading + pi) and v changes
sign. Latched per approach, so it never toggles.

Hold: inside the arrive radius, with the goal at most ``arrive_lateral_m`` to the side, the
robot holds the goal instead of stopping its command:
v = k_p e_long + k_i int(e_long) (e_long: the goal's distance along the heading, the only
direction a unicycle can correct in place) and w = k_a e_h + k_ia int(e_h) with
e_h = wrap(h_g - h). The integrals make a constant pull (a cable, a push) or a stale bias
estimate of the dynamic layer leave no steady error: at rest v_d = 0 needs e_long = 0 and
e_h = 0 (CONTROL.md). Each integral term is clamped (anti-windup), integrates only errors
below the arrive radius and the heading's leave tolerance, and starts at zero at each
arrival. A goal with a heading reached further to the side than ``arrive_lateral_m`` is
approached again from ``backoff_distance_m`` behind it: the polar law alone would turn the
robot round to correct a millimetre sideways (it is scale-free: its heading swing depends on
the bearing, not on the distance).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from racbotd.control.conventions import wrap_angle
from racbotd.control.interfaces import StepMode
from racbotd.control.state import Stateful

if TYPE_CHECKING:  # pydantic models at type-check time only: the control loop's
    # process never imports pydantic (it gets the validated values as plain attributes)
    from racbotd.config import PointStabilisationConfig


__all__ = ["PointStabiliser", "aicardi_law", "polar_coordinates"]

_atan2 = math.atan2
_cos = math.cos
_sin = math.sin
_hypot = math.hypot
_HALF_PI = 0.5 * math.pi


def polar_coordinates(
    x_m: float, y_m: float, h_rad: float, x_g_m: float, y_g_m: float, h_g_rad: float
) -> tuple[float, float, float]:
    """Return (rho, alpha, theta) of the robot relative to the goal pose."""
    dx = x_g_m - x_m
    dy = y_g_m - y_m
    bearing = _atan2(dy, dx)
    return _hypot(dx, dy), wrap_angle(bearing - h_rad), wrap_angle(bearing - h_g_rad)


def aicardi_law(
    rho: float, alpha: float, theta: float, gamma: float, k: float, h: float
) -> tuple[float, float]:
    """Return (v, w) of the polar law; ``h = 0`` ignores the final heading."""
    ca = _cos(alpha)
    # sin(a)/a -> 1 as a -> 0; below 1e-8 the Taylor remainder is under 1e-16.
    sinc = _sin(alpha) / alpha if abs(alpha) > 1e-8 else 1.0
    v = gamma * rho * ca
    w = k * alpha + gamma * ca * sinc * (alpha + h * theta)
    return v, w


class PointStabiliser(Stateful):
    """Aicardi approach (forwards or backwards), then hold and align, with hysteresis on
    both switches."""

    __slots__ = (
        "_aligned",
        "_arrive",
        "_backing",
        "_backoff",
        "_direction",
        "_gain_align",
        "_gain_align_i",
        "_gain_hold",
        "_gain_hold_i",
        "_gamma",
        "_h",
        "_int_h",
        "_int_h_max",
        "_int_long",
        "_int_long_max",
        "_k",
        "_lateral",
        "_leave",
        "_near",
        "_tol",
        "_tol_leave",
    )
    _STATE = ("_near", "_aligned", "_direction", "_int_long", "_int_h", "_backing")

    def __init__(self, config: PointStabilisationConfig) -> None:
        self._gamma = config.gamma_per_s
        self._k = config.k_alpha_per_s
        self._h = config.k_theta
        self._arrive = config.arrive_radius_m
        self._leave = config.leave_radius_m
        self._lateral = config.arrive_lateral_m
        self._backoff = config.backoff_distance_m
        self._gain_align = config.align_gain_per_s
        self._gain_hold = config.hold_gain_per_s
        self._gain_hold_i = config.hold_integral_gain_per_s2
        self._gain_align_i = config.align_integral_gain_per_s2
        # Clamp each integral so that its term stays below the configured twist.
        self._int_long_max = config.hold_integral_max_mps / max(self._gain_hold_i, 1e-12)
        self._int_h_max = config.align_integral_max_radps / max(self._gain_align_i, 1e-12)
        self._tol = config.heading_tolerance_rad
        self._tol_leave = config.heading_leave_tolerance_rad
        self._near = False
        self._aligned = False
        self._direction = 0  # +1 forwards, -1 backwards, 0: chosen when an approach starts
        self._backing = False  # backing off to come in again straight (sideways offset)
        self._int_long = 0.0  # integral of the along-heading error since arrival [m*s]
        self._int_h = 0.0  # integral of the heading error since arrival [rad*s]

    def reset(self) -> None:
        """Forget the hysteresis state (a new target was set)."""
        self._near = False
        self._aligned = False
        self._direction = 0
        self._backing = False
        self._int_long = self._int_h = 0.0

    def command(
        self,
        x_m: float,
        y_m: float,
        h_rad: float,
        x_g_m: float,
        y_g_m: float,
        h_g_rad: float | None,
        dt_s: float,
    ) -> tuple[float, float, StepMode]:
        """Desired (v, w) and the phase (APPROACH, ALIGN or ARRIVED); ``dt_s``: the tick's
        interval (the hold's integrals)."""
        has_heading = h_g_rad is not None
        h_goal = h_g_rad if h_g_rad is not None else h_rad
        dx = x_g_m - x_m
        dy = y_g_m - y_m
        rho = _hypot(dx, dy)
        if self._near:
            if rho > self._leave:
                self._near = False
                self._aligned = False
                self._direction = 0
        elif rho < self._arrive and not self._backing:
            if not has_heading or abs(dy * _cos(h_rad) - dx * _sin(h_rad)) < self._lateral:
                self._near = True
                self._int_long = self._int_h = 0.0
            else:
                # Too far to the side for the hold, which corrects only along the heading,
                # and too close for the polar law, which would turn the robot round to
                # correct a millimetre: back off along the goal heading, come in again.
                self._backing = True
                self._direction = 0
        if self._backing:  # aim at the point backoff_distance_m behind the goal
            x_b = x_g_m - self._backoff * _cos(h_goal)
            y_b = y_g_m - self._backoff * _sin(h_goal)
            if _hypot(x_b - x_m, y_b - y_m) < 0.25 * self._backoff:
                self._backing = False  # close enough: come in to the goal itself
                self._direction = 0
            else:
                x_g_m, y_g_m = x_b, y_b
                dx, dy = x_b - x_m, y_b - y_m
                rho = _hypot(dx, dy)
        if not self._near:
            if self._direction == 0:
                alpha = wrap_angle(_atan2(dy, dx) - h_rad)
                self._direction = 1 if abs(alpha) <= _HALF_PI else -1
            flip = 0.0 if self._direction > 0 else math.pi
            _, alpha, theta = polar_coordinates(x_m, y_m, h_rad + flip, x_g_m, y_g_m, h_goal + flip)
            v, w = aicardi_law(
                rho, alpha, theta, self._gamma, self._k, self._h if has_heading else 0.0
            )
            return self._direction * v, w, StepMode.APPROACH
        e_long = dx * _cos(h_rad) + dy * _sin(h_rad)
        lim = self._int_long_max
        # Conditional integration: only the small errors of the hold itself, not the
        # transient of the arrival (which would wind the integral up and overshoot).
        i_long = self._int_long + (e_long * dt_s if abs(e_long) < self._arrive else 0.0)
        self._int_long = i_long = -lim if i_long < -lim else (lim if i_long > lim else i_long)
        v = self._gain_hold * e_long + self._gain_hold_i * i_long
        if not has_heading:
            return v, 0.0, StepMode.ARRIVED
        e_h = wrap_angle(h_goal - h_rad)
        lim = self._int_h_max
        i_h = self._int_h + (e_h * dt_s if abs(e_h) < self._tol_leave else 0.0)
        self._int_h = i_h = -lim if i_h < -lim else (lim if i_h > lim else i_h)
        if self._aligned:
            if abs(e_h) > self._tol_leave:
                self._aligned = False
        elif abs(e_h) < self._tol:
            self._aligned = True
        w = self._gain_align * e_h + self._gain_align_i * i_h
        return v, w, StepMode.ARRIVED if self._aligned else StepMode.ALIGN
