"""Physics sanity of the full plant: friction, steady speed, rotation, energy, encoders,
blocked wheel, slip, cable, and the fast path against the general one."""

from __future__ import annotations

import itertools
import math

import pytest

from racbotd.config import ControlConfig, DynamicsConfig
from sim.disturbances import BlockWheel, CableForce, ExternalForce, WheelSlip
from sim.plant import Plant
from sim.plant_config import PlantConfig, plant_config_from_control

TICK = 0.001


def run(plant, seconds, duty_l=0.0, duty_r=0.0, enabled=True, each=None):
    for _ in range(round(seconds / TICK)):
        plant.advance(TICK, duty_l, duty_r, enabled, enabled)
        if each is not None:
            each(plant)


def test_coasting_slows_by_friction_and_stops():
    plant = Plant()
    plant.set_twist(0.5, 0.0)
    speeds = []
    run(plant, 15.0, enabled=False, each=lambda p: speeds.append(p.state.v_mps))
    assert all(b <= a + 1e-15 for a, b in itertools.pairwise(speeds))
    assert speeds[999] < 0.45  # visibly slower after 1 s
    assert abs(speeds[-1]) < 1e-3  # and at rest at the end (Coulomb friction, smoothed)
    assert max(abs(plant.state.current_left_a), abs(plant.state.current_right_a)) == 0.0


def _predicted_steady_speed(cfg: PlantConfig, duty: float) -> float:
    """Force balance of the motor, gearbox, wheel, body and castor at constant speed."""
    m, d, b, eps = cfg.motor, cfg.drivetrain, cfg.body, cfg.integrator.coulomb_smoothing_mps
    n, r = d.gear_ratio, d.wheel_radius_m

    def net_force(v):
        current = (duty * m.supply_voltage_v - m.torque_constant_nm_per_a * n * v / r) / (
            m.resistance_ohm
        )
        current = max(-m.current_limit_a, min(m.current_limit_a, current))
        smooth = v / math.sqrt(v * v + eps * eps)
        wheel = (d.gear_efficiency * n * m.torque_constant_nm_per_a * current) / r
        wheel -= n * m.coulomb_friction_nm / r * smooth
        return 2.0 * wheel - b.viscous_linear_n_per_mps * v - b.castor_drag_n * smooth

    lo, hi = 1e-6, 10.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if net_force(mid) > 0 else (lo, mid)
    return lo


@pytest.mark.parametrize("duty", [0.2, 0.6])
def test_constant_duty_reaches_the_predicted_steady_speed(duty):
    plant = Plant()
    run(plant, 15.0, duty, duty)  # ~9 mechanical time constants (m_eff / c = 1.7 s)
    expected = _predicted_steady_speed(plant.config, duty)
    assert plant.state.v_mps == pytest.approx(expected, rel=2e-3)
    assert plant.state.y_m == 0.0 and plant.state.h_rad == 0.0


def test_pure_rotation_keeps_position_fixed():
    plant = Plant(x_m=0.3, y_m=-0.2, h_rad=1.0)
    run(plant, 3.0, -0.4, 0.4)
    s = plant.state
    assert abs(s.x_m - 0.3) < 1e-12 and abs(s.y_m + 0.2) < 1e-12
    assert s.w_radps > 1.0 and abs(s.v_mps) < 1e-12  # turns left (CCW) fast, no drift


@pytest.mark.parametrize("enabled", [False, True], ids=["bridge-off", "zero-duty-braking"])
def test_energy_does_not_grow_without_input(enabled):
    plant = Plant()
    plant.set_twist(0.6, 3.0)
    energies = [plant.kinetic_energy_j()]
    run(plant, 4.0, enabled=enabled, each=lambda p: energies.append(p.kinetic_energy_j()))
    assert all(b <= a * (1 + 1e-12) for a, b in itertools.pairwise(energies))
    assert energies[-1] < 0.5 * energies[0]


def test_encoder_count_rate_at_a_known_wheel_speed():
    frictionless = PlantConfig.model_validate(
        {
            "body": {
                "viscous_linear_n_per_mps": 0.0,
                "viscous_angular_nm_per_radps": 0.0,
                "castor_drag_n": 0.0,
            },
            "motor": {"coulomb_friction_nm": 0.0},
        }
    )
    start = (2**32 - 1000, 5)
    plant = Plant(frictionless, encoder_power_up=start)
    plant.set_twist(0.25, 0.0)
    run(plant, 2.0, enabled=False)  # bridges off, no friction: constant speed
    assert plant.state.v_mps == pytest.approx(0.25, abs=1e-12)
    counts_per_m = 2048 * 3.71 / (2 * math.pi * 0.03)
    expected = 0.25 * 2.0 * counts_per_m  # 20 155.6 counts
    left, right = plant.encoder_counts()
    assert ((left - start[0]) % 2**32) == pytest.approx(expected, abs=1.0)
    assert left < start[0]  # wrapped through 2**32
    assert right - start[1] == pytest.approx(expected, abs=1.0)


def test_blocked_wheel_stays_blocked_and_the_robot_pivots_about_it():
    plant = Plant(schedule=[BlockWheel("left", 0.5, 2.0)])
    run(plant, 0.5, 0.5, 0.5)
    moving = plant.encoder_positions()[0]
    run(plant, 0.001, 0.5, 0.5)
    held = plant.encoder_positions()[0]
    s = plant.state
    hb = 0.075
    contact = (s.x_m - hb * math.sin(s.h_rad), s.y_m + hb * math.cos(s.h_rad))
    history = []
    run(plant, 1.49, 0.5, 0.5, each=lambda p: history.append(p.state))
    assert all(st.blocked_left and st.wheel_rim_speed_left_mps == 0.0 for st in history)
    assert plant.encoder_positions()[0] == held and held >= moving
    for st in history:
        c = (st.x_m - hb * math.sin(st.h_rad), st.y_m + hb * math.cos(st.h_rad))
        assert math.dist(c, contact) < 1e-6  # the left contact does not move (1 um: O(h^2))
    assert (
        history[-1].h_unwrapped_rad - s.h_unwrapped_rad > 0.5
    )  # right wheel drives: turns CCW about it
    assert abs(history[-1].current_left_a) == pytest.approx(0.2, rel=1e-6)  # stalled: 6 V / 30 ohm
    run(plant, 0.5, 0.5, 0.5)
    assert plant.encoder_positions()[0] > held + 1000  # released: rolls again


def test_wheel_on_ice_spins_and_the_robot_turns():
    plant = Plant(schedule=[WheelSlip("left", 0.0, 5.0, factor=0.0)])
    run(plant, 1.0, 0.5, 0.5)
    s = plant.state
    assert s.slipping_left and not s.slipping_right
    contact_l = s.v_mps - 0.075 * s.w_radps
    assert s.wheel_rim_speed_left_mps > contact_l + 0.5  # spins far faster than the ground
    assert s.w_radps > 0.5  # only the right wheel (at y = -b/2) pushes: turns CCW


def test_traction_limit_caps_the_acceleration():
    limited = PlantConfig.model_validate(
        {"contact": {"traction_limited": True, "friction_coefficient": 0.02}}
    )
    plant = Plant(limited)
    run(plant, 0.05, 1.0, 1.0)
    mu_n = 0.02 * 0.5 * 1.5 * 9.81 * 0.75
    assert plant.state.slipping_left and plant.state.slipping_right
    # Traction-limited: at most 2 mu N / m (less the castor's drag), whatever the motors do.
    assert (2 * mu_n - 0.05) / 1.5 * 0.05 < plant.state.v_mps < 2 * mu_n / 1.5 * 0.05


def test_cable_pulling_back_lowers_the_speed():
    free = Plant()
    cable = Plant(schedule=[CableForce(0.0, 100.0, anchor_x_m=-3.0, anchor_y_m=0.0, tension_n=0.3)])
    run(free, 6.0, 0.3, 0.3)
    run(cable, 6.0, 0.3, 0.3)
    assert cable.state.v_mps < free.state.v_mps - 0.1
    assert abs(cable.state.y_m) < 1e-9  # cable along the path: no turn


def test_external_force_in_robot_frame_off_centre_turns_the_robot():
    push = ExternalForce(0.0, 1.0, fx_n=0.5, fy_n=0.0, frame="robot", point_robot_m=(0.0, -0.05))
    plant = Plant(schedule=[push])
    run(plant, 1.0)
    assert plant.state.v_mps > 0.1 and plant.state.w_radps > 0.1  # push right of centre: CCW


def test_fast_path_equals_the_general_rolling_path_bit_for_bit():
    fast = Plant()
    slow = Plant(schedule=[ExternalForce(0.0, 10.0, 0.0, 0.0)])  # forces the per-sub-step path
    for k in range(2000):
        d = 0.8 * math.sin(k * 0.004)
        fast.advance(TICK, d, 0.5 * d)
        slow.advance(TICK, d, 0.5 * d)
    assert fast.state == slow.state


def test_plant_from_control_config_applies_mismatch_factors():
    cfg = ControlConfig(dynamics=DynamicsConfig(mass_kg=2.0))
    p = plant_config_from_control(
        cfg, mass_factor=1.2, inertia_factor=0.5, wheel_radius_factor=1.01, wheelbase_factor=0.98
    )
    assert p.body.mass_kg == pytest.approx(2.4) and p.body.inertia_kgm2 == pytest.approx(0.003)
    assert p.drivetrain.wheel_radius_m == pytest.approx(0.0303)
    assert p.body.wheelbase_m == pytest.approx(0.147)
    assert p.motor.torque_constant_nm_per_a == pytest.approx(1 / 48.7)
    assert plant_config_from_control(ControlConfig()) == PlantConfig()
    with pytest.raises(ValueError):
        plant_config_from_control(cfg, mass_factor=-1.0)


def _unequal_wheels() -> PlantConfig:
    return plant_config_from_control(
        ControlConfig(), wheel_radius_left_factor=0.985, wheel_radius_right_factor=1.015
    )


def test_unequal_wheels_curve_at_equal_duty_and_each_rim_moves_by_its_own_radius():
    plant = Plant(_unequal_wheels(), encoder_power_up=(0, 0))
    run(plant, 3.0, 0.4, 0.4)
    a = plant.state
    plant.advance(TICK, 0.4, 0.4)
    b = plant.state
    assert abs(b.h_rad) > 0.05  # equal duty, unequal wheels: the robot curves
    d = plant.config.drivetrain
    for rim, angle_a, angle_b, radius in (
        (
            b.wheel_rim_speed_left_mps,
            a.wheel_angle_left_rad,
            b.wheel_angle_left_rad,
            d.radius_left_m,
        ),
        (
            b.wheel_rim_speed_right_mps,
            a.wheel_angle_right_rad,
            b.wheel_angle_right_rad,
            d.radius_right_m,
        ),
    ):
        assert (angle_b - angle_a) / TICK * radius == pytest.approx(rim, rel=1e-3)
    left, right = plant.encoder_counts()
    counts_per_rad = 2048 * 3.71 / (2 * math.pi)
    assert left / counts_per_rad == pytest.approx(b.wheel_angle_left_rad, abs=1e-3)
    assert right / counts_per_rad == pytest.approx(b.wheel_angle_right_rad, abs=1e-3)


def test_fast_path_equals_the_general_path_with_unequal_wheels():
    fast = Plant(_unequal_wheels())
    slow = Plant(_unequal_wheels(), schedule=[ExternalForce(0.0, 10.0, 0.0, 0.0)])
    for k in range(2000):
        d = 0.8 * math.sin(k * 0.004)
        fast.advance(TICK, d, 0.5 * d)
        slow.advance(TICK, d, 0.5 * d)
    assert fast.state == slow.state
    energies = []
    coast = Plant(_unequal_wheels())
    coast.set_twist(0.5, 2.0)
    run(coast, 2.0, enabled=False, each=lambda p: energies.append(p.kinetic_energy_j()))
    assert all(b <= a * (1 + 1e-12) for a, b in itertools.pairwise(energies))
