"""Observations to SSL-Vision datagrams: the inverse of the decoder, for the fake vision service.

The service knows poses in metres; SSL-Vision sends millimetres as float32, one packet per
camera frame with each team in its own list. What a real detector adds and no simulation
has (image positions, pattern height, blob area) is left at zero or unset.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from protocol._messages import Observation
from protocol.ssl_vision import TEAM_COLORS, TeamColor
from protocol.ssl_vision import ssl_vision_pb2 as pb

__all__ = ["ObservationLike", "encode_detection", "encode_geometry"]

ObservationLike = Observation | tuple[int, float, float, float | None, float | None]
"""A robot to report: a ``protocol.Observation``, or ``(robot_id, x_m, y_m, heading_rad,
confidence)`` where a None heading leaves the orientation out (the decoder skips such a
robot) and a None confidence is sent as 1.0."""

_MM_PER_M = 1000.0
_UINT32_MAX = 2**32 - 1
_FLOAT32_MAX = 3.4028234663852886e38


def encode_detection(
    observations: Iterable[ObservationLike],
    *,
    team_color: TeamColor,
    camera_id: int,
    frame_number: int,
    t_capture: float,
    t_sent: float | None = None,
    other_team: Iterable[ObservationLike] = (),
) -> bytes:
    """One camera frame as a serialized ``SSL_WrapperPacket`` (what one datagram carries).

    Args:
        observations: our team's robots, in the world frame [m, rad].
        team_color: the colour list they go in; ``other_team`` goes in the other one.
        camera_id: which camera took the frame.
        frame_number: that camera's frame counter (uint32).
        t_capture: the vision host's clock at exposure [s] (the decoder's capture_time_s).
        t_sent: the vision host's clock when the packet leaves [s]; default ``t_capture``.
        other_team: robots of the other colour, e.g. opponents a test wants ignored.

    Raises:
        ValueError: an unknown colour, a non-finite number, or an id or counter outside
            uint32. Ranges the decoder enforces (+-100 m, ids up to 255) are not checked
            here, so a test can send what a broken vision host would.
    """
    if team_color not in TEAM_COLORS:
        raise ValueError(f"team_color must be 'yellow' or 'blue', got {team_color!r}")
    packet = pb.SSL_WrapperPacket()
    detection = packet.detection
    detection.camera_id = _uint32(camera_id, "camera_id")
    detection.frame_number = _uint32(frame_number, "frame_number")
    detection.t_capture = _finite(t_capture, "t_capture")
    detection.t_sent = _finite(t_capture if t_sent is None else t_sent, "t_sent")
    ours, theirs = (
        (detection.robots_yellow, detection.robots_blue)
        if team_color == "yellow"
        else (detection.robots_blue, detection.robots_yellow)
    )
    for robots, entries in ((ours, observations), (theirs, other_team)):
        for entry in entries:
            _fill_robot(robots.add(), entry)
    return packet.SerializeToString()


def encode_geometry(
    *,
    field_length_mm: int = 9000,
    field_width_mm: int = 6000,
    goal_width_mm: int = 1000,
    goal_depth_mm: int = 180,
    boundary_width_mm: int = 300,
) -> bytes:
    """A serialized ``SSL_WrapperPacket`` with field geometry only (defaults: division B).

    SSL-Vision sends such packets every so often; the decoder counts and skips them, and a
    fake service may send them to exercise that path.
    """
    packet = pb.SSL_WrapperPacket()
    size = packet.geometry.field
    size.field_length = field_length_mm
    size.field_width = field_width_mm
    size.goal_width = goal_width_mm
    size.goal_depth = goal_depth_mm
    size.boundary_width = boundary_width_mm
    return packet.SerializeToString()


def _fill_robot(robot: Any, entry: ObservationLike) -> None:
    """Write one observation into an ``SSL_DetectionRobot`` (metres -> millimetres)."""
    if isinstance(entry, Observation):
        robot_id, x_m, y_m = entry.robot_id, entry.x_m, entry.y_m
        heading, confidence = entry.heading_rad, entry.confidence
    else:
        robot_id, x_m, y_m, heading, confidence = entry
    robot.robot_id = _uint32(robot_id, "robot_id")
    robot.x = _float32(x_m * _MM_PER_M, "x")
    robot.y = _float32(y_m * _MM_PER_M, "y")
    robot.confidence = _float32(1.0 if confidence is None else confidence, "confidence")
    if heading is not None:
        robot.orientation = _float32(heading, "heading")
    robot.pixel_x = 0.0
    robot.pixel_y = 0.0


def _uint32(value: int, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= _UINT32_MAX:
        raise ValueError(f"{name} must be an int in 0 .. 2**32-1, got {value!r}")
    return value


def _finite(value: float, name: str) -> float:
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return float(value)


def _float32(value: float, name: str) -> float:
    if not (math.isfinite(value) and abs(value) <= _FLOAT32_MAX):
        raise ValueError(f"{name} must be finite and fit a float32, got {value!r}")
    return float(value)
