"""The flight recorder, sans-IO: records packed into memory chunks at a few microseconds each.

:class:`FlightRecorder` is what the daemon's soft side calls (:mod:`racbotd.daemon.service`)
for everything that crosses :class:`~racbotd.daemon.core.SoftCore`'s boundary: each tick
record and event of the control loop, each message sent to it, each command and its
answer, each camera frame. Each call packs one msgpack record into a buffer (~1-2 us for a
tick); a full buffer becomes a chunk handed to ``sink`` (the
:class:`~racbotd.flight.writer.RecordingWriter`'s non-blocking ``submit``, or a list in
tests and offline runs). Nothing here touches a file or a clock.

Files: when the current file's records have grown past ``max_file_bytes`` (or the sink
asked for a new one after dropping data), the shell asks the control loop for a snapshot of
its state; with it and the soft core's own, :meth:`FlightRecorder.begin_file` opens the
next file (a header, the ``S`` record, and as ``P`` records the plans, corrections and
kicks sent since the snapshot was asked for), so every file replays on its own
(:mod:`racbotd.flight.replay`). Every chunk
after a file's first starts with an ``N`` record numbering it: a chunk the writer dropped
is a hole the replay sees.

:func:`record_lockstep` records a :class:`sim.lockstep.Lockstep` run the same way (both
cores in one process, simulated time).
"""

from __future__ import annotations

import math
import os
import secrets
from collections.abc import Callable
from typing import Any

import msgpack

from racbotd import __version__
from racbotd.flight.format import FORMAT_NAME, FORMAT_VERSION
from racbotd.realtime.records import TickRecord

__all__ = ["Chunk", "FlightRecorder", "LockstepTap", "record_lockstep", "write_chunks"]

Chunk = tuple[int, bytes]
"""(file index, bytes): the bytes belong to that file; a new index starts a new file."""

DEFAULT_CHUNK_BYTES = 64 << 10
"""Bytes gathered before a chunk goes to the sink (~0.2 s of ticks at 1 kHz)."""
_PAYLOADS = frozenset({"plan", "correction", "kick"})
"""Messages carried into the next file (``P`` records) when sent after the snapshot request."""
_PACKED_COMMAND_BYTES = 64
_PACKED_WAYPOINT_BYTES = 40
"""About what a command record and each of its waypoints pack to [bytes]."""
MAX_CARRIED = 1024
"""Messages kept for the next file's ``P`` records (the snapshot's answer takes a few ms)."""


class FlightRecorder:
    """Packs records; see the module docstring.

    Args:
        config: the validated configuration as JSON-compatible values (the header carries
            it: a replay rebuilds the daemon from it).
        robot_id: the recorded robot.
        max_file_bytes: a new file is due past this size.
        sink: receives each chunk; None keeps them in :attr:`chunks`.
        created_unix_s: wall-clock time stamp for the headers (the shell's to read).
    """

    def __init__(
        self,
        config: dict[str, Any],
        robot_id: int,
        max_file_bytes: int,
        sink: Callable[[Chunk], None] | None = None,
        created_unix_s: float = 0.0,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
    ) -> None:
        self.run_id = secrets.token_hex(6)
        self.file_index = -1
        self.chunks: list[Chunk] = []
        self.created_unix_s = created_unix_s
        self._config = config
        self._robot_id = robot_id
        self._max_file_bytes = max_file_bytes
        self._chunk_bytes = chunk_bytes
        self._sink = sink if sink is not None else self.chunks.append
        self._pack = msgpack.Packer(use_bin_type=True).pack
        # Packed records, or callables that pack one (a command's message is packed when the
        # chunk is handed over, not in the callback that executes it: a 256-waypoint
        # setTrajectory costs ~0.5 ms to dump, and a Halt may be right behind it).
        self._buf: list[bytes | Callable[[], bytes]] = []
        self._buf_bytes = 0
        self._file_bytes = 0
        self._chunk = 0  # number of the chunk being filled, in the current file
        self._opening = False
        # Plans, corrections and kicks sent since the snapshot was asked for (from the start
        # for the first file): the control loop may take them after its snapshot.
        self._carried: list[list[Any]] = []
        self._last_tick: TickRecord | None = None
        self.rotation_due = True  # the first file is due at the first tick boundary

    # --- files -------------------------------------------------------------------------------
    def begin_file(self, time_s: float, snapshot: dict[str, Any]) -> None:
        """Start a new file: what is buffered goes to the previous one (records before the
        first file are dropped: the snapshot holds their effect), then the header, the
        cores' ``snapshot`` (``{"hard": ..., "soft": ...}``) at ``time_s`` and the plans,
        corrections and kicks sent since the snapshot was asked for (``P``: the control
        loop may take them after its snapshot) open the next one."""
        self.flush()
        self.file_index += 1
        header = {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "racbotd_version": __version__,
            "robot_id": self._robot_id,
            "run_id": self.run_id,
            "file_index": self.file_index,
            "created_unix_s": self.created_unix_s,
            "config": self._config,
        }
        self._opening = True
        self._append(self._pack(header))
        self._append(self._pack(("S", time_s, snapshot)))
        for message in self._carried:
            self._append(self._pack(("P", *message)))
        self._carried = []
        last = self._last_tick
        if last is not None and last.inputs.time_s > time_s:
            # The control loop ticked once between its snapshot and sending it (both in one
            # pass of its loop): that tick is the previous file's last, and this file's
            # first for the control loop's replay.
            self._append(self._pack(("R", *last.timing, *last.inputs, *last.output)))
        self.flush()
        self._opening = False
        self._chunk = 1
        # The bound counts records: a file is its snapshot plus max_file_bytes.
        self._file_bytes = 0
        self.rotation_due = False

    def set_sink(self, sink: Callable[[Chunk], None]) -> None:
        """Send the chunks to ``sink`` from now on (the writer, once it exists)."""
        self._sink = sink

    def request_rotation(self) -> None:
        """Start a new file at the next tick boundary (the writer dropped data: the current
        file has a gap and would not replay)."""
        self.rotation_due = True

    def flush(self) -> None:
        """Hand what is buffered to the sink as one chunk."""
        if self._buf and self.file_index >= 0:
            data = b"".join(part if isinstance(part, bytes) else part() for part in self._buf)
            self._sink((self.file_index, data))
            if not self._opening:
                self._chunk += 1
        self._buf.clear()
        self._buf_bytes = 0

    def _append(self, data: bytes | Callable[[], bytes], size_bytes: int = 0) -> None:
        """A packed record (or a callable packing it when the chunk is flushed, counted as
        ``size_bytes``)."""
        buf = self._buf
        if not buf and not self._opening and self.file_index >= 0:
            marker = self._pack(("N", self._chunk))
            buf.append(marker)
            self._buf_bytes += len(marker)
            self._file_bytes += len(marker)
        size = len(data) if isinstance(data, bytes) else size_bytes
        buf.append(data)
        self._buf_bytes += size
        self._file_bytes += size
        if self._buf_bytes >= self._chunk_bytes:
            self.flush()
        if self._file_bytes >= self._max_file_bytes:
            self.rotation_due = True

    def rotation_requested(self) -> None:
        """The shell asked the control loop for the snapshot that opens the next file (so it
        is not asked again while the answer is on its way). What was sent before the request
        reaches the control loop before it: its snapshot holds it."""
        self.rotation_due = False
        self._carried = []

    # --- records -------------------------------------------------------------------------------
    def tick(self, record: TickRecord) -> None:
        """One control tick as the control loop published it: timing, inputs, outputs."""
        timing, inputs, out = record
        self._append(self._pack(("T", *timing, *inputs, *out)))
        self._last_tick = record

    def event(self, event: list[Any]) -> None:
        """An event of the control loop (``[name, time_s, ...]``), a snapshot's excepted
        (it opens a file)."""
        if event[0] != "snapshot":
            self._append(self._pack(("H", *event)))

    def sent(self, message: list[Any], delivered: bool) -> None:
        """A message this side sent to the control loop (``delivered`` False: dropped)."""
        name = message[0]
        if name != "alive":
            self._append(self._pack(("M", delivered, *message)))
            if name in _PAYLOADS and delivered and len(self._carried) < MAX_CARRIED:
                self._carried.append(message)

    def execute(self, time_s: float, source: str, message: Any, may_release_halt: bool) -> None:
        """A command handed to the soft core now (its answer follows in a ``C`` record,
        later when it is a trajectory compiled in slices)."""
        pack = self._pack

        def packed() -> bytes:
            wire = message.model_dump(exclude_none=True)
            return pack(("X", time_s, source, wire, may_release_halt))

        # Counted at an estimate of its packed size (the chunk's size is only a flush hint).
        waypoints = getattr(message, "waypoints", None)
        self._append(packed, _PACKED_COMMAND_BYTES + _PACKED_WAYPOINT_BYTES * len(waypoints or ()))

    def command(self, time_s: float, source: str, message: Any, result: Any) -> None:
        """One command and its answer (``result``: Accepted, KickPulse or Refused)."""
        code = getattr(result, "code", None) if type(result).__name__ == "Refused" else None
        self._append(
            self._pack(
                (
                    "C",
                    time_s,
                    source,
                    message.model_dump(exclude_none=True),
                    "refused" if code is not None else "ack",
                    code,
                )
            )
        )

    def vision(self, receive_s: float, frame: dict[str, Any]) -> None:
        """One camera frame as received (the shell passes the fields replay needs)."""
        self._append(self._pack(("V", receive_s, frame)))

    def fused(self, time_s: float, sample: tuple[float, float, float, float]) -> None:
        """A camera pose handed to ``SoftCore.fuse`` directly (capture time, x, y, h)."""
        self._append(self._pack(("U", time_s, *sample)))

    def truth(self, time_s: float, x_m: float, y_m: float, h_rad: float) -> None:
        """The simulated robot's true pose."""
        self._append(self._pack(("G", time_s, x_m, y_m, h_rad)))


# --- lock-step runs ---------------------------------------------------------------------------
class LockstepTap:
    """Records a :class:`sim.lockstep.Lockstep` run as the daemon's shell would: see
    :func:`record_lockstep`. :attr:`recorder` holds the chunks (or sends them to its sink)."""

    def __init__(self, sim: Any, recorder: FlightRecorder) -> None:
        self.sim = sim
        self.recorder = recorder
        self._jobs: dict[int, tuple[Any, str]] = {}  # id(PlanJob) -> (message, source)
        self._in_frame = False
        rate = float(sim.config.recorder.truth_rate_hz)
        self._truth_period_s = 1.0 / rate if rate > 0.0 else math.inf
        self._truth_due_s = 0.0

    def begin_file(self) -> None:
        """Open a new file now, between two ticks, with both cores' state."""
        sim = self.sim
        self.recorder.rotation_requested()  # the snapshot is taken now: nothing in flight
        self.recorder.begin_file(sim.time_s, {"hard": sim.hard.state(), "soft": sim.soft.state()})

    def save(self, directory: str) -> list[str]:
        """Write the chunks kept so far as files in ``directory`` (see :func:`write_chunks`)."""
        self.recorder.flush()
        return write_chunks(self.recorder.chunks, directory, self.recorder.run_id)

    # --- the cores' entry points, wrapped -----------------------------------------------------
    def _install(self) -> None:
        sim, rec = self.sim, self.recorder
        hard, soft = sim.hard, sim.soft
        handle, on_event, on_tick = hard.handle, soft.on_event, soft.on_tick
        command, finish = soft.command, soft.finish
        vision_frame, fuse = soft.vision_frame, soft.fuse

        def handle_(message: list[Any], now_s: float) -> bool:
            rec.sent(message, True)
            return handle(message, now_s)

        def on_event_(event: list[Any]) -> None:
            rec.event(event)
            on_event(event)

        def on_tick_(record: TickRecord) -> None:
            on_tick(record)
            rec.tick(record)
            now = record.inputs.time_s
            if now >= self._truth_due_s:
                self._truth_due_s = now + self._truth_period_s
                truth = sim.robot.state
                rec.truth(now, truth.x_m, truth.y_m, truth.h_rad)
            if rec.rotation_due:
                self.begin_file()

        def command_(message: Any, source: str, now_s: float, may_release_halt: bool = True) -> Any:
            rec.execute(now_s, source, message, may_release_halt)
            result = command(message, source, now_s, may_release_halt)
            if type(result).__name__ == "PlanJob":
                self._jobs[id(result)] = (message, source)
            else:
                rec.command(now_s, source, message, result)
            return result

        def finish_(job: Any) -> Any:
            result = finish(job)
            message, source = self._jobs.pop(id(job))
            rec.command(sim.time_s, source, message, result)
            return result

        def vision_frame_(frame: Any, receive_s: float) -> None:
            rec.vision(receive_s, soft.frame_record(frame))
            self._in_frame = True
            try:
                vision_frame(frame, receive_s)
            finally:
                self._in_frame = False

        def fuse_(sample: Any) -> None:
            if not self._in_frame:
                rec.fused(sim.time_s, tuple(sample))
            fuse(sample)

        hard.handle = handle_
        soft.on_event, soft.on_tick = on_event_, on_tick_
        soft.command, soft.finish = command_, finish_
        soft.vision_frame, soft.fuse = vision_frame_, fuse_


def record_lockstep(
    sim: Any,
    max_file_bytes: int = 1 << 40,
    sink: Callable[[Chunk], None] | None = None,
) -> LockstepTap:
    """Record a lock-step run (:class:`sim.lockstep.Lockstep`) from now on, between two
    ticks (right after it is built: from the start): the first file opens at once, with
    both cores' state; every tick record, control-loop event, message delivered to the hard
    core, command and answer, camera frame and fused camera pose is recorded as the
    daemon's shell records it (the true pose too, at ``recorder.truth_rate_hz``), and a new
    file opens at the tick boundary after ``max_file_bytes``.

    The cores' entry points are wrapped on these two instances (nothing else changes: the
    same calls in the same order). Not replayable: a run whose hard core tracks a reference
    source instead of plans (``Lockstep(reference=...)``). ``SoftCore.superseded`` is not
    wrapped (the lock-step runner never queues commands).
    """
    config = sim.config
    recorder = FlightRecorder(
        config.model_dump(mode="json"), config.robot.id, max_file_bytes, sink=sink
    )
    tap = LockstepTap(sim, recorder)
    tap._install()
    tap.begin_file()
    return tap


def write_chunks(chunks: list[Chunk], directory: str, run_id: str = "run") -> list[str]:
    """Chunks as the writer lays them out: one file per index in ``directory`` (created),
    named as the daemon's (``racbotd-...-<run>-<index>.rec``); returns their paths."""
    from racbotd.flight.format import FILE_SUFFIX

    os.makedirs(directory, exist_ok=True)
    paths: dict[int, str] = {}
    for index, data in chunks:
        path = paths.get(index)
        if path is None:
            name = f"racbotd-lockstep-{run_id}-{index:04d}{FILE_SUFFIX}"
            path = paths[index] = os.path.join(directory, name)
            with open(path, "wb"):
                pass
        with open(path, "ab") as handle:
            handle.write(data)
    return [paths[i] for i in sorted(paths)]
