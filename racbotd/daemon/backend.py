"""Where the card's registers are: the robot's card (``hostmot4``) or the simulated one (``sim``).

Either way the registers are a memory-mapped window driven by the same
:class:`~racbotd.fpga.hostmot4.Hostmot4Driver` (one interface, the same driver
code on the robot and in every simulated test):

- ``hostmot4``: the card's PCI register window (``fpga.device_path`` at
  ``fpga.window_offset_bytes``);
- ``sim``: the file of the simulated card (``sim.card_path``), a process of its own started
  with ``racbot-sim card``, which runs the plant and the register model on its own clock
  (so a stopped or killed daemon trips its watchdog exactly as on the robot) and publishes
  the true pose on its information page (:mod:`racbotd.fpga.simcard`).

The control loop's process maps the window for its ticks; the soft side maps it too, only
to clear the PWM if the control loop dies or cannot be reached (and to check, before
anything starts, that the window can be opened at all). racbotd imports nothing of the
simulator.
"""

from __future__ import annotations

from racbotd.config import RacbotdConfig
from racbotd.fpga import Hostmot4Driver, MmapRegisterWindow
from racbotd.fpga.simcard import SimCardError, SimCardFile
from racbotd.paths import sim_card_path

__all__ = ["Backend", "open_backend", "window_of"]


class Backend:
    """The soft side's mapping of the card, and the simulated card's page if there is one.

    Attributes:
        name: ``hostmot4`` or ``sim``.
        window: (path, offset, size) of the register window (what the control loop maps).
        driver: a driver over the soft side's own mapping (fail-safe only).
        card: the simulated card's information page (``sim`` only), else None.
    """

    def __init__(
        self,
        name: str,
        window: tuple[str, int, int],
        mapping: MmapRegisterWindow,
        driver: Hostmot4Driver,
        card: SimCardFile | None = None,
    ) -> None:
        self.name = name
        self.window = window
        self._mapping = mapping
        self.driver = driver
        self.card = card

    def true_pose(self) -> tuple[float, float, float] | None:
        """The simulated robot's true pose (x, y, heading), None on the real card."""
        if self.card is None:
            return None
        try:
            info = self.card.info()
        except (SimCardError, ValueError):
            return None
        return info.x_m, info.y_m, info.h_rad

    def clear_pwm(self) -> None:
        """Fail-safe: PWM cleared, outputs disabled, from the soft side (may raise)."""
        self.driver.shutdown()

    def close(self) -> None:
        """Unmap (after the control loop stopped)."""
        self._mapping.close()
        if self.card is not None:
            self.card.close()


def window_of(config: RacbotdConfig) -> tuple[str, int, int]:
    """(path, offset, size) of the card's register window: the robot's card, or the
    simulated card's file."""
    fpga = config.fpga
    if fpga.backend == "hostmot4":
        return fpga.device_path, fpga.window_offset_bytes, fpga.window_size_bytes
    return sim_card_path(config), 0, fpga.window_size_bytes


def open_backend(config: RacbotdConfig) -> Backend:
    """Map the card's window for the soft side (nothing is written to the card).

    Raises:
        FpgaOpenError: the real card's window cannot be opened (path, cause).
        SimCardError: no simulated card is running at ``sim.card_path`` (how to start one).
    """
    fpga = config.fpga
    window = window_of(config)
    if fpga.backend == "hostmot4":
        mapping = MmapRegisterWindow(*window)
        return Backend("hostmot4", window, mapping, Hostmot4Driver(mapping, fpga))
    path = window[0]
    card = SimCardFile(path)
    try:
        if not card.alive():
            raise SimCardError(
                f"the simulated card at {path} is not running (its process ended): start one "
                "with `racbot-sim card`"
            )
        mapping = MmapRegisterWindow(*window)
    except BaseException:
        card.close()
        raise
    return Backend("sim", window, mapping, Hostmot4Driver(mapping, fpga), card)
