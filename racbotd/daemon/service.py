"""The asyncio shell of racbotd's soft side, and the supervisor of its control loop.

racbotd is two processes (DAEMON.md, "Shape"): this one (asyncio, uvloop)
runs the links, the codec, the control socket, Telemetry and Status, the flight recorder,
the planner and the EKF around a :class:`~racbotd.daemon.core.SoftCore`; the control loop
(:mod:`racbotd.realtime`) runs the 1 kHz tick in a process of its own, started and watched
by :class:`~racbotd.daemon.hard.ControlLoop`. They exchange bounded records over a socket
pair: tick records and events in, plans, corrections, kicks and Halts out.

Message handlers are synchronous: a Halt is sent to the control loop in the callback that
decoded it (the control loop clears the PWM when it reads it, between ticks). A
setTrajectory with many waypoints is compiled one segment at a time between other
callbacks (:class:`~racbotd.daemon.commands.CommandQueue`), so a Halt behind it still acts
at once.

This module is the service itself (its life, the records, the message handlers); beside it:
:mod:`~racbotd.daemon.control_socket` (racbotctl's server), :mod:`~racbotd.daemon.status`
(Status, its counters, the STATUS= line), :mod:`~racbotd.daemon.commands` (command order)
and :mod:`~racbotd.daemon.os_tuning` (the frozen start-up heap).

Start-up order (a bad step stops the start before anything moves):
  [auth] key file read -> control socket checked and bound -> [foxglove] live view bound
  -> the card's window mapped (the robot's card, or the simulated card's file, which must
  be running) -> links started
  -> start-up objects frozen for the collector -> control loop started (it configures the
  card and ticks) -> first tick record -> READY=1.
Shutdown (SIGTERM/SIGINT or :meth:`Daemon.request_stop`): the control loop stops (PWM
cleared, outputs disabled, its process exits) -> STOPPING=1 -> links and control clients
closed -> window unmapped. If the control loop's process dies on its own, the soft side
clears the PWM through its own mapping of the card and exits with status 1 (systemd
restarts the service).
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import random
import time
from collections.abc import Callable
from typing import Any

import protocol
from protocol import Error, Message, Session
from racbotd.config import RacbotdConfig
from racbotd.daemon.backend import Backend, open_backend
from racbotd.daemon.commands import CommandQueue, Pending
from racbotd.daemon.control_socket import ControlConnection, ControlSocket
from racbotd.daemon.core import (
    COMMAND_TYPES,
    RATE_LIMITED,
    UNEXPECTED_MESSAGE,
    CommandSource,
    SoftCore,
)
from racbotd.daemon.hard import ControlLoop
from racbotd.daemon.limits import ConnectionLimits
from racbotd.daemon.links import Backoff, ClientLink, parse_link_url
from racbotd.daemon.notify import Notifier
from racbotd.daemon.os_tuning import freeze_startup_heap
from racbotd.daemon.security import exposure_warnings, load_auth_key
from racbotd.daemon.status import LoopReport, build_status, link_states, status_line
from racbotd.daemon.timer import LoopStatistics
from racbotd.flight.recorder import FlightRecorder
from racbotd.flight.writer import RecordingWriter, default_directory
from racbotd.foxglove.live import FoxgloveMissing, LiveView, LiveViewError, soft_messages
from racbotd.foxglove.live import is_loopback as _is_loopback
from racbotd.motion import Refused
from racbotd.paths import control_socket_path
from racbotd.realtime.records import TickRecord

__all__ = ["Daemon", "control_socket_path"]

log = logging.getLogger("racbotd")

STATUS_PERIOD_S = 1.0
"""How often the systemd STATUS= line is refreshed [s]."""
START_TIMEOUT_S = 10.0
"""The control loop must report its first tick within this [s]."""


class Daemon:
    """racbotd: one robot's control service (see the module docstring for the order of things).

    Args:
        config: the validated configuration.
        notifier: systemd notification (default: from the environment).
        clock: the daemon's clock (CLOCK_MONOTONIC: the control loop's and the links' clock).
    """

    def __init__(
        self,
        config: RacbotdConfig,
        notifier: Notifier | None = None,
        clock: Callable[[], float] = time.monotonic,
        control_loop: ControlLoop | None = None,
    ) -> None:
        self.config = config
        self.notifier = notifier if notifier is not None else Notifier.from_env()
        self.clock = clock
        self.backend: Backend | None = None
        self.core = SoftCore(config)
        self.loop: ControlLoop | None = control_loop
        """The control loop's process (racbotd's command line starts it before this object
        exists, so that its start-up overlaps the heavy imports of this side)."""
        if control_loop is not None:
            control_loop.bind(self._on_tick, self._on_event, self._on_loop_exit, clock)
        self.stats = LoopStatistics(config.scheduler.stats_window_ticks)
        self.recording: RecordingWriter | None = None
        self.recorder: FlightRecorder | None = None
        self.live: LiveView | None = None
        """The live Foxglove view (``foxglove.enabled``; racbotd.foxglove.live)."""
        self._live_channels: Any = None  # its Channels (racbotd.foxglove.messages)
        self.brain: ClientLink | None = None
        self.vision: ClientLink | None = None
        self.control_path = control_socket_path(config)
        self.ready = asyncio.Event()
        self.started_s = clock()
        self.exit_status = 0
        self._stop = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []
        self.control = ControlSocket(
            config,
            self.control_path,
            self._on_control_message,
            lambda: self._halt_generation,
            clock,
        )
        """The control socket: racbotctl's connections and their counters."""
        self.rate_limited = 0
        """Messages refused with rate_limited, every connection (racbotd.daemon.limits)."""
        self._brain_limits: ConnectionLimits | None = None  # renewed on every brain connection
        self._commands = CommandQueue(self)
        self._watchdog_due_s = 0.0
        self._exceptions_at_watchdog = 0
        self._ticks_at_watchdog = 0
        self._status_due_s = 0.0
        self._auth_key: bytes | None = None
        rate = config.telemetry.rate_hz
        self._telemetry_period_s = 1.0 / rate if rate > 0.0 else math.inf
        self._telemetry_due_s = math.inf if rate <= 0.0 else 0.0
        self.loop_report = LoopReport(self.stats)
        """The loop statistics as the wire's LoopStats (cached: racbotd.daemon.status)."""
        self._brain_scratch = Session("robot", config.robot.id, accept_roles=())
        self._halt_generation = 0  # operator Halts so far (see ControlConnection)
        self._halt_stamps: dict[int, float] = {}  # halt id -> the Halt message's stamp_s
        self.halt_latency_us: int | None = None
        """Last Halt's stamp_s -> the control loop clearing the PWM [us], when the stamp is
        on this host's clock."""
        truth_rate = config.recorder.truth_rate_hz
        self._truth_record_period_s = 1.0 / truth_rate if truth_rate > 0.0 else math.inf
        self._truth_record_due_s = 0.0
        self._scheduling: list[str] = []
        self._first_tick = asyncio.Event()

    # --- lifecycle ---------------------------------------------------------------------------
    def request_stop(self, status: int | None = None) -> None:
        """Ask :meth:`run` to shut down (signal handlers call this); ``status``: the exit
        status :meth:`run` returns (kept if an error already set one)."""
        if status is not None and self.exit_status == 0:
            self.exit_status = status
        self._stop.set()

    async def run(self) -> int:
        """Start everything, serve until asked to stop, shut down safely; returns the exit
        status (0, or 1 when the control loop died).

        Raises what prevents a start (an FpgaOpenError, a SimCardError, a control socket in
        use, a control loop that does not start) before the motors were ever enabled, after
        undoing what was already started.
        """
        try:
            await self._start()
            await self._stop.wait()
        finally:
            await self._shutdown()
        return self.exit_status

    async def _start(self) -> None:
        config = self.config
        # The key file first: a bad one (KeyFileError) stops the start before anything runs.
        self._auth_key = load_auth_key(config)
        for level, line in exposure_warnings(config):
            log.log(level, "%s", line)
        await self.control.start(self._auth_key if self.config.auth.control else None)
        if config.foxglove.enabled:
            self._start_live()
        self.backend = backend = open_backend(config)
        log.info("card: %s (%s)", backend.name, backend.window[0])
        if config.recorder.enabled:
            self._start_recorder()
        links = config.links
        backoff = Backoff(
            initial_s=links.reconnect_initial_s,
            max_s=links.reconnect_max_s,
            jitter=links.reconnect_jitter,
        )
        common = {
            "robot_id": config.robot.id,
            "limits": config.protocol.codec_limits(),
            "hello_timeout_s": links.hello_timeout_s,
            "backoff": backoff,
            "send_queue_frames": links.send_queue_frames,
            "on_state": self._on_link_state,
            "frame_timeout_s": links.frame_timeout_s,
            "connect_timeout_s": links.connect_timeout_s,
            "peer_timeout_s": links.peer_timeout_s,
        }
        self.brain = ClientLink(
            "brain",
            parse_link_url(links.brain_url),
            accept_role="brain",
            on_message=self._on_brain_message,
            rng=random.Random(),
            auth_key=self._auth_key if config.auth.brain else None,
            **common,  # type: ignore[arg-type]
        )
        self.vision = ClientLink(
            "vision",
            parse_link_url(links.vision_url),
            accept_role="vision",
            on_message=self._on_vision_message,
            rng=random.Random(),
            auth_key=self._auth_key if config.auth.vision else None,
            multicast_interface=links.vision_multicast_interface,
            datagram_decoder=_foreign_vision_decoder(config),
            **common,  # type: ignore[arg-type]
        )
        for link in (self.brain, self.vision):
            self._tasks.append(asyncio.create_task(link.run(), name=f"link-{link.name}"))
        freeze_startup_heap()  # start-up's objects live as long as the process (os_tuning)
        if self.loop is None:
            self.loop = ControlLoop(config, backend.window)
            self.loop.bind(self._on_tick, self._on_event, self._on_loop_exit, self.clock)
        await self.loop.start()
        try:
            async with asyncio.timeout(START_TIMEOUT_S):
                await self._first_tick.wait()
        except TimeoutError:
            raise OSError(f"the control loop did not tick within {START_TIMEOUT_S:g} s") from None
        if self.exit_status:
            raise OSError("the control loop failed at start (see the log)")
        log.info(
            "control loop at %.0f Hz (pid %s); brain %s, vision %s, control socket %s",
            config.scheduler.rate_hz,
            self.loop.pid,
            links.brain_url,
            links.vision_url,
            self.control_path,
        )
        self.ready.set()
        self.notifier.ready(self._status_line())
        self._status_due_s = self.clock() + STATUS_PERIOD_S
        log.info("ready")

    def _start_recorder(self) -> None:
        """The flight recorder: the soft side packs, a writer thread writes (raises OSError
        when the directory cannot be used: before anything else started)."""
        rec = self.config.recorder
        directory = rec.directory or default_directory()
        max_file = int(rec.max_file_mb * 2**20)
        recorder = FlightRecorder(
            self.config.model_dump(mode="json"),
            self.config.robot.id,
            max_file,
            created_unix_s=time.time(),
        )
        try:
            self.recording = RecordingWriter(
                directory,
                recorder.run_id,
                max_file_bytes=max_file,
                max_total_bytes=int(rec.max_total_mb * 2**20),
                max_pending_bytes=int(rec.max_pending_mb * 2**20),
            )
        except OSError as exc:
            raise OSError(
                exc.errno,
                f"recorder.directory {directory} cannot be used: {exc.strerror or exc} "
                "(set another, or recorder.enabled = false)",
            ) from None
        recorder.set_sink(self.recording.submit)
        self.recorder = recorder
        log.info("flight recorder: %s (run %s)", directory, recorder.run_id)

    def _start_live(self) -> None:
        """The live Foxglove view (in this process: never in the control loop's way). Raises
        LiveViewError (an OSError) when foxglove-sdk is missing or the address cannot be
        bound: before the card, the links or the control loop started."""
        from racbotd.realtime.process import affinity_cpus

        fox = self.config.foxglove
        allowed = os.sched_getaffinity(0)
        loop_cpus = affinity_cpus(self.config.scheduler.cpu_affinity, allowed)
        name = f"racbotd robot {self.config.robot.id}"
        try:
            self.live = LiveView(fox.host, fox.port, name, cpus=(allowed - loop_cpus) or None)
        except FoxgloveMissing as exc:
            raise FoxgloveMissing(
                f"foxglove.enabled = true, but {exc} (or foxglove.enabled = false)"
            ) from None
        except LiveViewError as exc:
            raise LiveViewError(
                f"{exc} (set foxglove.port to a free port, or foxglove.enabled = false)"
            ) from None
        self._live_channels = self.live.add_robot(fox.topic_prefix)
        log.info(
            "foxglove: live view on ws://%s (topics %s/...)", self.live.address, fox.topic_prefix
        )
        if not _is_loopback(fox.host):
            log.warning(
                "foxglove.host %s is not a loopback address: whoever reaches it sees this "
                "robot's data (the Foxglove server has no authentication)",
                fox.host,
            )

    async def _shutdown(self) -> None:
        self._commands.drop_all("the daemon is stopping")
        if self.loop is not None:
            status = await self.loop.stop()
            log.info("control loop stopped (status %s): PWM cleared, outputs disabled", status)
            if status != 0:
                self._fail_safe("the control loop did not stop cleanly")
        if self.recording is not None:
            if self.recorder is not None:
                self.recorder.flush()
            self.recording.close()
            log.info(
                "flight recorder: %d bytes in %s",
                self.recording.stats.bytes_written,
                self.recording.current_path,
            )
        if self.live is not None:
            try:
                self.live.stop()
            except Exception:  # a viewer's server never holds up a stop
                log.exception("foxglove: stopping the live view failed")
        self.notifier.stopping()
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        await self.control.stop()
        if self.backend is not None:
            self.backend.close()
        self.notifier.close()
        self._drain_events()
        c = self.core.counters
        log.info(
            "stopped: %d ticks, %d commands (%d refused), %d halts, %d faults",
            c.ticks,
            c.commands,
            c.refusals,
            c.halts,
            c.faults,
        )

    def _fail_safe(self, why: str) -> None:
        """Clear the PWM from this side (the control loop is gone or unreachable)."""
        if self.backend is None:
            return
        try:
            self.backend.clear_pwm()
            log.error("%s: PWM cleared from the soft side", why)
        except Exception:
            log.exception("%s, and clearing the PWM from the soft side failed", why)

    def _on_loop_exit(self, status: int) -> None:
        """The control loop's process ended on its own: motors off, exit non-zero (unless a
        stop was already asked for, and the signal reached both processes)."""
        if self._stop.is_set() and status == 0:
            log.info("the control loop stopped on the stop signal too")
            return
        log.error("the control loop's process exited (status %d) while running", status)
        self._fail_safe("the control loop died")
        self.request_stop(1)
        self._first_tick.set()  # a start waiting for it fails now

    # --- records from the control loop -------------------------------------------------------
    def _on_tick(self, record: TickRecord) -> None:
        core = self.core
        core.on_tick(record)
        timing, inputs = record.timing, record.inputs
        self.stats.record(
            inputs.time_s - timing.deadline_s, timing.tick_us * 1e-6, inputs.time_s, timing.missed
        )
        recorder = self.recorder
        if recorder is not None:
            recorder.tick(record)
        self._flush_outbox()
        if core.events:
            self._drain_events()
        now = inputs.time_s
        if not self._first_tick.is_set():
            self._first_tick.set()
            return
        if now >= self._truth_record_due_s and recorder is not None:
            self._record_truth(now)
        if now >= self._watchdog_due_s:
            self._watchdog(now)
        if now >= self._telemetry_due_s:
            self._telemetry_due_s = max(self._telemetry_due_s + self._telemetry_period_s, now)
            self._send_telemetry(now)

    def _on_event(self, event: list[Any]) -> None:
        name = event[0]
        if self.recorder is not None:
            self.recorder.event(event)
        if name == "started":
            self.core.start(event[1])
        elif name == "scheduling":
            self._scheduling = list(event[2])
            log.info("control loop: %s", "; ".join(self._scheduling))
        elif name == "fatal":
            log.error("control loop: %s", event[2])
            self.request_stop(1)
        elif name == "halt":
            stamp = self._halt_stamps.pop(event[2], None)
            if stamp is not None:
                latency_s = event[1] - stamp
                if 0.0 <= latency_s < 1.0:
                    self.halt_latency_us = round(latency_s * 1e6)
        elif name == "dropped":
            log.warning("control loop: %d tick records dropped (this side fell behind)", event[2])
            if self.recorder is not None:
                self.recorder.request_rotation()
        elif name == "snapshot":
            if self.recorder is not None:
                self.recorder.begin_file(event[1], self._snapshot_state(event[2]))
        elif name == "stopped":
            log.info("control loop: stopped (%d tick records dropped in all)", event[3])
        self.core.on_event(event)
        self._flush_outbox()
        if self.core.events:
            self._drain_events()

    def _snapshot_state(self, hard_state: dict[str, Any] | None) -> dict[str, Any]:
        """What a new recording file starts with (explicit state; replay starts there): the
        control loop's, taken when it handled the request, and this side's, now (after
        every record the control loop sent before it)."""
        return {"hard": hard_state, "soft": self.core.state()}

    def _flush_outbox(self) -> None:
        """The soft core's messages to the control loop; a Halt that cannot be delivered is
        done here, on this side's mapping of the card."""
        core, loop = self.core, self.loop
        if not core.outbox:
            return
        recorder = self.recorder
        for message in core.outbox:
            delivered = loop is not None and loop.send(message)
            if recorder is not None:
                recorder.sent(message, delivered)
            if not delivered and message[0] == "halt":
                self._fail_safe("a Halt could not reach the control loop")
        core.outbox.clear()

    def _record_truth(self, now: float) -> None:
        """The simulated robot's true pose into the recording (visualiser, scenario plots)."""
        self._truth_record_due_s = now + self._truth_record_period_s
        backend, recorder = self.backend, self.recorder
        pose = None if backend is None else backend.true_pose()
        if pose is None or recorder is None:
            self._truth_record_due_s = math.inf  # not a simulated robot: nothing to record
            return
        recorder.truth(now, *pose)

    def _watchdog(self, now: float) -> None:
        """WATCHDOG=1 only from a healthy loop: ticking, and no tick raised since the last."""
        core = self.core
        recording, recorder = self.recording, self.recorder
        if recording is not None and recorder is not None and recording.take_dropped():
            recorder.request_rotation()  # the file has a gap: the next one replays
        if recorder is not None and recorder.rotation_due and self.loop is not None:
            self.loop.send(["snapshot"])  # the new file starts at the snapshot's tick
            recorder.rotation_requested()
        interval = self.notifier.watchdog_interval_s
        self._watchdog_due_s = now + (interval if interval is not None else STATUS_PERIOD_S)
        card = self.backend.card if self.backend is not None else None
        if card is not None and not card.alive():
            # Our mapping is of a card that stopped (or was replaced by a new one, which
            # this process never mapped): nothing here drives a robot any more.
            log.error("the simulated card at %s is gone (its process ended): stopping", card.path)
            self.request_stop(1)
            return
        exceptions = core.counters.tick_exceptions
        ticking = core.counters.ticks > self._ticks_at_watchdog
        healthy = ticking and exceptions == self._exceptions_at_watchdog and not core.card_dead
        self._exceptions_at_watchdog = exceptions
        self._ticks_at_watchdog = core.counters.ticks
        if healthy and interval is not None:
            self.notifier.watchdog()
        if now >= self._status_due_s:
            self._status_due_s = now + STATUS_PERIOD_S
            self.notifier.status(self._status_line())

    def _drain_events(self) -> None:
        core = self.core
        while core.events:
            event = core.events.popleft()
            (log.error if event.startswith("FAULT") else log.info)("%s", event)

    # --- messages ------------------------------------------------------------------------------
    def _on_brain_message(self, message: Message, receive_s: float) -> None:
        assert self.brain is not None
        # ClientLink.send numbers every message with the connection's seq: the scratch
        # session only builds the replies.
        self._dispatch(
            message, "brain", receive_s, self._brain_scratch, self.brain.send, self._brain_limits
        )

    def _on_vision_message(self, message: Message, receive_s: float) -> None:
        """A message from the vision service: a VisionFrame is fused; anything else but an
        answer (Ack, Error: never answered) is not taken on this link and, over TCP, gets
        ``unexpected_message`` (a command here is never executed; over UDP nothing is
        answered, PROTOCOL.md §7)."""
        vision = self.vision
        if isinstance(message, protocol.VisionFrame):
            if self.recorder is not None:
                self.recorder.vision(receive_s, self.core.frame_record(message))
            self.core.vision_frame(message, receive_s)
            self._flush_outbox()
        elif isinstance(message, protocol.Error):
            log.warning("vision says %s: %s", message.code, message.reason)
        elif isinstance(message, protocol.Ack):
            pass
        elif vision is not None and vision.url.scheme == "tcp":
            vision.send(_unexpected(message, "vision"))

    def _dispatch(
        self,
        message: Message,
        source: CommandSource,
        receive_s: float,
        session: Session,
        send: Callable[[Message], object],
        limits: ConnectionLimits | None = None,
        client: ControlConnection | None = None,
    ) -> None:
        """Answer one message from a commander (the brain or a control client); ``limits``:
        that connection's rate limits (a message over them gets ``rate_limited``);
        ``client``: the control connection it came from."""
        if limits is not None and (over := limits.refusal(message, receive_s)) is not None:
            self.rate_limited += 1
            if limits.limited == 1 or limits.limited % 1000 == 0:
                log.warning("%s: rate limited (%d so far): %s", source, limits.limited, over)
            send(session.error(RATE_LIMITED, over, in_reply_to=message.seq))
            return
        if isinstance(message, COMMAND_TYPES):
            self._commands.take(Pending(message, source, session, send, client))
        elif isinstance(message, protocol.StatusRequest):
            send(self.status(session.next_seq(), message.seq))
        elif isinstance(message, protocol.Error):
            log.warning("%s says %s: %s", source, message.code, message.reason)
        elif isinstance(message, protocol.Ack):
            pass
        else:  # a report (VisionFrame, Telemetry, Status) or a late Hello: not taken here
            send(_unexpected(message, source, session.next_seq()))

    def _execute(self, pending: Pending) -> Any:
        """Run one command through the soft core now: a result, or a PlanJob to run."""
        message, client = pending.message, pending.client
        now = self.clock()
        # An operator Halt is released only by the connection that sent it or by one
        # opened after it: not by the next repeat of another operator's stream.
        may_release = client is None or client.halt_generation == self._halt_generation
        if self.recorder is not None:
            self.recorder.execute(now, pending.source, message, may_release)
        result = self.core.command(message, pending.source, now, may_release_halt=may_release)
        if isinstance(message, protocol.Halt):
            if client is not None:
                self._halt_generation += 1
                client.halt_generation = self._halt_generation
            halt_id = self.core.outbox[-1][1] if self.core.outbox else None
            if halt_id is not None:
                self._halt_stamps[halt_id] = message.stamp_s
                if len(self._halt_stamps) > 64:
                    self._halt_stamps.pop(next(iter(self._halt_stamps)))
        self._flush_outbox()
        if self.core.events:
            self._drain_events()
        return result

    def _answer(self, pending: Pending, result: Any) -> None:
        """Send the Ack or Error of a finished command."""
        message, session, send = pending.message, pending.session, pending.send
        if self.recorder is not None:
            self.recorder.command(self.clock(), pending.source, message, result)
        if isinstance(result, Refused):
            log.info(
                "%s %s seq %d refused: %s: %s",
                pending.source,
                message.type,
                message.seq,
                result.code,
                result.reason,
            )
            send(session.error(result.code, result.reason, in_reply_to=message.seq))
            return
        if isinstance(message, protocol.Halt):
            log.info("%s Halt seq %d: sent to the control loop", pending.source, message.seq)
        send(protocol.Ack(seq=session.next_seq(), in_reply_to=message.seq))

    # --- reports (assembled in racbotd.daemon.status) -------------------------------------------
    def loop_stats(self, fresh: bool = False) -> protocol.LoopStats | None:
        """The control loop's statistics as the wire's LoopStats (None before its first
        tick); at most LOOP_STATS_MAX_AGE_S old unless ``fresh`` (a Status always is)."""
        return self.loop_report.loop_stats(self.clock(), fresh)

    def link_states(self) -> dict[str, protocol.LinkState]:
        """State of every link, the control socket's as "up" while a client is connected."""
        return link_states((self.brain, self.vision), bool(self.control.clients))

    def status(self, seq: int, in_reply_to: int) -> protocol.Status:
        """The Status answering a StatusRequest."""
        return build_status(self, seq, in_reply_to, self.clock())

    def _status_line(self) -> str:
        return status_line(self)

    def _send_telemetry(self, now: float) -> None:
        """One Telemetry to the brain (if enabled) and to every control client."""
        truth = self.backend.true_pose() if self.backend is not None else None
        telemetry = self.core.telemetry(0, now, self.loop_stats(), self.link_states(), truth)
        if telemetry is None:
            return
        brain = self.brain
        if self.config.telemetry.to_brain and brain is not None and brain.state == "up":
            brain.send(telemetry)
        self.control.broadcast(telemetry)
        live = self.live
        if live is not None:  # builds and serializes only for a subscribed viewer
            channels, core, offset = self._live_channels, self.core, live.clock_offset_s
            live.offer(lambda: soft_messages(channels, core, telemetry, offset))

    def _on_link_state(self, name: str, state: protocol.LinkState) -> None:
        log.info("link %s %s", name, state)
        if name == "brain" and state == "up":  # rate limits are per connection
            self._brain_limits = ConnectionLimits(self.config.links, self.clock())

    # --- the control socket (racbotd.daemon.control_socket) ----------------------------------
    def _on_control_message(self, message: Message, client: ControlConnection) -> None:
        self._dispatch(
            message, "control", self.clock(), client.session, client.send, client.limits, client
        )


def _foreign_vision_decoder(config: RacbotdConfig) -> Callable[[bytes], Message | None] | None:
    """The SSL-Vision datagram decoder when the vision link carries it (None: our format).

    Imported only then: protobuf costs start-up time a robot on our own format never needs.
    """
    if config.links.vision_format != "ssl_vision":
        return None
    from protocol.ssl_vision import SslVisionDecoder

    return SslVisionDecoder(config.robot.team_color).decode


def _unexpected(message: Message, link: str, seq: int = 0) -> Error:
    """The ``unexpected_message`` Error answering a well-formed message ``link`` does not take
    (PROTOCOL.md §5, §7); ``seq`` is replaced by a ClientLink's send."""
    return Error(
        seq=seq,
        in_reply_to=message.seq,
        code=UNEXPECTED_MESSAGE,
        reason=f"{message.type} is not taken on the {link} link; nothing happened",
    )
