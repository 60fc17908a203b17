"""The daemon's soft-side decisions, sans-IO: commands, camera frames and tick records in,
records for the control loop out.

:class:`SoftCore` owns what is too slow or too variable for a tick: the motion planner
(commands compiled into plans), the kicker's recharge lock-out, the EKF (each camera frame
fused with its latency replay over the odometry the control loop publishes) and the
operator-halt and localisation rules. It talks to the control loop (a
:class:`~racbotd.realtime.core.HardCore`, in another process or, in lock-step, in this one)
only through :attr:`SoftCore.outbox` (messages for it) and :meth:`SoftCore.on_tick` /
:meth:`SoftCore.on_event` (what it published). Time is always an argument and nothing here
reads a clock, sleeps or touches a socket, so the asyncio shell, the lock-step simulator
and replay drive the same code.

Rules implemented here (DAEMON.md, "Safety"); the control loop owns the others (Halt on the
card, deadman, soft-side timeout, faults):

- **Halt**: a ``halt`` message at once (the control loop clears the PWM when it reads it,
  between ticks), the planner halted, the kicker's pulse dropped.
- **Operator halt**: a Halt from the control socket latches. Until a motion command from the
  control socket releases it, motion commands from the brain are refused with
  ``operator_halt``; so are those of control connections the shell does not let release it
  (older than the Halt and not its sender).
- **Fault**: mirrored from the control loop's events; a Kick is refused with
  ``fault_active`` while one holds; a motion command clears it (the control loop
  reconfigures the card when it installs the plan).
- **Not localised**: motion commands are refused with ``not_localised`` while the EKF has no
  pose (``safety.require_localised``); Halt and Kick are always taken.
- **Corrections**: after every change of the EKF's belief (a fused frame, a relocation) the
  ``map <- odom`` correction is sent (:mod:`racbotd.realtime.odometry`).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Any, Literal

import protocol
from protocol._messages import MAX_FIELD_COORD_M
from racbotd.config import RacbotdConfig
from racbotd.control import Pose, StepOutput, VisionSample
from racbotd.control.interfaces import ORIGIN, StepMode
from racbotd.estimation import OdometryVisionEKF, VisionClock, vision_sample
from racbotd.motion import Accepted, Kicker, KickPulse, MotionPlanner, PlanJob, Refused
from racbotd.motion.plan import encode_plan
from racbotd.realtime.odometry import correction_between
from racbotd.realtime.records import TickRecord

__all__ = [
    "COMMAND_TYPES",
    "DAEMON_REFUSAL_CODES",
    "FAULT_ACTIVE",
    "NOT_LOCALISED",
    "OPERATOR_HALT",
    "RATE_LIMITED",
    "SUPERSEDED",
    "UNEXPECTED_MESSAGE",
    "CommandSource",
    "CoreCounters",
    "SoftCore",
]

CommandSource = Literal["brain", "control"]
"""Who sent a command: the brain link or a racbotctl client on the control socket."""

NOT_LOCALISED = "not_localised"
OPERATOR_HALT = "operator_halt"
UNEXPECTED_MESSAGE = "unexpected_message"
FAULT_ACTIVE = "fault_active"
RATE_LIMITED = "rate_limited"
SUPERSEDED = "superseded"
DAEMON_REFUSAL_CODES: dict[str, str] = {
    NOT_LOCALISED: "a motion command (setVelocity, setTrajectory, setPoint) arrived while the "
    "estimator has no pose (no vision yet, or lost); reason gives the estimator's state.",
    OPERATOR_HALT: "a motion command from the brain while an operator Halt (from the control "
    "socket) is latched, or from a control connection opened before that Halt; a command "
    "from the connection that sent the Halt, or from a newer one, releases it.",
    FAULT_ACTIVE: "a Kick while a fault holds the outputs off (a motion command clears "
    "it), or a motion command after the card failed for good (the daemon no longer touches "
    "it); reason names the fault.",
    UNEXPECTED_MESSAGE: "a well-formed message the link does not take (e.g. a VisionFrame or "
    "a Telemetry sent to the daemon on the brain link); nothing happens.",
    RATE_LIMITED: "a command (Halt excepted) or a StatusRequest above its connection's rate "
    "(links.max_commands_per_s / command_burst, links.max_status_per_s / status_burst); "
    "nothing happens, reason gives the limit. Halt is never rate-limited.",
    SUPERSEDED: "a motion command that was still being planned or queued behind one (a long "
    "setTrajectory) when a later Halt arrived: it was dropped, never executed.",
}
"""Refusal codes the daemon adds to the motion layer's (PROTOCOL.md section 6)."""

MAX_EVENTS = 256
"""Log lines kept for the shell between two drains (bounded: a fault storm cannot grow it)."""
MAX_OUTBOX = 1024
"""Messages for the control loop kept between two drains."""
TELEMETRY_VIRTUAL_POINTS = 20
"""Virtual points per Telemetry (``motion.virtual_point_spacing_s`` apart: 2 s ahead at the
default 0.1 s; at most the protocol's 64)."""
COMMAND_TYPES = (
    protocol.SetVelocity,
    protocol.SetTrajectory,
    protocol.SetPoint,
    protocol.Halt,
    protocol.Kick,
)
"""The messages :meth:`SoftCore.command` takes (``protocol.Command`` as a tuple)."""


@dataclass
class CoreCounters:
    """Monotone counters reported in Status (names are the Status ``counters`` keys)."""

    ticks: int = 0
    commands: int = 0
    acks: int = 0
    refusals: int = 0
    halts: int = 0
    deadman_stops: int = 0
    soft_timeouts: int = 0
    vision_frames: int = 0
    vision_samples: int = 0
    tick_exceptions: int = 0
    faults: int = 0
    kicks: int = 0
    step_faults: int = 0  # ticks the control step itself zeroed (timing or non-finite)
    saturated_ticks: int = 0
    ticks_missed: int = 0  # deadlines the control loop skipped (its overruns)


class SoftCore:
    """One robot's soft-side control: see the module docstring for the rules.

    Lifecycle: :meth:`start` once; then :meth:`on_tick` / :meth:`on_event` for what the
    control loop publishes, :meth:`command` and :meth:`vision_frame` as messages arrive;
    drain :attr:`outbox` (messages for the control loop) and :attr:`events` (log lines).
    """

    def __init__(self, config: RacbotdConfig) -> None:
        self.config = config
        self.robot_id = config.robot.id
        self.estimator = OdometryVisionEKF(config.estimator, config.control.geometry)
        self.planner = MotionPlanner(
            config.motion, config.control.kinematic, config.control.geometry
        )
        self.kicker = Kicker(config.kicker)
        self.vision_clock = VisionClock(config.estimator.clock)
        self.counters = CoreCounters()
        self.events: collections.deque[str] = collections.deque(maxlen=MAX_EVENTS)
        self.outbox: list[list[Any]] = []
        self.fault_reason: str | None = None
        self.card_dead = False
        self.operator_halt = False
        self.last: TickRecord | None = None
        self.last_vision: VisionSample | None = None  # newest observation, for telemetry
        self.halt_times: dict[int, float] = {}  # halt id -> time the control loop cleared
        self._min_confidence = config.estimator.vision_noise.min_confidence
        self._require_localised = config.safety.require_localised
        self._next_plan_id = 1
        self._next_correction_id = 1
        self._next_kick_id = 1
        self._correction_due = True  # the first tick aligns odom with the EKF's start pose

    # --- lifecycle ---------------------------------------------------------------------------
    def start(self, now_s: float, pose: Pose | None = None) -> None:
        """The control loop started at ``now_s`` (its odometry origin): the EKF starts too,
        at ``pose`` when known (a lock-step run), else as configured (waiting for vision)."""
        self.estimator.reset(pose, now_s)
        # The control loop's odometry frame starts at the origin with its first latch: the
        # correction that maps it onto the EKF's start is the start pose itself.
        self.last = None
        self._send_correction(ORIGIN)

    # --- state -------------------------------------------------------------------------------
    @property
    def mode(self) -> protocol.Mode:
        """The protocol's mode string: ``fault`` or the planner's mode."""
        return "fault" if self.fault_reason is not None else self.planner.mode

    @property
    def faults(self) -> list[str]:
        """Active faults (empty when healthy)."""
        return [] if self.fault_reason is None else [self.fault_reason]

    @property
    def localised(self) -> bool:
        """The estimator has a usable pose."""
        return self.estimator.localised

    @property
    def last_output(self) -> StepOutput | None:
        """The control step's output of the newest tick record (None before the first)."""
        return None if self.last is None else self.last.output

    # --- from the control loop ---------------------------------------------------------------
    def on_tick(self, record: TickRecord) -> None:
        """A tick record: the EKF propagates on its travels; counters; a due correction."""
        c = self.counters
        c.ticks += 1
        c.ticks_missed += record.timing.missed
        inputs, out = record.inputs, record.output
        if inputs.status != 0:
            c.tick_exceptions += inputs.status == 1
        elif out.fault:
            c.step_faults += 1
        c.saturated_ticks += out.saturated
        self.estimator.propagate(inputs.d_left_m, inputs.d_right_m, inputs.time_s)
        self.last = record
        if self._correction_due:
            self._send_correction()

    def on_event(self, event: list[Any]) -> None:
        """An event of the control loop (``[name, time_s, ...]``, records.EVENTS)."""
        name, t = event[0], event[1]
        if name == "fault":
            reason, new = event[2], event[4]
            if new:
                self.counters.faults += 1
            self.fault_reason = reason
            self.events.append(f"FAULT at t={t:.3f} s: {reason}")
        elif name == "card_dead":
            self.card_dead = True
        elif name == "fault_cleared":
            self.fault_reason = None
            self.events.append(f"fault cleared by a new command (was: {event[3]})")
        elif name == "fault_clear_failed":
            self.events.append(f"the fault could not be cleared: {event[3]}")
            self.planner.halt(t)  # nothing resumes while the card is not back
        elif name == "halt":
            self.halt_times[event[2]] = t
            if len(self.halt_times) > 64:
                self.halt_times.pop(next(iter(self.halt_times)))
        elif name in ("deadman", "soft_timeout"):
            plan_id, quiet = event[2], event[3]
            if plan_id == self._next_plan_id - 1:  # about the plan this side knows in force
                self.planner.halt(t)
            if name == "deadman":
                self.counters.deadman_stops += 1
                self.events.append(
                    f"deadman: no command for {quiet:.2f} s in velocity control "
                    f"(safety.command_timeout_s = {self.config.safety.command_timeout_s:g} s):"
                    " stopped"
                )
            else:
                self.counters.soft_timeouts += 1
                self.events.append(
                    f"the control loop heard nothing from this side for {quiet:.3f} s "
                    f"(safety.soft_timeout_s = {self.config.safety.soft_timeout_s:g} s): "
                    "it stopped the robot"
                )
        elif name == "encoder_glitch":
            self.events.append(
                f"encoder: implausible counter read rejected at t={t:.3f} s ({event[2]} so "
                f"far; bound control.encoder.max_wheel_speed_mps = "
                f"{self.config.control.encoder.max_wheel_speed_mps:g} m/s)"
            )
        elif name == "bad_message":
            self.events.append(f"the control loop refused a record: {event[2]}")

    @property
    def encoder_glitches(self) -> int:
        """Implausible counter reads the control loop rejected so far."""
        return 0 if self.last is None else self.last.inputs.encoder_glitches

    # --- camera frames -----------------------------------------------------------------------
    def vision_frame(self, frame: protocol.VisionFrame, receive_s: float) -> None:
        """A camera frame arrived at ``receive_s`` (local clock): this robot's observation
        is fused now (latency replay over the published odometry), the correction sent."""
        self.counters.vision_frames += 1
        sample = vision_sample(
            frame, self.robot_id, self.vision_clock, receive_s, self._min_confidence
        )
        if sample is None:
            return
        self.fuse(sample)

    def fuse(self, sample: VisionSample) -> None:
        """Fuse one camera pose (capture time on the local clock) and send the correction."""
        self.counters.vision_samples += 1
        self.last_vision = sample
        self.estimator.correct(sample)
        if self.last is not None:
            self._send_correction()
        else:
            self._correction_due = True

    def _send_correction(self, odom: Pose | None = None) -> None:
        """The correction from the EKF's belief now and the odometry pose of the same
        instant (the newest tick's, or ``odom``)."""
        if odom is None:
            assert self.last is not None
            odom = self.last.odom
        est = self.estimator
        t = correction_between(est.pose, odom)
        scale_left, scale_right = est.wheel_scales
        cid = self._next_correction_id
        self._next_correction_id += 1
        self._correction_due = False
        self._send(["correction", cid, t.x_m, t.y_m, t.h_rad, scale_left, scale_right])

    # --- commands ----------------------------------------------------------------------------
    def command(
        self,
        message: protocol.Command,
        source: CommandSource,
        now_s: float,
        may_release_halt: bool = True,
    ) -> Accepted | KickPulse | Refused | PlanJob:
        """Execute a command received at ``now_s``: a result to answer, or a
        :class:`~racbotd.motion.PlanJob` still to run (then :meth:`finish` it).

        ``may_release_halt``: a motion command from the control socket may release an
        operator halt (the shell allows it only to the connection that sent the Halt or to
        one opened after it).
        """
        self.counters.commands += 1
        if isinstance(message, protocol.Halt):
            return self._answered(self.halt(source, now_s))
        if isinstance(message, protocol.Kick):
            return self._answered(self._kick(message, source, now_s))
        if self.operator_halt:
            if source != "control" or not may_release_halt:
                return self._answered(_operator_halt_refusal())
            self.operator_halt = False
            self.events.append("operator halt released by a command from the control socket")
        if self.card_dead:
            return self._answered(
                Refused(
                    FAULT_ACTIVE,
                    f"the card is not touched any more, nothing can clear the fault: "
                    f"{self.fault_reason}",
                )
            )
        if self._require_localised and not self.estimator.localised:
            return self._answered(Refused(NOT_LOCALISED, self.estimator.status().reason))
        pose, velocity = self._pose_and_twist()
        return self.planner.start(message, pose, now_s, velocity)

    def finish(self, job: PlanJob) -> Accepted | Refused:
        """A finished (or dropped) job: its plan goes to the control loop; the answer."""
        if job.result is None:  # dropped before it finished: a Halt came after it
            return self._answered(
                Refused(SUPERSEDED, "a Halt arrived while this command was being planned")
            )
        if isinstance(job.result, Accepted) and job.plan is not None and not job.dropped:
            plan_id = self._next_plan_id
            self._next_plan_id += 1
            self._send(["plan", plan_id, encode_plan(job.plan)])
        return self._answered(job.result)

    def superseded(self, why: str) -> Refused:
        """A command dropped before it was executed (a Halt came after it): counted, and
        the answer."""
        self.counters.commands += 1
        return self._answered(Refused(SUPERSEDED, why))

    def frame_record(self, frame: protocol.VisionFrame) -> dict[str, object]:
        """What a replay needs of a camera frame: its header and this robot's observations."""
        return {
            "type": "VisionFrame",
            "seq": frame.seq,
            "frame": frame.frame,
            "capture_time_s": frame.capture_time_s,
            "observations": [
                obs.model_dump(exclude_none=True)
                for obs in frame.observations
                if obs.robot_id == self.robot_id
            ],
        }

    def _answered(self, result: Accepted | KickPulse | Refused) -> Accepted | KickPulse | Refused:
        if isinstance(result, Refused):
            self.counters.refusals += 1
        else:
            self.counters.acks += 1
        return result

    def halt(self, source: CommandSource, now_s: float) -> Accepted:
        """Halt: the control loop clears the PWM at once; planner halted, kick dropped."""
        self.counters.halts += 1
        halt_id = self._next_plan_id
        self._next_plan_id += 1
        self.planner.halt(now_s)
        self.kicker.cancel()
        self._send(["halt", halt_id])
        if source == "control":
            self.operator_halt = True
        return Accepted()

    def _kick(
        self, message: protocol.Kick, source: CommandSource, now_s: float
    ) -> KickPulse | Refused:
        """A kick pulse, unless an operator halt or a fault holds the outputs off."""
        if self.operator_halt and source == "brain":
            return _operator_halt_refusal()
        if self.fault_reason is not None:
            return Refused(
                FAULT_ACTIVE,
                f"outputs are held off by a fault ({self.fault_reason}); a motion command "
                "clears it",
            )
        result = self.kicker.request(message.power, now_s)
        if isinstance(result, KickPulse):
            self.counters.kicks += 1
            kick_id = self._next_kick_id
            self._next_kick_id += 1
            self._send(["kick", kick_id, result.start_s, result.end_s])
        return result

    def _send(self, record: list[Any]) -> None:
        if len(self.outbox) < MAX_OUTBOX or record[0] == "halt":
            self.outbox.append(record)

    def _pose_and_twist(self) -> tuple[Pose, tuple[float, float]]:
        """The EKF's pose at the newest tick (what the controller steers by from the next
        tick on) and the measured twist of that tick."""
        pose = self.estimator.pose
        out = self.last_output
        if out is None or not (math.isfinite(out.v_mps) and math.isfinite(out.w_radps)):
            return pose, (0.0, 0.0)
        return pose, (out.v_mps, out.w_radps)

    # --- reports -------------------------------------------------------------------------------
    def telemetry(
        self,
        seq: int,
        stamp_s: float,
        loop: protocol.LoopStats | None,
        links: dict[str, protocol.LinkState] | None = None,
        true_pose: Pose | tuple[float, float, float] | None = None,
    ) -> protocol.Telemetry | None:
        """A Telemetry snapshot of the newest tick (None before the first one); ``loop``,
        ``links`` and ``true_pose`` (x, y, h of a simulated robot) are the shell's to
        report."""
        out = self.last_output
        if out is None:
            return None
        pose = wire_pose(out.x_m, out.y_m, out.h_rad)
        if pose is None:
            return None
        status = self.estimator.status()
        vision = self.last_vision
        vision_pose = None if vision is None else wire_pose(vision.x_m, vision.y_m, vision.h_rad)
        tracking = out.mode in (StepMode.TRACK, StepMode.APPROACH, StepMode.ALIGN)
        reference = wire_pose(out.ref_x_m, out.ref_y_m, out.ref_h_rad) if tracking else None
        error = (
            protocol.TrackingError(
                x_m=out.x_e_m, y_m=out.y_e_m, heading_rad=math.remainder(out.h_e_rad, math.tau)
            )
            if reference is not None
            else None
        )
        held = self.fault_reason is not None or bool(self.last and self.last.inputs.outputs_held)
        return protocol.Telemetry(
            seq=seq,
            stamp_s=max(stamp_s, 0.0),
            mode=self.mode,
            localised=status.localised,
            pose=pose,
            covariance=[_finite(c) for c in status.covariance],
            v_mps=_finite(out.v_mps),
            w_radps=_finite(out.w_radps),
            reference=reference,
            tracking_error=error,
            mass_kg=max(_finite(out.mass_kg), 0.0),
            inertia_kgm2=max(_finite(out.inertia_kgm2), 0.0),
            pwm=[0, 0] if held else [out.pwm_word_left, out.pwm_word_right],
            loop=loop,
            faults=self.faults,
            links=links,
            estimator=status.mode,
            vision_age_s=status.last_vision_age_s
            if math.isfinite(status.last_vision_age_s) and status.last_vision_age_s >= 0.0
            else None,
            v_d_mps=out.v_d_mps if math.isfinite(out.v_d_mps) else None,
            w_d_radps=out.w_d_radps if math.isfinite(out.w_d_radps) else None,
            vision_pose=vision_pose,
            virtual_points=self._telemetry_virtual_points(out.time_s),
            true_pose=None if true_pose is None else wire_pose(*true_pose),
        )

    def _telemetry_virtual_points(self, time_s: float) -> list[protocol.Point] | None:
        """The planner's next virtual points from ``time_s`` as wire Points (repeats of one
        point, as a setPoint's, collapse to one); None when it has none (idle, halted)."""
        points: list[protocol.Point] = []
        last: tuple[float, float] | None = None
        bound = MAX_FIELD_COORD_M
        for ref in self.planner.virtual_points(time_s, TELEMETRY_VIRTUAL_POINTS):
            xy = (ref[0], ref[1])
            if xy == last or not all(math.isfinite(v) and abs(v) <= bound for v in xy):
                continue
            last = xy
            points.append(protocol.Point(x_m=xy[0], y_m=xy[1]))
        return points or None

    def pose_message(self) -> protocol.Pose | None:
        """The pose the controller uses as a wire Pose (None when not localised:
        PROTOCOL.md, Status)."""
        if not self.estimator.localised:
            return None
        pose = self.estimator.pose
        return wire_pose(pose.x_m, pose.y_m, pose.h_rad)

    # --- explicit state (flight-recorder snapshots) -------------------------------------------
    def state(self) -> dict[str, Any]:
        """Everything that evolves on this side, as plain msgpack-able values (bit for bit):
        the EKF, the planner's plan in force, the kicker, the vision clock, the counters,
        the messages not yet sent, the fault mirror, the operator halt, the newest tick
        record and camera sample, the halt times and the id counters. The log lines
        (:attr:`events`) are not state: nothing decides on them."""
        last = self.last
        return {
            "estimator": self.estimator.snapshot(),
            "planner": self.planner.state(),
            "kicker": self.kicker.state(),
            "vision_clock": self.vision_clock.state(),
            "counters": list(vars(self.counters).values()),
            "outbox": [list(m) for m in self.outbox],
            "fault_reason": self.fault_reason,
            "card_dead": self.card_dead,
            "operator_halt": self.operator_halt,
            "last": None
            if last is None
            else [list(last.timing), list(last.inputs), list(last.output)],
            "last_vision": None if self.last_vision is None else list(self.last_vision),
            "halt_times": [[k, v] for k, v in self.halt_times.items()],
            "ids": [self._next_plan_id, self._next_correction_id, self._next_kick_id],
            "correction_due": self._correction_due,
        }

    def restore(self, state: dict[str, Any]) -> None:
        """Set the state from :meth:`state` (same configuration; offline replay)."""
        from racbotd.realtime.records import TickInputs, TickTiming

        self.estimator.restore(state["estimator"])
        self.planner.restore(state["planner"])
        self.kicker.restore(state["kicker"])
        self.vision_clock.restore(state["vision_clock"])
        self.counters = CoreCounters(*state["counters"])
        self.outbox = [list(m) for m in state["outbox"]]
        self.fault_reason = state["fault_reason"]
        self.card_dead = bool(state["card_dead"])
        self.operator_halt = bool(state["operator_halt"])
        last = state["last"]
        if last is None:
            self.last = None
        else:
            timing, inputs, output = last
            mode_at = StepOutput._fields.index("mode")
            output = list(output)
            output[mode_at] = StepMode(output[mode_at])
            self.last = TickRecord(TickTiming(*timing), TickInputs(*inputs), StepOutput(*output))
        vision = state["last_vision"]
        self.last_vision = None if vision is None else VisionSample(*vision)
        self.halt_times = {int(k): v for k, v in state["halt_times"]}
        self._next_plan_id, self._next_correction_id, self._next_kick_id = state["ids"]
        self._correction_due = bool(state["correction_due"])


def _operator_halt_refusal() -> Refused:
    return Refused(
        OPERATOR_HALT,
        "an operator Halt from the control socket is in force; a command from the "
        "racbotctl connection that sent it, or from a newer one, releases it",
    )


def _finite(value: float) -> float:
    return value if math.isfinite(value) else 0.0


def wire_pose(x_m: float, y_m: float, h_rad: float) -> protocol.Pose | None:
    """A pose as the wire's Pose; None when not finite or off the field's bounds."""
    if not (math.isfinite(x_m) and math.isfinite(y_m) and math.isfinite(h_rad)):
        return None
    bound = MAX_FIELD_COORD_M
    if abs(x_m) > bound or abs(y_m) > bound:
        return None
    return protocol.Pose(x_m=x_m, y_m=y_m, heading_rad=math.remainder(h_rad, math.tau))
