"""Shared pieces of the reliability tests: a well-behaved commander that records
every command it sends and checks each got exactly one answer, in order; raw peers that
misbehave byte by byte; and the motor-safety checks at the simulated card's outputs.

Everything runs against the real :class:`~racbotd.daemon.service.Daemon` of
``tests/daemon/harness.py`` (sim backend, real sockets on 127.0.0.1 and a Unix socket).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import protocol
from protocol import Session
from racbotd.daemon.streams import StreamMessages
from racbotd.stats import percentiles
from tests.daemon.harness import WAIT_S, ScriptedBrain, Stack, wait_until

REST_SPEED_MPS = 0.02
"""True speed below which the robot counts as at rest (the live demo's bound)."""
REST_TURN_RADPS = 0.05
REST_WITHIN_S = 4.0
"""A Halt must bring the robot to rest this soon (the demo measures 0.25-0.4 s)."""
STREAM_SPEED_MPS = 0.2
"""The well-behaved commander drives along +x at this speed."""

ANSWERS = (protocol.Ack, protocol.Error, protocol.Status)


# --- the well-behaved commander ---------------------------------------------------------------


class Channel:
    """Where a commander sends and what it received: the scripted brain or a control client."""

    def __init__(self, send: Callable[[protocol.Message], int], received: list[Any]) -> None:
        self._send = send
        self.received = received

    def send(self, message: protocol.Message) -> int:
        """Send ``message`` with this connection's next seq; returns the seq."""
        return self._send(message)

    def answers(self, seqs: Iterable[int], since: int = 0) -> list[int]:
        """``in_reply_to`` of the answers (Ack, Error, Status) to ``seqs``, in arrival order."""
        wanted = set(seqs)
        return [
            m.in_reply_to
            for m in self.received[since:]
            if isinstance(m, ANSWERS) and m.in_reply_to in wanted
        ]

    def answer_to(self, seq: int, since: int = 0) -> Any:
        for m in self.received[since:]:
            if isinstance(m, ANSWERS) and m.in_reply_to == seq:
                return m
        return None


def brain_channel(brain: ScriptedBrain) -> Channel:
    """The scripted brain as a channel (its session numbers the messages)."""

    def send(message: protocol.Message) -> int:
        seq = brain.session.next_seq()
        brain.send(message.model_copy(update={"seq": seq}))
        return seq

    return Channel(send, brain.received)


@dataclass
class Commander:
    """Streams setVelocity (and a StatusRequest now and then) at ``rate_hz``, records seqs.

    ``finish`` stops the stream, sends a Halt, waits for an answer to every command and
    returns them; ``sent`` lists every seq in sending order.
    """

    channel: Channel
    rate_hz: float = 50.0
    status_every: int = 10
    sent: list[int] = field(default_factory=list)
    start_index: int = 0
    _task: asyncio.Task[None] | None = None

    def start(self) -> Commander:
        self.start_index = len(self.channel.received)
        self._task = asyncio.create_task(self._run())
        return self

    async def _run(self) -> None:
        period_s = 1.0 / self.rate_hz
        next_s = time.monotonic()
        k = 0
        while True:
            k += 1
            if k % self.status_every == 0:
                message: protocol.Message = protocol.StatusRequest(seq=0)
            else:
                message = protocol.SetVelocity(
                    seq=0, stamp_s=time.monotonic(), angle_rad=0.0, speed_mps=STREAM_SPEED_MPS
                )
            self.sent.append(self.channel.send(message))
            next_s += period_s
            await asyncio.sleep(max(0.0, next_s - time.monotonic()))

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    async def finish(self, timeout_s: float = WAIT_S) -> list[Any]:
        """Stop streaming, Halt, wait until every command is answered; check the order."""
        await self.stop()
        halt = self.channel.send(protocol.Halt(seq=0, stamp_s=time.monotonic()))
        self.sent.append(halt)
        try:
            await wait_until(
                lambda: len(self.channel.answers(self.sent, self.start_index)) >= len(self.sent),
                timeout_s,
            )
        except TimeoutError:
            got = set(self.channel.answers(self.sent, self.start_index))
            missing = [s for s in self.sent if s not in got]
            raise AssertionError(
                f"{len(missing)} of {len(self.sent)} commands unanswered: {missing[:10]}"
            ) from None
        assert_answered_in_order(self.channel, self.sent, self.start_index)
        answers = [self.channel.answer_to(s, self.start_index) for s in self.sent]
        halt_answer = answers[-1]
        assert isinstance(halt_answer, protocol.Ack), halt_answer
        return answers


def assert_answered_in_order(channel: Channel, sent: list[int], since: int = 0) -> None:
    """Each seq in ``sent`` got exactly one answer, and the answers came in sending order."""
    answered = channel.answers(sent, since)
    if answered != sent:
        mismatch = next(
            (i for i, (a, b) in enumerate(zip(answered, sent, strict=False)) if a != b),
            min(len(answered), len(sent)),
        )
        raise AssertionError(
            f"{len(answered)} answers for {len(sent)} commands; first difference at index "
            f"{mismatch}: answered {answered[mismatch : mismatch + 5]}, "
            f"sent {sent[mismatch : mismatch + 5]}"
        )


async def ready_brain(stack: Stack) -> ScriptedBrain:
    """The scripted brain, connected, with the daemon localised."""
    brain = stack.scripted
    assert brain is not None
    await asyncio.wait_for(brain.connected.wait(), WAIT_S)
    await wait_until(lambda: stack.core.localised)
    return brain


# --- motor safety -------------------------------------------------------------------------------


def pwm_outputs(stack: Stack) -> list[tuple[float, bool]]:
    """(duty, bridge enabled) of both motor channels at the simulated card's outputs (its
    information page: what the bridges saw at its last step)."""
    info = stack.truth()
    return [
        (info.duty_left, bool(info.bridges_enabled & 1)),
        (info.duty_right, bool(info.bridges_enabled & 2)),
    ]


def pwm_cut(stack: Stack) -> bool:
    """No drive at the card's outputs: every duty zero or its bridge disabled."""
    return all(duty == 0.0 or not enabled for duty, enabled in pwm_outputs(stack))


def at_rest(stack: Stack) -> bool:
    state = stack.truth()
    return abs(state.v_mps) < REST_SPEED_MPS and abs(state.w_radps) < REST_TURN_RADPS


async def assert_comes_to_rest(stack: Stack, within_s: float = REST_WITHIN_S) -> None:
    """The true robot comes to rest (after a Halt) and stays so for a moment."""
    try:
        await wait_until(lambda: at_rest(stack), within_s)
        await asyncio.sleep(0.2)
    except TimeoutError:
        pass
    state = stack.truth()
    assert at_rest(stack), f"not at rest {within_s:g} s after the Halt: {state}"


# --- raw peers ------------------------------------------------------------------------------


class RawPeer:
    """One raw connection to the daemon (control socket): bytes out, messages in."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader = reader
        self.writer = writer
        self.messages = StreamMessages(reader)
        self.session = Session("control", 0, accept_roles=("robot",))
        self.received: list[protocol.Message] = []

    @classmethod
    async def control(cls, path: str, *, hello: bool = True) -> RawPeer:
        """Connect to the control socket; ``hello``: exchange Hellos first."""
        async with asyncio.timeout(WAIT_S):
            reader, writer = await asyncio.open_unix_connection(path)
        peer = cls(reader, writer)
        if hello:
            peer.write(protocol.encode_frame(peer.session.hello()))
            first = await peer.next()
            assert isinstance(first, protocol.Hello), first
        return peer

    def write(self, data: bytes) -> None:
        self.writer.write(data)

    def send(self, message: protocol.Message) -> int:
        seq = self.session.next_seq()
        self.write(protocol.encode_frame(message.model_copy(update={"seq": seq})))
        return seq

    async def next(self, timeout_s: float = WAIT_S) -> protocol.Message | None:
        """The next message that is not Telemetry; None when the daemon closed."""
        async with asyncio.timeout(timeout_s):
            while True:
                try:
                    message = await self.messages.next()
                except (ConnectionError, protocol.ProtocolError):
                    return None
                if message is None or not isinstance(message, protocol.Telemetry):
                    if message is not None:
                        self.received.append(message)
                    return message

    async def until_closed(self, timeout_s: float = WAIT_S) -> list[protocol.Message]:
        """Every non-Telemetry message until the daemon closes the connection."""
        out: list[protocol.Message] = []
        async with asyncio.timeout(timeout_s):
            while (message := await self.next(timeout_s)) is not None:
                out.append(message)
        return out

    async def reply(self, seq: int, timeout_s: float = WAIT_S) -> protocol.Message:
        async with asyncio.timeout(timeout_s):
            while True:
                message = await self.next(timeout_s)
                assert message is not None, f"closed before answering seq {seq}"
                if getattr(message, "in_reply_to", None) == seq:
                    return message

    async def close(self) -> None:
        self.writer.close()
        with contextlib.suppress(OSError, TimeoutError):
            async with asyncio.timeout(2.0):
                await self.writer.wait_closed()


async def status_of(channel_peer: RawPeer) -> protocol.Status:
    """One StatusRequest on a raw control connection."""
    seq = channel_peer.send(protocol.StatusRequest(seq=0))
    reply = await channel_peer.reply(seq)
    assert isinstance(reply, protocol.Status), reply
    return reply


def frame(payload: bytes) -> bytes:
    """A length prefix and ``payload``."""
    return len(payload).to_bytes(4, "big") + payload


# --- loop timing --------------------------------------------------------------------------------


LONG_GAP_S = 0.005
"""A wake-up this long after the previous one is a stall (five 1 kHz periods)."""


WITNESS_CODE = """
import sys, time
end = time.monotonic() + float(sys.argv[1])
last = time.monotonic()
worst = 0.0
while (now := time.monotonic()) < end:
    worst = max(worst, now - last)
    last = now
    time.sleep(0.001)
print(worst * 1e3)
"""
"""``python -c WITNESS_CODE DURATION_S``: a bare 1 ms sleep loop in its own process, printing
its longest gap [ms]. This VM is sometimes stopped as a whole for ~100 ms (DAEMON.md, Soak:
gaps on a 100 ms grid, likely the host's CPU throttling); the witness sees such a stall
too, a daemon busy decoding a burst does not make it."""


@dataclass
class LoopPhase:
    """The control loop over one phase of a test: ticks delivered, ticks missed, start
    jitter, and stalls (gaps between consecutive wake-ups)."""

    ticks: int
    overruns: int
    p50_us: float
    p99_us: float
    max_gap_ms: float
    long_gaps: int
    """Gaps above LONG_GAP_S."""
    machine_stall_ms: float = 0.0
    """The longest gap the witness process saw meanwhile: the whole machine's stall."""

    @property
    def missed_fraction(self) -> float:
        return self.overruns / max(self.ticks + self.overruns, 1)


async def loop_phase(stack: Stack, duration_s: float) -> LoopPhase:
    """Watch the daemon's control loop for ``duration_s``: its statistics (kept by the soft
    side from the tick records), this phase only, and a witness process's longest gap over
    the same time (``machine_stall_ms``)."""
    stats = stack.daemon.stats
    witness = await asyncio.create_subprocess_exec(
        sys.executable, "-c", WITNESS_CODE, f"{duration_s:g}", stdout=asyncio.subprocess.PIPE
    )
    ticks, overruns = stats.ticks, stats.overruns
    try:
        async with asyncio.timeout(duration_s + 30.0):
            out, _ = await witness.communicate()
    finally:
        if witness.returncode is None:
            witness.kill()
            await witness.wait()
    machine_stall_ms = float(out.decode().strip() or 0.0)
    n = min(stats.ticks - ticks, stats.capacity)
    jitter = stats.jitter_us()[-n:]
    woke = stats._ordered(stats._woke_s)[-n:]  # wake-up times: the stats' own ring
    gaps = np.diff(woke)
    p50, p99 = percentiles(jitter, (50.0, 99.0))
    return LoopPhase(
        n,
        stats.overruns - overruns,
        p50,
        p99,
        float(gaps.max() * 1e3),
        int((gaps > LONG_GAP_S).sum()),
        machine_stall_ms,
    )


def assert_loop_kept(quiet: LoopPhase, loaded: LoopPhase) -> None:
    """Loop timing under a fault within generous bounds of the same stack's quiet phase
    (this 2-core machine is shared: a quiet phase alone misses 1-30 % of its ticks):

    - no stall: the longest gap between two ticks at most twice the quiet one, or 50 ms
      (the harness's card watchdog is 65 ms; a daemon that decodes a whole burst of
      frames before the next tick stalled 30-300 ms here), unless the whole machine
      stalled as long meanwhile (the witness process, within 10 ms);
    - start jitter p99 at most 4x the quiet one, or +2 ms;
    - missed ticks at most 25 points above the quiet phase (the hostile process and the
      daemon's work for it share the two CPUs with the loop).
    """
    assert loaded.ticks > 0.5 * quiet.ticks, (quiet, loaded)
    bound_ms = max(2.0 * quiet.max_gap_ms, 50.0, loaded.machine_stall_ms + 10.0)
    assert loaded.max_gap_ms <= bound_ms, (quiet, loaded)
    assert loaded.p99_us <= max(4.0 * quiet.p99_us, quiet.p99_us + 2000.0), (quiet, loaded)
    assert loaded.missed_fraction <= quiet.missed_fraction + 0.25, (quiet, loaded)


# --- a hostile peer in its own process --------------------------------------------------------

FLOOD_SCRIPT = Path(__file__).with_name("_flood.py")


class Flood:
    """``_flood.py`` as a child process: JSON lines out, commands in; always killed at the end."""

    def __init__(self, process: asyncio.subprocess.Process) -> None:
        self.process = process

    @classmethod
    async def start(cls, *args: str) -> Flood:
        process = await asyncio.create_subprocess_exec(
            sys.executable,
            str(FLOOD_SCRIPT),
            *args,
            stdin=asyncio.subprocess.PIPE,
            stdout=asyncio.subprocess.PIPE,
        )
        return cls(process)

    async def line(self, timeout_s: float = WAIT_S) -> dict[str, Any]:
        """The next JSON line it prints."""
        assert self.process.stdout is not None
        async with asyncio.timeout(timeout_s):
            raw = await self.process.stdout.readline()
        assert raw, f"the flood process ended (exit {self.process.returncode})"
        return json.loads(raw)

    async def until(self, key: str, timeout_s: float = WAIT_S) -> dict[str, Any]:
        """Lines until one has ``key``; returns it."""
        async with asyncio.timeout(timeout_s):
            while key not in (line := await self.line(timeout_s)):
                pass
        return line

    def tell(self, command: str) -> None:
        assert self.process.stdin is not None
        self.process.stdin.write(command.encode() + b"\n")

    async def stop(self) -> None:
        """End its stdin, give it a moment, then kill it (by its own pid)."""
        process = self.process
        if process.stdin is not None and not process.stdin.is_closing():
            process.stdin.close()
        try:
            async with asyncio.timeout(3.0):
                await process.wait()
        except TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                process.kill()
            async with asyncio.timeout(WAIT_S):
                await process.wait()


def assert_no_fault(stack: Stack, caplog: pytest.LogCaptureFixture) -> None:
    """No fault, except at most one trip of the card's watchdog: on this shared 2-core
    machine a whole process is now and then stalled for longer than the harness's 65 ms
    watchdog (a stall the tests did cause is caught by their loop checks). Any other
    fault (an exception in the tick, a card access failing) fails the test."""
    faults = [r.getMessage() for r in caplog.records if r.getMessage().startswith("FAULT")]
    other = [f for f in faults if "watchdog tripped" not in f]
    assert not other, other
    assert stack.core.counters.faults <= 1 and len(faults) <= 1, faults
    if faults:
        print(f"\n(tolerated, a stall of the machine: {faults[0]})")
