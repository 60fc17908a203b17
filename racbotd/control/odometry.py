"""Direct kinematics (29), displacement reader (30)-(31), dead reckoning (32)-(34).

Corrected forms (left first, heading CCW; b = distance between the wheels)::

    v = (v_l + v_r) / 2          w  = (v_r - v_l) / b         (29)
    dd = (d_l + d_r) / 2         dh = (d_r - d_l) / b         (30)-(31)
    x += dd cos(h + dh/2)        y += dd sin(h + dh/2)        (32)-(33), midpoint rule
    h  = wrap(h + dh)                                         (34)
"""

from __future__ import annotations

import math

from racbotd.control.conventions import wrap_angle
from racbotd.control.interfaces import ORIGIN, Pose, VisionSample

__all__ = [
    "DeadReckoning",
    "direct_kinematics",
    "displacement",
    "integrate_midpoint",
    "inverse_kinematics",
]

_cos = math.cos
_sin = math.sin


def direct_kinematics(v_left: float, v_right: float, wheelbase_m: float) -> tuple[float, float]:
    """Wheel rim speeds -> (v, w), eq. (29) corrected."""
    return 0.5 * (v_left + v_right), (v_right - v_left) / wheelbase_m


def inverse_kinematics(v_mps: float, w_radps: float, wheelbase_m: float) -> tuple[float, float]:
    """(v, w) -> wheel rim speeds (left, right)."""
    half = 0.5 * wheelbase_m * w_radps
    return v_mps - half, v_mps + half


def displacement(d_left_m: float, d_right_m: float, wheelbase_m: float) -> tuple[float, float]:
    """Wheel travels -> (dd, dh), eqs. (30)-(31) corrected."""
    return 0.5 * (d_left_m + d_right_m), (d_right_m - d_left_m) / wheelbase_m


def integrate_midpoint(
    x_m: float, y_m: float, h_rad: float, dd_m: float, dh_rad: float
) -> tuple[float, float, float]:
    """One dead-reckoning step, eqs. (32)-(34) with (34) corrected to h + dh."""
    hm = h_rad + 0.5 * dh_rad
    return x_m + dd_m * _cos(hm), y_m + dd_m * _sin(hm), wrap_angle(h_rad + dh_rad)


class DeadReckoning:
    """Odometry-only :class:`~racbotd.control.interfaces.PoseEstimator` (eqs. (30)-(34)).

    Vision samples given to :meth:`correct` are ignored (and counted in
    ``ignored_vision_samples``): this estimator is the baseline and the fallback.
    """

    __slots__ = ("_h", "_inv_b", "_start", "_x", "_y", "ignored_vision_samples")

    def __init__(self, wheelbase_m: float, pose: Pose = ORIGIN) -> None:
        self._inv_b = 1.0 / wheelbase_m
        self._start = pose
        self._x, self._y, self._h = pose.x_m, pose.y_m, wrap_angle(pose.h_rad)
        self.ignored_vision_samples = 0

    def reset(self, pose: Pose | None, time_s: float) -> None:
        """Set the pose (the start pose when None); ``time_s`` is unused by dead reckoning."""
        p = pose if pose is not None else self._start
        self._x, self._y, self._h = p.x_m, p.y_m, wrap_angle(p.h_rad)

    def propagate(self, d_left_m: float, d_right_m: float, time_s: float) -> Pose:
        """Integrate one tick's wheel travels with the midpoint rule."""
        self._x, self._y, self._h = integrate_midpoint(
            self._x,
            self._y,
            self._h,
            0.5 * (d_left_m + d_right_m),
            (d_right_m - d_left_m) * self._inv_b,
        )
        return Pose(self._x, self._y, self._h)

    def correct(self, vision: VisionSample) -> Pose:
        """Ignore the camera (odometry only); count it."""
        self.ignored_vision_samples += 1
        return Pose(self._x, self._y, self._h)

    @property
    def pose(self) -> Pose:
        """The current pose."""
        return Pose(self._x, self._y, self._h)
