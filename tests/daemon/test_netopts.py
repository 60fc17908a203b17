"""Socket options of links that cross the team's network (racbotd/daemon/netopts.py)."""

from __future__ import annotations

import socket

import pytest

from racbotd.daemon.netopts import tune_tcp_socket


def _option(sock: socket.socket, level: int, name: str) -> int:
    return sock.getsockopt(level, getattr(socket, name))


@pytest.mark.skipif(not hasattr(socket, "TCP_USER_TIMEOUT"), reason="Linux TCP options")
def test_a_peer_timeout_sets_keepalive_and_user_timeout_so_a_vanished_peer_is_noticed():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        tune_tcp_socket(sock, 3.0)
        assert _option(sock, socket.IPPROTO_TCP, "TCP_NODELAY") == 1
        assert _option(sock, socket.SOL_SOCKET, "SO_KEEPALIVE") == 1
        idle = _option(sock, socket.IPPROTO_TCP, "TCP_KEEPIDLE")
        interval = _option(sock, socket.IPPROTO_TCP, "TCP_KEEPINTVL")
        probes = _option(sock, socket.IPPROTO_TCP, "TCP_KEEPCNT")
        # An idle peer is given up after idle + probes * interval: within the timeout.
        assert idle + probes * interval <= 3.0
        assert _option(sock, socket.IPPROTO_TCP, "TCP_USER_TIMEOUT") == 3000


def test_without_a_peer_timeout_only_nodelay_is_set():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        tune_tcp_socket(sock, None)
        assert _option(sock, socket.IPPROTO_TCP, "TCP_NODELAY") == 1
        assert _option(sock, socket.SOL_SOCKET, "SO_KEEPALIVE") == 0


def test_a_long_timeout_probes_an_idle_link_in_proportion():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        tune_tcp_socket(sock, 60.0)
        idle = _option(sock, socket.IPPROTO_TCP, "TCP_KEEPIDLE")
        interval = _option(sock, socket.IPPROTO_TCP, "TCP_KEEPINTVL")
        assert idle == 30 and interval == 10
        assert _option(sock, socket.IPPROTO_TCP, "TCP_USER_TIMEOUT") == 60_000
