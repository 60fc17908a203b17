"""setpoint (paper Fig. 6 and the K_y discussion): setPoint to (0, 0, heading 0).

From several start poses the brain sends ``SetPoint(x=0, y=0, heading=0)`` at t = 0.1 s; the
daemon's planner holds the point target, the control step's point-stabilisation law drives
the robot there on the EKF estimate (default camera: 3 mm, 1.5 deg, 80 ms late, 60 Hz). Each
start is run twice: free, and with the paper's power cable: a constant 0.5 N tension towards
an anchor 1.5 m behind the goal (along -x, i.e. behind the robot once it faces heading 0),
attached 8 cm behind the axle. All errors are of the true pose.
"""

from __future__ import annotations

import math

import numpy as np

import protocol
from racbotd.control import Pose
from sim.disturbances import CableForce
from sim.scenarios_lib._runner import CameraSettings, run_lockstep
from sim.scenarios_lib.types import (
    Goal,
    Line,
    MetricSpec,
    Panel,
    PlotSpec,
    ScenarioResult,
    settle_time_s,
)

NAME = "setpoint"
STARTS = (Pose(-0.6, 0.3, 0.0), Pose(0.5, -0.4, 2.0), Pose(-0.3, -0.5, -1.0))
"""Start poses [m, m, rad]: behind and to the side, ahead facing away, below facing away."""
DURATION_S = 9.0
"""Per start and cable setting: 3 starts x 2 x 9 s = 54 s of simulated time."""
COMMAND_S = 0.1
CABLE_TENSION_N = 0.5
CABLE_ANCHOR_M = (-1.5, 0.0)
FINAL_WINDOW_S = 0.5
"""Final errors use the true position averaged over the last 0.5 s (the rest dither)."""
SETTLE_RADIUS_M = 0.02

METRICS = (
    MetricSpec(
        "final_error_m",
        "m",
        "Worst over the start poses (no cable) of the distance of the true position, averaged "
        "over the last 0.5 s of the 9 s run, from the goal (0, 0).",
        Goal("<", 0.01),
        "not reported without the cable",
    ),
    MetricSpec(
        "final_error_cable_m",
        "m",
        "As final_error_m, with the cable pulling 0.5 N backwards. A constant force leaves a "
        "velocity error F / (m k_v) that the polar law balances at rho = F / (m k_v gamma), "
        "about 1 cm; the adaptive bias force (control.adaptive.rate_bias_force) learns the "
        "pull only slowly from so small an error, so the robot stays near that distance.",
        Goal("<", 0.012),
        "1-2 cm (y) with the cable",
    ),
    MetricSpec(
        "final_y_error_cable_m",
        "m",
        "Worst over the starts, with the cable, of |y| of that final position: the axis the "
        "paper reports.",
        Goal("<", 0.008),
        "1-2 cm",
    ),
    MetricSpec(
        "final_heading_error_rad",
        "rad",
        "Worst over the starts (no cable) of the wrapped true heading error at the end (goal "
        "heading 0).",
        Goal("<", 0.06),
    ),
    MetricSpec(
        "final_heading_error_cable_rad",
        "rad",
        "As final_heading_error_rad, with the cable: the robot stalls outside the arrive "
        "radius, so the polar law never hands over to the final rotation (no goal: a finding).",
        None,
    ),
    MetricSpec(
        "settle_time_s",
        "s",
        "Worst over the starts (no cable) of the time after the command from which the true "
        "distance to the goal stays below 2 cm until the end of the run.",
        Goal("<", 6.0),
        "not reported",
    ),
)


def _setpoint_script() -> list[tuple[float, protocol.Command]]:
    msg = protocol.SetPoint(seq=0, stamp_s=COMMAND_S, x_m=0.0, y_m=0.0, heading_rad=0.0)
    return [(COMMAND_S, msg)]


def run(seed: int) -> ScenarioResult:
    """All starts, free and with the cable; the seed drives the camera noise and counters."""
    metrics: dict[str, float | bool] = {}
    series: dict[str, np.ndarray] = {}
    finals: dict[bool, list[float]] = {False: [], True: []}
    finals_y: list[float] = []
    headings: dict[bool, list[float]] = {False: [], True: []}
    settles: list[float] = []
    lines_free: list[Line] = []
    lines_cable: list[Line] = []
    lines_dist: list[Line] = []
    # Overview: the first start, free (no cable), the nominal case of Fig. 6.
    overview = None
    for i, start in enumerate(STARTS):
        for cable in (False, True):
            schedule = [CableForce(0.0, 1e6, *CABLE_ANCHOR_M, CABLE_TENSION_N)] if cable else []
            tr = run_lockstep(
                DURATION_S,
                seed * 100 + i * 2 + cable,
                script=_setpoint_script(),
                start=start,
                schedule=schedule,
                camera=CameraSettings(),
            )
            if overview is None and not cable:
                overview = tr.overview(
                    f"setPoint (0, 0, 0) from ({start.x_m:+.1f}, {start.y_m:+.1f}, "
                    f"{start.h_rad:+.1f}), no cable"
                )
            tail = tr.t_s > DURATION_S - FINAL_WINDOW_S
            xf, yf = float(tr.x_m[tail].mean()), float(tr.y_m[tail].mean())
            finals[cable].append(math.hypot(xf, yf))
            headings[cable].append(abs(math.remainder(float(tr.h_rad[-1]), math.tau)))
            dist = np.hypot(tr.x_m, tr.y_m)
            if cable:
                finals_y.append(abs(yf))
            else:
                settles.append(settle_time_s(tr.t_s, dist, SETTLE_RADIUS_M, COMMAND_S))
            tag = f"{i}{'c' if cable else ''}"
            series[f"x_{tag}"], series[f"y_{tag}"] = tr.x_m, tr.y_m
            series[f"d_{tag}"] = dist
            series["t_s"] = tr.t_s
            label = f"start ({start.x_m:+.1f}, {start.y_m:+.1f}, {start.h_rad:+.1f})"
            (lines_cable if cable else lines_free).append(
                Line(f"x_{tag}", f"y_{tag}", label + (" cable" if cable else ""))
            )
            lines_dist.append(
                Line("t_s", f"d_{tag}", label + (" cable" if cable else ""), "--" if cable else "-")
            )
    metrics["final_error_m"] = max(finals[False])
    metrics["final_error_cable_m"] = max(finals[True])
    metrics["final_y_error_cable_m"] = max(finals_y)
    metrics["final_heading_error_rad"] = max(headings[False])
    metrics["final_heading_error_cable_rad"] = max(headings[True])
    # A start that never settled makes the worst case NaN (never: reported as null).
    metrics["settle_time_s"] = math.nan if any(map(math.isnan, settles)) else max(settles)
    notes = []
    if metrics["final_heading_error_cable_rad"] > 0.06:
        notes.append(
            "with the cable the robot stalls outside arrive_radius_m, so the final rotation "
            f"never runs: heading error up to {metrics['final_heading_error_cable_rad']:.2f} rad"
        )
    plots = (
        PlotSpec(
            "paths",
            f"setPoint to (0, 0, 0) (Fig. 6), seed {seed}",
            (
                Panel("y [m]", tuple(lines_free), "x [m]", equal_aspect=True),
                Panel("y [m] (cable 0.5 N to (-1.5, 0))", tuple(lines_cable), "x [m]", True),
            ),
        ),
        PlotSpec(
            "distance",
            f"setPoint: true distance to the goal, seed {seed}",
            (Panel("distance [m]", tuple(lines_dist), log_y=True),),
        ),
    )
    return ScenarioResult(NAME, seed, metrics, series, plots, notes, overview=overview)
