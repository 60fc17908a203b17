"""PeriodicTimer: rate, drift-free deadlines, counted overruns, clean stop, fault path.

Every timer test runs with both mechanisms on both the stock asyncio loop and uvloop. The box is
a loaded 2-core machine, so timing bounds are generous; the exact properties (deadline
arithmetic, overrun accounting, no tick after stop) are asserted exactly.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import os
import time
from collections.abc import Callable, Coroutine
from typing import Any

import numpy as np
import pytest
import uvloop

from racbotd.daemon.timer import (
    LoopStatistics,
    PeriodicTimer,
    TickInfo,
    timerfd_available,
)

pytestmark = pytest.mark.skipif(not timerfd_available(), reason="timerfd needs Linux")

LOOPS: dict[str, Callable[[], asyncio.AbstractEventLoop]] = {
    "asyncio": asyncio.new_event_loop,
    "uvloop": uvloop.new_event_loop,
}
MECHANISMS = ("timerfd", "call_at")
TIMEOUT_S = 10.0


@pytest.fixture(params=sorted(LOOPS))
def run(request) -> Callable[[Coroutine[Any, Any, Any]], Any]:
    """Run a coroutine to completion in a fresh loop of the parametrised kind."""
    factory = LOOPS[request.param]

    def _run(coro: Coroutine[Any, Any, Any]) -> Any:
        with asyncio.Runner(loop_factory=factory) as runner:
            return runner.run(coro)

    return _run


@pytest.fixture(params=MECHANISMS)
def mechanism(request) -> str:
    return request.param


async def collect(
    rate_hz: float,
    mechanism: str,
    until: Callable[[list[TickInfo]], bool],
    on_tick: Callable[[TickInfo], None] | None = None,
) -> tuple[PeriodicTimer, list[TickInfo]]:
    """Run a timer until ``until(ticks)`` holds (checked after each tick), then stop it."""
    ticks: list[TickInfo] = []
    done = asyncio.Event()

    def _tick(info: TickInfo) -> None:
        ticks.append(info)
        if on_tick is not None:
            on_tick(info)
        if until(ticks):
            done.set()

    timer = PeriodicTimer(rate_hz, _tick, mechanism=mechanism)  # type: ignore[arg-type]
    timer.start()
    try:
        async with asyncio.timeout(TIMEOUT_S):
            await done.wait()
    finally:
        timer.stop()
    return timer, ticks


def timerfds_open() -> int:
    """Number of timerfds this process holds (from /proc/self/fd)."""
    n = 0
    for name in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):  # the fd of the listdir itself is already gone
            n += os.readlink(f"/proc/self/fd/{name}") == "anon_inode:[timerfd]"
    return n


# --------------------------------------------------------------------------- rate and drift


def test_ticks_arrive_at_about_the_rate(run, mechanism):
    rate_hz, window_s = 200.0, 0.2

    async def main() -> tuple[PeriodicTimer, list[TickInfo], float]:
        ticks: list[TickInfo] = []
        timer = PeriodicTimer(rate_hz, ticks.append, mechanism=mechanism)  # type: ignore[arg-type]
        timer.start()
        try:
            async with asyncio.timeout(TIMEOUT_S):
                await asyncio.sleep(window_s)
        finally:
            timer.stop()
        return timer, ticks, time.monotonic()

    timer, ticks, stopped_s = run(main())
    assert timer.mechanism == mechanism
    assert ticks, "no tick at all"
    last = ticks[-1]
    # 40 deadlines fall in the window; allow a loaded machine to be very late, never early.
    assert 20 <= last.index <= 45
    assert 5 <= len(ticks) <= last.index
    elapsed_s = last.woke_s - timer.t0_s
    assert abs(elapsed_s - last.index * timer.period_s) < timer.period_s + 0.005
    assert stopped_s - timer.t0_s >= window_s - 0.002  # uvloop's ms clock can end sleeps early
    snap = timer.stats.snapshot()
    assert snap.ticks == len(ticks) and snap.overruns == sum(t.missed for t in ticks)
    assert 50.0 < snap.rate_hz < 1000.0


def test_deadlines_do_not_drift(run, mechanism):
    async def main() -> tuple[PeriodicTimer, list[TickInfo]]:
        return await collect(500.0, mechanism, lambda ticks: len(ticks) >= 30)

    timer, ticks = run(main())
    assert timer.period_ns == 2_000_000 and timer.period_s == 0.002
    for info in ticks:
        assert info.deadline_s == timer.deadline_s(info.index)
        assert math.isclose(info.deadline_s, timer.t0_s + info.index * 0.002, abs_tol=1e-9)
    # Spacing is an exact multiple of the period however late each wake was.
    for prev, cur in itertools.pairwise(ticks):
        assert cur.index == prev.index + cur.missed + 1
        assert math.isclose(
            cur.deadline_s - prev.deadline_s, (cur.index - prev.index) * 0.002, abs_tol=1e-9
        )
    assert ticks[0].index == 1 + ticks[0].missed
    # Wakes track the deadlines: never more than a period behind the one they report.
    lateness_s = np.array([t.woke_s - t.deadline_s for t in ticks])
    assert lateness_s.max() < 0.002 + 0.005
    if mechanism == "timerfd":
        assert lateness_s.min() >= 0.0  # the kernel only wakes after the expiry


# --------------------------------------------------------------------------- overruns


def test_blocking_tick_is_counted_as_overruns(run, mechanism):
    rate_hz = 50.0  # 20 ms periods: the block dominates any scheduling noise
    period_s = 1.0 / rate_hz

    def block_once(info: TickInfo) -> None:
        if info.index == 3:
            time.sleep(3.1 * period_s)  # 0.1 period covers uvloop's early (ms-rounded) wakes

    async def main() -> tuple[PeriodicTimer, list[TickInfo]]:
        return await collect(
            rate_hz,
            mechanism,
            lambda ticks: ticks[-1].index >= 3 and len(ticks) >= 6,
            on_tick=block_once,
        )

    timer, ticks = run(main())
    i_block = next(i for i, t in enumerate(ticks) if t.index >= 3)
    blocked, after = ticks[i_block], ticks[i_block + 1]
    assert blocked.index == 3
    assert after.missed >= 2
    assert after.index == blocked.index + after.missed + 1
    assert after.deadline_s == timer.deadline_s(after.index)
    assert timer.stats.overruns == sum(t.missed for t in ticks) >= 2
    assert timer.stats.ticks == len(ticks)
    assert timer.stats.snapshot().tick_max_us >= 3 * period_s * 1e6 * 0.9


def test_tick_duration_is_measured(run, mechanism):
    async def main() -> tuple[PeriodicTimer, list[TickInfo]]:
        return await collect(
            100.0, mechanism, lambda ticks: len(ticks) >= 5, on_tick=lambda _i: time.sleep(0.002)
        )

    timer, _ = run(main())
    snap = timer.stats.snapshot()
    assert snap.tick_p50_us >= 1900.0
    assert snap.tick_max_us < 1e6


# --------------------------------------------------------------------------- stop


def test_stop_stops_is_idempotent_and_closes_the_fd(run, mechanism):
    async def main() -> None:
        before = timerfds_open()
        ticks: list[TickInfo] = []
        timer = PeriodicTimer(200.0, ticks.append, mechanism=mechanism)  # type: ignore[arg-type]
        timer.start()
        assert timer.running
        if mechanism == "timerfd":
            fd = timer.fileno()
            assert fd >= 0 and timerfds_open() == before + 1
        else:
            assert timer.fileno() == -1
        async with asyncio.timeout(TIMEOUT_S):
            while len(ticks) < 3:
                await asyncio.sleep(0.005)
        timer.stop()
        n = len(ticks)
        timer.stop()
        assert not timer.running and timer.fileno() == -1
        assert timerfds_open() == before
        if mechanism == "timerfd":
            with pytest.raises(OSError):
                os.fstat(fd)
        await asyncio.sleep(10 * timer.period_s)
        assert len(ticks) == n, "tick after stop()"
        # A stopped timer can start again, on a fresh schedule.
        timer.start()
        async with asyncio.timeout(TIMEOUT_S):
            while len(ticks) < n + 2:
                await asyncio.sleep(0.005)
        timer.stop()
        assert ticks[n].index == 1 + ticks[n].missed
        assert timerfds_open() == before

    run(main())


def test_stop_from_inside_on_tick(run, mechanism):
    async def main() -> list[TickInfo]:
        ticks: list[TickInfo] = []

        def tick(info: TickInfo) -> None:
            ticks.append(info)
            if len(ticks) == 2:
                timer.stop()

        timer = PeriodicTimer(500.0, tick, mechanism=mechanism)  # type: ignore[arg-type]
        timer.start()
        async with asyncio.timeout(TIMEOUT_S):
            while timer.running:
                await asyncio.sleep(0.005)
        await asyncio.sleep(10 * timer.period_s)
        return ticks

    assert len(run(main())) == 2


def test_start_twice_is_an_error(run, mechanism):
    async def main() -> None:
        timer = PeriodicTimer(100.0, lambda _i: None, mechanism=mechanism)  # type: ignore[arg-type]
        timer.start()
        try:
            with pytest.raises(RuntimeError):
                timer.start()
        finally:
            timer.stop()

    run(main())


# --------------------------------------------------------------------------- faults


def test_on_tick_raising_calls_on_error_once_and_stops(run, mechanism):
    boom = ValueError("encoder read failed")

    async def main() -> tuple[PeriodicTimer, list[BaseException], list[TickInfo]]:
        errors: list[BaseException] = []
        ticks: list[TickInfo] = []
        faulted = asyncio.Event()

        def tick(info: TickInfo) -> None:
            ticks.append(info)
            if len(ticks) == 3:
                raise boom

        def on_error(exc: BaseException) -> None:
            assert not timer.running  # stopped before the handler runs
            errors.append(exc)
            faulted.set()

        timer = PeriodicTimer(
            500.0,
            tick,
            mechanism=mechanism,  # type: ignore[arg-type]
            on_error=on_error,
        )
        timer.start()
        try:
            async with asyncio.timeout(TIMEOUT_S):
                await faulted.wait()
            await asyncio.sleep(10 * timer.period_s)
        finally:
            timer.stop()
        return timer, errors, ticks

    timer, errors, ticks = run(main())
    assert errors == [boom]
    assert len(ticks) == 3
    assert not timer.running and timer.fileno() == -1
    assert timer.stats.ticks == 3  # the failed tick is still accounted


def test_on_tick_raising_without_on_error_reaches_the_loop_handler(run, mechanism):
    async def main() -> list[dict[str, Any]]:
        contexts: list[dict[str, Any]] = []
        seen = asyncio.Event()
        loop = asyncio.get_running_loop()

        def handler(_loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
            contexts.append(context)
            seen.set()

        loop.set_exception_handler(handler)

        def tick(_info: TickInfo) -> None:
            raise RuntimeError("no handler")

        timer = PeriodicTimer(500.0, tick, mechanism=mechanism)  # type: ignore[arg-type]
        timer.start()
        try:
            async with asyncio.timeout(TIMEOUT_S):
                await seen.wait()
            assert not timer.running
        finally:
            timer.stop()
        return contexts

    contexts = run(main())
    assert len(contexts) == 1
    assert isinstance(contexts[0]["exception"], RuntimeError)


# --------------------------------------------------------------------------- construction


def test_auto_picks_timerfd_on_linux():
    assert PeriodicTimer(100.0, lambda _i: None).mechanism == "timerfd"


@pytest.mark.parametrize("rate_hz", [0.0, -1.0, math.inf, math.nan])
def test_rejects_bad_rates(rate_hz):
    with pytest.raises(ValueError):
        PeriodicTimer(rate_hz, lambda _i: None)


def test_rejects_unknown_mechanism():
    with pytest.raises(ValueError):
        PeriodicTimer(100.0, lambda _i: None, mechanism="select")  # type: ignore[arg-type]


@pytest.mark.asyncio
async def test_runs_in_the_suite_default_loop():
    ticks: list[TickInfo] = []
    timer = PeriodicTimer(1000.0, ticks.append)
    timer.start()
    try:
        async with asyncio.timeout(TIMEOUT_S):
            while len(ticks) < 5:
                await asyncio.sleep(0.002)
    finally:
        timer.stop()
    assert [t.deadline_s for t in ticks] == [timer.deadline_s(t.index) for t in ticks]


# --------------------------------------------------------------------------- statistics


def test_statistics_percentiles_on_synthetic_samples():
    stats = LoopStatistics(capacity=100)
    for k in range(100):
        stats.record(
            jitter_s=k * 1e-6, duration_s=2 * k * 1e-6, woke_s=10.0 + k * 1e-3, missed=k % 2
        )
    snap = stats.snapshot()
    assert snap.ticks == 100 and snap.overruns == 50 and snap.window == 100
    assert snap.jitter_min_us == pytest.approx(0.0)
    assert snap.jitter_p50_us == pytest.approx(49.5)
    assert snap.jitter_p99_us == pytest.approx(98.01)
    assert snap.jitter_max_us == pytest.approx(99.0)
    assert snap.tick_p50_us == pytest.approx(99.0)
    assert snap.tick_p99_us == pytest.approx(196.02)
    assert snap.tick_max_us == pytest.approx(198.0)
    assert snap.rate_hz == pytest.approx(1000.0)
    assert snap.as_dict()["jitter_p99_us"] == snap.jitter_p99_us


def test_statistics_ring_is_bounded():
    stats = LoopStatistics(capacity=100)
    for k in range(250):
        stats.record(jitter_s=k * 1e-6, duration_s=0.0, woke_s=float(k), missed=1)
    assert len(stats) == 100
    np.testing.assert_allclose(stats.jitter_us(), np.arange(150.0, 250.0))
    snap = stats.snapshot()
    assert snap.ticks == 250 and snap.overruns == 250 and snap.window == 100
    assert snap.jitter_min_us == pytest.approx(150.0)
    assert snap.jitter_max_us == pytest.approx(249.0)
    assert snap.rate_hz == pytest.approx(1.0)
    stats.reset()
    assert len(stats) == 0 and stats.ticks == 0


def test_statistics_empty_snapshot_is_nan():
    snap = LoopStatistics(capacity=4).snapshot()
    assert snap.ticks == 0 and snap.window == 0
    assert math.isnan(snap.rate_hz) and math.isnan(snap.jitter_p99_us)
    with pytest.raises(ValueError):
        LoopStatistics(capacity=0)
