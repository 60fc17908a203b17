"""The live Foxglove view (racbotd.foxglove.live): the server a viewer connects to.

A minimal Foxglove WebSocket client (tests/foxglove/wsclient.py) connects on 127.0.0.1,
subscribes and decodes with the classes of the schemas the server advertised. What a user
relies on: a viewer sees the robot where it is, the tick's fields, every robot of a team;
the control loop's timing does not change while a viewer watches; a port in use stops the
daemon's start with one clear line and nothing left running.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

import protocol
from racbotd.foxglove import live as live_module
from racbotd.foxglove.live import FoxgloveMissing, LiveView, LiveViewError, is_loopback
from racbotd.foxglove.messages import channel_specs
from racbotd.foxglove.schemas import tick_field_names
from racbotd.fpga.simcard import SimCardFile
from sim._procs import free_port
from sim.team import _FoxgloveBridge, team_command
from sim.team import add_parser as add_team_parser
from tests.daemon.harness import WAIT_S, running_stack, wait_until, write_config
from tests.foxglove.wsclient import FoxgloveClient

REPO_ROOT = Path(__file__).resolve().parents[2]
FAIL_TIMEOUT_S = 20.0
"""Bound on a racbotd process that must refuse to start (imports included)."""


def _telemetry(x_m: float, y_m: float, stamp_s: float) -> protocol.Telemetry:
    return protocol.Telemetry(
        seq=0,
        stamp_s=stamp_s,
        mode="idle",
        localised=True,
        pose=protocol.Pose(x_m=x_m, y_m=y_m, heading_rad=0.5),
        covariance=[1e-4, 0.0, 0.0, 1e-4, 0.0, 1e-3],
        v_mps=0.0,
        w_radps=0.0,
        mass_kg=1.5,
        inertia_kgm2=0.004,
        pwm=[0, 0],
        faults=[],
        true_pose=protocol.Pose(x_m=x_m + 0.001, y_m=y_m, heading_rad=0.5),
    )


# --- the view on its own ----------------------------------------------------------------------
def test_loopback_hosts() -> None:
    assert all(map(is_loopback, ("127.0.0.1", "127.1.2.3", "::1", "localhost")))
    assert not any(map(is_loopback, ("0.0.0.0", "::", "192.168.1.10", "robot.local")))


def test_a_missing_sdk_names_the_extra(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "foxglove", None)  # import foxglove -> ImportError
    with pytest.raises(FoxgloveMissing, match=r"pip install 'racbotd\[foxglove\]'"):
        LiveView("127.0.0.1", 0)


def test_a_port_in_use_names_the_address_and_the_reason() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(LiveViewError, match=rf"127\.0\.0\.1:{port}: .*in use"):
            LiveView("127.0.0.1", port)


def test_nothing_is_built_while_nobody_watches() -> None:
    view = LiveView("127.0.0.1", 0)
    try:
        view.add_robot("/racbot")
        assert not view.watched
        built = []
        view.offer(lambda: built.append(1) or [])
        assert built == []
    finally:
        view.stop()
    view.stop()  # idempotent


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_the_server_threads_keep_to_the_cpus_given() -> None:
    """The daemon keeps the server off the control loop's CPU: foxglove-sdk's threads (made
    with the first server of a process, shared by later ones) get ``cpus``."""
    allowed = sorted(os.sched_getaffinity(0))
    first = LiveView("127.0.0.1", 0)  # the runtime may be this one's, or an earlier test's
    view = LiveView("127.0.0.1", 0, cpus={allowed[0]})
    try:
        threads = live_module._sdk_threads
        assert threads, "no thread of foxglove-sdk's found"
        assert all(os.sched_getaffinity(tid) == {allowed[0]} for tid in threads)
        assert os.sched_getaffinity(0) == set(allowed)  # this thread's mask is restored
    finally:
        view.stop()
        first.stop()
        live_module._place_sdk_threads(set(allowed))


@pytest.mark.asyncio
async def test_the_team_bridge_serves_every_robot_and_the_field() -> None:
    """``racbot-sim team --foxglove``: one view, ``/robot<id>`` per robot, from Telemetry."""
    bridge = _FoxgloveBridge(0, 2)
    view = bridge.view
    client: FoxgloveClient | None = None
    try:
        expected = {s.topic for i in range(2) for s in channel_specs(f"/robot{i}")}
        assert set(view.topics) == expected  # /field once
        client = await FoxgloveClient.connect(view.port)
        await client.subscribe(["/robot0/pose", "/robot1/pose", "/field"], WAIT_S)
        await wait_until(lambda: view.watched)
        stamp = time.monotonic()

        def publish() -> None:
            for i in range(2):
                bridge.offer(i, _telemetry(0.5 + i, -0.25 * i, stamp))

        # A subscription is effective once the server has read it: publish until both arrive.
        async with asyncio.timeout(WAIT_S):
            while not all(client.received.get(f"/robot{i}/pose") for i in range(2)):
                publish()
                await asyncio.sleep(0.05)
        for i in range(2):
            got = client.received[f"/robot{i}/pose"][0]
            assert got.message.frame_id == "field"
            assert got.message.pose.position.x == pytest.approx(0.5 + i)
            assert got.message.pose.position.y == pytest.approx(-0.25 * i)
            assert got.log_time_ns == round((stamp + view.clock_offset_s) * 1e9)
        field = await client.next_message("/field", WAIT_S)
        assert [e.id for e in field.message.entities] == ["field"]
        assert "/robot0/telemetry" not in client.received  # not subscribed: not sent
        assert view.errors == 0
    finally:
        if client is not None:
            await client.close()
        view.stop()


def test_the_team_refuses_foxglove_with_multicast(capsys) -> None:
    parser = argparse.ArgumentParser()
    add_team_parser(parser.add_subparsers())
    args = parser.parse_args(["team", "--foxglove", "0", "--vision", "multicast"])
    assert team_command(args) == 2
    assert "--vision unicast" in capsys.readouterr().err


def test_a_failing_publication_is_logged_once_and_never_raises(caplog, monkeypatch) -> None:
    monkeypatch.setattr(LiveView, "watched", property(lambda _self: True))  # as if watched
    view = LiveView("127.0.0.1", 0)
    try:
        view.add_robot("/racbot")

        def broken() -> list:
            raise ValueError("boom")

        for _ in range(3):
            view.offer(broken)
        assert view.errors == 3
        assert sum("publishing failed" in r.getMessage() for r in caplog.records) == 1
    finally:
        view.stop()


# --- in the daemon ----------------------------------------------------------------------------
def _foxglove(port: int, **extra: object) -> dict[str, dict[str, object]]:
    return {"foxglove": {"enabled": True, "port": port}, **({"telemetry": extra} if extra else {})}


@pytest.mark.slow
@pytest.mark.asyncio
async def test_a_viewer_sees_the_robot_where_it_is_and_the_tick() -> None:
    port = free_port()
    async with running_stack(_foxglove(port)) as stack:
        assert stack.daemon.live is not None and stack.daemon.live.port == port
        await wait_until(lambda: stack.core.localised)
        client = await FoxgloveClient.connect(port)
        try:
            await client.subscribe(["/racbot/pose", "/racbot/tick", "/field"], WAIT_S)
            pose = await client.next_message("/racbot/pose", WAIT_S)
            x, y, h = stack.true_pose()  # the robot stands still
            position = pose.message.pose.position
            assert math.hypot(position.x - x, position.y - y) < 0.05
            q = pose.message.pose.orientation
            yaw = 2.0 * math.atan2(q.z, q.w)
            assert abs(math.remainder(yaw - h, math.tau)) < 0.1
            assert abs(pose.log_time_ns * 1e-9 - time.time()) < 5.0  # wall clock
            tick = await client.next_message("/racbot/tick", WAIT_S)
            names = [f.name for f in tick.message.DESCRIPTOR.fields]
            assert names == list(tick_field_names())
            assert tick.message.time_s > 0.0 and tick.message.deadline_s > 0.0
            assert math.hypot(tick.message.x_m - x, tick.message.y_m - y) < 0.05
            assert abs(tick.log_time_ns - pose.log_time_ns) < 0.2e9
            field = await client.next_message("/field", WAIT_S)
            assert field.message.entities[0].frame_id == "field"
        finally:
            await client.close()
        assert stack.daemon.live.errors == 0


async def _loop_windows(stack, count: int, seconds: float) -> list:
    """The control loop's own figures over ``count`` windows of ``seconds`` (daemon.stats
    reset at the start of each)."""
    snapshots = []
    for _ in range(count):
        stack.daemon.stats.reset()
        await asyncio.sleep(seconds)
        snapshots.append(stack.daemon.stats.snapshot())
    return snapshots


@pytest.mark.slow
@pytest.mark.asyncio
async def test_the_control_loop_keeps_its_timing_while_a_viewer_watches_everything() -> None:
    """A viewer subscribed to every channel at 50 Hz Telemetry: the control loop (its own
    process, SCHED_FIFO where allowed) misses no more deadlines and keeps its jitter.
    Best of three windows each way: a loaded machine (or its hypervisor) stalls a window
    now and then whatever runs; publishing in the loop's way would spoil every window."""
    port = free_port()
    count, window_s, rate_hz = 3, 2.0, 50.0
    async with running_stack(_foxglove(port, rate_hz=rate_hz)) as stack:
        await wait_until(lambda: stack.core.localised)
        period_us = 1e6 / stack.daemon.config.scheduler.rate_hz
        alone = await _loop_windows(stack, count, window_s)
        client = await FoxgloveClient.connect(port)
        try:
            topics = [s.topic for s in channel_specs("/racbot")]
            await client.subscribe(topics, WAIT_S)
            await client.next_message("/racbot/scene", WAIT_S)
            before = sum(map(len, client.received.values()))
            watched = await _loop_windows(stack, count, window_s)
            during = sum(map(len, client.received.values())) - before
        finally:
            await client.close()
        assert stack.daemon.live is not None and stack.daemon.live.errors == 0
    # Every live channel (9 with a simulated robot: the tick, Telemetry's 8) flowed.
    assert during > 0.5 * rate_hz * count * window_s * 9, during
    expected_ticks = window_s * 1e6 / period_us
    for snap in (*alone, *watched):
        assert snap.ticks + snap.overruns > 0.8 * expected_ticks, snap
    figures = f"alone {alone}\nwatched {watched}"
    assert min(s.overruns for s in watched) <= min(s.overruns for s in alone) + 5, figures
    p99 = sorted(s.jitter_p99_us for s in watched)
    assert p99[count // 2] < period_us, figures  # the median window
    best_alone = min(s.jitter_p99_us for s in alone)
    assert p99[0] < max(period_us / 2, 3.0 * best_alone), figures


# --- refusing to start ------------------------------------------------------------------------
def _marked_processes(mark: str) -> list[int]:
    """Pids of this user's processes whose environment holds ``RACBOT_TEST_MARK=mark``."""
    needle = f"RACBOT_TEST_MARK={mark}".encode()
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/environ", "rb") as handle:
                if needle in handle.read().split(b"\0"):
                    pids.append(int(entry))
        except OSError:
            continue
    return pids


def _start_card(config: Path, path: Path, env: dict[str, str]) -> subprocess.Popen[bytes]:
    """The simulated card on ``path`` (the config's), running before this returns."""
    card = subprocess.Popen(
        [sys.executable, "-m", "sim.cli", "card", "--config", str(config), "--path", str(path)],
        cwd=REPO_ROOT,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + WAIT_S
    while not path.exists():
        if card.poll() is not None or time.monotonic() > deadline:
            pytest.fail(f"the simulated card did not start (status {card.poll()})")
        time.sleep(0.02)
    with SimCardFile(str(path)) as info:
        info.wait_running(WAIT_S)
    return card


def _stop(process: subprocess.Popen[bytes]) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=10.0)


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="racbotd needs Linux")
def test_a_port_in_use_stops_the_start_with_one_line_and_nothing_left(workdir: Path) -> None:
    card_path = workdir / "card"
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC")}
    env["PYTHONUNBUFFERED"] = "1"
    mark = uuid.uuid4().hex  # in the daemon's environment and its children's only
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        config, control = write_config(workdir, f"[foxglove]\nenabled = true\nport = {port}\n")
        card = _start_card(config, card_path, env)
        try:
            daemon = subprocess.Popen(
                [sys.executable, "-m", "racbotd.cli", "--config", str(config)],
                cwd=REPO_ROOT,
                env={**env, "RACBOT_TEST_MARK": mark},
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
            )
            try:
                _, err = daemon.communicate(timeout=FAIL_TIMEOUT_S)
            finally:
                if daemon.poll() is None:
                    daemon.kill()
                    daemon.wait(timeout=10.0)
        finally:
            _stop(card)
    stderr = err.decode(errors="replace")
    assert daemon.returncode == 1, stderr
    errors = [line for line in stderr.splitlines() if " ERROR " in f" {line} "]
    assert len(errors) == 1, stderr
    assert "cannot start" in errors[0] and f"127.0.0.1:{port}" in errors[0], errors
    assert "in use" in errors[0] and "foxglove.port" in errors[0], errors
    assert "Traceback" not in stderr
    assert not control.exists(), "the control socket was left behind"
    deadline = time.monotonic() + 5.0  # the control loop's process: stopped on the way out
    while (left := _marked_processes(mark)) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not left, f"still running: {left}"


def test_the_module_imports_without_the_sdk() -> None:
    code = (
        "import sys; sys.modules['foxglove'] = None; "
        "import racbotd.foxglove.live as m; print(m.INSTALL_HINT)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0 and "racbotd[foxglove]" in out.stdout, out.stderr


def test_the_live_view_needs_telemetry_and_a_well_formed_prefix() -> None:
    from racbotd.config_file import ConfigError, parse_config

    with pytest.raises(ConfigError, match=r"telemetry\.rate_hz"):
        parse_config({"foxglove": {"enabled": True}, "telemetry": {"rate_hz": 0.0}})
    with pytest.raises(ConfigError, match=r"foxglove\.topic_prefix"):
        parse_config({"foxglove": {"topic_prefix": "racbot/"}})
    assert parse_config({"foxglove": {"enabled": True}}).foxglove.port == 8765
