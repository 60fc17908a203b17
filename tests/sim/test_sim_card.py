"""The simulated card as a process of its own (``racbot-sim card``, sim/card.py).

A host (the test) maps the card file with the daemon's own MmapRegisterWindow and drives it
with the unchanged Hostmot4Driver, as racbotd will. Real processes, card files in tmp_path,
loopback only, every wait bounded, every process stopped in a finally. The last tests run the
card's step in this process on a made-up clock, for the register semantics that a process
cannot show deterministically.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import tomli_w

from racbotd.config import RacbotdConfig
from racbotd.config_file import load_config
from racbotd.control import counter_delta
from racbotd.fpga import Hostmot4Driver, MmapRegisterWindow, RegisterWindow
from racbotd.fpga import hostmot4 as hm
from racbotd.fpga.simcard import CARD_FILE_BYTES, CardOp, SimCardFile
from sim._procs import child_env, free_port, stop_process
from sim.card import SharedCard, build_robot, create_card_file, spawn_card
from sim.truth import TruthSubscriber

WAIT_S = 10.0
"""Bound on any single wait (a loaded 2-core machine)."""
FORWARD = (16000, 16000)
"""PWM words of both wheels: about half duty, forward."""


def write_config(tmp_path: Path, **sections: dict) -> str:
    base: dict[str, dict] = {"sim": {"truth_url": ""}}
    for name, values in sections.items():
        base.setdefault(name, {}).update(values)
    path = tmp_path / "racbotd.toml"
    path.write_text(tomli_w.dumps(base))
    return str(path)


@contextlib.asynccontextmanager
async def running_card(config_path: str, card_path: str, log_path: Path):
    process = await spawn_card(config_path, card_path, log_path=str(log_path))
    try:
        yield process
    finally:
        await stop_process(process, 10.0)


class Host:
    """What racbotd will be: the card file mapped, the driver over it, a 1 kHz tick."""

    def __init__(self, card_path: str, config_path: str) -> None:
        self.config = load_config(config_path)
        self.window = MmapRegisterWindow(card_path, 0, 256)
        self.driver = Hostmot4Driver(self.window, self.config.fpga)
        self.words = (0, 0)
        self.reloading = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.ticks = 0
        self.max_reload_gap_s = 0.0  # the host's own longest stall between two reloads

    def _run(self) -> None:
        # As the control loop does, where permitted (this thread only): a loaded machine then
        # rarely holds the host up as long as the card's watchdog.
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        driver = self.driver
        last_reload_s = None
        while not self._stop.is_set():
            driver.latch_and_read_counts()
            driver.write_pwm(*self.words)
            if self.reloading.is_set():
                driver.reload_watchdog()
                now = time.monotonic()
                if last_reload_s is not None:
                    self.max_reload_gap_s = max(self.max_reload_gap_s, now - last_reload_s)
                last_reload_s = now
            else:
                last_reload_s = None
            self.ticks += 1
            time.sleep(0.001)

    def start(self, words: tuple[int, int] = FORWARD) -> None:
        self.words = words
        self.reloading.set()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(WAIT_S)
            self._thread = None

    def close(self) -> None:
        self.stop()
        self.window.close()


async def wait_for(predicate, what: str, timeout_s: float = WAIT_S):
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.005)


def deltas(after: tuple[int, int], before: tuple[int, int]) -> tuple[int, int]:
    return counter_delta(after[0], before[0]), counter_delta(after[1], before[1])


# --- the card as a process ---------------------------------------------------------------------


@pytest.mark.asyncio
@pytest.mark.slow
async def test_host_drives_the_card_and_a_silent_host_trips_its_watchdog(tmp_path):
    timeout_us = 60000
    config_path = write_config(
        tmp_path,
        fpga={  # a mirrored left motor on other channels: the card follows the wiring
            "pwm_channel_left": 2,
            "counter_channel_left": 3,
            "pwm_invert_left": True,
            "counter_invert_left": True,
            "watchdog_timeout_us": timeout_us,
        },
    )
    card_path = str(tmp_path / "card")
    async with running_card(config_path, card_path, tmp_path / "card.log"):
        host = Host(card_path, config_path)
        try:
            with SimCardFile(card_path) as card:
                host.driver.configure()
                counts0, info0 = host.driver.latch_and_read_counts(), card.info()
                host.start(FORWARD)
                await asyncio.sleep(1.0)
                host.stop()
                counts1, info1 = host.driver.latch_and_read_counts(), card.info()
                assert host.ticks > 300, host.ticks

                # It drove forward, straight, both encoders counting up as the driver sees them.
                assert info1.x_m - info0.x_m > 0.1
                assert abs(info1.y_m) < 0.01 and abs(info1.h_rad) < 0.05
                left, right = deltas(counts1, counts0)
                assert left > 1000 and right > 1000 and abs(left - right) < 0.1 * right
                assert info1.duty_left < -0.4 and info1.duty_right > 0.4  # the mirrored left
                assert info1.bridges_enabled == 3 and info1.watchdog_trips == 0
                assert not host.driver.watchdog_tripped()
                assert math.isnan(info1.last_cut_s) and math.isnan(info1.last_pwm_zero_s)

                # The host falls silent (as a killed daemon): the card cuts the outputs.
                info = await wait_for(
                    lambda: (i := card.info()).watchdog_trips == 1 and i, "the watchdog trip"
                )
                assert info.bridges_enabled == 0 and info.duty_left == info.duty_right == 0.0
                assert host.driver.watchdog_tripped()
                cut_after_s = info.last_cut_s - info.last_reload_s
                assert timeout_us * 1e-6 - 1e-4 <= cut_after_s <= timeout_us * 1e-6 + 0.005
                assert math.isnan(info.last_pwm_zero_s)  # the registers still hold the PWM

                # Reconfiguring (it clears the PWMs first) and ticking brings the PWM back.
                host.driver.configure()
                await asyncio.sleep(0.01)  # a zero shorter than a card period is not seen
                host.start(FORWARD)
                await asyncio.sleep(0.3)
                info = card.info()
                assert info.bridges_enabled == 3 and info.duty_right > 0.4
                assert not host.driver.watchdog_tripped() and info.watchdog_trips == 1
                assert info.last_pwm_zero_s > info.last_cut_s  # configure's clear was seen
                host.stop()
                host.driver.shutdown()
                stopped = await wait_for(
                    lambda: (i := card.info()).bridges_enabled == 0 and i, "the shutdown"
                )
                assert stopped.watchdog_trips == 1 and stopped.last_pwm_zero_s > info.card_time_s
        finally:
            host.close()


@pytest.mark.asyncio
async def test_a_card_held_up_longer_than_its_watchdog_does_not_blame_the_host(tmp_path):
    config_path = write_config(tmp_path, fpga={"watchdog_timeout_us": 60000})
    card_path = str(tmp_path / "card")
    async with running_card(config_path, card_path, tmp_path / "card.log") as process:
        host = Host(card_path, config_path)
        try:
            with SimCardFile(card_path) as card:
                host.driver.configure()
                host.start(FORWARD)
                await asyncio.sleep(0.2)
                os.kill(process.pid, signal.SIGSTOP)  # the machine holds the card up 0.2 s
                try:
                    await asyncio.sleep(0.2)
                finally:
                    os.kill(process.pid, signal.SIGCONT)
                steps = card.info().steps
                await wait_for(lambda: card.info().steps > steps + 200, "steps after SIGCONT")
                host.stop()
                info = card.info()
        finally:
            host.close()
    gap_s = host.max_reload_gap_s
    if gap_s < 0.055:  # the card's own stall alone: not the host's fault
        assert info.watchdog_trips == 0 and info.bridges_enabled == 3
    elif gap_s > 0.065:  # the host itself stalled past the 60 ms timeout: a true trip
        assert info.watchdog_trips >= 1, gap_s
    assert info.late_steps >= 1 and info.max_step_gap_s >= 0.15
    assert info.x_m > 0.05


@pytest.mark.asyncio
async def test_mailbox_glitches_and_freezes_a_counter(tmp_path):
    config_path = write_config(tmp_path)
    card_path = str(tmp_path / "card")
    async with running_card(config_path, card_path, tmp_path / "card.log"):
        host = Host(card_path, config_path)
        try:
            with SimCardFile(card_path) as card:
                driver = host.driver
                driver.configure()
                host.start((0, 0))  # ticking (a silent host would trip the watchdog), at rest
                before = driver.latch_and_read_counts()
                await asyncio.to_thread(card.post_request, CardOp.GLITCH_COUNTER, 0, 1000)
                assert deltas(driver.latch_and_read_counts(), before) == (1000, 0)

                await asyncio.to_thread(card.post_request, CardOp.FREEZE_COUNTER, 1, 1)
                before = driver.latch_and_read_counts()
                host.words = FORWARD
                await asyncio.sleep(0.3)
                left, right = deltas(driver.latch_and_read_counts(), before)
                assert left > 300 and right == 0  # a dead right encoder

                await asyncio.to_thread(card.post_request, CardOp.FREEZE_COUNTER, 1, 0)
                before = driver.latch_and_read_counts()
                await asyncio.sleep(0.3)
                left, right = deltas(driver.latch_and_read_counts(), before)
                assert left > 300 and right > 300
        finally:
            host.close()


@pytest.mark.asyncio
@pytest.mark.parametrize("loop_cpus", [[-1], []], ids=["loop-pinned", "loop-free"])
@pytest.mark.slow
async def test_the_card_keeps_off_the_control_loops_cpus(tmp_path, loop_cpus):
    """An FPGA costs the control loop's CPU nothing: the simulated card stays off it."""
    allowed = os.sched_getaffinity(0)
    config_path = write_config(tmp_path, scheduler={"cpu_affinity": loop_cpus})
    async with running_card(config_path, str(tmp_path / "card"), tmp_path / "card.log") as card:
        card_cpus = os.sched_getaffinity(card.pid)
    if loop_cpus and len(allowed) > 1:
        assert card_cpus == allowed - {max(allowed)}
    else:  # nothing to keep off (or one CPU only)
        assert card_cpus == allowed


@pytest.mark.asyncio
@pytest.mark.slow
async def test_one_card_per_path_stale_files_replaced_sigterm_cleans_up(tmp_path):
    config_path = write_config(tmp_path)
    card_path = tmp_path / "card"
    card_path.write_bytes(b"not a card")  # stale: not a card file
    first = await spawn_card(config_path, str(card_path), log_path=str(tmp_path / "a.log"))
    second = None
    try:
        with SimCardFile(str(card_path)) as card:
            assert card.info().pid == first.pid and card_path.stat().st_size == CARD_FILE_BYTES
        command = [sys.executable, "-m", "sim.cli", "card", "--config", config_path]
        refused = await asyncio.to_thread(
            subprocess.run,
            [*command, "--path", str(card_path)],
            capture_output=True,
            text=True,
            timeout=60,
            env=child_env(),
        )
        assert refused.returncode == 2, refused.stderr
        message = refused.stderr.strip()
        assert "\n" not in message and str(card_path) in message and str(first.pid) in message
        with SimCardFile(str(card_path)) as card:
            assert card.alive() and card.info().pid == first.pid  # untouched

        first.kill()  # no clean-up at all: the file stays, state running, its pid dead
        await asyncio.wait_for(first.wait(), WAIT_S)
        with SimCardFile(str(card_path)) as card:
            assert card.info().running and not card.alive()
        second = await spawn_card(config_path, str(card_path), log_path=str(tmp_path / "b.log"))
        with SimCardFile(str(card_path)) as card:
            assert card.alive() and card.info().pid == second.pid
        assert await stop_process(second, WAIT_S) == 0
        assert not card_path.exists()
        assert "card stopped" in (tmp_path / "b.log").read_text()
    finally:
        await stop_process(first, WAIT_S)
        if second is not None:
            await stop_process(second, WAIT_S)


@pytest.mark.asyncio
async def test_truth_feed_carries_the_plants_pose(tmp_path):
    port = free_port()
    config_path = write_config(
        tmp_path,
        robot={"id": 3},
        sim={
            "truth_url": f"tcp://127.0.0.1:{port}",
            "truth_rate_hz": 250.0,
            "start_x_m": 0.3,
            "start_y_m": -0.2,
            "start_heading_rad": 0.5,
        },
    )
    card_path = str(tmp_path / "card")
    async with running_card(config_path, card_path, tmp_path / "card.log"):
        subscriber = TruthSubscriber("127.0.0.1", port)
        await subscriber.start()
        try:
            poses = await wait_for(subscriber.latest, "a truth frame")
            with SimCardFile(card_path) as card:
                info = card.info()
        finally:
            await subscriber.stop()
    (pose,) = poses
    assert pose.robot_id == 3 and info.robot_id == 3
    assert (pose.x_m, pose.y_m, pose.heading_rad) == pytest.approx((0.3, -0.2, 0.5), abs=1e-9)
    assert (info.x_m, info.y_m, info.h_rad) == pytest.approx((0.3, -0.2, 0.5), abs=1e-9)


def test_bad_configuration_is_refused_before_anything_starts(tmp_path, capsys):
    from sim.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text("[sim]\ncard_rate_hz = 5\n")
    assert main(["card", "--config", str(bad), "--path", str(tmp_path / "card")]) == 2
    assert "sim.card_rate_hz" in capsys.readouterr().err
    assert not (tmp_path / "card").exists()


# --- the card's step in this process, on a made-up clock ---------------------------------------


class Bench:
    """The card's step by hand on a made-up clock, a host window on the same file, and the
    driver over it (its configure() waits for the card: while it does, the card steps)."""

    def __init__(self, card_path: str) -> None:
        config = RacbotdConfig()
        self.robot = build_robot(config)
        mapped, _inode = create_card_file(card_path, robot_id=0, rate_hz=2000.0)
        self.shared = SharedCard(self.robot, mapped, robot_id=0, rate_hz=2000.0)
        self.window = MmapRegisterWindow(card_path, 0, 256)
        self.driver = Hostmot4Driver(_StepWhileWaiting(self), config.fpga)
        self.t = 100.0
        self.configuring = False
        self.shared.step(self.t)

    def step(self, dt_s: float = 0.0005, count: int = 1) -> None:
        for _ in range(count):
            self.t += dt_s
            self.shared.step(self.t)

    def configure(self) -> None:
        self.configuring = True
        try:
            self.driver.configure()
        finally:
            self.configuring = False

    def close(self) -> None:
        self.window.close()
        self.shared.close()


class _StepWhileWaiting(RegisterWindow):
    def __init__(self, bench: Bench) -> None:
        self._bench = bench
        self._window = bench.window

    @property
    def size_bytes(self) -> int:
        return self._window.size_bytes

    def read16(self, offset: int) -> int:
        value = self._window.read16(offset)
        if value == 0 and offset == hm.REG_WDTIMER and self._bench.configuring:
            self._bench.step()  # configure() polls WDTimer: the card's next step comes
            value = self._window.read16(offset)
        return value

    def write16(self, offset: int, value: int) -> None:
        self._window.write16(offset, value)

    def read32(self, offset: int) -> int:
        return self._window.read32(offset)

    def write32(self, offset: int, value: int) -> None:
        self._window.write32(offset, value)

    def close(self) -> None:
        self._window.close()


@pytest.fixture
def bench(tmp_path):
    bench = Bench(str(tmp_path / "card"))
    try:
        yield bench
    finally:
        bench.close()


def test_register_semantics_through_the_shared_window(bench, caplog):
    driver, window, model, shared = bench.driver, bench.window, bench.robot.card, bench.shared
    bench.configure()
    assert model.peek("gmode") == hm.RUN_MODE and window.read16(hm.REG_GCONTREG) == 0
    assert window.read16(hm.REG_WDTIMER) == driver.config.watchdog_timeout_us

    # CCR bit 2 clears the counter and reads back clear.
    window.write16(hm.ccr_offset(0), hm.MOTOR_CCR | hm.CCR_LOCAL_CLEAR)
    bench.step()
    assert model.peek("count", 0) == 0 and window.read32(hm.counter_offset(0)) == 0
    assert window.read16(hm.ccr_offset(0)) == hm.MOTOR_CCR

    # GContReg clear-all-PWMs reads back 0, so writing the old value again is seen.
    driver.write_pwm(1000, 1000)
    bench.step()
    assert model.peek("pwmval", 0) == 1000
    window.write16(hm.REG_GCONTREG, hm.GCONT_CLEAR_ALL_PWMS)
    bench.step()
    assert model.peek("pwmval", 0) == 0 and window.read16(hm.pwmval_offset(0)) == 0
    assert shared.last_pwm_zero_s == bench.t
    driver.write_pwm(1000, 1000)
    bench.step()
    assert model.peek("pwmval", 0) == 1000

    # A write to a read-only register or to no register is undone and logged.
    with caplog.at_level(logging.WARNING, logger="sim.card"):
        count = window.read32(hm.counter_offset(1))
        window.write32(hm.counter_offset(1), count ^ 0xFF)
        window.write32(0xB0, 7)
        bench.step()
    assert window.read32(hm.counter_offset(1)) == count and window.read32(0xB0) == 0
    assert "read-only register 0x04" in caplog.text and "no register" in caplog.text


def test_a_late_step_with_a_pending_reload_is_the_cards_stall_not_the_hosts(bench):
    driver, shared = bench.driver, bench.shared
    timeout_s = driver.config.watchdog_timeout_us * 1e-6
    bench.configure()
    driver.write_pwm(*FORWARD)
    bench.step()
    # The card is held up 5 timeouts while the host reloads: no trip.
    driver.reload_watchdog()
    bench.step(5 * timeout_s)
    assert shared.watchdog_trips == 0 and shared.stalled_steps == 1 and shared.late_steps == 1
    assert bench.robot.card.pwm_output(0) == (pytest.approx(0.488, abs=0.01), True)
    # Held up inside a step, after it took its time and before it read GContReg: the reload
    # that step applied is the host's too.
    driver.reload_watchdog()
    bench.step()
    bench.step(5 * timeout_s)
    assert shared.watchdog_trips == 0 and shared.stalled_steps == 2
    # The same gap without a reload: the host is silent, the card trips at the timeout.
    bench.step()
    bench.step(5 * timeout_s)
    assert shared.watchdog_trips == 1 and shared.last_cut_s == bench.t
    assert bench.robot.card.pwm_output(0) == (0.0, False) and driver.watchdog_tripped()
    # Reload and re-enable (the driver's configure): the outputs are back.
    bench.configure()
    bench.step()
    assert bench.robot.card.pwm_output(0)[1] and not driver.watchdog_tripped()


def test_configure_then_an_immediate_latch_does_not_trip_but_arming_alone_does(bench):
    driver, window, shared = bench.driver, bench.window, bench.shared
    # Arming without any reload: the card trips at once, as the strict model does.
    window.write16(hm.REG_WDTIMEOUT, driver.config.watchdog_timeout_us)
    window.write16(hm.REG_GMODEREG, hm.RUN_MODE)
    bench.step(count=2)
    assert shared.watchdog_trips == 1 and driver.watchdog_tripped()
    # configure()'s writes without its wait for the card, then at once the baseline latch
    # (a daemon's start): the latch overwrites the reload within one card period, and the
    # card steps before the first tick's reload. The card takes the reload as made.
    fpga = driver.config
    for offset, value in (
        (hm.REG_GCONTREG, hm.GCONT_CLEAR_ALL_PWMS),
        (hm.REG_GMODEREG, 0),
        (hm.REG_WDTIMEOUT, fpga.watchdog_timeout_us),
        (hm.REG_GCONTREG, hm.GCONT_RELOAD_WATCHDOG | hm.GCONT_CLEAR_IRQ),
        (hm.ccr_offset(0), hm.MOTOR_CCR),
        (hm.ccr_offset(1), hm.MOTOR_CCR),
        (hm.pcr_offset(0), hm.MOTOR_PCR),
        (hm.pcr_offset(1), hm.MOTOR_PCR),
        (hm.REG_GMODEREG, hm.RUN_MODE),
        (hm.REG_GCONTREG, hm.GCONT_RELOAD_WATCHDOG),
    ):
        window.write16(offset, value)
    driver.latch_and_read_counts()
    bench.step()
    driver.write_pwm(*FORWARD)
    driver.reload_watchdog()
    bench.step(count=10)
    assert shared.watchdog_trips == 1 and shared.implied_reloads == 1
    assert bench.robot.card.pwm_output(0)[1] and not driver.watchdog_tripped()


def test_a_trip_between_the_hosts_check_and_its_reload_is_still_seen(bench):
    """The host checks the watchdog, the card trips (the host ~20 ms late), then the host's
    reload of that same tick reaches the card: WDTimer counts again, but the bridges stay
    cut until the host re-enables them. The host must see the trip on its next tick, or it
    drives a robot whose outputs are off without knowing (the robot stands still, every
    command acknowledged)."""
    driver, shared = bench.driver, bench.shared
    timeout_s = driver.config.watchdog_timeout_us * 1e-6
    period_s = 0.0005
    bench.configure()
    driver.write_pwm(*FORWARD)
    driver.reload_watchdog()
    bench.step()
    # The host is late: the card steps on until one period before the timeout.
    bench.step(period_s, round(timeout_s / period_s) - 1)
    assert not driver.watchdog_tripped()  # the host's late tick checks: not yet
    bench.step(period_s, 2)  # the card trips
    assert shared.watchdog_trips == 1 and bench.robot.card.pwm_output(0) == (0.0, False)
    driver.write_pwm(*FORWARD)  # the rest of that tick: PWM and the reload
    driver.reload_watchdog()
    bench.step()
    assert bench.window.read16(hm.REG_WDTIMER) > 0  # the reload took: WDTimer counts again
    assert bench.robot.card.pwm_output(0) == (0.0, False)  # and the bridges stay cut
    assert driver.watchdog_tripped()  # the next tick sees it
    bench.configure()
    bench.step()
    assert bench.robot.card.pwm_output(0)[1] and not driver.watchdog_tripped()
