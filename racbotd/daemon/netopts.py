"""Socket options for links that cross the team's network: TCP liveness and multicast groups.

- :func:`tune_tcp_socket`: ``TCP_NODELAY`` (a Halt or an Ack must not wait for Nagle's
  algorithm) and, with a peer timeout, keepalive probes on an idle connection plus
  ``TCP_USER_TIMEOUT`` on unacknowledged data, so a peer that vanished from the radio (no
  FIN, no RST) is noticed within about that time instead of the kernel's two hours.
- :func:`join_multicast_group` / :func:`multicast_sender`: one vision stream for the whole
  team (PROTOCOL.md §6). A receiving socket is bound to the group's address and port with
  ``SO_REUSEADDR``, so every daemon on one machine (a team simulation) gets its own copy; the
  interface is a name (``wlan0``) or an IPv4 address of it, empty for the routing table's
  choice.

Options a platform lacks are skipped (logged once at debug level): the link works without
them, only a vanished peer takes longer to notice.
"""

from __future__ import annotations

import ipaddress
import logging
import math
import socket
import struct

__all__ = ["join_multicast_group", "multicast_sender", "tune_tcp_socket"]

log = logging.getLogger("racbotd.links")

KEEPALIVE_PROBES = 3
"""Most unanswered keepalive probes before the kernel drops an idle connection."""


def tune_tcp_socket(sock: socket.socket | None, peer_timeout_s: float | None) -> None:
    """TCP_NODELAY, and the liveness options that notice a vanished peer in ~peer_timeout_s.

    An idle connection is probed after half the timeout of silence, then up to 3 times in the
    other half (whole seconds, the kernel's unit; at least 1 s each); data left
    unacknowledged for ``peer_timeout_s`` ends the connection (``TCP_USER_TIMEOUT``). Either
    way the reader sees an error and the link reconnects with back-off.
    """
    if sock is None:
        return
    _set(sock, socket.IPPROTO_TCP, "TCP_NODELAY", 1)
    if peer_timeout_s is None:
        return
    idle_s = max(1, math.floor(peer_timeout_s / 2))
    interval_s = max(1, math.floor((peer_timeout_s - idle_s) / KEEPALIVE_PROBES))
    probes = max(1, min(KEEPALIVE_PROBES, math.floor((peer_timeout_s - idle_s) / interval_s)))
    _set(sock, socket.SOL_SOCKET, "SO_KEEPALIVE", 1)
    _set(sock, socket.IPPROTO_TCP, "TCP_KEEPIDLE", idle_s)
    _set(sock, socket.IPPROTO_TCP, "TCP_KEEPINTVL", interval_s)
    _set(sock, socket.IPPROTO_TCP, "TCP_KEEPCNT", probes)
    _set(sock, socket.IPPROTO_TCP, "TCP_USER_TIMEOUT", round(peer_timeout_s * 1000))


def _set(sock: socket.socket, level: int, name: str, value: int) -> None:
    option = getattr(socket, name, None)
    if option is None:
        log.debug("%s is not available on this platform", name)
        return
    try:
        sock.setsockopt(level, option, value)
    except OSError as exc:
        log.debug("%s not set: %s", name, exc)


def _interface_index(interface: str) -> int:
    """The index of an interface given by name; 0 (any) for empty."""
    if not interface:
        return 0
    try:
        return socket.if_nametoindex(interface)
    except OSError:
        raise OSError(f"multicast interface {interface!r}: no such network interface") from None


def _ipv4_membership(group: str, interface: str) -> bytes:
    """A ``struct ip_mreqn``: group, interface address (or any), interface index (or 0)."""
    address = "0.0.0.0"
    index = 0
    if interface:
        try:
            address = str(ipaddress.IPv4Address(interface))
        except ValueError:
            index = _interface_index(interface)
    return struct.pack("=4s4si", socket.inet_aton(group), socket.inet_aton(address), index)


def join_multicast_group(group: str, port: int, interface: str = "") -> socket.socket:
    """A non-blocking UDP socket bound to ``group:port`` and joined to the group."""
    family = socket.AF_INET6 if ":" in group else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setblocking(False)
        sock.bind((group, port))
        if family == socket.AF_INET:
            sock.setsockopt(
                socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, _ipv4_membership(group, interface)
            )
        else:
            membership = socket.inet_pton(family, group) + struct.pack(
                "@I", _interface_index(interface)
            )
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_JOIN_GROUP, membership)
    except BaseException:
        sock.close()
        raise
    return sock


def multicast_sender(group: str, interface: str = "", ttl: int = 1) -> socket.socket:
    """A non-blocking UDP socket that sends to ``group`` out of ``interface``.

    ``ttl`` 1 keeps the datagrams on the team's own subnet. Looped back, so robots and the
    vision on one machine see each other.
    """
    family = socket.AF_INET6 if ":" in group else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        sock.setblocking(False)
        if family == socket.AF_INET:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, ttl)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            if interface:
                sock.setsockopt(
                    socket.IPPROTO_IP, socket.IP_MULTICAST_IF, _ipv4_membership(group, interface)
                )
        else:
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, ttl)
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_LOOP, 1)
            if interface:
                sock.setsockopt(
                    socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_IF, _interface_index(interface)
                )
    except BaseException:
        sock.close()
        raise
    return sock
