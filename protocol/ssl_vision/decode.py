"""SSL-Vision datagrams to ``VisionFrame``: the sans-IO decoder and its merge of cameras.

Each datagram is one serialized ``SSL_WrapperPacket``. A packet with a detection frame
becomes one ``VisionFrame`` at once (no buffering, so no added latency) holding our team
colour's robots in metres; a geometry-only packet becomes nothing. Bad bytes or values raise
one ``ProtocolError`` subclass with a code of PROTOCOL.md §7, so the vision link drops and
counts them as it does any bad datagram; a bad packet leaves the decoder's state untouched.

SSL-Vision runs one detector per camera and the fields of view overlap, so a robot near a
seam is reported by two cameras for (nearly) the same instant. Feeding both would hand the
estimator two slightly different poses (each camera has its own calibration error) as if
they were independent. The merge (PROTOCOL.md §10) gives every robot one *owner* camera:

- the owner's observations are fed, unless not newer than the last one fed (a repeated or
  reordered datagram);
- another camera's observation of the robot is dropped while the owner still sees it, and
  takes the robot over (and is fed) when the owner has lost it (its newest frame lacks the
  robot, or its last sighting is more than ``owner_timeout_s`` older) or when it is more
  confident by more than ``switch_margin``;
- at a take-over the observation is fed only if at least ``same_instant_s`` newer than the
  last one fed, so no robot is fed twice for one instant.

Times are SSL-Vision's ``t_capture`` (one host clock for every camera); nothing here reads
a clock of its own.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from dataclasses import dataclass, replace
from typing import Any

from pydantic import ValidationError

from protocol._errors import (
    MalformedPayload,
    MissingField,
    NonFiniteNumber,
    OutOfRange,
    ProtocolError,
    TooManyItems,
)
from protocol._messages import (
    MAX_ANGLE_RAD,
    MAX_FIELD_COORD_M,
    MAX_OBSERVATIONS,
    MAX_ROBOT_ID,
    MAX_SEQ,
    Observation,
    VisionFrame,
)
from protocol.ssl_vision import TEAM_COLORS, TeamColor
from protocol.ssl_vision import ssl_vision_pb2 as pb

__all__ = ["CLOCK_JUMP_S", "COUNTER_NAMES", "MM_PER_M", "SslVisionDecoder"]

MM_PER_M = 1000.0
"""SSL-Vision positions are millimetres; VisionFrame positions are metres."""
CLOCK_JUMP_S = 1.0
"""A capture time this much older than the last one fed for a robot is no reordering but a
restarted clock (a simulator reset): the robot's merge state starts over."""

_MAX_COORD_MM = MAX_FIELD_COORD_M * MM_PER_M
_MAX_ANGLE_F32 = struct.unpack("<f", struct.pack("<f", MAX_ANGLE_RAD))[0]
"""2 pi rounded to float32 lies just above 2 pi: accepted (and clamped) as 2 pi."""
_PACKET = "SSL_WrapperPacket"
_REJECT_CODES = (
    "malformed_payload",
    "missing_field",
    "non_finite",
    "out_of_range",
    "too_many_items",
)

COUNTER_NAMES: tuple[str, ...] = (
    "packets",
    "frames",
    "observations",
    "geometry_ignored",
    "other_color",
    "no_robot_id",
    "no_orientation",
    "duplicate_in_frame",
    "overlap_dropped",
    "stale_dropped",
    "handovers",
    "released",
    "clock_jumps",
    *(f"rejected_{code}" for code in _REJECT_CODES),
)
"""Every key of :attr:`SslVisionDecoder.counters` (all present from the start):

packets (datagrams decoded), frames (VisionFrames returned), observations (fed in them),
geometry_ignored (packets whose geometry was skipped; a geometry-only one returns None),
other_color (robots of the other team, skipped), no_robot_id and no_orientation (our robots
skipped for lack of an id or a heading), duplicate_in_frame (an id twice in one camera frame:
the less confident dropped), overlap_dropped (another camera's duplicate of a robot),
stale_dropped (the owner's observation not newer than the last fed), handovers (a robot's
owner camera changed), released (an owner's frame no longer had its robot), clock_jumps,
rejected_<code> (datagrams refused, by ProtocolError code).
"""


@dataclass(frozen=True, slots=True)
class _Sighting:
    """One of our robots in one camera frame, converted and validated."""

    robot_id: int
    x_m: float
    y_m: float
    heading_rad: float
    confidence: float


@dataclass(frozen=True, slots=True)
class _Track:
    """Merge state of one robot: who owns it and what was fed last."""

    camera_id: int
    """The owner camera."""
    seen_s: float
    """The owner's newest sighting of the robot (t_capture) [s]."""
    confidence: float
    """The owner's confidence at that sighting."""
    fed_s: float
    """Capture time of the newest observation fed, from any camera [s]."""
    released: bool = False
    """The owner's newest frame did not have the robot: any camera may take it."""


class SslVisionDecoder:
    """Turns SSL-Vision datagrams into VisionFrames with our team colour's robots.

    One instance per vision link: it holds the merge state of several cameras and the
    counters. ``decode`` fits ``VisionLink(datagram_decoder=...)``. Each returned frame has
    its own ``seq`` (0, 1, ... wrapping at 2**32), ``frame`` = the camera's frame_number and
    ``capture_time_s`` = t_capture; a detection frame in which none of our robots is usable
    still gives a VisionFrame (with no observations), which keeps the vision clock fed.

    Args:
        team_color: our patterns' colour; the other team's robots are skipped.
        owner_timeout_s: the owner camera keeps a robot until its last sighting is this much
            older than another camera's (t_capture) [s]. Default: three frames at 60 Hz.
        same_instant_s: observations of a robot closer than this in capture time are one
            instant: only the first is fed [s]. Must stay below a camera's frame period
            (4 ms: cameras up to 250 Hz); above the skew of hardware-triggered cameras.
        switch_margin: confidence by which another camera must beat a robot's owner to take
            it over while the owner still sees it [-]; hysteresis against flapping.
    """

    __slots__ = (
        "_counters",
        "_other_list",
        "_our_list",
        "_seq",
        "_tracks",
        "owner_timeout_s",
        "same_instant_s",
        "switch_margin",
        "team_color",
    )

    def __init__(
        self,
        team_color: TeamColor,
        *,
        owner_timeout_s: float = 0.05,
        same_instant_s: float = 0.004,
        switch_margin: float = 0.1,
    ) -> None:
        if team_color not in TEAM_COLORS:
            raise ValueError(f"team_color must be 'yellow' or 'blue', got {team_color!r}")
        if not (math.isfinite(owner_timeout_s) and owner_timeout_s > 0.0):
            raise ValueError(f"owner_timeout_s must be > 0, got {owner_timeout_s!r}")
        if not (math.isfinite(same_instant_s) and 0.0 <= same_instant_s < owner_timeout_s):
            raise ValueError(
                f"same_instant_s must be in [0, owner_timeout_s), got {same_instant_s!r}"
            )
        if not (math.isfinite(switch_margin) and 0.0 <= switch_margin <= 1.0):
            raise ValueError(f"switch_margin must be in [0, 1], got {switch_margin!r}")
        self.team_color: TeamColor = team_color
        self.owner_timeout_s = owner_timeout_s
        self.same_instant_s = same_instant_s
        self.switch_margin = switch_margin
        self._our_list = "robots_yellow" if team_color == "yellow" else "robots_blue"
        self._other_list = "robots_blue" if team_color == "yellow" else "robots_yellow"
        self._tracks: dict[int, _Track] = {}
        self._seq = 0
        self._counters: Counter[str] = Counter(dict.fromkeys(COUNTER_NAMES, 0))

    # --- public ----------------------------------------------------------------------------

    def decode(self, datagram: bytes | bytearray | memoryview) -> VisionFrame | None:
        """One datagram -> its VisionFrame, or None for a packet with geometry only.

        Raises:
            ProtocolError: (a subclass, never fatal) the bytes are no SSL_WrapperPacket, it
                has neither detection nor geometry, a field we need is missing, or a value
                of our robots is NaN, infinite or outside the VisionFrame's ranges. Nothing
                else is raised, and a refused datagram changes no merge state.
        """
        self._counters["packets"] += 1
        try:
            return self._decode(datagram)
        except ProtocolError as exc:
            self._counters[f"rejected_{exc.code}"] += 1
            raise

    __call__ = decode

    @property
    def counters(self) -> dict[str, int]:
        """A snapshot of what was decoded, dropped and why (keys: :data:`COUNTER_NAMES`)."""
        return dict(self._counters)

    @property
    def owners(self) -> dict[int, int]:
        """robot_id -> the camera_id that owns it now (for status and tests)."""
        return {robot_id: track.camera_id for robot_id, track in self._tracks.items()}

    def reset(self) -> None:
        """Forget the merge state (after the vision source changed); counters stay."""
        self._tracks.clear()

    # --- steps -----------------------------------------------------------------------------

    def _decode(self, datagram: bytes | bytearray | memoryview) -> VisionFrame | None:
        packet = _parse(datagram)
        has_geometry = packet.HasField("geometry")
        if not packet.HasField("detection"):
            if has_geometry:
                self._counters["geometry_ignored"] += 1
                return None
            raise MalformedPayload(
                "the packet holds neither a detection frame nor geometry", message_type=_PACKET
            )
        detection = packet.detection
        for name in ("frame_number", "t_capture", "camera_id"):
            if not detection.HasField(name):
                raise MissingField(
                    f"the detection frame has no {name}",
                    message_type=_PACKET,
                    field=f"detection.{name}",
                )
        t_capture = _finite(detection.t_capture, "detection.t_capture")
        if t_capture < 0.0:
            raise OutOfRange(
                f"t_capture must be >= 0 s, got {t_capture!r}",
                message_type=_PACKET,
                field="detection.t_capture",
            )
        sightings, skipped = self._sightings(detection)
        fed, updates, events = self._merge(detection.camera_id, t_capture, sightings)
        frame = self._frame(detection.frame_number, t_capture, fed)
        # Commit only now: a refused packet leaves no trace but its counter.
        self._tracks.update(updates)
        self._counters.update(skipped)
        self._counters.update(events)
        self._counters["frames"] += 1
        self._counters["geometry_ignored"] += has_geometry
        self._counters["observations"] += len(fed)
        self._seq = (self._seq + 1) % (MAX_SEQ + 1)
        return frame

    def _sightings(self, detection: Any) -> tuple[dict[int, _Sighting], Counter[str]]:
        """Our robots of one frame, validated and converted; one per id (the most confident).

        Every robot of our colour is checked, usable or not, so a broken sender is refused
        whole rather than half read.
        """
        skipped: Counter[str] = Counter()
        best: dict[int, _Sighting] = {}
        for index, robot in enumerate(getattr(detection, self._our_list)):
            where = f"detection.{self._our_list}.{index}"
            for name in ("confidence", "x", "y"):
                if not robot.HasField(name):
                    raise MissingField(
                        f"a {self.team_color} robot has no {name}",
                        message_type=_PACKET,
                        field=f"{where}.{name}",
                    )
            confidence = _finite(robot.confidence, f"{where}.confidence")
            if not 0.0 <= confidence <= 1.0:
                raise _out_of_range(f"{where}.confidence", f"{confidence!r} is not in [0, 1]")
            x_m = _coordinate(robot.x, f"{where}.x")
            y_m = _coordinate(robot.y, f"{where}.y")
            heading: float | None = None
            if robot.HasField("orientation"):
                heading = _angle(robot.orientation, f"{where}.orientation")
            if not robot.HasField("robot_id"):
                skipped["no_robot_id"] += 1
                continue
            robot_id = robot.robot_id
            if robot_id > MAX_ROBOT_ID:
                raise _out_of_range(f"{where}.robot_id", f"{robot_id} is above {MAX_ROBOT_ID}")
            if heading is None:
                skipped["no_orientation"] += 1
                continue
            sighting = _Sighting(robot_id, x_m, y_m, heading, confidence)
            previous = best.get(robot_id)
            if previous is not None:
                skipped["duplicate_in_frame"] += 1
                if previous.confidence >= confidence:
                    continue
            best[robot_id] = sighting
        if len(best) > MAX_OBSERVATIONS:
            raise TooManyItems(
                f"{len(best)} distinct {self.team_color} robot ids in one frame, a VisionFrame "
                f"holds at most {MAX_OBSERVATIONS}",
                message_type=_PACKET,
                field=f"detection.{self._our_list}",
            )
        skipped["other_color"] += len(getattr(detection, self._other_list))
        return best, skipped

    def _merge(
        self, camera_id: int, t_capture: float, sightings: dict[int, _Sighting]
    ) -> tuple[list[_Sighting], dict[int, _Track], Counter[str]]:
        """Which sightings to feed, and the merge state after them (not yet committed)."""
        events: Counter[str] = Counter()
        fed: list[_Sighting] = []
        updates: dict[int, _Track] = {}
        for robot_id, sighting in sightings.items():
            feed, track = self._admit(
                self._tracks.get(robot_id), camera_id, t_capture, sighting.confidence, events
            )
            updates[robot_id] = track
            if feed:
                fed.append(sighting)
        for robot_id, track in self._tracks.items():
            if (
                robot_id not in sightings
                and track.camera_id == camera_id
                and not track.released
                and t_capture > track.seen_s
            ):
                updates[robot_id] = replace(track, released=True)
                events["released"] += 1
        return fed, updates, events

    def _admit(
        self,
        track: _Track | None,
        camera_id: int,
        t: float,
        confidence: float,
        events: Counter[str],
    ) -> tuple[bool, _Track]:
        """The merge rule for one sighting: feed it or not, and the robot's new state."""
        if track is None or t < track.fed_s - CLOCK_JUMP_S:
            if track is not None:
                events["clock_jumps"] += 1
            return True, _Track(camera_id, t, confidence, t)
        new_instant = t >= track.fed_s + self.same_instant_s
        if camera_id == track.camera_id:
            if new_instant:
                return True, _Track(camera_id, t, confidence, t)
            events["stale_dropped"] += 1
            if t > track.seen_s:  # newer than the owner's last, but an instant already fed
                return False, replace(track, seen_s=t, confidence=confidence, released=False)
            return False, track
        owner_lost = track.released or t - track.seen_s > self.owner_timeout_s
        if not (owner_lost or confidence > track.confidence + self.switch_margin):
            events["overlap_dropped"] += 1
            return False, track
        events["handovers"] += 1
        if new_instant:
            return True, _Track(camera_id, t, confidence, t)
        events["overlap_dropped"] += 1
        return False, _Track(camera_id, t, confidence, track.fed_s)

    def _frame(self, frame_number: int, t_capture: float, fed: list[_Sighting]) -> VisionFrame:
        """The VisionFrame itself; the schema checks again what was checked above."""
        try:
            return VisionFrame(
                seq=self._seq,
                frame=frame_number,
                capture_time_s=t_capture,
                observations=[
                    Observation(
                        robot_id=s.robot_id,
                        x_m=s.x_m,
                        y_m=s.y_m,
                        heading_rad=s.heading_rad,
                        confidence=s.confidence,
                    )
                    for s in fed
                ],
            )
        except ValidationError as exc:  # unreachable while the checks above hold the schema's
            problem = exc.errors(include_url=False)[0]
            raise OutOfRange(
                f"the VisionFrame would be invalid: {problem['msg']}",
                message_type=_PACKET,
                field=".".join(str(part) for part in problem["loc"]) or None,
            ) from None


# --- helpers -------------------------------------------------------------------------------


def _parse(datagram: bytes | bytearray | memoryview) -> Any:
    """The datagram as an SSL_WrapperPacket (required fields are checked by the caller)."""
    packet = pb.SSL_WrapperPacket()
    try:
        packet.ParseFromString(bytes(datagram))
    except Exception:  # DecodeError here; other protobuf backends raise other types
        raise MalformedPayload(
            f"{len(datagram)} bytes are not a serialized SSL_WrapperPacket", message_type=_PACKET
        ) from None
    return packet


def _finite(value: float, field: str) -> float:
    if not math.isfinite(value):
        raise NonFiniteNumber(f"{field} is {value!r}", message_type=_PACKET, field=field)
    return value


def _out_of_range(field: str, reason: str) -> OutOfRange:
    return OutOfRange(f"{field}: {reason}", message_type=_PACKET, field=field)


def _coordinate(value_mm: float, field: str) -> float:
    """A position in mm -> m, within the VisionFrame's +-100 m."""
    _finite(value_mm, field)
    if abs(value_mm) > _MAX_COORD_MM:
        raise _out_of_range(field, f"{value_mm:g} mm is beyond +-{MAX_FIELD_COORD_M:g} m")
    return value_mm / MM_PER_M


def _angle(value: float, field: str) -> float:
    """An orientation in rad, within +-2 pi (float32's nearest value to 2 pi included)."""
    _finite(value, field)
    if abs(value) > _MAX_ANGLE_F32:
        raise _out_of_range(field, f"{value!r} rad is beyond +-2 pi")
    return max(-MAX_ANGLE_RAD, min(MAX_ANGLE_RAD, value))
