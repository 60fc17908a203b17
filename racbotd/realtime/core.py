"""HardCore: one control tick, sans-IO. The only wiring of the tick, everywhere.

The daemon's control-loop process, the lock-step simulator (scenarios, ``--lockstep`` demo,
benchmarks) and offline replay all run this class; time and the card (a
:class:`~racbotd.fpga.driver.CardDriver`: the
:class:`~racbotd.fpga.hostmot4.Hostmot4Driver` over any register window, or the replay's
driver) are arguments, nothing here reads a clock, sleeps, logs or touches a socket.

Per tick (:meth:`HardCore.tick`), in this order:

1. take what the soft side offered since the last tick, newest of each kind (one-slot
   buffers, ros2_control's realtime buffer): a compiled plan (clears a fault first), a
   ``map <- odom`` correction, a kick pulse;
2. safety: the soft side silent for ``safety.soft_timeout_s`` or, in velocity control, no
   command for ``safety.command_timeout_s`` (the deadman) -> the plan becomes a halt (a
   controlled stop);
3. latch and read the counters; the control step (odometry composed with the correction,
   the plan's reference, Kanayama / point law, envelope, adaptive dynamics, motor block);
4. the card's watchdog checked; the runaway monitor fed the step's output
   (:class:`~racbotd.control.runaway.RunawayMonitor`, ``safety.runaway_protection``: a
   wheel running away or stalled enters the fault); PWM written (zero while a fault holds:
   from the tick that found it), kicker bit, watchdog reloaded;
5. a :class:`~racbotd.realtime.records.TickInputs` and the step's output for the record.

:meth:`HardCore.halt` is the one path that acts at once, between ticks: PWM cleared on the
card, plan halted, kick dropped.

Faults: an exception in a tick, the card's watchdog found tripped, or a wheel's runaway or
stall (``wheel_runaway_<wheel>``, ``encoder_stalled_<wheel>``: CONTROL.md, "Runaway and
stall protection") clears the PWM first and holds it at zero (odometry still integrated,
the watchdog still reloaded) until a new plan clears it (the card is configured again and
the step restarts, adaptive estimates kept, the runaway monitor reset). If clearing the PWM
itself fails the core stops touching the card: its watchdog cuts the bridges. Which card
access failed is known from the stage the tick was in, not from tracebacks (a replay raises
at the same stage): each stage is the name of the :class:`~racbotd.fpga.driver.CardDriver`
method about to be called.

What happened leaves as :attr:`HardCore.events` (``[name, time_s, ...]`` lists, the
``EVENTS`` of :mod:`racbotd.realtime.records`), for the shell to send.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from racbotd.control.interfaces import Pose, Reference, ReferenceSource, StepMode, StepOutput
from racbotd.control.runaway import RunawayMonitor
from racbotd.control.step import ControlStep
from racbotd.fpga.driver import CardDriver
from racbotd.motion.plan import HALT, IDLE_PLAN, Plan, PlanSampler, decode_plan, encode_plan
from racbotd.realtime.odometry import CorrectedOdometry
from racbotd.realtime.records import TickInputs

__all__ = ["TICK_CARD_DEAD", "TICK_OK", "TICK_RAISED", "HardCore"]

TICK_OK = 0
TICK_RAISED = 1
TICK_CARD_DEAD = 2

MAX_PENDING_EVENTS = 256
"""Events kept between two drains (a fault storm cannot grow the list)."""


class HardCore:
    """The control loop's state and its tick (see the module docstring).

    Args:
        config: the configuration: a :class:`~racbotd.config.RacbotdConfig`, or the same
            values as :class:`~racbotd.realtime.params.Params` in the control loop's process.
            Read once here.
        driver: the card (only the :class:`~racbotd.fpga.driver.CardDriver` accesses).

    Lifecycle: :meth:`start` (configures the card, latches the counters), then :meth:`tick`
    once per period with :meth:`offer` / :meth:`halt` / :meth:`soft_alive` in between,
    :meth:`shutdown` last.
    """

    def __init__(self, config: Any, driver: CardDriver) -> None:
        control = config.control
        self.driver: CardDriver = driver
        self.odometry = CorrectedOdometry(control.geometry.wheelbase_m)
        self.step = ControlStep(control, self.odometry)
        self._deadman_s = float(config.safety.command_timeout_s)
        self._soft_timeout_s = float(config.safety.soft_timeout_s)
        self.runaway = RunawayMonitor(config.safety, control)
        """Each wheel's torque against its motion (fed only with safety.runaway_protection;
        its :meth:`~racbotd.control.runaway.RunawayMonitor.peaks` are the run's margins)."""
        self._runaway_on = bool(config.safety.runaway_protection)
        self._sampler: PlanSampler | _SourceSampler = PlanSampler(IDLE_PLAN)
        self.plan_id = 0
        self.correction_id = 0
        self.kick_id = 0
        self.kick: tuple[float, float] | None = None  # (start, end) of the pulse [s]
        self._kicker_on = False
        self._offered_plan: tuple[int, Plan] | None = None
        self._offered_correction: tuple[int, Pose, float, float] | None = None
        self._offered_kick: tuple[int, float, float] | None = None
        self.fault_reason: str | None = None
        self.card_dead = False
        self._last_soft_s = -math.inf
        self._glitches_seen = 0
        self._stage = ""  # the card access in progress (named in a fault's failures)
        self._counts: tuple[int, int] = (0, 0)
        self.last_output: StepOutput | None = None
        self.events: list[list[Any]] = []

    # --- lifecycle ---------------------------------------------------------------------------
    def start(self, now_s: float) -> None:
        """Configure the card and latch the counters as the odometry origin at ``now_s``."""
        self.driver.configure()
        c_l, c_r = self._counts = self.driver.latch_and_read_counts()
        self.step.reset(c_l, c_r, now_s)
        self.runaway.reset()
        self._last_soft_s = now_s
        self._event("started", now_s, c_l, c_r)
        self._event("snapshot", now_s, self.state())  # the first recording file opens here

    def shutdown(self) -> None:
        """Fail-safe stop of the card: PWM cleared first, outputs disabled (may raise)."""
        self.kick = None
        if not self.card_dead:
            self.driver.shutdown()

    # --- from the soft side ------------------------------------------------------------------
    @property
    def plan(self) -> Plan:
        """The plan in force."""
        return self._sampler.plan

    def soft_alive(self, now_s: float) -> None:
        """The soft side was heard from at ``now_s`` (any record counts)."""
        self._last_soft_s = now_s

    def track(self, source: ReferenceSource | Callable[[float], Reference]) -> None:
        """Track ``source`` instead of plans (tests and experiments on the control law; the
        daemon only ever installs plans). A later plan or Halt replaces it."""
        self._sampler = _SourceSampler(source)

    def offer_plan(self, plan_id: int, plan: Plan) -> None:
        """A compiled command, installed at the start of the next tick (newest wins)."""
        self._offered_plan = (plan_id, plan)

    def offer_correction(
        self, correction_id: int, correction: Pose, scale_left: float, scale_right: float
    ) -> None:
        """A new ``map <- odom`` correction for the next tick (newest wins)."""
        self._offered_correction = (correction_id, correction, scale_left, scale_right)

    def offer_kick(self, kick_id: int, start_s: float, end_s: float) -> None:
        """A kick pulse (the soft side's kicker checked the recharge lock-out)."""
        self._offered_kick = (kick_id, start_s, end_s)

    def halt(self, now_s: float, halt_id: int) -> None:
        """Halt now: PWM cleared on the card, plan halted (the next ticks brake to rest),
        kick dropped; what was offered before it is dropped too."""
        self._offered_plan = None
        self._offered_kick = None
        self._install(halt_id, Plan.halted(now_s))
        self.kick = None
        if not self.card_dead:
            try:
                self._outputs_off()
            except Exception as exc:
                self._enter_fault(f"clearing the PWM on Halt failed: {exc}", now_s, exc)
        self._event("halt", now_s, halt_id)

    def handle(self, record: list[Any], now_s: float) -> bool:
        """One message from the soft side (a decoded ``TO_HARD`` list); False for ``stop``.

        Malformed messages are reported (``bad_message``) and change nothing.
        """
        self._last_soft_s = now_s
        name = record[0]
        try:
            if name == "halt":
                self.halt(now_s, int(record[1]))
            elif name == "plan":
                self.offer_plan(int(record[1]), decode_plan(record[2]))
            elif name == "correction":
                _, cid, x, y, h, kl, kr = record
                self.offer_correction(int(cid), Pose(float(x), float(y), float(h)), kl, kr)
            elif name == "kick":
                _, kid, start, end = record
                self.offer_kick(int(kid), float(start), float(end))
            elif name == "snapshot":
                self._event("snapshot", now_s, self.state())
            elif name == "stop":
                return False
            elif name != "alive":
                raise ValueError(f"unknown message {name!r}")
        except (ValueError, TypeError, IndexError) as exc:
            self._event("bad_message", now_s, f"{name}: {exc}")
        return True

    # --- the tick ------------------------------------------------------------------------------
    def tick(self, now_s: float) -> tuple[TickInputs, StepOutput]:
        """One control period at ``now_s``. Never raises: an exception enters the fault state
        (PWM cleared first) and the record says so (``status``)."""
        if self.card_dead:
            return self._inputs(now_s, False, TICK_CARD_DEAD), self._zero(now_s)
        tripped = False
        try:
            self._take_offers(now_s)
            self._safety(now_s)
            driver = self.driver
            self._stage = "latch_and_read_counts"
            c_l, c_r = self._counts = driver.latch_and_read_counts()
            self._stage = ""
            out = self.step.step(c_l, c_r, now_s, self._sampler.sample(now_s))
            self.last_output = out
            if self.step.encoders.glitches != self._glitches_seen:
                self._encoder_glitch(now_s)
            self._stage = "watchdog_tripped"
            tripped = driver.watchdog_tripped()
            if self.fault_reason is None and tripped:
                self._enter_fault(
                    "the card's watchdog tripped (no reload within fpga.watchdog_timeout_us): "
                    "PWM was cut",
                    now_s,
                )
            if self._runaway_on and self.fault_reason is None:
                odo = self.odometry
                runaway = self.runaway.check(out, odo.d_left_m, odo.d_right_m)
                if runaway is not None:
                    self._enter_fault(runaway, now_s)  # PWM cleared, and zero written below
            if self.fault_reason is None:
                self._stage = "write_pwm"
                driver.write_pwm(out.pwm_word_left, out.pwm_word_right)
                kick = self.kick
                on = kick is not None and kick[0] <= now_s < kick[1]
                if on != self._kicker_on:
                    self._stage = "set_kicker"
                    driver.set_kicker(on)
                    self._kicker_on = on
            else:
                self._stage = "write_pwm"
                driver.write_pwm(0, 0)
            self._stage = "reload_watchdog"
            driver.reload_watchdog()
            self._stage = ""
            return self._inputs(now_s, tripped, TICK_OK), out
        except Exception as exc:
            stage = self._stage or "step"
            self._enter_fault(
                f"exception in the control tick ({stage}): {type(exc).__name__}: {exc}",
                now_s,
                exc,
            )
            return self._inputs(now_s, tripped, TICK_RAISED), self._zero(now_s)

    def _inputs(self, now_s: float, tripped: bool, status: int) -> TickInputs:
        odo = self.odometry
        c_l, c_r = self._counts
        return TickInputs(
            now_s,
            c_l,
            c_r,
            tripped,
            self.fault_reason is not None or self.card_dead,
            status,
            self.plan_id,
            self.correction_id,
            self.kick_id,
            self.step.encoders.glitches,
            odo.x_m,
            odo.y_m,
            odo.h_rad,
            odo.d_left_m,
            odo.d_right_m,
        )

    def _zero(self, now_s: float) -> StepOutput:
        # The step's own zero output (its last pose, NaN references): what a faulted tick
        # reports.
        return self.step._zero_output(now_s, math.nan, StepMode.FAULT, fault=True)

    def _take_offers(self, now_s: float) -> None:
        offered = self._offered_plan
        if offered is not None:
            self._offered_plan = None
            plan_id, plan = offered
            if self.fault_reason is not None and not self._clear_fault(now_s, plan_id):
                plan = Plan.halted(now_s)  # nothing may resume while the card is not back
            self._install(plan_id, plan)
        corr = self._offered_correction
        if corr is not None:
            self._offered_correction = None
            self.correction_id = corr[0]
            self.odometry.set_correction(corr[1], corr[2], corr[3])
        kick = self._offered_kick
        if kick is not None:
            self._offered_kick = None
            self.kick_id = kick[0]
            if self.fault_reason is None:
                self.kick = (kick[1], kick[2])

    def _safety(self, now_s: float) -> None:
        plan = self._sampler.plan
        if plan.mode in ("halted", "idle"):
            return
        quiet = now_s - self._last_soft_s
        if quiet > self._soft_timeout_s:
            self._event("soft_timeout", now_s, self.plan_id, quiet)
            self._install(self.plan_id, Plan.halted(now_s))
        elif plan.mode == "velocity" and now_s - plan.issued_s > self._deadman_s:
            self._event("deadman", now_s, self.plan_id, now_s - plan.issued_s)
            self._install(self.plan_id, Plan.halted(now_s))

    def _install(self, plan_id: int, plan: Plan) -> None:
        self.plan_id = plan_id
        self._sampler = PlanSampler(plan)

    def _encoder_glitch(self, now_s: float) -> None:
        """Report rejected encoder reads: the 1st, 2nd, 4th, 8th, ... (a broken encoder at
        1 kHz must not flood the log); the soft side counts every one from the records."""
        glitches = self.step.encoders.glitches
        if glitches & (glitches - 1) == 0 or self._glitches_seen == 0:
            self._event("encoder_glitch", now_s, glitches)
        self._glitches_seen = glitches

    # --- faults --------------------------------------------------------------------------------
    def _outputs_off(self) -> None:
        """PWM cleared on the card, kick dropped and the kicker bit low (may raise)."""
        self.kick = None
        self._stage = "clear_all_pwm"
        self.driver.clear_all_pwm()
        if self._kicker_on:
            self._stage = "set_kicker"
            self.driver.set_kicker(False)
            self._kicker_on = False
        self._stage = ""

    def _enter_fault(self, reason: str, now_s: float, exc: BaseException | None = None) -> None:
        """PWM cleared first, then the fault state (held until a new plan clears it)."""
        failures: dict[str, str] = {}
        if exc is not None and self._stage:
            failures[self._stage] = f"{type(exc).__name__}: {exc}"
        try:
            self._outputs_off()
        except Exception as off:
            failures[self._stage or "clear_all_pwm"] = f"{type(off).__name__}: {off}"
            self.card_dead = True
            reason += (
                f"; clearing the PWM failed too ({type(off).__name__}: {off}): no more card "
                "access, the watchdog cuts the bridges"
            )
            self._event("card_dead", now_s, reason)
        self._stage = ""
        new = self.fault_reason is None
        if new or reason != self.fault_reason:  # a card failing every tick: one event
            self._event("fault", now_s, reason, failures, new)
        self.fault_reason = reason

    def _clear_fault(self, now_s: float, plan_id: int) -> bool:
        """Leave the fault: the card configured again, the step restarted from the pose it
        has (odometry and adaptive estimates kept). False: the fault stays."""
        if self.card_dead:
            self._event("fault_clear_failed", now_s, plan_id, "the card is not touched any more")
            return False
        try:
            self._stage = "configure"
            self.driver.configure()
            self._stage = "latch_and_read_counts"
            c_l, c_r = self._counts = self.driver.latch_and_read_counts()
            self._stage = ""
        except Exception as exc:
            self._enter_fault(
                f"reconfiguring the card to clear the fault failed: {type(exc).__name__}: {exc}",
                now_s,
                exc,
            )
            self._event("fault_clear_failed", now_s, plan_id, self.fault_reason)
            return False
        self.step.reset(c_l, c_r, now_s, pose=None, reset_adaptation=False)
        self.runaway.reset()
        self._event("fault_cleared", now_s, plan_id, self.fault_reason, c_l, c_r)
        self.fault_reason = None
        return True

    def _event(self, name: str, now_s: float, *fields: Any) -> None:
        if len(self.events) < MAX_PENDING_EVENTS:
            self.events.append([name, now_s, *fields])

    # --- explicit state (flight-recorder snapshots) -------------------------------------------
    def state(self) -> dict[str, Any]:
        """Everything that evolves, as plain msgpack-able values (taken between ticks)."""
        return {
            "step": self.step.state(),
            "odometry": self.odometry.state(),
            "plan_id": self.plan_id,
            "plan": encode_plan(self._sampler.plan),
            "correction_id": self.correction_id,
            "kick_id": self.kick_id,
            "kick": None if self.kick is None else list(self.kick),
            "kicker_on": self._kicker_on,
            "fault_reason": self.fault_reason,
            "card_dead": self.card_dead,
            "last_soft_s": self._last_soft_s,
            "glitches_seen": self._glitches_seen,
            "counts": list(self._counts),
            "runaway": self.runaway.state(),
            "offered_plan": None
            if self._offered_plan is None
            else [self._offered_plan[0], encode_plan(self._offered_plan[1])],
            "offered_correction": None
            if self._offered_correction is None
            else [self._offered_correction[0], *self._offered_correction[1:]],
            "offered_kick": None if self._offered_kick is None else list(self._offered_kick),
        }

    def restore(self, state: dict[str, Any]) -> None:
        """Set the state from :meth:`state` (offline replay)."""
        self.step.restore(state["step"])
        self.odometry.restore(state["odometry"])
        self._install(state["plan_id"], decode_plan(state["plan"]))
        self.correction_id = state["correction_id"]
        self.kick_id = state["kick_id"]
        kick = state["kick"]
        self.kick = None if kick is None else (kick[0], kick[1])
        self._kicker_on = state["kicker_on"]
        self.fault_reason = state["fault_reason"]
        self.card_dead = state["card_dead"]
        self._last_soft_s = state["last_soft_s"]
        self._glitches_seen = state["glitches_seen"]
        self._counts = (state["counts"][0], state["counts"][1])
        runaway = state.get("runaway")  # absent from recordings made before the monitor
        if runaway is None:
            self.runaway.reset()
        else:
            self.runaway.restore(runaway)
        plan = state["offered_plan"]
        self._offered_plan = None if plan is None else (plan[0], decode_plan(plan[1]))
        corr = state["offered_correction"]
        self._offered_correction = (
            None if corr is None else (corr[0], Pose(*corr[1]), corr[2], corr[3])
        )
        kick = state["offered_kick"]
        self._offered_kick = None if kick is None else (kick[0], kick[1], kick[2])


class _SourceSampler:
    """A reference source in place of a plan (:meth:`HardCore.track`)."""

    __slots__ = ("plan", "sample")

    def __init__(self, source: ReferenceSource | Callable[[float], Reference]) -> None:
        sample = getattr(source, "sample", None)
        self.sample: Callable[[float], Reference] = sample if callable(sample) else source  # type: ignore[assignment]
        self.plan = Plan("trajectory", [(-math.inf, HALT)], -math.inf)
