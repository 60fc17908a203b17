"""The soak's checks and report: a pure function of what a run observed.

:func:`build_report` turns an :class:`Observations` (filled in by the run, or by a test that
plants a failure) into the JSON report: each check with its figures (``passed`` null = not
measurable in so short a run), ``passed`` and ``failed`` over them, and what is reported
beside them; :func:`format_report` is its human-readable summary.
"""

from __future__ import annotations

import math
import statistics
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import protocol
from racbotd.brain import RobotStats
from sim.soak.attacks import HostileTally
from sim.soak.control import DaemonState
from sim.soak.plan import RATE_HZ, STATS_PERIOD_S, Plan, warmup_s

__all__ = [
    "JITTER_FACTOR",
    "OVERRUN_SLACK",
    "RSS_DRIFT_LIMIT_MB",
    "TICK_P99_LIMIT_US",
    "Observations",
    "build_report",
    "format_report",
]

RSS_DRIFT_LIMIT_MB = 5.0
"""Drift limit [MiB] (the project's ``rss_mb`` figures are MiB)."""
JITTER_FACTOR = 1.5
"""Daemon jitter p99 <= this x floor p99 (the bench's rule)."""
OVERRUN_SLACK = 0.001
"""Missed-tick fraction <= the floor's + this (0.1 %)."""
TICK_P99_LIMIT_US = 250.0
"""Median window tick_p99 (the control loop's own tick, Status counters) <= this [us]."""
BRAIN_SUMMED = (
    "commands_sent",
    "acked",
    "status_replies",
    "unanswered",
    "pending",
    "unmatched_replies",
    "peer_errors",
    "protocol_errors",
    "connections",
    "resent",
    "faults_seen",
)
"""The brain summaries' counters, summed over the brain instances of a run."""


@dataclass
class Observations:
    """What one soak observed: its settings, the processes' exits, the samples, the counts."""

    duration_s: float
    seed: int
    fault_every_s: float
    plan: Plan
    rss_period_s: float
    duration_done_s: float = 0.0
    aborted: str | None = None
    """Why the run stopped early (None: it ran its course)."""
    exit_codes: dict[str, int] = field(default_factory=dict)
    unexpected_exits: list[dict[str, Any]] = field(default_factory=list)
    bind_retries: list[dict[str, Any]] = field(default_factory=list)
    rss: list[tuple[float, float]] = field(default_factory=list)
    rss_hard: list[tuple[float, float]] = field(default_factory=list)
    """VmRSS samples (soak time, MiB) of the daemon's soft process and of its control loop."""
    windows: list[dict[str, float]] = field(default_factory=list)
    """The daemon's statistics windows, one per poll (``t_s`` soak time)."""
    brain_written: Counter[str] = field(default_factory=Counter)
    """The stream's commands the brain sent, by type."""
    brain_summaries: list[dict[str, Any]] = field(default_factory=list)
    """Each stopped brain instance's ``BrainSummary.as_dict()``."""
    brain_instances: int = 0
    control: RobotStats = field(default_factory=RobotStats)
    control_by_type: Counter[str] = field(default_factory=Counter)
    control_pending: int = 0
    fault_log: list[dict[str, Any]] = field(default_factory=list)
    blackouts_scheduled: set[int] = field(default_factory=set)
    """Blackout windows (plan index) that some camera was given."""
    vision_stats: list[dict[str, Any]] = field(default_factory=list)
    """Each stopped camera's ``camera`` counters."""
    hostile: HostileTally = field(default_factory=HostileTally)
    daemon: DaemonState = field(default_factory=DaemonState)
    card_start: Any = None
    card_end: Any = None
    """The simulated card's information page at the soak's start and at the stack's stop."""

    @property
    def warmup_s(self) -> float:
        """The run's warm-up (:func:`sim.soak.plan.warmup_s`)."""
        return warmup_s(self.duration_s)


def build_report(
    seen: Observations, floors: dict[str, dict[str, float]], final: protocol.Status | None
) -> dict[str, Any]:
    """The report of a run: ``floors`` the timer floors (``before``, ``after``), ``final``
    the last Status (None: none came)."""
    checks: dict[str, dict[str, Any]] = {}
    clean = all(code == 0 for code in seen.exit_codes.values())
    checks["no_crash"] = {
        "passed": clean and not seen.unexpected_exits and not seen.aborted,
        "exit_codes": dict(seen.exit_codes),
        "unexpected_exits": seen.unexpected_exits,
        "bind_retries": seen.bind_retries,
        "aborted": seen.aborted,
    }
    rss = rss_figures(seen.rss, seen.warmup_s, seen.rss_period_s)
    rss_hard = rss_figures(seen.rss_hard, seen.warmup_s, seen.rss_period_s)
    drifts = [rss["drift_mb"], rss_hard["drift_mb"]]
    checks["rss_drift"] = {
        "passed": None if None in drifts else all(d < RSS_DRIFT_LIMIT_MB for d in drifts),
        "value": rss["drift_mb"],
        "hard_value": rss_hard["drift_mb"],
        "limit": RSS_DRIFT_LIMIT_MB,
        "rule": f"for the soft process and the control loop each: median of the last k "
        f"VmRSS samples - median of the first k after the warm-up < "
        f"{RSS_DRIFT_LIMIT_MB:g} MiB (k = a fifth, >= 3)",
    }
    loop, loop_check = loop_figures(seen.windows, seen.warmup_s, floors)
    checks["loop"] = loop_check
    brain = brain_figures(seen)
    control = control_figures(seen)
    answered_ok = {
        "brain": brain["unanswered"] == 0
        and brain["pending"] == 0
        and brain["answered"] == brain["sent"]
        and brain["written"] + brain["resent"] == brain["sent"],
        "control": control["unanswered"] == 0
        and control["pending"] == 0
        and control["answered"] == control["sent"],
    }
    checks["commands_answered"] = {
        "passed": all(answered_ok.values()) and brain["sent"] > 0 and control["sent"] > 0,
        "by_source": answered_ok,
        "rule": "per source: answered (Ack, Error, Status) == sent, none unanswered or "
        "pending; brain: sent == commands written by the stream + commands re-sent after a fault",
    }
    links = dict(final.links) if final is not None else {}
    checks["recovered"] = {
        "passed": final is not None
        and final.localised
        and final.mode != "fault"
        and links.get("brain") == "up"
        and links.get("vision") == "up",
        "mode": final.mode if final is not None else None,
        "localised": final.localised if final is not None else None,
        "links": links,
    }
    failed = [name for name, c in checks.items() if c["passed"] is False]
    by_kind = Counter(entry["kind"] for entry in seen.fault_log)
    blacked_out = sum(int(s.get("frames_blacked_out", 0)) for s in seen.vision_stats)
    state = seen.daemon
    return {
        "passed": not failed,
        "failed": failed,
        "minutes": seen.duration_s / 60.0,
        "duration_s": round(seen.duration_done_s, 2),
        "seed": seen.seed,
        "fault_every_s": seen.fault_every_s,
        "warmup_s": seen.warmup_s,
        "checks": checks,
        "rss": rss,
        "rss_hard": rss_hard,
        "loop": loop,
        "card": card_figures(seen.card_start, seen.card_end),
        "commands": {"brain": brain, "control": control},
        "faults": {
            "planned": len(seen.plan.faults),
            "done": len(seen.fault_log),
            "by_kind": dict(by_kind),
            "blackouts_planned": len(seen.plan.blackouts),
            "blackouts_scheduled": len(seen.blackouts_scheduled),
            "blackout_windows": [list(b) for b in seen.plan.blackouts],
            "vision_frames_blacked_out": blacked_out,
            "log": seen.fault_log,
        },
        "hostile": seen.hostile.as_dict(),
        "daemon": {
            "faults": final.counters.get("faults") if final is not None else None,
            "faults_in_telemetry": dict(state.daemon_faults),
            "telemetry": state.telemetry_count,
            "telemetry_in_fault_mode": state.fault_mode_telemetry,
            "telemetry_not_localised": state.not_localised_telemetry,
            "final_counters": dict(final.counters) if final is not None else None,
        },
    }


def card_figures(start: Any, end: Any) -> dict[str, Any]:
    """The simulated card over the soak (from the soak's start to the stack's stop):
    watchdog trips (each a control loop silent for fpga.watchdog_timeout_us: PWM cut),
    late steps, its longest step gap (the card's own stalls)."""
    if start is None or end is None:
        return {"watchdog_trips": None}
    return {
        "watchdog_trips": end.watchdog_trips - start.watchdog_trips,
        "late_steps": end.late_steps - start.late_steps,
        "max_step_gap_ms": round(end.max_step_gap_s * 1000.0, 2),
        "steps": end.steps - start.steps,
    }


def rss_figures(
    series: list[tuple[float, float]], warmup: float, period_s: float
) -> dict[str, Any]:
    """A VmRSS series' figures: drift = median of the last k samples after the warm-up -
    median of the first k (k = a fifth, at least 3), and the fitted slope beside it."""
    samples = [mb for t, mb in series if t >= warmup]
    n = len(samples)
    out: dict[str, Any] = {
        "period_s": period_s,
        "samples": len(series),
        "samples_after_warmup": n,
        "first_mb": round(series[0][1], 2) if series else None,
        "max_mb": round(max(mb for _, mb in series), 2) if series else None,
        "last_mb": round(series[-1][1], 2) if series else None,
        "baseline_mb": None,
        "end_mb": None,
        "drift_mb": None,
        "slope_mb_per_h": None,
    }
    if n >= 2:
        k = min(max(3, n // 5), n // 2)
        out["baseline_mb"] = round(statistics.median(samples[:k]), 3)
        out["end_mb"] = round(statistics.median(samples[-k:]), 3)
        out["drift_mb"] = round(out["end_mb"] - out["baseline_mb"], 3)
        times = [t for t, _ in series if t >= warmup]
        if times[-1] > times[0]:
            slope = statistics.linear_regression(times, samples).slope
            out["slope_mb_per_h"] = round(slope * 3600.0, 3)
    return out


def _target(value: float, limit: float, rule: str) -> dict[str, Any]:
    return {
        "value": round(value, 5),
        "limit": round(limit, 5),
        "rule": rule,
        "met": bool(value <= limit),
    }


def loop_figures(
    all_windows: list[dict[str, float]], warmup: float, floors: dict[str, dict[str, float]]
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The loop's figures and its check against the larger of the timer floors."""
    # A window counts once it lies wholly after the warm-up.
    windows = [w for w in all_windows if w["t_s"] - STATS_PERIOD_S >= warmup]
    floor_p99 = max((f["p99"] for f in floors.values()), default=math.nan)
    floor_fraction = max((f["overrun_fraction"] for f in floors.values()), default=math.nan)
    figures: dict[str, Any] = {
        "rate_hz": RATE_HZ,
        "window_s": STATS_PERIOD_S,
        "windows": len(windows),
        "floor": floors,
    }
    parts: dict[str, dict[str, Any]] = {}
    if windows:
        index = all_windows.index(windows[0])
        base = all_windows[index - 1] if index > 0 else windows[0]
        last = windows[-1]
        missed = last["overruns"] - base["overruns"]
        delivered = last["ticks"] - base["ticks"]
        fraction = missed / max(1.0, missed + delivered)
        jitter = [w["jitter_p99_us"] for w in windows]
        ticks = [w["tick_p99_us"] for w in windows if math.isfinite(w["tick_p99_us"])]
        p50s = [w["jitter_p50_us"] for w in windows]
        figures.update(
            {
                "jitter_p50_us_median": round(statistics.median(p50s), 1),
                "jitter_p99_us_median": round(statistics.median(jitter), 1),
                "jitter_p99_us_worst": round(max(jitter), 1),
                "jitter_max_us_worst": round(max(w["jitter_max_us"] for w in windows), 1),
                "tick_p99_us_median": round(statistics.median(ticks), 1) if ticks else None,
                "tick_p99_us_worst": round(max(ticks), 1) if ticks else None,
                "overruns": int(missed),
                "ticks": int(delivered),
                "overrun_fraction": round(fraction, 5),
                "overruns_total": int(all_windows[-1]["overruns"]),
                "window_jitter_p99_us": [round(v) for v in jitter],
                "window_tick_p99_us": [round(v) for v in ticks],
            }
        )
        parts["overruns"] = _target(
            fraction,
            floor_fraction + OVERRUN_SLACK,
            "missed-tick fraction after the warm-up <= the floor's (larger of before and "
            "after) + 0.1 %",
        )
        if ticks:
            parts["tick_p99"] = _target(
                statistics.median(ticks),
                TICK_P99_LIMIT_US,
                f"median window tick p99 of the control loop <= {TICK_P99_LIMIT_US:g} us",
            )
        # Reported beside the rule, not part of it (the bench's jitter target):
        figures["jitter_p99_vs_floor"] = _target(
            statistics.median(jitter),
            JITTER_FACTOR * floor_p99,
            "median window jitter p99 <= 1.5 x timer floor p99 (larger floor), 1 kHz "
            "(reported, not checked)",
        )
    passed = None if not parts or not floors else all(p["met"] for p in parts.values())
    return figures, {"passed": passed, "targets": parts}


def brain_figures(seen: Observations) -> dict[str, Any]:
    """The brain's counts: what the stream handed over, summed over the instances."""
    total: dict[str, Any] = {
        "written": sum(seen.brain_written.values()),
        "written_by_type": dict(seen.brain_written),
        "instances": seen.brain_instances,
        "summaries": len(seen.brain_summaries),
    }
    for key in BRAIN_SUMMED:
        total[key] = sum(int(s.get(key, 0)) for s in seen.brain_summaries)
    errors: Counter[str] = Counter()
    for s in seen.brain_summaries:
        errors.update(s.get("errors", {}))
    total["sent"] = total.pop("commands_sent")
    total["errors"] = dict(errors)
    total["answered"] = total["acked"] + sum(errors.values()) + total["status_replies"]
    if len(seen.brain_summaries) < seen.brain_instances:
        total["pending"] += 1  # a brain without summary: its counts are unknown
    return total


def control_figures(seen: Observations) -> dict[str, Any]:
    """The control source's counts (late replies: answers to nothing pending)."""
    stats = seen.control
    return {
        "sent": stats.commands_sent,
        "answered": stats.answered,
        "acked": stats.acked,
        "errors": dict(stats.errors),
        "status_replies": stats.status_replies,
        "unanswered": stats.unanswered,
        "late_replies": stats.unmatched_replies + stats.peer_errors,
        "by_type": dict(seen.control_by_type),
        "pending": seen.control_pending,
    }


def format_report(report: dict[str, Any]) -> str:
    """The human-readable summary of a soak report."""
    lines = []
    rss, loop, commands = report["rss"], report["loop"], report["commands"]
    lines.append(
        f"soak {report['duration_s']:.0f} s, seed {report['seed']}: "
        f"{'PASSED' if report['passed'] else 'FAILED ' + ', '.join(report['failed'])}"
    )
    for name, check in report["checks"].items():
        mark = {True: "ok", False: "FAIL", None: "n/a"}[check["passed"]]
        lines.append(f"  {name:18s} {mark}")
    lines.append(
        f"  rss: {rss['first_mb']} -> {rss['last_mb']} MiB (max {rss['max_mb']}); drift "
        f"{rss['drift_mb']} MiB (baseline {rss['baseline_mb']}, end {rss['end_mb']}), slope "
        f"{rss['slope_mb_per_h']} MiB/h, {rss['samples']} samples"
    )
    hard = report["rss_hard"]
    lines.append(
        f"  control loop rss: {hard['first_mb']} -> {hard['last_mb']} MiB (max "
        f"{hard['max_mb']}); drift {hard['drift_mb']} MiB"
    )
    for name, t in report["checks"]["loop"]["targets"].items():
        lines.append(
            f"  loop {name:10s} {t['value']:>10.4g} vs {t['limit']:<10.4g} {t['rule']}: "
            f"{'met' if t['met'] else 'MISSED'}"
        )
    floors = ", ".join(
        f"{when} p50 {f['p50']:.0f} p99 {f['p99']:.0f} us, {f['overruns']} overruns"
        for when, f in loop["floor"].items()
    )
    lines.append(f"  timer floor: {floors}")
    if "jitter_p99_us_worst" in loop:
        lines.append(
            f"  loop worst window: jitter p99 {loop['jitter_p99_us_worst']} us, max "
            f"{loop['jitter_max_us_worst']} us, tick p99 {loop['tick_p99_us_worst']} us; "
            f"{loop['overruns']} overruns in {loop['ticks']} ticks after the warm-up"
        )
    for source, c in commands.items():
        lines.append(
            f"  {source}: sent {c['sent']}, answered {c['answered']} (acked {c['acked']}, "
            f"errors {c['errors']}, status {c['status_replies']}), unanswered "
            f"{c['unanswered']}, pending {c['pending']}"
        )
    faults = report["faults"]
    lines.append(f"  faults: {faults['done']}/{faults['planned']} {faults['by_kind']}")
    card = report["card"]
    lines.append(
        f"  card: {card['watchdog_trips']} watchdog trips, {card.get('late_steps')} late steps "
        f"(longest gap {card.get('max_step_gap_ms')} ms); brain re-sent "
        f"{commands['brain'].get('resent')} commands after a fault"
    )
    hostile = report["hostile"]
    lines.append(
        f"  hostile: {hostile['connections']} connections, {hostile['errors_received']} "
        f"Errors back, {hostile['closed_by_daemon']} closed by the daemon"
    )
    daemon = report["daemon"]
    if daemon["faults"] or daemon["faults_in_telemetry"]:
        lines.append(
            f"  daemon faults: {daemon['faults']} (Status counter); Telemetry messages "
            f"carrying each: {daemon['faults_in_telemetry']}"
        )
    return "\n".join(lines)
