"""gain-tradeoff (the paper's K_y discussion, III.J): accuracy vs overshoot over K_y.

The paper: tuning K_y for near-zero error is possible but makes the control *hard*, with a
high overshoot when a disturbance hits. Here, for each K_y of a range (K_h fixed at its
default), the robot runs ``SetVelocity(angle=0, speed=0.3)`` from the origin (command at
0.1 s, one command: the deadman lengthened, ``one_command_config``; default camera) and
is disturbed twice, both forces lateral in the robot frame at a
point 6 cm ahead of the axle (so they turn the robot through their moment):

- a push: 3 N for [1.5, 1.8) s (a collision);
- a persistent pull: 0.5 N from 5 s to the end (a cable, a robot leaning on ours).

Per K_y: the push's overshoot (how far the true path swings past the line y = 0 to the other
side after the push's peak, before 5 s) and the final error under the persistent pull (|mean
y| of the true position over the last 2.5 s, i.e. 2.5-5 s after the pull started; at the
lowest K_y the push is not fully corrected by then either, which is part of that K_y's error).
"""

from __future__ import annotations

import numpy as np

import protocol
from racbotd.config import ControlConfig, KinematicControllerConfig, RacbotdConfig
from sim.disturbances import ExternalForce
from sim.scenarios_lib._runner import CameraSettings, one_command_config, run_lockstep
from sim.scenarios_lib.types import Goal, Line, MetricSpec, Panel, PlotSpec, ScenarioResult

NAME = "gain-tradeoff"
K_Y_PER_M2 = (10.0, 20.0, 40.0, 80.0, 160.0, 320.0)
"""The range of K_y [1/m^2]; 40 is the default."""
DURATION_S = 10.0
COMMAND_S = 0.1
PUSH = ExternalForce(1.5, 1.8, 0.0, 3.0, frame="robot", point_robot_m=(0.06, 0.0))
PULL_START_S = 5.0
PULL = ExternalForce(PULL_START_S, 1e6, 0.0, 0.5, frame="robot", point_robot_m=(0.06, 0.0))
FINAL_WINDOW_S = 2.5
TOLERANCE_M = 0.004
"""Noise tolerance of the trend checks: above K_y = 80 the final error sits on a 1-6 mm floor
(estimate noise and latency), where neighbouring K_y differ by chance."""


def _k(ky: float) -> str:
    return f"{ky:g}"


METRICS = (
    *(
        MetricSpec(
            f"final_error_m_ky{_k(ky)}",
            "m",
            f"K_y = {ky:g}: |mean y| of the true position over the last 2.5 s, under "
            "the persistent 0.5 N pull.",
            None,
            "1-2 cm (cable, the paper's K_y, value not given)" if ky == 40.0 else "",
        )
        for ky in K_Y_PER_M2
    ),
    *(
        MetricSpec(
            f"overshoot_m_ky{_k(ky)}",
            "m",
            f"K_y = {ky:g}: largest excursion of the true y past the line, to the side opposite "
            "the push's peak, between the peak and 5 s.",
            None,
            "'high overshoot' at high K_y (value not given)" if ky == K_Y_PER_M2[-1] else "",
        )
        for ky in K_Y_PER_M2
    ),
    *(
        MetricSpec(
            f"peak_deviation_m_ky{_k(ky)}",
            "m",
            f"K_y = {ky:g}: largest |y| of the true position between the push and 5 s.",
            None,
            "",
        )
        for ky in K_Y_PER_M2
    ),
    MetricSpec(
        "final_error_trend_holds",
        "bool",
        "The final error falls as K_y rises: no step up by more than the 4 mm estimate-noise "
        "floor, and the highest K_y's error is below a quarter of the lowest's.",
        Goal("==", True),
        "yes: raising K_y reduces the error",
        "all",
    ),
    MetricSpec(
        "overshoot_trend_holds",
        "bool",
        "The overshoot grows with K_y: no step down by more than 4 mm, and the highest K_y's "
        "overshoot exceeds the lowest's by at least 1 cm.",
        Goal("==", True),
        "yes: a 'hard' control overshoots",
        "all",
    ),
    MetricSpec(
        "final_error_strictly_decreasing",
        "bool",
        "Strictly decreasing final error over the whole range (no noise tolerance): shows "
        "where the floor is reached (no goal).",
        None,
        "",
        "all",
    ),
    MetricSpec(
        "overshoot_strictly_increasing",
        "bool",
        "Non-decreasing overshoot over the whole range, no tolerance (no goal).",
        None,
        "",
        "all",
    ),
)


def run(seed: int) -> ScenarioResult:
    """The K_y sweep; the seed drives the camera noise and counters."""
    msg = protocol.SetVelocity(seq=0, stamp_s=COMMAND_S, angle_rad=0.0, speed_mps=0.3)
    metrics: dict[str, float | bool] = {}
    series: dict[str, np.ndarray] = {}
    finals: list[float] = []
    overshoots: list[float] = []
    lines: list[Line] = []
    # Overview: the run at the configured (default) K_y, the gain the daemon ships with.
    default_ky = KinematicControllerConfig().k_y_per_m2
    overview = None
    for i, ky in enumerate(K_Y_PER_M2):
        config = one_command_config(
            RacbotdConfig(control=ControlConfig(kinematic=KinematicControllerConfig(k_y_per_m2=ky)))
        )
        tr = run_lockstep(
            DURATION_S,
            seed * 10 + i,
            script=[(COMMAND_S, msg)],
            config=config,
            schedule=[PUSH, PULL],
            camera=CameraSettings(),
        )
        seg = (tr.t_s >= PUSH.start_s) & (tr.t_s < PULL_START_S)
        y = tr.y_m[seg]
        peak = int(np.argmax(np.abs(y)))
        side = np.sign(y[peak])
        overshoot = max(0.0, float(-(side * y[peak:]).min()))
        final = abs(float(tr.y_m[tr.t_s > DURATION_S - FINAL_WINDOW_S].mean()))
        metrics[f"final_error_m_ky{_k(ky)}"] = final
        metrics[f"overshoot_m_ky{_k(ky)}"] = overshoot
        metrics[f"peak_deviation_m_ky{_k(ky)}"] = float(np.abs(y).max())
        finals.append(final)
        overshoots.append(overshoot)
        series["t_s"] = tr.t_s
        series[f"y_ky{_k(ky)}"] = tr.y_m
        lines.append(Line("t_s", f"y_ky{_k(ky)}", f"K_y = {ky:g} 1/m^2"))
        if ky == default_ky:
            overview = tr.overview(
                f"K_y = {ky:g} 1/m^2 (default); push 3 N at 1.5-1.8 s, pull 0.5 N from 5 s"
            )
    metrics["final_error_trend_holds"] = bool(
        np.all(np.diff(finals) < TOLERANCE_M) and finals[-1] < 0.25 * finals[0]
    )
    metrics["overshoot_trend_holds"] = bool(
        np.all(np.diff(overshoots) > -TOLERANCE_M) and overshoots[-1] > overshoots[0] + 0.01
    )
    metrics["final_error_strictly_decreasing"] = bool(np.all(np.diff(finals) < 0.0))
    metrics["overshoot_strictly_increasing"] = bool(np.all(np.diff(overshoots) >= 0.0))
    notes = []
    if not metrics["final_error_strictly_decreasing"]:
        notes.append(
            "final error not strictly decreasing over K_y: from K_y = 80 on it sits on a "
            f"{1000 * min(finals[3:]):.1f}-{1000 * max(finals[3:]):.1f} mm floor"
        )
    kys = np.asarray(K_Y_PER_M2)
    series["ky"] = kys
    series["final_error_m"] = np.asarray(finals)
    series["overshoot_m"] = np.asarray(overshoots)
    plots = (
        PlotSpec(
            "lateral",
            f"K_y trade-off: push 3 N at 1.5-1.8 s, pull 0.5 N from 5 s, seed {seed}",
            (
                Panel("y [m]", tuple(lines)),
                Panel(
                    "error [m]",
                    (
                        Line("ky", "final_error_m", "final error under the pull", "o-"),
                        Line("ky", "overshoot_m", "overshoot after the push", "s-"),
                    ),
                    "K_y [1/m^2]",
                    log_x=True,
                ),
            ),
        ),
    )
    return ScenarioResult(NAME, seed, metrics, series, plots, notes, overview=overview)
