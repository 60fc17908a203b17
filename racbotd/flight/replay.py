"""Offline replay of a flight recording: the daemon's core re-run on the recorded inputs.

A :class:`~racbotd.daemon.core.RobotCore` is rebuilt from the recording's configuration
and its first snapshot, with a :class:`ReplayDriver` in place of the card: the driver hands
back the recorded counter reads and watchdog state, raises where the recorded card access
raised, and keeps what the core writes. Commands, camera frames and ticks are then fed in
their recorded order at their recorded times, and every tick's 43 outputs, every PWM write
and every command's answer are compared with the recording bit for bit (NaN equals NaN).

The core is deterministic (no clock, no I/O, no randomness), so a recording of this
version of racbotd replays identically; any difference is reported as a divergence: the
first one in detail, then a count per output.
"""

from __future__ import annotations

import heapq
import math
import os
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import protocol
from racbotd import __version__
from racbotd.config_file import parse_config
from racbotd.control import StepOutput
from racbotd.daemon.core import RobotCore
from racbotd.flight.format import (
    TICK_FIELDS,
    TICK_OUTPUTS_AT,
    RecordingError,
    iter_records,
    recording_files,
)
from racbotd.motion import Refused

__all__ = ["Divergence", "ReplayDriver", "ReplayReport", "replay_recording"]

LONGEST_GAPS = 10
"""Tick intervals kept in :attr:`ReplayReport.longest_gaps`."""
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


class ReplayMismatch(Exception):
    """The replayed core used the card differently from the recorded one."""


class ReplayDriver:
    """Stands in for :class:`~racbotd.fpga.hostmot4.Hostmot4Driver` during a replay."""

    def __init__(self) -> None:
        self.counts: list[tuple[int, int]] = []
        self.tripped = False
        self.failures: dict[str, str] = {}
        self.pwm: tuple[int, int] | None = None

    def load(
        self, counts: Iterable[tuple[int, int]], tripped: bool, failures: dict[str, str]
    ) -> None:
        """What the card answers during the next entry point of the core."""
        self.counts = list(counts)
        self.tripped = tripped
        self.failures = dict(failures)
        self.pwm = None

    def _access(self, method: str) -> None:
        text = self.failures.pop(method, None)
        if text is not None:
            name, _, message = text.partition(": ")
            raise type(name or "RecordedCardError", (RuntimeError,), {})(message)

    def configure(self) -> None:
        self._access("configure")

    def latch_and_read_counts(self) -> tuple[int, int]:
        self._access("latch_and_read_counts")
        if not self.counts:
            raise ReplayMismatch("the replayed core latched the counters; the recorded one did not")
        return self.counts.pop(0)

    def watchdog_tripped(self) -> bool:
        self._access("watchdog_tripped")
        return self.tripped

    def write_pwm(self, left: int, right: int) -> None:
        self._access("write_pwm")
        self.pwm = (left, right)

    def clear_all_pwm(self) -> None:
        self._access("clear_all_pwm")
        self.pwm = (0, 0)

    def set_kicker(self, on: bool) -> None:
        self._access("set_kicker")

    def reload_watchdog(self) -> None:
        self._access("reload_watchdog")

    def shutdown(self) -> None:
        self._access("shutdown")


@dataclass(frozen=True)
class Divergence:
    """One difference between the recording and the replay."""

    file: str
    record: int  # position of the record in its file (the header is 0)
    time_s: float
    what: str  # an output's name, "pwm", "answer", ...
    recorded: object
    replayed: object

    def describe(self) -> str:
        """One line: where and what."""
        return (
            f"{os.path.basename(self.file)} record {self.record} (t = {self.time_s:.6f} s): "
            f"{self.what} recorded "
            f"{self.recorded!r}, replayed {self.replayed!r}"
        )


@dataclass
class ReplayReport:
    """What a replay found."""

    files: list[str]
    recorded_version: str
    ticks: int = 0
    commands: int = 0
    frames: int = 0
    tick_errors: int = 0
    duration_s: float = 0.0
    first: Divergence | None = None
    diverged_ticks: int = 0
    diverged_outputs: Counter[str] = field(default_factory=Counter)
    divergences: int = 0
    longest_gaps: list[tuple[float, float]] = field(default_factory=list)
    """The :data:`LONGEST_GAPS` longest intervals between two recorded ticks, as (time of
    the tick that ended it [s], interval [s]), longest first: the loop's stalls."""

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
            "tick_errors": self.tick_errors,
            "duration_s": self.duration_s,
            "divergences": self.divergences,
            "diverged_ticks": self.diverged_ticks,
            "diverged_outputs": dict(self.diverged_outputs),
            "first_divergence": None if self.first is None else self.first.describe(),
            "recorded_version": self.recorded_version,
            "longest_gaps": [{"at_s": t, "gap_s": g} for t, g in self.longest_gaps],
        }

    def summary(self) -> str:
        """A few lines for the operator."""
        head = (
            f"replayed {self.ticks} ticks, {self.commands} commands and {self.frames} camera "
            f"frames ({self.duration_s:.1f} s of robot time) from {len(self.files)} file(s)"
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
        if self.identical:
            lines.append("identical: every output, PWM write and answer reproduced exactly")
            return "\n".join(lines)
        assert self.first is not None
        lines.append(
            f"DIVERGED: {self.divergences} difference(s) in {self.diverged_ticks} tick(s); "
            f"first at {self.first.describe()}"
        )
        worst = ", ".join(f"{name} x{n}" for name, n in self.diverged_outputs.most_common(8))
        lines.append(f"outputs that differ: {worst}")
        return "\n".join(lines)


def replay_recording(path: str | list[str]) -> ReplayReport:
    """Replay a recording file, the files of one run, or a directory's newest run."""
    files = recording_files(path) if isinstance(path, str) else list(path)
    records = iter_records(files)
    first = next(records, None)
    if first is None:
        raise RecordingError(f"{files[0]}: no records after the header")
    _, _, header, snapshot_record = first
    if snapshot_record[0] != "S":
        raise RecordingError(f"{files[0]}: the first record is not a snapshot")
    try:
        config = parse_config(header["config"], f"{files[0]} (recorded configuration)")
    except Exception as exc:
        raise RecordingError(
            f"{files[0]}: the recorded configuration does not load: {exc}"
        ) from None
    driver = ReplayDriver()
    core = RobotCore(config, driver)  # type: ignore[arg-type]
    core.restore(snapshot_record[2])
    report = ReplayReport(files=files, recorded_version=str(header.get("racbotd_version")))
    start_s = snapshot_record[1]
    last_s = start_s
    run_id = header.get("run_id")
    replay = _Replay(core, driver, report, start_s)
    for path, position, file_header, rec in records:
        index = (path, position)
        if file_header.get("run_id") != run_id:
            raise RecordingError(
                "the files are of different daemon runs: replay the files of one run"
            )
        kind = rec[0]
        if kind == "T":
            last_s = rec[1]
            replay.tick(rec, index)
        elif kind == "C":
            replay.command(rec, index)
        elif kind == "V":
            report.frames += 1
            core.vision_frame(protocol.VisionFrame.model_validate(rec[2]), rec[1])
        elif kind == "E":
            replay.tick_error(rec, index)
        elif kind == "F":
            driver.load((), False, rec[3])
            core.external_fault(rec[2], rec[1])
        # "S" of a later file: the state there is the replay's own; "G": truth, not an input.
    replay.finish()
    report.duration_s = last_s - start_s
    return report


class _Replay:
    """Feeds records to the rebuilt core and counts what differs in the report."""

    def __init__(
        self, core: RobotCore, driver: ReplayDriver, report: ReplayReport, start_s: float
    ) -> None:
        self.core, self.driver, self.report = core, driver, report
        self._last_tick_s = start_s
        self._gaps: list[tuple[float, float]] = []  # min-heap of (interval, time)

    def _interval(self, time_s: float) -> None:
        gap = (time_s - self._last_tick_s, time_s)
        self._last_tick_s = time_s
        if len(self._gaps) < LONGEST_GAPS:
            heapq.heappush(self._gaps, gap)
        elif gap > self._gaps[0]:
            heapq.heapreplace(self._gaps, gap)

    def finish(self) -> None:
        """Fill the report's longest gaps."""
        ordered = sorted(self._gaps, reverse=True)
        self.report.longest_gaps = [(t, g) for g, t in ordered]

    def diverge(self, divergence: Divergence) -> None:
        report = self.report
        report.divergences += 1
        report.diverged_outputs[divergence.what] += 1
        if report.first is None:
            report.first = divergence

    def tick(self, rec: list[Any], index: tuple[str, int]) -> None:
        report = self.report
        report.ticks += 1
        time_s = rec[1]
        self._interval(time_s)
        self.driver.load([(rec[2], rec[3])], rec[4], {})
        out = self.core.tick(time_s)  # never raises: a mismatch is a fault, found below
        recorded = rec[TICK_OUTPUTS_AT:]
        before = report.divergences
        if out is None:
            self.diverge(Divergence(*index, time_s, "tick", "an output", "a fault"))
        else:
            self._compare_outputs(out, recorded, index, time_s)
            expected_pwm = (0, 0) if rec[5] else (recorded[0], recorded[1])
            if self.driver.pwm != expected_pwm:
                self.diverge(Divergence(*index, time_s, "pwm", expected_pwm, self.driver.pwm))
        if report.divergences != before:
            report.diverged_ticks += 1

    def _compare_outputs(
        self, out: StepOutput, recorded: list[Any], index: tuple[str, int], time_s: float
    ) -> None:
        for name, mine, theirs in zip(TICK_FIELDS, out, recorded, strict=True):
            if mine == theirs:
                continue
            both_float = isinstance(mine, float) and isinstance(theirs, float)
            if both_float and math.isnan(mine) and math.isnan(theirs):
                continue
            self.diverge(Divergence(*index, time_s, name, theirs, mine))

    def command(self, rec: list[Any], index: tuple[str, int]) -> None:
        self.report.commands += 1
        time_s, source, message, result, code, counts, failures, may_release = rec[1:9]
        cls = _COMMAND_TYPES.get(message.get("type"))
        if cls is None:
            kind = message.get("type")
            raise RecordingError(f"{index[0]} record {index[1]}: unknown command type {kind!r}")
        self.driver.load([tuple(counts)] if counts is not None else [], False, failures)
        answer = self.core.command(cls.model_validate(message), source, time_s, may_release)
        mine = ("refused", answer.code) if isinstance(answer, Refused) else ("ack", None)
        if mine != (result, code):
            self.diverge(Divergence(*index, time_s, "answer", (result, code), mine))

    def tick_error(self, rec: list[Any], index: tuple[str, int]) -> None:
        self.report.ticks += 1
        self.report.tick_errors += 1
        time_s, failures, _message, counts = rec[1:5]
        self._interval(time_s)
        self.driver.load([tuple(counts)] if counts is not None else [], False, failures)
        if self.core.tick(time_s) is not None:
            self.diverge(Divergence(*index, time_s, "tick", "a fault", "an output"))
            self.report.diverged_ticks += 1
