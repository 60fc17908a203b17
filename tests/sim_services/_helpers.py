"""Test clients for the fake services: a robot-side TCP client, a UDP subscriber, timeouts."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import struct
import time

import protocol
from protocol import Session
from sim._link import StreamMessages

WAIT_S = 10.0
"""Generous bound on any single wait (a loaded 2-core machine)."""


class RobotClient:
    """What racbotd would be on a link: connects, says Hello, reads messages with timeouts."""

    def __init__(self, reader, writer, session: Session, peer_hello: protocol.Hello) -> None:
        self.reader = reader
        self.writer = writer
        self.session = session
        self.messages = StreamMessages(reader)
        self.peer_hello = peer_hello

    @classmethod
    async def connect(
        cls,
        address,
        *,
        robot_id: int = 3,
        accept_roles=("vision", "brain", "robot"),
        rcvbuf: int | None = None,
        role: str = "robot",
    ) -> RobotClient:
        host, port = address
        if rcvbuf is None:
            reader, writer = await asyncio.wait_for(asyncio.open_connection(host, port), WAIT_S)
        else:
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            sock.setblocking(False)
            await asyncio.wait_for(
                asyncio.get_running_loop().sock_connect(sock, (host, port)), WAIT_S
            )
            reader, writer = await asyncio.open_connection(sock=sock)
        session = Session(role, robot_id, accept_roles=accept_roles)
        writer.write(protocol.encode_frame(session.hello()))
        messages = StreamMessages(reader)
        hello = await asyncio.wait_for(messages.next(), WAIT_S)
        assert isinstance(hello, protocol.Hello), hello
        assert session.check_hello(hello) is None
        client = cls(reader, writer, session, hello)
        client.messages = messages
        return client

    async def next(self, timeout_s: float = WAIT_S):
        return await asyncio.wait_for(self.messages.next(), timeout_s)

    def send(self, message) -> None:
        self.writer.write(protocol.encode_frame(message))

    async def collect_frames(self, duration_s: float) -> list[tuple[float, protocol.VisionFrame]]:
        """(arrival monotonic time, frame) for every VisionFrame within ``duration_s``."""
        out = []
        end = time.monotonic() + duration_s
        while (left := end - time.monotonic()) > 0:
            try:
                message = await asyncio.wait_for(self.messages.next(), left)
            except TimeoutError:
                break
            assert message is not None, "service closed the stream"
            arrival = time.monotonic()
            if isinstance(message, protocol.VisionFrame):
                out.append((arrival, message))
        return out

    async def close(self) -> None:
        self.writer.close()
        with contextlib.suppress(OSError, TimeoutError):
            await asyncio.wait_for(self.writer.wait_closed(), WAIT_S)


async def raw_exchange(address, payload: bytes):
    """Connect, send raw bytes, return (first message, second message, then EOF seen?)."""
    reader, writer = await asyncio.wait_for(asyncio.open_connection(*address), WAIT_S)
    try:
        writer.write(payload)
        messages = StreamMessages(reader)
        first = await asyncio.wait_for(messages.next(), WAIT_S)
        second = await asyncio.wait_for(messages.next(), WAIT_S)
        try:
            third = await asyncio.wait_for(messages.next(), WAIT_S)
        except protocol.ProtocolError:
            third = "error"
        return first, second, third
    finally:
        writer.close()


def hello_frame(role: str = "robot", version: int = 1, robot_id: int = 3, seq: int = 0) -> bytes:
    return protocol.encode_frame(
        protocol.Hello(seq=seq, version=version, role=role, robot_id=robot_id)
    )


def raw_frame(payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + payload


class UdpClient(asyncio.DatagramProtocol):
    """A robot's UDP vision link: sends Hello datagrams, records (arrival, message)."""

    def __init__(self) -> None:
        self.received: list[tuple[float, protocol.Message]] = []
        self.transport: asyncio.DatagramTransport | None = None
        self.got = asyncio.Event()

    @classmethod
    async def open(cls, address) -> UdpClient:
        loop = asyncio.get_running_loop()
        _, proto = await loop.create_datagram_endpoint(cls, remote_addr=address)
        return proto

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        self.received.append((time.monotonic(), protocol.decode_datagram(data)))
        self.got.set()

    def send_hello(self, seq: int, robot_id: int = 4) -> None:
        self.transport.sendto(hello_frame(robot_id=robot_id, seq=seq))

    def frames(self, after_s: float = -1.0, before_s: float = float("inf")):
        return [
            m
            for t, m in self.received
            if isinstance(m, protocol.VisionFrame) and after_s <= t < before_s
        ]

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
