"""Kicker: Kick power -> pulse on the FPGA kicker output, with a recharge lock-out.

Pure state machine, time as an argument. The daemon calls :meth:`Kicker.request` from the
callback that received the ``Kick`` (``Ack`` for a pulse, ``Error`` for a :class:`Refused`)
and writes :meth:`Kicker.output` to ``fpga.kicker_port``/``kicker_bit`` every tick, so the
pulse width is quantised to the tick (1 ms at 1 kHz; see MOTION.md).

Mapping (linear, documented in MOTION.md)::

    width = min_pulse_s + power * (max_pulse_s - min_pulse_s),   power in [0, 1]

A solenoid's impulse grows roughly with the pulse width while the capacitor has charge, so
linear in width is the simplest monotone map; calibrate min/max on the robot. After each
pulse the kicker is locked for ``recharge_s`` (capacitor recharge); a Kick during a pulse or
the lock-out is refused with ``kicker_recharging``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from racbotd.config import KickerConfig
from racbotd.motion.results import KICKER_RECHARGING, Refused

__all__ = ["KickPulse", "Kicker"]


class KickPulse(NamedTuple):
    """One kicker pulse: the output is high for start_s <= t < end_s."""

    start_s: float
    end_s: float


class Kicker:
    """Kicker pulse generator and recharge lock-out (see the module docstring)."""

    __slots__ = ("_max", "_min", "_pulse", "_ready_s", "_recharge")

    def __init__(self, config: KickerConfig) -> None:
        self._min = config.min_pulse_s
        self._max = config.max_pulse_s
        self._recharge = config.recharge_s
        self._pulse: KickPulse | None = None
        self._ready_s = -math.inf

    def pulse_width_s(self, power: float) -> float:
        """The pulse width for ``power`` (clipped to [0, 1]; the codec already bounds it)."""
        p = min(max(power, 0.0), 1.0)
        return self._min + p * (self._max - self._min)

    def ready_at_s(self) -> float:
        """Earliest time a kick is accepted [s] (-inf before the first kick)."""
        return self._ready_s

    def request(self, power: float, time_s: float) -> KickPulse | Refused:
        """Start a pulse at ``time_s`` for ``power``, or refuse while pulsing or recharging."""
        if time_s < self._ready_s:
            busy = self._pulse is not None and time_s < self._pulse.end_s
            what = "a kick pulse is running" if busy else "the kicker is recharging"
            return Refused(
                KICKER_RECHARGING,
                f"{what}: ready in {self._ready_s - time_s:.3f} s "
                f"(kicker.recharge_s = {self._recharge:g} s after each pulse)",
            )
        pulse = KickPulse(time_s, time_s + self.pulse_width_s(power))
        self._pulse = pulse
        self._ready_s = pulse.end_s + self._recharge
        return pulse

    def output(self, time_s: float) -> bool:
        """State of the kicker output bit at ``time_s`` (True: driven high)."""
        p = self._pulse
        return p is not None and p.start_s <= time_s < p.end_s

    def cancel(self) -> None:
        """Drop the output now (fail-safe stop); the recharge lock-out stays."""
        self._pulse = None

    # --- explicit state (flight-recorder snapshots) -------------------------------------------
    def state(self) -> list[object]:
        """The pulse (``[start, end]`` or None) and the time the lock-out ends."""
        p = self._pulse
        return [None if p is None else [p.start_s, p.end_s], self._ready_s]

    def restore(self, state: list[object]) -> None:
        """Set the state from :meth:`state`."""
        pulse, ready = state
        self._pulse = None if pulse is None else KickPulse(*pulse)  # type: ignore[misc]
        self._ready_s = float(ready)  # type: ignore[arg-type]
