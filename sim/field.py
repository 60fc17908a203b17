"""One field for N simulated robots: robots as discs, walls as boxes, and their contacts.

Sans-IO: no clock, no I/O. ``racbot-sim field`` (:mod:`sim.card`) steps N plants at one
deadline and then calls :meth:`ContactModel.resolve` once, so robots collide with each
other and the walls, and a crash shows (in the poses, the counters and the events).

Geometry (:class:`FieldGeometry`), from the Rules of the RoboCup Small Size League
(github.com/RoboCup-SSL/ssl-rules; "Robots": a robot must fit inside a 0.18 m wide, 0.15 m
high cylinder, so each robot is a disc of radius 0.09 m; "Field Setup": the Division B
playing area is 9 m x 6 m, the surface goes on 0.7 m beyond the field lines, and its outer
0.4 m is separated from the robot area by a 0.1 m tall wall, i.e. 0.3 m of run-off): the
walls' inner faces are at x = +-4.8 m and y = +-3.3 m (the field's centre is the origin,
x along its length). Each wall is a box
:data:`WALL_THICKNESS_M` deep (the range of ``sim.start_*``), so a robot anywhere outside
the field overlaps a wall and no step is long enough to tunnel through one.
:meth:`FieldGeometry.no_walls`: robots only.

Resolution, after every step (a contact is an overlap of more than :data:`OVERLAP_EPS_M`):

- position: the bodies are separated along the contact normal, the two robots of a pair by
  half the overlap each (the line of centres), a robot and a wall by the robot alone, the
  whole overlap (the normal from the box's closest point to the centre; a centre inside the
  box leaves by the nearest face). The robot is *shoved*: its wheels skid sideways, the
  encoders do not see it (it is the plant's non-holonomic model that cannot move sideways
  by itself).
- velocity: perfectly inelastic, equal masses. The approaching part of the normal relative
  velocity is removed (a pair: each robot takes half of it; a wall: the robot all of it);
  that change of the world-frame velocity is then taken along each robot's heading only
  (:meth:`~sim.plant.Plant.apply_contact`: the lateral part is the tyres' skid), the wheels
  rolling with the new speed. Head-on, two robots at equal speed both stop; a robot driven
  into a wall at an angle a to its normal keeps v sin^2 a (its velocity along the wall
  taken back onto its heading): driven on, it stalls against the wall or creeps along it.
  No friction between the bodies and no moment: the yaw rate is kept.
- several contacts at once (a robot pushed into a wall, a pile-up): pairs, then walls, in
  passes (Gauss-Seidel) until a pass corrects nothing by more than :data:`PASS_TOL_M`, at
  most :data:`MAX_PASSES` (its cost is bounded: a step is 500 us). A step whose passes ran
  out is counted (``unresolved_steps``); what is left is resolved at the next steps. Walls
  come last in a pass: no robot is ever left in a wall. Two or three bodies in contact
  resolve within the passes; a row of 8 touching robots pushed 1 mm from one end keeps
  ~10 um of overlap after one step's passes, and none a few steps later.

Counting: a *collision* is the start of a contact, an overlap of a pair (or of a robot and
one wall box) that was not in contact at the previous step. A contact begins with an
overlap and lasts while the bodies stay within :data:`CONTACT_SLOP_M` of touching, so a
robot pressed against another or a wall (shoved back every step, exactly touching between)
is one collision, not one per step. Counters:
``robot_robot``, ``robot_wall``, per robot; the first :data:`MAX_EVENTS` events (time,
kind, robot ids, the wall's index) are kept, later ones only counted.

Cost: O(N^2) pairs and N x walls, each rejected on one coordinate difference first; no
allocation beyond the N poses when nothing touches. Measured here (CPython 3.11, a shared
2-core machine; :meth:`ContactModel.resolve` timed with ``perf_counter``, median of 10,000
steps): robots apart, SSL walls, N = 1: 3 us, N = 2: 4-5 us, N = 5: 7-8 us, N = 16: 25 us
per step (0.6 %, 1 %, 1.6 %, 5 % of a 2 kHz step's 500 us); in contact (a robot pressed
into a wall, two pressed head-on): 13 us for N = 1, 31 us for N = 5.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sim.plant import Plant

__all__ = [
    "CONTACT_SLOP_M",
    "MAX_EVENTS",
    "MAX_PASSES",
    "OVERLAP_EPS_M",
    "PASS_TOL_M",
    "SSL_DIVISION_B_WALLS",
    "SSL_ROBOT_RADIUS_M",
    "WALL_THICKNESS_M",
    "Box",
    "ContactModel",
    "FieldGeometry",
    "start_overlaps",
]

_sqrt = math.sqrt
_cos = math.cos
_sin = math.sin

SSL_ROBOT_RADIUS_M = 0.09
"""Robot disc radius [m]: the SSL's maximum robot diameter, 0.18 m, halved."""
SSL_DIVISION_B_LENGTH_M = 9.0
"""SSL Division B field length (x) [m]."""
SSL_DIVISION_B_WIDTH_M = 6.0
"""SSL Division B field width (y) [m]."""
SSL_BOUNDARY_M = 0.3
"""SSL Division B run-off between the field lines and the walls [m]: 0.7 m of surface
beyond the lines, of which the outer 0.4 m is behind the wall."""
WALL_THICKNESS_M = 100.0
"""Depth of each wall box [m]: the range of ``sim.start_x_m``/``start_y_m``, so a robot
anywhere outside the field overlaps a wall."""
CONTACT_SLOP_M = 1e-3
"""A body within this gap of another is still in contact (no new collision) [m]."""
OVERLAP_EPS_M = 1e-9
"""Overlaps up to this are no contact (floating-point rounding after a separation) [m]."""
MAX_PASSES = 128
"""Resolution passes per step at most (several contacts at once). A chain of five touching
robots pushed 2 mm together needs up to about 20 passes, against a wall up to about 96
(32 left 9 um in 14 % of such chains); a pass whose corrections are all tiny ends the
resolution earlier, so only such crowds pay for the bound."""
PASS_TOL_M = 1e-7
"""A pass whose corrections were all below this ends the resolution of a step [m]."""
MAX_EVENTS = 100
"""Collision events kept (the first ones; later ones only counted)."""


@dataclass(frozen=True, slots=True)
class Box:
    """An axis-aligned rectangle [m] (a wall, or any fixed obstacle)."""

    x_min_m: float
    y_min_m: float
    x_max_m: float
    y_max_m: float

    def __post_init__(self) -> None:
        if not (self.x_min_m < self.x_max_m and self.y_min_m < self.y_max_m):
            raise ValueError(f"empty box {self}")

    def contact(self, x: float, y: float, radius_m: float) -> tuple[float, float, float]:
        """(gap, nx, ny) of a disc of ``radius_m`` at (``x``, ``y``): the distance between the
        disc's edge and the box (negative: overlap) and the unit normal from the box towards
        the disc's centre (from the closest point on the box; a centre inside the box leaves
        by the nearest face)."""
        x0, y0, x1, y1 = self.x_min_m, self.y_min_m, self.x_max_m, self.y_max_m
        cx = x0 if x < x0 else (x1 if x > x1 else x)
        cy = y0 if y < y0 else (y1 if y > y1 else y)
        dx, dy = x - cx, y - cy
        d2 = dx * dx + dy * dy
        if d2 > 0.0:
            d = _sqrt(d2)
            return d - radius_m, dx / d, dy / d
        # The centre is inside: out through the nearest face.
        depth, nx, ny = x - x0, -1.0, 0.0
        if x1 - x < depth:
            depth, nx, ny = x1 - x, 1.0, 0.0
        if y - y0 < depth:
            depth, nx, ny = y - y0, 0.0, -1.0
        if y1 - y < depth:
            depth, nx, ny = y1 - y, 0.0, 1.0
        return -depth - radius_m, nx, ny

    def describe(self) -> str:
        """``x A..B m, y C..D m`` for messages."""
        return f"x {self.x_min_m:g}..{self.x_max_m:g} m, y {self.y_min_m:g}..{self.y_max_m:g} m"


def _enclosing_walls(half_x_m: float, half_y_m: float, thickness_m: float) -> tuple[Box, ...]:
    """Four boxes whose inner faces are at x = +-half_x_m, y = +-half_y_m (corners covered)."""
    t = thickness_m
    return (
        Box(-half_x_m - t, -half_y_m - t, -half_x_m, half_y_m + t),  # x < -half_x
        Box(half_x_m, -half_y_m - t, half_x_m + t, half_y_m + t),  # x > +half_x
        Box(-half_x_m, -half_y_m - t, half_x_m, -half_y_m),  # y < -half_y
        Box(-half_x_m, half_y_m, half_x_m, half_y_m + t),  # y > +half_y
    )


SSL_DIVISION_B_WALLS = _enclosing_walls(
    0.5 * SSL_DIVISION_B_LENGTH_M + SSL_BOUNDARY_M,
    0.5 * SSL_DIVISION_B_WIDTH_M + SSL_BOUNDARY_M,
    WALL_THICKNESS_M,
)
"""The walls around the SSL Division B field and its boundary: inner faces at x = +-4.8 m,
y = +-3.3 m (left, right, bottom, top)."""


@dataclass(frozen=True, slots=True)
class FieldGeometry:
    """The robots' disc radius and the walls (default: the SSL Division B field, module
    docstring)."""

    robot_radius_m: float = SSL_ROBOT_RADIUS_M
    walls: tuple[Box, ...] = SSL_DIVISION_B_WALLS

    def __post_init__(self) -> None:
        if not self.robot_radius_m > 0.0:
            raise ValueError(f"robot_radius_m must be > 0, got {self.robot_radius_m}")

    @classmethod
    def no_walls(cls, robot_radius_m: float = SSL_ROBOT_RADIUS_M) -> FieldGeometry:
        """Robots only: they collide with each other, nothing else stops them."""
        return cls(robot_radius_m, ())


def start_overlaps(
    geometry: FieldGeometry, starts: Sequence[tuple[int, float, float]]
) -> list[str]:
    """Why robots at ``starts`` (robot id, x [m], y [m]) cannot start in ``geometry``: one
    line per pair that overlaps and per robot that overlaps a wall; empty when they can.
    Touching is allowed (a contact begins when they overlap)."""
    r = geometry.robot_radius_m
    reasons = []
    for a, (id_a, xa, ya) in enumerate(starts):
        for id_b, xb, yb in starts[a + 1 :]:
            d = math.hypot(xb - xa, yb - ya)
            if 2.0 * r - d > OVERLAP_EPS_M:
                reasons.append(
                    f"robots {id_a} and {id_b} start overlapping: ({xa:g}, {ya:g}) and "
                    f"({xb:g}, {yb:g}) are {d:.3f} m apart, closer than {2.0 * r:g} m"
                )
    for id_a, x, y in starts:
        for box in geometry.walls:
            gap, _nx, _ny = box.contact(x, y, r)
            if gap < -OVERLAP_EPS_M:
                reasons.append(
                    f"robot {id_a} starts overlapping a wall: its disc (radius {r:g} m) at "
                    f"({x:g}, {y:g}) reaches into the wall at {box.describe()}"
                )
    return reasons


_NOTHING: frozenset[tuple[int, int]] = frozenset()
_UNCHANGED: tuple[int, ...] = ()


class ContactModel:
    """Contacts between ``plants`` (robots ``robot_ids``, default 0..N-1) and the walls of
    ``geometry``: :meth:`resolve` after every step (module docstring)."""

    def __init__(
        self,
        geometry: FieldGeometry,
        plants: Sequence[Plant],
        robot_ids: Sequence[int] | None = None,
    ) -> None:
        ids = tuple(range(len(plants))) if robot_ids is None else tuple(robot_ids)
        if len(ids) != len(plants):
            raise ValueError(f"{len(plants)} plants but {len(ids)} robot ids")
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate robot ids in {ids}")
        self.geometry = geometry
        self.robot_ids = ids
        self._plants = tuple(plants)
        r = geometry.robot_radius_m
        self._r = r
        self._diam = 2.0 * r
        self._reach = 2.0 * r + CONTACT_SLOP_M
        self._reach2 = self._reach * self._reach
        # Each wall's box grown by the radius and the slop: outside it, no contact.
        g = r + CONTACT_SLOP_M
        self._walls = tuple(
            (b.x_min_m - g, b.y_min_m - g, b.x_max_m + g, b.y_max_m + g, -1 - k, b)
            for k, b in enumerate(geometry.walls)
        )
        self._in_contact: frozenset[tuple[int, int]] | set[tuple[int, int]] = _NOTHING
        self.robot_robot = 0
        self.robot_wall = 0
        self.per_robot = dict.fromkeys(ids, 0)
        self.events: list[dict[str, Any]] = []
        self.events_dropped = 0
        self.unresolved_steps = 0

    @property
    def collisions(self) -> int:
        """Collisions so far (robot-robot + robot-wall)."""
        return self.robot_robot + self.robot_wall

    def resolve(self, time_s: float) -> tuple[int, ...]:
        """Resolve every contact now (``time_s``: stamped on new events; the field uses the
        card time, the clock of the truth frames); returns the indices (into ``plants``) of
        the plants it changed, ascending (empty: none touched)."""
        plants = self._plants
        n = len(plants)
        pos = [p.pose() for p in plants]
        reach, reach2, diam, r = self._reach, self._reach2, self._diam, self._r
        walls = self._walls
        eps = OVERLAP_EPS_M
        touching: set[tuple[int, int]] | None = None  # within the slop this step
        overlapped: set[tuple[int, int]] | None = None
        changed: set[int] | None = None
        for _pass in range(MAX_PASSES):
            moved = False
            for i in range(n - 1):
                xi, yi, _hi = pos[i]
                for j in range(i + 1, n):
                    pj = pos[j]
                    dx = pj[0] - xi
                    if dx >= reach or dx <= -reach:
                        continue
                    dy = pj[1] - yi
                    if dy >= reach or dy <= -reach:
                        continue
                    d2 = dx * dx + dy * dy
                    if d2 >= reach2:
                        continue
                    if touching is None:
                        touching, overlapped, changed = set(), set(), set()
                    touching.add((i, j))
                    d = _sqrt(d2)
                    overlap = diam - d
                    if overlap <= eps:
                        continue
                    assert overlapped is not None and changed is not None
                    overlapped.add((i, j))
                    changed.add(i)
                    changed.add(j)
                    self._separate(i, j, dx, dy, d, overlap, pos)
                    xi, yi, _hi = pos[i]
                    if overlap > PASS_TOL_M:
                        moved = True
            for i in range(n):
                x, y, h = pos[i]
                for x0, y0, x1, y1, key, box in walls:
                    if x <= x0 or x >= x1 or y <= y0 or y >= y1:
                        continue
                    gap, nx, ny = box.contact(x, y, r)
                    if gap >= CONTACT_SLOP_M:
                        continue
                    if touching is None:
                        touching, overlapped, changed = set(), set(), set()
                    touching.add((i, key))
                    if gap >= -eps:
                        continue
                    assert overlapped is not None and changed is not None
                    overlapped.add((i, key))
                    changed.add(i)
                    plant = plants[i]
                    vn = plant.twist()[0] * (_cos(h) * nx + _sin(h) * ny)
                    if vn < 0.0:  # approaching the wall: that part of the velocity goes
                        plant.apply_contact(-gap * nx, -gap * ny, -vn * nx, -vn * ny)
                    else:
                        plant.apply_contact(-gap * nx, -gap * ny, 0.0, 0.0)
                    x, y, h = pos[i] = plant.pose()
                    if -gap > PASS_TOL_M:
                        moved = True
            if not moved:
                break
        else:
            self.unresolved_steps += 1
        if touching is None:
            self._in_contact = _NOTHING
            return _UNCHANGED
        assert overlapped is not None and changed is not None
        before = self._in_contact
        for key in sorted(overlapped - before):
            self._count(key, time_s)
        # In contact: overlapping now, or in contact before and still within the slop.
        self._in_contact = (overlapped | (touching & before)) if before else overlapped
        return tuple(sorted(changed))

    def _separate(
        self,
        i: int,
        j: int,
        dx: float,
        dy: float,
        d: float,
        overlap: float,
        pos: list[tuple[float, float, float]],
    ) -> None:
        """Push robots i and j apart by half the overlap each along the line of centres
        (i to j); an approaching normal velocity is shared out (inelastic, equal masses)."""
        if d > 0.0:
            nx, ny = dx / d, dy / d
        else:  # the same centre: apart along x, the lower index to -x (deterministic)
            nx, ny = 1.0, 0.0
        p_i, p_j = self._plants[i], self._plants[j]
        h_i, h_j = pos[i][2], pos[j][2]
        v_i, v_j = p_i.twist()[0], p_j.twist()[0]
        closing = (v_j * _cos(h_j) - v_i * _cos(h_i)) * nx + (
            v_j * _sin(h_j) - v_i * _sin(h_i)
        ) * ny
        half = 0.5 * overlap
        if closing < 0.0:  # approaching: each takes half of the closing speed
            k = 0.5 * closing
            p_i.apply_contact(-half * nx, -half * ny, k * nx, k * ny)
            p_j.apply_contact(half * nx, half * ny, -k * nx, -k * ny)
        else:
            p_i.apply_contact(-half * nx, -half * ny, 0.0, 0.0)
            p_j.apply_contact(half * nx, half * ny, 0.0, 0.0)
        pos[i] = p_i.pose()
        pos[j] = p_j.pose()

    def _count(self, key: tuple[int, int], time_s: float) -> None:
        i, other = key
        ids = self.robot_ids
        event: dict[str, Any]
        if other >= 0:
            self.robot_robot += 1
            self.per_robot[ids[i]] += 1
            self.per_robot[ids[other]] += 1
            event = {"time_s": time_s, "kind": "robot_robot", "robots": [ids[i], ids[other]]}
        else:
            self.robot_wall += 1
            self.per_robot[ids[i]] += 1
            event = {"time_s": time_s, "kind": "robot_wall", "robots": [ids[i]], "wall": -1 - other}
        if len(self.events) < MAX_EVENTS:
            self.events.append(event)
        else:
            self.events_dropped += 1

    def as_dict(self) -> dict[str, Any]:
        """The counters and the kept events, for JSON (robot ids as string keys)."""
        return {
            "robot_robot": self.robot_robot,
            "robot_wall": self.robot_wall,
            "per_robot": {str(k): v for k, v in self.per_robot.items()},
            "events": [dict(e) for e in self.events],
            "events_dropped": self.events_dropped,
            "unresolved_steps": self.unresolved_steps,
            "robot_radius_m": self.geometry.robot_radius_m,
            "walls": len(self.geometry.walls),
        }
