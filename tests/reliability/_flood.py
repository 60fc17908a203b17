"""A hostile peer in its own process (so its work does not load the daemon's event loop):
``python tests/reliability/_flood.py vision|control ...``.

- ``vision``: a vision service on 127.0.0.1 (prints ``{"port": N}``) that photographs the
  daemon's ground-truth feed (``--truth``) at 60 Hz; a line ``flood`` on stdin makes it
  send ``--rate-hz`` frames a second for ``--flood-s``, in bursts of ``--burst`` frames per
  write, from ``--delay-s`` after printing ``{"flooding": true}``; then it prints
  ``{"flood_sent": N}``. It ends with its stdin or after ``--max-s``.
- ``control``: a racbotctl-like client on the control socket (``--path``) that prints
  ``{"flooding": true}`` and, ``--delay-s`` later, sends ``--rate-hz`` bad frames a second
  for ``--flood-s`` in bursts of ``--burst`` (garbage payloads, NaN speeds, unknown types,
  wrong types, StatusRequests beyond the rate limit) and, every 500 frames, opens a side
  connection with a 4 GiB length prefix.

Bounded in count and time; prints one JSON summary line on exit.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import random
import struct
import sys
import time

import msgpack

import protocol
from protocol import Session
from racbotd.daemon.streams import StreamMessages
from sim.truth import TruthSubscriber, parse_truth_url


def _print(obj: object) -> None:
    print(json.dumps(obj), flush=True)


async def _discard(reader: asyncio.StreamReader) -> int:
    """Read and drop what the daemon sends; returns the byte count at its end of stream."""
    total = 0
    with contextlib.suppress(ConnectionError):
        while data := await reader.read(65536):
            total += len(data)
    return total


# --- vision -----------------------------------------------------------------------------------


async def vision(args: argparse.Namespace) -> None:
    host, port = parse_truth_url(args.truth)
    truth = TruthSubscriber(host, port)
    await truth.start()
    loop = asyncio.get_running_loop()
    done = asyncio.Event()
    counts = {"sent": 0, "flood_sent": 0, "connections": 0}
    flood = {"start": math.inf}

    async def commands() -> None:
        """A line "flood" on stdin starts the flood; end of stdin ends the service."""
        while line := await loop.run_in_executor(None, sys.stdin.readline):
            if line.strip() == "flood":
                flood["start"] = time.monotonic() + args.delay_s
                _print({"flooding": True})
        done.set()

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        counts["connections"] += 1
        session = Session("vision", 0, accept_roles={"robot"})
        writer.write(protocol.encode_frame(session.hello()))
        first = await StreamMessages(reader).next()
        if first is None or session.check_hello(first) is not None:
            writer.close()
            return
        drain = asyncio.create_task(_discard(reader))
        flood_total = int(args.rate_hz * args.flood_s)
        number = 0
        reported = False
        try:
            while not done.is_set():
                flooding = time.monotonic() >= flood["start"] and counts["flood_sent"] < flood_total
                n = min(args.burst, flood_total - counts["flood_sent"]) if flooding else 1
                if not flooding and counts["flood_sent"] >= flood_total and not reported:
                    reported = True
                    _print({"flood_sent": counts["flood_sent"]})
                number += 1
                message = protocol.VisionFrame(
                    seq=session.next_seq(),
                    frame=number,
                    capture_time_s=time.monotonic(),
                    observations=list(truth.latest() or ()),
                )
                # One encoding per burst, repeated (the daemon does not mind equal frames):
                # this process must not take the CPU the daemon is measured on.
                writer.write(protocol.encode_frame(message) * n)  # one write: one burst
                counts["sent"] += n
                counts["flood_sent"] += n if flooding else 0
                await writer.drain()
                if flooding:  # the next burst is due burst / rate after the previous one
                    due = flood["start"] + counts["flood_sent"] / args.rate_hz
                    await asyncio.sleep(max(0.0, due - time.monotonic()))
                else:
                    await asyncio.sleep(1.0 / 60.0)
        except ConnectionError:
            pass
        finally:
            drain.cancel()
            writer.close()

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    reader_task = asyncio.create_task(commands())
    _print({"port": server.sockets[0].getsockname()[1]})
    try:
        async with asyncio.timeout(args.max_s):
            await done.wait()
    except TimeoutError:
        pass
    finally:
        server.close()
        await truth.stop()
        _print(counts)
        reader_task.cancel()


# --- control ----------------------------------------------------------------------------------


def _bad_frames(rng: random.Random) -> list[bytes]:
    """One cycle of the control flood: well-framed but refused messages."""
    nan = float("nan")
    maps = [
        {"type": "SetVelocity", "seq": 1, "stamp_s": 0.0, "angle_rad": 0.0, "speed_mps": nan},
        {"type": "Teleport", "seq": 2},
        {"type": "SetPoint", "seq": 3, "stamp_s": 0.0, "x_m": "here", "y_m": 0.0},
        {"type": "StatusRequest", "seq": 4},
        {"type": "Kick", "seq": 5, "stamp_s": -1.0, "power": 2.0},
    ]
    frames = [protocol.encode_frame(protocol.StatusRequest(seq=6))]
    for obj in maps:
        payload = msgpack.packb(obj)
        frames.append(struct.pack(">I", len(payload)) + payload)
    for _ in range(4):
        payload = rng.randbytes(rng.randint(0, 40))
        frames.append(struct.pack(">I", len(payload)) + payload)
    return frames


async def control(args: argparse.Namespace) -> None:
    rng = random.Random(args.seed)
    counts = {"sent": 0, "side_connections": 0, "received_bytes": 0}
    reader, writer = await asyncio.open_unix_connection(args.path)
    session = Session("control", 0, accept_roles={"robot"})
    writer.write(protocol.encode_frame(session.hello()))
    first = await StreamMessages(reader).next()
    assert isinstance(first, protocol.Hello), first
    drain = asyncio.create_task(_discard(reader))
    _print({"flooding": True})
    cycle = _bad_frames(rng)
    await asyncio.sleep(args.delay_s)
    start = time.monotonic()
    total = int(args.rate_hz * args.flood_s)
    try:
        while counts["sent"] < total and time.monotonic() - start < args.max_s:
            burst = []
            for _ in range(min(args.burst, total - counts["sent"])):
                burst.append(cycle[counts["sent"] % len(cycle)])
                counts["sent"] += 1
                if counts["sent"] % 500 == 0:
                    await _side_connection(args.path)
                    counts["side_connections"] += 1
            writer.write(b"".join(burst))  # one write: the daemon reads a burst at once
            await writer.drain()
            due = start + counts["sent"] / args.rate_hz  # the next burst, on schedule
            await asyncio.sleep(max(0.0, due - time.monotonic()))
    except ConnectionError:
        pass
    finally:
        writer.close()
        with contextlib.suppress(asyncio.CancelledError):
            counts["received_bytes"] = await asyncio.wait_for(drain, 2.0)
        _print(counts)


async def _side_connection(path: str) -> None:
    """A second connection that says Hello, then sends a 4 GiB length prefix."""
    with contextlib.suppress(OSError, TimeoutError):
        async with asyncio.timeout(2.0):
            reader, writer = await asyncio.open_unix_connection(path)
            writer.write(protocol.encode_frame(Session("control", 0, ()).hello()))
            writer.write(b"\xff\xff\xff\xff")
            await writer.drain()
            await _discard(reader)
            writer.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("mode", choices=["vision", "control"])
    parser.add_argument("--truth", default="")
    parser.add_argument("--path", default="")
    parser.add_argument("--rate-hz", type=float, default=10_000.0)
    parser.add_argument("--flood-s", type=float, default=2.0)
    parser.add_argument("--max-s", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--burst", type=int, default=200, help="frames per write (the flood comes in bursts)"
    )
    parser.add_argument(
        "--delay-s",
        type=float,
        default=0.3,
        help="from printing {flooding: true} to the first burst (the test starts watching)",
    )
    args = parser.parse_args()
    asyncio.run(vision(args) if args.mode == "vision" else control(args))


if __name__ == "__main__":
    main()
