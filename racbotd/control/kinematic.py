"""Kanayama nonlinear kinematic controller, eqs. (15)-(16), and the velocity envelope.

Tracking law (sign of (15) corrected; see CONTROL.md for the Lyapunov proof)::

    v = v_r cos(h_e) + K_x x_e
    w = w_r + K_y v_r y_e + K_h sin(h_e)            (printed (16), default)
    w = w_r + v_r K_y y_e + |v_r| K_h sin(h_e)      (Kanayama 1990, config switch)

Both hold for a reference driving backwards (v_r < 0; CONTROL.md): the printed form as it
stands, Kanayama's with |v_r| on the heading term (with v_r it would turn the damping into
anti-damping when reversing).

The :class:`VelocityLimiter` then bounds |v|, |w|, each wheel's rim speed and the
accelerations, by scaling (v, w) with ONE common factor whenever it can, so the commanded
curvature w / v is kept while saturating. Only when no common factor satisfies both
acceleration bounds (e.g. reversing the turn direction while driving straight on) does it fall
back to clamping each rate separately, and it says so in its flag.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from racbotd.control.state import Stateful

if TYPE_CHECKING:  # pydantic models at type-check time only: the control loop's
    # process never imports pydantic (it gets the validated values as plain attributes)
    from racbotd.config import KinematicControllerConfig, RobotGeometryConfig


__all__ = ["KanayamaController", "VelocityLimiter", "kanayama_law"]

_cos = math.cos
_sin = math.sin


def kanayama_law(
    x_e: float,
    y_e: float,
    h_e: float,
    v_r: float,
    w_r: float,
    k_x: float,
    k_y: float,
    k_h: float,
    heading_term_scaled_by_vr: bool = False,
) -> tuple[float, float]:
    """Return (v, w) of eqs. (15)-(16) (with the corrected sign of the K_x term)."""
    v = v_r * _cos(h_e) + k_x * x_e
    if heading_term_scaled_by_vr:
        w = w_r + v_r * k_y * y_e + abs(v_r) * k_h * _sin(h_e)
    else:
        w = w_r + k_y * v_r * y_e + k_h * _sin(h_e)
    return v, w


class KanayamaController:
    """Eqs. (15)-(16) with the gains read once from configuration."""

    __slots__ = ("_k_h", "_k_x", "_k_y", "_scaled")

    def __init__(self, config: KinematicControllerConfig) -> None:
        self._k_x = config.k_x_per_s
        self._k_y = config.k_y_per_m2
        self._k_h = config.k_h
        self._scaled = config.heading_term_scaled_by_vr

    def command(
        self, x_e: float, y_e: float, h_e: float, v_r: float, w_r: float
    ) -> tuple[float, float]:
        """Desired (v, w) for the pose error (x_e, y_e, h_e) and the reference twist."""
        return kanayama_law(x_e, y_e, h_e, v_r, w_r, self._k_x, self._k_y, self._k_h, self._scaled)


class VelocityLimiter(Stateful):
    """Speed, wheel-speed and acceleration envelope that keeps the curvature when it can.

    State: the previous limited command (v, w). ``limit`` returns the new command, its
    backward-difference derivative (the dynamic layer's feed-forward) and a flag telling
    whether any limit acted.
    """

    __slots__ = ("_a_max", "_alpha_max", "_half_b", "_v", "_v_max", "_w", "_w_max", "_wheel_max")
    _STATE = ("_v", "_w")

    def __init__(self, config: KinematicControllerConfig, geometry: RobotGeometryConfig) -> None:
        self._v_max = config.max_speed_mps
        self._w_max = config.max_angular_speed_radps
        self._wheel_max = config.max_wheel_speed_mps
        self._a_max = config.max_accel_mps2
        self._alpha_max = config.max_angular_accel_radps2
        self._half_b = 0.5 * geometry.wheelbase_m
        self._v = 0.0
        self._w = 0.0

    def reset(self, v_mps: float = 0.0, w_radps: float = 0.0) -> None:
        """Restart from (v, w) (bumpless: pass the measured twist)."""
        self._v = v_mps
        self._w = w_radps

    @property
    def last(self) -> tuple[float, float]:
        """The previous limited command (v, w)."""
        return self._v, self._w

    def envelope_scale(self, v: float, w: float) -> float:
        """Largest factor in (0, 1] that brings (v, w) inside the speed envelope."""
        s = 1.0
        av = abs(v)
        if av > self._v_max:
            s = self._v_max / av
        aw = abs(w)
        if aw * s > self._w_max:
            s = self._w_max / aw
        wheel = max(abs(v - w * self._half_b), abs(v + w * self._half_b))
        if wheel * s > self._wheel_max:
            s = self._wheel_max / wheel
        return s

    def limit(
        self, v_cmd: float, w_cmd: float, dt_s: float
    ) -> tuple[float, float, float, float, bool]:
        """Return (v, w, dv/dt, dw/dt, limited) for the command (v_cmd, w_cmd)."""
        s = self.envelope_scale(v_cmd, w_cmd)
        limited = s < 1.0
        v_c = v_cmd * s
        w_c = w_cmd * s
        v_p = self._v
        w_p = self._w
        dv_max = self._a_max * dt_s
        dw_max = self._alpha_max * dt_s
        if abs(v_c - v_p) <= dv_max and abs(w_c - w_p) <= dw_max:
            v, w = v_c, w_c
        else:
            limited = True
            # Feasible common factors lam in [0, 1] with |lam*v_c - v_p| <= dv_max, same for w.
            lo, hi = 0.0, 1.0
            lo, hi = _intersect(lo, hi, v_c, v_p, dv_max)
            lo, hi = _intersect(lo, hi, w_c, w_p, dw_max)
            if lo <= hi:
                v = hi * v_c
                w = hi * w_c
            else:  # curvature cannot be kept this tick: clamp each rate on its own
                v = v_p + min(max(v_c - v_p, -dv_max), dv_max)
                w = w_p + min(max(w_c - w_p, -dw_max), dw_max)
        self._v = v
        self._w = w
        return v, w, (v - v_p) / dt_s, (w - w_p) / dt_s, limited


def _intersect(lo: float, hi: float, c: float, p: float, d: float) -> tuple[float, float]:
    """Intersect [lo, hi] with {lam : |lam*c - p| <= d}; an empty result has lo > hi."""
    if c == 0.0:
        return (lo, hi) if abs(p) <= d else (1.0, 0.0)
    a = (p - d) / c
    b = (p + d) / c
    if a > b:
        a, b = b, a
    return max(lo, a), min(hi, b)
