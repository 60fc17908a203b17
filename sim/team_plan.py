"""The team program's choreography, pure: where N robots line up, drive and swap.

``racbot-sim team`` (:mod:`sim.team`) plays it with the brain library on N daemons. Frame:
the world frame of the poses (field centre at the origin, +x along the field's length, the
SSL Division B field of 9 m x 6 m with 0.3 m run-off).

1. **Line-up**: the robots start at rest on the line x = :data:`LINEUP_X_M`, facing +x,
   robot 0 lowest in y, :func:`spacing_m` apart (0.6 m, less for a large team).
2. **Formation** (setTrajectory): each robot drives a two-waypoint Hermite path to its place
   in an arrowhead pointing +x: the line spread by :data:`SPREAD` in y, its middle robot
   :data:`ARROW_DEPTH_M` ahead of its wings. The order in y is kept, and the paths fan
   out, so no two robots' paths come near each other (:func:`min_separation_m` checks it).
3. **Swap** (setPoints, three stages): neighbours (0, 1), (2, 3), ... trade places; the lower
   one of a pair passes on a lane :data:`LANE_M` ahead of the formation, the upper one on a
   lane as far behind it, so the two never meet; a robot without a partner holds its place.
4. **Team Halt**: every robot at once.

A stage's goals are :class:`Spot` values; :func:`team_plan` gives the stages in order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import protocol

__all__ = [
    "ARROW_DEPTH_M",
    "LANE_M",
    "LINEUP_X_M",
    "MAX_ROBOTS",
    "SPREAD",
    "Spot",
    "Stage",
    "final_spots",
    "formation",
    "lineup",
    "min_separation_m",
    "spacing_m",
    "team_plan",
]

MAX_ROBOTS = 8
"""Largest team the choreography lays out (the paper's team is five)."""
LINEUP_X_M = -2.0
"""x of the line-up [m] (the field's own half, 2.8 m from its end wall)."""
LINEUP_SPACING_M = 0.6
"""Line-up spacing [m]: more than three robot diameters (0.18 m), so a path that strays by
a decimetre still clears its neighbours."""
LINEUP_SPAN_M = 4.8
"""The line-up fits within this span of y [m] (the field is 6.6 m wide with its run-off)."""
SPREAD = 1.3
"""Formation spacing / line-up spacing [-]."""
FORMATION_X_M = 0.5
"""x of the arrowhead's tip [m]."""
ARROW_DEPTH_M = 0.6
"""How far the formation's wings stay behind its tip [m]."""
LANE_M = 0.45
"""Swap lanes' distance ahead of / behind the formation [m]: 2.5 robot diameters."""
PATH_SPEED_MPS = 0.4
"""Speed at the formation path's middle waypoint [m/s] (below the 0.8 m/s limit)."""


@dataclass(frozen=True)
class Spot:
    """A place on the field; ``heading_rad`` None: any heading (a waypoint on the way)."""

    x_m: float
    y_m: float
    heading_rad: float | None = None

    def distance_m(self, x_m: float, y_m: float) -> float:
        """Distance from (x_m, y_m) [m]."""
        return math.hypot(self.x_m - x_m, self.y_m - y_m)


@dataclass(frozen=True)
class Stage:
    """One step of the choreography: each robot's command and where it ends."""

    name: str
    commands: dict[int, protocol.SetTrajectory | protocol.SetPoint]
    goals: dict[int, Spot]
    """Where each commanded robot is to be at the end of the stage."""


def spacing_m(robots: int) -> float:
    """Line-up spacing for a team of ``robots`` [m]."""
    if robots <= 1:
        return LINEUP_SPACING_M
    return min(LINEUP_SPACING_M, LINEUP_SPAN_M / (robots - 1))


def _check(robots: int) -> None:
    if not 1 <= robots <= MAX_ROBOTS:
        raise ValueError(f"a team has 1 to {MAX_ROBOTS} robots, not {robots}")


def lineup(robots: int) -> list[Spot]:
    """Start spots, robot id order (lowest y first), facing +x."""
    _check(robots)
    step = spacing_m(robots)
    middle = (robots - 1) / 2.0
    return [Spot(LINEUP_X_M, (i - middle) * step, 0.0) for i in range(robots)]


def formation(robots: int) -> list[Spot]:
    """The arrowhead's spots, robot id order, facing +x."""
    start = lineup(robots)
    half_span = max(abs(s.y_m) for s in start) or 1.0
    return [
        Spot(FORMATION_X_M - ARROW_DEPTH_M * (s.y_m / half_span) ** 2, SPREAD * s.y_m, 0.0)
        for s in start
    ]


def _formation_path(start: Spot, goal: Spot) -> list[protocol.Waypoint]:
    """Two waypoints: the middle of the way, passed at PATH_SPEED_MPS along the chord, and
    the goal, at rest."""
    dx, dy = goal.x_m - start.x_m, goal.y_m - start.y_m
    length = math.hypot(dx, dy)
    vx, vy = PATH_SPEED_MPS * dx / length, PATH_SPEED_MPS * dy / length
    middle = protocol.Waypoint(x_m=start.x_m + dx / 2, y_m=start.y_m + dy / 2, vx_mps=vx, vy_mps=vy)
    return [middle, protocol.Waypoint(x_m=goal.x_m, y_m=goal.y_m, vx_mps=0.0, vy_mps=0.0)]


def _point(spot: Spot) -> protocol.SetPoint:
    return protocol.SetPoint(
        seq=0, stamp_s=0.0, x_m=spot.x_m, y_m=spot.y_m, heading_rad=spot.heading_rad
    )


def _pairs(robots: int) -> list[tuple[int, int]]:
    return [(i, i + 1) for i in range(0, robots - 1, 2)]


def team_plan(robots: int) -> list[Stage]:
    """The stages after the line-up, in order (the team Halt is the caller's)."""
    start, places = lineup(robots), formation(robots)
    stages = [
        Stage(
            "formation",
            {
                i: protocol.SetTrajectory(
                    seq=0, stamp_s=0.0, waypoints=_formation_path(start[i], places[i])
                )
                for i in range(robots)
            },
            dict(enumerate(places)),
        )
    ]
    pairs = _pairs(robots)
    if not pairs:
        return stages
    out: dict[int, Spot] = {}
    across: dict[int, Spot] = {}
    home: dict[int, Spot] = {}
    for low, high in pairs:
        a, b = places[low], places[high]
        out[low], out[high] = Spot(a.x_m + LANE_M, a.y_m), Spot(b.x_m - LANE_M, b.y_m)
        across[low], across[high] = Spot(b.x_m + LANE_M, b.y_m), Spot(a.x_m - LANE_M, a.y_m)
        home[low], home[high] = b, a
    for name, goals in (("swap: out", out), ("swap: across", across), ("swap: in", home)):
        stages.append(Stage(name, {i: _point(g) for i, g in goals.items()}, goals))
    return stages


def final_spots(stages: list[Stage], robots: int) -> dict[int, Spot]:
    """Where every robot is to end: its last stage goal (its line-up spot if it has none)."""
    spots = dict(enumerate(lineup(robots)))
    for stage in stages:
        spots.update(stage.goals)
    return spots


def _segment_distance(p: tuple[Spot, Spot], q: tuple[Spot, Spot]) -> float:
    """Least distance between two robots moving at once, each uniformly along its segment
    over the same time (sampled finely): a conservative picture of a stage."""
    best = math.inf
    for k in range(101):
        t = k / 100
        px = p[0].x_m + t * (p[1].x_m - p[0].x_m)
        py = p[0].y_m + t * (p[1].y_m - p[0].y_m)
        qx = q[0].x_m + t * (q[1].x_m - q[0].x_m)
        qy = q[0].y_m + t * (q[1].y_m - q[0].y_m)
        best = min(best, math.hypot(px - qx, py - qy))
    return best


def _static_distance(p: tuple[Spot, Spot], s: Spot) -> float:
    """Least distance between a robot moving along ``p`` and one standing at ``s``."""
    return min(
        math.hypot(
            p[0].x_m + k / 100 * (p[1].x_m - p[0].x_m) - s.x_m,
            p[0].y_m + k / 100 * (p[1].y_m - p[0].y_m) - s.y_m,
        )
        for k in range(101)
    )


def min_separation_m(robots: int, stages: list[Stage] | None = None) -> float:
    """The least centre distance between two robots over the choreography (``stages``,
    default :func:`team_plan`), every robot moving in a straight line from stage goal to
    stage goal at once (robots not in a stage stand still): the margin the plan leaves for
    tracking errors and timing [m]."""
    where = dict(enumerate(lineup(robots)))
    best = math.inf
    for stage in team_plan(robots) if stages is None else stages:
        moves = {i: (where[i], stage.goals[i]) for i in stage.goals}
        ids = sorted(where)
        for index, i in enumerate(ids):
            for j in ids[index + 1 :]:
                if i in moves and j in moves:
                    d = _segment_distance(moves[i], moves[j])
                elif i in moves:
                    d = _static_distance(moves[i], where[j])
                elif j in moves:
                    d = _static_distance(moves[j], where[i])
                else:
                    d = where[i].distance_m(where[j].x_m, where[j].y_m)
                best = min(best, d)
        where.update(stage.goals)
    return best
