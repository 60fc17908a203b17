"""`racbotd hw-check` (racbotd/bringup/): its verdicts without a card, then the command on a
simulated card process mis-wired by ``sim.wiring_faults`` (independent of the fpga section it
checks against), its refusals, and the card left safe whatever happens.

Card files, control sockets and configurations in tmp_path; every process and thread a test
starts is stopped in a finally; every wait is bounded.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import tomli_w

from racbotd.bringup import hwcheck
from racbotd.bringup.observers import OperatorObserver, SimCardObserver
from racbotd.bringup.verdicts import (
    KickerResult,
    Limits,
    PulseResult,
    RegisterRow,
    Seen,
    Status,
    WatchdogResult,
    effective_duty,
    judge_kicker,
    judge_registers,
    judge_watchdog,
    judge_wheel,
    needs_observation,
    no_load_rate_cps,
    reloaded_by_another,
)
from racbotd.cli import build_parser
from racbotd.config import ControlConfig, FpgaConfig
from racbotd.config_file import load_config
from racbotd.fpga import Hostmot4Driver, MmapRegisterWindow
from racbotd.fpga import hostmot4 as hm
from racbotd.fpga.simcard import SimCardFile
from sim._procs import child_env, stop_process
from sim.card import spawn_card

RUN_TIMEOUT_S = 120.0
"""Bound on one hw-check run (about 6 s on an idle machine)."""
STOP_TIMEOUT_S = 10.0

# --- the verdicts, without a card --------------------------------------------------------------

FPGA = FpgaConfig()
LIMITS = Limits(duty=0.15, expected_rate_cps=28000.0, min_rate_fraction=0.02)
"""moved above 280 counts/s; plausible 560..42000 counts/s."""
DRIVEN = 1300.0
"""A driven wheel's peak rate on the simulated floor [counts/s]."""
DRAGGED = 100.0
"""The undriven wheel's, dragged along by the robot's turn [counts/s]."""


def pulse(wheel, sense, own, other, own_rate=None, other_rate=None, seen=None) -> PulseResult:
    """A pulse whose own/other counters moved ``own``/``other`` counts (rates follow their
    signs: driven if beyond 100 counts, else dragged)."""

    def rate(counts):
        return (DRIVEN if abs(counts) > 100 else DRAGGED) * (1 if counts >= 0 else -1)

    own_rate = rate(own) if own_rate is None else own_rate
    other_rate = rate(other) if other_rate is None else other_rate
    if wheel == "left":
        return PulseResult(wheel, sense, (own, other), (own_rate, other_rate), seen)
    return PulseResult(wheel, sense, (other, own), (other_rate, own_rate), seen)


def seen_turning(wheel, sense) -> Seen:
    """The observer saw ``wheel`` turn at ``sense`` and the other still."""
    return Seen(sense if wheel == "left" else 0, sense if wheel == "right" else 0, "sim", "x")


def by_name(checks):
    return {c.name: c for c in checks}


def test_a_correctly_wired_wheel_passes_all_three_checks():
    checks = judge_wheel(
        "left", [pulse("left", 1, 230, -21), pulse("left", -1, -224, 21)], LIMITS, FPGA
    )
    assert [c.name for c in checks] == ["left counter", "left direction", "left rate"]
    assert all(c.status is Status.PASS for c in checks), checks
    assert "4.6 %" in checks[2].measured  # 1300 of 28000 counts/s


@pytest.mark.parametrize(
    ("seen", "field"),
    [
        (None, None),
        ("backward", "fpga.pwm_invert_left"),  # the wheel turned against its duty
        ("forward", "fpga.counter_invert_left"),  # the wheel was right, its counter is not
    ],
)
def test_counts_against_the_duty_name_the_lead_or_the_counter_as_the_observer_saw(seen, field):
    def observed(sense):
        if seen is None:
            return None
        return seen_turning("left", sense if seen == "forward" else -sense)

    pulses = [
        pulse("left", 1, -230, 21, seen=observed(1)),
        pulse("left", -1, 224, -21, seen=observed(-1)),
    ]
    counter, direction, rate = judge_wheel("left", pulses, LIMITS, FPGA)
    assert counter.passed and rate.passed
    assert direction.status is Status.FAIL and direction.field == field
    if field is None:
        assert set(direction.candidates) == {"fpga.pwm_invert_left", "fpga.counter_invert_left"}
        assert "pwm_invert_left = true" in direction.advice
        assert "counter_invert_left = true" in direction.advice
    else:
        assert direction.candidates == (field,) and f"{field} = true" in direction.advice


def test_the_advice_flips_what_the_configuration_already_says():
    inverted = FpgaConfig(pwm_invert_right=True)
    pulses = [
        pulse("right", 1, -230, 21, seen=seen_turning("right", -1)),
        pulse("right", -1, 224, -21, seen=seen_turning("right", 1)),
    ]
    direction = by_name(judge_wheel("right", pulses, LIMITS, inverted))["right direction"]
    assert direction.field == "fpga.pwm_invert_right"
    assert "fpga.pwm_invert_right = false" in direction.advice


@pytest.mark.parametrize(
    ("turned", "field"),
    [(None, None), ("left", "fpga.counter_channel_left"), ("right", "fpga.pwm_channel_left")],
)
def test_a_pulse_that_moves_the_other_counter_names_the_swap_the_observer_tells(turned, field):
    def observed(sense):
        return None if turned is None else seen_turning(turned, sense)

    pulses = [
        pulse("left", 1, -21, 230, seen=observed(1)),
        pulse("left", -1, 21, -224, seen=observed(-1)),
    ]
    counter, direction, rate = judge_wheel("left", pulses, LIMITS, FPGA)
    assert counter.status is Status.FAIL and counter.field == field
    assert {"fpga.counter_channel_left", "fpga.pwm_channel_left"} <= set(counter.candidates)
    assert direction.status is Status.SKIP
    assert rate.passed  # judged on the counter that did move
    if turned != "right":
        assert "fpga.counter_channel_left = 1, fpga.counter_channel_right = 0" in counter.advice


@pytest.mark.parametrize(
    ("turned", "field"),
    [
        (None, "fpga.counter_channel_left"),
        (True, "fpga.counter_channel_left"),
        (False, "fpga.pwm_channel_left"),
    ],
)
def test_no_counts_blame_the_encoder_unless_the_wheel_was_seen_standing_still(turned, field):
    def observed(sense):
        return None if turned is None else seen_turning("left", sense if turned else 0)

    # the right counter is dragged along (21 counts at 100 counts/s): not a swap
    pulses = [
        pulse("left", 1, 0, -21, seen=observed(1)),
        pulse("left", -1, 0, 21, seen=observed(-1)),
    ]
    counter, direction, rate = judge_wheel("left", pulses, LIMITS, FPGA)
    assert counter.status is Status.FAIL and counter.field == field
    assert direction.status is Status.SKIP and rate.status is Status.SKIP
    text = counter.advice
    assert ("encoder" in text) if turned is not False else ("not driven" in text)


def test_a_wheel_that_counts_one_way_only_fails_its_direction_without_a_field():
    one_way = [pulse("left", 1, 230, 0), pulse("left", -1, 3, 0)]
    direction = by_name(judge_wheel("left", one_way, LIMITS, FPGA))["left direction"]
    assert direction.status is Status.FAIL and direction.field is None and "-d" in direction.advice
    same_sign = [pulse("left", 1, 230, 0), pulse("left", -1, 224, 0)]
    direction = by_name(judge_wheel("left", same_sign, LIMITS, FPGA))["left direction"]
    assert direction.status is Status.FAIL and "same way" in direction.advice


@pytest.mark.parametrize(
    ("peak", "passed", "word"),
    [(1300.0, True, ""), (500.0, False, "slower"), (50000.0, False, "faster")],
)
def test_the_rate_must_be_plausible_against_the_no_load_rate(peak, passed, word):
    pulses = [pulse("left", 1, 2000, 0, own_rate=peak), pulse("left", -1, -2000, 0, own_rate=-peak)]
    rate = by_name(judge_wheel("left", pulses, LIMITS, FPGA))["left rate"]
    assert rate.passed is passed
    if not passed:
        assert rate.field == "control.encoder.counts_per_motor_rev" and word in rate.advice


def test_the_expected_rate_is_the_motors_no_load_speed_at_the_cards_duty():
    assert effective_duty(4915) == 153 / 1024 == effective_duty(-4915)
    assert effective_duty(32767) == 1023 / 1024
    # 12 V * 0.15 / (1 / 48.7 V s/rad) = 87.66 rad/s; * 2048 / 2 pi = 28 573 counts/s
    assert no_load_rate_cps(ControlConfig(), 0.15) == pytest.approx(28573, rel=1e-3)


def test_only_an_ambiguous_pulse_needs_an_observer():
    assert not needs_observation(pulse("left", 1, 230, -21), LIMITS)
    assert needs_observation(pulse("left", 1, -230, 21), LIMITS)
    assert needs_observation(pulse("left", -1, 224, 0), LIMITS)
    assert needs_observation(pulse("left", 1, -21, 230), LIMITS)
    assert needs_observation(pulse("left", 1, 0, 0), LIMITS)


def watchdog_result(coast, tripped_after_s=0.0205, drive=(1100.0, 1100.0)) -> WatchdogResult:
    return WatchdogResult(0.02, tripped_after_s, 0.31, drive, coast, 1.0)


def test_the_watchdog_cuts_when_the_counters_stop_after_the_trip():
    trip, cut = judge_watchdog(watchdog_result((0.0, 5.0)), LIMITS)
    assert trip.passed and cut.passed and "20.5 ms" in trip.measured
    trip, cut = judge_watchdog(watchdog_result((4093.0, 4093.0)), LIMITS)
    assert trip.passed and cut.status is Status.FAIL and "enable wiring" in cut.advice
    trip, cut = judge_watchdog(watchdog_result((0.0, 0.0), tripped_after_s=None), LIMITS)
    assert trip.status is Status.FAIL and cut.status is Status.SKIP
    trip, cut = judge_watchdog(watchdog_result((0.0, 0.0), drive=(0.0, 50.0)), LIMITS)
    assert trip.passed and cut.status is Status.SKIP  # nothing moved: nothing to judge
    # one dead encoder: the other wheel's counter judges
    trip, cut = judge_watchdog(watchdog_result((0.0, 3000.0), drive=(0.0, 1100.0)), LIMITS)
    assert cut.status is Status.FAIL


def test_a_watchdog_kept_alive_by_someone_else_is_told_from_one_left_to_run_out():
    armed = hm.GMODE_PWM_ENABLE | hm.GMODE_STOP_ON_WATCHDOG | hm.GMODE_COUNTER_ENABLE
    reloaded = [(armed, wd) for wd in (19000, 18000, 19500, 18500, 19800)]
    assert reloaded_by_another(reloaded)
    running_out = [(armed, wd) for wd in (15000, 9000, 3000, 0)]
    assert not reloaded_by_another(running_out)
    tripped = [(armed, 5000), (armed & ~hm.GMODE_PWM_ENABLE, 0)]
    assert not reloaded_by_another(tripped)
    not_armed = [(hm.GMODE_COUNTER_ENABLE | hm.GMODE_STOP_ON_WATCHDOG, 0)]
    assert not reloaded_by_another(not_armed)
    assert not reloaded_by_another([])


def test_registers_compare_only_the_bits_that_read_back():
    status_bits = hm.GMODE_MISSED_IRQ | hm.GMODE_IRQ_STATUS
    ok = [RegisterRow("GModeReg", hm.RUN_MODE, hm.RUN_MODE | status_bits, 0xFF & ~status_bits)]
    assert judge_registers(ok).passed
    bad = [RegisterRow("RATE", 40672, 0xFFFF, 0xFFFF)]
    check = judge_registers(bad)
    assert check.status is Status.FAIL and "RATE wrote 0x9ee0 read 0xffff" in check.measured
    assert "fpga.device_path" in check.candidates
    assert judge_registers((), "the watchdog does not run").status is Status.FAIL


def test_the_kicker_bit_must_be_an_output_driven_high_then_low_and_be_seen():
    good = KickerResult("A", 0, 0.002, True, True, True, pulses_seen=1)
    assert judge_kicker(good).passed and "counted 1" in judge_kicker(good).measured
    assert judge_kicker(KickerResult("A", 0, 0.002, True, True, True)).passed  # no observer
    check = judge_kicker(KickerResult("A", 0, 0.002, False, False, True))
    assert check.status is Status.FAIL and "fpga.kicker_bit" in check.candidates
    check = judge_kicker(KickerResult("A", 0, 0.002, True, True, True, pulses_seen=0))
    assert check.status is Status.FAIL and check.field == "fpga.kicker_bit"
    unseen = KickerResult("A", 0, 0.002, True, True, True, pulses_seen=0, observable=False)
    assert judge_kicker(unseen).passed and "not observed" in judge_kicker(unseen).measured


def test_rates_are_differences_over_a_window_across_the_counters_wrap():
    top = (1 << 32) - 50
    samples = [
        (0.01 * i, (top + 30 * i) & 0xFFFFFFFF, (1000 - 2 * i) & 0xFFFFFFFF) for i in range(21)
    ]
    assert hwcheck.net_counts(samples) == (600, -40)
    left, right = hwcheck.peak_rates(samples, 0.05)
    assert left == pytest.approx(3000.0) and right == pytest.approx(-200.0)
    assert hwcheck.recent_rates(samples, 0.1) == pytest.approx((3000.0, -200.0))
    assert hwcheck.recent_rates(samples[:3], 0.1) is None


def test_the_operator_is_asked_only_when_needed_and_may_not_know():
    questions = []
    answers = iter(["maybe", "lb"])

    def ask(prompt):
        questions.append(prompt)
        return next(answers)

    observer = OperatorObserver(ask, io.StringIO())
    assert observer.seen("left", 1, needed=False) is None and not questions
    seen = observer.seen("left", 1, needed=True)
    assert (seen.left, seen.right, seen.source) == (-1, 0, "operator") and len(questions) == 2
    assert seen.detail == "the left wheel turn backward"

    def eof(_prompt):
        raise EOFError

    assert OperatorObserver(eof, io.StringIO()).seen("right", -1, needed=True) is None
    assert OperatorObserver(lambda _p: "?", io.StringIO()).seen("right", 1, True) is None


def test_the_sim_observer_reads_each_wheels_true_travel_from_the_twist():
    pages = iter(
        [
            SimpleNamespace(sim_time_s=t, v_mps=0.02, w_radps=-0.25)  # pivoting on the right
            for t in (0.0, 0.1, 0.2, 0.3)
        ]
    )
    card = SimpleNamespace(info=lambda: next(pages))
    observer = SimCardObserver(card, wheelbase_m=0.15)
    observer.begin()
    observer.sample()
    observer.sample()
    seen = observer.seen("left", 1, needed=False)
    # u_left = 0.02 + 0.25 * 0.075 = 38.75 mm/s for 0.3 s; u_right = 1.25 mm/s: dragged
    assert observer.travel_m[0] == pytest.approx(0.011625)
    assert (seen.left, seen.right) == (1, 0) and "left +11.6 mm" in seen.detail


class TrippingDriver:
    """A driver whose card trips during the drives ``plan`` says (True: this drive is cut
    short, as when hw-check is held up longer than the watchdog timeout)."""

    def __init__(self, plan) -> None:
        self.plan = iter(plan)
        self.tripped = False
        self.words = (0, 0)
        self.configured = 0
        self.shut_down = False

    def configure(self) -> None:
        self.configured += 1
        self.tripped = False

    def write_pwm(self, left: int, right: int) -> None:
        if (left, right) != (0, 0) and self.words == (0, 0) and next(self.plan, False):
            self.tripped = True
        self.words = (left, right)

    def reload_watchdog(self) -> None:
        pass

    def latch_and_read_counts(self) -> tuple[int, int]:
        return 0, 0

    def watchdog_tripped(self) -> bool:
        return self.tripped

    def clear_all_pwm(self) -> None:
        self.words = (0, 0)

    def shutdown(self) -> None:
        self.shut_down = True


class ZeroWindow:
    def read16(self, _offset: int) -> int:
        return 0

    def read32(self, _offset: int) -> int:
        return 0


QUICK = hwcheck.Procedure(pulse_s=0.02, coast_s=0.05, min_rate_fraction=0.02, settle_max_s=0.2)


def test_a_pulse_the_watchdog_cut_short_is_repeated_and_a_machine_too_busy_is_reported():
    from racbotd.bringup.observers import NoObserver
    from racbotd.config import RacbotdConfig

    lines = []
    driver = TrippingDriver([True, False])
    session = hwcheck._Session(
        driver, ZeroWindow(), RacbotdConfig(), QUICK, NoObserver(), lines.append
    )
    result = session.pulse("left", 1)
    assert result.wheel == "left" and driver.configured == 1  # re-armed for the second try
    assert sum("cut short by the watchdog" in line for line in lines) == 1

    driver = TrippingDriver([True] * 100)
    checks = hwcheck.run_checks(driver, ZeroWindow(), RacbotdConfig(), QUICK, NoObserver())
    assert [c.name for c in checks] == list(hwcheck.CHECK_NAMES)
    assert checks[0].status is Status.FAIL  # all registers read 0 here
    assert all(c.status is Status.SKIP and "too busy" in c.advice for c in checks[1:])
    assert driver.shut_down and driver.words == (0, 0)


# --- the command on the simulated card -----------------------------------------------------------


def write_config(tmp_path: Path, faults=(), **sections) -> str:
    document = {
        "sim": {
            "truth_url": "",
            "card_path": str(tmp_path / "card"),
            "wiring_faults": list(faults),
        },
        "links": {"control_socket_path": str(tmp_path / "control.sock")},
    }
    for name, values in sections.items():
        document.setdefault(name, {}).update(values)
    path = tmp_path / "racbotd.toml"
    path.write_text(tomli_w.dumps(document))
    return str(path)


@contextlib.asynccontextmanager
async def sim_card(tmp_path: Path, faults=()):
    """A card process mis-wired by ``faults``; yields (config path, card path)."""
    config_path = write_config(tmp_path, faults)
    card_path = str(tmp_path / "card")
    process = await spawn_card(config_path, card_path, log_path=str(tmp_path / "card.log"))
    try:
        yield config_path, card_path
    finally:
        await stop_process(process, STOP_TIMEOUT_S)


async def hw_check(config_path: str, *options: str) -> tuple[int, dict | None]:
    """Run ``racbotd hw-check --json`` in this process (in a thread: the card is another
    process); (exit status, the JSON object or None)."""
    args = build_parser().parse_args(["hw-check", "--config", config_path, "--json", *options])
    out = io.StringIO()
    status = await asyncio.wait_for(
        asyncio.to_thread(hwcheck.hw_check_command, args, out), RUN_TIMEOUT_S
    )
    text = out.getvalue()
    return status, (json.loads(text) if text else None)


def racbotd_cli(*args: str, timeout_s: float = RUN_TIMEOUT_S) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "racbotd.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
        env=child_env(),
    )


def outcome(report: dict) -> dict[str, tuple[str, str | None]]:
    """Every check that did not pass: name -> (status, field)."""
    return {c["name"]: (c["status"], c["field"]) for c in report["checks"] if not c["passed"]}


def assert_card_safe(card_path: str) -> None:
    """PWMs zero, global PWM off, bridges off: what hw-check leaves whatever happened."""
    window = MmapRegisterWindow(card_path, 0, 256)
    try:
        assert window.read16(hm.pwmval_offset(0)) == window.read16(hm.pwmval_offset(1)) == 0
        assert not window.read16(hm.REG_GMODEREG) & hm.GMODE_PWM_ENABLE
    finally:
        window.close()
    with SimCardFile(card_path) as card:
        deadline = time.monotonic() + 5.0
        while (info := card.info()).bridges_enabled and time.monotonic() < deadline:
            time.sleep(0.005)
        assert info.bridges_enabled == 0 and info.duty_left == info.duty_right == 0.0


@pytest.mark.asyncio
async def test_a_correctly_wired_robot_passes_every_check_even_on_a_card_left_armed(tmp_path):
    async with sim_card(tmp_path) as (config_path, card_path):
        # a host that armed the card and died (a killed daemon): not refused, it runs out
        window = MmapRegisterWindow(card_path, 0, 256)
        try:
            Hostmot4Driver(window, load_config(config_path).fpga).configure()
        finally:
            window.close()
        result = await asyncio.to_thread(racbotd_cli, "hw-check", "--config", config_path)
        assert result.returncode == 0, result.stdout + result.stderr
        table = [line for line in result.stdout.splitlines() if line[:4] in STATUSES]
        assert [line.split("  ")[1].strip() for line in table] == list(hwcheck.CHECK_NAMES)
        assert all(line.startswith("PASS  ") for line in table), result.stdout
        assert "observer: the simulated card's information page" in result.stdout
        assert result.stdout.endswith("10 of 10 checks passed\n")
        assert "GModeReg 0x0081" in result.stdout  # armed by the dead host, then tripped
        assert "pulse: left wheel forward" in result.stderr
        assert_card_safe(card_path)


STATUSES = ("PASS", "FAIL", "SKIP")

FAULTS = {
    # fault: {check that must not pass: (status, the config field it names)}
    "pwm_inverted_left": {"left direction": ("FAIL", "fpga.pwm_invert_left")},
    "counter_inverted_right": {"right direction": ("FAIL", "fpga.counter_invert_right")},
    "counter_channels_swapped": {
        "left counter": ("FAIL", "fpga.counter_channel_left"),
        "left direction": ("SKIP", None),
        "right counter": ("FAIL", "fpga.counter_channel_right"),
        "right direction": ("SKIP", None),
    },
    "pwm_channels_swapped": {
        "left counter": ("FAIL", "fpga.pwm_channel_left"),
        "left direction": ("SKIP", None),
        "right counter": ("FAIL", "fpga.pwm_channel_right"),
        "right direction": ("SKIP", None),
    },
    "encoder_dead_left": {
        "left counter": ("FAIL", "fpga.counter_channel_left"),
        "left direction": ("SKIP", None),
        "left rate": ("SKIP", None),
    },
    "encoder_dead_right": {
        "right counter": ("FAIL", "fpga.counter_channel_right"),
        "right direction": ("SKIP", None),
        "right rate": ("SKIP", None),
    },
    "watchdog_does_not_cut": {"watchdog cut": ("FAIL", None)},
}
WITHOUT_OBSERVER = {
    # a second run without an observer: the ambiguity is reported with every candidate
    "pwm_inverted_left": (
        "left direction",
        {"fpga.pwm_invert_left", "fpga.counter_invert_left"},
    ),
    "counter_channels_swapped": (
        "left counter",
        {
            "fpga.counter_channel_left",
            "fpga.counter_channel_right",
            "fpga.pwm_channel_left",
            "fpga.pwm_channel_right",
        },
    ),
}


class SlowOperator(io.StringIO):
    """stdin of an operator who saw the left wheel turn backward for +d and forward for -d,
    and answers each question after longer than the watchdog timeout (the card trips
    meanwhile: the next pulse must re-arm it)."""

    def __init__(self) -> None:
        super().__init__("lb\nlf\n")
        self.questions = 0

    def readline(self, *args) -> str:
        self.questions += 1
        time.sleep(0.1)
        return super().readline(*args)


@pytest.mark.asyncio
@pytest.mark.parametrize(
    "fault",
    # two or three runs on one card (about 12-16 s, over 20 s on a loaded machine): slow
    [
        pytest.param(f, marks=pytest.mark.slow) if f in WITHOUT_OBSERVER else f
        for f in sorted(FAULTS)
    ],
)
async def test_each_wiring_fault_fails_exactly_its_check_naming_the_field(
    tmp_path, fault, monkeypatch
):
    operator = SlowOperator()
    monkeypatch.setattr(sys, "stdin", operator)
    async with sim_card(tmp_path, [fault]) as (config_path, card_path):
        status, report = await hw_check(config_path)
        assert status == 1, report
        assert report["observer"] == "sim"
        assert outcome(report) == FAULTS[fault], json.dumps(report["checks"], indent=1)
        assert_card_safe(card_path)
        if fault == "pwm_inverted_left":  # the operator answers, slower than the watchdog
            status, report = await hw_check(config_path, "--observer", "operator")
            assert status == 1 and report["observer"] == "operator"
            assert outcome(report) == FAULTS[fault], json.dumps(report["checks"], indent=1)
            assert operator.questions == 2  # the two left pulses only: the rest was clear
            assert_card_safe(card_path)
        if fault in WITHOUT_OBSERVER:
            name, candidates = WITHOUT_OBSERVER[fault]
            status, report = await hw_check(config_path, "--observer", "none")
            assert status == 1 and report["observer"] == "none"
            assert set(outcome(report)) == set(FAULTS[fault])
            check = next(c for c in report["checks"] if c["name"] == name)
            assert check["status"] == "FAIL" and check["field"] is None, check
            assert set(check["candidates"]) == candidates, check
            assert_card_safe(card_path)


class Reloader:
    """A second host (as a running daemon): configures the card and reloads it every ms."""

    def __init__(self, card_path: str, config_path: str) -> None:
        self.window = MmapRegisterWindow(card_path, 0, 256)
        self.driver = Hostmot4Driver(self.window, load_config(config_path).fpga)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.driver.write_pwm(0, 0)
            self.driver.reload_watchdog()
            time.sleep(0.001)

    def __enter__(self) -> Reloader:
        self.driver.configure()
        self._thread.start()
        return self

    def stop_reloading(self) -> None:
        self._stop.set()
        self._thread.join(STOP_TIMEOUT_S)

    def __exit__(self, *_exc: object) -> None:
        self.stop_reloading()
        self.driver.shutdown()
        self.window.close()


@pytest.mark.asyncio
async def test_a_card_another_process_keeps_reloading_is_refused_untouched(tmp_path, capsys):
    async with sim_card(tmp_path) as (config_path, card_path):
        with SimCardFile(card_path) as card, Reloader(card_path, config_path) as other:
            await asyncio.sleep(0.05)
            before = card.info()
            status, report = await hw_check(config_path)
            after = card.info()
            # once the other host falls silent, its watchdog runs out: no longer refused
            other.stop_reloading()
            samples = hwcheck.watchdog_samples(other.window, 20000)
            assert not hwcheck.reloaded_by_another(samples), samples[-3:]
        assert status == 2 and report is None
        err = capsys.readouterr().err
        assert "refused: the card is being driven by another process" in err
        assert "stop racbotd first" in err and err.count("\n") == 1
        # hw-check drove nothing: its watchdog check would have tripped the card, its kicker
        # check pulsed the kicker
        assert before.watchdog_trips == after.watchdog_trips == 0
        assert after.duty_left == after.duty_right == 0.0 and after.kicker_pulses == 0


@pytest.mark.asyncio
async def test_a_daemon_on_the_control_socket_is_refused_before_the_card_is_opened(tmp_path):
    async with sim_card(tmp_path) as (config_path, card_path):
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as daemon:
            daemon.bind(str(tmp_path / "control.sock"))
            daemon.listen(4)
            result = await asyncio.to_thread(racbotd_cli, "hw-check", "--config", config_path)
        assert result.returncode == 2 and result.stdout == ""
        assert result.stderr.strip().splitlines() == [
            f"racbotd hw-check: refused: racbotd answers on its control socket "
            f"{tmp_path / 'control.sock'}: stop racbotd first"
        ]
        window = MmapRegisterWindow(card_path, 0, 256)
        try:  # never configured: RATE and WDTimeOut still at their power-up 0
            assert window.read16(hm.REG_RATE) == window.read16(hm.REG_WDTIMEOUT) == 0
        finally:
            window.close()
        # a stale socket file (nobody listening) is not a daemon
        assert hwcheck.daemon_answers(str(tmp_path / "control.sock")) is None


def test_no_card_bad_config_and_no_device_exit_2_with_one_clear_line(tmp_path):
    config_path = write_config(tmp_path)
    result = racbotd_cli("--config", config_path, "hw-check")  # --config before it, too
    assert result.returncode == 2
    assert result.stderr.strip() == (
        f"racbotd hw-check: refused: no simulated card at {tmp_path / 'card'}: start "
        f"`racbot-sim card --config {config_path}`"
    )
    bad = tmp_path / "bad.toml"
    bad.write_text("[fpga]\npwm_invert_left = 3\n")
    result = racbotd_cli("hw-check", "--config", str(bad))
    check = racbotd_cli("check-config", str(bad))
    assert result.returncode == check.returncode == 2 and result.stderr == check.stderr
    assert "fpga.pwm_invert_left" in result.stderr
    config_path = write_config(
        tmp_path, fpga={"backend": "hostmot4", "device_path": str(tmp_path / "no-such-bar")}
    )
    result = racbotd_cli("hw-check", "--config", config_path, "--json")
    assert result.returncode == 2 and "cannot open the card" in result.stderr
    assert "missing device" in result.stderr and result.stdout == ""


class Interrupting:
    """An observer that presses Ctrl-C after ``after`` samples (in the middle of a pulse)."""

    name = "none"
    description = "test"

    def __init__(self, after: int) -> None:
        self.left = after

    def begin(self) -> None:
        pass

    def sample(self) -> None:
        self.left -= 1
        if self.left == 0:
            raise KeyboardInterrupt

    def seen(self, wheel, sense, needed):
        return None

    def card_steps(self):
        return None

    def kicker_pulses(self):
        return None


@pytest.mark.asyncio
async def test_an_interrupted_check_leaves_the_card_safe(tmp_path):
    async with sim_card(tmp_path) as (config_path, card_path):
        config = load_config(config_path)
        window = MmapRegisterWindow(card_path, 0, 256)
        try:
            driver = Hostmot4Driver(window, config.fpga)
            with SimCardFile(card_path) as card:
                procedure = hwcheck.Procedure(min_rate_fraction=0.02)

                # in this thread (a KeyboardInterrupt through asyncio would stop pytest); it
                # comes at the 20th sample, 0.1 s into the first pulse
                with pytest.raises(KeyboardInterrupt):
                    hwcheck.run_checks(driver, window, config, procedure, Interrupting(20))
                assert card.info().steps > 0
        finally:
            window.close()
        assert_card_safe(card_path)


@pytest.mark.asyncio
async def test_sigterm_during_a_pulse_clears_the_outputs_and_exits_143(tmp_path):
    async with sim_card(tmp_path) as (config_path, card_path):
        process = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "racbotd.cli",
            "hw-check",
            "--config",
            config_path,
            "--pulse",
            "3",
            stdout=asyncio.subprocess.DEVNULL,
            stderr=asyncio.subprocess.PIPE,
            env=child_env(),
        )
        try:
            async with asyncio.timeout(RUN_TIMEOUT_S):
                while b"pulse: left wheel forward" not in await process.stderr.readline():
                    assert process.returncode is None
                with SimCardFile(card_path) as card:
                    while not card.info().bridges_enabled:  # the pulse reached the bridges
                        await asyncio.sleep(0.005)
                process.send_signal(signal.SIGTERM)
                rest = await process.stderr.read()
                status = await process.wait()
        finally:
            await stop_process(process, STOP_TIMEOUT_S)
        assert status == 143, rest
        assert b"interrupted: PWMs cleared" in rest
        assert_card_safe(card_path)
        assert os.path.exists(card_path)
