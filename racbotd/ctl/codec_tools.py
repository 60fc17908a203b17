"""racbotctl's offline protocol tools: ``encode`` (a message written as JSON into its exact
frame, in hex) and ``decode`` (captured frame bytes, in hex, back into JSON, one line per
message). What a developer of another team's brain checks a client against; no daemon.
"""

from __future__ import annotations

import argparse
import json
import sys

import msgpack

import protocol

__all__ = ["decode_command", "encode_command"]


def encode_command(args: argparse.Namespace) -> int:
    """``encode JSON``: the frame in hex on stdout; exit 2 if the JSON is not a valid message."""
    try:
        obj = json.loads(args.message)
    except json.JSONDecodeError as exc:
        print(f"racbotctl encode: argument is not JSON: {exc}", file=sys.stderr)
        return 2
    if not isinstance(obj, dict):
        print("racbotctl encode: the message must be a JSON object", file=sys.stderr)
        return 2
    try:
        # Same path as the wire: validate with the codec's rules, then encode.
        message = protocol.decode_payload(msgpack.packb(obj, use_bin_type=True))
    except protocol.ProtocolError as exc:
        print(f"racbotctl encode: {exc}", file=sys.stderr)
        return 2
    print(protocol.encode_frame(message).hex())
    return 0


def decode_command(args: argparse.Namespace) -> int:
    """``decode HEX``: each frame's message as one JSON line; exit 1 after any bad frame (the
    decoder resynchronises where it can, so the good ones are still printed)."""
    text = "".join(args.hex.split())
    try:
        data = bytes.fromhex(text)
    except ValueError as exc:
        print(f"racbotctl decode: argument is not hex: {exc}", file=sys.stderr)
        return 2
    decoder = protocol.FrameDecoder()
    decoder.feed(data)
    status = 0
    while True:
        try:
            message = decoder.next_message()
        except protocol.ProtocolError as exc:
            print(f"racbotctl decode: {exc}", file=sys.stderr)
            status = 1
            if exc.fatal:
                break
            continue
        if message is None:
            break
        print(json.dumps(message.model_dump(mode="json", exclude_none=True)))
    try:
        decoder.end_of_stream()
    except protocol.ProtocolError as exc:
        print(f"racbotctl decode: {exc}", file=sys.stderr)
        status = 1
    return status
