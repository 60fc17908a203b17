"""racbotctl: the operator's command-line tool (``racbotctl = "racbotd.ctl:main"``).

Two kinds of subcommands:

- offline protocol tools: ``encode`` turns a message written as JSON into the exact frame
  bytes, ``decode`` turns captured frame bytes back into JSON (what a developer of another
  team's brain checks a client against);
- commands to a running ``racbotd`` over its control socket (Unix domain, the protocol's
  framing, role ``control``): ``set-velocity``, ``set-trajectory``, ``set-point``, ``halt``,
  ``kick`` (each answered by one Ack or Error), ``status`` and ``watch`` (Telemetry). The
  flight recorder and the visualiser register ``record``, ``replay`` and ``viz``
  (:mod:`racbotd.flight.cli`, :mod:`racbotd.viz.cli`).

Modules, one concern each:

- :mod:`racbotd.ctl.args`: the argument parser (global options, every subcommand);
- :mod:`racbotd.ctl.codec_tools`: ``encode`` and ``decode``;
- :mod:`racbotd.ctl.messages`: arguments into protocol messages (bounds, angles, waypoints
  from arguments or a JSON or CSV file);
- :mod:`racbotd.ctl.connect`: finding the control socket, connecting, one request or
  command, and the wording of every way that fails;
- :mod:`racbotd.ctl.interrupt`: Ctrl-C and SIGTERM during the long commands;
- :mod:`racbotd.ctl.motion`: ``set-velocity``, ``set-trajectory``, ``set-point``, ``halt``,
  ``kick``;
- :mod:`racbotd.ctl.monitor`: ``status`` and ``watch``;
- :mod:`racbotd.ctl.format`: the text of the ``status`` table and the ``watch`` block;
- :mod:`racbotd.ctl.errors`: the usage error and the one-line wording they all share;
- this package: :func:`main`, the entry point (also ``python -m racbotd.ctl``).

Every failure is one line on stderr, ``racbotctl: ...``, and an exit status: 1 when the
daemon cannot be reached, times out or refuses (its Error code in the line), 2 for bad
arguments or configuration, 128 + signal number when interrupted. :class:`CtlError` carries
the line to :func:`main`; nothing else reaches the user as a traceback.

Start-up stays light (protocol and pydantic, no numpy): the configuration and the daemon's
rule for the default socket path (``racbotd.config_file``, ``racbotd.paths``) are imported
only when ``--socket`` alone does not name the socket.
"""

from __future__ import annotations

import os
import signal
import sys

from racbotd._cli_common import EXIT_FAILURE, EXIT_USAGE, CtlError, dispatch
from racbotd.ctl.args import build_parser

__all__ = ["EXIT_FAILURE", "EXIT_USAGE", "CtlError", "build_parser", "main"]


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``racbotctl``; returns the process exit status."""
    try:
        return dispatch(build_parser(), argv)
    except CtlError as exc:
        print(f"racbotctl: {exc}", file=sys.stderr)
        return exc.status
    except KeyboardInterrupt:
        return 128 + signal.SIGINT
    except BrokenPipeError:
        # The reader went away (`racbotctl watch --json | head -3`): a normal end. Point
        # stdout at /dev/null so the interpreter's final flush does not fail again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except Exception as exc:  # a bug: still one line (with what it was) rather than a trace
        print(f"racbotctl: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_FAILURE
