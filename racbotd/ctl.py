"""racbotctl: the operator's command-line tool.

Two kinds of subcommands:

- offline protocol tools: ``encode`` turns a message written as JSON into the exact frame
  bytes, ``decode`` turns captured frame bytes back into JSON (what a developer of another
  team's brain checks a client against);
- commands to a running ``racbotd`` over its control socket (Unix domain, the protocol's
  framing, role ``control``): ``set-velocity``, ``set-trajectory``, ``set-point``, ``halt``,
  ``kick`` (each answered by one Ack or Error), ``status`` and ``watch`` (Telemetry). The
  flight recorder and the visualiser register ``record``, ``replay`` and ``viz``
  (:mod:`racbotd.flight.cli`, :mod:`racbotd.viz.cli`).

Every failure is one line on stderr, ``racbotctl: ...``, and an exit status: 1 when the
daemon cannot be reached, times out or refuses (its Error code in the line), 2 for bad
arguments or configuration, 128 + signal number when interrupted. :class:`CtlError` carries
the line to :func:`main`; nothing else reaches the user as a traceback.

Start-up stays light (protocol and pydantic, no numpy): :mod:`racbotd.daemon.service`,
which owns the rule for the default socket path and pulls in the estimator's numpy and
scipy, is imported only when ``--socket`` is not given.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import grp
import json
import math
import os
import re
import shutil
import signal
import sys
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import msgpack
from pydantic import BaseModel, ValidationError

import protocol
import racbotd.flight.cli
import racbotd.viz.cli
from racbotd import ctl_format
from racbotd._cli_common import EXIT_FAILURE, EXIT_USAGE, CtlError, dispatch, make_parser
from racbotd.control_client import ControlClient, ControlSocketError

__all__ = ["EXIT_FAILURE", "EXIT_USAGE", "CtlError", "build_parser", "main"]

DEFAULT_TIMEOUT_S = 5.0
"""Default bound on connecting and on each reply [s]."""
REPEAT_PERIOD_S = 0.1
"""set-velocity --for re-sends the command this often [s]: five times within the daemon's
default deadman (safety.command_timeout_s, 0.5 s), so one late repeat does not stop it."""
TELEMETRY_WAIT_S = 1.0
"""status waits this long after the Status for a Telemetry (10 Hz by default) [s]."""
MAX_FOR_S = 24 * 3600.0
"""Upper bound of set-velocity --for [s] (a typo guard, not a safety limit)."""

T = TypeVar("T")


def _usage(message: str) -> CtlError:
    return CtlError(message, EXIT_USAGE)


def _one_line(text: str) -> str:
    return " ".join(text.split())


# --- offline protocol tools --------------------------------------------------------------------


def _encode(args: argparse.Namespace) -> int:
    try:
        obj = json.loads(args.message)
    except json.JSONDecodeError as exc:
        print(f"racbotctl encode: argument is not JSON: {exc}", file=sys.stderr)
        return 2
    if not isinstance(obj, dict):
        print("racbotctl encode: the message must be a JSON object", file=sys.stderr)
        return 2
    try:
        # Same path as the wire: validate with the codec's rules, then encode.
        message = protocol.decode_payload(msgpack.packb(obj, use_bin_type=True))
    except protocol.ProtocolError as exc:
        print(f"racbotctl encode: {exc}", file=sys.stderr)
        return 2
    print(protocol.encode_frame(message).hex())
    return 0


def _decode(args: argparse.Namespace) -> int:
    text = "".join(args.hex.split())
    try:
        data = bytes.fromhex(text)
    except ValueError as exc:
        print(f"racbotctl decode: argument is not hex: {exc}", file=sys.stderr)
        return 2
    decoder = protocol.FrameDecoder()
    decoder.feed(data)
    status = 0
    while True:
        try:
            message = decoder.next_message()
        except protocol.ProtocolError as exc:
            print(f"racbotctl decode: {exc}", file=sys.stderr)
            status = 1
            if exc.fatal:
                break
            continue
        if message is None:
            break
        print(json.dumps(message.model_dump(mode="json", exclude_none=True)))
    try:
        decoder.end_of_stream()
    except protocol.ProtocolError as exc:
        print(f"racbotctl decode: {exc}", file=sys.stderr)
        status = 1
    return status


# --- arguments into messages -------------------------------------------------------------------


def _bounds(model: type[BaseModel], name: str) -> tuple[float, float]:
    """The protocol's [ge, le] bounds of a field, read from the schema (one source)."""
    lo, hi = -math.inf, math.inf
    for item in model.model_fields[name].metadata:
        lo = getattr(item, "ge", lo)
        hi = getattr(item, "le", hi)
    return lo, hi


def _number(command: str, what: str, value: float, model: type[BaseModel], name: str) -> float:
    """``value`` if finite and within the protocol's bounds of ``model.name``, else a usage
    error naming the argument (``what``, with its unit)."""
    if not math.isfinite(value):
        raise _usage(f"{command}: {what} must be a finite number, got {value!r}")
    lo, hi = _bounds(model, name)
    if not lo <= value <= hi:
        raise _usage(f"{command}: {what} must be in [{lo:g}, {hi:g}], got {value:g}")
    return value


def _angle(command: str, what: str, value: float, degrees: bool) -> float:
    """An angle argument in radians (converted from degrees with --deg), within the
    protocol's [-2 pi, 2 pi]; a radian value out of range most likely was meant in degrees."""
    if not math.isfinite(value):
        raise _usage(f"{command}: {what} must be a finite number, got {value!r}")
    lo, hi = _bounds(protocol.Pose, "heading_rad")
    if degrees:
        if not math.degrees(lo) <= value <= math.degrees(hi):
            raise _usage(f"{command}: {what} must be in [-360, 360] deg, got {value:g}")
        return math.radians(value)
    if not lo <= value <= hi:
        raise _usage(
            f"{command}: {what} must be in [-2 pi, 2 pi] rad, got {value:g} (degrees? add --deg)"
        )
    return value


def _build(command: str, model: Callable[..., T], **fields: Any) -> T:
    """Construct a message; a schema refusal becomes a one-line usage error."""
    try:
        return model(**fields)
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        where = ".".join(str(part) for part in first["loc"]) or "message"
        raise _usage(f"{command}: {where}: {first['msg']} (got {first['input']!r})") from None


def _stamped(message: T) -> T:
    """``message`` stamped with this host's monotonic clock (the daemon's clock on one host:
    it uses the stamp for latency statistics only)."""
    return message.model_copy(update={"stamp_s": time.monotonic()})  # type: ignore[attr-defined]


WAYPOINT_FIELDS = ("x_m", "y_m", "vx_mps", "vy_mps")


def _waypoint(values: list[float], where: str) -> protocol.Waypoint:
    """A Waypoint from 2 (x, y) or 4 (x, y, vx, vy) numbers; ``where`` names them in errors."""
    values = values + [0.0] * (4 - len(values))
    for name, value in zip(WAYPOINT_FIELDS, values, strict=True):
        _number("set-trajectory", f"{where}: {name}", value, protocol.Waypoint, name)
    return protocol.Waypoint(**dict(zip(WAYPOINT_FIELDS, values, strict=True)))


def _csv_numbers(text: str, where: str) -> list[float] | None:
    """The numbers of one ``x,y[,vx,vy]`` item; None when its first cell is not a number (a
    CSV header); a usage error for any other malformed item."""
    cells = [cell.strip() for cell in text.split(",")]
    numbers = []
    for i, cell in enumerate(cells):
        try:
            numbers.append(float(cell))
        except ValueError:
            if i == 0:
                return None
            raise _usage(f"set-trajectory: {where}: {cell!r} is not a number") from None
    if len(numbers) not in (2, 4):
        raise _usage(
            f"set-trajectory: {where}: expected X,Y or X,Y,VX,VY, got {len(numbers)} values"
        )
    return numbers


def waypoints_from_args(items: list[str]) -> list[protocol.Waypoint]:
    """Waypoints from ``X,Y[,VX,VY]`` command-line items."""
    waypoints = []
    for index, item in enumerate(items, 1):
        where = f"waypoint {index} ({item!r})"
        numbers = _csv_numbers(item, where)
        if numbers is None:
            raise _usage(f"set-trajectory: {where}: expected X,Y or X,Y,VX,VY (numbers)")
        waypoints.append(_waypoint(numbers, f"waypoint {index}"))
    return waypoints


def _json_waypoints(data: Any, source: str) -> list[protocol.Waypoint]:
    if isinstance(data, dict) and "waypoints" in data:
        data = data["waypoints"]  # e.g. a SetTrajectory message printed by `decode`
    if not isinstance(data, list):
        raise _usage(f"set-trajectory: {source}: expected a JSON list of waypoint objects")
    waypoints = []
    for index, item in enumerate(data, 1):
        where = f"{source}: waypoint {index}"
        if not isinstance(item, dict):
            raise _usage(f"set-trajectory: {where}: expected an object with x_m, y_m")
        unknown = sorted(set(item) - set(WAYPOINT_FIELDS))
        if unknown:
            raise _usage(
                f"set-trajectory: {where}: unknown key {unknown[0]!r} "
                f"(keys: {', '.join(WAYPOINT_FIELDS)})"
            )
        values = []
        for name in WAYPOINT_FIELDS:
            value = item.get(name, None if name in ("x_m", "y_m") else 0.0)
            if value is None:
                raise _usage(f"set-trajectory: {where}: {name} is missing")
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise _usage(f"set-trajectory: {where}: {name} must be a number, got {value!r}")
            values.append(float(value))
        waypoints.append(_waypoint(values, where))
    return waypoints


def waypoints_from_file(path: str) -> list[protocol.Waypoint]:
    """Waypoints from a file (``-``: standard input): JSON when it starts with ``[`` or
    ``{`` (or is named ``*.json``), else CSV lines ``x,y[,vx,vy]`` (``#`` comments, blank
    lines and a header line are skipped)."""
    source = "stdin" if path == "-" else path
    try:
        text = sys.stdin.read() if path == "-" else Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = getattr(exc, "strerror", None) or str(exc)
        raise _usage(f"set-trajectory: cannot read {source}: {reason}") from None
    if path.endswith(".json") or text.lstrip().startswith(("[", "{")):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise _usage(f"set-trajectory: {source} is not valid JSON: {exc}") from None
        waypoints = _json_waypoints(data, source)
    else:
        waypoints = []
        for number, line in enumerate(text.splitlines(), 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            where = f"{source} line {number}"
            numbers = _csv_numbers(line, where)
            if numbers is None:
                if waypoints:
                    raise _usage(f"set-trajectory: {where}: {line!r} is not x,y[,vx,vy]")
                continue  # a header line before the first waypoint
            waypoints.append(_waypoint(numbers, where))
    if not waypoints:
        raise _usage(f"set-trajectory: {source} holds no waypoints")
    return waypoints


# --- reaching the daemon -----------------------------------------------------------------------


@dataclass(frozen=True)
class Target:
    """Where and how to reach the daemon, from the global options."""

    path: str
    timeout_s: float
    robot_id: int | None = None
    """The robot (from --config); None: learnt from the daemon's Hello (--socket only)."""
    config_source: str | None = None
    """The configuration the path came from (None: --socket only)."""
    command_timeout_s: float | None = None
    """That configuration's deadman (safety.command_timeout_s) [s]."""
    key_file: str | None = None
    """--key-file: the pre-shared key of an authenticated control socket (PROTOCOL.md §9)."""


def _load_config(path: str | None) -> Any:
    from racbotd.config_file import ConfigError, load_config

    try:
        return load_config(path)
    except ConfigError as exc:
        problems = "; ".join(f"{where}: {reason}" for where, reason in exc.problems[:2])
        more = len(exc.problems) - 2
        extra = f" (and {more} more, see `racbotd check-config {path}`)" if more > 0 else ""
        raise _usage(f"cannot use the configuration {exc.source}: {problems}{extra}") from None


def resolve_target(args: argparse.Namespace) -> Target:
    """The control socket's path: --socket; else the one of --config's file; else the
    embedded default configuration's (both through the daemon's own rule), or the installed
    service's (/run/racbotd/control.sock) when only that one exists."""
    timeout_s = args.timeout
    if not (math.isfinite(timeout_s) and timeout_s > 0.0):
        raise _usage(f"--timeout must be a positive number of seconds, got {timeout_s!r}")
    if args.socket and not args.config:
        return Target(args.socket, timeout_s, key_file=args.key_file)
    config = _load_config(args.config)
    source = args.config or "the embedded default configuration"
    if args.socket:
        path = args.socket
    else:
        from racbotd.paths import SYSTEMD_CONTROL_SOCKET, control_socket_path

        path = control_socket_path(config)
        if not args.config and not os.path.exists(path) and os.path.exists(SYSTEMD_CONTROL_SOCKET):
            path = SYSTEMD_CONTROL_SOCKET  # nothing given, and the installed service runs
    key_file = args.key_file
    if key_file is None and config.auth.control and config.auth.key_file:
        key_file = config.auth.key_file  # the daemon's own key (readable by its group)
    return Target(
        path,
        timeout_s,
        config.robot.id,
        source,
        config.safety.command_timeout_s,
        key_file=key_file,
    )


def _group_hint(path: str) -> str:
    """`` ('racbotd')``: the group owning the socket or, if it cannot be seen, its folder."""
    for candidate in (path, os.path.dirname(os.path.abspath(path))):
        try:
            return f" ({grp.getgrgid(os.stat(candidate).st_gid).gr_name!r})"
        except (OSError, KeyError):
            continue
    return ""


def connect_problem(target: Target, exc: ControlSocketError) -> str:
    """One line saying why ``ControlClient.connect`` failed, from the OSError behind it."""
    path = target.path
    cause = exc.__context__
    if isinstance(cause, FileNotFoundError):
        return (
            f"racbotd is not running at {path}: no such socket (is the daemon started? "
            "otherwise give its --socket or --config)"
        )
    if isinstance(cause, ConnectionRefusedError):
        return (
            f"racbotd is not running at {path}: connection refused (a file is left there, "
            "but nothing accepts connections on it)"
        )
    if isinstance(cause, PermissionError):
        return (
            f"permission denied on the control socket {path}: this user must be in the "
            f"daemon's group{_group_hint(path)} to command the robot (README, 'Running on "
            "the robot'), then log in again"
        )
    if isinstance(cause, ConnectionResetError | BrokenPipeError) or (
        cause is None and "did not accept" in str(exc)
    ):
        return (
            f"racbotd at {path} closed the connection at once (is it serving "
            "links.max_control_clients racbotctl connections already?)"
        )
    if isinstance(cause, TimeoutError):
        return f"timed out after {target.timeout_s:g} s: no answer from racbotd at {path}"
    if isinstance(cause, OSError):
        return f"cannot connect to racbotd at {path}: {cause.strerror or cause}"
    return _one_line(str(exc))


@contextlib.asynccontextmanager
async def connected(target: Target) -> AsyncIterator[ControlClient]:
    """A ControlClient on ``target`` (Hello exchanged), closed at the end; CtlError if the
    daemon cannot be reached."""
    try:
        client = await ControlClient.connect(
            target.path, target.timeout_s, target.robot_id, key_file=target.key_file
        )
    except ControlSocketError as exc:
        raise CtlError(connect_problem(target, exc)) from None
    try:
        yield client
    finally:
        await client.close()


WIRE_NAMES = {
    "SetVelocity": "setVelocity",
    "SetTrajectory": "setTrajectory",
    "SetPoint": "setPoint",
}
"""How the operator knows the commands (the paper's names); others keep their type."""


def _wire_name(message: protocol.Message) -> str:
    return WIRE_NAMES.get(message.type, message.type)


def _send(client: ControlClient, message: protocol.Message) -> int:
    try:
        return client.send(message)
    except protocol.ProtocolError as exc:  # e.g. a frame over the size limit
        raise _usage(f"cannot send {_wire_name(message)}: {exc}") from None


async def request(
    client: ControlClient, message: protocol.Message, timeout_s: float
) -> protocol.Message:
    """Send ``message``, return its answer (Ack, Status); CtlError on an Error, a timeout
    or a lost connection."""
    what = _wire_name(message)
    seq = _send(client, message)
    try:
        reply = await client.reply(seq, timeout_s)
    except TimeoutError:
        raise CtlError(
            f"timed out after {timeout_s:g} s waiting for racbotd's answer to {what}"
        ) from None
    except ControlSocketError:
        raise CtlError(f"racbotd closed the connection before answering {what}") from None
    except (OSError, protocol.ProtocolError) as exc:
        raise CtlError(f"lost the connection to racbotd before it answered {what}: {exc}") from None
    if isinstance(reply, protocol.Error):
        raise CtlError(f"racbotd refused {what}: {reply.code}: {_one_line(reply.reason)}")
    return reply


async def command(client: ControlClient, message: protocol.Message, timeout_s: float) -> None:
    """Send a command stamped now; return on its Ack (CtlError otherwise)."""
    reply = await request(client, _stamped(message), timeout_s)
    if not isinstance(reply, protocol.Ack):
        raise CtlError(f"racbotd answered {_wire_name(message)} with a {reply.type}, not an Ack")


def run_online(
    args: argparse.Namespace, body: Callable[[ControlClient, Target], Awaitable[T]]
) -> T:
    """Resolve the target, connect, run ``body`` in a fresh event loop; what it returns
    (the exit status, for most commands)."""
    target = resolve_target(args)

    async def main() -> T:
        async with connected(target) as client:
            return await body(client, target)

    return asyncio.run(main())


class _Interrupted(Exception):
    """The operator interrupted a wait (SIGINT or SIGTERM)."""


class Interrupt:
    """SIGINT/SIGTERM during a long command (set-velocity --for, watch) set ``event``
    instead of killing the process, so the command can stop the robot or end cleanly. The
    handler is removed after the first signal: a second Ctrl-C ends the process at once."""

    def __init__(self) -> None:
        self.event = asyncio.Event()
        self.signum: int | None = None
        self._loop = asyncio.get_running_loop()
        self._signals = (signal.SIGINT, signal.SIGTERM)

    def __enter__(self) -> Interrupt:
        for sig in self._signals:
            self._loop.add_signal_handler(sig, self._on_signal, sig)
        return self

    def _on_signal(self, sig: int) -> None:
        self.signum = sig
        self.event.set()
        self._loop.remove_signal_handler(sig)

    def __exit__(self, *_exc: object) -> None:
        for sig in self._signals:
            self._loop.remove_signal_handler(sig)

    @property
    def status(self) -> int:
        """The shell's exit status for the signal received (130 for Ctrl-C)."""
        return 128 + (self.signum or signal.SIGINT)

    async def unless(self, awaitable: Awaitable[T]) -> T:
        """The result of ``awaitable``, or _Interrupted if a signal comes first (the
        awaitable is then cancelled: the control client's reads are cancel-safe)."""
        task = asyncio.ensure_future(awaitable)
        waiter = asyncio.ensure_future(self.event.wait())
        try:
            await asyncio.wait({task, waiter}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            waiter.cancel()
            if not task.done():
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)
        if task.cancelled():
            raise _Interrupted
        return task.result()


# --- motion commands ---------------------------------------------------------------------------


def _deadman_note(target: Target) -> str:
    if target.command_timeout_s is not None:
        value = f"{target.command_timeout_s:g} s in {target.config_source}"
    else:
        from racbotd.config import SafetyConfig

        default = SafetyConfig.model_fields["command_timeout_s"].default
        value = f"{default:g} s by default"
    return (
        f"its deadman stops it after safety.command_timeout_s ({value}) unless repeated: "
        "use --for SECONDS"
    )


def _set_velocity(args: argparse.Namespace) -> int:
    angle = _angle("set-velocity", "ANGLE", args.angle, args.deg)
    speed = _number("set-velocity", "SPEED [m/s]", args.speed, protocol.SetVelocity, "speed_mps")
    duration = args.for_s
    if duration is not None and not (math.isfinite(duration) and 0.0 < duration <= MAX_FOR_S):
        raise _usage(f"set-velocity: --for must be in (0, {MAX_FOR_S:g}] s, got {duration!r}")
    message = _build(
        "set-velocity",
        protocol.SetVelocity,
        seq=0,
        stamp_s=0.0,
        angle_rad=angle,
        speed_mps=speed,
    )
    what = f"setVelocity {speed:.3f} m/s towards {angle:+.4f} rad ({math.degrees(angle):+.1f} deg)"

    async def once(client: ControlClient, target: Target) -> int:
        await command(client, message, target.timeout_s)
        print(f"racbotd acked {what}; {_deadman_note(target)}")
        return 0

    async def streamed(client: ControlClient, target: Target) -> int:
        assert duration is not None
        sent = await _stream_velocity(client, message, duration, target.timeout_s)
        if isinstance(sent, _Stopped):
            print(
                f"racbotctl: interrupted after {sent.commands} setVelocity command(s); "
                "speed 0 sent and acked",
                file=sys.stderr,
            )
            return sent.status
        print(f"racbotd acked {what} for {duration:g} s ({sent} commands), then speed 0")
        return 0

    return run_online(args, once if duration is None else streamed)


@dataclass(frozen=True)
class _Stopped:
    """set-velocity --for ended by a signal: commands sent before it, exit status."""

    commands: int
    status: int


async def _stream_velocity(
    client: ControlClient, message: protocol.SetVelocity, duration_s: float, timeout_s: float
) -> int | _Stopped:
    """Send ``message`` every REPEAT_PERIOD_S for ``duration_s``, then the same with speed 0
    (a stop, not a Halt: a Halt from the control socket latches the operator halt and locks
    the brain out). Returns the commands sent, or _Stopped after SIGINT/SIGTERM (speed 0
    sent first). The stop is sent on every way out once a command was accepted."""
    loop = asyncio.get_running_loop()
    stop = message.model_copy(update={"speed_mps": 0.0})
    start = loop.time()
    end = start + duration_s
    sent = 0
    with Interrupt() as interrupt:
        try:
            next_at = start
            while True:
                await interrupt.unless(command(client, message, timeout_s))
                sent += 1
                # No catching up in bursts after a stall: the next one a period from now.
                next_at = max(next_at + REPEAT_PERIOD_S, loop.time())
                if next_at >= end - 1e-6:
                    await interrupt.unless(asyncio.sleep(max(end - loop.time(), 0.0)))
                    break
                await interrupt.unless(asyncio.sleep(next_at - loop.time()))
        except _Interrupted:
            await command(client, stop, timeout_s)
            return _Stopped(sent, interrupt.status)
        except CtlError:
            if sent:  # a repeat was refused or unanswered: still try to stop the robot
                with contextlib.suppress(CtlError):
                    await command(client, stop, min(timeout_s, 1.0))
            raise
    await command(client, stop, timeout_s)
    return sent


def _set_trajectory(args: argparse.Namespace) -> int:
    if args.file is not None and args.waypoints:
        raise _usage("set-trajectory: give waypoints as arguments or with --file, not both")
    if args.file is not None:
        waypoints = waypoints_from_file(args.file)
    elif args.waypoints:
        waypoints = waypoints_from_args(args.waypoints)
    else:
        raise _usage("set-trajectory: no waypoints: give X,Y[,VX,VY] arguments or --file FILE")
    message = _build(
        "set-trajectory", protocol.SetTrajectory, seq=0, stamp_s=0.0, waypoints=waypoints
    )
    last = waypoints[-1]

    async def body(client: ControlClient, target: Target) -> int:
        await command(client, message, target.timeout_s)
        print(
            f"racbotd acked setTrajectory: {len(waypoints)} waypoint(s), ending at "
            f"({last.x_m:.3f}, {last.y_m:.3f}) m"
        )
        return 0

    return run_online(args, body)


def _set_point(args: argparse.Namespace) -> int:
    x = _number("set-point", "X [m]", args.x, protocol.SetPoint, "x_m")
    y = _number("set-point", "Y [m]", args.y, protocol.SetPoint, "y_m")
    heading = (
        None if args.heading is None else _angle("set-point", "HEADING", args.heading, args.deg)
    )
    message = _build(
        "set-point", protocol.SetPoint, seq=0, stamp_s=0.0, x_m=x, y_m=y, heading_rad=heading
    )
    final = (
        "any heading"
        if heading is None
        else f"heading {heading:+.4f} rad ({math.degrees(heading):+.1f} deg)"
    )

    async def body(client: ControlClient, target: Target) -> int:
        await command(client, message, target.timeout_s)
        print(f"racbotd acked setPoint: to ({x:.3f}, {y:.3f}) m, {final}")
        return 0

    return run_online(args, body)


def _halt(args: argparse.Namespace) -> int:
    async def body(client: ControlClient, target: Target) -> int:
        await command(client, protocol.Halt(seq=0, stamp_s=0.0), target.timeout_s)
        print(
            "racbotd acked Halt: PWM cleared; operator halt latched: the brain is refused "
            "until a racbotctl motion command releases it"
        )
        return 0

    return run_online(args, body)


def _kick(args: argparse.Namespace) -> int:
    power = _number("kick", "POWER", args.power, protocol.Kick, "power")
    message = _build("kick", protocol.Kick, seq=0, stamp_s=0.0, power=power)

    async def body(client: ControlClient, target: Target) -> int:
        await command(client, message, target.timeout_s)
        print(f"racbotd acked Kick: power {power:.2f}")
        return 0

    return run_online(args, body)


# --- status and watch --------------------------------------------------------------------------


async def fetch_status(
    client: ControlClient, timeout_s: float
) -> tuple[protocol.Status, protocol.Telemetry | None]:
    """A Status (within ``timeout_s``) and the newest Telemetry seen until TELEMETRY_WAIT_S
    after it (None if none came: telemetry off or not started)."""
    loop = asyncio.get_running_loop()
    seq = _send(client, protocol.StatusRequest(seq=0))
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
                    f"racbotd refused StatusRequest: {message.code}: {_one_line(message.reason)}"
                )
            if not isinstance(message, protocol.Status):
                raise CtlError(f"racbotd answered StatusRequest with a {message.type}")
            status = message
            deadline = loop.time() + TELEMETRY_WAIT_S
    return status, telemetry


def _status(args: argparse.Namespace) -> int:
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
            print("\n".join(ctl_format.status_lines(status, telemetry, target.path, width)))
        return 0

    return run_online(args, body)


ANSI_HOME_CLEAR = "\x1b[H\x1b[2J"
ANSI_HOME = "\x1b[H"
ANSI_CLEAR_LINE_END = "\x1b[K"
ANSI_CLEAR_BELOW = "\x1b[J"


def _watch(args: argparse.Namespace) -> int:
    if args.count is not None and args.count < 1:
        raise _usage(f"watch: --count must be at least 1, got {args.count}")
    duration = args.duration
    if duration is not None and not (math.isfinite(duration) and duration > 0.0):
        raise _usage(f"watch: --duration must be a positive number of seconds, got {duration!r}")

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
                except _Interrupted:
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
        lines = [*ctl_format.telemetry_lines(telemetry, path), "(Ctrl-C to stop)"]
        out.write(ANSI_HOME + "".join(line + ANSI_CLEAR_LINE_END + "\n" for line in lines))
        out.write(ANSI_CLEAR_BELOW)
    else:
        out.write("\n".join(ctl_format.telemetry_lines(telemetry, path)) + "\n\n")
    out.flush()


# --- the parser --------------------------------------------------------------------------------

_Formatter = argparse.RawDescriptionHelpFormatter


def _add_online(
    commands: argparse._SubParsersAction,
    name: str,
    handler: Callable[[argparse.Namespace], int],
    help_text: str,
    description: str,
    epilog: str | None = None,
) -> argparse.ArgumentParser:
    parser = commands.add_parser(
        name, help=help_text, description=description, epilog=epilog, formatter_class=_Formatter
    )
    parser.set_defaults(handler=handler)
    return parser


def _add_daemon_commands(commands: argparse._SubParsersAction) -> None:
    velocity = _add_online(
        commands,
        "set-velocity",
        _set_velocity,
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
        _set_trajectory,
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
        _set_point,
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
        _halt,
        "stop now and latch the operator halt (Halt)",
        "Send Halt: PWM cleared on the card at once, everything queued aborted, the robot "
        "brakes\nto rest. From racbotctl the Halt latches an operator halt: the brain's motion "
        "commands\nand kicks are refused (operator_halt) until a racbotctl motion command "
        "releases it.",
    )

    kick = _add_online(
        commands,
        "kick",
        _kick,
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
        _status,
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

    watch = _add_online(
        commands,
        "watch",
        _watch,
        "show live telemetry",
        "Show every Telemetry the daemon pushes (10 Hz by default): redrawn in place on a\n"
        "terminal, one block per update otherwise. Ctrl-C ends it (exit 0).",
    )
    watch.add_argument("--json", action="store_true", help="one JSON line per Telemetry")
    watch.add_argument("--count", metavar="N", type=int, help="stop after N updates")
    watch.add_argument("--duration", metavar="S", type=float, help="stop after S seconds")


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
    encode.set_defaults(handler=_encode)
    decode = commands.add_parser(
        "decode",
        help="decode frames given in hex into JSON, one line each",
        description="Decode one or more concatenated frames (hex, whitespace ignored).",
    )
    decode.add_argument("hex", help="frame bytes in hex")
    decode.set_defaults(handler=_decode)
    _add_daemon_commands(commands)
    racbotd.flight.cli.add_commands(commands)
    racbotd.viz.cli.add_commands(commands)
    return parser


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


if __name__ == "__main__":
    raise SystemExit(main())
