"""A synchronous face of the brain for scripts: the Brain's event loop in a background thread.

Every blocking method hands its coroutine to that loop (``run_coroutine_threadsafe``) and
waits for the outcome, so it returns or raises exactly what the async method does. The
callbacks (``on_event``, ``on_telemetry``) run on the loop's thread: they must not call the
SyncBrain back (that would wait on itself; it raises RuntimeError instead).
"""

from __future__ import annotations

import asyncio
import copy
import threading
import time
from collections.abc import Callable, Coroutine, Iterable, Sequence
from typing import Any, TypeVar

from protocol import Ack, Message, Status, Telemetry, Waypoint
from racbotd.brain._brain import (
    DEFAULT_BRAIN_PORT,
    Brain,
    BrainStats,
    ConnectionEvent,
    RobotHandle,
)
from racbotd.brain._core import MAX_PENDING, RobotStats
from racbotd.brain._errors import BrainError

__all__ = ["SyncBrain", "SyncRobotHandle"]

R = TypeVar("R")

JOIN_TIMEOUT_S = 5.0
"""Bound on waiting for the loop's thread to end in :meth:`SyncBrain.close`."""


class SyncRobotHandle:
    """The blocking twin of :class:`RobotHandle` (same methods, same exceptions)."""

    def __init__(self, brain: SyncBrain, handle: RobotHandle) -> None:
        self._brain = brain
        self.handle = handle
        """The async handle (to use on the loop's thread, e.g. in callbacks)."""

    def __repr__(self) -> str:
        return f"<SyncRobotHandle {self.handle!r}>"

    @property
    def robot_id(self) -> int:
        return self.handle.robot_id

    @property
    def connected(self) -> bool:
        """The robot is connected now."""
        return self.handle.connected

    @property
    def peer(self) -> str | None:
        """``host:port`` of the robot's connection (None when not connected)."""
        return self.handle.peer

    @property
    def telemetry(self) -> Telemetry | None:
        """The newest Telemetry (None before the first)."""
        return self.handle.telemetry

    @property
    def stats(self) -> RobotStats:
        """A copy of the robot's counters, taken on the loop (consistent)."""
        return self._brain._call(lambda: copy.deepcopy(self.handle.stats))

    def telemetry_age_s(self) -> float | None:
        """Seconds since the newest Telemetry arrived (None: none yet)."""
        return self.handle.telemetry_age_s()

    def next_telemetry(self, timeout_s: float) -> Telemetry:
        """The next Telemetry to arrive; TimeoutError after ``timeout_s``."""
        return self._brain._run(self.handle.next_telemetry(timeout_s))

    def send(self, message: Message) -> Ack | Status:
        """Send a command or StatusRequest (seq and stamp filled in) and wait for the answer."""
        return self._brain._run(self.handle.send(message))

    def set_velocity(self, angle_rad: float, speed_mps: float) -> Ack:
        return self._brain._run(self.handle.set_velocity(angle_rad, speed_mps))

    def set_trajectory(
        self, waypoints: Sequence[Waypoint | tuple[float, float, float, float]]
    ) -> Ack:
        return self._brain._run(self.handle.set_trajectory(waypoints))

    def set_point(self, x_m: float, y_m: float, heading_rad: float | None = None) -> Ack:
        return self._brain._run(self.handle.set_point(x_m, y_m, heading_rad))

    def halt(self) -> Ack:
        return self._brain._run(self.handle.halt())

    def kick(self, power: float) -> Ack:
        return self._brain._run(self.handle.kick(power))

    def status(self) -> Status:
        return self._brain._run(self.handle.status())


class SyncBrain:
    """:class:`Brain` for synchronous scripts (same constructor arguments).

    ``with SyncBrain(port=7410) as brain:`` starts it (:meth:`start`) and closes it at the
    end (:meth:`close`); ``brain.wait_for_robots([0], 10)[0].set_point(1.0, 0.0)``.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_BRAIN_PORT,
        *,
        auth_key: bytes | None = None,
        robot_ids: Iterable[int] | None = None,
        reply_timeout_s: float = 2.0,
        max_robots: int = 16,
        on_event: Callable[[ConnectionEvent], object] | None = None,
        clock: Callable[[], float] = time.monotonic,
        on_telemetry: Callable[[RobotHandle, Telemetry], object] | None = None,
        max_pending: int = MAX_PENDING,
    ) -> None:
        self.brain = Brain(
            host,
            port,
            auth_key=auth_key,
            robot_ids=robot_ids,
            reply_timeout_s=reply_timeout_s,
            max_robots=max_robots,
            on_event=on_event,
            clock=clock,
            on_telemetry=on_telemetry,
            max_pending=max_pending,
        )
        """The async Brain (to use on the loop's thread)."""
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._handles: dict[int, SyncRobotHandle] = {}

    # --- life ---

    def start(self) -> tuple[str, int]:
        """Start the loop's thread and listen; returns the bound (host, port)."""
        if self._thread is not None:
            raise RuntimeError("the SyncBrain is already started")
        loop = asyncio.new_event_loop()
        thread = threading.Thread(
            target=self._serve_loop, args=(loop,), name="racbotd-brain", daemon=True
        )
        self._loop, self._thread = loop, thread
        thread.start()
        try:
            return self._run(self.brain.start())
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Stop the brain (pending commands fail with NotConnected) and its thread."""
        loop, thread = self._loop, self._thread
        if loop is None or thread is None:
            return
        try:
            if thread.is_alive():
                self._run(self.brain.stop())
        finally:
            loop.call_soon_threadsafe(loop.stop)
            thread.join(JOIN_TIMEOUT_S)
            self._loop = self._thread = None

    def __enter__(self) -> SyncBrain:
        self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # --- robots ---

    @property
    def address(self) -> tuple[str, int] | None:
        """The bound (host, port) while serving."""
        return self.brain.address

    @property
    def stats(self) -> BrainStats:
        """A copy of the brain's counters."""
        return self._call(lambda: copy.copy(self.brain.stats))

    @property
    def events(self) -> list[ConnectionEvent]:
        """The newest connection events, oldest first."""
        return self._call(lambda: self.brain.events)

    def robot(self, robot_id: int) -> SyncRobotHandle:
        """The handle of robot ``robot_id`` (one per id, as :meth:`Brain.robot`)."""
        handle = self._handles.get(robot_id)
        if handle is None:
            handle = SyncRobotHandle(self, self._call(lambda: self.brain.robot(robot_id)))
            handle = self._handles.setdefault(robot_id, handle)
        return handle

    @property
    def connected(self) -> dict[int, SyncRobotHandle]:
        """The robots connected now, by id."""
        ids = self._call(lambda: list(self.brain.connected))
        return {i: self.robot(i) for i in ids}

    def wait_for_robots(
        self, robot_ids: Iterable[int], timeout_s: float
    ) -> dict[int, SyncRobotHandle]:
        """Wait until every robot of ``robot_ids`` is connected (TimeoutError naming the
        missing ones after ``timeout_s``); their handles by id."""
        ids = list(robot_ids)
        self._run(self.brain.wait_for_robots(ids, timeout_s))
        return {i: self.robot(i) for i in ids}

    def halt_all(self) -> dict[int, Ack | BrainError]:
        """A Halt to every connected robot at once; each Ack or BrainError, by id."""
        return self._run(self.brain.halt_all())

    # --- the loop's thread ---

    @staticmethod
    def _serve_loop(loop: asyncio.AbstractEventLoop) -> None:
        asyncio.set_event_loop(loop)
        try:
            loop.run_forever()
        finally:
            tasks = asyncio.all_tasks(loop)
            for task in tasks:
                task.cancel()
            if tasks:
                loop.run_until_complete(asyncio.gather(*tasks, return_exceptions=True))
            loop.run_until_complete(loop.shutdown_asyncgens())
            loop.close()

    def _run(self, coroutine: Coroutine[Any, Any, R]) -> R:
        """Run ``coroutine`` on the loop and wait for its outcome."""
        loop = self._loop
        if loop is None or self._thread is None:
            coroutine.close()
            raise RuntimeError("the SyncBrain is not started")
        if threading.current_thread() is self._thread:
            coroutine.close()
            raise RuntimeError("a SyncBrain called from its own loop (a callback): use .brain")
        future = asyncio.run_coroutine_threadsafe(coroutine, loop)
        try:
            return future.result()
        except BaseException:
            future.cancel()  # KeyboardInterrupt while waiting: do not leave it running
            raise

    def _call(self, function: Callable[[], R]) -> R:
        """Run a plain function on the loop (reads of state the loop changes)."""
        if self._loop is None:
            return function()  # not started: nothing runs concurrently

        async def call() -> R:
            return function()

        return self._run(call())
