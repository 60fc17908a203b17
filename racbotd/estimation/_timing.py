"""Micro-benchmark of the estimator (for the benchmark issue and ESTIMATION.md).

Not a test: timing depends on the machine. Usage::

    python -c "from racbotd.estimation._timing import measure_estimator_us as m; print(m())"
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from racbotd.config import EstimatorConfig, RobotGeometryConfig
from racbotd.control.interfaces import Pose, VisionSample
from racbotd.estimation.ekf import OdometryVisionEKF
from racbotd.estimation.history import Record

__all__ = ["measure_estimator_us"]


def _stats(samples: list[int]) -> dict[str, float]:
    samples.sort()
    return {
        "median_us": statistics.median(samples) / 1000.0,
        "p99_us": samples[int(0.99 * (len(samples) - 1))] / 1000.0,
        "max_us": samples[-1] / 1000.0,
    }


def measure_estimator_us(n: int = 2000, latency_s: float = 0.08) -> dict[str, dict[str, float]]:
    """Median/p99/max wall time [us] of the estimator's operations, ``n`` samples each.

    - ``tick``: :meth:`OdometryVisionEKF.propagate` per 1 kHz tick (one predict per interval).
    - ``predict``: one EKF predict of a 10 ms record (filterpy predict + our motion model).
    - ``update``: one gated filterpy update at the current time.
    - ``frame_latent``: :meth:`correct` for a frame ``latency_s`` old, in order (rewind,
      split, update, replay of the newer records).
    - ``frame_out_of_order``: a frame 2 frame periods older than the newest fused one.
    - ``frame_worst``: a frame at the far end of the history with ``max_replayed_frames``
      newer frames to replay (the bounded worst case).
    - ``filterpy_floor``: a bare filterpy 3-state predict + update (F, Q, H constant).
    """
    geometry = RobotGeometryConfig()
    cfg = EstimatorConfig()
    b = geometry.wheelbase_m
    v, w, tick = 0.3, 0.6, 0.001
    dl, dr = (v - 0.5 * b * w) * tick, (v + 0.5 * b * w) * tick
    perf = time.perf_counter_ns
    est = OdometryVisionEKF(cfg, geometry)
    est.reset(Pose(0.0, 0.0, 0.0), 0.0)
    out: dict[str, dict[str, float]] = {}

    def pose_at(t: float) -> tuple[float, float, float]:
        r = v / w
        return r * math.sin(w * t), r * (1.0 - math.cos(w * t)), math.remainder(w * t, 2 * math.pi)

    t = 0.0
    ticks: list[int] = []
    latent: list[int] = []
    ooo: list[int] = []
    frame_period = 1.0 / 60.0
    next_frame = 0.2
    k = 0
    while len(latent) < n or len(ticks) < 10 * n:
        k += 1
        t = k * tick
        t0 = perf()
        est.propagate(dl, dr, t)
        ticks.append(perf() - t0)
        if t >= next_frame + latency_s:
            tc = next_frame
            next_frame += frame_period
            sample = VisionSample(tc, *pose_at(tc))
            t0 = perf()
            est.correct(sample)
            latent.append(perf() - t0)
            if len(latent) % 4 == 0:  # a straggler two frames older than the newest
                old = tc - 2 * frame_period
                t0 = perf()
                est.correct(VisionSample(old, *pose_at(old)))
                ooo.append(perf() - t0)
    out["tick"] = _stats(ticks)
    out["frame_latent"] = _stats(latent)
    out["frame_out_of_order"] = _stats(ooo)

    # Worst case: the oldest frame the bounds admit (history end, max_replayed newer frames).
    worst: list[int] = []
    for _ in range(max(1, n // 20)):
        est = OdometryVisionEKF(cfg, geometry)
        est.reset(Pose(0.0, 0.0, 0.0), 0.0)
        t_end = 1.0
        k = 0
        frames = [t_end - cfg.history_s + 0.02 + j * 0.01 for j in range(cfg.max_replayed_frames)]
        while k * tick < t_end:
            k += 1
            est.propagate(dl, dr, k * tick)
        for tc in frames:
            est.correct(VisionSample(tc, *pose_at(tc)))
        tc = t_end - cfg.history_s + 0.015
        t0 = perf()
        est.correct(VisionSample(tc, *pose_at(tc)))
        worst.append(perf() - t0)
    out["frame_worst"] = _stats(worst)

    # Predict and update alone, on a filter at steady state.
    ekf = est._ekf
    rec = Record(0.0, 0.01, [(0.001 * (j + 1), dl, dr) for j in range(10)], 1.0 / b)
    z = np.array([[0.0], [0.0], [0.0]])
    pred: list[int] = []
    upd: list[int] = []
    for _ in range(n):
        t0 = perf()
        ekf.predict(rec)
        pred.append(perf() - t0)
        z[0, 0], z[1, 0], z[2, 0] = ekf.x[0, 0], ekf.x[1, 0], ekf.x[2, 0]
        t0 = perf()
        est._gated_update(z)
        upd.append(perf() - t0)
    out["predict"] = _stats(pred)
    out["update"] = _stats(upd)

    # The floor: bare filterpy with constant matrices.
    bare = ExtendedKalmanFilter(3, 3)
    bare.P *= 1e-4
    bare.R = np.eye(3) * 1e-5
    bare.Q = np.eye(3) * 1e-8
    h = np.eye(3)
    hjac: Callable[[np.ndarray], np.ndarray] = lambda _x: h  # noqa: E731
    hx: Callable[[np.ndarray], np.ndarray] = lambda x: x  # noqa: E731
    floor: list[int] = []
    for _ in range(n):
        t0 = perf()
        bare.predict()
        bare.update(z, hjac, hx)
        floor.append(perf() - t0)
    out["filterpy_floor"] = _stats(floor)
    return out
