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
    """Aicardi approach, then in-place alignment, with hysteresis on both switches."""

    __slots__ = (
        "_aligned",
        "_arrive",
        "_gain_align",
        "_gamma",
        "_h",
        "_k",
        "_leave",
        "_near",
        "_tol",
        "_tol_leave",
    )
    _STATE = ("_near", "_aligned")

    def __init__(self, config: PointStabilisationConfig) -> None:
        self._gamma = config.gamma_per_s
        self._k = config.k_alpha_per_s
        self._h = config.k_theta
        self._arrive = config.arrive_radius_m
        self._leave = config.leave_radius_m
        self._gain_align = config.align_gain_per_s
        self._tol = config.heading_tolerance_rad
        self._tol_leave = config.heading_leave_tolerance_rad
        self._near = False
        self._aligned = False

    def reset(self) -> None:
        """Forget the hysteresis state (a new target was set)."""
        self._near = False
        self._aligned = False

    def command(
        self,
        x_m: float,
        y_m: float,
        h_rad: float,
        x_g_m: float,
        y_g_m: float,
        h_g_rad: float | None,
    ) -> tuple[float, float, StepMode]:
        """Desired (v, w) and the phase (APPROACH, ALIGN or ARRIVED)."""
        has_heading = h_g_rad is not None
        h_goal = h_g_rad if h_g_rad is not None else h_rad
        rho, alpha, theta = polar_coordinates(x_m, y_m, h_rad, x_g_m, y_g_m, h_goal)
        if self._near:
            if rho > self._leave:
                self._near = False
                self._aligned = False
        elif rho < self._arrive:
            self._near = True
        if not self._near:
            v, w = aicardi_law(
                rho, alpha, theta, self._gamma, self._k, self._h if has_heading else 0.0
            )
            return v, w, StepMode.APPROACH
        if not has_heading:
            return 0.0, 0.0, StepMode.ARRIVED
        e_h = wrap_angle(h_goal - h_rad)
        if self._aligned:
            if abs(e_h) > self._tol_leave:
                self._aligned = False
        elif abs(e_h) < self._tol:
            self._aligned = True
        if self._aligned:
            return 0.0, 0.0, StepMode.ARRIVED
        return 0.0, self._gain_align * e_h, StepMode.ALIGN
