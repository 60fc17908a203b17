"""RoboCup SSL-Vision input: ``SSL_WrapperPacket`` datagrams to and from ``VisionFrame``.

Sans-IO, like the rest of ``protocol``: bytes in, messages out, no socket and no clock. The
daemon's UDP vision link hands each datagram to :meth:`SslVisionDecoder.decode` when
``links.vision_format = "ssl_vision"``; the fake vision service builds datagrams with
:func:`encode_detection`. PROTOCOL.md §10 is the specification (fields, units, the merge of
several cameras).

Public names::

    SslVisionDecoder   one datagram -> zero or one VisionFrame (our team colour's robots)
    encode_detection   observations -> SSL_WrapperPacket bytes with one detection frame
    encode_geometry    a geometry-only SSL_WrapperPacket (the decoder skips it)
    TeamColor          Literal["yellow", "blue"]

Importing this package is cheap: protobuf and the generated module load on first use of a
name above, so a daemon configured for the racbot format never pays for them.

The wire messages are ``ssl_vision.proto`` here; ``ssl_vision_pb2.py`` and ``.pyi`` are
generated from it and checked in (tests/protocol/test_ssl_vision.py fails when they drift).
To regenerate, from the repository root, with ``grpcio-tools`` installed (a tool, not a
dependency)::

    python -m grpc_tools.protoc -I. --python_out=. --pyi_out=. protocol/ssl_vision/ssl_vision.proto

The checked-in module was produced by ``grpcio-tools`` 1.72.1 (protoc 30.0, gencode 6.30.0),
so it runs on ``protobuf>=6.30``; a newer protoc raises that floor to its own version.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from protocol.ssl_vision.decode import SslVisionDecoder
    from protocol.ssl_vision.encode import ObservationLike, encode_detection, encode_geometry

TeamColor = Literal["yellow", "blue"]
"""The colour of our team's patterns: SSL-Vision reports the two teams in separate lists."""
TEAM_COLORS: tuple[TeamColor, ...] = ("yellow", "blue")

__all__ = [
    "TEAM_COLORS",
    "ObservationLike",
    "SslVisionDecoder",
    "TeamColor",
    "encode_detection",
    "encode_geometry",
]

_HOMES = {
    "SslVisionDecoder": "protocol.ssl_vision.decode",
    "ObservationLike": "protocol.ssl_vision.encode",
    "encode_detection": "protocol.ssl_vision.encode",
    "encode_geometry": "protocol.ssl_vision.encode",
}


def __getattr__(name: str) -> Any:
    """Load the module that defines ``name`` on first access (PEP 562)."""
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(home), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
