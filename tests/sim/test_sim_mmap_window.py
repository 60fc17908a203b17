"""MmapRegisterWindow on a regular file standing in for the card's BAR, and its error paths."""

from __future__ import annotations

import errno
import mmap
import os

import pytest

from racbotd.fpga import FpgaOpenError, MmapRegisterWindow, RegisterAccessError

PAGE = mmap.ALLOCATIONGRANULARITY


@pytest.fixture
def device(tmp_path):
    path = tmp_path / "resource5"
    path.write_bytes(bytes(2 * PAGE))
    return path


def test_round_trip_is_little_endian_and_reaches_the_file(device):
    with MmapRegisterWindow(str(device), PAGE, 256) as window:
        window.write16(0x60, 0xBEEF)
        window.write32(0x04, 0x12345678)
        assert window.read16(0x60) == 0xBEEF and window.read32(0x04) == 0x12345678
        assert window.read16(0x04) == 0x5678 and window.read16(0x06) == 0x1234
        window.write32(0xFC, 0xFFFFFFFF)
        assert window.read32(0xFC) == 0xFFFFFFFF
    raw = device.read_bytes()
    assert raw[PAGE + 0x60 : PAGE + 0x62] == b"\xef\xbe"
    assert raw[PAGE + 0x04 : PAGE + 0x08] == b"\x78\x56\x34\x12"
    assert raw[:PAGE] == bytes(PAGE)  # the offset was honoured


def test_bounds_alignment_value_and_closed_errors(device):
    window = MmapRegisterWindow(str(device), 0, 256)
    for access, message in [
        (lambda: window.read16(0x61), "misaligned"),
        (lambda: window.read32(0x62), "misaligned"),
        (lambda: window.read32(0x100), "outside"),
        (lambda: window.read16(-2), "outside"),
        (lambda: window.write16(0, 0x10000), "does not fit"),
        (lambda: window.write32(0, -1), "does not fit"),
    ]:
        with pytest.raises(RegisterAccessError, match=message):
            access()
    window.close()
    window.close()  # idempotent
    with pytest.raises(RegisterAccessError, match="closed"):
        window.read16(0)


def test_open_errors_say_what_where_why(device, tmp_path):
    with pytest.raises(FpgaOpenError, match="missing device") as info:
        MmapRegisterWindow(str(tmp_path / "nope"), 0, 256)
    assert info.value.path.endswith("nope") and "lspci" in str(info.value)
    with pytest.raises(FpgaOpenError, match="not page aligned"):
        MmapRegisterWindow(str(device), 0x100, 256)
    with pytest.raises(FpgaOpenError, match="window too small"):
        MmapRegisterWindow(str(device), PAGE, 2 * PAGE)
    with pytest.raises(FpgaOpenError, match="bad window size"):
        MmapRegisterWindow(str(device), 0, 258)


def test_permission_denied_is_reported(device, monkeypatch):
    # Root bypasses file modes, so make the kernel's answer explicit: EACCES from open(2),
    # as a non-root daemon gets it for a sysfs resource file it was not granted.
    def denied(path, flags, mode=0o777):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), path)

    monkeypatch.setattr(os, "open", denied)
    with pytest.raises(FpgaOpenError, match="permission denied") as info:
        MmapRegisterWindow(str(device), 0, 256)
    assert "udev" in str(info.value) and str(device) in str(info.value)
