"""The judgement of `racbotd hw-check`: measured figures in, PASS/FAIL/SKIP with advice out.

Pure functions of frozen dataclasses (no card, no clock): :mod:`racbotd.bringup.hwcheck`
measures, this module decides, so every verdict is testable without a card.

Sign conventions are the driver's: a wheel's counts are its *configured* counter
(``fpga.counter_channel_<wheel>``) read through ``fpga.counter_invert_<wheel>``, differenced
modulo 2**32 (:func:`racbotd.control.counter_delta`), so a correctly wired wheel counts UP
when it is driven with a positive duty (through ``fpga.pwm_channel_<wheel>`` and
``fpga.pwm_invert_<wheel>``) and turns forward (the sense that drives the robot forward).

What encoders alone cannot tell apart, an *observer* of the wheels can (the operator, or the
simulated card's information page, :mod:`racbotd.bringup.observers`): a wheel that counts
against its duty turned backward (``pwm_invert``) or forward with a counter counting down
(``counter_invert``); a pulse that moved the other wheel's counter drove the other wheel
(``pwm_channel`` swapped) or this wheel into the other counter (``counter_channel`` swapped).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    from racbotd.config import ControlConfig, FpgaConfig

__all__ = [
    "WHEELS",
    "Check",
    "KickerResult",
    "Limits",
    "PulseResult",
    "RegisterRow",
    "Seen",
    "Status",
    "WatchdogResult",
    "Wheel",
    "effective_duty",
    "judge_kicker",
    "judge_registers",
    "judge_watchdog",
    "judge_wheel",
    "needs_observation",
    "no_load_rate_cps",
    "reloaded_by_another",
]

Wheel = Literal["left", "right"]
WHEELS: tuple[Wheel, Wheel] = ("left", "right")

MIN_MOVE_COUNTS = 16
"""A counter that changed by fewer counts over a pulse did not move (a few quadrature edges
of vibration; 16 counts = 1/128 of a motor revolution)."""
MOVED_FRACTION_OF_MIN_RATE = 0.5
"""A counter *moved* (was driven) when its peak rate reaches this fraction of the slowest
plausible rate (:attr:`Limits.min_rate_fraction`): a wheel standing on the floor is dragged
along by its driven neighbour at a few percent of that wheel's rate (the simulated robot:
~100 counts/s beside ~1300), which must not read as "this motor drives that counter"."""
DOMINANCE = 2.0
"""When both counters moved during one wheel's pulse, the driven one moved at least this many
times more than the other; else the pulse is ambiguous."""
MAX_RATE_FRACTION = 1.5
"""Upper bound of the plausible peak rate, as a fraction of the no-load rate: nothing drives a
wheel faster than its motor's no-load speed at that duty; 50 % for the tolerance of k_e and of
the supply voltage."""
CUT_RATIO = 0.25
"""After a trip and the coast time, a counter still moving faster than this fraction of its
rate before the trip is still driven: the watchdog did not cut the bridge."""


class Status(StrEnum):
    """A check's outcome: SKIP when it could not be judged (an earlier check failed)."""

    PASS = "PASS"
    FAIL = "FAIL"
    SKIP = "SKIP"


@dataclass(frozen=True, slots=True)
class Check:
    """One line of the report.

    Attributes:
        name: e.g. ``left direction``.
        status: PASS, FAIL or SKIP.
        measured: the measured figure, for a person.
        advice: what to change or check on a FAIL (why a SKIP).
        field: the one configuration field to change, when hw-check can name it.
        candidates: every configuration field that could be the fix (``field`` included).
        figures: the measured numbers, for ``--json``.
    """

    name: str
    status: Status
    measured: str
    advice: str = ""
    field: str | None = None
    candidates: tuple[str, ...] = ()
    figures: Mapping[str, object] = dataclasses.field(default_factory=dict)

    @property
    def passed(self) -> bool:
        """The check passed (a SKIP did not)."""
        return self.status is Status.PASS

    def as_dict(self) -> dict[str, object]:
        """The check as ``--json`` prints it."""
        return {
            "name": self.name,
            "status": str(self.status),
            "passed": self.passed,
            "measured": self.measured,
            "advice": self.advice,
            "field": self.field,
            "candidates": list(self.candidates),
            "figures": dict(self.figures),
        }


def _skip(name: str, why: str) -> Check:
    return Check(name, Status.SKIP, "not judged", why)


# --- expectations ----------------------------------------------------------------------------


def effective_duty(word: int) -> float:
    """The duty the card outputs for a signed PWM word: the top 10 of its 15 magnitude bits
    (HARDWARE.md, PWMVAL), so 4915 (15 % of 32767) is 153/1024."""
    return ((abs(word) & 0x7FFF) >> 5) / 1024.0


def no_load_rate_cps(control: ControlConfig, duty: float) -> float:
    """The count rate of a motor turning freely at ``duty`` [counts/s]: the speed at which its
    back-EMF equals the applied voltage, duty * supply / k_e, seen by an encoder of
    ``counts_per_motor_rev`` on the motor shaft (the gear ratio does not enter: the encoder
    sits before the gearbox)."""
    motor = control.motor
    omega_radps = duty * motor.supply_voltage_v / motor.back_emf_v_per_radps
    return omega_radps * control.encoder.counts_per_motor_rev / (2.0 * math.pi)


@dataclass(frozen=True, slots=True)
class Limits:
    """What a driven wheel's counter should show at the test duty.

    Attributes:
        duty: the effective test duty (:func:`effective_duty`).
        expected_rate_cps: the no-load count rate at that duty (:func:`no_load_rate_cps`).
        min_rate_fraction: the slowest plausible peak rate, as a fraction of it (a wheel on
            blocks nearly reaches it; one on the floor is far slower).
        max_rate_fraction: the fastest plausible (:data:`MAX_RATE_FRACTION`).
    """

    duty: float
    expected_rate_cps: float
    min_rate_fraction: float
    max_rate_fraction: float = MAX_RATE_FRACTION

    @property
    def moved_rate_cps(self) -> float:
        """The peak rate above which a counter was driven, not dragged along [counts/s]."""
        return MOVED_FRACTION_OF_MIN_RATE * self.min_rate_fraction * self.expected_rate_cps

    def moved(self, counts: int, peak_rate_cps: float) -> bool:
        """A counter that changed by ``counts`` at a peak rate ``peak_rate_cps`` moved."""
        return abs(counts) >= MIN_MOVE_COUNTS and abs(peak_rate_cps) >= self.moved_rate_cps


# --- wheels ------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Seen:
    """What an observer saw a pulse do to each wheel: +1 turned forward, -1 backward, 0 stood
    still, None: not seen (the operator did not know, or was not asked).

    Attributes:
        source: ``sim`` (the simulated card's page) or ``operator``.
        detail: what it saw, for the report (``left +5.8 mm, right -0.5 mm``).
    """

    left: int | None
    right: int | None
    source: str
    detail: str = ""

    def of(self, wheel: Wheel) -> int | None:
        """The turning sense seen of ``wheel``."""
        return self.left if wheel == "left" else self.right


@dataclass(frozen=True, slots=True)
class PulseResult:
    """One pulse of one wheel, measured on both configured counters.

    Attributes:
        wheel: the wheel whose PWM was pulsed.
        sense: +1 (duty +d, forward) or -1 (duty -d).
        counts: net counts (left, right) over the pulse, configured channels and senses.
        peak_rate_cps: (left, right) rate of largest magnitude over the pulse, signed.
        seen: what the observer saw, if anything.
    """

    wheel: Wheel
    sense: int
    counts: tuple[int, int]
    peak_rate_cps: tuple[float, float]
    seen: Seen | None = None

    def own(self) -> tuple[int, float]:
        """(counts, peak rate) of the pulsed wheel's configured counter."""
        i = WHEELS.index(self.wheel)
        return self.counts[i], self.peak_rate_cps[i]

    def other(self) -> tuple[int, float]:
        """(counts, peak rate) of the other wheel's configured counter."""
        i = 1 - WHEELS.index(self.wheel)
        return self.counts[i], self.peak_rate_cps[i]


Mover = Literal["own", "other", "both", "none"]


def _mover(pulse: PulseResult, limits: Limits) -> Mover:
    """Which configured counter this pulse drove."""
    own_c, own_r = pulse.own()
    oth_c, oth_r = pulse.other()
    own = limits.moved(own_c, own_r)
    oth = limits.moved(oth_c, oth_r)
    if own and (not oth or abs(own_c) >= DOMINANCE * abs(oth_c)):
        return "own"
    if oth and (not own or abs(oth_c) >= DOMINANCE * abs(own_c)):
        return "other"
    return "both" if own else "none"


def needs_observation(pulse: PulseResult, limits: Limits) -> bool:
    """Whether the counters alone leave this pulse open (an observer would be asked): all
    but "its own counter moved, in the sense of the duty"."""
    if _mover(pulse, limits) != "own":
        return True
    return (pulse.own()[0] > 0) != (pulse.sense > 0)


def _other(wheel: Wheel) -> Wheel:
    return "right" if wheel == "left" else "left"


def _duty_text(sense: int) -> str:
    return "+d" if sense > 0 else "-d"


def _seen_texts(pulses: Sequence[PulseResult]) -> str:
    texts = [
        f"{_duty_text(p.sense)}: {p.seen.source} saw {p.seen.detail}"
        for p in pulses
        if p.seen is not None and p.seen.detail
    ]
    return "; ".join(texts)


def _counter_text(pulses: Sequence[PulseResult], fpga: FpgaConfig) -> str:
    """``counter 0 +231/-234, counter 1 -20/+21`` (counts per pulse, configured counters)."""
    channels = (fpga.counter_channel_left, fpga.counter_channel_right)
    parts = []
    for i in (0, 1):
        counts = "/".join(f"{p.counts[i]:+d}" for p in pulses)
        parts.append(f"counter {channels[i]} ({WHEELS[i]}) {counts}")
    return ", ".join(parts)


def _turned(pulses: Sequence[PulseResult]) -> set[Wheel] | None:
    """Which wheels the observer saw turn in these pulses; None if it saw nothing."""
    turned: set[Wheel] = set()
    known = False
    for p in pulses:
        if p.seen is None:
            continue
        for w in WHEELS:
            s = p.seen.of(w)
            if s is not None:
                known = True
                if s != 0:
                    turned.add(w)
    return turned if known else None


def _swap_text(fpga: FpgaConfig, name: str) -> str:
    """``fpga.counter_channel_left = 1, fpga.counter_channel_right = 0`` (the two swapped)."""
    left, right = getattr(fpga, f"{name}_left"), getattr(fpga, f"{name}_right")
    return f"fpga.{name}_left = {right}, fpga.{name}_right = {left}"


def _judge_counter(
    wheel: Wheel, pulses: Sequence[PulseResult], limits: Limits, fpga: FpgaConfig
) -> tuple[Check, Mover]:
    name = f"{wheel} counter"
    movers = [_mover(p, limits) for p in pulses]
    other = _other(wheel)
    own_ch = getattr(fpga, f"counter_channel_{wheel}")
    oth_ch = getattr(fpga, f"counter_channel_{other}")
    figures = {
        "counts": [list(p.counts) for p in pulses],
        "peak_rate_cps": [[round(r, 1) for r in p.peak_rate_cps] for p in pulses],
        "moved_rate_cps": round(limits.moved_rate_cps, 1),
    }
    measured = f"{_counter_text(pulses, fpga)} for +d/-d"
    seen = _seen_texts(pulses)
    if seen:
        measured += f" ({seen})"
    turned = _turned(pulses)
    cc = (f"fpga.counter_channel_{wheel}", f"fpga.counter_channel_{other}")
    pc = (f"fpga.pwm_channel_{wheel}", f"fpga.pwm_channel_{other}")
    if "own" in movers and not {"other", "both"} & set(movers):
        return Check(name, Status.PASS, measured, figures=figures), "own"
    if "other" in movers and not {"own", "both"} & set(movers):
        swap_c = _swap_text(fpga, "counter_channel")
        swap_p = _swap_text(fpga, "pwm_channel")
        if turned == {wheel}:
            advice = (
                f"the {wheel} wheel turned but counter {oth_ch} (the {other} wheel's) counted: "
                f"counter channels swapped: set {swap_c}"
            )
            return Check(name, Status.FAIL, measured, advice, cc[0], (*cc, *pc), figures), "other"
        if turned == {other}:
            advice = (
                f"pulsing the {wheel} PWM turned the {other} wheel: PWM channels swapped: "
                f"set {swap_p}"
            )
            return Check(name, Status.FAIL, measured, advice, pc[0], (*pc, *cc), figures), "other"
        advice = (
            f"the {wheel} pulses moved counter {oth_ch} (the {other} wheel's): if the {wheel} "
            f"wheel turned, the counter channels are swapped: set {swap_c}; if the {other} "
            f"wheel turned, the PWM channels are: set {swap_p}"
        )
        return Check(name, Status.FAIL, measured, advice, None, (*cc, *pc), figures), "other"
    if all(m == "none" for m in movers):
        pwm_ch = getattr(fpga, f"pwm_channel_{wheel}")
        enc = f"fpga.counter_channel_{wheel}"
        pwm = f"fpga.pwm_channel_{wheel}"
        if turned is not None and wheel in turned:
            advice = (
                f"the {wheel} wheel turned but no counter counted: dead or unplugged encoder "
                f"(check the {wheel} encoder's cable and supply), or {enc} = {own_ch} is not "
                "the counter it is plugged into"
            )
            return Check(name, Status.FAIL, measured, advice, enc, (enc,), figures), "none"
        if turned is not None:
            advice = (
                f"no counts and the {wheel} wheel did not turn: the motor is not driven (its "
                f"bridge, the bridge's supply, the motor leads, {pwm} = {pwm_ch}), or the duty "
                "is too low to start it (--duty)"
            )
            return Check(name, Status.FAIL, measured, advice, pwm, (pwm, enc), figures), "none"
        advice = (
            f"no counts: dead or unplugged encoder (the {wheel} encoder's cable, {enc} = "
            f"{own_ch}), or the motor is not driven (bridge, leads, {pwm} = {pwm_ch})"
        )
        return Check(name, Status.FAIL, measured, advice, enc, (enc, pwm), figures), "none"
    advice = (
        f"the {wheel} pulses moved the counters inconsistently ({', '.join(movers)} for "
        "+d/-d): is the robot on blocks, its wheels free and not touching each other?"
    )
    return Check(name, Status.FAIL, measured, advice, None, (), figures), "both"


def _judge_direction(
    wheel: Wheel, pulses: Sequence[PulseResult], limits: Limits, fpga: FpgaConfig
) -> Check:
    name = f"{wheel} direction"
    moved = [p for p in pulses if limits.moved(*p.own())]
    counts = "/".join(f"{p.own()[0]:+d}" for p in pulses)
    ch = getattr(fpga, f"counter_channel_{wheel}")
    measured = f"counter {ch} counted {counts} for +d/-d"
    figures = {"counts": [p.own()[0] for p in pulses], "senses": [p.sense for p in pulses]}
    if len(moved) < len(pulses):
        still = "/".join(_duty_text(p.sense) for p in pulses if p not in moved)
        advice = (
            f"the {wheel} counter did not move for {still}: the wheel turns one way only (the "
            "bridge's direction input) or its counter counts one way only (one encoder channel, "
            "A or B, dead)"
        )
        return Check(name, Status.FAIL, measured, advice, None, (), figures)
    right = [(p.own()[0] > 0) == (p.sense > 0) for p in pulses]
    if all(right):
        return Check(name, Status.PASS, measured, figures=figures)
    if any(right):
        advice = (
            f"the {wheel} counter counted the same way for +d and -d: one encoder channel (A or "
            "B) dead, or a bridge that drives one way only"
        )
        return Check(name, Status.FAIL, measured, advice, None, (), figures)
    pwm = f"fpga.pwm_invert_{wheel}"
    ctr = f"fpga.counter_invert_{wheel}"
    pwm_now = getattr(fpga, f"pwm_invert_{wheel}")
    ctr_now = getattr(fpga, f"counter_invert_{wheel}")
    votes = set()
    for p in pulses:
        s = None if p.seen is None else p.seen.of(wheel)
        if s:
            votes.add("counter" if s == p.sense else "pwm")
    seen = _seen_texts(pulses)
    if seen:
        measured += f" ({seen})"
    if votes == {"pwm"}:
        advice = (
            f"the {wheel} wheel turned backward for a positive duty (its counter agrees with "
            f"it): set {pwm} = {str(not pwm_now).lower()}"
        )
        return Check(name, Status.FAIL, measured, advice, pwm, (pwm,), figures)
    if votes == {"counter"}:
        advice = (
            f"the {wheel} wheel turned forward but its counter counted down: set {ctr} = "
            f"{str(not ctr_now).lower()}"
        )
        return Check(name, Status.FAIL, measured, advice, ctr, (ctr,), figures)
    advice = (
        f"the {wheel} counter counts against the duty: if the wheel turned backward for +d, set "
        f"{pwm} = {str(not pwm_now).lower()}; if it turned forward, set {ctr} = "
        f"{str(not ctr_now).lower()} (watch the wheel, or answer hw-check's question)"
    )
    return Check(name, Status.FAIL, measured, advice, None, (pwm, ctr), figures)


def _judge_rate(wheel: Wheel, pulses: Sequence[PulseResult], mover: Mover, limits: Limits) -> Check:
    name = f"{wheel} rate"
    if mover in ("none",):
        return _skip(name, f"no counter moved for the {wheel} wheel (see {wheel} counter)")
    index = WHEELS.index(wheel) if mover in ("own", "both") else 1 - WHEELS.index(wheel)
    peaks = [abs(p.peak_rate_cps[index]) for p in pulses]
    expected = limits.expected_rate_cps
    fractions = [r / expected for r in peaks]
    lo, hi = limits.min_rate_fraction, limits.max_rate_fraction
    peak_text = "/".join(f"{r:.0f}" for r in peaks)
    pct = "/".join(f"{100 * f:.1f}" for f in fractions)
    measured = (
        f"peak {peak_text} counts/s for +d/-d = {pct} % of the no-load {expected:.0f} counts/s "
        f"at duty {limits.duty:.3f} (plausible {100 * lo:g}..{100 * hi:g} %)"
    )
    figures = {
        "peak_rate_cps": [round(r, 1) for r in peaks],
        "expected_rate_cps": round(expected, 1),
        "fractions": [round(f, 4) for f in fractions],
        "band": [lo, hi],
    }
    cpr = "control.encoder.counts_per_motor_rev"
    motor = ("control.motor.current_per_torque_a_per_nm", "control.motor.supply_voltage_v")
    if max(fractions) > hi:
        advice = (
            f"faster than the motor can turn at this duty: {cpr} is too low for this encoder "
            f"(a 4x excess: the encoder's lines were entered, not its quadrature counts), or the "
            f"motor constants are wrong ({', '.join(motor)})"
        )
        return Check(name, Status.FAIL, measured, advice, cpr, (cpr, *motor), figures)
    if min(fractions) < lo:
        advice = (
            f"slower than plausible: {cpr} is too high for this encoder, or the encoder sits "
            "behind the gearbox (control.drivetrain.gear_ratio times fewer counts), or the wheel "
            "is loaded or braked (is the robot on blocks? --min-rate)"
        )
        cands = (cpr, "control.drivetrain.gear_ratio")
        return Check(name, Status.FAIL, measured, advice, cpr, cands, figures)
    return Check(name, Status.PASS, measured, figures=figures)


def judge_wheel(
    wheel: Wheel, pulses: Sequence[PulseResult], limits: Limits, fpga: FpgaConfig
) -> list[Check]:
    """The three checks of one wheel from its pulses (+d, then -d): ``<wheel> counter`` (its
    configured counter, and only it, moved), ``<wheel> direction`` (in the sense of the
    duty), ``<wheel> rate`` (plausible against the no-load rate)."""
    counter, mover = _judge_counter(wheel, pulses, limits, fpga)
    if counter.passed:
        direction = _judge_direction(wheel, pulses, limits, fpga)
    else:
        direction = _skip(f"{wheel} direction", f"needs the {wheel} counter fixed first")
    return [counter, direction, _judge_rate(wheel, pulses, mover, limits)]


# --- watchdog -----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class WatchdogResult:
    """Both wheels driven at +d, then no more reloads.

    Attributes:
        timeout_s: the configured watchdog timeout.
        tripped_after_s: time from the last reload until the registers said tripped
            (``watchdog_tripped()``); None if they never did within ``waited_s``.
        waited_s: how long hw-check waited for the trip.
        drive_rate_cps: (left, right) counter rates over the end of the drive, before the trip.
        coast_rate_cps: (left, right) counter rates at the end of the coast time after it.
        coast_s: the coast time.
    """

    timeout_s: float
    tripped_after_s: float | None
    waited_s: float
    drive_rate_cps: tuple[float, float]
    coast_rate_cps: tuple[float, float]
    coast_s: float


def judge_watchdog(result: WatchdogResult, limits: Limits) -> list[Check]:
    """``watchdog trip`` (the card reports a trip after the timeout) and ``watchdog cut`` (the
    wheels stop being driven after it)."""
    ms = 1e3 * result.timeout_s
    if result.tripped_after_s is None:
        trip = Check(
            "watchdog trip",
            Status.FAIL,
            f"no trip reported {1e3 * result.waited_s:.0f} ms after the last reload "
            f"(timeout {ms:.0f} ms)",
            "the card does not trip: its watchdog is not running (GModeReg SOT, WDTimeOut) or "
            "this is not a HOSTMOT-4 window (fpga.device_path, fpga.window_offset_bytes)",
            None,
            ("fpga.device_path", "fpga.window_offset_bytes"),
            {"tripped_after_s": None, "timeout_s": result.timeout_s},
        )
        return [trip, _skip("watchdog cut", "the card reported no trip")]
    trip = Check(
        "watchdog trip",
        Status.PASS,
        f"tripped {1e3 * result.tripped_after_s:.1f} ms after the last reload "
        f"(timeout {ms:.0f} ms)",
        figures={
            "tripped_after_s": round(result.tripped_after_s, 4),
            "timeout_s": result.timeout_s,
        },
    )
    driven = [i for i in (0, 1) if abs(result.drive_rate_cps[i]) >= limits.moved_rate_cps]
    figures = {
        "drive_rate_cps": [round(r, 1) for r in result.drive_rate_cps],
        "coast_rate_cps": [round(r, 1) for r in result.coast_rate_cps],
        "coast_s": result.coast_s,
        "cut_ratio": CUT_RATIO,
    }
    if not driven:
        return [trip, _skip("watchdog cut", "no counter moved while driving (see the wheels)")]
    ratios = [abs(result.coast_rate_cps[i]) / abs(result.drive_rate_cps[i]) for i in driven]
    parts = ", ".join(
        f"{WHEELS[i]} {abs(result.drive_rate_cps[i]):.0f} -> {abs(result.coast_rate_cps[i]):.0f}"
        for i in driven
    )
    measured = f"counts/s before the trip -> {result.coast_s:g} s after it: {parts}"
    figures["ratios"] = [round(r, 3) for r in ratios]
    if max(ratios) > CUT_RATIO:
        advice = (
            "the watchdog does not cut the bridges: the wheels are still driven after the trip; "
            "check the bridges' enable wiring to the card's watchdog-gated output (PWM ENA)"
        )
        return [trip, Check("watchdog cut", Status.FAIL, measured, advice, None, (), figures)]
    return [trip, Check("watchdog cut", Status.PASS, measured, figures=figures)]


def reloaded_by_another(samples: Sequence[tuple[int, int]]) -> bool:
    """Whether someone else keeps the card's watchdog alive, from (GModeReg, WDTimer) samples
    taken over several watchdog timeouts without a reload of our own: it is armed (SOT and
    PWM enable) at every sample and WDTimer never reaches 0 (it would within one timeout
    without reloads) and goes back up at least once (a reload)."""
    from racbotd.fpga.hostmot4 import GMODE_PWM_ENABLE, GMODE_STOP_ON_WATCHDOG

    armed = GMODE_PWM_ENABLE | GMODE_STOP_ON_WATCHDOG
    if not samples:
        return False
    rises = 0
    previous = None
    for gmode, wd_timer in samples:
        if gmode & armed != armed or wd_timer == 0:
            return False
        if previous is not None and wd_timer > previous:
            rises += 1
        previous = wd_timer
    return rises > 0


# --- registers, kicker ----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RegisterRow:
    """A register configure() wrote: its name, the value written, the value read back, and the
    bits that read back what was written (the others are status or live inputs)."""

    name: str
    written: int
    read: int
    mask: int


def judge_registers(rows: Sequence[RegisterRow], error: str | None = None) -> Check:
    """``registers``: after configure(), every register reads back as written; ``error``:
    configure() itself failed (the message)."""
    cands = ("fpga.device_path", "fpga.window_offset_bytes")
    advice = (
        "the window does not hold what the driver writes: it is not the HOSTMOT-4 card's "
        "(fpga.device_path, fpga.window_offset_bytes: BAR5 of the PLX 9030, `lspci -d "
        "10b5:9030`), or the FPGA is not loaded with HOSTMOT-4"
    )
    figures = {r.name: {"written": r.written, "read": r.read} for r in rows}
    if error is not None:
        return Check("registers", Status.FAIL, f"configure() failed: {error}", advice, None, cands)
    bad = [r for r in rows if (r.read ^ r.written) & r.mask]
    if bad:
        text = ", ".join(f"{r.name} wrote {r.written:#06x} read {r.read:#06x}" for r in bad)
        return Check("registers", Status.FAIL, text, advice, None, cands, figures)
    return Check(
        "registers", Status.PASS, f"{len(rows)} registers read back as written", figures=figures
    )


@dataclass(frozen=True, slots=True)
class KickerResult:
    """One kicker pulse and what was read back.

    Attributes:
        port, bit: the configured output.
        pulse_s: how long the bit was held high.
        ddr_output: the port's direction register had the bit as an output during the pulse.
        high_during: the port's data register read the bit high during the pulse.
        low_after: it read low after.
        pulses_seen: kicker pulses the observer counted (sim: the card's counter, after minus
            before); None: no observer.
        observable: the observer could have seen it (the simulated card stepped while the bit
            was high: a pulse shorter than a card step can be missed, SIMULATOR.md).
    """

    port: str
    bit: int
    pulse_s: float
    ddr_output: bool
    high_during: bool
    low_after: bool
    pulses_seen: int | None = None
    observable: bool = True


def judge_kicker(result: KickerResult) -> Check:
    """``kicker``: the configured bit is an output that was driven high, then low; and the
    observer, if any, saw one pulse."""
    where = f"port {result.port} bit {result.bit}"
    measured = (
        f"{where}, {1e3 * result.pulse_s:.1f} ms: DDR {'output' if result.ddr_output else 'input'}"
        f", read {'high' if result.high_during else 'low'} during the pulse, "
        f"{'low' if result.low_after else 'high'} after"
    )
    figures: dict[str, object] = {
        "port": result.port,
        "bit": result.bit,
        "pulse_s": result.pulse_s,
        "ddr_output": result.ddr_output,
        "high_during": result.high_during,
        "low_after": result.low_after,
        "pulses_seen": result.pulses_seen,
    }
    fields = ("fpga.kicker_port", "fpga.kicker_bit")
    if not (result.ddr_output and result.high_during and result.low_after):
        advice = (
            f"{where} does not behave as an output the driver controls: another bit, port or "
            "card (fpga.kicker_port, fpga.kicker_bit)"
        )
        return Check("kicker", Status.FAIL, measured, advice, None, fields, figures)
    if result.pulses_seen is not None:
        if not result.observable and result.pulses_seen == 0:
            measured += "; the simulated card did not step during the pulse (not observed)"
        else:
            measured += f"; the card counted {result.pulses_seen} kicker pulse(s)"
            if result.pulses_seen != 1:
                advice = (
                    f"the kicker did not see one pulse on {where}: the kicker is wired to "
                    "another bit or port (fpga.kicker_bit, fpga.kicker_port)"
                )
                field = "fpga.kicker_bit"
                return Check("kicker", Status.FAIL, measured, advice, field, fields, figures)
    return Check("kicker", Status.PASS, measured, figures=figures)
