"""setPoint's final law on the rigid-body plant: a goal behind is reached backwards, and the
reached pose is held against a constant pull (integral action), not left a radius away."""

from __future__ import annotations

import math

from racbotd.config import AdaptiveConfig, ControlConfig, PointStabilisationConfig
from racbotd.control import ControlStep, FixedPointTarget, Pose, StepMode, wrap_angle
from sim.rigid_body import PlantParameters, PlantState, advance, encoder_counts

TICK_S = 1e-3


def _run(
    target: FixedPointTarget,
    duration_s: float,
    config: ControlConfig | None = None,
    pull_n: float = 0.0,
    twist_nm: float = 0.0,
) -> tuple[PlantState, list]:
    """1 kHz control; ``pull_n`` pushes along the robot's heading (negative: backwards) and
    ``twist_nm`` turns it, both as wheel-torque offsets the controller does not know."""
    p = PlantParameters()
    cfg = config or ControlConfig()
    state = PlantState()
    ctrl = ControlStep(cfg)
    ctrl.reset(*encoder_counts(p, state), 0.0, Pose(0.0, 0.0, 0.0))
    # F = (tau_l + tau_r) / r and T = b (tau_r - tau_l) / (2 r): the offsets of each wheel.
    common = 0.5 * pull_n * p.wheel_radius_m
    diff = twist_nm * p.wheel_radius_m / p.wheelbase_m
    tau_l = tau_r = 0.0
    outs = []
    for k in range(1, round(duration_s / TICK_S) + 1):
        state = advance(p, state, tau_l + common - diff, tau_r + common + diff, TICK_S)
        out = ctrl.step(*encoder_counts(p, state), k * TICK_S, target.sample(k * TICK_S))
        tau_l, tau_r = out.torque_left_nm, out.torque_right_nm
        outs.append(out)
    return state, outs


def test_a_goal_behind_is_reached_backwards_without_turning_round():
    target = FixedPointTarget(-0.3, 0.02, 0.0)
    final, outs = _run(target, 6.0)
    assert max(o.v_d_mps for o in outs) < 0.01  # never drives forwards
    assert max(abs(wrap_angle(o.h_rad)) for o in outs) < 0.6  # never turns round
    assert math.hypot(final.x_m + 0.3, final.y_m - 0.02) < 0.002
    assert abs(wrap_angle(final.h_rad)) < 0.02


def _held_error(config: ControlConfig | None = None) -> tuple[float, float, list]:
    final, outs = _run(FixedPointTarget(0.3, 0.0, 0.0), 10.0, config, pull_n=-0.5, twist_nm=0.01)
    return math.hypot(final.x_m - 0.3, final.y_m), abs(wrap_angle(final.h_rad)), outs


def test_the_reached_pose_is_held_against_a_constant_pull_and_twist():
    position_m, heading_rad, outs = _held_error()
    assert position_m < 0.001 and heading_rad < 0.005
    assert outs[-1].mode == StepMode.ARRIVED
    tail = outs[-2000:]
    assert all(o.mode == StepMode.ARRIVED for o in tail)  # no hunting between phases


def test_without_integral_action_the_pull_leaves_the_robot_off_the_goal():
    # The comparison that gives the test above its meaning: proportional hold, the slow bias
    # of before; the 0.5 N pull then leaves millimetres and the twist a visible heading error.
    weak = ControlConfig(
        point=PointStabilisationConfig(
            hold_integral_gain_per_s2=0.0, align_integral_gain_per_s2=0.0
        ),
        adaptive=AdaptiveConfig(rate_bias_force=0.0, rate_bias_torque=0.0),
    )
    position_m, heading_rad, _ = _held_error(weak)
    assert position_m > 0.003 or heading_rad > 0.01


def test_a_goal_reached_to_the_side_is_approached_again_from_behind_without_spinning():
    # 3 mm to the left, inside the arrive radius: the hold cannot correct it (it acts along
    # the heading only) and the polar law alone would turn the robot towards it, ~90 deg.
    final, outs = _run(FixedPointTarget(0.0, 0.003, 0.0), 6.0)
    assert max(abs(wrap_angle(o.h_rad)) for o in outs) < 0.3
    assert min(o.x_m for o in outs) < -0.02  # it backed off along the heading
    assert math.hypot(final.x_m, final.y_m - 0.003) < 0.001
    assert abs(wrap_angle(final.h_rad)) < 0.02
    assert outs[-1].mode == StepMode.ARRIVED
