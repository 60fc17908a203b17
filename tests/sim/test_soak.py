"""``racbot-sim soak``: the plan, the brain's command lines, and a short soak as a process.

The short soak (18 s, a fault every ~3 s; ~35 s with the card, the floors and the start)
asserts what 18 s on a loaded machine can show: the JSON's shape, no crash and clean exits
(the simulated card's and the restarted services' included), every command answered on both
sources (the brain's re-sends after a fault counted), faults of several kinds injected,
recovery at the end, both processes of the daemon sampled, the floor run under the control
loop's scheduling. RSS drift, the loop's figures and the card's watchdog trips are printed,
not asserted: a leak needs minutes to show, and the loop statistics of 18 s on a shared
2-core machine say more about the neighbours than about the daemon (`racbot-sim soak
--minutes 10`, DAEMON.md, is the documented run).
"""

from __future__ import annotations

import json
import random
import subprocess
import sys

import pytest

from sim.scenario import parse_operator_line
from sim.soak import FAULT_KINDS, MAX_FAULTS, SETTLE_S, _Commands, operator_line, plan_faults

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux only")

SOAK_TIMEOUT_S = 240.0
"""Bound on the short soak's process (it takes ~35 s; far more on a loaded machine)."""


def test_plan_is_seeded_bounded_and_covers_every_kind() -> None:
    plan = plan_faults(600.0, seed=3)
    assert plan == plan_faults(600.0, seed=3)
    assert plan != plan_faults(600.0, seed=4)
    times = [f.at_s for f in plan.faults]
    assert times == sorted(times) and len(set(times)) == len(times)
    assert times[0] >= 30.0 and times[-1] <= 600.0 - SETTLE_S
    assert plan.faults[0].kind == "vision_restart"
    assert {f.kind for f in plan.faults[:5]} == set(FAULT_KINDS)
    assert len(plan_faults(36000.0, seed=3, every_s=1.0).faults) == MAX_FAULTS
    assert plan.blackouts and all(0.5 <= length <= 3.0 for _, length in plan.blackouts)
    assert plan_faults(4.0, seed=3).faults == ()


def test_brain_lines_parse_back_to_the_same_commands() -> None:
    commands = _Commands(random.Random(7), lambda: (1.5, -0.5))
    messages = [
        commands.velocity(commands.velocity_heading(), 0.25),
        commands.setpoint(),
        commands.trajectory(),
        commands.kick(),
        commands.halt(),
        commands.status(),
    ]
    for message in messages:
        parsed = parse_operator_line(operator_line(message)).message
        assert parsed.model_dump(exclude={"seq", "stamp_s"}) == message.model_dump(
            exclude={"seq", "stamp_s"}
        )


def test_short_soak_answers_every_command_and_crashes_nothing() -> None:
    argv = [sys.executable, "-m", "sim.cli", "soak", "--minutes", "0.3", "--fault-every", "3"]
    done = subprocess.run([*argv, "--json"], capture_output=True, text=True, timeout=SOAK_TIMEOUT_S)
    assert done.stdout.strip(), f"no report; stderr:\n{done.stderr[-3000:]}"
    report = json.loads(done.stdout)
    for key in (
        "passed",
        "failed",
        "checks",
        "rss",
        "rss_hard",
        "loop",
        "card",
        "commands",
        "faults",
        "hostile",
    ):
        assert key in report
    checks = report["checks"]
    assert set(checks) == {"no_crash", "rss_drift", "loop", "commands_answered", "recovered"}
    shown = ("failed", "rss", "rss_hard", "loop", "card")
    print(json.dumps({k: report[k] for k in shown}, indent=1))
    assert done.returncode == (0 if report["passed"] else 1)

    assert checks["no_crash"]["passed"], checks["no_crash"]
    codes = checks["no_crash"]["exit_codes"]
    assert {"card", "racbotd", "vision", "brain"} <= set(codes) and set(codes.values()) == {0}
    assert checks["commands_answered"]["passed"], report["commands"]
    for source in ("brain", "control"):
        counts = report["commands"][source]
        assert counts["sent"] > 0 and counts["answered"] == counts["sent"], counts
        assert counts["unanswered"] == 0 and counts["pending"] == 0, counts
    brain = report["commands"]["brain"]
    assert brain["sent"] == brain["written"] + brain["resent"], brain
    assert checks["recovered"]["passed"], checks["recovered"]
    faults = report["faults"]
    assert faults["done"] == faults["planned"] >= 3
    assert len(faults["by_kind"]) >= 3 and "vision_restart" in faults["by_kind"]
    # Both processes of the daemon sampled; drift measured (printed above).
    assert report["rss"]["samples"] >= 10 and report["rss_hard"]["samples"] >= 10
    assert checks["rss_drift"]["passed"] in (True, False)
    assert 5.0 < report["rss_hard"]["max_mb"] < report["rss"]["max_mb"]
    # The loop's rule is measured against floors taken before and after, under the control
    # loop's own scheduling (SCHED_FIFO where permitted: the same policy either way).
    floors = report["loop"]["floor"]
    assert set(floors) == {"before", "after"}
    assert len({f["policy"] for f in floors.values()}) == 1
    assert set(checks["loop"]["targets"]) == {"overruns", "tick_p99"}
    assert checks["loop"]["passed"] in (True, False)
    assert report["card"]["watchdog_trips"] >= 0 and report["card"]["steps"] > 0
