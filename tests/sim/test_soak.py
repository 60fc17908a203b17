"""``racbot-sim soak``: the fault plan, and a short soak of the live stack as a process.

The short soak (18 s, a fault every ~3 s; ~40 s with the card, the floors and the start)
must pass every check a run that short can decide: no crash and clean exits (the simulated
card's and the restarted cameras' included), every command answered on both sources (the
brain's re-sends after a fault counted), the daemon back after each fault and recovered at
the end, hostile connections refused, no memory growth. The loop check is decided too, but
its verdict on 18 s of a shared 2-core machine says more about the neighbours than about the
daemon, so only its rule is held to (the documented run is ``racbot-sim soak --minutes 10``,
DAEMON.md). That the checks fail when they should is tests/sim/test_soak_report.py.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from sim.soak import FAULT_KINDS, MAX_FAULTS, SETTLE_S, plan_faults

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux only")

SOAK_TIMEOUT_S = 240.0
"""Bound on the short soak's process (it takes ~40 s; far more on a loaded machine)."""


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


@pytest.mark.slow
def test_short_soak_passes_and_the_daemon_survives_every_fault() -> None:
    argv = [sys.executable, "-m", "sim.cli", "soak", "--minutes", "0.3", "--fault-every", "3"]
    done = subprocess.run([*argv, "--json"], capture_output=True, text=True, timeout=SOAK_TIMEOUT_S)
    assert done.stdout.strip(), f"no report; stderr:\n{done.stderr[-3000:]}"
    report = json.loads(done.stdout)
    shown = ("failed", "rss", "rss_hard", "loop", "card")
    print(json.dumps({k: report[k] for k in shown}, indent=1))
    assert done.returncode == (0 if report["passed"] else 1)
    checks = report["checks"]
    assert set(report["failed"]) <= {"loop"}, {k: checks[k] for k in report["failed"]}

    codes = checks["no_crash"]["exit_codes"]
    assert {"card", "racbotd", "vision", "vision#2"} <= set(codes) and set(codes.values()) == {0}
    for source in ("brain", "control"):
        counts = report["commands"][source]
        assert counts["sent"] > 0 and counts["answered"] == counts["sent"], counts
    brain = report["commands"]["brain"]
    assert brain["sent"] == brain["written"] + brain["resent"], brain
    faults = report["faults"]
    assert faults["done"] == faults["planned"] >= 3
    assert len(faults["by_kind"]) >= 3 and "vision_restart" in faults["by_kind"]
    # After each fault the daemon came back: it fused camera frames again, took the new
    # brain's connection, refused the hostile one.
    for fault in faults["log"]:
        if fault["kind"].startswith("vision"):
            assert fault["vision_back_s"] is not None, fault
        elif fault["kind"] == "brain_reconnect":
            assert fault["reconnected_s"] is not None, fault
        else:
            assert fault["errors_received"] > 0 or fault["closed_by_daemon"], fault
    reconnects = faults["by_kind"].get("brain_reconnect", 0)
    assert brain["instances"] == brain["summaries"] == 1 + reconnects, brain
    assert brain["connections"] >= brain["instances"], brain  # the daemon found each brain
    assert checks["recovered"]["links"]["brain"] == "up"
    # Memory: both processes of the daemon sampled, neither grew.
    assert report["rss"]["samples"] >= 10 and report["rss_hard"]["samples"] >= 10
    assert 5.0 < report["rss_hard"]["max_mb"] < report["rss"]["max_mb"]
    # The loop: against floors taken before and after under the control loop's own
    # scheduling (one policy), its verdict the conjunction of its two targets.
    floors = report["loop"]["floor"]
    assert set(floors) == {"before", "after"}
    assert len({f["policy"] for f in floors.values()}) == 1
    targets = checks["loop"]["targets"]
    assert set(targets) == {"overruns", "tick_p99"}
    assert checks["loop"]["passed"] == all(t["met"] for t in targets.values())
    worst_floor = max(f["overrun_fraction"] for f in floors.values())
    assert targets["overruns"]["limit"] == pytest.approx(worst_floor + 0.001, abs=1e-5)
    assert report["card"]["steps"] > 0
