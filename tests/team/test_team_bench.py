"""``racbot-sim bench --team``'s table and its section of BENCHMARKS.md (no team runs here:
the rows are made up; the runs themselves are tests/team/test_team_run.py's)."""

from __future__ import annotations

from pathlib import Path

from sim.team_bench import (
    BEGIN,
    END,
    _median_row,
    format_team_section,
    replace_team_section,
    team_section_of,
    verdict,
    write_team_section,
)


def _round(**changes: object) -> dict:
    row = {
        "robots": 5,
        "rate_hz": 250.0,
        "card_rate_hz": 1000.0,
        "vision": "unicast",
        "robot_cpu_percent": 14.0,
        "robot_pss_mb": 60.0,
        "missed_tick_fraction_worst": 0.001,
        "missed_ticks": 10,
        "ticks": 25_000,
        "field_cpu_percent": 45.0,
        "field_late_steps": 3,
        "vision_cpu_percent": 9.0,
        "brain_cpu_percent": 8.0,
        "total_cpu_percent": 130.0,
        "collisions": 0,
        "faults": [],
        "passed": True,
        "failures": [],
        "run_s": 30.0,
    }
    row.update(changes)
    return row


def test_a_row_is_the_median_of_its_rounds_with_missed_ticks_summed_and_the_worst_robot() -> None:
    rounds = [
        _round(total_cpu_percent=120.0, missed_ticks=1, missed_tick_fraction_worst=0.0001),
        _round(total_cpu_percent=190.0, missed_ticks=50, missed_tick_fraction_worst=0.004),
        _round(total_cpu_percent=130.0, missed_ticks=2, missed_tick_fraction_worst=0.0002),
    ]
    row = _median_row(rounds)
    assert row["total_cpu_percent"] == 130.0
    assert row["missed_ticks"] == 53 and row["ticks"] == 75_000
    assert row["missed_tick_fraction_worst"] == 0.004
    assert row["passed"] is True and row["rounds"] == 3


def test_one_failed_round_fails_the_row() -> None:
    row = _median_row([_round(), _round(passed=False, failures=["robot 2 ended 3 cm away"])])
    assert row["passed"] is False and "robot 2 ended 3 cm away" in row["failures"]
    assert _median_row([_round(), {"robots": 5, "rate_hz": 250.0, "error": "x"}])["passed"] is False


def test_the_verdict_names_every_reason_a_configuration_does_not_hold() -> None:
    assert verdict(_round(), cores=2) == "holds"
    saturated = verdict(_round(total_cpu_percent=197.0, missed_tick_fraction_worst=0.01), 2)
    assert saturated.startswith("does not hold")
    assert "missed 1.00%" in saturated and "197.0 % of 200 %" in saturated
    assert "a run failed" in verdict(_round(passed=False), cores=2)


def test_the_section_has_a_row_per_configuration_and_replaces_only_itself(tmp_path: Path) -> None:
    rows = [_round(robots=n) for n in (1, 2)] + [_round(rate_hz=1000.0, total_cpu_percent=199.0)]
    for row in rows:
        row["verdict"] = verdict(row, 2)
    section = format_team_section({"team_runs": rows, "rounds": 3, "cores": 2}, "CMD")
    table = [line for line in section.splitlines() if line.startswith("| ") and "---" not in line]
    assert len(table) == 1 + len(rows)  # header + rows
    assert "does not hold" in table[-1] and table[1].endswith("| holds |")
    path = tmp_path / "BENCHMARKS.md"
    path.write_text("# Benchmarks\n\nfigures of the full bench\n")
    write_team_section(path, section)
    first = path.read_text()
    assert first.startswith("# Benchmarks\n\nfigures of the full bench\n") and BEGIN in first
    write_team_section(path, section.replace("CMD", "CMD2"))
    second = path.read_text()
    assert second.count(BEGIN) == 1 and second.count(END) == 1 and "CMD2" in second
    # The full bench rewrites its part and keeps the team's.
    kept = team_section_of(second)
    assert kept is not None
    redone = replace_team_section("# Benchmarks\n\nnew figures\n", kept)
    assert "new figures" in redone and team_section_of(redone) == kept
