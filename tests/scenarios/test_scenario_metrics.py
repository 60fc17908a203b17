"""Each paper scenario meets its stated bounds, for several seeds.

The bounds are the goals in each scenario's metric specs (what the report prints as "goal")
plus the issue's relational claims, asserted explicitly here. Seeds: 3 for the cheap
scenarios, 2 for the expensive ones (setpoint, model-error, gain-tradeoff: ~3-10 s each).
"""

from __future__ import annotations

import math

import pytest

from sim.scenarios_lib import SCENARIOS

pytestmark = pytest.mark.slow  # live processes or long runs: not in the fast lane

CHEAP_SEEDS = (1, 2, 3)
COSTLY_SEEDS = (1, 2)


def _assert_goals(result):
    """Every metric with a goal meets it; report the failures together."""
    spec = SCENARIOS[result.name]
    failed = {
        m.key: (result.metrics[m.key], str(m.goal))
        for m in spec.metrics
        if m.goal is not None and not m.goal.holds(result.metrics[m.key])
    }
    assert not failed, f"{result.name} seed {result.seed}: {failed}"


@pytest.mark.parametrize("seed", CHEAP_SEEDS)
def test_filter_beats_raw_vision_and_odometry(scenario_run, seed):
    r = scenario_run("filter-test", seed)
    _assert_goals(r)
    m = r.metrics
    assert m["estimate_rms_m"] < 0.5 * m["vision_rms_m"]  # the filter beats raw vision
    # The camera really is as noisy as configured (1 cm per axis: ~1.4 cm in 2-D).
    assert 0.011 < m["vision_rms_m"] < 0.018
    # Dead reckoning alone drifts (2 % wheel error); the fused estimate does not.
    assert m["odometry_final_error_m"] > 0.02 > m["estimate_final_error_m"]


@pytest.mark.parametrize("seed", COSTLY_SEEDS)
def test_setpoint_arrives_fast_and_holds_the_pose_with_and_without_the_cable(scenario_run, seed):
    r = scenario_run("setpoint", seed)
    _assert_goals(r)  # the targets: ratio <= 1.5, 2 mm, 3 mm, 0.02 rad
    m = r.metrics
    assert m["time_to_pose_ratio"] <= 1.5
    assert m["final_error_m"] <= 0.002 and m["final_heading_error_rad"] <= 0.02
    assert m["final_error_cable_m"] <= 0.003 and m["final_heading_error_cable_rad"] <= 0.02
    # No reference time is beaten (it is a lower bound), and every start got there.
    assert 1.0 < m["time_to_pose_ratio"] <= m["time_to_pose_ratio_p90"] < math.inf
    assert 0.0 < m["settle_time_s"] < 6.0


@pytest.mark.parametrize("seed", CHEAP_SEEDS)
def test_setvelocity_recovers_from_wheel_blocks_and_blackout(scenario_run, seed):
    r = scenario_run("setvelocity-disturbed", seed)
    _assert_goals(r)
    m = r.metrics
    assert m["recovered"] is True
    # The blocks really disturb the robot (several cm), and it stays bounded.
    assert 0.03 < m["max_lateral_deviation_m"] < 0.15
    assert m["heading_rms_after_recovery_rad"] < 0.02
    assert m["estimate_error_max_m"] < 0.02


@pytest.mark.parametrize("seed", CHEAP_SEEDS)
def test_setvelocity_sequence_settles_heading(scenario_run, seed):
    r = scenario_run("setvelocity-sequence", seed)
    _assert_goals(r)
    m = r.metrics
    assert math.isfinite(m["heading_settle_time_s"]) and m["heading_settle_time_s"] < 3.5
    assert m["speed_error_rms_mps"] < 0.01


@pytest.mark.parametrize("seed", COSTLY_SEEDS)
def test_adaptation_converges_to_the_model_parameters_and_beats_the_fixed_model(scenario_run, seed):
    r = scenario_run("model-error", seed)
    _assert_goals(r)  # m and I within 10 % for the heavy and the light robot, RMS < 1.9 mm
    m = r.metrics
    assert m["tracking_rms_adaptive_m"] < 0.7 * m["tracking_rms_fixed_m"]
    for case in ("heavy", "light"):
        assert m[f"mass_final_kg_{case}"] == pytest.approx(m[f"mass_effective_kg_{case}"], rel=0.1)
        assert m[f"inertia_final_kgm2_{case}"] == pytest.approx(
            m[f"inertia_effective_kgm2_{case}"], rel=0.1
        )
    # The light robot really is light: its estimate left the nominal 1.5 kg for the truth.
    assert m["mass_final_kg_light"] < 0.9


@pytest.mark.parametrize("seed", COSTLY_SEEDS)
def test_gain_tradeoff_larger_ky_smaller_error_larger_overshoot(scenario_run, seed):
    r = scenario_run("gain-tradeoff", seed)
    _assert_goals(r)
    m = r.metrics
    assert m["final_error_trend_holds"] is True and m["overshoot_trend_holds"] is True
    # The trade-off at its ends, without tolerances: the softest gain leaves several cm and
    # does not overshoot, the hardest leaves a few mm and overshoots by centimetres.
    assert m["final_error_m_ky10"] > 0.02 > 0.008 > m["final_error_m_ky320"]
    assert m["overshoot_m_ky10"] < 0.002 and m["overshoot_m_ky320"] > 0.015


def test_calibration_recovers_the_mis_built_robots_geometry_and_dynamics(scenario_run):
    # One seed (about a minute: 4 UMBmark squares and the excitation moves in lock-step);
    # racbot-sim scenario calibration --seed 2/3 gives the others.
    r = scenario_run("calibration", 1)
    _assert_goals(r)  # the 0.3 % (radii, wheelbase) and 5 % (mass, inertia)
    m = r.metrics
    for key in ("wheel_radius_left_error", "wheel_radius_right_error", "wheelbase_error"):
        assert m[key] < 0.003, key
    assert m["mass_error"] < 0.05 and m["inertia_error"] < 0.05
    # The least squares beat the adaptive layer's own estimates on the same run.
    assert m["mass_error"] < m["adaptive_mass_error"]
    assert m["inertia_error"] < m["adaptive_inertia_error"]
