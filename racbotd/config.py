"""Typed configuration of the control core: every physical parameter and gain, once.

Each field names its unit and its source (paper equation, datasheet, or an assumption with
its reason). The models are frozen and reject unknown keys, so a typo in the daemon's TOML
file fails loudly at start-up instead of silently using a default. Importing this module has
no side effects; the daemon composes :class:`ControlConfig` into its own configuration.

The control core reads these values into plain attributes at construction: nothing here is
validated or looked up per control tick.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from protocol import DEFAULT_MAX_FRAME_BYTES, DEFAULT_MAX_WAYPOINTS, CodecLimits, parse_link_url
from protocol._messages import MAX_WAYPOINTS_HARD
from protocol._url import Scheme

__all__ = [
    "HOSTMOT4_WINDOW_MIN_BYTES",
    "AdaptiveConfig",
    "AuthConfig",
    "ControlConfig",
    "DrivetrainConfig",
    "DynamicsConfig",
    "EncoderConfig",
    "EstimatorConfig",
    "FoxgloveConfig",
    "FpgaConfig",
    "GatingConfig",
    "InitialPoseConfig",
    "KickerConfig",
    "KinematicControllerConfig",
    "LinksConfig",
    "LoopConfig",
    "MotionConfig",
    "MotorConfig",
    "OdometryCalibrationConfig",
    "OdometryNoiseConfig",
    "PointStabilisationConfig",
    "ProtocolConfig",
    "RacbotdConfig",
    "RecorderConfig",
    "RobotConfig",
    "RobotGeometryConfig",
    "SafetyConfig",
    "SchedulerConfig",
    "SimBackendConfig",
    "TelemetryConfig",
    "VisionClockConfig",
    "VisionNoiseConfig",
    "WiringFault",
    "wheel_radii",
]


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


def wheel_radii(model: BaseModel) -> tuple[float, float]:
    """(left, right) radius [m] of a model with ``wheel_radius_m`` and the optional per-wheel
    ``wheel_radius_left_m`` / ``wheel_radius_right_m`` (unset: the common one): the rule of
    the controller's geometry and of the simulated plant's drivetrain alike."""
    common = model.wheel_radius_m  # type: ignore[attr-defined]
    left = model.wheel_radius_left_m  # type: ignore[attr-defined]
    right = model.wheel_radius_right_m  # type: ignore[attr-defined]
    return (common if left is None else left, common if right is None else right)


class RobotGeometryConfig(_Frozen):
    """Wheel radius and track width of the differential base."""

    wheel_radius_m: float = Field(
        0.03,
        gt=0.0,
        description="Drive-wheel radius [m]. Source: assumption: 60 mm wheels, usual for a "
        "small-size soccer robot; the paper does not give it. Measure on the robot.",
    )
    wheelbase_m: float = Field(
        0.15,
        gt=0.0,
        description="Distance b between the two wheel contact points [m]. Source: assumption: "
        "robot of about 180 mm diameter; eqs. (29)-(31) use it. Calibrated: `racbotctl "
        "calibrate odometry` (the effective wheelbase).",
    )
    wheel_radius_left_m: float | None = Field(
        None,
        gt=0.0,
        description="Left wheel's own radius [m], with wheel_radius_right_m (both or "
        "neither): the odometry then converts each wheel's counts with its own radius, and "
        "the dynamics use their mean; unset: both wheels are wheel_radius_m. Source: `racbotctl "
        "calibrate odometry` (UMBmark squares under vision).",
    )
    wheel_radius_right_m: float | None = Field(
        None, gt=0.0, description="Right wheel's own radius [m] (see wheel_radius_left_m)."
    )

    @model_validator(mode="after")
    def _both_radii(self) -> RobotGeometryConfig:
        if (self.wheel_radius_left_m is None) != (self.wheel_radius_right_m is None):
            raise ValueError(
                "control.geometry: set both wheel_radius_left_m and wheel_radius_right_m "
                "(a calibration measures the pair), or neither"
            )
        return self

    @property
    def radius_left_m(self) -> float:
        """The left wheel's radius in use [m]."""
        return wheel_radii(self)[0]

    @property
    def radius_right_m(self) -> float:
        """The right wheel's radius in use [m]."""
        return wheel_radii(self)[1]

    @property
    def mean_radius_m(self) -> float:
        """The radius the dynamics use: the mean of the two wheels' [m]."""
        return 0.5 * (self.radius_left_m + self.radius_right_m)


class DrivetrainConfig(_Frozen):
    """Gearbox between motor shaft and wheel."""

    gear_ratio: float = Field(
        3.71,
        gt=0.0,
        description="Motor revolutions per wheel revolution [-]. Source: paper III.F (1:3.71).",
    )
    gear_efficiency: float = Field(
        1.0,
        gt=0.0,
        le=1.0,
        description="Gearbox torque efficiency [-]: wheel torque = efficiency * ratio * motor "
        "torque. Source: assumption: ideal gearbox, as the paper implicitly assumes.",
    )


class EncoderConfig(_Frozen):
    """Quadrature counters of the HOSTMOT-4 card and the wheel-speed tracking filter."""

    counts_per_motor_rev: int = Field(
        2048,
        gt=0,
        description="Counter counts per motor revolution [counts/rev]. Source: paper III.F "
        "(512-line encoder read in quadrature, 4 * 512).",
    )
    counter_bits: int = Field(
        32,
        ge=8,
        le=64,
        description="Width of the hardware counter [bit]; counts wrap modulo 2**bits. "
        "Source: HOSTMOT-4 register map (Counter0..3 are 32 bit).",
    )
    speed_filter_time_constant_s: float = Field(
        0.01,
        gt=0.0,
        description="Time constant of the fading-memory alpha-beta tracker on each wheel "
        "angle [s]; theta = exp(-dt / tau). Source: assumption: 10 ms keeps the velocity-loop "
        "lag small against its 50 ms time constant while averaging ~20 ticks of quantisation.",
    )
    max_wheel_speed_mps: float = Field(
        10.0,
        gt=0.0,
        le=1000.0,
        description="Plausibility bound on a wheel's rim speed between two counter reads "
        "[m/s]: a read implying more (a counter glitch, a bad bus read) is rejected, the "
        "wheel's travel over that tick is taken from its speed tracker instead, and it is "
        "counted (Status `encoder_glitches`). Source: about twice the motor's no-load rim "
        "speed (12 V / k_e through the 3.71 gear at r = 30 mm: 4.7 m/s), so no real motion "
        "is ever rejected; 1 ms at 10 m/s is ~400 counts, a glitch of 2^20 counts is 26 m.",
    )


class MotorConfig(_Frozen):
    """DC motor, H-bridge and PWM register scaling, eqs. (21)-(27)."""

    current_per_torque_a_per_nm: float = Field(
        48.7,
        gt=0.0,
        description="k_i, motor current per motor-shaft torque [A/(N*m)]; the motor's torque "
        "and back-EMF constant is k_t = k_e = 1 / k_i (SI). Source: paper eq. (21) gives "
        "k_i = 0.487 without a unit; read as A/(N*cm) (= 48.7 A/(N*m), k_t = 20.5 mN*m/A) it "
        "describes a 12 V motor of the right class. Read as A/(N*m) it would mean "
        "k_e = 2.05 V/(rad/s): such a motor stalls at 5.9 rad/s on 12 V and the robot could "
        "not reach the paper's 0.3 m/s. See CONTROL.md.",
    )
    max_current_a: float = Field(
        0.4,
        gt=0.0,
        description="I_MAX, commanded current clamp [A]. Source: paper eq. (23) (datasheet "
        "0.35 A ideal, 0.57 A maximum; 0.4 A chosen).",
    )
    supply_voltage_v: float = Field(
        12.0,
        gt=0.0,
        description="H-bridge supply voltage, the voltage at 100 % duty [V]. Source: paper "
        "eq. (23)-(24).",
    )
    max_power_w: float = Field(
        4.8,
        gt=0.0,
        description="P_MAX, clamp on electrical input power |V*I| per motor [W]. Source: "
        "paper eq. (23) (12 V * 0.4 A).",
    )
    resistance_ohm: float = Field(
        30.0,
        gt=0.0,
        description="Armature resistance R [ohm]. Source: assumption: the value implied by "
        "eq. (25) (12 V drives 0.4 A, i.e. R = 12 / 0.4), so that eq. (26) k_ap = 100 * R / V "
        "reproduces the paper's 250 %/A. Measure on the motor.",
    )
    back_emf_compensation: bool = Field(
        False,
        description="Apply V = R*I + k_e*omega (k_e = 1 / k_i) instead of the paper's "
        "V = R*I [-]. Source: CONTROL.md on eq. (25). Off reproduces the paper exactly.",
    )
    pwm_full_scale_count: int = Field(
        32767,
        gt=0,
        le=32767,
        description="PWMVAL word for 100 % duty in HOSTMOT-4 signed mode [count]. Source: "
        "LinuxCNC hal_m5i20 (M5I20_DAC_SCALE_MULTIPLY = 32767 for full scale, 16 bit "
        "two's complement; the card keeps the top 10 magnitude bits).",
    )

    @property
    def back_emf_v_per_radps(self) -> float:
        """k_e = k_t = 1 / k_i at the motor shaft [V/(rad/s)]: one physical constant in SI."""
        return 1.0 / self.current_per_torque_a_per_nm


class KinematicControllerConfig(_Frozen):
    """Kanayama tracking law (15)-(16) and the velocity/acceleration envelope."""

    k_x_per_s: float = Field(
        4.0,
        gt=0.0,
        description="K_x of eq. (15) [1/s]. Source: assumption: longitudinal error time "
        "constant 0.25 s, well below the 20 /s velocity loop.",
    )
    k_y_per_m2: float = Field(
        40.0,
        gt=0.0,
        description="K_y of eq. (16) [1/m^2]. Source: assumption: lateral natural frequency "
        "v_r*sqrt(K_y) = 1.9 rad/s at 0.3 m/s.",
    )
    k_h: float = Field(
        4.0,
        gt=0.0,
        description="K_h of eq. (16): [1/s] in the printed form, [1/m] when "
        "heading_term_scaled_by_vr. Source: assumption: critical damping "
        "K_h = 2*v_r*sqrt(K_y) at v_r = 0.3 m/s (printed form).",
    )
    heading_term_scaled_by_vr: bool = Field(
        False,
        description="Use Kanayama's w = w_r + v_r*(K_y*y_e + K_h*sin h_e) instead of the "
        "printed (16) w = w_r + K_y*v_r*y_e + K_h*sin h_e [-]. Source: Kanayama 1990 vs. paper.",
    )
    max_speed_mps: float = Field(
        1.0, gt=0.0, description="|v| limit [m/s]. Source: assumption: small-size robot."
    )
    max_angular_speed_radps: float = Field(
        8.0, gt=0.0, description="|w| limit [rad/s]. Source: assumption: small-size robot."
    )
    max_wheel_speed_mps: float = Field(
        1.2,
        gt=0.0,
        description="|wheel rim speed| limit [m/s]. Source: assumption: about 2/3 of the "
        "12 V no-load speed with the assumed k_e and wheel radius.",
    )
    max_accel_mps2: float = Field(
        1.0,
        gt=0.0,
        description="|dv/dt| limit [m/s^2]. Source: actuator limit: at I_MAX each wheel "
        "pushes I_MAX / k_i * gear / r = 1.0 N, so 2.0 N accelerate 1.5 kg at 1.35 m/s^2; "
        "1.0 leaves a quarter of the current for friction and the velocity loop.",
    )
    max_angular_accel_radps2: float = Field(
        15.0,
        gt=0.0,
        description="|dw/dt| limit [rad/s^2]. Source: actuator limit: +-1.0 N at the wheels "
        "give (b/2) * 2.0 N = 0.15 N*m, i.e. 25 rad/s^2 on 0.006 kg*m^2; 15 keeps the same "
        "margin.",
    )


class PointStabilisationConfig(_Frozen):
    """Aicardi et al. (1995) polar point-stabilisation law for setPoint."""

    gamma_per_s: float = Field(
        1.5,
        gt=0.0,
        description="gamma, v = gamma * rho * cos(alpha) [1/s]. Source: assumption "
        "(Aicardi et al. use 3 /s for a slower vehicle).",
    )
    k_alpha_per_s: float = Field(
        4.0,
        gt=0.0,
        description="k, bearing gain of w [1/s]. Source: assumption (Aicardi et al.: 6 /s).",
    )
    k_theta: float = Field(
        1.5,
        gt=0.0,
        description="h, weight of the final-heading error [-]. Source: assumption "
        "(Aicardi et al.: 1).",
    )
    arrive_radius_m: float = Field(
        0.005,
        gt=0.0,
        description="Distance below which the polar law hands over to the hold (position "
        "along the heading, heading, both with integral action) [m]. Source: assumption: "
        "half the < 1 cm goal, a few sigma of the fused estimate's noise.",
    )
    arrive_lateral_m: float = Field(
        0.001,
        gt=0.0,
        description="Largest sideways offset of the goal (across the heading) at which the "
        "polar law hands over to the hold [m]: the hold corrects only along the heading, so "
        "the offset across it stays as the final error. Source: design choice: half the "
        "2 mm goal, a few sigma of the fused estimate's noise at rest.",
    )
    backoff_distance_m: float = Field(
        0.04,
        gt=0.0,
        description="A goal reached more than arrive_lateral_m to the side is approached "
        "again from this far behind it along its heading [m] (goals with a heading only). "
        "Source: design choice (CONTROL.md): the polar law then meets the goal almost "
        "straight ahead, and the heading swings by about offset / distance, 0.05 rad for "
        "2 mm.",
    )
    leave_radius_m: float = Field(
        0.02,
        gt=0.0,
        description="Distance above which a reached point is approached again [m] "
        "(hysteresis against chattering). Source: assumption.",
    )
    align_gain_per_s: float = Field(
        4.0,
        gt=0.0,
        description="k_a, heading gain at the goal, w = k_a * heading error [1/s]. Source: "
        "assumption: a quarter second time constant, 5x below the velocity loop.",
    )
    hold_gain_per_s: float = Field(
        3.0,
        gt=0.0,
        description="k_p, position gain at the goal, v = k_p * (the goal's distance along the "
        "heading) [1/s]: the robot holds the point against a pull or a push instead of "
        "stopping its command. Source: assumption: a third of a second time constant, well "
        "below the 20 /s velocity loop.",
    )
    hold_integral_gain_per_s2: float = Field(
        2.25,
        ge=0.0,
        description="k_i, integral gain of the position hold, v += k_i * integral of that "
        "distance [1/s^2]. Source: design choice: k_p^2 / 4, the critically damped PI on "
        "the position (CONTROL.md); without it a constant pull leaves the robot off the goal.",
    )
    hold_integral_max_mps: float = Field(
        0.05,
        gt=0.0,
        description="Clamp of the hold's integral term [m/s] (anti-windup). Source: "
        "assumption: 0.05 m/s balances a pull of m k_v * 0.05 = 1.5 N on the default robot, "
        "more than the motors hold.",
    )
    align_integral_gain_per_s2: float = Field(
        4.0,
        ge=0.0,
        description="k_ia, integral gain of the heading hold [1/s^2]. Source: design choice: "
        "k_a^2 / 4 (critically damped PI).",
    )
    align_integral_max_radps: float = Field(
        0.5,
        gt=0.0,
        description="Clamp of the heading hold's integral term [rad/s] (anti-windup). Source: "
        "assumption: balances I k_w * 0.5 = 0.06 N*m on the default robot, about the yaw "
        "torque the wheels produce at I_MAX.",
    )
    heading_tolerance_rad: float = Field(
        0.02, gt=0.0, description="Heading error counted as reached [rad]. Source: assumption."
    )
    heading_leave_tolerance_rad: float = Field(
        0.06,
        gt=0.0,
        description="Heading error that re-activates alignment once arrived [rad] "
        "(hysteresis). Source: assumption.",
    )

    @model_validator(mode="after")
    def _hysteresis(self) -> PointStabilisationConfig:
        if not self.leave_radius_m > self.arrive_radius_m:
            raise ValueError("leave_radius_m must exceed arrive_radius_m (hysteresis)")
        if not self.heading_leave_tolerance_rad > self.heading_tolerance_rad:
            raise ValueError("heading_leave_tolerance_rad must exceed heading_tolerance_rad")
        return self


class DynamicsConfig(_Frozen):
    """Nominal rigid-body model (7)-(9) and the reference model of the velocity loop."""

    mass_kg: float = Field(
        1.5,
        gt=0.0,
        description="Nominal robot mass m [kg]. Source: assumption: small-size robot; the "
        "adaptive layer corrects it.",
    )
    inertia_kgm2: float = Field(
        0.006,
        gt=0.0,
        description="Nominal yaw inertia I about the axle midpoint [kg*m^2]. Source: "
        "assumption: uniform disc of 0.09 m radius, m*r^2/2.",
    )
    viscous_linear_n_per_mps: float = Field(
        0.5,
        ge=0.0,
        description="Nominal viscous friction on v [N/(m/s)]. Source: assumption.",
    )
    viscous_angular_nm_per_radps: float = Field(
        0.005,
        ge=0.0,
        description="Nominal viscous friction on w [N*m/(rad/s)]. Source: assumption.",
    )
    velocity_gain_per_s: float = Field(
        20.0,
        gt=0.0,
        description="k_v, pole of the linear-velocity reference model de/dt = -k_v e [1/s]. "
        "Source: assumption: 5x faster than K_x.",
    )
    angular_velocity_gain_per_s: float = Field(
        20.0,
        gt=0.0,
        description="k_w, pole of the angular-velocity reference model [1/s]. Source: assumption.",
    )
    feedforward_time_constant_s: float = Field(
        0.02,
        ge=0.0,
        le=0.2,
        description="Low-pass time constant of the feed-forward accelerations dv_d/dt, dw_d/dt "
        "(the backward difference of the rate-limited command) [s]; 0 = unfiltered, as in the "
        "paper. Source: design choice (CONTROL.md): unfiltered, a camera correction's step in "
        "the kinematic command makes a one-tick derivative at the acceleration limit and the "
        "PWM jumps by over half of full scale; 20 ms spreads it over 20 ticks and delays a "
        "real ramp's feed-forward by 20 ms.",
    )


class AdaptiveConfig(_Frozen):
    """Lyapunov MRAC adaptation rates, excitation gate and projection bounds (replaces eqs.
    (17)-(20); CONTROL.md derives the law)."""

    enabled: bool = Field(True, description="Adapt the estimates [-]. Off = fixed nominal model.")
    rate_mass: float = Field(
        300.0,
        ge=0.0,
        description="gamma_m in dm/dt = gamma_m * phi_v * e_v, phi_v the desired acceleration "
        "[kg*s^2/m^2]. Source: tuned in racbot-sim scenario model-error: m converges with a "
        "time constant of about m k_v / (gamma_m E[phi_v^2]), 1-2 s on its slalom.",
    )
    rate_inertia: float = Field(
        0.01,
        ge=0.0,
        description="gamma_I in dI/dt = gamma_I * phi_w * e_w, phi_w the desired angular "
        "acceleration [kg*m^2*s^2/rad^2]. Source: tuned in racbot-sim scenario model-error: "
        "about a 1 s time constant on its slalom; much faster rings with the slalom's turns "
        "and ends I high.",
    )
    rate_friction_linear: float = Field(
        5.0,
        ge=0.0,
        description="gamma_cv in dc_v/dt = gamma_cv * v_d * e_v [kg/m^2]. Source: assumption.",
    )
    rate_friction_angular: float = Field(
        0.005,
        ge=0.0,
        description="gamma_cw in dc_w/dt = gamma_cw * w_d * e_w [kg*m^2/rad^2]. Source: "
        "assumption.",
    )
    mass_min_kg: float = Field(0.5, gt=0.0, description="Projection lower bound on m [kg].")
    mass_max_kg: float = Field(5.0, gt=0.0, description="Projection upper bound on m [kg].")
    inertia_min_kgm2: float = Field(
        0.001, gt=0.0, description="Projection lower bound on I [kg*m^2]."
    )
    inertia_max_kgm2: float = Field(
        0.03, gt=0.0, description="Projection upper bound on I [kg*m^2]."
    )
    friction_linear_max_n_per_mps: float = Field(
        5.0, gt=0.0, description="Projection upper bound on c_v [N/(m/s)]; lower bound 0."
    )
    friction_angular_max_nm_per_radps: float = Field(
        0.05, gt=0.0, description="Projection upper bound on c_w [N*m/(rad/s)]; lower bound 0."
    )
    rate_bias_force: float = Field(
        50.0,
        ge=0.0,
        description="gamma_dv in dd_v/dt = gamma_dv * e_v, the adaptive bias force that "
        "stands for every slowly varying force the model lacks (Coulomb and castor drag, a "
        "cable, back-EMF shortfall) [N/m]. Source: tuned in racbot-sim scenario model-error "
        "and setpoint: 1 cm/s of persistent error builds 0.5 N/s, fast enough that a pull "
        "the bias has not learned yet does not bias m. 0 disables it.",
    )
    rate_bias_torque: float = Field(
        0.01,
        ge=0.0,
        description="gamma_dw in dd_w/dt = gamma_dw * e_w, the adaptive bias yaw torque "
        "[N*m*s/rad / s]. Source: tuned in racbot-sim scenario model-error: faster ones "
        "bias I on its slalom.",
    )
    bias_force_max_n: float = Field(
        1.0,
        gt=0.0,
        description="Projection bound |d_v| [N]. Source: half the 2 N the two wheels push at "
        "I_MAX, so the bias can never take all of the actuator.",
    )
    bias_torque_max_nm: float = Field(
        0.05,
        gt=0.0,
        description="Projection bound |d_w| [N*m]. Source: a third of the 0.15 N*m the wheels "
        "produce at I_MAX.",
    )

    excitation_window_s: float = Field(
        0.5,
        gt=0.0,
        description="Time constant of the exponentially weighted mean square of the desired "
        "accelerations that decides whether m and I are being learned [s]. Source: design "
        "choice (CONTROL.md): about one acceleration phase of a trajectory segment.",
    )
    excitation_accel_min_mps2: float = Field(
        0.05,
        ge=0.0,
        description="RMS desired acceleration dv_d/dt over the window below which m is not "
        "learned [m/s^2]. Source: design choice (CONTROL.md): about 5 % of the acceleration "
        "limit; below it the error on a 1.5 kg robot is under the speed estimate's noise.",
    )
    excitation_angular_accel_min_radps2: float = Field(
        0.75,
        ge=0.0,
        description="RMS desired angular acceleration dw_d/dt over the window below which I "
        "is not learned [rad/s^2]. Source: design choice: the same 5 % of its limit.",
    )

    @model_validator(mode="after")
    def _ordered(self) -> AdaptiveConfig:
        if not self.mass_min_kg < self.mass_max_kg:
            raise ValueError("mass_min_kg must be below mass_max_kg")
        if not self.inertia_min_kgm2 < self.inertia_max_kgm2:
            raise ValueError("inertia_min_kgm2 must be below inertia_max_kgm2")
        return self


class LoopConfig(_Frozen):
    """Timing sanity limits of the control step."""

    max_tick_period_s: float = Field(
        0.02,
        gt=0.0,
        description="A tick later than this after the previous one is a timing fault: zero "
        "PWM, no adaptation, filters re-initialised [s]. Source: assumption: 20 missed 1 kHz "
        "ticks.",
    )


class ControlConfig(_Frozen):
    """Everything the control core needs, composed from the groups above."""

    geometry: RobotGeometryConfig = Field(default_factory=RobotGeometryConfig)
    drivetrain: DrivetrainConfig = Field(default_factory=DrivetrainConfig)
    encoder: EncoderConfig = Field(default_factory=EncoderConfig)
    motor: MotorConfig = Field(default_factory=MotorConfig)
    kinematic: KinematicControllerConfig = Field(default_factory=KinematicControllerConfig)
    point: PointStabilisationConfig = Field(default_factory=PointStabilisationConfig)
    dynamics: DynamicsConfig = Field(default_factory=DynamicsConfig)
    adaptive: AdaptiveConfig = Field(default_factory=AdaptiveConfig)
    loop: LoopConfig = Field(default_factory=LoopConfig)

    @model_validator(mode="after")
    def _nominal_inside_bounds(self) -> ControlConfig:
        d, a = self.dynamics, self.adaptive
        if not a.mass_min_kg < d.mass_kg < a.mass_max_kg:
            raise ValueError("dynamics.mass_kg must lie strictly inside the adaptive bounds")
        if not a.inertia_min_kgm2 < d.inertia_kgm2 < a.inertia_max_kgm2:
            raise ValueError("dynamics.inertia_kgm2 must lie strictly inside the adaptive bounds")
        if not d.viscous_linear_n_per_mps <= a.friction_linear_max_n_per_mps:
            raise ValueError("dynamics.viscous_linear_n_per_mps exceeds its adaptive bound")
        if not d.viscous_angular_nm_per_radps <= a.friction_angular_max_nm_per_radps:
            raise ValueError("dynamics.viscous_angular_nm_per_radps exceeds its adaptive bound")
        return self


class OdometryNoiseConfig(_Frozen):
    """Process noise on the odometry inputs (dd, dh): variances grow with travel and turn.

    var(dd) = distance_var * |dd| + distance_floor * dt,
    var(dh) = heading_var_per_rad * |dh| + heading_var_per_m * |dd| + heading_floor * dt
    (random-walk model, Thrun et al. "Probabilistic Robotics" 5.4; the floors keep P growing
    when the robot is pushed while its wheels stand still).
    """

    distance_var_m2_per_m: float = Field(
        1e-4,
        ge=0.0,
        description="Variance of the travelled distance per metre travelled [m^2/m] (1 cm "
        "std after 1 m). Source: assumption: rubber wheels on carpet; calibrate on the field.",
    )
    heading_var_rad2_per_rad: float = Field(
        4e-4,
        ge=0.0,
        description="Variance of the heading change per radian turned [rad^2/rad] (2 % std "
        "after 1 rad). Source: assumption: wheel-base uncertainty and scrub in turns.",
    )
    heading_var_rad2_per_m: float = Field(
        1e-4,
        ge=0.0,
        description="Variance of the heading change per metre travelled [rad^2/m] (0.6 deg "
        "std after 1 m straight). Source: assumption: unequal wheel radii, carpet.",
    )
    distance_floor_m2_per_s: float = Field(
        1e-7,
        gt=0.0,
        description="Time-proportional floor on var(dd) [m^2/s] so P never stalls (0.3 mm "
        "after 1 s). Source: assumption.",
    )
    heading_floor_rad2_per_s: float = Field(
        1e-7,
        gt=0.0,
        description="Time-proportional floor on var(dh) [rad^2/s]. Source: assumption.",
    )


class VisionNoiseConfig(_Frozen):
    """Measurement noise R of one overhead-camera pose."""

    position_std_m: float = Field(
        0.003,
        gt=0.0,
        description="Std of x and y of a vision pose [m]. Source: assumption: overhead "
        "camera, typically 1-5 mm; measure it on the field.",
    )
    heading_std_rad: float = Field(
        0.0262,
        gt=0.0,
        description="Std of the vision heading [rad] (1.5 deg). Source: assumption: "
        "overhead camera, typically 1-2 deg; measure it on the field.",
    )
    min_confidence: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="Observations with a confidence below this are not used [-]; an "
        "observation without confidence counts as 1. Source: assumption: accept all.",
    )


class GatingConfig(_Frozen):
    """Mahalanobis outlier gate and relocation (a robot lifted and put down)."""

    probability: float = Field(
        0.999,
        gt=0.5,
        lt=1.0,
        description="Chi-square (3 dof) probability of the gate: a consistent frame is "
        "rejected with probability 1 - p [-]. 0.999 gives d^2 < 16.27. Source: assumption.",
    )
    relocation_frames: int = Field(
        5,
        ge=2,
        le=100,
        description="Consecutive rejected, mutually consistent frames that re-initialise the "
        "filter from vision [frames] (83 ms at 60 Hz). Source: assumption.",
    )
    relocation_radius_m: float = Field(
        0.1,
        gt=0.0,
        description="Rejected frames of one relocation lie within this distance of the "
        "newest one [m]. Source: assumption: 1 m/s over 5 frames at 60 Hz.",
    )
    relocation_heading_rad: float = Field(
        0.5,
        gt=0.0,
        description="... and within this heading of the newest one [rad]. Source: assumption.",
    )


class InitialPoseConfig(_Frozen):
    """A known start pose (e.g. the kick-off spot); without it the robot waits for vision."""

    x_m: float = Field(description="Start x in the field frame [m]. Source: field layout.")
    y_m: float = Field(description="Start y in the field frame [m]. Source: field layout.")
    heading_rad: float = Field(
        ge=-math.pi,
        le=math.pi,
        description="Start heading, CCW from +x [rad]. Source: field layout.",
    )
    position_std_m: float = Field(
        0.05,
        gt=0.0,
        description="Std of the start position [m]. Source: assumption: placed by hand.",
    )
    heading_std_rad: float = Field(
        0.1,
        gt=0.0,
        description="Std of the start heading [rad]. Source: assumption: placed by hand.",
    )


class VisionClockConfig(_Frozen):
    """Mapping of ``VisionFrame.capture_time_s`` (vision host clock) to the local clock."""

    mode: Literal["fixed", "estimate"] = Field(
        "fixed",
        description="'fixed': local = capture + offset_s (one host, or hosts synchronised by "
        "chrony/PTP). 'estimate': offset = min over a window of (receive - capture) - "
        "min_latency_s. Source: the protocol carries no clock exchange, only capture times; "
        "default 'fixed' because the embedded default's vision runs on this host (one "
        "CLOCK_MONOTONIC), and because a wrong fixed offset fails loudly (frames dropped, "
        "not localised) where 'estimate' with a wrong min_latency_s is silently biased by the "
        "difference (DAEMON.md, Links).",
    )
    offset_s: float = Field(
        0.0,
        description="Fixed offset local - vision clock [s] (mode 'fixed'). Source: assumption.",
    )
    min_latency_s: float = Field(
        0.02,
        ge=0.0,
        description="Latency of the least-delayed frame (exposure to reception) [s] (mode "
        "'estimate'). An error here is a bias of the mapped capture times. Source: "
        "assumption: ~1 camera frame of processing; measure once with synchronised clocks.",
    )
    window_frames: int = Field(
        120,
        ge=1,
        le=10000,
        description="Frames over which the minimum delay is taken [frames] (2 s at 60 Hz). "
        "Source: assumption.",
    )
    jump_threshold_s: float = Field(
        0.1,
        gt=0.0,
        description="A delay further than this from the current minimum is inconsistent "
        "[s]. Source: assumption: above the latency jitter.",
    )
    jump_confirm_frames: int = Field(
        5,
        ge=1,
        le=1000,
        description="Consecutive inconsistent delays that restart the estimate (a clock "
        "jump on either host) [frames]. Source: assumption.",
    )


class OdometryCalibrationConfig(_Frozen):
    """Online wheel-scale calibration (Larsen et al. 2000, the paper's ref. [4])."""

    enabled: bool = Field(
        False,
        description="Augment the state with multiplicative scales k_left, k_right of the wheel "
        "travels [-]. Source: design choice: off until the field shows it helps (ESTIMATION.md, "
        "auto-calibration).",
    )
    initial_scale_std: float = Field(
        0.05,
        gt=0.0,
        description="Prior std of each scale around 1 [-]. Source: assumption: tyres within "
        "5 % of the nominal radius.",
    )
    scale_random_walk_var_per_s: float = Field(
        1e-8,
        ge=0.0,
        description="Random-walk variance of each scale [1/s] (tyre wear, carpet). Source: "
        "assumption.",
    )


class EstimatorConfig(_Frozen):
    """EKF fusing odometry and vision (ESTIMATION.md): noise, latency history, gating."""

    prediction_interval_s: float = Field(
        0.02,
        gt=0.0,
        le=0.1,
        description="Odometry ticks are composed (exact SE(2) midpoint composition) into one "
        "EKF predict per interval [s]; the pose given to the controller adds the open "
        "interval exactly. Source: `racbot-sim bench`: 20 ms halves the replay of an 80 ms "
        "late frame against 10 ms (ESTIMATION.md), the tick's largest cost.",
    )
    history_s: float = Field(
        0.5,
        gt=0.0,
        le=5.0,
        description="Odometry and states kept for late vision frames [s]; older frames are "
        "dropped. Source: assumption: vision latency is 40-100 ms, so 0.5 s keeps every frame a "
        "working camera sends.",
    )
    max_history_records: int = Field(
        256,
        ge=8,
        le=10000,
        description="Hard cap on history records (intervals plus frame split points) "
        "[records]; the oldest go first. Source: assumption: bounds memory under a frame "
        "flood.",
    )
    max_replayed_frames: int = Field(
        8,
        ge=0,
        le=100,
        description="A frame that would re-apply more newer frames in its replay is dropped "
        "as too old [frames]. Source: assumption: bounds the worst vision tick (ESTIMATION.md).",
    )
    future_tolerance_s: float = Field(
        0.05,
        ge=0.0,
        description="A capture time up to this far ahead of the tick time is fused at the "
        "tick time; further ahead the frame is dropped [s]. Source: assumption: clock jitter.",
    )
    vision_timeout_s: float = Field(
        0.25,
        gt=0.0,
        description="No accepted frame for this long: status 'odometry_only' [s]. Source: "
        "assumption: 15 frames at 60 Hz.",
    )
    max_position_std_m: float = Field(
        0.3,
        gt=0.0,
        description="Position std (largest axis) beyond which the robot is 'lost' and not "
        "localised [m]. Source: assumption: more than a robot diameter.",
    )
    odometry_noise: OdometryNoiseConfig = Field(default_factory=OdometryNoiseConfig)
    vision_noise: VisionNoiseConfig = Field(default_factory=VisionNoiseConfig)
    gating: GatingConfig = Field(default_factory=GatingConfig)
    initial_pose: InitialPoseConfig | None = Field(
        None,
        description="Known start pose; None: not localised until the first vision frame. "
        "Source: the operator (where the robot is put down).",
    )
    clock: VisionClockConfig = Field(default_factory=VisionClockConfig)
    calibration: OdometryCalibrationConfig = Field(default_factory=OdometryCalibrationConfig)

    @model_validator(mode="after")
    def _history_holds_intervals(self) -> EstimatorConfig:
        if not self.history_s >= 2.0 * self.prediction_interval_s:
            raise ValueError("history_s must hold at least two prediction intervals")
        return self


class ProtocolConfig(_Frozen):
    """Bounds the daemon's decoders enforce on every link (see protocol/PROTOCOL.md)."""

    max_frame_bytes: int = Field(
        DEFAULT_MAX_FRAME_BYTES,
        ge=16,
        le=2**24,
        description="Largest frame payload accepted or sent [bytes]. Source: PROTOCOL.md "
        "section 2 (default 64 KiB); a larger frame closes the link.",
    )
    max_waypoints: int = Field(
        DEFAULT_MAX_WAYPOINTS,
        ge=1,
        le=MAX_WAYPOINTS_HARD,
        description="Longest SetTrajectory accepted [waypoints]. Source: assumption: a brain "
        "plans a few dozen points ahead; the schema's hard cap is 4096.",
    )

    def codec_limits(self) -> CodecLimits:
        """The codec's view of these bounds."""
        return CodecLimits(max_frame_bytes=self.max_frame_bytes, max_waypoints=self.max_waypoints)


HOSTMOT4_WINDOW_MIN_BYTES = 0xD0
"""The HOSTMOT-4 register map ends with LEDView at 0xCC..0xCD; a window must cover it."""


class FpgaConfig(_Frozen):
    """Backend, where the card's registers are, and how the motors and kicker are wired.

    Channel numbers and polarities describe how the robot is WIRED; the simulator's robot
    model takes the same values so that a mismatch shows up in tests.
    """

    backend: Literal["sim", "hostmot4"] = Field(
        "sim",
        description="Register window backend [-]: 'sim' = the simulated card (SIMULATOR.md), "
        "'hostmot4' = mmap of the real card; the same driver runs over both. Default sim so "
        "that a laptop never touches /dev/mem.",
    )
    device_path: str = Field(
        "/sys/bus/pci/devices/0000:00:0c.0/resource5",
        min_length=1,
        description="Device file mapped for backend 'hostmot4' [path]: the card's BAR5 "
        "resource file, or /dev/mem with window_offset_bytes = the BAR's physical address. "
        "Source: Mesa HOSTMOT-4 / LinuxCNC hostmot2 (BAR5 of PLX 9030 cards); the PCI "
        "address is an assumption: find it with `lspci -d 10b5:9030`.",
    )
    window_offset_bytes: int = Field(
        0,
        ge=0,
        description="Offset of the register window in device_path [bytes]; must be page "
        "aligned. Source: 0 for a resource file; the BAR address for /dev/mem.",
    )
    window_size_bytes: int = Field(
        256,
        ge=HOSTMOT4_WINDOW_MIN_BYTES,
        le=1 << 20,
        multiple_of=4,
        description="Length of the mapped window [bytes]. Source: the register map "
        "(racbotd/fpga/hostmot4.py) ends at 0xCE; 256 covers it (mmap rounds up to a page).",
    )
    pwm_channel_left: int = Field(
        0, ge=0, le=3, description="PWM generator driving the left motor [0..3]. Source: wiring."
    )
    pwm_channel_right: int = Field(
        1, ge=0, le=3, description="PWM generator driving the right motor [0..3]. Source: wiring."
    )
    counter_channel_left: int = Field(
        0, ge=0, le=3, description="Primary counter of the left encoder [0..3]. Source: wiring."
    )
    counter_channel_right: int = Field(
        1, ge=0, le=3, description="Primary counter of the right encoder [0..3]. Source: wiring."
    )
    pwm_invert_left: bool = Field(
        False,
        description="Negate the left PWM word so that positive means the wheel drives the "
        "robot forward [-]. Source: wiring (a mirrored motor turns the other way).",
    )
    pwm_invert_right: bool = Field(
        False, description="Negate the right PWM word [-]. Source: wiring (see left)."
    )
    counter_invert_left: bool = Field(
        False,
        description="Negate the left counter (mod 2**32) so that counts rise when the wheel "
        "drives forward [-]. Source: wiring (a mirrored motor's encoder counts down).",
    )
    counter_invert_right: bool = Field(
        False, description="Negate the right counter [-]. Source: wiring (see left)."
    )
    watchdog_timeout_us: int = Field(
        20000,
        ge=100,
        le=0xFFFF,
        description="WDTimeOut: time without a reload after which the card cuts the PWMs "
        "[us] (about 1 us per count, 16-bit register). Source: assumption: 20 ms = 20 missed "
        "1 kHz ticks, the same bound as control.loop.max_tick_period_s: long enough to ride "
        "out a GC pause or scheduler hiccup (~0.6 ms, `racbot-sim bench`), short "
        "enough that a robot at 1 m/s coasts only ~2 cm before the bridge is cut.",
    )
    pwm_rate_register: int = Field(
        40672,
        ge=1,
        le=0xFFFF,
        description="RATE register [-]: PWM frequency = 33 MHz / 1024 * RATE / 65536. Source: "
        "Mesa HOSTMOT-4 register map; assumption: 40672 gives 20.0 kHz, above hearing and with a "
        "period (50 us) comparable to the armature's L/R, so the current ripple stays small.",
    )
    kicker_port: Literal["A", "B"] = Field(
        "A", description="I/O port carrying the kicker output [-]. Source: wiring (assumption)."
    )
    kicker_bit: int = Field(
        0, ge=0, le=23, description="Bit of kicker_port driving the kicker [0..23]. Source: wiring."
    )

    @model_validator(mode="after")
    def _distinct_channels(self) -> FpgaConfig:
        if self.pwm_channel_left == self.pwm_channel_right:
            raise ValueError("pwm_channel_left and pwm_channel_right must differ")
        if self.counter_channel_left == self.counter_channel_right:
            raise ValueError("counter_channel_left and counter_channel_right must differ")
        return self


class MotionConfig(_Frozen):
    """Commands into motion (MOTION.md): virtual points, trajectories, hand-overs.

    The speed and acceleration limits themselves are ``control.kinematic``'s (one constant,
    one place); the planner plans against ``limit_fraction`` of them so that the envelope of
    the control step keeps headroom for the feedback terms of the tracking law.
    """

    limit_fraction: float = Field(
        0.8,
        gt=0.0,
        le=1.0,
        description="Fraction of control.kinematic's speed, angular speed, wheel speed and "
        "acceleration limits the planned references may use [-]. Source: assumption: 20 % "
        "headroom for Kanayama's K_x x_e and K_h sin h_e corrections (CONTROL.md: the "
        "envelope must sit above what the references need).",
    )
    min_tracking_speed_mps: float = Field(
        0.03,
        gt=0.0,
        description="Reference speed below which tracking hands over to a point target [m/s] "
        "(Kanayama's convergence needs v_r > 0; its lateral correction K_y v_r y_e vanishes "
        "as v_r -> 0). Also the lowest start speed of a setVelocity ramp and the waypoint "
        "speed below which a waypoint counts as a stop. Source: assumption: 10 % of the "
        "paper's 0.3 m/s.",
    )
    turn_rate_radps: float = Field(
        2.0,
        gt=0.0,
        description="Planned average rate of an in-place turn at a stop [rad/s]: a stop lasts "
        "stop_settle_s + |heading change| / turn_rate_radps. Source: assumption: the point "
        "law's 4 /s alignment from pi to 0.02 rad takes about 1.3 s, i.e. about 2.4 rad/s.",
    )
    stop_settle_s: float = Field(
        0.3,
        ge=0.0,
        description="Time held at a zero-velocity waypoint before the turn budget [s] (the "
        "robot comes to rest on the point). Source: assumption: about three velocity-loop "
        "and point-law time constants.",
    )
    velocity_max_heading_error_rad: float = Field(
        2.0,
        gt=0.0,
        le=math.pi,
        description="setVelocity: a commanded direction further than this from the robot's "
        "heading is preceded by a stop and an in-place turn [rad]; closer ones are anchored "
        "at the robot and the tracking law turns while driving. Source: tests/motion "
        "(Kanayama's Lyapunov function leaves h_e = pi as an unstable equilibrium where the "
        "robot would reverse along the line).",
    )
    duration_search_factor: float = Field(
        1.06,
        gt=1.0,
        le=2.0,
        description="Ratio between successive candidate segment durations of the time "
        "parametrisation search [-]: the chosen duration is at most this factor above the "
        "shortest feasible one. Source: assumption.",
    )
    duration_search_steps: int = Field(
        80,
        ge=1,
        le=10000,
        description="Candidate durations tried per segment before the trajectory is refused "
        "[-] (1.06**80 spans a factor 105 above the lower bound; slower segments are refused "
        "rather than crawled along). Source: assumption.",
    )
    segment_check_samples: int = Field(
        48,
        ge=4,
        le=10000,
        description="Samples per segment at which speed, angular speed, wheel speeds and "
        "angular acceleration are checked [-] (the speed check adds the exact inter-sample "
        "bound, see MOTION.md). Source: assumption.",
    )
    max_trajectory_duration_s: float = Field(
        300.0,
        gt=0.0,
        description="Longest planned trajectory accepted [s] (bounds the plan). Source: "
        "assumption: a few times a game half's useful horizon.",
    )
    max_handover_distance_m: float = Field(
        0.01,
        gt=0.0,
        description="Longest stretch of a trajectory segment's reference, next to a stop, "
        "that may stay below min_tracking_speed_mps while the stop's point target holds the "
        "robot [m]; a segment needing more is refused (infeasible_trajectory), since the "
        "reference would jump when the point target hands over. setPoint: the longest such "
        "stretch before the goal (a candidate path needing more is not used). Source: "
        "tests/motion: a waypoint speed barely above the threshold at the end of a long slow "
        "segment.",
    )
    virtual_point_spacing_s: float = Field(
        0.1,
        gt=0.0,
        description="Time between the virtual points reported for telemetry and the "
        "visualiser [s]. Source: assumption: 3 cm apart at 0.3 m/s.",
    )
    approach_min_distance_m: float = Field(
        0.03,
        ge=0.0,
        description="setPoint: a goal closer than this to the robot is not given a planned "
        "approach path; the point-stabilisation law does the small move (and any in-place "
        "turn) alone [m]. Source: assumption: a few times the 5 mm arrive radius, where a "
        "path would be mostly its acceleration and braking ramps.",
    )


class KickerConfig(_Frozen):
    """Solenoid kicker on an FPGA output bit (the bit itself is fpga.kicker_port/bit)."""

    min_pulse_s: float = Field(
        0.002,
        gt=0.0,
        description="Pulse width for Kick power 0 [s]. Source: assumption: a soft tap; "
        "typical small-size solenoid kickers use 1-10 ms pulses.",
    )
    max_pulse_s: float = Field(
        0.010,
        gt=0.0,
        le=1.0,
        description="Pulse width for Kick power 1 [s]. Source: assumption: full charge "
        "dumped in about 10 ms; measure the kick speed on the robot.",
    )
    recharge_s: float = Field(
        2.0,
        ge=0.0,
        description="Time after the end of a pulse before the next kick is accepted [s]. "
        "Source: assumption: capacitor recharge time of the kicker board.",
    )

    @model_validator(mode="after")
    def _ordered(self) -> KickerConfig:
        if not self.min_pulse_s <= self.max_pulse_s:
            raise ValueError("min_pulse_s must not exceed max_pulse_s")
        return self


# --- the daemon: robot identity, links, scheduler, safety, telemetry, sim backend ----------

DEFAULT_BRAIN_URL = "tcp://127.0.0.1:7410"
DEFAULT_VISION_URL = "tcp://127.0.0.1:7411"
DEFAULT_TRUTH_URL = "tcp://127.0.0.1:7412"
"""Fixed default ports of the project (PROTOCOL.md section 1): brain 7410, vision 7411 (TCP
and UDP), the simulator's ground-truth feed 7412."""


def _check_url(value: str, schemes: tuple[Scheme, ...], what: str) -> str:
    parse_link_url(value, schemes=schemes, field=what)
    return value


class RobotConfig(_Frozen):
    """Which robot this daemon drives."""

    id: int = Field(
        0,
        ge=0,
        le=255,
        description="robot_id sent in Hello and looked up in VisionFrame observations [-]. "
        "Source: the team's numbering of its robots.",
    )
    team_color: Literal["yellow", "blue"] = Field(
        "yellow",
        description="The team's colour in SSL-Vision detections: with links.vision_format = "
        "'ssl_vision' the robot takes the robot of its id among that colour's [-]. Source: "
        "the RoboCup SSL rules (each team plays yellow or blue).",
    )


class LinksConfig(_Frozen):
    """Where the daemon connects to and how it keeps its links (PROTOCOL.md sections 1, 5)."""

    brain_url: str = Field(
        DEFAULT_BRAIN_URL,
        description="The brain's command server, tcp://HOST:PORT [url]. HOST: an IPv4 "
        "address, an IPv6 address in brackets, or a host name (resolved at every connection "
        "attempt). Off this machine the link must be authenticated (auth.brain), unless "
        "auth.allow_plaintext_network. Source: PROTOCOL.md section 1.",
    )
    vision_url: str = Field(
        DEFAULT_VISION_URL,
        description="The vision service, tcp://HOST:PORT or udp://HOST:PORT [url]; "
        "udp://GROUP:PORT with a multicast group (e.g. 239.255.74.11) joins it. Off this "
        "machine the link must be authenticated (auth.vision), unless "
        "auth.allow_plaintext_network. Source: PROTOCOL.md section 1.",
    )
    vision_format: Literal["racbot", "ssl_vision"] = Field(
        "racbot",
        description="What the vision link carries [-]: 'racbot' (VisionFrame, PROTOCOL.md), "
        "or 'ssl_vision' (RoboCup SSL-Vision SSL_WrapperPacket protobuf datagrams; needs a "
        "udp:// vision_url, usually the group udp://224.5.23.2:10006, and robot.team_color). "
        "Source: PROTOCOL.md section 10.",
    )
    vision_multicast_interface: str = Field(
        "",
        max_length=64,
        description="The network interface (name such as wlan0, or its IPv4 address) on "
        "which a multicast vision_url is joined [-]; empty: the one the routing table picks. "
        "Source: assumption (a robot has one radio).",
    )
    connect_timeout_s: float = Field(
        3.0,
        gt=0.0,
        le=60.0,
        description="Bound on one TCP connection attempt to the brain or the vision, name "
        "resolution included [s]. Source: assumption: a DNS answer and a handshake over "
        "Wi-Fi take tens of milliseconds; a second is a dead access point.",
    )
    peer_timeout_s: float = Field(
        3.0,
        ge=1.0,
        le=600.0,
        description="A brain or vision peer that stops answering at the TCP level (gone off "
        "the network: no FIN, no RST) is noticed within about this time by keepalive probes "
        "and TCP_USER_TIMEOUT, and the link reconnects [s]. The safety deadman stops the "
        "robot sooner. Source: assumption: three Wi-Fi beacons lost is a lost link.",
    )
    control_socket_path: str = Field(
        "",
        description="Unix socket for racbotctl [path]; empty: $RUNTIME_DIRECTORY/control.sock "
        "under systemd, else $XDG_RUNTIME_DIR/racbotd.sock, else /tmp/racbotd-UID.sock. "
        "Source: assumption.",
    )
    control_socket_mode: int = Field(
        0o660,
        ge=0,
        le=0o777,
        description="File mode of the control socket (TOML: 0o660) [-]: owner and group may "
        "command the robot, nobody else. Source: design choice (least privilege).",
    )
    max_control_clients: int = Field(
        4, ge=1, le=64, description="racbotctl connections served at once [-]. Source: assumption."
    )
    hello_timeout_s: float = Field(
        5.0,
        gt=0.0,
        le=60.0,
        description="Wait for the peer's Hello before the connection is dropped [s]. Source: "
        "PROTOCOL.md section 6 (5 s: room for a radio link's retransmissions, far above a "
        "loopback or LAN round trip).",
    )
    reconnect_initial_s: float = Field(
        0.1,
        gt=0.0,
        description="First reconnection delay after a link drops [s]; doubles per failed "
        "attempt. Source: assumption: a restarted service is back within tenths of a second.",
    )
    reconnect_max_s: float = Field(
        2.0,
        gt=0.0,
        le=60.0,
        description="Cap on the reconnection delay [s]. Source: assumption: the robot is "
        "blind or deaf at most this long after the peer is back.",
    )
    reconnect_jitter: float = Field(
        0.2,
        ge=0.0,
        le=1.0,
        description="Random fraction taken off each reconnection delay [-], so a team of "
        "robots does not reconnect in lock-step. Source: assumption.",
    )
    send_queue_frames: int = Field(
        64,
        ge=1,
        le=4096,
        description="Frames queued per link towards a slow peer before the oldest is dropped "
        "(and counted) [frames]. Source: assumption: several seconds of telemetry.",
    )
    frame_timeout_s: float = Field(
        1.0,
        gt=0.0,
        le=60.0,
        description="A frame whose first byte arrived must be complete this long after, on "
        "the brain, vision and control links; else the connection is closed (truncated_frame, "
        "counted in Status `frame_timeouts`) [s]. Silence between frames is not timed out. "
        "Source: RELIABILITY.md (slow-loris): a 64 KiB frame takes microseconds on loopback "
        "and milliseconds on a LAN; a peer stuck inside one for a second is broken or hostile.",
    )
    max_commands_per_s: float = Field(
        1000.0,
        ge=0.0,
        le=100_000.0,
        description="Commands (setVelocity, setTrajectory, setPoint, Kick) taken per second on "
        "one brain or control connection, a token bucket refilled at this rate; one above it "
        "gets Error rate_limited (counted in Status `rate_limited`); Halt is never limited "
        "[1/s]; 0 = no limit. Source: a brain streams 10-60 commands/s; the daemon held its "
        "loop timing at 5000/s (`racbot-sim bench`, ingest steps), so 1000/s leaves a 15x "
        "margin above a brain and 5x below what the loop absorbs.",
    )
    command_burst: int = Field(
        100,
        ge=1,
        le=100_000,
        description="Depth of the command token bucket [commands]: commands taken at once "
        "after a quiet spell. Source: assumption: a few brain cycles of setVelocity plus a "
        "trajectory, kick and status at once.",
    )
    max_status_per_s: float = Field(
        20.0,
        ge=0.0,
        le=10_000.0,
        description="StatusRequests answered per second on one connection (own token bucket); "
        "more get Error rate_limited [1/s]; 0 = no limit. Source: RELIABILITY.md: a Status "
        "sorts the loop-statistics window (~0.6 ms here), so a flood of them would starve the "
        "1 kHz loop; racbotctl asks once, a monitor a few times a second.",
    )
    status_burst: int = Field(
        10,
        ge=1,
        le=10_000,
        description="Depth of the StatusRequest token bucket [requests]. Source: assumption.",
    )

    @model_validator(mode="after")
    def _urls(self) -> LinksConfig:
        _check_url(self.brain_url, ("tcp",), "links.brain_url")
        _check_url(self.vision_url, ("tcp", "udp"), "links.vision_url")
        if not self.reconnect_initial_s <= self.reconnect_max_s:
            raise ValueError("reconnect_initial_s must not exceed reconnect_max_s")
        return self


class AuthConfig(_Frozen):
    """Pre-shared-key authentication of the brain and control links (PROTOCOL.md section 9).

    Off by default: version-1 peers without a key keep working. The key file is read and
    checked at start (and by `racbotd check-config`); a bad one stops the start.
    """

    key_file: str = Field(
        "",
        description="File holding the pre-shared key as hex text, at least 32 bytes (64 hex "
        "digits; `openssl rand -hex 32 > FILE`) [path]. Must not be readable or writable by "
        "other users (mode 0600, or 0640 with a group for racbotctl users); the key itself "
        "never goes in this configuration. Empty: no key. Source: PROTOCOL.md section 9.",
    )
    brain: bool = Field(
        False,
        description="Authenticate the brain link: HMAC-SHA256 on every frame both ways, a "
        "brain without the key (or with another) is refused and counted in Status "
        "`brain_auth_failures` [-]. Needs key_file. Source: PROTOCOL.md section 9; off by "
        "default.",
    )
    control: bool = Field(
        False,
        description="Authenticate the control socket: racbotctl needs --key-file; refusals "
        "are counted in Status `control_auth_failures` [-]. Needs key_file. On top of the "
        "socket's file mode, not instead of it. Source: PROTOCOL.md section 9; off by default.",
    )

    vision: bool = Field(
        False,
        description="Authenticate the vision link: over TCP as the brain's; over UDP every "
        "datagram of the vision's stream carries a tag and a replay window drops repeats "
        "(PROTOCOL.md section 9) [-]. Needs key_file, and the vision service the same key. "
        "Source: a forged camera frame misleads the pose estimate; off by default.",
    )
    allow_plaintext_network: bool = Field(
        False,
        description="Allow a brain or vision link off this machine without authentication "
        "[-]: anyone on that network could then drive the robot or mislead its estimate. "
        "Logged as a warning at every start. Source: a bench without keys; never on a "
        "shared venue network.",
    )

    @model_validator(mode="after")
    def _key_given(self) -> AuthConfig:
        if (self.brain or self.control or self.vision) and not self.key_file:
            raise ValueError(
                "auth.brain, auth.vision or auth.control needs auth.key_file (the key's file)"
            )
        return self


class SchedulerConfig(_Frozen):
    """The periodic control task (DAEMON.md, "The control loop")."""

    rate_hz: float = Field(
        1000.0,
        ge=100.0,
        le=1000.0,
        description="Control rate [Hz]: each tick latches the encoders, runs the control "
        "step, writes PWM, reloads the watchdog. Source: `racbot-sim bench` (a tick takes "
        "tens of us, a timerfd wake-up p99 well under a period at 1 kHz).",
    )
    mechanism: Literal["auto", "timerfd", "call_at"] = Field(
        "auto",
        description="Wake-up mechanism [-]: timerfd (Linux, absolute deadlines, missed ticks "
        "counted by the kernel) or the event loop's call_at; auto = timerfd where available. "
        "Source: measured by `racbot-sim bench`.",
    )
    cpu_dma_latency_us: int = Field(
        0,
        ge=-1,
        le=1_000_000,
        description="While running, hold a Linux PM QoS request on /dev/cpu_dma_latency for "
        "at most this wake-up latency [us] (0: keep the CPUs out of deep idle states); -1: "
        "no request. Needs write access to the device (root, or a udev rule); without it "
        "the daemon logs one line and runs on. Source: the practice of cyclictest and "
        "LinuxCNC's latency tests: code right after a wake-up runs slower from a deep idle "
        "state; costs idle power.",
    )
    realtime_priority: int = Field(
        50,
        ge=0,
        le=99,
        description="SCHED_FIFO priority of the control loop's process [1..99]; 0: the normal "
        "scheduler. Without the permission (CAP_SYS_NICE, or LimitRTPRIO in the unit) it logs "
        "one line and runs on the normal scheduler. Source: ros2_control's update "
        "loop runs at FIFO 50, the priority of threaded IRQ handlers on a PREEMPT_RT kernel.",
    )
    cpu_affinity: list[Annotated[int, Field(ge=-4096, le=4095)]] = Field(
        default_factory=lambda: [-1],
        max_length=64,
        description="CPUs the control loop's process may run on [cpu numbers; negative ones "
        "count from the last, -1 = the last CPU]; empty: any. A CPU the control loop does not "
        "share keeps its caches warm and its wake-ups short (`racbot-sim bench`: "
        "hard_cpu_percent, jitter_us). On a machine of one CPU the pin is left out. Source: "
        "measured; ros2_control pins its update loop too.",
    )
    lock_memory: bool = Field(
        True,
        description="mlockall() in the control loop's process, so a page fault never stalls a "
        "tick [-]; without the permission (LimitMEMLOCK) one log line and it runs on. Source: "
        "ros2_control locks memory too.",
    )
    stats_window_ticks: int = Field(
        10000,
        ge=100,
        le=1_000_000,
        description="Ticks over which jitter percentiles are reported [ticks]. Source: "
        "assumption: 10 s at 1 kHz.",
    )


class SafetyConfig(_Frozen):
    """Fail-safe timings: what stops the robot when its commander goes quiet."""

    command_timeout_s: float = Field(
        0.5,
        gt=0.0,
        le=60.0,
        description="Deadman: no command (from the brain or the control socket) for this "
        "long while in velocity control -> controlled stop [s]. Source: assumption: a brain "
        "sends at 10-60 Hz; half a second is 5-30 missed commands, about 0.15 m at 0.3 m/s.",
    )
    soft_timeout_s: float = Field(
        0.25,
        gt=0.0,
        le=10.0,
        description="The control loop hears nothing from the daemon's soft side (links, "
        "planner, EKF) for this long -> it halts the robot itself, a controlled stop [s]: a "
        "stalled soft side can neither pass on a Halt nor correct the pose. Source: "
        "assumption: 25 heartbeats (every 10 ms) missed; half the command deadman.",
    )
    require_localised: bool = Field(
        True,
        description="Refuse motion commands (Error not_localised) until the estimator has a "
        "pose [-]: world-frame commands need one. Halt and Kick are always taken. Source: "
        "design choice (a world-frame command without a pose would drive blind).",
    )
    runaway_protection: bool = Field(
        True,
        description="Watch each wheel's commanded torque against its measured motion in the "
        "control loop, and enter fault (PWM cleared) on a runaway or a stall [-]. Source: "
        "bring-up: a swapped motor lead or encoder channel makes the feedback positive.",
    )
    runaway_time_s: float = Field(
        0.25,
        gt=0.0,
        le=5.0,
        description="A wheel driven hard accelerating against its torque by at least "
        "runaway_accel_mps2, its speed error growing (or the wheel moving against its "
        "torque), for this long -> fault wheel_runaway_<wheel> [s]. Source: tuned (python -m "
        "sim.runaway_margins): a reversed lead or encoder trips 0.30-0.32 s after a command, "
        "1-4 cm from the start; correctly wired, the paper's scenarios and the demo hold the "
        "conditions 40 ms at most (a wheel block's onset, the gain-tradeoff's push).",
    )
    stall_time_s: float = Field(
        1.0,
        gt=0.0,
        le=10.0,
        description="A wheel driven hard whose encoder speed stays below stall_speed_mps for "
        "this long -> fault encoder_stalled_<wheel> (blocked wheel, dead or unplugged "
        "encoder) [s]. Source: tuned (python -m sim.runaway_margins): the 0.4 s wheel blocks "
        "of setvelocity-disturbed hold the conditions 0.38 s; a dead encoder trips 1.08 s "
        "after a command, 27 cm from the start.",
    )
    driven_hard_current_fraction: float = Field(
        0.5,
        gt=0.0,
        le=1.0,
        description="'Driven hard': the wheel's commanded current at least this fraction of "
        "control.motor.max_current_a [-]. Source: tuned: cruising at 0.3 m/s takes a fifth "
        "of it on the simulated robot, the start's acceleration up to 93 %; a runaway or a "
        "stalled wheel is driven at the limit.",
    )
    runaway_accel_mps2: float = Field(
        0.6,
        gt=0.0,
        le=100.0,
        description="Runaway: the wheel's measured rim acceleration against its torque at "
        "least this [m/s^2]. Source: tuned (python -m sim.runaway_margins): one wheel at "
        "max_current_a accelerates the configured robot's rim at 1.6 m/s^2 (the simulated "
        "robot, 20 % heavier: 1.1-1.4 m/s^2 measured in a runaway); the gain-tradeoff's 3 N "
        "push, which overpowers the motors, nets up to 0.4 m/s^2 against them (0.4 here "
        "holds the conditions 0.96 of runaway_time_s, 0.6 0.16).",
    )
    stall_speed_mps: float = Field(
        0.005,
        gt=0.0,
        le=1.0,
        description="Stall: the wheel's encoder speed below this [m/s], from its exact count "
        "travels over 20 ms windows (not the speed tracker, whose model input keeps a frozen "
        "counter reading 20-40 mm/s while driven). Source: design: one count (24.8 um) in "
        "20 ms is 1.2 mm/s, so 5 mm/s is a wheel that moved fewer than 5 counts, and an "
        "encoder toggling on an edge stays far below it.",
    )
    stall_desired_speed_mps: float = Field(
        0.1,
        gt=0.0,
        le=10.0,
        description="Stall: only a wheel asked to move, its desired rim speed at least this "
        "[m/s]: one held still on purpose (a setPoint held against a pull) is driven hard at "
        "zero speed too. Source: design (python -m sim.runaway_margins): the velocity loop "
        "holds a force F asking F / (m k_v), 0.067 m/s at the motors' full 2 N (measured: "
        "0.04 m/s at most holding against 1.2-1.9 N), while a blocked wheel is asked 0.3 m/s "
        "and more (setvelocity-disturbed).",
    )


class RecorderConfig(_Frozen):
    """The flight recorder: every tick's inputs and outputs, rotating msgpack files."""

    enabled: bool = Field(
        True,
        description="Record every tick, command and camera frame [-] (racbotctl replay, viz). "
        "Source: design choice: on, so every fault can be replayed (DAEMON.md, flight "
        "recorder).",
    )
    directory: str = Field(
        "",
        description="Where the recording files go [path]; empty: $STATE_DIRECTORY/recordings "
        "under systemd, else $XDG_STATE_HOME/racbotd/recordings, else "
        "~/.local/state/racbotd/recordings. Source: assumption (XDG base directories).",
    )
    max_file_mb: float = Field(
        32.0,
        ge=0.1,
        le=4096.0,
        description="A new file is started past this size [MiB]; each file starts with a "
        "snapshot of the state, so it replays on its own. Source: assumption: a file per "
        "minute or two of 1 kHz ticks, so a fault's file is small to copy.",
    )
    max_total_mb: float = Field(
        512.0,
        ge=0.1,
        le=65536.0,
        description="Oldest recording files in the directory are deleted to stay under this "
        "[MiB] (~24 min at 1 kHz). Source: assumption: a match half with margin, a small "
        "share of the robot's flash.",
    )
    max_pending_mb: float = Field(
        8.0,
        ge=0.1,
        le=1024.0,
        description="Data waiting for the disk beyond this is dropped and counted, never "
        "waited for [MiB] (a stalled disk cannot stall the control tick). Source: "
        "assumption: ~20 s of recording.",
    )
    truth_rate_hz: float = Field(
        50.0,
        ge=0.0,
        le=1000.0,
        description="True-pose samples per second recorded on the sim backend [Hz] (the "
        "visualiser draws them); 0 = none. Source: assumption.",
    )

    @model_validator(mode="after")
    def _total_holds_a_file(self) -> RecorderConfig:
        if self.max_total_mb < self.max_file_mb:
            raise ValueError(
                f"max_total_mb ({self.max_total_mb:g}) must be at least max_file_mb "
                f"({self.max_file_mb:g}): the budget must hold the file being written"
            )
        return self


class TelemetryConfig(_Frozen):
    """Periodic Telemetry to the brain and to racbotctl clients."""

    rate_hz: float = Field(
        10.0,
        ge=0.0,
        le=200.0,
        description="Telemetry messages per second on each link [Hz]; 0 = none. Source: "
        "assumption: a visualiser refreshes at 10 Hz; 200 Hz cap keeps the loop's share low.",
    )
    to_brain: bool = Field(
        True, description="Send Telemetry to the brain too (not only to racbotctl) [-]."
    )


class FoxgloveConfig(_Frozen):
    """The live Foxglove view: a Foxglove WebSocket server on the soft side (foxglove-sdk,
    ``pip install racbotd[foxglove]``), publishing the channels of ``racbotctl export``
    with each Telemetry (``telemetry.rate_hz``). Off by default; it never touches the
    control loop (another process), and it has no authentication: keep it on loopback or
    on a network you trust."""

    enabled: bool = Field(
        False, description="Serve the live Foxglove WebSocket [-]. Source: assumption."
    )
    host: str = Field(
        "127.0.0.1",
        min_length=1,
        description="Address the server listens on [-] (0.0.0.0: every interface, the "
        "robot's Wi-Fi included). Source: assumption: a viewer on the robot or through ssh -L.",
    )
    port: int = Field(
        8765,
        ge=1,
        le=65535,
        description="TCP port of the server [-]. Source: Foxglove's default WebSocket port.",
    )
    topic_prefix: str = Field(
        "/racbot",
        pattern=r"^(/[A-Za-z0-9_]+)+$",
        description="Prefix of every topic but /field, and of the robot's frame ids [-] "
        "(the team program uses /robot<id>). Source: assumption.",
    )


WiringFault = Literal[
    "pwm_inverted_left",
    "pwm_inverted_right",
    "counter_inverted_left",
    "counter_inverted_right",
    "counter_channels_swapped",
    "pwm_channels_swapped",
    "encoder_dead_left",
    "encoder_dead_right",
    "watchdog_does_not_cut",
]
"""A wiring fault of the simulated robot (``sim.wiring_faults``)."""


class SimBackendConfig(_Frozen):
    """The simulated robot of fpga.backend = 'sim': ``racbot-sim card`` runs it in a process
    of its own behind a card file the daemon maps like the real card (SIMULATOR.md)."""

    card_path: str = Field(
        "",
        description="The simulated card's file [path]: register window and information page, "
        "created by `racbot-sim card`, mapped by the daemon; empty: /dev/shm/racbot-card-"
        "<robot.id>. Source: assumption (tmpfs: memory, not disk).",
    )
    card_rate_hz: float = Field(
        2000.0,
        ge=500.0,
        le=10000.0,
        description="How often the simulated card samples its registers and integrates the "
        "plant [Hz]: a PWM write reaches the simulated bridges within one period (the real "
        "card: within a PWM period, 50 us). Source: `racbot-sim bench` (cost per step).",
    )

    start_x_m: float = Field(
        0.0,
        ge=-100.0,
        le=100.0,
        description="True start x [m]. Source: the built-in brain scenario (sim/scenarios/"
        "demo.toml) starts at the origin.",
    )
    start_y_m: float = Field(0.0, ge=-100.0, le=100.0, description="True start y [m].")
    start_heading_rad: float = Field(
        0.0, ge=-math.tau, le=math.tau, description="True start heading [rad]."
    )
    mass_factor: float = Field(
        1.2,
        gt=0.0,
        le=10.0,
        description="True mass / control.dynamics.mass_kg [-]: the simulated robot differs "
        "from the configured one so the adaptive layer has work to do. Source: demo.",
    )
    inertia_factor: float = Field(
        1.25, gt=0.0, le=10.0, description="True inertia / control.dynamics.inertia_kgm2 [-]."
    )
    wheel_radius_left_factor: float = Field(
        1.0,
        gt=0.5,
        lt=2.0,
        description="True left wheel radius / control.geometry's left radius [-] (a worn or "
        "mis-measured wheel, for calibration). Source: 1 = the configured robot.",
    )
    wheel_radius_right_factor: float = Field(
        1.0, gt=0.5, lt=2.0, description="True right wheel radius / the configured one [-]."
    )
    wheelbase_factor: float = Field(
        1.0,
        gt=0.5,
        lt=2.0,
        description="True wheelbase / control.geometry.wheelbase_m [-].",
    )
    wiring_faults: list[WiringFault] = Field(
        default_factory=list,
        description="How the simulated robot is mis-wired, whatever the fpga section says "
        "[-]: pwm_inverted_left/right (a motor's leads swapped), counter_inverted_left/right "
        "(an encoder's A and B swapped), counter_channels_swapped, pwm_channels_swapped, "
        "encoder_dead_left/right (no counts), watchdog_does_not_cut (the bridges keep "
        "driving after a trip). What `racbotd hw-check` must find. Source: bring-up faults.",
    )
    truth_url: str = Field(
        DEFAULT_TRUTH_URL,
        description="Where the plant publishes its ground truth for the fake vision, "
        "tcp://HOST:PORT [url]; empty = no feed. Source: SIMULATOR.md.",
    )
    truth_rate_hz: float = Field(
        250.0,
        gt=0.0,
        le=1000.0,
        description="Ground-truth publishing rate [Hz]. Source: sim.truth (a 60 Hz camera "
        "sees poses at most 4 ms old).",
    )
    seed: int = Field(
        1, ge=0, description="Seeds the counters' power-up values [-]. Source: assumption."
    )

    @model_validator(mode="after")
    def _url(self) -> SimBackendConfig:
        if self.truth_url:
            _check_url(self.truth_url, ("tcp",), "sim.truth_url")
        return self


class RacbotdConfig(_Frozen):
    """The daemon's one configuration file (TOML), section by section.

    Every section is optional: an empty file is the embedded default (sim backend, fake
    brain and vision on their default loopback ports).
    """

    robot: RobotConfig = Field(default_factory=RobotConfig)
    links: LinksConfig = Field(default_factory=LinksConfig)
    auth: AuthConfig = Field(default_factory=AuthConfig)
    scheduler: SchedulerConfig = Field(default_factory=SchedulerConfig)
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    telemetry: TelemetryConfig = Field(default_factory=TelemetryConfig)
    recorder: RecorderConfig = Field(default_factory=RecorderConfig)
    foxglove: FoxgloveConfig = Field(default_factory=FoxgloveConfig)

    protocol: ProtocolConfig = Field(default_factory=ProtocolConfig)
    control: ControlConfig = Field(default_factory=ControlConfig)
    estimator: EstimatorConfig = Field(default_factory=EstimatorConfig)
    fpga: FpgaConfig = Field(default_factory=FpgaConfig)
    motion: MotionConfig = Field(default_factory=MotionConfig)
    kicker: KickerConfig = Field(default_factory=KickerConfig)
    sim: SimBackendConfig = Field(default_factory=SimBackendConfig)

    @model_validator(mode="after")
    def _foxglove_has_telemetry(self) -> RacbotdConfig:
        """The live view publishes with each Telemetry: it needs a telemetry rate."""
        if self.foxglove.enabled and self.telemetry.rate_hz <= 0.0:
            raise ValueError(
                "foxglove.enabled = true publishes with each Telemetry, but telemetry.rate_hz "
                "= 0 sends none: set telemetry.rate_hz > 0 (e.g. 10) or foxglove.enabled = false"
            )
        return self

    @model_validator(mode="after")
    def _network_links_authenticated(self) -> RacbotdConfig:
        """Off-host brain and vision links must be authenticated (or plaintext allowed)."""
        links, auth = self.links, self.auth
        vision = parse_link_url(links.vision_url)
        if links.vision_format == "ssl_vision":
            if vision.scheme != "udp":
                raise ValueError(
                    f"links.vision_url {links.vision_url}: SSL-Vision is published over udp "
                    "(e.g. udp://224.5.23.2:10006), not tcp"
                )
            if auth.vision:
                raise ValueError(
                    "auth.vision: SSL-Vision datagrams carry no authentication; set auth.vision "
                    "= false (and auth.allow_plaintext_network = true off this machine)"
                )
        if auth.allow_plaintext_network:
            return self
        for field, url_text, authenticated, flag in (
            ("links.brain_url", links.brain_url, auth.brain, "auth.brain"),
            ("links.vision_url", links.vision_url, auth.vision, "auth.vision"),
        ):
            if not authenticated and not parse_link_url(url_text).is_loopback:
                raise ValueError(
                    f"{field} = {url_text!r} is off this machine and not authenticated: anyone "
                    f"on that network could pose as the peer; set {flag} = true (with "
                    "auth.key_file), or auth.allow_plaintext_network = true to accept the risk"
                )
        return self
