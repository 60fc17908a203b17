"""The control loop's process as the daemon (soft side) sees it: spawn, channel, supervise.

:class:`ControlLoop` creates the ``SOCK_SEQPACKET`` socket pair, starts
``python -m racbotd.realtime --fd N`` with one end, sends it ``init`` (the validated
configuration as plain values, and where the card's window is) and then moves records:
tick records and events in (read by the event loop, :func:`loop.add_reader`), messages out
(never blocking: the control loop always reads; if it does not, a message is dropped and
counted, and a Halt that cannot be delivered is done by the caller on its own mapping of
the card). ``alive`` heartbeats go out while records come in, at most every
:data:`ALIVE_PERIOD_S`: a soft side that stops running stops sending them, and the control
loop stops the robot after ``safety.soft_timeout_s``.

If the process exits while the daemon is not stopping, ``on_exit`` is called with its exit
status (the daemon clears the PWM and exits non-zero, so systemd restarts the service).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

from racbotd.realtime.params import plain_config
from racbotd.realtime.records import (
    MAX_RECORD_BYTES,
    RecordError,
    TickRecord,
    decode_all,
    encode_message,
)

__all__ = ["ALIVE_PERIOD_S", "ControlLoop", "ControlLoopError"]

log = logging.getLogger("racbotd.loop")

ALIVE_PERIOD_S = 0.01
"""Heartbeats to the control loop at most this often [s] (its timeout is
``safety.soft_timeout_s``)."""
SOCKET_BUFFER_BYTES = 4 * 1024 * 1024
"""Asked for each direction of the channel (the kernel caps it at net.core.*mem_max): the
soft side may fall behind by this many tick records' bytes before records are dropped."""
STOP_TIMEOUT_S = 3.0
RECORDS_PER_CALLBACK = 2
"""Datagrams handled per readiness callback (8 tick records, ~0.3 ms of work at most): after
a stall of this side a backlog of tick records is worked off between other callbacks (a
Halt arriving on a link meanwhile is read at the next turn, not behind the whole backlog)."""


class ControlLoopError(RuntimeError):
    """The control loop's process could not be started (the message says why)."""


class ControlLoop:
    """One control-loop process and its channel.

    Args:
        config: the validated configuration (sent to the process as plain values).
        window: (path, offset, size) of the card's register window.

    :meth:`bind` gives it the daemon's callbacks (before :meth:`attach`): ``on_tick`` gets
    each :class:`~racbotd.realtime.records.TickRecord`, ``on_event`` each event
    (``[name, time_s, ...]``), ``on_exit`` the exit status if the process ends while not
    stopping; ``clock`` is the daemon's (CLOCK_MONOTONIC, as the control loop's).
    """

    def __init__(self, config: Any, window: tuple[str, int, int]) -> None:
        self._config = config
        self._window = window
        self._on_tick: Callable[[TickRecord], None] = lambda _record: None
        self._on_event: Callable[[list[Any]], None] = lambda _event: None
        self._on_exit: Callable[[int], None] = lambda _status: None
        self._clock: Callable[[], float] = time.monotonic
        self._buffer = bytearray(MAX_RECORD_BYTES)  # one receive buffer, no allocation per read
        self._view = memoryview(self._buffer)
        self.process: subprocess.Popen[bytes] | None = None
        self._sock: socket.socket | None = None
        self._waiter: asyncio.Task[None] | None = None
        self._stopping = False
        self._last_sent_s = -1.0
        self.records_in = 0
        self.sends_dropped = 0
        self.bad_records = 0
        self.exit_status: int | None = None

    def bind(
        self,
        on_tick: Callable[[TickRecord], None],
        on_event: Callable[[list[Any]], None],
        on_exit: Callable[[int], None],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """Where records, events and the process's end go (see the class docstring)."""
        self._on_tick, self._on_event, self._on_exit, self._clock = (
            on_tick,
            on_event,
            on_exit,
            clock,
        )

    @property
    def pid(self) -> int | None:
        """The process's pid (None before start)."""
        return None if self.process is None else self.process.pid

    @property
    def running(self) -> bool:
        """The process runs and its channel is open."""
        return self._sock is not None and self.exit_status is None

    def spawn(self) -> None:
        """Start the process and send it ``init`` (no event loop needed: racbotd calls this
        before its heavy imports, so the loop's own start-up overlaps them). Records wait
        in the channel until :meth:`attach`.

        Raises:
            ControlLoopError: the process could not be started.
        """
        if self.process is not None:
            return
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        for sock in (ours, theirs):
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER_BYTES)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER_BYTES)
        path, offset, size = self._window
        init = encode_message("init", plain_config(self._config), path, offset, size)
        if len(init) > MAX_RECORD_BYTES:
            ours.close()
            theirs.close()
            raise ControlLoopError(f"the configuration is too large to send ({len(init)} bytes)")
        try:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "racbotd.realtime", "--fd", str(theirs.fileno())],
                pass_fds=(theirs.fileno(),),
                stdin=subprocess.DEVNULL,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )
        except OSError as exc:
            ours.close()
            raise ControlLoopError(f"cannot start the control loop's process: {exc}") from exc
        finally:
            theirs.close()
        ours.send(init)
        ours.setblocking(False)
        self._sock = ours
        log.info("control loop process started (pid %d)", self.process.pid)

    async def start(self) -> None:
        """:meth:`spawn` (unless done already), then :meth:`attach`."""
        self.spawn()
        await self.attach()

    async def attach(self) -> None:
        """Read the channel from this event loop, and watch the process's exit."""
        assert self.process is not None and self._sock is not None
        loop = asyncio.get_running_loop()
        loop.add_reader(self._sock.fileno(), self._readable)
        self._waiter = asyncio.create_task(self._wait(), name="control-loop-exit")

    def send(self, record: list[Any]) -> bool:
        """Send one message (``[name, *fields]``) without blocking; False if it was dropped
        (the channel is full or closed)."""
        sock = self._sock
        if sock is None:
            self.sends_dropped += 1
            return False
        try:
            sock.send(encode_message(*record), socket.MSG_DONTWAIT)
        except (BlockingIOError, OSError):
            self.sends_dropped += 1
            return False
        self._last_sent_s = self._clock()
        return True

    def _readable(self) -> None:
        sock = self._sock
        if sock is None:
            return
        on_tick, on_event = self._on_tick, self._on_event
        for _ in range(RECORDS_PER_CALLBACK):  # the rest at the next turn of the event loop
            try:
                size = sock.recv_into(self._buffer)
            except BlockingIOError:
                break
            except OSError:
                size = 0
            if not size:
                self._close_channel()
                return
            try:
                records = decode_all(self._view[:size])
            except RecordError as exc:
                self.bad_records += 1
                log.error("control loop sent a bad record: %s", exc)
                continue
            for record in records:
                self.records_in += 1
                if isinstance(record, TickRecord):
                    on_tick(record)
                else:
                    on_event(record)
        now = self._clock()
        if now - self._last_sent_s >= ALIVE_PERIOD_S:
            self.send(["alive"])

    def _close_channel(self) -> None:
        sock = self._sock
        if sock is None:
            return
        with contextlib.suppress(Exception):
            asyncio.get_running_loop().remove_reader(sock.fileno())
        sock.close()
        self._sock = None

    async def _wait(self) -> None:
        process = self.process
        assert process is not None
        code = await _exited(process)
        self.exit_status = code
        self._readable()  # the last records (its "stopped" event)
        self._close_channel()
        if not self._stopping:
            self._on_exit(code)

    async def stop(self) -> int | None:
        """Ask the process to stop (PWM cleared, outputs disabled) and wait for it; killed
        after :data:`STOP_TIMEOUT_S`. Returns its exit status."""
        self._stopping = True
        process = self.process
        if process is None:
            return None
        if process.poll() is None:
            self.send(["stop"])
            try:
                async with asyncio.timeout(STOP_TIMEOUT_S):
                    await _exited(process)
            except TimeoutError:
                log.error("control loop did not stop within %.0f s: killed", STOP_TIMEOUT_S)
                process.kill()
                await _exited(process)
        if self._waiter is not None:
            with contextlib.suppress(asyncio.CancelledError):
                await self._waiter
        else:  # never attached: read what it said before it stopped
            self._readable()
        self._close_channel()
        self.exit_status = process.returncode
        return process.returncode


async def _exited(process: subprocess.Popen[bytes]) -> int:
    """Wait for ``process`` to exit without blocking the event loop (a pidfd where the
    kernel has them, else a thread); its exit status."""
    if process.poll() is not None:
        return process.returncode
    loop = asyncio.get_running_loop()
    try:
        pidfd = os.pidfd_open(process.pid)
    except (AttributeError, OSError):
        return await asyncio.to_thread(process.wait)
    done = loop.create_future()
    loop.add_reader(pidfd, lambda: done.done() or done.set_result(None))
    try:
        while process.poll() is None:
            await done
    finally:
        loop.remove_reader(pidfd)
        os.close(pidfd)
    return process.returncode
