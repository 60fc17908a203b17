"""A flight recording into an MCAP file of Foxglove channels, streamed (``racbotctl export``).

The recording's files are walked once, record by record, through the offline replay of
the soft side (:func:`racbotd.flight.replay.replay_recording` with an observer): the soft
core it rebuilds is what gives the estimate's covariance, the reference and the virtual points,
which a recording holds only as the soft side's inputs. What is written
(:mod:`racbotd.foxglove.messages` has the table):

- every ``T`` record as ``P/tick`` (the recorded values, bit for bit);
- each ``C`` record as ``P/command`` (a refused one also as a ``P/log`` line), each ``V``
  and ``U`` record as ``P/camera`` (and ``P/vision_pose``), each ``H`` record as
  ``P/event`` and ``P/log``, each ``G`` record as ``P/true_pose``;
- at ``rate_hz``, the soft core's Telemetry after a tick as ``P/telemetry``,
  ``P/odometry``, ``P/pose``, ``P/tf`` and ``P/scene``: at the first tick, then at the
  first tick at or after each time of a ``1 / rate_hz`` grid from it (a gap in the ticks
  starts a new grid);
- ``/field`` at the start and every ``FIELD_PERIOD_S`` of robot time (a viewer that seeks
  keeps the lines), and the recording's header as MCAP metadata ``racbotd``.

Memory stays bounded: the replay holds one record and the cores' state, the MCAP writer
one chunk. The output is written to ``OUT.part`` and renamed at the end: an export that
fails leaves no half file.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from racbotd.flight.format import (
    RecordingError,
    observation,
    read_start,
    recording_files,
)
from racbotd.foxglove import messages as fm

__all__ = ["DEFAULT_RATE_HZ", "ExportProgress", "ExportSummary", "export_mcap", "resolve_files"]

DEFAULT_RATE_HZ = 50.0
"""Telemetry-derived channels per second of robot time [Hz]: smooth 3D and plot panels at
about a tenth of the tick channel's messages."""
PROGRESS_EVERY = 5000
"""Records between two progress reports."""


@dataclass
class ExportProgress:
    """Where an export stands (handed to the progress callback)."""

    file_index: int  # 0-based, of ``files``
    files: int
    robot_time_s: float  # since the recording's first snapshot
    messages: int


@dataclass
class ExportSummary:
    """What an export wrote: messages per topic, the time span, the replay's verdict."""

    output: str
    files: list[str]
    messages: dict[str, int] = field(default_factory=dict)
    duration_s: float = 0.0
    replay_identical: bool = True
    replay_divergences: int = 0

    @property
    def total(self) -> int:
        """Messages written."""
        return sum(self.messages.values())


def resolve_files(paths: list[str]) -> list[str]:
    """The recording files ``paths`` name (a directory: its newest run), checked to be
    flight recordings of one run and in file order; RecordingError otherwise."""
    files: list[str] = []
    for path in paths:
        if not os.path.exists(path):
            raise RecordingError(f"{path}: no such file or directory")
        files.extend(recording_files(path))
    headers = {f: read_start(f)[0] for f in files}
    runs = {h.get("run_id") for h in headers.values()}
    if len(runs) > 1:
        raise RecordingError(
            "the files are of different daemon runs: export the files of one run "
            f"(run ids {', '.join(sorted(str(r) for r in runs))})"
        )
    return sorted(dict.fromkeys(files), key=lambda f: int(headers[f].get("file_index", 0)))


def export_mcap(
    paths: list[str],
    output: str,
    rate_hz: float = DEFAULT_RATE_HZ,
    prefix: str = "/racbot",
    progress: Callable[[ExportProgress], None] | None = None,
) -> ExportSummary:
    """Export the recording ``paths`` name into the MCAP file ``output`` (see the module
    docstring). RecordingError: not a readable recording; OSError: the output."""
    from mcap_protobuf.writer import Writer

    from racbotd.flight.replay import replay_recording

    if not rate_hz > 0.0:
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    files = resolve_files(paths)
    header, start_s = read_start(files[0])
    if start_s is None:
        raise RecordingError(f"{files[0]}: no snapshot after the header (an empty recording)")
    summary = ExportSummary(output=output, files=files)
    part = output + ".part"
    handle = open(part, "wb")  # noqa: SIM115 (closed in finally, renamed on success)
    try:
        writer = Writer(handle)
        writer.add_metadata("racbotd", _metadata(header, files))
        walker = _Walker(writer, header, start_s, rate_hz, prefix, files, summary, progress)
        walker.write(fm.field_message(start_s, walker.clock_offset_s))
        report = replay_recording(files, observer=walker.observe, hard=False)
        writer.finish()
        handle.close()
        os.replace(part, output)
    except BaseException:
        handle.close()
        with contextlib.suppress(OSError):
            os.unlink(part)
        raise
    summary.duration_s = walker.last_time_s - start_s
    summary.replay_identical = report.identical
    summary.replay_divergences = report.divergences
    return summary


def _metadata(header: dict[str, Any], files: list[str]) -> dict[str, str]:
    """The recording's header as MCAP metadata (strings): provenance of the export."""
    return {
        "format": str(header.get("format")),
        "format_version": str(header.get("format_version")),
        "racbotd_version": str(header.get("racbotd_version")),
        "robot_id": str(header.get("robot_id")),
        "run_id": str(header.get("run_id")),
        "created_unix_s": repr(header.get("created_unix_s")),
        "files": json.dumps([os.path.basename(f) for f in files]),
        "config": json.dumps(header.get("config"), sort_keys=True),
    }


class _Walker:
    """The replay's observer: each record into its messages, the sampled Telemetry."""

    def __init__(
        self,
        writer: Any,
        header: dict[str, Any],
        start_s: float,
        rate_hz: float,
        prefix: str,
        files: list[str],
        summary: ExportSummary,
        progress: Callable[[ExportProgress], None] | None,
    ) -> None:
        self.writer = writer
        self.channels = fm.Channels(prefix)
        self.robot_id = int(header.get("robot_id", 0))
        # CLOCK_MONOTONIC -> Unix time: the first file was created at its snapshot.
        self.clock_offset_s = float(header.get("created_unix_s", 0.0)) - start_s
        self.start_s = start_s
        self.period_s = 1.0 / rate_hz
        self.next_sample_s = -float("inf")
        self.next_field_s = start_s + fm.FIELD_PERIOD_S  # the first went out at the start
        self.last_time_s = start_s
        self.files = files
        self.summary = summary
        self.progress = progress
        self.records = 0
        self.seq = 0

    def write(self, out: fm.Out) -> None:
        self.writer.write_message(
            out.topic, out.message, log_time=out.log_time_ns, publish_time=out.log_time_ns
        )
        counts = self.summary.messages
        counts[out.topic] = counts.get(out.topic, 0) + 1

    def observe(self, index: tuple[str, int], rec: list[Any], soft: Any) -> None:
        kind, ch, offset = rec[0], self.channels, self.clock_offset_s
        outs: list[fm.Out]
        if kind == "T":
            tick = fm.tick_message(ch, rec[1:], offset)
            outs = [tick]
            t = tick.message.time_s
            self.last_time_s = t
            if t >= self.next_field_s:
                self.next_field_s += fm.FIELD_PERIOD_S
                outs.append(fm.field_message(t, offset))
            if t >= self.next_sample_s:
                self.next_sample_s += self.period_s
                if self.next_sample_s <= t:  # the first sample, or after a gap: from here
                    self.next_sample_s = t + self.period_s
                self.seq += 1
                tel = soft.telemetry(self.seq, t, None)
                if tel is not None:
                    outs += fm.telemetry_messages(ch, tel, offset, observations=False)
        elif kind == "C":
            outs = fm.command_message(ch, rec[1], rec[2], rec[3], rec[4], rec[5], offset)
        elif kind == "V":
            pose = observation(rec[2], self.robot_id)
            outs = fm.camera_message(ch, rec[1], rec[2], pose, offset)
        elif kind == "U":
            frame = {"capture_time_s": rec[2]}
            outs = fm.camera_message(ch, rec[1], frame, (rec[3], rec[4], rec[5]), offset)
        elif kind == "H":
            outs = fm.event_messages(ch, rec[1:], offset)
        elif kind == "G":
            ns = fm.time_ns(rec[1], offset)
            outs = [fm.Out(ch.topic("true_pose"), ns, fm.pose_in_frame(ns, *rec[2:5]))]
        else:  # R (the hard side's), M, P, X (inputs the replay used): nothing of their own
            outs = []
        for out in outs:
            self.write(out)
        self.records += 1
        if self.progress is not None and self.records % PROGRESS_EVERY == 0:
            self.progress(
                ExportProgress(
                    file_index=self.files.index(index[0]) if index[0] in self.files else 0,
                    files=len(self.files),
                    robot_time_s=self.last_time_s - self.start_s,
                    messages=self.summary.total,
                )
            )
