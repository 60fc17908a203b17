"""Commands in arrival order, with a Halt that never waits (PROTOCOL.md §5).

Most commands are executed in the callback that decoded them. A setTrajectory that does not
compile in one step (many waypoints: ~0.5 ms a segment) runs as a task, one
:data:`PLAN_SLICE_S` slice of segments at a time, and the commands that arrive meanwhile
(from any connection) wait behind it, in order, so that a later command never takes effect
before an earlier one. A Halt does not wait: it acts at once, the job being compiled and
everything waiting are dropped and answered ``superseded``, then the Halt's own Ack.
"""

from __future__ import annotations

import asyncio
import collections
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import protocol
from protocol import Message, Session
from racbotd.daemon.core import RATE_LIMITED, CommandSource
from racbotd.motion import PlanJob

if TYPE_CHECKING:
    from racbotd.daemon.control_socket import ControlConnection
    from racbotd.daemon.service import Daemon

__all__ = ["MAX_QUEUED_COMMANDS", "PLAN_SLICE_S", "CommandQueue", "Pending"]

PLAN_SLICE_S = 0.0005
"""A setTrajectory is compiled in slices of about this much time (whole segments, ~0.5 ms
each) before other callbacks run [s]."""
MAX_QUEUED_COMMANDS = 64
"""Commands waiting behind one being compiled (more are refused rate_limited)."""


@dataclass
class Pending:
    """A command waiting behind one being compiled, with what answering it needs."""

    message: protocol.Command
    source: CommandSource
    session: Session
    send: Callable[[Message], object]
    client: ControlConnection | None


class CommandQueue:
    """The daemon's commands in arrival order (see the module docstring); the daemon
    executes (``_execute``) and answers (``_answer``) each."""

    def __init__(self, daemon: Daemon) -> None:
        self._daemon = daemon
        self._waiting: collections.deque[Pending] = collections.deque()
        self._job: tuple[PlanJob, Pending] | None = None
        self._task: asyncio.Task[None] | None = None

    def take(self, pending: Pending) -> None:
        """A command arrived (see the module docstring)."""
        daemon = self._daemon
        if isinstance(pending.message, protocol.Halt):
            # The Halt acts first (it reaches the control loop in _execute), then what it
            # supersedes is dropped and answered, then the Halt itself: answers stay in order.
            halted = daemon._execute(pending)
            self.drop_all("a Halt arrived while this command was being planned")
            daemon._answer(pending, halted)
            return
        if self._job is not None or self._waiting:
            if len(self._waiting) >= MAX_QUEUED_COMMANDS:
                daemon.rate_limited += 1
                pending.send(
                    pending.session.error(
                        RATE_LIMITED,
                        f"{MAX_QUEUED_COMMANDS} commands already wait behind a setTrajectory "
                        "being planned",
                        in_reply_to=pending.message.seq,
                    )
                )
                return
            self._waiting.append(pending)
            return
        self._run(pending)

    def _run(self, pending: Pending) -> None:
        daemon = self._daemon
        result: Any = daemon._execute(pending)
        if not isinstance(result, PlanJob):
            daemon._answer(pending, result)
            return
        if not isinstance(pending.message, protocol.SetTrajectory) and result.advance():
            daemon._answer(pending, daemon.core.finish(result))  # compiled in one step
            daemon._flush_outbox()
            return
        self._job = (result, pending)
        self._task = asyncio.create_task(self._compile(), name="plan")

    async def _compile(self) -> None:
        daemon = self._daemon
        clock = time.perf_counter
        while self._job is not None:
            # Yield first: what is already waiting (the rest of a burst of frames: a Halt
            # behind the trajectory) runs before the next slice.
            await asyncio.sleep(0)
            if self._job is None:
                return
            job, pending = self._job
            end = clock() + PLAN_SLICE_S
            finished = False
            while True:
                if job.advance():
                    finished = True
                    break
                if clock() >= end:
                    break
            if finished:
                self._job = None
                self._task = None
                daemon._answer(pending, daemon.core.finish(job))
                daemon._flush_outbox()
                # The commands that waited, in order; a new job gets a task of its own.
                while self._waiting and self._job is None:
                    self._run(self._waiting.popleft())
                return

    def drop_all(self, why: str) -> None:
        """Drop the job being compiled and every waiting command; each answered
        ``superseded``."""
        daemon = self._daemon
        if self._job is not None:
            job, pending = self._job
            self._job = None
            job.drop()
            daemon._answer(pending, daemon.core.finish(job))
        if self._task is not None:
            self._task.cancel()
            self._task = None
        while self._waiting:
            pending = self._waiting.popleft()
            daemon._answer(pending, daemon.core.superseded(why))
