"""Frames, signs, units and wheel order of the control core, stated once.

- SI units everywhere: m, s, rad, N, N*m, A, V. Duty cycles are fractions in [-1, 1]
  (the paper's DC in percent is ``100 * duty``).
- World frame: the field's x/y axes; heading ``h`` counter-clockwise from +x, wrapped to
  (-pi, pi].
- Robot frame: x forward, y left (ROS REP 103); ``w > 0`` turns the robot to the left (CCW).
- Every wheel pair is ordered LEFT FIRST: ``(left, right)``. The paper's wheel 1 is the left
  wheel (text after eq. (8) and (30)).
- Positive wheel torque / speed / encoder count drives that wheel's contact point forward
  (+x of the robot frame). A mirrored motor is a wiring/driver matter, not a control one.
- Pose errors follow eq. (10): the reference minus the robot, expressed in the robot frame.
"""

from __future__ import annotations

import math

__all__ = ["LEFT", "RIGHT", "TWO_PI", "angle_diff", "wrap_angle"]

LEFT = 0
"""Index of the left wheel in every (left, right) pair."""
RIGHT = 1
"""Index of the right wheel in every (left, right) pair."""
TWO_PI = 2.0 * math.pi

_PI = math.pi
_fmod = math.fmod


def wrap_angle(angle_rad: float) -> float:
    """Wrap an angle to (-pi, pi]; NaN and inf come back as NaN."""
    if -_PI < angle_rad <= _PI:  # fast, exact path for the common case
        return angle_rad
    if angle_rad - angle_rad != 0.0:  # inf or NaN
        return math.nan
    a = _fmod(angle_rad + _PI, TWO_PI)
    if a <= 0.0:
        a += TWO_PI
    return a - _PI


def angle_diff(a_rad: float, b_rad: float) -> float:
    """The shortest signed rotation from ``b`` to ``a``, ``wrap(a - b)`` in (-pi, pi]."""
    return wrap_angle(a_rad - b_rad)
