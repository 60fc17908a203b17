"""Micro-benchmark of :meth:`ControlStep.step` with dead reckoning (for ``racbot-sim bench``).

Not a test: timing depends on the machine. Usage::

    python -c "from racbotd.control._timing import measure_step_us; print(measure_step_us())"
"""

from __future__ import annotations

import math
import statistics
import time

from racbotd.config import ControlConfig
from racbotd.control.interfaces import Pose
from racbotd.control.references import circular_arc
from racbotd.control.step import ControlStep

__all__ = ["measure_step_us"]


def measure_step_us(n: int = 20000, tick_s: float = 0.001) -> dict[str, float]:
    """Median, p99 and mean wall time of one ``step`` [us] over ``n`` ticks of an arc.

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
    samples.sort()
    return {
        "n": float(n),
        "median_us": statistics.median(samples) / 1000.0,
        "p99_us": samples[int(0.99 * (n - 1))] / 1000.0,
        "mean_us": statistics.fmean(samples) / 1000.0,
    }
