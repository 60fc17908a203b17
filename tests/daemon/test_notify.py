"""racbotd.daemon.notify against a real AF_UNIX datagram socket standing in for systemd."""

from __future__ import annotations

import fcntl
import logging
import os
import socket
import tempfile
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from racbotd.daemon.notify import Notifier

_SUN_PATH_MAX = 107  # sizeof(sockaddr_un.sun_path) - 1 on Linux


def _recv(sock: socket.socket) -> bytes:
    return sock.recv(4096)


@pytest.fixture
def notify_socket(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    """A bound SOCK_DGRAM socket (the fake systemd end) and its path."""
    path = tmp_path / "notify.sock"
    if len(os.fsencode(path)) > _SUN_PATH_MAX:  # very long tmp_path: fall back to a short dir
        path = Path(tempfile.mkdtemp(prefix="rbn-")) / "n.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.settimeout(5)
    sock.bind(str(path))
    try:
        yield sock, str(path)
    finally:
        sock.close()


@pytest.fixture
def abstract_socket() -> Iterator[tuple[socket.socket, str]]:
    """A bound SOCK_DGRAM socket in the abstract namespace and its ``@name`` spelling."""
    name = f"racbotd-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.settimeout(5)
    sock.bind("\0" + name)
    try:
        yield sock, "@" + name
    finally:
        sock.close()


def test_ready_status_watchdog_stopping_arrive(notify_socket):
    server, path = notify_socket
    notifier = Notifier.from_env({"NOTIFY_SOCKET": path})
    assert notifier.enabled
    assert notifier.ready()
    assert _recv(server) == b"READY=1"
    assert notifier.ready(status="control loop at 1000 Hz")
    assert _recv(server) == b"READY=1\nSTATUS=control loop at 1000 Hz"
    assert notifier.status("brain connected")
    assert _recv(server) == b"STATUS=brain connected"
    assert notifier.watchdog()
    assert _recv(server) == b"WATCHDOG=1"
    assert notifier.stopping()
    assert _recv(server) == b"STOPPING=1"
    assert notifier.send_errors == 0
    notifier.close()


def test_status_is_kept_on_one_line(notify_socket):
    server, path = notify_socket
    notifier = Notifier.from_env({"NOTIFY_SOCKET": path})
    notifier.status("line one\nREADY=1")
    assert _recv(server) == b"STATUS=line one READY=1"
    notifier.close()


def test_abstract_socket(abstract_socket):
    server, name = abstract_socket
    notifier = Notifier.from_env({"NOTIFY_SOCKET": name})
    assert notifier.enabled
    assert notifier.ready("up")
    assert _recv(server) == b"READY=1\nSTATUS=up"
    notifier.close()


def test_socket_created_once_nonblocking_cloexec(notify_socket):
    server, path = notify_socket
    notifier = Notifier.from_env({"NOTIFY_SOCKET": path})
    assert notifier._sock is None  # nothing opened before the first message
    notifier.watchdog()
    sock = notifier._sock
    assert sock is not None
    assert not sock.getblocking()
    assert fcntl.fcntl(sock.fileno(), fcntl.F_GETFD) & fcntl.FD_CLOEXEC
    for _ in range(3):
        notifier.watchdog()
    assert notifier._sock is sock
    for _ in range(4):
        assert _recv(server) == b"WATCHDOG=1"
    notifier.close()


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({"WATCHDOG_USEC": "2000000"}, 1.0),
        ({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": str(os.getpid())}, 0.25),
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid() + 1)}, None),
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "not-a-pid"}, None),
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "soon"}, None),
        ({}, None),
    ],
)
def test_watchdog_interval(notify_socket, env, expected):
    _, path = notify_socket
    notifier = Notifier.from_env({"NOTIFY_SOCKET": path, **env})
    assert notifier.watchdog_interval_s == expected
    assert notifier.enabled  # the watchdog's absence does not disable READY/STATUS
    notifier.close()


def test_watchdog_needs_a_socket():
    notifier = Notifier.from_env({"WATCHDOG_USEC": "2000000"})
    assert not notifier.enabled
    assert notifier.watchdog_interval_s is None


@pytest.mark.parametrize("value", ["", "@", "relative/notify.sock", "vsock:2:1234"])
def test_disabled_notifier_is_a_noop(value, caplog):
    env = {"NOTIFY_SOCKET": value} if value else {}
    with caplog.at_level(logging.WARNING, logger="racbotd.notify"):
        notifier = Notifier.from_env(env)
    assert not notifier.enabled
    assert notifier.ready("x") is False
    assert notifier.status("x") is False
    assert notifier.watchdog() is False
    assert notifier.stopping() is False
    assert notifier._sock is None
    assert notifier.send_errors == 0
    notifier.close()


def test_from_env_defaults_to_process_environment(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert not Notifier.from_env().enabled


def test_vanished_socket_counts_errors_and_logs_once(notify_socket, caplog):
    server, path = notify_socket
    notifier = Notifier.from_env({"NOTIFY_SOCKET": path})
    server.close()
    os.unlink(path)
    with caplog.at_level(logging.DEBUG, logger="racbotd.notify"):
        assert notifier.watchdog() is False
        assert notifier.status("still running") is False
        assert notifier.stopping() is False
    assert notifier.send_errors == 3
    warnings = [r for r in caplog.records if r.name == "racbotd.notify"]
    assert len(warnings) == 1
    notifier.close()


def test_full_receiver_queue_never_blocks(notify_socket):
    """systemd not reading (hung PID 1): sends fail with EAGAIN instead of blocking the loop."""
    _, path = notify_socket
    notifier = Notifier.from_env({"NOTIFY_SOCKET": path})
    start = time.monotonic()
    for _ in range(2000):  # far above net.unix.max_dgram_qlen (default 10)
        notifier.watchdog()
    assert time.monotonic() - start < 5.0
    assert notifier.send_errors > 0
    notifier.close()


def test_close_is_idempotent_and_disables(notify_socket):
    _, path = notify_socket
    notifier = Notifier.from_env({"NOTIFY_SOCKET": path})
    notifier.ready()
    notifier.close()
    notifier.close()
    assert not notifier.enabled
    assert notifier.watchdog() is False
    assert notifier._sock is None
    assert notifier.send_errors == 0
