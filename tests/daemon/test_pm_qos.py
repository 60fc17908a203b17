"""The PM QoS request on /dev/cpu_dma_latency: held by the control loop, refused gracefully."""

from __future__ import annotations

import os
import struct

from racbotd.realtime.process import hold_cpu_dma_latency


def test_the_request_is_the_latency_as_a_native_int32_held_by_an_open_descriptor(tmp_path):
    device = tmp_path / "cpu_dma_latency"  # a file stands in for the character device
    device.write_bytes(b"")
    fd, line = hold_cpu_dma_latency(0, str(device))
    try:
        assert fd is not None and "holding" in line
        assert device.read_bytes() == struct.pack("i", 0)
    finally:
        if fd is not None:
            os.close(fd)


def test_no_request_when_disabled_and_one_line_when_refused(tmp_path):
    assert hold_cpu_dma_latency(-1, str(tmp_path / "never-opened")) == (None, "")
    fd, line = hold_cpu_dma_latency(0, str(tmp_path / "missing"))
    assert fd is None and line.startswith("no PM QoS request") and "missing" in line
