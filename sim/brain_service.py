"""Fake brain service: plays a scenario of timed commands to a connected daemon, logs replies.

The daemon connects out to the brain (PROTOCOL.md §1); the brain is a TCP server (default
port :data:`DEFAULT_BRAIN_PORT`). Per connection:

1. Hello exchange: we send ours (role ``brain``) at once; the peer's must be role ``robot``
   (and its ``robot_id`` the configured one, when one is configured), else ``Error``
   (``unexpected_role`` / ``out_of_range`` / ``unsupported_version`` / ``hello_expected``)
   and close.
2. The scenario plays from the moment the daemon's Hello was accepted: command ``at_s`` is
   sent ``at_s`` seconds after that instant. (Relative to the connection, not to the start of
   the service: a daemon that connects late or reconnects gets the whole scenario, in time
   with its own start.) Each connection plays the scenario once, with its own seq counter
   (Hello is seq 0, commands follow) and ``stamp_s`` = the brain's monotonic clock.
3. Every ``Ack``/``Error`` is matched to its command by ``in_reply_to``; a command without a
   reply after ``reply_timeout_s`` is *unanswered*. Every reply, ``Status`` and ``Telemetry``
   is logged, one line per event (logger ``sim.brain``).

Authentication (PROTOCOL.md §9): with ``auth_key`` every frame both ways is tagged and
verified by the connection's :class:`protocol.Session`; a daemon without the key (or with
another) is refused at its Hello and counted in ``auth_failures``.

Fault recovery, as a real brain does it: the daemon holds its outputs off after a fault (a
card watchdog trip, PROTOCOL.md §5) until a new motion command clears it, so when a
Telemetry shows mode ``fault`` the brain re-sends the motion command in force (the last
setVelocity or setPoint it sent, unless a Halt came after it), at most once every
:data:`RESEND_PERIOD_S` while the fault lasts; counted in ``resent``. A setTrajectory is
not re-sent as it was: its first segment starts from wherever the robot stopped, so the
path it asks for is usually no longer feasible (``infeasible_trajectory``); the brain
sends a setPoint to its last waypoint instead (:func:`recovery_command`).

Operator injection: :meth:`BrainService.inject` sends a command at once on every live
connection; the CLI feeds it from stdin lines in the scenario syntax
(:func:`sim.scenario.parse_operator_line`, reader: :func:`start_stdin_reader`).

The per-connection logic is :class:`BrainSession`, sans-IO (time as an argument, returns
messages to send and log lines); :class:`BrainService` is the thin asyncio shell.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, TextIO

import protocol
from protocol import Ack, Error, Message, ProtocolError, Session, Status, Telemetry, error_for
from sim._link import (
    StreamMessages,
    StreamServer,
    first_completed,
    peer_name,
    server_handshake,
)
from sim.floor import percentile
from sim.scenario import Scenario, ScenarioCommand, ScenarioError, parse_operator_line

__all__ = [
    "DEFAULT_BRAIN_PORT",
    "BrainService",
    "BrainSession",
    "BrainSummary",
    "start_stdin_reader",
]

log = logging.getLogger("sim.brain")

DEFAULT_BRAIN_PORT = 7410
"""Fixed default port of the brain (vision 7411, truth feed 7412)."""
MAX_PENDING = 1024
"""Commands awaiting a reply per connection; beyond it the oldest counts as unanswered."""
MAX_REPLY_SAMPLES = 10_000
"""Command round trips kept for the summary's percentiles (the newest)."""
MAX_INJECTED = 64
"""Operator commands queued per connection before they are sent."""
RESEND_PERIOD_S = 0.5
"""While Telemetry shows a fault, the command in force is re-sent at most this often [s]."""
MOTION_TYPES = ("SetVelocity", "SetTrajectory", "SetPoint")


@dataclass
class BrainSummary:
    """What the brain sent and heard, over every connection so far."""

    connections: int = 0
    commands_sent: int = 0
    acked: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    """Error replies to our commands, by code."""
    unanswered: int = 0
    """No reply within ``reply_timeout_s`` (or none before the connection/service ended)."""
    pending: int = 0
    """Awaiting a reply now."""
    status_replies: int = 0
    telemetry: int = 0
    unmatched_replies: int = 0
    """Ack/Error/Status whose ``in_reply_to`` names no command awaiting a reply (late ones)."""
    peer_errors: int = 0
    """Error messages from the daemon that answer no command (e.g. about a bad frame of ours)."""
    protocol_errors: int = 0
    """Bad frames received from the daemon."""
    auth_failures: int = 0
    """Hellos or frames from a daemon that failed authentication (PROTOCOL.md §9)."""
    injected: int = 0
    scenarios_completed: int = 0
    """Connections on which every scenario command was sent."""
    resent: int = 0
    """Commands in force re-sent because Telemetry showed a fault."""
    faults_seen: int = 0
    """Telemetry messages that showed mode ``fault``."""
    reply_samples_ms: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=MAX_REPLY_SAMPLES), repr=False
    )
    """Command sent -> its Ack or Error [ms], the newest MAX_REPLY_SAMPLES."""

    def reply_ms(self) -> dict[str, float]:
        """{count, p50, p99, max} of the command round trips [ms] (NaN when none)."""
        ordered = sorted(self.reply_samples_ms)
        return {
            "count": len(ordered),
            "p50": percentile(ordered, 50.0),
            "p99": percentile(ordered, 99.0),
            "max": ordered[-1] if ordered else math.nan,
        }

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (for ``--json``): the counters and ``reply_ms``, not the samples."""
        out = {k: v for k, v in asdict(self).items() if k != "reply_samples_ms"}
        out["reply_ms"] = self.reply_ms()
        return out


@dataclass
class _Pending:
    command_type: str
    sent_s: float


def recovery_command(command: ScenarioCommand) -> ScenarioCommand:
    """What to send again for ``command`` after a fault: the command itself, except that a
    setTrajectory becomes a setPoint to its last waypoint (heading along its velocity there,
    if any): the robot was stopped somewhere along the path, and a trajectory re-sent from
    there usually is not feasible any more."""
    message = command.message
    if not isinstance(message, protocol.SetTrajectory):
        return command
    last = message.waypoints[-1]
    heading = None
    if last.vx_mps != 0.0 or last.vy_mps != 0.0:
        heading = math.atan2(last.vy_mps, last.vx_mps)
    point = protocol.SetPoint(
        seq=message.seq, stamp_s=message.stamp_s, x_m=last.x_m, y_m=last.y_m, heading_rad=heading
    )
    return ScenarioCommand(command.at_s, point, command.line)


class BrainSession:
    """One daemon connection's brain logic, sans-IO.

    Call :meth:`start` when the daemon's Hello was accepted, then :meth:`due` whenever
    :meth:`next_wakeup_s` is reached (it returns the commands to send now), :meth:`receive`
    with every message from the daemon (it returns the log line of the event), and
    :meth:`close` at the end. Counts go into the shared ``summary``.
    """

    def __init__(
        self,
        scenario: Scenario,
        summary: BrainSummary,
        *,
        robot_id: int = 0,
        accept_robot_id: int | None = None,
        reply_timeout_s: float = 2.0,
        auth_key: bytes | None = None,
    ) -> None:
        self.link = Session(
            "brain",
            robot_id,
            accept_roles={"robot"},
            accept_robot_id=accept_robot_id,
            key=auth_key,
        )
        self.scenario = scenario
        self.summary = summary
        self.reply_timeout_s = reply_timeout_s
        self._t0: float | None = None
        self._next = 0
        self._pending: collections.OrderedDict[int, _Pending] = collections.OrderedDict()
        self._injected: collections.deque[ScenarioCommand] = collections.deque(maxlen=MAX_INJECTED)
        self._in_force: ScenarioCommand | None = None  # the motion command to re-send
        self._resend_due = False
        self._last_resend_s = -float("inf")

    @property
    def started(self) -> bool:
        """True after :meth:`start`."""
        return self._t0 is not None

    @property
    def scenario_done(self) -> bool:
        """Every scenario command was sent."""
        return self._next >= len(self.scenario.commands)

    @property
    def pending(self) -> int:
        """Commands awaiting a reply."""
        return len(self._pending)

    @property
    def has_injected(self) -> bool:
        """Operator commands are waiting to be sent."""
        return bool(self._injected)

    @property
    def resend_due(self) -> bool:
        """The command in force is to be re-sent (a Telemetry showed a fault)."""
        return self._resend_due

    def start(self, now_s: float) -> None:
        """The handshake is complete: the scenario's time 0 is ``now_s``."""
        self._t0 = now_s
        self.summary.connections += 1
        if not self.scenario.commands:
            self.summary.scenarios_completed += 1

    def inject(self, command: ScenarioCommand) -> None:
        """Queue an operator command, sent at the next :meth:`due`."""
        self._injected.append(command)

    def next_wakeup_s(self) -> float | None:
        """When :meth:`due` has something to do: a command or a reply deadline (None: never)."""
        if self._t0 is None:
            return None
        times = []
        if self._injected or self._resend_due:
            return self._t0  # now
        if not self.scenario_done:
            times.append(self._t0 + self.scenario.commands[self._next].at_s)
        if self._pending:
            oldest = next(iter(self._pending.values()))
            times.append(oldest.sent_s + self.reply_timeout_s)
        return min(times) if times else None

    def due(self, now_s: float) -> tuple[list[Message], list[str]]:
        """Commands to send now (numbered, stamped) and log lines (sends and timeouts)."""
        if self._t0 is None:
            return [], []
        out: list[Message] = []
        lines: list[str] = self._expire(now_s)
        commands = self.scenario.commands
        while self._injected:
            command = self._injected.popleft()
            self.summary.injected += 1
            out.append(self._send(command, now_s, lines, "operator"))
        if self._resend_due:
            self._resend_due = False
            if self._in_force is not None:
                self.summary.resent += 1
                self._last_resend_s = now_s
                again = recovery_command(self._in_force)
                out.append(self._send(again, now_s, lines, "re-sent after a fault"))
        while self._next < len(commands) and self._t0 + commands[self._next].at_s <= now_s:
            command = commands[self._next]
            self._next += 1
            out.append(self._send(command, now_s, lines, f"+{command.at_s:g} s"))
            if self.scenario_done:
                self.summary.scenarios_completed += 1
        return out, lines

    def _send(self, command: ScenarioCommand, now_s: float, lines: list[str], when: str) -> Message:
        message = command.build(self.link.next_seq(), now_s)
        if message.type in MOTION_TYPES:
            self._in_force = command  # a recovery setPoint replaces its trajectory
        elif message.type == "Halt":
            self._in_force = None
        if len(self._pending) >= MAX_PENDING:
            seq, old = self._pending.popitem(last=False)
            self.summary.unanswered += 1
            lines.append(f"unanswered seq={seq} {old.command_type} (too many pending)")
        self._pending[message.seq] = _Pending(message.type, now_s)
        self.summary.commands_sent += 1
        lines.append(
            f"sent {message.type} seq={message.seq} ({when}) {command.describe()}".rstrip()
        )
        return message

    def _expire(self, now_s: float) -> list[str]:
        lines = []
        while self._pending:
            seq, oldest = next(iter(self._pending.items()))
            if now_s - oldest.sent_s < self.reply_timeout_s:
                break
            del self._pending[seq]
            self.summary.unanswered += 1
            lines.append(
                f"unanswered seq={seq} {oldest.command_type}: no reply within "
                f"{self.reply_timeout_s:g} s"
            )
        return lines

    def receive(self, message: Message, now_s: float) -> str:
        """Account for one message from the daemon; returns its log line."""
        summary = self.summary
        if isinstance(message, Telemetry):
            summary.telemetry += 1
            if message.mode == "fault":
                summary.faults_seen += 1
                if self._in_force is not None and now_s - self._last_resend_s >= RESEND_PERIOD_S:
                    self._resend_due = True
            pose = message.pose
            return (
                f"telemetry seq={message.seq} mode={message.mode} localised={message.localised} "
                f"pose=({pose.x_m:.3f}, {pose.y_m:.3f}, {pose.heading_rad:.3f}) "
                f"v={message.v_mps:.3f} w={message.w_radps:.3f} faults={list(message.faults)}"
            )
        if isinstance(message, Ack | Error | Status):
            reply_to = message.in_reply_to
            pending = self._pending.pop(reply_to, None) if reply_to is not None else None
            if pending is None:
                if isinstance(message, Error) and reply_to is None:
                    summary.peer_errors += 1
                    return f"error from daemon seq={message.seq}: {message.code}: {message.reason}"
                summary.unmatched_replies += 1
                return (
                    f"unmatched {message.type} seq={message.seq} in_reply_to={reply_to} "
                    "(no command awaiting it: late or unknown)"
                )
            after_ms = (now_s - pending.sent_s) * 1000.0
            if not isinstance(message, Status):
                summary.reply_samples_ms.append(after_ms)
            if isinstance(message, Ack):
                summary.acked += 1
                return f"ack {pending.command_type} seq={reply_to} after {after_ms:.1f} ms"
            if isinstance(message, Status):
                summary.status_replies += 1
                return (
                    f"status in_reply_to={reply_to} mode={message.mode} "
                    f"localised={message.localised} faults={list(message.faults)} "
                    f"after {after_ms:.1f} ms"
                )
            summary.errors[message.code] = summary.errors.get(message.code, 0) + 1
            return (
                f"error {pending.command_type} seq={reply_to}: {message.code}: {message.reason} "
                f"after {after_ms:.1f} ms"
            )
        return f"ignored {message.type} seq={message.seq} from daemon"

    def close(self) -> list[str]:
        """The connection ended: every command still awaiting a reply is unanswered."""
        lines = [
            f"unanswered seq={seq} {p.command_type}: connection closed"
            for seq, p in self._pending.items()
        ]
        self.summary.unanswered += len(self._pending)
        self._pending.clear()
        return lines


class _Connection:
    """A live connection: its session and the event that wakes its player."""

    def __init__(self, session: BrainSession, name: str) -> None:
        self.session = session
        self.name = name
        self.wake = asyncio.Event()


class BrainService:
    """The asyncio shell around :class:`BrainSession` (see module docstring).

    Args:
        scenario: what every connection plays.
        host, port: where to listen (loopback only; port 0 picks a free one).
        robot_id: our Hello's ``robot_id``; accept_robot_id: the daemon's required id
            (None: any).
        reply_timeout_s: after this a command without reply is unanswered.
        clock: the brain's clock [s] (``stamp_s`` and scenario timing).
        auth_key: pre-shared key: authenticate every connection (PROTOCOL.md §9).
    """

    def __init__(
        self,
        scenario: Scenario,
        *,
        host: str = "127.0.0.1",
        port: int = DEFAULT_BRAIN_PORT,
        robot_id: int = 0,
        accept_robot_id: int | None = None,
        reply_timeout_s: float = 2.0,
        max_connections: int = 4,
        clock: Callable[[], float] = time.monotonic,
        auth_key: bytes | None = None,
    ) -> None:
        self.scenario = scenario
        self.auth_key = auth_key
        self.robot_id = robot_id
        self.accept_robot_id = accept_robot_id
        self.reply_timeout_s = reply_timeout_s
        self._clock = clock
        self._summary = BrainSummary()
        self._connections: set[_Connection] = set()
        self._server = StreamServer(
            "brain", self._handle, host, port, max_connections=max_connections
        )
        self.address: tuple[str, int] | None = None

    @property
    def connections(self) -> int:
        """Daemons connected and past their handshake."""
        return len(self._connections)

    async def start(self) -> tuple[str, int]:
        """Listen; returns the bound (host, port)."""
        self.address = await self._server.start()
        return self.address

    async def stop(self) -> None:
        """Close every connection (their pending commands become unanswered) and the socket."""
        await self._server.stop()

    async def __aenter__(self) -> BrainService:
        await self.start()
        return self

    async def __aexit__(self, *_exc: object) -> None:
        await self.stop()

    def summary(self) -> BrainSummary:
        """A copy of the counters, with ``pending`` filled in."""
        copy = BrainSummary(**asdict(self._summary))
        copy.reply_samples_ms = collections.deque(
            self._summary.reply_samples_ms, maxlen=MAX_REPLY_SAMPLES
        )
        copy.pending = sum(c.session.pending for c in self._connections)
        return copy

    def inject(self, command: ScenarioCommand) -> int:
        """Send ``command`` now on every live connection; returns how many got it."""
        for connection in self._connections:
            connection.session.inject(command)
            connection.wake.set()
        if not self._connections:
            log.warning("operator %s not sent: no daemon connected", command.type)
        return len(self._connections)

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        session = BrainSession(
            self.scenario,
            self._summary,
            robot_id=self.robot_id,
            accept_robot_id=self.accept_robot_id,
            reply_timeout_s=self.reply_timeout_s,
            auth_key=self.auth_key,
        )
        messages = StreamMessages(reader, session=session.link)
        if not await server_handshake(
            messages, writer, session.link, on_error=self._count_auth_failure
        ):
            return
        connection = _Connection(session, peer_name(writer))
        peer = session.link.peer
        log.info(
            "daemon %s up (robot %d); playing %s (%d commands)",
            connection.name,
            peer.robot_id if peer is not None else -1,
            self.scenario.path,
            len(self.scenario.commands),
        )
        session.start(self._clock())
        self._connections.add(connection)
        try:
            await first_completed(
                self._play(connection, writer), self._listen(connection, messages, writer)
            )
        finally:
            self._connections.discard(connection)
            for line in session.close():
                log.info("%s %s", connection.name, line)
            log.info("daemon %s gone", connection.name)

    def _count_auth_failure(self, exc: ProtocolError) -> None:
        if isinstance(exc, protocol.AuthError):
            self._summary.auth_failures += 1
            log.warning("daemon failed authentication: %s", exc)

    async def _play(self, connection: _Connection, writer: asyncio.StreamWriter) -> None:
        session = connection.session
        while True:
            outgoing, lines = session.due(self._clock())
            for line in lines:
                log.info("%s %s", connection.name, line)
            for message in outgoing:
                writer.write(session.link.frame(message))
            if outgoing:
                await writer.drain()
            wakeup = session.next_wakeup_s()
            connection.wake.clear()
            if session.has_injected or session.resend_due:  # queued while draining
                continue
            timeout = None if wakeup is None else max(0.0, wakeup - self._clock())
            try:
                async with asyncio.timeout(timeout):
                    await connection.wake.wait()
            except TimeoutError:
                pass

    async def _listen(
        self, connection: _Connection, messages: StreamMessages, writer: asyncio.StreamWriter
    ) -> None:
        session = connection.session
        while True:
            try:
                message = await messages.next()
            except ProtocolError as exc:
                self._summary.protocol_errors += 1
                self._count_auth_failure(exc)
                log.warning("%s bad frame from daemon: %s", connection.name, exc)
                writer.write(session.link.frame(error_for(session.link, exc)))
                if exc.fatal:
                    return
                continue
            if message is None:
                return
            log.info("%s %s", connection.name, session.receive(message, self._clock()))
            connection.wake.set()  # a reply may change the next deadline


# --- operator channel: stdin lines ------------------------------------------------------------


def start_stdin_reader(
    on_command: Callable[[ScenarioCommand], object],
    stream: TextIO | None = None,
    source: str = "<stdin>",
) -> threading.Thread:
    """Read operator lines from ``stream`` (stdin) in a daemon thread; commands go to the loop.

    Each non-empty line not starting with ``#`` is parsed by
    :func:`~sim.scenario.parse_operator_line` and handed to ``on_command`` on the running
    loop; a bad line is logged as ``<stdin>:LINE: reason`` and skipped. A thread rather than
    ``connect_read_pipe``: it works for every kind of stdin (tty, pipe, regular file,
    /dev/null), and a daemon thread blocked in ``readline`` never delays the exit.
    """
    loop = asyncio.get_running_loop()
    stream = stream if stream is not None else sys.stdin

    def run() -> None:
        for number, raw in enumerate(stream, start=1):
            text = raw.strip()
            if not text or text.startswith("#"):
                continue
            try:
                command = parse_operator_line(text, source, number)
            except ScenarioError as exc:
                log.error("%s", exc)
                continue
            try:
                loop.call_soon_threadsafe(on_command, command)
            except RuntimeError:  # loop closed: the service is stopping
                return

    thread = threading.Thread(target=run, name="brain-operator-stdin", daemon=True)
    thread.start()
    return thread
