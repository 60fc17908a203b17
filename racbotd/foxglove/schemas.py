"""The protobuf types of racbotd's own Foxglove channels, built at import from field lists.

Foxglove's own types (``foxglove.FrameTransform``, ``foxglove.PoseInFrame``,
``foxglove.SceneUpdate``, ``foxglove.Odometry``, ``foxglove.Log``) come from
``foxglove-schemas-protobuf``. The scalars that have no Foxglove type (a control tick's
inputs and outputs, a Telemetry snapshot, a command and its answer, a camera frame, a
control-loop event) get flat messages of package ``racbotd``, described here as a
``FileDescriptorProto`` so that a tick's message follows the recording's field list
(:data:`racbotd.flight.format.TICK_INPUT_FIELDS` and ``TICK_FIELDS``) with nothing to keep
in step by hand. Floats are ``double`` (a recording's float64, NaN included, survives bit
for bit), integers ``int64``, flags ``bool``.

Every channel's schema is the ``FileDescriptorSet`` of its type with its dependencies
(:func:`schema_data`): what MCAP readers and Foxglove decode the messages with, without
racbotd installed.
"""

from __future__ import annotations

from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap_protobuf.schema import build_file_descriptor_set

from racbotd.flight.format import TICK_FIELDS, TICK_INPUT_FIELDS, field_dtype

__all__ = [
    "TICK_POSITIONS",
    "CameraFrame",
    "Command",
    "Event",
    "Telemetry",
    "Tick",
    "schema_data",
    "tick_field_names",
]

_F = descriptor_pb2.FieldDescriptorProto
_DOUBLE, _INT, _BOOL, _STRING = _F.TYPE_DOUBLE, _F.TYPE_INT64, _F.TYPE_BOOL, _F.TYPE_STRING


def _tick_fields() -> tuple[tuple[str, ...], tuple[int, ...]]:
    names: list[str] = []
    positions: list[int] = []
    for position, name in enumerate((*TICK_INPUT_FIELDS, *TICK_FIELDS)):
        if name not in names:
            names.append(name)
            positions.append(position)
    return tuple(names), tuple(positions)


_TICK_NAMES, TICK_POSITIONS = _tick_fields()
"""Where each tick message field is in a tick record's fields (timing, inputs, output: a
``T`` record after its kind)."""


def tick_field_names() -> tuple[str, ...]:
    """A tick message's fields: the recording's tick inputs, then its outputs, ``time_s``
    once (the inputs' and the step output's are the same value)."""
    return _TICK_NAMES


def _tick_type(name: str) -> int:
    kind = field_dtype(name).__name__
    return {"int64": _INT, "bool": _BOOL}.get(kind, _DOUBLE)


_MESSAGES: dict[str, list[tuple[str, int]]] = {
    "Tick": [(name, _tick_type(name)) for name in tick_field_names()],
    "Telemetry": [
        ("stamp_s", _DOUBLE),
        ("mode", _STRING),
        ("localised", _BOOL),
        ("x_m", _DOUBLE),
        ("y_m", _DOUBLE),
        ("heading_rad", _DOUBLE),
        ("std_x_m", _DOUBLE),
        ("std_y_m", _DOUBLE),
        ("std_heading_rad", _DOUBLE),
        ("cov_xx", _DOUBLE),
        ("cov_xy", _DOUBLE),
        ("cov_xh", _DOUBLE),
        ("cov_yy", _DOUBLE),
        ("cov_yh", _DOUBLE),
        ("cov_hh", _DOUBLE),
        ("v_mps", _DOUBLE),
        ("w_radps", _DOUBLE),
        ("v_d_mps", _DOUBLE),
        ("w_d_radps", _DOUBLE),
        ("ref_x_m", _DOUBLE),
        ("ref_y_m", _DOUBLE),
        ("ref_heading_rad", _DOUBLE),
        ("x_e_m", _DOUBLE),
        ("y_e_m", _DOUBLE),
        ("h_e_rad", _DOUBLE),
        ("mass_kg", _DOUBLE),
        ("inertia_kgm2", _DOUBLE),
        ("pwm_left", _INT),
        ("pwm_right", _INT),
        ("estimator", _STRING),
        ("vision_age_s", _DOUBLE),
        ("faults", _STRING),
        ("virtual_points", _INT),
        ("loop_ticks", _INT),
        ("loop_overruns", _INT),
        ("jitter_p50_us", _DOUBLE),
        ("jitter_p99_us", _DOUBLE),
        ("jitter_max_us", _DOUBLE),
    ],
    "Command": [
        ("time_s", _DOUBLE),
        ("source", _STRING),
        ("type", _STRING),
        ("seq", _INT),
        ("result", _STRING),
        ("code", _STRING),
        ("message_json", _STRING),
    ],
    "CameraFrame": [
        ("receive_s", _DOUBLE),
        ("capture_s", _DOUBLE),
        ("seq", _INT),
        ("frame", _INT),
        ("observations", _INT),
        ("observed", _BOOL),
        ("x_m", _DOUBLE),
        ("y_m", _DOUBLE),
        ("heading_rad", _DOUBLE),
    ],
    "Event": [("time_s", _DOUBLE), ("name", _STRING), ("fields_json", _STRING)],
}
"""Each racbotd message: its fields in order (field numbers 1, 2, ...) and their types."""


def _build() -> dict[str, Any]:
    file = descriptor_pb2.FileDescriptorProto(
        name="racbotd/foxglove.proto", package="racbotd", syntax="proto3"
    )
    for message, fields in _MESSAGES.items():
        proto = file.message_type.add(name=message)
        for number, (name, kind) in enumerate(fields, start=1):
            proto.field.add(name=name, number=number, type=kind, label=_F.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file)
    return {
        name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"racbotd.{name}"))
        for name in _MESSAGES
    }


_CLASSES = _build()
Tick = _CLASSES["Tick"]
Telemetry = _CLASSES["Telemetry"]
Command = _CLASSES["Command"]
CameraFrame = _CLASSES["CameraFrame"]
Event = _CLASSES["Event"]


def schema_data(message_class: Any) -> bytes:
    """The serialized ``FileDescriptorSet`` of a protobuf type and its dependencies: the
    schema data of a channel of that type (MCAP's and the Foxglove WebSocket's)."""
    return build_file_descriptor_set(message_class).SerializeToString()
