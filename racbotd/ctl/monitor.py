"""racbotctl's monitoring commands: ``status`` (one Status, completed by a Telemetry, as
a table or JSON) and ``watch`` (every Telemetry the daemon pushes, redrawn in place on a
terminal, appended otherwise, or one JSON line each).

The text itself comes from :mod:`racbotd.ctl.format`; this module talks to the daemon and
writes to the terminal.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import shutil
import sys

import protocol
from racbotd._cli_common import CtlError
from racbotd.control_client import ControlClient
from racbotd.ctl.connect import Target, run_online, send
from racbotd.ctl.errors import one_line, usage_error
from racbotd.ctl.format import status_lines, telemetry_lines
from racbotd.ctl.interrupt import Interrupt, Interrupted

__all__ = ["TELEMETRY_WAIT_S", "fetch_status", "status_command", "watch_command"]

TELEMETRY_WAIT_S = 1.0
"""status waits this long after the Status for a Telemetry (10 Hz by default) [s]."""


async def fetch_status(
    client: ControlClient, timeout_s: float
) -> tuple[protocol.Status, protocol.Telemetry | None]:
    """A Status (within ``timeout_s``) and the newest Telemetry seen until TELEMETRY_WAIT_S
    after it (None if none came: telemetry off or not started)."""
    loop = asyncio.get_running_loop()
    seq = send(client, protocol.StatusRequest(seq=0))
    status: protocol.Status | None = None
    telemetry: protocol.Telemetry | None = None
    deadline = loop.time() + timeout_s
    while status is None or telemetry is None:
        try:
            async with asyncio.timeout_at(deadline):
                message = await client.next()
        except TimeoutError:
            if status is None:
                raise CtlError(
                    f"timed out after {timeout_s:g} s waiting for racbotd's Status"
                ) from None
            break
        except (OSError, protocol.ProtocolError) as exc:
            raise CtlError(f"lost the connection to racbotd: {exc}") from None
        if message is None:
            raise CtlError("racbotd closed the connection before answering StatusRequest")
        if isinstance(message, protocol.Telemetry):
            telemetry = message
        elif getattr(message, "in_reply_to", None) == seq:
            if isinstance(message, protocol.Error):
                raise CtlError(
                    f"racbotd refused StatusRequest: {message.code}: {one_line(message.reason)}"
                )
            if not isinstance(message, protocol.Status):
                raise CtlError(f"racbotd answered StatusRequest with a {message.type}")
            status = message
            deadline = loop.time() + TELEMETRY_WAIT_S
    return status, telemetry


def status_command(args: argparse.Namespace) -> int:
    """``status [--json]``: the daemon's Status and latest Telemetry, as a table or JSON."""

    async def body(client: ControlClient, target: Target) -> int:
        status, telemetry = await fetch_status(client, target.timeout_s)
        if args.json:
            print(
                json.dumps(
                    {
                        "status": status.model_dump(mode="json"),
                        "telemetry": None
                        if telemetry is None
                        else telemetry.model_dump(mode="json"),
                    }
                )
            )
        else:
            width = shutil.get_terminal_size((100, 24)).columns
            print("\n".join(status_lines(status, telemetry, target.path, width)))
        return 0

    return run_online(args, body)


ANSI_HOME_CLEAR = "\x1b[H\x1b[2J"
ANSI_HOME = "\x1b[H"
ANSI_CLEAR_LINE_END = "\x1b[K"
ANSI_CLEAR_BELOW = "\x1b[J"


def watch_command(args: argparse.Namespace) -> int:
    """``watch [--json] [--count N] [--duration S]``: every Telemetry until N, S or Ctrl-C
    (exit 0); no Telemetry within --timeout is a failure (exit 1)."""
    if args.count is not None and args.count < 1:
        raise usage_error(f"watch: --count must be at least 1, got {args.count}")
    duration = args.duration
    if duration is not None and not (math.isfinite(duration) and duration > 0.0):
        raise usage_error(
            f"watch: --duration must be a positive number of seconds, got {duration!r}"
        )

    async def body(client: ControlClient, target: Target) -> int:
        loop = asyncio.get_running_loop()
        end = None if duration is None else loop.time() + duration
        tty = not args.json and sys.stdout.isatty()
        shown = 0
        with Interrupt() as interrupt:
            if tty:
                sys.stdout.write(ANSI_HOME_CLEAR)
            while args.count is None or shown < args.count:
                wait = target.timeout_s if end is None else min(target.timeout_s, end - loop.time())
                if wait <= 0.0:
                    break
                try:
                    message = await interrupt.unless(client.next(wait))
                except Interrupted:
                    break  # Ctrl-C: the normal end of a watch
                except TimeoutError:
                    if end is not None and loop.time() >= end - 1e-3:
                        break
                    raise CtlError(
                        f"no Telemetry from racbotd at {target.path} within "
                        f"{target.timeout_s:g} s (is its telemetry.rate_hz 0?)"
                    ) from None
                except (OSError, protocol.ProtocolError) as exc:
                    raise CtlError(f"lost the connection to racbotd: {exc}") from None
                if message is None:
                    raise CtlError(f"racbotd at {target.path} closed the connection")
                if not isinstance(message, protocol.Telemetry):
                    continue
                shown += 1
                _show_telemetry(message, target.path, args.json, tty)
        return 0

    return run_online(args, body)


def _show_telemetry(telemetry: protocol.Telemetry, path: str, as_json: bool, tty: bool) -> None:
    """One update of ``watch``: a JSON line, a block redrawn in place, or a block appended."""
    out = sys.stdout
    if as_json:
        out.write(json.dumps(telemetry.model_dump(mode="json")) + "\n")
    elif tty:
        lines = [*telemetry_lines(telemetry, path), "(Ctrl-C to stop)"]
        out.write(ANSI_HOME + "".join(line + ANSI_CLEAR_LINE_END + "\n" for line in lines))
        out.write(ANSI_CLEAR_BELOW)
    else:
        out.write("\n".join(telemetry_lines(telemetry, path)) + "\n\n")
    out.flush()
