"""Commands into motion (paper II.A): the pure core the daemon calls on each command.

- :class:`MotionPlanner`: SetVelocity / SetTrajectory / SetPoint / Halt -> the reference the
  control step tracks (a :class:`~racbotd.control.ReferenceSource`).
- :class:`Kicker`: Kick -> a pulse on the kicker output, with a recharge lock-out.
- :class:`Accepted` / :class:`Refused` and the stable refusal codes :data:`REFUSAL_CODES`.

Rules, decisions and measured figures: MOTION.md.
"""

from racbotd.motion.hermite import HermiteSegment, PlanLimits, check_segment, choose_duration
from racbotd.motion.kicker import Kicker, KickPulse
from racbotd.motion.planner import MotionMode, MotionPlanner
from racbotd.motion.results import REFUSAL_CODES, Accepted, Refused

__all__ = [
    "REFUSAL_CODES",
    "Accepted",
    "HermiteSegment",
    "KickPulse",
    "Kicker",
    "MotionMode",
    "MotionPlanner",
    "PlanLimits",
    "Refused",
    "check_segment",
    "choose_duration",
]
