"""State estimation of racbotd: odometry + vision EKF with latency compensation.

Public entry points: :class:`OdometryVisionEKF` (a :class:`racbotd.control.PoseEstimator`),
:class:`VisionClock` (vision host clock -> local clock), :func:`vision_sample` (this robot's
observation of a ``protocol.VisionFrame`` as a :class:`VisionSample`). Design, equations and
bounds: ESTIMATION.md. Pure, synchronous, deterministic: time is always an argument.
"""

from racbotd.control.interfaces import VisionSample
from racbotd.estimation.clock import VisionClock
from racbotd.estimation.ekf import EstimatorStatus, OdometryVisionEKF
from racbotd.estimation.gating import RelocationDetector, chi_square_threshold
from racbotd.estimation.vision import select_observation, vision_sample

__all__ = [
    "EstimatorStatus",
    "OdometryVisionEKF",
    "RelocationDetector",
    "VisionClock",
    "VisionSample",
    "chi_square_threshold",
    "select_observation",
    "vision_sample",
]
