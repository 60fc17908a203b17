"""StepOutput field by field: every named field holds the quantity of that name.

One tick after a reset is recomputed here block by block (the order of CONTROL.md's chain)
and compared with ``out._asdict()`` by name, bit for bit. The cases are chosen so that any
two fields of the same type differ in at least one of them: a constructor call that swapped
two such fields (or a StepOutput whose fields were reordered under a positional call) fails.
"""

from __future__ import annotations

import itertools
import math
import typing
from typing import Any

import pytest

from racbotd.config import (
    AdaptiveConfig,
    ControlConfig,
    DynamicsConfig,
    KinematicControllerConfig,
)
from racbotd.control import (
    AdaptiveDynamics,
    ControlStep,
    DeadReckoning,
    KanayamaController,
    Pose,
    ReferenceSample,
    StepMode,
    StepOutput,
    TorqueToDuty,
    VelocityLimiter,
    WheelEncoders,
    pose_error,
)

START = Pose(0.12, -0.34, 0.56)
T0 = 2.0
DT = 0.001
C0 = (2**32 - 1000, 777)  # counter values at the reset (the left one wraps this tick)
SAME_TYPE_PAIRS = [
    (a, b)
    for a, b in itertools.combinations(StepOutput._fields, 2)
    if typing.get_type_hints(StepOutput)[a] is typing.get_type_hints(StepOutput)[b]
]

CASES: dict[str, tuple[ControlConfig, tuple[int, int], ReferenceSample]] = {
    # tracking: the acceleration limit acts on the first tick, nothing saturates
    "tracking": (
        ControlConfig(),
        (C0[0] + 9, C0[1] + 14),
        ReferenceSample(0.13, -0.335, 0.58, 0.21, 0.37, 0.05, -0.07),
    ),
    # far from the reference, fast: the motor block saturates and adaptation freezes
    "saturated": (
        ControlConfig(dynamics=DynamicsConfig(feedforward_time_constant_s=0.0)),
        (C0[0] - 300, C0[1] - 150),  # the wheels spin backwards: a large speed error
        ReferenceSample(1.9, 0.8, -2.5, 0.9, -3.0),
    ),
    # adaptation off: frozen without saturation
    "adaptation off": (
        ControlConfig(
            adaptive=AdaptiveConfig(enabled=False),
            kinematic=KinematicControllerConfig(max_accel_mps2=2.5),  # v_d is not 1 m/s2 * dt
        ),
        (C0[0] - 5, C0[1] + 3),
        ReferenceSample(0.11, -0.345, 0.55, 0.08, -0.2, 0.01, 0.02),
    ),
}


def _estimates(dyn: AdaptiveDynamics) -> dict[str, float]:
    """The adaptive estimates, as every output (zero or not) reports them."""
    return {
        "mass_kg": dyn.m_hat,
        "inertia_kgm2": dyn.i_hat,
        "friction_linear_n_per_mps": dyn.cv_hat,
        "friction_angular_nm_per_radps": dyn.cw_hat,
        "bias_force_n": dyn.dv_hat,
        "bias_torque_nm": dyn.dw_hat,
    }


def _expected(cfg: ControlConfig, counts: tuple[int, int], ref: ReferenceSample) -> dict[str, Any]:
    """The tick after ``reset(*C0, T0, START)``, each quantity from its own block."""
    t = T0 + DT
    dt = t - T0  # not DT: what the step sees
    enc = WheelEncoders(cfg.encoder, cfg.drivetrain, cfg.geometry)
    enc.reset(*C0)
    d_l, d_r, s_l, s_r = enc.update(*counts, dt, 0.0, 0.0, elapsed_s=dt)
    odo = DeadReckoning(cfg.geometry.wheelbase_m)
    odo.reset(START, T0)
    x, y, h = odo.propagate(d_l, d_r, t)
    v = 0.5 * (s_l + s_r)
    w = (s_r - s_l) / cfg.geometry.wheelbase_m
    x_e, y_e, h_e = pose_error(x, y, h, ref.x_m, ref.y_m, ref.h_rad)
    v_cmd, w_cmd = KanayamaController(cfg.kinematic).command(x_e, y_e, h_e, ref.v_mps, ref.w_radps)
    v_d, w_d, dv_d, dw_d, limited = VelocityLimiter(cfg.kinematic, cfg.geometry).limit(
        v_cmd, w_cmd, dt
    )
    dv_raw, dw_raw = dv_d, dw_d
    tau_ff = cfg.dynamics.feedforward_time_constant_s
    if tau_ff > 0.0:
        k = dt / (tau_ff + dt)
        dv_d = 0.0 + (dv_d - 0.0) * k
        dw_d = 0.0 + (dw_d - 0.0) * k
    dyn = AdaptiveDynamics(cfg.dynamics, cfg.adaptive, cfg.geometry)
    tau_l, tau_r, _, _ = dyn.torques(v_d, w_d, dv_d, dw_d, v, w, dv_raw, dw_raw)
    inv_r = 1.0 / cfg.geometry.wheel_radius_m
    mc = TorqueToDuty(cfg.motor, cfg.drivetrain).command(tau_l, tau_r, s_l * inv_r, s_r * inv_r)
    frozen = not dyn.adapt(dt, mc.saturated, mc.scale)
    return {
        "pwm_word_left": mc.word_left,
        "pwm_word_right": mc.word_right,
        "duty_left": mc.duty_left,
        "duty_right": mc.duty_right,
        "current_left_a": mc.current_left_a,
        "current_right_a": mc.current_right_a,
        "torque_left_nm": tau_l * mc.scale,
        "torque_right_nm": tau_r * mc.scale,
        "time_s": t,
        "dt_s": dt,
        "mode": StepMode.TRACK,
        "x_m": x,
        "y_m": y,
        "h_rad": h,
        "ref_x_m": ref.x_m,
        "ref_y_m": ref.y_m,
        "ref_h_rad": ref.h_rad,
        "ref_v_mps": ref.v_mps,
        "ref_w_radps": ref.w_radps,
        "x_e_m": x_e,
        "y_e_m": y_e,
        "h_e_rad": h_e,
        "v_cmd_mps": v_cmd,
        "w_cmd_radps": w_cmd,
        "v_d_mps": v_d,
        "w_d_radps": w_d,
        "dv_d_mps2": dv_d,
        "dw_d_radps2": dw_d,
        "v_mps": v,
        "w_radps": w,
        "wheel_speed_left_mps": s_l,
        "wheel_speed_right_mps": s_r,
        **_estimates(dyn),
        "actuator_scale": mc.scale,
        "velocity_limited": limited,
        "saturated": mc.saturated,
        "adaptation_frozen": frozen,
        "fault": False,
    }


def _same(a: object, b: object) -> bool:
    """Equal, bit for bit where floats (NaN equals NaN), and of the same type."""
    if type(a) is not type(b):
        return False
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    return a == b


def _mismatches(out: StepOutput, expected: dict[str, Any]) -> list[str]:
    assert list(expected) == list(StepOutput._fields)
    got = out._asdict()
    return [f"{k}: {got[k]!r} != {v!r}" for k, v in expected.items() if not _same(got[k], v)]


def _step(cfg: ControlConfig, counts: tuple[int, int], ref: ReferenceSample) -> StepOutput:
    ctrl = ControlStep(cfg)
    ctrl.reset(*C0, T0, START)
    return ctrl.step(*counts, T0 + DT, ref)


@pytest.mark.parametrize("case", CASES)
def test_a_tracking_tick_names_every_field(case: str) -> None:
    assert _mismatches(_step(*CASES[case]), _expected(*CASES[case])) == []


def test_the_cases_tell_every_two_fields_of_one_type_apart() -> None:
    outputs = {case: _step(*args) for case, args in CASES.items()}
    expected = {case: _expected(*args) for case, args in CASES.items()}
    assert expected["saturated"]["saturated"] and not expected["tracking"]["saturated"]
    for a, b in SAME_TYPE_PAIRS:
        caught = [
            case
            for case, out in outputs.items()
            if _mismatches(out._replace(**{a: getattr(out, b), b: getattr(out, a)}), expected[case])
        ]
        assert caught, f"no case tells {a} and {b} apart"


def _zero(
    mode: StepMode, time_s: float, dt_s: float, pose: Pose, dyn: AdaptiveDynamics
) -> dict[str, Any]:
    n = math.nan
    return {
        "pwm_word_left": 0,
        "pwm_word_right": 0,
        "duty_left": 0.0,
        "duty_right": 0.0,
        "current_left_a": 0.0,
        "current_right_a": 0.0,
        "torque_left_nm": 0.0,
        "torque_right_nm": 0.0,
        "time_s": time_s,
        "dt_s": dt_s,
        "mode": mode,
        "x_m": pose.x_m,
        "y_m": pose.y_m,
        "h_rad": pose.h_rad,
        "ref_x_m": n,
        "ref_y_m": n,
        "ref_h_rad": n,
        "ref_v_mps": n,
        "ref_w_radps": n,
        "x_e_m": n,
        "y_e_m": n,
        "h_e_rad": n,
        "v_cmd_mps": 0.0,
        "w_cmd_radps": 0.0,
        "v_d_mps": 0.0,
        "w_d_radps": 0.0,
        "dv_d_mps2": 0.0,
        "dw_d_radps2": 0.0,
        "v_mps": n,
        "w_radps": n,
        "wheel_speed_left_mps": n,
        "wheel_speed_right_mps": n,
        **_estimates(dyn),
        "actuator_scale": 0.0,
        "velocity_limited": False,
        "saturated": False,
        "adaptation_frozen": True,
        "fault": mode == StepMode.FAULT,
    }


def test_the_zero_output_names_every_field() -> None:
    cfg, counts, ref = CASES["tracking"]
    ctrl = ControlStep(cfg, DeadReckoning(cfg.geometry.wheelbase_m, START))
    first = ctrl.step(*C0, T0, ref)  # no reset yet: latches, commands nothing
    assert _mismatches(first, _zero(StepMode.INIT, T0, 0.0, START, ctrl.dynamics)) == []
    ctrl.step(*counts, T0 + DT, ref)  # adapts: the zero output carries the new estimates
    late = ctrl.step(counts[0] + 1, counts[1] + 1, T0, ref)  # time went backwards
    pose = ctrl.estimator.pose
    assert pose != START
    zero = _zero(StepMode.FAULT, T0, T0 - (T0 + DT), pose, ctrl.dynamics)
    assert ctrl.dynamics.dv_hat != 0.0  # the bias learns from the first tick on
    assert _mismatches(late, zero) == []
