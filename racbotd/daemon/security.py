"""Start-up security checks of the daemon: the pre-shared key, link exposure, the control socket.

Each runs before the thing it guards is used, and says what is wrong and how to fix it:

- :func:`load_auth_key`: the ``[auth]`` key file (PROTOCOL.md §9), read once before anything
  starts; a missing, unreadable or too open file (``KeyFileError``) stops the start.
- :func:`exposure_warnings`: which links anyone could reach without the key. The
  configuration refuses an off-host brain or vision link without authentication unless
  ``auth.allow_plaintext_network`` is set; then each such link is a WARNING at every start.
  A loopback brain link without authentication is noted (INFO), since any local process
  that gets the brain's port first is obeyed. A control socket mode that lets other users
  connect, without ``auth.control``, is a WARNING.
- :func:`check_control_directory` (before binding) and :func:`check_control_socket` (after):
  the socket's directory must not let others replace the socket (world-writable without the
  sticky bit, or owned by another user: an error); the socket must have the configured mode
  and be ours (an error otherwise).
"""

from __future__ import annotations

import logging
import os
import stat

from protocol import load_key_file, parse_link_url
from racbotd.config import RacbotdConfig

__all__ = [
    "InsecureControlSocket",
    "check_control_directory",
    "check_control_socket",
    "exposure_warnings",
    "load_auth_key",
]


class InsecureControlSocket(OSError):
    """The control socket or its directory would let other users take the socket over."""


def load_auth_key(config: RacbotdConfig) -> bytes | None:
    """The pre-shared key when a link uses it (None: authentication off); KeyFileError."""
    auth = config.auth
    if not (auth.brain or auth.control or auth.vision):
        return None
    return load_key_file(auth.key_file)


def exposure_warnings(config: RacbotdConfig) -> list[tuple[int, str]]:
    """(log level, line) for each link reachable without the key; see the module docstring."""
    auth, links = config.auth, config.links
    lines: list[tuple[int, str]] = []
    for name, url_text, authenticated, flag in (
        ("brain", links.brain_url, auth.brain, "auth.brain"),
        ("vision", links.vision_url, auth.vision, "auth.vision"),
    ):
        if authenticated:
            continue
        if not parse_link_url(url_text).is_loopback:  # the config allowed it explicitly
            lines.append(
                (
                    logging.WARNING,
                    f"{name} link {url_text} is off this machine and not authenticated "
                    "(auth.allow_plaintext_network = true): anyone on that network can pose "
                    f"as the {name}; set {flag} = true with a key",
                )
            )
        elif name == "brain":
            lines.append(
                (
                    logging.INFO,
                    f"brain link {url_text} is not authenticated: any local process "
                    "listening there first is obeyed ([auth] brain = true to require the key)",
                )
            )
    mode = links.control_socket_mode
    if mode & stat.S_IRWXO and not auth.control:
        lines.append(
            (
                logging.WARNING,
                f"control socket mode {mode:04o} lets every local user command the robot "
                "and the control link is not authenticated; set links.control_socket_mode "
                "= 0o660 or [auth] control = true",
            )
        )
    return lines


def check_control_directory(directory: str) -> list[str]:
    """Judge the directory the control socket will be bound in; returns warnings.

    Raises InsecureControlSocket when other users could replace the socket: the directory
    is world-writable without the sticky bit, or owned by another user (root excepted).
    A world-writable sticky directory (/tmp) or a group-writable one is a warning: others
    cannot replace a running daemon's socket there, but could take the name while it is
    down.
    """
    info = os.stat(directory)
    mode = stat.S_IMODE(info.st_mode)
    where = f"control socket directory {directory} (mode {mode:04o})"
    if info.st_uid not in (os.geteuid(), 0):
        raise InsecureControlSocket(
            f"{where} belongs to uid {info.st_uid}: that user could replace the socket; "
            "use a directory of this user or root (e.g. systemd's RuntimeDirectory=)"
        )
    sticky = bool(mode & stat.S_ISVTX)
    if mode & stat.S_IWOTH and not sticky:
        raise InsecureControlSocket(
            f"{where} is world-writable: any user could replace the socket; "
            f"run `chmod o-w {directory}` or choose another links.control_socket_path"
        )
    warnings = []
    if mode & stat.S_IWOTH:
        warnings.append(
            f"{where} is world-writable (sticky): another user could take the socket's "
            "name while racbotd is down; prefer $XDG_RUNTIME_DIR or /run/racbotd"
        )
    elif mode & stat.S_IWGRP and not sticky:
        warnings.append(f"{where} is group-writable: the group's members could replace the socket")
    return warnings


def check_control_socket(path: str, expected_mode: int) -> None:
    """After binding and chmod: the socket is ours, with exactly the configured mode."""
    info = os.lstat(path)
    mode = stat.S_IMODE(info.st_mode)
    if not stat.S_ISSOCK(info.st_mode) or info.st_uid != os.geteuid():
        raise InsecureControlSocket(f"control socket {path} is not a socket of this user")
    if mode != expected_mode:
        raise InsecureControlSocket(
            f"control socket {path} has mode {mode:04o}, links.control_socket_mode says "
            f"{expected_mode:04o} (a file system that ignores chmod?)"
        )
