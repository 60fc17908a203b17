"""The flight recorder and its replay, on both cores in lock-step (no sockets, simulated time).

What a user relies on: a recording holds every tick, control-loop event, message to the
control loop, command and camera frame; a replay of it reproduces every one of them exactly
(both cores rebuilt from the recorded configuration and snapshot, no pickle), and says where
it does not (a changed input is found at its record); files rotate under a size bound, each
replays on its own; the daemon's own order of records (tick record before the pass's
events) replays as the lock-step one does; a stalled disk never blocks the tick (data is
dropped and counted instead, and the hole is seen).
"""

from __future__ import annotations

import collections
import math
import os
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

import protocol
import racbotd.ctl
from racbotd.control import VisionSample
from racbotd.daemon.core import SoftCore
from racbotd.estimation import OdometryVisionEKF
from racbotd.flight.format import (
    FILE_SUFFIX,
    FORMAT_NAME,
    TICK_FIELDS,
    TICK_INPUT_FIELDS,
    RecordingError,
    iter_file,
    load_recording,
)
from racbotd.flight.recorder import FlightRecorder, write_chunks
from racbotd.flight.replay import replay_recording
from racbotd.flight.writer import RecordingWriter
from racbotd.motion import Accepted, PlanJob
from racbotd.realtime.core import HardCore
from racbotd.realtime.records import TickRecord, TickTiming
from sim.lockstep import Lockstep
from tests.flight._runs import DT, FRAME_EVERY
from tests.flight._runs import RecordedRun as _Run
from tests.flight._runs import config as _config
from tests.flight._runs import eventful as _eventful


@pytest.fixture(scope="module")
def eventful_run() -> _Run:
    run = _Run()
    _eventful(run)
    return run


def test_every_input_is_recorded_and_the_run_replays_identically(eventful_run, tmp_path):
    run = eventful_run
    [path] = run.save(tmp_path)
    counters = run.soft.counters

    recording = load_recording(str(path))
    assert recording.tick_count == counters.ticks
    assert set(recording.ticks) == {*TICK_INPUT_FIELDS, *TICK_FIELDS}
    assert recording.ticks["x_m"][-1] == run.soft.last_output.x_m  # bit for bit
    assert recording.ticks["counts_left"].dtype == np.int64
    assert recording.ticks["fault"].dtype == bool and recording.ticks["status"].max() == 1
    assert len(recording.commands) == counters.commands
    assert [c.result for c in recording.commands].count("refused") == counters.refusals
    assert len(recording.vision) == counters.vision_frames + 3  # and the 3 fused samples
    names = [e[0] for e in recording.events]
    for name in ("fault", "fault_cleared", "halt", "deadman"):
        assert name in names, name
    [(_, failures, reason)] = recording.errors
    [(stage, text)] = failures.items()  # the card access that raised, and how
    assert stage in ("latch_and_read_counts", "write_pwm") and text.startswith(
        "RegisterAccessError: "
    )
    assert recording.faults == [(recording.errors[0][0], reason)]
    assert len(recording.truth) > 50

    report = replay_recording(str(path))
    assert report.identical, report.summary()
    assert report.ticks == counters.ticks and report.tick_errors == 1
    assert report.commands == counters.commands
    assert report.frames == counters.vision_frames + 3
    assert report.messages > counters.vision_frames  # a correction per fused frame, and more


@pytest.mark.slow
def test_rotated_files_each_replay_alone_and_as_one(tmp_path):
    max_file = 150_000
    run = _Run(max_file_bytes=max_file)
    _eventful(run)
    paths = run.save(tmp_path)
    assert len(paths) >= 5
    for path in paths:
        objects = list(iter_file(str(path)))
        header, snapshot = objects[0], objects[1]
        assert header["format"] == FORMAT_NAME and snapshot[0] == "S"
        opening = sum(  # header, snapshot, carried messages: the file's first chunk
            len(msgpack.packb(obj, use_bin_type=True))
            for obj in objects[: next(i for i, o in enumerate(objects) if i and o[0] == "N")]
        )
        # A file is its opening, then records up to the bound (and the tick that passed it).
        assert os.path.getsize(path) < opening + max_file + 5_000
        report = replay_recording(str(path))
        assert report.identical, (path.name, report.summary())
        assert report.ticks > 100
    # The directory: file by file, each file's starting state checked against the replay's.
    whole = replay_recording(str(tmp_path))
    assert whole.identical, whole.summary()
    assert whole.ticks == run.soft.counters.ticks and len(whole.files) == len(paths)
    # A file's starting state that is not where the previous file's replay arrived is found.
    objects = list(iter_file(str(paths[2])))
    objects[1][2]["soft"]["counters"][0] += 1  # ticks
    _rewrite(paths[2], objects)
    assert replay_recording(str(paths[2])).identical  # alone: it starts there
    report = replay_recording(str(tmp_path))
    # At its start, and at the next file's (the replay went on from the tampered state).
    assert report.divergences == 2 and report.first is not None
    assert (report.first.file, report.first.record) == (str(paths[2]), 1)
    assert report.first.what == "snapshot:soft.counters[0]"


def test_a_tampered_counter_read_is_found_at_its_record(eventful_run, tmp_path):
    [path] = eventful_run.save(tmp_path)
    objects = list(iter_file(str(path)))
    ticks = [i for i, obj in enumerate(objects) if isinstance(obj, list) and obj[0] == "T"]
    at = TICK_INPUT_FIELDS.index("counts_left") + 1
    victim = objects[ticks[len(ticks) // 2]]
    victim[at] += 40  # the left counter read 40 counts higher than it was
    tampered = _rewrite(tmp_path / f"tampered{FILE_SUFFIX}", objects)

    report = replay_recording(str(tampered))
    assert not report.identical
    first = report.first
    assert first is not None and first.record == ticks[len(ticks) // 2]
    assert first.time_s == victim[TICK_INPUT_FIELDS.index("time_s") + 1]
    assert first.what in (*TICK_INPUT_FIELDS, *TICK_FIELDS)  # the odometry, an output
    assert report.diverged_ticks >= 1 and "DIVERGED" in report.summary()


@pytest.mark.slow
def test_a_tampered_message_answer_or_event_is_found(eventful_run, tmp_path):
    [path] = eventful_run.save(tmp_path)
    objects = list(iter_file(str(path)))
    kinds = [obj[0] if isinstance(obj, list) else None for obj in objects]

    def tampered(change: Any) -> Any:
        copy = msgpack.unpackb(msgpack.packb(objects, use_bin_type=True), raw=False)
        where = change(copy)
        report = replay_recording(str(_rewrite(tmp_path / f"t{where}{FILE_SUFFIX}", copy)))
        assert not report.identical and report.first is not None
        assert report.first.record == where, report.first.describe()
        return report.first.what

    def correction(objs: list[Any]) -> int:
        i = next(i for i, k in enumerate(kinds) if k == "M" and objs[i][2] == "correction")
        objs[i][4] = math.nextafter(objs[i][4], math.inf)  # one ulp in x
        return i

    def answer(objs: list[Any]) -> int:
        i = next(i for i, k in enumerate(kinds) if k == "C" and objs[i][4] == "refused")
        objs[i][4], objs[i][5] = "ack", None
        return i

    def deadman(objs: list[Any]) -> int:
        i = next(i for i, k in enumerate(kinds) if k == "H" and objs[i][1] == "deadman")
        objs[i][4] += 1e-9  # the quiet time it reports
        return i

    assert tampered(correction) == "message:correction"
    assert tampered(answer) == "answer"
    assert tampered(deadman) == "event:deadman"


def _rewrite(path: Path, objects: list[Any]) -> Path:
    with path.open("wb") as handle:
        for obj in objects:
            handle.write(msgpack.packb(obj, use_bin_type=True))
    return path


def test_both_cores_state_round_trips_through_msgpack_bit_for_bit(eventful_run):
    sim = eventful_run.sim
    for core, fresh in ((sim.soft, SoftCore(sim.config)), (sim.hard, HardCore(sim.config, None))):
        data = msgpack.packb(core.state(), use_bin_type=True)
        fresh.restore(msgpack.unpackb(data, raw=False))
        assert msgpack.packb(fresh.state(), use_bin_type=True) == data


def test_a_restored_estimator_continues_bit_for_bit():
    """The EKF restored from msgpack goes on exactly as the original: ticks, late frames
    that split a record, an outlier, a relocation."""
    config = _config()
    a = OdometryVisionEKF(config.estimator, config.control.geometry)
    a.reset(None, 0.0)
    rng = np.random.default_rng(1)

    def feed(ekf: OdometryVisionEKF, k0: int, k1: int, offset: float) -> list[Any]:
        out = []
        x = y = h = 0.0
        for k in range(k0, k1):
            t = k * DT
            dl, dr = 0.0003 + 1e-5 * math.sin(k / 50), 0.00031
            out.append(ekf.propagate(dl, dr, t))
            if k % 16 == 0:
                x, y, h = 0.0003 * k, 0.00001 * k, 0.001 * k
                late = t - 0.0423  # mid-record: a split
                out.append(ekf.correct(VisionSample(late, x + offset, y, h)))
                out.append(ekf.status())
        return out

    feed(a, 1, 600, 0.0)
    b = OdometryVisionEKF(config.estimator, config.control.geometry)
    b.restore(msgpack.unpackb(msgpack.packb(a.snapshot(), use_bin_type=True), raw=False))
    offset = float(rng.uniform(0.3, 0.5))  # relocation
    assert feed(a, 600, 1200, offset) == feed(b, 600, 1200, offset)
    assert a.relocations >= 1
    assert msgpack.packb(a.snapshot()) == msgpack.packb(b.snapshot())


@pytest.mark.slow
def test_version_1_garbage_and_truncated_files(eventful_run, tmp_path, capsys):
    [path] = eventful_run.save(tmp_path / "run")
    objects = list(iter_file(str(path)))
    old = dict(objects[0], format_version=1)
    v1 = _rewrite(tmp_path / f"v1{FILE_SUFFIX}", [old, *objects[1:]])
    with pytest.raises(RecordingError, match=r"format version 1,.*replay it with the racbotd"):
        replay_recording(str(v1))
    with pytest.raises(RecordingError, match="format version 1"):
        load_recording(str(v1))
    (tmp_path / "old").mkdir()
    v1.rename(tmp_path / "old" / v1.name)
    v1 = tmp_path / "old" / v1.name
    with pytest.raises(RecordingError, match="format version 1"):  # a directory of them
        replay_recording(str(tmp_path / "old"))
    junk = tmp_path / f"junk{FILE_SUFFIX}"
    junk.write_bytes(b"\x93\x01\x02")
    for bad in (v1, junk):
        assert racbotd.ctl.main(["replay", str(bad)]) == 2
    assert "not a flight recording" in capsys.readouterr().err
    # CLI: 0 identical, 1 diverged.
    assert racbotd.ctl.main(["replay", str(path)]) == 0
    assert "identical" in capsys.readouterr().out
    at = TICK_INPUT_FIELDS.index("counts_right") + 1
    for obj in objects[len(objects) // 2 :]:
        if isinstance(obj, list) and obj[0] == "T":
            obj[at] += 1  # the right counter one count off from half way on
    changed = _rewrite(tmp_path / f"changed{FILE_SUFFIX}", objects)
    assert racbotd.ctl.main(["replay", "--json", str(changed)]) == 1
    assert '"identical": false' in capsys.readouterr().out
    # The daemon killed mid-write: the last record is partial; the rest is read and replays.
    data = path.read_bytes()
    path.write_bytes(data[:-1000])
    recording = load_recording(str(path))
    assert 0 < recording.tick_count < eventful_run.soft.counters.ticks
    assert replay_recording(str(path)).identical


def test_a_dropped_chunk_ends_the_files_replay_without_a_divergence(tmp_path):
    run = _Run(max_file_bytes=400_000)
    run.run(0.3)
    run.run(1.2, repeat=run.velocity)
    run.tap.recorder.flush()
    chunks = run.tap.recorder.chunks
    first_file = [i for i, (index, _) in enumerate(chunks) if index == 0]
    assert len(first_file) > 3
    del chunks[first_file[2]]  # the writer dropped it
    paths = write_chunks(chunks, str(tmp_path), "holes")
    report = replay_recording(str(tmp_path))
    assert report.identical, report.summary()
    assert report.holes == 1 and "writer dropped data" in report.summary()
    assert report.ticks < run.soft.counters.ticks
    assert replay_recording(paths[1]).identical  # the next file starts afresh


def test_tick_records_the_soft_side_never_got_pause_only_the_control_loops_replay(tmp_path):
    run = _Run()
    run.run(0.3)
    run.command(run.velocity())
    on_tick = run.soft.on_tick
    run.soft.on_tick = lambda _record: None  # the channel was full: 20 records lost
    run.run(0.02)
    run.soft.on_tick = on_tick
    run.soft.on_event(["dropped", run.t, 20])  # as the control loop reports them
    run.run(0.3, repeat=run.velocity)
    [path] = run.save(tmp_path)
    report = replay_recording(str(path))
    assert report.identical, report.summary()
    assert report.paused > 250 and "dropped 20 tick record(s)" in report.summary()


def test_the_longest_stalls_are_reported(tmp_path):
    """A loop held up for 40 ms is the recording's longest tick interval, at the tick that
    ended it: how a field-side stall is found afterwards."""
    run = _Run()
    run.run(0.3)
    run.sim.stall(0.04)
    ended = run.t + DT
    run.run(0.1)
    [path] = run.save(tmp_path)
    report = replay_recording(str(path))
    assert report.identical, report.summary()
    at_s, gap_s = report.longest_gaps[0]
    assert gap_s == pytest.approx(0.041) and at_s == pytest.approx(ended)
    assert all(g == pytest.approx(0.001) for _, g in report.longest_gaps[1:])
    assert "41.0 ms" in report.summary()


# --- the daemon's order of records ------------------------------------------------------------
class _LiveOrder:
    """The two cores driven in the live daemon's order, recorded as its shell records them.

    The control loop handles what the soft side sent (at a time before the pass's tick),
    then ticks; its tick record reaches the soft side before that pass's events
    (racbotd.realtime.process), so a Halt handled before a tick is reported after it, and a
    snapshot taken before a tick opens the file after it. The soft side flushes its outbox
    after every call and records as racbotd.daemon.service does.
    """

    def __init__(self) -> None:
        self.config = _config()
        self.sim = sim = Lockstep(self.config, seed=5, localised=False)
        self.hard, self.soft = sim.hard, sim.soft
        self.rec = FlightRecorder(self.config.model_dump(mode="json"), 0, 1 << 40)
        self.channel: list[list[Any]] = []  # soft -> hard, not yet handled
        self.silent = False  # the soft side sends nothing (a stalled soft side)
        self.lag = 0  # passes of the control loop the soft side is behind
        self.inbox: collections.deque[list[tuple[str, Any]]] = collections.deque()
        self.seq = 0
        self.k = 0
        self._flush()  # the start's correction, before the first file: carried over
        self._events()  # started, then the snapshot: the first file

    def _flush(self) -> None:
        for message in self.soft.outbox:
            self.rec.sent(message, True)
            self.channel.append(message)
        self.soft.outbox.clear()

    def _events(self) -> None:
        events = list(self.hard.events)
        self.hard.events.clear()
        self._receive([("H", event) for event in events])

    def _receive(self, records: list[tuple[str, Any]]) -> None:
        """The soft side takes what the control loop sent (in order), as the shell does."""
        for kind, item in records:
            if kind == "T":
                self.soft.on_tick(item)
                self.rec.tick(item)
            else:
                self.rec.event(item)
                if item[0] == "snapshot":
                    self.rec.begin_file(item[1], {"hard": item[2], "soft": self.soft.state()})
                self.soft.on_event(item)
            self._flush()

    def tick(self, frame: bool = True) -> None:
        self.k += 1
        t = self.k * DT
        self.sim.robot.advance(DT)
        self.sim.tick_index = self.k
        if not self.silent:
            for message in self.channel:
                self.hard.handle(message, t - 0.0003)
            self.channel.clear()
            self.hard.soft_alive(t - 0.0002)  # an "alive" (not recorded)
        inputs, out = self.hard.tick(t)
        record = TickRecord(TickTiming(t - 0.00001, 0, 42.0), inputs, out)
        events = list(self.hard.events)
        self.hard.events.clear()
        # The tick record first, then the pass's events (racbotd.realtime.process); the
        # soft side may be ``lag`` passes behind.
        self.inbox.append([("T", record), *(("H", e) for e in events)])
        while len(self.inbox) > self.lag:
            self._receive(self.inbox.popleft())
        if frame and (self.k % FRAME_EVERY == 0 or self.lag):
            x, y, h = self.sim.robot.plant.pose()
            obs = protocol.Observation(robot_id=0, x_m=x, y_m=y, heading_rad=h)
            vf = protocol.VisionFrame(
                seq=self.k, frame=self.k, capture_time_s=t, observations=[obs]
            )
            self.rec.vision(t + 0.0001, self.soft.frame_record(vf))
            self.soft.vision_frame(vf, t + 0.0001)
            self._flush()

    def run(self, duration_s: float) -> None:
        for _ in range(round(duration_s / DT)):
            self.tick()

    def command(self, message: protocol.Command) -> Any:
        now = self.k * DT + 0.0004
        self.rec.execute(now, "brain", message, True)
        result = self.soft.command(message, "brain", now)
        self._flush()
        if isinstance(result, PlanJob):
            while not result.advance():
                pass
            result = self.soft.finish(result)
        self.rec.command(now, "brain", message, result)
        self._flush()
        return result

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def request_snapshot(self) -> None:
        """As the shell's watchdog does: the request, then a correction on its way."""
        self.channel.append(["snapshot"])
        self.rec.rotation_requested()
        sample = self.soft.last_vision  # the same pose again: a new correction
        self.rec.fused(self.k * DT, tuple(sample))
        self.soft.fuse(sample)
        self._flush()


def test_the_daemons_own_order_of_records_replays_identically(tmp_path):
    live = _LiveOrder()
    live.run(0.2)
    point = protocol.SetPoint(seq=live.next_seq(), stamp_s=0.0, x_m=0.4, y_m=0.2)
    assert isinstance(live.command(point), Accepted)
    live.run(0.3)
    live.silent = True  # the soft side goes quiet: the control loop stops the robot itself
    live.run(0.3)
    live.silent = False
    assert live.soft.counters.soft_timeouts == 1
    live.command(protocol.SetPoint(seq=live.next_seq(), stamp_s=0.0, x_m=0.2, y_m=0.3))
    live.run(0.2)
    live.sim.robot.card.inject_fault("write", None, 1)
    live.run(0.05)
    assert live.soft.mode == "fault"
    live.command(protocol.SetPoint(seq=live.next_seq(), stamp_s=0.0, x_m=0.5, y_m=0.3))
    live.run(0.2)  # the tick that takes the plan reconfigures the card: fault_cleared
    assert live.soft.mode == "point"
    live.command(protocol.Halt(seq=live.next_seq(), stamp_s=0.0))  # handled before a tick
    live.run(0.1)
    live.request_snapshot()  # a new file, its snapshot taken before a tick
    live.run(0.3)
    live.lag = 4  # the soft side falls behind: a frame a pass, each correction taken...
    live.run(0.02)
    live.request_snapshot()  # ... the next ones after the snapshot, before the file opens
    live.run(0.02)
    live.lag = 0
    live.run(0.1)
    live.rec.flush()
    paths = write_chunks(live.rec.chunks, str(tmp_path), "live")
    assert len(paths) == 3
    kinds = [obj[0] for obj in iter_file(paths[1]) if isinstance(obj, list)]
    assert kinds[:2] == ["S", "P"]  # the correction sent after the request
    assert "R" in kinds and kinds.index("R") < kinds.index("T")  # the tick after the snapshot
    kinds = [obj[0] for obj in iter_file(paths[2]) if isinstance(obj, list)]
    assert kinds[:6] == ["S", "P", "P", "P", "P", "P"]  # on their way when it was taken
    events = [e[0] for e in load_recording(str(tmp_path)).events]
    for name in ("soft_timeout", "fault", "fault_cleared", "halt"):
        assert name in events, name
    for path in paths:
        report = replay_recording(path)
        assert report.identical, (path, report.summary())
    whole = replay_recording(str(tmp_path))
    assert whole.identical, whole.summary()
    assert whole.ticks == live.soft.counters.ticks


# --- the recorder and the writer --------------------------------------------------------------
def test_the_recorder_numbers_chunks_and_carries_what_the_snapshot_may_lack():
    recorder = FlightRecorder({}, 0, 1 << 30, chunk_bytes=200)
    correction = ["correction", 1, 0.0, 0.0, 0.0, 1.0, 1.0]
    recorder.sent(correction, True)  # after the control loop's start, before the first file
    recorder.begin_file(0.0, {"hard": {}, "soft": {}})
    for k in range(20):
        recorder.event(["encoder_glitch", k * DT, k])
    recorder.sent(["correction", 2, 0.1, 0.0, 0.0, 1.0, 1.0], True)  # before the request
    recorder.rotation_requested()
    recorder.sent(["plan", 3, ["idle"]], True)  # on its way while the snapshot is taken
    recorder.sent(["correction", 4, 0.2, 0.0, 0.0, 1.0, 1.0], True)
    recorder.sent(["kick", 5, 0.3, 0.31], False)  # never delivered
    recorder.begin_file(0.1, {"hard": {}, "soft": {}})
    recorder.flush()
    files: dict[int, list[Any]] = {}
    for index, data in recorder.chunks:
        unpacker = msgpack.Unpacker(raw=False)
        unpacker.feed(data)
        files.setdefault(index, []).extend(unpacker)
    first, second = files[0], files[1]
    assert [r[0] for r in first[1:3]] == ["S", "P"] and first[2][1:] == correction
    numbers = [r[1] for r in first if isinstance(r, list) and r[0] == "N"]
    assert numbers == list(range(1, len(numbers) + 1)) and len(numbers) > 3
    assert [r[:3] for r in second[2:]] == [["P", "plan", 3], ["P", "correction", 4]]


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
        run = _Run(max_file_bytes=100_000, sink=writer.submit)
        run.run(2.0, repeat=run.velocity)
        run.tap.recorder.flush()
    finally:
        writer.close()
    files = sorted(tmp_path.glob(f"*{FILE_SUFFIX}"))
    assert not old.exists() and writer.stats.files_deleted >= 1
    # The budget holds, give or take one snapshot (~20 kB) per kept file.
    assert sum(f.stat().st_size for f in files) <= 350_000 + 30_000 * len(files)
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
        run = _Run(sink=writer.submit)
        slowest = 0.0
        for _ in range(3000):
            start = time.perf_counter()
            run.sim.tick()
            slowest = max(slowest, time.perf_counter() - start)
        # Ticks kept running (a blocked submit would hang here for 10 s).
        assert slowest < 1.0
        assert writer.stats.chunks_dropped > 0 and writer.stats.bytes_dropped > 0
        assert writer.take_dropped() and not writer.take_dropped()
        recorder = run.tap.recorder
        recorder.request_rotation()
        index = recorder.file_index
        run.sim.tick()
        assert recorder.file_index == index + 1  # a new file, with a snapshot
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


def test_the_default_directory_follows_systemd_then_xdg_then_home():
    from racbotd.flight.writer import default_directory

    assert default_directory({"STATE_DIRECTORY": "/var/lib/racbotd"}) == (
        "/var/lib/racbotd/recordings"
    )
    assert default_directory({"XDG_STATE_HOME": "/x/state", "HOME": "/h"}) == (
        "/x/state/racbotd/recordings"
    )
    assert default_directory({"HOME": "/h"}) == "/h/.local/state/racbotd/recordings"


def test_a_trajectory_compiled_across_a_file_boundary_replays(tmp_path):
    """A long setTrajectory still compiling when a new file opens: the directory replays it
    recompiled; the new file alone takes its plan from the recording."""
    live = _LiveOrder()
    live.run(0.2)
    waypoints = [
        protocol.Waypoint(x_m=0.05 * k, y_m=0.1 * math.sin(k / 2.0), vx_mps=0.0, vy_mps=0.0)
        for k in range(1, 20)
    ]
    message = protocol.SetTrajectory(seq=live.next_seq(), stamp_s=0.0, waypoints=waypoints)
    now = live.k * DT + 0.0004
    live.rec.execute(now, "brain", message, True)
    job = live.soft.command(message, "brain", now)
    assert isinstance(job, PlanJob) and not job.advance()
    live.request_snapshot()
    live.run(0.01)  # the new file opens while it compiles
    while not job.advance():
        pass
    live.rec.command(live.k * DT + 0.0004, "brain", message, live.soft.finish(job))
    live._flush()
    live.run(0.5)
    live.rec.flush()
    paths = write_chunks(live.rec.chunks, str(tmp_path), "job")
    whole = replay_recording(str(tmp_path))
    assert whole.identical and not whole.notes, whole.summary()
    alone = replay_recording(paths[1])
    assert alone.identical, alone.summary()
    assert "compiled across the file boundary" in alone.summary()


def test_a_halt_whose_pwm_clear_fails_and_a_dead_card_replay(tmp_path):
    run = _Run()
    run.run(0.2)
    run.run(0.3, repeat=run.velocity)
    run.sim.robot.card.inject_fault("write", None, 1)
    run.command(protocol.Halt(seq=run.next_seq(), stamp_s=run.t))  # its PWM clear raises
    run.run(0.1)
    run.sim.robot.card.inject_fault("write", None, 0)  # every write from now on: card dead
    run.command(protocol.SetPoint(seq=run.next_seq(), stamp_s=run.t, x_m=0.1, y_m=0.0))
    run.run(0.2)
    assert run.soft.card_dead
    [path] = run.save(tmp_path)
    events = load_recording(str(path)).events
    halt_fault = next(e for e in events if e[0] == "fault")
    assert "clearing the PWM on Halt failed" in halt_fault[2]
    assert "card_dead" in [e[0] for e in events]
    report = replay_recording(str(path))
    assert report.identical, report.summary()
    assert report.tick_errors > 100  # the dead card's hands-off ticks


def test_the_snapshots_name_every_attribute_that_evolves():
    """A new attribute of the soft core or the EKF must be added to its state() (or here,
    as configuration): otherwise replays diverge after a file boundary."""
    config = _config()
    soft = SoftCore(config)
    saved = {
        "estimator",
        "planner",
        "kicker",
        "vision_clock",
        "counters",
        "outbox",
        "fault_reason",
        "card_dead",
        "operator_halt",
        "last",
        "last_vision",
        "halt_times",
        "_next_plan_id",
        "_next_correction_id",
        "_next_kick_id",
        "_correction_due",
    }
    constants = {"config", "robot_id", "events", "_min_confidence", "_require_localised"}
    assert set(vars(soft)) == saved | constants
    assert len(soft.state()) == len(saved) - 2  # the three id counters are one entry
    ekf_saved = {
        "_ekf",  # its x and P
        "_t",
        "_records",
        "_base_x",
        "_base_p",
        "_base_t",
        "_open_t0",
        "_open_ticks",
        "_obx",
        "_oby",
        "_obh",
        "_x",
        "_y",
        "_h",
        "_c",
        "_s",
        "_kl",
        "_kr",
        "_last_fused_t",
        "_localised",
        "_reloc",
        "frames_accepted",
        "frames_rejected_outlier",
        "frames_dropped_too_old",
        "frames_dropped_not_finite",
        "frames_dropped_future",
        "relocations",
    }
    ekf_constants = {
        "config",
        "_H",
        "_R",
        "_b",
        "_cal",
        "_future_tol",
        "_gate",
        "_history",
        "_hjac",
        "_hx",
        "_interval",
        "_inv_b",
        "_max_records",
        "_max_replayed",
        "_max_var",
        "_n",
        "_timeout",
    }
    assert set(vars(soft.estimator)) == ekf_saved | ekf_constants
