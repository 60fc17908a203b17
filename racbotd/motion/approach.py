"""setPoint approach: a cubic Bezier path to the goal and its fastest speed profile.

The control step's polar (Aicardi) law reaches a point, but slowly: its speed is
proportional to the distance left. A setPoint is therefore compiled into a reference that
drives the robot along a path as fast as the planning limits allow and hands over to the
point law only at the goal (MOTION.md, "setPoint, Halt").

**Path.** A cubic Bezier P0..P3 from the robot's position P0 to the goal P3::

    P1 = P0 + sigma L0 (cos h0, sin h0)
    P2 = P3 - sigma L1 (cos hg, sin hg)          (goal heading hg given)
    P2 = P3 - L1 (P3 - P1) / |P3 - P1|            (no goal heading: arrive straight)

sigma = +1 drives forward, -1 backward (a differential drive may reverse; the robot's
heading is then the path tangent + pi, its yaw rate w = kappa sdot either way, kappa being
the curvature along the direction of travel). (sigma, L0, L1) are chosen by a small search
(:func:`search_approach`): both directions (only the sign of v when moving) times
:data:`LENGTH_FACTORS` squared, ranked on a coarse grid, the best
:data:`REFINED_CANDIDATES` profiled on the fine one; the shortest duration wins.

**Profile** (:func:`profile_approach`). The classic forward/backward pass over a grid of N
intervals in the Bezier parameter u (an interval whose tangent turns fast is split, up to
:data:`MAX_SPLIT` times: a tight corner; arc lengths by Simpson's rule; constant tangential
acceleration per interval, so x = sdot^2 is linear in arc length within it) under:
sdot <= v_max, |sddot| <= a_max, |kappa| sdot <= w_max, sdot (1 + |kappa| b/2) <= wheel_max
and the angular acceleration |dw/dt| = |kappa' sdot^2 + kappa sddot| <= alpha_max
(kappa' = d kappa / ds); optionally (``accel_budget``) also the wheels' shared force,
|sddot| / a_max + |dw/dt| / alpha_max <= budget: each acceleration limit alone is the
actuator's, and speeding up while turning draws on the same wheel force (the planner passes
1 / limit_fraction, the control envelope's full limits shared; without it the closed loop
saturates its motors in fast curved starts and lags its reference by centimetres).

The speed and curvature caps are imposed at every knot and interval midpoint (the speed cap
exactly: sdot is monotone within an interval). The angular acceleration is handled
**conservatively, inside the passes**: by the triangle inequality it becomes
|kappa'| x + |kappa| |sddot| <= alpha_max, i.e. a speed cap x <= alpha_max / |kappa'|
(applied at each knot from its neighbours too, so that constant speed is always admissible
and neither pass meets an empty set) and a bound on |sddot| solved in closed form at the
start, midpoint and end of each interval. Between those points a **check and retry**
(:func:`approach_overshoot`) measures the chosen profile at :data:`CHECK_POINTS` of every
interval (and :data:`DENSE_CHECK_POINTS` where dw/dt is near its limit) and profiles it
again with a limit scaled down where w, the wheel speed or dw/dt overshoot by more than
:data:`CHECK_TOLERANCE`. The profile starts at rest, or at the robot's speed, and ends at
rest at the goal; a candidate is rejected if the robot cannot brake in time, if the path has
a cusp or stalls, or if its final stretch below ``min_tracking_speed_mps`` (where the goal's
point target takes over) is longer than ``max_handover_m``. The speed may dip below that
threshold in a tight corner (a near in-place turn, slow, so the search avoids it).

**Sampling** (:class:`Approach`) maps time to arc length by the interval's constant
acceleration, arc length to u by a cubic Hermite interpolant matched to du/ds at the knots
(the position's speed is continuous and equals the profile's at every knot), and evaluates
the Bezier in closed form: O(1) with a cursor over the knots, bisecting when time jumps.

Import-light like :mod:`racbotd.motion.plan` (the control loop samples it): no numpy, no
pydantic, no protocol; pure functions of their arguments, no I/O, no clock.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Generator

from racbotd.control.interfaces import PointTarget, ReferenceSample
from racbotd.motion.hermite import PlanLimits

__all__ = [
    "FINE_INTERVALS",
    "Approach",
    "approach_overshoot",
    "bang_bang_time_s",
    "bezier_controls",
    "profile_approach",
    "search_approach",
]

_sqrt = math.sqrt
_atan2 = math.atan2
_hypot = math.hypot
_PI = math.pi
_INF = math.inf
_tuple_new = tuple.__new__  # a NamedTuple without its Python-level __new__ (sampling cost)

FINE_INTERVALS = 64
"""Intervals of the installed profile's grid in u (limits imposed at 129 points)."""
COARSE_INTERVALS = 8
"""Intervals of the grid that ranks the candidates (its durations are within 0.1 % of the
fine grid's, at a sixth of the cost)."""
LENGTH_FACTORS = (0.15, 0.4, 1.0)
"""Candidate control-point lengths L0 and L1, as multiples of the distance to the goal."""
REFINED_CANDIDATES = 2
"""How many feasible candidates, best coarse duration first, are profiled on the fine grid."""
CHECK_POINTS = (0.25, 0.5, 0.75)
"""Where in each interval (fractions of its duration) the chosen profile is checked."""
DENSE_CHECK_POINTS = tuple(k / 16 for k in range(1, 16) if k % 4)
"""Checked too in an interval where dw/dt comes within 5 % of its limit (in a tight corner
the curvature's derivative changes fast between the grid points)."""
CHECK_TOLERANCE = 1e-3
"""Relative overshoot of w, wheel speed or angular acceleration between the grid points
above which the profile is recomputed with that limit scaled down (check and retry)."""
CHECK_RETRIES = 3
_TINY = 1e-12
"""Added to the denominators of the angular-acceleration bounds (a straight stretch has none)."""
REFINE_TURN_RAD = 0.25
"""Tangent turn across an interval of the fine grid (x 64 / N on others) above which the
interval is split (into at most :data:`MAX_SPLIT`)."""
MAX_SPLIT = 16
_CUSP_TURN_RAD = 2.0
"""A tangent turn between two evaluation points of the refined grid above which the path
has a cusp (the tangent flips by pi at once however fine the grid)."""


# --- reference time ------------------------------------------------------------------------


def _rest_to_rest_s(distance: float, speed: float, accel: float) -> float:
    """Time-optimal rest-to-rest motion over ``distance`` (trapezoid, or triangle)."""
    if distance <= 0.0:
        return 0.0
    if distance <= speed * speed / accel:  # never reaches the top speed
        return 2.0 * _sqrt(distance / accel)
    return distance / speed + speed / accel


def bang_bang_time_s(
    distance_m: float,
    turn_rad: float,
    max_speed_mps: float,
    max_accel_mps2: float,
    max_angular_speed_radps: float,
    max_angular_accel_radps2: float,
) -> float:
    """Lower-bound reference time of a point-to-point move [s]: max(T_drive, T_turn).

    T_drive covers ``distance_m`` rest to rest and T_turn turns ``|turn_rad|`` rest to rest,
    each time-optimal (trapezoid or triangle) under its own speed and acceleration limit and
    as if the other motion did not exist; no real motion is faster than the slower of the two.
    Pass the full ``control.kinematic`` limits (not the planning fraction) to compare against.
    """
    return max(
        _rest_to_rest_s(distance_m, max_speed_mps, max_accel_mps2),
        _rest_to_rest_s(abs(turn_rad), max_angular_speed_radps, max_angular_accel_radps2),
    )


# --- geometry ------------------------------------------------------------------------------


def bezier_controls(
    x_m: float,
    y_m: float,
    h_rad: float,
    goal_x_m: float,
    goal_y_m: float,
    goal_h_rad: float | None,
    direction: float,
    l0_m: float,
    l1_m: float,
) -> tuple[float, float, float, float, float, float, float, float]:
    """The control points (x0, y0, x1, y1, x2, y2, x3, y3) of the path (module docstring)."""
    x1 = x_m + direction * l0_m * math.cos(h_rad)
    y1 = y_m + direction * l0_m * math.sin(h_rad)
    if goal_h_rad is not None:
        ex = direction * math.cos(goal_h_rad)
        ey = direction * math.sin(goal_h_rad)
    else:
        ex, ey = goal_x_m - x1, goal_y_m - y1
        n = _hypot(ex, ey)
        if n > 1e-12:
            ex, ey = ex / n, ey / n
        else:  # P1 on the goal: arrive along the start tangent
            ex, ey = direction * math.cos(h_rad), direction * math.sin(h_rad)
    return (x_m, y_m, x1, y1, goal_x_m - l1_m * ex, goal_y_m - l1_m * ey, goal_x_m, goal_y_m)


def _coefficients(
    control: tuple[float, ...] | list[float],
) -> tuple[float, float, float, float, float, float, float, float]:
    """Power-basis coefficients: B(u) = (x0, y0) + c1 u + c2 u^2 + c3 u^3."""
    x0, y0, x1, y1, x2, y2, x3, y3 = control
    return (
        x0,
        y0,
        3.0 * (x1 - x0),
        3.0 * (y1 - y0),
        3.0 * (x2 - 2.0 * x1 + x0),
        3.0 * (y2 - 2.0 * y1 + y0),
        x3 - 3.0 * x2 + 3.0 * x1 - x0,
        y3 - 3.0 * y2 + 3.0 * y1 - y0,
    )


def _speed_u(coef: tuple[float, ...], u: float) -> float:
    """|dB/du| at u."""
    _, _, c1x, c1y, c2x, c2y, c3x, c3y = coef
    return _hypot(c1x + u * (2.0 * c2x + 3.0 * c3x * u), c1y + u * (2.0 * c2y + 3.0 * c3y * u))


def _point(
    geo: tuple[float, float, float, float, float, float, float, float], u: float
) -> tuple[float, float, float, float, float] | None:
    """(|dB/du|, unit tangent x, y, |kappa| [1/m], |d kappa / ds| [1/m^2]) at u; None where
    the path stops (|dB/du| = 0). ``geo``: c1, 2 c2, 3 c3, 6 c3 (x, y each)."""
    c1x, c1y, b2x, b2y, b3x, b3y, e3x, e3y = geo
    xd = c1x + u * (b2x + b3x * u)
    yd = c1y + u * (b2y + b3y * u)
    xdd = b2x + e3x * u
    ydd = b2y + e3y * u
    v2 = xd * xd + yd * yd
    if not v2 > 1e-24:
        return None
    s = _sqrt(v2)
    cr = xd * ydd - yd * xdd
    dk = (xd * e3y - yd * e3x) * v2 - 3.0 * cr * (xd * xdd + yd * ydd)
    return s, xd / s, yd / s, abs(cr) / (v2 * s), abs(dk) / (v2 * v2 * v2)


def _turn(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    """Angle [rad] between the unit tangents of two :func:`_point` results."""
    return math.acos(max(-1.0, min(1.0, a[1] * b[1] + a[2] * b[2])))


# --- profile -------------------------------------------------------------------------------


def profile_approach(
    control: tuple[float, ...],
    limits: PlanLimits,
    start_speed_mps: float,
    intervals: int,
    accel_budget: float | None = None,
    max_handover_m: float | None = None,
) -> tuple[list[float], list[float], list[float], float] | None:
    """The fastest speed profile along the Bezier ``control`` (module docstring).

    ``accel_budget``: the shared wheel-force budget (None: no such constraint);
    ``max_handover_m``: the longest final stretch of path that may stay below the tracking
    threshold (None: any). Returns (knots u, arc lengths of the intervals [m], speeds at the
    knots [m/s], duration [s]), or None when the candidate is rejected (cusp, stall, cannot
    brake from ``start_speed_mps``, never reaches the tracking threshold, hands over too far
    from the goal).
    """
    _, _, c1x, c1y, c2x, c2y, c3x, c3y = _coefficients(control)
    geo = (c1x, c1y, 2.0 * c2x, 2.0 * c2y, 3.0 * c3x, 3.0 * c3y, 6.0 * c3x, 6.0 * c3y)
    m = 2 * intervals
    uniform = [_point(geo, k / m) for k in range(m + 1)]
    if None in uniform:
        return None  # the path stops (|dB/du| = 0)
    # Refine: an interval whose tangent turns by more than REFINE_TURN_RAD * 64 / N is
    # split into up to MAX_SPLIT equal ones (a tight corner, or the search would misjudge
    # its time and the limits would overshoot between the points).
    turn_max = REFINE_TURN_RAD * FINE_INTERVALS / intervals
    knots = [0.0]
    pts = [uniform[0]]
    for i in range(intervals):
        a, mid, b = uniform[2 * i], uniform[2 * i + 1], uniform[2 * i + 2]
        turn = _turn(a, mid) + _turn(mid, b)
        u_a, u_b = 2 * i / m, (2 * i + 2) / m
        if turn <= turn_max:
            pts += (mid, b)
            knots.append(u_b)
            continue
        n_sub = min(MAX_SPLIT, math.ceil(turn / turn_max))
        for k in range(1, 2 * n_sub + 1):
            point = _point(geo, u_a + (u_b - u_a) * k / (2 * n_sub)) if k < 2 * n_sub else b
            if point is None:
                return None
            pts.append(point)
            if not k % 2:
                knots.append(u_a + (u_b - u_a) * k / (2 * n_sub) if k < 2 * n_sub else u_b)
    intervals = len(knots) - 1
    m = 2 * intervals
    # A cusp: the tangent flips (by pi) between two points however fine the grid.
    for k in range(m):
        if _turn(pts[k], pts[k + 1]) > _CUSP_TURN_RAD:
            return None
    sp = [p[0] for p in pts]  # |dB/du|
    ak = [p[3] for p in pts]  # |kappa|
    adk = [p[4] for p in pts]  # |kappa'|
    cap = [0.0] * (m + 1)  # static cap on x = sdot^2 (speed, w, wheel, alpha)
    acap = [0.0] * (m + 1)  # alpha cap alone
    v_max, a_max = limits.speed_mps, limits.accel_mps2
    w_max, alpha = limits.angular_speed_radps, limits.angular_accel_radps2
    wheel, hb = limits.wheel_speed_mps, limits.half_wheelbase_m
    v_cap = min(v_max, wheel) ** 2
    for k in range(m + 1):
        kap, dk = ak[k], adk[k]
        c = v_cap
        if kap > 0.0:
            cw = w_max / kap
            cw *= cw
            if cw < c:
                c = cw
            cw = wheel / (1.0 + kap * hb)
            cw *= cw
            if cw < c:
                c = cw
        ac = alpha / dk if dk > 0.0 else _INF
        acap[k] = ac
        cap[k] = c if c < ac else ac
    ds = [
        (knots[i + 1] - knots[i]) / 6.0 * (sp[2 * i] + 4.0 * sp[2 * i + 1] + sp[2 * i + 2])
        for i in range(intervals)
    ]
    knot_cap = [0.0] * (intervals + 1)
    for i in range(intervals + 1):
        k = 2 * i
        c = cap[k]
        if i > 0:
            c = min(c, cap[k - 1], acap[k - 2])
        if i < intervals:
            c = min(c, cap[k + 1], acap[k + 2])
        knot_cap[i] = c

    # The angular-acceleration bound on |sddot| at point j, for x_j = x + c ds |sddot|:
    # |kappa_j| |sddot| + |kappa'_j| x_j <= alpha_max and, with the shared wheel-force
    # budget, |sddot| / a_max + (that) / alpha_max <= budget; closed forms, all >= 0 since
    # the knot caps keep constant speed admissible. (Unrolled: this is the search's loop.)
    budget = alpha * accel_budget if accel_budget is not None else _INF
    over_a = alpha / a_max if accel_budget is not None else 0.0

    # Backward pass: the highest x at each knot from which the robot can still stop at the
    # end (the deceleration d of interval i puts x_j = x_end + 2 d (1 - lambda_j) ds at its
    # start, midpoint and end, and x_mid = x_end + d ds must stay below the midpoint's cap).
    x = [0.0] * (intervals + 1)
    for i in range(intervals - 1, -1, -1):
        xe = x[i + 1]
        d_s = ds[i]
        k = 2 * i
        points = ((k, 2.0 * d_s), (k + 1, d_s), (k + 2, 0.0))
        dec = _accel_bound(xe, d_s, cap[k + 1], points, ak, adk, a_max, alpha, budget, over_a)
        xi = xe + 2.0 * d_s * dec if dec > 0.0 else xe
        c = knot_cap[i]
        x[i] = xi if xi < c else c
    x0 = start_speed_mps * start_speed_mps
    if x0 > x[0] * (1.0 + 1e-9):
        return None  # cannot brake in time (or the start bends too sharply at this speed)
    # Forward pass from the start speed under the backward pass's ceiling, the same bounds
    # for an acceleration (x_j = x_start + 2 acc lambda_j ds).
    x[0] = min(x0, x[0])
    for i in range(intervals):
        xs = x[i]
        d_s = ds[i]
        k = 2 * i
        points = ((k, 0.0), (k + 1, d_s), (k + 2, 2.0 * d_s))
        acc = _accel_bound(xs, d_s, cap[k + 1], points, ak, adk, a_max, alpha, budget, over_a)
        xn = xs + 2.0 * d_s * acc if acc > 0.0 else xs
        if xn < x[i + 1]:
            x[i + 1] = xn
    speeds = [_sqrt(xi) for xi in x]
    if any(speeds[i] + speeds[i + 1] <= 0.0 for i in range(intervals)):
        return None  # stalls inside (infinite time)
    # The stretch at the end below the tracking threshold, where the goal's point target
    # holds the robot instead (x is linear in s within the interval where it crosses).
    x_min = limits.min_tracking_speed_mps**2
    j = intervals
    while j >= 0 and x[j] < x_min:
        j -= 1
    if j < 0:
        return None  # never fast enough to be tracked: the point law does it alone
    if max_handover_m is not None and j < intervals:
        tail = sum(ds[j + 1 :]) + ds[j] * (x_min - x[j + 1]) / (x[j] - x[j + 1])
        if tail > max_handover_m:
            return None  # would hand over to the point law too far from the goal
    t = 0.0
    for i in range(intervals):
        t += 2.0 * ds[i] / (speeds[i] + speeds[i + 1])
    return knots, ds, speeds, t


def _accel_bound(
    x_from: float,
    d_s: float,
    mid_cap: float,
    points: tuple[tuple[int, float], ...],
    ak: list[float],
    adk: list[float],
    a_max: float,
    alpha: float,
    budget: float,
    over_a: float,
) -> float:
    """Largest |sddot| on one interval from the known end x_from = sdot^2 (the start in the
    forward pass, the end in the backward one): the acceleration limit, the midpoint's cap,
    and at each (point, distance c from x_from's end) the angular-acceleration bound
    |kappa| |sddot| + |kappa'| (x_from + c |sddot|) <= alpha_max and the shared budget."""
    bound = (mid_cap - x_from) / d_s
    if a_max < bound:
        bound = a_max
    for j, c in points:
        g = adk[j]
        gx = g * x_from
        den = ak[j] + c * g + _TINY
        b = (alpha - gx) / den
        if b < bound:
            bound = b
        b = (budget - gx) / (den + over_a)
        if b < bound:
            bound = b
    return bound


# --- the phase -----------------------------------------------------------------------------


class Approach:
    """A setPoint approach from ``t0``: the Bezier ``control`` at the profiled speeds.

    Args:
        t0_s: start time [s].
        control: (x0, y0, x1, y1, x2, y2, x3, y3), the path's control points [m].
        direction: +1 forward, -1 reverse (heading = tangent + pi, v < 0).
        knots_u: the profile's knots in u (increasing, 0 .. 1).
        arcs_m: arc length of each interval between knots [m].
        speeds_mps: path speed sdot >= 0 at each knot [m/s] (no two consecutive zeros).
        min_tracking_speed_mps: below it near the end, the goal target takes over.
        end_target: the goal's point target (its heading, or None).

    Everything derived is computed here with the same arithmetic on both sides of the
    plan's wire, so a decoded approach samples bit-identical references.
    """

    __slots__ = (
        "_cursor",
        "_intervals",
        "_last",
        "_poly",
        "_reverse",
        "_times",
        "arcs_m",
        "control",
        "direction",
        "duration_s",
        "end_target",
        "handover_s",
        "knots_u",
        "min_tracking_speed_mps",
        "speeds_mps",
        "start",
        "t0",
    )

    def __init__(
        self,
        t0_s: float,
        control: tuple[float, ...] | list[float],
        direction: float,
        knots_u: list[float],
        arcs_m: list[float],
        speeds_mps: list[float],
        min_tracking_speed_mps: float,
        end_target: PointTarget,
    ) -> None:
        self.t0 = t0_s
        self.control = tuple(control)
        self.direction = direction
        self.knots_u, self.arcs_m, self.speeds_mps = knots_u, arcs_m, speeds_mps
        self.min_tracking_speed_mps = min_tracking_speed_mps
        self.end_target = end_target
        coef = _coefficients(self.control)
        _, _, _, _, c2x, c2y, c3x, c3y = coef
        self._poly = (
            *coef,
            2.0 * c2x,
            2.0 * c2y,
            3.0 * c3x,
            3.0 * c3y,
            6.0 * c3x,
            6.0 * c3y,
        )
        self._reverse = direction < 0.0
        n = len(arcs_m)
        times = [0.0] * (n + 1)
        rows = []
        sp_next = _speed_u(coef, knots_u[0])
        for i in range(n):
            v0, v1 = speeds_mps[i], speeds_mps[i + 1]
            d_s = arcs_m[i]
            dt = 2.0 * d_s / (v0 + v1)
            times[i + 1] = times[i] + dt
            u0 = knots_u[i]
            du = knots_u[i + 1] - u0
            sp0, sp_next = sp_next, _speed_u(coef, knots_u[i + 1])
            # u(s) within the interval: cubic Hermite with du/ds = 1/|B'| at both knots.
            m0 = d_s / (du * sp0)
            m1 = d_s / (du * sp_next)
            rows.append((v0, (v1 - v0) / dt, 1.0 / d_s, u0, du, m0 - 1.0, 1.0 - m1))
        self._intervals = rows
        self._times = times
        self._last = n - 1
        self._cursor = 0
        self.duration_s = times[n]
        handover = 0.0
        for i in range(n, -1, -1):
            if speeds_mps[i] >= min_tracking_speed_mps:
                if i == n:
                    handover = times[n]
                else:
                    v0, a = rows[i][0], rows[i][1]
                    handover = times[i] + (min_tracking_speed_mps - v0) / a
                break
        self.handover_s = handover
        self.start = self._at(0, 0.0)

    @property
    def end_time_s(self) -> float:
        """When the profile reaches the goal at rest [s]."""
        return self.t0 + self.duration_s

    def final(self) -> ReferenceSample:
        """The profile's last reference: at the goal, at rest, heading along the path's end
        (its goal heading, unless it arrives straight)."""
        times = self._times
        return self._at(self._last, times[-1] - times[-2])

    def sample(self, time_s: float) -> ReferenceSample | PointTarget:
        """The reference at ``time_s``: the start before t0, the goal's target once the
        reference speed has fallen below the tracking threshold at the end."""
        tau = time_s - self.t0
        if tau <= 0.0:
            return self.start
        if tau >= self.handover_s:
            return self.end_target
        times = self._times
        i = self._cursor
        if not (times[i] <= tau < times[i + 1]):
            if i < self._last and times[i + 1] <= tau < times[i + 2]:
                i += 1
            else:
                i = min(max(bisect_right(times, tau) - 1, 0), self._last)
            self._cursor = i
        return self._at(i, tau - times[i])

    def _at(self, i: int, tau: float) -> ReferenceSample:
        """The reference ``tau`` seconds into interval ``i``."""
        v0, a, inv_ds, u0, du, p, q = self._intervals[i]
        x0, y0, c1x, c1y, c2x, c2y, c3x, c3y, b2x, b2y, b3x, b3y, e3x, e3y = self._poly
        sd = v0 + a * tau
        sig = tau * (v0 + 0.5 * a * tau) * inv_ds
        r = 1.0 - sig
        u = u0 + du * (sig + sig * r * (p * r + q * sig))
        x = x0 + u * (c1x + u * (c2x + u * c3x))
        y = y0 + u * (c1y + u * (c2y + u * c3y))
        xd = c1x + u * (b2x + b3x * u)
        yd = c1y + u * (b2y + b3y * u)
        xdd = b2x + e3x * u
        ydd = b2y + e3y * u
        v2 = xd * xd + yd * yd
        if v2 > 0.0:
            cr = xd * ydd - yd * xdd
            kappa = cr / (v2 * _sqrt(v2))
            dkappa = ((xd * e3y - yd * e3x) * v2 - 3.0 * cr * (xd * xdd + yd * ydd)) / (
                v2 * v2 * v2
            )
        else:  # a cusp between knots: never planned, only in hand-made data
            kappa = dkappa = 0.0
        h = _atan2(yd, xd)
        if self._reverse:  # the robot faces away from the path tangent, v < 0
            h = h + _PI if h <= 0.0 else h - _PI
            return _tuple_new(
                ReferenceSample, (x, y, h, -sd, kappa * sd, -a, dkappa * sd * sd + kappa * a)
            )
        return _tuple_new(
            ReferenceSample, (x, y, h, sd, kappa * sd, a, dkappa * sd * sd + kappa * a)
        )


# --- search --------------------------------------------------------------------------------


def search_approach(
    x_m: float,
    y_m: float,
    h_rad: float,
    v_mps: float,
    goal: PointTarget,
    limits: PlanLimits,
    t0_s: float,
    accel_budget: float | None = None,
    max_handover_m: float | None = None,
    arrive_straight: bool = False,
) -> Generator[None, None, Approach | None]:
    """The fastest approach from the robot at (x, y, h) moving at ``v_mps`` to ``goal``.

    ``v_mps``: the robot's signed speed, 0 when below the tracking threshold (start at
    rest, both directions tried); otherwise the direction is the sign of v and the profile
    starts at |v|. ``accel_budget``, ``max_handover_m``: see :func:`profile_approach`.
    ``arrive_straight``: the path ignores the goal's heading (its end target keeps it: the
    point law turns in place at the goal). A generator that yields before each profiled
    candidate and each check, so that a shell can let a Halt through; returns None when no
    candidate is feasible (e.g. braking in time is impossible).
    """
    d = _hypot(goal.x_m - x_m, goal.y_m - y_m)
    v_start = abs(v_mps)
    directions = (1.0, -1.0) if v_mps == 0.0 else (math.copysign(1.0, v_mps),)
    path_h = None if arrive_straight else goal.h_rad
    ranked: list[tuple[float, tuple[float, ...], float]] = []
    for direction in directions:
        for f0 in LENGTH_FACTORS:
            for f1 in LENGTH_FACTORS:
                yield
                control = bezier_controls(
                    x_m,
                    y_m,
                    h_rad,
                    goal.x_m,
                    goal.y_m,
                    path_h,
                    direction,
                    f0 * d,
                    f1 * d,
                )
                prof = profile_approach(
                    control,
                    limits,
                    v_start,
                    COARSE_INTERVALS,
                    accel_budget,
                    max_handover_m,
                )
                if prof is not None:
                    ranked.append((prof[3], control, direction))
    ranked.sort(key=lambda c: c[0])
    best: tuple[float, tuple[float, ...], float, tuple[list[float], ...]] | None = None
    found = 0
    for _, control, direction in ranked:
        yield
        prof = profile_approach(
            control,
            limits,
            v_start,
            FINE_INTERVALS,
            accel_budget,
            max_handover_m,
        )
        if prof is not None:
            found += 1
            if best is None or prof[3] < best[0]:
                best = (prof[3], control, direction, prof[:3])
            if found == REFINED_CANDIDATES:
                break
    if best is None:
        return None
    _, control, direction, (knots, arcs, speeds) = best
    target = PointTarget(goal.x_m, goal.y_m, goal.h_rad)
    v_min = limits.min_tracking_speed_mps
    approach = Approach(t0_s, control, direction, knots, arcs, speeds, v_min, target)
    # Check and retry: the limits hold at the grid's points; where w, the wheel speed or the
    # angular acceleration overshoot between them, plan again with that limit scaled down.
    scaled = limits
    for _ in range(CHECK_RETRIES):
        yield
        r_w, r_wheel, r_alpha = approach_overshoot(approach, limits, accel_budget)
        if max(r_w, r_wheel, r_alpha) <= 1.0 + CHECK_TOLERANCE:
            break
        yield
        scaled = scaled._replace(
            angular_speed_radps=scaled.angular_speed_radps / max(r_w, 1.0),
            wheel_speed_mps=scaled.wheel_speed_mps / max(r_wheel, 1.0),
            angular_accel_radps2=scaled.angular_accel_radps2 / max(r_alpha, 1.0),
        )
        prof = profile_approach(
            control,
            scaled,
            v_start,
            FINE_INTERVALS,
            accel_budget,
            max_handover_m,
        )
        if prof is None:
            break  # keep the last one (its overshoot is a few per cent at worst)
        knots, arcs, speeds, _ = prof
        approach = Approach(t0_s, control, direction, knots, arcs, speeds, v_min, target)
    return approach


def approach_overshoot(
    approach: Approach, limits: PlanLimits, accel_budget: float | None = None
) -> tuple[float, float, float]:
    """Largest ratio to its limit of |w|, of the outer wheel's speed and of the angular
    acceleration (|dw/dt| / alpha_max, and the shared budget's use when ``accel_budget``)
    of ``approach`` at :data:`CHECK_POINTS` of every interval, and at
    :data:`DENSE_CHECK_POINTS` of those where the angular acceleration comes within 5 % of
    its limit (<= 1.0: within)."""
    w_max, alpha = limits.angular_speed_radps, limits.angular_accel_radps2
    wheel, hb = limits.wheel_speed_mps, limits.half_wheelbase_m
    inv_a = 1.0 / limits.accel_mps2
    budget = accel_budget
    worst = [0.0, 0.0, 0.0]
    times = approach._times
    for i in range(len(times) - 1):
        dt = times[i + 1] - times[i]
        for points in (CHECK_POINTS, DENSE_CHECK_POINTS):
            near = 0.0
            for f in points:
                ref = approach._at(i, f * dt)
                w = abs(ref.w_radps)
                r_w = w / w_max
                r_wheel = (abs(ref.v_mps) + w * hb) / wheel
                r_dw = abs(ref.dw_radps2) / alpha
                near = max(near, r_dw)
                if budget is not None:
                    r_dw = max(r_dw, (r_dw + abs(ref.dv_mps2) * inv_a) / budget)
                worst[0] = max(worst[0], r_w)
                worst[1] = max(worst[1], r_wheel)
                worst[2] = max(worst[2], r_dw)
            if near < 0.95:
                break
    return worst[0], worst[1], worst[2]
