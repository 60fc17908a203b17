"""The flight recorder in a running daemon (sim backend, real sockets on 127.0.0.1).

What a user relies on: while the robot runs, every tick, command and camera frame goes to
the recording on disk, Status says where and counts it, and after the run the recording
replays exactly (the daemon's shell, clock and sockets are outside what is replayed).
"""

from __future__ import annotations

import asyncio

import pytest

import protocol
from racbotd.control_client import ControlClient
from racbotd.flight.format import load_recording
from racbotd.flight.replay import replay_recording
from tests.daemon.harness import WAIT_S, running_stack, velocity, wait_until

pytestmark = pytest.mark.asyncio


@pytest.mark.slow
async def test_a_live_run_is_recorded_and_replays_identically(tmp_path) -> None:
    directory = tmp_path / "recordings"
    async with running_stack({"recorder": {"directory": str(directory)}}) as stack:
        await wait_until(lambda: stack.core.localised)
        stack.command(velocity(0.0, 0.3))
        await asyncio.sleep(0.5)
        stack.command(protocol.SetPoint(seq=0, stamp_s=0.0, x_m=0.3, y_m=0.2))
        await asyncio.sleep(0.8)
        stack.command(protocol.Halt(seq=0, stamp_s=0.0))
        await asyncio.sleep(0.3)
        client = await ControlClient.connect(stack.control_path)
        try:
            seq = client.send(protocol.StatusRequest(seq=0))
            status = await client.reply(seq, WAIT_S)
        finally:
            await client.close()
        assert isinstance(status, protocol.Status)
        assert status.recording is not None and status.recording.startswith(str(directory))
        assert status.counters["recorder_files_opened"] >= 1
        assert status.counters["recorder_chunks_dropped"] == 0
        counters = stack.core.counters
    # The daemon has stopped: everything is on disk.
    recording = load_recording(str(directory))
    assert recording.tick_count == counters.ticks  # every tick record the soft side got
    assert len(recording.commands) == counters.commands >= 3
    assert [c.message["type"] for c in recording.commands][-3:] == [
        "SetVelocity",
        "SetPoint",
        "Halt",
    ]
    # Frames that came before the first file opened are in its snapshot (the EKF's state).
    assert 10 < len(recording.vision) <= counters.vision_frames
    assert len(recording.truth) > 10  # the simulated robot's true pose, for the visualiser
    assert recording.ticks["x_m"].max() > 0.1  # it drove

    report = replay_recording(str(directory))
    assert report.identical, report.summary()
    assert report.ticks == counters.ticks


async def test_an_unusable_recording_directory_stops_the_start_naming_it(tmp_path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    with pytest.raises(OSError, match=r"recorder\.directory .*a-file/recordings cannot be used"):
        async with running_stack({"recorder": {"directory": str(blocker / "recordings")}}):
            pass


@pytest.mark.slow
async def test_racbotctl_record_saves_a_window_that_replay_reproduces(tmp_path) -> None:
    from tests.cli.test_racbotctl import racbotctl

    directory, saved = tmp_path / "recordings", tmp_path / "saved"
    async with running_stack(
        {"recorder": {"directory": str(directory), "max_file_mb": 0.5, "max_total_mb": 50.0}}
    ) as stack:
        await wait_until(lambda: stack.core.localised)
        stack.command(velocity(0.0, 0.3))
        await wait_until(lambda: stack.daemon.recording.stats.files_opened >= 3)
        record = await racbotctl(
            "record", str(saved), "--last", "1", socket_path=stack.control_path
        )
        assert record.status == 0, record.stderr
    copied = sorted(saved.iterdir())
    everything = sorted(directory.iterdir())
    # The window's files only: consecutive files at the end of the run (0.5 MiB of records
    # is ~1.2 s at 1 kHz; one more file may have opened between the copy and the stop).
    names = [p.name for p in everything]
    assert 1 <= len(copied) < len(everything)
    start = names.index(copied[0].name)
    assert [p.name for p in copied] == names[start : start + len(copied)]
    assert start + len(copied) >= len(names) - 1
    assert [str(p) for p in copied] == record.stdout.split()

    replay = await racbotctl("replay", str(saved))
    assert replay.status == 0, replay.stdout + replay.stderr
    assert "identical" in replay.stdout
    replay_json = await racbotctl("replay", "--json", str(directory))
    assert replay_json.status == 0
    assert '"identical": true' in replay_json.stdout

    junk = tmp_path / "junk.rec"
    junk.write_bytes(b"\x93\x01\x02")
    bad = await racbotctl("replay", str(junk))
    assert bad.status == 2 and "not a flight recording" in bad.one_error_line()
