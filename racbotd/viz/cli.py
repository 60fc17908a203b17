"""racbotctl's ``viz`` subcommand: the live window, a live snapshot, or a recording as PNG.

    racbotctl [--socket PATH | --config PATH] viz [--full-field]     live window
    racbotctl [--socket PATH | --config PATH] viz --png FILE [--duration S]
                                                            live snapshot, headless
    racbotctl --socket A --socket B [...] viz [--png FILE [--duration S]]
                                                            the team view of several robots
    racbotctl viz --png FILE RECORDING                      a flight recording, headless

``--socket``, ``--config``, ``--timeout`` and ``--key-file`` are racbotctl's global options,
resolved by ``racbotd.ctl.connect.resolve_target`` as for every other command; ``--socket`` may be
repeated (:class:`SocketOption`: every other command takes the last one), and with several
the view is :mod:`racbotd.viz.team`'s, one connection per socket, each robot keyed by the id
its daemon's Hello announces. matplotlib is imported only inside the handlers: racbotctl's
start-up, and the daemon, never load it. Failures raise
:class:`~racbotd._cli_common.CtlError`, one ``racbotctl: ...`` line from the entry point:
status 1 when a daemon cannot be reached, nothing was received or there is nothing to draw,
2 for bad arguments, configurations or files (two sockets of one robot); 130 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import time
from typing import TYPE_CHECKING

from racbotd._cli_common import EXIT_USAGE, CtlError

if TYPE_CHECKING:  # racbotd.ctl imports this module
    from collections.abc import Sequence

    from racbotd.control_client import ControlClient
    from racbotd.ctl.connect import Target
    from racbotd.viz.history import TelemetryHistory

__all__ = ["SocketOption", "add_commands", "run"]

DEFAULT_DURATION_S = 3.0
"""Telemetry collected for a live snapshot (``--png`` without a recording) [s]."""


class SocketOption(argparse.Action):
    """racbotctl's global ``--socket PATH``, repeatable: the last PATH goes to ``socket``
    (the one daemon of every command, as a plain option), each PATH to ``sockets`` (the
    team view of ``viz``)."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: str | Sequence[object] | None,
        option_string: str | None = None,
    ) -> None:
        setattr(namespace, self.dest, values)
        namespace.sockets = [*(getattr(namespace, "sockets", None) or []), values]


def add_commands(commands: argparse._SubParsersAction) -> None:
    """Register ``viz`` on racbotctl's subcommands."""
    viz = commands.add_parser(
        "viz",
        help="visualiser: live window, live snapshot or flight recording as PNG",
        description="Without --png: a live window of the daemon's telemetry (field, estimated "
        "pose with its 95 % covariance ellipse, vision points, virtual points, reference "
        "path, commanded velocity and, in simulation, the true pose). --png FILE: the same "
        "view after --duration seconds of telemetry, rendered headless. --png FILE "
        "RECORDING: a flight recording (file or directory) as one figure: the field view "
        "and x, y, h vs the reference, tracking errors, wheel speeds, PWM words, m and I "
        "over time (the paper's Figs. 5-8). The daemon is found by racbotctl's global "
        "--socket or --config (before 'viz'); several --socket: the team view, every robot "
        "on one field with a table of their states.",
    )
    viz.add_argument(
        "recording",
        nargs="?",
        metavar="RECORDING",
        help="a flight recording file, or a directory holding one (needs --png)",
    )
    viz.add_argument("--png", metavar="FILE", help="render headless into this PNG file")
    viz.add_argument(
        "--duration",
        metavar="S",
        type=float,
        default=DEFAULT_DURATION_S,
        help=f"live snapshot: seconds of telemetry to collect (default {DEFAULT_DURATION_S:g})",
    )
    viz.add_argument(
        "--full-field",
        action="store_true",
        help="live views: show the whole field instead of following the robot(s)",
    )
    viz.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """The ``viz`` handler: its exit status; failures raise CtlError (one line, printed by
    racbotctl's entry point, as for every command)."""
    from racbotd.viz import matplotlib_missing

    missing = matplotlib_missing()  # the viz extra: not on the robot unless asked for
    if missing is not None:
        raise CtlError(missing)
    png = getattr(args, "png", None)
    recording = getattr(args, "recording", None)
    if recording is not None:
        if png is None:
            raise CtlError(
                "a RECORDING is rendered with --png FILE (the live window shows the "
                "daemon's telemetry)",
                EXIT_USAGE,
            )
        return _render_recording(recording, png)
    duration = getattr(args, "duration", DEFAULT_DURATION_S)
    if not (math.isfinite(duration) and duration > 0.0):
        raise CtlError(
            f"--duration must be a positive number of seconds, got {duration!r}", EXIT_USAGE
        )
    full_field = bool(getattr(args, "full_field", False))
    if png is None:
        from racbotd.viz.live import gui_unavailable

        reason = gui_unavailable()
        if reason is not None:
            raise CtlError(f"cannot open a window: {reason}; use --png FILE for a headless view")
    from racbotd.ctl.connect import resolve_target  # the other commands' rule (ctl imports us)

    target = resolve_target(args)
    sockets = list(dict.fromkeys(getattr(args, "sockets", None) or ()))  # in order, once each
    if len(sockets) > 1:
        from racbotd.ctl.connect import Target

        team = [Target(path, target.timeout_s, key_file=target.key_file) for path in sockets]
        if png is not None:
            return _team_snapshot(team, png, duration, full_field)
        return _team_window(team, full_field)
    if png is not None:
        return _snapshot(target, png, duration, full_field)
    return _window(target, full_field)


def _render_recording(recording: str, png: str) -> int:
    from racbotd.flight.format import RecordingError, load_recording
    from racbotd.viz.series import VizError, from_recording

    try:
        loaded = load_recording(recording)
    except RecordingError as exc:
        raise CtlError(str(exc), EXIT_USAGE) from None
    series = from_recording(loaded)
    from racbotd.viz.figures import write_overview_png

    try:
        out = write_overview_png(series, png, require_path=True)
    except VizError as exc:
        raise CtlError(f"{recording}: {exc}") from None
    except OSError as exc:
        raise CtlError(f"cannot write {png}: {exc.strerror or exc}", EXIT_USAGE) from None
    print(f"racbotctl viz: wrote {out} ({loaded.tick_count} ticks)")
    return 0


def _snapshot(target: Target, png: str, duration_s: float, full_field: bool) -> int:
    from racbotd.control_client import ControlSocketError
    from racbotd.viz.feed import collect_telemetry

    path = target.path
    try:
        telemetry = asyncio.run(
            collect_telemetry(path, duration_s, target.timeout_s, target.robot_id, target.key_file)
        )
    except ControlSocketError as exc:
        from racbotd.ctl.connect import connect_problem

        raise CtlError(connect_problem(target, exc)) from None
    if not telemetry:
        raise CtlError(
            f"no Telemetry from racbotd at {path} in {duration_s:g} s (telemetry.rate_hz = 0, "
            "or not localised yet?)"
        )
    from racbotd.viz.live import render_snapshot

    title = f"racbotd at {path}: {len(telemetry)} telemetry messages over {duration_s:g} s"
    try:
        out = render_snapshot(telemetry, png, title, full_field=full_field)
    except OSError as exc:
        raise CtlError(f"cannot write {png}: {exc.strerror or exc}", EXIT_USAGE) from None
    print(f"racbotctl viz: wrote {out} ({len(telemetry)} telemetry messages)")
    return 0


def _window(target: Target, full_field: bool) -> int:
    from racbotd.viz.feed import TelemetryFeed

    path, timeout_s = target.path, target.timeout_s
    feed = TelemetryFeed(path, timeout_s, target.robot_id, target.key_file)
    feed.start()
    try:
        problem = feed.wait_connected(timeout_s + 1.0)
        if problem is not None:
            raise CtlError(problem)
        from racbotd.viz.live import run_window

        try:
            return run_window(feed, f"racbotctl viz: racbotd at {path}", full_field)
        except Exception as exc:  # a toolkit that cannot open its window after all
            raise CtlError(f"cannot open a window: {type(exc).__name__}: {exc}") from None
    finally:
        feed.stop()


# --- the team view: several sockets -----------------------------------------------------------


async def _connect_all(targets: list[Target]) -> list[ControlClient]:
    """One connection per target (Hello exchanged, the robot id learnt), in order; CtlError
    naming the first that failed (the others closed), or two sockets of one robot."""
    from racbotd.control_client import ControlClient, ControlSocketError
    from racbotd.ctl.connect import connect_problem

    results = await asyncio.gather(
        *(ControlClient.connect(t.path, t.timeout_s, key_file=t.key_file) for t in targets),
        return_exceptions=True,
    )
    clients = [r for r in results if isinstance(r, ControlClient)]
    problem: CtlError | None = None
    for target, result in zip(targets, results, strict=True):
        if isinstance(result, ControlSocketError):
            problem = CtlError(connect_problem(target, result))
            break
        if isinstance(result, BaseException):
            problem = CtlError(f"cannot connect to racbotd at {target.path}: {result}")
            break
    owners: dict[int, str] = {}
    if problem is None:
        for target, client in zip(targets, clients, strict=True):
            other = owners.setdefault(client.robot_id, target.path)
            if other != target.path:
                problem = CtlError(
                    f"{other} and {target.path} are both robot {client.robot_id}: the team "
                    "view shows each robot once (give each robot's socket once)",
                    EXIT_USAGE,
                )
                break
    if problem is not None:
        await asyncio.gather(*(client.close() for client in clients))
        raise problem
    return clients


async def _collect(client: ControlClient, history: TelemetryHistory, deadline: float) -> float:
    """Add the Telemetry arriving until ``deadline`` (monotonic) to ``history``; returns when
    the last one arrived (-inf: none). The connection is closed after."""
    import protocol

    received = -math.inf
    try:
        while (left := deadline - time.monotonic()) > 0.0:
            try:
                message = await client.next(left)
            except (TimeoutError, protocol.ProtocolError, OSError):
                break
            if message is None:
                break
            if isinstance(message, protocol.Telemetry):
                history.add(message)
                received = time.monotonic()
    finally:
        await client.close()
    return received


async def _collect_team(
    targets: list[Target], duration_s: float
) -> tuple[dict[int, TelemetryHistory], set[int]]:
    """Every robot's history over ``duration_s``, and the robots silent at its end (nothing
    for SILENT_S, on our clock: the daemons' clocks need not agree)."""
    from racbotd.viz.history import TelemetryHistory
    from racbotd.viz.team import SILENT_S

    clients = await _connect_all(targets)
    histories = {client.robot_id: TelemetryHistory() for client in clients}
    deadline = time.monotonic() + duration_s
    received = await asyncio.gather(
        *(_collect(client, histories[client.robot_id], deadline) for client in clients)
    )
    end = time.monotonic()
    silent = {
        client.robot_id
        for client, last in zip(clients, received, strict=True)
        if end - last > SILENT_S
    }
    return histories, silent


def _team_snapshot(targets: list[Target], png: str, duration_s: float, full_field: bool) -> int:
    histories, silent = asyncio.run(_collect_team(targets, duration_s))
    total = sum(history.count for history in histories.values())
    if total == 0:
        raise CtlError(
            f"no Telemetry from any of the {len(targets)} daemons in {duration_s:g} s "
            "(telemetry.rate_hz = 0, or not localised yet?)"
        )
    from racbotd.viz.team import render_team_snapshot

    title = (
        f"racbotctl viz: {len(histories)} robots, {total} telemetry messages over {duration_s:g} s"
    )
    try:
        out = render_team_snapshot(
            histories, png, full_field=full_field, title=title, silent=silent
        )
    except OSError as exc:
        raise CtlError(f"cannot write {png}: {exc.strerror or exc}", EXIT_USAGE) from None
    counts = ", ".join(f"robot {rid} {h.count}" for rid, h in sorted(histories.items()))
    print(f"racbotctl viz: wrote {out} ({len(histories)} robots: {counts} telemetry messages)")
    return 0


async def _robot_ids(targets: list[Target]) -> list[int]:
    """The robot behind each target, from its daemon's Hello (a connection closed again)."""
    clients = await _connect_all(targets)
    await asyncio.gather(*(client.close() for client in clients))
    return [client.robot_id for client in clients]


def _team_window(targets: list[Target], full_field: bool) -> int:
    from racbotd.viz.feed import TelemetryFeed
    from racbotd.viz.history import TelemetryHistory

    ids = asyncio.run(_robot_ids(targets))
    feeds = {
        rid: TelemetryFeed(t.path, t.timeout_s, rid, t.key_file)
        for rid, t in zip(ids, targets, strict=True)
    }
    for feed in feeds.values():
        feed.start()
    try:
        for feed, target in zip(feeds.values(), targets, strict=True):
            problem = feed.wait_connected(target.timeout_s + 1.0)
            if problem is not None:
                raise CtlError(problem)
        histories = {rid: TelemetryHistory() for rid in feeds}

        def poll() -> dict[int, TelemetryHistory]:
            for rid, feed in feeds.items():
                for message in feed.drain():
                    histories[rid].add(message)
            return histories

        from racbotd.viz.team import run_team_window

        title = f"racbotctl viz: team of {len(feeds)} robots ({', '.join(t.path for t in targets)})"
        try:
            return run_team_window(poll, title, full_field=full_field)
        except Exception as exc:  # a toolkit that cannot open its window after all
            raise CtlError(f"cannot open a window: {type(exc).__name__}: {exc}") from None
    finally:
        for feed in feeds.values():
            feed.stop()
