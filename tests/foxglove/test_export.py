"""``racbotctl export``: a flight recording into MCAP, read back with the mcap reader.

What a user relies on: every tick, command, camera frame, event and true pose of the
recording is in the MCAP file with the recorded values (bit for bit, NaN included); the
estimate with its covariance is the daemon's (the soft core's Telemetry as it was live);
the schemas in the file are enough to decode every message (decoded here with classes
built from the file's own schemas, not racbotd's); a file that is not a recording is
refused with a clear error and exit 2, and no half file is left.
"""

from __future__ import annotations

import itertools
import json
import math
import os
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

import racbotd.ctl
from racbotd.flight.format import load_recording, read_start
from racbotd.foxglove import messages as fm
from racbotd.foxglove import schemas
from racbotd.foxglove.export import export_mcap
from tests.flight._runs import RecordedRun, eventful


class _CapturedRun(RecordedRun):
    """The eventful run, with the soft core's flattened Telemetry kept after every tick
    (what the export must write for the ticks it samples)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.telemetry: dict[float, Any] = {}
        tick = self.sim.tick

        def tick_and_capture() -> None:
            tick()
            tel = self.soft.telemetry(0, self.t, None)
            if tel is not None:
                [out] = [
                    o
                    for o in fm.telemetry_messages(fm.Channels("/racbot"), tel, 0.0, False)
                    if o.topic == "/racbot/telemetry"
                ]
                self.telemetry[self.soft.last.inputs.time_s] = out.message

        self.sim.tick = tick_and_capture


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[_CapturedRun, Path, Path, Any]:
    run = _CapturedRun(max_file_bytes=400_000)  # a few files: the export walks them all
    eventful(run)
    directory = tmp_path_factory.mktemp("recording")
    paths = run.save(directory)
    assert len(paths) >= 2
    out = directory / "run.mcap"
    summary = export_mcap([str(directory)], str(out), rate_hz=200.0)
    return run, directory, out, summary


def _decoded(path: Path) -> dict[str, list[tuple[int, Any]]]:
    """Every message of an MCAP file by topic: (log time, decoded from the file's schema)."""
    by_topic: dict[str, list[tuple[int, Any]]] = {}
    with open(path, "rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, proto in reader.iter_decoded_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append((message.log_time, proto))
    return by_topic


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def test_the_mcap_holds_every_record_with_the_recorded_values(exported):
    run, directory, out, summary = exported
    recording = load_recording(str(directory))
    topics = _decoded(out)
    assert summary.replay_identical
    assert {t: len(m) for t, m in topics.items()} == summary.messages

    # Ticks: one per tick record, every field bit for bit (their schema is the file's own).
    ticks = [m for _, m in topics["/racbot/tick"]]
    assert len(ticks) == recording.tick_count == run.soft.counters.ticks
    assert type(ticks[0]) is not schemas.Tick  # a class built from the file's schema
    for name in schemas.tick_field_names():
        column = recording.ticks[name]
        values = [getattr(t, name) for t in ticks]
        assert all(_same(v, c.item()) for v, c in zip(values, column, strict=True)), name
    assert any(t.fault for t in ticks) and any(math.isnan(t.ref_x_m) for t in ticks)

    # Commands with their answers.
    commands = [m for _, m in topics["/racbot/command"]]
    assert len(commands) == len(recording.commands) == run.soft.counters.commands
    for got, rec in zip(commands, recording.commands, strict=True):
        assert (got.time_s, got.source, got.result, got.code or None) == (
            rec.time_s,
            rec.source,
            rec.result,
            rec.code,
        )
        assert json.loads(got.message_json) == rec.message and got.type == rec.message["type"]
    assert Counter(c.result for c in commands)["refused"] == run.soft.counters.refusals >= 1

    # Camera frames (and the fused samples), with this robot's pose.
    frames = [m for _, m in topics["/racbot/camera"]]
    assert len(frames) == len(recording.vision)
    for got, rec in zip(frames, recording.vision, strict=True):
        assert got.receive_s == rec.receive_s and got.observed == (rec.pose is not None)
        if rec.pose is not None:
            assert (got.x_m, got.y_m, got.heading_rad) == rec.pose
    seen = [m for _, m in topics["/racbot/vision_pose"]]
    assert len(seen) == sum(v.pose is not None for v in recording.vision)

    # True poses of the simulated robot; control-loop events.
    truth = [m for _, m in topics["/racbot/true_pose"]]
    assert len(truth) == len(recording.truth) > 50
    for got, (_t, x, y, h) in zip(truth, recording.truth, strict=True):
        yaw = 2.0 * math.atan2(got.pose.orientation.z, got.pose.orientation.w)
        assert (got.pose.position.x, got.pose.position.y) == (x, y)
        assert math.remainder(yaw - h, math.tau) == pytest.approx(0.0, abs=1e-12)
    events = [m for _, m in topics["/racbot/event"]]
    assert [(e.time_s, e.name) for e in events] == [(e[1], e[0]) for e in recording.events]
    assert {"fault", "fault_cleared", "halt", "deadman"} <= {e.name for e in events}
    logs = [m for _, m in topics["/racbot/log"]]
    assert len(logs) == len(events) + run.soft.counters.refusals

    # Every message's log time is its record's time on the wall clock (the first file was
    # created at its snapshot), in order within a topic.
    _header, snapshot_s = read_start(recording.files[0])
    offset = recording.header["created_unix_s"] - snapshot_s
    first_tick_ns = topics["/racbot/tick"][0][0]
    assert first_tick_ns == fm.time_ns(recording.ticks["time_s"][0], offset)
    for stamped in topics.values():
        times = [t for t, _ in stamped]
        assert times == sorted(times)


def test_the_estimate_channels_are_the_soft_cores_telemetry(exported):
    run, _directory, out, summary = exported
    topics = _decoded(out)
    telemetry = [m for _, m in topics["/racbot/telemetry"]]
    # 200 Hz of robot time over the run (a sample at the first tick at or after each 5 ms).
    duration_s = summary.duration_s
    assert len(telemetry) == pytest.approx(duration_s * 200.0, abs=2)
    stamps = [t.stamp_s for t in telemetry]
    gaps = [b - a for a, b in itertools.pairwise(stamps)]
    assert min(gaps) >= 0.004 - 1e-9 and max(gaps) <= 0.006 + 1e-9  # 5 ms, +- a 1 ms tick
    fields = [f.name for f in schemas.Telemetry.DESCRIPTOR.fields]
    compared = 0
    for got in telemetry:
        live = run.telemetry[got.stamp_s]
        for name in fields:
            assert _same(getattr(got, name), getattr(live, name)), (got.stamp_s, name)
        compared += 1
    assert compared == len(telemetry) and any(t.mode == "trajectory" for t in telemetry)
    assert any(not math.isnan(t.x_e_m) for t in telemetry)
    # The odometry, pose and transform channels carry the same estimate.
    odometry = [m for _, m in topics["/racbot/odometry"]]
    poses = [m for _, m in topics["/racbot/pose"]]
    transforms = [m for _, m in topics["/racbot/tf"]]
    assert len(odometry) == len(poses) == len(transforms) == len(telemetry)
    for tel, odo, pose, tf in zip(telemetry, odometry, poses, transforms, strict=True):
        assert odo.pose.position.x == pose.pose.position.x == tf.translation.x == tel.x_m
        assert odo.pose_covariance[0] == tel.cov_xx and odo.pose_covariance[35] == tel.cov_hh
        assert odo.pose_covariance[5] == odo.pose_covariance[30] == tel.cov_xh
        assert tf.parent_frame_id == "field" and tf.child_frame_id == "racbot/base_link"
    # The scene: the robot in its frame, the ellipse, virtual points while a plan runs.
    scenes = [m for _, m in topics["/racbot/scene"]]
    ids = Counter(e.id for s in scenes for e in s.entities)
    assert ids["robot"] == ids["covariance"] == len(scenes)
    assert 0 < ids["virtual_points"] < len(scenes)
    fields = topics["/field"]
    assert len(fields) == 1 + int(duration_s // fm.FIELD_PERIOD_S)
    field = fields[-1][1]
    assert field.entities[0].frame_id == "field" and len(field.entities[0].lines) >= 5


def test_the_file_names_its_schemas_and_the_recording(exported):
    _run, directory, out, _summary = exported
    recording = load_recording(str(directory))
    with open(out, "rb") as handle:
        reader = make_reader(handle)
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    names = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert names == {spec.topic: spec.schema_name for spec in fm.channel_specs("/racbot")}
    assert {s.encoding for s in summary.schemas.values()} == {"protobuf"}
    header = metadata["racbotd"]
    assert header["run_id"] == recording.header["run_id"]
    assert json.loads(header["config"]) == recording.header["config"]
    assert len(json.loads(header["files"])) == len(recording.files)


def test_export_cli_writes_the_file_and_reports(exported, tmp_path, capsys):
    _run, directory, _out, _summary = exported
    out = tmp_path / "cli.mcap"
    files = sorted(str(p) for p in directory.glob("*.rec"))
    status = racbotd.ctl.main(["export", *files, "--mcap", str(out), "--rate-hz", "20"])
    captured = capsys.readouterr()
    assert status == 0, captured.err
    assert captured.out.startswith(f"wrote {out}: ")
    assert out.exists() and not Path(f"{out}.part").exists()
    assert len(_decoded(out)["/racbot/telemetry"]) < len(_decoded(_out)["/racbot/telemetry"])


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        (b"not msgpack at all \xc1\xc1", "not a flight recording"),
        (b"", "empty file"),
        (None, "no such file or directory"),
    ],
)
def test_export_refuses_an_unreadable_recording(tmp_path, capsys, content, expected):
    source = tmp_path / "broken.rec"
    if content is not None:
        source.write_bytes(content)
    out = tmp_path / "out.mcap"
    status = racbotd.ctl.main(["export", str(source), "--mcap", str(out)])
    err = capsys.readouterr().err
    assert status == 2
    assert err.startswith(f"racbotctl: export: {source}: ") and expected in err
    assert os.listdir(tmp_path) == (["broken.rec"] if content is not None else [])


def test_export_refuses_files_of_two_runs(exported, tmp_path, capsys):
    _run, directory, _out, _summary = exported
    other = RecordedRun()
    other.run(0.05)
    [foreign] = other.save(tmp_path / "other")
    first = sorted(directory.glob("*.rec"))[0]
    status = racbotd.ctl.main(["export", str(first), str(foreign), "--mcap", str(tmp_path / "x")])
    assert status == 2 and "different daemon runs" in capsys.readouterr().err


def _record_for(seconds: float, directory: Path) -> Path:
    run = RecordedRun()
    run.run(0.2)
    run.run(seconds, repeat=lambda: run.velocity(0.3, 0.1 * run.t))
    run.save(directory)
    return directory


@pytest.mark.slow
def test_a_long_recording_streams_in_bounded_memory(tmp_path):
    """Six times the recording costs the export almost no memory: it streams. (Loading the
    longer recording whole takes about 2 MiB a second of it.)"""
    import tracemalloc

    sources = {seconds: _record_for(seconds, tmp_path / f"rec{seconds:g}") for seconds in (4, 24)}
    export_mcap([str(sources[4])], str(tmp_path / "warm.mcap"))  # imports and caches first
    peaks_mib: dict[int, float] = {}
    for seconds, source in sources.items():
        tracemalloc.start()
        try:
            summary = export_mcap([str(source)], str(tmp_path / f"rec{seconds}.mcap"))
            peaks_mib[seconds] = tracemalloc.get_traced_memory()[1] / 2**20
        finally:
            tracemalloc.stop()
        assert summary.messages["/racbot/tick"] > seconds * 900
    assert peaks_mib[24] < peaks_mib[4] + 2.0, peaks_mib


def test_export_without_the_extra_names_it(tmp_path):
    """On a machine without the foxglove extra (the robot), export says what to install."""
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['mcap_protobuf'] = None; "
        "sys.modules['foxglove_schemas_protobuf'] = None; "
        "import racbotd.ctl; "
        f"sys.exit(racbotd.ctl.main(['export', {str(tmp_path)!r}, '--mcap', 'x.mcap']))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=tmp_path
    )
    assert done.returncode == 2, done.stderr
    assert "is not installed: pip install 'racbotd[foxglove]'" in done.stderr
    assert not list(tmp_path.iterdir())
