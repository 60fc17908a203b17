"""Explicit state for snapshots: what evolves in a block, as plain numbers.

A flight recording starts each file with the state of the control loop (and of the soft
side) so that a replay can start there. That state is explicit and plain (msgpack-able
lists of numbers, booleans and None), not a pickle: each stateful block names the
attributes that evolve in ``_STATE`` (configuration-derived constants are rebuilt from the
recorded configuration). Nested blocks named there are saved and restored through their own
``_STATE``.
"""

from __future__ import annotations

from typing import Any

__all__ = ["Stateful"]


class Stateful:
    """Mixin: :meth:`state` / :meth:`restore` over the attributes named in ``_STATE``."""

    __slots__ = ()
    _STATE: tuple[str, ...] = ()

    def state(self) -> list[Any]:
        """The evolving attributes, in ``_STATE`` order (nested blocks as their state)."""
        out: list[Any] = []
        for name in self._STATE:
            value = getattr(self, name)
            out.append(value.state() if isinstance(value, Stateful) else value)
        return out

    def restore(self, state: list[Any]) -> None:
        """Set the evolving attributes from :meth:`state`'s list."""
        if len(state) != len(self._STATE):
            raise ValueError(
                f"{type(self).__name__} state has {len(state)} values, expected {len(self._STATE)}"
            )
        for name, value in zip(self._STATE, state, strict=True):
            current = getattr(self, name)
            if isinstance(current, Stateful):
                current.restore(value)
            else:
                setattr(self, name, value)
