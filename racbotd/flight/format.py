"""The flight recording's file format: a msgpack stream of one header and many records.

A recording is one or more files of one daemon run (the recorder rotates them by size, see
:mod:`racbotd.flight.recorder`). Each file is a concatenation of msgpack objects:

1. a **header** map: ``format`` (= :data:`FORMAT_NAME`), ``format_version`` (=
   :data:`FORMAT_VERSION`), ``racbotd_version``, ``robot_id``, ``run_id`` (hex, same for
   every file of a run), ``file_index`` (0, 1, ...), ``created_unix_s`` and ``config`` (the
   validated configuration as JSON-compatible values: what a replay rebuilds both cores
   from);
2. **records**, each an array whose first element is a one-letter kind. They are in the
   order the soft side (the daemon's asyncio process) saw them: a replay walks them in
   file order.

=====  ===========================================================================
kind   fields after the kind
=====  ===========================================================================
``S``  t_s, ``{"hard": HardCore.state(), "soft": SoftCore.state()}``: both cores'
       explicit state (plain values, arrays as ``[shape, bytes]``, no pickle); the
       second object of every file: a replay starts there
``P``  name, fields: a ``plan``, ``correction`` or ``kick`` sent to the control loop
       after the snapshot was asked for and before this file began (it may take them
       after its snapshot): payloads for the hard side's replay; not compared
``R``  the fields of a ``T``: the previous file's last tick, when the control loop ran it
       after taking the snapshot (in the same pass of its loop): replayed by the hard
       side only (the soft side's state already has it)
``N``  chunk: the number of the write chunk this record starts (1, 2, ...; the chunk
       holding the header is 0): a missing number is a hole (the writer dropped data)
``T``  the :class:`~racbotd.realtime.records.TickTiming` fields, the
       :class:`~racbotd.realtime.records.TickInputs` fields (:data:`TICK_INPUT_FIELDS`),
       then the 43 :class:`~racbotd.control.StepOutput` fields (:data:`TICK_FIELDS`):
       one control tick as the soft side received it
``H``  name, t_s, fields: an event of the control loop (``racbotd.realtime.records.
       EVENTS``, snapshots excepted: they open files): ``fault`` (reason, failures:
       card access -> text, new), ``fault_cleared`` (plan id, reason, counts latched
       while reconfiguring), ``halt`` (halt id), ``deadman``/``soft_timeout`` (plan id,
       quiet time), ``dropped`` (tick records lost: the hard side's replay pauses until
       the next file) ...
``M``  delivered, name, fields: a message the soft side sent to the control loop
       (``alive`` excepted; ``delivered`` False: the channel was full)
``X``  t_s, source (``brain``/``control``), message (the wire map), may_release_halt:
       a command handed to ``SoftCore.command`` (its answer is a later ``C``: at once,
       or once a long setTrajectory has compiled)
``C``  t_s, source, message, result (``ack``/``refused``), code (refusal code or nil):
       a command's answer (a ``superseded`` one may have no ``X``: it was queued)
``V``  receive_s, frame (this robot's part of the VisionFrame's wire map): a camera
       frame handed to ``SoftCore.vision_frame``
``U``  t_s, capture_s, x_m, y_m, h_rad: a camera pose handed to ``SoftCore.fuse``
       directly (lock-step runs with a camera model; capture time on the local clock)
``G``  t_s, x_m, y_m, h_rad: the true pose (simulated robot only)
=====  ===========================================================================

Times are the daemon's clock (CLOCK_MONOTONIC) [s]. Counts are the raw 32-bit counter
reads. Floats are float64, so a replay can compare bit for bit. Version 1 (a pickled
single-process core) is refused: replay it with the racbotd that wrote it.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from racbotd.control import StepOutput
from racbotd.realtime.records import TickInputs, TickTiming

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "TICK_FIELDS",
    "TICK_INPUT_FIELDS",
    "TICK_OUTPUTS_AT",
    "TICK_RECORD_LENGTH",
    "CommandRecord",
    "Recording",
    "RecordingError",
    "VisionRecord",
    "field_dtype",
    "iter_file",
    "load_recording",
    "observation",
    "read_header",
    "read_start",
    "recording_files",
    "tick_columns",
]

FORMAT_NAME = "racbotd-flight-recording"
FORMAT_VERSION = 2
FILE_SUFFIX = ".rec"
TICK_INPUT_FIELDS = TickTiming._fields + TickInputs._fields
"""The tick record's timing and inputs, in record order (after the kind)."""
TICK_FIELDS = StepOutput._fields
"""The tick record's outputs: :class:`StepOutput`'s fields, in order."""
TICK_OUTPUTS_AT = 1 + len(TICK_INPUT_FIELDS)
"""Index of the first output in a ``T`` record (after the kind, the timing and the inputs)."""
TICK_RECORD_LENGTH = TICK_OUTPUTS_AT + len(TICK_FIELDS)
"""Elements of a ``T`` record, its kind included."""


class RecordingError(ValueError):
    """A file is not a readable flight recording (what and where in the message)."""


@dataclass(frozen=True)
class CommandRecord:
    """One command as the daemon received it, and what it answered."""

    time_s: float
    source: str
    message: dict[str, Any]
    result: str  # "ack" or "refused"
    code: str | None


@dataclass(frozen=True)
class VisionRecord:
    """One camera frame as received; ``pose`` is this robot's observation if it has one."""

    receive_s: float
    frame: dict[str, Any]
    pose: tuple[float, float, float] | None


@dataclass
class Recording:
    """A loaded recording: the header of its first file and its records by kind.

    ``ticks`` maps every name of :data:`TICK_INPUT_FIELDS` and :data:`TICK_FIELDS` (one
    ``time_s``: the tick time, the inputs' and the StepOutput's) to one numpy array with a
    value per tick. ``truth`` is an (n, 4) array of t, x, y, h (empty without a simulated
    robot). ``faults`` are the control loop's ``fault`` events (time, reason), ``errors``
    the same with the card accesses that raised (time, failures, reason), ``events`` every
    event of the control loop as recorded (``[name, time_s, ...]``).
    """

    header: dict[str, Any]
    files: list[str]
    ticks: dict[str, np.ndarray]
    commands: list[CommandRecord] = field(default_factory=list)
    vision: list[VisionRecord] = field(default_factory=list)
    truth: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    faults: list[tuple[float, str]] = field(default_factory=list)
    errors: list[tuple[float, dict[str, str], str]] = field(default_factory=list)
    events: list[list[Any]] = field(default_factory=list)

    @property
    def tick_count(self) -> int:
        """Number of tick records."""
        return len(self.ticks["time_s"])

    @property
    def robot_id(self) -> int:
        """The recorded robot's id."""
        return int(self.header.get("robot_id", 0))


def recording_files(path: str) -> list[str]:
    """The files a path names: a file itself, or a directory's recordings of its newest run
    (in order of ``file_index``)."""
    if not os.path.isdir(path):
        return [path]
    headers: list[tuple[float, int, str, str]] = []
    refused: RecordingError | None = None
    for name in sorted(os.listdir(path)):
        if not name.endswith(FILE_SUFFIX):
            continue
        full = os.path.join(path, name)
        try:
            header = read_header(full)
        except RecordingError as exc:
            refused = refused or exc
            continue
        headers.append(
            (float(header["created_unix_s"]), int(header["file_index"]), header["run_id"], full)
        )
    if not headers:
        if refused is not None and "format version" in str(refused):
            raise refused  # recordings of another format: say so
        raise RecordingError(f"{path}: no flight recording ({FILE_SUFFIX} files) in this directory")
    newest_run = max(headers)[2]
    return [h[3] for h in sorted(headers, key=lambda h: h[1]) if h[2] == newest_run]


def read_header(path: str) -> dict[str, Any]:
    """The header of one recording file; RecordingError if it is not one."""
    for obj in iter_file(path):
        return _check_header(obj, path)
    raise RecordingError(f"{path}: empty file, not a flight recording")


def read_start(path: str) -> tuple[dict[str, Any], float | None]:
    """The header of one recording file and the time of its opening snapshot (None when the
    file holds no snapshot yet); RecordingError if it is not a recording."""
    objects = iter_file(path)
    first = next(objects, None)
    if first is None:
        raise RecordingError(f"{path}: empty file, not a flight recording")
    header = _check_header(first, path)
    snapshot = next(objects, None)
    is_snapshot = isinstance(snapshot, list) and len(snapshot) > 1 and snapshot[0] == "S"
    return header, float(snapshot[1]) if is_snapshot else None


def _check_header(obj: object, path: str) -> dict[str, Any]:
    if not isinstance(obj, dict) or obj.get("format") != FORMAT_NAME:
        raise RecordingError(f"{path}: not a flight recording (no '{FORMAT_NAME}' header)")
    version = obj.get("format_version")
    if version != FORMAT_VERSION:
        why = (
            " (one-process racbotd, pickled snapshots: replay it with the racbotd that wrote "
            f"it, {obj.get('racbotd_version', '?')})"
            if version == 1
            else ""
        )
        raise RecordingError(
            f"{path}: recording format version {version}, this racbotd reads only version "
            f"{FORMAT_VERSION}{why}"
        )
    return obj


def iter_file(path: str) -> Iterator[Any]:
    """The msgpack objects of one file, in order. A truncated last object (the daemon was
    killed mid-write) ends the iteration quietly; corruption before it is a RecordingError."""
    try:
        handle = open(path, "rb")  # noqa: SIM115 (closed below, generator)
    except OSError as exc:
        raise RecordingError(f"{path}: cannot open: {exc.strerror or exc}") from None
    with handle:
        unpacker = msgpack.Unpacker(
            handle, raw=False, strict_map_key=False, max_buffer_size=64 << 20
        )
        try:
            yield from unpacker
        except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError) as exc:
            raise RecordingError(
                f"{path}: corrupt msgpack at byte {unpacker.tell()}: {exc}"
            ) from None


def iter_records(paths: Iterable[str]) -> Iterator[tuple[str, int, dict[str, Any], list[Any]]]:
    """(path, position in the file, header, record) for every record of ``paths`` in order
    (headers checked; the header is position 0)."""
    for path in paths:
        header: dict[str, Any] | None = None
        for position, obj in enumerate(iter_file(path)):
            if header is None:
                header = _check_header(obj, path)
                continue
            if not isinstance(obj, list) or not obj or not isinstance(obj[0], str):
                raise RecordingError(
                    f"{path}: record {position} is not an array with a kind: {obj!r:.80}"
                )
            yield path, position, header, obj
        if header is None:
            raise RecordingError(f"{path}: empty file, not a flight recording")


def load_recording(path: str | list[str]) -> Recording:
    """Load a recording: one file, a list of files of one run, or a directory (newest run)."""
    files = recording_files(path) if isinstance(path, str) else list(path)
    first: dict[str, Any] | None = None
    rows: list[list[Any]] = []
    commands: list[CommandRecord] = []
    vision: list[VisionRecord] = []
    truth: list[list[float]] = []
    faults: list[tuple[float, str]] = []
    errors: list[tuple[float, dict[str, str], str]] = []
    events: list[list[Any]] = []
    robot_id = 0
    for path_, position, header, rec in iter_records(files):
        if first is None:
            first = header
            robot_id = int(header.get("robot_id", 0))
        kind = rec[0]
        if kind == "T":
            if len(rec) != TICK_RECORD_LENGTH:
                raise RecordingError(
                    f"{path_}: record {position}: a tick record of {len(rec)} fields, "
                    f"expected {TICK_RECORD_LENGTH}"
                )
            rows.append(rec)
        elif kind == "H":
            event = rec[1:]
            events.append(event)
            if event[0] == "fault" and len(event) >= 4:
                faults.append((event[1], event[2]))
                errors.append((event[1], event[3], event[2]))
        elif kind == "C":
            commands.append(CommandRecord(rec[1], rec[2], rec[3], rec[4], rec[5]))
        elif kind == "V":
            vision.append(VisionRecord(rec[1], rec[2], observation(rec[2], robot_id)))
        elif kind == "U":
            pose = (float(rec[3]), float(rec[4]), float(rec[5]))
            vision.append(VisionRecord(rec[1], {"capture_time_s": rec[2]}, pose))
        elif kind == "G":
            truth.append(rec[1:5])
    if first is None:
        if files:
            read_header(files[0])  # raises if it is not a recording at all
            raise RecordingError(f"{files[0]}: a header and no records (empty recording)")
        raise RecordingError(f"{path}: no recording files")
    return Recording(
        header=first,
        files=files,
        ticks=tick_columns(rows),
        commands=commands,
        vision=vision,
        truth=np.array(truth, dtype=float).reshape(-1, 4),
        faults=faults,
        errors=errors,
        events=events,
    )


def tick_columns(rows: list[list[Any]] | np.ndarray, first: int = 1) -> dict[str, np.ndarray]:
    """:attr:`Recording.ticks` from tick rows laid out as ``T`` records: from index ``first``
    (1: after the record's kind) :data:`TICK_INPUT_FIELDS`, then :data:`TICK_FIELDS`
    (``time_s`` is taken from the inputs). ``rows`` may also be a 2-D numeric array (a
    lock-step run's ticks, converted at its end), sliced column by column."""
    columns: dict[str, np.ndarray] = {}
    for i, name in enumerate((*TICK_INPUT_FIELDS, *TICK_FIELDS), start=first):
        if name in columns:
            continue  # the output's time_s: the inputs' already
        if isinstance(rows, np.ndarray):
            columns[name] = rows[:, i].astype(field_dtype(name))
        else:
            columns[name] = np.array([r[i] for r in rows], dtype=field_dtype(name))
    return columns


_INTEGERS = frozenset(
    {
        "missed",
        "counts_left",
        "counts_right",
        "status",
        "plan_id",
        "correction_id",
        "kick_id",
        "encoder_glitches",
        "pwm_word_left",
        "pwm_word_right",
        "mode",
    }
)
_BOOLEANS = frozenset(
    {
        "watchdog_tripped",
        "outputs_held",
        "velocity_limited",
        "saturated",
        "adaptation_frozen",
        "fault",
    }
)


def field_dtype(name: str) -> type:
    """The numpy type of a tick field's column: int64, bool or float64."""
    if name in _INTEGERS:
        return np.int64
    if name in _BOOLEANS:
        return np.bool_
    return np.float64


def observation(frame: dict[str, Any], robot_id: int) -> tuple[float, float, float] | None:
    """The pose a camera frame's wire map gives robot ``robot_id`` (None: not seen, or not
    finite)."""
    for obs in frame.get("observations", ()):
        if obs.get("robot_id") == robot_id:
            x, y, h = obs.get("x_m"), obs.get("y_m"), obs.get("heading_rad")
            if all(isinstance(v, float | int) and math.isfinite(v) for v in (x, y, h)):
                return (float(x), float(y), float(h))
    return None
