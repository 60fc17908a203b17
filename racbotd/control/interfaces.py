"""Value types and the two plug-in interfaces of the control step.

- :class:`PoseEstimator` is fed the two wheel travels (left, right) every tick and, when a
  camera frame arrived, one :class:`VisionSample`; it returns the pose the controller uses.
  :class:`~racbotd.control.odometry.DeadReckoning` implements it with odometry only;
  :class:`racbotd.estimation.OdometryVisionEKF` fuses vision (see ESTIMATION.md). Per-wheel
  travels (not (dd, dh)) so that an estimator can learn per-wheel scale errors.
- :class:`ReferenceSource` is sampled at ``time_s`` and returns the active reference: a
  :class:`ReferenceSample` to track (setVelocity, setTrajectory), a :class:`PointTarget` to
  stabilise at (setPoint), or ``None`` (Halt: come to rest under the acceleration limits).

Value types are ``NamedTuple``s: immutable, cheap to build once per tick, msgpack-friendly.
"""

from __future__ import annotations

from enum import IntEnum
from typing import NamedTuple, Protocol, runtime_checkable

__all__ = [
    "ORIGIN",
    "PointTarget",
    "Pose",
    "PoseEstimator",
    "Reference",
    "ReferenceSample",
    "ReferenceSource",
    "StepMode",
    "StepOutput",
    "VisionSample",
]


class Pose(NamedTuple):
    """Planar pose in the world frame: position [m], heading CCW from +x in (-pi, pi]."""

    x_m: float
    y_m: float
    h_rad: float


ORIGIN = Pose(0.0, 0.0, 0.0)
"""The zero pose q_0 of the paper."""


class VisionSample(NamedTuple):
    """One camera pose of this robot, its capture time already mapped to the local clock.

    Built by :func:`racbotd.estimation.vision_sample` from a ``protocol.VisionFrame``; handed
    to :meth:`ControlStep.step` as ``vision=`` so that one call carries every tick input.
    """

    time_s: float  # capture (exposure) time on the local clock [s]
    x_m: float
    y_m: float
    h_rad: float


class ReferenceSample(NamedTuple):
    """Reference to track at one instant: pose q_r, twist (v_r, w_r) and its derivatives.

    ``v_mps`` must be > 0 for the tracking law's convergence proof (Kanayama prop. 1);
    a non-positive v_r is still followed but only the Lyapunov decrease is guaranteed.
    """

    x_m: float
    y_m: float
    h_rad: float
    v_mps: float
    w_radps: float
    dv_mps2: float = 0.0
    dw_radps2: float = 0.0


class PointTarget(NamedTuple):
    """setPoint target: reach (x, y), and the heading ``h_rad`` too when it is not None."""

    x_m: float
    y_m: float
    h_rad: float | None = None


Reference = ReferenceSample | PointTarget | None
"""What the step is given each tick; ``None`` means Halt."""


@runtime_checkable
class PoseEstimator(Protocol):
    """Pose estimator plugged into :class:`~racbotd.control.step.ControlStep`."""

    def reset(self, pose: Pose | None, time_s: float) -> None:
        """Restart at ``time_s``: at ``pose`` when given, else at the estimator's own start.

        ``None`` means "the caller does not know the pose": dead reckoning starts at its
        configured pose, the EKF at its configured initial pose or, without one, it waits
        for vision and reports itself not localised.
        """
        ...

    def propagate(self, d_left_m: float, d_right_m: float, time_s: float) -> Pose:
        """Apply one tick's wheel travels [m] (left, right; eq. (30)), return the estimate."""
        ...

    def correct(self, vision: VisionSample) -> Pose:
        """Fuse one camera pose (estimators without vision ignore it); return the estimate."""
        ...

    @property
    def pose(self) -> Pose:
        """The current estimate."""
        ...


@runtime_checkable
class ReferenceSource(Protocol):
    """Trajectory generator: the active reference at ``time_s``."""

    def sample(self, time_s: float) -> Reference:
        """Return the reference to use at ``time_s`` (``None``: halt)."""
        ...


class StepMode(IntEnum):
    """Which branch of the control step ran this tick (``StepOutput.mode``).

    An IntEnum: it travels in every tick record as a number. Not the command in force
    (:data:`racbotd.motion.plan.MotionMode`: one setPoint runs APPROACH, ALIGN, then
    ARRIVED here), and not what the daemon reports on the wire (``protocol.Mode``).
    """

    INIT = 0  # first call: counters latched, zero output
    HALT = 1  # no reference: decelerate to rest
    TRACK = 2  # Kanayama tracking of a ReferenceSample
    APPROACH = 3  # setPoint: polar (Aicardi) approach
    ALIGN = 4  # setPoint: in place rotation to the target heading
    ARRIVED = 5  # setPoint: at the target, holding zero velocity
    FAULT = 6  # bad time step or non-finite value: zero PWM


class StepOutput(NamedTuple):
    """Everything one tick produced: actuation first, then telemetry. Pairs are left first."""

    pwm_word_left: int
    pwm_word_right: int
    duty_left: float
    duty_right: float
    current_left_a: float
    current_right_a: float
    torque_left_nm: float
    torque_right_nm: float
    time_s: float
    dt_s: float
    mode: StepMode
    x_m: float
    y_m: float
    h_rad: float
    ref_x_m: float
    ref_y_m: float
    ref_h_rad: float
    ref_v_mps: float
    ref_w_radps: float
    x_e_m: float
    y_e_m: float
    h_e_rad: float
    v_cmd_mps: float  # kinematic law output before limits
    w_cmd_radps: float
    v_d_mps: float  # after speed/acceleration limits: what the dynamic layer tracks
    w_d_radps: float
    dv_d_mps2: float
    dw_d_radps2: float
    v_mps: float  # measured (encoder tracker)
    w_radps: float
    wheel_speed_left_mps: float
    wheel_speed_right_mps: float
    mass_kg: float
    inertia_kgm2: float
    friction_linear_n_per_mps: float
    friction_angular_nm_per_radps: float
    bias_force_n: float  # adaptive bias: unmodelled force (Coulomb, castor, cable) [N]
    bias_torque_nm: float  # adaptive bias yaw torque [N*m]
    actuator_scale: float  # common factor applied to both currents (1.0: no saturation)
    velocity_limited: bool
    saturated: bool
    adaptation_frozen: bool
    fault: bool
