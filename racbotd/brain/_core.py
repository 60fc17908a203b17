"""The brain's sans-IO core: reply matching per connection, admission, counters.

Nothing here touches a socket or a clock: times are arguments, and what the asyncio shell
(:mod:`racbotd.brain._brain`) must do comes back as values. :class:`ReplyBook` holds one
connection's requests awaiting their answer (PROTOCOL.md §5: every command is answered by
exactly one ``Ack`` or ``Error``, a ``StatusRequest`` by a ``Status``, matched by
``in_reply_to``), bounded in number and in time; :func:`admit` decides whether a robot that
said Hello may take a place; :class:`RobotStats` counts what happened to one robot over every
connection it made.
"""

from __future__ import annotations

import collections
from collections.abc import Collection, Iterable
from dataclasses import dataclass, field
from typing import Generic, TypeVar

from protocol import Ack, Error, Status
from racbotd.stats import summarize, table_figures

__all__ = [
    "MAX_PENDING",
    "MAX_REPLY_SAMPLES",
    "Answer",
    "Pending",
    "ReplyBook",
    "RobotStats",
    "admit",
    "summarize_ms",
]

MAX_PENDING = 256
"""Requests awaiting their answer per connection; beyond it the oldest is given up
(unanswered). A robot answers in milliseconds, so this many outstanding means it is not."""
MAX_REPLY_SAMPLES = 10_000
"""Round trips kept per robot for the percentiles (the newest)."""

T = TypeVar("T")


def summarize_ms(samples: Iterable[float]) -> dict[str, float]:
    """``{count, p50, p99, max}`` of round trips [ms]; NaN figures when there are none.

    Percentiles are :mod:`racbotd.stats`' (linear interpolation between ranks, numpy's
    default), as the daemon's own jitter figures.
    """
    summary = summarize(samples)
    return {"count": summary["count"], **table_figures(summary)}


@dataclass
class RobotStats:
    """What one robot was sent and answered, over every connection it made to the brain."""

    connections: int = 0
    """Connections accepted (the first one and every reconnection)."""
    commands_sent: int = 0
    """Requests sent: commands and StatusRequests."""
    acked: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    """Error replies to our requests, by code."""
    status_replies: int = 0
    unanswered: int = 0
    """Requests given up: no answer within the reply timeout, too many pending, or the
    connection ended first."""
    unmatched_replies: int = 0
    """Ack/Error/Status naming no request awaiting it (a late answer, or a stranger's)."""
    peer_errors: int = 0
    """Errors answering nothing of ours (the robot refusing a bad frame of ours)."""
    telemetry: int = 0
    bad_frames: int = 0
    """Frames from the robot that did not decode (each answered with an Error)."""
    unexpected: int = 0
    """Well-formed messages the brain link does not take (answered ``unexpected_message``)."""
    reply_samples_ms: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=MAX_REPLY_SAMPLES), repr=False
    )
    """Request sent -> its Ack or Error [ms], the newest MAX_REPLY_SAMPLES (Status answers,
    which take the daemon longer to build, are not mixed in)."""

    def reply_ms(self) -> dict[str, float]:
        """``{count, p50, p99, max}`` of the command round trips [ms] (NaN when none)."""
        return summarize_ms(self.reply_samples_ms)

    @property
    def answered(self) -> int:
        """Requests that got their answer (Ack, Error or Status)."""
        return self.acked + sum(self.errors.values()) + self.status_replies


@dataclass
class Pending(Generic[T]):
    """A request awaiting its answer; ``token`` is the shell's (its future)."""

    seq: int
    kind: str
    """The request's message type."""
    sent_s: float
    token: T


@dataclass(frozen=True)
class Answer(Generic[T]):
    """A reply matched to its request."""

    pending: Pending[T]
    reply: Ack | Error | Status
    after_s: float
    """Round trip: sent -> answered [s]."""


class ReplyBook(Generic[T]):
    """One connection's requests awaiting their answer, oldest first (sans-IO).

    :meth:`sent` registers a request, :meth:`answer` matches a reply by ``in_reply_to``,
    :meth:`expire` gives up the requests older than ``reply_timeout_s`` (``now - sent >=
    timeout``), :meth:`close` the rest when the connection ends. Every request leaves the
    book exactly once, and is counted once in ``stats``: answered (acked, errors,
    status_replies) or unanswered, so ``commands_sent == answered + unanswered + len(book)``.
    """

    def __init__(
        self, stats: RobotStats, *, reply_timeout_s: float, max_pending: int = MAX_PENDING
    ) -> None:
        if not reply_timeout_s > 0.0 or max_pending < 1:
            raise ValueError("reply_timeout_s must be > 0 and max_pending >= 1")
        self.stats = stats
        self.reply_timeout_s = reply_timeout_s
        self.max_pending = max_pending
        self._pending: collections.OrderedDict[int, Pending[T]] = collections.OrderedDict()

    def __len__(self) -> int:
        return len(self._pending)

    def sent(self, seq: int, kind: str, now_s: float, token: T) -> list[Pending[T]]:
        """Register a request just sent; returns the requests given up to make room."""
        given_up = []
        old = self._pending.pop(seq, None)  # a seq come round again (2^32 requests later)
        if old is not None:
            given_up.append(old)
        while len(self._pending) >= self.max_pending:
            given_up.append(self._pending.popitem(last=False)[1])
        self.stats.unanswered += len(given_up)
        self._pending[seq] = Pending(seq, kind, now_s, token)
        self.stats.commands_sent += 1
        return given_up

    def answer(self, reply: Ack | Error | Status, now_s: float) -> Answer[T] | None:
        """Match a reply to its request, counting it; None when it answers nothing pending
        (counted as unmatched, or as a peer error for an Error without ``in_reply_to``)."""
        stats = self.stats
        reply_to = reply.in_reply_to
        pending = self._pending.pop(reply_to, None) if reply_to is not None else None
        if pending is None:
            if isinstance(reply, Error) and reply_to is None:
                stats.peer_errors += 1
            else:
                stats.unmatched_replies += 1
            return None
        after_s = max(now_s - pending.sent_s, 0.0)
        if isinstance(reply, Status):
            stats.status_replies += 1
        else:
            stats.reply_samples_ms.append(after_s * 1000.0)
            if isinstance(reply, Ack):
                stats.acked += 1
            else:
                stats.errors[reply.code] = stats.errors.get(reply.code, 0) + 1
        return Answer(pending, reply, after_s)

    def next_deadline_s(self) -> float | None:
        """When the oldest request times out (None: nothing pending)."""
        for oldest in self._pending.values():
            return oldest.sent_s + self.reply_timeout_s
        return None

    def expire(self, now_s: float) -> list[Pending[T]]:
        """Give up the requests unanswered for ``reply_timeout_s``; returns them."""
        expired = []
        while self._pending:
            oldest = next(iter(self._pending.values()))
            if now_s - oldest.sent_s < self.reply_timeout_s:
                break
            expired.append(self._pending.popitem(last=False)[1])
        self.stats.unanswered += len(expired)
        return expired

    def close(self) -> list[Pending[T]]:
        """The connection ended: every request still pending is unanswered; returns them."""
        rest = list(self._pending.values())
        self._pending.clear()
        self.stats.unanswered += len(rest)
        return rest


def admit(
    robot_id: int,
    *,
    accepted: Collection[int] | None,
    connected: Collection[int],
    max_robots: int,
) -> str | None:
    """Whether a robot that said Hello may connect: None, or why not (an ``out_of_range``
    refusal's reason). A robot already connected may always connect again (its new
    connection replaces the old one); a new one needs a free place among ``max_robots``."""
    if accepted is not None and robot_id not in accepted:
        if len(accepted) == 1:
            (only,) = accepted
            return f"robot_id {robot_id} does not match {only}: this brain drives robot {only}"
        ids = ", ".join(str(i) for i in sorted(accepted))
        return f"robot_id {robot_id} is not one of this brain's robots ({ids})"
    if robot_id not in connected and len(connected) >= max_robots:
        return f"this brain serves at most {max_robots} robots at once and they are connected"
    return None
