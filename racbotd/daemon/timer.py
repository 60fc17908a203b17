"""Fixed-rate, absolute-deadline periodic timer for the control loop, and its statistics.

Tick ``k`` is due at ``t0 + k * period`` on CLOCK_MONOTONIC (the clock of ``time.monotonic``),
with integer-nanosecond arithmetic so the schedule never drifts. Late wakes do not shift later
deadlines; deadlines that pass without a callback are skipped and counted as *overruns*, never
silently absorbed (the controller must know its real ``dt``).

Two mechanisms, same semantics:

* ``"timerfd"`` (Linux): a non-blocking ``timerfd`` armed with ``TFD_TIMER_ABSTIME`` and
  ``it_interval = period``, watched with ``loop.add_reader``. The kernel counts expirations, so
  missed ticks are exact. ``os.timerfd_*`` on Python >= 3.13, ``ctypes`` into libc before.
* ``"call_at"`` (portable fallback): ``loop.call_at`` re-armed each tick on the absolute
  deadline. Its resolution is the loop's: about 1 ms on uvloop, ~1 ms late on the stock loop
  (epoll's millisecond timeout is rounded up).

On a shared machine, measure against a bare timer floor in the
same run; :func:`measure_timer_jitter` does that (``python -m racbotd.daemon.timer``).
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

from racbotd.realtime.timerfd import timerfd_api, timerfd_available

__all__ = [
    "LoopSnapshot",
    "LoopStatistics",
    "PeriodicTimer",
    "TickInfo",
    "measure_timer_jitter",
    "timerfd_available",
]

log = logging.getLogger(__name__)

Mechanism = Literal["auto", "timerfd", "call_at"]

_NS_PER_S = 1_000_000_000


# --------------------------------------------------------------------------- timerfd access
# In racbotd.realtime.timerfd (the control loop's process imports it without numpy).
_timerfd_api = timerfd_api


# --------------------------------------------------------------------------- statistics


@dataclass(frozen=True, slots=True)
class TickInfo:
    """What the timer tells ``on_tick``.

    ``index`` counts missed ticks too, so ``deadline_s == t0_s + index * period_s`` always;
    ``missed`` is how many deadlines passed without a callback since the previous one.
    """

    index: int
    deadline_s: float
    woke_s: float
    missed: int


@dataclass(frozen=True, slots=True)
class LoopSnapshot:
    """Loop health over the statistics window (NaN where the window holds too few samples).

    Jitter is measured against the latest deadline already passed at wake, so it stays below
    one period when ticks are missed: read it together with ``overruns``. Negative jitter is an
    early wake (``call_at`` on a loop with a millisecond clock).
    """

    rate_hz: float
    ticks: int
    overruns: int
    window: int
    jitter_min_us: float
    jitter_p50_us: float
    jitter_p99_us: float
    jitter_max_us: float
    tick_p50_us: float
    tick_p99_us: float
    tick_max_us: float

    def as_dict(self) -> dict[str, float]:
        """Plain dict, for status messages and JSON."""
        return asdict(self)


class LoopStatistics:
    """Bounded record of a periodic loop: start jitter, tick duration, wake times, counters.

    ``record`` is O(1) (writes into preallocated ring buffers of ``capacity`` samples);
    ``snapshot`` is O(capacity), meant for ~10 Hz status reporting.
    """

    def __init__(self, capacity: int = 10_000) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.ticks = 0
        self.overruns = 0
        self._jitter_us = np.zeros(capacity)
        self._duration_us = np.zeros(capacity)
        self._woke_s = np.zeros(capacity)
        self._next = 0  # ring write position
        self._count = 0  # valid samples, <= capacity

    def __len__(self) -> int:
        return self._count

    def record(self, jitter_s: float, duration_s: float, woke_s: float, missed: int = 0) -> None:
        """Add one delivered tick: start jitter (wake - deadline), duration, wake time, misses."""
        i = self._next
        self._jitter_us[i] = jitter_s * 1e6
        self._duration_us[i] = duration_s * 1e6
        self._woke_s[i] = woke_s
        self._next = i + 1 if i + 1 < self.capacity else 0
        if self._count < self.capacity:
            self._count += 1
        self.ticks += 1
        self.overruns += missed

    def reset(self) -> None:
        """Forget samples and counters."""
        self.ticks = self.overruns = self._next = self._count = 0

    def jitter_us(self) -> np.ndarray:
        """Copy of the start-jitter samples in the window [us], oldest first."""
        return self._ordered(self._jitter_us)

    def durations_us(self) -> np.ndarray:
        """Copy of the tick-duration samples in the window [us], oldest first."""
        return self._ordered(self._duration_us)

    def _ordered(self, ring: np.ndarray) -> np.ndarray:
        if self._count < self.capacity:
            return ring[: self._count].copy()
        return np.concatenate((ring[self._next :], ring[: self._next]))

    def snapshot(self) -> LoopSnapshot:
        """Percentiles (p50/p99/max) of jitter and duration and the delivered rate, in window."""
        n = self._count
        nan = math.nan
        if n == 0:
            return LoopSnapshot(nan, self.ticks, self.overruns, 0, *([nan] * 7))
        jit = self._jitter_us[:n]
        dur = self._duration_us[:n]
        woke = self._woke_s[:n]
        jp50, jp99 = np.percentile(jit, (50.0, 99.0))
        dp50, dp99 = np.percentile(dur, (50.0, 99.0))
        span_s = float(woke.max() - woke.min())
        rate_hz = (n - 1) / span_s if n > 1 and span_s > 0.0 else nan
        return LoopSnapshot(
            rate_hz=rate_hz,
            ticks=self.ticks,
            overruns=self.overruns,
            window=n,
            jitter_min_us=float(jit.min()),
            jitter_p50_us=float(jp50),
            jitter_p99_us=float(jp99),
            jitter_max_us=float(jit.max()),
            tick_p50_us=float(dp50),
            tick_p99_us=float(dp99),
            tick_max_us=float(dur.max()),
        )


# --------------------------------------------------------------------------- the timer


class PeriodicTimer:
    """Calls ``on_tick(TickInfo)`` at ``rate_hz`` on absolute CLOCK_MONOTONIC deadlines.

    ``on_tick`` runs synchronously in the loop callback; its duration (wake to return) goes into
    :attr:`stats` with the start jitter. If it raises an ``Exception`` the timer stops, then
    ``on_error(exc)`` is called (the daemon zeroes the motors and enters its fault state); with
    no ``on_error`` the exception goes to the loop's exception handler. A ``BaseException``
    (KeyboardInterrupt, SystemExit) stops the timer and propagates.

    ``mechanism="auto"`` picks ``"timerfd"`` when available and ``"call_at"`` otherwise;
    :attr:`mechanism` holds the one in use.
    """

    def __init__(
        self,
        rate_hz: float,
        on_tick: Callable[[TickInfo], None],
        *,
        mechanism: Mechanism = "auto",
        on_error: Callable[[BaseException], None] | None = None,
        loop: asyncio.AbstractEventLoop | None = None,
        stats_capacity: int = 10_000,
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz}")
        self.period_ns = max(1, round(_NS_PER_S / rate_hz))
        self.period_s = self.period_ns / _NS_PER_S
        self.rate_hz = _NS_PER_S / self.period_ns  # exact rate of the integer-ns schedule
        if mechanism == "auto":
            mechanism = "timerfd" if timerfd_available() else "call_at"
        elif mechanism == "timerfd":
            _timerfd_api()  # raises OSError early, not at start()
        elif mechanism != "call_at":
            raise ValueError(f"unknown mechanism {mechanism!r}")
        self.mechanism: str = mechanism
        self.stats = LoopStatistics(stats_capacity)
        self._on_tick = on_tick
        self._on_error = on_error
        self._loop = loop
        self._running = False
        self._t0_ns = 0
        self._index = 0  # index of the last delivered tick
        self._fd = -1
        self._handle: asyncio.TimerHandle | asyncio.Handle | None = None

    # -- public

    @property
    def running(self) -> bool:
        """True between :meth:`start` and :meth:`stop` (or a fault)."""
        return self._running

    @property
    def t0_s(self) -> float:
        """Monotonic origin of the schedule: tick ``k`` is due at ``t0_s + k * period_s``."""
        return self._t0_ns / _NS_PER_S

    def fileno(self) -> int:
        """The timerfd while armed with ``"timerfd"``, else -1."""
        return self._fd

    def deadline_s(self, index: int) -> float:
        """Monotonic deadline of tick ``index`` (exact integer-ns arithmetic, then float)."""
        return (self._t0_ns + index * self.period_ns) / _NS_PER_S

    def start(self) -> None:
        """Arm the timer: ``t0`` is now, tick 1 is one period later. Needs a running loop
        unless one was given. Restarting after :meth:`stop` begins a new schedule."""
        if self._running:
            raise RuntimeError("PeriodicTimer already started")
        loop = self._loop if self._loop is not None else asyncio.get_running_loop()
        self._loop = loop
        self._index = 0
        if self.mechanism == "timerfd":
            api = _timerfd_api()
            fd = api.create(nonblocking=True)
            try:
                self._t0_ns = time.monotonic_ns()
                api.arm_absolute(fd, self._t0_ns + self.period_ns, self.period_ns)
                loop.add_reader(fd, self._on_timerfd)
            except BaseException:
                os.close(fd)
                raise
            self._fd = fd
        else:
            self._t0_ns = time.monotonic_ns()
            self._arm_call_at(1)
        self._running = True

    def stop(self) -> None:
        """Disarm: remove the reader and close the fd, or cancel the pending call. Idempotent."""
        self._running = False
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None
        fd, self._fd = self._fd, -1
        if fd >= 0:
            try:
                if self._loop is not None and not self._loop.is_closed():
                    self._loop.remove_reader(fd)
            finally:
                os.close(fd)

    # -- internals

    def _on_timerfd(self) -> None:
        if not self._running:
            return
        try:
            raw = os.read(self._fd, 8)
        except BlockingIOError:
            return  # spurious readiness: no expiration yet
        woke_s = time.monotonic()
        expirations = int.from_bytes(raw, sys.byteorder)
        if expirations == 0:
            return
        self._index += expirations
        self._deliver(self._index, expirations - 1, woke_s)

    def _arm_call_at(self, index: int) -> None:
        assert self._loop is not None
        # Deadlines live on CLOCK_MONOTONIC; map to the loop clock here (same clock on the stock
        # loop, libuv's millisecond clock on uvloop).
        delay_s = (self._t0_ns + index * self.period_ns) / _NS_PER_S - time.monotonic()
        self._handle = self._loop.call_at(self._loop.time() + delay_s, self._on_call_at)

    def _on_call_at(self) -> None:
        self._handle = None
        if not self._running:
            return
        woke_ns = time.monotonic_ns()
        due = (woke_ns - self._t0_ns) // self.period_ns  # latest deadline already passed
        # An early wake (loop-clock rounding) still delivers the next tick: negative jitter.
        index = max(self._index + 1, due)
        missed = index - self._index - 1
        self._index = index
        self._deliver(index, missed, woke_ns / _NS_PER_S)
        if self._running:
            self._arm_call_at(index + 1)

    def _deliver(self, index: int, missed: int, woke_s: float) -> None:
        deadline_s = (self._t0_ns + index * self.period_ns) / _NS_PER_S
        try:
            self._on_tick(TickInfo(index, deadline_s, woke_s, missed))
        except Exception as exc:
            self.stop()
            if self._on_error is not None:
                self._on_error(exc)
            else:
                assert self._loop is not None
                self._loop.call_exception_handler(
                    {"message": "PeriodicTimer on_tick raised; timer stopped", "exception": exc}
                )
            return
        except BaseException:
            self.stop()
            raise
        finally:
            end_s = time.monotonic()
            self.stats.record(woke_s - deadline_s, end_s - woke_s, woke_s, missed)


# --------------------------------------------------------------------------- benchmark


def _summary(prefix: str, jitter_us: np.ndarray, overruns: int) -> dict[str, float]:
    if jitter_us.size == 0:
        mn = p50 = p99 = mx = math.nan
    else:
        p50, p99 = (float(v) for v in np.percentile(jitter_us, (50.0, 99.0)))
        mn, mx = float(jitter_us.min()), float(jitter_us.max())
    return {
        f"{prefix}_min_us": mn,
        f"{prefix}_p50_us": p50,
        f"{prefix}_p99_us": p99,
        f"{prefix}_max_us": mx,
        f"{prefix}_overruns": float(overruns),
        f"{prefix}_ticks": float(jitter_us.size),
    }


def _bare_floor(period_ns: int, duration_s: float) -> tuple[np.ndarray, int]:
    """Blocking ``os.read`` on a timerfd, no event loop: the best this process can do."""
    api = _timerfd_api()
    fd = api.create(nonblocking=False)
    n_max = int(duration_s * _NS_PER_S // period_ns)
    jitter_us = np.empty(n_max)
    overruns = 0
    try:
        t0_ns = time.monotonic_ns()
        api.arm_absolute(fd, t0_ns + period_ns, period_ns)
        index = n = 0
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

    if timerfd_available():
        floor_us, floor_over = _bare_floor(period_ns, duration_s)
    else:
        floor_us, floor_over = np.empty(0), 0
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


def _main(argv: list[str] | None = None) -> int:
    """Print JSON: one :func:`measure_timer_jitter` result per (mechanism, loop) combination."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m racbotd.daemon.timer", description=__doc__)
    parser.add_argument("--rate-hz", type=float, default=1000.0)
    parser.add_argument("--duration-s", type=float, default=3.0)
    parser.add_argument("--mechanism", choices=("all", "auto", "timerfd", "call_at"), default="all")
    parser.add_argument("--loop", choices=("all", "uvloop", "asyncio"), default="all")
    args = parser.parse_args(argv)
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
    sys.exit(_main())
