"""sim.bench_timer: the timer's in-process jitter benchmark runs and reports every phase."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from racbotd.daemon.timer import timerfd_available
from sim.bench_timer import measure_timer_jitter

pytestmark = pytest.mark.skipif(not timerfd_available(), reason="timerfd needs Linux")


@pytest.mark.parametrize("use_uvloop", [True, False])
def test_measure_timer_jitter_smoke(use_uvloop):
    result = measure_timer_jitter(rate_hz=500.0, duration_s=0.05, use_uvloop=use_uvloop)
    for phase in ("floor", "scheduler", "sleep"):
        assert result[f"{phase}_ticks"] >= 5
        assert (
            result[f"{phase}_min_us"]
            <= result[f"{phase}_p50_us"]
            <= result[f"{phase}_p99_us"]
            <= result[f"{phase}_max_us"]
        )
        assert result[f"{phase}_overruns"] >= 0
    assert result["uvloop"] == (1.0 if use_uvloop else 0.0) and result["timerfd"] == 1.0
    assert result["ratio_p99"] > 0


def test_command_line_prints_one_result_per_combination():
    done = subprocess.run(
        [sys.executable, "-m", "sim.bench_timer", "--rate-hz", "500", "--duration-s", "0.05"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert set(out) == {"timerfd/uvloop", "timerfd/asyncio", "call_at/uvloop", "call_at/asyncio"}
    bad = subprocess.run(
        [sys.executable, "-m", "sim.bench_timer", "--duration-s", "0"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert bad.returncode == 2 and "--duration-s" in bad.stderr
