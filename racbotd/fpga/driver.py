"""CardDriver: the card accesses the hard loop makes, as one typed boundary.

:class:`~racbotd.realtime.core.HardCore` is written against this protocol, not against a
class: the robot and every simulation hand it a
:class:`~racbotd.fpga.hostmot4.Hostmot4Driver` (over the card's mmap, the simulated card's
file, or the register model ``sim.hostmot4_model`` in lock-step), and offline replay a
:class:`~racbotd.flight.replay.ReplayDriver` that answers from the recording. The members
are exactly what the core calls, no more (the driver's ``config``, ``watchdog_remaining_us``
and the register helpers stay the driver's own).

The method names double as the core's stages: a failed access is reported under the name of
the method that raised (``HardCore._stage``), and the replay driver raises a recorded failure
at the method of that name; ``tests/fpga/test_card_driver.py`` keeps the three in step.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

__all__ = ["CardDriver"]


@runtime_checkable
class CardDriver(Protocol):
    """The card as the control loop uses it: start-up, one tick's accesses, faults, stop.

    Every method may raise (a register access refused, a card gone); the core's fault path
    then clears the PWM, and if that raises too it stops touching the card.
    """

    def configure(self) -> None:
        """Bring the card into the running state (PWM zero, watchdog armed and running)."""
        ...

    def latch_and_read_counts(self) -> tuple[int, int]:
        """Latch both encoder counters at one instant; (left, right), unsigned 32-bit."""
        ...

    def watchdog_tripped(self) -> bool:
        """Whether the card's watchdog has cut the PWM outputs."""
        ...

    def write_pwm(self, word_left: int, word_right: int) -> None:
        """Write the signed PWM words (left, right) of the control step."""
        ...

    def set_kicker(self, on: bool) -> None:
        """Drive the kicker output."""
        ...

    def reload_watchdog(self) -> None:
        """Reload the watchdog: once per tick, after :meth:`write_pwm`."""
        ...

    def clear_all_pwm(self) -> None:
        """Zero both motor outputs at once (Halt, and first thing on every fault)."""
        ...

    def shutdown(self) -> None:
        """Fail-safe stop: PWM cleared first, outputs disabled, kicker low."""
        ...
