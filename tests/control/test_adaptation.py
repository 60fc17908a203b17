"""The adaptive dynamic layer on its own: no drift with noise, learning only when excited.

A one-axis loop around :class:`AdaptiveDynamics` (the w channel at rest): the plant is
m dv/dt = F - c v - d with the torques' force F, integrated exactly per tick; the measured
speed carries white noise. Seeded, so every run is the same run.
"""

from __future__ import annotations

import math

import numpy as np

from racbotd.config import ControlConfig
from racbotd.control import AdaptiveDynamics

DT_S = 1e-3


def _run(
    duration_s: float,
    v_d_of_t,
    *,
    mass_kg: float,
    friction_n_per_mps: float,
    force_n: float = 0.0,
    noise_mps: float = 0.0,
    seed: int = 0,
) -> tuple[AdaptiveDynamics, list[bool]]:
    """Close the loop for ``duration_s``; return the block and its learning_mass flags."""
    cfg = ControlConfig()
    dyn = AdaptiveDynamics(cfg.dynamics, cfg.adaptive, cfg.geometry)
    r = cfg.geometry.wheel_radius_m
    rng = np.random.default_rng(seed)
    noise = rng.normal(0.0, noise_mps, round(duration_s / DT_S) + 1) if noise_mps else None
    v = v_d_of_t(0.0)
    v_d_prev = v
    learning = []
    for k in range(1, round(duration_s / DT_S) + 1):
        t = k * DT_S
        v_d = v_d_of_t(t)
        dv_d = (v_d - v_d_prev) / DT_S
        v_d_prev = v_d
        v_meas = v + (noise[k] if noise is not None else 0.0)
        tau_l, tau_r, _, _ = dyn.torques(v_d, 0.0, dv_d, 0.0, v_meas, 0.0)
        dyn.adapt(DT_S, False)
        learning.append(dyn.learning_mass)
        force = (tau_l + tau_r) / r
        # Exact over the tick for a constant force: first-order lag towards (F - d) / c.
        v_inf = (force - force_n) / friction_n_per_mps
        v = v_inf + (v - v_inf) * math.exp(-friction_n_per_mps * DT_S / mass_kg)
    return dyn, learning


def _exciting(t: float) -> float:
    return 0.3 + 0.2 * math.sin(math.pi * t)


def test_speed_noise_does_not_drift_the_mass_of_an_exact_model():
    # The model is exact; the speed estimate is noisy (5 mm/s, about the one-tick
    # quantisation's fifth). A law whose regressor holds the noisy error itself (a_v =
    # dv_d + k_v e_v) integrates gamma_m k_v E[e_v^2] > 0: it drifts m up by ~0.15 kg/s here.
    cfg = ControlConfig()
    dyn, learning = _run(
        60.0,
        _exciting,
        mass_kg=cfg.dynamics.mass_kg,
        friction_n_per_mps=cfg.dynamics.viscous_linear_n_per_mps,
        noise_mps=0.005,
        seed=3,
    )
    assert sum(learning) > 0.8 * len(learning)  # the reference excites m throughout
    assert abs(dyn.m_hat / cfg.dynamics.mass_kg - 1.0) < 0.03
    assert abs(dyn.dv_hat) < 0.05  # and no spurious bias force


def test_a_wrong_mass_converges_under_excitation():
    cfg = ControlConfig()
    dyn, _ = _run(
        20.0,
        _exciting,
        mass_kg=0.5 * cfg.dynamics.mass_kg,
        friction_n_per_mps=cfg.dynamics.viscous_linear_n_per_mps,
        noise_mps=0.005,
        seed=4,
    )
    assert abs(dyn.m_hat / (0.5 * cfg.dynamics.mass_kg) - 1.0) < 0.05


def test_without_excitation_the_mass_is_not_learned_and_the_bias_takes_the_force():
    # Constant speed against an unmodelled 0.3 N drag: no acceleration, so the error says
    # nothing about m; it must stay nominal while the bias force learns the drag.
    cfg = ControlConfig()
    dyn, learning = _run(
        10.0,
        lambda t: 0.3,
        mass_kg=1.2 * cfg.dynamics.mass_kg,
        friction_n_per_mps=cfg.dynamics.viscous_linear_n_per_mps,
        force_n=0.3,
        noise_mps=0.005,
        seed=5,
    )
    assert not any(learning)
    assert dyn.m_hat == cfg.dynamics.mass_kg
    # d and c v_d share the load: together they balance the drag (within 5 %).
    assert dyn.dv_hat + (dyn.cv_hat - cfg.dynamics.viscous_linear_n_per_mps) * 0.3 > 0.285
