"""Disturbances of the simulated robot, each active on a half-open interval [start_s, end_s).

Typed, immutable, validated at construction; a schedule is any sequence of them. The plant
samples the schedule at the start of every ``advance`` call (1 ms in lock-step), so an
interval edge is resolved to one control tick; a cable's direction is recomputed every
sub-step from the moving pose.

Models (documented in SIMULATOR.md):
- :class:`BlockWheel`: the wheel is held (an obstacle, a hand): its angle stops at once, the
  motor stalls (current up to the bridge limit), the contact point sticks to the ground, so
  the robot can only pivot about that wheel (or slide it, if the traction limit is exceeded).
- :class:`ExternalForce`: a constant force in the world or robot frame at a point of the
  robot. Its lateral component is carried by the no-lateral-slip constraint; it acts on v and,
  through its moment about the axle midpoint, on w.
- :class:`CableForce`: the paper's power cable: a tension towards a fixed world anchor,
  applied at an attachment point on the robot, while the cable is taut (distance > slack).
- :class:`WheelSlip`: that wheel's friction coefficient multiplied by ``factor`` (0 = ice,
  the wheel spins freely): the longitudinal force is capped at factor * mu * N and the wheel
  spins against it when the motor asks for more (Coulomb stick-slip).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

__all__ = ["BlockWheel", "CableForce", "Disturbance", "ExternalForce", "WheelSlip"]

Wheel = Literal["left", "right"]


def _check_interval(start_s: float, end_s: float) -> None:
    if not (math.isfinite(start_s) and start_s >= 0.0 and end_s > start_s):
        raise ValueError(f"need 0 <= start_s < end_s, got [{start_s}, {end_s})")


def _check_wheel(wheel: str) -> None:
    if wheel not in ("left", "right"):
        raise ValueError(f"wheel must be 'left' or 'right', got {wheel!r}")


@dataclass(frozen=True, slots=True)
class BlockWheel:
    """Hold ``wheel`` still during [start_s, end_s)."""

    wheel: Wheel
    start_s: float
    end_s: float

    def __post_init__(self) -> None:
        _check_wheel(self.wheel)
        _check_interval(self.start_s, self.end_s)


@dataclass(frozen=True, slots=True)
class ExternalForce:
    """Constant force (fx, fy) [N] in ``frame`` at ``point_robot_m`` (robot frame) [m]."""

    start_s: float
    end_s: float
    fx_n: float
    fy_n: float
    frame: Literal["world", "robot"] = "world"
    point_robot_m: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        _check_interval(self.start_s, self.end_s)
        if self.frame not in ("world", "robot"):
            raise ValueError(f"frame must be 'world' or 'robot', got {self.frame!r}")
        if not all(math.isfinite(v) for v in (self.fx_n, self.fy_n, *self.point_robot_m)):
            raise ValueError("force and point must be finite")


@dataclass(frozen=True, slots=True)
class CableForce:
    """Tension [N] towards the world anchor [m], at ``attach_robot_m``, when taut."""

    start_s: float
    end_s: float
    anchor_x_m: float
    anchor_y_m: float
    tension_n: float
    attach_robot_m: tuple[float, float] = (-0.08, 0.0)
    slack_length_m: float = 0.0

    def __post_init__(self) -> None:
        _check_interval(self.start_s, self.end_s)
        if not (math.isfinite(self.tension_n) and self.tension_n >= 0.0):
            raise ValueError("tension_n must be finite and >= 0")
        if not self.slack_length_m >= 0.0:
            raise ValueError("slack_length_m must be >= 0")


@dataclass(frozen=True, slots=True)
class WheelSlip:
    """Multiply ``wheel``'s friction coefficient by ``factor`` in [0, 1] (0: ice)."""

    wheel: Wheel
    start_s: float
    end_s: float
    factor: float

    def __post_init__(self) -> None:
        _check_wheel(self.wheel)
        _check_interval(self.start_s, self.end_s)
        if not 0.0 <= self.factor <= 1.0:
            raise ValueError(f"factor must be in [0, 1], got {self.factor}")


Disturbance = BlockWheel | ExternalForce | CableForce | WheelSlip
"""Anything a schedule may contain."""
