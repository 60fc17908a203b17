"""From a ``protocol.VisionFrame`` to this robot's :class:`VisionSample` (the daemon's one call)."""

from __future__ import annotations

from protocol import Observation, VisionFrame
from racbotd.control.interfaces import VisionSample
from racbotd.estimation.clock import VisionClock

__all__ = ["select_observation", "vision_sample"]


def select_observation(
    frame: VisionFrame, robot_id: int, min_confidence: float = 0.0
) -> Observation | None:
    """This robot's observation in ``frame``: the most confident one, None when absent.

    An observation without a confidence counts as 1.0; ones below ``min_confidence`` are
    ignored. Ties keep the first in the frame (deterministic).
    """
    best: Observation | None = None
    best_c = -1.0
    for obs in frame.observations:
        if obs.robot_id != robot_id:
            continue
        c = 1.0 if obs.confidence is None else obs.confidence
        if c >= min_confidence and c > best_c:
            best, best_c = obs, c
    return best


def vision_sample(
    frame: VisionFrame,
    robot_id: int,
    clock: VisionClock,
    receive_time_s: float,
    min_confidence: float = 0.0,
) -> VisionSample | None:
    """Pick this robot's observation and map its capture time to the local clock.

    The frame feeds the clock estimate even when it holds no observation of this robot.
    None: no usable observation, or the clock offset is not known yet.
    """
    t_local = clock.map(frame.capture_time_s, receive_time_s)
    obs = select_observation(frame, robot_id, min_confidence)
    if obs is None or t_local is None:
        return None
    return VisionSample(t_local, obs.x_m, obs.y_m, obs.heading_rad)
