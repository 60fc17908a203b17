"""Start jitter of the daemon's :class:`~racbotd.daemon.timer.PeriodicTimer` against a bare
timer floor, in one process (moved here from the daemon: a benchmark, not product code).

``python -m sim.bench_timer [--rate-hz R] [--duration-s S] [--mechanism M] [--loop L]``
prints one JSON object: a :func:`measure_timer_jitter` result per (mechanism, loop)
combination. On a shared machine only the ratio to the floor measured in the same run means
anything. ``racbot-sim bench`` measures the daemon's real control loop against
:mod:`sim.floor` in processes of their own; this is the in-process view of the timer alone.
Percentiles are :mod:`racbotd.stats`' (numpy's linear interpolation).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable
from typing import Literal

import numpy as np

from racbotd.daemon.timer import PeriodicTimer
from racbotd.realtime.timerfd import timerfd_api, timerfd_available
from racbotd.stats import summarize

__all__ = ["main", "measure_timer_jitter"]

log = logging.getLogger(__name__)

Mechanism = Literal["auto", "timerfd", "call_at"]

_NS_PER_S = 1_000_000_000


def _summary(prefix: str, jitter_us: np.ndarray, overruns: int) -> dict[str, float]:
    """One phase's figures, keys prefixed: min/p50/p99/max [us], overruns, ticks."""
    s = summarize(jitter_us)
    return {
        f"{prefix}_min_us": s["min"],
        f"{prefix}_p50_us": s["p50"],
        f"{prefix}_p99_us": s["p99"],
        f"{prefix}_max_us": s["max"],
        f"{prefix}_overruns": float(overruns),
        f"{prefix}_ticks": float(s["count"]),
    }


def _bare_floor(period_ns: int, duration_s: float) -> tuple[np.ndarray, int]:
    """Blocking ``os.read`` on a timerfd, no event loop: the best this process can do."""
    api = timerfd_api()
    fd = api.create(nonblocking=False)
    n_max = int(duration_s * _NS_PER_S // period_ns)
    jitter_us = np.empty(n_max)
    overruns = n = 0
    try:
        t0_ns = time.monotonic_ns()
        api.arm_absolute(fd, t0_ns + period_ns, period_ns)
        index = 0
        while index < n_max:
            expirations = int.from_bytes(os.read(fd, 8), sys.byteorder)
            woke_ns = time.monotonic_ns()
            index += expirations
            overruns += expirations - 1
            jitter_us[n] = (woke_ns - t0_ns - index * period_ns) / 1e3
            n += 1
    finally:
        os.close(fd)
    return jitter_us[:n], overruns


async def _scheduler_run(
    rate_hz: float, duration_s: float, mechanism: Mechanism
) -> tuple[np.ndarray, int, str]:
    """A PeriodicTimer with an empty ``on_tick`` for ``duration_s``: its jitter [us]."""
    capacity = int(rate_hz * duration_s) + 16
    timer = PeriodicTimer(rate_hz, lambda _info: None, mechanism=mechanism, stats_capacity=capacity)
    timer.start()
    try:
        await asyncio.sleep(duration_s)
    finally:
        timer.stop()
    return timer.stats.jitter_us(), timer.stats.overruns, timer.mechanism


async def _sleep_run(period_ns: int, duration_s: float) -> tuple[np.ndarray, int]:
    """The naive way: ``asyncio.sleep`` until each absolute deadline (skipping missed ones)."""
    n_max = int(duration_s * _NS_PER_S // period_ns)
    jitter_us = np.empty(n_max)
    overruns = n = 0
    t0_ns = time.monotonic_ns()
    index = 1
    while index <= n_max:
        await asyncio.sleep(max(0.0, (t0_ns + index * period_ns - time.monotonic_ns()) / 1e9))
        woke_ns = time.monotonic_ns()
        # Same accounting as PeriodicTimer: the tick is the latest deadline passed at wake.
        tick = max(index, (woke_ns - t0_ns) // period_ns)
        overruns += tick - index
        jitter_us[n] = (woke_ns - t0_ns - tick * period_ns) / 1e3
        n += 1
        index = tick + 1
    return jitter_us[:n], overruns


def _new_loop_factory(use_uvloop: bool) -> tuple[Callable[[], asyncio.AbstractEventLoop], str]:
    if use_uvloop:
        try:
            import uvloop
        except ImportError:
            log.warning("uvloop unavailable; benchmarking the stock asyncio loop")
        else:
            return uvloop.new_event_loop, "uvloop"
    return asyncio.new_event_loop, "asyncio"


def measure_timer_jitter(
    rate_hz: float = 1000.0,
    duration_s: float = 3.0,
    mechanism: str = "auto",
    use_uvloop: bool = True,
) -> dict[str, float]:
    """Start jitter (wake - deadline) [us] of :class:`PeriodicTimer` against a bare timer floor.

    Three phases of ``duration_s`` each, in this process, one after the other:
    ``floor_*`` (blocking reads on a timerfd, no event loop; NaN where timerfd is missing),
    ``scheduler_*`` (a PeriodicTimer with an empty ``on_tick`` in a fresh loop) and ``sleep_*``
    (an absolute-deadline ``asyncio.sleep`` loop in a fresh loop of the same kind). Each phase
    gives min/p50/p99/max [us], overruns and ticks; ``ratio_p99`` = scheduler p99 / floor p99.
    ``uvloop`` is 1.0 when the loops were uvloop; ``timerfd`` 1.0 when the scheduler used it.
    """
    if mechanism not in ("auto", "timerfd", "call_at"):
        raise ValueError(f"unknown mechanism {mechanism!r}")
    period_ns = max(1, round(_NS_PER_S / rate_hz))
    result: dict[str, float] = {"rate_hz": _NS_PER_S / period_ns, "duration_s": duration_s}

    floor_us, floor_over = (
        _bare_floor(period_ns, duration_s) if timerfd_available() else (np.empty(0), 0)
    )
    result |= _summary("floor", floor_us, floor_over)

    factory, loop_name = _new_loop_factory(use_uvloop)
    with asyncio.Runner(loop_factory=factory) as runner:
        sched_us, sched_over, used = runner.run(
            _scheduler_run(_NS_PER_S / period_ns, duration_s, mechanism)  # type: ignore[arg-type]
        )
    result |= _summary("scheduler", sched_us, sched_over)
    with asyncio.Runner(loop_factory=factory) as runner:
        sleep_us, sleep_over = runner.run(_sleep_run(period_ns, duration_s))
    result |= _summary("sleep", sleep_us, sleep_over)

    floor_p99 = result["floor_p99_us"]
    result["ratio_p99"] = result["scheduler_p99_us"] / floor_p99 if floor_p99 > 0 else math.nan
    result["uvloop"] = 1.0 if loop_name == "uvloop" else 0.0
    result["timerfd"] = 1.0 if used == "timerfd" else 0.0
    return result


def main(argv: list[str] | None = None) -> int:
    """Print JSON: one :func:`measure_timer_jitter` result per (mechanism, loop) combination."""
    parser = argparse.ArgumentParser(prog="python -m sim.bench_timer", description=__doc__)
    parser.add_argument("--rate-hz", type=float, default=1000.0)
    parser.add_argument("--duration-s", type=float, default=3.0)
    parser.add_argument("--mechanism", choices=("all", "auto", "timerfd", "call_at"), default="all")
    parser.add_argument("--loop", choices=("all", "uvloop", "asyncio"), default="all")
    args = parser.parse_args(argv)
    if not (math.isfinite(args.rate_hz) and args.rate_hz > 0.0):
        parser.error("--rate-hz must be a positive number")
    if not 0.0 < args.duration_s <= 3600.0:
        parser.error("--duration-s must be in (0, 3600]")
    mechanisms = ["timerfd", "call_at"] if args.mechanism == "all" else [args.mechanism]
    if "timerfd" in mechanisms and not timerfd_available():
        mechanisms.remove("timerfd")
    loops = ["uvloop", "asyncio"] if args.loop == "all" else [args.loop]
    out = {
        f"{mech}/{loop}": measure_timer_jitter(
            args.rate_hz, args.duration_s, mech, use_uvloop=loop == "uvloop"
        )
        for mech in mechanisms
        for loop in loops
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
