"""Per-connection message-rate limits of the daemon (sans-IO: time is an argument).

A peer may send at most ``links.max_commands_per_s`` commands (``command_burst`` at once)
and ``links.max_status_per_s`` StatusRequests (``status_burst`` at once) per connection;
a message beyond its bucket is answered with ``Error`` ``rate_limited`` and has no effect.
``Halt`` is never limited: it costs no token and is taken even from an empty bucket, so a
flooding brain cannot keep the operator (or itself) from stopping the robot.

Why two buckets: a command costs tens of microseconds in the loop's thread, a Status about
a millisecond (it sorts the loop-statistics window), so each gets its own budget. What the
limits protect is the 1 kHz control loop (RELIABILITY.md); with at most
``links.max_control_clients`` control connections and one brain the total is bounded too.
"""

from __future__ import annotations

import math

import protocol
from racbotd.config import LinksConfig

__all__ = ["ConnectionLimits", "TokenBucket"]

_LIMITED_COMMANDS = (protocol.SetVelocity, protocol.SetTrajectory, protocol.SetPoint, protocol.Kick)
"""The commands a bucket limits: every command but Halt."""


class TokenBucket:
    """``rate_per_s`` tokens a second, at most ``burst`` saved; ``rate_per_s == 0``: no limit.

    The bucket starts full. :meth:`take` spends one token if there is one.
    """

    __slots__ = ("_last_s", "_tokens", "burst", "rate_per_s")

    def __init__(self, rate_per_s: float, burst: int, now_s: float) -> None:
        if not (math.isfinite(rate_per_s) and rate_per_s >= 0.0) or burst < 1:
            raise ValueError(f"need rate_per_s >= 0 and burst >= 1, got {rate_per_s}, {burst}")
        self.rate_per_s = rate_per_s
        self.burst = burst
        self._tokens = float(burst)
        self._last_s = now_s

    def take(self, now_s: float) -> bool:
        """Spend one token at ``now_s``; False when the bucket is empty (the message is over)."""
        if self.rate_per_s == 0.0:
            return True
        elapsed_s = now_s - self._last_s
        if elapsed_s > 0.0:
            self._tokens = min(self.burst, self._tokens + elapsed_s * self.rate_per_s)
            self._last_s = now_s
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False


class ConnectionLimits:
    """The rate limits of one brain or control connection (see the module docstring)."""

    __slots__ = ("commands", "limited", "status")

    def __init__(self, links: LinksConfig, now_s: float) -> None:
        self.commands = TokenBucket(links.max_commands_per_s, links.command_burst, now_s)
        self.status = TokenBucket(links.max_status_per_s, links.status_burst, now_s)
        self.limited = 0
        """Messages refused on this connection."""

    def refusal(self, message: protocol.Message, now_s: float) -> str | None:
        """None when ``message`` may go on, else the reason of its ``rate_limited`` Error.

        Only commands (Halt excepted) and StatusRequests are limited; other messages pass.
        """
        if isinstance(message, protocol.StatusRequest):
            bucket, what = self.status, "StatusRequests"
        elif isinstance(message, protocol.Halt):
            return None
        elif isinstance(message, _LIMITED_COMMANDS):
            bucket, what = self.commands, "commands"
        else:
            return None
        if bucket.take(now_s):
            return None
        self.limited += 1
        return (
            f"more than {bucket.rate_per_s:g} {what}/s (burst {bucket.burst}) on this "
            f"connection: {message.type} seq {message.seq} not executed; Halt is never limited"
        )
