"""``racbot-sim team`` for real: field, vision, daemons and the brain library as processes.

Three runs (each starts its own processes on loopback, or in a namespace of its own for the
multicast one, and stops them all):

- two robots, in process (:func:`sim.team.run_team`): the choreography completes, every
  command acked, both end on their goals, the team Halt stops both, missed ticks and CPU
  reported, and the team view draws both from the brain's Telemetry;
- a crash on purpose: a choreography that drives robot 0 into robot 1 shows as collisions
  and fails the run;
- five robots as the command with ``--json`` (the issue's 5-robot run), read by the test.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

import protocol
from sim.team import GOAL_TOLERANCE_M, run_team
from sim.team_plan import Spot, Stage, lineup

pytestmark = pytest.mark.slow  # live processes or long runs: not in the fast lane

RUN_TIMEOUT_S = 240.0
"""Bound on the 5-robot command (a loaded 2-core machine: ~30-40 s here). The in-process
runs bound every wait themselves (start-up, each stage, the Halt, each process's stop)."""


def _expect_a_clean_run(data: dict, robots: int) -> None:
    assert data["failures"] == [], data["failures"]
    assert data["passed"] is True
    assert [r["robot_id"] for r in data["robots"]] == list(range(robots))
    assert [s["status"] for s in data["stages"]] == ["arrived"] * len(data["stages"])
    for r in data["robots"]:
        assert r["commands_sent"] >= 2  # formation + team Halt at least
        assert r["commands_acked"] == r["commands_sent"] - r["errors"]
        assert r["unanswered"] == 0
        assert r["final_pose_error_m"] <= GOAL_TOLERANCE_M
        assert r["halted"] is True
        # Missed ticks are counted, never hidden: the loop's own counters are there.
        assert r["ticks"] > 0 and r["ticks_missed"] is not None
        assert 0.0 <= r["missed_tick_fraction"] < 1.0
        assert r["cpu_percent"] > 0.0 and r["pss_mb"] > 0.0
    assert data["collisions"]["robot_robot"] == 0 and data["collisions"]["robot_wall"] == 0
    assert data["field_cpu_percent"] > 0.0 and data["total_cpu_percent"] > 0.0


def test_two_robots_play_the_choreography_and_the_view_draws_both(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from racbotd.viz.history import TelemetryHistory
    from racbotd.viz.team import render_team_snapshot

    histories = {i: TelemetryHistory() for i in range(2)}
    lines: list[str] = []
    summary = run_team(2, on_progress=lines.append, on_telemetry=lambda i, t: histories[i].add(t))
    data = summary.as_dict()
    _expect_a_clean_run(data, 2)
    assert [s["name"] for s in data["stages"]] == [
        "formation", "swap: out", "swap: across", "swap: in"
    ]  # fmt: skip
    assert any(line.startswith("t=") for line in lines)  # a progress line a second
    # The view, fed from the brain's Telemetry: both robots, their paths; the swap traded
    # places (robot 0 started lowest in y and ends above robot 1).
    assert all(h.count > 20 for h in histories.values())
    assert histories[0].latest is not None and histories[0].latest.pose.y_m > 0.0
    assert histories[1].latest is not None and histories[1].latest.pose.y_m < 0.0
    png = render_team_snapshot(histories, tmp_path / "team.png")
    assert png.stat().st_size > 10_000


def test_a_robot_driven_into_another_shows_as_a_collision_and_fails_the_run(
    tmp_path: Path,
) -> None:
    b = lineup(2)[1]
    # Robot 0 is sent to robot 1's place; robot 1 is told to stay where it is.
    crash = [
        Stage(
            "crash",
            {
                0: protocol.SetPoint(seq=0, stamp_s=0.0, x_m=b.x_m, y_m=b.y_m),
                1: protocol.SetPoint(seq=0, stamp_s=0.0, x_m=b.x_m, y_m=b.y_m, heading_rad=0.0),
            },
            {0: Spot(b.x_m, b.y_m), 1: Spot(b.x_m, b.y_m, 0.0)},
        )
    ]
    # A failed run keeps its logs: here in tmp_path, not in a directory of its own.
    summary = run_team(2, duration_s=5.0, stages=crash, keep_logs=tmp_path)
    assert summary.collisions["robot_robot"] >= 1, summary.collisions
    events = summary.collisions["events"]
    assert events and sorted(events[0]["robots"]) == [0, 1]
    assert any("collisions" in failure for failure in summary.failures)
    assert summary.stages[0]["status"] == "cut"  # robot 0 never got there
    assert summary.logs_dir is None and (tmp_path / "field.log").exists()


def test_the_five_robot_run_as_a_command_gives_its_json() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "sim.cli", "team", "--robots", "5", "--json"],
        capture_output=True,
        text=True,
        timeout=RUN_TIMEOUT_S - 10.0,
    )
    assert result.returncode == 0, result.stderr[-3000:] + result.stdout[-3000:]
    data = json.loads(result.stdout)
    _expect_a_clean_run(data, 5)
    assert data["team_size"] == 5
    assert data["vision"] in ("multicast", "unicast")
