"""The validated configuration as plain read-only values, for the control loop's process.

The soft side validates the TOML file with the pydantic models of :mod:`racbotd.config`;
the control loop must not import pydantic (memory, start-up time, and nothing of it belongs
in a tick). :func:`plain_config` turns a validated model into nested dicts of plain values,
properties included (e.g. ``control.motor.back_emf_v_per_radps``); :class:`Params` gives
them back as attributes with the same names, so the control code reads ``config.geometry
.wheelbase_m`` whichever side built it. Values are never validated again: they were.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["Params", "plain_config"]


class Params:
    """Read-only attribute view of nested plain data (mappings become :class:`Params`)."""

    __slots__ = ("__dict__", "_names")

    def __init__(self, data: Mapping[str, Any]) -> None:
        for name, value in data.items():
            if isinstance(value, Mapping):
                value = Params(value)
            elif isinstance(value, list):
                value = tuple(value)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "_names", tuple(data))

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError(f"configuration values are read-only ({name})")

    def __repr__(self) -> str:
        return f"Params({', '.join(self._names)})"


def plain_config(model: Any) -> dict[str, Any]:
    """A pydantic model (or any object with ``model_dump``) as nested plain dicts, with the
    values of its read-only properties added under their names."""
    data: dict[str, Any] = {}
    for name in type(model).model_fields:
        value = getattr(model, name)
        if hasattr(value, "model_dump"):
            data[name] = plain_config(value)
        elif value is None or isinstance(value, bool | int | float | str):
            data[name] = value
        else:  # lists, literals: JSON-compatible as pydantic dumps them
            data[name] = model.model_dump(mode="json", include={name})[name]
    for klass in type(model).__mro__:
        if klass.__module__.startswith("pydantic"):
            break  # BaseModel's own properties (model_fields_set, ...) are not configuration
        for name, attr in vars(klass).items():
            if isinstance(attr, property) and not name.startswith("_") and name not in data:
                data[name] = getattr(model, name)
    return data
