"""Dynamics calibration (issue 20): mass, yaw inertia and viscous frictions by least squares.

``racbotctl calibrate dynamics`` drives :func:`excitation_program` (the shell sends each move
once the robot rests at the previous target) and hands the flight recording of the run to
:func:`calibrate_dynamics`; both are pure (no I/O, no clock). The model is the daemon's own
(CONTROL.md, ``racbotd/control/adaptive.py``), per axis, with wheel forces F_i = tau_i / r_i::

    F = F_l + F_r          = m dv/dt + c_v v + F_c sgn(v) + F_0
    M = (b/2)(F_r - F_l)   = I dw/dt + c_w w + M_c sgn(w) + M_0

(F_c, M_c: Coulomb-like drag of brushes, bearings and castor; F_0, M_0: constant biases such
as a slope or a cable). m and I are what the daemon's model stands for: the body's plus the
wheels' and rotors' inertia seen at the rims.

Method, and why:

- *Motion from the counts, not from the speed tracker.* The wheel travels ``d_left_m`` /
  ``d_right_m`` are the exact counter deltas; their running sums are the wheel positions,
  low-passed by a zero-phase Butterworth filter (``sosfiltfilt``) and differentiated
  (central differences) once for v, w and twice for dv/dt, dw/dt. The
  alpha-beta tracker behind ``wheel_speed_*`` lags by up to ~20 ms under acceleration
  whenever the daemon's model is off (its known input is the model's acceleration), which
  biases the fit, the frictions most (c_w by -17 % on the lock-step runs of the tests);
  zero-phase filtering of the positions has no lag at all. (``speed_source="tracker"``
  fits the tracker's speeds instead, to measure that bias.)
- *The same filter on both sides.* Forces are low-passed by the very same filter, so the
  regression compares signals of identical phase and gain; since the filter is linear it
  commutes with differentiation and with the model, whose coefficients it leaves unchanged.
- *The force the motors gave, not the command.* The recorded duty is what reached the
  bridge; the current it drove is (duty V_s - k_e N u / r) / R with the wheel's own rim speed
  u, so the wheel torque is eta N k_t times that. Without back-EMF compensation (the paper's
  mapping, the default) the command differs from this by a speed-proportional force
  (~0.43 N/(m/s) on this robot, as large as c_v itself), which a fit on the commanded torque
  would read as friction. ``torque_source="command"`` fits the recorded torques instead.
  Not modelled: the HOSTMOT-4 keeps 10 of the word's magnitude bits and truncates, so the
  bridge sees |duty| half a step (0.05 %) less on average, ~1 mN per wheel against the
  motion, which reads as +0.08 % of m and I.
- *Timing.* The duty computed at tick k acts from t_k to t_(k+1), and the counts are read at
  the ticks, so the central second difference at t_k is the mean acceleration under the
  duties of ticks k-1 and k: the duty is averaged over those two ticks (a half-tick shift).
- *Missed ticks.* The loop misses about 1 % of its deadlines on the robot (DAEMON.md); the
  card holds the last PWM word meanwhile and the next counter delta covers both. Each
  stretch is put on a uniform grid of its own mean period: a slot holds the tick nearest
  it, a slot without one the duty of the tick before (zero-order hold), and the positions
  are interpolated at the slot times, so neither missed ticks nor late wake-ups break the
  filter's uniform sampling.
- *Exclusions.* Ticks that faulted, held their outputs, had the watchdog tripped or the
  step not run, and intervals beyond ``control.loop.max_tick_period_s`` (the step's own
  timing fault) split the run into stretches that are filtered separately, each without
  its first and last ``2 / cutoff`` seconds (the filter's transient); saturated or
  actuator-scaled ticks are left out of the fit (by default; the duty still tells the
  delivered force then, so ``exclude_saturated=False`` may use them); per axis, ticks below
  ``min_speed_mps`` or ``min_rate_radps`` (0.1 m/s, 1 rad/s) are left out: near rest the
  hold's creeping and static friction follow no viscous-plus-Coulomb law (with thresholds
  of 0.02 m/s and 0.2 rad/s instead, c_v came out 11 % high on the lock-step runs).
- *Uncertainty.* Each parameter's 1-sigma is the regression's: residual variance times
  (X^T X)^-1, with the residuals' correlation accounted for (Newey-West, Bartlett weights
  over ``4 / cutoff`` seconds): a filtered residual has only about 2 x cutoff independent
  values per second, not 1000, and the white-noise formula is about 7 times too small
  (tests: over noise seeds the errors scatter by 1.2 of this sigma, by 8 of the white one).
  It reflects noise and unmodelled variation in the data, not a systematic error of the
  motor constants the delivered force relies on (k_t, R, gear) or of the timing.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from scipy.signal import butter, sosfiltfilt

import protocol
from racbotd.calibration.errors import CalibrationError
from racbotd.calibration.report import json_ready, toml_fragment
from racbotd.control.conventions import wrap_angle
from racbotd.control.interfaces import StepMode
from racbotd.flight.format import Recording

if TYPE_CHECKING:
    from racbotd.config import ControlConfig, RacbotdConfig

__all__ = [
    "DEFAULT_TURNS_RAD",
    "AdaptiveCrossCheck",
    "CalibrationError",
    "DynamicsCalibration",
    "NominalDynamics",
    "calibrate_dynamics",
    "excitation_program",
]

DEFAULT_TURNS_RAD = (
    math.pi / 2,
    -math.pi / 2,
    -math.pi / 2,
    math.pi / 2,
    math.pi,
    -math.pi,
)
"""In-place heading changes of :func:`excitation_program`, each relative to the previous
target (they add up to zero: the robot ends at its start heading)."""

TorqueSource = Literal["delivered", "command"]
SpeedSource = Literal["counts", "tracker"]

_REQUIRED = (
    "time_s",
    "duty_left",
    "duty_right",
    "torque_left_nm",
    "torque_right_nm",
    "d_left_m",
    "d_right_m",
    "wheel_speed_left_mps",
    "wheel_speed_right_mps",
    "saturated",
    "actuator_scale",
    "fault",
    "mode",
    "mass_kg",
    "inertia_kgm2",
    "friction_linear_n_per_mps",
    "friction_angular_nm_per_radps",
    "bias_force_n",
    "bias_torque_nm",
)
"""Tick columns the estimate reads."""
_NOT_RUN = (StepMode.INIT, StepMode.FAULT)
"""Step modes whose tick commanded nothing the model describes."""


# --- the manoeuvres -------------------------------------------------------------------------
def excitation_program(
    start: tuple[float, float, float] = (0.0, 0.0, 0.0),
    *,
    line_length_m: float = 1.0,
    line_repeats: int = 2,
    turns_rad: Sequence[float] = DEFAULT_TURNS_RAD,
    first_seq: int = 0,
    stamp_s: float = 0.0,
) -> list[protocol.SetPoint]:
    """The moves of a dynamics calibration from ``start`` (x, y, heading), one after another.

    First ``line_repeats`` times forward ``line_length_m`` along the start heading and back
    (backwards, keeping the heading): the setPoint planner accelerates and brakes at its
    limits and cruises in between, which excites m against c_v. Then in-place turns at the
    start point by each of ``turns_rad`` in turn (setPoints to the same x, y with a new
    heading): the point law turns at the angular acceleration limit, exciting I against c_w.
    The robot ends where it started. ``seq`` counts up from ``first_seq``; ``stamp_s`` is
    the messages' stamp (the shell re-stamps at sending if it needs to).
    """
    if not line_length_m > 0.0 or not math.isfinite(line_length_m):
        raise CalibrationError(
            f"excitation program: line_length_m must be positive, got {line_length_m!r}"
        )
    if line_repeats < 0:
        raise CalibrationError(f"excitation program: line_repeats must be >= 0, got {line_repeats}")
    x0, y0, h0 = float(start[0]), float(start[1]), wrap_angle(float(start[2]))
    far = (x0 + line_length_m * math.cos(h0), y0 + line_length_m * math.sin(h0))
    targets: list[tuple[float, float, float]] = []
    for _ in range(line_repeats):
        targets += [(far[0], far[1], h0), (x0, y0, h0)]
    heading = h0
    for turn in turns_rad:
        heading += turn
        targets.append((x0, y0, wrap_angle(heading)))
    return [
        protocol.SetPoint(seq=first_seq + i, stamp_s=stamp_s, x_m=x, y_m=y, heading_rad=h)
        for i, (x, y, h) in enumerate(targets)
    ]


# --- the result -----------------------------------------------------------------------------
@dataclass(frozen=True)
class AdaptiveCrossCheck:
    """The daemon's adaptive estimates at the end of the run (last tick that ran the step)."""

    time_s: float
    mass_kg: float
    inertia_kgm2: float
    viscous_linear_n_per_mps: float
    viscous_angular_nm_per_radps: float
    bias_force_n: float
    bias_torque_nm: float


@dataclass(frozen=True)
class NominalDynamics:
    """The ``[control.dynamics]`` values the run was driven with (the model the adaptive
    layer started from)."""

    mass_kg: float
    inertia_kgm2: float
    viscous_linear_n_per_mps: float
    viscous_angular_nm_per_radps: float


@dataclass(frozen=True)
class DynamicsCalibration:
    """The least-squares dynamics and their 1-sigma uncertainties (see the module docstring).

    ``*_sigma_*`` are absolute 1-sigma; :meth:`relative_sigma` and :meth:`as_dict` give them
    relative. ``ticks_linear`` / ``ticks_angular`` are the ticks each axis's fit used,
    ``excited_linear`` / ``excited_angular`` those of them accelerating above the thresholds.
    """

    mass_kg: float
    mass_sigma_kg: float
    inertia_kgm2: float
    inertia_sigma_kgm2: float
    viscous_linear_n_per_mps: float
    viscous_linear_sigma_n_per_mps: float
    viscous_angular_nm_per_radps: float
    viscous_angular_sigma_nm_per_radps: float
    coulomb_force_n: float
    coulomb_force_sigma_n: float
    coulomb_torque_nm: float
    coulomb_torque_sigma_nm: float
    bias_force_n: float
    bias_force_sigma_n: float
    bias_torque_nm: float
    bias_torque_sigma_nm: float
    r2_linear: float
    r2_angular: float
    ticks_total: int
    ticks_linear: int
    ticks_angular: int
    excited_linear: int
    excited_angular: int
    ticks_saturated: int
    adaptive: AdaptiveCrossCheck
    configured: NominalDynamics
    cutoff_hz: float
    torque_source: str
    speed_source: str

    _PARAMETERS = (
        ("mass_kg", "mass_sigma_kg", "mass_kg"),
        ("inertia_kgm2", "inertia_sigma_kgm2", "inertia_kgm2"),
        (
            "viscous_linear_n_per_mps",
            "viscous_linear_sigma_n_per_mps",
            "viscous_linear_n_per_mps",
        ),
        (
            "viscous_angular_nm_per_radps",
            "viscous_angular_sigma_nm_per_radps",
            "viscous_angular_nm_per_radps",
        ),
        ("coulomb_force_n", "coulomb_force_sigma_n", None),
        ("coulomb_torque_nm", "coulomb_torque_sigma_nm", None),
        ("bias_force_n", "bias_force_sigma_n", "bias_force_n"),
        ("bias_torque_nm", "bias_torque_sigma_nm", "bias_torque_nm"),
    )
    """(value field, sigma field, the adaptive estimate's field or None)."""
    _CONFIGURED = (
        "mass_kg",
        "inertia_kgm2",
        "viscous_linear_n_per_mps",
        "viscous_angular_nm_per_radps",
    )
    """The parameters ``[control.dynamics]`` holds (compared relatively with the adaptive
    estimates; the biases near zero are compared as values only)."""

    def relative_sigma(self, name: str) -> float:
        """1-sigma of parameter ``name`` (a value field) over its value's magnitude."""
        for value, sigma, _ in self._PARAMETERS:
            if value == name:
                v = getattr(self, value)
                return abs(getattr(self, sigma) / v) if v else math.inf
        raise KeyError(name)

    def adaptive_difference(self, name: str) -> float:
        """(adaptive - least squares) / least squares for ``name``, one of the four
        configured parameters (mass_kg, inertia_kgm2, viscous_*)."""
        if name not in self._CONFIGURED:
            raise KeyError(name)
        v = getattr(self, name)
        return (getattr(self.adaptive, name) - v) / v if v else math.inf

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary: each parameter with value, sigma, relative sigma and (where the
        daemon adapts it) the adaptive estimate and its relative difference; fit quality and
        tick counts."""
        params: dict[str, dict[str, float | None]] = {}
        for value, sigma, adaptive in self._PARAMETERS:
            entry: dict[str, float | None] = {
                "value": json_ready(getattr(self, value)),
                "sigma": json_ready(getattr(self, sigma)),
                "relative_sigma": json_ready(self.relative_sigma(value)),
            }
            if adaptive is not None:
                entry["adaptive"] = json_ready(getattr(self.adaptive, adaptive))
            if value in self._CONFIGURED:
                entry["adaptive_relative_difference"] = json_ready(self.adaptive_difference(value))
                entry["configured"] = json_ready(getattr(self.configured, value))
            params[value] = entry
        return {
            "parameters": params,
            "fit": {
                "r2_linear": json_ready(self.r2_linear),
                "r2_angular": json_ready(self.r2_angular),
                "ticks_total": self.ticks_total,
                "ticks_linear": self.ticks_linear,
                "ticks_angular": self.ticks_angular,
                "excited_linear": self.excited_linear,
                "excited_angular": self.excited_angular,
                "ticks_saturated": self.ticks_saturated,
                "cutoff_hz": self.cutoff_hz,
                "torque_source": self.torque_source,
                "speed_source": self.speed_source,
            },
            "adaptive_time_s": json_ready(self.adaptive.time_s),
        }

    def summary_lines(self) -> list[str]:
        """The result for a person: each value with its 1-sigma, the configured value and the
        adaptive estimate at the end of the run, then the fit's quality."""

        def row(name: str, sigma_name: str, unit: str) -> str:
            value, sigma = getattr(self, name), getattr(self, sigma_name)
            rel = self.relative_sigma(name)
            configured, adaptive = getattr(self.configured, name), getattr(self.adaptive, name)
            return (
                f"{name:<29}{value:11.6g} {unit:<12} +/- {sigma:.2g} ({rel * 100:.3f} %)   "
                "configured "
                f"{configured:.6g} ({(value / configured - 1) * 100:+.1f} %)   adaptive "
                f"{adaptive:.6g} ({self.adaptive_difference(name) * 100:+.1f} %)"
            )

        return [
            f"dynamics calibration: least squares over {self.ticks_linear} linear and "
            f"{self.ticks_angular} angular ticks of {self.ticks_total} ({self.excited_linear} "
            f"and {self.excited_angular} accelerating; {self.ticks_saturated} saturated), "
            f"R^2 {self.r2_linear:.4f} and {self.r2_angular:.4f}",
            row("mass_kg", "mass_sigma_kg", "kg"),
            row("inertia_kgm2", "inertia_sigma_kgm2", "kg*m^2"),
            row("viscous_linear_n_per_mps", "viscous_linear_sigma_n_per_mps", "N/(m/s)"),
            row(
                "viscous_angular_nm_per_radps",
                "viscous_angular_sigma_nm_per_radps",
                "N*m/(rad/s)",
            ),
            f"Coulomb-like drag {self.coulomb_force_n:.4g} N +/- {self.coulomb_force_sigma_n:.2g},"
            f" {self.coulomb_torque_nm:.4g} N*m +/- {self.coulomb_torque_sigma_nm:.2g}; "
            f"constant bias {self.bias_force_n:+.3g} N, {self.bias_torque_nm:+.3g} N*m "
            f"(adaptive at the end: {self.adaptive.bias_force_n:+.3g} N, "
            f"{self.adaptive.bias_torque_nm:+.3g} N*m, which also stand for the Coulomb drag)",
        ]

    def toml_fragment(self) -> str:
        """A ``[control.dynamics]`` fragment with the four identified values (6 significant
        digits), commented with their uncertainty; a viscous friction fitted slightly
        negative (within 3 sigma of zero) is written as 0.0, the physical bound."""
        rows = [
            ("mass_kg", self.mass_kg, self.mass_sigma_kg, "kg"),
            ("inertia_kgm2", self.inertia_kgm2, self.inertia_sigma_kgm2, "kg*m^2"),
            (
                "viscous_linear_n_per_mps",
                self.viscous_linear_n_per_mps,
                self.viscous_linear_sigma_n_per_mps,
                "N/(m/s)",
            ),
            (
                "viscous_angular_nm_per_radps",
                self.viscous_angular_nm_per_radps,
                self.viscous_angular_sigma_nm_per_radps,
                "N*m/(rad/s)",
            ),
        ]
        written = []
        for key, value, sigma, unit in rows:
            note = f"{value:.6g} +- {sigma:.2g} {unit} (1 sigma)"
            if value < 0.0:
                note += ", fitted below 0: written as 0"
            written.append((key, max(value, 0.0), note))
        heading = (
            "racbotctl calibrate dynamics: least squares over "
            f"{self.ticks_linear} (linear) and {self.ticks_angular} (angular) ticks, "
            f"R^2 {self.r2_linear:.4f} and {self.r2_angular:.4f}"
        )
        return toml_fragment("control.dynamics", written, heading)


# --- the estimate ---------------------------------------------------------------------------
@dataclass(frozen=True)
class _Constants:
    """What converting duties to wheel forces needs, from the configuration."""

    wheelbase_m: float
    radius_left_m: float
    radius_right_m: float
    gear_ratio: float
    gear_efficiency: float
    torque_constant_nm_per_a: float
    resistance_ohm: float
    supply_voltage_v: float


def _constants(control: ControlConfig) -> _Constants:
    g, d, m = control.geometry, control.drivetrain, control.motor
    return _Constants(
        g.wheelbase_m,
        g.radius_left_m,
        g.radius_right_m,
        d.gear_ratio,
        d.gear_efficiency,
        m.back_emf_v_per_radps,
        m.resistance_ohm,
        m.supply_voltage_v,
    )


def _control_config(
    recording: Recording, config: ControlConfig | RacbotdConfig | None
) -> ControlConfig:
    """The control configuration to convert with: given, or the recording's own."""
    if config is not None:
        return getattr(config, "control", config)
    from racbotd.config import RacbotdConfig  # pydantic only here: the rest is numpy

    recorded = recording.header.get("config")
    if not isinstance(recorded, dict):
        raise CalibrationError(
            "dynamics calibration: the recording's header holds no configuration; pass the "
            "configuration the run used"
        )
    try:
        return RacbotdConfig.model_validate(recorded).control
    except ValueError as exc:
        raise CalibrationError(
            f"dynamics calibration: the recording's configuration does not validate ({exc}); "
            "pass the configuration the run used"
        ) from None


def calibrate_dynamics(
    recording: Recording,
    config: ControlConfig | RacbotdConfig | None = None,
    *,
    cutoff_hz: float = 10.0,
    torque_source: TorqueSource = "delivered",
    speed_source: SpeedSource = "counts",
    exclude_saturated: bool = True,
    min_speed_mps: float = 0.1,
    min_rate_radps: float = 1.0,
    excited_accel_mps2: float = 0.2,
    excited_angular_accel_radps2: float = 3.0,
    min_excited_ticks: int = 300,
    min_r2: float = 0.9,
) -> DynamicsCalibration:
    """Identify m, I, c_v, c_w (and the Coulomb-like and bias terms) from a run's ticks.

    ``config``: the configuration the run used (its geometry, gear and motor constants
    convert duties to forces and counts to motion, its ``loop.max_tick_period_s`` bounds
    the intervals bridged, its adaptive bounds decide what is plausible); None: the one in
    the recording's header.
    ``cutoff_hz``: the zero-phase low-pass on positions and forces. The thresholds decide
    which ticks count as moving (``min_speed_mps``, ``min_rate_radps``) and as excited
    (``excited_*``); each axis needs ``min_excited_ticks`` excited ticks. Raises
    :class:`CalibrationError` (what, where, why) for missing columns, too little excitation,
    a fit below ``min_r2`` or an implausible result (m or I not positive, a viscous friction
    clearly negative, a value outside the configuration's adaptive bounds).
    """
    if torque_source not in ("delivered", "command"):
        raise CalibrationError(f"dynamics calibration: unknown torque_source {torque_source!r}")
    if speed_source not in ("counts", "tracker"):
        raise CalibrationError(f"dynamics calibration: unknown speed_source {speed_source!r}")
    control = _control_config(recording, config)
    k = _constants(control)
    ticks = _columns(recording.ticks)
    n = len(ticks["time_s"])
    if not cutoff_hz > 0.0:
        raise CalibrationError(f"dynamics calibration: cutoff_hz must be positive, got {cutoff_hz}")
    usable, period_s = _usable(ticks)
    rate_hz = 1.0 / period_s
    if not cutoff_hz < 0.25 * rate_hz:
        raise CalibrationError(
            f"dynamics calibration: cutoff_hz {cutoff_hz:g} is too high for a "
            f"{rate_hz:.0f} Hz tick (at most a quarter of it)"
        )
    sos = butter(4, cutoff_hz, fs=rate_hz, output="sos")
    edge = math.ceil(2.0 * rate_hz / cutoff_hz)
    lags = math.ceil(4.0 * rate_hz / cutoff_hz)
    saturated = ticks["saturated"].astype(bool) | (ticks["actuator_scale"] < 1.0)
    lin = _AxisRows()
    ang = _AxisRows()
    t = ticks["time_s"]
    max_gap_s = control.loop.max_tick_period_s
    for lo, hi in _segments(usable, t, max_gap_s, (2 * edge + 8) * period_s):
        grid = _Grid.of(t, lo, hi, period_s)
        seg = _segment_signals(ticks, grid, lo, hi, sos, k, torque_source, speed_source)
        keep = np.zeros(len(grid.tick), dtype=bool)
        keep[edge : len(keep) - edge] = True
        if exclude_saturated:
            keep &= ~grid.hold(saturated)
        lin.add(
            seg["force_n"],
            seg["accel_mps2"],
            seg["v_mps"],
            _filtered_sign(seg["v_mps"], min_speed_mps, sos),
            keep & (np.abs(seg["v_mps"]) >= min_speed_mps),
            np.abs(seg["accel_mps2"]) >= excited_accel_mps2,
        )
        ang.add(
            seg["moment_nm"],
            seg["alpha_radps2"],
            seg["w_radps"],
            _filtered_sign(seg["w_radps"], min_rate_radps, sos),
            keep & (np.abs(seg["w_radps"]) >= min_rate_radps),
            np.abs(seg["alpha_radps2"]) >= excited_angular_accel_radps2,
        )
    where = f"{n} ticks, {int(np.count_nonzero(usable))} usable"
    lin.check("linear", "dv/dt", excited_accel_mps2, "m/s^2", min_excited_ticks, where)
    ang.check("angular", "dw/dt", excited_angular_accel_radps2, "rad/s^2", min_excited_ticks, where)
    fit_v = lin.fit(lags)
    fit_w = ang.fit(lags)
    (m, c_v, f_c, f_0), (m_s, c_v_s, f_c_s, f_0_s) = fit_v.theta, fit_v.sigma
    (i, c_w, m_c, m_0), (i_s, c_w_s, m_c_s, m_0_s) = fit_w.theta, fit_w.sigma
    result = DynamicsCalibration(
        mass_kg=m,
        mass_sigma_kg=m_s,
        inertia_kgm2=i,
        inertia_sigma_kgm2=i_s,
        viscous_linear_n_per_mps=c_v,
        viscous_linear_sigma_n_per_mps=c_v_s,
        viscous_angular_nm_per_radps=c_w,
        viscous_angular_sigma_nm_per_radps=c_w_s,
        coulomb_force_n=f_c,
        coulomb_force_sigma_n=f_c_s,
        coulomb_torque_nm=m_c,
        coulomb_torque_sigma_nm=m_c_s,
        bias_force_n=f_0,
        bias_force_sigma_n=f_0_s,
        bias_torque_nm=m_0,
        bias_torque_sigma_nm=m_0_s,
        r2_linear=fit_v.r2,
        r2_angular=fit_w.r2,
        ticks_total=n,
        ticks_linear=lin.count,
        ticks_angular=ang.count,
        excited_linear=lin.excited,
        excited_angular=ang.excited,
        ticks_saturated=int(np.count_nonzero(saturated & usable)),
        adaptive=_adaptive(ticks, usable),
        configured=NominalDynamics(
            control.dynamics.mass_kg,
            control.dynamics.inertia_kgm2,
            control.dynamics.viscous_linear_n_per_mps,
            control.dynamics.viscous_angular_nm_per_radps,
        ),
        cutoff_hz=float(cutoff_hz),
        torque_source=torque_source,
        speed_source=speed_source,
    )
    _check_plausible(result, control, min_r2)
    return result


def _columns(ticks: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The columns the estimate reads, as float arrays of one length."""
    missing = [name for name in _REQUIRED if name not in ticks]
    if missing:
        raise CalibrationError(
            f"dynamics calibration: the recording lacks the tick columns {', '.join(missing)} "
            "(a flight recording of racbotd's format version 2 has them all)"
        )
    out = {name: np.asarray(ticks[name], dtype=float) for name in _REQUIRED}
    for name in ("outputs_held", "watchdog_tripped", "status"):
        if name in ticks:
            out[name] = np.asarray(ticks[name], dtype=float)
    n = len(out["time_s"])
    bad = [name for name, col in out.items() if col.shape != (n,)]
    if bad:
        raise CalibrationError(
            f"dynamics calibration: tick columns {', '.join(bad)} are not one value per tick "
            f"({n} ticks)"
        )
    if n < 3:
        raise CalibrationError(f"dynamics calibration: the recording holds {n} ticks, no run")
    return out


def _usable(ticks: dict[str, np.ndarray]) -> tuple[np.ndarray, float]:
    """Which ticks ran the step (a mask) and the nominal tick period [s].

    A tick is unusable when it faulted, held the outputs, found the watchdog tripped, did
    not run the step (INIT, FAULT, status != 0) or has a non-finite input: what the motors
    did then is not what its duty says."""
    t = ticks["time_s"]
    finite = np.isfinite(t)
    for name in ("duty_left", "duty_right", "torque_left_nm", "torque_right_nm"):
        finite &= np.isfinite(ticks[name])
    finite &= np.isfinite(ticks["d_left_m"]) & np.isfinite(ticks["d_right_m"])
    dt = np.diff(t)
    good_dt = dt[np.isfinite(dt) & (dt > 0.0)]
    if good_dt.size == 0:
        raise CalibrationError("dynamics calibration: the tick times do not increase")
    mode = ticks["mode"]
    ran = ~np.isin(mode, [float(m) for m in _NOT_RUN]) & (ticks["fault"] == 0.0)
    for name in ("outputs_held", "watchdog_tripped", "status"):
        if name in ticks:
            ran &= ticks[name] == 0.0
    return finite & ran, float(np.median(good_dt))


def _segments(
    usable: np.ndarray, t: np.ndarray, max_gap_s: float, min_length_s: float
) -> list[tuple[int, int]]:
    """(start, end) tick ranges of usable ticks without an interval above ``max_gap_s`` (or
    one not increasing) inside, each spanning at least ``min_length_s``."""
    dt = np.diff(t)
    goes_on = np.zeros(len(t), dtype=bool)  # tick k continues the run of tick k - 1
    with np.errstate(invalid="ignore"):
        goes_on[1:] = usable[1:] & usable[:-1] & (dt > 0.0) & (dt <= max_gap_s)
    starts = np.flatnonzero(usable & ~goes_on)
    stops = np.flatnonzero(~goes_on)  # a run ends before the next tick that does not go on
    ends = np.append(stops, len(t))[np.searchsorted(stops, starts, side="right")]
    return [
        (int(a), int(b))
        for a, b in zip(starts, ends, strict=True)
        if t[b - 1] - t[a] >= min_length_s
    ]


@dataclass(frozen=True)
class _Grid:
    """A segment on a uniform time grid: slot j at t_0 + j T holds the tick nearest it.

    Missed ticks (the loop overran a deadline; about 1 % on the robot) leave slots without
    a tick: the card held the last PWM word then, so a slot's duty is that of the last tick
    at or before it, and the positions (exact counter sums at the tick times) are
    interpolated in time. Jittered tick times fall in their nearest slot."""

    tick: np.ndarray  # (slots,) index of the tick in force in each slot
    time_s: np.ndarray  # (slots,) t_0 + j T
    period_s: float

    @classmethod
    def of(cls, t: np.ndarray, lo: int, hi: int, nominal_s: float) -> _Grid:
        seg = t[lo:hi] - t[lo]
        slots = np.rint(seg / nominal_s)
        period = seg[-1] / slots[-1]  # the segment's own mean period (no drift)
        slots = np.rint(seg / period).astype(np.int64)
        grid = np.arange(int(slots[-1]) + 1)
        tick = lo + np.searchsorted(slots, grid, side="right") - 1
        return cls(tick, t[lo] + grid * period, float(period))

    def hold(self, column: np.ndarray) -> np.ndarray:
        """``column`` (one value per tick) as held over the slots (zero-order hold)."""
        return column[self.tick]

    def positions(self, t: np.ndarray, travel: np.ndarray, lo: int, hi: int) -> np.ndarray:
        """The running sum of ``travel`` over ticks [lo, hi), interpolated at the slots."""
        return np.interp(self.time_s, t[lo:hi], np.cumsum(travel[lo:hi]))


def _segment_signals(
    ticks: dict[str, np.ndarray],
    grid: _Grid,
    lo: int,
    hi: int,
    sos: np.ndarray,
    k: _Constants,
    torque_source: TorqueSource,
    speed_source: SpeedSource,
) -> dict[str, np.ndarray]:
    """The filtered motion and forces of ticks [lo, hi) (one usable stretch) on its grid."""
    t, dt = ticks["time_s"], grid.period_s
    if speed_source == "counts":
        p_l = sosfiltfilt(sos, grid.positions(t, ticks["d_left_m"], lo, hi))
        p_r = sosfiltfilt(sos, grid.positions(t, ticks["d_right_m"], lo, hi))
        u_l = np.gradient(p_l, dt)
        u_r = np.gradient(p_r, dt)
    else:  # "tracker"
        u_l = sosfiltfilt(
            sos, np.interp(grid.time_s, t[lo:hi], ticks["wheel_speed_left_mps"][lo:hi])
        )
        u_r = sosfiltfilt(
            sos, np.interp(grid.time_s, t[lo:hi], ticks["wheel_speed_right_mps"][lo:hi])
        )
    a_l = np.gradient(u_l, dt)
    a_r = np.gradient(u_r, dt)
    if torque_source == "delivered":
        # current = (duty V_s - k_e N omega_wheel) / R, wheel torque = eta N k_t current
        kt_n = k.gear_efficiency * k.gear_ratio * k.torque_constant_nm_per_a
        ke_n = k.torque_constant_nm_per_a * k.gear_ratio
        r_ohm, v_s = k.resistance_ohm, k.supply_voltage_v
        d_l = sosfiltfilt(sos, _previous_mean(grid.hold(ticks["duty_left"])))
        d_r = sosfiltfilt(sos, _previous_mean(grid.hold(ticks["duty_right"])))
        tau_l = kt_n * (d_l * v_s - ke_n * u_l / k.radius_left_m) / r_ohm
        tau_r = kt_n * (d_r * v_s - ke_n * u_r / k.radius_right_m) / r_ohm
    else:  # "command": the recorded torques (after the motor block's common scale)
        tau_l = sosfiltfilt(sos, _previous_mean(grid.hold(ticks["torque_left_nm"])))
        tau_r = sosfiltfilt(sos, _previous_mean(grid.hold(ticks["torque_right_nm"])))
    f_l = tau_l / k.radius_left_m
    f_r = tau_r / k.radius_right_m
    b = k.wheelbase_m
    return {
        "v_mps": 0.5 * (u_l + u_r),
        "w_radps": (u_r - u_l) / b,
        "accel_mps2": 0.5 * (a_l + a_r),
        "alpha_radps2": (a_r - a_l) / b,
        "force_n": f_l + f_r,
        "moment_nm": 0.5 * b * (f_r - f_l),
    }


def _previous_mean(x: np.ndarray) -> np.ndarray:
    """Mean of each tick's value and the previous one's (the first keeps its own): the
    input acting around a tick's central difference (module docstring, Timing)."""
    out = x.copy()
    out[1:] = 0.5 * (x[1:] + x[:-1])
    return out


def _filtered_sign(x: np.ndarray, scale: float, sos: np.ndarray) -> np.ndarray:
    """The low-passed sign of ``x`` (smoothed below a tenth of ``scale``): the Coulomb
    regressor, filtered like everything else."""
    eps = 0.1 * scale
    return sosfiltfilt(sos, x / np.sqrt(x * x + eps * eps))


@dataclass
class _Fit:
    """One axis's parameters (accel, speed, sign, 1 coefficients), their 1-sigma, R^2."""

    theta: tuple[float, ...]
    sigma: tuple[float, ...]
    r2: float


class _AxisRows:
    """One axis's regression rows, collected segment by segment: y = X theta, X = [accel,
    speed, sign, 1]."""

    def __init__(self) -> None:
        self._y: list[np.ndarray] = []
        self._x: list[np.ndarray] = []
        self._mask: list[np.ndarray] = []
        self.count = 0
        self.excited = 0

    def add(
        self,
        y: np.ndarray,
        accel: np.ndarray,
        speed: np.ndarray,
        sign: np.ndarray,
        mask: np.ndarray,
        excited: np.ndarray,
    ) -> None:
        self._y.append(y)
        self._x.append(np.column_stack((accel, speed, sign, np.ones_like(y))))
        self._mask.append(mask)
        self.count += int(np.count_nonzero(mask))
        self.excited += int(np.count_nonzero(mask & excited))

    def check(
        self, axis: str, what: str, threshold: float, unit: str, needed: int, where: str
    ) -> None:
        """CalibrationError unless the axis has enough excited ticks."""
        if self.count == 0:
            hint = (
                "no in-place turns in the run"
                if axis == "angular"
                else "no drives along a line in the run"
            )
            raise CalibrationError(
                f"dynamics calibration, {axis} axis: no {axis} excitation at all ({where}; "
                f"no moving tick outside the excluded ones): {hint}. Drive the whole "
                "excitation program (racbotctl calibrate dynamics) and record it"
            )
        if self.excited < needed:
            raise CalibrationError(
                f"dynamics calibration, {axis} axis: too few excited ticks: {self.excited} of "
                f"the {self.count} moving ticks have |{what}| >= {threshold:g} {unit}, "
                f"{needed} needed ({where}): the run does not accelerate enough to tell "
                "inertia from friction; drive the excitation program's moves (or longer ones)"
            )

    def fit(self, lags: int) -> _Fit:
        """Least squares and its Newey-West (HAC) 1-sigma, lags in ticks."""
        x = np.concatenate([xi[m] for xi, m in zip(self._x, self._mask, strict=True)])
        y = np.concatenate([yi[m] for yi, m in zip(self._y, self._mask, strict=True)])
        scale = np.sqrt(np.mean(x * x, axis=0))
        scale[scale == 0.0] = 1.0
        xs = x / scale
        theta_s, *_ = np.linalg.lstsq(xs, y, rcond=None)
        resid = y - xs @ theta_s
        ss_tot = float(np.sum((y - y.mean()) ** 2))
        r2 = 1.0 - float(resid @ resid) / ss_tot if ss_tot > 0.0 else math.nan
        # Meat of the sandwich over each segment's ticks in time order (excluded ticks
        # contribute zero), so lag k is k ticks.
        meat = np.zeros((x.shape[1], x.shape[1]))
        offset = 0
        for xi, m in zip(self._x, self._mask, strict=True):
            used = int(np.count_nonzero(m))
            xe = np.zeros(xi.shape)
            xe[m] = xs[offset : offset + used] * resid[offset : offset + used, None]
            offset += used
            meat += _long_run_covariance(xe, lags)
        bread = np.linalg.pinv(xs.T @ xs)
        cov = bread @ meat @ bread
        sigma = np.sqrt(np.maximum(np.diag(cov), 0.0)) / scale
        return _Fit(tuple(map(float, theta_s / scale)), tuple(map(float, sigma)), r2)


def _long_run_covariance(xe: np.ndarray, lags: int) -> np.ndarray:
    """Newey-West sum over lags 0..``lags`` (Bartlett weights) of the cross-products
    sum_t xe[t + k] xe[t]^T of the rows of ``xe`` (n, p), by FFT (all lags at once)."""
    n = len(xe)
    lags = min(lags, n - 1)
    size = 1 << (n + lags).bit_length()  # no circular wrap for lags up to ``lags``
    spectrum = np.fft.rfft(xe, size, axis=0)
    cross = np.fft.irfft(spectrum[:, :, None] * np.conj(spectrum[:, None, :]), size, axis=0)
    weights = 1.0 - np.arange(1, lags + 1) / (lags + 1.0)
    one_side = np.tensordot(weights, cross[1 : lags + 1], axes=1)
    return cross[0] + one_side + one_side.T


def _adaptive(ticks: dict[str, np.ndarray], usable: np.ndarray) -> AdaptiveCrossCheck:
    """The adaptive estimates of the last usable tick (NaN if there is none)."""
    idx = np.flatnonzero(usable & np.isfinite(ticks["mass_kg"]))
    if idx.size == 0:
        nan = math.nan
        return AdaptiveCrossCheck(nan, nan, nan, nan, nan, nan, nan)
    i = int(idx[-1])
    return AdaptiveCrossCheck(
        float(ticks["time_s"][i]),
        float(ticks["mass_kg"][i]),
        float(ticks["inertia_kgm2"][i]),
        float(ticks["friction_linear_n_per_mps"][i]),
        float(ticks["friction_angular_nm_per_radps"][i]),
        float(ticks["bias_force_n"][i]),
        float(ticks["bias_torque_nm"][i]),
    )


def _check_plausible(result: DynamicsCalibration, control: ControlConfig, min_r2: float) -> None:
    """CalibrationError for a result that cannot be the robot's or would not validate."""
    fits = (
        ("linear", result.r2_linear, result.ticks_linear),
        ("angular", result.r2_angular, result.ticks_angular),
    )
    for axis, r2, used in fits:
        if not r2 >= min_r2:
            raise CalibrationError(
                f"dynamics calibration, {axis} axis: the model explains only R^2 = {r2:.3f} "
                f"of the force variation over {used} ticks (at least {min_r2:g} needed): the "
                "run holds forces the model lacks (a collision, a pull, wheel slip, a wrong "
                "motor constant in the configuration); repeat the run on a free, level floor"
            )
    a = control.adaptive
    checks = (
        ("mass", result.mass_kg, result.mass_sigma_kg, "kg", a.mass_min_kg, a.mass_max_kg),
        (
            "inertia",
            result.inertia_kgm2,
            result.inertia_sigma_kgm2,
            "kg*m^2",
            a.inertia_min_kgm2,
            a.inertia_max_kgm2,
        ),
    )
    for name, value, sigma, unit, low, high in checks:
        if not value > 0.0:
            raise CalibrationError(
                f"dynamics calibration: implausible {name} {value:.4g} +- {sigma:.2g} {unit} "
                "(not positive): the forces do not follow the accelerations; check the "
                "recording (a wheel or motor wired backwards gives this) and repeat the run"
            )
        if not low < value < high:
            raise CalibrationError(
                f"dynamics calibration: {name} {value:.4g} +- {sigma:.2g} {unit} lies outside "
                f"control.adaptive's bounds ({low:g}, {high:g}) {unit}: the configuration "
                "would refuse it; check the run, or widen the bounds if the robot is that"
            )
    frictions = (
        (
            "viscous_linear_n_per_mps",
            result.viscous_linear_n_per_mps,
            result.viscous_linear_sigma_n_per_mps,
            "N/(m/s)",
            a.friction_linear_max_n_per_mps,
        ),
        (
            "viscous_angular_nm_per_radps",
            result.viscous_angular_nm_per_radps,
            result.viscous_angular_sigma_nm_per_radps,
            "N*m/(rad/s)",
            a.friction_angular_max_nm_per_radps,
        ),
    )
    for name, value, sigma, unit, high in frictions:
        if value < -3.0 * sigma:
            raise CalibrationError(
                f"dynamics calibration: implausible {name} {value:.4g} +- {sigma:.2g} {unit} "
                "(negative beyond 3 sigma: friction that pushes): check the motor constants "
                "in control.motor (k_i, R) against the motor, and repeat the run"
            )
        if value > high:
            raise CalibrationError(
                f"dynamics calibration: {name} {value:.4g} +- {sigma:.2g} {unit} exceeds "
                f"control.adaptive's bound {high:g} {unit}: the configuration would refuse it"
            )
