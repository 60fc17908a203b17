"""Scenario files for the fake brain: timed commands in TOML, checked by the protocol itself.

Format (documented with an example in SIMULATOR.md)::

    description = "optional free text"

    [[command]]
    at_s = 0.0                 # seconds after the daemon's Hello was accepted (see below)
    type = "SetVelocity"       # SetVelocity SetTrajectory SetPoint Halt Kick StatusRequest
    angle_rad = 0.0            # then exactly the message's fields of PROTOCOL.md §4
    speed_mps = 0.3

    [[command]]
    at_s = 2.0
    type = "SetTrajectory"
    [[command.waypoints]]      # waypoints: an array of tables (inline tables work too)
    x_m = 0.5
    y_m = 0.0
    vx_mps = 0.3
    vy_mps = 0.0

Repetition: ``every_s = 0.1`` with ``until_s = 2.5`` re-sends the command every 0.1 s from
``at_s`` while before ``until_s`` (a brain streams setVelocity at its own rate; the daemon's
deadman stops a robot whose brain goes quiet). Copies are merged into the play order.

Rules: ``at_s`` (>= 0, seconds; non-decreasing through the file: the file reads in the
order it plays) and ``type`` are required; ``seq`` and ``stamp_s`` are the brain's to assign
and refused here; every other key is a field of the message and is validated by the
protocol's own decoder (the table goes through msgpack and ``protocol.decode_payload``), so a
bad field gets the same stable code a daemon would answer (``out_of_range``,
``unknown_field``, ``missing_field``, ``wrong_type``, ...). Integers are accepted for float
fields, as on the wire.

Every problem is a :class:`ScenarioError` reading ``FILE:LINE: reason``. tomllib reports no
positions for values, so the line is found in the text: the n-th ``[[command]]`` header for
the n-th command, then the offending key's line within that table (the m-th
``[[command.waypoints]]`` header for ``waypoints.m.*``); syntax errors carry tomllib's line.

Operator lines (the brain's stdin channel) use the same syntax on one line: the body of a
TOML inline table without ``at_s``, e.g. ``type = "Kick", power = 0.5``.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import msgpack

import protocol
from protocol import ProtocolError

__all__ = [
    "COMMAND_TYPES",
    "Scenario",
    "ScenarioCommand",
    "ScenarioError",
    "demo_scenario_path",
    "load_scenario",
    "parse_operator_line",
    "parse_scenario",
]

COMMAND_TYPES = ("SetVelocity", "SetTrajectory", "SetPoint", "Halt", "Kick", "StatusRequest")
"""What a scenario may send: the commands, and StatusRequest (answered by a Status)."""
MAX_SCENARIO_BYTES = 1 << 20
MAX_COMMANDS = 10_000
MAX_AT_S = 86_400.0
_TOP_LEVEL_KEYS = ("command", "description")
_COMMAND_HEADER = re.compile(r"^\s*\[\[\s*command\s*\]\]\s*(#.*)?$")
_WAYPOINT_HEADER = re.compile(r"^\s*\[\[\s*command\s*\.\s*waypoints\s*\]\]\s*(#.*)?$")
_TOML_POSITION = re.compile(r"\s*\(at (?:line (\d+), column \d+|end of document)\)\s*$")


class ScenarioError(ValueError):
    """A problem in a scenario file or operator line; ``str()`` is ``FILE:LINE: reason``."""

    def __init__(self, path: str, line: int, reason: str) -> None:
        super().__init__(f"{path}:{line}: {reason}")
        self.path = path
        self.line = line
        self.reason = reason


@dataclass(frozen=True)
class ScenarioCommand:
    """One command of a scenario: when, the validated message (seq/stamp to be set), where."""

    at_s: float
    message: protocol.Message
    line: int

    @property
    def type(self) -> str:
        """The message type."""
        return self.message.type

    def build(self, seq: int, stamp_s: float) -> protocol.Message:
        """The message to send, numbered and stamped (StatusRequest has no stamp)."""
        update: dict[str, Any] = {"seq": seq}
        if "stamp_s" in type(self.message).model_fields:
            update["stamp_s"] = stamp_s
        return self.message.model_copy(update=update)

    def describe(self) -> str:
        """The message's own fields as ``key=value`` (for logs)."""
        fields = self.message.model_dump(exclude_none=True, exclude={"type", "seq", "stamp_s"})
        return " ".join(f"{key}={value}" for key, value in fields.items())


@dataclass(frozen=True)
class Scenario:
    """A parsed, validated scenario: commands in playing order."""

    path: str
    commands: tuple[ScenarioCommand, ...]
    description: str = ""

    @property
    def duration_s(self) -> float:
        """``at_s`` of the last command (0 for an empty scenario)."""
        return self.commands[-1].at_s if self.commands else 0.0


def demo_scenario_path() -> Path:
    """The packaged demo scenario (setVelocity, setTrajectory, Kick, Halt, setPoint)."""
    return Path(str(resources.files("sim") / "scenarios" / "demo.toml"))


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; raises ScenarioError (``FILE:LINE: reason``)."""
    name = str(path)
    try:
        with open(path, "rb") as handle:
            raw = handle.read(MAX_SCENARIO_BYTES + 1)
    except OSError as exc:
        raise ScenarioError(name, 0, f"cannot read: {exc.strerror or exc}") from None
    if len(raw) > MAX_SCENARIO_BYTES:
        raise ScenarioError(name, 0, f"larger than {MAX_SCENARIO_BYTES} bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ScenarioError(name, line, "not UTF-8 text") from None
    return parse_scenario(text, name)


def parse_scenario(text: str, path: str = "<scenario>") -> Scenario:
    """Parse and validate scenario text (see module docstring); raises ScenarioError."""
    lines = text.splitlines()
    document = _load_toml(text, path, len(lines))
    for key in document:
        if key not in _TOP_LEVEL_KEYS:
            raise ScenarioError(
                path,
                _key_line(lines, key, 0, len(lines)) or 1,
                f"unknown top-level key {key!r} (expected [[command]] tables and description)",
            )
    description = document.get("description", "")
    if not isinstance(description, str):
        raise ScenarioError(
            path,
            _key_line(lines, "description", 0, len(lines)) or 1,
            "description must be a string",
        )
    tables = document.get("command", [])
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        line = _key_line(lines, "command", 0, len(lines)) or 1
        raise ScenarioError(path, line, "command must be an array of tables ([[command]])")
    if len(tables) > MAX_COMMANDS:
        raise ScenarioError(path, 1, f"{len(tables)} commands, at most {MAX_COMMANDS}")
    spans = _command_spans(lines, len(tables))
    commands: list[ScenarioCommand] = []
    previous_at = 0.0
    for index, (table, span) in enumerate(zip(tables, spans, strict=True)):
        locate = _Locator(lines, span)
        label = f"command {index + 1}"
        at_s = _check_at_s(table, path, locate, label, previous_at)
        message = _validate(table, path, locate, label, allow=_TIMING_KEYS)
        for copy_at_s in _repetitions(table, path, locate, label, at_s):
            commands.append(ScenarioCommand(copy_at_s, message, span[0] + 1))
        if len(commands) > MAX_COMMANDS:
            raise ScenarioError(
                path, span[0] + 1, f"{label}: more than {MAX_COMMANDS} commands after repetition"
            )
        previous_at = at_s
    commands.sort(key=lambda command: command.at_s)  # stable: file order among equal times
    return Scenario(path, tuple(commands), description)


_TIMING_KEYS = ("at_s", "every_s", "until_s")


def _repetitions(
    table: dict[str, Any], path: str, locate: _Locator, label: str, at_s: float
) -> list[float]:
    """The send times of one command: ``at_s``, then every ``every_s`` before ``until_s``."""
    if "every_s" not in table and "until_s" not in table:
        return [at_s]
    for key in ("every_s", "until_s"):
        if key not in table:
            other = "until_s" if key == "every_s" else "every_s"
            raise ScenarioError(path, locate.field(other), f"{label}: {other} needs {key}")
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ScenarioError(
                path, locate.field(key), f"{label}: {key} must be a number, got {value!r}"
            )
    every_s, until_s = float(table["every_s"]), float(table["until_s"])
    if not (math.isfinite(every_s) and every_s >= 0.01):
        raise ScenarioError(
            path, locate.field("every_s"), f"{label}: every_s must be >= 0.01 s, got {every_s}"
        )
    if not (math.isfinite(until_s) and at_s < until_s <= MAX_AT_S):
        raise ScenarioError(
            path,
            locate.field("until_s"),
            f"{label}: until_s must be after at_s ({at_s:g}) and <= {MAX_AT_S:g}, got {until_s}",
        )
    count = math.ceil((until_s - at_s) / every_s - 1e-9)
    if count > MAX_COMMANDS:
        raise ScenarioError(
            path, locate.field("every_s"), f"{label}: {count} repetitions, at most {MAX_COMMANDS}"
        )
    return [at_s + k * every_s for k in range(count)]


def parse_operator_line(text: str, source: str = "<stdin>", line_no: int = 1) -> ScenarioCommand:
    """One operator command: a TOML inline-table body such as ``type = "Halt"``.

    Raises ScenarioError (``SOURCE:LINE: reason``); ``at_s`` is refused (sent at once).
    """
    try:
        document = tomllib.loads(f"command = {{{text}}}")
    except tomllib.TOMLDecodeError as exc:
        reason = _TOML_POSITION.sub("", str(exc))
        raise ScenarioError(source, line_no, f"not a TOML inline-table body: {reason}") from None
    table = document["command"]
    locate = _Locator([], (0, 0), fixed_line=line_no)
    if "at_s" in table:
        raise ScenarioError(source, line_no, "at_s has no meaning here: commands go at once")
    message = _validate(table, source, locate, "command", allow=())
    return ScenarioCommand(0.0, message, line_no)


# --- validation -------------------------------------------------------------------------------


def _load_toml(text: str, path: str, n_lines: int) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        message = str(exc)
        match = _TOML_POSITION.search(message)
        line = int(match.group(1)) if match and match.group(1) else max(1, n_lines)
        reason = _TOML_POSITION.sub("", message)
        raise ScenarioError(path, line, f"TOML syntax: {reason}") from None


def _check_at_s(
    table: dict[str, Any], path: str, locate: _Locator, label: str, previous_at: float
) -> float:
    if "at_s" not in table:
        raise ScenarioError(path, locate.table(), f"{label}: missing at_s (seconds)")
    at_s = table["at_s"]
    line = locate.field("at_s")
    if isinstance(at_s, bool) or not isinstance(at_s, int | float):
        raise ScenarioError(path, line, f"{label}: at_s must be a number, got {at_s!r}")
    at_s = float(at_s)
    if not (math.isfinite(at_s) and 0.0 <= at_s <= MAX_AT_S):
        raise ScenarioError(path, line, f"{label}: at_s must be in [0, {MAX_AT_S:g}], got {at_s}")
    if at_s < previous_at:
        raise ScenarioError(
            path,
            line,
            f"{label}: at_s {at_s:g} is before the previous command's {previous_at:g} "
            "(commands play in file order)",
        )
    return at_s


def _validate(
    table: dict[str, Any], path: str, locate: _Locator, label: str, allow: tuple[str, ...]
) -> protocol.Message:
    """Check type and fields with the protocol's decoder; return the message (seq 0, stamp 0)."""
    kind = table.get("type")
    if kind is None:
        raise ScenarioError(path, locate.table(), f"{label}: missing_field: type is required")
    if kind not in COMMAND_TYPES:
        raise ScenarioError(
            path,
            locate.field("type"),
            f"{label}: type {kind!r} cannot be sent by the brain "
            f"(one of {', '.join(COMMAND_TYPES)})",
        )
    label = f"{label} ({kind})"
    for reserved in ("seq", "stamp_s"):
        if reserved in table:
            raise ScenarioError(
                path, locate.field(reserved), f"{label}: {reserved} is assigned by the brain"
            )
    fields = {key: value for key, value in table.items() if key not in allow}
    _check_unknown_keys(fields, kind, path, locate, label)
    obj: dict[str, Any] = {"type": kind, "seq": 0}
    if "stamp_s" in protocol.MESSAGE_CLASSES[kind].model_fields:
        obj["stamp_s"] = 0.0
    obj.update(fields)
    try:
        payload = msgpack.packb(obj, use_bin_type=True)
    except (TypeError, ValueError) as exc:
        raise ScenarioError(
            path, locate.table(), f"{label}: a value has a type the protocol lacks ({exc})"
        ) from None
    try:
        return protocol.decode_payload(payload)
    except ProtocolError as exc:
        field = exc.field
        where = f"field {field!r}: " if field else ""
        line = locate.field(field) if field else locate.table()
        raise ScenarioError(path, line, f"{label}: {where}{exc.code}: {exc.reason}") from None


def _check_unknown_keys(
    fields: dict[str, Any], kind: str, path: str, locate: _Locator, label: str
) -> None:
    """Report a typo as ``unknown_field`` at its own line, before pydantic's first problem
    (which would be the *missing* correct key: less helpful for a file a person wrote)."""
    known = protocol.MESSAGE_CLASSES[kind].model_fields
    for key in fields:
        if key not in known:
            raise ScenarioError(
                path, locate.field(key), f"{label}: field {key!r}: unknown_field: no such field"
            )
    waypoints = fields.get("waypoints")
    if kind == "SetTrajectory" and isinstance(waypoints, list):
        for index, item in enumerate(waypoints):
            if isinstance(item, dict):
                for key in item:
                    if key not in protocol.Waypoint.model_fields:
                        dotted = f"waypoints.{index}.{key}"
                        raise ScenarioError(
                            path,
                            locate.field(dotted),
                            f"{label}: field {dotted!r}: unknown_field: no such field",
                        )


# --- line numbers -----------------------------------------------------------------------------


def _command_spans(lines: list[str], count: int) -> list[tuple[int, int]]:
    """[start, end) line index ranges of the ``[[command]]`` tables (headers included).

    When the headers do not match the tables (an inline ``command = [...]`` array), every
    command maps to the ``command`` key's line.
    """
    headers = [i for i, text in enumerate(lines) if _COMMAND_HEADER.match(text)]
    if len(headers) == count:
        return [
            (start, headers[k + 1] if k + 1 < count else len(lines))
            for k, start in enumerate(headers)
        ]
    line = (_key_line(lines, "command", 0, len(lines)) or 1) - 1
    return [(line, line + 1)] * count


def _key_line(lines: list[str], key: str, start: int, end: int) -> int | None:
    """1-based line of ``key = ...`` within lines[start:end], or None."""
    pattern = re.compile(rf"^\s*(?:{re.escape(key)}|\"{re.escape(key)}\"|'{re.escape(key)}')\s*=")
    for index in range(start, end):
        if pattern.match(lines[index]):
            return index + 1
    return None


class _Locator:
    """Line numbers inside one command's span: the table's header, a (dotted) field's key."""

    def __init__(
        self, lines: list[str], span: tuple[int, int], fixed_line: int | None = None
    ) -> None:
        self._lines = lines
        self._span = span
        self._fixed = fixed_line

    def table(self) -> int:
        return self._fixed if self._fixed is not None else self._span[0] + 1

    def field(self, dotted: str) -> int:
        if self._fixed is not None:
            return self._fixed
        start, end = self._span
        parts = dotted.split(".")
        if len(parts) >= 2 and parts[0] == "waypoints" and parts[1].isdigit():
            headers = [i for i in range(start, end) if _WAYPOINT_HEADER.match(self._lines[i])]
            item = int(parts[1])
            if item < len(headers):
                sub_end = headers[item + 1] if item + 1 < len(headers) else end
                if len(parts) >= 3:
                    found = _key_line(self._lines, parts[2], headers[item], sub_end)
                    if found is not None:
                        return found
                return headers[item] + 1
        # Top-level key of this table; stop at its first sub-table header.
        own_end = next(
            (i for i in range(start + 1, end) if self._lines[i].lstrip().startswith("[")), end
        )
        found = _key_line(self._lines, parts[0], start, own_end)
        return found if found is not None else self.table()
