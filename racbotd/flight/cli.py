"""racbotctl's ``record`` and ``replay`` subcommands.

``record DEST`` saves the running daemon's flight recording of the last (or next) seconds:
it asks the daemon for its current file, then copies the files of that run that cover the
window into DEST (each file starts with a snapshot, so the copy replays on its own).
``replay PATH`` re-runs both cores on a recording and reports any divergence.
Heavy imports (numpy, the core) happen inside the handlers: racbotctl starts fast.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time

from racbotd._cli_common import EXIT_USAGE, CtlError

__all__ = ["add_commands"]


def add_commands(commands: argparse._SubParsersAction) -> None:
    """Register ``record`` and ``replay`` on racbotctl's subcommands."""
    record = commands.add_parser(
        "record",
        help="save the daemon's flight recording of the last or next seconds",
        description="Copy the running daemon's flight-recorder files that cover the last "
        "--last seconds (default 60), or the next --next seconds, into DEST (created). The "
        "files replay on their own (racbotctl replay DEST) and plot (racbotctl viz --png "
        "OUT.png DEST). The newest ~0.2 s may still be in the daemon's buffer.",
    )
    record.add_argument("dest", metavar="DEST", help="directory to copy the recording into")
    window = record.add_mutually_exclusive_group()
    window.add_argument("--last", type=_seconds, default=None, metavar="S", help="seconds back")
    window.add_argument("--next", type=_seconds, default=None, metavar="S", help="wait S s first")
    record.set_defaults(handler=_record)
    replay = commands.add_parser(
        "replay",
        help="re-run the control loop and the soft side on a recording, report divergence",
        description="Rebuild both of the daemon's cores (the control loop's and the soft "
        "side's: planner, EKF, rules) from a recording's configuration and each file's "
        "snapshot, feed them the recorded counter reads, card faults, commands, camera frames "
        "and tick records, and compare every tick's inputs and outputs, every control-loop "
        "event, every message to the control loop and every answer with the recorded ones, "
        "bit for bit. PATH: a .rec file, or a directory (its newest run, file by file). "
        "Exit 0: identical; 1: diverged; 2: not a readable recording.",
    )
    replay.add_argument("path", metavar="PATH", help="a recording file or directory")
    replay.add_argument("--json", action="store_true", help="one JSON object on stdout")
    replay.set_defaults(handler=_replay)


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not (0.0 < value <= 86400.0):
        raise argparse.ArgumentTypeError(f"seconds must be in (0, 86400], got {text}")
    return value


# --- replay ---------------------------------------------------------------------------------
def _replay(args: argparse.Namespace) -> int:
    from racbotd.flight.format import RecordingError
    from racbotd.flight.replay import replay_recording

    try:
        report = replay_recording(args.path)
    except RecordingError as exc:
        raise CtlError(f"replay: {exc}", EXIT_USAGE) from None
    print(json.dumps(report.as_dict()) if args.json else report.summary())
    return 0 if report.identical else 1


# --- record ---------------------------------------------------------------------------------
def _record(args: argparse.Namespace) -> int:
    # racbotd.ctl imports this module: its helpers are imported here, when a command runs.
    import protocol
    from racbotd.control_client import ControlClient
    from racbotd.ctl.connect import Target, request, run_online

    async def current(client: ControlClient, target: Target) -> str | None:
        status = await request(client, protocol.StatusRequest(seq=0), target.timeout_s)
        if not isinstance(status, protocol.Status):
            raise CtlError(f"racbotd answered the StatusRequest with a {status.type}")
        return status.recording

    path = run_online(args, current)
    if path is None:
        raise CtlError("the daemon is not recording (recorder.enabled = false in its config)")
    if args.next is not None:
        print(f"recording the next {args.next:g} s ...", file=sys.stderr)
        time.sleep(args.next)
        window_s = args.next
    else:
        window_s = args.last if args.last is not None else 60.0
    try:
        copied = _copy_window(str(path), window_s, args.dest)
    except OSError as exc:
        where = f": {exc.filename}" if exc.filename else ""
        raise CtlError(f"record: {exc.strerror or exc}{where}") from None
    for name in copied:
        print(name)
    print(
        f"{len(copied)} file(s) in {args.dest}; replay: racbotctl replay {args.dest}; "
        f"plot: racbotctl viz --png OUT.png {args.dest}",
        file=sys.stderr,
    )
    return 0


def _copy_window(current: str, window_s: float, dest: str) -> list[str]:
    """Copy the files of ``current``'s run that overlap the last ``window_s`` seconds."""
    from racbotd.flight.format import RecordingError, read_header, read_start

    directory = os.path.dirname(current)
    run = read_header(current)["run_id"]
    starts: list[tuple[int, float, str]] = []
    for name in os.listdir(directory):
        full = os.path.join(directory, name)
        try:
            header, start = read_start(full)
        except RecordingError:
            continue
        if header.get("run_id") == run and start is not None:
            starts.append((int(header["file_index"]), start, full))
    starts.sort()
    since = time.monotonic() - window_s  # the daemon's clock: CLOCK_MONOTONIC, this host
    chosen = [s for i, s in enumerate(starts) if i + 1 == len(starts) or starts[i + 1][1] > since]
    os.makedirs(dest, exist_ok=True)
    copied = []
    for _, _, full in chosen:
        target = os.path.join(dest, os.path.basename(full))
        shutil.copyfile(full, target)
        copied.append(target)
    return copied
