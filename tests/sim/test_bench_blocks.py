"""sim.bench_blocks: the blocks' micro-benchmarks run and report ordered figures (no speed)."""

from __future__ import annotations

import json
import subprocess
import sys

from sim.bench_blocks import (
    benchmark_trajectory,
    measure_approach_sample_us,
    measure_estimator_us,
    measure_plan_ms,
    measure_sample_us,
    measure_set_point_plan_ms,
    measure_step_us,
)


def _ordered(figures):
    assert figures["count"] > 0
    assert 0.0 <= figures["min"] <= figures["p50"] <= figures["p99"] <= figures["max"]
    assert figures["min"] <= figures["mean"] <= figures["max"]


def test_step_sample_and_plan():
    _ordered(measure_step_us(200))
    _ordered(measure_sample_us(200))
    assert measure_plan_ms(8, repeats=1) > 0.0
    _ordered(measure_approach_sample_us(200))
    assert measure_set_point_plan_ms(repeats=1) > 0.0
    assert len(benchmark_trajectory(5).waypoints) == 5


def test_estimator_reports_every_operation():
    out = measure_estimator_us(40)
    assert set(out) == {
        "tick",
        "frame_latent",
        "frame_out_of_order",
        "frame_worst",
        "predict",
        "update",
        "filterpy_floor",
    }
    for figures in out.values():
        _ordered(figures)


def test_command_line():
    done = subprocess.run(
        [sys.executable, "-m", "sim.bench_blocks", "step", "--n", "100"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["count"] == 100
