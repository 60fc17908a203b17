"""Micro-benchmarks of the daemon's blocks, each call timed alone (for ``racbot-sim bench``
and the figures in CONTROL.md, MOTION.md and ESTIMATION.md).

Moved here from ``racbotd/{control,motion,estimation}/_timing.py``: benchmarks belong to the
test bench, not to what the robot installs. Not tests: timing depends on the machine. Every
figure is a :func:`racbotd.stats.summarize` in microseconds (``count``, ``min``, ``p50``,
``p99``, ``max``, ``mean``: linear-interpolated percentiles, numpy's default)::

    python -m sim.bench_blocks step [--n 20000]       ControlStep.step, dead reckoning
    python -m sim.bench_blocks sample [--n 20000]     MotionPlanner.sample
    python -m sim.bench_blocks approach [--n 20000]   MotionPlanner.sample along a setPoint
    python -m sim.bench_blocks plan [--n 256]         planning a trajectory of N waypoints and
                                                      a setPoint approach [ms]
    python -m sim.bench_blocks estimator [--n 2000]   the EKF's operations
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable

import numpy as np

import protocol
from racbotd.config import ControlConfig, EstimatorConfig, RacbotdConfig, RobotGeometryConfig
from racbotd.control.interfaces import ORIGIN, Pose, VisionSample
from racbotd.control.references import circular_arc
from racbotd.control.step import ControlStep
from racbotd.estimation.ekf import OdometryVisionEKF
from racbotd.estimation.history import Record
from racbotd.motion.planner import MotionPlanner
from racbotd.stats import Summary, summarize

__all__ = [
    "BENCHMARK_SET_POINT",
    "benchmark_trajectory",
    "main",
    "measure_approach_sample_us",
    "measure_estimator_us",
    "measure_plan_ms",
    "measure_sample_us",
    "measure_set_point_plan_ms",
    "measure_step_us",
]

_US_PER_NS = 1e-3


# --------------------------------------------------------------------------- control


def measure_step_us(n: int = 20000, tick_s: float = 0.001) -> Summary:
    """Wall time of one :meth:`ControlStep.step` [us] over ``n`` ticks of an arc.

    Counts are synthesised from the reference itself (an ideal robot on a 0.5 m arc at
    0.3 m/s), so every block runs its normal path; the reference is sampled outside the
    timed region because the trajectory generator is not part of the control step.
    """
    cfg = ControlConfig()
    ctrl = ControlStep(cfg)
    ref = circular_arc(Pose(0.0, 0.0, 0.0), 0.3, 0.5)
    r = cfg.geometry.wheel_radius_m
    b = cfg.geometry.wheelbase_m
    counts_per_m = (
        cfg.encoder.counts_per_motor_rev * cfg.drivetrain.gear_ratio / (2.0 * math.pi * r)
    )
    v, w = 0.3, 0.3 / 0.5
    mod = 1 << cfg.encoder.counter_bits
    ctrl.reset(0, 0, 0.0)
    samples = [0] * n
    perf = time.perf_counter_ns
    for k in range(1, n + 1):
        t = k * tick_s
        cl = int((v - 0.5 * b * w) * t * counts_per_m) % mod
        cr = int((v + 0.5 * b * w) * t * counts_per_m) % mod
        reference = ref.sample(t)
        t0 = perf()
        ctrl.step(cl, cr, t, reference)
        samples[k - 1] = perf() - t0
    return summarize(samples, _US_PER_NS)


# --------------------------------------------------------------------------- motion


def benchmark_trajectory(n_waypoints: int = 8) -> protocol.SetTrajectory:
    """A slalom of ``n_waypoints`` points 0.3 m apart in x, 0.3 m/s at each, ending at rest."""
    waypoints = []
    for i in range(n_waypoints):
        last = i == n_waypoints - 1
        y = 0.2 * (-1) ** i
        v = 0.0 if last else 0.3
        waypoints.append(protocol.Waypoint(x_m=0.3 * (i + 1), y_m=y, vx_mps=v, vy_mps=0.0))
    return protocol.SetTrajectory(seq=0, stamp_s=0.0, waypoints=waypoints)


def _planner() -> MotionPlanner:
    cfg = RacbotdConfig()
    return MotionPlanner(cfg.motion, cfg.control.kinematic, cfg.control.geometry)


def measure_sample_us(n: int = 20000, tick_s: float = 0.001) -> Summary:
    """Wall time of one :meth:`MotionPlanner.sample` [us] over ``n`` calls spread over the
    :func:`benchmark_trajectory` (Hermite segments, hand-overs; the final hold excluded)."""
    planner = _planner()
    result = planner.command(benchmark_trajectory(), ORIGIN, 0.0)
    duration = getattr(result, "duration_s", None) or n * tick_s
    return _time_samples(planner, duration / n, n)


def _time_samples(planner: MotionPlanner, step_s: float, n: int) -> Summary:
    """Wall time [us] of ``planner.sample`` at ``step_s``, 2 ``step_s``, ... (n calls)."""
    samples = [0] * n
    perf = time.perf_counter_ns
    sample = planner.sample
    for k in range(n):
        t = (k + 1) * step_s
        t0 = perf()
        sample(t)
        samples[k] = perf() - t0
    return summarize(samples, _US_PER_NS)


BENCHMARK_SET_POINT = protocol.SetPoint(seq=0, stamp_s=0.0, x_m=0.6, y_m=0.3, heading_rad=1.0)
"""The setPoint of the closed-loop test (MOTION.md), from the origin at rest."""


def measure_approach_sample_us(n: int = 20000) -> Summary:
    """Wall time of one :meth:`MotionPlanner.sample` [us] over ``n`` calls spread over the
    approach of :data:`BENCHMARK_SET_POINT` (up to its hand-over to the point target)."""
    from racbotd.motion.approach import Approach

    planner = _planner()
    planner.command(BENCHMARK_SET_POINT, ORIGIN, 0.0)
    approach = planner.plan.phases[-1]
    assert isinstance(approach, Approach)
    return _time_samples(planner, approach.handover_s / (n + 1), n)


def measure_set_point_plan_ms(repeats: int = 5) -> float:
    """Best wall time [ms] of planning :data:`BENCHMARK_SET_POINT` (the path search)."""
    return _best_plan_ms(BENCHMARK_SET_POINT, repeats)


def measure_plan_ms(n_waypoints: int = 256, repeats: int = 3) -> float:
    """Best wall time [ms] of planning a :func:`benchmark_trajectory` of ``n_waypoints``."""
    return _best_plan_ms(benchmark_trajectory(n_waypoints), repeats)


def _best_plan_ms(message: protocol.Command, repeats: int) -> float:
    """Best wall time [ms] of ``repeats`` plannings of ``message`` from the origin at rest."""
    planner = _planner()
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        planner.command(message, ORIGIN, 0.0)
        best = min(best, time.perf_counter() - t0)
    return best * 1000.0


# --------------------------------------------------------------------------- estimation


def measure_estimator_us(n: int = 2000, latency_s: float = 0.08) -> dict[str, Summary]:
    """Wall time [us] of the estimator's operations, ``n`` samples each (``tick``: 10 n).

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
    from filterpy.kalman import ExtendedKalmanFilter  # the floor only: the whole of filterpy

    geometry = RobotGeometryConfig()
    cfg = EstimatorConfig()
    b = geometry.wheelbase_m
    v, w, tick = 0.3, 0.6, 0.001
    dl, dr = (v - 0.5 * b * w) * tick, (v + 0.5 * b * w) * tick
    perf = time.perf_counter_ns
    est = OdometryVisionEKF(cfg, geometry)
    est.reset(Pose(0.0, 0.0, 0.0), 0.0)
    out: dict[str, Summary] = {}

    def pose_at(t: float) -> tuple[float, float, float]:
        r = v / w
        return r * math.sin(w * t), r * (1.0 - math.cos(w * t)), math.remainder(w * t, 2 * math.pi)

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
    out["tick"] = summarize(ticks, _US_PER_NS)
    out["frame_latent"] = summarize(latent, _US_PER_NS)
    out["frame_out_of_order"] = summarize(ooo, _US_PER_NS)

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
    out["frame_worst"] = summarize(worst, _US_PER_NS)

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
    out["predict"] = summarize(pred, _US_PER_NS)
    out["update"] = summarize(upd, _US_PER_NS)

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
    out["filterpy_floor"] = summarize(floor, _US_PER_NS)
    return out


# --------------------------------------------------------------------------- command line


def main(argv: list[str] | None = None) -> int:
    """Run one micro-benchmark; print its figures as one JSON object."""
    parser = argparse.ArgumentParser(prog="python -m sim.bench_blocks", description=__doc__)
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("block", choices=("step", "sample", "approach", "plan", "estimator"))
    parser.add_argument(
        "--n", type=int, default=0, help="samples (plan: waypoints); 0: the function's default"
    )
    args = parser.parse_args(argv)
    if args.n < 0:
        parser.error("--n must be >= 0")
    run: dict[str, Callable[[int], object]] = {
        "step": measure_step_us,
        "sample": measure_sample_us,
        "approach": measure_approach_sample_us,
        "plan": lambda n: {
            "plan_ms": measure_plan_ms(n),
            "set_point_ms": measure_set_point_plan_ms(),
        },
        "estimator": measure_estimator_us,
    }
    defaults = {"step": 20000, "sample": 20000, "approach": 20000, "plan": 256, "estimator": 2000}
    print(json.dumps(run[args.block](args.n or defaults[args.block]), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
