"""Minimal rigid-body plant of a differential-drive robot driven by wheel torques.

Pure and deterministic: the state is a value, :func:`advance` returns a new state. Physics
(rolling without slip, centre of mass on the axle midpoint, massless wheels, viscous
friction)::

    m dv/dt = (tau_l + tau_r) / r - c_v v
    I dw/dt = b (tau_r - tau_l) / (2 r) - c_w w
    dx/dt = v cos h,  dy/dt = v sin h,  dh/dt = w                  (non-holonomic: no slip)
    dphi_l/dt = (v - w b/2) / r,  dphi_r/dt = (v + w b/2) / r      (wheel angles)

Integrated with classical RK4 at a fixed sub-step, torques held constant over a call (zero
order hold, as the PWM is between two control ticks). :func:`encoder_counts` turns wheel
angles into the wrapping unsigned counter values the HOSTMOT-4 card would show. The
motor/H-bridge/FPGA simulator builds on this module.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["PlantParameters", "PlantState", "advance", "encoder_counts"]


@dataclass(frozen=True, slots=True)
class PlantParameters:
    """The "true" robot (deliberately independent of the controller's configuration)."""

    mass_kg: float = 1.5
    inertia_kgm2: float = 0.006
    wheel_radius_m: float = 0.03
    wheelbase_m: float = 0.15
    viscous_linear_n_per_mps: float = 0.5
    viscous_angular_nm_per_radps: float = 0.005
    counts_per_motor_rev: int = 2048
    gear_ratio: float = 3.71
    counter_bits: int = 32
    substep_s: float = 0.00025

    def __post_init__(self) -> None:
        for name in ("mass_kg", "inertia_kgm2", "wheel_radius_m", "wheelbase_m", "substep_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be positive")


@dataclass(frozen=True, slots=True)
class PlantState:
    """Pose [m, m, rad (unwrapped)], twist [m/s, rad/s], wheel angles [rad], time [s]."""

    x_m: float = 0.0
    y_m: float = 0.0
    h_rad: float = 0.0
    v_mps: float = 0.0
    w_radps: float = 0.0
    phi_left_rad: float = 0.0
    phi_right_rad: float = 0.0
    time_s: float = 0.0


def _derivative(
    p: PlantParameters, s: tuple[float, ...], tau_l: float, tau_r: float
) -> tuple[float, ...]:
    _, _, h, v, w, _, _ = s
    r, b = p.wheel_radius_m, p.wheelbase_m
    dv = ((tau_l + tau_r) / r - p.viscous_linear_n_per_mps * v) / p.mass_kg
    dw = (0.5 * b * (tau_r - tau_l) / r - p.viscous_angular_nm_per_radps * w) / p.inertia_kgm2
    return (
        v * math.cos(h),
        v * math.sin(h),
        w,
        dv,
        dw,
        (v - 0.5 * b * w) / r,
        (v + 0.5 * b * w) / r,
    )


def advance(
    p: PlantParameters, state: PlantState, tau_left_nm: float, tau_right_nm: float, dt_s: float
) -> PlantState:
    """Integrate ``dt_s`` with the wheel torques held; sub-steps of at most ``p.substep_s``."""
    n = max(1, math.ceil(dt_s / p.substep_s - 1e-9))
    h = dt_s / n
    s = (
        state.x_m,
        state.y_m,
        state.h_rad,
        state.v_mps,
        state.w_radps,
        state.phi_left_rad,
        state.phi_right_rad,
    )
    for _ in range(n):
        k1 = _derivative(p, s, tau_left_nm, tau_right_nm)
        k2 = _derivative(
            p, tuple(a + 0.5 * h * d for a, d in zip(s, k1, strict=True)), tau_left_nm, tau_right_nm
        )
        k3 = _derivative(
            p, tuple(a + 0.5 * h * d for a, d in zip(s, k2, strict=True)), tau_left_nm, tau_right_nm
        )
        k4 = _derivative(
            p, tuple(a + h * d for a, d in zip(s, k3, strict=True)), tau_left_nm, tau_right_nm
        )
        s = tuple(
            a + h / 6.0 * (d1 + 2.0 * d2 + 2.0 * d3 + d4)
            for a, d1, d2, d3, d4 in zip(s, k1, k2, k3, k4, strict=True)
        )
    return PlantState(*s, time_s=state.time_s + dt_s)


def encoder_counts(
    p: PlantParameters, state: PlantState, offset_left: int = 0, offset_right: int = 0
) -> tuple[int, int]:
    """Unsigned wrapping counter values (left, right) for the wheel angles of ``state``.

    A quadrature counter shows floor(motor angle / count angle) plus its power-up value
    (``offset_*``, e.g. near 2**32 to exercise wraparound).
    """
    per_rad = p.counts_per_motor_rev * p.gear_ratio / (2.0 * math.pi)
    mod = 1 << p.counter_bits
    return (
        (math.floor(state.phi_left_rad * per_rad) + offset_left) % mod,
        (math.floor(state.phi_right_rad * per_rad) + offset_right) % mod,
    )
