"""Readable text for racbotctl: the ``status`` table and the ``watch`` block.

Pure functions from protocol messages to lines of text (no I/O, no terminal control), so the
layout is testable and both commands show the same rows the same way. Units are spelled out
in every row; positions in metres, their standard deviations in millimetres (what a field
operator compares with the ball), angles in radians with degrees beside them.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import protocol

__all__ = [
    "LABEL_WIDTH",
    "counter_grid",
    "pose_std",
    "status_lines",
    "telemetry_lines",
]

LABEL_WIDTH = 13
"""Width of the label column of every table."""


def _row(label: str, text: str) -> str:
    return f"{label:<{LABEL_WIDTH}} {text}"


def _angle(rad: float) -> str:
    return f"{rad:+.4f} rad ({math.degrees(rad):+.1f} deg)"


def _pose(pose: protocol.Pose | protocol.TrackingError) -> str:
    return f"x {pose.x_m:+.4f} m   y {pose.y_m:+.4f} m   heading {_angle(pose.heading_rad)}"


def pose_std(covariance: list[float]) -> tuple[float, float, float]:
    """Standard deviations (x [m], y [m], heading [rad]) from the wire's covariance upper
    triangle (xx, xy, xh, yy, yh, hh); a negative variance (round-off) counts as 0."""
    xx, _xy, _xh, yy, _yh, hh = covariance
    return tuple(math.sqrt(max(v, 0.0)) for v in (xx, yy, hh))  # type: ignore[return-value]


def _links(links: Mapping[str, str] | None) -> str:
    if not links:
        return "none reported"
    return ", ".join(f"{name} {state}" for name, state in sorted(links.items()))


def _loop(loop: protocol.LoopStats | None) -> str:
    if loop is None:
        return "not running yet"
    return (
        f"{loop.rate_hz:.0f} Hz, {loop.ticks} ticks, {loop.overruns} overruns; start jitter "
        f"p50 {loop.jitter_p50_us:.0f} us, p99 {loop.jitter_p99_us:.0f} us, "
        f"max {loop.jitter_max_us:.0f} us"
    )


def _faults(faults: Iterable[str]) -> list[str]:
    faults = list(faults)
    if not faults:
        return [_row("faults", "none")]
    return [_row("faults" if i == 0 else "", fault) for i, fault in enumerate(faults)]


def _estimator(telemetry: protocol.Telemetry) -> str:
    text = telemetry.estimator or "unknown"
    if telemetry.vision_age_s is not None:
        text += f", newest camera frame {telemetry.vision_age_s:.2f} s old"
    return text


def _motion_rows(telemetry: protocol.Telemetry) -> list[str]:
    """The rows only Telemetry carries: uncertainty, velocities, reference, PWM, m and I."""
    sx, sy, sh = pose_std(telemetry.covariance)
    reference = telemetry.reference
    error = telemetry.tracking_error
    return [
        _row(
            "pose std",
            f"x {sx * 1e3:.1f} mm   y {sy * 1e3:.1f} mm   heading {sh:.4f} rad "
            f"({math.degrees(sh):.2f} deg)",
        ),
        _row("velocity", f"v {telemetry.v_mps:+.3f} m/s   w {telemetry.w_radps:+.3f} rad/s"),
        _row("reference", _pose(reference) if reference is not None else "none (not tracking)"),
        _row("track error", _pose(error) + " (robot frame)" if error is not None else "none"),
        _row("pwm", f"left {telemetry.pwm[0]:+d}   right {telemetry.pwm[1]:+d}"),
        _row(
            "adaptive",
            f"m {telemetry.mass_kg:.3f} kg   I {telemetry.inertia_kgm2:.5f} kg m^2",
        ),
    ]


def counter_grid(counters: Mapping[str, int], width: int = 100) -> list[str]:
    """Counters as ``name value`` cells, sorted by name, in as many columns as fit."""
    if not counters:
        return [_row("counters", "none")]
    cells = [f"{name} {value}" for name, value in sorted(counters.items())]
    cell_width = max(len(cell) for cell in cells) + 3
    columns = max(1, (width - LABEL_WIDTH - 1) // cell_width)
    rows = math.ceil(len(cells) / columns)
    lines = []
    for r in range(rows):
        # Column-major, like ls: read down, then across.
        line = "".join(
            f"{cells[r + c * rows]:<{cell_width}}"
            for c in range(columns)
            if r + c * rows < len(cells)
        )
        lines.append(_row("counters" if r == 0 else "", line.rstrip()))
    return lines


def status_lines(
    status: protocol.Status,
    telemetry: protocol.Telemetry | None,
    socket_path: str,
    width: int = 100,
) -> list[str]:
    """The ``racbotctl status`` table: Status, completed by the latest Telemetry if any."""
    lines = [
        f"racbotd {status.daemon_version} on {socket_path}, up {status.uptime_s:.1f} s",
        _row("mode", status.mode),
    ]
    localised = "yes" if status.localised else "no"
    if telemetry is not None:
        localised += f" (estimator {_estimator(telemetry)})"
    lines.append(_row("localised", localised))
    if status.pose is None:
        pose = "none (not localised)"
    else:
        pose = _pose(status.pose) + ("" if status.localised else " (not localised: unusable)")
    lines.append(_row("pose", pose))
    if telemetry is not None:
        lines += _motion_rows(telemetry)
    else:
        lines.append(
            _row("telemetry", "none within the wait: no covariance, velocities, PWM, m or I")
        )
    lines.append(_row("links", _links(status.links)))
    lines.append(_row("loop", _loop(status.loop)))
    lines += _faults(status.faults)
    lines += counter_grid(status.counters, width)
    return lines


def telemetry_lines(telemetry: protocol.Telemetry, socket_path: str) -> list[str]:
    """One ``racbotctl watch`` block: every field of a Telemetry, one row per quantity."""
    return [
        f"racbotd telemetry on {socket_path}: seq {telemetry.seq}, "
        f"daemon clock {telemetry.stamp_s:.3f} s",
        _row("mode", telemetry.mode),
        _row(
            "localised",
            f"{'yes' if telemetry.localised else 'no'} (estimator {_estimator(telemetry)})",
        ),
        _row("pose", _pose(telemetry.pose)),
        *_motion_rows(telemetry),
        _row("links", _links(telemetry.links)),
        _row("loop", _loop(telemetry.loop)),
        *_faults(telemetry.faults),
    ]
