"""Simple reference sources for tests and bring-up (the trajectory generator is its own issue).

- :class:`ConstantTwistReference`: a unicycle moving at constant (v, w) from a start pose;
  ``w = 0`` is a straight line, otherwise a circular arc of radius v / w.
- :class:`FixedPointTarget`: always the same setPoint target.
- :class:`HaltReference`: always ``None`` (Halt).
"""

from __future__ import annotations

import math

from racbotd.control.conventions import wrap_angle
from racbotd.control.interfaces import PointTarget, Pose, ReferenceSample

__all__ = [
    "ConstantTwistReference",
    "FixedPointTarget",
    "HaltReference",
    "circular_arc",
    "straight_line",
]


class ConstantTwistReference:
    """Reference pose of a unicycle driven at constant (v, w) since ``t0_s`` from ``start``."""

    __slots__ = ("_h0", "_t0", "_v", "_w", "_x0", "_y0")

    def __init__(self, start: Pose, v_mps: float, w_radps: float, t0_s: float = 0.0) -> None:
        self._x0, self._y0, self._h0 = start
        self._v = v_mps
        self._w = w_radps
        self._t0 = t0_s

    def sample(self, time_s: float) -> ReferenceSample:
        """Closed-form pose at ``time_s`` (exact arc, no integration drift)."""
        t = time_s - self._t0
        v, w, h0 = self._v, self._w, self._h0
        if w == 0.0:
            x = self._x0 + v * t * math.cos(h0)
            y = self._y0 + v * t * math.sin(h0)
            h = h0
        else:
            h = h0 + w * t
            rad = v / w
            x = self._x0 + rad * (math.sin(h) - math.sin(h0))
            y = self._y0 - rad * (math.cos(h) - math.cos(h0))
        return ReferenceSample(x, y, wrap_angle(h), v, w, 0.0, 0.0)


def straight_line(start: Pose, v_mps: float, t0_s: float = 0.0) -> ConstantTwistReference:
    """Straight line from ``start`` along its heading at ``v_mps``."""
    return ConstantTwistReference(start, v_mps, 0.0, t0_s)


def circular_arc(
    start: Pose, v_mps: float, radius_m: float, t0_s: float = 0.0
) -> ConstantTwistReference:
    """Circular arc from ``start``; positive radius turns left (CCW)."""
    return ConstantTwistReference(start, v_mps, v_mps / radius_m, t0_s)


class FixedPointTarget:
    """A setPoint target that does not move."""

    __slots__ = ("_target",)

    def __init__(self, x_m: float, y_m: float, h_rad: float | None = None) -> None:
        self._target = PointTarget(x_m, y_m, h_rad)

    def sample(self, time_s: float) -> PointTarget:
        """The target, whatever the time."""
        return self._target


class HaltReference:
    """Always Halt."""

    __slots__ = ()

    def sample(self, time_s: float) -> None:
        """``None``: no motion wanted."""
        return None
