"""Telemetry from the daemon's control socket for the visualiser (no matplotlib here).

Two ways to read it:

- :func:`collect_telemetry`: a coroutine that gathers the Telemetry of ``duration_s``
  seconds (the headless ``viz --png FILE`` snapshot);
- :class:`TelemetryFeed`: a background thread with its own asyncio loop that keeps a
  connection open (reconnecting after the daemon restarts) and queues what arrives, while
  the GUI's main thread polls it from a timer. A GUI toolkit owns the main thread's event
  loop, so the socket gets its own; the queue is a bounded deque (thread-safe append and
  popleft), so a window that stops polling loses old messages, never memory.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import threading
import time

import protocol
from racbotd.control_client import ControlClient, ControlSocketError

__all__ = ["QUEUE_MESSAGES", "RECONNECT_S", "TelemetryFeed", "collect_telemetry"]

QUEUE_MESSAGES = 1000
"""Telemetry messages queued for the window at most (100 s at 10 Hz)."""
RECONNECT_S = 1.0
"""Pause between reconnection attempts after the daemon went away [s]."""


async def collect_telemetry(
    path: str,
    duration_s: float,
    connect_timeout_s: float = 5.0,
    robot_id: int | None = None,
    key_file: str | None = None,
) -> list[protocol.Telemetry]:
    """The Telemetry messages received during ``duration_s`` after connecting to ``path``.

    Raises ControlSocketError when the daemon cannot be reached; a connection that ends
    early returns what arrived until then.
    """
    client = await ControlClient.connect(path, connect_timeout_s, robot_id, key_file=key_file)
    out: list[protocol.Telemetry] = []
    try:
        deadline = time.monotonic() + duration_s
        while (left := deadline - time.monotonic()) > 0.0:
            try:
                message = await client.next(left)
            except TimeoutError:
                break
            except (protocol.ProtocolError, OSError):
                break
            if message is None:
                break
            if isinstance(message, protocol.Telemetry):
                out.append(message)
    finally:
        await client.close()
    return out


class TelemetryFeed:
    """A control-socket connection on a background thread; the GUI calls :meth:`drain`.

    :meth:`start` returns at once; :meth:`wait_connected` blocks until the first connection
    is up (None) or failed (the reason). After that the feed reconnects every
    :data:`RECONNECT_S` while :attr:`state` says what is going on. :meth:`stop` ends it.
    """

    def __init__(
        self,
        path: str,
        connect_timeout_s: float = 5.0,
        robot_id: int | None = None,
        key_file: str | None = None,
    ) -> None:
        self.path = path
        self._key_file = key_file
        self.state = "connecting"
        self._connect_timeout_s = connect_timeout_s
        self._robot_id = robot_id
        self._queue: collections.deque[protocol.Telemetry] = collections.deque(
            maxlen=QUEUE_MESSAGES
        )
        self._first = threading.Event()
        self._error: str | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._task: asyncio.Task[None] | None = None
        self._thread = threading.Thread(target=self._run, name="viz-telemetry", daemon=True)

    def start(self) -> None:
        """Start the thread (connects in the background)."""
        self._thread.start()

    def wait_connected(self, timeout_s: float) -> str | None:
        """Block until the first connection is up (None) or failed (its reason)."""
        if not self._first.wait(timeout_s):
            return f"no connection to {self.path} within {timeout_s:g} s"
        return self._error

    def drain(self) -> list[protocol.Telemetry]:
        """Every Telemetry queued since the last call, oldest first."""
        out = []
        queue = self._queue
        while queue:
            out.append(queue.popleft())
        return out

    def stop(self, timeout_s: float = 2.0) -> None:
        """Cancel the connection and join the thread (bounded)."""
        loop, task = self._loop, self._task
        if loop is not None and task is not None:
            with contextlib.suppress(RuntimeError):  # the loop already ended
                loop.call_soon_threadsafe(task.cancel)
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    # --- the thread ------------------------------------------------------------------------
    def _run(self) -> None:
        with contextlib.suppress(asyncio.CancelledError):
            asyncio.run(self._main())
        self._first.set()

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._task = asyncio.current_task()
        connected_once = False
        while True:
            try:
                client = await ControlClient.connect(
                    self.path, self._connect_timeout_s, self._robot_id, key_file=self._key_file
                )
            except ControlSocketError as exc:
                if not connected_once:
                    self._error = str(exc)
                    self._first.set()
                    return
                self.state = f"disconnected, retrying: {exc}"
                await asyncio.sleep(RECONNECT_S)
                continue
            connected_once = True
            self.state = "up"
            self._first.set()
            try:
                await self._read(client)
            finally:
                await client.close()
            await asyncio.sleep(RECONNECT_S)

    async def _read(self, client: ControlClient) -> None:
        try:
            while (message := await client.next()) is not None:
                if isinstance(message, protocol.Telemetry):
                    self._queue.append(message)
            self.state = "racbotd closed the connection; reconnecting"
        except (protocol.ProtocolError, OSError) as exc:
            self.state = f"connection lost ({exc}); reconnecting"
