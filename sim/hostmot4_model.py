"""Simulated HOSTMOT-4 card: a :class:`RegisterWindow` with the card's layout and semantics.

The daemon's :class:`~racbotd.fpga.hostmot4.Hostmot4Driver` runs unchanged over this model.
Semantics (register map: :mod:`racbotd.fpga.hostmot4`; behaviour the map does not say is read
from LinuxCNC ``hal_m5i20`` and marked "reading" below):

- Counter0..3 / SecCounter0..3 (channels 0..7): 32-bit, wrap. They count the deltas of the
  encoder positions the robot feeds (:meth:`feed_encoder`) while GModeReg counter enable is
  set and the CCR's local-hold bit is clear. A read returns the live count when CCR bit 3
  (latch on read, "transparent") is set, else the value sampled by the last GContReg
  latch-all (0 before the first latch). Counters are read-only.
- CCR/SecCCR: bits stored as written, except bit 2 which on write clears that counter (self-
  clearing) and on read shows the live index (always 0: no index pulse is modelled); bits 0/1
  read the live A/B phases (Gray code of the position). Index features (bits 4-7, 12-15),
  up/down mode and auto-count are stored but have no effect.
- PWMVAL0..3: 16-bit, stored as written. PCR0..3: bit 0 enable, 1 interlace (no effect on
  the average duty), 2 unsigned mode, 4 direction (input in unsigned mode), 3 live output
  (read-only, reads 1 when the channel's output duty is non-zero).
- Output of channel k, as the bridge sees it (:meth:`pwm_output`): zero and the bridge
  disabled (ENA low, the motor coasts) unless GModeReg PWM enable AND PCR enable AND the
  watchdog has not tripped. Signed mode: direction = sign bit, magnitude = the top 10 of the
  15 magnitude bits of the two's-complement word, ``((-word) & 0x7FFF) >> 5`` for a negative
  word, so -32768 wraps to magnitude 0 (reading: the card negates in 16 bits), and the duty is
  magnitude / 1024 (a 10-bit compare against a 0..1023 ramp: 1023 is 99.9 %). Unsigned mode:
  magnitude = word >> 6, direction from PCR bit 4.
- PORTA/PORTB (24 bit) with DDR (1 = output): a read returns output bits from the data
  register and input bits from :meth:`set_port_inputs`; bits above 23 read 0.
- GContReg (write-only): bit 0 clears all counters, 1 latches all counters, 2 clears all
  PWMVALs to 0, 3 clears the IRQ, 4 reloads WDTimer from WDTimeOut. Nothing is stored.
- GModeReg: bits 0, 1, 2, 3, 5, 7 read/write; 4 and 6 (IRQ status) read 0 (no IRQ model).
- IRQDivSel, RATE, WDTimeOut, LEDView: stored. WDTimer (read-only): counts down 1 per us of
  simulated time in :meth:`advance`, stops at 0.
- Watchdog trip (reading of hal_m5i20, whose recovery path reloads the watchdog and then
  sets GModeReg's PWM enable again): when WDTimer reaches 0 with SOT set, the card clears
  GModeReg bit 1 (global PWM enable), so all outputs are cut and STAY cut until the host
  reloads the watchdog AND sets the PWM enable again. PWMVALs keep their contents.

Strict on purpose: an offset that is not a register, a register accessed at the wrong width,
a read of GContReg, a write of a counter or WDTimer, a misaligned or out-of-window offset, or
a value that does not fit raises :class:`RegisterAccessError`. Real hardware would silently
return garbage or ignore the access; in simulation such an access is always a driver bug.

Fault injection for tests: :meth:`inject_fault` (make reads or writes raise),
:meth:`freeze_counter`, :meth:`glitch_counter`.
"""

from __future__ import annotations

from collections.abc import Callable

from racbotd.fpga import hostmot4 as hm
from racbotd.fpga.window import RegisterAccessError, RegisterWindow, check_access, check_value

__all__ = ["SimulatedHostmot4"]

_M32 = 0xFFFFFFFF
_PORT_MASK = 0xFFFFFF
_GMODE_RW = (
    hm.GMODE_COUNTER_ENABLE
    | hm.GMODE_PWM_ENABLE
    | hm.GMODE_LATCH_ON_IRQ
    | hm.GMODE_STOP_ON_MISSED_IRQ
    | hm.GMODE_IRQ_MASK
    | hm.GMODE_STOP_ON_WATCHDOG
)
_PCR_RW = hm.PCR_ENABLE | hm.PCR_INTERLACE | hm.PCR_UNSIGNED | hm.PCR_DIRECTION
_CCR_RW = 0xFFFF & ~(hm.CCR_LIVE_A | hm.CCR_LIVE_B | hm.CCR_LOCAL_CLEAR)
_GRAY = (0, 1, 3, 2)  # quadrature phase (A | B << 1) for position mod 4
_WINDOW_BYTES = 0x100


class SimulatedHostmot4(RegisterWindow):
    """Register model of one HOSTMOT-4 card. Deterministic; time only moves in :meth:`advance`.

    Args:
        size_bytes: window length (>= 0xD0; 256 as a real BAR window would be at least).
        on_port_change: called with (port "A"/"B", output bits) whenever a port's driven
            outputs change (the robot stamps kicker pulses with it).
    """

    __slots__ = (
        "_ccr",
        "_closed",
        "_count",
        "_ddr",
        "_faults",
        "_frozen",
        "_gmode",
        "_in",
        "_irqdiv",
        "_latched",
        "_ledview",
        "_on_port",
        "_out",
        "_pcr",
        "_pos",
        "_pwmval",
        "_r16",
        "_r32",
        "_rate",
        "_size",
        "_w16",
        "_w32",
        "_wd_timeout",
        "_wd_timer_us",
        "_wd_tripped",
        "access_count",
    )

    def __init__(
        self,
        size_bytes: int = _WINDOW_BYTES,
        on_port_change: Callable[[str, int], None] | None = None,
    ) -> None:
        if size_bytes < 0xD0 or size_bytes % 4:
            raise ValueError("size_bytes must be a multiple of 4 and cover 0x00..0xCF")
        self._size = size_bytes
        self._closed = False
        self._on_port = on_port_change
        self._count = [0] * 8
        self._latched = [0] * 8
        self._pos = [0] * 8
        self._frozen = [False] * 8
        self._ccr = [0] * 8
        self._pwmval = [0] * 4
        self._pcr = [0] * 4
        self._out = [0, 0]  # port data registers A, B
        self._ddr = [0, 0]
        self._in = [0, 0]
        self._gmode = 0
        self._irqdiv = 0
        self._rate = 0
        self._wd_timeout = 0
        self._wd_timer_us = 0.0
        self._wd_tripped = False
        self.watchdog_cuts_outputs = True
        """False: a wiring fault, the bridges' enable does not go through the card's watchdog:
        the card trips (its registers say so) but the bridges go on following PWMVAL."""
        self._ledview = 0
        self._faults: dict[tuple[str, int | None], int] = {}
        self.access_count = 0
        r16: dict[int, Callable[[int], int]] = {}
        w16: dict[int, Callable[[int, int], None]] = {}
        r32: dict[int, Callable[[int], int]] = {}
        w32: dict[int, Callable[[int, int], None]] = {}
        for ch in range(8):
            base = hm.COUNTER_BASE if ch < 4 else hm.SEC_COUNTER_BASE
            cbase = hm.CCR_BASE if ch < 4 else hm.SEC_CCR_BASE
            r32[base + 4 * (ch % 4)] = lambda _o, c=ch: self._read_counter(c)
            r16[cbase + 2 * (ch % 4)] = lambda _o, c=ch: self._read_ccr(c)
            w16[cbase + 2 * (ch % 4)] = lambda _o, v, c=ch: self._write_ccr(c, v)
        for ch in range(4):
            r16[hm.PWMVAL_BASE + 2 * ch] = lambda _o, c=ch: self._pwmval[c]
            w16[hm.PWMVAL_BASE + 2 * ch] = lambda _o, v, c=ch: self._pwmval.__setitem__(c, v)
            r16[hm.PCR_BASE + 2 * ch] = lambda _o, c=ch: self._read_pcr(c)
            w16[hm.PCR_BASE + 2 * ch] = lambda _o, v, c=ch: self._pcr.__setitem__(c, v & _PCR_RW)
        for port, (data, ddr) in enumerate(
            ((hm.REG_PORTA, hm.REG_PORTA_DDR), (hm.REG_PORTB, hm.REG_PORTB_DDR))
        ):
            r32[data] = lambda _o, p=port: self._read_port(p)
            w32[data] = lambda _o, v, p=port: self._write_port(p, v, None)
            r32[ddr] = lambda _o, p=port: self._ddr[p]
            w32[ddr] = lambda _o, v, p=port: self._write_port(p, None, v)
        w16[hm.REG_GCONTREG] = lambda _o, v: self._gcont(v)
        r16[hm.REG_GMODEREG] = lambda _o: self._gmode
        w16[hm.REG_GMODEREG] = lambda _o, v: self._write_gmode(v)
        r16[hm.REG_IRQDIVSEL] = lambda _o: self._irqdiv
        w16[hm.REG_IRQDIVSEL] = lambda _o, v: setattr(self, "_irqdiv", v)
        r16[hm.REG_RATE] = lambda _o: self._rate
        w16[hm.REG_RATE] = lambda _o, v: setattr(self, "_rate", v)
        r16[hm.REG_WDTIMEOUT] = lambda _o: self._wd_timeout
        w16[hm.REG_WDTIMEOUT] = lambda _o, v: setattr(self, "_wd_timeout", v)
        r16[hm.REG_WDTIMER] = lambda _o: int(self._wd_timer_us)
        r16[hm.REG_LEDVIEW] = lambda _o: self._ledview
        w16[hm.REG_LEDVIEW] = lambda _o, v: setattr(self, "_ledview", v)
        self._r16, self._w16, self._r32, self._w32 = r16, w16, r32, w32

    # --- RegisterWindow ------------------------------------------------------------------------
    @property
    def size_bytes(self) -> int:
        """Length of the window [bytes]."""
        return self._size

    def _refuse(self, offset: int, width: int, write: bool) -> RegisterAccessError:
        if self._closed:
            return RegisterAccessError(offset, width, "register model is closed")
        check_access(offset, width // 8, self._size)  # raises for misaligned / out of window
        other = (self._r32 if width == 16 else self._r16) | (
            self._w32 if width == 16 else self._w16
        )
        if offset in other:
            return RegisterAccessError(offset, width, f"register is {48 - width} bits wide")
        if offset in self._r16 or offset in self._w16 or offset in self._r32:
            return RegisterAccessError(
                offset, width, "register is read-only" if write else "register is write-only"
            )
        return RegisterAccessError(offset, width, "no register at this offset")

    def _fault(self, kind: str, offset: int, width: int) -> None:
        for key in ((kind, offset), (kind, None)):
            left = self._faults.get(key)
            if left is not None:
                if left > 1:
                    self._faults[key] = left - 1
                elif left == 1:
                    del self._faults[key]
                raise RegisterAccessError(offset, width, f"injected {kind} fault")

    def read16(self, offset: int) -> int:
        """See :meth:`RegisterWindow.read16`; strict (module docstring)."""
        self.access_count += 1
        if self._faults:
            self._fault("read", offset, 16)
        handler = None if self._closed else self._r16.get(offset)
        if handler is None:
            raise self._refuse(offset, 16, False)
        return handler(offset)

    def write16(self, offset: int, value: int) -> None:
        """See :meth:`RegisterWindow.write16`; strict (module docstring)."""
        self.access_count += 1
        if self._faults:
            self._fault("write", offset, 16)
        handler = None if self._closed else self._w16.get(offset)
        if handler is None:
            raise self._refuse(offset, 16, True)
        if not 0 <= value <= 0xFFFF:
            check_value(offset, 2, value)
        handler(offset, value)

    def read32(self, offset: int) -> int:
        """See :meth:`RegisterWindow.read32`; strict (module docstring)."""
        self.access_count += 1
        if self._faults:
            self._fault("read", offset, 32)
        handler = None if self._closed else self._r32.get(offset)
        if handler is None:
            raise self._refuse(offset, 32, False)
        return handler(offset)

    def write32(self, offset: int, value: int) -> None:
        """See :meth:`RegisterWindow.write32`; strict (module docstring)."""
        self.access_count += 1
        if self._faults:
            self._fault("write", offset, 32)
        handler = None if self._closed else self._w32.get(offset)
        if handler is None:
            raise self._refuse(offset, 32, True)
        if not 0 <= value <= _M32:
            check_value(offset, 4, value)
        handler(offset, value)

    def close(self) -> None:
        """Refuse further accesses (the model's state stays inspectable)."""
        self._closed = True

    # --- register behaviour ----------------------------------------------------------------
    def _read_counter(self, ch: int) -> int:
        return self._count[ch] if self._ccr[ch] & hm.CCR_LATCH_ON_READ else self._latched[ch]

    def _read_ccr(self, ch: int) -> int:
        return self._ccr[ch] | _GRAY[self._pos[ch] & 3]

    def _write_ccr(self, ch: int, value: int) -> None:
        if value & hm.CCR_LOCAL_CLEAR:
            self._count[ch] = 0
        self._ccr[ch] = value & _CCR_RW

    def _read_pcr(self, ch: int) -> int:
        live = hm.PCR_LIVE_OUTPUT if self.pwm_output(ch)[0] != 0.0 else 0
        return self._pcr[ch] | live

    def _read_port(self, p: int) -> int:
        ddr = self._ddr[p]
        return (self._out[p] & ddr) | (self._in[p] & ~ddr & _PORT_MASK)

    def _write_port(self, p: int, data: int | None, ddr: int | None) -> None:
        before = self._out[p] & self._ddr[p]
        if data is not None:
            self._out[p] = data & _PORT_MASK
        if ddr is not None:
            self._ddr[p] = ddr & _PORT_MASK
        after = self._out[p] & self._ddr[p]
        if after != before and self._on_port is not None:
            self._on_port("AB"[p], after)

    def _gcont(self, value: int) -> None:
        if value & hm.GCONT_CLEAR_ALL_COUNTERS:
            for ch in range(8):
                self._count[ch] = 0
        if value & hm.GCONT_LATCH_ALL_COUNTERS:
            self._latched[:] = self._count
        if value & hm.GCONT_CLEAR_ALL_PWMS:
            self._pwmval[:] = (0, 0, 0, 0)
        if value & hm.GCONT_RELOAD_WATCHDOG:
            self._wd_timer_us = float(self._wd_timeout)
            self._wd_tripped = False

    def _write_gmode(self, value: int) -> None:
        self._gmode = value & _GMODE_RW

    # --- simulation side -------------------------------------------------------------------
    def reset_encoder(self, channel: int, position_counts: int) -> None:
        """Power-up: the counter shows ``position_counts`` (mod 2**32), no delta counted."""
        self._pos[channel] = position_counts
        self._count[channel] = position_counts & _M32

    def feed_encoder(self, channel: int, position_counts: int) -> None:
        """The encoder of ``channel`` is now at ``position_counts`` (unbounded integer); the
        counter counts the delta if counting is enabled (global enable, no local hold, not
        frozen by fault injection)."""
        delta = position_counts - self._pos[channel]
        self._pos[channel] = position_counts
        if (
            delta
            and self._gmode & hm.GMODE_COUNTER_ENABLE
            and not self._ccr[channel] & hm.CCR_LOCAL_HOLD
            and not self._frozen[channel]
        ):
            self._count[channel] = (self._count[channel] + delta) & _M32

    def advance(self, dt_s: float) -> None:
        """Let ``dt_s`` of simulated time pass: the watchdog counts down, and trips at 0."""
        t = self._wd_timer_us
        if t > 0.0:
            t -= dt_s * 1e6
            if t <= 1e-6:
                t = 0.0
            self._wd_timer_us = t
        if t == 0.0 and self._gmode & hm.GMODE_STOP_ON_WATCHDOG and not self._wd_tripped:
            self._wd_tripped = True
            self._gmode &= ~hm.GMODE_PWM_ENABLE

    def watchdog_time_to_trip_s(self) -> float:
        """Simulated time until the watchdog trips [s]; inf if SOT is off or already tripped."""
        if not self._gmode & hm.GMODE_STOP_ON_WATCHDOG or self._wd_tripped:
            return float("inf")
        return self._wd_timer_us * 1e-6

    @property
    def watchdog_tripped(self) -> bool:
        """The watchdog has cut the PWMs since the last reload."""
        return self._wd_tripped

    def pwm_output(self, channel: int) -> tuple[float, bool]:
        """(duty in [-1, 1], bridge enabled) of PWM ``channel`` as the H-bridge sees it."""
        pcr = self._pcr[channel]
        if self._wd_tripped:
            gate = not self.watchdog_cuts_outputs  # a watchdog that does not cut: runs on
        else:
            gate = bool(self._gmode & hm.GMODE_PWM_ENABLE)
        if not (pcr & hm.PCR_ENABLE and gate):
            return 0.0, False
        word = self._pwmval[channel]
        if pcr & hm.PCR_UNSIGNED:
            mag = (word >> 6) / 1024.0
            return (-mag if pcr & hm.PCR_DIRECTION else mag), True
        if word & 0x8000:
            return -((((0x10000 - word) & 0x7FFF) >> 5) / 1024.0), True
        return ((word >> 5) / 1024.0), True

    def port_outputs(self, port: str) -> int:
        """Bits driven by port "A" or "B" (data AND direction)."""
        p = "AB".index(port)
        return self._out[p] & self._ddr[p]

    def set_port_inputs(self, port: str, bits: int) -> None:
        """External levels on the input pins of port "A" or "B"."""
        self._in["AB".index(port)] = bits & _PORT_MASK

    # --- fault injection ---------------------------------------------------------------------
    def inject_fault(self, kind: str, offset: int | None = None, count: int = 1) -> None:
        """Make the next ``count`` reads or writes (``kind`` "read"/"write") at ``offset``
        (None: any offset) raise :class:`RegisterAccessError`; ``count=0``: until cleared."""
        if kind not in ("read", "write"):
            raise ValueError("kind must be 'read' or 'write'")
        self._faults[(kind, offset)] = count

    def clear_faults(self) -> None:
        """Remove every injected access fault."""
        self._faults.clear()

    def freeze_counter(self, channel: int, frozen: bool = True) -> None:
        """A dead encoder: counter ``channel`` stops counting (or counts again)."""
        self._frozen[channel] = frozen

    def glitch_counter(self, channel: int, delta_counts: int) -> None:
        """Noise on the encoder lines: counter ``channel`` jumps by ``delta_counts``."""
        self._count[channel] = (self._count[channel] + delta_counts) & _M32

    # --- inspection (tests) --------------------------------------------------------------------
    def peek(self, name: str, channel: int = 0) -> int:
        """Raw stored value of a register without side effects: "gmode", "wdtimeout",
        "wdtimer", "rate", "ledview", "irqdiv", "pwmval", "pcr", "ccr", "count",
        "latched", "port_a", "ddr_a", "port_b", "ddr_b"."""
        table: dict[str, Callable[[], int]] = {
            "gmode": lambda: self._gmode,
            "wdtimeout": lambda: self._wd_timeout,
            "wdtimer": lambda: int(self._wd_timer_us),
            "rate": lambda: self._rate,
            "ledview": lambda: self._ledview,
            "irqdiv": lambda: self._irqdiv,
            "pwmval": lambda: self._pwmval[channel],
            "pcr": lambda: self._pcr[channel],
            "ccr": lambda: self._ccr[channel],
            "count": lambda: self._count[channel],
            "latched": lambda: self._latched[channel],
            "port_a": lambda: self._out[0],
            "ddr_a": lambda: self._ddr[0],
            "port_b": lambda: self._out[1],
            "ddr_b": lambda: self._ddr[1],
        }
        return table[name]()
