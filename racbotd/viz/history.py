"""What the live view remembers of the Telemetry stream: bounded trails, no matplotlib.

Telemetry carries one instant (pose, reference, newest camera observation, true pose, the
next virtual points); the trails (the path so far, the reference path, the vision points)
are accumulated here, each bounded so a view left open for hours stays small.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

import protocol

__all__ = ["TRAIL_POINTS", "TelemetryHistory"]

TRAIL_POINTS = 3000
"""Points kept per trail: 5 min at the default 10 Hz telemetry."""
VISION_POINTS = 600
"""Distinct camera observations kept (a point is added when the observation changes)."""

Sample = tuple[float, float, float, float]  # t_s, x_m, y_m, heading_rad


def _sample(t_s: float, pose: protocol.Pose) -> Sample:
    return (t_s, pose.x_m, pose.y_m, pose.heading_rad)


@dataclass
class TelemetryHistory:
    """Trails of a Telemetry stream; :meth:`add` each message as it arrives.

    Times are the daemon's ``stamp_s`` minus the first one received, so time panels start
    at 0 whatever the daemon's clock.
    """

    trail_points: int = TRAIL_POINTS
    latest: protocol.Telemetry | None = None
    count: int = 0
    t0_s: float | None = None
    estimate: collections.deque[Sample] = field(init=False)
    reference: collections.deque[Sample] = field(init=False)
    truth: collections.deque[Sample] = field(init=False)
    vision: collections.deque[Sample] = field(init=False)
    tracking: collections.deque[Sample] = field(init=False)  # t, x_e, y_e, h_e

    def __post_init__(self) -> None:
        n = self.trail_points
        self.estimate = collections.deque(maxlen=n)
        self.reference = collections.deque(maxlen=n)
        self.truth = collections.deque(maxlen=n)
        self.vision = collections.deque(maxlen=min(n, VISION_POINTS))
        self.tracking = collections.deque(maxlen=n)

    def add(self, telemetry: protocol.Telemetry) -> None:
        """Take one Telemetry: extend the trails, remember it as the latest."""
        if self.t0_s is None:
            self.t0_s = telemetry.stamp_s
        t = telemetry.stamp_s - self.t0_s
        self.latest = telemetry
        self.count += 1
        self.estimate.append(_sample(t, telemetry.pose))
        if telemetry.reference is not None:
            self.reference.append(_sample(t, telemetry.reference))
        else:  # a gap, so the reference path is not joined across a halt
            self.reference.append((t, math.nan, math.nan, math.nan))
        if telemetry.true_pose is not None:
            self.truth.append(_sample(t, telemetry.true_pose))
        vision = telemetry.vision_pose
        if vision is not None and (
            not self.vision or self.vision[-1][1:] != (vision.x_m, vision.y_m, vision.heading_rad)
        ):
            self.vision.append(_sample(t, vision))
        error = telemetry.tracking_error
        if error is not None:
            self.tracking.append((t, error.x_m, error.y_m, error.heading_rad))
        else:
            self.tracking.append((t, math.nan, math.nan, math.nan))

    def clear(self) -> None:
        """Forget the trails (the latest message stays)."""
        for trail in (self.estimate, self.reference, self.truth, self.vision, self.tracking):
            trail.clear()
