"""sim.bench: BENCHMARKS.md's analysis section is written from the run's own results.

Every figure of "What holds the missed targets back" must come from the results dict of
the run that writes the file (no figure of a past run pasted in), a met target gets no
paragraph of its own, and a partial run (``--smoke``) still formats.
"""

from __future__ import annotations

import re
from typing import Any

import pytest

from sim.bench import check_targets, format_markdown

SECTION = "## What holds the missed targets back"


def _results() -> dict[str, Any]:
    """A run's results shaped like ``run_bench``'s (sim/bench.py, sim/bench_live.py,
    sim/netns.py); ``hard_tick_p99``, ``halt_p99``, ``hard_cpu_percent`` and ``sim_speed_x``
    missed, the other targets met."""
    r: dict[str, Any] = {
        "machine": {
            "python": "3.11.7",
            "cpu": "x86_64",
            "processor": "Test CPU",
            "cores": 2,
            "kernel": "6.1.0-test",
            "preempt": "none",
            "sched_rt_runtime_us": 950000,
        },
        "step_us": {"p50": 58.7, "p99": 123.4, "max": 900.1},
        "soft_tick_us": {"p50": 7.21, "p99": 15.3, "max": 80.3},
        "tick_after_sleep_us": {"p50": 97.3, "p99": 188.8, "max": 700.2},
        "sim_speed_x": 8.76,
        "card_cpu_percent": 28.9,
        "hard_cpu_percent": 14.2,
        "hard_cpu_loaded_percent": 19.4,
        "jitter_us": {"p50": 41.2, "p99": 301.5, "max": 2003.0},
        "overruns": 88,
        "phase_ticks": 30000,
        "hard_tick_us": {"p50": 104.0, "p99": 391.0, "max": 4004.0},
        "timer_floor_us": {"p50": 40.1, "p99": 287.6, "max": 5005.0},
        "timer_floor_overruns": 211,
        "load_jitter_us": {"p50": 17.3, "p99": 150.7, "max": 3003.0},
        "load_overruns": 51,
        "load_hard_tick_us": {"p50": 83.0, "p99": 247.0, "max": 3006.0},
        "load_floor_us": {"p50": 16.1, "p99": 118.0, "max": 6006.0},
        "load_floor_overruns": 97,
        "phase_s": 30.0,
        "floor_runs": {
            "alone": {
                "before": _floor(203.4, 27, 210),
                "after": _floor(287.6, 211, 530),
            },
            "hog": {"before": _floor(70.2, 41, 70), "after": _floor(118.0, 97, 250)},
        },
        "rss_mb": 60.2,
        "hard_rss_mb": 19.9,
        "pss_total_mb": 70.4,
        "pss_soft_mb": 57.1,
        "pss_hard_mb": 13.3,
        "halt_ms": {"p50": 1.17, "p99": 15.6, "max": 19.3},
        "halt_soft_ms": {"p50": 0.91, "p99": 15.1, "max": 18.9},
        "halt_loop_ms": {"p50": 0.21, "p99": 1.38, "max": 1.61},
        "halt_card_ms": {"p50": 1.31, "p99": 15.9, "max": 19.4},
        "loopback_ms": {"p50": 0.27, "p99": 2.73, "max": 3.13},
        "halt_samples": [
            {"ms": ms, "soft_ms": soft, "loop_ms": round(ms - soft, 3), "card_ms": None}
            for ms, soft in [
                (0.83, 0.61),
                (0.94, 0.71),
                (1.12, 0.88),
                (19.3, 18.9),
                (1.23, 1.01),
                (8.7, 8.2),
                (1.04, 0.8),
                (6.6, 6.3),
                (0.97, 0.74),
                (1.06, 0.82),
            ]
        ],
        "halts": 10,
        "halts_missing": 0,
        "command_delay_ms": {"p50": 0.72, "p99": 12.1, "max": 30.7},
        "load_command_delay_ms": {"p50": 0.96, "p99": 21.7, "max": 60.4},
        "ingest_msgs_per_s": 200,
        "ingest_steps": [
            _step(200, 1000, 1000, 199.6, 350.1, 50, True),
            _step(2000, 10000, 8000, 1297.3, None, None, False),
        ],
        "startup_s": 1.38,
        "startup_runs_s": [1.21, 1.38, 1.44],
        "startup_parts_s": {
            "imports_s": 0.561,
            "soft_start_s": 0.004,
            "loop_init_s": 0.803,
            "first_tick_s": 0.007,
        },
        "phase_health": {
            "loaded": _health({"hard": 18.2, "soft": 26.3, "bench": 6.1, "card": 31.7}, 160),
            "load": _health({"hard": 16.4, "soft": 25.2, "card": 29.1, "hog": 78.8}, 80),
        },
        "card": {"watchdog_trips": 3, "late_steps": 654, "max_step_gap_ms": 19.7, "steps": 498765},
        "command_ack_loopback_ms": {"p50": 2.31, "p99": 9.41, "max": 15.2},
        "command_ack_netns_ms": {"p50": 2.52, "p99": 9.02, "max": 30.1},
        "command_ack_runs": [
            {"hosts": h, "count": 401, "p50": p50, "p99": p99, "max": 20.0, "unanswered": 0}
            for h, p50, p99 in [
                ("loopback", 2.31, 9.41),
                ("netns", 2.52, 9.02),
                ("loopback", 2.41, 11.3),
                ("netns", 2.47, 13.6),
            ]
        ],
    }
    r["targets"] = check_targets(r)
    return r


def _floor(p99: float, overruns: int, steal_ms: int) -> dict[str, Any]:
    """One run of the bare floor (sim.bench_live._floor_summary)."""
    return {
        "p50": 40.3,
        "p99": p99,
        "max": 3000.0,
        "overruns": overruns,
        "ticks": 30000,
        "policy": "SCHED_FIFO 50",
        "steal_ms": steal_ms,
    }


def _step(rate, sent, acked, per_s, jitter, overruns, held) -> dict[str, Any]:
    """One ingest step (sim.bench_live._ingest)."""
    return {
        "rate": rate,
        "sent": sent,
        "acked": acked,
        "acked_per_s": per_s,
        "jitter_p99_us": jitter,
        "overruns": overruns,
        "held": held,
    }


def _health(cpu: dict[str, float], steal_ms: int) -> dict[str, Any]:
    """One daemon phase's health (sim.bench_live._HEALTH)."""
    return {
        "cpu_percent": cpu,
        "steal_ms": steal_ms,
        "uptime_s": 30.0,
        "ticks_processed": 30000,
        "sends_dropped": 0,
        "faults": 0,
        "soft_timeouts": 0,
        "status_retries": 0,
        "card_watchdog_trips": 0,
        "card_late_steps": 12,
    }


def _analysis(r: dict[str, Any]) -> str:
    """The analysis section of the BENCHMARKS.md written from ``r``, on one line per
    paragraph (the wrapping does not matter to the figures)."""
    text = format_markdown(r, "racbot-sim bench --markdown BENCHMARKS.md")
    assert text.count(SECTION) == 1
    section = text.split(SECTION, 1)[1]
    return re.sub(r"\n  ", " ", section)


def _paragraph(section: str, target: str) -> str | None:
    """The paragraph of ``target`` in the section, or None."""
    for line in section.splitlines():
        if line.startswith(f"- **`{target}`**"):
            return line
    return None


def _set(r: dict[str, Any], path: tuple[str | int, ...], value: object) -> None:
    node: Any = r
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value


def _changed(path: tuple[str | int, ...], value: object) -> str:
    r = _results()
    _set(r, path, value)
    r["targets"] = check_targets(r)
    return _analysis(r)


def test_the_figures_are_the_runs():
    section = _analysis(_results())
    for phrase in (
        "[391 us vs 250 us]",  # hard_tick_p99
        "its p50 is 104 us",
        "a p99 of 123 us warm (`step_us`) and 189 us right after a sleep",
        "the tick's p99 was 247 us (`load_hard_tick_us`)",
        "missed 27 ticks of 30,000 before the daemon's phases and 211 of 30,000 after",
        "with a p99 of 203 and 288 us (`floor_runs`)",
        "the machine slowed during this run (the floor's p99 rose by 41 %)",
        "stole 70-530 ms of CPU time per 30 s phase",
        "preemption model `none`",
        "28.9 % of a core at 2 kHz",
        "later than two of its periods 654 times in 498,765 steps, its longest gap 19.7 ms",
        "[15.6 ms vs 5.46 ms]",  # halt_p99
        "the loopback floor's p99 is 2.73 ms",
        "the soft side: p50 0.91 ms, p99 15.1 ms",
        "then the control loop: p50 0.21 ms, p99 1.38 ms",
        "The p99 is the soft side's.",
        "3 of the 10 Halts took longer than 5.46 ms (19.3, 8.7, 6.6 ms; `halt_samples`)",
        "more than half of it in 3 of them: stalls of the soft process",
        "`command_delay_ms` p99 12.1 ms",
        "`load_command_delay_ms` p99 21.7 ms",
        "At 2,000 commands a second it acked 1,297 of them a second",
        "[14.2 % vs 8 %]",  # hard_cpu_percent
        "142 us of CPU per 1,000 us period; 8 % needs the whole period's work under 80 us",
        "58.7 us p50 warm in process (`step_us`), 97.3 us right after a sleep",
        "it took 19.4 % (`hard_cpu_loaded_percent`)",
        "[8.76x vs 20x]",  # sim_speed_x
        "114 us of wall time per simulated tick",
        "`HardCore.tick` takes 58.7 us p50 (`step_us`) and `SoftCore.on_tick` 7.21 us",
        "The hard tick is most of it.",
    ):
        assert phrase in section, phrase


@pytest.mark.parametrize(
    ("path", "value", "before", "after"),
    [
        (("hard_tick_us", "p99"), 433.0, "[391 us vs 250 us]", "[433 us vs 250 us]"),
        (("hard_tick_us", "p50"), 117.0, "its p50 is 104 us", "its p50 is 117 us"),
        (("load_hard_tick_us", "p99"), 233.0, "was 247 us", "was 233 us"),
        (("floor_runs", "alone", "before", "overruns"), 33, "missed 27 ticks", "missed 33 ticks"),
        (("floor_runs", "alone", "after", "steal_ms"), 610, "70-530 ms", "70-610 ms"),
        (("phase_s",), 8.0, "per 30 s phase", "per 8 s phase"),
        (("machine", "cores"), 4, "2 cores", "4 cores"),
        (("machine", "preempt"), "full", "model `none`", "model `full`"),
        (("card_cpu_percent",), 33.3, "28.9 % of a core", "33.3 % of a core"),
        (("card", "late_steps"), 702, "periods 654 times", "periods 702 times"),
        (("loopback_ms", "p99"), 2.91, "[15.6 ms vs 5.46 ms]", "[15.6 ms vs 5.82 ms]"),
        (("halt_ms", "p50"), 1.29, "p50 is 1.17 ms", "p50 is 1.29 ms"),
        (("halt_soft_ms", "p50"), 0.83, "p50 0.91 ms", "p50 0.83 ms"),
        (("halt_loop_ms", "p99"), 1.47, "p99 1.38 ms", "p99 1.47 ms"),
        (("halt_samples", 3, "ms"), 17.7, "(19.3, 8.7, 6.6 ms", "(17.7, 8.7, 6.6 ms"),
        (("load_command_delay_ms", "p99"), 24.9, "p99 21.7 ms", "p99 24.9 ms"),
        (("ingest_steps", 1, "acked_per_s"), 1412.0, "acked 1,297", "acked 1,412"),
        (("hard_cpu_percent",), 16.4, "[14.2 % vs 8 %]", "[16.4 % vs 8 %]"),
        (("step_us", "p50"), 63.1, "58.7 us p50", "63.1 us p50"),
        (("tick_after_sleep_us", "p50"), 91.6, "97.3 us right", "91.6 us right"),
        (("hard_cpu_loaded_percent",), 21.2, "took 19.4 %", "took 21.2 %"),
        (("sim_speed_x",), 7.93, "[8.76x vs 20x]", "[7.93x vs 20x]"),
        (("soft_tick_us", "p50"), 6.05, "7.21 us", "6.05 us"),
    ],
)
def test_a_changed_figure_changes_the_text(path, value, before, after):
    assert before in _analysis(_results())
    section = _changed(path, value)
    assert after in section
    assert before not in section


def test_only_missed_targets_get_a_paragraph():
    r = _results()
    missed = {name for name, t in r["targets"].items() if not t["met"]}
    assert missed == {"hard_tick_p99", "halt_p99", "hard_cpu_percent", "sim_speed_x"}
    section = _analysis(r)
    for name in r["targets"]:
        assert (_paragraph(section, name) is not None) == (name in missed), name
    met_line = next(line for line in section.splitlines() if line.startswith("- Met in this run"))
    for name in set(r["targets"]) - missed:
        assert f"`{name}`" in met_line
    # The Halt within 2 x the loopback p99: met, no paragraph; a start over 1.5 s: missed.
    r["loopback_ms"]["p99"] = 10.0
    r["startup_s"] = 1.91
    r["targets"] = check_targets(r)
    section = _analysis(r)
    assert _paragraph(section, "halt_p99") is None
    assert "stalls of the soft process" not in section
    startup = _paragraph(section, "startup_s")
    assert startup is not None
    assert "[1.91 s vs 1.5 s]" in startup
    assert "the median of 3 starts (1.21-1.44 s" in startup
    assert "the control loop's own start (imports, mlockall) 0.803 s" in startup


def test_every_target_missed_has_its_paragraph():
    r = _results()
    for t in r["targets"].values():
        t["met"] = False
    r["targets"]["unknown_target"] = {"value": 3.0, "limit": 2.0, "rule": "x <= 2", "met": False}
    section = _analysis(r)
    for name in r["targets"]:
        assert _paragraph(section, name) is not None, name
    assert "Met in this run" not in section
    assert "[302 us vs 431 us]" in _paragraph(section, "jitter_p99")
    assert "soft 26.3 %, bench 6.1 %, card 31.7 % of a core" in section
    assert "missed 41 and 97 ticks" in _paragraph(section, "load_overruns")
    assert "hog 78.8 %" in _paragraph(section, "load_overruns")
    assert "soft side's PSS is 57.1 MiB, the control loop's 13.3 MiB" in section
    ack = _paragraph(section, "command_ack_netns_p99")
    assert "in 2 alternating rounds each" in ack
    assert "9.41-11.3 ms on loopback, 9.02-13.6 ms across" in ack
    assert "the p50 is 2.52 ms against 2.31 ms on loopback" in ack


def test_run_dependent_claims_follow_the_run():
    r = _results()
    r["floor_runs"]["alone"]["after"]["p99"] = 210.0  # the floor held between its runs
    r["load_hard_tick_us"]["p99"] = 420.0  # slower beside the hog than alone
    r["halt_samples"] = [
        {"ms": ms, "soft_ms": 0.2, "loop_ms": ms - 0.2, "card_ms": None} for ms in (1.1, 9.3)
    ]
    r["halt_loop_ms"]["p99"] = 20.0
    section = _analysis(r)
    assert "the machine slowed" not in section
    assert "the machine held its pace through this run (the floor's p99 rose by 3 %)" in section
    assert "follows the machine" not in _paragraph(section, "hard_tick_p99")
    halt = _paragraph(section, "halt_p99")
    assert "The p99 is the control loop's." in halt
    assert "stalls of the soft process" not in halt
    assert "1 of the 2 Halts took longer than 5.46 ms (9.3 ms" in halt
    r["floor_runs"]["alone"]["after"]["p99"] = 150.0
    assert "the machine was slower at the start of this run" in _analysis(r)
    r["phase_health"]["loaded"]["steal_ms"] = r["phase_health"]["load"]["steal_ms"] = 0
    for pair in r["floor_runs"].values():
        for floor in pair.values():
            floor["steal_ms"] = 0
    section = _analysis(r)
    assert "The hypervisor stole no CPU time in any phase" in section
    assert "A VM" not in section


def test_smoke_and_partial_results_format():
    r = _results()
    # --smoke: no namespaces, loopback rounds only; the recording's figures may be absent.
    for key in ("command_ack_netns_ms", "floor_runs", "phase_health", "card", "step_us"):
        del r[key]
    r["network_skipped"] = "not asked for (--smoke)"
    r["command_ack_runs"] = [run for run in r["command_ack_runs"] if run["hosts"] == "loopback"]
    for key in ("halt_soft_ms", "halt_loop_ms", "command_delay_ms", "startup_parts_s"):
        r[key] = None
    r["halt_samples"] = [{"ms": None, "soft_ms": None, "loop_ms": None, "card_ms": None}]
    r["machine"]["preempt"] = "unknown"
    r["hard_tick_us"] = {"p50": float("nan"), "p99": 390.0, "max": float("nan")}
    r["targets"] = check_targets(r)
    section = _analysis(r)
    assert "None" not in section and "nan" not in section
    assert "`hard_tick_us` is the control loop's own work from wake-up to record sent." in section
    assert "floor_runs" not in _paragraph(section, "hard_tick_p99")
    assert "preemption model" not in section
    assert "`step_us`" not in section
    # Results with no figure at all, and targets without their figures, still format.
    assert "No target was checked in this run" in _analysis({})
    partial = {"targets": {"halt_p99": {"met": False}, "startup_s": {"met": False}}}
    section = _analysis(partial)
    assert _paragraph(section, "halt_p99") is not None
    assert "None" not in section


def test_no_figure_of_a_past_run_remains():
    r = _results()
    r["machine"]["cores"] = 4
    assert "2-core" not in format_markdown(r, "racbot-sim bench --markdown BENCHMARKS.md")
    section = _analysis(_results())
    for gone in (
        "2026-12-17 19:30",
        "Figures in brackets: the",
        "[376 us vs 250 us]",
        "24 ticks of 30 000",
        "60-580 ms",
        "~110 Python calls",
        "no single hot spot",
        "pre-split",
        "10-12x",
        "~20 %",
        "~60 %",
        "~70 us",
    ):
        assert gone not in section, gone


def _numbers(text: str) -> list[str]:
    """The figures written in ``text``, in order (not the digits of names such as ``p99``)."""
    return re.findall(r"(?<![\w.`-])\d[\d,]*(?:\.\d+)?", text)


def _scaled(node: Any, factor: float) -> Any:
    if isinstance(node, dict):
        return {k: _scaled(v, factor) for k, v in node.items()}
    if isinstance(node, list):
        return [_scaled(v, factor) for v in node]
    if isinstance(node, int | float) and not isinstance(node, bool):
        return node * factor
    return node


def test_every_figure_moves_with_the_results():
    # Scale every figure of the results: a number that stays is not read from them. Left:
    # counts of samples (10 Halts, 3 of them slow, 2 rounds), ratios (the floor's change),
    # and the rates the bench runs at (1 kHz loop and lock-step, 2 kHz card, 50 Hz brain,
    # a 1,000 us period).
    r = _results()
    for t in r["targets"].values():
        t["met"] = False
    scaled = _scaled(r, 1.37)
    figures, moved = _numbers(_analysis(r)), _numbers(_analysis(scaled))
    assert len(figures) == len(moved) > 80
    stayed = {a for a, b in zip(figures, moved, strict=True) if a == b}
    assert stayed <= {"1", "2", "3", "10", "41", "50", "1,000"}, stayed


def test_a_figure_keeps_its_unit_on_its_line():
    r = _results()
    for t in r["targets"].values():
        t["met"] = False
    text = format_markdown(r, "racbot-sim bench --markdown BENCHMARKS.md").split(SECTION, 1)[1]
    lines = text.splitlines()
    assert all(len(line) <= 92 for line in lines)
    assert not [line for line in lines if re.match(r"\s+(%|ms|us|s|MiB|kHz|Hz|ticks)\b", line)]
