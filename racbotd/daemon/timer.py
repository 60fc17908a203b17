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

On a shared machine, measure against a bare timer floor in the same run:
``python -m sim.bench_timer`` does that for this timer alone (the test bench, not installed
on the robot), ``racbot-sim bench`` for the daemon's control loop. Percentiles are
:mod:`racbotd.stats`' (linear interpolation, numpy's default), as every figure the project
reports.
"""

from __future__ import annotations

import asyncio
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
from racbotd.stats import summarize

__all__ = [
    "LoopSnapshot",
    "LoopStatistics",
    "PeriodicTimer",
    "TickInfo",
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
        jit = summarize(self._jitter_us[:n])
        dur = summarize(self._duration_us[:n])
        woke = self._woke_s[:n]
        span_s = float(woke.max() - woke.min())
        rate_hz = (n - 1) / span_s if n > 1 and span_s > 0.0 else nan
        return LoopSnapshot(
            rate_hz=rate_hz,
            ticks=self.ticks,
            overruns=self.overruns,
            window=n,
            jitter_min_us=jit["min"],
            jitter_p50_us=jit["p50"],
            jitter_p99_us=jit["p99"],
            jitter_max_us=jit["max"],
            tick_p50_us=dur["p50"],
            tick_p99_us=dur["p99"],
            tick_max_us=dur["max"],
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
