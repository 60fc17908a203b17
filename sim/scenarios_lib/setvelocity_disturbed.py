"""setvelocity-disturbed (paper Fig. 7): setVelocity 0.3 m/s at angle 0 under abuse.

From the origin (heading 0) the brain sends one ``SetVelocity(angle=0, speed=0.3)`` at 0.1 s (the
deadman lengthened past the run: ``one_command_config``); the
planner's virtual points run along the line y = 0. The left wheel is held twice (an obstacle
or a hand: [2.0, 2.4) s and [4.5, 4.9) s), and the camera is blacked out for [3.0, 4.0) s of
capture time (the paper covered the robot's marker), so the EKF runs on odometry alone then.
Default camera otherwise (3 mm, 1.5 deg, 80 ms, 60 Hz). All errors are of the true pose
against the commanded line and heading.
"""

from __future__ import annotations

import math

import numpy as np

import protocol
from sim.disturbances import BlockWheel
from sim.scenarios_lib._runner import CameraSettings, one_command_config, run_lockstep
from sim.scenarios_lib.types import Goal, Line, MetricSpec, Panel, PlotSpec, ScenarioResult, rms

NAME = "setvelocity-disturbed"
DURATION_S = 10.5
COMMAND_S = 0.1
SPEED_MPS = 0.3
BLOCKS_S = ((2.0, 2.4), (4.5, 4.9))
BLACKOUT_S = (3.0, 4.0)
RECOVERY_DELAY_S = 3.0
"""The recovery window starts this long after the last disturbance ends, to the end."""
RECOVERED_LATERAL_M = 0.02
RECOVERED_HEADING_RAD = 0.05
RECOVERED_SPEED_MPS = 0.03

METRICS = (
    MetricSpec(
        "recovered",
        "bool",
        "In the recovery window (from 3 s after the last disturbance to the end): |y| < 2 cm "
        "and |heading| < 0.05 rad at every tick, and the mean true speed within 0.03 m/s of "
        "0.3 m/s.",
        Goal("==", True),
        "yes ('controller's robustness is proved')",
        "all",
    ),
    MetricSpec(
        "max_lateral_deviation_m",
        "m",
        "Maximum over the run of |y| of the true position: the distance from the commanded "
        "line y = 0.",
        Goal("<", 0.15),
        "not reported (Fig. 7 shows the path)",
    ),
    MetricSpec(
        "heading_rms_after_recovery_rad",
        "rad",
        "RMS of the wrapped true heading (commanded 0) over the recovery window.",
        Goal("<", 0.02),
    ),
    MetricSpec(
        "estimate_error_max_m",
        "m",
        "Maximum over the run of the distance between the EKF estimate and the true "
        "position (includes the blackout and the blocks).",
        Goal("<", 0.02),
    ),
    MetricSpec(
        "speed_error_after_recovery_mps",
        "m/s",
        "|mean true speed - 0.3 m/s| over the recovery window.",
        Goal("<", RECOVERED_SPEED_MPS),
    ),
)


def run(seed: int) -> ScenarioResult:
    """One disturbed run; the seed drives the camera noise and counters."""
    schedule = [BlockWheel("left", a, b) for a, b in BLOCKS_S]
    msg = protocol.SetVelocity(seq=0, stamp_s=COMMAND_S, angle_rad=0.0, speed_mps=SPEED_MPS)
    tr = run_lockstep(
        DURATION_S,
        seed,
        script=[(COMMAND_S, msg)],
        config=one_command_config(),
        schedule=schedule,
        camera=CameraSettings(blackout_s=BLACKOUT_S),
    )
    heading = np.angle(np.exp(1j * tr.h_rad))
    last_s = max(max(b for _, b in BLOCKS_S), BLACKOUT_S[1])
    window = tr.t_s >= last_s + RECOVERY_DELAY_S
    speed_error = abs(float(tr.v_mps[window].mean()) - SPEED_MPS)
    est_err = np.hypot(tr.est_x_m - tr.x_m, tr.est_y_m - tr.y_m)
    recovered = bool(
        np.all(np.abs(tr.y_m[window]) < RECOVERED_LATERAL_M)
        and np.all(np.abs(heading[window]) < RECOVERED_HEADING_RAD)
        and speed_error < RECOVERED_SPEED_MPS
    )
    metrics: dict[str, float | bool] = {
        "recovered": recovered,
        "max_lateral_deviation_m": float(np.abs(tr.y_m).max()),
        "heading_rms_after_recovery_rad": rms(heading[window]),
        "estimate_error_max_m": float(est_err.max()),
        "speed_error_after_recovery_mps": speed_error,
    }
    series = {
        "t_s": tr.t_s,
        "x_m": tr.x_m,
        "y_m": tr.y_m,
        "est_x_m": tr.est_x_m,
        "est_y_m": tr.est_y_m,
        "h_rad": heading,
        "v_mps": tr.v_mps,
        "est_err_m": est_err,
    }
    events = "; ".join(f"left wheel held {a:g}-{b:g} s" for a, b in BLOCKS_S)
    plots = (
        PlotSpec(
            "path",
            f"setVelocity 0.3 m/s, angle 0 (Fig. 7): {events}; vision blackout "
            f"{BLACKOUT_S[0]:g}-{BLACKOUT_S[1]:g} s; seed {seed}",
            (
                Panel(
                    "y [m]",
                    (
                        Line("x_m", "y_m", "true path", "-", "black"),
                        Line("est_x_m", "est_y_m", "EKF estimate", "--", "tab:orange"),
                    ),
                    "x [m]",
                ),
                Panel(
                    "heading [rad], v [m/s]",
                    (
                        Line("t_s", "h_rad", "true heading", "-", "tab:green"),
                        Line("t_s", "v_mps", "true speed", "-", "tab:blue"),
                    ),
                ),
                Panel("estimate error [m]", (Line("t_s", "est_err_m", "|EKF - true|"),)),
            ),
        ),
    )
    notes = [f"disturbances: {events}; blackout {BLACKOUT_S} s (capture time)"]
    if not math.isfinite(metrics["heading_rms_after_recovery_rad"]):
        notes.append("empty recovery window")
    # Overview: the scenario's one run (wheel blocks and blackout included).
    overview = tr.overview(f"setVelocity {SPEED_MPS:g} m/s; {events}; blackout {BLACKOUT_S} s")
    return ScenarioResult(NAME, seed, metrics, series, plots, notes, overview=overview)
