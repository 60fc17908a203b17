"""MotionPlanner: the brain's motion commands turned into the reference the step tracks.

Functional core: no I/O, no clock; ``time_s`` and the robot's pose/velocity are arguments,
the same inputs give the same references. The daemon calls :meth:`MotionPlanner.command` from
the callback that received a command (and answers ``Ack``/``Error`` from its result) and
:meth:`MotionPlanner.sample` once per control tick.

A command is compiled into a :class:`~racbotd.motion.plan.Plan`: a short list of phases
(hold a point target or halt, a line of virtual points with a speed ramp, cubic Hermite
segments with point-target hand-overs, a setPoint's time-parametrised approach), each valid
from its start time. Everything is computed at command time: the control loop only samples
the plan (another process, which receives it as plain data). A setTrajectory of many
waypoints takes a while to compile (~0.5 ms a segment), a setPoint a few milliseconds (its
path search), so :meth:`MotionPlanner.start` returns a :class:`PlanJob` that a shell runs
one step (a segment, a candidate path) at a time, letting a Halt through in between. The
rules and their justifications are in MOTION.md.
"""

from __future__ import annotations

import math
from collections.abc import Generator

import protocol
from racbotd.config import KinematicControllerConfig, MotionConfig, RobotGeometryConfig
from racbotd.control.conventions import wrap_angle
from racbotd.control.interfaces import PointTarget, Pose, Reference, ReferenceSample
from racbotd.motion.approach import Approach, search_approach
from racbotd.motion.hermite import HermiteSegment, PlanLimits, SegmentCheck, choose_duration
from racbotd.motion.plan import (
    IDLE_PLAN,
    Curve,
    Hold,
    Line,
    MotionMode,
    Phase,
    Plan,
    PlanSampler,
)
from racbotd.motion.results import (
    EXCEEDS_LIMIT,
    INFEASIBLE_TRAJECTORY,
    TRAJECTORY_TOO_LONG,
    UNSUPPORTED_COMMAND,
    Accepted,
    Refused,
)

__all__ = ["MotionMode", "MotionPlanner", "PlanJob"]

_cos = math.cos
_sin = math.sin
_hypot = math.hypot
_atan2 = math.atan2

_SAME_POINT_M = 1e-6
"""Waypoints closer than this (and with equal velocities) are one point: the segment is
dropped (a brain repeating the robot's position as the first waypoint). Two waypoints this
close with different velocities are refused ``infeasible_trajectory``."""


class MotionPlanner:
    """Commands in, references out (a :class:`~racbotd.control.ReferenceSource`).

    Args:
        motion: planner settings (``RacbotdConfig.motion``).
        kinematic: the control step's envelope (``RacbotdConfig.control.kinematic``); the
            planner uses ``motion.limit_fraction`` of each of its limits.
        geometry: the robot's wheelbase, for the wheel-speed limit of curved segments.

    State: the phases of the command being executed and its :attr:`mode`. A new command
    replaces the current one (PROTOCOL.md section 5: commands are not queued); a refused
    command changes nothing.
    """

    def __init__(
        self,
        motion: MotionConfig,
        kinematic: KinematicControllerConfig,
        geometry: RobotGeometryConfig,
    ) -> None:
        f = motion.limit_fraction
        self.limits = PlanLimits(
            speed_mps=f * kinematic.max_speed_mps,
            accel_mps2=f * kinematic.max_accel_mps2,
            angular_speed_radps=f * kinematic.max_angular_speed_radps,
            angular_accel_radps2=f * kinematic.max_angular_accel_radps2,
            wheel_speed_mps=f * kinematic.max_wheel_speed_mps,
            half_wheelbase_m=0.5 * geometry.wheelbase_m,
            min_tracking_speed_mps=motion.min_tracking_speed_mps,
        )
        self.config = motion
        self._plan = IDLE_PLAN
        self._sampler = PlanSampler(IDLE_PLAN)

    # --- queries ----------------------------------------------------------------------------
    @property
    def plan(self) -> Plan:
        """The compiled command in force (what the control loop samples)."""
        return self._plan

    @property
    def mode(self) -> MotionMode:
        """What the planner executes: idle (no command yet), velocity, trajectory, point,
        halted."""
        return self._plan.mode

    @property
    def planned_duration_s(self) -> float | None:
        """Planned duration of the current trajectory (None for other commands)."""
        return self._plan.duration_s

    @property
    def waypoint_times_s(self) -> tuple[float, ...]:
        """Planned time [s] at which the reference passes each waypoint of the current
        trajectory (empty for other commands)."""
        return self._plan.waypoint_times_s

    def sample(self, time_s: float) -> Reference:
        """The reference at ``time_s`` (O(1) while time moves on)."""
        return self._sampler.sample(time_s)

    def virtual_points(self, time_s: float, n: int) -> list[ReferenceSample | PointTarget]:
        """The next ``n`` references from ``time_s``, ``virtual_point_spacing_s`` apart (for
        telemetry and the visualiser); halted or idle: an empty list. Does not move the
        cursor of :meth:`sample`."""
        out: list[ReferenceSample | PointTarget] = []
        plan = self._plan
        dt = self.config.virtual_point_spacing_s
        for k in range(n):
            ref = plan.sample(time_s + k * dt)
            if ref is not None:
                out.append(ref)
        return out

    # --- commands ---------------------------------------------------------------------------
    def halt(self, time_s: float) -> None:
        """Abort everything: the reference is None (halt) from ``time_s`` on."""
        self.install(Plan.halted(time_s))

    def install(self, plan: Plan) -> None:
        """Make ``plan`` the command in force (a compiled command, or a halt)."""
        self._plan = plan
        self._sampler = PlanSampler(plan)

    def command(
        self,
        message: object,
        pose: Pose,
        time_s: float,
        velocity: tuple[float, float] = (0.0, 0.0),
    ) -> Accepted | Refused:
        """Execute ``message`` from ``time_s`` on, the robot being at ``pose`` with the measured
        twist ``velocity = (v_mps, w_radps)``; returns what to answer (Ack or Error).

        SetVelocity, SetTrajectory, SetPoint and Halt are executed; anything else (Kick goes
        to the :class:`~racbotd.motion.Kicker`) is refused with ``unsupported_command``.
        The whole compilation runs here; :meth:`start` splits a long one into steps.
        """
        job = self.start(message, pose, time_s, velocity)
        while not job.advance():
            pass
        assert job.result is not None
        return job.result

    def start(
        self,
        message: object,
        pose: Pose,
        time_s: float,
        velocity: tuple[float, float] = (0.0, 0.0),
    ) -> PlanJob:
        """:meth:`command` as a job: each :meth:`PlanJob.advance` plans one trajectory
        segment (well under a millisecond) or profiles one setPoint candidate path (a
        fraction of a millisecond on the coarse grid, 1-5 ms on the fine one), so a shell
        can interleave other work (a Halt) between them. The plan is installed when
        the job finishes, unless it was dropped."""
        return PlanJob(self, self._compile(message, pose, time_s, velocity))

    def _compile(
        self, message: object, pose: Pose, time_s: float, velocity: tuple[float, float]
    ) -> Generator[None, None, tuple[Accepted | Refused, Plan | None]]:
        if isinstance(message, protocol.Halt):
            return Accepted(), Plan.halted(time_s)
        if isinstance(message, protocol.SetVelocity):
            return self._set_velocity(message, pose, time_s, velocity[0])
        if isinstance(message, protocol.SetTrajectory):
            return (yield from self._set_trajectory(message, pose, time_s, velocity[0]))
        if isinstance(message, protocol.SetPoint):
            return (yield from self._set_point(message, pose, time_s, velocity[0]))
        kind = getattr(message, "type", type(message).__name__)
        return Refused(UNSUPPORTED_COMMAND, f"the motion planner does not execute {kind}"), None

    # --- setVelocity ------------------------------------------------------------------------
    def _set_velocity(
        self, msg: protocol.SetVelocity, pose: Pose, time_s: float, v_mps: float
    ) -> tuple[Accepted, Plan]:
        lim = self.limits
        a = lim.accel_mps2
        angle = wrap_angle(msg.angle_rad)
        speed = msg.speed_mps
        clamped = speed > lim.speed_mps
        note = ""
        if clamped:
            note = f"speed {speed:g} m/s clamped to the limit {lim.speed_mps:g} m/s"
            speed = lim.speed_mps
        x, y, h = pose
        if speed == 0.0:
            # Come to rest where braking at the planning deceleration ends, and hold it.
            d = v_mps * abs(v_mps) / (2.0 * a)
            target = PointTarget(x + d * _cos(h), y + d * _sin(h), None)
            return Accepted(clamped, note), Plan("velocity", [(time_s, Hold(target))], time_s)
        v_min = min(lim.min_tracking_speed_mps, speed)
        delta = wrap_angle(angle - h)
        if abs(delta) <= self.config.velocity_max_heading_error_rad:
            start = self._velocity_continuation(pose, time_s, angle)
            if start is not None:
                # A brain streams setVelocity: the virtual points go on from where they are,
                # at their speed (bumpless). Re-anchoring at the robot at each repeat would
                # drop the tracking lead and step the reference speed down to the measured
                # one every 0.1 s: the controller brakes for a few ticks each time.
                x0, y0, v_start = start
            else:
                # Anchored at the robot; the ramp starts at the robot's speed along the new
                # direction so the first virtual points do not run away from it.
                x0, y0 = x, y
                v_start = v_mps * _cos(delta)
            v_start = min(max(v_start, v_min), lim.speed_mps)
            line = Line(time_s, x0, y0, angle, v_start, speed, a)
            return Accepted(clamped, note), Plan("velocity", [(time_s, line)], time_s)
        # Nearly opposite: stop, turn in place towards the new direction, then go.
        v_fwd = max(v_mps, 0.0)
        d = v_fwd * v_fwd / (2.0 * a)
        xs, ys = x + d * _cos(h), y + d * _sin(h)
        t_turn = time_s + v_fwd / a + self.config.stop_settle_s * (v_fwd > 0.0)
        t_go = t_turn + abs(delta) / self.config.turn_rate_radps
        phases: list[tuple[float, Phase]] = []
        if t_turn > time_s:
            phases.append((time_s, Hold(PointTarget(xs, ys, None))))
        phases.append((t_turn, Hold(PointTarget(xs, ys, angle))))
        phases.append((t_go, Line(t_go, xs, ys, angle, v_min, speed, a)))
        return Accepted(clamped, note), Plan("velocity", phases, time_s)

    def _velocity_continuation(
        self, pose: Pose, time_s: float, angle_rad: float
    ) -> tuple[float, float, float] | None:
        """Where a new setVelocity's line starts when it continues the one in force: its
        reference point now and its speed along the new direction; None when no line is in
        force or its reference is more than ``max_handover_distance_m`` from the robot (it
        was pushed, or lags: anchor at the robot instead)."""
        plan = self._plan
        if plan.mode != "velocity":
            return None
        phase = plan.phases[plan.index_at(time_s)]
        if not isinstance(phase, Line):
            return None
        ref = phase.sample(time_s)
        if _hypot(ref.x_m - pose.x_m, ref.y_m - pose.y_m) > self.config.max_handover_distance_m:
            return None
        return ref.x_m, ref.y_m, ref.v_mps * _cos(wrap_angle(angle_rad - phase.h))

    # --- setPoint ---------------------------------------------------------------------------
    def _set_point(
        self, msg: protocol.SetPoint, pose: Pose, time_s: float, v_mps: float
    ) -> Generator[None, None, tuple[Accepted, Plan]]:
        """A time-parametrised approach to the goal (:mod:`racbotd.motion.approach`), then
        the goal's point target; a goal nearer than ``approach_min_distance_m`` (or one no
        path reaches) is the point target alone, as the point law does small moves and
        in-place turns itself."""
        lim = self.limits
        cfg = self.config
        h = None if msg.heading_rad is None else wrap_angle(msg.heading_rad)
        target = PointTarget(msg.x_m, msg.y_m, h)
        x, y, heading = pose
        if _hypot(msg.x_m - x, msg.y_m - y) < cfg.approach_min_distance_m:
            return Accepted(), Plan("point", [(time_s, Hold(target))], time_s)
        v0 = v_mps if abs(v_mps) >= lim.min_tracking_speed_mps else 0.0
        phases: list[tuple[float, Phase]] = []
        t = time_s
        approach = yield from self._approach(x, y, heading, v0, target, t)
        if approach is None and v0 != 0.0:
            # No path bends from the current motion into the goal (it lies behind a fast
            # robot): brake to a stop first, then plan from rest there.
            d = v0 * abs(v0) / (2.0 * lim.accel_mps2)
            x, y = x + d * _cos(heading), y + d * _sin(heading)
            phases.append((t, Hold(PointTarget(x, y, None))))
            t += abs(v0) / lim.accel_mps2 + cfg.stop_settle_s
            if _hypot(msg.x_m - x, msg.y_m - y) >= cfg.approach_min_distance_m:
                approach = yield from self._approach(x, y, heading, 0.0, target, t)
        if approach is None:
            phases.append((t, Hold(target)))
            return Accepted(), Plan("point", phases, time_s)
        phases.append((t, approach))
        end = approach.end_time_s
        if h is not None:  # an in-place turn left for the point law (arrived straight)
            end += abs(wrap_angle(h - approach.final().h_rad)) / cfg.turn_rate_radps
        duration = end - time_s
        return Accepted(duration_s=duration), Plan("point", phases, time_s, duration)

    def _approach(
        self, x: float, y: float, heading: float, v_mps: float, target: PointTarget, t: float
    ) -> Generator[None, None, Approach | None]:
        """The fastest approach to ``target`` from there; if no path arrives with the
        target's heading (straight ahead, facing back: every such Bezier path has a cusp),
        one that arrives straight and leaves the in-place turn to the point law."""
        cfg = self.config
        # The envelope's full accelerations are one shared wheel-force budget (approach.py);
        # a path that hands over to the point law further out than a stop may is not used.
        rules = {
            "accel_budget": 1.0 / cfg.limit_fraction,
            "max_handover_m": cfg.max_handover_distance_m,
        }
        approach = yield from search_approach(x, y, heading, v_mps, target, self.limits, t, **rules)
        if approach is None and target.h_rad is not None:
            approach = yield from search_approach(
                x, y, heading, v_mps, target, self.limits, t, arrive_straight=True, **rules
            )
        return approach

    # --- setTrajectory ----------------------------------------------------------------------
    def _set_trajectory(
        self, msg: protocol.SetTrajectory, pose: Pose, time_s: float, v_mps: float
    ) -> Generator[None, None, tuple[Accepted | Refused, Plan | None]]:
        lim = self.limits
        cfg = self.config
        v_min = lim.min_tracking_speed_mps
        x, y, h = pose
        points = [(x, y)]
        v0 = (v_mps * _cos(h), v_mps * _sin(h)) if v_mps >= v_min else (0.0, 0.0)
        vels = [v0]
        for i, wp in enumerate(msg.waypoints):
            speed = _hypot(wp.vx_mps, wp.vy_mps)
            if speed > lim.speed_mps:
                refused = Refused(
                    EXCEEDS_LIMIT,
                    f"waypoint {i} at ({wp.x_m:g}, {wp.y_m:g}): speed {speed:.3g} m/s is above "
                    f"the limit {lim.speed_mps:.3g} m/s (motion.limit_fraction * "
                    "control.kinematic.max_speed_mps)",
                )
                return refused, None
            points.append((wp.x_m, wp.y_m))
            vels.append((wp.vx_mps, wp.vy_mps) if speed >= v_min else (0.0, 0.0))
            if i > 0 and vels[-1] != vels[-2]:
                (xa, ya), (xb, yb) = points[-2], points[-1]
                if _hypot(xb - xa, yb - ya) < _SAME_POINT_M:
                    return self._same_point_refusal(i, points[-1], vels[-2], vels[-1]), None

        phases: list[tuple[float, Phase]] = []
        t = time_s
        if v0 != (0.0, 0.0) and len(points) > 1:
            yield
            seg, _ = choose_duration(
                points[0],
                v0,
                points[1],
                vels[1],
                lim,
                cfg.duration_search_factor,
                cfg.duration_search_steps,
                cfg.segment_check_samples,
            )
            if seg is None:
                # Cannot bend from the current motion into the first segment (e.g. the path
                # starts behind the robot): brake to a stop first, then plan from rest.
                d = v_mps * v_mps / (2.0 * lim.accel_mps2)
                points[0] = (x + d * _cos(h), y + d * _sin(h))
                vels[0] = (0.0, 0.0)
                phases.append((t, Hold(PointTarget(*points[0], None))))
                t += v_mps / lim.accel_mps2 + cfg.stop_settle_s
        h_prev = h  # heading the robot has when a stop's turn begins
        times: list[float] = []
        for k in range(len(points) - 1):
            p0, p1, w0, w1 = points[k], points[k + 1], vels[k], vels[k + 1]
            if _hypot(p1[0] - p0[0], p1[1] - p0[1]) < _SAME_POINT_M and w0 == w1:
                times.append(t)
                continue
            yield  # one segment per step (DoS worst case: 256 of them, ~0.5 ms each)
            seg, check = choose_duration(
                p0,
                w0,
                p1,
                w1,
                lim,
                cfg.duration_search_factor,
                cfg.duration_search_steps,
                cfg.segment_check_samples,
            )
            if seg is None:
                src = "robot" if k == 0 else f"waypoint {k - 1}"
                refused = Refused(
                    INFEASIBLE_TRAJECTORY,
                    f"segment {k} ({src} at ({p0[0]:g}, {p0[1]:g}) -> waypoint {k} at "
                    f"({p1[0]:g}, {p1[1]:g})): {check.violation} for every duration up to "
                    f"{check.handover_end_s:.3g} s",
                )
                return refused, None
            gap = self._handover_gap_m(seg, check, p0, p1, w0, w1)
            if gap is not None:
                refused = Refused(
                    INFEASIBLE_TRAJECTORY,
                    f"segment {k} (-> waypoint {k} at ({p1[0]:g}, {p1[1]:g})): its reference "
                    f"stays below motion.min_tracking_speed_mps for {gap:.3g} m at a stop, "
                    f"more than motion.max_handover_distance_m = {cfg.max_handover_distance_m:g}"
                    " m (a waypoint speed barely above that threshold on a long, slow segment)",
                )
                return refused, None
            start_target = None
            if w0 == (0.0, 0.0):
                h_dep = seg.reference(check.handover_start_s)[2]
                start_target = PointTarget(p0[0], p0[1], h_dep)
                # At the start the robot is already at rest; at a waypoint it arrives.
                settle = 0.0 if k == 0 else cfg.stop_settle_s
                dwell = settle + abs(wrap_angle(h_dep - h_prev)) / cfg.turn_rate_radps
                if dwell > 0.0:
                    phases.append((t, Hold(start_target)))
                    t += dwell
            end_target = None
            if w1 == (0.0, 0.0):
                end_target = PointTarget(p1[0], p1[1], None)
                h_prev = seg.reference(check.handover_end_s)[2]
            phases.append(
                (
                    t,
                    Curve(
                        t,
                        seg,
                        check.handover_start_s,
                        check.handover_end_s,
                        start_target,
                        end_target,
                    ),
                )
            )
            t += seg.duration_s
            times.append(t)
        w_last = vels[-1]
        if w_last == (0.0, 0.0):
            phases.append((t, Hold(PointTarget(*points[-1], None))))
        else:
            speed = _hypot(*w_last)
            heading = _atan2(w_last[1], w_last[0])
            phases.append((t, Line(t, *points[-1], heading, speed, speed, lim.accel_mps2)))
        duration = t - time_s
        if duration > cfg.max_trajectory_duration_s:
            refused = Refused(
                TRAJECTORY_TOO_LONG,
                f"planned duration {duration:.1f} s exceeds motion.max_trajectory_duration_s "
                f"= {cfg.max_trajectory_duration_s:g} s",
            )
            return refused, None
        plan = Plan("trajectory", phases, time_s, duration, tuple(times))
        return Accepted(duration_s=duration), plan

    # --- explicit state (flight-recorder snapshots) -------------------------------------------
    def state(self) -> list[object]:
        """The plan in force as plain data (:func:`~racbotd.motion.plan.encode_plan`)."""
        from racbotd.motion.plan import encode_plan

        return encode_plan(self._plan)

    def restore(self, state: list[object]) -> None:
        """Install the plan of :meth:`state` (rebuilt with the same arithmetic: it samples
        bit for bit as the original)."""
        from racbotd.motion.plan import decode_plan

        self.install(decode_plan(state))

    # --- internals --------------------------------------------------------------------------
    @staticmethod
    def _same_point_refusal(
        i: int, p1: tuple[float, float], w0: tuple[float, float], w1: tuple[float, float]
    ) -> Refused:
        """A waypoint on top of the previous one with another velocity (PROTOCOL.md §7): the
        velocity would have to change over no distance. A Hermite segment between them is a
        loop (or a cusp) through points the brain never asked for, so it is refused, not
        driven; equal velocities are one point (the segment is dropped)."""
        return Refused(
            INFEASIBLE_TRAJECTORY,
            f"segment {i} (waypoint {i - 1} -> waypoint {i} at ({p1[0]:g}, {p1[1]:g})): "
            f"waypoint {i} is on top of waypoint {i - 1} (< {_SAME_POINT_M:g} m) with another "
            f"velocity ({w0[0]:g}, {w0[1]:g}) -> ({w1[0]:g}, {w1[1]:g}) m/s: a velocity "
            "cannot change over no distance (merge them, or move one)",
        )

    def _handover_gap_m(
        self,
        seg: HermiteSegment,
        check: SegmentCheck,
        p0: tuple[float, float],
        p1: tuple[float, float],
        w0: tuple[float, float],
        w1: tuple[float, float],
    ) -> float | None:
        """Distance between a stop's point target and where the segment's reference takes
        over (or hands back), when above ``max_handover_distance_m``; None when fine. The
        point target holds the robot at the waypoint while the reference is slower than the
        tracking threshold, so that stretch must stay short or the reference jumps."""
        limit = self.config.max_handover_distance_m
        worst = 0.0
        if w0 == (0.0, 0.0):
            x, y = seg.reference(check.handover_start_s)[:2]
            worst = max(worst, _hypot(x - p0[0], y - p0[1]))
        if w1 == (0.0, 0.0):
            x, y = seg.reference(check.handover_end_s)[:2]
            worst = max(worst, _hypot(x - p1[0], y - p1[1]))
        return worst if worst > limit else None


class PlanJob:
    """A command being compiled: :meth:`advance` runs one step (one trajectory segment, one
    setPoint candidate);
    when it returns True, :attr:`result` is the answer and the plan is installed (unless
    :meth:`drop` was called: a Halt arrived meanwhile)."""

    __slots__ = ("_planner", "_steps", "dropped", "plan", "result")

    def __init__(
        self,
        planner: MotionPlanner,
        steps: Generator[None, None, tuple[Accepted | Refused, Plan | None]],
    ) -> None:
        self._planner = planner
        self._steps = steps
        self.result: Accepted | Refused | None = None
        self.plan: Plan | None = None
        self.dropped = False

    def advance(self) -> bool:
        """Run one step; True when the job is finished (then see :attr:`result`)."""
        if self.result is not None or self.dropped:
            return True
        try:
            next(self._steps)
        except StopIteration as done:
            self.result, self.plan = done.value
            if self.plan is not None and not self.dropped:
                self._planner.install(self.plan)
            return True
        return False

    def drop(self) -> None:
        """Stop compiling and never install (a later Halt overrides it); :attr:`result`
        stays None when the job had not finished."""
        self.dropped = True
        self._steps.close()
