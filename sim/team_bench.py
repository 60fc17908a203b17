"""``racbot-sim bench --team``: what a team costs on this machine, per robot, by team size.

Runs :func:`sim.team.run_team` for each size of :data:`SIZES` at the team's control rate
(:data:`sim.team.DEFAULT_RATE_HZ`), and the largest size again at 500 Hz and at the robots'
own rate (1 kHz), so the table shows both what the machine holds and where it stops
holding (:func:`verdict`).
Per run: CPU per robot (its daemon and control loop, mean over the robots), PSS per robot,
the missed ticks of the worst robot and of the team, the field's, vision's and brain's CPU,
all processes together, the collisions, whether the run passed. ``--markdown FILE``
rewrites only the team section of FILE (:func:`write_team_section`), between
:data:`BEGIN` and :data:`END`; the rest of BENCHMARKS.md is the full bench's.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sim.team import DEFAULT_CARD_RATE_HZ, DEFAULT_RATE_HZ, TeamError, run_team

__all__ = ["BEGIN", "END", "SIZES", "format_team_section", "measure_team", "write_team_section"]

SIZES = (1, 2, 3, 5)
"""Team sizes measured (the paper's team is five)."""
OWN_RATE_HZ = 1000.0
"""The robots' own control rate (``scheduler.rate_hz``'s default)."""
BEGIN = "<!-- team: written by racbot-sim bench --team -->"
END = "<!-- team: end -->"


def _row(robots: int, rate_hz: float, card_rate_hz: float, multicast: bool) -> dict[str, Any]:
    started = time.monotonic()
    try:
        summary = run_team(robots, rate_hz=rate_hz, card_rate_hz=card_rate_hz, multicast=multicast)
    except TeamError as exc:
        return {"robots": robots, "rate_hz": rate_hz, "error": str(exc).splitlines()[0]}
    per = summary.per_robot
    cpu = [r.cpu_percent for r in per if r.cpu_percent is not None]
    pss = [r.pss_mb for r in per if r.pss_mb is not None]
    fractions = [r.missed_tick_fraction for r in per if r.missed_tick_fraction is not None]
    missed = sum(r.ticks_missed or 0 for r in per)
    ticks = sum((r.ticks or 0) + (r.ticks_missed or 0) for r in per)
    return {
        "robots": robots,
        "rate_hz": rate_hz,
        "card_rate_hz": card_rate_hz,
        "vision": summary.vision,
        "robot_cpu_percent": statistics.fmean(cpu) if cpu else None,
        "robot_pss_mb": statistics.fmean(pss) if pss else None,
        "missed_tick_fraction_worst": max(fractions) if fractions else None,
        "missed_ticks": missed,
        "ticks": ticks,
        "field_cpu_percent": summary.field_cpu_percent,
        "field_late_steps": summary.field_late_steps,
        "vision_cpu_percent": summary.vision_cpu_percent,
        "brain_cpu_percent": summary.brain_cpu_percent,
        "total_cpu_percent": summary.total_cpu_percent,
        "collisions": summary.collisions.get("robot_robot", 0)
        + summary.collisions.get("robot_wall", 0),
        "faults": sorted({f for r in per for f in r.faults}),
        "passed": not summary.failures,
        "failures": summary.failures[:3],
        "run_s": round(time.monotonic() - started, 1),
    }


def measure_team(
    sizes: tuple[int, ...] = SIZES,
    rounds: int = 3,
    multicast: bool = False,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Team runs: each size at the team rate, the largest also at :data:`HIGHER_RATES_HZ`;
    ``rounds`` times over, the configurations alternating so each sees the same machine.
    A row is the median of its rounds (missed ticks: the sum; passed: every round)."""
    say = progress or (lambda _text: None)
    plan = [(n, DEFAULT_RATE_HZ) for n in sizes] + [(max(sizes), r) for r in HIGHER_RATES_HZ]
    runs: dict[tuple[int, float], list[dict[str, Any]]] = {key: [] for key in plan}
    for round_index in range(rounds):
        for robots, rate in plan:
            say(f"team: {robots} robot(s) at {rate:g} Hz (round {round_index + 1} of {rounds}) ...")
            row = _row(robots, rate, DEFAULT_CARD_RATE_HZ, multicast)
            runs[(robots, rate)].append(row)
            say(f"team: {robots} robot(s) at {rate:g} Hz: {_brief(row)}")
    rows = [_median_row(runs[key]) for key in plan]
    for row in rows:
        row["verdict"] = verdict(row, os.cpu_count() or 1)
    return {
        "team_runs": rows,
        "team_rounds": {f"{n}@{r:g}": runs[(n, r)] for n, r in plan},
        "rounds": rounds,
        "cores": os.cpu_count(),
    }


def _median_row(rounds: list[dict[str, Any]]) -> dict[str, Any]:
    """One row of several rounds of a configuration (an error round counts as failed)."""
    good = [r for r in rounds if "error" not in r]
    if not good:
        return dict(rounds[0])
    row = dict(good[0])
    for key in MEDIAN_KEYS:
        values = [r[key] for r in good if r.get(key) is not None]
        row[key] = statistics.median(values) if values else None
    for key in ("missed_ticks", "ticks", "collisions"):
        row[key] = sum(r[key] for r in good)
    row["missed_tick_fraction_worst"] = max(
        (
            r["missed_tick_fraction_worst"]
            for r in good
            if r["missed_tick_fraction_worst"] is not None
        ),
        default=None,
    )
    row["faults"] = sorted({f for r in good for f in r["faults"]})
    row["passed"] = len(good) == len(rounds) and all(r["passed"] for r in good)
    row["failures"] = [f for r in rounds for f in r.get("failures", [r.get("error", "")])][:3]
    row["rounds"] = len(rounds)
    return row


MEDIAN_KEYS = (
    "robot_cpu_percent",
    "robot_pss_mb",
    "field_cpu_percent",
    "field_late_steps",
    "vision_cpu_percent",
    "brain_cpu_percent",
    "total_cpu_percent",
    "run_s",
)
HIGHER_RATES_HZ = (500.0, OWN_RATE_HZ)
"""The largest team is also measured at these control rates."""
HOLDS_MISSED_FRACTION = 0.005
HOLDS_CPU_SHARE = 0.8
"""A configuration *holds* on this machine when every round passed, no robot missed more
than HOLDS_MISSED_FRACTION of its deadlines, and the whole team took less than
HOLDS_CPU_SHARE of the machine (the rest for the OS, the hypervisor and its neighbours)."""


def verdict(row: dict[str, Any], cores: int) -> str:
    """``holds`` or why the configuration does not hold (see HOLDS_*)."""
    if "error" in row:
        return f"does not run: {row['error']}"
    reasons = []
    if not row["passed"]:
        reasons.append("a run failed")
    worst = row["missed_tick_fraction_worst"]
    if worst is None or worst > HOLDS_MISSED_FRACTION:
        reasons.append(f"a robot missed {'?' if worst is None else f'{worst:.2%}'} of its ticks")
    total = row["total_cpu_percent"]
    if total is None or total > HOLDS_CPU_SHARE * 100 * cores:
        reasons.append(f"the team took {_n(total)} % of {100 * cores} %")
    return "holds" if not reasons else "does not hold: " + "; ".join(reasons)


def _brief(row: dict[str, Any]) -> str:
    if "error" in row:
        return f"error: {row['error']}"
    return (
        f"{_n(row['robot_cpu_percent'])} % CPU per robot, all {_n(row['total_cpu_percent'])} %, "
        f"missed {row['missed_ticks']}/{row['ticks']}, "
        + ("passed" if row["passed"] else f"FAILED: {row['failures']}")
    )


def _n(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def format_team_section(results: dict[str, Any], command: str) -> str:
    """The team section of BENCHMARKS.md (markers included)."""
    cores = results.get("cores")
    lines = [
        BEGIN,
        "",
        "## Team",
        "",
        f"Written by `{command}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}: "
        f"`racbot-sim team` runs (formation, swaps, team Halt; authenticated; the field at "
        f"{DEFAULT_CARD_RATE_HZ:g} Hz), {results.get('rounds')} rounds, the configurations "
        "alternating; a row is the median of its rounds (missed ticks: their sum; the worst "
        "robot: the largest fraction of any round). CPU in % of one core "
        f"({cores} cores = {100 * (cores or 1)} %); per robot = its daemon and control loop, "
        "mean over the robots; missed = deadlines the control loops skipped (their own "
        f"counters). A configuration holds when every round passed, no robot missed more "
        f"than {HOLDS_MISSED_FRACTION:.1%} of its ticks and the team took less than "
        f"{HOLDS_CPU_SHARE:.0%} of the machine. Every round is in `racbot-sim bench --team "
        "--json` (`team_rounds`).",
        "",
        "| robots | rate [Hz] | CPU / robot | PSS / robot [MiB] | missed ticks (team) | "
        "worst robot | field CPU | vision CPU | brain CPU | all CPU | collisions | "
        "on this machine |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in results["team_runs"]:
        if "error" in row:
            lines.append(f"| {row['robots']} | {row['rate_hz']:g} | error: {row['error']} |"
                         + " |" * 9)  # fmt: skip
            continue
        worst = row["missed_tick_fraction_worst"]
        lines.append(
            f"| {row['robots']} | {row['rate_hz']:g} | {_n(row['robot_cpu_percent'])} | "
            f"{_n(row['robot_pss_mb'])} | {row['missed_ticks']} / {row['ticks']} | "
            f"{'-' if worst is None else f'{worst:.2%}'} | {_n(row['field_cpu_percent'])} | "
            f"{_n(row['vision_cpu_percent'])} | {_n(row['brain_cpu_percent'])} | "
            f"{_n(row['total_cpu_percent'])} | {row['collisions']} | {row['verdict']} |"
        )
    lines += ["", END]
    return "\n".join(lines)


def write_team_section(path: Path, section: str) -> None:
    """Replace the team section of ``path`` (or append it) with ``section``."""
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    text = replace_team_section(text, section)
    path.write_text(text)


def replace_team_section(text: str, section: str) -> str:
    """``text`` with its team section (markers included) replaced by ``section``, or with
    ``section`` appended when it has none."""
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        _old, tail = rest.split(END, 1)
        return head + section + tail
    return text.rstrip("\n") + "\n\n" + section + "\n"


def team_section_of(text: str) -> str | None:
    """The team section of ``text`` (markers included), if it has one."""
    if BEGIN in text and END in text:
        return BEGIN + text.split(BEGIN, 1)[1].split(END, 1)[0] + END
    return None
