"""Pieces shared by the fake services' links: the server side of the handshake and serving.

The generic asyncio helpers (:class:`StreamMessages`, :class:`LatestQueue`,
:func:`close_writer`, :func:`first_completed`, :func:`peer_name`) live in
:mod:`racbotd.daemon.streams`, shared with the daemon's outgoing links; the Hello exchange
(:func:`server_handshake`) and :class:`StreamServer`, which tracks a server's connections,
live in :mod:`racbotd.connection`, shared with the daemon, racbotctl and the brain library.
Both are re-exported here so the services' imports stay short. This module adds
:func:`drain_input`, which reads what a subscriber sends after its Hello. UDP uses a
``DatagramProtocol`` (asyncio has no datagram streams).

The sans-IO rules (the Hello exchange as ``protocol.Connection``, seq counters, UDP
subscriptions, session error codes) live in ``protocol``, shared with the daemon.
"""

from __future__ import annotations

import asyncio
import logging

from protocol import ProtocolError, Session, error_for
from racbotd.connection import (
    HELLO_TIMEOUT_S,
    Handler,
    StreamServer,
    server_handshake,
)
from racbotd.daemon.streams import (
    LatestQueue,
    StreamMessages,
    close_writer,
    first_completed,
    peer_name,
)

__all__ = [
    "HELLO_TIMEOUT_S",
    "Handler",
    "LatestQueue",
    "StreamMessages",
    "StreamServer",
    "close_writer",
    "drain_input",
    "first_completed",
    "peer_name",
    "server_handshake",
]

log = logging.getLogger(__name__)


async def drain_input(
    messages: StreamMessages, writer: asyncio.StreamWriter, session: Session
) -> None:
    """Read what a subscriber sends after its Hello until it closes: nothing is expected.

    Bad frames are answered with ``Error`` (tagged on an authenticated link, PROTOCOL.md
    §9; the stream ends on a fatal one); well-formed messages are ignored.
    """
    while True:
        try:
            message = await messages.next()
        except ProtocolError as exc:
            writer.write(session.frame(error_for(session, exc)))
            if exc.fatal:
                return
            continue
        if message is None:
            return
        log.debug("ignoring %s from %s", message.type, peer_name(writer))
