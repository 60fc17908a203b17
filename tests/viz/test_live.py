"""The live side against a running daemon (sim backend): Telemetry's new fields, the
``viz --png --duration`` snapshot, the background feed; and the live view drawn offline."""

from __future__ import annotations

import asyncio
import itertools
import math
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.image as mpimg
import numpy as np
import pytest
from matplotlib.colors import to_rgb

import protocol
from racbotd.control_client import ControlClient
from racbotd.viz.feed import TelemetryFeed
from racbotd.viz.figures import ESTIMATE_COLOR, VIRTUAL_COLOR
from racbotd.viz.live import render_snapshot
from tests.daemon.harness import WAIT_S, running_stack, wait_until
from tests.viz._synthetic import circle_telemetry

SUBPROCESS_S = 120.0
"""Bound on the racbotctl subprocess (imports and a render on a loaded 2-core machine)."""


def _pixels(png: Path, colour: str, tol: float = 0.12) -> int:
    image = mpimg.imread(png)[..., :3]
    return int(np.all(np.abs(image - np.array(to_rgb(colour))) < tol, axis=-1).sum())


async def _telemetry_where(client: ControlClient, predicate, timeout_s: float = WAIT_S):
    """The first Telemetry for which ``predicate`` holds."""
    async with asyncio.timeout(timeout_s):
        while True:
            message = await client.next()
            assert message is not None, "racbotd closed the control connection"
            if isinstance(message, protocol.Telemetry) and predicate(message):
                return message


async def _command(client: ControlClient, message: protocol.Message) -> None:
    seq = client.send(message)
    reply = await client.reply(seq, WAIT_S)
    assert isinstance(reply, protocol.Ack), reply


@pytest.mark.asyncio
@pytest.mark.slow
async def test_telemetry_carries_truth_vision_virtual_points_and_the_command() -> None:
    async with running_stack({"telemetry": {"rate_hz": 50.0}}) as stack:
        client = await ControlClient.connect(stack.control_path, WAIT_S)
        try:
            first = await _telemetry_where(client, lambda t: True)
            assert first.true_pose is not None  # the sim backend's plant
            await wait_until(lambda: stack.core.localised)
            seen = await _telemetry_where(client, lambda t: t.vision_pose is not None)
            truth = seen.true_pose
            assert truth is not None
            # The camera sees the plant with 2 mm noise and 30 ms latency, standing still.
            assert abs(seen.vision_pose.x_m - truth.x_m) < 0.05
            assert abs(seen.vision_pose.y_m - truth.y_m) < 0.05
            assert seen.virtual_points is None  # idle: nothing planned

            await _command(client, protocol.SetPoint(seq=0, stamp_s=0.0, x_m=0.3, y_m=0.2))
            point = await _telemetry_where(client, lambda t: t.mode == "point")
            # The planned approach's virtual points, running from the robot to the goal.
            left = [math.hypot(p.x_m - 0.3, p.y_m - 0.2) for p in point.virtual_points or []]
            assert len(left) >= 2 and left[-1] < left[0] <= math.hypot(0.3, 0.2) + 0.01
            assert all(b <= a + 0.001 for a, b in itertools.pairwise(left))

            waypoints = [
                protocol.Waypoint(x_m=0.5, y_m=0.3, vx_mps=0.2, vy_mps=0.0),
                protocol.Waypoint(x_m=0.8, y_m=0.3, vx_mps=0.0, vy_mps=0.0),
            ]
            await _command(client, protocol.SetTrajectory(seq=0, stamp_s=0.0, waypoints=waypoints))
            moving = await _telemetry_where(
                client,
                lambda t: t.mode == "trajectory" and len(t.virtual_points or ()) > 3,
            )
            assert len(moving.virtual_points) <= 64
            assert moving.v_d_mps is not None and moving.w_d_radps is not None
            moving = await _telemetry_where(client, lambda t: abs(t.v_d_mps or 0.0) > 0.01)
            ends = [(p.x_m, p.y_m) for p in moving.virtual_points]
            assert all(-0.2 < x < 0.9 and -0.1 < y < 0.5 for x, y in ends)

            await _command(client, protocol.Halt(seq=0, stamp_s=0.0))
            halted = await _telemetry_where(client, lambda t: t.mode == "halted")
            assert halted.virtual_points is None
        finally:
            await client.close()


@pytest.mark.asyncio
@pytest.mark.slow
async def test_viz_png_duration_draws_a_snapshot_of_the_running_daemon(tmp_path) -> None:
    out = tmp_path / "live.png"
    async with running_stack({"telemetry": {"rate_hz": 20.0}}) as stack:
        await wait_until(lambda: stack.core.localised)
        client = await ControlClient.connect(stack.control_path, WAIT_S)
        try:
            await _command(
                client, protocol.SetVelocity(seq=0, stamp_s=0.0, angle_rad=0.5, speed_mps=0.2)
            )
        finally:
            await client.close()
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "racbotd.ctl",
            "--socket",
            stack.control_path,
            "viz",
            "--png",
            str(out),
            "--duration",
            "1",
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
        )
        try:
            async with asyncio.timeout(SUBPROCESS_S):
                stdout, stderr = await proc.communicate()
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
    assert proc.returncode == 0, stderr.decode()
    assert "wrote" in stdout.decode()
    assert out.stat().st_size > 30_000
    assert _pixels(out, ESTIMATE_COLOR) > 100  # the robot triangle and its path
    assert _pixels(out, VIRTUAL_COLOR) > 10  # the line of setVelocity's virtual points


@pytest.mark.asyncio
async def test_viz_png_duration_without_a_daemon_is_one_line(tmp_path) -> None:
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "racbotd.ctl",
        "--socket",
        str(tmp_path / "no.sock"),
        "viz",
        "--png",
        str(tmp_path / "o.png"),
        "--duration",
        "1",
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    async with asyncio.timeout(SUBPROCESS_S):
        _, stderr = await proc.communicate()
    assert proc.returncode == 1
    lines = stderr.decode().strip().splitlines()
    assert len(lines) == 1 and "no.sock" in lines[0]
    assert not (tmp_path / "o.png").exists()


@pytest.mark.asyncio
async def test_background_feed_queues_telemetry_and_stops() -> None:
    async with running_stack({"telemetry": {"rate_hz": 50.0}}) as stack:
        feed = TelemetryFeed(stack.control_path, WAIT_S)
        feed.start()
        try:
            problem = await asyncio.to_thread(feed.wait_connected, WAIT_S)
            assert problem is None and feed.state == "up"
            got: list[protocol.Telemetry] = []
            await wait_until(lambda: bool(got.extend(feed.drain()) or len(got) >= 3))
            assert all(isinstance(m, protocol.Telemetry) for m in got)
        finally:
            await asyncio.to_thread(feed.stop)
        assert not feed._thread.is_alive()


def test_background_feed_reports_a_missing_socket(tmp_path) -> None:
    feed = TelemetryFeed(str(tmp_path / "no.sock"), 2.0)
    feed.start()
    try:
        problem = feed.wait_connected(10.0)
    finally:
        feed.stop()
    assert problem is not None and "no.sock" in problem


@pytest.mark.slow
def test_live_view_draws_every_element_offline(tmp_path) -> None:
    out = render_snapshot(circle_telemetry(), tmp_path / "view.png", "test")
    assert _pixels(out, ESTIMATE_COLOR) > 300
    assert _pixels(out, VIRTUAL_COLOR) > 20
    assert _pixels(out, "#ff00ff") > 10  # vision points
    whole = render_snapshot(circle_telemetry(), tmp_path / "field.png", "t", full_field=True)
    # The whole field shows the same robot smaller: fewer estimate-coloured pixels.
    assert _pixels(whole, ESTIMATE_COLOR) < _pixels(out, ESTIMATE_COLOR)
