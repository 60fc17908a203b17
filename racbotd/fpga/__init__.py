"""FPGA side of the daemon: register windows and the HOSTMOT-4 driver.

- :class:`RegisterWindow`: the one small interface every backend implements (as python-can's
  ``BusABC``): 16/32-bit little-endian, naturally aligned register accesses at byte offsets.
- :class:`MmapRegisterWindow`: the real card, an ``mmap`` of its PCI memory window.
- :class:`~racbotd.fpga.hostmot4.Hostmot4Driver`: the HOSTMOT-4 register protocol (init
  sequence, per-tick latch/read/write/reload, kicker, fail-safe shutdown) over any window.
  The simulator's register model (``sim.hostmot4_model``) is another window, so this driver
  runs unchanged on the robot and in every simulated test.
- :class:`~racbotd.fpga.driver.CardDriver`: the card accesses the control loop makes (a
  ``typing.Protocol``): what the hard core is typed against, satisfied by the driver above
  and by the flight recorder's replay driver.
"""

from racbotd.fpga.driver import CardDriver
from racbotd.fpga.hostmot4 import Hostmot4Driver
from racbotd.fpga.mmap_window import MmapRegisterWindow
from racbotd.fpga.window import FpgaError, FpgaOpenError, RegisterAccessError, RegisterWindow

__all__ = [
    "CardDriver",
    "FpgaError",
    "FpgaOpenError",
    "Hostmot4Driver",
    "MmapRegisterWindow",
    "RegisterAccessError",
    "RegisterWindow",
]
