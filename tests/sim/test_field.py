"""One field for N plants (sim/field.py) and ``racbot-sim field`` (sim/card.py).

Sans-IO properties of the contact model on plants stepped by hand at the card's 0.5 ms, then
the field as a process: two cards in tmp_path, the truth feed on loopback, every wait
bounded, every process stopped in a finally.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import tomli_w
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from racbotd.fpga.simcard import SimCardFile
from sim._procs import free_port, stop_process
from sim.card import read_field_summary, spawn_field
from sim.field import (
    CONTACT_SLOP_M,
    MAX_EVENTS,
    SSL_ROBOT_RADIUS_M,
    Box,
    ContactModel,
    FieldGeometry,
    start_overlaps,
)
from sim.plant import Plant
from sim.truth import TruthSubscriber
from tests.sim.test_sim_card import wait_for

DT = 0.0005
"""The card's step at 2 kHz [s]."""
R = SSL_ROBOT_RADIUS_M
WALL_X = 4.8
WALL_Y = 3.3
EPS = 1e-6
"""Overlap left after a resolution, at most [m]."""
WAIT_S = 10.0
"""Bound on any single wait (a loaded 2-core machine)."""

PROPERTY = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def drive(
    plants: list[Plant],
    model: ContactModel,
    seconds: float,
    duties: list[float],
    each=None,
    *,
    after_contact_s: float | None = None,
) -> None:
    """Step every plant by DT with both wheels at its duty, then the contacts, as the
    field's step does; ``each()`` after every step. ``after_contact_s``: stop that long
    after the first collision (``seconds``: the bound)."""
    end = round(seconds / DT)
    k = 0
    while k < end:
        for plant, duty in zip(plants, duties, strict=True):
            plant.advance(DT, duty, duty)
        model.resolve(k * DT)
        if each is not None:
            each()
        k += 1
        if after_contact_s is not None and model.collisions and end > k + after_contact_s / DT:
            end = k + round(after_contact_s / DT)


def distance(a: Plant, b: Plant) -> float:
    (xa, ya, _ha), (xb, yb, _hb) = a.pose(), b.pose()
    return math.hypot(xb - xa, yb - ya)


# --- geometry -------------------------------------------------------------------------------


def test_the_ssl_field_walls_and_a_box_contact():
    geometry = FieldGeometry()
    assert geometry.robot_radius_m == 0.09
    left, right, bottom, top = geometry.walls
    assert (left.x_max_m, right.x_min_m, bottom.y_max_m, top.y_min_m) == (-4.8, 4.8, -3.3, 3.3)
    assert FieldGeometry.no_walls().walls == ()
    # Outside the closest face, at a corner, and with the centre inside the box.
    assert right.contact(4.75, 0.0, R) == pytest.approx((-0.04, -1.0, 0.0))
    gap, nx, ny = right.contact(4.7, 3.4, R)  # beyond the right wall's top: its corner
    assert (nx, ny) == pytest.approx((-1.0, 0.0)) and gap == pytest.approx(0.01)
    assert right.contact(4.9, 0.0, R) == pytest.approx((-0.19, -1.0, 0.0))
    with pytest.raises(ValueError, match="empty box"):
        Box(1.0, 0.0, 1.0, 1.0)


def test_start_overlaps_names_pairs_and_walls_and_allows_touching():
    geometry = FieldGeometry()
    assert start_overlaps(geometry, [(0, 0.0, 0.0), (1, 2 * R, 0.0), (2, WALL_X - R, 0.0)]) == []
    (pair,) = start_overlaps(geometry, [(0, 0.0, 0.0), (1, 0.1, 0.0)])
    assert "robots 0 and 1" in pair and "0.100 m apart" in pair
    (wall,) = start_overlaps(geometry, [(4, 4.75, 0.0)])
    assert "robot 4" in wall and "wall" in wall
    (outside,) = start_overlaps(geometry, [(5, 20.0, -7.0)])  # far out: in a wall box
    assert "robot 5" in outside
    assert start_overlaps(FieldGeometry.no_walls(), [(5, 20.0, -7.0)]) == []


# --- resolution -----------------------------------------------------------------------------


@st.composite
def crowds(draw, max_robots: int, max_move_m: float):
    """Up to ``max_robots`` robots: a lattice of touching-or-apart discs anywhere in the
    field (possibly against the walls), each then moved by up to ``max_move_m`` (what one
    step, or a few, can leave to resolve), at random headings and speeds."""
    n = draw(st.integers(2, max_robots))
    columns = draw(st.integers(1, 4))
    spacing = 2 * R + draw(st.floats(0.0, 0.05))
    rows = math.ceil(n / columns)
    x0 = draw(st.floats(-WALL_X + R, WALL_X - R - (columns - 1) * spacing))
    y0 = draw(st.floats(-WALL_Y + R, WALL_Y - R - (rows - 1) * spacing))
    move = st.floats(-max_move_m, max_move_m)
    robots = []
    for i in range(n):
        heading = draw(st.floats(-math.pi, math.pi))
        speed = draw(st.floats(-3.0, 3.0))
        x = x0 + (i % columns) * spacing + draw(move)
        y = y0 + (i // columns) * spacing + draw(move)
        robots.append((x, y, heading, speed))
    return robots


def plants_of(robots) -> list[Plant]:
    plants = []
    for x, y, heading, speed in robots:
        plant = Plant(x_m=x, y_m=y, h_rad=heading)
        plant.set_twist(speed, 0.0)
        plants.append(plant)
    return plants


def worst_overlap(plants: list[Plant]) -> tuple[float, float]:
    """(deepest pair overlap, deepest wall overlap) [m]; <= 0: none."""
    pairs = walls = -math.inf
    for i, a in enumerate(plants):
        x, y, _h = a.pose()
        walls = max(walls, abs(x) - (WALL_X - R), abs(y) - (WALL_Y - R))
        for b in plants[i + 1 :]:
            pairs = max(pairs, 2 * R - distance(a, b))
    return pairs, walls


@PROPERTY
@given(crowds(max_robots=5, max_move_m=0.002))
@example(  # a chain of five, the last pushed 2 mm in: 16 passes left 1.2 um (CI found it)
    robots=[(0.0, y, 0.0, 0.0) for y in (0.0, 0.18, 0.36, 0.54, 0.718046875)]
)
@example(  # the same against the wall, the first pushed 2 mm in: 32 passes left 8.8 um
    robots=[(0.0, y, 0.0, 0.0) for y in (2.4919531249999998, 2.67, 2.85, 3.03, 3.21)]
)
def test_after_resolution_no_overlap_is_left(robots):
    plants = plants_of(robots)
    model = ContactModel(FieldGeometry(), plants)
    model.resolve(0.0)
    pairs, walls = worst_overlap(plants)
    assert pairs <= EPS and walls <= EPS


@PROPERTY
@given(crowds(max_robots=8, max_move_m=0.005))
def test_a_crowd_is_never_left_in_a_wall_and_resolves_within_a_few_steps(robots):
    plants = plants_of(robots)
    model = ContactModel(FieldGeometry(), plants)
    for k in range(4):
        model.resolve(k * DT)
        assert worst_overlap(plants)[1] <= EPS  # walls come last: never in a wall
    assert worst_overlap(plants)[0] <= EPS


@PROPERTY
@given(
    st.floats(0.0, 2 * R - 0.001),
    st.floats(-math.pi, math.pi),
    st.floats(-math.pi, math.pi),
    st.floats(-math.pi, math.pi),
    st.floats(-3.0, 3.0),
    st.floats(-3.0, 3.0),
)
def test_pair_resolution_is_symmetric(d, bearing, h_a, h_b, v_a, v_b):
    """Swapping the two robots changes nothing; each moves half the overlap, opposite ways."""
    d = max(d, 1e-6)
    a_pose = (0.1, -0.2, h_a, v_a)
    b_pose = (0.1 + d * math.cos(bearing), -0.2 + d * math.sin(bearing), h_b, v_b)
    a1, b1 = plants_of([a_pose, b_pose])
    ContactModel(FieldGeometry.no_walls(), [a1, b1]).resolve(0.0)
    b2, a2 = plants_of([b_pose, a_pose])
    ContactModel(FieldGeometry.no_walls(), [b2, a2]).resolve(0.0)
    for one, other in ((a1, a2), (b1, b2)):
        assert one.pose() == pytest.approx(other.pose(), abs=1e-12)
        assert one.twist() == pytest.approx(other.twist(), abs=1e-12)
    assert distance(a1, b1) == pytest.approx(2 * R, abs=1e-9)
    (xa, ya, _), (xb, yb, _) = a1.pose(), b1.pose()
    mid = (0.5 * (a_pose[0] + b_pose[0]), 0.5 * (a_pose[1] + b_pose[1]))
    assert (0.5 * (xa + xb), 0.5 * (ya + yb)) == pytest.approx(mid, abs=1e-12)
    # No robot gets faster towards the other than before (inelastic).
    n = ((xb - xa) / distance(a1, b1), (yb - ya) / distance(a1, b1))

    def closing(a: Plant, b: Plant) -> float:
        (_, _, ha), (_, _, hb) = a.pose(), b.pose()
        (va, _), (vb, _) = a.twist(), b.twist()
        return (vb * math.cos(hb) - va * math.cos(ha)) * n[0] + (
            vb * math.sin(hb) - va * math.sin(ha)
        ) * n[1]

    before_a, before_b = plants_of([a_pose, b_pose])
    assert closing(a1, b1) >= min(closing(before_a, before_b), 0.0) - 1e-12


@PROPERTY
@given(st.floats(0.3, 1.0), st.floats(0.01, 0.3))
def test_head_on_two_driven_plants_stop_at_contact(duty, gap):
    """Equal duty head-on: both end stopped, exactly touching, never through each other."""
    a = Plant(x_m=-R - 0.5 * gap, h_rad=0.0)
    b = Plant(x_m=R + 0.5 * gap, h_rad=math.pi)
    model = ContactModel(FieldGeometry(), [a, b])
    closest = [math.inf]

    def check() -> None:
        closest[0] = min(closest[0], b.pose()[0] - a.pose()[0])

    drive([a, b], model, 3.0, [duty, duty], check, after_contact_s=0.2)
    assert closest[0] >= 2 * R - EPS  # never through
    assert distance(a, b) == pytest.approx(2 * R, abs=1e-9)
    assert abs(a.twist()[0]) < 1e-9 and abs(b.twist()[0]) < 1e-9
    assert model.robot_robot == 1 and model.per_robot == {0: 1, 1: 1}
    assert model.events[0]["kind"] == "robot_robot" and model.events[0]["robots"] == [0, 1]


@PROPERTY
@given(st.floats(0.3, 1.0), st.floats(0.3, 1.0))
def test_head_on_unequal_duties_push_but_never_pass(duty_a, duty_b):
    a = Plant(x_m=-0.12, h_rad=0.0)
    b = Plant(x_m=0.12, h_rad=math.pi)
    model = ContactModel(FieldGeometry.no_walls(), [a, b])
    closest = [math.inf]

    def check() -> None:
        closest[0] = min(closest[0], b.pose()[0] - a.pose()[0])

    drive([a, b], model, 3.0, [duty_a, duty_b], check, after_contact_s=0.3)
    assert closest[0] >= 2 * R - EPS
    assert distance(a, b) < 2 * R + CONTACT_SLOP_M  # still pressed together
    assert model.robot_robot == 1


@PROPERTY
@given(
    st.floats(0.3, 1.0),
    st.floats(-1.2, 1.2),
    st.floats(WALL_X - R - 0.3, WALL_X - R - 0.01),
    st.floats(-2.0, 2.0),
)
def test_a_robot_driven_into_a_wall_ends_against_it(duty, heading, x, y):
    plant = Plant(x_m=x, y_m=y, h_rad=heading)
    model = ContactModel(FieldGeometry(), [plant])
    furthest = [-math.inf]

    def check() -> None:
        furthest[0] = max(furthest[0], plant.pose()[0])

    drive([plant], model, 3.0, [duty], check, after_contact_s=0.3)
    assert furthest[0] <= WALL_X - R + EPS  # never beyond
    px, py, _h = plant.pose()
    assert px == pytest.approx(WALL_X - R, abs=CONTACT_SLOP_M)  # against it
    assert abs(py) <= WALL_Y - R + EPS
    assert 1 <= model.robot_wall <= 2  # the right wall, and the corner's if it got there
    assert model.events[0]["kind"] == "robot_wall" and model.events[0]["wall"] == 1


def test_square_into_the_wall_stops_and_counts_once():
    plant = Plant(x_m=4.0, h_rad=0.0)
    model = ContactModel(FieldGeometry(), [plant])
    drive([plant], model, 2.0, [0.6])
    assert plant.pose()[0] == pytest.approx(WALL_X - R, abs=1e-9)
    assert abs(plant.twist()[0]) < 1e-9
    assert model.robot_wall == 1 and model.robot_robot == 0


def test_a_collision_is_counted_once_per_contact_and_events_are_bounded():
    a, b = Plant(x_m=0.0), Plant(x_m=4.3)
    model = ContactModel(FieldGeometry(), [a, b], robot_ids=[7, 3])
    # Back and forth into the wall: two contacts, however many steps each lasts.
    drive([a, b], model, 3.0, [0.0, 0.6])
    drive([a, b], model, 1.0, [0.0, -0.6])
    drive([a, b], model, 3.0, [0.0, 0.6])
    assert model.robot_wall == 2 and model.per_robot == {7: 0, 3: 2}
    assert [e["robots"] for e in model.events] == [[3], [3]]
    assert model.events[0]["time_s"] < 3.0
    # Many short contacts: every one counted, the first MAX_EVENTS kept.
    total = MAX_EVENTS + 20
    for k in range(total):
        ax, ay, _ = a.pose()
        a.apply_contact(-ax, -ay, 0.0, 0.0)  # a back at the origin
        bx, by, _ = b.pose()
        b.apply_contact(0.1 - bx, -by, 0.0, 0.0)  # overlapping a
        model.resolve(10.0 + k)
        b.apply_contact(1.0, 0.0, 0.0, 0.0)  # and well away again
        model.resolve(10.5 + k)
    assert model.robot_robot == total and model.per_robot == {7: total, 3: total + 2}
    assert len(model.events) == MAX_EVENTS
    summary = model.as_dict()
    assert summary["events_dropped"] == total + 2 - MAX_EVENTS
    assert summary["per_robot"] == {"7": total, "3": total + 2}


@PROPERTY
@given(
    st.floats(-1.0, 1.0),
    st.floats(-1.0, 1.0),
    st.floats(-math.pi, math.pi),
    st.floats(-1.0, 1.0),
    st.floats(-1.0, 1.0),
)
def test_without_contact_the_plant_is_bit_identical(x, y, heading, duty_l, duty_r):
    """No contact: the model touches nothing (a robot far away, walls far away)."""
    alone = Plant(x_m=x, y_m=y, h_rad=heading, encoder_power_up=(5, 9))
    in_field = Plant(x_m=x, y_m=y, h_rad=heading, encoder_power_up=(5, 9))
    far = Plant(x_m=-4.0, y_m=-3.0)
    model = ContactModel(FieldGeometry(), [in_field, far])
    for k in range(400):  # 0.2 s: under 0.6 m, inside the walls from anywhere drawn
        alone.advance(DT, duty_l, duty_r)
        in_field.advance(DT, duty_l, duty_r)
        far.advance(DT, 0.0, 0.0)
        assert model.resolve(k * DT) == ()
    assert in_field.state == alone.state
    assert in_field.encoder_positions() == alone.encoder_positions()
    assert model.collisions == 0


# --- racbot-sim field as a process ----------------------------------------------------------


def write_config(tmp_path: Path, name: str, **sections: dict) -> str:
    base: dict[str, dict] = {"sim": {"truth_url": "", "card_path": str(tmp_path / f"{name}.card")}}
    for section, values in sections.items():
        base.setdefault(section, {}).update(values)
    path = tmp_path / f"{name}.toml"
    path.write_text(tomli_w.dumps(base))
    return str(path)


@pytest.mark.asyncio
async def test_field_serves_both_robots_and_stops_with_a_summary(tmp_path):
    port = free_port()
    starts = {
        2: {"start_x_m": 0.5, "start_y_m": 0.2, "start_heading_rad": 0.3, "seed": 4},
        5: {"start_x_m": -1.0, "start_y_m": 1.5, "start_heading_rad": -2.0, "seed": 5},
    }
    configs = [
        write_config(tmp_path, f"r{robot_id}", robot={"id": robot_id}, sim=sim)
        for robot_id, sim in starts.items()
    ]
    summary_path = tmp_path / "summary.json"
    field = await spawn_field(
        configs,
        truth_url=f"tcp://127.0.0.1:{port}",
        log_path=str(tmp_path / "field.log"),
        summary_path=str(summary_path),
    )
    try:
        for robot_id in starts:
            with SimCardFile(str(tmp_path / f"r{robot_id}.card")) as card:
                info = card.info()
                assert info.robot_id == robot_id and info.pid == field.pid and info.running
        subscriber = TruthSubscriber("127.0.0.1", port)
        await subscriber.start()
        try:
            poses = await wait_for(subscriber.latest, "a truth frame")
        finally:
            await subscriber.stop()
        assert await stop_process(field, WAIT_S) == 0
    finally:
        await stop_process(field, WAIT_S)
    by_id = {pose.robot_id: pose for pose in poses}
    assert set(by_id) == set(starts)
    for robot_id, sim in starts.items():
        pose = by_id[robot_id]
        expected = (sim["start_x_m"], sim["start_y_m"], sim["start_heading_rad"])
        assert (pose.x_m, pose.y_m, pose.heading_rad) == pytest.approx(expected, abs=1e-9)
    summary = read_field_summary(str(summary_path))
    assert [card["robot_id"] for card in summary["cards"]] == [2, 5]
    assert all(card["steps"] > 0 for card in summary["cards"])
    assert summary["collisions"]["robot_robot"] == 0 and summary["collisions"]["walls"] == 4
    log = (tmp_path / "field.log").read_text()
    assert "field ready: 2 cards" in log and log.strip().splitlines()[-1].startswith('{"field"')
    assert not (tmp_path / "r2.card").exists() and not (tmp_path / "r5.card").exists()


def test_duplicate_robot_ids_are_refused_before_anything_starts(tmp_path, capsys):
    from sim.cli import main

    first = write_config(tmp_path, "a", robot={"id": 1})
    second = write_config(tmp_path, "b", robot={"id": 1}, sim={"start_x_m": 1.0})
    assert main(["field", "--config", first, "--config", second]) == 2
    message = capsys.readouterr().err.strip()
    assert "\n" not in message and "robot.id 1 twice" in message
    assert first in message and second in message
    assert not (tmp_path / "a.card").exists() and not (tmp_path / "b.card").exists()
