"""The flight recording's file format: a msgpack stream of one header and many records.

A recording is one or more files of one daemon run (the recorder rotates them by size, see
:mod:`racbotd.flight.recorder`). Each file is a concatenation of msgpack objects:

1. a **header** map: ``format`` (= :data:`FORMAT_NAME`), ``format_version``,
   ``racbotd_version``, ``robot_id``, ``run_id`` (hex, same for every file of a run),
   ``file_index`` (0, 1, ...), ``created_unix_s`` and ``config`` (the validated
   configuration as JSON-compatible values: what a replay rebuilds the daemon from);
2. **records**, each an array whose first element is a one-letter kind:

=====  ===========================================================================
kind   fields after the kind
=====  ===========================================================================
``S``  t_s, snapshot: the core's state at a tick boundary (Python pickle, for replay by
       the same racbotd version; first record of every file)
``T``  t_s, counts_left, counts_right, watchdog_tripped, outputs_held, then the 43
       fields of :class:`racbotd.control.StepOutput` in order (:data:`TICK_FIELDS`): one
       control tick, inputs then outputs
``E``  t_s, failures (card accesses that raised: method -> text), message, counts
       (``[left, right]`` or nil): a tick that raised, or a tick of a dead card
``C``  t_s, source (``brain``/``control``), message (the wire map), result
       (``ack``/``refused``), code (refusal code or nil), counts (``[l, r]`` latched while
       clearing a fault, or nil), failures (card accesses that raised: method -> text),
       may_release_halt (bool): one command
``V``  receive_s, frame (the wire map of a VisionFrame): one camera frame, as received
``F``  t_s, reason, failures: a fault entered from outside a tick (the shell)
``G``  t_s, x_m, y_m, h_rad: the true pose (simulated robot only)
=====  ===========================================================================

Times are the daemon's clock (CLOCK_MONOTONIC) [s]. Counts are the raw 32-bit counter
reads. Floats are float64, so a replay can compare bit for bit.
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

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "TICK_FIELDS",
    "TICK_INPUT_FIELDS",
    "TICK_OUTPUTS_AT",
    "CommandRecord",
    "Recording",
    "RecordingError",
    "VisionRecord",
    "iter_file",
    "load_recording",
    "read_header",
    "read_start",
    "recording_files",
    "tick_columns",
]

FORMAT_NAME = "racbotd-flight-recording"
FORMAT_VERSION = 1
FILE_SUFFIX = ".rec"
TICK_INPUT_FIELDS = ("counts_left", "counts_right", "watchdog_tripped", "outputs_held")
"""The tick record's inputs, after its time."""
TICK_FIELDS = StepOutput._fields
"""The tick record's outputs: :class:`StepOutput`'s fields, in order."""
TICK_OUTPUTS_AT = 2 + len(TICK_INPUT_FIELDS)
"""Index of the first output in a ``T`` record (after the kind, the time and the inputs)."""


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

    ``ticks`` maps every name of :data:`TICK_INPUT_FIELDS` and :data:`TICK_FIELDS`, plus
    ``time_s`` (the tick time, equal to the StepOutput's), to one numpy array with a value
    per tick. ``truth`` is an (n, 4) array of t, x, y, h (empty without a simulated robot).
    """

    header: dict[str, Any]
    files: list[str]
    ticks: dict[str, np.ndarray]
    commands: list[CommandRecord] = field(default_factory=list)
    vision: list[VisionRecord] = field(default_factory=list)
    truth: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    faults: list[tuple[float, str]] = field(default_factory=list)
    errors: list[tuple[float, str, str]] = field(default_factory=list)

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
    for name in sorted(os.listdir(path)):
        if not name.endswith(FILE_SUFFIX):
            continue
        full = os.path.join(path, name)
        try:
            header = read_header(full)
        except RecordingError:
            continue
        headers.append(
            (float(header["created_unix_s"]), int(header["file_index"]), header["run_id"], full)
        )
    if not headers:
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
    header = _check_header(next(objects, None), path)
    snapshot = next(objects, None)
    is_snapshot = isinstance(snapshot, list) and len(snapshot) > 1 and snapshot[0] == "S"
    return header, float(snapshot[1]) if is_snapshot else None


def _check_header(obj: object, path: str) -> dict[str, Any]:
    if not isinstance(obj, dict) or obj.get("format") != FORMAT_NAME:
        raise RecordingError(f"{path}: not a flight recording (no '{FORMAT_NAME}' header)")
    version = obj.get("format_version")
    if version != FORMAT_VERSION:
        raise RecordingError(
            f"{path}: recording format version {version}, this racbotd reads {FORMAT_VERSION}"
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
    errors: list[tuple[float, str, str]] = []
    robot_id = 0
    for _, _, header, rec in iter_records(files):
        if first is None:
            first = header
            robot_id = int(header.get("robot_id", 0))
        kind = rec[0]
        if kind == "T":
            rows.append(rec)
        elif kind == "C":
            commands.append(CommandRecord(rec[1], rec[2], rec[3], rec[4], rec[5]))
        elif kind == "V":
            vision.append(VisionRecord(rec[1], rec[2], _observation(rec[2], robot_id)))
        elif kind == "G":
            truth.append(rec[1:5])
        elif kind == "F":
            faults.append((rec[1], rec[2]))
        elif kind == "E":
            errors.append((rec[1], rec[2], rec[3]))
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
    )


def tick_columns(rows: list[list[Any]] | np.ndarray, first: int = 1) -> dict[str, np.ndarray]:
    """:attr:`Recording.ticks` from tick rows laid out as ``T`` records: from index ``first``
    (1: after the record's kind) the tick time, :data:`TICK_INPUT_FIELDS`, then
    :data:`TICK_FIELDS`. ``rows`` may also be a 2-D numeric array (a lock-step run's ticks,
    converted at its end), sliced column by column."""
    names = ("time_s", *TICK_INPUT_FIELDS, *TICK_FIELDS)
    columns: dict[str, np.ndarray] = {}
    for i, name in enumerate(names, start=first):
        if isinstance(rows, np.ndarray):
            columns[name] = rows[:, i].astype(_dtype(name))
        else:
            columns[name] = np.array([r[i] for r in rows], dtype=_dtype(name))
    return columns


def _dtype(name: str) -> type:
    if name in ("counts_left", "counts_right", "pwm_word_left", "pwm_word_right", "mode"):
        return np.int64
    if name in (
        "watchdog_tripped",
        "outputs_held",
        "velocity_limited",
        "saturated",
        "adaptation_frozen",
        "fault",
    ):
        return np.bool_
    return np.float64


def _observation(frame: dict[str, Any], robot_id: int) -> tuple[float, float, float] | None:
    for obs in frame.get("observations", ()):
        if obs.get("robot_id") == robot_id:
            x, y, h = obs.get("x_m"), obs.get("y_m"), obs.get("heading_rad")
            if all(isinstance(v, float | int) and math.isfinite(v) for v in (x, y, h)):
                return (float(x), float(y), float(h))
    return None
