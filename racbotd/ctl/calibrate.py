"""racbotctl's ``calibrate odometry`` and ``calibrate dynamics``: measure the robot's geometry
or dynamics, print them with their uncertainty, write them as a TOML fragment.

    racbotctl [--config PATH] calibrate odometry|dynamics [--output FILE] [--apply] [--json]
              [--from-recording PATH [--start S] [--end S]]

Live (the default): the daemon drives the calibration's moves one after another
(:class:`~racbotd.calibration.runner.ProgramRunner`, fed with the daemon's Telemetry), each
``SetPoint`` once the robot rests at the previous one, starting from where the robot stands;
then the command reads the daemon's flight recording of that time (``Status.recording``: the
recorder must be on, and racbotctl must run on the robot, as the control socket does) and
computes. Ctrl-C or a move that is not reached sends Halt (exit 130 / 1).
``--from-recording``: compute from a recording instead (a file or a recording directory;
``--start``/``--end`` cut it on the daemon's clock), nothing driven.

The result goes to stdout (``--json``: one JSON object); the fragment to ``--output`` if given.
Nothing touches a configuration without ``--apply``: then the fragment's values are written
into the ``--config`` file in place (comments and layout kept, by tomlkit), after checking that
the result validates; the previous file is kept beside it as ``PATH.bak``. The daemon reads its
configuration at start: ``systemctl restart racbotd`` takes the new values.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import shutil
import sys
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import protocol
from racbotd._cli_common import EXIT_USAGE, CtlError
from racbotd.calibration.runner import ProgramRunner, recording_window
from racbotd.control_client import ControlClient
from racbotd.ctl.connect import Target, command, connected, resolve_target
from racbotd.ctl.errors import usage_error
from racbotd.ctl.interrupt import Interrupt, Interrupted
from racbotd.ctl.monitor import fetch_status

__all__ = ["apply_fragment", "calibrate_command"]

TELEMETRY_GAP_S = 2.0
"""No Telemetry for this long while driving: the calibration stops (Halt) [s]."""
FAULT_GRACE_S = 0.5
"""A fault in Telemetry this soon after a move may predate it (the move clears it) [s]."""


def _kind(args: argparse.Namespace) -> tuple[Callable[..., list], Callable[..., Any]]:
    """(program, computation) of the calibration ``args.what`` names."""
    if args.what == "odometry":
        from racbotd.calibration.odometry import calibrate_odometry, square_program

        def program(start: tuple[float, float, float]) -> list:
            return square_program(args.side, args.squares, start=start)

        return program, calibrate_odometry
    from racbotd.calibration.dynamics import calibrate_dynamics, excitation_program

    return lambda start: excitation_program(start=start), calibrate_dynamics


def calibrate_command(args: argparse.Namespace) -> int:
    """``calibrate odometry|dynamics``: module docstring."""
    if args.apply and not args.config:
        raise usage_error("calibrate --apply: give the daemon's --config file to write into")
    program, compute = _kind(args)
    if args.apply:
        _config(args.config)  # a file that does not validate is refused before anything moves
    if args.from_recording is not None:
        start = -math.inf if args.start is None else args.start
        end = math.inf if args.end is None else args.end
        path = args.from_recording
    else:
        if args.start is not None or args.end is not None:
            raise usage_error("calibrate: --start and --end go with --from-recording")
        path, start, end = asyncio.run(_drive(resolve_target(args), program))
    recording = _load(path, start, end)
    from racbotd.calibration import CalibrationError

    try:
        # The configuration the run was driven with is the recording's own (its header):
        # the counts were converted with its radii.
        result = compute(recording_window(recording, start, end))
    except CalibrationError as exc:
        raise CtlError(f"calibrate {args.what}: {exc}") from None
    fragment = result.toml_fragment()
    if args.json:
        print(json.dumps({"calibration": args.what, **result.as_dict(), "toml": fragment}))
    else:
        print("\n".join(result.summary_lines()))
        print()
        print(fragment.rstrip())
    if args.output:
        Path(args.output).write_text(fragment, encoding="utf-8")
    if args.apply:
        backup = apply_fragment(args.config, fragment)
        print(
            f"wrote the values into {args.config} (previous file: {backup}); "
            "`systemctl restart racbotd` takes them",
            file=sys.stderr,
        )
    return 0


def _config(path: str | None) -> Any:
    from racbotd.config_file import ConfigError, load_config

    try:
        return load_config(path)
    except ConfigError as exc:
        raise CtlError(str(exc), EXIT_USAGE) from None


def _load(path: str, start_s: float, end_s: float) -> Any:
    """The recording at ``path`` (a file, or a directory's newest run), only the files that
    hold [start_s, end_s] (a run of many files is not read whole)."""
    from racbotd.flight.format import RecordingError, load_recording, read_start, recording_files

    try:
        files = recording_files(path)
        starts = [read_start(f)[1] for f in files]
        keep = [
            f
            for i, f in enumerate(files)
            if (starts[i] is None or starts[i] <= end_s)
            and (i + 1 >= len(files) or starts[i + 1] is None or starts[i + 1] >= start_s)
        ]
        return load_recording(keep or files)
    except (RecordingError, OSError) as exc:
        raise CtlError(f"calibrate: cannot read the recording {path}: {exc}", EXIT_USAGE) from None


async def _drive(
    target: Target, program: Callable[[tuple[float, float, float]], list]
) -> tuple[str, float, float]:
    """Drive the program on the daemon; (its recording's path, start, end on its clock)."""
    async with connected(target) as client:
        status, telemetry = await fetch_status(client, target.timeout_s)
        if status.recording is None:
            raise CtlError(
                "calibrate: the daemon is not recording (recorder.enabled): the computation "
                "reads what it recorded"
            )
        if telemetry is None or not telemetry.localised:
            raise CtlError("calibrate: the robot is not localised (the moves need vision)")
        pose = telemetry.pose
        runner = ProgramRunner(program((pose.x_m, pose.y_m, pose.heading_rad)))
        start_s = time.monotonic()
        with Interrupt() as interrupt:
            try:
                await interrupt.unless(_run(client, target, runner))
            except Interrupted:
                await _halt(client, target)
                raise CtlError("calibrate: interrupted (Halt sent)", 130) from None
            except CtlError:
                await _halt(client, target)
                raise
        end_s = time.monotonic()
        status, _ = await fetch_status(client, target.timeout_s)
    if status.recording is None:
        raise CtlError("calibrate: the daemon stopped recording during the calibration")
    return os.path.dirname(status.recording) or ".", start_s, end_s


async def _run(client: ControlClient, target: Target, runner: ProgramRunner) -> None:
    """Feed Telemetry to the runner, send what it answers, until done (CtlError if failed)."""
    sent_s = time.monotonic()  # a fault held from before goes with the first move
    while not runner.done:
        try:
            message = await client.next(TELEMETRY_GAP_S)
        except TimeoutError:
            raise CtlError(f"calibrate: no Telemetry for {TELEMETRY_GAP_S:g} s") from None
        if message is None:
            raise CtlError("calibrate: racbotd closed the connection")
        if not isinstance(message, protocol.Telemetry):
            continue
        now = time.monotonic()
        if message.faults and now - sent_s > FAULT_GRACE_S:
            # A fault holds the motors at zero until a new plan: the moves cannot go on, and
            # what was recorded since is not a calibration's run.
            raise CtlError(
                f"calibrate: the daemon reports a fault, nothing computed: {message.faults[0]}"
            )
        p = message.pose
        move = runner.observe(now, p.x_m, p.y_m, p.heading_rad, message.v_mps, message.w_radps)
        if runner.failed is not None:
            raise CtlError(f"calibrate: {runner.failed}")
        if move is not None:
            await command(client, move, target.timeout_s)
            sent_s = time.monotonic()
            print(
                f"move {runner.index + 1}/{len(runner.moves)}: setPoint {move.x_m:+.3f} "
                f"{move.y_m:+.3f} {move.heading_rad or 0.0:+.3f}",
                file=sys.stderr,
            )


async def _halt(client: ControlClient, target: Target) -> None:
    """Halt the robot (best effort: the connection may be what failed)."""
    with contextlib.suppress(CtlError):
        await command(client, protocol.Halt(seq=0), target.timeout_s)


def apply_fragment(config_path: str, fragment: str) -> str:
    """Write ``fragment``'s tables into the TOML file at ``config_path`` in place (comments
    and layout kept), after checking the result validates; returns the backup's path."""
    import tomlkit

    from racbotd.config_file import ConfigError, parse_config

    path = Path(config_path)
    try:
        text = path.read_text(encoding="utf-8")
        document = tomlkit.parse(text)
    except (OSError, tomlkit.exceptions.TOMLKitError) as exc:
        raise CtlError(f"calibrate --apply: cannot read {path}: {exc}", EXIT_USAGE) from None
    for dotted, values in _tables(tomllib.loads(fragment)):
        table: Any = document
        for part in dotted:
            if part not in table:
                table[part] = tomlkit.table()
            table = table[part]
        for key, value in values.items():
            table[key] = value
    new_text = tomlkit.dumps(document)
    try:
        parse_config(tomllib.loads(new_text), str(path))
    except ConfigError as exc:
        raise CtlError(f"calibrate --apply: the result would not validate: {exc}") from None
    backup = f"{path}.bak"
    tmp = f"{path}.calibrate-tmp"
    shutil.copy2(path, backup)  # the previous file, its mode and times kept
    with open(tmp, "w", encoding="utf-8") as out:
        out.write(new_text)
        out.flush()
        os.fsync(out.fileno())
    shutil.copymode(path, tmp)
    os.replace(tmp, path)  # readers see the old file or the new one, never half of it
    return backup


def _tables(
    data: dict[str, Any], prefix: tuple[str, ...] = ()
) -> list[tuple[tuple[str, ...], dict[str, Any]]]:
    """The leaf tables of a parsed TOML fragment: (their dotted path, their plain values)."""
    leaves = {k: v for k, v in data.items() if not isinstance(v, dict)}
    out = [(prefix, leaves)] if leaves else []
    for key, value in data.items():
        if isinstance(value, dict):
            out += _tables(value, (*prefix, key))
    return out
