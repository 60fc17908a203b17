"""The benchmark figures that need a live daemon, measured in one run, each next to its floor.

:func:`measure_live` starts ``racbotd`` (sim backend) three times as a real process on
loopback, each with a ``racbot-sim vision`` process photographing the daemon's truth feed at
60 Hz and this process as the brain (a TCP server the daemon connects to), and measures:

- ``startup_s``: ``Popen`` -> ``READY=1`` on a fake ``NOTIFY_SOCKET`` (median of the starts);
- ``jitter_us`` / ``overruns`` at 1 kHz and ``jitter_500_us`` / ``overruns_500`` at 500 Hz,
  under load: brain SetVelocity at 100 Hz, vision at 60 Hz, Telemetry at 50 Hz, all over real
  sockets; next to ``timer_floor_us`` / ``timer_floor_500_us``: a bare blocking timerfd loop
  in its own process (``racbotd.daemon.timer._bare_floor``), run just before each phase;
- ``rss_mb``: the daemon's VmRSS at the end of the 1 kHz phase;
- ``halt_ms``: Halt ``stamp_s`` -> PWM cleared in the daemon (its ``halt_latency_us_last``;
  one host, one CLOCK_MONOTONIC), next to ``loopback_ms``: the same client code sending the
  same frames to a bare blocking receiver process, which answers with its receipt time;
- ``ingest_msgs_per_s``: the highest SetVelocity rate a 1 kHz daemon Acks in full while its
  jitter p99 stays within 1.5x the 1 kHz floor p99 of this run (``ingest_steps``: each step).

Percentiles come from the daemon's own loop statistics, which cannot be reset remotely: each
daemon is configured with ``scheduler.stats_window_ticks`` = phase (or step) duration x rate,
so at the phase's end the window holds the phase's ticks only (plus as many warm-up ticks as
ticks were missed); overruns are the difference of two Status replies. Benchmarks are not
tests: nothing here asserts a speed. A piece that fails raises RuntimeError after cleanup.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import math
import shutil
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

import protocol
from protocol import Message, ProtocolError, Session
from racbotd.daemon.streams import StreamMessages, close_writer
from sim._procs import TIMER_FLOOR_CODE, child_env, free_port, stop_process
from sim._procs import rss_mb as _rss_mb

__all__ = ["measure_live"]

REPO_ROOT = Path(__file__).resolve().parents[1]
HOST = "127.0.0.1"
START_TIMEOUT_S = 20.0
"""Bound on each start-up wait (a process listening, READY=1, the daemon localised)."""
STOP_TIMEOUT_S = 10.0
"""Bound on a process's exit after SIGTERM; then it is killed."""
REPLY_TIMEOUT_S = 5.0
"""Bound on one reply (Ack, Status, the loopback receiver's stamp)."""
DRAIN_S = 1.0
"""After an ingest step, how long the last Acks may take to arrive."""
BRAIN_RATE_HZ = 100.0
VISION_RATE_HZ = 60.0
TELEMETRY_RATE_HZ = 50.0
SPEED_MPS = 0.2
ANGLE_RATE_RADPS = 0.5
"""The streamed direction turns at this rate: the robot drives a 0.4 m circle."""
HALT_LEAD_S = 0.1
"""SetVelocity -> Halt: the robot is moving when the Halt arrives."""
INGEST_JITTER_FACTOR = 1.5
"""An ingest step holds while the daemon's jitter p99 <= this x the floor p99."""

_RECEIVER_CODE = """
import socket, struct, sys, time
from protocol import FrameDecoder
server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
server.bind(("127.0.0.1", 0))
server.listen(1)
server.settimeout(600.0)
print(server.getsockname()[1], flush=True)
conn, _ = server.accept()
conn.settimeout(600.0)
conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
decoder, pack = FrameDecoder(), struct.Struct("<d").pack
while True:
    data = conn.recv(65536)
    received_s = time.monotonic()
    if not data:
        break
    decoder.feed(data)
    while decoder.next_message() is not None:
        conn.sendall(pack(received_s))
"""
"""One-way loopback floor: reads protocol frames, answers each with its receipt time."""


_Step = dict[str, object]
"""One ingest step: rate, acked_per_s, jitter_p99_us, overruns, held."""


@dataclass(frozen=True)
class _Plan:
    """Durations and counts of one run."""

    phase_s: float
    warmup_s: float
    halts: int
    step_s: float
    rates: tuple[int, ...]


def _plan(
    quick: bool,
    phase_s: float | None,
    halts: int | None,
    step_s: float | None,
    rates: Sequence[int] | None,
) -> _Plan:
    default_rates = (500, 2000, 5000) if quick else (200, 500, 1000, 2000, 5000)
    plan = _Plan(
        phase_s=phase_s if phase_s is not None else (10.0 if quick else 30.0),
        warmup_s=0.5 if quick else 2.0,
        halts=halts if halts is not None else (15 if quick else 30),
        step_s=step_s if step_s is not None else (2.0 if quick else 5.0),
        rates=tuple(rates) if rates is not None else default_rates,
    )
    if not (plan.phase_s > 0.0 and plan.step_s > 0.0 and plan.halts >= 1 and plan.rates):
        raise ValueError(f"phase_s and step_s must be > 0, halts >= 1, rates not empty: {plan}")
    if any(rate <= 0 for rate in plan.rates):
        raise ValueError(f"ingest rates must be > 0: {plan.rates}")
    return plan


def _pcts(values: Sequence[float]) -> dict[str, float]:
    """{p50, p99} of a sample."""
    p50, p99 = np.percentile(np.asarray(values, dtype=float), (50.0, 99.0))
    return {"p50": float(p50), "p99": float(p99)}


# --- processes --------------------------------------------------------------------------------


@dataclass
class _Proc:
    """A subprocess of the bench; its stderr goes to a log file in the run's directory."""

    name: str
    process: asyncio.subprocess.Process
    log_path: Path
    started_s: float

    def tail(self, chars: int = 1500) -> str:
        """The end of its stderr, for error messages."""
        try:
            return self.log_path.read_text(errors="replace")[-chars:]
        except OSError:
            return ""

    def check_alive(self, what: str) -> None:
        """RuntimeError if the process exited while the bench was waiting for ``what``."""
        code = self.process.returncode
        if code is not None:
            raise RuntimeError(
                f"{self.name} exited with {code} while waiting for {what}; "
                f"stderr tail:\n{self.tail()}"
            )


class _Processes:
    """Starts subprocesses (``sys.executable -m|-c ...``) and stops every one of them."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.started: list[_Proc] = []

    async def spawn(
        self, name: str, args: list[str], env: dict[str, str] | None = None, pipe: bool = False
    ) -> _Proc:
        """Start ``python ARGS`` in the repository root, stdout piped if asked."""
        environ = child_env(env)
        log_path = self.tmp / f"{name}.log"
        with open(log_path, "wb") as log_file:
            started_s = time.monotonic()
            process = await asyncio.create_subprocess_exec(
                sys.executable,
                *args,
                cwd=REPO_ROOT,
                env=environ,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE if pipe else subprocess.DEVNULL,
                stderr=log_file,
            )
        proc = _Proc(name, process, log_path, started_s)
        self.started.append(proc)
        return proc

    @staticmethod
    async def stop(proc: _Proc) -> int | None:
        """SIGTERM, a bounded wait, then SIGKILL; returns the exit code."""
        return await stop_process(proc.process, STOP_TIMEOUT_S)

    async def stop_all(self) -> None:
        """Stop whatever is still running, newest first."""
        for proc in reversed(self.started):
            await self.stop(proc)

    async def read_line(self, proc: _Proc, what: str, timeout_s: float = START_TIMEOUT_S) -> str:
        """The next stdout line of ``proc`` (bounded wait; RuntimeError if it exits first)."""
        assert proc.process.stdout is not None
        try:
            async with asyncio.timeout(timeout_s):
                line = await proc.process.stdout.readline()
        except TimeoutError:
            raise RuntimeError(
                f"{proc.name} printed no {what} within {timeout_s:g} s; stderr tail:\n{proc.tail()}"
            ) from None
        if not line:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(2.0):
                    await proc.process.wait()
            proc.check_alive(what)
            raise RuntimeError(f"{proc.name} closed its stdout before printing {what}")
        return line.decode(errors="replace").strip()


class _Notify:
    """The fake systemd end of NOTIFY_SOCKET: records when READY=1 arrives."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sock.bind(self.path)
        self._loop = asyncio.get_running_loop()
        self._ready: asyncio.Future[float] = self._loop.create_future()
        self._loop.add_reader(self.sock.fileno(), self._on_readable)

    def _on_readable(self) -> None:
        while True:
            try:
                data = self.sock.recv(4096)
            except OSError:  # BlockingIOError: nothing more to read
                return
            arrived_s = time.monotonic()
            if "READY=1" in data.decode(errors="replace").split("\n") and not self._ready.done():
                self._ready.set_result(arrived_s)

    async def ready_s(self, proc: _Proc) -> float:
        """When READY=1 arrived (monotonic); RuntimeError on timeout or an early exit."""
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(0.1):
                    return await asyncio.shield(self._ready)
            proc.check_alive("READY=1")
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"{proc.name} sent no READY=1 within {START_TIMEOUT_S:g} s; "
                    f"stderr tail:\n{proc.tail()}"
                )

    def close(self) -> None:
        self._loop.remove_reader(self.sock.fileno())
        self.sock.close()


# --- the brain ----------------------------------------------------------------------------------


class _Brain:
    """The bench as the daemon's brain: a TCP server taking one daemon connection.

    Counts Acks and Errors; replies to registered seqs (Halt, StatusRequest)
    resolve futures. :meth:`stream` sends SetVelocity at a given rate.
    """

    def __init__(self) -> None:
        self.server: asyncio.Server | None = None
        self.port = 0
        self.writer: asyncio.StreamWriter | None = None
        self.session = Session("brain", 0, accept_roles=("robot",))
        self.connected = asyncio.Event()
        self.acks = 0
        self.errors = 0
        self.error_codes: collections.Counter[str] = collections.Counter()
        self._replies: dict[int, asyncio.Future[Message]] = {}
        self._handlers: set[asyncio.Task[Any]] = set()

    async def start(self) -> int:
        """Listen on a free loopback port; returns it."""
        self.server = await asyncio.start_server(self._handle, HOST, 0)
        self.port = int(self.server.sockets[0].getsockname()[1])
        return self.port

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._handlers.add(task)
        session = Session("brain", 0, accept_roles=("robot",))
        messages = StreamMessages(reader)
        try:
            writer.write(protocol.encode_frame(session.hello()))
            async with asyncio.timeout(REPLY_TIMEOUT_S):
                hello = await messages.next()
            if hello is None or session.check_hello(hello) is not None:
                return
            self.session, self.writer = session, writer
            self.connected.set()
            while (message := await messages.next()) is not None:
                self._on_message(message)
        except (ConnectionError, ProtocolError, TimeoutError, asyncio.CancelledError):
            pass
        finally:
            if self.writer is writer:
                self.writer = None
                self.connected.clear()
            await close_writer(writer)
            if task is not None:
                self._handlers.discard(task)

    def _on_message(self, message: Message) -> None:
        if isinstance(message, protocol.Ack):
            self.acks += 1
        elif isinstance(message, protocol.Error):
            self.errors += 1
            self.error_codes[message.code] += 1
        elif isinstance(message, protocol.Telemetry):
            return
        reply_to = getattr(message, "in_reply_to", None)
        if reply_to is not None:
            future = self._replies.pop(reply_to, None)
            if future is not None and not future.done():
                future.set_result(message)

    async def wait_connected(self, daemon: _Proc) -> None:
        """Until the daemon's brain link is up (bounded)."""
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self.connected.is_set():
            daemon.check_alive("its brain connection")
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"{daemon.name} did not connect to the bench brain on port {self.port} "
                    f"within {START_TIMEOUT_S:g} s"
                )
            await asyncio.sleep(0.01)

    def _live_writer(self) -> asyncio.StreamWriter:
        if self.writer is None:
            raise RuntimeError("the daemon's brain link went down during the bench")
        return self.writer

    def write(self, frames: bytes) -> float:
        """Write frames now; returns time.monotonic() just before the write."""
        writer = self._live_writer()
        stamp = time.monotonic()
        writer.write(frames)
        return stamp

    def expect(self, seq: int) -> asyncio.Future[Message]:
        """A future for the reply to ``seq`` (register before sending)."""
        future: asyncio.Future[Message] = asyncio.get_running_loop().create_future()
        self._replies[seq] = future
        return future

    async def reply(self, future: asyncio.Future[Message], seq: int, what: str) -> Message:
        """Wait (bounded) for a registered reply."""
        try:
            async with asyncio.timeout(REPLY_TIMEOUT_S):
                return await future
        except TimeoutError:
            raise RuntimeError(
                f"racbotd did not answer the {what} (seq {seq}) within {REPLY_TIMEOUT_S:g} s"
            ) from None
        finally:
            self._replies.pop(seq, None)

    async def status(self) -> protocol.Status:
        """Ask the daemon for a Status and return it."""
        seq = self.session.next_seq()
        future = self.expect(seq)
        self.write(protocol.encode_frame(protocol.StatusRequest(seq=seq)))
        message = await self.reply(future, seq, "StatusRequest")
        if not isinstance(message, protocol.Status):
            raise RuntimeError(f"racbotd answered a StatusRequest with {message.type}")
        return message

    def velocity_frame(self, now: float, t0: float, seq: int | None = None) -> bytes:
        """One SetVelocity frame (next seq unless given), its direction turning with time."""
        angle = math.remainder(ANGLE_RATE_RADPS * (now - t0), math.tau)
        return protocol.encode_frame(
            protocol.SetVelocity(
                seq=self.session.next_seq() if seq is None else seq,
                stamp_s=now,
                angle_rad=angle,
                speed_mps=SPEED_MPS,
            )
        )

    async def stream(self, rate_hz: float, duration_s: float) -> int:
        """SetVelocity at ``rate_hz`` for ``duration_s`` (batched every >= 2 ms); returns sent."""
        period_s = max(1.0 / rate_hz, 0.002)
        total = max(1, round(rate_hz * duration_s))
        t0 = time.monotonic()
        sent = k = 0
        while sent < total:
            now = time.monotonic()
            due = min(int((now - t0) * rate_hz) + 1, total) - sent
            if due > 0:
                frames = b"".join(self.velocity_frame(now, t0) for _ in range(due))
                writer = self._live_writer()
                writer.write(frames)
                sent += due
                await writer.drain()
            k += 1
            await asyncio.sleep(max(t0 + k * period_s - time.monotonic(), 0.0))
        return sent

    async def stop(self) -> None:
        """Close the connection and the server (bounded)."""
        if self.writer is not None:
            self.writer.close()
        for task in list(self._handlers):
            task.cancel()
        if self._handlers:
            await asyncio.wait(self._handlers, timeout=2.0)
        if self.server is not None:
            self.server.close()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(2.0):
                    await self.server.wait_closed()


# --- the run --------------------------------------------------------------------------------------


@dataclass
class _Live:
    """A running daemon with its vision and its brain (this process)."""

    name: str
    daemon: _Proc
    brain: _Brain
    startup_s: float


@dataclass
class _Run:
    """One :func:`measure_live` run: its directory, processes and start-up times."""

    tmp: Path
    plan: _Plan
    procs: _Processes = field(init=False)
    startups: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.procs = _Processes(self.tmp)

    async def floor(self, rate_hz: float, duration_s: float) -> dict[str, Any]:
        """The bare timerfd loop in its own process: {p50, p99, max} [us] and overruns."""
        proc = await self.procs.spawn(
            f"floor-{rate_hz:.0f}",
            ["-c", TIMER_FLOOR_CODE, str(rate_hz), str(duration_s)],
            pipe=True,
        )
        try:
            line = await self.procs.read_line(
                proc, "its floor figures", duration_s + START_TIMEOUT_S
            )
            figures = json.loads(line)
        except json.JSONDecodeError as exc:
            raise RuntimeError(f"{proc.name} printed no JSON ({exc}): {proc.tail()}") from None
        finally:
            await self.procs.stop(proc)
        return figures

    @contextlib.asynccontextmanager
    async def live(self, name: str, rate_hz: float, window_ticks: int) -> AsyncIterator[_Live]:
        """Vision, then racbotd (timed to READY=1), connected and localised; all stopped after."""
        brain = _Brain()
        notify: _Notify | None = None
        procs: list[_Proc] = []
        try:
            brain_port = await brain.start()
            truth_port = free_port(HOST)
            vision = await self.procs.spawn(
                f"vision-{name}",
                [
                    "-m",
                    "sim.cli",
                    "vision",
                    "--tcp-port",
                    "0",
                    "--no-udp",
                    "--truth",
                    f"tcp://{HOST}:{truth_port}",
                    "--rate-hz",
                    f"{VISION_RATE_HZ:g}",
                    "--json",
                ],
                pipe=True,
            )
            procs.append(vision)
            listening = json.loads(await self.procs.read_line(vision, "its listening line"))
            vision_port = int(listening["tcp"][1])
            config = {
                "links": {
                    "brain_url": f"tcp://{HOST}:{brain_port}",
                    "vision_url": f"tcp://{HOST}:{vision_port}",
                    "control_socket_path": str(self.tmp / f"ctl-{name}.sock"),
                    "reconnect_initial_s": 0.05,
                    "reconnect_max_s": 0.2,
                    # The ingest steps measure how many commands the loop absorbs: no rate
                    # limit in the way (links.max_commands_per_s, RELIABILITY.md).
                    "max_commands_per_s": 0.0,
                },
                "scheduler": {"rate_hz": float(rate_hz), "stats_window_ticks": window_ticks},
                "telemetry": {"rate_hz": TELEMETRY_RATE_HZ},
                "sim": {"truth_url": f"tcp://{HOST}:{truth_port}"},
                "recorder": {"directory": str(self.tmp / f"recordings-{name}")},
            }
            config_path = self.tmp / f"racbotd-{name}.toml"
            config_path.write_text(tomli_w.dumps(config))
            notify = _Notify(self.tmp / f"n-{name}.sock")
            daemon = await self.procs.spawn(
                f"racbotd-{name}",
                ["-m", "racbotd.cli", "--config", str(config_path)],
                env={"NOTIFY_SOCKET": notify.path},
            )
            procs.append(daemon)
            startup_s = await notify.ready_s(daemon) - daemon.started_s
            self.startups.append(startup_s)
            await brain.wait_connected(daemon)
            await _wait_localised(brain, daemon)
            yield _Live(name, daemon, brain, startup_s)
        finally:
            for proc in reversed(procs):  # the daemon first, then its vision
                await self.procs.stop(proc)
            if notify is not None:
                notify.close()
            await brain.stop()


async def _wait_localised(brain: _Brain, daemon: _Proc) -> None:
    """Poll Status until the daemon reports a pose from vision (bounded)."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        daemon.check_alive("localisation")
        status = await brain.status()
        if status.localised:
            return
        if time.monotonic() > deadline:
            raise RuntimeError(
                f"{daemon.name} was not localised by vision within {START_TIMEOUT_S:g} s "
                f"(links {status.links}, faults {status.faults})"
            )
        await asyncio.sleep(0.1)


def _loop(status: protocol.Status) -> protocol.LoopStats:
    if status.loop is None:
        raise RuntimeError("racbotd's Status has no loop statistics")
    return status.loop


async def _loaded_phase(live: _Live, plan: _Plan) -> dict[str, Any]:
    """Brain at 100 Hz: warm-up, then the phase; jitter from the window, overruns a difference."""
    brain = live.brain
    stream = asyncio.create_task(brain.stream(BRAIN_RATE_HZ, 1e6))
    try:
        acks0 = brain.acks
        deadline = time.monotonic() + START_TIMEOUT_S
        while brain.acks == acks0:  # the daemon takes the stream
            if stream.done():
                stream.result()
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"{live.name}: no Ack to the SetVelocity stream within "
                    f"{START_TIMEOUT_S:g} s (errors {dict(brain.error_codes)})"
                )
            await asyncio.sleep(0.01)
        await asyncio.wait({stream}, timeout=plan.warmup_s)
        start = await brain.status()
        await asyncio.wait({stream}, timeout=plan.phase_s)
        if stream.done():
            stream.result()  # raises why the stream ended early
        end = await brain.status()
    finally:
        stream.cancel()
        await asyncio.gather(stream, return_exceptions=True)
    loop0, loop1 = _loop(start), _loop(end)
    return {
        "jitter_us": {
            "p50": loop1.jitter_p50_us,
            "p99": loop1.jitter_p99_us,
            "max": loop1.jitter_max_us,
        },
        "overruns": loop1.overruns - loop0.overruns,
        "tick_us": {
            key: float(end.counters.get(f"tick_{key}_us", 0)) for key in ("p50", "p99", "max")
        },
    }


class _Receiver:
    """The client end of the loopback receiver process (one TCP connection)."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer
        self.session = Session("brain", 0, accept_roles=())
        self._unpack = struct.Struct("<d").unpack

    async def receipt_s(self, proc: _Proc) -> float:
        """The receiver's monotonic receipt time of the next frame (bounded wait)."""
        try:
            async with asyncio.timeout(REPLY_TIMEOUT_S):
                return float(self._unpack(await self.reader.readexactly(8))[0])
        except (TimeoutError, asyncio.IncompleteReadError) as exc:
            raise RuntimeError(
                f"the loopback receiver did not answer ({type(exc).__name__}): {proc.tail()}"
            ) from None


async def _halts_and_loopback(
    run: _Run, live: _Live, count: int
) -> tuple[list[float], list[float]]:
    """Halt latency [ms] and one-way loopback latency [ms], ``count`` of each, interleaved.

    Each round, for the daemon and for a bare receiver process alike: SetVelocity, its reply,
    ~100 ms, then a Halt whose ``stamp_s`` is taken just before ``write``. The daemon's figure
    is its ``halt_latency_us_last`` (stamp -> PWM cleared, read with a StatusRequest after the
    Ack); the receiver's is its receipt time - stamp. Which of the two goes first alternates.
    """
    brain = live.brain
    proc = await run.procs.spawn("loopback", ["-c", _RECEIVER_CODE], pipe=True)
    halts_ms: list[float] = []
    one_way_ms: list[float] = []
    try:
        port = int(await run.procs.read_line(proc, "its port"))
        receiver = _Receiver(*await asyncio.open_connection(HOST, port))
        try:
            halts_seen = (await brain.status()).counters.get("halts", 0)

            async def halt_daemon() -> None:
                nonlocal halts_seen
                seq = brain.session.next_seq()
                future = brain.expect(seq)
                stamp = time.monotonic()
                brain.write(protocol.encode_frame(protocol.Halt(seq=seq, stamp_s=stamp)))
                reply = await brain.reply(future, seq, "Halt")
                if not isinstance(reply, protocol.Ack):
                    code = getattr(reply, "code", reply.type)
                    raise RuntimeError(f"racbotd refused a Halt: {code}")
                counters = (await brain.status()).counters
                latency_us = counters.get("halt_latency_us_last")
                if latency_us is None or counters.get("halts", 0) != halts_seen + 1:
                    raise RuntimeError(
                        "racbotd reported no halt_latency_us_last for the bench's Halt "
                        "(is its clock this host's CLOCK_MONOTONIC?)"
                    )
                halts_seen += 1
                halts_ms.append(latency_us / 1000.0)

            async def halt_receiver() -> None:
                seq = receiver.session.next_seq()
                stamp = time.monotonic()
                receiver.writer.write(protocol.encode_frame(protocol.Halt(seq=seq, stamp_s=stamp)))
                one_way_ms.append((await receiver.receipt_s(proc) - stamp) * 1000.0)

            for round_ in range(count):
                seq = brain.session.next_seq()
                future = brain.expect(seq)
                now = time.monotonic()
                brain.write(brain.velocity_frame(now, now, seq))
                await brain.reply(future, seq, "SetVelocity")
                receiver.writer.write(brain.velocity_frame(now, now, receiver.session.next_seq()))
                await receiver.receipt_s(proc)
                await asyncio.sleep(HALT_LEAD_S)
                first, second = (
                    (halt_daemon, halt_receiver)
                    if round_ % 2 == 0
                    else (halt_receiver, halt_daemon)
                )
                await first()
                await second()
        finally:
            await close_writer(receiver.writer)
    finally:
        await run.procs.stop(proc)
    return halts_ms, one_way_ms


async def _ingest(live: _Live, plan: _Plan, floor_p99_us: float) -> tuple[int, list[_Step]]:
    """Step the SetVelocity rate up against one 1 kHz daemon; the last rate that held.

    A step holds when every command of it was Acked (within DRAIN_S after the step), none
    refused, and the daemon's jitter p99 over the step (its window is one step long) stayed
    within INGEST_JITTER_FACTOR x the floor p99. The figure is the highest rate of the
    leading run of steps that held (every lower rate held too); stepping stops after a step
    whose Acks did not all arrive (the daemon fell behind: a higher rate is not taken either).
    """
    brain = live.brain
    async with asyncio.timeout(plan.warmup_s + START_TIMEOUT_S):
        await brain.stream(BRAIN_RATE_HZ, plan.warmup_s)
    previous = await brain.status()
    limit_us = INGEST_JITTER_FACTOR * floor_p99_us
    steps: list[_Step] = []
    held_rate = 0
    leading = True
    for rate in plan.rates:
        acks0, errors0 = brain.acks, brain.errors
        started = time.monotonic()
        try:
            async with asyncio.timeout(plan.step_s + START_TIMEOUT_S):
                sent = await brain.stream(float(rate), plan.step_s)
        except TimeoutError:
            raise RuntimeError(
                f"{live.name}: the {rate}/s step could not be sent within "
                f"{plan.step_s + START_TIMEOUT_S:g} s (racbotd stopped reading?)"
            ) from None
        status = await brain.status()  # answered after the step's last command was read
        answered_s = time.monotonic() - started
        acked_by_status = brain.acks - acks0
        deadline = time.monotonic() + DRAIN_S
        while brain.acks + brain.errors - acks0 - errors0 < sent and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        acked, errors = brain.acks - acks0, brain.errors - errors0
        loop, loop0 = _loop(status), _loop(previous)
        all_acked = acked == sent and errors == 0
        held = all_acked and loop.jitter_p99_us <= limit_us
        steps.append(
            {
                "rate": rate,
                "acked_per_s": acked_by_status / answered_s,
                "jitter_p99_us": loop.jitter_p99_us,
                "overruns": loop.overruns - loop0.overruns,
                "held": held,
            }
        )
        leading = leading and held
        if leading:
            held_rate = rate
        previous = await brain.status()
        if not all_acked:
            break
    return held_rate, steps


def _window_ticks(duration_s: float, rate_hz: float) -> int:
    """A statistics window of ``duration_s`` at ``rate_hz`` (the config's minimum is 100)."""
    return max(100, round(duration_s * rate_hz))


async def _measure(plan: _Plan) -> dict[str, object]:
    tmp = Path(tempfile.mkdtemp(prefix="rbb-", dir="/tmp"))
    run = _Run(tmp, plan)
    try:
        floor = await run.floor(1000.0, plan.phase_s)
        async with run.live("1000", 1000.0, _window_ticks(plan.phase_s, 1000.0)) as live:
            loaded = await _loaded_phase(live, plan)
            rss_mb = _rss_mb(live.daemon.process.pid)
            halts_ms, loopback_ms = await _halts_and_loopback(run, live, plan.halts)
        floor_500 = await run.floor(500.0, plan.phase_s)
        async with run.live("500", 500.0, _window_ticks(plan.phase_s, 500.0)) as live:
            loaded_500 = await _loaded_phase(live, plan)
        async with run.live("ingest", 1000.0, _window_ticks(plan.step_s, 1000.0)) as live:
            ingest, steps = await _ingest(live, plan, floor["p99"])
    finally:
        await run.procs.stop_all()
        shutil.rmtree(tmp, ignore_errors=True)

    def jitter(figures: dict[str, Any]) -> dict[str, float]:
        return {k: float(figures[k]) for k in ("p50", "p99", "max")}

    return {
        "startup_s": statistics.median(run.startups),
        "rss_mb": rss_mb,
        "jitter_us": loaded["jitter_us"],
        "overruns": int(loaded["overruns"]),
        "tick_us": loaded["tick_us"],
        "jitter_500_us": loaded_500["jitter_us"],
        "overruns_500": int(loaded_500["overruns"]),
        "timer_floor_us": jitter(floor),
        "timer_floor_overruns": int(floor["overruns"]),
        "timer_floor_500_us": jitter(floor_500),
        "timer_floor_500_overruns": int(floor_500["overruns"]),
        "halt_ms": _pcts(halts_ms),
        "loopback_ms": _pcts(loopback_ms),
        "ingest_msgs_per_s": ingest,
        "ingest_steps": steps,
    }


def measure_live(
    quick: bool = False,
    *,
    phase_s: float | None = None,
    halts: int | None = None,
    step_s: float | None = None,
    rates: Sequence[int] | None = None,
) -> dict[str, object]:
    """Measure the live-daemon figures (module docstring); RuntimeError when a piece fails.

    ``quick``: 10 s phases, 15 Halts, three 2 s ingest steps (under a minute in all);
    otherwise 30 s phases, 30 Halts, five 5 s steps. ``phase_s``, ``halts``, ``step_s`` and
    ``rates`` override the plan (tests use short ones).
    """
    if not sys.platform.startswith("linux"):
        raise RuntimeError("the live benchmark needs Linux (timerfd, /proc, AF_UNIX)")
    from racbotd.eventloop import loop_factory

    plan = _plan(quick, phase_s, halts, step_s, rates)
    factory, _name = loop_factory()
    try:
        with asyncio.Runner(loop_factory=factory) as runner:
            return runner.run(_measure(plan))
    except (OSError, ProtocolError) as exc:
        raise RuntimeError(f"live benchmark failed: {type(exc).__name__}: {exc}") from exc


if __name__ == "__main__":
    print(json.dumps(measure_live(quick="--quick" in sys.argv)))
