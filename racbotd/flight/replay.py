"""Offline replay of a flight recording: both cores re-run on the recorded inputs.

A :class:`~racbotd.realtime.core.HardCore` (with a :class:`ReplayDriver` in place of the
card) and a :class:`~racbotd.daemon.core.SoftCore` are rebuilt from the recording's
configuration and the ``S`` record that opens each file (both cores' explicit state).
The records are then walked in file order (the order the soft side saw them):

- **hard side**: each ``T`` record is one :meth:`HardCore.tick` at its time. Before it, the
  plan, correction and kick whose id first appears in the record's inputs are offered
  (their payloads from the ``M`` and ``P`` records, remembered by id); the soft side is
  alive at the tick's time unless the tick's events hold a ``soft_timeout`` (then as long
  ago as it says). The driver hands back the recorded counts and watchdog state, and
  raises at the card access a ``fault`` event of the tick names (and with the counts a
  ``fault_cleared`` latched while reconfiguring). A tick's events are the ``H`` records of
  its time around it: the live daemon's soft side receives them after the tick record, the
  lock-step runner before. Each ``H halt`` is a :meth:`HardCore.halt` where it stands (or
  before the tick it was reported after, when its time says it came first). Every tick's
  inputs, its 43 outputs and the events the core emits are compared with the recording.
- **soft side**: ``T`` -> ``on_tick``, ``H`` -> ``on_event``, ``V`` -> ``vision_frame``,
  ``U`` -> ``fuse``, ``X`` -> ``command`` (a :class:`~racbotd.motion.PlanJob` is kept and
  run to its end when its ``C`` comes, or dropped if the ``C`` says ``superseded``); every
  message the soft core puts in its outbox is compared with the ``M`` records (same order)
  and every answer with its ``C``.

Comparisons are bit for bit (NaN equals NaN). At a later file's ``S`` the replay's state is
compared with the recorded one (what depends on when messages reached the control loop
excepted), then the recorded state is restored: each file is judged on its own, and a file
also replays alone. A hole (a chunk the writer dropped, ``N`` records) ends a file's
replay; a ``dropped`` event (tick records the soft side never got) pauses the hard side's
until the next file. A truncated last record is the end of the file.

Both cores are deterministic (no clock, no I/O, no randomness), so a recording of this
version of racbotd replays identically; any difference is reported as a divergence: the
first one in detail, then a count per output.
"""

from __future__ import annotations

import heapq
import math
import os
import struct
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import protocol
from racbotd import __version__
from racbotd.config_file import parse_config
from racbotd.control import StepOutput, VisionSample
from racbotd.control.interfaces import Pose, StepMode
from racbotd.daemon.core import SUPERSEDED, SoftCore
from racbotd.flight.format import (
    TICK_FIELDS,
    TICK_OUTPUTS_AT,
    TICK_RECORD_LENGTH,
    RecordingError,
    iter_records,
    recording_files,
)
from racbotd.fpga.window import RegisterAccessError
from racbotd.motion import Accepted, PlanJob, Refused
from racbotd.motion.plan import decode_plan
from racbotd.realtime.core import HardCore
from racbotd.realtime.records import CORE_EVENTS, TickInputs, TickRecord, TickTiming

__all__ = ["Divergence", "ReplayDriver", "ReplayReport", "replay_recording"]

LONGEST_GAPS = 10
"""Tick intervals kept in :attr:`ReplayReport.longest_gaps`."""
MAX_DETAILS = 1000
"""Divergences kept in :attr:`ReplayReport.details` (all are counted)."""
_COMMAND_TYPES: dict[str, type[protocol.Message]] = {
    cls.model_fields["type"].default: cls
    for cls in (
        protocol.SetVelocity,
        protocol.SetTrajectory,
        protocol.SetPoint,
        protocol.Halt,
        protocol.Kick,
    )
}
_TICK_EVENTS = CORE_EVENTS - {"halt"}
_HALT_GROUP = frozenset({"fault", "card_dead"})  # a Halt whose PWM clear failed emits these
_STATE_TIMING_KEYS = ("last_soft_s", "offered_plan", "offered_correction", "offered_kick")
"""Hard-state keys that depend on when messages reached the control loop (not compared at
a file boundary: the replay offers at the tick that took them)."""
_MODE_AT = TICK_OUTPUTS_AT + StepOutput._fields.index("mode")
_N_TIMING = len(TickTiming._fields)
_N_INPUTS = len(TickInputs._fields)
_TICK_NAMES = (*TickInputs._fields, *TICK_FIELDS)
_pack_tick = struct.Struct(f"<{len(_TICK_NAMES)}d").pack
"""A tick's inputs and outputs as float64 bytes (every field is exact in float64): equal
bytes are equal values bit for bit (the field by field comparison runs only otherwise)."""

Index = tuple[str, int]
"""(file, position of the record in it; the header is 0)."""


class ReplayMismatch(Exception):
    """The replayed core used the card differently from the recorded one."""


class ReplayDriver:
    """The card during a replay (a :class:`~racbotd.fpga.driver.CardDriver`, with
    :class:`~racbotd.fpga.hostmot4.Hostmot4Driver`'s signatures): hands back what
    :meth:`load` was given for the next call of the core and keeps what the core writes."""

    def __init__(self) -> None:
        self.counts: deque[tuple[int, int]] = deque()
        self.tripped = False
        self.failures: list[tuple[str, str]] = []
        self.pwm: tuple[int, int] | None = None
        self.kicker: bool | None = None

    def load(
        self,
        counts: Iterable[tuple[int, int]],
        tripped: bool,
        failures: Iterable[tuple[str, str]],
    ) -> None:
        """What the card answers during the next entry point of the core: the counter
        reads in order, the watchdog state, and (card access, ``"Type: text"``) pairs: each
        raises once, at the first call of that access."""
        self.counts = deque(counts)
        self.tripped = tripped
        self.failures = list(failures)
        self.pwm = None
        self.kicker = None

    def _access(self, method: str) -> None:
        for i, (stage, text) in enumerate(self.failures):
            if stage == method:
                del self.failures[i]
                raise _recorded_exception(text)

    def configure(self) -> None:
        self._access("configure")

    def latch_and_read_counts(self) -> tuple[int, int]:
        self._access("latch_and_read_counts")
        if not self.counts:
            raise ReplayMismatch("the replayed core latched the counters; the recorded one did not")
        return self.counts.popleft()

    def watchdog_tripped(self) -> bool:
        self._access("watchdog_tripped")
        return self.tripped

    def write_pwm(self, word_left: int, word_right: int) -> None:
        self._access("write_pwm")
        self.pwm = (word_left, word_right)

    def clear_all_pwm(self) -> None:
        self._access("clear_all_pwm")
        self.pwm = (0, 0)

    def set_kicker(self, on: bool) -> None:
        self._access("set_kicker")
        self.kicker = on

    def reload_watchdog(self) -> None:
        self._access("reload_watchdog")

    def shutdown(self) -> None:
        self._access("shutdown")


_EXCEPTION_TYPES: dict[str, type[Exception]] = {}


def _recorded_exception(text: str) -> Exception:
    """The exception a recorded failure names (``"Type: message"``), with the same type name
    and text, so the replayed core's fault reason and failures are the recorded ones."""
    name, sep, message = text.partition(": ")
    if not sep:
        name, message = "RecordedCardError", text
    if name == RegisterAccessError.__name__:
        return RegisterAccessError.__new__(RegisterAccessError, message)  # type: ignore[call-arg]
    cls = _EXCEPTION_TYPES.get(name)
    if cls is None:
        cls = _EXCEPTION_TYPES[name] = type(name, (RuntimeError,), {})
    return cls(message)


@dataclass(frozen=True)
class Divergence:
    """One difference between the recording and the replay."""

    file: str
    record: int  # position of the record in its file (the header is 0)
    time_s: float
    what: str  # an input's or output's name, "event:fault", "message:plan", "answer", ...
    recorded: object
    replayed: object

    def describe(self) -> str:
        """One line: where and what."""
        return (
            f"{os.path.basename(self.file)} record {self.record} (t = {self.time_s:.6f} s): "
            f"{self.what} recorded {_short(self.recorded)}, replayed {_short(self.replayed)}"
        )


def _short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 240 else text[:237] + "..."


@dataclass
class ReplayReport:
    """What a replay found."""

    files: list[str]
    recorded_version: str
    ticks: int = 0
    commands: int = 0
    frames: int = 0
    tick_errors: int = 0  # ticks whose record says the tick raised or the card is dead
    duration_s: float = 0.0
    first: Divergence | None = None
    diverged_ticks: int = 0
    diverged_outputs: Counter[str] = field(default_factory=Counter)
    divergences: int = 0
    longest_gaps: list[tuple[float, float]] = field(default_factory=list)
    """The :data:`LONGEST_GAPS` longest intervals between two recorded ticks, as (time of
    the tick that ended it [s], interval [s]), longest first: the loop's stalls."""
    messages: int = 0  # soft -> hard messages compared
    holes: int = 0  # files whose replay ended early at a hole (a chunk the writer dropped)
    paused: int = 0  # tick records the hard side did not replay (after a "dropped" event)
    notes: list[str] = field(default_factory=list)
    details: list[Divergence] = field(default_factory=list)

    @property
    def identical(self) -> bool:
        """The replay reproduced every recorded output."""
        return self.divergences == 0

    def as_dict(self) -> dict[str, object]:
        """The report as JSON-compatible values (``racbotctl replay --json``)."""
        return {
            "identical": self.identical,
            "files": self.files,
            "ticks": self.ticks,
            "commands": self.commands,
            "frames": self.frames,
            "messages": self.messages,
            "tick_errors": self.tick_errors,
            "duration_s": self.duration_s,
            "divergences": self.divergences,
            "diverged_ticks": self.diverged_ticks,
            "diverged_outputs": dict(self.diverged_outputs),
            "first_divergence": None if self.first is None else self.first.describe(),
            "recorded_version": self.recorded_version,
            "longest_gaps": [{"at_s": t, "gap_s": g} for t, g in self.longest_gaps],
            "holes": self.holes,
            "paused_ticks": self.paused,
            "notes": self.notes,
        }

    def summary(self) -> str:
        """A few lines for the operator."""
        head = (
            f"replayed {self.ticks} ticks, {self.commands} commands, {self.frames} camera "
            f"frames and {self.messages} messages to the control loop "
            f"({self.duration_s:.1f} s of robot time) from {len(self.files)} file(s)"
        )
        lines = [head]
        if self.longest_gaps:
            at_s, gap_s = self.longest_gaps[0]
            lines.append(
                f"longest interval between two ticks: {gap_s * 1e3:.1f} ms (to t = {at_s:.3f} s)"
            )
        if self.recorded_version != __version__:
            lines.append(
                f"note: recorded by racbotd {self.recorded_version}, replayed with "
                f"{__version__}: a divergence may come from the version"
            )
        lines += [f"note: {note}" for note in self.notes]
        if self.identical:
            lines.append(
                "identical: every tick's inputs and outputs, event, message to the control "
                "loop and answer reproduced exactly"
            )
            return "\n".join(lines)
        assert self.first is not None
        lines.append(
            f"DIVERGED: {self.divergences} difference(s) in {self.diverged_ticks} tick(s); "
            f"first at {self.first.describe()}"
        )
        worst = ", ".join(f"{name} x{n}" for name, n in self.diverged_outputs.most_common(8))
        lines.append(f"what differs: {worst}")
        return "\n".join(lines)


Observer = Callable[[Index, list[Any], SoftCore], None]
"""Called with every record after the replay has handled it (the header, ``N`` and ``S``
records excepted) and the soft core as the record left it (``racbotctl export``)."""


def replay_recording(
    path: str | list[str], observer: Observer | None = None, hard: bool = True
) -> ReplayReport:
    """Replay a recording file, the files of one run, or a directory's newest run (file by
    file, each from its own snapshot; see the module docstring). RecordingError: not a
    readable recording of this format. ``observer`` sees each record as it is replayed;
    ``hard`` False replays the soft side only (the export's need: twice as fast)."""
    files = recording_files(path) if isinstance(path, str) else list(path)
    if not files:
        raise RecordingError(f"{path}: no recording files")
    replay: _Replay | None = None
    for name in files:
        stream = _Stream(iter_records([name]))
        first = stream.next()
        if first is None:
            raise RecordingError(f"{name}: no records after the header")
        index, header, snapshot = first
        if snapshot[0] != "S" or len(snapshot) < 3 or not isinstance(snapshot[2], dict):
            raise RecordingError(f"{name}: the first record is not a snapshot")
        if replay is None:
            replay = _Replay(_config(header, name), header, files, observer, hard)
        elif header.get("run_id") != replay.run_id:
            raise RecordingError(
                "the files are of different daemon runs: replay the files of one run"
            )
        replay.file(stream, index, snapshot)
    assert replay is not None
    return replay.finish()


def _config(header: dict[str, Any], name: str) -> Any:
    try:
        return parse_config(header["config"], f"{name} (recorded configuration)")
    except Exception as exc:
        raise RecordingError(f"{name}: the recorded configuration does not load: {exc}") from None


class _Stream:
    """A file's records with look-ahead: (index, header, record)."""

    def __init__(self, records: Iterator[tuple[str, int, dict[str, Any], list[Any]]]) -> None:
        self._records = records
        self._ahead: deque[tuple[Index, dict[str, Any], list[Any]]] = deque()

    def _read(self) -> tuple[Index, dict[str, Any], list[Any]] | None:
        item = next(self._records, None)
        if item is None:
            return None
        path, position, header, rec = item
        return (path, position), header, rec

    def next(self) -> tuple[Index, dict[str, Any], list[Any]] | None:
        if self._ahead:
            return self._ahead.popleft()
        return self._read()

    def events_until_next_tick(self) -> list[tuple[Index, list[Any]]]:
        """The ``H`` records after the current one, up to the next ``T``/``R``/``S`` (what
        the soft side received before the control loop's next tick record)."""
        out: list[tuple[Index, list[Any]]] = []
        i = 0
        while True:
            if i == len(self._ahead):
                item = self._read()
                if item is None:
                    return out
                self._ahead.append(item)
            index, _, rec = self._ahead[i]
            kind = rec[0]
            if kind in ("T", "R", "S"):
                return out
            if kind == "H" and len(rec) >= 3:
                out.append((index, rec[1:]))
            i += 1


class _Replay:
    """Both cores and the comparisons; one per replay."""

    def __init__(
        self,
        config: Any,
        header: dict[str, Any],
        files: list[str],
        observer: Observer | None,
        hard: bool = True,
    ) -> None:
        self.config = config
        self.observer = observer
        self.hard_replayed = hard
        self.run_id = header.get("run_id")
        self.report = ReplayReport(files=files, recorded_version=str(header.get("racbotd_version")))
        self.driver = ReplayDriver()
        self.hard = HardCore(config, self.driver)
        self.soft = SoftCore(config)
        self.start_s: float | None = None
        self.last_tick_s: float | None = None
        self._gaps: list[tuple[float, float]] = []  # min-heap of (interval, time)
        # hard side
        self.payloads: dict[str, dict[int, list[Any]]] = {"plan": {}, "correction": {}, "kick": {}}
        self.backlog: list[tuple[Index, list[Any]]] = []  # walked core events not yet assigned
        self.consumed: set[Index] = set()  # events assigned before they were walked
        self.hard_paused = False
        # soft side
        self.expected: deque[list[Any]] = deque()  # messages the replay sent, not yet matched
        self.outstanding: list[tuple[str, dict[str, Any], Any]] = []  # commands awaiting a C
        self._diverged_tick: Index | None = None
        self._continuing = False  # the previous file was replayed to its end

    # --- files --------------------------------------------------------------------------
    def file(self, stream: _Stream, index: Index, snapshot: list[Any]) -> None:
        time_s, state = float(snapshot[1]), snapshot[2]
        if self.start_s is None:
            self.start_s = time_s
        elif self._continuing:
            self._compare_state(index, time_s, state)
        self._restore(index, state, keep_commands=self._continuing)
        chunk = 1
        self._continuing = False
        while (item := stream.next()) is not None:
            index, _, rec = item
            kind = rec[0]
            if kind == "N":
                if rec[1:2] != [chunk]:
                    self.report.holes += 1
                    self.report.notes.append(
                        f"{os.path.basename(index[0])}: records missing after record "
                        f"{index[1] - 1} (the writer dropped data): its replay ends there"
                    )
                    self._end_file(index)
                    return
                chunk += 1
            elif kind == "T":
                self._tick(stream, index, rec, soft=True)
            elif kind == "R":
                self._tick(stream, index, rec, soft=False)
            elif kind == "H":
                self._event(index, rec[1:])
            elif kind == "M":
                self._message(index, rec[2:])
            elif kind == "P":
                self._payload(rec[1:])
            elif kind == "V":
                self._vision(index, rec)
            elif kind == "U":
                self.report.frames += 1
                self.soft.fuse(VisionSample(rec[2], rec[3], rec[4], rec[5]))
                self._collect()
            elif kind == "X":
                self._execute(index, rec)
            elif kind == "C":
                self._answer(stream, index, rec)
            elif kind == "S":
                raise RecordingError(f"{index[0]} record {index[1]}: a second snapshot")
            # "G": the true pose, not an input.
            if self.observer is not None and kind != "N":
                self.observer(index, rec, self.soft)
        self._end_file(None)
        self._continuing = True

    def _restore(self, index: Index, state: dict[str, Any], keep_commands: bool) -> None:
        hard, soft = state.get("hard"), state.get("soft")
        if not isinstance(hard, dict) or not isinstance(soft, dict):
            raise RecordingError(
                f"{index[0]} record {index[1]}: the snapshot lacks the control loop's or the "
                "soft side's state (recorded without them: not replayable)"
            )
        try:
            self.hard.restore(hard)
            self.soft.restore(soft)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise RecordingError(
                f"{index[0]} record {index[1]}: the snapshot does not restore: "
                f"{type(exc).__name__}: {exc}"
            ) from None
        self.hard.events.clear()
        self.backlog.clear()
        self.consumed.clear()
        self.hard_paused = not self.hard_replayed
        self.expected = deque(self.soft.outbox)
        self.soft.outbox.clear()
        if not keep_commands:  # a long command compiling across the boundary goes on
            self.outstanding.clear()

    def _end_file(self, index: Index | None) -> None:
        for where, event in self.backlog:
            self._diverge(where, event[1], f"event:{event[0]}", event, None)
        self.backlog.clear()

    def _compare_state(self, index: Index, time_s: float, state: dict[str, Any]) -> None:
        """The replay's state where the next file starts against the recorded one."""
        mine_hard = self.hard.state() if self.hard_replayed else {}
        if self.last_tick_s is not None and time_s < self.last_tick_s:
            mine_hard = {}  # taken before the last tick (an R record follows): not comparable
        for key, recorded in (state.get("hard") or {}).items() if mine_hard else ():
            if key not in _STATE_TIMING_KEYS and not _same(_plain(mine_hard.get(key)), recorded):
                self._diverge(index, time_s, f"snapshot:hard.{key}", recorded, mine_hard.get(key))
        self.soft.outbox[:0] = list(self.expected)
        mine_soft = self.soft.state()
        self.soft.outbox.clear()
        for key, recorded in (state.get("soft") or {}).items():
            where, theirs, mine = _difference(recorded, _plain(mine_soft.get(key)), key)
            if where is not None:
                self._diverge(index, time_s, f"snapshot:soft.{where}", theirs, mine)

    def finish(self) -> ReplayReport:
        report = self.report
        ordered = sorted(self._gaps, reverse=True)
        report.longest_gaps = [(t, g) for g, t in ordered]
        if self.start_s is not None and self.last_tick_s is not None:
            report.duration_s = self.last_tick_s - self.start_s
        return report

    # --- divergences ----------------------------------------------------------------------
    def _diverge(
        self, index: Index, time_s: float, what: str, recorded: object, replayed: object
    ) -> None:
        report = self.report
        divergence = Divergence(index[0], index[1], float(time_s), what, recorded, replayed)
        report.divergences += 1
        report.diverged_outputs[what.split(".", 1)[0] if what.startswith("snapshot") else what] += 1
        if report.first is None:
            report.first = divergence
        if len(report.details) < MAX_DETAILS:
            report.details.append(divergence)
        if self._diverged_tick is not None:
            report.diverged_ticks += 1
            self._diverged_tick = None

    def _now(self) -> float:
        """The newest tick's time (where a soft-side record stands) [s]."""
        return self.last_tick_s if self.last_tick_s is not None else math.nan

    # --- hard side ------------------------------------------------------------------------
    def _payload(self, message: list[Any]) -> None:
        if not self.hard_replayed:  # payloads are the control loop's (trimmed as it ticks)
            return
        by_id = self.payloads.get(message[0])
        if by_id is not None and len(message) > 1 and isinstance(message[1], int):
            by_id[message[1]] = message

    def _interval(self, time_s: float) -> None:
        if self.last_tick_s is not None:
            gap = (time_s - self.last_tick_s, time_s)
            if len(self._gaps) < LONGEST_GAPS:
                heapq.heappush(self._gaps, gap)
            elif gap > self._gaps[0]:
                heapq.heapreplace(self._gaps, gap)
        self.last_tick_s = time_s

    def _tick(self, stream: _Stream, index: Index, rec: list[Any], soft: bool) -> None:
        if len(rec) != TICK_RECORD_LENGTH:
            raise RecordingError(
                f"{index[0]} record {index[1]}: a tick record of {len(rec)} fields, "
                f"expected {TICK_RECORD_LENGTH}"
            )
        record = _tick_record(rec)
        inputs = record.inputs
        t = inputs.time_s
        if soft:
            self.report.ticks += 1
            self.report.tick_errors += inputs.status != 0
            self._interval(t)
        if not self.hard_paused:
            self._diverged_tick = index
            self._hard_tick(stream, index, rec, record)
            self._diverged_tick = None
        elif soft and self.hard_replayed:
            self.report.paused += 1
        if soft:
            self.soft.on_tick(record)
            self._collect()

    def _hard_tick(self, stream: _Stream, index: Index, rec: list[Any], record: TickRecord) -> None:
        hard, inputs = self.hard, record.inputs
        t = inputs.time_s
        ahead = [(i, e) for i, e in stream.events_until_next_tick() if e[0] in CORE_EVENTS]
        # Halts the live control loop handled before this tick and reported after it.
        for group in _halt_groups(ahead):
            if group[-1][1][1] < t:
                self._hard_halt(group)
                self.consumed.update(i for i, _ in group)
        in_groups = {i for group in _halt_groups(ahead) for i, _ in group}
        mine: list[tuple[Index, list[Any]]] = []
        rest: list[tuple[Index, list[Any]]] = []
        for item in self.backlog:
            (mine if item[1][0] in _TICK_EVENTS and item[1][1] == t else rest).append(item)
        for i, event in ahead:
            free = i not in self.consumed and i not in in_groups
            if free and event[0] in _TICK_EVENTS and event[1] == t:
                mine.append((i, event))
                self.consumed.add(i)
        for where, event in rest:  # recorded, assigned to no call of the core
            self._diverge(where, event[1], f"event:{event[0]}", event, None)
        self.backlog.clear()
        events = [e for _, e in mine]
        # What the card answered, and where it raised.
        counts: list[tuple[int, int]] = []
        failures: list[tuple[str, str]] = []
        quiet: float | None = None
        for event in events:
            name = event[0]
            if name == "fault" and len(event) >= 4 and isinstance(event[3], dict):
                failures += [(str(k), str(v)) for k, v in event[3].items()]
            elif name == "fault_cleared" and len(event) >= 6:
                counts.append((int(event[4]), int(event[5])))
            elif name == "soft_timeout" and len(event) >= 4:
                quiet = float(event[3])
        counts.append((inputs.counts_left, inputs.counts_right))
        self.driver.load(counts, inputs.watchdog_tripped, failures)
        self._offer(inputs)
        hard.soft_alive(t if quiet is None else _alive_at(t, quiet))
        mine_inputs, out = hard.tick(t)
        recorded = rec[TICK_OUTPUTS_AT - _N_INPUTS :]
        if _pack_tick(*mine_inputs, *out) != _pack_tick(*recorded):  # else: bit for bit
            replayed = (*mine_inputs, *out)
            for name, theirs, value in zip(_TICK_NAMES, recorded, replayed, strict=True):
                if not _same(value, theirs):
                    self._diverge(index, t, name, theirs, value)
        self._compare_events(index, t, mine)

    def _offer(self, inputs: TickInputs) -> None:
        hard, payloads = self.hard, self.payloads
        plan = payloads["plan"].get(inputs.plan_id)
        if inputs.plan_id != hard.plan_id and plan is not None:
            hard.offer_plan(inputs.plan_id, decode_plan(plan[2]))
        correction = payloads["correction"].get(inputs.correction_id)
        if inputs.correction_id != hard.correction_id and correction is not None:
            _, cid, x, y, h, kl, kr = correction
            hard.offer_correction(cid, Pose(float(x), float(y), float(h)), kl, kr)
        kick = payloads["kick"].get(inputs.kick_id)
        if inputs.kick_id != hard.kick_id and kick is not None:
            _, kid, start, end = kick
            hard.offer_kick(kid, float(start), float(end))
        for name, in_force in (
            ("plan", inputs.plan_id),
            ("correction", inputs.correction_id),
            ("kick", inputs.kick_id),
        ):
            by_id = payloads[name]  # ids grow: older offers can no longer be taken
            while by_id and next(iter(by_id)) < in_force:
                del by_id[next(iter(by_id))]

    def _event(self, index: Index, event: list[Any]) -> None:
        if index in self.consumed:
            self.consumed.discard(index)
        elif not self.hard_paused and event[0] in CORE_EVENTS:
            if event[0] == "halt":
                group = [*self._trailing_halt_group(index, event), (index, event)]
                self._hard_halt(group)
            else:
                self.backlog.append((index, event))
        if event[0] == "dropped":
            self.hard_paused = True
            self.report.notes.append(
                f"{os.path.basename(index[0])} record {index[1]}: the control loop dropped "
                f"{event[2] if len(event) > 2 else '?'} tick record(s): the control loop's "
                "replay pauses until the next file"
            )
        self.soft.on_event(event)
        self._collect()

    def _trailing_halt_group(self, index: Index, halt: list[Any]) -> list[tuple[Index, list[Any]]]:
        """The fault/card_dead events just before a halt event, of its time (its own)."""
        group: list[tuple[Index, list[Any]]] = []
        position = index[1]
        while self.backlog:
            where, event = self.backlog[-1]
            if (
                where[0] != index[0]
                or where[1] != position - 1
                or event[0] not in _HALT_GROUP
                or event[1] != halt[1]
            ):
                break
            group.insert(0, self.backlog.pop())
            position -= 1
        return group

    def _hard_halt(self, group: list[tuple[Index, list[Any]]]) -> None:
        index, halt = group[-1]
        failures: list[tuple[str, str]] = []
        for _, event in group[:-1]:
            if event[0] == "fault" and len(event) >= 4 and isinstance(event[3], dict):
                failures += [(str(k), str(v)) for k, v in event[3].items()]
        self.driver.load((), False, failures)
        halt_id = halt[2] if len(halt) > 2 else 0
        self.hard.halt(float(halt[1]), int(halt_id))
        self._compare_events(index, halt[1], group)

    def _compare_events(
        self, index: Index, time_s: float, recorded: list[tuple[Index, list[Any]]]
    ) -> None:
        """The events the core emitted in one call against the recorded ones (each
        divergence at the recorded event's record; an extra one at the call's)."""
        replayed = list(self.hard.events)
        self.hard.events.clear()
        for k in range(max(len(recorded), len(replayed))):
            where, theirs = recorded[k] if k < len(recorded) else (index, None)
            mine = replayed[k] if k < len(replayed) else None
            if not _same(_plain(mine), theirs):
                name = (theirs or mine or ["?"])[0]
                self._diverge(where, time_s, f"event:{name}", theirs, mine)

    # --- soft side ------------------------------------------------------------------------
    def _collect(self) -> None:
        """What the soft core sent, in order, to be matched with the ``M`` records."""
        outbox = self.soft.outbox
        if outbox:
            self.expected.extend(outbox)
            outbox.clear()

    def _message(self, index: Index, message: list[Any]) -> None:
        self.report.messages += 1
        self._payload(message)
        expected = self.expected
        mine = None
        if message and message[0] == "halt":
            # A Halt may overtake what waits for the next tick (the lock-step runner
            # delivers it at once; the daemon sends everything at once anyway).
            k = next((k for k, m in enumerate(expected) if m and m[0] == "halt"), None)
            if k is not None:
                mine = expected[k]
                del expected[k]
        elif expected:
            mine = expected.popleft()
        if not _same(_plain(mine), message):
            name = message[0] if message else "?"
            self._diverge(index, self._now(), f"message:{name}", message, mine)

    def _vision(self, index: Index, rec: list[Any]) -> None:
        self.report.frames += 1
        try:
            frame = protocol.VisionFrame.model_validate(rec[2])
        except Exception as exc:
            raise RecordingError(f"{index[0]} record {index[1]}: bad camera frame: {exc}") from None
        self.soft.vision_frame(frame, rec[1])
        self._collect()

    def _execute(self, index: Index, rec: list[Any]) -> None:
        self.report.commands += 1
        time_s, source, message, may_release = rec[1:5]
        result = self.soft.command(_command(index, message), source, time_s, may_release)
        self.outstanding.append((source, message, result))
        self._collect()

    def _answer(self, stream: _Stream, index: Index, rec: list[Any]) -> None:
        time_s, source, message, result, code = rec[1:6]
        found = next(
            (
                k
                for k, (src, msg, _) in enumerate(self.outstanding)
                if src == source and msg == message
            ),
            None,
        )
        soft = self.soft
        if found is not None:
            answer = self.outstanding.pop(found)[2]
            if isinstance(answer, PlanJob):
                if code == SUPERSEDED:
                    answer.drop()
                else:
                    while not answer.advance():
                        pass
                answer = soft.finish(answer)
        elif code == SUPERSEDED:  # queued behind a long one, never executed
            self.report.commands += 1
            answer = soft.superseded("a Halt arrived while this command was being planned")
        else:
            answer = self._answer_across_files(stream, index, rec)
            if answer is None:
                self._diverge(index, time_s, "answer", (result, code), "no such command")
                return
        mine = ("refused", answer.code) if isinstance(answer, Refused) else ("ack", None)
        if mine != (result, code):
            self._diverge(index, time_s, "answer", (result, code), mine)
        self._collect()

    def _answer_across_files(self, stream: _Stream, index: Index, rec: list[Any]) -> Any:
        """A command started before this file's snapshot (a long setTrajectory) and
        answered in it: its plan is the recorded one (the one ``M plan`` after it), not
        recompiled."""
        _, source, message, result, code = rec[1:6]
        self.report.commands += 1
        job = PlanJob.__new__(PlanJob)
        job.dropped = False
        job.plan = None
        if result == "refused":
            job.result = Refused(code, "recorded")
        else:
            job.result = Accepted()
            plan = next(
                (
                    r[2:]
                    for _, _, r in _peek_all(stream)
                    if r[0] == "M" and len(r) > 3 and r[2] == "plan"
                ),
                None,
            )
            if plan is None:
                return None
            job.plan = decode_plan(plan[2])
            self.soft.planner.install(job.plan)
        self.report.notes.append(
            f"{os.path.basename(index[0])} record {index[1]}: a {message.get('type')} from "
            f"{source} compiled across the file boundary: its plan is taken from the recording"
        )
        return self.soft.finish(job)


def _peek_all(stream: _Stream) -> Iterator[tuple[Index, dict[str, Any], list[Any]]]:
    """The records ahead in a stream (read on demand, kept for the walk), up to a tick."""
    i = 0
    while True:
        if i == len(stream._ahead):
            item = stream._read()
            if item is None:
                return
            stream._ahead.append(item)
        item = stream._ahead[i]
        if item[2][0] in ("T", "R", "S"):
            return
        yield item
        i += 1


def _halt_groups(events: list[tuple[Index, list[Any]]]) -> list[list[tuple[Index, list[Any]]]]:
    """Each halt event with the fault/card_dead events of its time just before it."""
    groups: list[list[tuple[Index, list[Any]]]] = []
    for k, (index, event) in enumerate(events):
        if event[0] != "halt":
            continue
        group = [(index, event)]
        j = k - 1
        while j >= 0:
            where, before = events[j]
            if (
                before[0] not in _HALT_GROUP
                or before[1] != event[1]
                or where[0] != group[0][0][0]
                or where[1] != group[0][0][1] - 1
            ):
                break
            group.insert(0, events[j])
            j -= 1
        groups.append(group)
    return groups


def _alive_at(now_s: float, quiet_s: float) -> float:
    """A time the soft side was last heard from such that ``now_s - it == quiet_s`` exactly
    (what the recorded ``soft_timeout`` says)."""
    guess = now_s - quiet_s
    for candidate in (guess, *_neighbours(guess, 8)):
        if now_s - candidate == quiet_s:
            return candidate
    return guess


def _neighbours(value: float, n: int) -> Iterator[float]:
    down = up = value
    for _ in range(n):
        down = math.nextafter(down, -math.inf)
        up = math.nextafter(up, math.inf)
        yield down
        yield up


def _tick_record(rec: list[Any]) -> TickRecord:
    values = list(rec[1:])
    try:
        values[_MODE_AT - 1] = StepMode(values[_MODE_AT - 1])
    except ValueError:
        mode = values[_MODE_AT - 1]
        raise RecordingError(f"a tick record with an unknown step mode {mode}") from None
    return TickRecord(
        TickTiming(*values[:_N_TIMING]),
        TickInputs(*values[_N_TIMING : _N_TIMING + _N_INPUTS]),
        StepOutput(*values[_N_TIMING + _N_INPUTS :]),
    )


def _command(index: Index, message: Any) -> Any:
    cls = _COMMAND_TYPES.get(message.get("type")) if isinstance(message, dict) else None
    if cls is None:
        kind = message.get("type") if isinstance(message, dict) else message
        raise RecordingError(f"{index[0]} record {index[1]}: unknown command type {kind!r}")
    try:
        return cls.model_validate(message)
    except Exception as exc:
        raise RecordingError(f"{index[0]} record {index[1]}: bad command: {exc}") from None


def _plain(value: Any) -> Any:
    """Tuples as lists, as msgpack gives them back."""
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if isinstance(value, list):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def _difference(theirs: Any, mine: Any, path: str) -> tuple[str | None, Any, Any]:
    """Where two plain values first differ (a dotted path), and the values there."""
    if isinstance(theirs, dict) and isinstance(mine, dict) and theirs.keys() == mine.keys():
        for key in theirs:
            found = _difference(theirs[key], mine[key], f"{path}.{key}")
            if found[0] is not None:
                return found
        return None, None, None
    if isinstance(theirs, list) and isinstance(mine, list) and len(theirs) == len(mine):
        for k, (a, b) in enumerate(zip(theirs, mine, strict=True)):
            found = _difference(a, b, f"{path}[{k}]")
            if found[0] is not None:
                return found
        return None, None, None
    return (None, None, None) if _same(mine, theirs) else (path, theirs, mine)


def _same(mine: Any, theirs: Any) -> bool:
    """Equal bit for bit, NaN equal to NaN, lists and tuples alike."""
    if isinstance(mine, float) and isinstance(theirs, float):
        if mine != theirs:
            return math.isnan(mine) and math.isnan(theirs)
        return mine != 0.0 or math.copysign(1.0, mine) == math.copysign(1.0, theirs)
    if isinstance(mine, list | tuple) and isinstance(theirs, list | tuple):
        return len(mine) == len(theirs) and all(
            _same(a, b) for a, b in zip(mine, theirs, strict=True)
        )
    if isinstance(mine, dict) and isinstance(theirs, dict):
        return mine.keys() == theirs.keys() and all(_same(mine[k], theirs[k]) for k in mine)
    if type(mine) is bool or type(theirs) is bool:
        return type(mine) is type(theirs) and mine == theirs
    return bool(mine == theirs)
