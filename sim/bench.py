"""Benchmarks of the project, each figure measured next to its floor in the same run.

This module grows with the benchmark issue; today it measures the protocol decoder here and
the control step through ``racbotd.control._timing``. Benchmarks are not tests: nothing here
asserts a speed.
"""

from __future__ import annotations

import statistics
import time

import msgpack

import protocol


def _velocity_stream(count: int) -> bytes:
    """``count`` distinct SetVelocity frames, as the brain would send them."""
    return b"".join(
        protocol.encode_frame(
            protocol.SetVelocity(
                seq=i, stamp_s=i * 0.01, angle_rad=0.001 * (i % 1000), speed_mps=0.3
            )
        )
        for i in range(count)
    )


def decode_rate(frames_per_batch: int = 20_000, batches: int = 7) -> dict[str, float]:
    """Decode + validate rate of SetVelocity frames through ``FrameDecoder`` [messages/s].

    Each batch feeds one buffer of frames and drains it; the median over batches is the
    figure. ``unpack_floor_msgs_per_s`` is msgpack's bare unpack of the same payloads, the
    floor below which no msgpack-based decoder can go.
    """
    stream = _velocity_stream(frames_per_batch)
    payloads = [
        protocol.encode_payload(
            protocol.SetVelocity(seq=i, stamp_s=0.0, angle_rad=0.0, speed_mps=0.3)
        )
        for i in range(frames_per_batch)
    ]
    rates, floors = [], []
    for _ in range(batches):
        decoder = protocol.FrameDecoder()
        start = time.perf_counter()
        decoder.feed(stream)
        decoded = 0
        while decoder.next_message() is not None:
            decoded += 1
        rates.append(decoded / (time.perf_counter() - start))
        start = time.perf_counter()
        for payload in payloads:
            msgpack.unpackb(payload)
        floors.append(frames_per_batch / (time.perf_counter() - start))
    return {
        "decode_msgs_per_s": statistics.median(rates),
        "decode_msgs_per_s_min": min(rates),
        "unpack_floor_msgs_per_s": statistics.median(floors),
    }
