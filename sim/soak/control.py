"""The soak's control-socket client: what it knows of the daemon, and its command source.

One :class:`~racbotd.control_client.ControlClient` connection carries the control source's
commands and brings the daemon's Telemetry (:class:`DaemonState`: pose, links, faults) and
its Status replies (the loop statistics, one window per poll). Replies are matched to their
command by the brain library's own sans-IO rule (:class:`racbotd.brain._core.ReplyBook`:
one answer per command, none after :data:`~sim.soak.plan.REPLY_TIMEOUT_S` = unanswered), so
both sources are counted the same way.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import protocol
from racbotd.brain import RobotStats
from racbotd.brain._core import ReplyBook
from racbotd.control_client import ControlClient, ControlSocketError
from sim.soak.plan import REPLY_TIMEOUT_S
from sim.soak.processes import SoakError

__all__ = ["ControlSource", "DaemonState"]

CONNECT_ATTEMPTS = 50
CONNECT_RETRY_S = 0.1


@dataclass
class DaemonState:
    """What the soak knows of the daemon, from its Telemetry and Status."""

    telemetry: protocol.Telemetry | None = None
    status: protocol.Status | None = None
    daemon_faults: Counter[str] = field(default_factory=Counter)
    """Telemetry messages that listed each fault (10 Hz: not a count of faults)."""
    fault_mode_telemetry: int = 0
    telemetry_s: float = 0.0
    """When the latest Telemetry arrived (monotonic)."""
    telemetry_count: int = 0
    not_localised_telemetry: int = 0

    def pose(self) -> tuple[float, float]:
        """The latest estimated position (the origin before any Telemetry)."""
        t = self.telemetry
        return (t.pose.x_m, t.pose.y_m) if t is not None else (0.0, 0.0)

    def link(self, name: str) -> str | None:
        """The state of the daemon's link ``name`` in the latest Telemetry."""
        t = self.telemetry
        return None if t is None or t.links is None else t.links.get(name)

    def on_telemetry(self, message: protocol.Telemetry) -> None:
        """Take in one Telemetry."""
        self.telemetry, self.telemetry_s = message, time.monotonic()
        self.telemetry_count += 1
        self.not_localised_telemetry += not message.localised
        self.fault_mode_telemetry += message.mode == "fault"
        for fault in message.faults:
            self.daemon_faults[fault[:200]] += 1


class ControlSource:
    """The control connection: sends, matches replies, records the statistics windows.

    ``now()`` is the soak's clock (the windows' ``t_s``). ``failure`` says why the
    connection failed, ``closed`` that the daemon closed it.
    """

    def __init__(self, state: DaemonState, now: Callable[[], float]) -> None:
        self.state = state
        self.now = now
        self.stats = RobotStats()
        self.book: ReplyBook[bool] = ReplyBook(self.stats, reply_timeout_s=REPLY_TIMEOUT_S)
        """Commands awaiting their reply; a token True marks a statistics poll."""
        self.by_type: Counter[str] = Counter()
        self.windows: list[dict[str, float]] = []
        self.client: ControlClient | None = None
        self.closed = False
        self.failure: str | None = None

    async def connect(self, path: str) -> None:
        """Connect (retrying while the daemon sets its socket up); SoakError if it cannot."""
        for _attempt in range(CONNECT_ATTEMPTS):
            try:
                self.client = await ControlClient.connect(path)
                return
            except ControlSocketError:
                await asyncio.sleep(CONNECT_RETRY_S)
        raise SoakError(f"cannot connect to racbotd's control socket {path}")

    async def close(self) -> None:
        """Close the connection (if any)."""
        if self.client is not None:
            await self.client.close()

    async def watch(self) -> None:
        """Read until the connection ends: Telemetry into the state, replies matched."""
        assert self.client is not None
        while True:
            try:
                message = await self.client.next()
            except (protocol.ProtocolError, OSError) as exc:
                self.failure = f"control connection failed: {exc}"
                message = None
            if message is None:
                self.closed = True
                return
            if isinstance(message, protocol.Telemetry):
                self.state.on_telemetry(message)
            elif isinstance(message, protocol.Ack | protocol.Error | protocol.Status):
                answer = self.book.answer(message, time.monotonic())
                if answer is not None and isinstance(message, protocol.Status):
                    self.state.status = message
                    if answer.pending.token:  # one statistics window per poll period
                        self._on_status(message)

    def send(self, message: protocol.Message, poll: bool = False) -> int | None:
        """Send and expect a reply; returns the seq (None: no connection)."""
        if self.client is None or self.closed:
            return None
        seq = self.client.send(message)
        self.book.sent(seq, message.type, time.monotonic(), poll)
        self.by_type[message.type] += 1
        return seq

    def expire(self) -> None:
        """Count the commands unanswered for REPLY_TIMEOUT_S as unanswered."""
        self.book.expire(time.monotonic())

    def give_up(self) -> None:
        """The run is over: every command still awaiting its reply is unanswered."""
        self.book.close()

    async def final_status(self) -> protocol.Status | None:
        """Wait out the replies, then one last Status (the recovery check)."""
        deadline = time.monotonic() + REPLY_TIMEOUT_S
        while len(self.book) and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        before = self.stats.status_replies
        self.send(protocol.StatusRequest(seq=0))
        deadline = time.monotonic() + REPLY_TIMEOUT_S
        while self.stats.status_replies == before and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        return self.state.status if self.stats.status_replies > before else None

    def _on_status(self, status: protocol.Status) -> None:
        loop = status.loop
        if loop is None:
            return
        self.windows.append(
            {
                "t_s": self.now(),
                "jitter_p50_us": loop.jitter_p50_us,
                "jitter_p99_us": loop.jitter_p99_us,
                "jitter_max_us": loop.jitter_max_us,
                "tick_p99_us": float(status.counters.get("tick_p99_us", math.nan)),
                "ticks": float(loop.ticks),
                "overruns": float(loop.overruns),
            }
        )
