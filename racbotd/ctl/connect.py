"""racbotctl and a running racbotd: finding its control socket, connecting, and one
request or command on the connection, with every failure worded as one line.

:func:`resolve_target` turns the global options (``--socket``, ``--config``, ``--timeout``,
``--key-file``) into a :class:`Target`; :func:`run_online` connects to it and runs a
subcommand's body in a fresh event loop. :func:`connect_problem` says why a connection
failed (no daemon, refused, permission, the daemon's limit of control clients, timeout);
:func:`request` and :func:`command` send one message and turn the daemon's Error, a timeout
or a lost connection into a :class:`~racbotd._cli_common.CtlError` (exit 1). The flight
recorder's and the visualiser's subcommands use the same functions.

The configuration (``racbotd.config_file``) and the daemon's path rule (``racbotd.paths``)
are imported only when the socket is not given by ``--socket`` alone.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import grp
import math
import os
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import protocol
from racbotd._cli_common import CtlError
from racbotd.control_client import ControlClient, ControlSocketError, DaemonClosedConnection
from racbotd.ctl.errors import one_line, usage_error

__all__ = [
    "WIRE_NAMES",
    "Target",
    "command",
    "connect_problem",
    "connected",
    "request",
    "resolve_target",
    "run_online",
    "send",
]

T = TypeVar("T")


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
    """The configuration at ``path`` (None: the embedded default); a usage error naming its
    first problems otherwise."""
    from racbotd.config_file import ConfigError, load_config

    try:
        return load_config(path)
    except ConfigError as exc:
        problems = "; ".join(f"{where}: {reason}" for where, reason in exc.problems[:2])
        more = len(exc.problems) - 2
        extra = f" (and {more} more, see `racbotd check-config {path}`)" if more > 0 else ""
        raise usage_error(f"cannot use the configuration {exc.source}: {problems}{extra}") from None


def resolve_target(args: argparse.Namespace) -> Target:
    """The control socket's path: --socket; else the one of --config's file; else the
    embedded default configuration's (both through the daemon's own rule), or the installed
    service's (/run/racbotd/control.sock) when only that one exists."""
    timeout_s = args.timeout
    if not (math.isfinite(timeout_s) and timeout_s > 0.0):
        raise usage_error(f"--timeout must be a positive number of seconds, got {timeout_s!r}")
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
    if isinstance(cause, ConnectionResetError | BrokenPipeError) or isinstance(
        exc, DaemonClosedConnection
    ):
        return (
            f"racbotd at {path} closed the connection at once (is it serving "
            "links.max_control_clients racbotctl connections already?)"
        )
    if isinstance(cause, TimeoutError):
        return f"timed out after {target.timeout_s:g} s: no answer from racbotd at {path}"
    if isinstance(cause, OSError):
        return f"cannot connect to racbotd at {path}: {cause.strerror or cause}"
    return one_line(str(exc))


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
    """The name the operator knows ``message`` by (WIRE_NAMES), for error lines."""
    return WIRE_NAMES.get(message.type, message.type)


def send(client: ControlClient, message: protocol.Message) -> int:
    """Send ``message``, return its seq; a message the codec refuses (e.g. a frame over the
    size limit) is a usage error, not a lost connection."""
    try:
        return client.send(message)
    except protocol.ProtocolError as exc:  # e.g. a frame over the size limit
        raise usage_error(f"cannot send {_wire_name(message)}: {exc}") from None


async def request(
    client: ControlClient, message: protocol.Message, timeout_s: float
) -> protocol.Message:
    """Send ``message``, return its answer (Ack, Status); CtlError on an Error, a timeout
    or a lost connection."""
    what = _wire_name(message)
    seq = send(client, message)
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
        raise CtlError(f"racbotd refused {what}: {reply.code}: {one_line(reply.reason)}")
    return reply


def _stamped(message: T) -> T:
    """``message`` stamped with this host's monotonic clock (the daemon's clock on one host:
    it uses the stamp for latency statistics only)."""
    return message.model_copy(update={"stamp_s": time.monotonic()})  # type: ignore[attr-defined]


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
