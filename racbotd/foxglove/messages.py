"""racbotd's Foxglove channels and the pure functions that fill them (no I/O, no clock).

One table of channels serves the MCAP export (:mod:`racbotd.foxglove.export`), the daemon's
live view (:mod:`racbotd.foxglove.live`) and the team program's. ``P`` is the topic prefix
(``/racbot``, or ``/robot<id>`` for a team); frame ids are the prefix without its slash.

==================  =====================  ==============================================
topic               type                   what, when
==================  =====================  ==============================================
/field              foxglove.SceneUpdate   the field's lines (every FIELD_PERIOD_S)
P/tick              racbotd.Tick           a control tick's inputs and outputs (export:
                                           every tick; live: the newest, per Telemetry)
P/telemetry         racbotd.Telemetry      the Telemetry snapshot flattened: pose,
                                           covariance, reference, tracking error, m, I ...
P/odometry          foxglove.Odometry      the estimate with its covariance (x, y, yaw)
P/pose              foxglove.PoseInFrame   the estimate
P/tf                foxglove.FrameTransform  field -> P/base_link (the estimate)
P/scene             foxglove.SceneUpdate   robot, 95 % covariance ellipse, reference pose,
                                           virtual points and the path through them
P/true_pose         foxglove.PoseInFrame   the simulated robot's true pose
P/vision_pose       foxglove.PoseInFrame   the camera's observation of this robot
P/camera            racbotd.CameraFrame    a camera frame as received (export only)
P/command           racbotd.Command        a command and the daemon's answer (export only)
P/event             racbotd.Event          a control-loop event (export only)
P/log               foxglove.Log           events and refused commands as text lines
==================  =====================  ==============================================

Times: every message's log time and ``timestamp`` are the daemon's clock (CLOCK_MONOTONIC)
plus ``clock_offset_s``: a wall-clock time, so that Foxglove shows dates. The exact daemon
times are in the racbotd messages' own fields (``time_s``, ``stamp_s``, ``receive_s``).
A Telemetry field the snapshot leaves out (no reference when idle, no vision yet) is NaN.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.CylinderPrimitive_pb2 import CylinderPrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Odometry_pb2 import Odometry
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.duration_pb2 import Duration
from google.protobuf.timestamp_pb2 import Timestamp

import protocol
from racbotd import field_geometry as fg
from racbotd.ctl.format import pose_std
from racbotd.foxglove import schemas
from racbotd.viz.series import covariance_ellipse

__all__ = [
    "FIELD_FRAME",
    "FIELD_PERIOD_S",
    "FIELD_TOPIC",
    "ChannelSpec",
    "Channels",
    "Out",
    "camera_message",
    "channel_specs",
    "command_message",
    "event_messages",
    "field_message",
    "pose_in_frame",
    "telemetry_messages",
    "tick_message",
    "time_ns",
]

FIELD_FRAME = "field"
"""The world frame: the field's centre, +x along its length (the daemon's poses)."""
FIELD_TOPIC = "/field"
FIELD_PERIOD_S = 5.0
"""/field is sent again this often [s] (export: of robot time; live: also when a viewer
subscribes): a viewer that seeks or resets its 3D panel gets the lines back."""
_ROBOT_HEIGHT_M = 0.15
"""Height of the robot's box in the 3D view [m] (SSL robots are at most 0.15 m tall)."""
_TICK_NAMES = schemas.tick_field_names()


class Out(NamedTuple):
    """One message to log: its topic, log time [ns] and protobuf message."""

    topic: str
    log_time_ns: int
    message: Any


class ChannelSpec(NamedTuple):
    """A channel: topic, its protobuf type (schema name = the type's full name)."""

    topic: str
    message_class: Any

    @property
    def schema_name(self) -> str:
        """The schema's name: the protobuf type's full name (``foxglove.PoseInFrame``)."""
        return str(self.message_class.DESCRIPTOR.full_name)


class Channels(NamedTuple):
    """The topics of one robot (prefix ``P``) and its frame ids."""

    prefix: str

    def topic(self, name: str) -> str:
        """``P/name``."""
        return f"{self.prefix}/{name}"

    @property
    def base_frame(self) -> str:
        """The robot's frame (the estimate): ``racbot/base_link`` for prefix ``/racbot``."""
        return f"{self.prefix.lstrip('/')}/base_link"


_TYPES: dict[str, Any] = {
    "tick": schemas.Tick,
    "telemetry": schemas.Telemetry,
    "odometry": Odometry,
    "pose": PoseInFrame,
    "tf": FrameTransform,
    "scene": SceneUpdate,
    "true_pose": PoseInFrame,
    "vision_pose": PoseInFrame,
    "camera": schemas.CameraFrame,
    "command": schemas.Command,
    "event": schemas.Event,
    "log": Log,
}


def channel_specs(prefix: str) -> list[ChannelSpec]:
    """Every channel of one robot with prefix ``prefix``, /field first."""
    channels = Channels(prefix)
    return [
        ChannelSpec(FIELD_TOPIC, SceneUpdate),
        *(ChannelSpec(channels.topic(name), cls) for name, cls in _TYPES.items()),
    ]


# --- helpers ------------------------------------------------------------------------------------
def time_ns(time_s: float, clock_offset_s: float) -> int:
    """A daemon time [s] as a log time: Unix nanoseconds (never negative)."""
    return max(round((time_s + clock_offset_s) * 1e9), 0)


def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def _yaw(h_rad: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(h_rad / 2.0), w=math.cos(h_rad / 2.0))


def _pose(x_m: float, y_m: float, h_rad: float, z_m: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x_m, y=y_m, z=z_m), orientation=_yaw(h_rad))


def _color(hex_rgb: str, alpha: float = 1.0) -> Color:
    r, g, b = (int(hex_rgb[i : i + 2], 16) / 255.0 for i in (1, 3, 5))
    return Color(r=r, g=g, b=b, a=alpha)


def _nan(value: float | None) -> float:
    return math.nan if value is None else float(value)


def pose_in_frame(ns: int, x_m: float, y_m: float, h_rad: float) -> PoseInFrame:
    """A pose in the field frame at log time ``ns``."""
    return PoseInFrame(timestamp=_stamp(ns), frame_id=FIELD_FRAME, pose=_pose(x_m, y_m, h_rad))


# --- the field ----------------------------------------------------------------------------------
def field_message(time_s: float, clock_offset_s: float) -> Out:
    """/field: the field's lines and carpet (SSL Division B, :mod:`racbotd.field_geometry`)."""
    ns = time_ns(time_s, clock_offset_s)
    white = _color("#ffffff")
    half_l, half_w = fg.FIELD_LENGTH_M / 2.0, fg.FIELD_WIDTH_M / 2.0
    lines: list[LinePrimitive] = []

    def loop(points: list[tuple[float, float]], closed: bool = True) -> None:
        lines.append(
            LinePrimitive(
                type=LinePrimitive.LINE_LOOP if closed else LinePrimitive.LINE_STRIP,
                pose=_pose(0.0, 0.0, 0.0),
                thickness=0.02,
                points=[Point3(x=x, y=y, z=0.001) for x, y in points],
                color=white,
            )
        )

    loop([(-half_l, -half_w), (half_l, -half_w), (half_l, half_w), (-half_l, half_w)])
    loop([(0.0, -half_w), (0.0, half_w)], closed=False)
    r = fg.CENTER_CIRCLE_RADIUS_M
    loop([(r * math.cos(k * math.tau / 48), r * math.sin(k * math.tau / 48)) for k in range(48)])
    for side in (-1.0, 1.0):
        x_line, d, w = side * half_l, side * fg.DEFENSE_DEPTH_M, fg.DEFENSE_WIDTH_M / 2.0
        loop([(x_line, -w), (x_line - d, -w), (x_line - d, w), (x_line, w)], closed=False)
        g, depth = fg.GOAL_WIDTH_M / 2.0, side * fg.GOAL_DEPTH_M
        loop([(x_line, -g), (x_line + depth, -g), (x_line + depth, g), (x_line, g)], closed=False)
    carpet = CubePrimitive(
        pose=_pose(0.0, 0.0, 0.0, -0.006),
        size=Vector3(
            x=fg.FIELD_LENGTH_M + 2 * fg.FIELD_BOUNDARY_M,
            y=fg.FIELD_WIDTH_M + 2 * fg.FIELD_BOUNDARY_M,
            z=0.01,
        ),
        color=_color("#3a7d44"),
    )
    entity = SceneEntity(
        timestamp=_stamp(ns), frame_id=FIELD_FRAME, id="field", lines=lines, cubes=[carpet]
    )
    return Out(FIELD_TOPIC, ns, SceneUpdate(entities=[entity]))


# --- from the recording's records -------------------------------------------------------------
def tick_message(channels: Channels, fields: Sequence[Any], clock_offset_s: float) -> Out:
    """P/tick from a tick record's fields: its timing, inputs and output in record order
    (a ``T`` record after its kind, or ``(*record.timing, *record.inputs, *record.output)``)."""
    values = [fields[i] for i in schemas.TICK_POSITIONS]
    tick = schemas.Tick(**dict(zip(_TICK_NAMES, values, strict=True)))
    return Out(channels.topic("tick"), time_ns(tick.time_s, clock_offset_s), tick)


def command_message(
    channels: Channels,
    time_s: float,
    source: str,
    message: dict[str, Any],
    result: str,
    code: str | None,
    clock_offset_s: float,
) -> list[Out]:
    """P/command for a command and its answer (and a P/log line when it was refused)."""
    ns = time_ns(time_s, clock_offset_s)
    kind = str(message.get("type", "?"))
    seq = message.get("seq")
    record = schemas.Command(
        time_s=time_s,
        source=source,
        type=kind,
        seq=seq if isinstance(seq, int) else -1,
        result=result,
        code=code or "",
        message_json=json.dumps(message, sort_keys=True, default=repr),
    )
    out = [Out(channels.topic("command"), ns, record)]
    if result != "ack":
        text = f"{kind} seq {seq} from {source} refused: {code}"
        out.append(_log(channels, ns, Log.WARNING, "command", text))
    return out


def camera_message(
    channels: Channels,
    receive_s: float,
    frame: dict[str, Any],
    pose: tuple[float, float, float] | None,
    clock_offset_s: float,
) -> list[Out]:
    """P/camera for a camera frame (and P/vision_pose when it saw this robot)."""
    ns = time_ns(receive_s, clock_offset_s)
    x, y, h = pose if pose is not None else (math.nan, math.nan, math.nan)
    record = schemas.CameraFrame(
        receive_s=receive_s,
        capture_s=_nan(frame.get("capture_time_s")),
        seq=int(frame.get("seq", -1)),
        frame=int(frame.get("frame", -1)),
        observations=len(frame.get("observations", ())),
        observed=pose is not None,
        x_m=x,
        y_m=y,
        heading_rad=h,
    )
    out = [Out(channels.topic("camera"), ns, record)]
    if pose is not None:
        out.append(Out(channels.topic("vision_pose"), ns, pose_in_frame(ns, x, y, h)))
    return out


def event_messages(channels: Channels, event: list[Any], clock_offset_s: float) -> list[Out]:
    """P/event and a P/log line for a control-loop event ``[name, time_s, ...]``."""
    name, time_s = str(event[0]), float(event[1])
    ns = time_ns(time_s, clock_offset_s)
    fields = json.dumps(event[2:], default=repr)
    level = Log.ERROR if name in ("fault", "card_dead") else Log.INFO
    record = schemas.Event(time_s=time_s, name=name, fields_json=fields)
    return [
        Out(channels.topic("event"), ns, record),
        _log(channels, ns, level, name, f"{name} {fields}"),
    ]


def _log(channels: Channels, ns: int, level: int, name: str, text: str) -> Out:
    message = Log(timestamp=_stamp(ns), level=level, message=text, name=name)
    return Out(channels.topic("log"), ns, message)


# --- from a Telemetry snapshot ------------------------------------------------------------------
def telemetry_messages(
    channels: Channels,
    tel: protocol.Telemetry,
    clock_offset_s: float,
    observations: bool = True,
) -> list[Out]:
    """P/telemetry, P/odometry, P/pose, P/tf, P/scene from one Telemetry snapshot; with
    ``observations`` also P/true_pose and P/vision_pose from the snapshot (the export writes
    those from the recorded camera frames and true poses instead, every one)."""
    ns = time_ns(tel.stamp_s, clock_offset_s)
    stamp = _stamp(ns)
    pose = tel.pose
    x, y, h = pose.x_m, pose.y_m, pose.heading_rad
    cov = tel.covariance
    out = [
        Out(channels.topic("telemetry"), ns, _flat_telemetry(tel)),
        Out(channels.topic("odometry"), ns, _odometry(channels, stamp, tel)),
        Out(channels.topic("pose"), ns, pose_in_frame(ns, x, y, h)),
        Out(
            channels.topic("tf"),
            ns,
            FrameTransform(
                timestamp=stamp,
                parent_frame_id=FIELD_FRAME,
                child_frame_id=channels.base_frame,
                translation=Vector3(x=x, y=y, z=0.0),
                rotation=_yaw(h),
            ),
        ),
        Out(channels.topic("scene"), ns, _scene(channels, stamp, tel, x, y, cov)),
    ]
    if observations:
        for name, seen in (("true_pose", tel.true_pose), ("vision_pose", tel.vision_pose)):
            if seen is not None:
                message = pose_in_frame(ns, seen.x_m, seen.y_m, seen.heading_rad)
                out.append(Out(channels.topic(name), ns, message))
    return out


def _flat_telemetry(tel: protocol.Telemetry) -> Any:
    xx, xy, xh, yy, yh, hh = tel.covariance
    std_x, std_y, std_h = pose_std(tel.covariance)
    ref, err, loop = tel.reference, tel.tracking_error, tel.loop
    return schemas.Telemetry(
        stamp_s=tel.stamp_s,
        mode=tel.mode,
        localised=tel.localised,
        x_m=tel.pose.x_m,
        y_m=tel.pose.y_m,
        heading_rad=tel.pose.heading_rad,
        std_x_m=std_x,
        std_y_m=std_y,
        std_heading_rad=std_h,
        cov_xx=xx,
        cov_xy=xy,
        cov_xh=xh,
        cov_yy=yy,
        cov_yh=yh,
        cov_hh=hh,
        v_mps=tel.v_mps,
        w_radps=tel.w_radps,
        v_d_mps=_nan(tel.v_d_mps),
        w_d_radps=_nan(tel.w_d_radps),
        ref_x_m=math.nan if ref is None else ref.x_m,
        ref_y_m=math.nan if ref is None else ref.y_m,
        ref_heading_rad=math.nan if ref is None else ref.heading_rad,
        x_e_m=math.nan if err is None else err.x_m,
        y_e_m=math.nan if err is None else err.y_m,
        h_e_rad=math.nan if err is None else err.heading_rad,
        mass_kg=tel.mass_kg,
        inertia_kgm2=tel.inertia_kgm2,
        pwm_left=tel.pwm[0],
        pwm_right=tel.pwm[1],
        estimator=tel.estimator or "",
        vision_age_s=_nan(tel.vision_age_s),
        faults=", ".join(tel.faults),
        virtual_points=len(tel.virtual_points or ()),
        loop_ticks=-1 if loop is None else loop.ticks,
        loop_overruns=-1 if loop is None else loop.overruns,
        jitter_p50_us=math.nan if loop is None else loop.jitter_p50_us,
        jitter_p99_us=math.nan if loop is None else loop.jitter_p99_us,
        jitter_max_us=math.nan if loop is None else loop.jitter_max_us,
    )


def _odometry(channels: Channels, stamp: Timestamp, tel: protocol.Telemetry) -> Odometry:
    """The estimate as foxglove.Odometry: pose, body-frame twist, 6x6 row-major covariance
    over (x, y, z, roll, pitch, yaw) with the planar 3x3 in x, y, yaw (z, roll, pitch 0)."""
    xx, xy, xh, yy, yh, hh = tel.covariance
    full = [0.0] * 36
    for (i, j), value in {
        (0, 0): xx,
        (0, 1): xy,
        (0, 5): xh,
        (1, 1): yy,
        (1, 5): yh,
        (5, 5): hh,
    }.items():
        full[6 * i + j] = full[6 * j + i] = value
    pose = tel.pose
    return Odometry(
        timestamp=stamp,
        frame_id=FIELD_FRAME,
        body_frame_id=channels.base_frame,
        pose=_pose(pose.x_m, pose.y_m, pose.heading_rad),
        linear_velocity=Vector3(x=tel.v_mps, y=0.0, z=0.0),
        angular_velocity=Vector3(x=0.0, y=0.0, z=tel.w_radps),
        pose_covariance=full,
    )


def _scene(
    channels: Channels,
    stamp: Timestamp,
    tel: protocol.Telemetry,
    x: float,
    y: float,
    cov: list[float],
) -> SceneUpdate:
    """The robot (box and nose in its own frame), its 95 % ellipse, the reference pose and
    the virtual points with the path through them, in the field frame."""
    lifetime = Duration(seconds=1)  # gone a second after the stream stops
    size = fg.ROBOT_SIZE_M
    robot = SceneEntity(
        timestamp=stamp,
        frame_id=channels.base_frame,
        id="robot",
        frame_locked=True,
        lifetime=lifetime,
        cubes=[
            CubePrimitive(
                pose=_pose(0.0, 0.0, 0.0, _ROBOT_HEIGHT_M / 2.0),
                size=Vector3(x=size, y=size * 0.8, z=_ROBOT_HEIGHT_M),
                color=_color("#f2c12e"),
            ),
            CubePrimitive(
                pose=_pose(size / 2.0, 0.0, 0.0, _ROBOT_HEIGHT_M),
                size=Vector3(x=0.04, y=0.04, z=0.02),
                color=_color("#d62728"),
            ),
        ],
    )
    major, minor, angle_deg = covariance_ellipse(cov[0], cov[1], cov[3])  # 95 %
    angle = math.radians(angle_deg)
    ellipse = SceneEntity(
        timestamp=stamp,
        frame_id=FIELD_FRAME,
        id="covariance",
        lifetime=lifetime,
        cylinders=[
            CylinderPrimitive(
                pose=_pose(x, y, angle, 0.002),
                size=Vector3(x=max(major, 1e-4), y=max(minor, 1e-4), z=0.002),
                bottom_scale=1.0,
                top_scale=1.0,
                color=_color("#f2c12e", 0.35),
            )
        ],
    )
    entities = [robot, ellipse]
    ref = tel.reference
    if ref is not None:
        entities.append(
            SceneEntity(
                timestamp=stamp,
                frame_id=FIELD_FRAME,
                id="reference",
                lifetime=lifetime,
                spheres=[
                    SpherePrimitive(
                        pose=_pose(ref.x_m, ref.y_m, ref.heading_rad, 0.02),
                        size=Vector3(x=0.04, y=0.04, z=0.04),
                        color=_color("#1f77b4"),
                    )
                ],
            )
        )
    points = tel.virtual_points or []
    if points:
        cyan = _color("#17becf")
        entities.append(
            SceneEntity(
                timestamp=stamp,
                frame_id=FIELD_FRAME,
                id="virtual_points",
                lifetime=lifetime,
                spheres=[
                    SpherePrimitive(
                        pose=_pose(p.x_m, p.y_m, 0.0, 0.01),
                        size=Vector3(x=0.025, y=0.025, z=0.025),
                        color=cyan,
                    )
                    for p in points
                ],
                lines=[
                    LinePrimitive(
                        type=LinePrimitive.LINE_STRIP,
                        pose=_pose(0.0, 0.0, 0.0),
                        thickness=0.01,
                        points=[Point3(x=p.x_m, y=p.y_m, z=0.01) for p in points],
                        color=cyan,
                    )
                ]
                if len(points) > 1
                else [],
            )
        )
    deleted = {"reference", "virtual_points"} - {e.id for e in entities}
    update = SceneUpdate(entities=entities)
    for entity_id in sorted(deleted):
        update.deletions.add(timestamp=stamp, type=SceneEntityDeletion.MATCHING_ID, id=entity_id)
    return update
