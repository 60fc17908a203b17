"""The simulated card's file: a HOSTMOT-4 register window plus an information page.

The simulator's card (``racbot-sim card``) runs in a process of its own and offers its
registers the way the robot's card does: as a file the daemon maps with
:class:`~racbotd.fpga.mmap_window.MmapRegisterWindow` and drives with the same
:class:`~racbotd.fpga.hostmot4.Hostmot4Driver`. This module is the contract between the two
sides; it imports nothing of the simulator.

Layout of the file (:data:`CARD_FILE_BYTES`, little-endian)::

    0x0000 .. 0x00FF   the HOSTMOT-4 register window (hostmot4.py names every offset)
    0x1000 .. 0x10FF   the information page (:data:`INFO`, written by the card only)
    0x1100 .. 0x113F   the mailbox (:data:`MAILBOX`, requests to the card: tests, tools)

The information page is guarded by a sequence counter (a seqlock): the card makes it odd
before it writes and even after, so a reader that sees the same even value before and after
its copy has a consistent page. Readers never write it.

The mailbox carries one request at a time: the requester writes the operation and its
arguments, then increments ``request_seq``; the card performs it at its next step and sets
``done_seq`` to the same value (:func:`post_request` waits for that).
"""

from __future__ import annotations

import mmap
import os
import struct
import time
from typing import NamedTuple

__all__ = [
    "CARD_FILE_BYTES",
    "CARD_MAGIC",
    "INFO",
    "INFO_OFFSET",
    "LAYOUT_VERSION",
    "MAILBOX",
    "MAILBOX_OFFSET",
    "REGISTER_WINDOW_BYTES",
    "CardInfo",
    "CardOp",
    "SimCardError",
    "SimCardFile",
]

CARD_MAGIC = b"RACBCARD"
LAYOUT_VERSION = 1
REGISTER_WINDOW_BYTES = 0x100
"""The register window at offset 0 (the daemon maps ``fpga.window_size_bytes`` of it)."""
INFO_OFFSET = 0x1000
MAILBOX_OFFSET = 0x1100
CARD_FILE_BYTES = 0x2000

INFO = struct.Struct(
    "<8s"  # magic
    "I"  # layout version
    "I"  # card pid
    "Q"  # seqlock counter (odd while the card writes)
    "I"  # state: 0 starting, 1 running, 2 stopped
    "I"  # robot id
    "d"  # card step rate [Hz]
    "Q"  # steps taken (the card's heartbeat)
    "d"  # CLOCK_MONOTONIC of the last step [s]
    "d"  # simulated time [s]
    "5d"  # true x [m], y [m], heading [rad] (unwrapped), v [m/s], w [rad/s]
    "2d"  # effective duty at the bridges, left and right [-1, 1] (0 when cut)
    "I"  # bridges enabled: bit 0 left, bit 1 right
    "I"  # watchdog trips so far
    "d"  # CLOCK_MONOTONIC when the card last applied a watchdog reload [s]
    "d"  # CLOCK_MONOTONIC of the step that cut the outputs after the last trip [s]
    "d"  # longest interval between two card steps so far [s]
    "I"  # steps later than 2 card periods
    "I"  # kicker pulses completed
    "d"  # CLOCK_MONOTONIC of the last PWM register change to (0, 0) seen [s]
)
"""The information page (see the field comments); :class:`CardInfo` is its decoded form."""

MAILBOX = struct.Struct("<IIIiq")
"""request_seq, done_seq, operation (:class:`CardOp`), channel, value."""


class CardOp:
    """Mailbox operations (values of the ``operation`` field)."""

    GLITCH_COUNTER = 1
    """Counter ``channel`` jumps by ``value`` counts (noise on the encoder lines)."""
    FREEZE_COUNTER = 2
    """Counter ``channel`` stops counting (``value`` 1) or counts again (0): a dead encoder."""


class CardInfo(NamedTuple):
    """One consistent copy of the information page."""

    magic: bytes
    layout_version: int
    pid: int
    seq: int
    state: int
    robot_id: int
    rate_hz: float
    steps: int
    card_time_s: float
    sim_time_s: float
    x_m: float
    y_m: float
    h_rad: float
    v_mps: float
    w_radps: float
    duty_left: float
    duty_right: float
    bridges_enabled: int
    watchdog_trips: int
    last_reload_s: float
    last_cut_s: float
    max_step_gap_s: float
    late_steps: int
    kicker_pulses: int
    last_pwm_zero_s: float

    @property
    def running(self) -> bool:
        """The card says it is running (it may still have died since: check :attr:`pid`)."""
        return self.state == 1


class SimCardError(OSError):
    """The simulated card's file is missing, not a card, or its card is not running."""


class SimCardFile:
    """Read-only view of a simulated card's information page, and its mailbox.

    Args:
        path: the card file (``sim.card_path``).

    Raises:
        SimCardError: no such file, or not a card file of this layout (the message says
            which, and how to start a card).
    """

    def __init__(self, path: str) -> None:
        self.path = path
        try:
            fd = os.open(path, os.O_RDWR | os.O_CLOEXEC)
        except FileNotFoundError:
            raise SimCardError(
                f"no simulated card at {path}: start one with `racbot-sim card` (or "
                "`racbot-sim robot` for the card and the daemon together)"
            ) from None
        try:
            size = os.fstat(fd).st_size
            if size < CARD_FILE_BYTES:
                raise SimCardError(f"{path} is not a simulated card ({size} bytes)")
            self._map = mmap.mmap(fd, CARD_FILE_BYTES, mmap.MAP_SHARED)
        finally:
            os.close(fd)
        magic, version = struct.unpack_from("<8sI", self._map, INFO_OFFSET)
        if magic != CARD_MAGIC or version != LAYOUT_VERSION:
            self.close()
            raise SimCardError(
                f"{path} is not a simulated card of layout {LAYOUT_VERSION} "
                f"(magic {magic!r}, version {version})"
            )

    def info(self) -> CardInfo:
        """A consistent copy of the information page (retries while the card writes: spins,
        then polls, for at most 0.1 s: a card preempted mid-write on a busy machine, or one
        killed mid-write, whose page stays odd)."""
        m = self._map
        deadline = None
        spins = 0
        while True:
            before = struct.unpack_from("<Q", m, INFO_OFFSET + 16)[0]
            if not before & 1:
                fields = INFO.unpack_from(m, INFO_OFFSET)
                if struct.unpack_from("<Q", m, INFO_OFFSET + 16)[0] == before:
                    return CardInfo(*fields)
            spins += 1
            if spins < 1000:
                continue
            now = time.monotonic()
            if deadline is None:
                deadline = now + 0.1
            elif now > deadline:
                raise SimCardError(f"{self.path}: the information page never settled")
            time.sleep(0.0002)

    def alive(self) -> bool:
        """The card is running and its process exists."""
        info = self.info()
        if not info.running:
            return False
        try:
            os.kill(info.pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True

    def wait_running(self, timeout_s: float) -> CardInfo:
        """Wait until the card runs and has stepped; SimCardError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            info = self.info()
            if info.running and info.steps > 0:
                return info
            if time.monotonic() > deadline:
                raise SimCardError(
                    f"the simulated card at {self.path} is not running (state {info.state}, "
                    f"{info.steps} steps) after {timeout_s:g} s"
                )
            time.sleep(0.005)

    def post_request(self, op: int, channel: int, value: int, timeout_s: float = 2.0) -> None:
        """Ask the card to do ``op`` (:class:`CardOp`) at its next step and wait until done."""
        m = self._map
        seq = struct.unpack_from("<I", m, MAILBOX_OFFSET)[0]
        struct.pack_into("<Iiq", m, MAILBOX_OFFSET + 8, op, channel, value)
        struct.pack_into("<I", m, MAILBOX_OFFSET, (seq + 1) & 0xFFFFFFFF)
        deadline = time.monotonic() + timeout_s
        while struct.unpack_from("<I", m, MAILBOX_OFFSET + 4)[0] != (seq + 1) & 0xFFFFFFFF:
            if time.monotonic() > deadline:
                raise SimCardError(f"the card at {self.path} did not take request {op}")
            time.sleep(0.001)

    def close(self) -> None:
        """Unmap the file; idempotent."""
        m = getattr(self, "_map", None)
        if m is not None:
            m.close()
            self._map = None  # type: ignore[assignment]

    def __enter__(self) -> SimCardFile:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
