"""The flight recorder, sans-IO: records packed into memory chunks at a few microseconds each.

:class:`FlightRecorder` is what :class:`~racbotd.daemon.core.RobotCore` calls from its tick,
its command handler and its vision handler. Each call packs one msgpack record into a
buffer (~1-2 us for a tick); a full buffer becomes a chunk handed to ``sink`` (the
:class:`~racbotd.flight.writer.RecordingWriter`'s non-blocking ``submit``, or a list in
tests and offline runs). Nothing here touches a file or a clock.

Files: when the current file's records have grown past ``max_file_bytes`` (or the sink
asked for a new one after dropping data), the core starts a new file at its next tick boundary with
:meth:`FlightRecorder.begin_file`: a header and a snapshot of the core's state, so every
file replays on its own (:mod:`racbotd.flight.replay`).
"""

from __future__ import annotations

import secrets
from collections.abc import Callable
from typing import Any

import msgpack

from racbotd import __version__
from racbotd.control import StepOutput
from racbotd.flight.format import FORMAT_NAME, FORMAT_VERSION

__all__ = ["Chunk", "FlightRecorder"]

Chunk = tuple[int, bytes]
"""(file index, bytes): the bytes belong to that file; a new index starts a new file."""

DEFAULT_CHUNK_BYTES = 64 << 10
"""Bytes gathered before a chunk goes to the sink (~0.2 s of ticks at 1 kHz)."""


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
        self._buf = bytearray()
        self._file_bytes = 0
        self.rotation_due = True  # the first file is due at the first tick boundary

    # --- files -------------------------------------------------------------------------------
    def begin_file(self, time_s: float, snapshot: bytes) -> None:
        """Start a new file: what is buffered goes to the previous one, then the header and
        the core's snapshot at ``time_s`` (a tick boundary) open the next one."""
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
        self._append(self._pack(header))
        self._append(self._pack(("S", time_s, snapshot)))
        self.flush()
        # The bound counts records: a file is its snapshot (~110 kB) plus max_file_bytes.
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
            self._sink((self.file_index, bytes(self._buf)))
        self._buf.clear()

    def _append(self, data: bytes) -> None:
        self._buf += data
        self._file_bytes += len(data)
        if len(self._buf) >= self._chunk_bytes:
            self.flush()
        if self._file_bytes >= self._max_file_bytes:
            self.rotation_due = True

    # --- records -------------------------------------------------------------------------------
    def tick(
        self,
        time_s: float,
        counts_left: int,
        counts_right: int,
        watchdog_tripped: bool,
        outputs_held: bool,
        out: StepOutput,
    ) -> None:
        """One control tick: its inputs, then every field of the step's output."""
        self._append(
            self._pack(
                ("T", time_s, counts_left, counts_right, watchdog_tripped, outputs_held, *out)
            )
        )

    def tick_error(
        self,
        time_s: float,
        failures: dict[str, str],
        message: str,
        counts: tuple[int, int] | None,
    ) -> None:
        """A tick that raised: the card accesses that failed (method -> message), the
        exception's text and the counts latched before it (None: the latch itself failed)."""
        self._append(
            self._pack(("E", time_s, failures, message, None if counts is None else list(counts)))
        )

    def command(
        self,
        time_s: float,
        source: str,
        message: dict[str, Any],
        result: str,
        code: str | None,
        counts: tuple[int, int] | None,
        failures: dict[str, str],
        may_release_halt: bool = True,
    ) -> None:
        """One command and its answer (``counts``: latched while clearing a fault;
        ``failures``: card accesses that raised while executing it; ``may_release_halt``:
        what the shell allowed, see ``RobotCore.command``)."""
        self._append(
            self._pack(
                (
                    "C",
                    time_s,
                    source,
                    message,
                    result,
                    code,
                    None if counts is None else list(counts),
                    failures,
                    may_release_halt,
                )
            )
        )

    def vision(self, receive_s: float, frame: dict[str, Any]) -> None:
        """One camera frame as received (the shell passes the fields replay needs)."""
        self._append(self._pack(("V", receive_s, frame)))

    def fault(self, time_s: float, reason: str, failures: dict[str, str]) -> None:
        """A fault entered from outside a tick (the shell)."""
        self._append(self._pack(("F", time_s, reason, failures)))

    def truth(self, time_s: float, x_m: float, y_m: float, h_rad: float) -> None:
        """The simulated robot's true pose."""
        self._append(self._pack(("G", time_s, x_m, y_m, h_rad)))
