"""Motor block, eqs. (21)-(27): wheel torque -> current -> clamps -> duty -> PWMVAL word.

Per wheel (motor-shaft torque tau_m = tau_wheel / (gear_ratio * efficiency))::

    I = k_i tau_m                          (21)-(22)
    V = R I (+ k_e omega_m if compensated) (24)-(25), (25) generalised with back-EMF
    duty = V / V_supply                    (26)-(27): with compensation off and R = V/I_MAX
                                            this is DC[%] = k_ap k_i tau, k_ap = 100/I_MAX

Saturation (hard invariants, checked by property tests): the commanded current obeys
|I| <= I_MAX, the duty |duty| <= 1 and the electrical input power |V I| <= P_MAX. Both wheels'
currents are scaled by ONE common factor s in [0, 1] (the largest that satisfies all three
bounds on both wheels), so the torque ratio -- and hence the commanded turn -- is kept.

Fail safe: a non-finite torque or speed on either wheel yields zero duty and zero PWM words
on BOTH wheels and the ``fault`` flag; so does a back-EMF larger than the supply (the bridge
cannot hold any current bound then; duty 0 draws no supply power).

PWM word (HOSTMOT-4 signed mode): duty in [-1, 1] maps linearly to the signed word
``round(duty * full_scale)`` with full scale 32767 as LinuxCNC's hal_m5i20 writes it; the
card outputs the top 10 magnitude bits plus a direction bit, so the effective resolution is
1/1023 of full scale. How a word is laid out in the PWMVAL register (16-bit two's
complement) is the card's business: :func:`racbotd.fpga.hostmot4.pwm_word_to_register`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

if TYPE_CHECKING:  # pydantic models at type-check time only: the control loop's
    # process never imports pydantic (it gets the validated values as plain attributes)
    from racbotd.config import DrivetrainConfig, MotorConfig


__all__ = [
    "MotorCommand",
    "TorqueToDuty",
    "duty_to_pwm_word",
    "paper_duty_percent",
]

_WORD_MAX = (1 << 15) - 1
_ROUNDOFF = 1e-12  # relative margin so a clamped value never exceeds its bound by an ulp
_sqrt = math.sqrt
_isfinite = math.isfinite


def paper_duty_percent(motor_torque_nm: float, k_i: float, i_max_a: float) -> float:
    """Eq. (27) as printed, without any clamp: DC[%] = k_ap * k_i * tau, k_ap = 100 / I_MAX."""
    return (100.0 / i_max_a) * k_i * motor_torque_nm


def duty_to_pwm_word(duty: float, full_scale: int = _WORD_MAX) -> int:
    """Signed PWMVAL word for a duty in [-1, 1] (clamped; NaN gives 0)."""
    if duty != duty:  # NaN
        return 0
    if duty > 1.0:
        duty = 1.0
    elif duty < -1.0:
        duty = -1.0
    return round(duty * full_scale)


class MotorCommand(NamedTuple):
    """One tick of the motor block, left first."""

    current_left_a: float
    current_right_a: float
    duty_left: float
    duty_right: float
    word_left: int
    word_right: int
    scale: float  # common factor applied to both currents
    saturated: bool
    fault: bool


_ZERO_FAULT = MotorCommand(0.0, 0.0, 0.0, 0.0, 0, 0, 0.0, True, True)


class TorqueToDuty:
    """Torque -> current -> (I_MAX, V, P_MAX) clamp -> duty -> PWM word, for both wheels.

    Named for what it computes: a map from the two wheel torques to the two duties (and
    their signed PWM words), through the motor's electrical model run backwards. It is not
    a driver (it touches no register: :class:`racbotd.fpga.hostmot4.Hostmot4Driver` writes
    the words) and not a motor model in the simulator's sense (``sim.plant`` integrates the
    motor forward in time). The name says the direction: torque in, duty out.
    """

    __slots__ = (
        "_comp",
        "_fs",
        "_gear",
        "_i_max",
        "_k_e",
        "_k_i",
        "_n",
        "_p_max",
        "_r",
        "_v_s",
    )

    def __init__(self, motor: MotorConfig, drivetrain: DrivetrainConfig) -> None:
        self._k_i = motor.current_per_torque_a_per_nm
        self._i_max = motor.max_current_a
        self._v_s = motor.supply_voltage_v
        self._p_max = motor.max_power_w
        self._r = motor.resistance_ohm
        self._k_e = motor.back_emf_v_per_radps
        self._comp = motor.back_emf_compensation
        self._fs = motor.pwm_full_scale_count
        self._gear = drivetrain.gear_ratio * drivetrain.gear_efficiency  # torque ratio
        self._n = drivetrain.gear_ratio  # speed ratio

    def command(
        self,
        torque_left_nm: float,
        torque_right_nm: float,
        wheel_omega_left_radps: float = 0.0,
        wheel_omega_right_radps: float = 0.0,
    ) -> MotorCommand:
        """Saturated currents, duties and PWM words for the two wheel torques.

        ``wheel_omega_*`` (wheel angular speeds) are used only for back-EMF compensation.
        """
        k = self._k_i / self._gear
        i_l = k * torque_left_nm
        i_r = k * torque_right_nm
        if self._comp:
            ke_n = self._k_e * self._n  # back-EMF per wheel rad/s (motor turns N times faster)
            e_l = ke_n * wheel_omega_left_radps
            e_r = ke_n * wheel_omega_right_radps
        else:
            e_l = e_r = 0.0
        if not (_isfinite(i_l) and _isfinite(i_r) and _isfinite(e_l) and _isfinite(e_r)):
            return _ZERO_FAULT
        v_s = self._v_s
        if abs(e_l) > v_s or abs(e_r) > v_s:
            return _ZERO_FAULT
        s = min(self._max_scale(i_l, e_l), self._max_scale(i_r, e_r))
        saturated = s < 1.0
        if saturated:
            i_l *= s
            i_r *= s
        r = self._r
        d_l = (r * i_l + e_l) / v_s
        d_r = (r * i_r + e_r) / v_s
        fs = self._fs
        return MotorCommand(
            i_l,
            i_r,
            d_l,
            d_r,
            duty_to_pwm_word(d_l, fs),
            duty_to_pwm_word(d_r, fs),
            s,
            saturated,
            False,
        )

    def _max_scale(self, i: float, e: float) -> float:
        """Largest s in [0, 1] with |s i| <= I_MAX, |R s i + e| <= V, |(R s i + e) s i| <= P."""
        if i == 0.0:
            return 1.0
        s = 1.0
        ai = abs(i)
        if ai > self._i_max:  # clamp first, so that huge torques cannot overflow below
            s = self._i_max / ai
            i *= s
        ri = self._r * i
        a = ri * i
        if a == 0.0:  # |i| so small that R i^2 underflows: no voltage or power bound can bind
            return s
        t = 1.0  # further factor on the clamped current
        # Voltage: e + t*ri moves from e (|e| <= V) towards sign(ri)*V.
        target = self._v_s if ri > 0.0 else -self._v_s
        t_v = (target - e) / ri
        if t_v < t:
            t = t_v
        # Power f(t) = a t^2 + b t, a = R i^2 > 0, b = e i; first crossing of +P_MAX ...
        b = e * i
        p = self._p_max
        t_p = (-b + _sqrt(b * b + 4.0 * a * p)) / (2.0 * a)
        if t_p < t:
            t = t_p
        # ... or of -P_MAX while regenerating (b < 0), if the dip is that deep.
        disc = b * b - 4.0 * a * p
        if b < 0.0 and disc >= 0.0:
            t_n = (-b - _sqrt(disc)) / (2.0 * a)
            if t_n < t:
                t = t_n
        s *= t
        # Round-off guard: never exceed a bound by the last ulp.
        return s * (1.0 - _ROUNDOFF) if s < 1.0 else 1.0
