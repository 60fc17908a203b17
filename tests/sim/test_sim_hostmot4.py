"""Register model semantics and the HOSTMOT-4 driver over it (the daemon's code, unchanged)."""

from __future__ import annotations

import pytest

from racbotd.config import FpgaConfig
from racbotd.control import counter_delta
from racbotd.fpga import Hostmot4Driver, RegisterAccessError, RegisterWindow
from racbotd.fpga import hostmot4 as hm
from sim.hostmot4_model import SimulatedHostmot4
from sim.robot import RobotWiring, SimulatedRobot

TICK = 0.001


class SpyWindow(RegisterWindow):
    """Records every access (kind, offset, value) and forwards it to the model."""

    def __init__(self, inner):
        self.inner, self.log = inner, []

    @property
    def size_bytes(self):
        return self.inner.size_bytes

    def read16(self, offset):
        self.log.append(("r16", offset, None))
        return self.inner.read16(offset)

    def write16(self, offset, value):
        self.log.append(("w16", offset, value))
        self.inner.write16(offset, value)

    def read32(self, offset):
        self.log.append(("r32", offset, None))
        return self.inner.read32(offset)

    def write32(self, offset, value):
        self.log.append(("w32", offset, value))
        self.inner.write32(offset, value)

    def close(self):
        self.inner.close()


def test_offsets_match_the_reference_page():
    assert [hm.counter_offset(c) for c in range(4)] == [0x00, 0x04, 0x08, 0x0C]
    assert [hm.ccr_offset(c) for c in range(4)] == [0x40, 0x42, 0x44, 0x46]
    assert [hm.pwmval_offset(c) for c in range(4)] == [0x60, 0x62, 0x64, 0x66]
    assert [hm.pcr_offset(c) for c in range(4)] == [0x80, 0x82, 0x84, 0x86]
    assert (hm.REG_GCONTREG, hm.REG_GMODEREG, hm.REG_WDTIMEOUT, hm.REG_WDTIMER) == (
        0xC0,
        0xC2,
        0xC8,
        0xCA,
    )
    assert (hm.GCONT_LATCH_ALL_COUNTERS, hm.GCONT_CLEAR_ALL_PWMS, hm.GCONT_RELOAD_WATCHDOG) == (
        2,
        4,
        16,
    )
    assert (hm.GMODE_PWM_ENABLE, hm.GMODE_STOP_ON_WATCHDOG, hm.PCR_UNSIGNED) == (2, 0x80, 4)


def test_configure_leaves_the_documented_state():
    cfg = FpgaConfig(pwm_channel_left=2, pwm_channel_right=3, kicker_port="B", kicker_bit=5)
    card = SimulatedHostmot4()
    card.write32(hm.REG_PORTB, 0xFFFFFF)  # a stale high level must not reach the kicker
    spy = SpyWindow(card)
    Hostmot4Driver(spy, cfg).configure()
    assert spy.log[0] == ("w16", hm.REG_GCONTREG, hm.GCONT_CLEAR_ALL_PWMS)  # PWMs first
    assert card.peek("gmode") == (
        hm.GMODE_COUNTER_ENABLE | hm.GMODE_PWM_ENABLE | hm.GMODE_STOP_ON_WATCHDOG
    )
    for ch in (2, 3):
        assert card.peek("pcr", ch) == hm.PCR_ENABLE  # signed (bit 2 clear), enabled
        assert card.peek("pwmval", ch) == 0
        assert card.pwm_output(ch) == (0.0, True)
    assert card.peek("pcr", 0) == 0 and card.pwm_output(0) == (0.0, False)
    for ch in (0, 1):
        assert card.peek("ccr", ch) == hm.CCR_QUAD_FILTER_4MHZ  # latched mode
    assert card.peek("wdtimeout") == 20000 and card.peek("wdtimer") == 20000
    assert card.peek("rate") == 40672
    assert card.peek("ddr_b") & (1 << 5) and not card.port_outputs("B") & (1 << 5)
    kicker_writes = [e for e in spy.log if e[1] == hm.REG_PORTB and e[0] == "w32"]
    ddr_writes = [i for i, e in enumerate(spy.log) if e[1] == hm.REG_PORTB_DDR and e[0] == "w32"]
    assert kicker_writes and spy.log.index(kicker_writes[0]) < ddr_writes[0]  # low, then output


def test_shutdown_clears_pwm_before_anything_else_and_tries_every_step():
    card = SimulatedHostmot4()
    driver = Hostmot4Driver(card, FpgaConfig())
    driver.configure()
    driver.write_pwm(20000, -20000)
    spy = SpyWindow(card)
    Hostmot4Driver(spy, FpgaConfig()).shutdown()
    assert spy.log[0] == ("w16", hm.REG_GCONTREG, hm.GCONT_CLEAR_ALL_PWMS)
    assert spy.log[1:3] == [("w16", 0x60, 0), ("w16", 0x62, 0)]
    assert card.pwm_output(0) == (0.0, False) and card.pwm_output(1) == (0.0, False)
    # A failing window still gets every later step attempted, then the first error raised.
    driver.configure()
    card.inject_fault("write", hm.REG_GCONTREG, count=1)
    with pytest.raises(RegisterAccessError, match="injected"):
        driver.shutdown()
    assert card.peek("pcr", 0) == 0 and not card.peek("gmode") & hm.GMODE_PWM_ENABLE


def test_pwm_word_to_duty_quantisation_and_direction():
    card = SimulatedHostmot4()
    card.write16(hm.REG_GMODEREG, hm.GMODE_PWM_ENABLE)
    card.write16(hm.pcr_offset(0), hm.PCR_ENABLE)
    for word, duty in [
        (0, 0.0),
        (31, 0.0),
        (32, 1 / 1024),
        (32767, 1023 / 1024),
        (16384, 0.5),
        (-32, -1 / 1024),
        (-31, 0.0),
        (-32767, -1023 / 1024),
        (-32768, 0.0),
    ]:
        card.write16(0x60, word & 0xFFFF)
        assert card.pwm_output(0) == (duty, True), word
    card.write16(hm.pcr_offset(0), hm.PCR_ENABLE | hm.PCR_UNSIGNED | hm.PCR_DIRECTION)
    card.write16(0x60, 0x8000)
    assert card.pwm_output(0) == (-0.5, True)
    card.write16(hm.REG_GMODEREG, 0)
    assert card.pwm_output(0) == (0.0, False)


def test_register_model_watchdog_cuts_pwm_and_stays_cut_until_rearmed():
    card = SimulatedHostmot4()
    card.write16(hm.REG_WDTIMEOUT, 1000)
    card.write16(hm.REG_GCONTREG, hm.GCONT_RELOAD_WATCHDOG)
    card.write16(hm.REG_GMODEREG, hm.GMODE_PWM_ENABLE | hm.GMODE_STOP_ON_WATCHDOG)
    card.write16(hm.pcr_offset(1), hm.PCR_ENABLE)
    card.write16(0x62, 16384)
    card.advance(0.0006)
    assert card.read16(hm.REG_WDTIMER) == 400 and card.pwm_output(1) == (0.5, True)
    card.advance(0.0005)
    assert card.read16(hm.REG_WDTIMER) == 0 and card.pwm_output(1) == (0.0, False)
    assert not card.read16(hm.REG_GMODEREG) & hm.GMODE_PWM_ENABLE
    card.write16(hm.REG_GCONTREG, hm.GCONT_RELOAD_WATCHDOG)
    assert card.pwm_output(1) == (0.0, False)  # reload alone does not restart the motors
    card.write16(hm.REG_GMODEREG, hm.GMODE_PWM_ENABLE | hm.GMODE_STOP_ON_WATCHDOG)
    assert card.pwm_output(1) == (0.5, True)
    card.write16(hm.REG_GMODEREG, hm.GMODE_PWM_ENABLE)  # without SOT the timeout is harmless
    card.advance(0.01)
    assert card.pwm_output(1) == (0.5, True)


def test_counters_latched_versus_transparent_and_gcont_actions():
    card = SimulatedHostmot4()
    card.write16(hm.REG_GMODEREG, hm.GMODE_COUNTER_ENABLE)
    card.reset_encoder(0, 100)
    card.feed_encoder(0, 130)
    assert card.read32(0x00) == 0  # latched mode, nothing latched yet
    card.write16(hm.REG_GCONTREG, hm.GCONT_LATCH_ALL_COUNTERS)
    card.feed_encoder(0, 150)
    assert card.read32(0x00) == 130
    card.write16(hm.ccr_offset(0), hm.CCR_LATCH_ON_READ)
    assert card.read32(0x00) == 150
    card.write16(hm.ccr_offset(0), hm.CCR_LATCH_ON_READ | hm.CCR_LOCAL_HOLD)
    card.feed_encoder(0, 170)
    assert card.read32(0x00) == 150  # held
    card.write16(hm.ccr_offset(0), hm.CCR_LATCH_ON_READ | hm.CCR_LOCAL_CLEAR)
    assert card.read32(0x00) == 0 and not card.read16(hm.ccr_offset(0)) & hm.CCR_LOCAL_CLEAR
    card.feed_encoder(0, 169)
    assert card.read32(0x00) == 2**32 - 1  # wraps downwards
    card.write16(hm.REG_GCONTREG, hm.GCONT_CLEAR_ALL_COUNTERS)
    assert card.read32(0x00) == 0
    card.write16(hm.REG_GMODEREG, 0)
    card.feed_encoder(0, 200)
    assert card.read32(0x00) == 0  # counters globally disabled


def test_register_model_is_strict():
    card = SimulatedHostmot4()
    cases = [
        (lambda: card.read16(0x10), "no register"),
        (lambda: card.read16(0x00), "32 bits wide"),
        (lambda: card.read32(0x60), "16 bits wide"),
        (lambda: card.read16(hm.REG_GCONTREG), "write-only"),
        (lambda: card.write32(0x04, 1), "read-only"),
        (lambda: card.write16(hm.REG_WDTIMER, 1), "read-only"),
        (lambda: card.read32(0x02), "misaligned"),
        (lambda: card.read16(0x61), "misaligned"),
        (lambda: card.read16(0x100), "outside"),
        (lambda: card.write16(0x60, 0x10000), "does not fit"),
        (lambda: card.write16(0x60, -1), "does not fit"),
    ]
    for access, message in cases:
        with pytest.raises(RegisterAccessError, match=message):
            access()
    card.close()
    with pytest.raises(RegisterAccessError, match="closed"):
        card.read16(hm.REG_GMODEREG)


def test_fault_injection_hooks():
    card = SimulatedHostmot4()
    card.write16(hm.REG_GMODEREG, hm.GMODE_COUNTER_ENABLE)
    card.inject_fault("read", 0x04, count=2)
    for _ in range(2):
        with pytest.raises(RegisterAccessError, match="injected read"):
            card.read32(0x04)
    assert card.read32(0x04) == 0
    card.inject_fault("write", None, count=0)  # every write, until cleared
    for _ in range(3):
        with pytest.raises(RegisterAccessError):
            card.write16(0x60, 1)
    card.clear_faults()
    card.write16(0x60, 1)
    card.write16(hm.ccr_offset(1), hm.CCR_LATCH_ON_READ)
    card.freeze_counter(1)
    card.feed_encoder(1, 500)
    assert card.read32(0x04) == 0
    card.freeze_counter(1, False)
    card.glitch_counter(1, -3)
    card.feed_encoder(1, 510)
    assert card.read32(0x04) == 7  # -3 (wrapped) + 10


def _configured_robot(fpga=None, wiring=None, power_up=(0, 0), **kw):
    fpga = fpga or FpgaConfig()
    robot = SimulatedRobot(
        wiring=wiring or RobotWiring.matching(fpga), encoder_power_up=power_up, **kw
    )
    driver = Hostmot4Driver(robot.card, fpga)
    driver.configure()
    return robot, driver


@pytest.mark.parametrize("direction", [1, -1], ids=["up-through-2^32", "down-through-0"])
def test_counter_wrap_both_directions_through_the_driver(direction):
    power_up = (2**32 - 500, 2**32 - 500) if direction > 0 else (500, 500)
    robot, driver = _configured_robot(power_up=power_up)
    previous = driver.latch_and_read_counts()
    assert previous == power_up
    total = [0, 0]
    for _ in range(300):
        driver.write_pwm(direction * 20000, direction * 20000)
        driver.reload_watchdog()
        robot.advance(TICK)
        counts = driver.latch_and_read_counts()
        for i in (0, 1):
            total[i] += counter_delta(counts[i], previous[i])
        previous = counts
    assert direction * total[0] > 1000  # more than the distance to the wrap
    assert total == [p - q for p, q in zip(robot.plant.encoder_positions(), (0, 0), strict=True)]
    wrapped = previous[0] < power_up[0] if direction > 0 else previous[0] > power_up[0]
    assert wrapped


def test_polarity_inversion_drives_a_mirrored_motor_forward():
    fpga = FpgaConfig(pwm_invert_right=True, counter_invert_right=True)
    robot, driver = _configured_robot(fpga)
    start = driver.latch_and_read_counts()
    driver.write_pwm(8000, 8000)
    assert robot.card.read16(0x62) == (-8000) & 0xFFFF  # the mirrored motor gets -word
    assert robot.card.pwm_output(1) == (-(8000 >> 5) / 1024, True)
    for _ in range(500):
        driver.reload_watchdog()
        robot.advance(TICK)
    s = robot.state
    assert s.v_mps > 0.05 and abs(s.w_radps) < 1e-9  # both wheels forward: straight line
    end = driver.latch_and_read_counts()
    d_l, d_r = (counter_delta(b, a) for a, b in zip(start, end, strict=True))
    assert d_l > 1000 and d_l == d_r  # the mirrored encoder reads forward too
    # Without the inversion in the driver the same robot spins on the spot.
    robot2, driver2 = _configured_robot(FpgaConfig(), wiring=RobotWiring.matching(fpga))
    driver2.write_pwm(8000, 8000)
    for _ in range(500):
        driver2.reload_watchdog()
        robot2.advance(TICK)
    assert abs(robot2.state.v_mps) < 1e-9 and robot2.state.w_radps < -1.0


def test_no_reload_cuts_pwm_within_the_timeout_and_the_motors_coast():
    robot, driver = _configured_robot()
    driver.write_pwm(30000, 30000)
    driver.reload_watchdog()
    for _ in range(1000):
        robot.advance(TICK)  # the daemon has stalled: no reload
    assert robot.card.watchdog_tripped and driver.watchdog_tripped()
    assert driver.watchdog_remaining_us() == 0
    assert robot.card.pwm_output(0) == (0.0, False)
    s = robot.state
    assert s.current_left_a == 0.0 and s.current_right_a == 0.0  # bridge off: coasting
    # Cut at exactly 20 ms: compare with a robot whose PWM was zeroed (bridge off) there.
    ref, ref_driver = _configured_robot()
    ref_driver.write_pwm(30000, 30000)
    ref_driver.reload_watchdog()
    for _ in range(20):
        ref.advance(TICK)
    ref_driver.shutdown()
    for _ in range(980):
        ref.advance(TICK)
    assert robot.state.x_m == pytest.approx(ref.state.x_m, abs=1e-9)


def test_kicker_pulse_is_recorded_with_simulated_time():
    robot, driver = _configured_robot(FpgaConfig(kicker_port="B", kicker_bit=7))
    for _ in range(10):
        robot.advance(TICK)
    driver.set_kicker(True)
    assert robot.kicker_on and robot.card.port_outputs("B") == 1 << 7
    for _ in range(15):
        robot.advance(TICK)
    driver.set_kicker(False)
    assert not robot.kicker_on
    ((start, end),) = robot.kicker_pulses
    assert start == pytest.approx(0.010) and end == pytest.approx(0.025)


def test_fpga_config_is_strict_and_checks_the_wiring():
    import pydantic

    cfg = FpgaConfig()
    assert (cfg.backend, cfg.watchdog_timeout_us, cfg.window_size_bytes) == ("sim", 20000, 256)
    for bad in (
        {"pwm_channel_left": 1},  # same as right
        {"counter_channel_right": 0},
        {"watchdog_timeout_us": 70000},  # does not fit the 16-bit register
        {"window_size_bytes": 0x80},  # does not cover the map
        {"backend": "mesa"},
        {"kicker_bit": 24},
        {"typo": 1},
    ):
        with pytest.raises(pydantic.ValidationError):
            FpgaConfig(**bad)
