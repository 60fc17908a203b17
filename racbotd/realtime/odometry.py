"""Odometry in the ``odom`` frame, composed with the soft side's ``map <- odom`` correction.

REP-105 as robot_localization does it: odometry is continuous and integrated at the control
rate in the ``odom`` frame; the global filter (the EKF, on the soft side, at the camera's
rate) publishes a correction T = ``map <- odom``, and the controller composes the two::

    pose_map = T o pose_odom        (x, y) = R(T.h) (x_o, y_o) + (T.x, T.y),  h = T.h + h_o

The EKF computes T from its fused pose P at the time t_k of the latest tick it has seen and
the odometry pose O_k of that same tick (both carried by the tick record): T = P o O_k^-1.
From then on T o O_j = P o (O_k^-1 o O_j) is the EKF's pose continued by the same odometry,
which is exactly how the EKF itself continues its mean between frames (the same midpoint
rule per tick, eqs. (32)-(34)). So the controller sees a fused pose at 1 kHz, and a late
camera frame changes T at the next tick, never the tick's timing. The wheel scale factors
of the EKF's odometry calibration travel with T and scale the travels here too.

:class:`CorrectedOdometry` is the control step's :class:`~racbotd.control.PoseEstimator`
in the control loop; it also keeps the raw travels of the last tick for the tick record.
"""

from __future__ import annotations

import math

from racbotd.control.conventions import wrap_angle
from racbotd.control.interfaces import Pose, VisionSample

__all__ = ["CorrectedOdometry", "compose", "correction_between", "invert"]

_cos = math.cos
_sin = math.sin


def compose(a: Pose, b: Pose) -> Pose:
    """a o b: the pose b given in frame a, expressed in a's parent frame."""
    c, s = _cos(a.h_rad), _sin(a.h_rad)
    return Pose(
        a.x_m + c * b.x_m - s * b.y_m,
        a.y_m + s * b.x_m + c * b.y_m,
        wrap_angle(a.h_rad + b.h_rad),
    )


def invert(a: Pose) -> Pose:
    """a^-1 (so that a o a^-1 is the identity)."""
    c, s = _cos(a.h_rad), _sin(a.h_rad)
    return Pose(-c * a.x_m - s * a.y_m, s * a.x_m - c * a.y_m, wrap_angle(-a.h_rad))


def correction_between(fused: Pose, odom: Pose) -> Pose:
    """T = fused o odom^-1: the ``map <- odom`` correction that maps ``odom`` onto ``fused``."""
    return compose(fused, invert(odom))


class CorrectedOdometry:
    """Dead reckoning in ``odom`` and the correction in force (see the module docstring).

    The odometry frame starts at the origin when the control loop starts and is never reset
    (a control restart after a fault keeps it): only the correction moves the map pose.
    """

    __slots__ = (
        "_c",
        "_s",
        "_th",
        "_tx",
        "_ty",
        "d_left_m",
        "d_right_m",
        "h_rad",
        "inv_b",
        "scale_left",
        "scale_right",
        "x_m",
        "y_m",
    )

    def __init__(self, wheelbase_m: float) -> None:
        self.inv_b = 1.0 / wheelbase_m
        self.x_m = self.y_m = self.h_rad = 0.0
        self._tx = self._ty = self._th = 0.0
        self._c, self._s = 1.0, 0.0
        self.scale_left = self.scale_right = 1.0
        self.d_left_m = self.d_right_m = 0.0

    # --- PoseEstimator ------------------------------------------------------------------------
    def reset(self, pose: Pose | None, time_s: float) -> None:
        """``None`` (the control loop's own restarts): keep the odometry; a pose: move the
        correction so that the map pose is ``pose`` now (tests, tools)."""
        if pose is not None:
            self.set_correction(correction_between(pose, self.odom_pose), 1.0, 1.0)
        self.d_left_m = self.d_right_m = 0.0

    def propagate(self, d_left_m: float, d_right_m: float, time_s: float) -> Pose:
        """One tick's wheel travels [m]: midpoint rule in ``odom``; returns the map pose."""
        if not (math.isfinite(d_left_m) and math.isfinite(d_right_m)):
            d_left_m = d_right_m = 0.0
        self.d_left_m = d_left_m
        self.d_right_m = d_right_m
        dl = d_left_m * self.scale_left
        dr = d_right_m * self.scale_right
        dd = 0.5 * (dl + dr)
        dh = (dr - dl) * self.inv_b
        h = self.h_rad
        hm = h + 0.5 * dh
        self.x_m += dd * _cos(hm)
        self.y_m += dd * _sin(hm)
        h += dh
        self.h_rad = h if -math.pi < h <= math.pi else wrap_angle(h)
        return self.pose

    def correct(self, vision: VisionSample) -> Pose:
        """Vision is fused on the soft side: ignored here."""
        return self.pose

    @property
    def pose(self) -> Pose:
        """The map pose: the correction composed with the odometry."""
        c, s = self._c, self._s
        x, y = self.x_m, self.y_m
        h = self._th + self.h_rad
        if not -math.pi < h <= math.pi:
            h = wrap_angle(h)
        return Pose(self._tx + c * x - s * y, self._ty + s * x + c * y, h)

    # --- the correction ------------------------------------------------------------------------
    @property
    def odom_pose(self) -> Pose:
        """The pose in the ``odom`` frame."""
        return Pose(self.x_m, self.y_m, self.h_rad)

    @property
    def correction(self) -> Pose:
        """The ``map <- odom`` correction in force."""
        return Pose(self._tx, self._ty, self._th)

    def set_correction(self, correction: Pose, scale_left: float, scale_right: float) -> None:
        """Install a new ``map <- odom`` correction and wheel scales (from the EKF)."""
        self._tx, self._ty, self._th = correction
        self._c, self._s = _cos(correction.h_rad), _sin(correction.h_rad)
        self.scale_left = scale_left
        self.scale_right = scale_right

    # --- explicit state (snapshots) ------------------------------------------------------------
    def state(self) -> list[float]:
        """Everything that evolves, as plain numbers."""
        return [
            self.x_m,
            self.y_m,
            self.h_rad,
            self._tx,
            self._ty,
            self._th,
            self.scale_left,
            self.scale_right,
            self.d_left_m,
            self.d_right_m,
        ]

    def restore(self, state: list[float]) -> None:
        """Set the state from :meth:`state`."""
        x, y, h, tx, ty, th, kl, kr, dl, dr = state
        self.x_m, self.y_m, self.h_rad = x, y, h
        self.set_correction(Pose(tx, ty, th), kl, kr)
        self.d_left_m, self.d_right_m = dl, dr
