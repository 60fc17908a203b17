"""Unit tests of the EKF, history, clock, gating and frame selection (no plant)."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import Observation, VisionFrame
from racbotd.config import (
    EstimatorConfig,
    InitialPoseConfig,
    RobotGeometryConfig,
    VisionClockConfig,
)
from racbotd.control import DeadReckoning, PoseEstimator
from racbotd.control.interfaces import ORIGIN, VisionSample
from racbotd.estimation import (
    OdometryVisionEKF,
    VisionClock,
    chi_square_threshold,
    select_observation,
    vision_sample,
)

GEOM = RobotGeometryConfig()
B = GEOM.wheelbase_m
V, W = 0.3, 0.6


def wheels(v=V, w=W, dt=0.001):
    return (v - 0.5 * B * w) * dt, (v + 0.5 * B * w) * dt


def true_pose(t, v=V, w=W):
    r = v / w
    return r * math.sin(w * t), r * (1.0 - math.cos(w * t)), math.remainder(w * t, 2 * math.pi)


def make(cfg=None, pose=ORIGIN):
    est = OdometryVisionEKF(cfg or EstimatorConfig(), GEOM)
    est.reset(pose, 0.0)
    return est


def drive(est, t0, t1):
    dl, dr = wheels()
    for k in range(round(t0 * 1000) + 1, round(t1 * 1000) + 1):
        est.propagate(dl, dr, k / 1000)


def test_protocol_and_odometry_only_mean_equals_dead_reckoning():
    est = make()
    assert isinstance(est, PoseEstimator)
    dr = DeadReckoning(B)
    dl, drr = wheels()
    for k in range(1, 3001):
        p = est.propagate(dl, drr, k / 1000)
        q = dr.propagate(dl, drr, k / 1000)
    assert p == pytest.approx(q, abs=1e-12)
    assert est.status().mode == "odometry_only" and est.localised


@pytest.mark.parametrize(
    ("every_ticks", "latency_s"),
    [
        (17, 0.08),
        # Frames faster than the prediction interval (20 ms) and captured inside the open
        # interval (a camera with less latency than that): each one cuts the open interval
        # before it closes, and the history must still be trimmed.
        (16, 0.0),
        (13, 0.005),
    ],
)
def test_history_is_bounded_over_a_long_run(every_ticks, latency_s):
    est = make()
    dl, dr = wheels()
    for k in range(1, 20001):
        est.propagate(dl, dr, k / 1000)
        if k % every_ticks == 0 and k > 100:
            t = k / 1000 - latency_s
            est.correct(VisionSample(t, *true_pose(t)))
        if k in (10000, 20000):
            n = est.status().history_records
            ticks = sum(len(r.ticks) for r in est._records)
            # 0.5 s of 20 ms records + one split per frame (up to 39 frames in 0.5 s); a
            # split shares the straddling tick, hence up to one extra tick per frame
            assert n <= 25 + 40 and ticks <= 500 + 20 + 40, (n, ticks)
    assert est.status().frames_accepted > 1000


def test_out_of_order_frames_equal_in_order_fusion():
    frames = [VisionSample(t, *true_pose(t)) for t in (0.30, 0.32, 0.34, 0.36)]
    rng = random.Random(7)
    noisy = [f._replace(x_m=f.x_m + rng.gauss(0, 0.003)) for f in frames]
    a, b = make(), make()
    drive(a, 0.0, 0.45)
    drive(b, 0.0, 0.45)
    for f in noisy:
        a.correct(f)
    for f in (noisy[2], noisy[0], noisy[3], noisy[1]):
        b.correct(f)
    assert np.allclose(a.state, b.state, atol=1e-9)
    assert np.allclose(a.covariance, b.covariance, atol=1e-12)
    assert a.pose == pytest.approx(b.pose, abs=1e-12)
    assert b.status().frames_accepted == 4


def test_too_old_future_and_non_finite_frames_are_dropped_and_counted():
    est = make()
    drive(est, 0.0, 1.0)
    before = est.state
    est.correct(VisionSample(0.4, *true_pose(0.4)))  # history is 0.5 s
    est.correct(VisionSample(1.2, *true_pose(1.0)))  # 200 ms in the future
    est.correct(VisionSample(0.9, math.nan, 0.0, 0.0))
    est.correct(VisionSample(0.9, 0.0, math.inf, 0.0))
    st = est.status()
    assert (st.frames_dropped_too_old, st.frames_dropped_future) == (1, 1)
    assert st.frames_dropped_not_finite == 2 and st.frames_accepted == 0
    assert np.array_equal(est.state, before)
    est.correct(VisionSample(1.01, *true_pose(1.0)))  # slightly ahead: fused at the tick time
    assert est.status().frames_accepted == 1


def test_not_localised_until_first_frame_then_initialised_from_it():
    est = OdometryVisionEKF(EstimatorConfig(), GEOM)
    est.reset(None, 0.0)
    st = est.status()
    assert not st.localised and st.mode == "not_localised" and "vision" in st.reason
    drive(est, 0.0, 0.3)
    est.correct(VisionSample(0.22, *true_pose(0.22)))
    assert est.localised and est.status().mode == "fused"
    x, y, h = est.pose
    tx, ty, th = true_pose(0.3)
    assert math.hypot(x - tx, y - ty) < 1e-4 and abs(h - th) < 1e-4  # odometry replayed
    cfg = EstimatorConfig(initial_pose=InitialPoseConfig(x_m=1.0, y_m=2.0, heading_rad=0.5))
    est2 = OdometryVisionEKF(cfg, GEOM)
    est2.reset(None, 0.0)
    assert est2.localised and est2.pose == (1.0, 2.0, 0.5)


def test_lost_when_the_covariance_exceeds_the_bound():
    cfg = EstimatorConfig(max_position_std_m=0.01)
    est = make(cfg)
    assert not est.localised and est.status().mode == "lost"  # start spread 5 cm
    drive(est, 0.0, 0.2)
    est.correct(VisionSample(0.15, *true_pose(0.15)))
    assert est.localised


def test_gate_threshold_and_single_outlier():
    assert chi_square_threshold(0.999) == pytest.approx(16.266, abs=1e-3)
    est = make()
    drive(est, 0.0, 0.5)
    for t in (0.30, 0.32, 0.34):
        est.correct(VisionSample(t, *true_pose(t)))
    x0 = est.state
    x, y, h = true_pose(0.36)
    est.correct(VisionSample(0.36, x + 0.2, y, h))
    assert est.status().frames_rejected_outlier == 1
    assert np.allclose(est.state, x0, atol=1e-12)
    x, y, h = true_pose(0.38)
    est.correct(VisionSample(0.38, x, y, h + math.radians(40)))
    assert est.status().frames_rejected_outlier == 2


def test_clock_offset_recovered_and_survives_a_jump():
    cfg = VisionClockConfig(mode="estimate", min_latency_s=0.04, window_frames=60)
    clock = VisionClock(cfg)
    rng = random.Random(3)
    offset = 1234.5
    for k in range(200):
        capture = 10.0 + k / 60
        clock.observe(capture, capture + offset + 0.04 + rng.uniform(0.0, 0.06))
    assert abs(clock.offset_s - offset) < 0.003
    capture = 20.0
    clock.observe(capture, capture + offset + 5.0)  # one wild sample: ignored
    assert abs(clock.offset_s - offset) < 0.003
    jump = offset - 2.0  # the vision host's clock stepped 2 s forward
    for k in range(100):
        capture = 30.0 + k / 60
        clock.observe(capture, capture + jump + 0.04 + rng.uniform(0.0, 0.06))
    assert abs(clock.offset_s - jump) < 0.005 and clock.clock_jumps == 1
    fixed = VisionClock(VisionClockConfig(mode="fixed", offset_s=0.25))
    assert fixed.map(1.0, 99.0) == 1.25


def test_select_observation_and_vision_sample():
    obs = [
        Observation(robot_id=3, x_m=1.0, y_m=0.0, heading_rad=0.0, confidence=0.4),
        Observation(robot_id=3, x_m=1.1, y_m=0.0, heading_rad=0.1, confidence=0.9),
        Observation(robot_id=4, x_m=5.0, y_m=0.0, heading_rad=0.0),
    ]
    frame = VisionFrame(seq=1, frame=7, capture_time_s=100.0, observations=obs)
    assert select_observation(frame, 3).x_m == 1.1
    assert select_observation(frame, 4).x_m == 5.0
    assert select_observation(frame, 5) is None
    assert select_observation(frame, 3, min_confidence=0.95) is None
    clock = VisionClock(VisionClockConfig(mode="fixed", offset_s=-90.0))
    assert vision_sample(frame, 3, clock, 10.1) == VisionSample(10.0, 1.1, 0.0, 0.1)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(["tick", "frame", "late", "outlier"]),
            st.floats(-1.0, 1.0),
            st.floats(-1.0, 1.0),
        ),
        min_size=1,
        max_size=120,
    ),
    st.booleans(),
)
def test_covariance_stays_symmetric_positive_definite(ops, calibrate):
    from racbotd.config import OdometryCalibrationConfig

    cfg = EstimatorConfig(calibration=OdometryCalibrationConfig(enabled=calibrate))
    est = make(cfg)
    t = 0.0
    for kind, a, b in ops:
        if kind == "tick":
            for _ in range(7):
                t += 0.001
                est.propagate(0.002 * a, 0.002 * b, t)
        else:
            x, y, h = est.pose
            lag = 0.0 if kind == "frame" else 0.1 * abs(a)
            jump = 1.0 if kind == "outlier" else 0.005
            est.correct(VisionSample(t - lag, x + jump * a, y + jump * b, h + 3.0 * a))
        p = est.covariance
        assert np.allclose(p, p.T, atol=1e-12)
        assert np.linalg.eigvalsh(0.5 * (p + p.T)).min() > 0.0
        assert all(math.isfinite(v) for v in est.pose)
