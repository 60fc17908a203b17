"""racbotctl's ``viz`` subcommand: the live window, a live snapshot, or a recording as PNG.

    racbotctl [--socket PATH | --config PATH] viz [--full-field]     live window
    racbotctl [--socket PATH | --config PATH] viz --png FILE [--duration S]
                                                            live snapshot, headless
    racbotctl viz --png FILE RECORDING                      a flight recording, headless

``--socket``, ``--config``, ``--timeout`` and ``--key-file`` are racbotctl's global options,
resolved by ``racbotd.ctl.resolve_target`` as for every other command. matplotlib is
imported only inside the handlers: racbotctl's start-up, and the daemon, never load it.
Failures raise :class:`~racbotd._cli_common.CtlError`, one ``racbotctl: ...`` line from the
entry point: status 1 when the daemon cannot be reached, nothing was received or there is
nothing to draw, 2 for bad arguments, configurations or files; 130 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import asyncio
import math
from typing import TYPE_CHECKING

from racbotd._cli_common import EXIT_USAGE, CtlError

if TYPE_CHECKING:  # racbotd.ctl imports this module
    from racbotd.ctl import Target

__all__ = ["add_commands", "run"]

DEFAULT_DURATION_S = 3.0
"""Telemetry collected for a live snapshot (``--png`` without a recording) [s]."""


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
        "--socket or --config (before 'viz').",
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
        help="live views: show the whole field instead of following the robot",
    )
    viz.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """The ``viz`` handler: its exit status; failures raise CtlError (one line, printed by
    racbotctl's entry point, as for every command)."""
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
    from racbotd.ctl import resolve_target  # the other commands' rule (ctl imports us)

    target = resolve_target(args)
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
        from racbotd.ctl import connect_problem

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
