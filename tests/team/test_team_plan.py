"""The team's choreography (sim/team_plan.py): it fits the field, keeps robots apart, and
every command in it is one the daemon's planner accepts."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

import protocol
from racbotd.config import RacbotdConfig
from racbotd.control.interfaces import Pose
from racbotd.motion import Accepted, MotionPlanner
from sim.field import FieldGeometry, start_overlaps
from sim.team_plan import (
    MAX_ROBOTS,
    Stage,
    final_spots,
    formation,
    lineup,
    min_separation_m,
    team_plan,
)

SIZES = st.integers(min_value=1, max_value=MAX_ROBOTS)
ROBOT_DIAMETER_M = 0.18


@given(SIZES)
def test_every_spot_of_the_plan_is_inside_the_walls(robots: int) -> None:
    geometry = FieldGeometry()
    spots = [*lineup(robots)] + [g for stage in team_plan(robots) for g in stage.goals.values()]
    starts = [(k, s.x_m, s.y_m) for k, s in enumerate(spots)]
    walls = [line for line in start_overlaps(geometry, starts) if "wall" in line]
    assert walls == []


@given(SIZES)
def test_robots_stay_well_apart_over_the_whole_choreography(robots: int) -> None:
    # Two robot diameters of margin at least, with every robot moving at once.
    assert min_separation_m(robots) >= 2 * ROBOT_DIAMETER_M


def test_a_path_crossing_another_would_be_seen_by_the_separation_check() -> None:
    # The check is not vacuous: neighbours trading places straight through each other.
    a, b = lineup(2)
    assert min_separation_m(2, [Stage("crash", {}, {0: b, 1: a})]) < 0.01


@given(SIZES)
def test_the_formation_keeps_the_line_ups_order_and_the_swaps_trade_places(robots: int) -> None:
    places = formation(robots)
    assert [p.y_m for p in places] == sorted(p.y_m for p in places)
    ends = final_spots(team_plan(robots), robots)
    for low in range(0, robots - 1, 2):
        assert ends[low] == places[low + 1] and ends[low + 1] == places[low]
    if robots % 2:
        assert ends[robots - 1] == places[robots - 1]  # no partner: holds its place
    assert all(s.heading_rad == 0.0 for s in ends.values())


@pytest.mark.parametrize("robots", range(1, MAX_ROBOTS + 1))
def test_the_daemons_planner_accepts_every_command_from_where_the_robot_is(robots: int) -> None:
    config = RacbotdConfig()
    limits = (config.motion, config.control.kinematic, config.control.geometry)
    where = {i: (s.x_m, s.y_m, 0.0) for i, s in enumerate(lineup(robots))}
    for stage in team_plan(robots):
        for i, message in stage.commands.items():
            planner = MotionPlanner(*limits)
            x, y, h = where[i]
            answer = planner.command(message.model_copy(update={"seq": 1}), Pose(x, y, h), 0.0)
            assert isinstance(answer, Accepted), (stage.name, i, answer)
            goal = stage.goals[i]
            heading = h if goal.heading_rad is None else goal.heading_rad
            if isinstance(message, protocol.SetTrajectory):
                last = message.waypoints[-1]
                assert math.hypot(last.x_m - goal.x_m, last.y_m - goal.y_m) < 1e-9
                heading = math.atan2(goal.y_m - y, goal.x_m - x)
            where[i] = (goal.x_m, goal.y_m, heading)


def test_a_team_outside_the_supported_sizes_is_refused_with_the_range() -> None:
    for robots in (0, MAX_ROBOTS + 1):
        with pytest.raises(ValueError, match=f"1 to {MAX_ROBOTS} robots"):
            lineup(robots)
