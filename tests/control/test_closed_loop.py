"""ControlStep end to end against the rigid-body plant; faults; MRAC with wrong m and I."""

from __future__ import annotations

import math
from itertools import pairwise

import pytest

from racbotd.config import AdaptiveConfig, ControlConfig, MotorConfig
from racbotd.control import (
    ControlStep,
    FixedPointTarget,
    Pose,
    ReferenceSample,
    StepMode,
    circular_arc,
    straight_line,
    wrap_angle,
)
from sim.rigid_body import PlantParameters, PlantState, advance, encoder_counts
from tests.control.helpers import rms, run_closed_loop


def _assert_actuation_safe(outs, cfg=None):
    m = (cfg or ControlConfig()).motor
    for o in outs:
        for d, i in ((o.duty_left, o.current_left_a), (o.duty_right, o.current_right_a)):
            assert abs(d) <= 1.0 and abs(i) <= m.max_current_a * (1 + 1e-9)
            assert abs(d * m.supply_voltage_v * i) <= m.max_power_w * (1 + 1e-9)


@pytest.mark.parametrize(
    "ref",
    [straight_line(Pose(0.0, 0.1, 0.3), 0.3), circular_arc(Pose(0.0, -0.05, 0.2), 0.3, 0.5)],
    ids=["line", "arc"],
)
@pytest.mark.slow
def test_tracking_from_initial_error_converges(ref):
    final, outs, _ = run_closed_loop(ref.sample, 6.0)
    assert all(o.mode == StepMode.TRACK for o in outs)
    o = outs[-1]
    assert abs(o.x_e_m) < 2e-3 and abs(o.y_e_m) < 2e-3 and abs(o.h_e_rad) < 5e-3
    assert abs(o.x_m - final.x_m) < 1e-3 and abs(o.y_m - final.y_m) < 1e-3  # odometry
    _assert_actuation_safe(outs)


@pytest.mark.parametrize("heading", [None, math.pi / 2, -2.5])
@pytest.mark.slow
def test_set_point_converges_without_chattering(heading):
    target = FixedPointTarget(0.8, -0.4, heading)
    final, outs, _ = run_closed_loop(target.sample, 8.0)
    assert math.hypot(final.x_m - 0.8, final.y_m + 0.4) < 0.02
    if heading is not None:
        assert abs(wrap_angle(final.h_rad - heading)) < 0.05
    modes = [o.mode for o in outs]
    assert modes[-1] == StepMode.ARRIVED
    assert sum(a != b for a, b in pairwise(modes)) <= 2  # APPROACH -> (ALIGN) -> ARRIVED
    tail = outs[-1000:]
    # At rest only the velocity loop's dither on encoder quantisation remains: zero on
    # average, under 2 % duty per wheel at its peak (no hunting, no mode chattering).
    assert abs(sum(o.pwm_word_left + o.pwm_word_right for o in tail)) / len(tail) < 50
    assert max(abs(o.pwm_word_left) + abs(o.pwm_word_right) for o in tail) < 1300
    assert abs(final.v_mps) < 1e-3 and abs(final.w_radps) < 1e-2
    _assert_actuation_safe(outs)


def _exciting_reference():
    """Twist with sinusoidal v and w, pose integrated exactly alongside (setVelocity-like)."""
    state = {"t": 0.0, "x": 0.0, "y": 0.0, "h": 0.0}

    def sample(t: float) -> ReferenceSample:
        dt = t - state["t"]
        v = 0.3 + 0.2 * math.sin(math.pi * t)
        w = 1.5 * math.sin(0.6 * math.pi * t)
        state["x"] += v * math.cos(state["h"]) * dt
        state["y"] += v * math.sin(state["h"]) * dt
        state["h"] += w * dt
        state["t"] = t
        return ReferenceSample(state["x"], state["y"], wrap_angle(state["h"]), v, w)

    return sample


@pytest.mark.parametrize(("mass_f", "inertia_f"), [(1.5, 1.5), (0.5, 0.5), (1.5, 0.5), (0.5, 1.5)])
@pytest.mark.slow
def test_adaptation_converges_and_beats_fixed_model(mass_f, inertia_f):
    plant = PlantParameters(mass_kg=1.5 * mass_f, inertia_kgm2=0.006 * inertia_f)
    results = {}
    for enabled in (True, False):
        cfg = ControlConfig(adaptive=AdaptiveConfig(enabled=enabled))
        _, outs, states = run_closed_loop(_exciting_reference(), 10.0, plant=plant, config=cfg)
        e = [s.v_mps - o.v_d_mps for o, s in zip(outs, states, strict=True)]
        ew = [s.w_radps - o.w_d_radps for o, s in zip(outs, states, strict=True)]
        results[enabled] = (rms(e[:2000]), rms(e[-3000:]), rms(ew[:2000]), rms(ew[-3000:]), outs)
        _assert_actuation_safe(outs, cfg)
    ad, fixed = results[True], results[False]
    assert ad[1] < 0.2 * ad[0] and ad[3] < 0.2 * ad[2]  # the adaptive loop's error converges
    assert ad[1] < 0.3 * fixed[1] and ad[3] < 0.3 * fixed[3]  # and beats the fixed model
    last = ad[4][-1]
    assert last.mass_kg == pytest.approx(plant.mass_kg, rel=0.1)
    assert last.inertia_kgm2 == pytest.approx(plant.inertia_kgm2, rel=0.1)


def test_saturation_freezes_adaptation_and_keeps_turn():
    cfg = ControlConfig(motor=MotorConfig(max_current_a=0.002, max_power_w=0.024))
    ref = circular_arc(Pose(0.0, 0.0, 0.0), 0.5, 0.4)
    _, outs, _ = run_closed_loop(ref.sample, 1.0, config=cfg)
    sat = [o for o in outs if o.saturated]
    assert len(sat) > 100
    for prev, o in pairwise(outs):
        if o.saturated:
            assert o.adaptation_frozen
            assert (o.mass_kg, o.inertia_kgm2) == (prev.mass_kg, prev.inertia_kgm2)
            assert o.actuator_scale < 1.0
    _assert_actuation_safe(outs, cfg)


def test_halt_decelerates_within_limits():
    ref = straight_line(Pose(0.0, 0.0, 0.0), 0.6)
    cfg = ControlConfig()
    _, outs, states = run_closed_loop(lambda t: ref.sample(t) if t < 2.0 else None, 3.0, config=cfg)
    halted = [o for o in outs if o.time_s > 2.0]
    assert all(o.mode == StepMode.HALT for o in halted)
    assert all(abs(o.dv_d_mps2) <= cfg.kinematic.max_accel_mps2 + 1e-9 for o in halted)
    assert abs(states[-1].v_mps) < 1e-3


def test_determinism_and_faults():
    def run():
        c = ControlStep(ControlConfig())
        out = [c.step(10, 20, 0.0, None)]  # no reset: INIT
        ref = straight_line(Pose(0.0, 0.0, 0.0), 0.3)
        for k in range(1, 200):
            out.append(c.step(10 + 12 * k, 20 + 13 * k, k * 1e-3, ref.sample(k * 1e-3)))
        return c, out

    (c1, a), (_, b) = run(), run()
    assert a[0].mode == StepMode.INIT and a[0].pwm_word_left == 0
    assert repr(a) == repr(b)  # bit-identical (repr also compares NaN fields)
    t = 0.199
    ref = ReferenceSample(0.0, 0.0, 0.0, 0.3, 0.0)
    for bad_t in (t - 0.001, t, math.nan, math.inf, t + 1.0):
        o = c1.step(2400, 2600, bad_t, ref)
        assert (
            o.mode == StepMode.FAULT and o.fault and (o.pwm_word_left, o.pwm_word_right) == (0, 0)
        )
    o = c1.step(2412, 2613, t + 1.001, ReferenceSample(math.nan, 0.0, 0.0, 0.3, 0.0))
    assert o.mode == StepMode.FAULT and (o.pwm_word_left, o.pwm_word_right) == (0, 0)
    o = c1.step(2424, 2626, t + 1.002, ref)
    assert o.mode == StepMode.TRACK and not o.fault
    with pytest.raises(TypeError):
        c1.step(2424, 2626, t + 1.003, (0.0, 0.0))


def test_rigid_body_plant_basics():
    p = PlantParameters(viscous_linear_n_per_mps=0.0, viscous_angular_nm_per_radps=0.0)
    s = advance(p, PlantState(), 0.03, 0.03, 1.0)  # F = 2 N for 1 s on 1.5 kg
    assert s.v_mps == pytest.approx(2.0 / 1.5) and s.x_m == pytest.approx(0.5 * 2.0 / 1.5)
    assert s.y_m == pytest.approx(0.0) and s.w_radps == pytest.approx(0.0)
    s = advance(p, PlantState(), -0.01, 0.01, 0.5)  # pure moment: CCW rotation, no travel
    assert s.w_radps > 0.0 and s.v_mps == pytest.approx(0.0) and s.x_m == pytest.approx(0.0)
    s = PlantState(phi_left_rad=-1e-9, phi_right_rad=2 * math.pi / 3.71 * (1 + 1e-9))
    assert encoder_counts(p, s) == (2**32 - 1, 2048)
    assert encoder_counts(p, s, offset_left=5, offset_right=2**32 - 48) == (4, 2000)
