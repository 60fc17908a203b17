"""setvelocity-sequence (paper Fig. 8): a sequence of setVelocity commands at 0.3 m/s.

From the origin (heading 0) the brain sends ``SetVelocity(speed=0.3)`` with the angles
0, 1.3, -0.3 and 1.3 rad, 4 s apart (the first at 0.1 s); each new command replaces the
last (PROTOCOL.md: no queue) and the planner anchors a new line at the robot (one command per
angle, as in the paper: the deadman lengthened, ``one_command_config``). Default camera.
All errors are of the true pose and twist.
"""

from __future__ import annotations

import numpy as np

import protocol
from sim.scenarios_lib._runner import CameraSettings, one_command_config, run_lockstep
from sim.scenarios_lib.types import (
    Goal,
    Line,
    MetricSpec,
    Panel,
    PlotSpec,
    ScenarioResult,
    rms,
    settle_time_s,
)

NAME = "setvelocity-sequence"
SPEED_MPS = 0.3
ANGLES_RAD = (0.0, 1.3, -0.3, 1.3)
FIRST_S = 0.1
PERIOD_S = 4.0
DURATION_S = FIRST_S + PERIOD_S * len(ANGLES_RAD)
HEADING_BAND_RAD = 0.05
STEADY_WINDOW_S = 1.0
"""Speed errors use the last 1.0 s before each next command (or the end)."""

METRICS = (
    MetricSpec(
        "heading_settle_time_s",
        "s",
        "Worst over the commands after the first of the time from the command until the "
        "wrapped true heading stays within 0.05 rad of the commanded angle up to the next "
        "command (NaN: it never settles).",
        Goal("<", 3.5),
        "not reported ('accurately executes the performed commands')",
    ),
    MetricSpec(
        "speed_error_rms_mps",
        "m/s",
        "RMS of (true forward speed - 0.3 m/s) over the last 1.0 s of every command's interval.",
        Goal("<", 0.01),
    ),
    MetricSpec(
        "heading_error_rms_steady_rad",
        "rad",
        "RMS of the wrapped true heading error against the commanded angle over the same "
        "steady windows.",
        Goal("<", 0.03),
    ),
    MetricSpec(
        "heading_overshoot_rad",
        "rad",
        "Worst over the commands after the first of how far the true heading swings past the "
        "commanded angle in the direction of the turn (0: no overshoot). The line is anchored "
        "at the robot, so the turn leaves a lateral offset the K_y term corrects by "
        "over-turning.",
        Goal("<", 0.3),
    ),
)


def run(seed: int) -> ScenarioResult:
    """The command sequence; the seed drives the camera noise and counters."""
    times = [FIRST_S + k * PERIOD_S for k in range(len(ANGLES_RAD))]
    script = [
        (t, protocol.SetVelocity(seq=k, stamp_s=t, angle_rad=a, speed_mps=SPEED_MPS))
        for k, (t, a) in enumerate(zip(times, ANGLES_RAD, strict=True))
    ]
    tr = run_lockstep(
        DURATION_S, seed, script=script, camera=CameraSettings(), config=one_command_config()
    )
    commanded = np.full_like(tr.t_s, np.nan)
    for t, a in zip(times, ANGLES_RAD, strict=True):
        commanded[tr.t_s >= t] = a
    heading_error = np.angle(np.exp(1j * (tr.h_rad - commanded)))
    settles: list[float] = []
    overshoots: list[float] = []
    steady = np.zeros(tr.t_s.shape, dtype=bool)
    for k, t0 in enumerate(times):
        t1 = times[k + 1] if k + 1 < len(times) else DURATION_S + 1.0
        seg = (tr.t_s >= t0) & (tr.t_s < t1)
        steady |= seg & (tr.t_s >= min(t1, tr.t_s[-1]) - STEADY_WINDOW_S)
        if k > 0:
            turn = np.sign(ANGLES_RAD[k] - ANGLES_RAD[k - 1])
            overshoots.append(max(0.0, float((turn * heading_error[seg]).max())))
            settles.append(settle_time_s(tr.t_s[seg], heading_error[seg], HEADING_BAND_RAD, t0))
    metrics: dict[str, float | bool] = {
        "heading_settle_time_s": float("nan") if np.isnan(settles).any() else max(settles),
        "speed_error_rms_mps": rms(tr.v_mps[steady] - SPEED_MPS),
        "heading_error_rms_steady_rad": rms(heading_error[steady]),
        "heading_overshoot_rad": max(overshoots),
    }
    series = {
        "t_s": tr.t_s,
        "x_m": tr.x_m,
        "y_m": tr.y_m,
        "h_rad": np.unwrap(tr.h_rad),
        "cmd_h_rad": commanded,
        "v_mps": tr.v_mps,
    }
    plots = (
        PlotSpec(
            "path",
            f"setVelocity sequence at 0.3 m/s, angles {ANGLES_RAD} rad (Fig. 8), seed {seed}",
            (
                Panel("y [m]", (Line("x_m", "y_m", "true path", "-", "black"),), "x [m]", True),
                Panel(
                    "heading [rad]",
                    (
                        Line("t_s", "h_rad", "true heading", "-", "tab:green"),
                        Line("t_s", "cmd_h_rad", "commanded angle", "--", "gray"),
                    ),
                ),
                Panel("v [m/s]", (Line("t_s", "v_mps", "true speed", "-", "tab:blue"),)),
            ),
        ),
    )
    # Overview: the scenario's one run (the whole command sequence).
    overview = tr.overview(f"setVelocity {SPEED_MPS:g} m/s, angles {ANGLES_RAD} rad")
    return ScenarioResult(NAME, seed, metrics, series, plots, overview=overview)
