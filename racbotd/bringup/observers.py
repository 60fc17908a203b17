"""Observers of the wheels: what tells a wheel's true turning sense, beside its encoder.

An encoder that counts against its duty cannot say whether the wheel turned backward (a
motor's leads swapped: ``pwm_invert``) or forward with its encoder counting down
(``counter_invert``); a pulse that moved the other wheel's counter cannot say whether it
drove the other wheel (PWM channels swapped) or this wheel into the other counter. Someone
must watch the wheels:

- :class:`OperatorObserver`: the operator at a terminal, asked after a pulse the counters
  leave open ("which wheel turned, which way?");
- :class:`SimCardObserver`: on the simulated card, its information page stands in for the
  operator's eyes: the plant's true twist (v, w) gives each wheel's true rim speed
  u = v -+ w b/2 (left at +b/2), integrated over the pulse: the wheel's true travel, whose
  sign is its turning sense whatever the wiring (the page's bridge duties are not: they are
  taken before a mirrored motor turns the other way). It also counts the kicker's pulses;
- :class:`NoObserver`: nobody; the report then names every candidate field.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol, TextIO

from racbotd.bringup.verdicts import Seen, Wheel

if TYPE_CHECKING:
    from racbotd.fpga.simcard import SimCardFile

__all__ = ["NoObserver", "Observer", "OperatorObserver", "SimCardObserver", "ask_on_stderr"]

MIN_TRAVEL_M = 0.0005
"""A wheel whose true rim travel over a pulse is smaller did not turn (0.5 mm)."""
TRAVEL_SHARE = 0.3
"""A wheel turned only if it travelled at least this share of the wheel that travelled most:
on the floor the undriven wheel is dragged a little (about a tenth of the driven one)."""


class Observer(Protocol):
    """Something watching the wheels (and the kicker) during hw-check's pulses."""

    name: str
    """``sim``, ``operator`` or ``none``."""
    description: str
    """One line for the report."""

    def begin(self) -> None:
        """A motion starts: forget the last one."""

    def sample(self) -> None:
        """Called every poll during the motion (and while it settles)."""

    def seen(self, wheel: Wheel, sense: int, needed: bool) -> Seen | None:
        """What the motion did to the wheels after pulsing ``wheel`` at ``sense``; ``needed``:
        the counters leave it open (an operator is asked only then)."""

    def card_steps(self) -> int | None:
        """The simulated card's step count (None: not a simulated card)."""

    def kicker_pulses(self) -> int | None:
        """Kicker pulses the observer has counted so far (None: it cannot see them)."""


class NoObserver:
    """Nobody watches: every ambiguity is reported with all its candidate fields."""

    name = "none"
    description = "none (ambiguities name every candidate field)"

    def begin(self) -> None:
        """Nothing to do."""

    def sample(self) -> None:
        """Nothing to do."""

    def seen(self, wheel: Wheel, sense: int, needed: bool) -> Seen | None:
        """Nothing seen."""
        return None

    def card_steps(self) -> int | None:
        """No card to ask."""
        return None

    def kicker_pulses(self) -> int | None:
        """Nothing seen."""
        return None


ANSWERS: dict[str, tuple[int, int, str]] = {
    "lf": (1, 0, "the left wheel turn forward"),
    "lb": (-1, 0, "the left wheel turn backward"),
    "rf": (0, 1, "the right wheel turn forward"),
    "rb": (0, -1, "the right wheel turn backward"),
    "n": (0, 0, "no wheel turn"),
}
"""The operator's answers: (left, right) turning senses seen, and what that says."""


def ask_on_stderr(prompt: str) -> str:
    """One answer line from stdin, the prompt on stderr (stdout is the report); EOFError at
    the end of stdin."""
    print(prompt, end="", file=sys.stderr, flush=True)
    line = sys.stdin.readline()
    if not line:
        raise EOFError
    return line


class OperatorObserver:
    """The operator at a terminal, asked after each pulse the counters leave open.

    Args:
        ask: reads one answer line after printing its prompt (:func:`ask_on_stderr`);
            EOFError: no answer.
        out: where the question's explanation goes (stderr: stdout is the report).
    """

    name = "operator"
    description = "the operator (asked when the counters leave a pulse open)"

    def __init__(
        self, ask: Callable[[str], str] = ask_on_stderr, out: TextIO | None = None
    ) -> None:
        self._ask = ask
        self._out = out if out is not None else sys.stderr

    def begin(self) -> None:
        """Nothing to do: the shell has announced the pulse."""

    def sample(self) -> None:
        """Nothing to do."""

    def seen(self, wheel: Wheel, sense: int, needed: bool) -> Seen | None:
        """Ask which wheel turned and which way (only when ``needed``)."""
        if not needed:
            return None
        way = "forward" if sense > 0 else "backward"
        print(
            f"The {wheel} wheel was pulsed {way}. Which wheel turned, which way ('forward' "
            "drives the robot forward)?",
            file=self._out,
            flush=True,
        )
        prompt = (
            "  [lf] left forward, [lb] left backward, [rf] right forward, [rb] right backward, "
            "[n] none, [?] don't know: "
        )
        for _ in range(5):
            try:
                answer = self._ask(prompt).strip().lower()
            except EOFError:
                return None
            if answer in ANSWERS:
                left, right, detail = ANSWERS[answer]
                return Seen(left, right, "operator", detail)
            if answer in ("?", ""):
                return None
        return None

    def card_steps(self) -> int | None:
        """No card to ask."""
        return None

    def kicker_pulses(self) -> int | None:
        """Not asked: a soft tap at the shortest pulse may go unheard."""
        return None


class SimCardObserver:
    """The simulated card's information page as the operator's eyes (documented stand-in).

    Args:
        card: the card file.
        wheelbase_m: the configured wheelbase (only the sign of each wheel's travel and their
            sizes against each other matter, so the configured value serves for the true one).
    """

    name = "sim"
    description = "the simulated card's information page (the plant's true wheel motion)"

    def __init__(self, card: SimCardFile, wheelbase_m: float) -> None:
        self._card = card
        self._half_b = 0.5 * wheelbase_m
        self._last: tuple[float, float, float] | None = None
        self.travel_m = [0.0, 0.0]

    def _rims(self) -> tuple[float, float, float]:
        info = self._card.info()
        w_b = info.w_radps * self._half_b
        return info.sim_time_s, info.v_mps - w_b, info.v_mps + w_b

    def begin(self) -> None:
        """Start integrating the wheels' true travel from now."""
        self.travel_m = [0.0, 0.0]
        self._last = self._rims()

    def sample(self) -> None:
        """Integrate each wheel's true rim speed since the last sample (trapezoid, sim time)."""
        now = self._rims()
        last = self._last
        if last is not None:
            dt = now[0] - last[0]
            if dt > 0.0:
                self.travel_m[0] += 0.5 * (now[1] + last[1]) * dt
                self.travel_m[1] += 0.5 * (now[2] + last[2]) * dt
        self._last = now

    def seen(self, wheel: Wheel, sense: int, needed: bool) -> Seen | None:
        """Each wheel's turning sense: the sign of its true travel, if it travelled at least
        :data:`MIN_TRAVEL_M` and :data:`TRAVEL_SHARE` of the wheel that travelled most."""
        self.sample()
        left, right = self.travel_m
        most = max(abs(left), abs(right))

        def sense_of(travel: float) -> int:
            if abs(travel) < max(MIN_TRAVEL_M, TRAVEL_SHARE * most):
                return 0
            return 1 if travel > 0 else -1

        detail = f"true travel left {1e3 * left:+.1f} mm, right {1e3 * right:+.1f} mm"
        return Seen(sense_of(left), sense_of(right), "sim", detail)

    def card_steps(self) -> int | None:
        """The card's steps so far."""
        return self._card.info().steps

    def kicker_pulses(self) -> int | None:
        """Kicker pulses the card has completed so far."""
        return self._card.info().kicker_pulses
