"""HOSTMOT-4 driver: the card's register protocol over any :class:`RegisterWindow`.

Register map and bit meanings: the constants below (Mesa 4I65/5I20 HOSTMOT-4, as LinuxCNC's
``hal_m5i20``/REGMAP4E name them); HARDWARE.md tabulates them.

Lifecycle (ros2_control style): :meth:`Hostmot4Driver.configure` once (safe, ordered), then
per control tick :meth:`latch_and_read_counts`, :meth:`write_pwm`, :meth:`reload_watchdog`
(6 register accesses: 1 latch write, 2 counter reads, 2 PWMVAL writes, 1 reload write), and
:meth:`shutdown` at the end or on any fault (PWMs cleared before anything else).

The per-tick methods allocate nothing but the returned tuple: offsets, masks and bound
methods are looked up once in ``__init__``; over the card's mmap (a window offering
``register_views``) they go straight to its 16/32-bit cells, their offsets checked once.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from racbotd.fpga.window import RegisterAccessError, RegisterWindow, check_access

if TYPE_CHECKING:  # pydantic models at type-check time only: the control loop's
    # process never imports pydantic (it gets the validated values as plain attributes)
    from racbotd.config import FpgaConfig

__all__ = [
    "CCR_BASE",
    "CCR_LATCH_ON_READ",
    "CCR_LOCAL_CLEAR",
    "CCR_LOCAL_HOLD",
    "CCR_QUAD_FILTER_4MHZ",
    "COUNTER_BASE",
    "GCONT_CLEAR_ALL_COUNTERS",
    "GCONT_CLEAR_ALL_PWMS",
    "GCONT_CLEAR_IRQ",
    "GCONT_LATCH_ALL_COUNTERS",
    "GCONT_RELOAD_WATCHDOG",
    "GMODE_COUNTER_ENABLE",
    "GMODE_PWM_ENABLE",
    "GMODE_STOP_ON_WATCHDOG",
    "PCR_BASE",
    "PCR_DIRECTION",
    "PCR_ENABLE",
    "PCR_INTERLACE",
    "PCR_LIVE_OUTPUT",
    "PCR_UNSIGNED",
    "PWMVAL_BASE",
    "REG_GCONTREG",
    "REG_GMODEREG",
    "REG_IRQDIVSEL",
    "REG_LEDVIEW",
    "REG_PORTA",
    "REG_PORTA_DDR",
    "REG_PORTB",
    "REG_PORTB_DDR",
    "REG_RATE",
    "REG_WDTIMEOUT",
    "REG_WDTIMER",
    "SEC_CCR_BASE",
    "SEC_COUNTER_BASE",
    "Hostmot4Driver",
    "ccr_offset",
    "counter_offset",
    "pcr_offset",
    "pwm_word_to_register",
    "pwmval_offset",
    "register_to_pwm_word",
]

# --- Register offsets [bytes] -------------------------------------------------------------
COUNTER_BASE = 0x00  # Counter0..3, 32 bit, stride 4
SEC_COUNTER_BASE = 0x20  # SecCounter0..3, 32 bit, stride 4
CCR_BASE = 0x40  # CCR0..3, 16 bit, stride 2
SEC_CCR_BASE = 0x50  # SecCCR0..3, 16 bit, stride 2
PWMVAL_BASE = 0x60  # PWMVAL0..3, 16 bit, stride 2
PCR_BASE = 0x80  # PCR0..3, 16 bit, stride 2
REG_PORTA = 0xA0  # 32 bit (24 I/O bits)
REG_PORTA_DDR = 0xA4  # 32 bit, 1 = output
REG_PORTB = 0xA8
REG_PORTB_DDR = 0xAC
REG_GCONTREG = 0xC0  # 16 bit, write-only, self-clearing actions
REG_GMODEREG = 0xC2  # 16 bit
REG_IRQDIVSEL = 0xC4  # 16 bit
REG_RATE = 0xC6  # 16 bit
REG_WDTIMEOUT = 0xC8  # 16 bit, ~1 us per count
REG_WDTIMER = 0xCA  # 16 bit, read-only, ~us left
REG_LEDVIEW = 0xCC  # 16 bit

# --- CCR bits ------------------------------------------------------------------------------
CCR_LIVE_A = 1 << 0  # read only
CCR_LIVE_B = 1 << 1  # read only
CCR_LOCAL_CLEAR = 1 << 2  # write: clear this counter; read: live index
CCR_LATCH_ON_READ = 1 << 3  # 1 = transparent (read returns the live count)
CCR_INDEX_POLARITY = 1 << 4
CCR_CLEAR_ON_INDEX = 1 << 5
CCR_CLEAR_ONCE = 1 << 6
CCR_INDEX_GATE = 1 << 7
CCR_LOCAL_HOLD = 1 << 8
CCR_QUAD_FILTER_4MHZ = 1 << 9  # 0 = ~11 MHz filter
CCR_UP_DOWN_MODE = 1 << 10  # 0 = quadrature
CCR_AUTO_COUNT = 1 << 11  # test mode
CCR_LATCH_ON_INDEX = 1 << 12
CCR_LATCH_ONCE = 1 << 13
CCR_INDEX_MASK_ENABLE = 1 << 14
CCR_INDEX_MASK_POLARITY = 1 << 15

# --- PCR bits ------------------------------------------------------------------------------
PCR_ENABLE = 1 << 0  # PWM and ENA
PCR_INTERLACE = 1 << 1  # for analog-out use
PCR_UNSIGNED = 1 << 2  # 1 = unsigned mode, 0 = signed (two's complement) mode
PCR_LIVE_OUTPUT = 1 << 3  # read only
PCR_DIRECTION = 1 << 4  # direction output (an input in unsigned mode)

# --- GContReg action bits (write 1 to act, self-clearing) ----------------------------------
GCONT_CLEAR_ALL_COUNTERS = 1 << 0
GCONT_LATCH_ALL_COUNTERS = 1 << 1
GCONT_CLEAR_ALL_PWMS = 1 << 2
GCONT_CLEAR_IRQ = 1 << 3
GCONT_RELOAD_WATCHDOG = 1 << 4

# --- GModeReg bits ---------------------------------------------------------------------------
GMODE_COUNTER_ENABLE = 1 << 0
GMODE_PWM_ENABLE = 1 << 1
GMODE_LATCH_ON_IRQ = 1 << 2
GMODE_STOP_ON_MISSED_IRQ = 1 << 3
GMODE_MISSED_IRQ = 1 << 4  # status
GMODE_IRQ_MASK = 1 << 5
GMODE_IRQ_STATUS = 1 << 6  # status
GMODE_STOP_ON_WATCHDOG = 1 << 7  # SOT

_I_GCONT, _I_GMODE, _I_WDTIMER = REG_GCONTREG >> 1, REG_GMODEREG >> 1, REG_WDTIMER >> 1
"""Their cells in a window's 16-bit view."""
CONFIGURE_SETTLE_S = 0.05
"""How long :meth:`Hostmot4Driver.configure` waits for the watchdog to run after its reload
[s] (the simulated card takes up to one step, 0.5 ms; a busy machine more)."""
CONFIGURE_POLL_S = 0.0002
_MASK32 = 0xFFFFFFFF
_WORD_MIN = -(1 << 15)
_WORD_MAX = (1 << 15) - 1  # also the largest |word| the driver writes (see _invert_word)
_WORD_MASK = (1 << 16) - 1

MOTOR_CCR = CCR_QUAD_FILTER_4MHZ
"""CCR of the motor counters: quadrature, 4 MHz filter (as hal_m5i20), latched mode (bit 3
clear) so that reads return the value sampled by the GContReg latch-all: both wheels at one
instant. No index features (the wheels have no index use)."""
MOTOR_PCR = PCR_ENABLE
"""PCR of the motor channels: signed mode (bit 2 clear), not interlaced, enabled."""
RUN_MODE = GMODE_COUNTER_ENABLE | GMODE_PWM_ENABLE | GMODE_STOP_ON_WATCHDOG
"""GModeReg while running: counters and PWMs globally enabled, stop on watchdog timeout."""


def counter_offset(channel: int) -> int:
    """Byte offset of primary counter ``channel`` (0..3)."""
    return COUNTER_BASE + 4 * channel


def ccr_offset(channel: int) -> int:
    """Byte offset of CCR ``channel`` (0..3)."""
    return CCR_BASE + 2 * channel


def pwmval_offset(channel: int) -> int:
    """Byte offset of PWMVAL ``channel`` (0..3)."""
    return PWMVAL_BASE + 2 * channel


def pcr_offset(channel: int) -> int:
    """Byte offset of PCR ``channel`` (0..3)."""
    return PCR_BASE + 2 * channel


def pwm_word_to_register(word: int) -> int:
    """PWMVAL register pattern of a signed PWM word: signed mode (PCR bit 2 clear) reads
    the register as 16-bit two's complement, so the word is stored modulo 2**16."""
    if not _WORD_MIN <= word <= _WORD_MAX:
        raise ValueError(f"PWM word {word} outside the signed 16-bit range")
    return word & _WORD_MASK


def register_to_pwm_word(register: int) -> int:
    """Inverse of :func:`pwm_word_to_register` (for register models and read-back)."""
    if not 0 <= register <= _WORD_MASK:
        raise ValueError(f"register value {register} outside 16 bits")
    return register - (1 << 16) if register & (1 << 15) else register


def _invert_word(word: int) -> int:
    # -(-32768) does not fit 16 bits; the control core never produces it (full scale 32767).
    return -word if word >= -_WORD_MAX else _WORD_MAX


class Hostmot4Driver:
    """HOSTMOT-4 card driver for the two drive motors, their encoders and the kicker.

    Args:
        window: the register window (real card or register model).
        config: channel mapping, polarities, watchdog and PWM rate.

    Raises (every method): :class:`~racbotd.fpga.window.RegisterAccessError` from the
    window. The caller's fault path must then call :meth:`shutdown` (which tries every step).
    """

    __slots__ = (
        "_cfg",
        "_ctr_l",
        "_ctr_r",
        "_i_ctr_l",
        "_i_ctr_r",
        "_i_pwm_l",
        "_i_pwm_r",
        "_inv_ctr_l",
        "_inv_ctr_r",
        "_inv_pwm_l",
        "_inv_pwm_r",
        "_kick_ddr",
        "_kick_mask",
        "_kick_port",
        "_pwm_l",
        "_pwm_r",
        "_read16",
        "_read32",
        "_v16",
        "_v32",
        "_window",
        "_write16",
        "_write32",
    )

    def __init__(self, window: RegisterWindow, config: FpgaConfig) -> None:
        self._window = window
        self._cfg = config
        self._read16 = window.read16
        self._read32 = window.read32
        self._write16 = window.write16
        self._write32 = window.write32
        self._ctr_l = counter_offset(config.counter_channel_left)
        self._ctr_r = counter_offset(config.counter_channel_right)
        self._pwm_l = pwmval_offset(config.pwm_channel_left)
        self._pwm_r = pwmval_offset(config.pwm_channel_right)
        self._inv_ctr_l = config.counter_invert_left
        self._inv_ctr_r = config.counter_invert_right
        self._inv_pwm_l = config.pwm_invert_left
        self._inv_pwm_r = config.pwm_invert_right
        a = config.kicker_port == "A"
        self._kick_port = REG_PORTA if a else REG_PORTB
        self._kick_ddr = REG_PORTA_DDR if a else REG_PORTB_DDR
        self._kick_mask = 1 << config.kicker_bit
        # The per-tick registers through the window's cells when it offers them (the mmap of
        # the card): offsets checked here once, then one load or store each per access.
        views_of = getattr(window, "register_views", None)
        views = views_of() if callable(views_of) else None
        self._v16: memoryview | None = None
        self._v32: memoryview | None = None
        if views is not None:
            size = window.size_bytes
            for offset in (REG_GCONTREG, REG_GMODEREG, REG_WDTIMER, self._pwm_l, self._pwm_r):
                check_access(offset, 2, size)
            for offset in (self._ctr_l, self._ctr_r):
                check_access(offset, 4, size)
            self._v16, self._v32 = views
        self._i_ctr_l, self._i_ctr_r = self._ctr_l >> 2, self._ctr_r >> 2
        self._i_pwm_l, self._i_pwm_r = self._pwm_l >> 1, self._pwm_r >> 1

    @property
    def config(self) -> FpgaConfig:
        """The configuration this driver was built with."""
        return self._cfg

    # --- lifecycle -------------------------------------------------------------------------
    def configure(self) -> None:
        """Bring the card into the running state, safely and in this order.

        1. GContReg clear-all-PWMs and zero PWMVAL of both motor channels (no stale duty can
           reach the bridge while we configure).
        2. GModeReg = 0: global enables and SOT off while registers are changed.
        3. RATE, WDTimeOut, then GContReg reload watchdog + clear IRQ.
        4. CCR of both motor counters (quadrature, latched mode); PCR of both motor channels
           (signed, enabled: still no output, global PWM enable is off).
        5. Kicker: port bit low first, then its DDR bit to output (no glitch high).
        6. GModeReg = counters + PWMs enabled + SOT; reload the watchdog once more.
        7. WDTimer must read non-zero (the watchdog runs): at once on the card; within one
           of its steps on the simulated card, which samples its registers periodically.
           Waits at most :data:`CONFIGURE_SETTLE_S`, then raises: a card whose watchdog
           does not run would look tripped at the first tick.
        Counters are not cleared: the control step latches its own baseline and differences
        modulo 2**32, so the power-up value does not matter.
        """
        w16, cfg = self._write16, self._cfg
        self.clear_all_pwm()
        w16(REG_GMODEREG, 0)
        w16(REG_RATE, cfg.pwm_rate_register)
        w16(REG_WDTIMEOUT, cfg.watchdog_timeout_us)
        w16(REG_GCONTREG, GCONT_RELOAD_WATCHDOG | GCONT_CLEAR_IRQ)
        for ch in (cfg.counter_channel_left, cfg.counter_channel_right):
            w16(ccr_offset(ch), MOTOR_CCR)
        for ch in (cfg.pwm_channel_left, cfg.pwm_channel_right):
            w16(pcr_offset(ch), MOTOR_PCR)
        self.set_kicker(False)
        ddr = self._read32(self._kick_ddr)
        self._write32(self._kick_ddr, ddr | self._kick_mask)
        w16(REG_GMODEREG, RUN_MODE)
        w16(REG_GCONTREG, GCONT_RELOAD_WATCHDOG)
        deadline = time.monotonic() + CONFIGURE_SETTLE_S
        while self._read16(REG_WDTIMER) == 0:
            if time.monotonic() > deadline:
                raise RegisterAccessError(
                    REG_WDTIMER,
                    16,
                    f"the watchdog does not run {CONFIGURE_SETTLE_S * 1e3:g} ms after a reload "
                    "(WDTimer reads 0): is the card alive?",
                )
            time.sleep(CONFIGURE_POLL_S)

    def shutdown(self) -> None:
        """Fail-safe stop: PWMs cleared FIRST, then channels and global PWM disabled, kicker
        low. Every step is attempted even if an earlier one raised; the first error is
        re-raised at the end. Counters stay enabled (odometry may still be read)."""
        first: BaseException | None = None
        cfg = self._cfg
        steps = (
            self.clear_all_pwm,
            lambda: self._write16(pcr_offset(cfg.pwm_channel_left), 0),
            lambda: self._write16(pcr_offset(cfg.pwm_channel_right), 0),
            lambda: self._write16(REG_GMODEREG, GMODE_COUNTER_ENABLE | GMODE_STOP_ON_WATCHDOG),
            lambda: self.set_kicker(False),
        )
        for step in steps:
            try:
                step()
            except Exception as exc:
                if first is None:
                    first = exc
        if first is not None:
            raise first

    # --- per tick ----------------------------------------------------------------------------
    def latch_and_read_counts(self) -> tuple[int, int]:
        """Latch all counters (one instant), then read (left, right) as unsigned 32-bit
        values, negated modulo 2**32 for an inverted wheel."""
        v16 = self._v16
        if v16 is not None:
            v16[_I_GCONT] = GCONT_LATCH_ALL_COUNTERS
            v32 = self._v32
            assert v32 is not None
            left = v32[self._i_ctr_l]
            right = v32[self._i_ctr_r]
        else:
            self._write16(REG_GCONTREG, GCONT_LATCH_ALL_COUNTERS)
            read32 = self._read32
            left = read32(self._ctr_l)
            right = read32(self._ctr_r)
        if self._inv_ctr_l:
            left = -left & _MASK32
        if self._inv_ctr_r:
            right = -right & _MASK32
        return left, right

    def write_pwm(self, word_left: int, word_right: int) -> None:
        """Write the signed PWM words (left, right) of the control step.

        Raises:
            ValueError: a word outside the signed 16-bit range (a bug upstream).
        """
        if self._inv_pwm_l:
            word_left = _invert_word(word_left)
        if self._inv_pwm_r:
            word_right = _invert_word(word_right)
        v16 = self._v16
        if v16 is not None:
            v16[self._i_pwm_l] = pwm_word_to_register(word_left)
            v16[self._i_pwm_r] = pwm_word_to_register(word_right)
            return
        self._write16(self._pwm_l, pwm_word_to_register(word_left))
        self._write16(self._pwm_r, pwm_word_to_register(word_right))

    def reload_watchdog(self) -> None:
        """Reload WDTimer from WDTimeOut (GContReg bit 4): once per tick, after write_pwm."""
        v16 = self._v16
        if v16 is not None:
            v16[_I_GCONT] = GCONT_RELOAD_WATCHDOG
        else:
            self._write16(REG_GCONTREG, GCONT_RELOAD_WATCHDOG)

    # --- other -----------------------------------------------------------------------------
    def clear_all_pwm(self) -> None:
        """GContReg clear-all-PWMs, then zero both motor PWMVALs explicitly (belt and braces:
        the register then also reads back 0)."""
        self._write16(REG_GCONTREG, GCONT_CLEAR_ALL_PWMS)
        self._write16(self._pwm_l, 0)
        self._write16(self._pwm_r, 0)

    def set_kicker(self, on: bool) -> None:
        """Drive the kicker output bit (read-modify-write of the port data register)."""
        value = self._read32(self._kick_port)
        value = value | self._kick_mask if on else value & ~self._kick_mask
        self._write32(self._kick_port, value & 0xFFFFFF)

    def watchdog_remaining_us(self) -> int:
        """WDTimer: about the microseconds left before the watchdog trips (0: tripped)."""
        return self._read16(REG_WDTIMER)

    def watchdog_tripped(self) -> bool:
        """The card's watchdog has cut the PWMs: SOT set and WDTimer at 0 (hal_m5i20's
        estop-in), or SOT set and the global PWM enable cleared. The second stays true after
        a reload: a trip between a tick's check and its own reload makes WDTimer count again
        while the bridges stay cut until :meth:`configure` re-enables them."""
        v16 = self._v16
        if v16 is not None:
            gmode = v16[_I_GMODE]
            wd_timer = v16[_I_WDTIMER]
        else:
            gmode = self._read16(REG_GMODEREG)
            wd_timer = self._read16(REG_WDTIMER)
        if not gmode & GMODE_STOP_ON_WATCHDOG:
            return False
        return wd_timer == 0 or not gmode & GMODE_PWM_ENABLE
