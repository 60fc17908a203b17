"""The register-window interface every FPGA backend implements, and its errors.

A register window is a byte-addressed block of device registers. Accesses are 16 or 32 bits
wide, little-endian and naturally aligned, exactly as the HOSTMOT-4 card's PCI window wants
them. Implementations: :class:`~racbotd.fpga.mmap_window.MmapRegisterWindow` (the real card)
and ``sim.hostmot4_model.SimulatedHostmot4`` (the simulator's register model).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from types import TracebackType

__all__ = ["FpgaError", "FpgaOpenError", "RegisterAccessError", "RegisterWindow"]


class FpgaError(Exception):
    """Base class of every error of the FPGA layer."""


class FpgaOpenError(FpgaError):
    """The register window could not be opened or mapped.

    Attributes:
        path: the device file that was opened.
        offset: the byte offset of the window in that file.
        reason: short cause ("missing device", "permission denied", ...).
    """

    def __init__(self, path: str, offset: int, reason: str, detail: str = "") -> None:
        self.path = path
        self.offset = offset
        self.reason = reason
        text = f"cannot map FPGA registers from {path!r} at offset {offset:#x}: {reason}"
        super().__init__(f"{text} ({detail})" if detail else text)


class RegisterAccessError(FpgaError):
    """A register access was refused: misaligned, out of bounds, closed window, bad value,
    or (register model only) a register that does not exist or has another width/direction.

    Attributes:
        offset: byte offset of the access.
        width_bits: 16 or 32.
    """

    def __init__(self, offset: int, width_bits: int, message: str) -> None:
        self.offset = offset
        self.width_bits = width_bits
        super().__init__(f"{width_bits}-bit access at {offset:#06x}: {message}")


class RegisterWindow(ABC):
    """Byte-addressed window of 16/32-bit little-endian device registers.

    Every method takes the register's byte ``offset`` from the start of the window. Offsets
    must be naturally aligned (even for 16 bit, a multiple of 4 for 32 bit) and the access
    must lie inside the window; otherwise :class:`RegisterAccessError` is raised and nothing
    is read or written. After :meth:`close`, every access raises
    :class:`RegisterAccessError`. Windows are context managers (``close`` on exit).
    """

    @property
    @abstractmethod
    def size_bytes(self) -> int:
        """Length of the window [bytes]."""

    @abstractmethod
    def read16(self, offset: int) -> int:
        """Read the 16-bit register at ``offset``.

        Args:
            offset: byte offset, even, with ``offset + 2 <= size_bytes``.

        Returns:
            The unsigned value, 0..0xFFFF.

        Raises:
            RegisterAccessError: misaligned, out of bounds, closed, or refused by the device.
        """

    @abstractmethod
    def write16(self, offset: int, value: int) -> None:
        """Write the 16-bit register at ``offset``.

        Args:
            offset: byte offset, even, with ``offset + 2 <= size_bytes``.
            value: unsigned value 0..0xFFFF (convert signed words first, e.g. with
                :func:`racbotd.fpga.hostmot4.pwm_word_to_register`).

        Raises:
            RegisterAccessError: misaligned, out of bounds, value out of range, closed, or
                refused by the device.
        """

    @abstractmethod
    def read32(self, offset: int) -> int:
        """Read the 32-bit register at ``offset``.

        Args:
            offset: byte offset, a multiple of 4, with ``offset + 4 <= size_bytes``.

        Returns:
            The unsigned value, 0..0xFFFFFFFF.

        Raises:
            RegisterAccessError: misaligned, out of bounds, closed, or refused by the device.
        """

    @abstractmethod
    def write32(self, offset: int, value: int) -> None:
        """Write the 32-bit register at ``offset``.

        Args:
            offset: byte offset, a multiple of 4, with ``offset + 4 <= size_bytes``.
            value: unsigned value 0..0xFFFFFFFF.

        Raises:
            RegisterAccessError: misaligned, out of bounds, value out of range, closed, or
                refused by the device.
        """

    @abstractmethod
    def close(self) -> None:
        """Release the window; idempotent. Later accesses raise :class:`RegisterAccessError`."""

    def __enter__(self) -> RegisterWindow:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def check_access(offset: int, width_bytes: int, size_bytes: int) -> None:
    """Raise :class:`RegisterAccessError` unless ``offset`` is aligned and inside the window."""
    if offset % width_bytes:
        raise RegisterAccessError(offset, 8 * width_bytes, "misaligned")
    if offset < 0 or offset + width_bytes > size_bytes:
        raise RegisterAccessError(offset, 8 * width_bytes, f"outside the {size_bytes}-byte window")


def check_value(offset: int, width_bytes: int, value: int) -> None:
    """Raise :class:`RegisterAccessError` unless ``value`` fits the register unsigned."""
    if not 0 <= value < (1 << (8 * width_bytes)):
        raise RegisterAccessError(
            offset, 8 * width_bytes, f"value {value!r} does not fit {8 * width_bytes} bits"
        )
