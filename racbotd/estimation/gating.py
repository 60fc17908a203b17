"""Outlier gate threshold and the relocation detector.

Gate: a frame whose squared Mahalanobis distance d^2 = y^T S^-1 y (y the wrapped innovation,
S = H P H^T + R) exceeds the chi-square quantile of 3 degrees of freedom is rejected. The
quantile comes from scipy.special (a filterpy dependency) once, at construction.

Relocation: a robot lifted and put down makes every frame inconsistent with the estimate.
``relocation_frames`` consecutive rejected frames that agree with each other (all within a
radius and a heading of the newest) are a real jump, not an outlier; the filter re-starts at
the newest of them. A single accepted frame ends the run.
"""

from __future__ import annotations

import math

from scipy.special import chdtri

from racbotd.config import GatingConfig
from racbotd.control.conventions import angle_diff

__all__ = ["RelocationDetector", "chi_square_threshold"]


def chi_square_threshold(probability: float, dof: int = 3) -> float:
    """The chi-square quantile: P(d^2 <= threshold) = ``probability`` for a consistent frame."""
    return float(chdtri(dof, 1.0 - probability))  # chi2.ppf, from scipy.special (lighter)


class RelocationDetector:
    """Counts consecutive rejected frames and says when they form a consistent relocation."""

    __slots__ = ("_h", "_n", "_r", "_run")

    def __init__(self, config: GatingConfig) -> None:
        self._n = config.relocation_frames
        self._r = config.relocation_radius_m
        self._h = config.relocation_heading_rad
        self._run: list[tuple[float, float, float]] = []

    @property
    def consecutive_rejections(self) -> int:
        """Rejected frames since the last accepted one (bounded by relocation_frames)."""
        return len(self._run)

    def accepted(self) -> None:
        """A frame passed the gate: the run ends."""
        self._run.clear()

    def rejected(self, x_m: float, y_m: float, h_rad: float) -> bool:
        """Record a rejected frame; True when the last ``relocation_frames`` agree."""
        run = self._run
        run.append((x_m, y_m, h_rad))
        if len(run) > self._n:
            del run[0]
        if len(run) < self._n:
            return False
        for x, y, h in run:
            if math.hypot(x - x_m, y - y_m) > self._r or abs(angle_diff(h, h_rad)) > self._h:
                return False
        run.clear()
        return True

    # --- explicit state (flight-recorder snapshots) -------------------------------------------
    def state(self) -> list[list[float]]:
        """The run of rejected frames, as plain lists (msgpack-able)."""
        return [list(frame) for frame in self._run]

    def restore(self, state: list[list[float]]) -> None:
        """Set the run from :meth:`state`."""
        self._run = [(float(x), float(y), float(h)) for x, y, h in state]
