"""The message schema: one frozen pydantic model per message kind, told apart by ``type``.

Field order here is wire order (the encoder writes map keys in declaration order, so the
byte-exact test vectors in PROTOCOL.md stay stable). Models are strict: a string is never
coerced into a number, ``true`` is not 1, NaN and infinities are refused. Ranges are sanity
bounds of the protocol (they catch degrees-for-radians and millimetres-for-metres mistakes);
the daemon applies its own, tighter, configured limits.

Unknown keys (PROTOCOL.md §3, §6): refused in what asks for something (commands,
StatusRequest, Hello: :class:`_Wire`), so a typo never goes unnoticed where it would change
what the robot does; ignored in what reports (VisionFrame, Status, Telemetry, Ack, Error and
the maps inside them: :class:`_Report`), so a peer built earlier still reads the report of a
newer one that added an optional field.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter

PROTOCOL_VERSION = 1
"""The version this implementation speaks; a peer announcing another one is refused."""

MAX_SEQ = 2**32 - 1
MAX_WAYPOINTS_HARD = 4096
"""Schema cap on ``SetTrajectory.waypoints``; the codec applies a lower configurable cap."""
MAX_OBSERVATIONS = 64
"""Schema cap on ``VisionFrame.observations`` (robots and ball candidates in one frame)."""
MAX_ROBOT_ID = 255
MAX_FIELD_COORD_M = 100.0
"""Bound on any position: a soccer field is about 10 m long; 100 m catches unit mistakes."""
MAX_SPEED_MPS = 10.0
"""Bound on any linear speed a command may ask for; the daemon clamps to its own limit."""
MAX_ANGLE_RAD = 2.0 * math.pi
"""Angles must lie in [-2 pi, 2 pi]: wrapped values, with room for either convention."""
MAX_TEXT_CHARS = 1024
"""Bound on free-text fields (reasons, fault names, link names)."""
MAX_LIST_ITEMS = 64
"""Bound on small lists and maps in Status/Telemetry (faults, links, virtual points)."""
MAX_COUNTERS = 256
"""Bound on Status.counters: the daemon reports ~45 today (core, loop, links, limits,
authentication, recorder); room to grow without a protocol change (and the longest map a
receiver unpacks)."""

Seq = Annotated[
    int,
    Field(ge=0, le=MAX_SEQ, description="sender's message counter, uint32, +1 per message, wraps"),
]
StampS = Annotated[float, Field(ge=0.0, description="sender's clock when the message was sent [s]")]
CoordM = Annotated[float, Field(ge=-MAX_FIELD_COORD_M, le=MAX_FIELD_COORD_M)]
AngleRad = Annotated[float, Field(ge=-MAX_ANGLE_RAD, le=MAX_ANGLE_RAD)]
SignedSpeedMps = Annotated[float, Field(ge=-MAX_SPEED_MPS, le=MAX_SPEED_MPS)]
RobotId = Annotated[int, Field(ge=0, le=MAX_ROBOT_ID)]
Text = Annotated[str, Field(max_length=MAX_TEXT_CHARS)]
NonNegativeInt = Annotated[int, Field(ge=0, le=2**63 - 1)]
Pwm16 = Annotated[int, Field(ge=-32768, le=32767)]

Role = Literal["robot", "brain", "vision", "control"]
"""Who speaks: ``robot`` is racbotd itself; ``control`` is racbotctl on the control socket."""
Mode = Literal["idle", "velocity", "trajectory", "point", "halted", "fault"]
"""What the robot is doing; ``fault`` means PWM is held at zero until a new command clears it."""
LinkState = Literal["down", "connecting", "handshake", "up"]


class _Wire(BaseModel):
    """Shared strictness of every model on the wire (nested ones included); unknown keys are
    refused (``unknown_field``): the base of commands, StatusRequest and Hello."""

    model_config = ConfigDict(strict=True, extra="forbid", frozen=True, allow_inf_nan=False)


class _Report(_Wire):
    """A message that reports (or a map inside one): as strict as :class:`_Wire`, except
    that unknown keys are ignored, so that adding an optional field keeps the version
    (PROTOCOL.md §6, versioning rule)."""

    model_config = ConfigDict(strict=True, extra="ignore", frozen=True, allow_inf_nan=False)


# --- nested value types ---------------------------------------------------------------------


class Waypoint(_Wire):
    """One target point of a trajectory, with the velocity the robot should have there."""

    x_m: CoordM
    y_m: CoordM
    vx_mps: SignedSpeedMps = Field(description="world-frame x velocity at the point [m/s]")
    vy_mps: SignedSpeedMps = Field(description="world-frame y velocity at the point [m/s]")


class Observation(_Report):
    """One robot seen by the overhead camera, in world coordinates."""

    robot_id: RobotId
    x_m: CoordM
    y_m: CoordM
    heading_rad: AngleRad
    confidence: float | None = Field(default=None, ge=0.0, le=1.0)


class Pose(_Report):
    """A planar pose in the world frame; heading counter-clockwise from +x."""

    x_m: CoordM
    y_m: CoordM
    heading_rad: AngleRad


class Point(_Report):
    """A planar point in the world frame (a virtual point of the reference)."""

    x_m: CoordM
    y_m: CoordM


class TrackingError(_Report):
    """Reference pose in the robot frame, eq. (10): x forward, y left."""

    x_m: float
    y_m: float
    heading_rad: AngleRad


class LoopStats(_Report):
    """Control-loop timing as measured by the daemon."""

    rate_hz: float = Field(ge=0.0)
    ticks: NonNegativeInt
    overruns: NonNegativeInt
    jitter_p50_us: float = Field(ge=0.0)
    jitter_p99_us: float = Field(ge=0.0)
    jitter_max_us: float = Field(ge=0.0)


# --- messages -------------------------------------------------------------------------------


class Hello(_Wire):
    """First message on every connection, from both sides."""

    type: Literal["Hello"] = "Hello"
    seq: Seq
    version: int = Field(ge=0, le=2**16 - 1, description="protocol version the sender speaks")
    role: Role
    robot_id: RobotId
    auth: bytes | None = Field(
        default=None,
        max_length=256,
        description="the sender's 16-byte connection nonce on an authenticated link "
        "(PROTOCOL.md §9); omitted otherwise",
    )


class SetVelocity(_Wire):
    """Drive along a world-frame direction at a speed (paper II.A)."""

    type: Literal["SetVelocity"] = "SetVelocity"
    seq: Seq
    stamp_s: StampS
    angle_rad: AngleRad = Field(description="direction of travel in the world frame [rad]")
    speed_mps: float = Field(ge=0.0, le=MAX_SPEED_MPS, description="speed along it [m/s]")


class SetTrajectory(_Wire):
    """Pass through target points, each with its velocity vector (paper II.A)."""

    type: Literal["SetTrajectory"] = "SetTrajectory"
    seq: Seq
    stamp_s: StampS
    waypoints: list[Waypoint] = Field(min_length=1, max_length=MAX_WAYPOINTS_HARD)


class SetPoint(_Wire):
    """Drive to a point and stop there, optionally at a heading (paper Fig. 6, setPosition)."""

    type: Literal["SetPoint"] = "SetPoint"
    seq: Seq
    stamp_s: StampS
    x_m: CoordM
    y_m: CoordM
    heading_rad: AngleRad | None = None


class Halt(_Wire):
    """Stop now and abort everything queued."""

    type: Literal["Halt"] = "Halt"
    seq: Seq
    stamp_s: StampS


class Kick(_Wire):
    """Fire the kicker."""

    type: Literal["Kick"] = "Kick"
    seq: Seq
    stamp_s: StampS
    power: float = Field(ge=0.0, le=1.0, description="fraction of full kick strength")


class VisionFrame(_Report):
    """One camera frame's observations, stamped with the vision host's capture time."""

    type: Literal["VisionFrame"] = "VisionFrame"
    seq: Seq
    frame: NonNegativeInt = Field(description="camera frame number")
    capture_time_s: float = Field(ge=0.0, description="vision host clock at exposure [s]")
    observations: list[Observation] = Field(max_length=MAX_OBSERVATIONS)


class StatusRequest(_Wire):
    """Ask the daemon for a Status."""

    type: Literal["StatusRequest"] = "StatusRequest"
    seq: Seq


class Status(_Report):
    """The daemon's state, in answer to a StatusRequest."""

    type: Literal["Status"] = "Status"
    seq: Seq
    in_reply_to: Seq
    daemon_version: Text
    uptime_s: float = Field(ge=0.0)
    mode: Mode
    localised: bool
    pose: Pose | None = None
    links: dict[Text, LinkState] = Field(max_length=MAX_LIST_ITEMS)
    loop: LoopStats | None = None
    faults: list[Text] = Field(max_length=MAX_LIST_ITEMS)
    counters: dict[Text, NonNegativeInt] = Field(max_length=MAX_COUNTERS)
    recording: Text | None = Field(
        default=None, description="the flight recorder's current file (None: not recording)"
    )


class Telemetry(_Report):
    """Periodic snapshot of what the controller believes and does."""

    type: Literal["Telemetry"] = "Telemetry"
    seq: Seq
    stamp_s: StampS
    mode: Mode
    localised: bool
    pose: Pose
    covariance: list[float] = Field(
        min_length=6,
        max_length=6,
        description="upper triangle of the 3x3 pose covariance: xx, xy, xh, yy, yh, hh [SI]",
    )
    v_mps: float
    w_radps: float
    reference: Pose | None = None
    tracking_error: TrackingError | None = None
    mass_kg: float = Field(ge=0.0, description="adaptive estimate of the robot's mass [kg]")
    inertia_kgm2: float = Field(ge=0.0, description="adaptive estimate of yaw inertia [kg m^2]")
    pwm: list[Pwm16] = Field(min_length=2, max_length=2, description="PWMVAL words, left first")
    loop: LoopStats | None = None
    faults: list[Text] = Field(max_length=MAX_LIST_ITEMS)
    links: dict[Text, LinkState] | None = Field(default=None, max_length=MAX_LIST_ITEMS)
    estimator: Text | None = Field(
        default=None, description="estimator state: fused, odometry_only, not_localised, lost"
    )
    vision_age_s: float | None = Field(
        default=None, ge=0.0, description="age of the newest fused camera frame [s]"
    )
    v_d_mps: float | None = Field(
        default=None, description="commanded linear velocity after the speed envelope [m/s]"
    )
    w_d_radps: float | None = Field(
        default=None, description="commanded angular velocity after the envelope [rad/s]"
    )
    vision_pose: Pose | None = Field(
        default=None, description="newest camera observation of this robot, world frame"
    )
    virtual_points: list[Point] | None = Field(
        default=None,
        max_length=MAX_LIST_ITEMS,
        description="the active command's next virtual points (reference positions), in order",
    )
    true_pose: Pose | None = Field(
        default=None, description="the simulated robot's true pose (sim backend only)"
    )


class Ack(_Report):
    """A command was accepted."""

    type: Literal["Ack"] = "Ack"
    seq: Seq
    in_reply_to: Seq


class Error(_Report):
    """A message was refused; ``code`` is one of the stable codes of PROTOCOL.md."""

    type: Literal["Error"] = "Error"
    seq: Seq
    in_reply_to: Seq | None = Field(
        default=None, description="seq of the refused message; absent when it was unreadable"
    )
    code: Annotated[str, Field(min_length=1, max_length=64)]
    reason: Text


Message = Annotated[
    Hello
    | SetVelocity
    | SetTrajectory
    | SetPoint
    | Halt
    | Kick
    | VisionFrame
    | StatusRequest
    | Status
    | Telemetry
    | Ack
    | Error,
    Field(discriminator="type"),
]
"""Any message of the protocol."""

Command = SetVelocity | SetTrajectory | SetPoint | Halt | Kick
"""The messages that ask the robot to do something; each is answered by an Ack or an Error."""

MESSAGE_CLASSES: dict[str, type[_Wire]] = {
    cls.model_fields["type"].default: cls
    for cls in (
        Hello,
        SetVelocity,
        SetTrajectory,
        SetPoint,
        Halt,
        Kick,
        VisionFrame,
        StatusRequest,
        Status,
        Telemetry,
        Ack,
        Error,
    )
}
"""Wire ``type`` string -> model class."""

MESSAGE_ADAPTER: TypeAdapter[Message] = TypeAdapter(Message)
"""Validates a decoded map into the right model in one call (discriminated on ``type``)."""
