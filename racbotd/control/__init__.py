"""Control core of racbotd: the paper's Fig. 3 as pure, synchronous, deterministic code.

Public entry point: :class:`ControlStep`. Blocks are importable on their own for tests,
the simulator and offline analysis. Conventions: :mod:`racbotd.control.conventions`.
"""

from racbotd.control.adaptive import AdaptiveDynamics
from racbotd.control.conventions import LEFT, RIGHT, angle_diff, wrap_angle
from racbotd.control.encoders import AlphaBetaTracker, WheelEncoders, counter_delta
from racbotd.control.interfaces import (
    PointTarget,
    Pose,
    PoseEstimator,
    Reference,
    ReferenceSample,
    ReferenceSource,
    StepMode,
    StepOutput,
    VisionSample,
)
from racbotd.control.kinematic import KanayamaController, VelocityLimiter, kanayama_law
from racbotd.control.motor import (
    MotorCommand,
    TorqueToDuty,
    duty_to_pwm_word,
    paper_duty_percent,
)
from racbotd.control.odometry import (
    DeadReckoning,
    direct_kinematics,
    displacement,
    integrate_midpoint,
    inverse_kinematics,
)
from racbotd.control.point_stabilisation import PointStabiliser, aicardi_law, polar_coordinates
from racbotd.control.pose_error import pose_error
from racbotd.control.references import (
    ConstantTwistReference,
    FixedPointTarget,
    HaltReference,
    circular_arc,
    straight_line,
)
from racbotd.control.step import ControlStep

__all__ = [
    "LEFT",
    "RIGHT",
    "AdaptiveDynamics",
    "AlphaBetaTracker",
    "ConstantTwistReference",
    "ControlStep",
    "DeadReckoning",
    "FixedPointTarget",
    "HaltReference",
    "KanayamaController",
    "MotorCommand",
    "PointStabiliser",
    "PointTarget",
    "Pose",
    "PoseEstimator",
    "Reference",
    "ReferenceSample",
    "ReferenceSource",
    "StepMode",
    "StepOutput",
    "TorqueToDuty",
    "VelocityLimiter",
    "VisionSample",
    "WheelEncoders",
    "aicardi_law",
    "angle_diff",
    "circular_arc",
    "counter_delta",
    "direct_kinematics",
    "displacement",
    "duty_to_pwm_word",
    "integrate_midpoint",
    "inverse_kinematics",
    "kanayama_law",
    "paper_duty_percent",
    "polar_coordinates",
    "pose_error",
    "straight_line",
    "wrap_angle",
]
