"""Typed parameters of the simulated robot (the "true" robot, not the daemon's belief).

Defaults agree with ``ControlConfig()`` wherever the controller has the same quantity (motor
constants, gear, geometry, nominal mass/inertia/viscous friction), so a default plant is the
robot the controller was configured for; :func:`plant_config_from_control` builds a plant
from any control config plus mismatch factors. Everything the controller does not know
(inductance, H-bridge current limit, rotor and wheel inertia, Coulomb friction, castor,
traction) is an assumption for a small-size robot, documented per field.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from racbotd.config import ControlConfig, wheel_radii

__all__ = [
    "BodyModel",
    "ContactModel",
    "DrivetrainModel",
    "EncoderModel",
    "IntegratorModel",
    "MotorModel",
    "PlantConfig",
    "plant_config_from_control",
]


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


class MotorModel(_Frozen):
    """Brushed DC motor and its H-bridge (one per wheel, identical)."""

    resistance_ohm: float = Field(
        30.0,
        gt=0.0,
        description="Armature resistance R [ohm]. Source: as control.motor.resistance_ohm "
        "(implied by paper eq. (25): 12 V / 0.4 A).",
    )
    inductance_h: float = Field(
        1.0e-3,
        gt=0.0,
        description="Armature inductance L [H]. Source: assumption: ~1 mH for a 30 ohm "
        "winding of a 12 V micro motor; L/R = 33 us, far below the sub-step, so the current "
        "is integrated exactly (exponential), see SIMULATOR.md.",
    )
    torque_constant_nm_per_a: float = Field(
        1.0 / 48.7,
        gt=0.0,
        description="k_t = k_e [N*m/A = V*s/rad]. Source: 1 / control.motor."
        "current_per_torque_a_per_nm (paper k_i = 0.487 A/(N*cm)).",
    )
    supply_voltage_v: float = Field(
        12.0, gt=0.0, description="Bridge supply [V]. Source: paper eq. (23)-(24)."
    )
    current_limit_a: float = Field(
        0.57,
        gt=0.0,
        description="H-bridge current limit (chopper) [A]. Source: paper III.F, datasheet "
        "maximum 0.57 A (the controller's own clamp is I_MAX = 0.4 A).",
    )
    rotor_inertia_kgm2: float = Field(
        4.0e-7,
        ge=0.0,
        description="Rotor inertia [kg*m^2]. Source: assumption: ~4 g*cm^2, a 22 mm 12 V "
        "motor class.",
    )
    coulomb_friction_nm: float = Field(
        2.0e-4,
        ge=0.0,
        description="Brush/bearing Coulomb friction at the motor shaft [N*m]. Source: "
        "assumption: ~1 % of the motor's 20 mN*m class torque.",
    )


class DrivetrainModel(_Frozen):
    """Gearbox and wheel."""

    gear_ratio: float = Field(3.71, gt=0.0, description="Motor/wheel revolutions. Source: paper.")
    gear_efficiency: float = Field(
        1.0,
        gt=0.0,
        le=1.0,
        description="Torque efficiency [-], applied in both directions. Source: as "
        "control.drivetrain.gear_efficiency (1.0 = ideal, the paper's implicit value); set "
        "0.8-0.9 to study a real spur gearbox.",
    )
    wheel_radius_m: float = Field(0.03, gt=0.0, description="Wheel radius [m]. Source: as control.")
    wheel_radius_left_m: float | None = Field(
        None,
        gt=0.0,
        description="The left wheel's own radius [m] (a worn or mis-measured wheel); unset: "
        "wheel_radius_m. Source: calibration studies (racbot-sim scenario calibration).",
    )
    wheel_radius_right_m: float | None = Field(
        None, gt=0.0, description="The right wheel's own radius [m]; unset: wheel_radius_m."
    )

    @property
    def radius_left_m(self) -> float:
        """The left wheel's radius [m]."""
        return wheel_radii(self)[0]

    @property
    def radius_right_m(self) -> float:
        """The right wheel's radius [m]."""
        return wheel_radii(self)[1]

    wheel_inertia_kgm2: float = Field(
        1.35e-5,
        ge=0.0,
        description="Wheel + gear inertia about its axle [kg*m^2]. Source: assumption: 30 g "
        "disc of 30 mm radius.",
    )


class BodyModel(_Frozen):
    """Rigid body on the plane, castor and friction."""

    mass_kg: float = Field(1.5, gt=0.0, description="Mass [kg]. Source: as control (assumption).")
    inertia_kgm2: float = Field(
        0.006,
        gt=0.0,
        description="Yaw inertia about the axle midpoint [kg*m^2]. Source: as control.",
    )
    wheelbase_m: float = Field(
        0.15, gt=0.0, description="Wheel separation b [m]. Source: as control."
    )
    viscous_linear_n_per_mps: float = Field(
        0.5, ge=0.0, description="Viscous drag on v [N/(m/s)]. Source: as control nominal."
    )
    viscous_angular_nm_per_radps: float = Field(
        0.005, ge=0.0, description="Viscous drag on w [N*m/(rad/s)]. Source: as control nominal."
    )
    castor_offset_m: float = Field(
        -0.06,
        description="Castor position on the robot's x axis [m] (negative: behind the axle). "
        "Source: assumption: ball castor at the rear of a 180 mm robot.",
    )
    castor_drag_n: float = Field(
        0.05,
        ge=0.0,
        description="Coulomb drag of the ball castor, opposing its velocity [N]. Source: "
        "assumption: rolling resistance ~0.01 of ~4 N of castor load, plus scrubbing.",
    )


class ContactModel(_Frozen):
    """Wheel-ground contact: no lateral slip ever; optional longitudinal traction limit."""

    traction_limited: bool = Field(
        False,
        description="Limit each wheel's longitudinal force to mu * N [-]; off = rolling "
        "without slip (WheelSlip disturbances apply the limit during their interval anyway).",
    )
    friction_coefficient: float = Field(
        0.8, gt=0.0, description="Tyre-carpet friction coefficient mu [-]. Source: assumption."
    )
    castor_load_fraction: float = Field(
        0.25,
        ge=0.0,
        lt=1.0,
        description="Share of the weight on the castor [-]; the rest splits over the two "
        "wheels. Source: assumption.",
    )
    gravity_mps2: float = Field(9.81, gt=0.0, description="g [m/s^2].")


class EncoderModel(_Frozen):
    """Quadrature encoder on the motor shaft."""

    counts_per_motor_rev: int = Field(
        2048, gt=0, description="Counts per motor revolution. Source: paper (512 lines x 4)."
    )
    counter_bits: int = Field(
        32, ge=8, le=64, description="Counter width [bit]. Source: HOSTMOT-4."
    )


class IntegratorModel(_Frozen):
    """Fixed sub-step and friction regularisation."""

    substep_s: float = Field(
        2.5e-4,
        gt=0.0,
        le=5.0e-4,
        description="Fixed integration sub-step [s] (4 kHz; the issue asks >= 2 kHz). Source: "
        "stability argument in SIMULATOR.md (stiffest explicit rate ~ 250 /s, h*rate <= 0.07).",
    )
    coulomb_smoothing_mps: float = Field(
        0.005,
        gt=0.0,
        description="Speed below which Coulomb friction fades linearly, F = F_c v / "
        "sqrt(v^2 + eps^2) [m/s]. Source: assumption: keeps the explicit step stable and lets "
        "the robot come to rest instead of chattering.",
    )


class PlantConfig(_Frozen):
    """All parameters of the simulated robot."""

    motor: MotorModel = Field(default_factory=MotorModel)
    drivetrain: DrivetrainModel = Field(default_factory=DrivetrainModel)
    body: BodyModel = Field(default_factory=BodyModel)
    contact: ContactModel = Field(default_factory=ContactModel)
    encoder: EncoderModel = Field(default_factory=EncoderModel)
    integrator: IntegratorModel = Field(default_factory=IntegratorModel)


def plant_config_from_control(
    control: ControlConfig,
    mass_factor: float = 1.0,
    inertia_factor: float = 1.0,
    wheel_radius_factor: float = 1.0,
    wheelbase_factor: float = 1.0,
    base: PlantConfig | None = None,
    *,
    wheel_radius_left_factor: float = 1.0,
    wheel_radius_right_factor: float = 1.0,
) -> PlantConfig:
    """A plant whose shared quantities equal ``control``'s, times the mismatch factors.

    ``wheel_radius_factor`` scales both wheels; the per-wheel factors scale one wheel more
    (a plant with different wheels). The wheels' own radii are set only when they differ
    from the common one, so a plant of equal wheels is built as before.

    ``base`` supplies everything the controller does not know (default: ``PlantConfig()``).
    Example: ``plant_config_from_control(ControlConfig(), mass_factor=1.2)`` is a robot 20 %
    heavier than the daemon believes.
    """
    base = base if base is not None else PlantConfig()
    m, d, g, dyn = control.motor, control.drivetrain, control.geometry, control.dynamics
    data = base.model_dump()
    data["motor"].update(
        resistance_ohm=m.resistance_ohm,
        torque_constant_nm_per_a=m.back_emf_v_per_radps,
        supply_voltage_v=m.supply_voltage_v,
    )
    data["drivetrain"].update(
        gear_ratio=d.gear_ratio,
        gear_efficiency=d.gear_efficiency,
        wheel_radius_m=g.wheel_radius_m * wheel_radius_factor,
    )
    r_l = g.radius_left_m * wheel_radius_factor * wheel_radius_left_factor
    r_r = g.radius_right_m * wheel_radius_factor * wheel_radius_right_factor
    if r_l != data["drivetrain"]["wheel_radius_m"] or r_r != data["drivetrain"]["wheel_radius_m"]:
        data["drivetrain"].update(wheel_radius_left_m=r_l, wheel_radius_right_m=r_r)
    data["body"].update(
        mass_kg=dyn.mass_kg * mass_factor,
        inertia_kgm2=dyn.inertia_kgm2 * inertia_factor,
        wheelbase_m=g.wheelbase_m * wheelbase_factor,
        viscous_linear_n_per_mps=dyn.viscous_linear_n_per_mps,
        viscous_angular_nm_per_radps=dyn.viscous_angular_nm_per_radps,
    )
    data["encoder"].update(
        counts_per_motor_rev=control.encoder.counts_per_motor_rev,
        counter_bits=control.encoder.counter_bits,
    )
    return PlantConfig.model_validate(data)  # validated: a bad factor fails here


def effective_mass_kg(plant: PlantConfig) -> float:
    """The mass the daemon's model m dv/dt = (tau_l + tau_r) / r - ... stands for: the body's
    plus the wheels' and rotors' inertia seen at the rims (2 (J_wheel + N^2 J_rotor) / r^2),
    which the same torques must also accelerate [kg]."""
    return plant.body.mass_kg + 2.0 * _rim_mass_kg(plant)


def effective_inertia_kgm2(plant: PlantConfig) -> float:
    """The yaw inertia the daemon's model stands for: the body's about the axle midpoint plus
    each wheel's rim mass at b/2 from it [kg*m^2]."""
    half_b = 0.5 * plant.body.wheelbase_m
    return plant.body.inertia_kgm2 + 2.0 * _rim_mass_kg(plant) * half_b * half_b


def _rim_mass_kg(plant: PlantConfig) -> float:
    """One wheel's drivetrain inertia as a mass at its rim, mu_w of the plant's model [kg]."""
    d = plant.drivetrain
    j = d.wheel_inertia_kgm2 + d.gear_ratio**2 * plant.motor.rotor_inertia_kgm2
    r = 0.5 * (d.radius_left_m + d.radius_right_m)
    return j / r**2
