"""The benchmark figures that need a live daemon, measured in one run, each next to its floor.

:func:`measure_live` runs, on loopback and in a private temporary directory, the processes of
``racbot-sim demo``: the simulated card (``racbot-sim card``, started first and kept for the
whole run, at SCHED_FIFO like the control loop), a ``racbot-sim vision`` photographing its
truth feed at 60 Hz, and ``racbotd`` (its soft process and its control loop, ``python -m
racbotd.realtime`` at SCHED_FIFO ``scheduler.realtime_priority``), started several times; this
process is the brain (a TCP server the daemon connects to). In this order:

1. **idle daemon** (no brain, no vision connected, no client): ``hard_cpu_percent`` (the
   control loop's CPU time over >= 10 s at 1 kHz, ``/proc/PID/stat``), ``soft_cpu_percent``
   and ``card_cpu_percent`` over the same interval;
2. **floors before** (card and vision running, no daemon): the bare timerfd loop of
   :mod:`sim.floor` in a process of its own under the control loop's own scheduling code
   (mlockall, SCHED_FIFO at the same priority, PM QoS), alone, then beside one CPU-bound
   process (:func:`sim.floor.hog`);
3. **main daemon**: ``jitter_us`` (start jitter of the control loop: wake - deadline),
   ``overruns`` and ``hard_tick_us`` (the control loop's own tick duration: Status
   ``tick_p50_us``/``tick_p99_us``/``tick_max_us``) under load: brain SetVelocity at 100 Hz,
   vision at 60 Hz, Telemetry at 50 Hz, all over real sockets; at its end ``rss_mb`` (the
   soft process's VmRSS), ``hard_rss_mb`` (the control loop's), ``pss_total_mb`` (the PSS
   of the two, ``/proc/PID/smaps_rollup``); then the **load phase**: the same with one
   CPU-bound process on the machine, ``load_overruns`` / ``load_jitter_us``; then the Halts:
   ``halt_ms`` (the brain's ``stamp_s`` = time.monotonic() just before the write -> the
   control loop clearing the PWM: the daemon's ``halt_latency_us_last``, read after every
   Halt, so every Halt is a sample) and ``halt_card_ms`` (stamp -> the card step that saw
   the PWM registers at 0, its ``last_pwm_zero_s``: includes the card's 0.5 ms register
   sampling), next to ``loopback_ms``: the same client code sending the same frames to a bare
   blocking receiver process, which answers with its receipt time;
4. **floors after**, the same two; each floor figure is the worse of before and after (the
   machine's state drifts during a run), both kept under ``floor_runs``;
5. **ingest daemon**: ``ingest_msgs_per_s``, the highest SetVelocity rate a 1 kHz daemon
   Acks in full while its jitter p99 stays within 1.5x the floor p99 (``ingest_steps``);
6. **start-up**: ``startup_s``, ``Popen`` -> ``READY=1`` on a fake ``NOTIFY_SOCKET``, with
   the card running: the median over every daemon start of the run (the ones above and a
   few more).

The brain side is the brain library (:class:`racbotd.brain.Brain`), the project's one fake
brain: it stamps each command with ``time.monotonic()`` just before its write.

Percentiles come from the daemon's own loop statistics (the soft side's
:class:`~racbotd.daemon.timer.LoopStatistics` over the control loop's tick records), which
cannot be reset remotely: each daemon is configured with ``scheduler.stats_window_ticks`` =
phase (or step) duration x rate, so at a phase's end the window holds that phase's ticks
(plus as many earlier ticks as ticks were missed); overruns are the difference of two
Status replies. The floor, the main phase and the load phase last equally long, so missed
ticks compare as counts. Benchmarks are not tests: nothing here asserts a speed. A piece
that fails raises RuntimeError after cleanup.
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

import tomli_w

import protocol
from protocol import ProtocolError, Session
from racbotd.brain import Brain, CommandRefused, NotConnected, ReplyTimeout, Request, RobotHandle
from racbotd.daemon.streams import close_writer
from racbotd.fpga.simcard import SimCardError, SimCardFile
from racbotd.stats import summarize, table_figures
from sim import procstat
from sim._procs import child_env, free_port, stop_process
from sim.card import spawn_card

__all__ = ["measure_live"]

REPO_ROOT = Path(__file__).resolve().parents[1]
HOST = "127.0.0.1"
RATE_HZ = 1000.0
START_TIMEOUT_S = 20.0
"""Bound on each start-up wait (a process listening, READY=1, the daemon localised)."""
STOP_TIMEOUT_S = 10.0
"""Bound on a process's exit after SIGTERM; then it is killed."""
REPLY_TIMEOUT_S = 5.0
"""Bound on one reply (Ack, Status, the loopback receiver's stamp)."""
STATUS_TIMEOUT_S = 20.0
"""Bound on a Status reply: a soft side short of CPU answers the brain seconds late (its
control loop's tick records come first), and a Status is not worth sending twice."""
STATUS_ATTEMPTS = 5
"""A StatusRequest refused ``rate_limited`` is asked again 0.1 s later, this often at most."""
HALT_SEEN_TIMEOUT_S = 1.0
CARD_WATCH_S = 0.05
"""After a Halt's send, how long the card's ``last_pwm_zero_s`` is watched for its clear."""
"""Bound on the wait for a Halt's clear to show (the card's register, the daemon's counter)."""
DRAIN_S = 1.0
"""After an ingest step, how long the last Acks may take to arrive."""
BRAIN_RATE_HZ = 100.0
VISION_RATE_HZ = 60.0
TELEMETRY_RATE_HZ = 50.0
SPEED_MPS = 0.2
ANGLE_RATE_RADPS = 0.5
"""The streamed direction turns at this rate: the robot drives a 0.4 m circle."""
HALT_LEAD_S = 0.1
"""SetVelocity -> Halt: the robot is moving (PWM not zero) when the Halt arrives."""
INGEST_JITTER_FACTOR = 1.5
"""An ingest step holds while the daemon's jitter p99 <= this x the floor p99."""
HOG_MARGIN_S = 3.0
"""A CPU hog is started for its phase plus this; it ends by itself, or is stopped first."""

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
    """Each floor, the main phase and the load phase."""
    cpu_s: float
    """The idle daemon's CPU measurement (>= 10 s for the target)."""
    warmup_s: float
    halts: int
    step_s: float
    rates: tuple[int, ...]
    extra_starts: int
    """Daemon starts for the start-up median beyond the three of the phases."""


def _plan(
    quick: bool,
    phase_s: float | None,
    halts: int | None,
    step_s: float | None,
    rates: Sequence[int] | None,
    cpu_s: float | None,
    extra_starts: int | None,
) -> _Plan:
    default_rates = (500, 2000, 5000) if quick else (200, 500, 1000, 2000, 5000)
    plan = _Plan(
        phase_s=phase_s if phase_s is not None else (8.0 if quick else 30.0),
        cpu_s=cpu_s if cpu_s is not None else (10.0 if quick else 30.0),
        warmup_s=0.5 if quick else 2.0,
        halts=halts if halts is not None else (15 if quick else 40),
        step_s=step_s if step_s is not None else (2.0 if quick else 5.0),
        rates=tuple(rates) if rates is not None else default_rates,
        extra_starts=extra_starts if extra_starts is not None else (2 if quick else 4),
    )
    if not (
        plan.phase_s > 0.0
        and plan.cpu_s > 0.0
        and plan.step_s > 0.0
        and plan.halts >= 1
        and plan.rates
        and plan.extra_starts >= 0
    ):
        raise ValueError(
            f"phase_s, cpu_s and step_s must be > 0, halts >= 1, rates not empty: {plan}"
        )
    if any(rate <= 0 for rate in plan.rates):
        raise ValueError(f"ingest rates must be > 0: {plan.rates}")
    return plan


def _pcts(values: Sequence[float]) -> dict[str, float]:
    """{p50, p99, max} of a sample (racbotd.stats: one percentile definition everywhere)."""
    return table_figures(summarize(values))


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


def _velocity(now: float, t0: float) -> protocol.SetVelocity:
    """The streamed SetVelocity at ``now`` (seq and stamp filled in when sent), its direction
    turning with time."""
    angle = math.remainder(ANGLE_RATE_RADPS * (now - t0), math.tau)
    return protocol.SetVelocity(seq=0, stamp_s=now, angle_rad=angle, speed_mps=SPEED_MPS)


def _retrieve(future: asyncio.Future[Any]) -> None:
    """Mark a streamed command's outcome as seen (nobody awaits it; no asyncio warning)."""
    if not future.cancelled():
        future.exception()


class _Brain:
    """The bench as the daemon's brain, on the brain library (:class:`racbotd.brain.Brain`).

    The library runs the Hello exchange, numbers and stamps every request
    (``stamp_s`` = ``time.monotonic()`` just before the write) and matches each answer;
    the Acks and Errors are its robot's counters. :meth:`stream` sends SetVelocity at a
    given rate, in batches of one write each.
    """

    def __init__(self) -> None:
        # No reply timeout of its own that matters (a Status may take STATUS_TIMEOUT_S),
        # and room for every command of an ingest step awaiting its Ack.
        self.brain = Brain(HOST, 0, reply_timeout_s=STATUS_TIMEOUT_S, max_pending=1 << 20)
        self.port = 0
        self.status_retries = 0

    async def start(self) -> int:
        """Listen on a free loopback port; returns it."""
        self.port = (await self.brain.start())[1]
        return self.port

    @property
    def robot(self) -> RobotHandle:
        """The daemon's handle (RuntimeError when its brain link is down)."""
        connected = self.brain.connected
        if not connected:
            raise RuntimeError("the daemon's brain link went down during the bench")
        return next(iter(connected.values()))

    @property
    def acks(self) -> int:
        handles = self.brain.robots.values()
        return sum(handle.stats.acked for handle in handles)

    @property
    def errors(self) -> int:
        return sum(self.error_codes.values())

    @property
    def error_codes(self) -> collections.Counter[str]:
        codes: collections.Counter[str] = collections.Counter()
        for handle in self.brain.robots.values():
            codes.update(handle.stats.errors)
        return codes

    async def wait_connected(self, daemon: _Proc) -> None:
        """Until the daemon's brain link is up (bounded)."""
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self.brain.connected:
            daemon.check_alive("its brain connection")
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"{daemon.name} did not connect to the bench brain on port {self.port} "
                    f"within {START_TIMEOUT_S:g} s"
                )
            await asyncio.sleep(0.01)

    def send(self, message: protocol.Message) -> Request:
        """Send one request now; its Request (``sent_s``: just before the write)."""
        try:
            return self.robot.send_nowait(message)
        except NotConnected:
            raise RuntimeError("the daemon's brain link went down during the bench") from None

    async def reply(
        self, request: Request, what: str, timeout_s: float = REPLY_TIMEOUT_S
    ) -> protocol.Message:
        """Wait (bounded) for a request's answer: its Ack or Status, or the daemon's Error."""
        try:
            async with asyncio.timeout(timeout_s):
                return await request
        except CommandRefused as refused:
            return protocol.Error(
                seq=0, in_reply_to=request.message.seq, code=refused.code, reason=refused.reason
            )
        except (TimeoutError, ReplyTimeout):
            raise RuntimeError(
                f"racbotd did not answer the {what} (seq {request.message.seq}) within "
                f"{timeout_s:g} s"
            ) from None
        except NotConnected:
            raise RuntimeError("the daemon's brain link went down during the bench") from None

    async def status(self) -> protocol.Status:
        """Ask the daemon for a Status and return it (a ``rate_limited`` refusal is asked
        again, counted in ``status_retries``; the reply may take up to STATUS_TIMEOUT_S)."""
        for _attempt in range(STATUS_ATTEMPTS):
            request = self.send(protocol.StatusRequest(seq=0))
            message = await self.reply(request, "StatusRequest", STATUS_TIMEOUT_S)
            if isinstance(message, protocol.Error) and message.code == "rate_limited":
                self.status_retries += 1
                await asyncio.sleep(0.1)  # links.max_status_per_s
                continue
            if not isinstance(message, protocol.Status):
                raise RuntimeError(f"racbotd answered a StatusRequest with {message.type}")
            return message
        raise RuntimeError(f"racbotd refused {STATUS_ATTEMPTS} StatusRequests: rate_limited")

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
                robot = self.robot
                try:
                    batch = robot.send_all_nowait([_velocity(now, t0) for _ in range(due)])
                    for request in batch:
                        request.reply.add_done_callback(_retrieve)
                    sent += due
                    await robot.drain()
                except NotConnected:
                    raise RuntimeError(
                        "the daemon's brain link went down during the bench"
                    ) from None
            k += 1
            await asyncio.sleep(max(t0 + k * period_s - time.monotonic(), 0.0))
        return sent

    async def stop(self) -> None:
        """Close the connection and the server (bounded)."""
        await self.brain.stop()


# --- the run --------------------------------------------------------------------------------------


@dataclass
class _Daemon:
    """A running racbotd: its soft process, its control loop's pid, its brain (or None)."""

    name: str
    proc: _Proc
    loop_pid: int
    startup_s: float
    brain_or_none: _Brain | None

    @property
    def brain(self) -> _Brain:
        if self.brain_or_none is None:
            raise RuntimeError(f"{self.name} runs without a brain")
        return self.brain_or_none

    @property
    def pid(self) -> int:
        return self.proc.process.pid


@dataclass
class _Run:
    """One :func:`measure_live` run: its directory, processes, the card, start-up times."""

    tmp: Path
    plan: _Plan
    procs: _Processes = field(init=False)
    startups: list[float] = field(default_factory=list)
    startup_parts: list[dict[str, float]] = field(default_factory=list)
    exit_codes: dict[str, int | None] = field(default_factory=dict)
    card: _Proc | None = None
    card_file: SimCardFile | None = None
    vision_port: int = 0
    truth_port: int = 0
    floor_config: Path = field(init=False)

    def __post_init__(self) -> None:
        self.procs = _Processes(self.tmp)
        self.card_path = str(self.tmp / "card")

    def _config(self, name: str, window_ticks: int) -> dict[str, Any]:
        return {
            "scheduler": {"rate_hz": RATE_HZ, "stats_window_ticks": window_ticks},
            "telemetry": {"rate_hz": TELEMETRY_RATE_HZ},
            "sim": {"truth_url": f"tcp://{HOST}:{self.truth_port}", "card_path": self.card_path},
            "recorder": {"directory": str(self.tmp / f"recordings-{name}")},
        }

    def _write(self, name: str, config: dict[str, Any]) -> Path:
        path = self.tmp / f"{name}.toml"
        path.write_text(tomli_w.dumps(config))
        return path

    async def start_sim(self) -> None:
        """The simulated card, then the vision photographing its truth feed."""
        self.truth_port = free_port(HOST)
        card_config = self._write("card", self._config("card", 100))
        self.floor_config = card_config  # the same [scheduler] as every daemon's
        log_path = self.tmp / "card.log"
        try:
            process = await spawn_card(
                str(card_config), self.card_path, log_path=str(log_path), timeout_s=START_TIMEOUT_S
            )
        except SimCardError as exc:
            raise RuntimeError(f"the simulated card did not start: {exc}") from None
        self.card = _Proc("card", process, log_path, time.monotonic())
        self.procs.started.append(self.card)
        self.card_file = SimCardFile(self.card_path)
        vision = await self.procs.spawn(
            "vision",
            [
                "-m",
                "sim.cli",
                "vision",
                "--tcp-port",
                "0",
                "--no-udp",
                "--truth",
                f"tcp://{HOST}:{self.truth_port}",
                "--rate-hz",
                f"{VISION_RATE_HZ:g}",
                "--json",
            ],
            pipe=True,
        )
        listening = json.loads(await self.procs.read_line(vision, "its listening line"))
        self.vision_port = int(listening["tcp"][1])

    def pids(self, live: _Daemon, hog: _Proc | None = None) -> dict[str, int]:
        """The processes whose CPU share a phase reports."""
        import os

        found = {"hard": live.loop_pid, "soft": live.pid, "bench": os.getpid()}
        for proc in self.procs.started:
            if proc.name in ("card", "vision") and proc.process.returncode is None:
                found[proc.name] = proc.process.pid
        if hog is not None:
            found["hog"] = hog.process.pid
        return found

    def card_info(self) -> Any:
        assert self.card_file is not None
        return self.card_file.info()

    async def floor(self, name: str, hog: bool) -> dict[str, Any]:
        """The bare timerfd loop (sim.floor) for one phase, alone or beside a CPU hog."""
        hog_proc = None
        if hog:
            hog_proc = await self._hog(f"hog-{name}")
        proc = await self.procs.spawn(
            f"floor-{name}",
            [
                "-m",
                "sim.floor",
                "floor",
                "--config",
                str(self.floor_config),
                "--rate-hz",
                f"{RATE_HZ:g}",
                "--duration-s",
                f"{self.plan.phase_s:g}",
            ],
            pipe=True,
        )
        steal0 = procstat.steal_s()
        try:
            line = await self.procs.read_line(
                proc, "its floor figures", self.plan.phase_s + START_TIMEOUT_S
            )
            figures = dict(json.loads(line))
            figures["steal_ms"] = round((procstat.steal_s() - steal0) * 1000.0)
        except json.JSONDecodeError as exc:
            raise RuntimeError(f"{proc.name} printed no JSON ({exc}): {proc.tail()}") from None
        finally:
            await self.procs.stop(proc)
            if hog_proc is not None:
                await self.procs.stop(hog_proc)
        return figures

    async def _hog(self, name: str) -> _Proc:
        duration = self.plan.phase_s + self.plan.warmup_s + HOG_MARGIN_S
        proc = await self.procs.spawn(
            name, ["-m", "sim.floor", "hog", "--duration-s", f"{duration:g}"]
        )
        await asyncio.sleep(0.3)  # running, its interpreter started
        proc.check_alive("its start")
        return proc

    @contextlib.asynccontextmanager
    async def daemon(self, name: str, window_ticks: int, peers: bool) -> AsyncIterator[_Daemon]:
        """racbotd, timed to READY=1; with ``peers`` connected to the vision and to a brain
        (this process) and localised, else with its links pointing at closed ports."""
        brain = _Brain() if peers else None
        notify: _Notify | None = None
        proc: _Proc | None = None
        try:
            brain_port = await brain.start() if brain is not None else free_port(HOST)
            vision_port = self.vision_port if peers else free_port(HOST)
            config = self._config(name, window_ticks)
            config["links"] = {
                "brain_url": f"tcp://{HOST}:{brain_port}",
                "vision_url": f"tcp://{HOST}:{vision_port}",
                "control_socket_path": str(self.tmp / f"ctl-{name}.sock"),
                "reconnect_initial_s": 0.05,
                "reconnect_max_s": 0.2 if peers else 1.0,
                # The ingest steps measure how many commands the daemon absorbs: no rate
                # limit in the way (links.max_commands_per_s, RELIABILITY.md).
                "max_commands_per_s": 0.0,
            }
            path = self._write(f"racbotd-{name}", config)
            notify = _Notify(self.tmp / f"n-{name}.sock")
            wall0 = time.time()
            proc = await self.procs.spawn(
                f"racbotd-{name}",
                ["-m", "racbotd.cli", "--config", str(path)],
                env={"NOTIFY_SOCKET": notify.path},
            )
            startup_s = await notify.ready_s(proc) - proc.started_s
            self.startups.append(startup_s)
            loop_pid = procstat.control_loop_pid(proc.process.pid)
            if loop_pid is None:
                raise RuntimeError(f"{proc.name} is READY but has no control-loop child")
            if brain is not None:
                await brain.wait_connected(proc)
                await _wait_localised(brain, proc)
            yield _Daemon(name, proc, loop_pid, startup_s, brain)
        finally:
            if proc is not None:
                self.exit_codes[proc.name] = await self.procs.stop(proc)
                parts = _startup_parts(proc.tail(200_000), wall0)
                if parts:
                    self.startup_parts.append(parts)
            if notify is not None:
                notify.close()
            if brain is not None:
                await brain.stop()


STARTUP_MARKS = (
    ("imports_s", "racbotd: racbotd "),  # "racbotd X starting on ...": the soft side's imports
    ("soft_start_s", "control loop process started"),
    ("loop_init_s", "racbotd: control loop: "),  # its scheduling event: imports, mlockall
    ("first_tick_s", "racbotd: ready"),
)
"""Where a start's time goes, from the daemon's log: each part ends at its line."""


def _startup_parts(log: str, wall0: float) -> dict[str, float] | None:
    """The start-up's parts [s] (STARTUP_MARKS) from the log's timestamps (ms), counted from
    the Popen (``wall0``, time.time()); None when a line is missing."""
    import datetime

    marks: dict[str, float] = {}
    for line in log.splitlines():
        for key, needle in STARTUP_MARKS:
            if key not in marks and needle in line:
                try:
                    stamp = datetime.datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f")
                except ValueError:
                    continue
                marks[key] = stamp.timestamp()
    if len(marks) != len(STARTUP_MARKS):
        return None
    parts, previous = {}, wall0
    for key, _needle in STARTUP_MARKS:
        parts[key] = marks[key] - previous
        previous = marks[key]
    return parts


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


async def _idle_cpu(run: _Run) -> dict[str, Any]:
    """A daemon with no peers at 1 kHz: CPU of its two processes and of the card."""
    async with run.daemon("idle", _window_ticks(run.plan.cpu_s), peers=False) as d:
        await asyncio.sleep(1.0)  # past the start-up
        assert run.card is not None
        meters = {
            "hard": procstat.CpuMeter(d.loop_pid).start(),
            "soft": procstat.CpuMeter(d.pid).start(),
            "card": procstat.CpuMeter(run.card.process.pid).start(),
        }
        await asyncio.sleep(run.plan.cpu_s)
        d.proc.check_alive("the CPU measurement")
        figures = {f"{k}_cpu_percent": m.percent() for k, m in meters.items()}
        figures["cpu_interval_s"] = meters["hard"].elapsed_s()
        figures["hard_policy"] = procstat.policy(d.loop_pid)
        figures["idle_hard_rss_mb"] = procstat.rss_mb(d.loop_pid)
        figures["idle_rss_mb"] = procstat.rss_mb(d.pid)
    return figures


async def _loaded_phase(run: _Run, live: _Daemon, hog: bool) -> dict[str, Any]:
    """Brain at 100 Hz (vision and Telemetry flowing), optionally beside a CPU hog: warm-up,
    then the phase; jitter and tick from the window, overruns a difference of two Status."""
    plan = run.plan
    brain = live.brain
    hog_proc = await run._hog(f"hog-{live.name}") if hog else None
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
        window_start = time.monotonic()
        meters = {
            name: procstat.CpuMeter(pid).start() for name, pid in run.pids(live, hog_proc).items()
        }
        card0 = run.card_info()
        steal0 = procstat.steal_s()
        await asyncio.wait({stream}, timeout=plan.phase_s)
        if stream.done():
            stream.result()  # raises why the stream ended early
        cpu = {name: round(meter.percent(), 1) for name, meter in meters.items()}
        window = (window_start, time.monotonic())
        steal_ms = round((procstat.steal_s() - steal0) * 1000.0)
        end = await brain.status()
        card1 = run.card_info()
    finally:
        stream.cancel()
        await asyncio.gather(stream, return_exceptions=True)
        if hog_proc is not None:
            await run.procs.stop(hog_proc)
    loop0, loop1 = _loop(start), _loop(end)
    c0, c1 = start.counters, end.counters
    return {
        "jitter_us": {
            "p50": loop1.jitter_p50_us,
            "p99": loop1.jitter_p99_us,
            "max": loop1.jitter_max_us,
        },
        "overruns": loop1.overruns - loop0.overruns,
        "ticks": loop1.ticks - loop0.ticks,
        "hard_tick_us": {
            key: float(end.counters.get(f"tick_{key}_us", math.nan))
            for key in ("p50", "p99", "max")
        },
        "hard_cpu_percent": cpu["hard"],
        "cpu_percent": cpu,
        "window": window,
        "steal_ms": steal_ms,
        "uptime_s": end.uptime_s - start.uptime_s,
        "ticks_processed": (c1.get("ticks", 0) + c1.get("ticks_missed", 0))
        - (c0.get("ticks", 0) + c0.get("ticks_missed", 0)),
        "sends_dropped": c1.get("loop_sends_dropped", 0) - c0.get("loop_sends_dropped", 0),
        "faults": c1.get("faults", 0) - c0.get("faults", 0),
        "soft_timeouts": c1.get("soft_timeouts", 0) - c0.get("soft_timeouts", 0),
        "status_retries": brain.status_retries,
        "card_watchdog_trips": card1.watchdog_trips - card0.watchdog_trips,
        "card_late_steps": card1.late_steps - card0.late_steps,
    }


def _memory(live: _Daemon) -> dict[str, float]:
    """The daemon's memory now: soft VmRSS, control-loop VmRSS, the two processes' PSS."""
    return {
        "rss_mb": procstat.rss_mb(live.pid),
        "hard_rss_mb": procstat.rss_mb(live.loop_pid),
        "pss_soft_mb": procstat.pss_mb(live.pid),
        "pss_hard_mb": procstat.pss_mb(live.loop_pid),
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


async def _halts_and_loopback(run: _Run, live: _Daemon, count: int) -> dict[str, list[float]]:
    """Halt latencies [ms] and one-way loopback latencies [ms], ``count`` of each, interleaved.

    Each round, for the daemon and for a bare receiver process alike: SetVelocity, its reply,
    ~100 ms (the robot moving: PWM not zero), then a Halt whose ``stamp_s`` is taken just
    before ``write``. The daemon's figures, for every Halt: ``halt`` = its
    ``halt_latency_us_last`` (stamp -> the control loop's clear), read with StatusRequests
    after the Ack until it changed (the control loop's ``halt`` event reaches the soft side
    after the Ack); ``card`` = the card's ``last_pwm_zero_s`` - stamp, once the card shows a
    zero newer than the stamp. The receiver's is its receipt time - stamp. Which of the two
    goes first alternates.
    """
    brain = live.brain
    proc = await run.procs.spawn("loopback", ["-c", _RECEIVER_CODE], pipe=True)
    out: dict[str, list[float]] = {"halt": [], "card": [], "loopback": [], "stamps": []}
    missing = {"halt": 0, "card": 0}
    samples: list[dict[str, Any]] = []
    try:
        port = int(await run.procs.read_line(proc, "its port"))
        receiver = _Receiver(*await asyncio.open_connection(HOST, port))
        try:
            last_us = (await brain.status()).counters.get("halt_latency_us_last")

            async def halt_daemon() -> None:
                nonlocal last_us
                request = brain.send(protocol.Halt(seq=0, stamp_s=0.0))
                stamp = request.sent_s  # its stamp_s: time.monotonic() just before the write
                out["stamps"].append(stamp)
                # The card sees the clear if one of its steps samples the registers at 0
                # before the next tick writes the braking PWM (a Halt is a controlled stop):
                # watched from the send on, for CARD_WATCH_S (later zeros: the robot at rest).
                zero_s = math.nan
                while time.monotonic() - stamp < CARD_WATCH_S:
                    zero_s = run.card_info().last_pwm_zero_s
                    if zero_s >= stamp:
                        break
                    await asyncio.sleep(0.0002)
                card_ms = (zero_s - stamp) * 1000.0 if zero_s >= stamp else None
                if card_ms is not None:
                    out["card"].append(card_ms)
                else:
                    missing["card"] += 1
                reply = await brain.reply(request, "Halt")
                if not isinstance(reply, protocol.Ack):
                    code = getattr(reply, "code", reply.type)
                    raise RuntimeError(f"racbotd refused a Halt: {code}")
                latency_us = last_us
                deadline = time.monotonic() + HALT_SEEN_TIMEOUT_S
                while time.monotonic() < deadline:  # the control loop's event reaches us
                    latency_us = (await brain.status()).counters.get("halt_latency_us_last")
                    if latency_us is not None and latency_us != last_us:
                        break
                    await asyncio.sleep(0.02)  # within links.max_status_per_s
                halt_ms = None
                if latency_us is None or latency_us == last_us:
                    missing["halt"] += 1
                else:
                    last_us = latency_us
                    halt_ms = latency_us / 1000.0
                    out["halt"].append(halt_ms)
                samples.append({"stamp": stamp, "ms": halt_ms, "card_ms": card_ms})

            async def halt_receiver() -> None:
                seq = receiver.session.next_seq()
                stamp = time.monotonic()
                receiver.writer.write(protocol.encode_frame(protocol.Halt(seq=seq, stamp_s=stamp)))
                out["loopback"].append((await receiver.receipt_s(proc) - stamp) * 1000.0)

            for round_ in range(count):
                now = time.monotonic()
                await brain.reply(brain.send(_velocity(now, now)), "SetVelocity")
                velocity = _velocity(now, now).model_copy(
                    update={"seq": receiver.session.next_seq()}
                )
                receiver.writer.write(protocol.encode_frame(velocity))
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
    if not out["halt"]:
        raise RuntimeError(
            "racbotd reported no halt_latency_us_last for the bench's Halts "
            "(is its clock this host's CLOCK_MONOTONIC?)"
        )
    out["samples"] = samples  # type: ignore[assignment]
    out["missing_halt"] = [float(missing["halt"])]
    out["missing_card"] = [float(missing["card"])]
    return out


async def _ingest(live: _Daemon, plan: _Plan, floor_p99_us: float) -> tuple[int, list[_Step]]:
    """Step the SetVelocity rate up against one 1 kHz daemon; the last rate that held.

    A step holds when every command of it was Acked within DRAIN_S after the step, none
    refused, and the daemon's jitter p99 over the step (its window is one step long) stayed
    within INGEST_JITTER_FACTOR x the floor p99. The figure is the highest rate of the
    leading run of steps that held (every lower rate held too); stepping stops after a step
    whose Acks did not all arrive in time (the daemon fell behind: its backlog would delay
    every later reply, the Status too, so neither a higher rate nor its Status is taken).
    ``acked_per_s``: Acks of the step / (its last Ack - its start).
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
        deadline = time.monotonic() + DRAIN_S
        last_ack_s = time.monotonic()
        while brain.acks + brain.errors - acks0 - errors0 < sent and time.monotonic() < deadline:
            seen = brain.acks
            await asyncio.sleep(0.01)
            if brain.acks != seen:
                last_ack_s = time.monotonic()
        acked, errors = brain.acks - acks0, brain.errors - errors0
        all_acked = acked == sent and errors == 0
        step: _Step = {
            "rate": rate,
            "sent": sent,
            "acked": acked,
            "acked_per_s": acked / max(last_ack_s - started, 1e-3),
            "jitter_p99_us": None,
            "overruns": None,
            "held": False,
        }
        steps.append(step)
        if not all_acked:
            break
        status = await brain.status()
        loop, loop0 = _loop(status), _loop(previous)
        held = loop.jitter_p99_us <= limit_us
        step.update(
            jitter_p99_us=loop.jitter_p99_us, overruns=loop.overruns - loop0.overruns, held=held
        )
        leading = leading and held
        if leading:
            held_rate = rate
        previous = status
    return held_rate, steps


def _recording_figures(
    directory: Path, stamps: set[float], windows: dict[str, tuple[float, float]]
) -> dict[str, list[float]]:
    """Figures of detail from the main daemon's flight recording [ms].

    For each of the bench's Halts: ``halt_soft`` = stamp -> the soft side executing it (its
    ``X`` record: TCP, decode, the callbacks queued before it), ``halt_loop`` = that -> the
    control loop clearing the PWM (the ``H`` halt event of the id the ``M`` record sent).
    For each named window (monotonic start, end): ``NAME`` = stamp -> execution of every
    brain command stamped in it (how late the soft side takes the brain's commands).
    """
    from racbotd.flight.format import RecordingError, iter_records, recording_files

    out: dict[str, list[float]] = {"halt_soft": [], "halt_loop": [], "halt_stamps": []}
    out.update({name: [] for name in windows})
    try:
        files = recording_files(str(directory))
        executed: float | None = None
        stamp = math.nan
        pending: dict[int, tuple[float, float]] = {}  # halt id -> (stamp, executed)
        for _path, _pos, _header, rec in iter_records(files):
            kind = rec[0]
            if kind == "X" and rec[2] == "brain" and isinstance(rec[3], dict):
                stamp = float(rec[3].get("stamp_s", math.nan))
                for name, (start, end) in windows.items():
                    if start <= stamp < end:
                        out[name].append((float(rec[1]) - stamp) * 1000.0)
                is_halt = rec[3].get("type") == "Halt" and stamp in stamps
                executed = float(rec[1]) if is_halt else None
            elif kind == "M" and rec[2] == "halt" and executed is not None:
                pending[int(rec[3])] = (stamp, executed)
                executed = None
            elif kind == "H" and rec[1] == "halt" and int(rec[3]) in pending:
                stamp_s, executed_s = pending.pop(int(rec[3]))
                out["halt_soft"].append((executed_s - stamp_s) * 1000.0)
                out["halt_loop"].append((float(rec[2]) - executed_s) * 1000.0)
                out["halt_stamps"].append(stamp_s)
    except (RecordingError, OSError, IndexError, TypeError, ValueError):
        pass  # figures of detail: absent when the recording cannot be read
    return out


def _window_ticks(duration_s: float, rate_hz: float = RATE_HZ) -> int:
    """A statistics window of ``duration_s`` at ``rate_hz`` (the config's minimum is 100)."""
    return max(100, round(duration_s * rate_hz))


def _worse(runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Of a floor's runs (before, after), the one with the larger p99."""
    return max(runs.values(), key=lambda f: float(f["p99"]))


def _jitter(figures: dict[str, Any]) -> dict[str, float]:
    return {k: float(figures[k]) for k in ("p50", "p99", "max")}


async def _measure(plan: _Plan, say: Any) -> dict[str, object]:
    tmp = Path(tempfile.mkdtemp(prefix="rbb-", dir="/tmp"))
    run = _Run(tmp, plan)
    floors: dict[str, dict[str, Any]] = {}
    load_floors: dict[str, dict[str, Any]] = {}
    marks: list[tuple[str, float]] = []

    def part(name: str, text: str) -> None:
        marks.append((name, time.monotonic()))
        say(text)

    try:
        say("live: the simulated card and the vision ...")
        await run.start_sim()
        part("idle_cpu", f"live: idle daemon, CPU over {plan.cpu_s:g} s ...")
        idle = await _idle_cpu(run)
        part(
            "floors_before",
            f"live: timer floors before ({plan.phase_s:g} s alone, {plan.phase_s:g} s + hog) ...",
        )
        floors["before"] = await run.floor("before", hog=False)
        load_floors["before"] = await run.floor("load-before", hog=True)
        part(
            "main_daemon",
            "live: racbotd with vision, brain and Telemetry: loaded phase, load phase, Halts ...",
        )
        async with run.daemon("main", _window_ticks(plan.phase_s), peers=True) as live:
            loaded = await _loaded_phase(run, live, hog=False)
            memory = _memory(live)
            loaded_hog = await _loaded_phase(run, live, hog=True)
            halts = await _halts_and_loopback(run, live, plan.halts)
        detail = _recording_figures(
            tmp / "recordings-main",
            set(halts["stamps"]),
            {"loaded": loaded["window"], "load": loaded_hog["window"]},
        )
        part("floors_after", "live: timer floors after ...")
        floors["after"] = await run.floor("after", hog=False)
        load_floors["after"] = await run.floor("load-after", hog=True)
        floor = _worse(floors)
        part("ingest", "live: ingest steps ...")
        async with run.daemon("ingest", _window_ticks(plan.step_s), peers=True) as live:
            ingest, steps = await _ingest(live, plan, float(floor["p99"]))
        part("extra_starts", f"live: {plan.extra_starts} more starts (start-up time) ...")
        for k in range(plan.extra_starts):
            async with run.daemon(f"start{k}", 100, peers=False):
                pass
        marks.append(("end", time.monotonic()))
        card = run.card_info()
        log_events = _log_events(run)
    finally:
        if run.card_file is not None:
            run.card_file.close()
        await run.procs.stop_all()
        shutil.rmtree(tmp, ignore_errors=True)

    load_floor = max(load_floors.values(), key=lambda f: int(f["overruns"]))
    return {
        "startup_s": statistics.median(run.startups),
        "startup_runs_s": [round(s, 3) for s in run.startups],
        "startup_parts_s": {
            key: round(statistics.median(p[key] for p in run.startup_parts), 3)
            for key, _needle in STARTUP_MARKS
        }
        if run.startup_parts
        else None,
        "rss_mb": memory["rss_mb"],
        "hard_rss_mb": memory["hard_rss_mb"],
        "pss_total_mb": memory["pss_soft_mb"] + memory["pss_hard_mb"],
        "pss_soft_mb": memory["pss_soft_mb"],
        "pss_hard_mb": memory["pss_hard_mb"],
        "hard_cpu_percent": idle["hard_cpu_percent"],
        "soft_cpu_percent": idle["soft_cpu_percent"],
        "card_cpu_percent": idle["card_cpu_percent"],
        "cpu_interval_s": idle["cpu_interval_s"],
        "hard_policy": idle["hard_policy"],
        "hard_cpu_loaded_percent": loaded["hard_cpu_percent"],
        "jitter_us": loaded["jitter_us"],
        "overruns": int(loaded["overruns"]),
        "phase_ticks": int(loaded["ticks"]),
        "hard_tick_us": loaded["hard_tick_us"],
        "timer_floor_us": _jitter(floor),
        "timer_floor_overruns": int(floor["overruns"]),
        "load_jitter_us": loaded_hog["jitter_us"],
        "load_overruns": int(loaded_hog["overruns"]),
        "load_hard_tick_us": loaded_hog["hard_tick_us"],
        "load_floor_us": _jitter(max(load_floors.values(), key=lambda f: float(f["p99"]))),
        "load_floor_overruns": int(load_floor["overruns"]),
        "phase_s": plan.phase_s,
        "floor_runs": {
            "alone": {k: _floor_summary(v) for k, v in floors.items()},
            "hog": {k: _floor_summary(v) for k, v in load_floors.items()},
        },
        "halt_ms": _pcts(halts["halt"]),
        "halt_card_ms": _pcts(halts["card"]) if halts["card"] else None,
        "halt_soft_ms": _pcts(detail["halt_soft"]) if detail["halt_soft"] else None,
        "halt_loop_ms": _pcts(detail["halt_loop"]) if detail["halt_loop"] else None,
        "command_delay_ms": _pcts(detail["loaded"]) if detail["loaded"] else None,
        "load_command_delay_ms": _pcts(detail["load"]) if detail["load"] else None,
        "halt_samples": _halt_samples(halts["samples"], detail),  # type: ignore[arg-type]
        "halts": len(halts["halt"]),
        "halts_missing": int(halts["missing_halt"][0]),
        "halts_card_missing": int(halts["missing_card"][0]),
        "loopback_ms": _pcts(halts["loopback"]),
        "ingest_msgs_per_s": ingest,
        "ingest_steps": steps,
        "phase_health": {
            "loaded": {k: loaded[k] for k in _HEALTH},
            "load": {k: loaded_hog[k] for k in _HEALTH},
        },
        "card": {
            "watchdog_trips": card.watchdog_trips,
            "late_steps": card.late_steps,
            "max_step_gap_ms": round(card.max_step_gap_s * 1000.0, 2),
            "steps": card.steps,
        },
        "daemon_exit_codes": dict(run.exit_codes),
        "daemon_log_events": log_events,
        "live_parts_s": {
            name: round(marks[k + 1][1] - t, 1) for k, (name, t) in enumerate(marks[:-1])
        },
    }


def _halt_samples(
    samples: list[dict[str, Any]], detail: dict[str, list[float]]
) -> list[dict[str, float | None]]:
    """Every Halt: its latency, the soft and loop parts (recording), the card's figure."""
    parts = {
        stamp: (soft, loop)
        for stamp, soft, loop in zip(
            detail["halt_stamps"], detail["halt_soft"], detail["halt_loop"], strict=True
        )
    }

    def r(value: float | None) -> float | None:
        return None if value is None else round(value, 3)

    out = []
    for sample in samples:
        soft, loop = parts.get(sample["stamp"], (None, None))
        out.append(
            {
                "ms": r(sample["ms"]),
                "soft_ms": r(soft),
                "loop_ms": r(loop),
                "card_ms": r(sample["card_ms"]),
            }
        )
    return out


_HEALTH = (
    "cpu_percent",
    "steal_ms",
    "uptime_s",
    "ticks_processed",
    "sends_dropped",
    "faults",
    "soft_timeouts",
    "status_retries",
    "card_watchdog_trips",
    "card_late_steps",
)
LOG_EVENTS = {
    "soft_stalls": "heard nothing from this side",
    "send_queue_full": "send queue full",
    "records_dropped": "this side fell behind",
    "faults": "FAULT",
}
"""Daemon log lines counted in ``daemon_log_events`` (evidence of stalls, per daemon)."""


def _log_events(run: _Run) -> dict[str, dict[str, int]]:
    """For each daemon of the run, how many log lines of each LOG_EVENTS kind it wrote."""
    found: dict[str, dict[str, int]] = {}
    for proc in run.procs.started:
        if not proc.name.startswith("racbotd-"):
            continue
        text = proc.tail(10_000_000)
        counts = {key: text.count(needle) for key, needle in LOG_EVENTS.items()}
        found[proc.name] = {k: v for k, v in counts.items() if v}
    return found


def _floor_summary(figures: dict[str, Any]) -> dict[str, Any]:
    keep = ("p50", "p99", "max", "overruns", "ticks", "policy", "steal_ms")
    return {k: figures[k] for k in keep if k in figures}


def measure_live(
    quick: bool = False,
    *,
    phase_s: float | None = None,
    halts: int | None = None,
    step_s: float | None = None,
    rates: Sequence[int] | None = None,
    cpu_s: float | None = None,
    extra_starts: int | None = None,
    progress: Any = None,
) -> dict[str, object]:
    """Measure the live-daemon figures (module docstring); RuntimeError when a piece fails.

    ``quick``: 8 s phases, 10 s of CPU, 15 Halts, three 2 s ingest steps, 5 starts (about
    75 s in all); otherwise 30 s phases and CPU, 40 Halts, five 5 s steps, 7 starts. The
    keyword arguments override the plan (tests use short ones); ``progress`` gets a line
    per part.
    """
    if not sys.platform.startswith("linux"):
        raise RuntimeError("the live benchmark needs Linux (timerfd, /proc, AF_UNIX)")
    from racbotd.eventloop import loop_factory

    plan = _plan(quick, phase_s, halts, step_s, rates, cpu_s, extra_starts)
    say = progress or (lambda _text: None)
    factory, _name = loop_factory()
    try:
        with asyncio.Runner(loop_factory=factory) as runner:
            return runner.run(_measure(plan, say))
    except (OSError, ProtocolError) as exc:
        raise RuntimeError(f"live benchmark failed: {type(exc).__name__}: {exc}") from exc


if __name__ == "__main__":
    print(json.dumps(measure_live(quick="--quick" in sys.argv)))
