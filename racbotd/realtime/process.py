"""The control loop's process: one epoll on the tick timer and the soft side's channel.

Started by racbotd (:mod:`racbotd.daemon.hard`) as ``python -m racbotd.realtime --fd N``,
``N`` being its end of a ``SOCK_SEQPACKET`` socket pair. The first datagram is ``init``:
the validated configuration as plain values (:mod:`racbotd.realtime.params`) and where the
card's register window is. Then:

1. map the window (:class:`~racbotd.fpga.mmap_window.MmapRegisterWindow`: the robot's card,
   or the simulated card's file: the same code), build the
   :class:`~racbotd.realtime.core.HardCore`;
2. ask for real-time service where permitted: ``mlockall`` (no page fault in a tick), CPU
   affinity, SCHED_FIFO, a PM QoS wake-up latency; each refusal is one line of the
   ``scheduling`` event (the soft side logs it) and the loop runs on;
3. freeze the start-up objects for the garbage collector, arm a CLOCK_MONOTONIC timerfd on
   absolute deadlines (tick k at t0 + k * period; the kernel counts the deadlines that pass
   while the process is held up: they are ``missed`` in the next record, never absorbed);
4. loop: ``epoll_wait`` on the timer, the channel and the signal wake-up pipe together.
   Messages first (a ``halt`` clears the PWM on the card before anything else, so an
   e-stop never waits for the next tick), then the tick, then the record and any events,
   sent without blocking (a full channel drops tick records and counts them; events wait).

If the soft side goes away (end of file on the channel, or its death signal) the PWM is
cleared, the outputs disabled, and the process exits with status 3; a ``stop`` or SIGTERM is
the same stop with status 0. The systemd unit starts only racbotd; racbotd supervises this
process and exits non-zero if it dies.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import ctypes
import gc
import math
import os
import select
import signal
import socket
import struct
import sys
import time
import traceback
from collections.abc import Sequence
from typing import Any

from racbotd.fpga.hostmot4 import Hostmot4Driver
from racbotd.fpga.mmap_window import MmapRegisterWindow
from racbotd.fpga.window import FpgaError
from racbotd.realtime.core import HardCore
from racbotd.realtime.params import Params
from racbotd.realtime.records import (
    MAX_RECORD_BYTES,
    TICKS_PER_DATAGRAM,
    RecordError,
    TickRecord,
    decode,
    encode_message,
    encode_tick,
)
from racbotd.realtime.timerfd import timerfd_api

__all__ = ["EXIT_SOFT_GONE", "hold_cpu_dma_latency", "main", "run"]

EXIT_SOFT_GONE = 3
"""Exit status when the soft side went away (the PWM was cleared first)."""
EXIT_FAILED = 4
"""Exit status when the loop itself failed (a bug; the PWM was cleared first if possible)."""
INIT_TIMEOUT_S = 30.0
"""How long to wait for the ``init`` datagram."""
MAX_PENDING_EVENTS = 1024
_MCL_CURRENT = 1
_MCL_FUTURE = 2
_PR_SET_PDEATHSIG = 1
CPU_DMA_LATENCY_PATH = "/dev/cpu_dma_latency"


def _log(level: str, message: str) -> None:
    """One line on stderr in racbotd's log format (this process has no logging module):
    timestamped, unless journald stamps the lines itself."""
    prefix = ""
    if not os.environ.get("JOURNAL_STREAM"):
        now = time.time()
        prefix = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(now))
        prefix += f",{int(now % 1 * 1000):03d} "
    print(f"{prefix}{level} racbotd.loop: {message}", file=sys.stderr, flush=True)


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


def _scheduling(params: Any) -> tuple[list[str], int | None]:
    """Real-time service where permitted; returns what was obtained or refused (one line
    each) and the PM QoS descriptor to keep open."""
    sched = params.scheduler
    lines: list[str] = []
    libc = _libc()
    if sched.lock_memory:
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            lines.append("memory locked (mlockall)")
        else:
            err = ctypes.get_errno()
            lines.append(
                f"memory not locked: mlockall: {os.strerror(err)} (LimitMEMLOCK in the unit)"
            )
    cpus = affinity_cpus(sched.cpu_affinity, os.sched_getaffinity(0))
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
            lines.append(f"CPU affinity {sorted(cpus)}")
        except OSError as exc:
            lines.append(f"CPU affinity {sorted(cpus)} refused: {exc.strerror}")
    if sched.realtime_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(sched.realtime_priority))
            lines.append(f"SCHED_FIFO priority {sched.realtime_priority}")
        except OSError as exc:
            lines.append(
                f"SCHED_FIFO {sched.realtime_priority} refused ({exc.strerror}): normal "
                "scheduler (the unit grants it with LimitRTPRIO or CAP_SYS_NICE)"
            )
    fd, line = hold_cpu_dma_latency(sched.cpu_dma_latency_us)
    if line:
        lines.append(line)
    return lines, fd


def affinity_cpus(configured: Sequence[int], allowed: set[int]) -> set[int]:
    """The CPUs of ``scheduler.cpu_affinity``: CPU numbers, negative ones counting from the
    last of the ``allowed`` ones (-1: the last); empty: no pin, and none where only one CPU
    is allowed. A negative number beyond the allowed ones is left out."""
    if not configured or len(allowed) < 2:
        return set()
    ordered = sorted(allowed)
    cpus = {cpu for cpu in configured if cpu >= 0}
    cpus |= {ordered[cpu] for cpu in configured if -len(ordered) <= cpu < 0}
    return cpus


def hold_cpu_dma_latency(
    latency_us: int, path: str = CPU_DMA_LATENCY_PATH
) -> tuple[int | None, str]:
    """Ask the kernel (PM QoS) to keep CPU wake-up latency under ``latency_us``, as
    cyclictest and LinuxCNC's latency tests do; the request lives as long as the returned
    descriptor stays open. Returns (descriptor or None, the line to log; empty when not
    asked, ``latency_us`` < 0)."""
    if latency_us < 0:
        return None, ""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CLOEXEC)
    except OSError as exc:
        return None, (
            f"no PM QoS request ({path}: {exc.strerror or exc}): CPU idle states add to the "
            "wake-up latency"
        )
    try:
        os.write(fd, struct.pack("i", latency_us))
    except OSError as exc:
        os.close(fd)
        return None, f"no PM QoS request ({path}: {exc.strerror or exc})"
    return fd, f"holding {path} at {latency_us} us (CPUs kept out of deep idle states)"


class _Channel:
    """The non-blocking sending side of the channel.

    Tick records are gathered :data:`~racbotd.realtime.records.TICKS_PER_DATAGRAM` to a
    datagram (one system call and one wake-up of the soft side per few ticks instead of
    every tick), sent at once when an event follows them (order kept); a full channel drops
    them and counts them. Events are kept (bounded) and sent first when it takes again.
    """

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.pending: collections.deque[bytes] = collections.deque()
        self.dropped = 0
        self._dropped_reported = 0
        self._send = sock.send
        self._batch: list[bytes] = []

    def events(self, events: list[list[Any]]) -> None:
        """Queue events behind the ticks before them (sent by :meth:`flush`)."""
        self.send_ticks(events[0][1] if events else math.nan)
        for event in events:
            if len(self.pending) < MAX_PENDING_EVENTS:
                self.pending.append(encode_message(*event))
        events.clear()

    def flush(self) -> bool:
        """Send the pending events; False if the channel is full."""
        pending = self.pending
        while pending:
            try:
                self._send(pending[0], socket.MSG_DONTWAIT)
            except BlockingIOError:
                return False
            pending.popleft()
        return True

    def tick(self, datagram: bytes, now_s: float) -> None:
        """One tick record; sent with the ones before it once there are enough."""
        batch = self._batch
        batch.append(datagram)
        if len(batch) >= TICKS_PER_DATAGRAM:
            self.send_ticks(now_s)

    def send_ticks(self, now_s: float = math.nan) -> None:
        """Send the gathered tick records now (dropped and counted if the channel is full)."""
        batch = self._batch
        if not batch:
            return
        count = len(batch)
        if self.dropped != self._dropped_reported and self.flush():
            self.pending.append(
                encode_message("dropped", now_s, self.dropped - self._dropped_reported)
            )
            self._dropped_reported = self.dropped
        try:
            if not self.flush():
                raise BlockingIOError
            self._send(b"".join(batch), socket.MSG_DONTWAIT)
        except BlockingIOError:
            self.dropped += count
        batch.clear()


def run(sock: socket.socket) -> int:
    """The whole life of the process on the channel ``sock``; returns the exit status."""
    sock.settimeout(INIT_TIMEOUT_S)
    try:
        init = decode(sock.recv(MAX_RECORD_BYTES))
    except (TimeoutError, OSError, RecordError) as exc:
        _log("ERROR", f"no init record: {exc}")
        return EXIT_FAILED
    if isinstance(init, TickRecord) or init[0] != "init":
        _log("ERROR", "the first record was not init")
        return EXIT_FAILED
    _, config, path, offset, size = init
    params = Params(config)
    sock.setblocking(False)
    channel = _Channel(sock)
    try:
        window = MmapRegisterWindow(path, offset, size)
    except (OSError, FpgaError) as exc:  # the soft side says why, with the path
        channel.events([["fatal", time.monotonic(), f"cannot map the card: {exc}"]])
        channel.flush()
        return EXIT_FAILED
    core = HardCore(params, Hostmot4Driver(window, params.fpga))
    gc.collect()
    gc.freeze()  # start-up objects out of the collector's sight (a full pass took ~10 ms)
    # Only now real-time: a full collection at SCHED_FIFO would hold up, for its ~10 ms,
    # every other control loop pinned to the same CPU (a team on one machine).
    lines, pm_qos_fd = _scheduling(params)
    try:
        return _loop(sock, channel, core, params, lines)
    except BaseException:
        failure = traceback.format_exc()
        try:
            core.shutdown()
            cleared = "PWM cleared"
        except Exception:
            cleared = "clearing the PWM failed too:\n" + traceback.format_exc()
        _log("CRITICAL", f"the control loop failed ({cleared}):\n{failure}")
        return EXIT_FAILED
    finally:
        window.close()
        if pm_qos_fd is not None:
            os.close(pm_qos_fd)


def _loop(
    sock: socket.socket, channel: _Channel, core: HardCore, params: Any, lines: list[str]
) -> int:
    api = timerfd_api()
    period_ns = max(1, round(1e9 / params.scheduler.rate_hz))
    timer_fd = api.create(nonblocking=True)
    wake_r, wake_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
    stop = {"signal": 0}

    def on_signal(signum: int, _frame: object) -> None:
        stop["signal"] = signum

    signal.set_wakeup_fd(wake_w, warn_on_full_buffer=False)
    signal.signal(signal.SIGTERM, on_signal)
    # Ctrl-C or a closed terminal reaches the whole process group: stopping the loop is the
    # soft side's decision (it sends ``stop``), not the terminal's.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    epoll = select.epoll()
    sock_fd = sock.fileno()
    epoll.register(sock_fd, select.EPOLLIN | select.EPOLLRDHUP)
    epoll.register(timer_fd, select.EPOLLIN)
    epoll.register(wake_r, select.EPOLLIN)
    # One receive buffer for the life of the process: a receive allocates nothing (with
    # mlockall, every heap page a 256 KiB temporary touched stayed resident and locked).
    buffer = bytearray(MAX_RECORD_BYTES)
    view = memoryview(buffer)
    recv_into, read = sock.recv_into, os.read
    monotonic, perf_ns = time.monotonic, time.perf_counter_ns
    handle, tick = core.handle, core.tick
    hup = select.EPOLLHUP | select.EPOLLERR | select.EPOLLRDHUP

    now = monotonic()
    core.start(now)
    core.events.insert(0, ["scheduling", now, lines])
    channel.events(core.events)
    channel.flush()
    t0_ns = (time.monotonic_ns() // period_ns + 1) * period_ns
    api.arm_absolute(timer_fd, t0_ns, period_ns)
    index = 0
    status = 0
    running = True
    while running:
        ready = epoll.poll()
        if len(ready) > 1:  # the channel first: a Halt acts before a tick
            ready.sort(key=lambda item: item[0] != sock_fd)
        for fd, mask in ready:
            if fd == sock_fd:
                while True:
                    try:
                        size = recv_into(buffer)
                    except BlockingIOError:
                        break
                    if not size:
                        mask |= select.EPOLLHUP
                        break
                    try:
                        message = decode(view[:size])  # copies out what it keeps
                    except RecordError as exc:
                        core.events.append(["bad_message", monotonic(), str(exc)])
                        continue
                    if isinstance(message, TickRecord) or not handle(message, monotonic()):
                        running = False
                        break
                if mask & hup and running:
                    running = False
                    status = EXIT_SOFT_GONE
                    _log("ERROR", "the daemon's soft side went away: PWM cleared")
            elif fd == timer_fd:
                try:
                    expirations = int.from_bytes(read(timer_fd, 8), sys.byteorder)
                except BlockingIOError:
                    continue
                woke = perf_ns()
                now = monotonic()
                index += expirations
                inputs, out = tick(now)
                timing = (
                    (t0_ns + (index - 1) * period_ns) / 1e9,
                    expirations - 1,
                    (perf_ns() - woke) / 1000.0,
                )
                channel.tick(encode_tick(timing, inputs, out), now)
            else:
                while True:
                    try:
                        if not read(wake_r, 64):
                            break
                    except BlockingIOError:
                        break
                if stop["signal"]:
                    running = False
            if core.events:
                channel.events(core.events)
                channel.flush()
    core.shutdown()
    channel.send_ticks()
    core.events.append(["stopped", monotonic(), status, channel.dropped])
    channel.events(core.events)
    channel.flush()
    return status


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m racbotd.realtime --fd N``."""
    parser = argparse.ArgumentParser(
        prog="python -m racbotd.realtime",
        description="racbotd's control loop (started by racbotd, not by hand).",
    )
    parser.add_argument("--fd", type=int, required=True, help="the channel's file descriptor")
    args = parser.parse_args(argv)
    # The soft side's death stops this process too (as does end of file on the channel).
    with contextlib.suppress(AttributeError, OSError):
        _libc().prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    sock = socket.socket(fileno=args.fd)
    try:
        return run(sock)
    finally:
        sock.close()
