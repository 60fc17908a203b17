"""racbotctl: the operator's command-line tool.

Today it speaks the wire protocol offline: ``encode`` turns a message written as JSON into
the exact frame bytes, ``decode`` turns captured frame bytes back into JSON. They are what a
developer of another team's brain uses to check a client against ours. The commands that talk
to a running daemon join them with the daemon.
"""

from __future__ import annotations

import argparse
import json
import sys

import msgpack

import protocol
from racbotd._cli_common import dispatch, make_parser


def _encode(args: argparse.Namespace) -> int:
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


def _decode(args: argparse.Namespace) -> int:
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


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of racbotctl (exposed for tests and docs)."""
    parser, commands = make_parser("racbotctl", "Operator tool for racbotd.")
    encode = commands.add_parser(
        "encode",
        help="encode a message given as JSON into a frame (hex)",
        description="Validate a message written as a JSON object, print its frame in hex. "
        'Example: racbotctl encode \'{"type": "Halt", "seq": 1, "stamp_s": 0.0}\'',
    )
    encode.add_argument("message", help="the message as a JSON object, with its type")
    encode.set_defaults(handler=_encode)
    decode = commands.add_parser(
        "decode",
        help="decode frames given in hex into JSON, one line each",
        description="Decode one or more concatenated frames (hex, whitespace ignored).",
    )
    decode.add_argument("hex", help="frame bytes in hex")
    decode.set_defaults(handler=_decode)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``racbotctl``; returns the process exit status."""
    return dispatch(build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
