"""The brain library: the team's AI commands its robots through it (PROTOCOL.md).

The robots' daemons connect out to the brain (§1), so a :class:`Brain` is an asyncio TCP
server (default port 7410). Per connection it runs the Hello exchange as the daemon expects
it (§6): it waits for the robot's Hello, which the daemon sends at once, and answers with
its own echoing the robot's ``robot_id`` (a brain serving several robots on one port), then
refuses what it does not take with the protocol's ``Error`` before closing:
``unexpected_role``, ``unsupported_version``, ``hello_expected``, ``out_of_range`` for a
robot id outside ``robot_ids`` or beyond ``max_robots``, ``auth_required`` /
``auth_failed`` with ``auth_key`` (§9: every frame both ways tagged and checked by the
connection's :class:`protocol.Session`). The refusal is a ``refused``
:class:`ConnectionEvent`.

Robots are :class:`RobotHandle` objects, one per id for the Brain's life
(``brain.robot(3)``), before the robot connects and across its reconnections. Commands are
numbered per connection (``seq``, §5) and stamped with the brain's clock; each awaits its
answer, matched by ``in_reply_to``: ``Ack`` (or ``Status`` for ``status()``) is returned,
an ``Error`` raises :class:`CommandRefused` (its ``code``), no answer within
``reply_timeout_s`` :class:`ReplyTimeout`, a connection that ends first (or a robot not
connected) :class:`NotConnected`. An answer naming no pending command (a late one) is
counted in ``stats.unmatched_replies``, never an error. A bad frame from a robot is counted
(``stats.bad_frames``) and answered with the protocol's ``Error``; a fatal one ends that
connection; a well-formed message the link does not take is answered
``unexpected_message``; nothing a robot sends stops the server.

A second connection for a robot that is connected replaces the first (a rebooted robot's
new link while the old half-open one has not timed out): the old one is closed, its pending
commands fail with NotConnected, and the events are ``replaced`` (the old peer) then
``connected``. Everything is bounded: pending commands per robot (``max_pending``, the
oldest given up), events (:data:`MAX_EVENTS`), round-trip samples per robot, unread output
per connection (a robot that stops reading is disconnected), connections (twice
``max_robots``, for handshakes and half-open old links).

:class:`SyncBrain` runs a Brain's loop in a background thread for plain scripts; its
:class:`SyncRobotHandle` methods block and raise the same exceptions. The Hello exchange is
``protocol.Connection`` driven by :mod:`racbotd.connection`, with the connection tracking
of a server (shared with the daemon, racbotctl and the simulator's fake services); the
brain's own sans-IO rules are ``racbotd.brain._core``.
"""

from racbotd.brain._brain import (
    DEFAULT_BRAIN_PORT,
    MAX_EVENTS,
    Brain,
    BrainStats,
    ConnectionEvent,
    EventKind,
    Request,
    RobotHandle,
)
from racbotd.brain._core import MAX_PENDING, MAX_REPLY_SAMPLES, RobotStats, summarize_ms
from racbotd.brain._errors import BrainError, CommandRefused, NotConnected, ReplyTimeout
from racbotd.brain._sync import SyncBrain, SyncRobotHandle

__all__ = [
    "DEFAULT_BRAIN_PORT",
    "MAX_EVENTS",
    "MAX_PENDING",
    "MAX_REPLY_SAMPLES",
    "Brain",
    "BrainError",
    "BrainStats",
    "CommandRefused",
    "ConnectionEvent",
    "EventKind",
    "NotConnected",
    "ReplyTimeout",
    "Request",
    "RobotHandle",
    "RobotStats",
    "SyncBrain",
    "SyncRobotHandle",
    "summarize_ms",
]
