"""``racbot-sim soak`` without the stack: its checks fail when they should, its exit status
follows them, and what it sends is what it says.

The report is a pure function of what a run observed (:class:`sim.soak.Observations`), so a
clean run's observations pass and each failure a user must hear of (a crashed process, a
leak, a loop that misses ticks, an unanswered command, a daemon that did not recover) is
planted in them and must come back as that check, and only that check, failing.
"""

from __future__ import annotations

import json
import math
import random
from collections import Counter
from collections.abc import Callable
from typing import Any

import msgpack
import pytest

import protocol
import sim.soak
from racbotd.brain import RobotStats
from sim.brain_service import BrainSummary
from sim.cli import main
from sim.soak import HOSTILE_KINDS, Observations, build_report, format_report, plan_faults
from sim.soak.attacks import attack_payload
from sim.soak.commands import FIELD_M, HOME_RADIUS_M, Commands

DURATION_S = 60.0
WARMUP_S = 12.0
"""20 % of DURATION_S."""
TICKS_PER_WINDOW = 5000


def _floor() -> dict[str, Any]:
    return {"p50": 6.0, "p99": 40.0, "max": 90.0, "overruns": 1, "overrun_fraction": 0.0002}


def _windows(missed_per_window: int) -> list[dict[str, float]]:
    """One statistics window every 5 s, as the control source records them."""
    return [
        {
            "t_s": 5.0 * k,
            "jitter_p50_us": 8.0,
            "jitter_p99_us": 45.0,
            "jitter_max_us": 300.0,
            "tick_p99_us": 90.0,
            "ticks": float(TICKS_PER_WINDOW * k),
            "overruns": float(missed_per_window * k),
        }
        for k in range(1, 13)
    ]


def _status(vision: str = "up") -> protocol.Status:
    return protocol.Status(
        seq=40,
        in_reply_to=30,
        daemon_version="test",
        uptime_s=DURATION_S,
        mode="point",
        localised=True,
        links={"brain": "up", "vision": vision, "control": "up"},
        faults=[],
        counters={"faults": 0},
    )


def clean() -> tuple[Observations, dict[str, dict[str, Any]], protocol.Status | None]:
    """What a clean minute of soak observes: flat memory, the loop at its floor, every
    command answered (one brain re-send after a fault), the daemon recovered."""
    plan = plan_faults(DURATION_S, seed=1, every_s=10.0)
    summary = BrainSummary(
        connections=1, commands_sent=103, acked=101, errors={"operator_halt": 2}, resent=1
    )
    seen = Observations(
        duration_s=DURATION_S,
        seed=1,
        fault_every_s=10.0,
        plan=plan,
        rss_period_s=1.0,
        duration_done_s=DURATION_S,
        exit_codes={"card": 0, "racbotd": 0, "vision": 0, "vision#2": 0},
        rss=[(float(t), 78.0 + 0.05 * (t % 3)) for t in range(60)],
        rss_hard=[(float(t), 19.0) for t in range(60)],
        windows=_windows(missed_per_window=2),
        brain_written=Counter({"SetVelocity": 100, "Halt": 2}),
        brain_summaries=[summary.as_dict()],
        brain_instances=1,
        control=RobotStats(commands_sent=10, acked=6, status_replies=4),
        control_by_type=Counter({"StatusRequest": 4, "SetPoint": 6}),
        fault_log=[{"at_s": 15.0, "kind": f.kind, **f.params} for f in plan.faults],
    )
    return seen, {"before": _floor(), "after": _floor()}, _status()


def test_a_clean_run_passes_every_check() -> None:
    report = build_report(*clean())
    assert report["passed"] is True and report["failed"] == []
    assert {name: c["passed"] for name, c in report["checks"].items()} == dict.fromkeys(
        ("no_crash", "rss_drift", "loop", "commands_answered", "recovered"), True
    )
    assert report["commands"]["brain"]["sent"] == 103 == report["commands"]["brain"]["answered"]
    assert format_report(report).splitlines()[0] == "soak 60 s, seed 1: PASSED"


def _crash(seen: Observations, _floors: dict[str, Any]) -> protocol.Status | None:
    seen.exit_codes["vision#2"] = -11
    seen.unexpected_exits.append({"name": "vision#2", "code": -11, "at_s": 20.0})
    return _status()


def _leak(seen: Observations, _floors: dict[str, Any]) -> protocol.Status | None:
    seen.rss = [(float(t), 78.0 + 0.2 * t) for t in range(60)]  # 12 MiB a minute
    return _status()


def _missed_ticks(seen: Observations, _floors: dict[str, Any]) -> protocol.Status | None:
    seen.windows = _windows(missed_per_window=100)  # 2 % of the ticks, the floor 0.02 %
    return _status()


def _slow_tick(seen: Observations, _floors: dict[str, Any]) -> protocol.Status | None:
    for window in seen.windows:
        window["tick_p99_us"] = 400.0
    return _status()


def _brain_unanswered(seen: Observations, _floors: dict[str, Any]) -> protocol.Status | None:
    seen.brain_summaries[0].update(acked=100, unanswered=1)
    return _status()


def _brain_lost_a_command(seen: Observations, _floors: dict[str, Any]) -> protocol.Status | None:
    seen.brain_written["Kick"] += 1  # handed to the brain, never sent
    return _status()


def _control_unanswered(seen: Observations, _floors: dict[str, Any]) -> protocol.Status | None:
    seen.control.acked -= 1
    seen.control.unanswered += 1
    return _status()


def _vision_down(_seen: Observations, _floors: dict[str, Any]) -> protocol.Status | None:
    return _status(vision="down")


def _no_final_status(_seen: Observations, _floors: dict[str, Any]) -> protocol.Status | None:
    return None


Planting = Callable[[Observations, dict[str, Any]], protocol.Status | None]


@pytest.mark.parametrize(
    ("plant", "check"),
    [
        (_crash, "no_crash"),
        (_leak, "rss_drift"),
        (_missed_ticks, "loop"),
        (_slow_tick, "loop"),
        (_brain_unanswered, "commands_answered"),
        (_brain_lost_a_command, "commands_answered"),
        (_control_unanswered, "commands_answered"),
        (_vision_down, "recovered"),
        (_no_final_status, "recovered"),
    ],
)
def test_a_planted_failure_fails_its_check_and_only_it(plant: Planting, check: str) -> None:
    seen, floors, _final = clean()
    final = plant(seen, floors)
    report = build_report(seen, floors, final)
    assert report["passed"] is False and report["failed"] == [check], report["checks"]
    text = format_report(report).splitlines()
    assert text[0] == f"soak 60 s, seed 1: FAILED {check}"
    assert f"  {check:18s} FAIL" in text


def test_a_leak_and_a_slow_loop_are_measured_as_planted() -> None:
    seen, floors, final = clean()
    _leak(seen, floors)
    _missed_ticks(seen, floors)
    report = build_report(seen, floors, final)
    assert report["failed"] == ["rss_drift", "loop"]
    # 0.2 MiB/s after the warm-up: the two ends' medians ~ 36 s apart, the slope 720 MiB/h.
    assert report["checks"]["rss_drift"]["value"] == pytest.approx(0.2 * 38, abs=1.0)
    assert report["rss"]["slope_mb_per_h"] == pytest.approx(720.0)
    overruns = report["checks"]["loop"]["targets"]["overruns"]
    assert overruns["value"] == pytest.approx(100 / 5100, rel=1e-3)
    assert overruns["limit"] == pytest.approx(0.0002 + 0.001)
    assert "loop overruns" in format_report(report) and "MISSED" in format_report(report)


def test_too_short_a_run_measures_no_drift_and_does_not_fail_for_it() -> None:
    seen, floors, final = clean()
    seen.rss = seen.rss[:13]  # one sample after the warm-up
    report = build_report(seen, floors, final)
    assert report["checks"]["rss_drift"]["passed"] is None and report["passed"] is True
    assert f"  {'rss_drift':18s} n/a" in format_report(report)


@pytest.mark.parametrize("planted", [False, True])
def test_the_cli_exits_1_exactly_when_a_check_failed(
    planted: bool, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    seen, floors, final = clean()
    if planted:
        final = _vision_down(seen, floors)
    report = build_report(seen, floors, final)
    calls: list[tuple[Any, ...]] = []

    def fake_run_soak(*args: Any, **_kwargs: Any) -> dict[str, Any]:
        calls.append(args)
        return report

    monkeypatch.setattr(sim.soak, "run_soak", fake_run_soak)
    assert main(["soak", "--minutes", "0.5", "--seed", "7", "--fault-every", "4"]) == planted
    assert calls == [(0.5, 7, 4.0)]
    out = capsys.readouterr().out
    assert out.splitlines()[0].endswith("FAILED recovered" if planted else "PASSED")
    assert main(["soak", "--json"]) == planted
    assert json.loads(capsys.readouterr().out)["passed"] is not planted


def test_the_cli_reports_a_stack_that_cannot_start(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def no_card(*_args: Any, **_kwargs: Any) -> dict[str, Any]:
        raise sim.soak.SoakError("the simulated card did not start: boom")

    monkeypatch.setattr(sim.soak, "run_soak", no_card)
    assert main(["soak", "--minutes", "0.1"]) == 1
    err = capsys.readouterr().err
    assert err.strip() == "racbot-sim soak: error: the simulated card did not start: boom"


def test_command_streams_keep_the_robot_on_the_field() -> None:
    far = (1.5, -0.5)
    commands = Commands(random.Random(7), lambda: far)
    home = math.atan2(-far[1], -far[0])
    for _ in range(200):
        off = math.remainder(commands.velocity_heading() - home, math.tau)
        assert abs(off) <= 0.5 + 1e-3  # turned back towards the origin, +- 0.5 rad
        setpoint = commands.setpoint()
        assert abs(setpoint.x_m) <= FIELD_M and abs(setpoint.y_m) <= FIELD_M
        waypoints = commands.trajectory().waypoints
        assert 2 <= len(waypoints) <= 4
        assert all(abs(w.x_m) <= FIELD_M and abs(w.y_m) <= FIELD_M for w in waypoints)
        assert (waypoints[-1].vx_mps, waypoints[-1].vy_mps) == (0.0, 0.0)  # ends at rest
    near = Commands(random.Random(7), lambda: (0.0, HOME_RADIUS_M / 2))
    headings = [near.velocity_heading() for _ in range(200)]
    assert min(headings) < -2.5 and max(headings) > 2.5  # any direction near home


def _frames(data: bytes) -> list[Any]:
    """The msgpack bodies of the complete length-prefixed frames in ``data``."""
    bodies = []
    while len(data) >= 4 and len(data) - 4 >= (length := int.from_bytes(data[:4], "big")):
        bodies.append(msgpack.unpackb(data[4 : 4 + length]))
        data = data[4 + length :]
    return bodies


def test_each_attack_sends_what_the_report_names_it() -> None:
    sent = {attack: attack_payload(attack, random.Random(3)) for attack in HOSTILE_KINDS}
    assert sent == {attack: attack_payload(attack, random.Random(3)) for attack in HOSTILE_KINDS}
    hello = {"type": "Hello", "role": "control", "version": protocol.PROTOCOL_VERSION}
    for attack in ("garbage_after_hello", "unknown_type", "nan_speed", "truncated_then_silence"):
        first = _frames(sent[attack])[0]
        assert {k: first[k] for k in hello} == hello, attack  # a good Hello, then the attack
    assert int.from_bytes(sent["huge_length"][:4], "big") == 2**32 - 1
    assert _frames(sent["bad_version"])[0]["version"] != protocol.PROTOCOL_VERSION
    assert _frames(sent["wrong_role"])[0]["role"] == "vision"
    assert _frames(sent["unknown_type"])[1]["type"] not in protocol.MESSAGE_CLASSES
    assert math.isnan(_frames(sent["nan_speed"])[1]["speed_mps"])
    assert len(_frames(sent["too_many_waypoints"])[1]["waypoints"]) == 1000
    assert len(_frames(sent["truncated_then_silence"])) == 1  # the Halt after it is cut short
    assert sent["silent"] == b""
    planned = {f.params["attack"] for f in plan_faults(3600.0, 2).faults if "attack" in f.params}
    assert planned == set(HOSTILE_KINDS)  # a long soak tries every attack
