"""Closed-loop scenarios: plant + ControlStep + EKF + noisy, delayed camera (seeded)."""

from __future__ import annotations

import math

import pytest

from racbotd.config import EstimatorConfig, OdometryCalibrationConfig
from racbotd.control import Pose, angle_diff, straight_line
from racbotd.control.interfaces import ReferenceSample, VisionSample
from racbotd.control.references import circular_arc
from sim.rigid_body import PlantParameters, PlantState
from sim.vision_model import VisionModel
from tests.estimation.harness import moved, rms, run_fused

LINE = straight_line(Pose(0.0, 0.0, 0.0), 0.3, t0_s=0.2)


def line_when_localised(t, est):
    """Halt until the estimator is localised (the daemon refuses motion), then a line."""
    return LINE.sample(t) if est.localised else None


def test_filter_beats_raw_vision_and_latency_compensation_matters():
    runs = {}
    for comp in (True, False):
        cam = VisionModel(seed=1, position_std_m=0.003, latency_s=0.08, latency_jitter_s=0.01)
        runs[comp] = run_fused(line_when_localised, 3.0, cam, compensate=comp)
    fused = runs[True]
    settled = fused.pos_err[500:]
    raw = rms(fused.vision_err)
    assert 0.003 < raw < 0.006  # sigma*sqrt(2) = 4.2 mm
    assert rms(settled) < 0.7 * raw
    assert max(settled) < 0.02
    naive = rms(runs[False].pos_err[500:])
    assert naive > 3.0 * rms(settled)  # 80 ms at 0.3 m/s = 24 mm of bias without replay
    st = fused.estimator.status()
    assert st.mode == "fused" and st.localised
    assert st.frames_accepted > 150 and st.frames_rejected_outlier <= 2


def test_closed_loop_tracks_a_line_on_the_estimate():
    cam = VisionModel(seed=2, latency_s=0.06, latency_jitter_s=0.03, drop_probability=0.1)
    run = run_fused(line_when_localised, 4.0, cam, start_pose=None)
    final = run.final
    ref = LINE.sample(4.0)
    # the robot itself (true pose), not only the estimate, follows the line
    assert abs(final.y_m) < 0.01 and abs(final.x_m - ref.x_m) < 0.03
    assert max(run.pos_err[500:]) < 0.02
    assert run.estimator.status().frames_dropped_too_old == 0


def test_single_teleporting_outlier_rejected_and_real_relocation_recovered():
    def tamper(s: VisionSample) -> VisionSample:
        if abs(s.time_s - 1.0) < 0.008:  # one frame teleports 0.4 m
            return s._replace(x_m=s.x_m + 0.4)
        return s

    def lift(t, state):
        return moved(state, 0.0, 0.3) if abs(t - 2.0) < 0.0005 else state

    cam = VisionModel(seed=3, latency_s=0.07)
    run = run_fused(line_when_localised, 3.0, cam, events=lift, tamper=tamper)
    st = run.estimator.status()
    assert st.relocations == 1
    assert st.frames_rejected_outlier >= 1 + 4  # the outlier, then the relocation run
    i1 = 1100 - 1
    assert max(run.pos_err[i1 - 200 : i1 + 200]) < 0.015  # the outlier did not move it
    i2 = 2300 - 1
    assert max(run.pos_err[i2:]) < 0.02  # recovered from the lift


def test_blackout_grows_covariance_then_reconverges():
    cam = VisionModel(seed=4, latency_s=0.08)
    cam.blackout = (1.5, 3.0)
    run = run_fused(line_when_localised, 4.0, cam)
    status_at = dict(run.statuses)
    before, during = status_at[1.5], status_at[3.0]
    assert before.mode == "fused" and during.mode == "odometry_only" and during.localised
    assert during.covariance[0] + during.covariance[3] > 5 * (
        before.covariance[0] + before.covariance[3]
    )
    assert status_at[4.0].mode == "fused"
    assert max(run.pos_err[-500:]) < 0.015
    modes = [s.mode for _, s in run.statuses]
    order = [m for i, m in enumerate(modes) if i == 0 or modes[i - 1] != m]
    assert order == ["not_localised", "fused", "odometry_only", "fused"]


def test_heading_near_pi_does_not_spin():
    start = PlantState(h_rad=math.pi)
    ref = straight_line(Pose(0.0, 0.0, math.pi), 0.3, t0_s=0.2)
    cam = VisionModel(seed=5, heading_std_rad=math.radians(2.0), latency_s=0.08)
    run = run_fused(
        lambda t, est: ref.sample(t) if est.localised else None,
        2.5,
        cam,
        start=start,
    )
    assert max(abs(e) for e in run.head_err[300:]) < math.radians(3.0)
    # the estimate's heading never jumps by more than a tick's worth (seam crossings wrap)
    steps = [abs(angle_diff(b, a)) for a, b in zip(run.est_h[300:], run.est_h[301:], strict=False)]
    assert max(steps) < 0.05
    assert any(h > 0 for h in run.est_h[300:]) and any(h < 0 for h in run.est_h[300:])


@pytest.mark.slow
def test_auto_calibration_learns_a_three_percent_wheel_radius_error():
    plant = PlantParameters(wheel_radius_m=0.03 * 1.03)  # the controller believes 0.03
    cfg = EstimatorConfig(calibration=OdometryCalibrationConfig(enabled=True))
    arc = circular_arc(Pose(0.0, 0.0, 0.0), 0.3, 0.6, t0_s=0.2)

    def snake(t, est):
        if not est.localised:
            return None
        r = arc.sample(t)
        return ReferenceSample(*r[:3], r.v_mps, r.w_radps)

    cam = VisionModel(seed=6, latency_s=0.08)
    run = run_fused(snake, 8.0, cam, est_config=cfg, plant=plant)
    st = run.estimator.status()
    assert abs(st.wheel_scale_left - 1.03) < 0.006
    assert abs(st.wheel_scale_right - 1.03) < 0.006
