"""PROTOCOL.md §5 and §7 on setTrajectory feasibility, as the planner must apply them: a
waypoint on top of the previous one with another velocity is refused, the settings the
spec names are the ones the planner uses, and the top speed it quotes is the default's."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import protocol
from racbotd.config import RacbotdConfig
from racbotd.control import Pose
from racbotd.motion import Accepted, MotionPlanner, Refused

CFG = RacbotdConfig()
SPEC = Path(protocol.__file__).with_name("PROTOCOL.md").read_text(encoding="utf-8")
SECTION_5 = SPEC[SPEC.index("## 5. ") : SPEC.index("## 6. ")]


def planner() -> MotionPlanner:
    return MotionPlanner(CFG.motion, CFG.control.kinematic, CFG.control.geometry)


def traj(*points: tuple[float, float, float, float]) -> protocol.SetTrajectory:
    wps = [protocol.Waypoint(x_m=x, y_m=y, vx_mps=vx, vy_mps=vy) for x, y, vx, vy in points]
    return protocol.SetTrajectory(seq=2, stamp_s=0.0, waypoints=wps)


@pytest.mark.parametrize(
    "second_velocity",
    [(0.0, 0.3), (0.21, 0.21), (-0.3, 0.0), (0.0, 0.0)],
    ids=["perpendicular", "diagonal", "reversed", "stop"],
)
def test_a_waypoint_on_the_previous_one_with_another_velocity_is_infeasible(second_velocity):
    p = planner()
    result = p.command(traj((0.5, 0.0, 0.3, 0.0), (0.5, 0.0, *second_velocity)), Pose(0, 0, 0), 0)
    assert isinstance(result, Refused) and result.code == "infeasible_trajectory", result
    assert "waypoint 1 is on top of waypoint 0" in result.reason
    assert p.mode == "idle"  # a refused command changes nothing


def test_the_same_point_twice_with_the_same_velocity_is_one_point_and_planned():
    p = planner()
    result = p.command(traj((0.5, 0.0, 0.3, 0.0), (0.5, 0.0, 0.3, 0.0)), Pose(0, 0, 0), 0.0)
    assert isinstance(result, Accepted) and p.mode == "trajectory"


def test_a_nearby_waypoint_with_a_perpendicular_velocity_is_still_planned():
    p = planner()
    result = p.command(traj((0.5, 0.0, 0.3, 0.0), (0.8, 0.3, 0.0, 0.3)), Pose(0, 0, 0), 0.0)
    assert isinstance(result, Accepted), result


def test_the_settings_section_5_names_exist_and_cover_every_planning_limit():
    names = set(re.findall(r"`((?:motion|control)\.[\w.]+)`", SECTION_5))
    for name in names:
        node: object = CFG
        for part in name.split("."):
            assert hasattr(node, part), f"PROTOCOL.md §5 names {name}, not a setting"
            node = getattr(node, part)
    kinematic = {f"control.kinematic.{f}" for f in type(CFG.control.kinematic).model_fields}
    limits = {name for name in kinematic if name.rsplit(".", 1)[1].startswith("max_")}
    planning = {
        "motion.limit_fraction",
        "motion.min_tracking_speed_mps",
        "motion.duration_search_factor",
        "motion.duration_search_steps",
        "motion.segment_check_samples",
        "motion.max_handover_distance_m",
        "motion.max_trajectory_duration_s",
        "control.geometry.wheelbase_m",
    }
    assert limits | planning <= names, sorted((limits | planning) - names)


def test_the_top_speed_section_5_quotes_is_the_default_planning_limit():
    top = CFG.motion.limit_fraction * CFG.control.kinematic.max_speed_mps
    assert planner().limits.speed_mps == pytest.approx(top)
    quoted = re.search(r"\*\*([\d.]+) m/s\*\* with the\s+defaults", SECTION_5)
    assert quoted is not None and float(quoted.group(1)) == pytest.approx(top)
    result = planner().command(
        protocol.SetVelocity(seq=1, stamp_s=0.0, angle_rad=0.0, speed_mps=5.0), Pose(0, 0, 0), 0
    )
    assert isinstance(result, Accepted) and result.clamped


def test_section_5_gives_the_mode_at_start_up():
    from racbotd.daemon.core import SoftCore

    quoted = re.search(r"\*\*Mode at start-up\*\*: `(\w+)`", SECTION_5)
    assert quoted is not None and quoted.group(1) == SoftCore(CFG).mode == "idle"
