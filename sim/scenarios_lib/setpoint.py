"""setpoint (paper Fig. 6 and the K_y discussion): setPoint to (0, 0, heading 0).

From several start poses the brain sends ``SetPoint(x=0, y=0, heading=0)`` at t = 0.1 s; the
daemon's planner compiles a time-optimal approach along a smooth path (MOTION.md), the
control step tracks it and its point law finishes and holds the pose, on the EKF estimate
(default camera: 3 mm, 1.5 deg, 80 ms late, 60 Hz). All errors are of the true pose.

- Speed: from :data:`RANDOM_STARTS` random start poses (uniform in the disc of 1 m around
  the goal, uniform heading; drawn from the seed), the time until the true pose stays within
  1 cm and 0.05 rad of the goal, over the bang-bang reference time of the move
  (:func:`~racbotd.motion.approach.bang_bang_time_s` under the full control.kinematic
  limits: the longer of driving the distance and turning the heading change, each
  time-optimal on its own, a bound no robot beats).
- Precision and hold: three fixed starts, each run twice: free, and with the paper's power
  cable: a constant 0.5 N tension towards an anchor 1.5 m behind the goal (along -x, i.e.
  behind the robot once it faces heading 0), attached 8 cm behind the axle.
"""

from __future__ import annotations

import math

import numpy as np

import protocol
from racbotd.config import RacbotdConfig
from racbotd.control import Pose
from racbotd.motion.approach import bang_bang_time_s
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
RANDOM_STARTS = 16
"""Random starts per seed for time_to_pose_ratio (about 20 s of computing per seed)."""
POSE_RADIUS_M = 0.01
POSE_HEADING_RAD = 0.05
"""The pose counts as reached within 1 cm and 0.05 rad (time_to_pose_ratio)."""
RANDOM_RUN_MARGIN_S = 1.5
"""A random start runs 2.5 x its reference time plus this (the time to pose must hold to the
end of the run, so the run goes on after the pose is reached)."""

METRICS = (
    MetricSpec(
        "time_to_pose_ratio",
        "-",
        f"Median over {RANDOM_STARTS} random starts within 1 m (no cable) of the time from "
        "the command until the true pose reaches 1 cm and 0.05 rad of the goal, over the "
        "bang-bang reference time of that move (the longer of driving the distance and "
        "turning the heading change, each time-optimal under the full control.kinematic "
        "limits). A start that never gets there counts as infinite.",
        Goal("<", 1.5),
        "not reported",
    ),
    MetricSpec(
        "time_to_pose_ratio_p90",
        "-",
        "The 90th percentile of the same ratios (linear interpolation).",
        None,
    ),
    MetricSpec(
        "time_to_stay_ratio",
        "-",
        "As time_to_pose_ratio, with the time from which the pose stays within 1 cm and "
        "0.05 rad to the end of the run (a goal reached too far to the side is approached "
        "again from behind, which leaves the tolerance for a while).",
        None,
    ),
    MetricSpec(
        "time_to_pose_median_s",
        "s",
        "Median over the random starts of that time to pose.",
        None,
    ),
    MetricSpec(
        "final_error_m",
        "m",
        "Worst over the three fixed starts (no cable) of the distance of the true position, "
        "averaged over the last 0.5 s of the 9 s run, from the goal (0, 0).",
        Goal("<", 0.002),
        "not reported without the cable",
    ),
    MetricSpec(
        "final_error_cable_m",
        "m",
        "As final_error_m, with the cable pulling 0.5 N backwards: the hold's integral action "
        "(control.point.hold_integral_gain_per_s2) cancels the pull.",
        Goal("<", 0.003),
        "1-2 cm (y) with the cable",
    ),
    MetricSpec(
        "final_y_error_cable_m",
        "m",
        "Worst over the starts, with the cable, of |y| of that final position: the axis the "
        "paper reports.",
        Goal("<", 0.003),
        "1-2 cm",
    ),
    MetricSpec(
        "final_heading_error_rad",
        "rad",
        "Worst over the fixed starts (no cable) of the wrapped true heading error at the end "
        "(goal heading 0).",
        Goal("<", 0.02),
    ),
    MetricSpec(
        "final_heading_error_cable_rad",
        "rad",
        "As final_heading_error_rad, with the cable.",
        Goal("<", 0.02),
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


def random_starts(seed: int, n: int = RANDOM_STARTS) -> list[Pose]:
    """``n`` start poses uniform in the disc of 1 m around the goal, uniform heading."""
    rng = np.random.default_rng(seed)
    radius = np.sqrt(rng.uniform(0.0, 1.0, n))  # uniform in area
    bearing = rng.uniform(-math.pi, math.pi, n)
    heading = rng.uniform(-math.pi, math.pi, n)
    return [
        Pose(float(r * math.cos(b)), float(r * math.sin(b)), float(h))
        for r, b, h in zip(radius, bearing, heading, strict=True)
    ]


def reference_time_s(start: Pose, config: RacbotdConfig | None = None) -> float:
    """The bang-bang reference time from ``start`` to the goal (0, 0, 0) [s]."""
    k = (config or RacbotdConfig()).control.kinematic
    return bang_bang_time_s(
        math.hypot(start.x_m, start.y_m),
        math.remainder(start.h_rad, math.tau),
        k.max_speed_mps,
        k.max_accel_mps2,
        k.max_angular_speed_radps,
        k.max_angular_accel_radps2,
    )


def time_to_pose_s(
    t_s: np.ndarray, x_m: np.ndarray, y_m: np.ndarray, h_rad: np.ndarray, *, stay: bool = False
) -> float:
    """Time after the command at which the true pose first comes within 1 cm and 0.05 rad of
    the goal (0, 0, 0); ``stay``: from which it stays there to the end of the run. NaN when
    it never does (or is not there at the end)."""
    off = np.maximum(
        np.hypot(x_m, y_m) / POSE_RADIUS_M,
        np.abs(np.remainder(h_rad + math.pi, math.tau) - math.pi) / POSE_HEADING_RAD,
    )
    if stay:
        return settle_time_s(t_s, off, 1.0, COMMAND_S)
    inside = np.nonzero((off < 1.0) & (t_s >= COMMAND_S))[0]
    return float(t_s[inside[0]]) - COMMAND_S if inside.size else math.nan


def _time_to_pose_ratios(seed: int) -> tuple[list[float], list[float], list[float]]:
    """(ratio, time, ratio to stay) per random start; inf and NaN for a start that never got
    there."""
    ratios, times, stays = [], [], []
    for k, start in enumerate(random_starts(seed)):
        t_ref = reference_time_s(start)
        tr = run_lockstep(
            COMMAND_S + 2.5 * t_ref + RANDOM_RUN_MARGIN_S,
            seed * 1000 + 500 + k,
            script=_setpoint_script(),
            start=start,
            camera=CameraSettings(),
        )
        t = time_to_pose_s(tr.t_s, tr.x_m, tr.y_m, tr.h_rad)
        t_stay = time_to_pose_s(tr.t_s, tr.x_m, tr.y_m, tr.h_rad, stay=True)
        times.append(t)
        ratios.append(math.inf if math.isnan(t) else t / t_ref)
        stays.append(math.inf if math.isnan(t_stay) else t_stay / t_ref)
    return ratios, times, stays


def run(seed: int) -> ScenarioResult:
    """Random starts for the speed; the fixed starts, free and with the cable, for the
    precision; the seed drives the starts, the camera noise and the counters."""
    metrics: dict[str, float | bool] = {}
    ratios, times, stays = _time_to_pose_ratios(seed)
    metrics["time_to_pose_ratio"] = float(np.median(ratios))
    metrics["time_to_pose_ratio_p90"] = float(np.percentile(ratios, 90))
    metrics["time_to_stay_ratio"] = float(np.median(stays))
    metrics["time_to_pose_median_s"] = float(np.median(np.nan_to_num(times, nan=math.inf)))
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
    missed = sum(math.isinf(r) for r in ratios)
    if missed:
        notes.append(f"{missed} of {len(ratios)} random starts never reached the pose")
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
