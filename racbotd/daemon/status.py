"""What the daemon reports about itself: Status, its counters, the loop statistics, the
systemd STATUS= line (PROTOCOL.md §4, RELIABILITY.md for the counters).

Assembly only: everything is read from the :class:`~racbotd.daemon.service.Daemon` and
the time is an argument; nothing here does I/O. :class:`LoopReport` keeps the wire's
``LoopStats`` of the control loop's statistics window, recomputed at most every
:data:`LOOP_STATS_MAX_AGE_S` (a snapshot sorts the window) unless a Status asks.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import TYPE_CHECKING

import protocol
from racbotd import __version__
from racbotd.daemon.links import ClientLink, LinkStats
from racbotd.daemon.timer import LoopSnapshot, LoopStatistics

if TYPE_CHECKING:
    from racbotd.daemon.service import Daemon

__all__ = [
    "LOOP_STATS_MAX_AGE_S",
    "LoopReport",
    "build_status",
    "link_states",
    "reliability_counters",
    "status_line",
]

LOOP_STATS_MAX_AGE_S = 0.5
"""Loop statistics are recomputed at most this often [s] (a snapshot sorts the window)."""


class LoopReport:
    """The control loop's statistics as the wire's LoopStats, cached (module docstring)."""

    def __init__(self, stats: LoopStatistics) -> None:
        self.stats = stats
        self.snapshot: LoopSnapshot | None = None
        """The snapshot behind the last LoopStats (tick percentiles for Status)."""
        self._cache: tuple[float, protocol.LoopStats] | None = None

    def loop_stats(self, now: float, fresh: bool = False) -> protocol.LoopStats | None:
        """None before the loop's first tick; at most LOOP_STATS_MAX_AGE_S old unless
        ``fresh``."""
        if not len(self.stats):
            return None
        cached = self._cache
        if not fresh and cached is not None and now - cached[0] < LOOP_STATS_MAX_AGE_S:
            return cached[1]
        snap = self.stats.snapshot()  # percentiles over the window
        self.snapshot = snap

        def f(value: float) -> float:
            return value if value == value and value >= 0.0 else 0.0

        stats = protocol.LoopStats(
            rate_hz=f(snap.rate_hz),
            ticks=snap.ticks,
            overruns=snap.overruns,
            jitter_p50_us=f(snap.jitter_p50_us),
            jitter_p99_us=f(snap.jitter_p99_us),
            jitter_max_us=f(snap.jitter_max_us),
        )
        self._cache = (now, stats)
        return stats


def link_states(
    links: Iterable[ClientLink | None], control_up: bool
) -> dict[str, protocol.LinkState]:
    """State of every link, the control socket's "up" while a client is connected."""
    states: dict[str, protocol.LinkState] = {}
    for link in links:
        if link is not None:
            states[link.name] = link.state
    states["control"] = "up" if control_up else "down"
    return states


def build_status(daemon: Daemon, seq: int, in_reply_to: int, now: float) -> protocol.Status:
    """The Status answering a StatusRequest (one snapshot of the loop's window)."""
    core = daemon.core
    counters = {k: v for k, v in vars(core.counters).items() if isinstance(v, int)}
    loop = daemon.loop_stats(fresh=True)
    counters["loop_overruns"] = daemon.stats.overruns
    snap = daemon.loop_report.snapshot
    if snap is not None:
        for name in ("tick_p50_us", "tick_p99_us", "tick_max_us"):
            value = getattr(snap, name)
            if math.isfinite(value):
                counters[name] = round(value)
    est = core.estimator.status()
    if est.last_vision_age_s < 1e9:
        counters["vision_age_ms"] = round(est.last_vision_age_s * 1000.0)
    if daemon.halt_latency_us is not None:
        counters["halt_latency_us_last"] = daemon.halt_latency_us
    counters["vision_frames_accepted"] = est.frames_accepted
    counters["vision_frames_rejected"] = est.frames_rejected_outlier
    links = [link for link in (daemon.brain, daemon.vision) if link is not None]
    for link in links:
        counters[f"{link.name}_connects"] = link.stats.connects
    counters.update(reliability_counters(daemon))
    brain_auth = daemon.brain.stats.auth_failures if daemon.brain is not None else 0
    vision_auth = daemon.vision.stats.auth_failures if daemon.vision is not None else 0
    control_auth = daemon.control.auth_failures
    counters["brain_auth_failures"] = brain_auth
    counters["vision_auth_failures"] = vision_auth
    counters["control_auth_failures"] = control_auth
    counters["auth_failures"] = brain_auth + vision_auth + control_auth
    if daemon.loop is not None:
        counters["loop_records_in"] = daemon.loop.records_in
        counters["loop_sends_dropped"] = daemon.loop.sends_dropped
    recording = daemon.recording
    if recording is not None:
        for name, value in vars(recording.stats).items():
            counters[f"recorder_{name}"] = value
    return protocol.Status(
        seq=seq,
        in_reply_to=in_reply_to,
        daemon_version=__version__,
        uptime_s=max(now - daemon.started_s, 0.0),
        mode=core.mode,
        localised=est.localised,
        pose=core.pose_message(),
        links=daemon.link_states(),
        loop=loop,
        faults=core.faults + ([] if est.localised else [est.reason]),
        counters=counters,
        recording=recording.current_path if recording is not None else None,
    )


def reliability_counters(daemon: Daemon) -> dict[str, int]:
    """Limits and rejected input, every link together (RELIABILITY.md)."""
    core = daemon.core
    streams: list[LinkStats] = [daemon.control.stats] + [
        link.stats for link in (daemon.brain, daemon.vision) if link is not None
    ]
    est = core.estimator.status()
    return {
        "frames_rejected": sum(s.decode_errors for s in streams),
        "frames_too_large": sum(s.frames_too_large for s in streams),
        "frame_timeouts": sum(s.frame_timeouts for s in streams),
        "rate_limited": daemon.rate_limited,
        "control_connects": daemon.control.stats.connects,
        "control_refused": daemon.control.refused,
        "encoder_glitches": core.encoder_glitches,
        "vision_frames_dropped": est.frames_dropped_too_old
        + est.frames_dropped_future
        + est.frames_dropped_not_finite,
        "vision_clock_rejected": core.vision_clock.samples_rejected,
    }


def status_line(daemon: Daemon) -> str:
    """The systemd STATUS= line: mode, loop timing, links, estimator."""
    core = daemon.core
    links = " ".join(f"{k}={v}" for k, v in daemon.link_states().items())
    loop = daemon.loop_stats()
    timing = (
        f"loop {loop.rate_hz:.0f} Hz p99 {loop.jitter_p99_us:.0f} us, {loop.overruns} overruns"
        if loop is not None
        else "loop starting"
    )
    est = core.estimator.status().mode
    return f"{core.mode}; {timing}; {links}; estimator {est}"
