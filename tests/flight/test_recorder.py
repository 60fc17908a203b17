"""The flight recorder and its replay, on the core in lock-step (no sockets, simulated time).

What a user relies on: a recording holds every tick, command and camera frame; a replay of
it reproduces every output exactly, and says where it does not (a changed input is
found); files rotate under a size bound, each replays on its own; a stalled disk never
blocks the tick (data is dropped and counted instead).
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import msgpack
import pytest

from racbotd.flight.format import FILE_SUFFIX, RecordingError, load_recording
from racbotd.flight.recorder import FlightRecorder
from racbotd.flight.replay import replay_recording
from racbotd.flight.writer import RecordingWriter
from racbotd.motion import Accepted
from tests.daemon.test_core import Rig


def _recorded_rig(max_file_bytes: int = 1 << 30, sink=None) -> Rig:
    rig = Rig()
    recorder = FlightRecorder(
        rig.config.model_dump(mode="json"), rig.config.robot.id, max_file_bytes, sink=sink
    )
    rig.core.recorder = recorder
    recorder.begin_file(0.0, rig.core.snapshot())  # as RobotCore.start does
    return rig


def _write(chunks: list[tuple[int, bytes]], directory: Path) -> list[Path]:
    """The chunks as the writer would lay them out: one file per index."""
    paths: dict[int, Path] = {}
    for index, data in chunks:
        path = paths.setdefault(index, directory / f"run-{index:04d}{FILE_SUFFIX}")
        with path.open("ab") as handle:
            handle.write(data)
    return [paths[i] for i in sorted(paths)]


class _FailingOnce:
    """The card driver, whose ``method`` raises OSError the first time it is called."""

    def __init__(self, driver: object, method: str) -> None:
        self._driver = driver
        self._method = method

    def __getattr__(self, name: str) -> object:
        attr = getattr(self._driver, name)
        if name != self._method:
            return attr

        def failing(*args: object) -> object:
            if self._method:
                self._method = ""
                raise OSError(5, "injected bus error")
            return attr(*args)

        return failing


def _eventful_run(rig: Rig) -> None:
    """Every kind of input: velocity, trajectory, point, kick, halt, a card fault, vision."""
    rig.drive(0.6)
    assert isinstance(rig.command(rig.trajectory_msg((0.6, 0.2), (0.9, 0.3))), Accepted)
    rig.run(0.5)
    rig.command(rig.kick_msg(0.5))
    rig.run(0.05)
    rig.command(rig.kick_msg(0.5))  # refused: recharging
    # The card's PWM write raises once: fault, then a command clears it.
    rig.core.driver = _FailingOnce(rig.core.driver, "write_pwm")
    rig.tick()
    assert rig.core.mode == "fault"
    rig.run(0.05)
    assert isinstance(rig.command(rig.point_msg(0.5, 0.5, 1.0)), Accepted)
    rig.run(0.6)
    rig.command(rig.halt_msg())
    rig.run(0.3)


def test_a_recording_holds_every_tick_command_and_frame_and_replays_identically(tmp_path):
    rig = _recorded_rig()
    _eventful_run(rig)
    rig.core.recorder.flush()
    [path] = _write(rig.core.recorder.chunks, tmp_path)

    recording = load_recording(str(path))
    core = rig.core
    # One tick record per tick that produced an output, one error record for the fault.
    assert recording.tick_count + len(recording.errors) == core.counters.ticks
    assert len(recording.errors) == 1 and "write_pwm" in recording.errors[0][1]
    assert len(recording.commands) == core.counters.commands
    assert [c.result for c in recording.commands].count("refused") == core.counters.refusals
    assert len(recording.vision) == core.counters.vision_frames
    ticks = recording.ticks
    assert ticks["x_m"][-1] == core.last_output.x_m  # the last estimate, bit for bit
    assert ticks["pwm_word_left"].max() > 0 and ticks["fault"].dtype == bool
    assert recording.vision[-1].pose is not None  # this robot's observation

    report = replay_recording(str(path))
    assert report.identical, report.summary()
    assert report.ticks == core.counters.ticks and report.tick_errors == 1
    assert report.commands == core.counters.commands
    assert report.frames == core.counters.vision_frames


def test_a_dead_card_replays_its_fault_and_the_hands_off_ticks(tmp_path):
    rig = _recorded_rig()
    rig.drive(0.4)
    rig.backend.window.close()  # every card access raises from now on
    rig.run(0.2)
    rig.command(rig.velocity())  # refused: fault_active
    rig.core.recorder.flush()
    assert rig.core.card_dead
    [path] = _write(rig.core.recorder.chunks, tmp_path)
    errors = load_recording(str(path)).errors
    assert "latch_and_read_counts" in errors[0][1] and "clear_all_pwm" in errors[0][1]
    report = replay_recording(str(path))
    assert report.identical, report.summary()


def test_replay_finds_a_changed_input_and_names_the_first_output_it_changes(tmp_path):
    rig = _recorded_rig()
    rig.drive(0.5)
    rig.core.recorder.flush()
    [path] = _write(rig.core.recorder.chunks, tmp_path)
    objects = list(msgpack.Unpacker(path.open("rb"), raw=False, strict_map_key=False))
    ticks = [i for i, obj in enumerate(objects) if isinstance(obj, list) and obj[0] == "T"]
    victim = objects[ticks[len(ticks) // 2]]
    victim[2] += 40  # the left counter read 40 counts higher than it was
    tampered = tmp_path / f"tampered{FILE_SUFFIX}"
    with tampered.open("wb") as handle:
        for obj in objects:
            handle.write(msgpack.packb(obj, use_bin_type=True))

    report = replay_recording(str(tampered))
    assert not report.identical
    assert report.first is not None and report.first.record == ticks[len(ticks) // 2]
    assert report.first.time_s == victim[1]
    assert report.diverged_ticks >= 1 and "DIVERGED" in report.summary()


def test_files_rotate_under_the_size_bound_and_each_replays_on_its_own(tmp_path):
    max_file = 200_000  # ~0.5 s of ticks per file
    rig = _recorded_rig(max_file_bytes=max_file)
    rig.drive(1.5)
    rig.core.recorder.flush()
    paths = _write(rig.core.recorder.chunks, tmp_path)
    assert len(paths) >= 3
    for path in paths:
        # A file is its snapshot, then records up to the bound: one tick of slack.
        snapshot = len(rig.core.snapshot())
        assert os.path.getsize(path) < snapshot * 1.5 + max_file + 1000
        report = replay_recording(str(path))
        assert report.identical, (path, report.summary())
        assert report.ticks > 100
    # The files of the run, in order, replay as one.
    whole = replay_recording([str(p) for p in paths])
    assert whole.identical and whole.ticks == rig.core.counters.ticks


def test_writer_keeps_the_directory_under_its_budget_deleting_the_oldest(tmp_path):
    old = tmp_path / f"racbotd-old{FILE_SUFFIX}"
    old.write_bytes(b"x" * 300_000)
    os.utime(old, (1, 1))  # the oldest recording in the directory
    writer = RecordingWriter(
        str(tmp_path),
        "run",
        max_file_bytes=100_000,
        max_total_bytes=350_000,
        # Lock-step runs ~30x faster than real time and starves the writer thread of the
        # GIL: a generous queue, this test is about the budget (drops are tested below).
        max_pending_bytes=256 << 20,
    )
    try:
        rig = _recorded_rig(max_file_bytes=100_000, sink=writer.submit)
        rig.drive(2.0)
        rig.core.recorder.flush()
    finally:
        writer.close()
    files = sorted(tmp_path.glob(f"*{FILE_SUFFIX}"))
    assert not old.exists() and writer.stats.files_deleted >= 1
    # The budget holds, give or take one snapshot (~110 kB) per kept file.
    assert sum(f.stat().st_size for f in files) <= 350_000 + 110_000 * 1.5 * len(files)
    assert writer.stats.write_errors == 0 and writer.stats.chunks_dropped == 0
    # What is left is the newest part of the run, and its files replay.
    newest = max(files, key=lambda f: f.name)
    assert replay_recording(str(newest)).identical


def test_a_stalled_disk_never_blocks_submit_data_is_dropped_counted_and_a_new_file_follows(
    tmp_path, monkeypatch
):
    stall = threading.Event()
    real_write = os.write

    def stalled_write(fd: int, data: bytes) -> int:
        stall.wait(10.0)  # the flash card hangs
        return real_write(fd, data)

    monkeypatch.setattr("racbotd.flight.writer.os.write", stalled_write)
    writer = RecordingWriter(
        str(tmp_path),
        "run",
        max_file_bytes=1 << 30,
        max_total_bytes=1 << 31,
        max_pending_bytes=300_000,
    )
    try:
        rig = _recorded_rig(sink=writer.submit)
        slowest = 0.0
        for _ in range(3000):
            start = time.perf_counter()
            rig.tick()
            slowest = max(slowest, time.perf_counter() - start)
        # Ticks kept running (a blocked submit would hang here for 10 s).
        assert slowest < 1.0
        assert writer.stats.chunks_dropped > 0 and writer.stats.bytes_dropped > 0
        assert writer.take_dropped() and not writer.take_dropped()
        rig.core.recorder.request_rotation()
        index = rig.core.recorder.file_index
        rig.tick()
        assert rig.core.recorder.file_index == index + 1  # a new file, with a snapshot
    finally:
        stall.set()
        writer.close()


def test_unreadable_files_are_clear_errors(tmp_path):
    junk = tmp_path / f"junk{FILE_SUFFIX}"
    junk.write_bytes(msgpack.packb({"hello": 1}))
    with pytest.raises(RecordingError, match="not a flight recording"):
        load_recording(str(junk))
    with pytest.raises(RecordingError, match="cannot open"):
        load_recording(str(tmp_path / "missing.rec"))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(RecordingError, match="no flight recording"):
        load_recording(str(empty))


def test_a_file_cut_mid_record_loads_up_to_the_cut(tmp_path):
    """The daemon killed mid-write: the last record is partial; the rest is read."""
    rig = _recorded_rig()
    rig.drive(0.3)
    rig.core.recorder.flush()
    [path] = _write(rig.core.recorder.chunks, tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[:-1000])  # the last few records, the last one partly
    recording = load_recording(str(path))
    assert 0 < recording.tick_count < rig.core.counters.ticks
    assert replay_recording(str(path)).identical


def test_the_default_directory_follows_systemd_then_xdg_then_home():
    from racbotd.flight.writer import default_directory

    assert default_directory({"STATE_DIRECTORY": "/var/lib/racbotd"}) == (
        "/var/lib/racbotd/recordings"
    )
    assert default_directory({"XDG_STATE_HOME": "/x/state", "HOME": "/h"}) == (
        "/x/state/racbotd/recordings"
    )
    assert default_directory({"HOME": "/h"}) == "/h/.local/state/racbotd/recordings"


def test_replay_reports_the_loops_longest_stalls(tmp_path):
    """A loop stalled for 40 ms (the process was not scheduled) is the recording's longest
    tick interval, at the tick that ended it: how a field-side stall is found afterwards."""
    rig = _recorded_rig()
    rig.drive(0.3)
    rig.stall(0.04)
    ended = rig.t + 0.001
    rig.run(0.1)
    rig.core.recorder.flush()
    [path] = _write(rig.core.recorder.chunks, tmp_path)
    report = replay_recording(str(path))
    at_s, gap_s = report.longest_gaps[0]
    assert gap_s == pytest.approx(0.041) and at_s == pytest.approx(ended)
    assert all(g == pytest.approx(0.001) for _, g in report.longest_gaps[1:])
    assert "41.0 ms" in report.summary()
