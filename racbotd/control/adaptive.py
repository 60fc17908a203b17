"""Dynamic layer with model reference adaptive control (eqs. (7)-(9), (17)-(20), Fig. 4).

Model (derived in CONTROL.md from (7)-(9) with the corrected input matrix, left first)::

    m dv/dt = (tau_l + tau_r) / r - c_v v - d_v
    I dw/dt = b (tau_r - tau_l) / (2 r) - c_w w - d_w

(d_v, d_w: slowly varying forces and torques the model lacks: Coulomb and castor drag, a
cable, the back-EMF shortfall of the paper's duty mapping.)

Reference model (the "virtual velocity" of Fig. 4): the velocity errors e_v = v_d - v and
e_w = w_d - w should obey de/dt = -k e. The certainty-equivalence control, with the desired
(not the measured) velocities in the friction terms::

    a_v = dv_d/dt + k_v e_v          a_w = dw_d/dt + k_w e_w      (virtual accelerations)
    F   = m^ a_v + c_v^ v_d + d_v^   T   = I^ a_w + c_w^ w_d + d_w^
    tau_l = r (F/2 - T/b)            tau_r = r (F/2 + T/b)

and the Lyapunov adaptation law on the desired quantities (CONTROL.md derives it; the
measured speed never multiplies the error, so its noise cannot bias the estimates)::

    dm^/dt  = gamma_m  dv_d e_v      dI^/dt  = gamma_I  dw_d e_w      (only when excited)
    dc_v^/dt = gamma_cv v_d e_v      dc_w^/dt = gamma_cw w_d e_w
    dd_v^/dt = gamma_dv     e_v      dd_w^/dt = gamma_dw     e_w      (regressor 1: a bias)

each projected onto its bounds, and frozen on ticks where the motor block saturated
(anti-windup: the applied force was not F, so the error carries no information on m^).
Persistent excitation: m^ (I^) is learned only while the mean square of dv_d (dw_d) over
the last ``excitation_window_s`` is above its threshold; otherwise the error holds no
information on the mass and a small, slowly varying force would be read as one.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from racbotd.control.state import Stateful

if TYPE_CHECKING:  # pydantic models at type-check time only: the control loop's
    # process never imports pydantic (it gets the validated values as plain attributes)
    from racbotd.config import AdaptiveConfig, DynamicsConfig, RobotGeometryConfig


__all__ = ["AdaptiveDynamics"]


class AdaptiveDynamics(Stateful):
    """Computed-torque velocity loop with adaptive m, I and viscous friction estimates.

    Use: ``torques(...)`` with the current estimates, send them through the motor block,
    then ``adapt(dt, frozen)`` with the motor block's saturation flag. The estimates are
    plain attributes ``m_hat``, ``i_hat``, ``cv_hat``, ``cw_hat``, ``dv_hat``, ``dw_hat`` for
    telemetry; ``learning_mass`` / ``learning_inertia`` say whether the last update was
    excited enough to change m^ / I^.
    """

    __slots__ = (
        "_a_v",
        "_a_w",
        "_b",
        "_cv_max",
        "_cw_max",
        "_dv_d",
        "_dv_max",
        "_dw_d",
        "_dw_max",
        "_e_kv",
        "_e_kw",
        "_e_v",
        "_e_w",
        "_enabled",
        "_ex_k_per_s",
        "_ex_v",
        "_ex_v_min",
        "_ex_w",
        "_ex_w_min",
        "_ff_gap_v",
        "_ff_gap_w",
        "_force",
        "_g_cv",
        "_g_cw",
        "_g_dv",
        "_g_dw",
        "_g_i",
        "_g_m",
        "_i_max",
        "_i_min",
        "_k_v",
        "_k_w",
        "_m_max",
        "_m_min",
        "_moment",
        "_nominal",
        "_r_l",
        "_r_r",
        "_v",
        "_v_d",
        "_w",
        "_w_d",
        "cv_hat",
        "cw_hat",
        "dv_hat",
        "dw_hat",
        "i_hat",
        "learning_inertia",
        "learning_mass",
        "m_hat",
    )
    _STATE = (
        "m_hat",
        "i_hat",
        "cv_hat",
        "cw_hat",
        "dv_hat",
        "dw_hat",
        "_a_v",
        "_a_w",
        "_e_v",
        "_e_w",
        "_v",
        "_w",
        "_v_d",
        "_w_d",
        "_dv_d",
        "_dw_d",
        "_ex_v",
        "_ex_w",
        "_e_kv",
        "_e_kw",
        "_ff_gap_v",
        "_ff_gap_w",
        "learning_mass",
        "learning_inertia",
    )

    def __init__(
        self, dynamics: DynamicsConfig, adaptive: AdaptiveConfig, geometry: RobotGeometryConfig
    ) -> None:
        self._r_l, self._r_r = geometry.radius_left_m, geometry.radius_right_m
        self._b = geometry.wheelbase_m
        self._k_v = dynamics.velocity_gain_per_s
        self._k_w = dynamics.angular_velocity_gain_per_s
        self._enabled = adaptive.enabled
        self._g_m = adaptive.rate_mass
        self._g_i = adaptive.rate_inertia
        self._g_cv = adaptive.rate_friction_linear
        self._g_cw = adaptive.rate_friction_angular
        self._g_dv = adaptive.rate_bias_force
        self._g_dw = adaptive.rate_bias_torque
        self._dv_max = adaptive.bias_force_max_n
        self._dw_max = adaptive.bias_torque_max_nm
        self._m_min, self._m_max = adaptive.mass_min_kg, adaptive.mass_max_kg
        self._i_min, self._i_max = adaptive.inertia_min_kgm2, adaptive.inertia_max_kgm2
        self._cv_max = adaptive.friction_linear_max_n_per_mps
        self._cw_max = adaptive.friction_angular_max_nm_per_radps
        self._ex_k_per_s = 1.0 / adaptive.excitation_window_s
        self._ex_v_min = adaptive.excitation_accel_min_mps2**2
        self._ex_w_min = adaptive.excitation_angular_accel_min_radps2**2
        self._nominal = (
            dynamics.mass_kg,
            dynamics.inertia_kgm2,
            dynamics.viscous_linear_n_per_mps,
            dynamics.viscous_angular_nm_per_radps,
        )
        self.reset()

    def reset(self) -> None:
        """Back to the nominal model; forget the last errors."""
        self.m_hat, self.i_hat, self.cv_hat, self.cw_hat = self._nominal
        self.dv_hat = self.dw_hat = 0.0
        self._a_v = self._a_w = self._e_v = self._e_w = self._v = self._w = 0.0
        self._v_d = self._w_d = self._dv_d = self._dw_d = 0.0
        self._ex_v = self._ex_w = 0.0
        self._e_kv = self._e_kw = self._ff_gap_v = self._ff_gap_w = 0.0
        self._force = self._moment = 0.0  # of the last torques(): F [N] and T [N*m]
        self.learning_mass = self.learning_inertia = False

    def torques(
        self,
        v_d: float,
        w_d: float,
        dv_d: float,
        dw_d: float,
        v: float,
        w: float,
        dv_raw: float | None = None,
        dw_raw: float | None = None,
    ) -> tuple[float, float, float, float]:
        """Return (tau_left, tau_right, e_v, e_w) for the desired and measured twist.

        ``dv_d``, ``dw_d``: the feed-forward accelerations as applied (low-passed);
        ``dv_raw``, ``dw_raw``: the desired twist's true derivative (default: the same). Their
        difference is a known shortfall of the feed-forward whose effect on the errors the
        adaptation subtracts (the augmented error, CONTROL.md)."""
        e_v = v_d - v
        e_w = w_d - w
        a_v = dv_d + self._k_v * e_v
        a_w = dw_d + self._k_w * e_w
        force = self.m_hat * a_v + self.cv_hat * v_d + self.dv_hat
        moment = self.i_hat * a_w + self.cw_hat * w_d + self.dw_hat
        self._a_v, self._a_w, self._e_v, self._e_w, self._v, self._w = a_v, a_w, e_v, e_w, v, w
        self._v_d, self._w_d, self._dv_d, self._dw_d = v_d, w_d, dv_d, dw_d
        self._force, self._moment = force, moment
        self._ff_gap_v = 0.0 if dv_raw is None else dv_raw - dv_d
        self._ff_gap_w = 0.0 if dw_raw is None else dw_raw - dw_d
        half_f = 0.5 * force
        t_b = moment / self._b
        return self._r_l * (half_f - t_b), self._r_r * (half_f + t_b), e_v, e_w

    def expected_accel(self, scale: float) -> tuple[float, float]:
        """(dv/dt, dw/dt) the estimated model predicts when ``scale`` * the last torques act
        (the model's friction acts on the measured twist)."""
        return (
            (scale * self._force - self.cv_hat * self._v - self.dv_hat) / self.m_hat,
            (scale * self._moment - self.cw_hat * self._w - self.dw_hat) / self.i_hat,
        )

    def adapt(self, dt_s: float, frozen: bool, scale: float = 1.0) -> bool:
        """Euler step of the adaptation law for the last ``torques`` call; True if applied.

        ``frozen``: the motor block saturated (no update this tick); ``scale``: the factor
        it applied to the torques, whose shortfall (1 - scale) F is a known input the
        augmented error accounts for, so the error a saturation leaves behind is not read
        as a wrong mass once the motors are back in range."""
        if not self._enabled:
            return False
        # Augmented error: e = e_a + e_k, where e_k is what the reference model's error
        # does under the known feed-forward shortfall alone (de_k/dt = gap - k e_k); the
        # regressor of m^ gains k_v e_k so the cross terms cancel exactly (CONTROL.md).
        e_kv, e_kw = self._e_kv, self._e_kw
        e_v = self._e_v - e_kv
        e_w = self._e_w - e_kw
        phi_v = self._dv_d + self._k_v * e_kv
        phi_w = self._dw_d + self._k_w * e_kw
        gap_v = self._ff_gap_v
        gap_w = self._ff_gap_w
        if scale < 1.0:  # the force and moment the motors could not give, as accelerations
            short = 1.0 - scale
            gap_v += short * self._force / self.m_hat
            gap_w += short * self._moment / self.i_hat
        self._e_kv = e_kv + dt_s * (gap_v - self._k_v * e_kv)
        self._e_kw = e_kw + dt_s * (gap_w - self._k_w * e_kw)
        # Excitation: exponentially weighted mean square of the regressors.
        k = dt_s * self._ex_k_per_s
        k = k if k < 1.0 else 1.0
        self._ex_v += (phi_v * phi_v - self._ex_v) * k
        self._ex_w += (phi_w * phi_w - self._ex_w) * k
        if frozen:
            self.learning_mass = self.learning_inertia = False
            return False
        learn_m = self.learning_mass = self._ex_v >= self._ex_v_min
        learn_i = self.learning_inertia = self._ex_w >= self._ex_w_min
        # Projection onto the box: clipping the Euler step is the discrete projection operator.
        if learn_m:
            m = self.m_hat + self._g_m * phi_v * e_v * dt_s
            self.m_hat = min(max(m, self._m_min), self._m_max)
        if learn_i:
            i = self.i_hat + self._g_i * phi_w * e_w * dt_s
            self.i_hat = min(max(i, self._i_min), self._i_max)
        cv = self.cv_hat + self._g_cv * self._v_d * e_v * dt_s
        cw = self.cw_hat + self._g_cw * self._w_d * e_w * dt_s
        dv = self.dv_hat + self._g_dv * e_v * dt_s
        dw = self.dw_hat + self._g_dw * e_w * dt_s
        self.cv_hat = min(max(cv, 0.0), self._cv_max)
        self.cw_hat = min(max(cw, 0.0), self._cw_max)
        self.dv_hat = min(max(dv, -self._dv_max), self._dv_max)
        self.dw_hat = min(max(dw, -self._dw_max), self._dw_max)
        return True
