"""Overhead-camera model: true poses -> noisy, delayed, sometimes dropped observations.

Pure and seeded (``random.Random``): the lock-step tests and the later fake-vision service
use the same model. Call :meth:`VisionModel.capture` every tick with the true pose; every
``frame_period_s`` it takes a frame (Gaussian noise on x, y, heading; wrapped heading),
which arrives ``latency_s`` (+ uniform jitter, so frames may overtake each other) later;
:meth:`arrived` returns what has arrived by ``now``. Times are on one clock (the local one);
a clock offset is the caller's business.
"""

from __future__ import annotations

import heapq
import math
import random
from typing import NamedTuple

__all__ = ["CapturedFrame", "VisionModel"]


class CapturedFrame(NamedTuple):
    """One observation: capture time, measured pose, and when it reaches the robot."""

    capture_time_s: float
    x_m: float
    y_m: float
    h_rad: float
    arrival_time_s: float


class VisionModel:
    """Noisy, delayed, lossy camera (see module docstring)."""

    def __init__(
        self,
        seed: int,
        position_std_m: float = 0.003,
        heading_std_rad: float = math.radians(1.5),
        latency_s: float = 0.08,
        latency_jitter_s: float = 0.0,
        frame_period_s: float = 1.0 / 60.0,
        drop_probability: float = 0.0,
    ) -> None:
        self._rng = random.Random(seed)
        self.position_std_m = position_std_m
        self.heading_std_rad = heading_std_rad
        self.latency_s = latency_s
        self.latency_jitter_s = latency_jitter_s
        self.frame_period_s = frame_period_s
        self.drop_probability = drop_probability
        self.blackout: tuple[float, float] | None = None  # capture times [start, end) lost
        self._next_capture_s = 0.0
        self._queue: list[tuple[float, int, CapturedFrame]] = []
        self._n = 0

    def capture(self, time_s: float, x_m: float, y_m: float, h_rad: float) -> None:
        """Offer the true pose at ``time_s``; a frame is taken when one is due."""
        if time_s + 1e-12 < self._next_capture_s:
            return
        self._next_capture_s += self.frame_period_s
        rng = self._rng
        if rng.random() < self.drop_probability:
            return
        if self.blackout is not None and self.blackout[0] <= time_s < self.blackout[1]:
            return
        h = h_rad + rng.gauss(0.0, self.heading_std_rad)
        h = math.atan2(math.sin(h), math.cos(h))
        arrival = time_s + self.latency_s + rng.uniform(0.0, self.latency_jitter_s)
        frame = CapturedFrame(
            time_s,
            x_m + rng.gauss(0.0, self.position_std_m),
            y_m + rng.gauss(0.0, self.position_std_m),
            h,
            arrival,
        )
        heapq.heappush(self._queue, (arrival, self._n, frame))
        self._n += 1

    def arrived(self, now_s: float) -> list[CapturedFrame]:
        """Frames that arrived by ``now_s``, in arrival order."""
        out = []
        q = self._queue
        while q and q[0][0] <= now_s:
            out.append(heapq.heappop(q)[2])
        return out
