"""`racbotd hw-check`: bring-up checks of the card, the wheels, the watchdog and the kicker.

The imperative shell around :mod:`racbotd.bringup.verdicts`: it refuses while racbotd runs,
opens the card as the daemon does (:func:`racbotd.daemon.backend.open_backend`), prints its
registers, then, with the robot on blocks, drives it through the unchanged
:class:`~racbotd.fpga.hostmot4.Hostmot4Driver` (configured channels and inversions) with
``time.monotonic``/``time.sleep`` (an offline tool, not the control loop), and hands what it
measured to the pure verdicts. Whatever happens (a failure, an exception, Ctrl-C, SIGTERM)
the PWMs are cleared and the card is shut down (PWM disabled: unarmed) before it returns.

Order: refusal (the control socket answers; or the card's watchdog is armed and someone
reloads it), registers (read back after configure()), each wheel pulsed at +d then -d (the
other wheel at 0), the watchdog (both wheels at +d, then no reloads), the kicker (one pulse of
``kicker.min_pulse_s``). HARDWARE.md, "Bring-up: `racbotd hw-check`", says how to read it.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, TextIO

from racbotd.bringup.observers import NoObserver, Observer, OperatorObserver, SimCardObserver
from racbotd.bringup.verdicts import (
    WHEELS,
    Check,
    KickerResult,
    Limits,
    PulseResult,
    RegisterRow,
    Status,
    WatchdogResult,
    Wheel,
    effective_duty,
    judge_kicker,
    judge_registers,
    judge_watchdog,
    judge_wheel,
    needs_observation,
    no_load_rate_cps,
    reloaded_by_another,
)

if TYPE_CHECKING:
    from racbotd.config import RacbotdConfig
    from racbotd.daemon.backend import Backend
    from racbotd.fpga import Hostmot4Driver, RegisterWindow

__all__ = [
    "DEFAULT_COAST_S",
    "DEFAULT_DUTY",
    "DEFAULT_MIN_RATE_PERCENT",
    "DEFAULT_PULSE_S",
    "EXIT_FAILED",
    "EXIT_OK",
    "EXIT_REFUSED",
    "HostTooSlow",
    "Procedure",
    "Refused",
    "Report",
    "add_arguments",
    "daemon_answers",
    "hw_check_command",
    "peak_rates",
    "recent_rates",
    "run_checks",
]

EXIT_OK = 0
"""Every check passed."""
EXIT_FAILED = 1
"""A check failed or could not be judged."""
EXIT_REFUSED = 2
"""Refused (racbotd runs), bad arguments or configuration, the card cannot be opened (or
stopped answering)."""
EXIT_INTERRUPTED = 130
"""Ctrl-C during the checks (outputs cleared first)."""
EXIT_TERMINATED = 143
"""SIGTERM during the checks (outputs cleared first)."""

DEFAULT_DUTY = 0.15
"""Test duty [fraction of full scale]: a wheel on blocks turns at about 0.7 m/s rim speed
(12 V * 0.15 / k_e through the 3.71 gear at r = 30 mm, against 4.7 m/s at full duty); the
motor's stall torque at this duty is about 6 times its brush friction (1.2 mN*m vs 0.2 mN*m,
SIMULATOR.md's parameters), so it starts."""
DEFAULT_PULSE_S = 0.3
"""Pulse length [s]: a free wheel's mechanical time constant is about 0.1 s (rotor and wheel
inertia against the back-EMF's damping through R = 30 ohm), so on blocks it reaches ~95 % of
its no-load speed; the simulated robot on the floor turns by about 0.1 rad."""
DEFAULT_COAST_S = 1.0
"""Time after the watchdog trip before the counters are judged still [s]: a wheel on blocks
coasts to rest on its brush friction within ~0.5 s; the simulated robot on the floor ~0.9 s."""
DEFAULT_MIN_RATE_PERCENT = {"hostmot4": 25.0, "sim": 2.0}
"""Slowest plausible peak count rate [% of the no-load rate at the test duty], per backend:
a wheel on blocks reaches ~80 % of it (brush friction takes the rest); the simulated robot
cannot be put on blocks: standing on the floor it reaches ~5 % in a 0.3 s pulse."""
POLL_S = 0.005
"""Interval between two samples of the counters while driving [s]; the watchdog is reloaded at
each (4 times per default 20 ms timeout)."""
RATE_WINDOW_S = 0.05
"""Rates are count differences over at least this long [s] (a count is 35 us of a wheel at
28 000 counts/s, 20 ms of one dragged along at 50 counts/s)."""
SETTLE_WINDOW_S = 0.1
"""After a pulse, the wheels are at rest once both counters moved at less than a quarter of
the *moved* rate over this long [s]."""
SETTLE_MAX_S = 2.0
"""Longest wait for the wheels to stop after a pulse [s]."""
DRIVE_RATE_WINDOW_S = 0.1
"""The drive rate before the trip: over the last this long of the drive [s]."""
COAST_RATE_WINDOW_S = 0.2
"""The rate after the trip: over the last this long of the coast time [s]."""
TRIP_WAIT_TIMEOUTS = 3.0
TRIP_WAIT_EXTRA_S = 0.25
"""A trip is awaited for 3 watchdog timeouts + 0.25 s after the last reload (a busy machine)."""
REFUSAL_TIMEOUTS = 4.0
"""WDTimer is watched for 4 watchdog timeouts before hw-check drives anything: a card nobody
reloads trips within one."""
PULSE_ATTEMPTS = 5
"""A pulse the watchdog cut short (this process held up longer than the timeout: a busy
machine, hw-check has no real-time priority) is repeated, at most this many times in all."""
CONFIGURE_ATTEMPTS = 5
"""configure() is tried this many times before the card counts as not running."""
KICKER_SEEN_S = 1.0
"""Wait for the simulated card to count the kicker pulse [s]."""
SOCKET_TIMEOUT_S = 1.0
"""Connecting to the control socket: a daemon accepts at once."""

Sample = tuple[float, int, int]
"""(time.monotonic() [s], left count, right count): configured counters and senses."""


class Refused(Exception):
    """hw-check will not drive the card (one line for the operator)."""


class HostTooSlow(Exception):
    """This process could not reload the watchdog in time, again and again: the checks
    left are not judged."""


# --- pure helpers on samples -------------------------------------------------------------------


def net_counts(samples: Sequence[Sample]) -> tuple[int, int]:
    """(left, right) count change from the first sample to the last."""
    from racbotd.control.encoders import counter_delta

    (_, l0, r0), (_, l1, r1) = samples[0], samples[-1]
    return counter_delta(l1, l0), counter_delta(r1, r0)


def peak_rates(samples: Sequence[Sample], window_s: float = RATE_WINDOW_S) -> tuple[float, float]:
    """(left, right) rate of largest magnitude [counts/s, signed], each rate a difference over
    at least ``window_s`` (the nearest earlier sample that far back)."""
    from racbotd.control.encoders import counter_delta

    best = [0.0, 0.0]
    j = 0
    for i in range(1, len(samples)):
        t = samples[i][0]
        if t - samples[0][0] < window_s:
            continue
        while j + 1 < i and samples[j + 1][0] <= t - window_s:
            j += 1
        dt = t - samples[j][0]
        for k in (0, 1):
            rate = counter_delta(samples[i][k + 1], samples[j][k + 1]) / dt
            if abs(rate) > abs(best[k]):
                best[k] = rate
    return best[0], best[1]


def recent_rates(samples: Sequence[Sample], window_s: float) -> tuple[float, float] | None:
    """(left, right) mean rate over the last ``window_s`` of ``samples`` [counts/s]; None
    until they span that long."""
    from racbotd.control.encoders import counter_delta

    if len(samples) < 2:
        return None
    t1 = samples[-1][0]
    j = len(samples) - 2
    while j > 0 and t1 - samples[j][0] < window_s:
        j -= 1
    dt = t1 - samples[j][0]
    if dt < window_s:
        return None
    (_, l0, r0), (_, l1, r1) = samples[j], samples[-1]
    return counter_delta(l1, l0) / dt, counter_delta(r1, r0) / dt


# --- the procedure -----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Procedure:
    """hw-check's parameters (CLI options; the module constants say why the defaults)."""

    duty: float = DEFAULT_DUTY
    pulse_s: float = DEFAULT_PULSE_S
    coast_s: float = DEFAULT_COAST_S
    min_rate_fraction: float = DEFAULT_MIN_RATE_PERCENT["hostmot4"] / 100.0
    poll_s: float = POLL_S
    settle_max_s: float = SETTLE_MAX_S


def limits_of(config: RacbotdConfig, procedure: Procedure) -> Limits:
    """What a driven counter should show at the procedure's duty (the card's effective duty)."""
    word = round(procedure.duty * config.control.motor.pwm_full_scale_count)
    duty = effective_duty(word)
    return Limits(duty, no_load_rate_cps(config.control, duty), procedure.min_rate_fraction)


class _Session:
    """One run's access to the card: the driver (writes), the window (reads), the observer."""

    def __init__(
        self,
        driver: Hostmot4Driver,
        window: RegisterWindow,
        config: RacbotdConfig,
        procedure: Procedure,
        observer: Observer,
        progress: Callable[[str], None],
    ) -> None:
        self.driver = driver
        self.window = window
        self.config = config
        self.procedure = procedure
        self.observer = observer
        self.progress = progress
        self.word = round(procedure.duty * config.control.motor.pwm_full_scale_count)
        self.limits = limits_of(config, procedure)
        self.last_reload_s = 0.0
        self.longest_gap_s = 0.0
        """The longest time between two reloads of a drive [s] (a busy machine)."""

    # --- low level ---------------------------------------------------------------------------
    def sample(self) -> Sample:
        """Latch and read both counters (configured channels and senses), stamped."""
        left, right = self.driver.latch_and_read_counts()
        return time.monotonic(), left, right

    def arm(self) -> None:
        """configure() again if the watchdog tripped since (an operator's answer took longer
        than the timeout, or the watchdog check): the bridges are enabled again."""
        if self.driver.watchdog_tripped():
            self.configure()

    def configure(self) -> None:
        """The driver's configure(), tried :data:`CONFIGURE_ATTEMPTS` times: it gives the
        watchdog 50 ms to run after its reload, and a busy machine can hold the simulated
        card up longer than that (the real card answers at once: a dead one fails them all
        within a quarter of a second)."""
        from racbotd.fpga import RegisterAccessError

        for attempt in range(CONFIGURE_ATTEMPTS):
            try:
                self.driver.configure()
                return
            except RegisterAccessError:
                if attempt + 1 == CONFIGURE_ATTEMPTS:
                    raise

    def drive(self, words: tuple[int, int], duration_s: float, samples: list[Sample]) -> None:
        """Hold ``words`` for ``duration_s``, reloading the watchdog and sampling each poll."""
        d, obs, poll = self.driver, self.observer, self.procedure.poll_s
        end = time.monotonic() + duration_s
        while True:
            d.write_pwm(*words)
            d.reload_watchdog()
            now = time.monotonic()
            if self.last_reload_s:
                self.longest_gap_s = max(self.longest_gap_s, now - self.last_reload_s)
            self.last_reload_s = now
            time.sleep(poll)
            samples.append(self.sample())
            obs.sample()
            if samples[-1][0] >= end:
                return

    def settle(self) -> None:
        """Zero, keep reloading, until both counters are still (or :data:`SETTLE_MAX_S`)."""
        still = 0.25 * self.limits.moved_rate_cps
        samples = [self.sample()]
        end = samples[0][0] + self.procedure.settle_max_s
        while samples[-1][0] < end:
            self.drive((0, 0), 0.0, samples)
            rates = recent_rates(samples, SETTLE_WINDOW_S)
            if rates is not None and max(abs(r) for r in rates) < still:
                return

    # --- the checks --------------------------------------------------------------------------
    def registers(self) -> tuple[Check, bool]:
        """configure(), then what it wrote, read back; and whether configure() succeeded."""
        from racbotd.fpga import RegisterAccessError
        from racbotd.fpga import hostmot4 as hm

        try:
            self.configure()
        except RegisterAccessError as exc:
            return judge_registers((), str(exc)), False
        fpga, r16, r32 = self.config.fpga, self.window.read16, self.window.read32
        status_bits = hm.GMODE_MISSED_IRQ | hm.GMODE_IRQ_STATUS
        ccr_live = hm.CCR_LIVE_A | hm.CCR_LIVE_B | hm.CCR_LOCAL_CLEAR
        rows = [
            RegisterRow("GModeReg", hm.RUN_MODE, r16(hm.REG_GMODEREG), 0xFF & ~status_bits),
            RegisterRow("RATE", fpga.pwm_rate_register, r16(hm.REG_RATE), 0xFFFF),
            RegisterRow("WDTimeOut", fpga.watchdog_timeout_us, r16(hm.REG_WDTIMEOUT), 0xFFFF),
        ]
        for ch in (fpga.counter_channel_left, fpga.counter_channel_right):
            rows.append(
                RegisterRow(f"CCR{ch}", hm.MOTOR_CCR, r16(hm.ccr_offset(ch)), 0xFFFF & ~ccr_live)
            )
        for ch in (fpga.pwm_channel_left, fpga.pwm_channel_right):
            pcr = r16(hm.pcr_offset(ch))
            rows.append(RegisterRow(f"PCR{ch}", hm.MOTOR_PCR, pcr, 0xFFFF & ~hm.PCR_LIVE_OUTPUT))
            rows.append(RegisterRow(f"PWMVAL{ch}", 0, r16(hm.pwmval_offset(ch)), 0xFFFF))
        port, ddr = _kicker_registers(fpga.kicker_port)
        bit = 1 << fpga.kicker_bit
        p = fpga.kicker_port
        rows.append(RegisterRow(f"PORT{p}_DDR bit {fpga.kicker_bit}", bit, r32(ddr), bit))
        rows.append(RegisterRow(f"PORT{p} bit {fpga.kicker_bit}", 0, r32(port), bit))
        return judge_registers(rows), True

    def driven(self, words: tuple[int, int], samples: list[Sample]) -> bool:
        """Arm, drive ``words`` for the pulse time; whether the watchdog stayed untripped
        (else this process was held up longer than its timeout and the card cut the pulse
        short: the measurement is void). The PWMs still hold ``words`` when it returns
        (zeroed if it raises)."""
        self.last_reload_s = 0.0
        self.arm()
        samples.append(self.sample())
        try:
            self.drive(words, self.procedure.pulse_s, samples)
            return not self.driver.watchdog_tripped()
        except BaseException:
            self.driver.write_pwm(0, 0)
            raise

    def cut_short(self, what: str) -> HostTooSlow:
        """The error when ``what`` could not be done without a trip."""
        return HostTooSlow(
            f"{what} was cut short by the watchdog {PULSE_ATTEMPTS} times: this process went "
            f"up to {1e3 * self.longest_gap_s:.0f} ms without a reload (timeout "
            f"{self.config.fpga.watchdog_timeout_us / 1e3:g} ms); the machine is too busy"
        )

    def pulse(self, wheel: Wheel, sense: int) -> PulseResult:
        """Pulse one wheel at ``sense`` * d (the other at 0), then let both come to rest; a
        pulse the watchdog cut short is repeated (at most :data:`PULSE_ATTEMPTS` times)."""
        word = sense * self.word
        words = (word, 0) if wheel == "left" else (0, word)
        what = f"the {wheel} wheel's {'forward' if sense > 0 else 'backward'} pulse"
        for _attempt in range(PULSE_ATTEMPTS):
            self.progress(
                f"pulse: {wheel} wheel {'forward' if sense > 0 else 'backward'}, "
                f"{self.procedure.pulse_s:g} s at duty {self.procedure.duty:g}"
            )
            self.observer.begin()
            samples: list[Sample] = []
            whole = self.driven(words, samples)
            self.driver.write_pwm(0, 0)
            result = PulseResult(wheel, sense, net_counts(samples), peak_rates(samples))
            self.settle()
            if whole:
                seen = self.observer.seen(wheel, sense, needs_observation(result, self.limits))
                return dataclasses.replace(result, seen=seen)
            self.progress(f"{what} was cut short by the watchdog (a busy machine): again")
        raise self.cut_short(what)

    def watchdog(self) -> WatchdogResult:
        """Both wheels at +d, then no more reloads: the trip, and the counters after it (the
        drive repeated if the watchdog cut it short already, as :meth:`pulse`)."""
        timeout_s = self.config.fpga.watchdog_timeout_us * 1e-6
        d = self.driver
        wait_s = TRIP_WAIT_TIMEOUTS * timeout_s + TRIP_WAIT_EXTRA_S
        tripped_after: float | None = None
        coast: list[Sample] = []
        for attempt in range(PULSE_ATTEMPTS + 1):
            if attempt == PULSE_ATTEMPTS:
                raise self.cut_short("the watchdog check's drive")
            self.progress(
                f"watchdog: both wheels forward for {self.procedure.pulse_s:g} s, then no reloads"
            )
            samples: list[Sample] = []
            if self.driven((self.word, self.word), samples):
                break  # PWMVAL still +d, the watchdog running
            d.clear_all_pwm()
            self.progress("the watchdog check's drive was cut short (a busy machine): again")
            self.settle()
        try:
            drive = recent_rates(samples, DRIVE_RATE_WINDOW_S) or (0.0, 0.0)
            last_reload = self.last_reload_s
            while True:  # nothing written now but latches: PWMVAL stays at +d
                now = time.monotonic()
                if d.watchdog_tripped():
                    tripped_after = now - last_reload
                    break
                if now - last_reload > wait_s:
                    break
                time.sleep(0.0005)
            if tripped_after is not None:
                coast = [self.sample()]
                end = coast[0][0] + self.procedure.coast_s
                while coast[-1][0] < end:
                    time.sleep(self.procedure.poll_s)
                    coast.append(self.sample())
        finally:
            d.clear_all_pwm()
        after = recent_rates(coast, COAST_RATE_WINDOW_S) or (0.0, 0.0)
        coast_s = self.procedure.coast_s
        return WatchdogResult(timeout_s, tripped_after, wait_s, drive, after, coast_s)

    def kicker(self) -> KickerResult:
        """One pulse of ``kicker.min_pulse_s`` (longer, up to ``kicker.max_pulse_s``, only
        until the simulated card has stepped while it is high)."""
        fpga, kick = self.config.fpga, self.config.kicker
        port, ddr = _kicker_registers(fpga.kicker_port)
        bit = 1 << fpga.kicker_bit
        obs, d, r32 = self.observer, self.driver, self.window.read32
        self.progress(f"kicker: one {1e3 * kick.min_pulse_s:g} ms pulse")
        pulses0 = obs.kicker_pulses()
        high = False
        try:
            d.set_kicker(True)
            t0 = time.monotonic()
            high = True
            steps0 = obs.card_steps()
            ddr_output = bool(r32(ddr) & bit)
            high_during = bool(r32(port) & bit)
            observable = steps0 is None
            while True:
                elapsed = time.monotonic() - t0
                if not observable:
                    steps = obs.card_steps()
                    observable = steps is not None and steps0 is not None and steps >= steps0 + 2
                if elapsed >= kick.min_pulse_s and observable:
                    break
                if elapsed >= kick.max_pulse_s:
                    break
                time.sleep(0.0002)
            d.set_kicker(False)
            pulse_s = time.monotonic() - t0
            high = False
            low_after = not r32(port) & bit
        finally:
            if high:
                d.set_kicker(False)
        seen: int | None = None
        if pulses0 is not None:
            end = time.monotonic() + (KICKER_SEEN_S if observable else 0.05)
            while True:
                now_pulses = obs.kicker_pulses()
                seen = None if now_pulses is None else now_pulses - pulses0
                if seen or time.monotonic() > end:
                    break
                time.sleep(0.005)
        return KickerResult(
            fpga.kicker_port,
            fpga.kicker_bit,
            pulse_s,
            ddr_output,
            high_during,
            low_after,
            seen,
            observable,
        )

    def safe(self) -> None:
        """PWMs cleared, outputs disabled, kicker low (every step tried)."""
        try:
            self.driver.clear_all_pwm()
        finally:
            self.driver.shutdown()


def _kicker_registers(port: str) -> tuple[int, int]:
    from racbotd.fpga import hostmot4 as hm

    return (hm.REG_PORTA, hm.REG_PORTA_DDR) if port == "A" else (hm.REG_PORTB, hm.REG_PORTB_DDR)


def run_checks(
    driver: Hostmot4Driver,
    window: RegisterWindow,
    config: RacbotdConfig,
    procedure: Procedure,
    observer: Observer,
    progress: Callable[[str], None] = lambda _line: None,
) -> list[Check]:
    """Every check, in order; the card is left safe (PWMs cleared, shut down) whatever
    happens, exceptions and KeyboardInterrupt included."""
    session = _Session(driver, window, config, procedure, observer, progress)
    checks: list[Check] = []
    try:
        registers, configured = session.registers()
        checks.append(registers)
        if not configured:
            return checks + _skipped(checks, "the card did not configure")
        for wheel in WHEELS:
            pulses = [session.pulse(wheel, +1), session.pulse(wheel, -1)]
            checks += judge_wheel(wheel, pulses, session.limits, config.fpga)
        checks += judge_watchdog(session.watchdog(), session.limits)
        session.arm()
        checks.append(judge_kicker(session.kicker()))
        return checks
    except HostTooSlow as exc:
        return checks + _skipped(checks, str(exc))
    finally:
        session.safe()


CHECK_NAMES: tuple[str, ...] = (
    "registers",
    *(f"{w} {c}" for w in WHEELS for c in ("counter", "direction", "rate")),
    "watchdog trip",
    "watchdog cut",
    "kicker",
)
"""Every check, in the order of the report."""


def _skipped(done: Sequence[Check], why: str) -> list[Check]:
    """SKIPs for the checks not in ``done``."""
    names = {c.name for c in done}
    return [Check(n, Status.SKIP, "not judged", why) for n in CHECK_NAMES if n not in names]


# --- refusal -----------------------------------------------------------------------------------


def daemon_answers(path: str, timeout_s: float = SOCKET_TIMEOUT_S) -> str | None:
    """Why a daemon seems to listen on the control socket ``path`` (None: nobody does)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as probe:
        probe.settimeout(timeout_s)
        try:
            probe.connect(path)
        except (FileNotFoundError, ConnectionRefusedError, NotADirectoryError):
            return None
        except TimeoutError:
            return f"a process holds the control socket {path} (it does not accept in time)"
        except PermissionError:
            return (
                f"cannot tell whether racbotd runs: permission denied on its control socket "
                f"{path} (run hw-check as its user, or remove a stale socket)"
            )
        except OSError:
            return None
    return f"racbotd answers on its control socket {path}"


def watchdog_samples(window: RegisterWindow, timeout_us: int) -> list[tuple[int, int]]:
    """(GModeReg, WDTimer) over :data:`REFUSAL_TIMEOUTS` watchdog timeouts (the card's own
    WDTimeOut, or ``timeout_us`` if longer), reading only; stops at the first sample that shows
    nobody reloads (not armed, or WDTimer at 0)."""
    from racbotd.fpga import hostmot4 as hm

    armed = hm.GMODE_PWM_ENABLE | hm.GMODE_STOP_ON_WATCHDOG
    timeout_s = max(window.read16(hm.REG_WDTIMEOUT), timeout_us) * 1e-6
    samples = [(window.read16(hm.REG_GMODEREG), window.read16(hm.REG_WDTIMER))]
    end = time.monotonic() + REFUSAL_TIMEOUTS * timeout_s + 0.02
    step_s = min(timeout_s / 10.0, 0.002)
    while time.monotonic() < end:
        gmode, wd_timer = samples[-1]
        if gmode & armed != armed or wd_timer == 0:
            break
        time.sleep(step_s)
        samples.append((window.read16(hm.REG_GMODEREG), window.read16(hm.REG_WDTIMER)))
    return samples


# --- the report --------------------------------------------------------------------------------


def _register_names() -> tuple[tuple[str, int, int], ...]:
    """(name, offset, width [bits]) of every register the report prints."""
    from racbotd.fpga import hostmot4 as hm

    rows = [
        ("GModeReg", hm.REG_GMODEREG, 16),
        ("RATE", hm.REG_RATE, 16),
        ("WDTimeOut", hm.REG_WDTIMEOUT, 16),
        ("WDTimer", hm.REG_WDTIMER, 16),
        ("IRQDivSel", hm.REG_IRQDIVSEL, 16),
        ("LEDView", hm.REG_LEDVIEW, 16),
    ]
    for base, name, width, stride in (
        (hm.PCR_BASE, "PCR", 16, 2),
        (hm.CCR_BASE, "CCR", 16, 2),
        (hm.PWMVAL_BASE, "PWMVAL", 16, 2),
        (hm.COUNTER_BASE, "Counter", 32, 4),
    ):
        rows += [(f"{name}{n}", base + stride * n, width) for n in range(4)]
    rows += [
        ("PORTA", hm.REG_PORTA, 32),
        ("PORTA_DDR", hm.REG_PORTA_DDR, 32),
        ("PORTB", hm.REG_PORTB, 32),
        ("PORTB_DDR", hm.REG_PORTB_DDR, 32),
    ]
    return tuple(rows)


def read_registers(window: RegisterWindow) -> dict[str, int]:
    """Every register of the map that can be read without effect (GContReg is write-only)."""
    return {
        name: (window.read16(offset) if width == 16 else window.read32(offset))
        for name, offset, width in _register_names()
    }


def _identification(backend: Backend) -> dict[str, object]:
    path, offset, size = backend.window
    ident: dict[str, object] = {
        "backend": backend.name,
        "path": path,
        "offset": offset,
        "size_bytes": size,
    }
    if backend.card is not None:
        info = backend.card.info()
        ident.update(
            card_pid=info.pid,
            robot_id=info.robot_id,
            rate_hz=info.rate_hz,
            running=info.running,
            steps=info.steps,
            watchdog_trips=info.watchdog_trips,
            kicker_pulses=info.kicker_pulses,
        )
    else:  # the card's PCI identity, when the window is a sysfs resource file
        folder = os.path.dirname(path)
        for name in ("vendor", "device", "subsystem_vendor", "subsystem_device"):
            with contextlib.suppress(OSError), open(os.path.join(folder, name)) as f:
                ident[f"pci_{name}"] = f.read().strip()
    return ident


@dataclass(frozen=True, slots=True)
class Report:
    """Everything hw-check prints."""

    identification: dict[str, object]
    registers: dict[str, int]
    observer: str
    observer_description: str
    procedure: Procedure
    limits: Limits
    checks: list[Check]

    @property
    def passed(self) -> bool:
        """Every check passed."""
        return bool(self.checks) and all(c.passed for c in self.checks)

    def as_dict(self) -> dict[str, object]:
        """The ``--json`` object."""
        return {
            "card": self.identification,
            "registers": self.registers,
            "observer": self.observer,
            "procedure": {
                "duty": self.procedure.duty,
                "effective_duty": self.limits.duty,
                "pulse_s": self.procedure.pulse_s,
                "coast_s": self.procedure.coast_s,
                "min_rate_fraction": self.limits.min_rate_fraction,
                "max_rate_fraction": self.limits.max_rate_fraction,
                "no_load_rate_cps": round(self.limits.expected_rate_cps, 1),
            },
            "checks": [c.as_dict() for c in self.checks],
            "passed": self.passed,
        }

    def text(self) -> str:
        """The table a person reads."""
        ident = self.identification
        lines = [
            f"racbotd hw-check: {ident['backend']} card, window {ident['path']} "
            f"({ident['size_bytes']} bytes at offset {ident['offset']})"
        ]
        skip = ("backend", "path", "offset", "size_bytes")
        extra = [f"{k} {v}" for k, v in ident.items() if k not in skip]
        if extra:
            lines.append("card: " + ", ".join(extra))
        lines.append("registers before hw-check:")
        regs = self.registers
        for group in REGISTER_GROUPS:
            cells = [f"{name} {_hex(name, regs[name])}" for name in group if name in regs]
            lines.append("  " + "  ".join(cells))
        lim, proc = self.limits, self.procedure
        lines.append(f"observer: {self.observer_description}")
        lines.append(
            f"procedure: duty {proc.duty:g} (card: {lim.duty:.4f}), pulse {proc.pulse_s:g} s, "
            f"coast {proc.coast_s:g} s; plausible peak rate {100 * lim.min_rate_fraction:g}.."
            f"{100 * lim.max_rate_fraction:g} % of the no-load {lim.expected_rate_cps:.0f} counts/s"
        )
        width = max((len(c.name) for c in self.checks), default=0)
        for c in self.checks:
            lines.append(f"{c.status}  {c.name:<{width}}  {c.measured}")
            if c.advice and not c.passed:
                lines.append(f"{'':4}  {'':<{width}}  -> {c.advice}")
        failed = [c.name for c in self.checks if not c.passed]
        summary = f"{sum(c.passed for c in self.checks)} of {len(self.checks)} checks passed"
        lines.append(summary + (f"; not passed: {', '.join(failed)}" if failed else ""))
        return "\n".join(lines) + "\n"


REGISTER_GROUPS: tuple[tuple[str, ...], ...] = (
    ("GModeReg", "RATE", "WDTimeOut", "WDTimer", "IRQDivSel", "LEDView"),
    tuple(f"PCR{n}" for n in range(4)) + tuple(f"CCR{n}" for n in range(4)),
    tuple(f"PWMVAL{n}" for n in range(4)),
    tuple(f"Counter{n}" for n in range(4)),
    ("PORTA", "PORTA_DDR", "PORTB", "PORTB_DDR"),
)
"""How the report prints the registers, a line per group."""


def _hex(name: str, value: int) -> str:
    return f"{value:#010x}" if name.startswith(("Counter", "PORT")) else f"{value:#06x}"


# --- the command -------------------------------------------------------------------------------


def _bounded(low: float, high: float) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not low < value <= high:
            raise argparse.ArgumentTypeError(f"{text}: must be in ({low:g}, {high:g}]")
        return value

    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """hw-check's options (``racbotd hw-check --help``)."""
    parser.add_argument(
        "--config",
        metavar="PATH",
        default=argparse.SUPPRESS,
        help="TOML configuration (default: embedded); also accepted before the command",
    )
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout")
    parser.add_argument(
        "--observer",
        choices=("auto", "sim", "operator", "none"),
        default="auto",
        help="who tells a wheel's true turning sense when the counters cannot: the simulated "
        "card's page (sim), the operator at this terminal (operator), nobody (none: the report "
        "names every candidate field); auto: sim on the sim backend, else the operator when "
        "stdin is a terminal and not --json, else none",
    )
    parser.add_argument(
        "--duty",
        type=_bounded(0.01, 0.5),
        default=DEFAULT_DUTY,
        help=f"test duty, fraction of full scale (default {DEFAULT_DUTY:g}: about 0.7 m/s at the "
        "rim on blocks, several times the motor's friction)",
    )
    parser.add_argument(
        "--pulse",
        type=_bounded(0.0, 5.0),
        default=DEFAULT_PULSE_S,
        metavar="SECONDS",
        help=f"pulse length (default {DEFAULT_PULSE_S:g} s: three mechanical time constants of "
        "a free wheel)",
    )
    parser.add_argument(
        "--coast",
        type=_bounded(0.0, 10.0),
        default=DEFAULT_COAST_S,
        metavar="SECONDS",
        help=f"time after the watchdog trip for the wheels to coast to rest (default "
        f"{DEFAULT_COAST_S:g} s)",
    )
    parser.add_argument(
        "--min-rate",
        type=_bounded(0.0, 100.0),
        default=None,
        metavar="PERCENT",
        help="slowest plausible peak count rate, %% of the no-load rate at the duty (default "
        f"{DEFAULT_MIN_RATE_PERCENT['hostmot4']:g} on the card: on blocks a wheel nearly "
        f"reaches it; {DEFAULT_MIN_RATE_PERCENT['sim']:g} on the simulated card, whose robot "
        "stands on the floor)",
    )


def _choose_observer(
    choice: str, backend: Backend, config: RacbotdConfig, as_json: bool
) -> Observer:
    if choice == "auto":
        if backend.card is not None:
            choice = "sim"
        elif not as_json and sys.stdin.isatty():
            choice = "operator"
        else:
            choice = "none"
    if choice == "sim":
        if backend.card is None:
            raise Refused("--observer sim needs the simulated card (fpga.backend = 'sim')")
        return SimCardObserver(backend.card, config.control.geometry.wheelbase_m)
    if choice == "operator":
        return OperatorObserver()
    return NoObserver()


def _open(config: RacbotdConfig, config_path: str | None) -> Backend:
    from racbotd.daemon.backend import open_backend, window_of
    from racbotd.fpga import FpgaOpenError
    from racbotd.fpga.simcard import SimCardError

    if config.fpga.backend == "sim":
        path = window_of(config)[0]
        if not os.path.exists(path):
            how = f" --config {config_path}" if config_path else ""
            raise Refused(f"no simulated card at {path}: start `racbot-sim card{how}`")
    try:
        return open_backend(config)
    except (FpgaOpenError, SimCardError) as exc:
        raise Refused(f"cannot open the card: {exc}") from None


class _Terminated(BaseException):
    """SIGTERM during the checks (handled as Ctrl-C is)."""


@contextlib.contextmanager
def _sigterm_raises() -> Iterator[None]:
    """SIGTERM raises :class:`_Terminated` (so the finally clauses clear the outputs); only in
    the main thread, where signal handlers live."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(_signum: int, _frame: object) -> None:
        raise _Terminated

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def hw_check_command(args: argparse.Namespace, out: TextIO | None = None) -> int:
    """``racbotd hw-check``: returns the exit status (0 all passed, 1 a check did not, 2
    refused or cannot start, 130 Ctrl-C, 143 SIGTERM)."""
    from racbotd.config_file import ConfigError, load_config
    from racbotd.fpga import FpgaError

    out = out if out is not None else sys.stdout
    config_path = getattr(args, "config", None)
    try:
        config = load_config(config_path)
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return EXIT_REFUSED
    try:
        with _sigterm_raises():
            report = _check(config, config_path, args)
    except Refused as exc:
        print(f"racbotd hw-check: refused: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    except (KeyboardInterrupt, _Terminated) as exc:
        print("racbotd hw-check: interrupted: PWMs cleared, the card shut down", file=sys.stderr)
        return EXIT_TERMINATED if isinstance(exc, _Terminated) else EXIT_INTERRUPTED
    except (FpgaError, OSError) as exc:  # the card stopped answering (SimCardError: OSError)
        print(f"racbotd hw-check: the card failed: {exc} (PWMs cleared)", file=sys.stderr)
        return EXIT_REFUSED
    if args.json:
        print(json.dumps(report.as_dict()), file=out)
    else:
        out.write(report.text())
    return EXIT_OK if report.passed else EXIT_FAILED


def _check(config: RacbotdConfig, config_path: str | None, args: argparse.Namespace) -> Report:
    """Refuse, open, read, run (raises :class:`Refused`)."""
    from racbotd.fpga import MmapRegisterWindow
    from racbotd.paths import SYSTEMD_CONTROL_SOCKET, control_socket_path

    def progress(line: str) -> None:
        if not args.json:
            print(line, file=sys.stderr, flush=True)

    for path in dict.fromkeys((control_socket_path(config), SYSTEMD_CONTROL_SOCKET)):
        why = daemon_answers(path)
        if why is not None:
            raise Refused(f"{why}: stop racbotd first")
    backend = _open(config, config_path)
    try:
        # reads through a mapping of our own (the backend's is the driver's); the same file
        reads = MmapRegisterWindow(*backend.window)
        try:
            registers = read_registers(reads)
            if reloaded_by_another(watchdog_samples(reads, config.fpga.watchdog_timeout_us)):
                raise Refused(
                    "the card is being driven by another process (its watchdog is armed and "
                    "reloaded): stop racbotd first"
                )
            observer = _choose_observer(args.observer, backend, config, args.json)
            ident = _identification(backend)
            min_rate = args.min_rate
            if min_rate is None:
                min_rate = DEFAULT_MIN_RATE_PERCENT[config.fpga.backend]
            procedure = Procedure(args.duty, args.pulse, args.coast, min_rate / 100.0)
            progress(f"hw-check on the {backend.name} card: the robot must be on blocks")
            checks = run_checks(backend.driver, reads, config, procedure, observer, progress)
        finally:
            reads.close()
    finally:
        backend.close()
    return Report(
        ident,
        registers,
        observer.name,
        observer.description,
        procedure,
        limits_of(config, procedure),
        checks,
    )
