"""What both calibrations hand out: a TOML fragment for the configuration, JSON-ready values."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import tomlkit

__all__ = ["json_ready", "toml_fragment"]


def toml_fragment(
    table: str, rows: Sequence[tuple[str, float, str | None]], heading: str | None = None
) -> str:
    """A ``[table]`` (dotted, e.g. ``control.geometry``) of float values rounded to 6
    significant digits, each with its comment (None: none), after a ``heading`` comment line:
    what ``racbotctl calibrate`` prints, writes with ``--output`` and merges with ``--apply``."""
    section = tomlkit.table()
    for key, value, comment in rows:
        item = tomlkit.item(float(f"{value:.6g}"))
        if comment:
            item.comment(comment)
        section.add(key, item)
    document = tomlkit.document()
    if heading:
        document.add(tomlkit.comment(heading))
    parts = table.split(".")
    outer: Any = document
    for part in parts[:-1]:
        inner = tomlkit.table(is_super_table=True)
        outer.add(part, inner)
        outer = inner
    outer.add(parts[-1], section)
    return tomlkit.dumps(document)


def json_ready(value: Any) -> Any:
    """``value`` with numpy scalars made plain and NaN or infinities made None (JSON has
    neither), through dicts, lists and tuples."""
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if isinstance(value, float | np.floating):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, np.integer):
        return int(value)
    return value
