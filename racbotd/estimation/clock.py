"""Vision host clock -> local clock, for ``VisionFrame.capture_time_s``.

The protocol carries only the capture time on the vision host's clock; there is no clock
exchange. Two modes (``VisionClockConfig.mode``):

- ``fixed``: local = capture + offset_s (hosts synchronised by chrony/PTP: offset 0).
- ``estimate``: every frame gives one delay sample d = local receive time - capture time =
  offset + latency. Latency is never below the latency of the fastest frame, so over a
  window min(d) = offset + min_latency; offset = min(d) - ``min_latency_s``. Assumption: the
  configured minimal latency is right (an error in it is a constant bias of the mapped
  times) and the window holds at least one least-delayed frame. A sliding-window minimum
  (monotonic deque, O(1) amortised per frame).

Clock jumps (NTP step on either host): a sample further than ``jump_threshold_s`` from the
current minimum is inconsistent and not used; after ``jump_confirm_frames`` consecutive
inconsistent samples the estimate restarts from them. A single wild capture time therefore
never moves the offset. Pure: times are arguments, no clock is read.
"""

from __future__ import annotations

import math
from collections import deque

from racbotd.config import VisionClockConfig

__all__ = ["VisionClock"]


class VisionClock:
    """Map vision capture times to local time (see module docstring)."""

    __slots__ = (
        "_confirm",
        "_estimate",
        "_fixed_offset",
        "_inconsistent",
        "_index",
        "_jump",
        "_min_latency",
        "_window",
        "_window_n",
        "clock_jumps",
        "samples_rejected",
    )

    def __init__(self, config: VisionClockConfig) -> None:
        self._estimate = config.mode == "estimate"
        self._fixed_offset = config.offset_s
        self._min_latency = config.min_latency_s
        self._window_n = config.window_frames
        self._jump = config.jump_threshold_s
        self._confirm = config.jump_confirm_frames
        self._window: deque[tuple[int, float]] = deque()  # (sample index, delay), increasing
        self._index = 0
        self._inconsistent: list[float] = []
        self.clock_jumps = 0
        self.samples_rejected = 0

    @property
    def offset_s(self) -> float | None:
        """Current offset local - vision [s]; None while no sample was seen (estimate mode)."""
        if not self._estimate:
            return self._fixed_offset
        if not self._window:
            return None
        return self._window[0][1] - self._min_latency

    def observe(self, capture_time_s: float, receive_time_s: float) -> None:
        """Feed one frame's capture time (vision clock) and local receive time [s]."""
        if not self._estimate:
            return
        d = receive_time_s - capture_time_s
        if not math.isfinite(d):
            self.samples_rejected += 1
            return
        w = self._window
        if w and abs(d - w[0][1]) > self._jump:
            self._inconsistent.append(d)
            self.samples_rejected += 1
            if len(self._inconsistent) < self._confirm:
                return
            spread = max(self._inconsistent) - min(self._inconsistent)
            if spread > self._jump:  # not one new offset either: keep waiting
                self._inconsistent.pop(0)
                return
            self.clock_jumps += 1
            w.clear()
            samples, self._inconsistent = self._inconsistent, []
            for s in samples:
                self._push(s)
            return
        self._inconsistent.clear()
        self._push(d)

    def _push(self, d: float) -> None:
        w = self._window
        i = self._index
        self._index = i + 1
        while w and w[-1][1] >= d:
            w.pop()
        w.append((i, d))
        while w[0][0] <= i - self._window_n:
            w.popleft()

    def to_local(self, capture_time_s: float) -> float | None:
        """Capture time on the local clock [s]; None while the offset is unknown."""
        off = self.offset_s
        return None if off is None else capture_time_s + off

    def map(self, capture_time_s: float, receive_time_s: float) -> float | None:
        """:meth:`observe` then :meth:`to_local`: the one call per received frame."""
        self.observe(capture_time_s, receive_time_s)
        return self.to_local(capture_time_s)

    # --- explicit state (flight-recorder snapshots) -------------------------------------------
    def state(self) -> list[object]:
        """What evolves, as plain values: window, sample index, inconsistent samples,
        counters."""
        return [
            [[i, d] for i, d in self._window],
            self._index,
            list(self._inconsistent),
            self.clock_jumps,
            self.samples_rejected,
        ]

    def restore(self, state: list[object]) -> None:
        """Set the state from :meth:`state`."""
        window, index, inconsistent, jumps, rejected = state
        self._window = deque((int(i), float(d)) for i, d in window)  # type: ignore[attr-defined]
        self._index = int(index)  # type: ignore[arg-type]
        self._inconsistent = [float(d) for d in inconsistent]  # type: ignore[attr-defined]
        self.clock_jumps = int(jumps)  # type: ignore[arg-type]
        self.samples_rejected = int(rejected)  # type: ignore[arg-type]
