"""The daemon's decisions, sans-IO: commands in, one control tick at a time, PWM out.

:class:`RobotCore` owns the control step, the EKF, the motion planner and the kicker, and
talks to the card only through the :class:`~racbotd.fpga.hostmot4.Hostmot4Driver` (a
register window: the real card or the simulator's model, both synchronous). Time is always
an argument and nothing here reads a clock, sleeps or touches a socket, so the asyncio shell
(:mod:`racbotd.daemon.service`), the tests and offline replay drive the same code.

Safety rules implemented here (README, "Safety"):

- **Halt** clears the PWM on the card inside :meth:`RobotCore.command`, i.e. in the link's
  receiving callback, before any tick; the planner is halted (the next ticks brake to rest
  under control) and a running kick pulse is dropped.
- **Operator halt**: a Halt from the control socket latches. Until a motion command from the
  control socket releases it, motion commands from the brain are refused with
  ``operator_halt``; so are those of control connections the shell does not let release it
  (older than the Halt and not its sender).
- **Deadman**: in velocity control, no command for ``safety.command_timeout_s`` -> the planner
  halts (a controlled stop). Trajectories and setPoints have an end and run on.
- **Fault**: an exception in a tick, or the card's watchdog found tripped, clears the PWM
  first and enters ``fault``: PWM is held at zero (the watchdog still reloaded, odometry still
  integrated) until an accepted motion command clears it. If clearing the PWM itself fails,
  the core stops touching the card and its watchdog cuts the bridges.
- **Not localised**: motion commands are refused with ``not_localised`` while the estimator
  has no pose (``safety.require_localised``); Halt and Kick are always taken.

What happened is recorded as one-line :attr:`RobotCore.events` for the shell to log.
"""

from __future__ import annotations

import collections
import math
import pickle
import re
import traceback
from dataclasses import dataclass
from typing import Literal

import protocol
from protocol._messages import MAX_FIELD_COORD_M
from racbotd.config import RacbotdConfig
from racbotd.control import ControlStep, Pose, StepOutput, VisionSample
from racbotd.control.interfaces import Mode as StepMode
from racbotd.estimation import OdometryVisionEKF, VisionClock, vision_sample
from racbotd.flight.recorder import FlightRecorder
from racbotd.fpga.hostmot4 import Hostmot4Driver
from racbotd.motion import Accepted, Kicker, KickPulse, MotionPlanner, Refused

__all__ = [
    "COMMAND_TYPES",
    "DAEMON_REFUSAL_CODES",
    "FAULT_ACTIVE",
    "NOT_LOCALISED",
    "OPERATOR_HALT",
    "RATE_LIMITED",
    "UNEXPECTED_MESSAGE",
    "CommandSource",
    "CoreCounters",
    "RobotCore",
]

CommandSource = Literal["brain", "control"]
"""Who sent a command: the brain link or a racbotctl client on the control socket."""

NOT_LOCALISED = "not_localised"
OPERATOR_HALT = "operator_halt"
UNEXPECTED_MESSAGE = "unexpected_message"
FAULT_ACTIVE = "fault_active"
RATE_LIMITED = "rate_limited"
DAEMON_REFUSAL_CODES: dict[str, str] = {
    NOT_LOCALISED: "a motion command (setVelocity, setTrajectory, setPoint) arrived while the "
    "estimator has no pose (no vision yet, or lost); reason gives the estimator's state.",
    OPERATOR_HALT: "a motion command from the brain while an operator Halt (from the control "
    "socket) is latched, or from a control connection opened before that Halt; a command "
    "from the connection that sent the Halt, or from a newer one, releases it.",
    FAULT_ACTIVE: "a Kick while a fault holds the outputs off, or a motion command whose "
    "clearing of the fault failed (the card could not be reconfigured); reason names the "
    "fault.",
    UNEXPECTED_MESSAGE: "a well-formed message the link does not take (e.g. a VisionFrame or "
    "a Telemetry sent to the daemon on the brain link); nothing happens.",
    RATE_LIMITED: "a command (Halt excepted) or a StatusRequest above its connection's rate "
    "(links.max_commands_per_s / command_burst, links.max_status_per_s / status_burst); "
    "nothing happens, reason gives the limit. Halt is never rate-limited.",
}
"""Refusal codes the daemon adds to the motion layer's (PROTOCOL.md section 6)."""

SNAPSHOT_ATTRIBUTES = (
    "estimator",
    "step",
    "planner",
    "kicker",
    "vision_clock",
    "counters",
    "fault_reason",
    "operator_halt",
    "last_output",
    "card_dead",
    "_pending_vision",
    "_last_command_s",
    "_kicker_on",
)
"""The core's state: what :meth:`RobotCore.snapshot` saves (not the driver, the config or
the events)."""
_DRIVER_CALL = re.compile(r"driver\.(\w+)\(")

MAX_EVENTS = 256
"""Events kept for the shell between two drains (bounded: a fault storm cannot grow it)."""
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
"""The messages :meth:`RobotCore.command` takes (``protocol.Command`` as a tuple)."""


@dataclass
class CoreCounters:
    """Monotone counters reported in Status (names are the Status ``counters`` keys)."""

    ticks: int = 0
    commands: int = 0
    acks: int = 0
    refusals: int = 0
    halts: int = 0
    deadman_stops: int = 0
    vision_frames: int = 0
    vision_samples: int = 0
    tick_exceptions: int = 0
    faults: int = 0
    kicks: int = 0
    step_faults: int = 0  # ticks the control step itself zeroed (timing or non-finite)
    saturated_ticks: int = 0


class RobotCore:
    """One robot's control: see the module docstring for the rules.

    Lifecycle: :meth:`start` (configures the card, latches the counters), then
    :meth:`tick` once per control period and :meth:`command` / :meth:`vision_frame` as
    messages arrive, :meth:`shutdown` last (fail-safe stop of the card).
    """

    def __init__(self, config: RacbotdConfig, driver: Hostmot4Driver) -> None:
        self.config = config
        self.driver = driver
        self.robot_id = config.robot.id
        self.estimator = OdometryVisionEKF(config.estimator, config.control.geometry)
        self.step = ControlStep(config.control, self.estimator)
        self.planner = MotionPlanner(
            config.motion, config.control.kinematic, config.control.geometry
        )
        self.kicker = Kicker(config.kicker)
        self.vision_clock = VisionClock(config.estimator.clock)
        self.counters = CoreCounters()
        self.events: collections.deque[str] = collections.deque(maxlen=MAX_EVENTS)
        self.fault_reason: str | None = None
        self.operator_halt = False
        self.last_output: StepOutput | None = None
        self.card_dead = False  # clearing the PWM failed: hands off, the watchdog cuts it
        self._timeout_s = config.safety.command_timeout_s
        self._min_confidence = config.estimator.vision_noise.min_confidence
        self._require_localised = config.safety.require_localised
        self._pending_vision: VisionSample | None = None
        self.last_vision: VisionSample | None = None  # newest observation, for telemetry
        self._last_command_s = -math.inf
        self._kicker_on = False
        self._glitches_seen = 0  # encoder reads rejected as implausible, as last logged
        self._fault_reasons_logged: set[str] = set()  # this fault's reasons already logged
        self.recorder: FlightRecorder | None = None
        """The flight recorder, when recording (the shell attaches it before :meth:`start`)."""
        self._failures: dict[str, str] = {}  # card accesses that raised in this entry point
        self._tick_counts: tuple[int, int] | None = None  # latched in the current tick
        self._fault_counts: tuple[int, int] | None = None  # latched while clearing a fault

    # --- lifecycle ---------------------------------------------------------------------------
    def start(self, now_s: float) -> None:
        """Configure the card and latch the counters as the odometry origin at ``now_s``."""
        self.driver.configure()
        c_l, c_r = self.driver.latch_and_read_counts()
        self.step.reset(c_l, c_r, now_s)
        self.events.append("card configured, counters latched; control step reset")
        if self.recorder is not None:
            self.recorder.begin_file(now_s, self.snapshot())

    def shutdown(self) -> None:
        """Fail-safe stop of the card: PWM cleared first, outputs disabled (may raise)."""
        self.kicker.cancel()
        self.driver.shutdown()
        if self.recorder is not None:
            self.recorder.flush()

    def snapshot(self) -> bytes:
        """The state (:data:`SNAPSHOT_ATTRIBUTES`) as bytes: each recording file starts with
        one, so a replay can start there. A pickle: read it only from trusted files."""
        return pickle.dumps(
            {name: getattr(self, name) for name in SNAPSHOT_ATTRIBUTES},
            protocol=pickle.HIGHEST_PROTOCOL,
        )

    def restore(self, snapshot: bytes) -> None:
        """Set the state from a :meth:`snapshot` (offline replay)."""
        for name, value in pickle.loads(snapshot).items():
            setattr(self, name, value)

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

    # --- the tick ------------------------------------------------------------------------------
    def tick(self, now_s: float) -> StepOutput | None:
        """One control period at ``now_s``: latch, step, PWM, kicker, watchdog reload.

        Never raises: an exception enters the fault state (PWM cleared first). Returns the
        step's output, None when the tick faulted before the step produced one.
        """
        self.counters.ticks += 1
        if self.card_dead:
            if self.recorder is not None:
                self.recorder.tick_error(now_s, {}, "card dead: not touched", None)
            return None
        self._tick_counts = None
        try:
            return self._tick(now_s)
        except Exception as exc:
            self.counters.tick_exceptions += 1
            self._note_failure(exc)
            where = traceback.extract_tb(exc.__traceback__)[-1]
            message = (
                f"exception in the control tick: {type(exc).__name__}: {exc} "
                f"({where.filename.rsplit('/', 1)[-1]}:{where.lineno})"
            )
            self.enter_fault(message, now_s)
            if self.recorder is not None:
                self.recorder.tick_error(now_s, self._failures, message, self._tick_counts)
            self._failures = {}
            return None

    def _tick(self, now_s: float) -> StepOutput:
        driver = self.driver
        planner = self.planner
        if planner.mode == "velocity" and now_s - self._last_command_s > self._timeout_s:
            planner.halt(now_s)
            self.counters.deadman_stops += 1
            self.events.append(
                f"deadman: no command for {now_s - self._last_command_s:.2f} s in velocity "
                f"control (safety.command_timeout_s = {self._timeout_s:g} s): stopping"
            )
        c_l, c_r = self._tick_counts = driver.latch_and_read_counts()
        out = self.step.step(c_l, c_r, now_s, planner.sample(now_s))
        self.last_output = out
        if out.fault:
            self.counters.step_faults += 1
        self.counters.saturated_ticks += out.saturated
        if self.step.encoders.glitches != self._glitches_seen:
            self._encoder_glitch(now_s)
        tripped = driver.watchdog_tripped()
        if self.fault_reason is None and tripped:
            self.enter_fault(
                "the card's watchdog tripped (no reload within fpga.watchdog_timeout_us): "
                "PWM was cut",
                now_s,
            )
        if self.fault_reason is None:
            driver.write_pwm(out.pwm_word_left, out.pwm_word_right)
            kick = self.kicker.output(now_s)
            if kick != self._kicker_on:
                driver.set_kicker(kick)
                self._kicker_on = kick
        else:
            driver.write_pwm(0, 0)
        driver.reload_watchdog()
        self._fuse_pending_vision()
        recorder = self.recorder
        if recorder is not None:
            recorder.tick(now_s, c_l, c_r, tripped, self.fault_reason is not None, out)
            if recorder.rotation_due:
                recorder.begin_file(now_s, self.snapshot())
        return out

    def _encoder_glitch(self, now_s: float) -> None:
        """Log rejected encoder reads: the 1st, 2nd, 4th, 8th, ... (a broken encoder at
        1 kHz must not flood the log); every one is counted in Status."""
        glitches = self.step.encoders.glitches
        if glitches & (glitches - 1) == 0 or self._glitches_seen == 0:
            self.events.append(
                f"encoder: implausible counter read rejected at t={now_s:.3f} s ({glitches} so "
                f"far; bound control.encoder.max_wheel_speed_mps = "
                f"{self.config.control.encoder.max_wheel_speed_mps:g} m/s)"
            )
        self._glitches_seen = glitches

    def _fuse_pending_vision(self) -> None:
        """Fuse the newest camera frame *after* the tick's PWM write and watchdog reload.

        A frame arrives 40-100 ms late, so fusing it means a replay of the odometry since its
        capture (ESTIMATION.md): tens to hundreds of microseconds, rarely a millisecond. Done
        after the actuation, that cost never delays a PWM write; the corrected pose steers
        from the next tick on (1 ms later, against a frame 80 ms old).
        """
        vision, self._pending_vision = self._pending_vision, None
        if vision is not None:
            self.estimator.correct(vision)

    def enter_fault(self, reason: str, now_s: float) -> None:
        """PWM cleared first, then the fault state (held until a motion command clears it)."""
        try:
            self._outputs_off()
        except Exception as exc:
            self._note_failure(exc)
            self.card_dead = True
            reason += (
                f"; clearing the PWM failed too ({type(exc).__name__}: {exc}): no more card "
                "access, the watchdog cuts the bridges"
            )
        if self.fault_reason is None:
            self.counters.faults += 1
            self._fault_reasons_logged.clear()
        self.fault_reason = reason
        # A fault met on every tick (a card that keeps raising) is one log line per reason
        # while it lasts, not 1000 a second.
        if reason not in self._fault_reasons_logged:
            if len(self._fault_reasons_logged) < MAX_EVENTS:
                self._fault_reasons_logged.add(reason)
            self.events.append(f"FAULT at t={now_s:.3f} s: {reason}")

    def external_fault(self, reason: str, now_s: float) -> None:
        """A fault the shell found (the loop itself failed): recorded, then :meth:`enter_fault`."""
        self.enter_fault(reason, now_s)
        if self.recorder is not None:
            self.recorder.fault(now_s, reason, self._failures)
            self.recorder.flush()
        self._failures = {}

    def _note_failure(self, exc: BaseException) -> None:
        """Remember which card access raised (the replay raises there again)."""
        for frame in reversed(traceback.extract_tb(exc.__traceback__)):
            if frame.filename == __file__:
                match = _DRIVER_CALL.search(frame.line or "")
                if match is not None:
                    self._failures[match.group(1)] = f"{type(exc).__name__}: {exc}"
                return

    # --- messages ------------------------------------------------------------------------------
    def vision_frame(self, frame: protocol.VisionFrame, receive_s: float) -> None:
        """A camera frame arrived at ``receive_s`` (local clock): the next tick fuses this
        robot's observation in it (the newest frame wins)."""
        self.counters.vision_frames += 1
        if self.recorder is not None:
            self.recorder.vision(receive_s, self._frame_record(frame))
        sample = vision_sample(
            frame, self.robot_id, self.vision_clock, receive_s, self._min_confidence
        )
        if sample is not None:
            self.counters.vision_samples += 1
            self._pending_vision = sample
            self.last_vision = sample

    def command(
        self,
        message: protocol.Command,
        source: CommandSource,
        now_s: float,
        may_release_halt: bool = True,
    ) -> Accepted | KickPulse | Refused:
        """Execute a command received at ``now_s``; the result becomes an Ack or an Error.

        ``may_release_halt``: a motion command from the control socket may release an
        operator halt (the shell allows it only to the connection that sent the Halt or to
        one opened after it).
        """
        counters = self.counters
        counters.commands += 1
        self._fault_counts = None
        result = self._command(message, source, now_s, may_release_halt)
        if isinstance(result, Refused):
            counters.refusals += 1
        else:
            counters.acks += 1
        if self.recorder is not None:
            self.recorder.command(
                now_s,
                source,
                message.model_dump(exclude_none=True),
                "refused" if isinstance(result, Refused) else "ack",
                result.code if isinstance(result, Refused) else None,
                self._fault_counts,
                self._failures,
                may_release_halt,
            )
        self._failures = {}
        return result

    def _frame_record(self, frame: protocol.VisionFrame) -> dict[str, object]:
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

    def _command(
        self,
        message: protocol.Command,
        source: CommandSource,
        now_s: float,
        may_release_halt: bool,
    ) -> Accepted | KickPulse | Refused:
        if isinstance(message, protocol.Halt):
            return self.halt(source, now_s)
        if isinstance(message, protocol.Kick):
            return self._kick(message, source, now_s)
        if self.operator_halt:
            if source != "control" or not may_release_halt:
                return self._operator_halt_refusal()
            self.operator_halt = False
            self.events.append("operator halt released by a command from the control socket")
        if self._require_localised and not self.estimator.localised:
            return Refused(NOT_LOCALISED, self.estimator.status().reason)
        pose, velocity = self._pose_and_twist()
        result = self.planner.command(message, pose, now_s, velocity)
        if isinstance(result, Accepted):
            self._last_command_s = now_s
            if self.fault_reason is not None and not self._clear_fault(now_s):
                self.planner.halt(now_s)  # nothing may resume once the card is back
                return Refused(FAULT_ACTIVE, f"the fault could not be cleared: {self.fault_reason}")
        return result

    def _kick(
        self, message: protocol.Kick, source: CommandSource, now_s: float
    ) -> KickPulse | Refused:
        """A kick pulse, unless an operator halt or a fault holds the outputs off."""
        if self.operator_halt and source == "brain":
            return self._operator_halt_refusal()
        if self.fault_reason is not None:
            return Refused(
                FAULT_ACTIVE,
                f"outputs are held off by a fault ({self.fault_reason}); a motion command "
                "clears it",
            )
        result = self.kicker.request(message.power, now_s)
        if isinstance(result, KickPulse):
            self.counters.kicks += 1
        return result

    @staticmethod
    def _operator_halt_refusal() -> Refused:
        return Refused(
            OPERATOR_HALT,
            "an operator Halt from the control socket is in force; a command from the "
            "racbotctl connection that sent it, or from a newer one, releases it",
        )

    def _outputs_off(self) -> None:
        """PWM cleared on the card, kick pulse dropped and the kicker bit low (may raise)."""
        self.kicker.cancel()
        self.driver.clear_all_pwm()
        if self._kicker_on:
            self.driver.set_kicker(False)
            self._kicker_on = False

    def halt(self, source: CommandSource, now_s: float) -> Accepted:
        """Halt: PWM cleared on the card now, planner halted, kick dropped."""
        self.counters.halts += 1
        self.planner.halt(now_s)
        if not self.card_dead:
            try:
                self._outputs_off()
            except Exception as exc:
                self._note_failure(exc)
                self.enter_fault(f"clearing the PWM on Halt failed: {exc}", now_s)
        if source == "control":
            self.operator_halt = True
        return Accepted()

    def _pose_and_twist(self) -> tuple[Pose, tuple[float, float]]:
        pose = self.estimator.pose
        out = self.last_output
        if out is None or not (math.isfinite(out.v_mps) and math.isfinite(out.w_radps)):
            return pose, (0.0, 0.0)
        return pose, (out.v_mps, out.w_radps)

    def _clear_fault(self, now_s: float) -> bool:
        """Leave the fault state: the card is configured again and the control step restarts
        from the estimator's pose (adaptive estimates kept). False: the fault stays."""
        reason = self.fault_reason
        if self.card_dead:
            return False  # no more card access: the watchdog holds the bridges cut
        try:
            self.driver.configure()
            c_l, c_r = self._fault_counts = self.driver.latch_and_read_counts()
        except Exception as exc:
            self._note_failure(exc)
            self.enter_fault(
                f"reconfiguring the card to clear the fault failed: {type(exc).__name__}: {exc}",
                now_s,
            )
            return False
        pose = self.estimator.pose if self.estimator.localised else None
        self.step.reset(c_l, c_r, now_s, pose=pose, reset_adaptation=False)
        self.fault_reason = None
        self.events.append(f"fault cleared by a new command (was: {reason})")
        return True

    # --- reports -------------------------------------------------------------------------------
    def telemetry(
        self,
        seq: int,
        stamp_s: float,
        loop: protocol.LoopStats | None,
        links: dict[str, protocol.LinkState] | None = None,
        true_pose: Pose | tuple[float, float, float] | None = None,
    ) -> protocol.Telemetry | None:
        """A Telemetry snapshot of the last tick (None before the first one); ``loop``,
        ``links`` and ``true_pose`` (x, y, h of a simulated robot) are the shell's to
        report."""
        out = self.last_output
        if out is None:
            return None
        pose = _wire_pose(out.x_m, out.y_m, out.h_rad)
        if pose is None:
            return None
        status = self.estimator.status()
        vision = self.last_vision
        vision_pose = None if vision is None else _wire_pose(vision.x_m, vision.y_m, vision.h_rad)
        tracking = out.mode in (StepMode.TRACK, StepMode.APPROACH, StepMode.ALIGN)
        reference = _wire_pose(out.ref_x_m, out.ref_y_m, out.ref_h_rad) if tracking else None
        error = (
            protocol.TrackingError(
                x_m=out.x_e_m, y_m=out.y_e_m, heading_rad=math.remainder(out.h_e_rad, math.tau)
            )
            if reference is not None
            else None
        )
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
            pwm=[out.pwm_word_left, out.pwm_word_right] if self.fault_reason is None else [0, 0],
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
            true_pose=None if true_pose is None else _wire_pose(*true_pose),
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
        """The estimated pose as a wire Pose (None when not localised: PROTOCOL.md, Status)."""
        if not self.estimator.localised:
            return None
        pose = self.estimator.pose
        return _wire_pose(pose.x_m, pose.y_m, pose.h_rad)


def _finite(value: float) -> float:
    return value if math.isfinite(value) else 0.0


def _wire_pose(x_m: float, y_m: float, h_rad: float) -> protocol.Pose | None:
    if not (math.isfinite(x_m) and math.isfinite(y_m) and math.isfinite(h_rad)):
        return None
    bound = MAX_FIELD_COORD_M
    if abs(x_m) > bound or abs(y_m) > bound:
        return None
    return protocol.Pose(x_m=x_m, y_m=y_m, heading_rad=math.remainder(h_rad, math.tau))
