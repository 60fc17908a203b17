"""racbotctl's arguments into protocol messages, checked before anything is sent.

Numbers and angles are checked against the protocol's own bounds, read from its schema (one
source of truth); waypoints come from ``X,Y[,VX,VY]`` arguments or from a JSON or CSV file.
Every refusal is a usage error (exit 2) naming the argument, the waypoint or the file line.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

import protocol
from racbotd.ctl.errors import usage_error

__all__ = [
    "WAYPOINT_FIELDS",
    "build_message",
    "checked_angle",
    "checked_number",
    "waypoints_from_args",
    "waypoints_from_file",
]

T = TypeVar("T")


def _bounds(model: type[BaseModel], name: str) -> tuple[float, float]:
    """The protocol's [ge, le] bounds of a field, read from the schema (one source)."""
    lo, hi = -math.inf, math.inf
    for item in model.model_fields[name].metadata:
        lo = getattr(item, "ge", lo)
        hi = getattr(item, "le", hi)
    return lo, hi


def checked_number(
    command: str, what: str, value: float, model: type[BaseModel], name: str
) -> float:
    """``value`` if finite and within the protocol's bounds of ``model.name``, else a usage
    error naming the argument (``what``, with its unit)."""
    if not math.isfinite(value):
        raise usage_error(f"{command}: {what} must be a finite number, got {value!r}")
    lo, hi = _bounds(model, name)
    if not lo <= value <= hi:
        raise usage_error(f"{command}: {what} must be in [{lo:g}, {hi:g}], got {value:g}")
    return value


def checked_angle(command: str, what: str, value: float, degrees: bool) -> float:
    """An angle argument in radians (converted from degrees with --deg), within the
    protocol's [-2 pi, 2 pi]; a radian value out of range most likely was meant in degrees."""
    if not math.isfinite(value):
        raise usage_error(f"{command}: {what} must be a finite number, got {value!r}")
    lo, hi = _bounds(protocol.Pose, "heading_rad")
    if degrees:
        if not math.degrees(lo) <= value <= math.degrees(hi):
            raise usage_error(f"{command}: {what} must be in [-360, 360] deg, got {value:g}")
        return math.radians(value)
    if not lo <= value <= hi:
        raise usage_error(
            f"{command}: {what} must be in [-2 pi, 2 pi] rad, got {value:g} (degrees? add --deg)"
        )
    return value


def build_message(command: str, model: Callable[..., T], **fields: Any) -> T:
    """Construct a message; a schema refusal becomes a one-line usage error."""
    try:
        return model(**fields)
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        where = ".".join(str(part) for part in first["loc"]) or "message"
        raise usage_error(f"{command}: {where}: {first['msg']} (got {first['input']!r})") from None


WAYPOINT_FIELDS = ("x_m", "y_m", "vx_mps", "vy_mps")


def _waypoint(values: list[float], where: str) -> protocol.Waypoint:
    """A Waypoint from 2 (x, y) or 4 (x, y, vx, vy) numbers; ``where`` names them in errors."""
    values = values + [0.0] * (4 - len(values))
    for name, value in zip(WAYPOINT_FIELDS, values, strict=True):
        checked_number("set-trajectory", f"{where}: {name}", value, protocol.Waypoint, name)
    return protocol.Waypoint(**dict(zip(WAYPOINT_FIELDS, values, strict=True)))


def _csv_numbers(text: str, where: str) -> list[float] | None:
    """The numbers of one ``x,y[,vx,vy]`` item; None when its first cell is not a number (a
    CSV header); a usage error for any other malformed item."""
    cells = [cell.strip() for cell in text.split(",")]
    numbers = []
    for i, cell in enumerate(cells):
        try:
            numbers.append(float(cell))
        except ValueError:
            if i == 0:
                return None
            raise usage_error(f"set-trajectory: {where}: {cell!r} is not a number") from None
    if len(numbers) not in (2, 4):
        raise usage_error(
            f"set-trajectory: {where}: expected X,Y or X,Y,VX,VY, got {len(numbers)} values"
        )
    return numbers


def waypoints_from_args(items: list[str]) -> list[protocol.Waypoint]:
    """Waypoints from ``X,Y[,VX,VY]`` command-line items."""
    waypoints = []
    for index, item in enumerate(items, 1):
        where = f"waypoint {index} ({item!r})"
        numbers = _csv_numbers(item, where)
        if numbers is None:
            raise usage_error(f"set-trajectory: {where}: expected X,Y or X,Y,VX,VY (numbers)")
        waypoints.append(_waypoint(numbers, f"waypoint {index}"))
    return waypoints


def _json_waypoints(data: Any, source: str) -> list[protocol.Waypoint]:
    """Waypoints from a parsed JSON file: a list of waypoint objects, or an object with a
    ``waypoints`` list; unknown keys and non-numbers are refused by name."""
    if isinstance(data, dict) and "waypoints" in data:
        data = data["waypoints"]  # e.g. a SetTrajectory message printed by `decode`
    if not isinstance(data, list):
        raise usage_error(f"set-trajectory: {source}: expected a JSON list of waypoint objects")
    waypoints = []
    for index, item in enumerate(data, 1):
        where = f"{source}: waypoint {index}"
        if not isinstance(item, dict):
            raise usage_error(f"set-trajectory: {where}: expected an object with x_m, y_m")
        unknown = sorted(set(item) - set(WAYPOINT_FIELDS))
        if unknown:
            raise usage_error(
                f"set-trajectory: {where}: unknown key {unknown[0]!r} "
                f"(keys: {', '.join(WAYPOINT_FIELDS)})"
            )
        values = []
        for name in WAYPOINT_FIELDS:
            value = item.get(name, None if name in ("x_m", "y_m") else 0.0)
            if value is None:
                raise usage_error(f"set-trajectory: {where}: {name} is missing")
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise usage_error(
                    f"set-trajectory: {where}: {name} must be a number, got {value!r}"
                )
            values.append(float(value))
        waypoints.append(_waypoint(values, where))
    return waypoints


def waypoints_from_file(path: str) -> list[protocol.Waypoint]:
    """Waypoints from a file (``-``: standard input): JSON when it starts with ``[`` or
    ``{`` (or is named ``*.json``), else CSV lines ``x,y[,vx,vy]`` (``#`` comments, blank
    lines and a header line are skipped)."""
    source = "stdin" if path == "-" else path
    try:
        text = sys.stdin.read() if path == "-" else Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = getattr(exc, "strerror", None) or str(exc)
        raise usage_error(f"set-trajectory: cannot read {source}: {reason}") from None
    if path.endswith(".json") or text.lstrip().startswith(("[", "{")):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise usage_error(f"set-trajectory: {source} is not valid JSON: {exc}") from None
        waypoints = _json_waypoints(data, source)
    else:
        waypoints = []
        for number, line in enumerate(text.splitlines(), 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            where = f"{source} line {number}"
            numbers = _csv_numbers(line, where)
            if numbers is None:
                if waypoints:
                    raise usage_error(f"set-trajectory: {where}: {line!r} is not x,y[,vx,vy]")
                continue  # a header line before the first waypoint
            waypoints.append(_waypoint(numbers, where))
    if not waypoints:
        raise usage_error(f"set-trajectory: {source} holds no waypoints")
    return waypoints
