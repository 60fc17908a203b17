"""racbotctl's ``export`` subcommand: flight recordings into MCAP for Foxglove and PlotJuggler.

Exit 0: written; 2: not a readable recording, bad arguments, the output cannot be written,
or the ``foxglove`` extra is missing. Progress goes to stderr (at most once a second), the
summary to stdout.
"""

from __future__ import annotations

import argparse
import sys
import time

from racbotd._cli_common import EXIT_USAGE, CtlError

__all__ = ["add_commands"]

_INSTALL = "pip install 'racbotd[foxglove]'"


def add_commands(commands: argparse._SubParsersAction) -> None:
    """Register ``export`` on racbotctl's subcommands."""
    export = commands.add_parser(
        "export",
        help="convert flight recordings into an MCAP file for Foxglove",
        description="Write a flight recording (files of one daemon run, or a directory: its "
        "newest run) into an MCAP file of typed channels (protobuf: Foxglove's schemas and "
        "racbotd's own): every tick's inputs and outputs, the commands with their answers, "
        "the camera frames, the control loop's events, the estimate with its covariance, "
        "the reference and virtual points, the true pose of a simulated robot, and the "
        "field. The soft side is replayed on the way (the estimate and the plan are its "
        "state). Open OUT in Foxglove with the layout racbotd/foxglove/layout.json. "
        f"Needs the foxglove extra ({_INSTALL}). Exit 2: not a readable recording.",
    )
    export.add_argument(
        "recordings", nargs="+", metavar="RECORDING", help="a .rec file or a directory"
    )
    export.add_argument("--mcap", required=True, metavar="OUT", help="the MCAP file to write")
    export.add_argument(
        "--rate-hz",
        type=_rate,
        default=None,
        metavar="HZ",
        help="Telemetry-derived channels (estimate, pose, tf, scene) per second of robot "
        "time (default 50; ticks, commands, frames and events are all written)",
    )
    export.add_argument(
        "--prefix",
        default="/racbot",
        metavar="P",
        help="topic prefix (default /racbot, as the layout and the live view)",
    )
    export.add_argument("--quiet", action="store_true", help="no progress on stderr")
    export.set_defaults(handler=_export)


def _rate(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a rate in Hz: {text!r}") from None
    if not (0.0 < value <= 1000.0):
        raise argparse.ArgumentTypeError(f"the rate must be in (0, 1000] Hz, got {text}")
    return value


def _export(args: argparse.Namespace) -> int:
    try:
        from racbotd.flight.format import RecordingError
        from racbotd.foxglove.export import DEFAULT_RATE_HZ, ExportProgress, export_mcap
    except ImportError as exc:
        raise CtlError(
            f"export: {exc.name or exc} is not installed: {_INSTALL}", EXIT_USAGE
        ) from None
    shown = [0.0]

    def progress(p: ExportProgress) -> None:
        now = time.monotonic()
        if args.quiet or now - shown[0] < 1.0:
            return
        shown[0] = now
        print(
            f"export: file {p.file_index + 1}/{p.files}, {p.robot_time_s:.1f} s of robot "
            f"time, {p.messages} messages",
            file=sys.stderr,
            flush=True,
        )

    rate = args.rate_hz if args.rate_hz is not None else DEFAULT_RATE_HZ
    try:
        summary = export_mcap(args.recordings, args.mcap, rate, args.prefix, progress)
    except RecordingError as exc:
        raise CtlError(f"export: {exc}", EXIT_USAGE) from None
    except OSError as exc:
        where = exc.filename or args.mcap
        raise CtlError(f"export: cannot write {where}: {exc.strerror or exc}", EXIT_USAGE) from None
    print(
        f"wrote {summary.output}: {summary.total} messages on {len(summary.messages)} topics, "
        f"{summary.duration_s:.1f} s of robot time from {len(summary.files)} file(s)"
    )
    if not summary.replay_identical:
        print(
            f"racbotctl: export: warning: the replay diverged from the recording "
            f"({summary.replay_divergences} divergences; racbotctl replay shows them): the "
            "telemetry, odometry, pose, tf and scene channels are this racbotd's replay; the "
            "tick, command, camera and event channels are the recorded values",
            file=sys.stderr,
        )
    return 0
