"""The team view (racbotd/viz/team.py) from synthetic Telemetry of 3-5 robots, offline, and
``racbotctl --socket A --socket B viz --png`` against two fake control sockets."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import sys
from collections.abc import AsyncIterator
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.image as mpimg
import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.backend_bases import KeyEvent
from matplotlib.colors import to_rgb, to_rgba
from matplotlib.patches import Polygon
from matplotlib.text import Annotation

import protocol
from racbotd.daemon.streams import StreamMessages, close_writer
from racbotd.viz import team
from racbotd.viz.field import full_field_limits
from racbotd.viz.figures import ESTIMATE_COLOR
from racbotd.viz.history import TelemetryHistory
from racbotd.viz.live import snapshot_figure
from racbotd.viz.team import (
    PALETTE,
    SILENT_COLOR,
    SILENT_S,
    TeamView,
    render_team_snapshot,
    robot_color,
    run_team_window,
    silent_by_stamp,
)
from tests.viz._synthetic import team_telemetry

SUBPROCESS_S = 120.0
"""Bound on a racbotctl subprocess (imports and a render on a loaded 2-core machine)."""


def _histories(ids: list[int], n: int = 40, short: dict[int, int] | None = None):
    """Robot id -> history of ``n`` messages (``short``: id -> fewer, a robot that stopped)."""
    out = {}
    for rid in ids:
        history = TelemetryHistory()
        for message in team_telemetry(rid, n=(short or {}).get(rid, n)):
            history.add(message)
        out[rid] = history
    return out


def _view(histories, **update) -> TeamView:
    fig = snapshot_figure(team.TEAM_SIZE_IN)
    view = TeamView(fig)
    fig.canvas.draw()
    view.update(histories, **update)
    return view


def _pixels(png: Path, colour: str, tol: float = 0.06) -> int:
    image = mpimg.imread(png)[..., :3]
    return int(np.all(np.abs(image - np.array(to_rgb(colour))) < tol, axis=-1).sum())


def _same(a, b) -> bool:
    return np.allclose(to_rgba(a), to_rgba(b))


@pytest.mark.slow
def test_the_snapshot_png_is_written_and_shows_every_robot_in_its_colour(tmp_path) -> None:
    ids = [0, 1, 2, 3]
    out = render_team_snapshot(_histories(ids), tmp_path / "sub" / "team.png", title="t")
    image = mpimg.imread(out)
    assert image.shape[0] > 500 and image.shape[1] > 1000
    for rid in ids:
        assert _pixels(out, robot_color(rid)) > 200, rid  # its path, triangle and label
    whole = render_team_snapshot(_histories(ids), tmp_path / "whole.png", full_field=True)
    assert _pixels(whole, robot_color(0)) < _pixels(out, robot_color(0))


def test_the_palette_is_distinct_and_apart_from_the_silent_grey() -> None:
    colours = [robot_color(rid) for rid in range(16)]
    assert len(set(colours)) == 16 == len(PALETTE)
    for a, b in itertools.combinations([*colours, SILENT_COLOR], 2):
        assert math.dist(to_rgb(a), to_rgb(b)) > 0.25, (a, b)
    assert robot_color(16) == robot_color(0)


def test_one_estimate_triangle_and_one_label_per_robot_in_its_colour() -> None:
    ids = [0, 2, 4, 7, 9]
    view = _view(_histories(ids))
    patches = [p for p in view.field.patches if isinstance(p, Polygon) and p.get_visible()]
    labels = [t for t in view.field.texts if isinstance(t, Annotation) and t.get_visible()]
    assert len(labels) == len(ids)
    for rid in ids:
        colour = robot_color(rid)
        filled = [p for p in patches if _same(p.get_facecolor(), colour)]
        assert len(filled) == 1, rid  # the estimate (the truth's triangle is an outline)
        outlined = [
            p for p in patches if _same(p.get_edgecolor(), colour) and p.get_facecolor()[3] == 0
        ]
        assert len(outlined) == 1, rid  # the true pose, simulation
        mine = [t for t in labels if t.get_text() == str(rid)]
        assert len(mine) == 1, rid
        assert _same(mine[0].get_bbox_patch().get_facecolor(), colour)
        x, y = mine[0].xy
        pose = team_telemetry(rid)[-1].pose
        assert (x, y) == (pose.x_m, pose.y_m)  # next to its robot
        artists = view.robots[rid]
        assert _same(artists.estimate_trail.get_color(), colour)
        assert len(artists.estimate_trail.get_xdata()) == 40
        assert artists.truth_trail.get_linestyle() == "--"
        assert artists.reference_trail.get_alpha() < 1.0  # faint


def test_the_table_has_one_row_per_robot_with_its_numbers() -> None:
    ids = [0, 1, 3]
    view = _view(_histories(ids))
    rows = [t.get_text() for t in view.table.texts if t.get_visible()][1:]  # header first
    assert len(rows) == len(ids)
    for rid, row in zip(ids, rows, strict=True):
        fields = row.split()
        assert fields[:4] == [str(rid), "trajectory", "yes", "+0.47"], row
        assert fields[4] == "2.0"  # estimate - truth [mm]: the synthetic truth is 2 mm off
        assert fields[5:7] == [f"{100 + rid}", str(rid)]  # jitter p99 [us], missed ticks
        assert ("encoder_left" in row) == (rid == 1)
        assert "(silent)" not in row
    assert "p99[us]" in view.header.get_text() and "missed" in view.header.get_text()
    assert not view.waiting.get_visible()
    empty = _view({})
    assert empty.waiting.get_visible()


@pytest.mark.slow
def test_a_robot_that_stopped_sending_is_greyed_and_marked_silent(tmp_path) -> None:
    # Robot 2 stopped after 1 s of a 6 s run (one clock: a simulation).
    histories = _histories([0, 1, 2], n=60, short={2: 10})
    assert silent_by_stamp(histories) == {2}
    view = _view(histories, silent=silent_by_stamp(histories))
    assert view.silent == {2}
    for rid, artists in view.robots.items():
        colour = SILENT_COLOR if rid == 2 else robot_color(rid)
        assert _same(artists.estimate.get_facecolor(), colour), rid
        assert _same(artists.estimate_trail.get_color(), colour), rid
        assert _same(artists.label.get_bbox_patch().get_facecolor(), colour), rid
        assert ("(silent)" in artists.row.get_text()) == (rid == 2), rid
        assert _same(artists.row.get_color(), SILENT_COLOR) == (rid == 2), rid
    out = render_team_snapshot(histories, tmp_path / "silent.png")
    assert _pixels(out, robot_color(2)) < 20 < _pixels(out, robot_color(1))


def test_a_window_s_view_notices_silence_on_its_own_clock() -> None:
    histories = _histories([0, 1, 2], n=10)
    fig = snapshot_figure()
    view = TeamView(fig)
    view.update(histories, now_s=100.0)
    assert view.silent == set()
    more = {rid: team_telemetry(rid, n=20)[10:] for rid in (0, 1)}  # robot 2 says nothing
    for rid, messages in more.items():
        for message in messages:
            histories[rid].add(message)
    view.update(histories, now_s=100.0 + SILENT_S + 0.5)
    assert view.silent == {2}
    histories[2].add(team_telemetry(2, n=11)[10])
    view.update(histories, now_s=100.0 + SILENT_S + 1.0)
    assert view.silent == set()
    del histories[1]  # a robot no longer given is hidden, its row too
    view.update(histories, now_s=100.0 + SILENT_S + 1.5)
    assert not view.robots[1].estimate.get_visible() and not view.robots[1].row.get_visible()


def test_the_limits_contain_every_robot_s_path() -> None:
    ids = [0, 2, 4, 6]
    histories = _histories(ids)
    view = _view(histories)
    (x0, x1), (y0, y1) = view.field.get_xlim(), view.field.get_ylim()
    for rid in ids:
        h = histories[rid]
        for trail in (h.estimate, h.truth, h.reference):
            pts = np.asarray(trail)[:, 1:3]
            assert len(pts) == 40
            assert np.all((x0 < pts[:, 0]) & (pts[:, 0] < x1)), rid
            assert np.all((y0 < pts[:, 1]) & (pts[:, 1] < y1)), rid
    fx0, fx1, fy0, fy1 = full_field_limits()
    assert x1 - x0 < fx1 - fx0  # fitted to the team, not the whole field
    view.toggle_full_field()
    view.update(histories)
    (x0, x1), (y0, y1) = view.field.get_xlim(), view.field.get_ylim()
    assert x0 <= fx0 and x1 >= fx1 and y0 <= fy0 and y1 >= fy1


def test_the_window_polls_and_its_keys_work_offline(monkeypatch) -> None:
    histories = _histories([0, 1, 2])
    polls: list[int] = []
    shown: dict[str, object] = {}

    def poll():
        polls.append(1)
        return histories

    def show() -> None:  # what the GUI's main loop would do: keys, then the window closes
        fig = plt.gcf()
        for key in ("a", "e"):
            fig.canvas.callbacks.process(
                "key_press_event", KeyEvent("key_press_event", fig.canvas, key)
            )
        shown["title"] = fig.get_suptitle()
        shown["xlim"] = fig.axes[0].get_xlim()

    monkeypatch.setattr(plt, "show", show)
    assert run_team_window(poll, "the team") == 0
    assert len(polls) == 2  # one refresh per key
    assert shown["title"] == "the team"
    assert shown["xlim"][0] <= full_field_limits()[0]  # 'a': the whole field
    assert all(not h.estimate for h in histories.values())  # 'e': every trail erased
    assert not plt.get_fignums()


# --- racbotctl viz with several sockets ---------------------------------------------------------


@contextlib.asynccontextmanager
async def fake_robot(
    path: str, robot_id: int, messages: list[protocol.Telemetry], rate_hz: float = 40.0
) -> AsyncIterator[None]:
    """A control socket answering as racbotd for ``robot_id`` does (Hello, role robot) and
    pushing ``messages`` at ``rate_hz`` to each client, then keeping it open, quiet."""

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        session = protocol.Session("robot", robot_id, accept_roles=("control",))
        try:
            writer.write(session.frame(session.hello()))
            incoming = StreamMessages(reader, session=session)
            async with asyncio.timeout(10.0):
                first = await incoming.next()
            if first is None or session.check_hello(first) is not None:
                return
            for message in messages:
                writer.write(session.frame(message.model_copy(update={"seq": session.next_seq()})))
                await writer.drain()
                await asyncio.sleep(1.0 / rate_hz)
            await incoming.next()  # until the client goes
        except (OSError, TimeoutError, protocol.ProtocolError):
            pass
        finally:
            await close_writer(writer)

    server = await asyncio.start_unix_server(serve, path)
    try:
        yield
    finally:
        server.close()
        with contextlib.suppress(TimeoutError):  # bounded: it waits for the connections too
            async with asyncio.timeout(10.0):
                await server.wait_closed()


async def _racbotctl(*args: str) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "racbotd.ctl",
        *args,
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
    assert proc.returncode is not None
    return proc.returncode, stdout.decode(), stderr.decode()


@pytest.mark.asyncio
@pytest.mark.slow
async def test_viz_with_two_sockets_draws_the_team_and_one_socket_the_robot(tmp_path) -> None:
    a, b, c = (str(tmp_path / f"{name}.sock") for name in "abc")
    out, single = tmp_path / "team.png", tmp_path / "one.png"
    async with (
        fake_robot(a, 3, team_telemetry(3, n=400)),
        fake_robot(b, 5, team_telemetry(5, n=400)),
        fake_robot(c, 5, team_telemetry(5, n=400)),
    ):
        two = ["--socket", a, "--socket", b, "--socket", a]  # a repeated: shown once
        status, stdout, stderr = await _racbotctl(*two, "viz", "--png", str(out), "--duration", "1")
        assert status == 0, stderr
        assert "2 robots: robot 3 " in stdout and ", robot 5 " in stdout, stdout
        status, stdout, stderr = await _racbotctl(
            "--socket", b, "viz", "--png", str(single), "--duration", "1"
        )
        assert status == 0, stderr
        assert "robots" not in stdout and "telemetry messages" in stdout  # as before
        status, _, stderr = await _racbotctl(
            "--socket", b, "--socket", c, "viz", "--png", str(tmp_path / "x.png"), "--duration", "1"
        )
        assert status == 2 and "both robot 5" in stderr, stderr
    for rid in (3, 5):
        assert _pixels(out, robot_color(rid)) > 200, rid
    assert _pixels(out, ESTIMATE_COLOR) < 20  # no robot 0, and not the single-robot view
    assert _pixels(single, ESTIMATE_COLOR) > 100  # the single-robot view's estimate


@pytest.mark.asyncio
@pytest.mark.slow
async def test_viz_with_an_unreachable_socket_is_one_line_naming_it(tmp_path) -> None:
    a, missing = str(tmp_path / "a.sock"), str(tmp_path / "missing.sock")
    async with fake_robot(a, 1, team_telemetry(1, n=400)):
        status, _, stderr = await _racbotctl(
            "--socket", a, "--socket", missing, "viz", "--png", str(tmp_path / "o.png")
        )
    assert status == 1
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "missing.sock" in lines[0], stderr
    assert not (tmp_path / "o.png").exists()


@pytest.mark.asyncio
async def test_the_team_window_feeds_each_robot_from_its_own_socket(tmp_path, monkeypatch) -> None:
    # No display here: racbotctl's window path with run_team_window standing in for the GUI.
    import time

    from racbotd.ctl.connect import Target
    from racbotd.viz import cli

    a, b = str(tmp_path / "a.sock"), str(tmp_path / "b.sock")
    seen: dict[int, int] = {}

    def window(poll, title, *, full_field):
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            histories = poll()
            seen.update({rid: h.count for rid, h in histories.items()})
            if len(seen) == 2 and min(seen.values()) >= 5:
                break
            time.sleep(0.05)
        assert "a.sock" in title and "b.sock" in title and full_field
        return 0

    monkeypatch.setattr(team, "run_team_window", window)
    targets = [Target(a, 5.0), Target(b, 5.0)]
    async with fake_robot(a, 6, team_telemetry(6, n=400)), fake_robot(b, 2, team_telemetry(2)):
        status = await asyncio.wait_for(asyncio.to_thread(cli._team_window, targets, True), 60)
    assert status == 0
    assert set(seen) == {6, 2} and min(seen.values()) >= 5, seen
