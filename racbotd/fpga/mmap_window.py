"""The real card: an ``mmap`` of the HOSTMOT-4 card's PCI memory window.

Where the window is: ``/sys/bus/pci/devices/<addr>/resource5`` (BAR5 of the PLX 9030 bridge,
as LinuxCNC's hostmot2 driver uses it; offset 0), or ``/dev/mem`` at the BAR's physical
address. Both path and offset are configuration (:class:`~racbotd.config.FpgaConfig`).

Access width matters on a PCI target: each register access must be ONE bus cycle of the
register's width. ``struct.unpack_from`` copies bytes with ``memcpy``, whose access width is
not guaranteed, so the window reads and writes through ``memoryview`` casts to ``H`` / ``I``,
which compile to single aligned 16/32-bit loads and stores. The card is little-endian; on a
big-endian host the values are byte-swapped after the load (never seen on the PC/104 x86
target, handled for completeness).

This module is the only one of the FPGA layer that does I/O.
"""

from __future__ import annotations

import errno
import mmap
import os
import stat
import sys

from racbotd.fpga.window import (
    FpgaOpenError,
    RegisterAccessError,
    RegisterWindow,
    check_access,
    check_value,
)

__all__ = ["MmapRegisterWindow"]

_SWAP = sys.byteorder != "little"


def _swap16(value: int) -> int:
    return ((value & 0xFF) << 8) | (value >> 8)


def _swap32(value: int) -> int:
    return int.from_bytes(value.to_bytes(4, "little"), "big")


class MmapRegisterWindow(RegisterWindow):
    """Register window over a memory-mapped device file.

    Args:
        path: device file, e.g. ``/sys/bus/pci/devices/0000:00:0c.0/resource5`` or
            ``/dev/mem``. A regular file works too (tests use one).
        offset: byte offset of the window in the file; must be a multiple of
            ``mmap.ALLOCATIONGRANULARITY`` (the page size) because ``mmap`` maps whole pages.
        size: window length [bytes], a positive multiple of 4.

    Raises:
        FpgaOpenError: missing device, permission denied, offset not page aligned, bad size,
            or a device (regular or sysfs resource file) smaller than ``offset + size``.
    """

    __slots__ = ("_fd", "_map", "_path", "_size", "_v16", "_v32")

    def __init__(self, path: str, offset: int, size: int) -> None:
        self._path = path
        self._size = size
        if offset < 0 or offset % mmap.ALLOCATIONGRANULARITY:
            raise FpgaOpenError(
                path,
                offset,
                "offset not page aligned",
                f"must be a non-negative multiple of {mmap.ALLOCATIONGRANULARITY}",
            )
        if size <= 0 or size % 4:
            raise FpgaOpenError(
                path, offset, "bad window size", f"{size} is not a positive multiple of 4"
            )
        try:
            fd = os.open(path, os.O_RDWR | getattr(os, "O_SYNC", 0) | getattr(os, "O_CLOEXEC", 0))
        except FileNotFoundError as exc:
            raise FpgaOpenError(
                path, offset, "missing device", "no such file; check the PCI address (lspci)"
            ) from exc
        except PermissionError as exc:
            raise FpgaOpenError(
                path, offset, "permission denied", "run as root or grant access with a udev rule"
            ) from exc
        except OSError as exc:
            raise FpgaOpenError(path, offset, "cannot open", exc.strerror or str(exc)) from exc
        try:
            info = os.fstat(fd)
            # Regular files and sysfs resource files report their length; /dev/mem does not.
            if stat.S_ISREG(info.st_mode) and info.st_size < offset + size:
                raise FpgaOpenError(
                    path,
                    offset,
                    "window too small",
                    f"device has {info.st_size} bytes, need {offset + size}",
                )
            try:
                mapped = mmap.mmap(
                    fd, size, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE, offset=offset
                )
            except OSError as exc:
                reason = (
                    "permission denied"
                    if exc.errno in (errno.EACCES, errno.EPERM)
                    else ("mmap failed")
                )
                raise FpgaOpenError(path, offset, reason, exc.strerror or str(exc)) from exc
        except BaseException:
            os.close(fd)
            raise
        self._fd: int | None = fd
        self._map: mmap.mmap | None = mapped
        view = memoryview(mapped)
        self._v16: memoryview | None = view.cast("H")
        self._v32: memoryview | None = view.cast("I")
        view.release()

    @property
    def size_bytes(self) -> int:
        """Length of the window [bytes]."""
        return self._size

    @property
    def path(self) -> str:
        """The device file this window maps."""
        return self._path

    def _closed(self, offset: int, width: int) -> RegisterAccessError:
        return RegisterAccessError(offset, width, f"window on {self._path!r} is closed")

    def register_views(self) -> tuple[memoryview, memoryview] | None:
        """The window as 16- and 32-bit cells (index = offset // width), for a driver that
        checked its own offsets once and accesses them every tick (one aligned load or store
        each, without this class's per-access checks). None on a big-endian host (values
        must be swapped) or once closed."""
        if _SWAP or self._v16 is None or self._v32 is None:
            return None
        return self._v16, self._v32

    def read16(self, offset: int) -> int:
        """See :meth:`RegisterWindow.read16`."""
        v = self._v16
        if v is None:
            raise self._closed(offset, 16)
        check_access(offset, 2, self._size)
        value = v[offset >> 1]
        return _swap16(value) if _SWAP else value

    def write16(self, offset: int, value: int) -> None:
        """See :meth:`RegisterWindow.write16`."""
        v = self._v16
        if v is None:
            raise self._closed(offset, 16)
        check_access(offset, 2, self._size)
        check_value(offset, 2, value)
        v[offset >> 1] = _swap16(value) if _SWAP else value

    def read32(self, offset: int) -> int:
        """See :meth:`RegisterWindow.read32`."""
        v = self._v32
        if v is None:
            raise self._closed(offset, 32)
        check_access(offset, 4, self._size)
        value = v[offset >> 2]
        return _swap32(value) if _SWAP else value

    def write32(self, offset: int, value: int) -> None:
        """See :meth:`RegisterWindow.write32`."""
        v = self._v32
        if v is None:
            raise self._closed(offset, 32)
        check_access(offset, 4, self._size)
        check_value(offset, 4, value)
        v[offset >> 2] = _swap32(value) if _SWAP else value

    def close(self) -> None:
        """Unmap and close the device file; idempotent."""
        for name in ("_v16", "_v32"):
            view = getattr(self, name, None)
            if view is not None:
                view.release()
                setattr(self, name, None)
        if getattr(self, "_map", None) is not None:
            self._map.close()
            self._map = None
        if getattr(self, "_fd", None) is not None:
            os.close(self._fd)
            self._fd = None

    def __del__(self) -> None:
        self.close()
