"""racbotctl's argument parser: the global options and every subcommand's arguments, help
and examples, each subcommand bound to its handler (``handler`` in the namespace).

The handlers live by concern: :mod:`racbotd.ctl.codec_tools`, :mod:`racbotd.ctl.motion`,
:mod:`racbotd.ctl.monitor`; the flight recorder and the visualiser register their own
subcommands (:mod:`racbotd.flight.cli`, :mod:`racbotd.viz.cli`).
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Callable

import racbotd.flight.cli
import racbotd.foxglove.cli
import racbotd.viz.cli
from racbotd._cli_common import make_parser
from racbotd.ctl import codec_tools, monitor, motion

__all__ = ["DEFAULT_TIMEOUT_S", "build_parser"]

DEFAULT_TIMEOUT_S = 5.0
"""Default bound on connecting and on each reply [s]."""

_Formatter = argparse.RawDescriptionHelpFormatter


def _add_online(
    commands: argparse._SubParsersAction,
    name: str,
    handler: Callable[[argparse.Namespace], int],
    help_text: str,
    description: str,
    epilog: str | None = None,
) -> argparse.ArgumentParser:
    """Register a subcommand that talks to the daemon, its help laid out as written."""
    parser = commands.add_parser(
        name, help=help_text, description=description, epilog=epilog, formatter_class=_Formatter
    )
    parser.set_defaults(handler=handler)
    return parser


def _add_daemon_commands(commands: argparse._SubParsersAction) -> None:
    """Register the motion and monitoring subcommands with their arguments."""
    velocity = _add_online(
        commands,
        "set-velocity",
        motion.set_velocity_command,
        "drive in a direction at a speed (setVelocity)",
        "Send setVelocity: travel along ANGLE (world frame, counter-clockwise from +x) at "
        "SPEED.\nThe daemon's deadman (safety.command_timeout_s, 0.5 s by default) stops a "
        "setVelocity\nthat is not repeated: --for SECONDS repeats it every 0.1 s for that "
        "long, then sends\nspeed 0 (Ctrl-C: speed 0 at once, exit 130). Speeds above the "
        "robot's top speed are\nclamped by the daemon.",
        "examples:\n  racbotctl set-velocity 0 0.3 --for 2      # along +x at 0.3 m/s for 2 s\n"
        "  racbotctl set-velocity --deg 90 0.2 --for 1\n"
        "  racbotctl set-velocity -1.57 0.2 --for 0.5",
    )
    velocity.add_argument("angle", metavar="ANGLE", type=float, help="direction [rad]")
    velocity.add_argument("speed", metavar="SPEED", type=float, help="speed [m/s], 0 .. 10")
    velocity.add_argument("--deg", action="store_true", help="ANGLE is in degrees")
    velocity.add_argument(
        "--for",
        dest="for_s",
        metavar="SECONDS",
        type=float,
        default=None,
        help="repeat every 0.1 s for SECONDS, then send speed 0",
    )

    trajectory = _add_online(
        commands,
        "set-trajectory",
        motion.set_trajectory_command,
        "follow waypoints (setTrajectory)",
        "Send setTrajectory: the robot passes each waypoint in order with the world-frame "
        "velocity\ngiven there (default 0: it stops at a waypoint without velocity). Waypoints "
        "are\narguments X,Y[,VX,VY] (m, m/s) or --file FILE:\n"
        "  JSON: a list of objects with x_m, y_m and optionally vx_mps, vy_mps (default 0),\n"
        '        e.g. [{"x_m": 0.5, "y_m": 0, "vx_mps": 0.3, "vy_mps": 0}, {"x_m": 1, "y_m": 0.5}]'
        '\n        (an object with a "waypoints" list, such as a decoded SetTrajectory, too);\n'
        "  CSV:  one waypoint per line, x,y[,vx,vy]; '#' comments, blank lines and a header\n"
        "        line are skipped.\n"
        "A file starting with '[' or '{' (or named *.json) is JSON, any other CSV; '-' reads\n"
        "standard input. The daemon refuses what it cannot drive (exceeds_limit,\n"
        "infeasible_trajectory, ...).",
        "examples:\n  racbotctl set-trajectory 0.5,0,0.3,0 1,0.5\n"
        "  racbotctl set-trajectory --file path.csv\n"
        "  racbotctl set-trajectory -0.5,0 0,0",
    )
    # Python 3.13's rule for "looks like a negative number" (3.11 only takes -1 and -1.5):
    # `set-trajectory -0.5,0 0,0` then parses without '--'.
    trajectory._negative_number_matcher = re.compile(r"^-\.?\d")
    trajectory.add_argument(
        "waypoints", metavar="X,Y[,VX,VY]", nargs="*", help="waypoints [m, m/s]"
    )
    trajectory.add_argument("--file", metavar="FILE", help="waypoints from a JSON or CSV file")

    point = _add_online(
        commands,
        "set-point",
        motion.set_point_command,
        "drive to a point and stop (setPoint)",
        "Send setPoint: drive to (X, Y) in the world frame and stop there, turning to "
        "HEADING\n(counter-clockwise from +x) if given.",
        "examples:\n  racbotctl set-point 0.5 0.2\n  racbotctl set-point --deg 0 0 90\n"
        "  racbotctl set-point -1.5 0.75 3.14",
    )
    point.add_argument("x", metavar="X", type=float, help="x [m]")
    point.add_argument("y", metavar="Y", type=float, help="y [m]")
    point.add_argument(
        "heading", metavar="HEADING", type=float, nargs="?", help="final heading [rad]"
    )
    point.add_argument("--deg", action="store_true", help="HEADING is in degrees")

    _add_online(
        commands,
        "halt",
        motion.halt_command,
        "stop now and latch the operator halt (Halt)",
        "Send Halt: PWM cleared on the card at once, everything queued aborted, the robot "
        "brakes\nto rest. From racbotctl the Halt latches an operator halt: the brain's motion "
        "commands\nand kicks are refused (operator_halt) until a racbotctl motion command "
        "releases it.",
    )

    kick = _add_online(
        commands,
        "kick",
        motion.kick_command,
        "fire the kicker (Kick)",
        "Send Kick with POWER (fraction of full strength). The daemon refuses a kick while "
        "the\nkicker recharges (kicker_recharging) or a fault holds the outputs off.",
    )
    kick.add_argument(
        "power", metavar="POWER", type=float, nargs="?", default=1.0, help="0 .. 1 (default 1)"
    )

    status = _add_online(
        commands,
        "status",
        monitor.status_command,
        "show the daemon's state as a table",
        "Ask for a Status and take the next Telemetry (up to 1 s) for what only it carries:\n"
        "mode, localisation, pose and its standard deviations, velocities, reference and "
        "tracking\nerror, PWM, adaptive m and I, links, loop statistics, faults, counters.",
    )
    status.add_argument(
        "--json",
        action="store_true",
        help='one JSON object: {"status": Status, "telemetry": Telemetry or null}',
    )

    calibrate = _add_online(
        commands,
        "calibrate",
        _calibrate,
        "measure the geometry or the dynamics; print them and a TOML fragment",
        "Drive calibration moves from where the robot stands and compute from the daemon's\n"
        "flight recording of them (racbotctl must run on the robot, the recorder must be on):\n"
        "  odometry: UMBmark squares clockwise and counter-clockwise under vision (clear\n"
        "            --side + 0.3 m around the robot): both wheel radii and the wheelbase;\n"
        "  dynamics: back-and-forth runs and turns in place: mass, yaw inertia, frictions.\n"
        "The result is printed with its 1-sigma uncertainty, then as a [control.geometry] or\n"
        "[control.dynamics] TOML fragment. Nothing changes a configuration unless --apply:\n"
        "then the values are written into the --config file (comments kept; the previous file\n"
        "kept as PATH.bak) and take effect when racbotd restarts. --from-recording computes\n"
        "from a recording instead (nothing is driven). Ctrl-C sends Halt.",
        "examples:\n  racbotctl --config /etc/racbotd/racbotd.toml calibrate odometry\n"
        "  racbotctl --config /etc/racbotd/racbotd.toml calibrate dynamics --apply\n"
        "  racbotctl calibrate odometry --from-recording ~/.local/state/racbotd/recordings",
    )
    calibrate.add_argument("what", choices=("odometry", "dynamics"), help="what to measure")
    calibrate.add_argument(
        "--side", type=float, default=1.0, metavar="M", help="UMBmark square side [m] (1)"
    )
    calibrate.add_argument(
        "--squares", type=int, default=2, metavar="N", help="squares per direction (2)"
    )
    calibrate.add_argument("--output", metavar="FILE", help="also write the TOML fragment here")
    calibrate.add_argument(
        "--apply", action="store_true", help="write the values into the --config file"
    )
    calibrate.add_argument("--json", action="store_true", help="one JSON object on stdout")
    calibrate.add_argument(
        "--from-recording", metavar="PATH", help="compute from this recording; drive nothing"
    )
    calibrate.add_argument(
        "--start", type=float, metavar="S", help="with --from-recording: from this time [s]"
    )
    calibrate.add_argument(
        "--end", type=float, metavar="S", help="with --from-recording: up to this time [s]"
    )

    watch = _add_online(
        commands,
        "watch",
        monitor.watch_command,
        "show live telemetry",
        "Show every Telemetry the daemon pushes (10 Hz by default): redrawn in place on a\n"
        "terminal, one block per update otherwise. Ctrl-C ends it (exit 0).",
    )
    watch.add_argument("--json", action="store_true", help="one JSON line per Telemetry")
    watch.add_argument("--count", metavar="N", type=int, help="stop after N updates")
    watch.add_argument("--duration", metavar="S", type=float, help="stop after S seconds")


def _calibrate(args: argparse.Namespace) -> int:
    """``calibrate``: imported on use (numpy, scipy and the fits stay out of other commands)."""
    from racbotd.ctl.calibrate import calibrate_command

    return calibrate_command(args)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of racbotctl (exposed for tests and docs)."""
    parser, commands = make_parser("racbotctl", "Operator tool for racbotd.")
    parser.add_argument(
        "--socket",
        metavar="PATH",
        action=racbotd.viz.cli.SocketOption,
        help="racbotd's control socket (default: the one of --config, else of the embedded "
        "default configuration, else the installed service's /run/racbotd/control.sock); "
        "repeated: viz shows every robot (the team view), other commands take the last",
    )
    parser.add_argument(
        "--config",
        metavar="PATH",
        help="racbotd's TOML configuration, to find its control socket "
        "(e.g. /etc/racbotd/racbotd.toml)",
    )
    parser.add_argument(
        "--timeout",
        metavar="S",
        type=float,
        default=DEFAULT_TIMEOUT_S,
        help=f"bound on connecting and on each reply [s] (default {DEFAULT_TIMEOUT_S:g})",
    )
    parser.add_argument(
        "--key-file",
        metavar="PATH",
        help="pre-shared key (hex, mode 0600) for a daemon with [auth] control = true",
    )
    encode = commands.add_parser(
        "encode",
        help="encode a message given as JSON into a frame (hex)",
        description="Validate a message written as a JSON object, print its frame in hex. "
        'Example: racbotctl encode \'{"type": "Halt", "seq": 1, "stamp_s": 0.0}\'',
    )
    encode.add_argument("message", help="the message as a JSON object, with its type")
    encode.set_defaults(handler=codec_tools.encode_command)
    decode = commands.add_parser(
        "decode",
        help="decode frames given in hex into JSON, one line each",
        description="Decode one or more concatenated frames (hex, whitespace ignored).",
    )
    decode.add_argument("hex", help="frame bytes in hex")
    decode.set_defaults(handler=codec_tools.decode_command)
    _add_daemon_commands(commands)
    racbotd.flight.cli.add_commands(commands)
    racbotd.foxglove.cli.add_commands(commands)
    racbotd.viz.cli.add_commands(commands)
    return parser
