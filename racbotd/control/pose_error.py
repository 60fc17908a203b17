"""Pose error generator, eqs. (6)/(10): reference minus robot, in the robot frame."""

from __future__ import annotations

import math

from racbotd.control.conventions import wrap_angle

__all__ = ["pose_error"]

_cos = math.cos
_sin = math.sin


def pose_error(
    x_m: float, y_m: float, h_rad: float, x_d_m: float, y_d_m: float, h_d_rad: float
) -> tuple[float, float, float]:
    """Return (x_e, y_e, h_e): x_e ahead of the robot, y_e to its left, h_e = wrap(h_d - h).

    Eq. (10) as printed, plus the angle wrap the paper leaves implicit (without it a
    reference at h_d = pi - eps and a robot at -pi + eps would look 2 pi apart).
    """
    dx = x_d_m - x_m
    dy = y_d_m - y_m
    c = _cos(h_rad)
    s = _sin(h_rad)
    return c * dx + s * dy, -s * dx + c * dy, wrap_angle(h_d_rad - h_rad)
