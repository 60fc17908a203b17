"""HARDWARE.md's register map is the driver's: a bring-up engineer reads the doc, the card
gets the constants; they must not drift apart."""

from __future__ import annotations

import re
from pathlib import Path

from racbotd.fpga import hostmot4 as h

DOC = Path(__file__).resolve().parents[2] / "HARDWARE.md"

# register name in the doc's table -> the driver's offset of it (channel 0 for the arrays)
EXPECTED = {
    "Counter n": h.COUNTER_BASE,
    "SecCounter n": h.SEC_COUNTER_BASE,
    "CCR n": h.CCR_BASE,
    "SecCCR n": h.SEC_CCR_BASE,
    "PWMVAL n": h.PWMVAL_BASE,
    "PCR n": h.PCR_BASE,
    "PORTA": h.REG_PORTA,
    "PORTB": h.REG_PORTB,
    "GContReg": h.REG_GCONTREG,
    "GModeReg": h.REG_GMODEREG,
    "IRQDivSel": h.REG_IRQDIVSEL,
    "RATE": h.REG_RATE,
    "WDTimeOut": h.REG_WDTIMEOUT,
    "WDTimer": h.REG_WDTIMER,
    "LEDView": h.REG_LEDVIEW,
}


def _table() -> dict[str, int]:
    rows = {}
    for line in DOC.read_text().splitlines():
        match = re.match(r"\| (0x[0-9A-F]{2})[^|]*\| (16|32) \| ([A-Za-z]+(?: n)?)", line)
        if match:
            rows[match.group(3)] = int(match.group(1), 16)
    return rows


def test_every_register_of_the_doc_sits_at_the_drivers_offset():
    assert _table() == EXPECTED


def test_the_bits_the_doc_names_are_the_drivers():
    text = DOC.read_text()
    assert h.MOTOR_CCR == h.CCR_QUAD_FILTER_4MHZ == 1 << 9 and "9 selects the 4 MHz" in text
    assert h.GCONT_LATCH_ALL_COUNTERS == 1 << 1 and "1 latch all counters" in text
    assert h.GCONT_CLEAR_ALL_PWMS == 1 << 2 and "2 clear all PWMs" in text
    assert h.GCONT_RELOAD_WATCHDOG == 1 << 4 and "4 reload the watchdog" in text
    assert h.GMODE_STOP_ON_WATCHDOG == 1 << 7 and "7 stop on watchdog timeout" in text
    assert h.RUN_MODE == h.GMODE_COUNTER_ENABLE | h.GMODE_PWM_ENABLE | h.GMODE_STOP_ON_WATCHDOG
    assert h.PCR_UNSIGNED == 1 << 2 and "2 selects unsigned mode" in text
