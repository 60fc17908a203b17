"""A minimal Foxglove WebSocket client for the tests.

foxglove-sdk 0.30 names its protocol ``foxglove.sdk.v1`` (the messages of the older
``foxglove.websocket.v1``; a handshake with only the old name is refused with HTTP 400).

It speaks only what a viewer needs: ``serverInfo`` and ``advertise``/``unadvertise`` (JSON
text frames), ``subscribe``, and binary ``messageData`` frames (opcode 0x01, uint32 LE
subscription id, uint64 LE log time [ns], payload). Payloads are decoded with classes
built from the *advertised* schemas (each a protobuf ``FileDescriptorSet``), never with
racbotd's own classes: a decoded message proves the schema a viewer gets is complete.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import struct
from dataclasses import dataclass, field
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from websockets.asyncio.client import ClientConnection, connect
from websockets.typing import Subprotocol

SUBPROTOCOL = Subprotocol("foxglove.sdk.v1")
MESSAGE_DATA = 0x01
_HEADER = struct.Struct("<BIQ")


def message_class(schema_name: str, schema: bytes) -> Any:
    """The protobuf class of ``schema_name`` from a serialized FileDescriptorSet, in a pool
    of its own (files added once their dependencies are)."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema)
    pool = descriptor_pool.DescriptorPool()
    pending = list(fds.file)
    added: set[str] = set()
    while pending:
        ready = [f for f in pending if all(d in added for d in f.dependency)]
        if not ready:
            missing = {d for f in pending for d in f.dependency} - added
            raise ValueError(f"{schema_name}: the schema lacks {sorted(missing)}")
        for file in ready:
            pool.Add(file)
            added.add(file.name)
            pending.remove(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


@dataclass
class Received:
    """One messageData frame: log time [ns] and the decoded message."""

    log_time_ns: int
    message: Any


@dataclass
class FoxgloveClient:
    """One connection; :meth:`connect` starts a reader task that files every frame."""

    ws: ClientConnection
    server_info: dict[str, Any] | None = None
    channels: dict[int, dict[str, Any]] = field(default_factory=dict)
    """Advertised channels by id (the JSON objects as sent)."""
    received: dict[str, list[Received]] = field(default_factory=dict)
    """Decoded messages by topic, in arrival order."""
    texts: list[dict[str, Any]] = field(default_factory=list)
    _subscriptions: dict[int, str] = field(default_factory=dict)
    _classes: dict[int, Any] = field(default_factory=dict)
    _reader: asyncio.Task[None] | None = None
    _next_id: int = 1

    @classmethod
    async def connect(cls, port: int, host: str = "127.0.0.1") -> FoxgloveClient:
        ws = await connect(f"ws://{host}:{port}", subprotocols=[SUBPROTOCOL], max_size=None)
        assert ws.subprotocol == SUBPROTOCOL, ws.subprotocol
        client = cls(ws)
        client._reader = asyncio.create_task(client._read(), name="foxglove-client")
        return client

    async def _read(self) -> None:
        with contextlib.suppress(Exception):  # closed: the test sees what arrived
            async for frame in self.ws:
                if isinstance(frame, str):
                    self._text(json.loads(frame))
                elif frame and frame[0] == MESSAGE_DATA:
                    _op, sub_id, log_time = _HEADER.unpack_from(frame)
                    topic = self._subscriptions[sub_id]
                    message = self._classes[sub_id].FromString(bytes(frame[_HEADER.size :]))
                    self.received.setdefault(topic, []).append(Received(log_time, message))

    def _text(self, message: dict[str, Any]) -> None:
        self.texts.append(message)
        op = message.get("op")
        if op == "serverInfo":
            self.server_info = message
        elif op == "advertise":
            for channel in message["channels"]:
                self.channels[channel["id"]] = channel
        elif op == "unadvertise":
            for channel_id in message["channelIds"]:
                self.channels.pop(channel_id, None)

    def channel(self, topic: str) -> dict[str, Any] | None:
        """The advertised channel of ``topic``, if any."""
        return next((c for c in self.channels.values() if c["topic"] == topic), None)

    async def wait_for(self, predicate: Any, timeout_s: float) -> None:
        """Poll ``predicate()`` every 10 ms; TimeoutError after ``timeout_s``."""
        async with asyncio.timeout(timeout_s):
            while not predicate():
                if self._reader is not None and self._reader.done():
                    raise ConnectionError("the server closed the connection")
                await asyncio.sleep(0.01)

    async def subscribe(self, topics: list[str], timeout_s: float) -> None:
        """Wait until every topic is advertised, then subscribe to all of them."""
        await self.wait_for(lambda: all(self.channel(t) for t in topics), timeout_s)
        subscriptions = []
        for topic in topics:
            channel = self.channel(topic)
            assert channel is not None
            assert channel["encoding"] == "protobuf", channel
            assert channel["schemaEncoding"] == "protobuf", channel
            sub_id, self._next_id = self._next_id, self._next_id + 1
            schema = base64.b64decode(channel["schema"])
            self._classes[sub_id] = message_class(channel["schemaName"], schema)
            self._subscriptions[sub_id] = topic
            subscriptions.append({"id": sub_id, "channelId": channel["id"]})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))

    async def next_message(self, topic: str, timeout_s: float, after: int = 0) -> Received:
        """The first message of ``topic`` beyond the first ``after`` received."""
        await self.wait_for(lambda: len(self.received.get(topic, ())) > after, timeout_s)
        return self.received[topic][after]

    async def close(self) -> None:
        await self.ws.close()
        if self._reader is not None:
            self._reader.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._reader
