"""Commands into motion (paper II.A): the pure core the daemon calls on each command.

- :class:`MotionPlanner`: SetVelocity / SetTrajectory / SetPoint / Halt -> a compiled
  :class:`~racbotd.motion.plan.Plan` that the control loop samples every tick.
- :class:`Kicker`: Kick -> a pulse on the kicker output, with a recharge lock-out.
- :class:`Accepted` / :class:`Refused` and the stable refusal codes :data:`REFUSAL_CODES`.

Rules, decisions and measured figures: MOTION.md. The names are imported on first use, so
the control loop's process can import :mod:`racbotd.motion.plan` without the planner (and
the protocol and pydantic behind it).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from racbotd.motion.hermite import HermiteSegment, PlanLimits, check_segment, choose_duration
    from racbotd.motion.kicker import Kicker, KickPulse
    from racbotd.motion.plan import MotionMode, Plan
    from racbotd.motion.planner import MotionPlanner, PlanJob
    from racbotd.motion.results import REFUSAL_CODES, Accepted, Refused

_HOME = {
    "HermiteSegment": "hermite",
    "PlanLimits": "hermite",
    "check_segment": "hermite",
    "choose_duration": "hermite",
    "Kicker": "kicker",
    "KickPulse": "kicker",
    "MotionMode": "plan",
    "Plan": "plan",
    "MotionPlanner": "planner",
    "PlanJob": "planner",
    "REFUSAL_CODES": "results",
    "Accepted": "results",
    "Refused": "results",
}

__all__ = [
    "REFUSAL_CODES",
    "Accepted",
    "HermiteSegment",
    "KickPulse",
    "Kicker",
    "MotionMode",
    "MotionPlanner",
    "Plan",
    "PlanJob",
    "PlanLimits",
    "Refused",
    "check_segment",
    "choose_duration",
]


def __getattr__(name: str) -> object:
    home = _HOME.get(name)
    if home is None:
        raise AttributeError(f"module 'racbotd.motion' has no attribute {name!r}")
    return getattr(importlib.import_module(f"racbotd.motion.{home}"), name)
