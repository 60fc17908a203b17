"""Overhead-camera model: true poses -> noisy, delayed, sometimes dropped observations.

Pure and seeded (``random.Random``): the lock-step tests and the later fake-vision service
use the same model. Call :meth:`VisionModel.capture` every tick with the true pose; every
``frame_period_s`` it takes a frame (Gaussian noise on x, y, heading; wrapped heading),
which arrives ``latency_s`` (+ uniform jitter, so frames may overtake each other) later;
:meth:`arrived` returns what has arrived by ``now``. Times are on one clock (the local one);
a clock offset is the caller's business.

Outliers (``outlier_probability`` > 0): a measurement jumps by ``outlier_magnitude_m`` in a
uniformly random direction (a mis-identified marker, a reflection); such frames carry
``outlier=True`` so tests can tell them apart. With the default probability 0 no extra random
numbers are drawn, so seeded runs made before outliers existed stay bit-identical.

:meth:`measure` is the unscheduled, undelayed half: one detection now (noise, drop, blackout,
outlier), for a caller that keeps its own frame schedule and latency (the fake vision
service, where one camera frame carries several robots and has one latency).
"""

from __future__ import annotations

import heapq
import math
import random
from typing import NamedTuple

from racbotd.control.interfaces import VisionSample

__all__ = ["CapturedFrame", "VisionModel"]


class CapturedFrame(NamedTuple):
    """One observation: capture time, measured pose, and when it reaches the robot."""

    capture_time_s: float
    x_m: float
    y_m: float
    h_rad: float
    arrival_time_s: float
    outlier: bool = False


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
        outlier_probability: float = 0.0,
        outlier_magnitude_m: float = 0.5,
    ) -> None:
        self._rng = random.Random(seed)
        self.position_std_m = position_std_m
        self.heading_std_rad = heading_std_rad
        self.latency_s = latency_s
        self.latency_jitter_s = latency_jitter_s
        self.frame_period_s = frame_period_s
        self.drop_probability = drop_probability
        self.outlier_probability = outlier_probability
        self.outlier_magnitude_m = outlier_magnitude_m
        self.blackout: tuple[float, float] | None = None  # capture times [start, end) lost
        self._next_capture_s = 0.0
        self._queue: list[tuple[float, int, CapturedFrame]] = []
        self._n = 0

    def capture(self, time_s: float, x_m: float, y_m: float, h_rad: float) -> None:
        """Offer the true pose at ``time_s``; a frame is taken when one is due."""
        if time_s + 1e-12 < self._next_capture_s:
            return
        self._next_capture_s += self.frame_period_s
        frame = self._measure(time_s, x_m, y_m, h_rad, delayed=True)
        if frame is None:
            return
        heapq.heappush(self._queue, (frame.arrival_time_s, self._n, frame))
        self._n += 1

    def measure(self, time_s: float, x_m: float, y_m: float, h_rad: float) -> CapturedFrame | None:
        """One detection of the true pose at ``time_s``, now: None when dropped or blacked out.

        No frame schedule and no latency (``arrival_time_s == time_s``): the caller owns both.
        """
        return self._measure(time_s, x_m, y_m, h_rad, delayed=False)

    def _measure(
        self, time_s: float, x_m: float, y_m: float, h_rad: float, *, delayed: bool
    ) -> CapturedFrame | None:
        """Noise, drop, blackout and outlier; the draw order is that of the original model."""
        rng = self._rng
        if rng.random() < self.drop_probability:
            return None
        if self.blackout is not None and self.blackout[0] <= time_s < self.blackout[1]:
            return None
        h = h_rad + rng.gauss(0.0, self.heading_std_rad)
        h = math.atan2(math.sin(h), math.cos(h))
        arrival = time_s
        if delayed:
            arrival += self.latency_s + rng.uniform(0.0, self.latency_jitter_s)
        x = x_m + rng.gauss(0.0, self.position_std_m)
        y = y_m + rng.gauss(0.0, self.position_std_m)
        outlier = False
        if self.outlier_probability > 0.0 and rng.random() < self.outlier_probability:
            direction = rng.uniform(-math.pi, math.pi)
            x += self.outlier_magnitude_m * math.cos(direction)
            y += self.outlier_magnitude_m * math.sin(direction)
            outlier = True
        return CapturedFrame(time_s, x, y, h, arrival, outlier)

    def arrived(self, now_s: float) -> list[CapturedFrame]:
        """Frames that arrived by ``now_s``, in arrival order."""
        out = []
        q = self._queue
        while q and q[0][0] <= now_s:
            out.append(heapq.heappop(q)[2])
        return out

    def observe(
        self, time_s: float, x_m: float, y_m: float, h_rad: float
    ) -> tuple[VisionSample | None, list[CapturedFrame]]:
        """One control tick's camera: offer the true pose, collect what arrived by ``time_s``.

        Returns the newest arrived frame as the step's ``VisionSample`` (the step takes one per
        tick; at 60 Hz against 1 kHz two arrive together only with jitter) and every arrived
        frame, for the caller's records.
        """
        self.capture(time_s, x_m, y_m, h_rad)
        frames = self.arrived(time_s)
        if not frames:
            return None, frames
        newest = max(frames, key=lambda f: f.capture_time_s)
        return VisionSample(newest.capture_time_s, newest.x_m, newest.y_m, newest.h_rad), frames
