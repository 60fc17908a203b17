"""A compiled motion command: the phases the planner builds and the control loop samples.

The planner (soft side) turns a command into a :class:`Plan`, a short list of *phases*, each
valid from its start time until the next one starts (the first also covers every earlier
time, so a late tick never sees the previous command again):

- :class:`Hold`: a constant reference (a :class:`PointTarget`, or None: halt),
- :class:`Line`: virtual points along a world direction with a speed ramp (setVelocity, and
  the run-out after a trajectory that ends moving),
- :class:`Curve`: one cubic Hermite segment (setTrajectory), with point-target hand-overs
  where its speed is below the tracking threshold,
- :class:`~racbotd.motion.approach.Approach`: a setPoint's Bezier path at its profiled
  speeds, handing over to the goal's point target at the end.

Everything is computed at command time. The control loop (another process) receives the plan
as plain data (:func:`encode_plan` / :func:`decode_plan`, msgpack-able lists of numbers) and
samples it every tick with a :class:`PlanSampler`: a cursor (bisect when time jumps) and one
closed form, allocating only the returned tuple. Decoding rebuilds every phase with the same
arithmetic, so both sides sample bit-identical references.

Import-light on purpose (no protocol, no pydantic, no numpy): the control loop imports it.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from typing import Literal

from racbotd.control.interfaces import PointTarget, Reference, ReferenceSample
from racbotd.motion.approach import Approach
from racbotd.motion.hermite import HermiteSegment

__all__ = [
    "HALT",
    "IDLE_PLAN",
    "MOTION_MODES",
    "Approach",
    "Curve",
    "Hold",
    "Line",
    "MotionMode",
    "Phase",
    "Plan",
    "PlanError",
    "PlanSampler",
    "decode_plan",
    "encode_plan",
]

MotionMode = Literal["idle", "velocity", "trajectory", "point", "halted"]
"""The wire's ``protocol.Mode`` less "fault" (the daemon's); own copy: no protocol import here."""
MOTION_MODES: tuple[MotionMode, ...] = ("idle", "velocity", "trajectory", "point", "halted")

_cos = math.cos
_sin = math.sin


class PlanError(ValueError):
    """An encoded plan is malformed (what and where in the message)."""


class Hold:
    """A constant reference: a point target, or None (halt)."""

    __slots__ = ("target",)

    def __init__(self, target: PointTarget | None) -> None:
        self.target = target

    def sample(self, time_s: float) -> Reference:
        """The reference at ``time_s``: always the same."""
        return self.target


class Line:
    """Virtual points from (x0, y0) along heading h, speed ramped from v0 to v1 at |a|."""

    __slots__ = ("a", "accel", "c", "d_ramp", "h", "s", "t0", "t_ramp", "v0", "v1", "x0", "y0")

    def __init__(
        self,
        t0_s: float,
        x0_m: float,
        y0_m: float,
        h_rad: float,
        v0_mps: float,
        v1_mps: float,
        accel_mps2: float,
    ) -> None:
        self.t0, self.x0, self.y0, self.h = t0_s, x0_m, y0_m, h_rad
        self.c, self.s = _cos(h_rad), _sin(h_rad)
        self.v0, self.v1, self.accel = v0_mps, v1_mps, accel_mps2
        self.a = math.copysign(accel_mps2, v1_mps - v0_mps)
        self.t_ramp = abs(v1_mps - v0_mps) / accel_mps2
        self.d_ramp = 0.5 * (v0_mps + v1_mps) * self.t_ramp

    def sample(self, time_s: float) -> ReferenceSample:
        """The virtual point at ``time_s`` (at the start before t0)."""
        tau = time_s - self.t0
        if tau < 0.0:
            tau = 0.0
        if tau < self.t_ramp:
            a = self.a
            v = self.v0 + a * tau
            d = tau * (self.v0 + 0.5 * a * tau)
        else:
            a = 0.0
            v = self.v1
            d = self.d_ramp + v * (tau - self.t_ramp)
        return ReferenceSample(self.x0 + d * self.c, self.y0 + d * self.s, self.h, v, 0.0, a, 0.0)


class Curve:
    """A Hermite segment from ``t0``; point targets where its speed is below v_min."""

    __slots__ = ("end_target", "seg", "start_target", "t0", "tau_a", "tau_b")

    def __init__(
        self,
        t0_s: float,
        seg: HermiteSegment,
        tau_a_s: float,
        tau_b_s: float,
        start_target: PointTarget | None,
        end_target: PointTarget | None,
    ) -> None:
        self.t0, self.seg, self.tau_a, self.tau_b = t0_s, seg, tau_a_s, tau_b_s
        self.start_target, self.end_target = start_target, end_target

    def sample(self, time_s: float) -> Reference:
        """The reference at ``time_s``: a hand-over target, or the segment's point."""
        tau = time_s - self.t0
        if tau < self.tau_a:
            return self.start_target
        if tau > self.tau_b:
            if self.end_target is not None:
                return self.end_target
            tau = self.tau_b
        return ReferenceSample(*self.seg.reference(tau))


Phase = Hold | Line | Curve | Approach
HALT = Hold(None)
"""The halt phase: no reference (the step brakes to rest under its limits)."""


class Plan:
    """A compiled command: phases from their start times on, and what the command was.

    Attributes:
        mode: the planner mode it puts the robot in (:data:`MOTION_MODES`).
        starts: start time [s] of each phase; ``starts[0]`` is -inf (the first phase also
            covers every earlier time).
        phases: the phases, one per start.
        issued_s: when the command was received (the deadman of velocity control counts
            from here) [s].
        duration_s: planned duration of a trajectory (None for other commands).
        waypoint_times_s: when the reference passes each waypoint of a trajectory [s].
    """

    __slots__ = ("duration_s", "issued_s", "mode", "phases", "starts", "waypoint_times_s")

    def __init__(
        self,
        mode: MotionMode,
        phases: list[tuple[float, Phase]],
        issued_s: float,
        duration_s: float | None = None,
        waypoint_times_s: tuple[float, ...] = (),
    ) -> None:
        if not phases:
            raise PlanError("a plan needs at least one phase")
        self.mode = mode
        self.starts = [-math.inf] + [t for t, _ in phases[1:]]
        self.phases = [p for _, p in phases]
        self.issued_s = issued_s
        self.duration_s = duration_s
        self.waypoint_times_s = waypoint_times_s

    @classmethod
    def halted(cls, time_s: float) -> Plan:
        """Halt from ``time_s``: no reference."""
        return cls("halted", [(time_s, HALT)], time_s)

    def index_at(self, time_s: float) -> int:
        """Index of the phase in force at ``time_s``."""
        return max(bisect_right(self.starts, time_s) - 1, 0)

    def sample(self, time_s: float) -> Reference:
        """The reference at ``time_s`` (no cursor: for the occasional query)."""
        return self.phases[self.index_at(time_s)].sample(time_s)


IDLE_PLAN = Plan("idle", [(-math.inf, HALT)], -math.inf)
"""Before the first command: no reference."""


class PlanSampler:
    """Samples one plan every tick, O(1) while time moves on (the control loop's)."""

    __slots__ = ("_cursor", "_n", "_phases", "_starts", "plan")

    def __init__(self, plan: Plan) -> None:
        self.plan = plan
        self._starts = plan.starts
        self._phases = plan.phases
        self._n = len(plan.starts)
        self._cursor = 0

    def sample(self, time_s: float) -> Reference:
        """The plan's reference at ``time_s``."""
        starts = self._starts
        i = self._cursor
        if not (starts[i] <= time_s and (i + 1 == self._n or time_s < starts[i + 1])):
            i = bisect_right(starts, time_s) - 1
            if i < 0:
                i = 0
            self._cursor = i
        return self._phases[i].sample(time_s)


# --- plain data -----------------------------------------------------------------------------
# A plan crosses to the control loop as lists of numbers:
#   [mode, issued_s, duration_s | None, [waypoint times], [[start, kind, *fields], ...]]
# kinds: 0 hold [target], 1 line [t0, x0, y0, h, v0, v1, accel],
#        2 curve [t0, x0, y0, vx0, vy0, x1, y1, vx1, vy1, T, tau_a, tau_b, start, end],
#        3 approach [t0, [x0, y0, x1, y1, x2, y2, x3, y3], direction, v_min,
#                    [knots u], [arc lengths], [speeds], end],
# a target being None or [x, y, h | None].

_HOLD, _LINE, _CURVE, _APPROACH = 0, 1, 2, 3


def _target(value: PointTarget | None) -> list[float | None] | None:
    return None if value is None else [value.x_m, value.y_m, value.h_rad]


def encode_plan(plan: Plan) -> list[object]:
    """The plan as msgpack-able plain data (see the layout above)."""
    phases: list[list[object]] = []
    for start, phase in zip(plan.starts, plan.phases, strict=True):
        if isinstance(phase, Hold):
            phases.append([start, _HOLD, _target(phase.target)])
        elif isinstance(phase, Line):
            p = phase
            phases.append([start, _LINE, p.t0, p.x0, p.y0, p.h, p.v0, p.v1, p.accel])
        elif isinstance(phase, Approach):
            a = phase
            phases.append(
                [
                    start,
                    _APPROACH,
                    a.t0,
                    list(a.control),
                    a.direction,
                    a.min_tracking_speed_mps,
                    list(a.knots_u),
                    list(a.arcs_m),
                    list(a.speeds_mps),
                    _target(a.end_target),
                ]
            )
        else:
            s = phase.seg
            phases.append(
                [
                    start,
                    _CURVE,
                    phase.t0,
                    s.x0,
                    s.y0,
                    s.vx0,
                    s.vy0,
                    s.x1,
                    s.y1,
                    s.vx1,
                    s.vy1,
                    s.duration_s,
                    phase.tau_a,
                    phase.tau_b,
                    _target(phase.start_target),
                    _target(phase.end_target),
                ]
            )
    return [plan.mode, plan.issued_s, plan.duration_s, list(plan.waypoint_times_s), phases]


def _num(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise PlanError(f"{where}: expected a number, got {type(value).__name__}")
    return float(value)


def _decode_target(value: object, where: str) -> PointTarget | None:
    if value is None:
        return None
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise PlanError(f"{where}: a point target is [x, y, h | null]")
    h = None if value[2] is None else _num(value[2], where)
    return PointTarget(_num(value[0], where), _num(value[1], where), h)


def _num_list(value: object, where: str, what: str) -> list[float]:
    if not isinstance(value, list | tuple):
        raise PlanError(f"{where}: an approach's {what} must be a list of numbers")
    out = [_num(v, f"{where}, {what}[{i}]") for i, v in enumerate(value)]
    if not all(math.isfinite(v) for v in out):
        raise PlanError(f"{where}: an approach's {what} must be finite")
    return out


def _decode_approach(fields: list[object] | tuple[object, ...], where: str) -> Approach:
    """Kind 3's fields (after the start and kind), checked so that sampling cannot fail."""
    t0 = _num(fields[0], where)
    control = _num_list(fields[1], where, "control points")
    direction = _num(fields[2], where)
    v_min = _num(fields[3], where)
    knots = _num_list(fields[4], where, "knots")
    arcs = _num_list(fields[5], where, "arc lengths")
    speeds = _num_list(fields[6], where, "speeds")
    end = _decode_target(fields[7], where)
    if len(control) != 8:
        raise PlanError(f"{where}: an approach has 8 control coordinates, got {len(control)}")
    if direction not in (1.0, -1.0):
        raise PlanError(f"{where}: an approach's direction is +1 or -1, got {direction:g}")
    if not v_min > 0.0:
        raise PlanError(f"{where}: an approach's tracking threshold must be positive")
    n = len(arcs)
    if n < 1 or len(knots) != n + 1 or len(speeds) != n + 1:
        raise PlanError(
            f"{where}: an approach needs n >= 1 arc lengths and n + 1 knots and speeds, got "
            f"{n}, {len(knots)}, {len(speeds)}"
        )
    for i in range(n):
        if not knots[i] < knots[i + 1]:
            raise PlanError(f"{where}: an approach's knots must increase (knot {i + 1})")
        if not arcs[i] > 0.0:
            raise PlanError(f"{where}: an approach's arc lengths must be positive (arc {i})")
        if not (speeds[i] >= 0.0 and speeds[i + 1] >= 0.0 and speeds[i] + speeds[i + 1] > 0.0):
            raise PlanError(
                f"{where}: an approach's speeds must be >= 0, never two zeros in a row "
                f"(speeds {i}, {i + 1})"
            )
    if end is None:
        raise PlanError(f"{where}: an approach ends at a point target, got null")
    try:
        return Approach(t0, control, direction, knots, arcs, speeds, v_min, end)
    except ArithmeticError as exc:  # e.g. the path stops (|dB/du| = 0) at a knot
        raise PlanError(f"{where}: a degenerate approach path ({exc})") from None


def decode_plan(data: object) -> Plan:
    """Rebuild a plan from :func:`encode_plan`'s data; PlanError if it is malformed."""
    if not isinstance(data, list | tuple) or len(data) != 5:
        raise PlanError("a plan is [mode, issued_s, duration_s, waypoint_times, phases]")
    mode, issued, duration, times, raw = data
    if mode not in MOTION_MODES:
        raise PlanError(f"unknown plan mode {mode!r}")
    if not isinstance(raw, list | tuple) or not raw or not isinstance(times, list | tuple):
        raise PlanError("a plan needs a list of phases and a list of waypoint times")
    phases: list[tuple[float, Phase]] = []
    for i, item in enumerate(raw):
        where = f"phase {i}"
        if not isinstance(item, list | tuple) or len(item) < 3:
            raise PlanError(f"{where}: malformed")
        start = _num(item[0], where)
        kind = item[1]
        fields = item[2:]
        phase: Phase
        if kind == _HOLD and len(fields) == 1:
            target = _decode_target(fields[0], where)
            phase = HALT if target is None else Hold(target)
        elif kind == _LINE and len(fields) == 7:
            t0, x0, y0, h, v0, v1, a = (_num(f, where) for f in fields)
            if not a > 0.0:
                raise PlanError(f"{where}: a line's acceleration must be positive")
            phase = Line(t0, x0, y0, h, v0, v1, a)
        elif kind == _CURVE and len(fields) == 14:
            nums = [_num(f, where) for f in fields[:12]]
            if not nums[9] > 0.0:
                raise PlanError(f"{where}: a segment's duration must be positive")
            seg = HermiteSegment(*nums[1:10])
            phase = Curve(
                nums[0],
                seg,
                nums[10],
                nums[11],
                _decode_target(fields[12], where),
                _decode_target(fields[13], where),
            )
        elif kind == _APPROACH and len(fields) == 8:
            phase = _decode_approach(fields, where)
        else:
            raise PlanError(f"{where}: unknown kind {kind!r} or wrong field count")
        phases.append((start, phase))
    return Plan(
        mode,
        phases,
        _num(issued, "issued_s"),
        None if duration is None else _num(duration, "duration_s"),
        tuple(_num(t, "waypoint time") for t in times),
    )
