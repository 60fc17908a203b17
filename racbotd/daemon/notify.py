"""systemd readiness, status and watchdog notifications, without a library.

The sd_notify protocol is one datagram of newline-separated ``KEY=VALUE`` lines sent to the
``AF_UNIX`` socket named by ``$NOTIFY_SOCKET`` (``@name`` is an abstract socket). With
``Type=notify`` systemd waits for ``READY=1``; with ``WatchdogSec=`` it restarts the service
when ``WATCHDOG=1`` stops arriving. A notification is advisory: a failed send is counted and
logged once, never raised, so it can never take down the control loop.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

__all__ = ["Notifier"]

log = logging.getLogger("racbotd.notify")


def _socket_address(value: str) -> str | None:
    """The ``AF_UNIX`` address of ``$NOTIFY_SOCKET``, or None when unset or unsupported."""
    if value.startswith("/"):
        return value
    if value.startswith("@") and len(value) > 1:
        return "\0" + value[1:]  # Linux abstract namespace
    if value:
        log.warning("NOTIFY_SOCKET=%r is neither a path nor @abstract: not notifying", value)
    return None


def _watchdog_interval_s(environ: Mapping[str, str]) -> float | None:
    """Half of ``$WATCHDOG_USEC`` in seconds if the watchdog is meant for this process."""
    pid = environ.get("WATCHDOG_PID", "")
    if pid:
        try:
            if int(pid) != os.getpid():
                return None  # meant for another process (e.g. our parent)
        except ValueError:
            return None
    try:
        usec = int(environ.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    if usec <= 0:
        return None
    return usec / 2 / 1_000_000


class Notifier:
    """Sends sd_notify messages to systemd; every method is a cheap no-op when disabled.

    ``watchdog_interval_s`` is how often ``watchdog()`` should be called (half of
    ``WatchdogSec=``, as sd_watchdog_enabled(3) recommends), or None without a watchdog.
    """

    def __init__(self, address: str | None, watchdog_interval_s: float | None = None) -> None:
        self._address = address
        self.watchdog_interval_s = watchdog_interval_s if address is not None else None
        self.send_errors = 0
        self._sock: socket.socket | None = None
        self._closed = False

    @classmethod
    def from_env(cls, environ: Mapping[str, str] = os.environ) -> Notifier:
        """The notifier systemd asked for through ``NOTIFY_SOCKET`` and ``WATCHDOG_*``."""
        address = _socket_address(environ.get("NOTIFY_SOCKET", ""))
        return cls(address, _watchdog_interval_s(environ) if address is not None else None)

    @property
    def enabled(self) -> bool:
        """True when there is a socket to notify (and ``close()`` has not been called)."""
        return self._address is not None and not self._closed

    def ready(self, status: str | None = None) -> bool:
        """Start-up is complete (``READY=1``): systemd now reports the unit as active."""
        if status is None:
            return self.notify("READY=1")
        return self.notify("READY=1", "STATUS=" + _one_line(status))

    def status(self, text: str) -> bool:
        """Free-form one-line state shown by ``systemctl status``."""
        return self.notify("STATUS=" + _one_line(text))

    def watchdog(self) -> bool:
        """Keep-alive (``WATCHDOG=1``): send only while the control loop is healthy."""
        return self.notify("WATCHDOG=1")

    def stopping(self) -> bool:
        """Shutdown has begun (``STOPPING=1``)."""
        return self.notify("STOPPING=1")

    def notify(self, *assignments: str) -> bool:
        """Send ``KEY=VALUE`` lines as one datagram; True if the kernel accepted it."""
        if not self.enabled:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(
                    socket.AF_UNIX,
                    socket.SOCK_DGRAM | socket.SOCK_NONBLOCK | socket.SOCK_CLOEXEC,
                )
            self._sock.sendto("\n".join(assignments).encode(), self._address)
        except OSError as exc:
            self.send_errors += 1
            if self.send_errors == 1:
                log.warning("systemd notification failed (later failures only counted): %s", exc)
            return False
        return True

    def close(self) -> None:
        """Release the socket; later calls are no-ops. Idempotent."""
        self._closed = True
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _one_line(text: str) -> str:
    # A newline would start a new KEY=VALUE assignment in the datagram.
    return " ".join(text.splitlines())
