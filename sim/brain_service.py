"""Fake brain service: plays a scenario of timed commands to every connected daemon, logs replies.

Built on the brain library (:class:`racbotd.brain.Brain`), which is the TCP server the
daemons connect out to (PROTOCOL.md §1; default port :data:`DEFAULT_BRAIN_PORT`), runs the
Hello exchange (waiting for the daemon's Hello and echoing its ``robot_id``; with
``accept_robot_id`` another id is refused ``out_of_range``), numbers and stamps the commands
(``seq`` per connection, Hello 0 and commands from 1; ``stamp_s`` the brain's clock) and
matches each ``Ack``/``Error``/``Status`` to its command by ``in_reply_to`` (none within
``reply_timeout_s``, or the connection gone first: *unanswered*). This module adds, per
connected daemon:

1. a scenario player (:class:`ScenarioPlayer`, sans-IO), started when the daemon connects:
   command ``at_s`` is sent ``at_s`` seconds after that instant (relative to the connection,
   not to the start of the service: a daemon that connects late or reconnects gets the whole
   scenario, in time with its own start). Each connection plays the scenario once;
2. fault recovery, as a real brain does it: the daemon holds its outputs off after a fault
   (a card watchdog trip, PROTOCOL.md §5) until a new motion command clears it, so when a
   Telemetry shows mode ``fault`` the brain re-sends the motion command in force (the last
   setVelocity, setTrajectory or setPoint it sent, unless a Halt came after it), at most once
   every :data:`RESEND_PERIOD_S` while the fault lasts; counted in ``resent``. A
   setTrajectory is not re-sent as it was: its first segment starts from wherever the robot
   stopped, so the path it asks for is usually no longer feasible (``infeasible_trajectory``);
   the brain sends a setPoint to its last waypoint instead (:func:`recovery_command`);
3. one log line per event (logger ``sim.brain``): every command sent, its answer (or why it
   got none), every Telemetry. The library logs connections, refusals, unmatched answers
   and bad frames (logger ``racbotd.brain``).

Operator injection: :meth:`BrainService.inject` sends a command at once to every connected
daemon; the CLI feeds it from stdin lines in the scenario syntax
(:func:`sim.scenario.parse_operator_line`, reader: :func:`start_stdin_reader`).

Authentication (PROTOCOL.md §9): with ``auth_key`` every frame both ways is tagged and
verified; a daemon without the key (or with another) is refused at its Hello and counted in
``auth_failures``. :meth:`BrainService.summary` adds up the library's per-robot counters and
this module's own (``injected``, ``resent``, ``faults_seen``, ``scenarios_completed``).
"""

from __future__ import annotations

import asyncio
import collections
import functools
import logging
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, TextIO

import protocol
from protocol import Status, Telemetry
from racbotd.brain import (
    DEFAULT_BRAIN_PORT,
    MAX_REPLY_SAMPLES,
    Brain,
    BrainError,
    CommandRefused,
    ConnectionEvent,
    NotConnected,
    ReplyTimeout,
    Request,
    RobotHandle,
    summarize_ms,
)
from sim.scenario import Scenario, ScenarioCommand, ScenarioError, parse_operator_line

__all__ = [
    "DEFAULT_BRAIN_PORT",
    "RESEND_PERIOD_S",
    "BrainService",
    "BrainSummary",
    "ScenarioPlayer",
    "recovery_command",
    "start_stdin_reader",
]

log = logging.getLogger("sim.brain")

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
    """Command sent -> its Ack or Error [ms] (each robot's newest MAX_REPLY_SAMPLES)."""

    def reply_ms(self) -> dict[str, float]:
        """{count, p50, p99, max} of the command round trips [ms] (NaN when none)."""
        return summarize_ms(self.reply_samples_ms)

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (for ``--json``): the counters and ``reply_ms``, not the samples."""
        out = {k: v for k, v in asdict(self).items() if k != "reply_samples_ms"}
        out["reply_ms"] = self.reply_ms()
        return out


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


class ScenarioPlayer:
    """One connection's scenario and fault-recovery rules, sans-IO.

    :meth:`start` at the connection's time 0; :meth:`due` returns the scenario commands to
    send now (each once), :meth:`next_due_s` when the next one is; :meth:`sent` is told of
    every command sent (scenario, operator or recovery: it decides the command in force);
    :meth:`on_telemetry` returns the recovery command to send now when a Telemetry shows a
    fault (or None).
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self._t0: float | None = None
        self._next = 0
        self._in_force: ScenarioCommand | None = None
        self._last_resend_s = -math.inf

    @property
    def done(self) -> bool:
        """Every scenario command was handed out."""
        return self._next >= len(self.scenario.commands)

    def start(self, now_s: float) -> None:
        """The daemon connected: the scenario's time 0 is ``now_s``."""
        self._t0 = now_s

    def next_due_s(self) -> float | None:
        """When the next scenario command is due (None: not started, or none left)."""
        if self._t0 is None or self.done:
            return None
        return self._t0 + self.scenario.commands[self._next].at_s

    def due(self, now_s: float) -> list[ScenarioCommand]:
        """The scenario commands due by ``now_s``, in order (each handed out once)."""
        out: list[ScenarioCommand] = []
        while (due_s := self.next_due_s()) is not None and due_s <= now_s:
            out.append(self.scenario.commands[self._next])
            self._next += 1
        return out

    def sent(self, command: ScenarioCommand) -> None:
        """``command`` went out: a motion command is now in force, a Halt ends it."""
        if command.type in MOTION_TYPES:
            self._in_force = command  # a recovery setPoint replaces its trajectory
        elif command.type == "Halt":
            self._in_force = None

    def on_telemetry(self, telemetry: Telemetry, now_s: float) -> ScenarioCommand | None:
        """The command to re-send now because ``telemetry`` shows a fault (or None)."""
        if telemetry.mode != "fault" or self._in_force is None:
            return None
        if now_s - self._last_resend_s < RESEND_PERIOD_S:
            return None
        self._last_resend_s = now_s
        return recovery_command(self._in_force)


@dataclass
class _Robot:
    """A connected daemon: its handle, scenario player and the task that plays it."""

    handle: RobotHandle
    player: ScenarioPlayer
    name: str
    task: asyncio.Task[None] | None = None


class BrainService:
    """The fake brain (see module docstring) on a :class:`racbotd.brain.Brain`.

    Args:
        scenario: what every connection plays.
        host, port: where to listen (port 0 picks a free one).
        robot_id: ignored, kept for old callers: the brain's Hello echoes the daemon's id.
        accept_robot_id: the only robot id accepted (None: any).
        reply_timeout_s: after this a command without reply is unanswered.
        max_connections: daemons connected at once.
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
        del robot_id  # the Hello echoes the daemon's robot_id (PROTOCOL.md §6)
        self.scenario = scenario
        self.auth_key = auth_key
        self.accept_robot_id = accept_robot_id
        self.reply_timeout_s = reply_timeout_s
        self._clock = clock
        self.brain = Brain(
            host,
            port,
            auth_key=auth_key,
            robot_ids=None if accept_robot_id is None else (accept_robot_id,),
            reply_timeout_s=reply_timeout_s,
            max_robots=max_connections,
            on_event=self._on_event,
            on_telemetry=self._on_telemetry,
            clock=clock,
        )
        """The brain library's server this service runs on."""
        self._robots: dict[int, _Robot] = {}
        self._tasks: set[asyncio.Task[None]] = set()
        self._own = BrainSummary()  # injected, resent, faults_seen, scenarios_completed

    @property
    def address(self) -> tuple[str, int] | None:
        """The bound (host, port) while serving."""
        return self.brain.address

    @property
    def connections(self) -> int:
        """Daemons connected and past their handshake."""
        return len(self.brain.connected)

    async def start(self) -> tuple[str, int]:
        """Listen; returns the bound (host, port)."""
        return await self.brain.start()

    async def stop(self) -> None:
        """Close every connection (their pending commands become unanswered) and the socket."""
        await self.brain.stop()
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        if tasks:
            await asyncio.gather(*tasks, return_exceptions=True)

    async def __aenter__(self) -> BrainService:
        await self.start()
        return self

    async def __aexit__(self, *_exc: object) -> None:
        await self.stop()

    def summary(self) -> BrainSummary:
        """The counters over every connection so far, ``pending`` as of now."""
        own = self._own
        out = BrainSummary(
            connections=self.brain.stats.connections,
            auth_failures=self.brain.stats.auth_failures,
            injected=own.injected,
            scenarios_completed=own.scenarios_completed,
            resent=own.resent,
            faults_seen=own.faults_seen,
        )
        out.reply_samples_ms = collections.deque()
        for handle in self.brain.robots.values():
            stats = handle.stats
            out.commands_sent += stats.commands_sent
            out.acked += stats.acked
            for code, count in stats.errors.items():
                out.errors[code] = out.errors.get(code, 0) + count
            out.unanswered += stats.unanswered
            out.pending += handle.pending
            out.status_replies += stats.status_replies
            out.telemetry += stats.telemetry
            out.unmatched_replies += stats.unmatched_replies
            out.peer_errors += stats.peer_errors
            out.protocol_errors += stats.bad_frames
            out.reply_samples_ms.extend(stats.reply_samples_ms)
        return out

    def inject(self, command: ScenarioCommand) -> int:
        """Send ``command`` now to every connected daemon; returns how many got it."""
        sent = 0
        for robot in list(self._robots.values()):
            if self._send(robot, command, "operator"):
                sent += 1
        self._own.injected += sent
        if not sent:
            log.warning("operator %s not sent: no daemon connected", command.type)
        return sent

    # --- the library's callbacks ---

    def _on_event(self, event: ConnectionEvent) -> None:
        robot_id = event.robot_id
        if robot_id is None or event.kind == "refused":
            return
        old = self._robots.pop(robot_id, None)
        if old is not None and old.task is not None:
            old.task.cancel()
        if event.kind != "connected":
            log.info("daemon %s gone (robot %d): %s", event.peer, robot_id, event.reason)
            return
        robot = _Robot(self.brain.robot(robot_id), ScenarioPlayer(self.scenario), event.peer)
        self._robots[robot_id] = robot
        log.info(
            "daemon %s up (robot %d); playing %s (%d commands)",
            event.peer,
            robot_id,
            self.scenario.path,
            len(self.scenario.commands),
        )
        robot.player.start(self._clock())
        if robot.player.done:
            self._own.scenarios_completed += 1
            return
        robot.task = asyncio.get_running_loop().create_task(self._play(robot))
        self._tasks.add(robot.task)
        robot.task.add_done_callback(self._tasks.discard)

    def _on_telemetry(self, handle: RobotHandle, telemetry: Telemetry) -> None:
        robot = self._robots.get(handle.robot_id)
        if robot is None:
            return
        pose = telemetry.pose
        log.info(
            "%s telemetry seq=%d mode=%s localised=%s pose=(%.3f, %.3f, %.3f) v=%.3f w=%.3f "
            "faults=%s",
            robot.name,
            telemetry.seq,
            telemetry.mode,
            telemetry.localised,
            pose.x_m,
            pose.y_m,
            pose.heading_rad,
            telemetry.v_mps,
            telemetry.w_radps,
            list(telemetry.faults),
        )
        if telemetry.mode == "fault":
            self._own.faults_seen += 1
        again = robot.player.on_telemetry(telemetry, self._clock())
        if again is not None and self._send(robot, again, "re-sent after a fault"):
            self._own.resent += 1

    # --- sending ---

    async def _play(self, robot: _Robot) -> None:
        player = robot.player
        while (due_s := player.next_due_s()) is not None:
            delay = due_s - self._clock()
            if delay > 0.0:
                await asyncio.sleep(delay)
            for command in player.due(self._clock()):
                self._send(robot, command, f"+{command.at_s:g} s")
        self._own.scenarios_completed += 1

    def _send(self, robot: _Robot, command: ScenarioCommand, when: str) -> bool:
        """Send one command to one daemon (True when it went out); its answer is logged."""
        try:
            request = robot.handle.send_nowait(command.message)
        except NotConnected as exc:
            log.info("%s %s not sent: %s", robot.name, command.type, exc)
            return False
        robot.player.sent(command)
        message = request.message
        log.info(
            "%s %s",
            robot.name,
            f"sent {message.type} seq={message.seq} ({when}) {command.describe()}".rstrip(),
        )
        request.reply.add_done_callback(functools.partial(self._answered, robot.name, request))
        return True

    def _answered(self, name: str, request: Request, reply: asyncio.Future[Any]) -> None:
        """Log a command's outcome (and retrieve it, so asyncio has nothing to complain of)."""
        if reply.cancelled():
            return
        kind, seq = request.message.type, request.message.seq
        after = f"after {request.reply_ms:.1f} ms" if request.reply_ms is not None else ""
        error = reply.exception()
        if error is None:
            answer = reply.result()
            if isinstance(answer, Status):
                line = (
                    f"status in_reply_to={seq} mode={answer.mode} localised={answer.localised} "
                    f"faults={list(answer.faults)} {after}"
                )
            else:
                line = f"ack {kind} seq={seq} {after}"
        elif isinstance(error, CommandRefused):
            line = f"error {kind} seq={seq}: {error.code}: {error.reason} {after}"
        elif isinstance(error, ReplyTimeout):
            line = f"unanswered seq={seq} {kind}: no reply within {self.reply_timeout_s:g} s"
        elif isinstance(error, NotConnected):
            line = f"unanswered seq={seq} {kind}: connection closed"
        elif isinstance(error, BrainError):
            line = f"unanswered seq={seq} {kind}: {error}"
        else:
            log.error("%s %s seq=%d failed: %r", name, kind, seq, error)
            return
        log.info("%s %s", name, line.rstrip())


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
