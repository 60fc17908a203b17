"""Micro-benchmarks of the motion layer: :meth:`MotionPlanner.sample` and planning time.

Not a test: timing depends on the machine. Usage::

    python -c "from racbotd.motion._timing import measure_sample_us; print(measure_sample_us())"
    python -c "from racbotd.motion._timing import measure_plan_ms; print(measure_plan_ms())"
"""

from __future__ import annotations

import math
import statistics
import time

import protocol
from racbotd.config import RacbotdConfig
from racbotd.control.interfaces import ORIGIN
from racbotd.motion.planner import MotionPlanner

__all__ = ["benchmark_trajectory", "measure_plan_ms", "measure_sample_us"]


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


def measure_sample_us(n: int = 20000, tick_s: float = 0.001) -> dict[str, float]:
    """Median, p99 and mean wall time of one ``sample`` [us] over ``n`` ticks of the
    :func:`benchmark_trajectory` (Hermite segments, hand-overs, the final hold)."""
    planner = _planner()
    result = planner.command(benchmark_trajectory(), ORIGIN, 0.0)
    duration = getattr(result, "duration_s", None) or n * tick_s
    step = duration / n  # spread the calls over the whole trajectory, hold excluded
    samples = [0] * n
    perf = time.perf_counter_ns
    sample = planner.sample
    for k in range(n):
        t = (k + 1) * step
        t0 = perf()
        sample(t)
        samples[k] = perf() - t0
    samples.sort()
    return {
        "n": float(n),
        "median_us": statistics.median(samples) / 1000.0,
        "p99_us": samples[int(0.99 * (n - 1))] / 1000.0,
        "mean_us": statistics.fmean(samples) / 1000.0,
    }


def measure_plan_ms(n_waypoints: int = 256, repeats: int = 3) -> float:
    """Best wall time [ms] of planning a :func:`benchmark_trajectory` of ``n_waypoints``."""
    planner = _planner()
    msg = benchmark_trajectory(n_waypoints)
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        planner.command(msg, ORIGIN, 0.0)
        best = min(best, time.perf_counter() - t0)
    return best * 1000.0
