"""filter-test (paper III.J, Fig. 5): the EKF on an open-loop robot with noisy vision.

The robot starts at the origin with heading 0; both motors get the same constant duty from the
first tick on (written through the HOSTMOT-4 driver each tick, the control step's own PWM
being discarded), so it rolls along +x with a speed that rises and then stays constant, as in
the paper's motor-transfer-function simulation. The control step still runs every tick and
does the odometry; the EKF fuses a camera noisier than the default one. Odometry is noisy
too: the true wheels are 2 % larger than configured (a systematic scale error, the kind of
odometry error that does not average out) and the encoders quantise.
"""

from __future__ import annotations

import math

import numpy as np

from racbotd.config import EstimatorConfig, RacbotdConfig, VisionNoiseConfig
from sim.plant_config import plant_config_from_control
from sim.scenarios_lib._runner import CameraSettings, run_lockstep
from sim.scenarios_lib.types import Goal, Line, MetricSpec, Panel, PlotSpec, ScenarioResult, rms

NAME = "filter-test"
DURATION_S = 6.0
DUTY = 0.2
"""Open-loop duty on both motors [-]: about 0.3 m/s with the default plant."""
WHEEL_RADIUS_FACTOR = 1.02
"""True wheel radius / configured radius: odometry under-reads distance by 2 %."""
CAMERA = CameraSettings(position_std_m=0.01, heading_std_rad=math.radians(3.0))
"""A poor camera: 1 cm position and 3 deg heading noise (std), 80 ms late, 60 Hz."""
WINDOW_START_S = 0.5
"""Metrics skip the first 0.5 s (the first frames have not arrived yet)."""

METRICS = (
    MetricSpec(
        "estimate_rms_m",
        "m",
        "RMS over ticks with t >= 0.5 s of the distance between the EKF position estimate and "
        "the true position at the same tick.",
        Goal("<", 0.006),
        "qualitative: 'little but visible sensitivity to vision noise'",
    ),
    MetricSpec(
        "vision_rms_m",
        "m",
        "RMS over frames captured at t >= 0.5 s of the distance between the camera's "
        "position and the true position at the frame's capture time (latency not counted "
        "against the camera).",
        None,
        "sigma_v^2 = 1 (units not given)",
    ),
    MetricSpec(
        "estimate_to_vision_ratio",
        "-",
        "estimate_rms_m / vision_rms_m: below 1 means the filter beats raw vision.",
        Goal("<", 0.5),
        "filter smoother than vision (Fig. 5)",
    ),
    MetricSpec(
        "estimate_heading_rms_rad",
        "rad",
        "RMS over ticks with t >= 0.5 s of the wrapped heading error of the EKF estimate.",
        Goal("<", 0.015),
    ),
    MetricSpec(
        "odometry_final_error_m",
        "m",
        "Position error at the end of the same run without any camera (dead reckoning only): "
        "what the vision corrections remove.",
        None,
        "sigma_o^2 = 1 (units not given)",
    ),
    MetricSpec(
        "estimate_final_error_m",
        "m",
        "Position error of the EKF estimate at the end of the run (with the camera).",
        Goal("<", 0.01),
    ),
    MetricSpec(
        "distance_travelled_m",
        "m",
        "True x at the end: the open-loop displacement rising linearly.",
        Goal(">", 1.0),
    ),
)


def run(seed: int) -> ScenarioResult:
    """One filter test; the seed drives the camera noise and the counters' power-up values."""
    # The daemon is configured for the camera it has (the EKF's R matches the camera's noise).
    config = RacbotdConfig(
        estimator=EstimatorConfig(
            vision_noise=VisionNoiseConfig(
                position_std_m=CAMERA.position_std_m, heading_std_rad=CAMERA.heading_std_rad
            )
        )
    )
    plant = plant_config_from_control(config.control, wheel_radius_factor=WHEEL_RADIUS_FACTOR)
    duty = (DUTY, DUTY)
    tr = run_lockstep(
        DURATION_S, seed, config=config, plant=plant, camera=CAMERA, open_loop_duty=duty
    )
    dead = run_lockstep(
        DURATION_S, seed, config=config, plant=plant, camera=None, open_loop_duty=duty
    )
    w = tr.t_s >= WINDOW_START_S
    est_err = np.hypot(tr.est_x_m - tr.x_m, tr.est_y_m - tr.y_m)
    head_err = np.angle(np.exp(1j * (tr.est_h_rad - tr.h_rad)))
    vw = tr.vision_t_s >= WINDOW_START_S
    vis_err = np.hypot(tr.vision_x_m - tr.vision_true_x_m, tr.vision_y_m - tr.vision_true_y_m)
    estimate_rms = rms(est_err[w])
    vision_rms = rms(vis_err[vw])
    metrics = {
        "estimate_rms_m": estimate_rms,
        "vision_rms_m": vision_rms,
        "estimate_to_vision_ratio": estimate_rms / vision_rms,
        "estimate_heading_rms_rad": rms(head_err[w]),
        "odometry_final_error_m": float(
            math.hypot(dead.est_x_m[-1] - dead.x_m[-1], dead.est_y_m[-1] - dead.y_m[-1])
        ),
        "estimate_final_error_m": float(est_err[-1]),
        "distance_travelled_m": float(tr.x_m[-1]),
    }
    series = {
        "t_s": tr.t_s,
        "x_m": tr.x_m,
        "y_m": tr.y_m,
        "h_rad": tr.h_rad,
        "est_x_m": tr.est_x_m,
        "est_y_m": tr.est_y_m,
        "est_h_rad": tr.est_h_rad,
        "odo_x_m": dead.est_x_m,
        "est_err_m": est_err,
        "vision_t_s": tr.vision_t_s,
        "vision_err_m": vis_err,
    }
    plots = (
        PlotSpec(
            "estimates",
            f"Filter test (Fig. 5): open-loop duty {DUTY:g}, camera 1 cm / 3 deg, seed {seed}",
            (
                Panel(
                    "x [m]",
                    (
                        Line("t_s", "x_m", "true x", "-", "black"),
                        Line("t_s", "est_x_m", "EKF x", "--", "tab:blue"),
                        Line("t_s", "odo_x_m", "odometry only x", ":", "tab:gray"),
                    ),
                ),
                Panel(
                    "y [m], h [rad]",
                    (
                        Line("t_s", "y_m", "true y", "-", "black"),
                        Line("t_s", "est_y_m", "EKF y", "--", "tab:red"),
                        Line("t_s", "est_h_rad", "EKF heading", "--", "tab:green"),
                    ),
                ),
                Panel(
                    "error [m]",
                    (
                        Line("vision_t_s", "vision_err_m", "vision error", ".", "magenta"),
                        Line("t_s", "est_err_m", "EKF error", "-", "tab:blue"),
                    ),
                ),
            ),
        ),
    )
    # Overview: the run with the camera (the EKF fusing vision), not the dead-reckoning one.
    overview = tr.overview(f"open-loop duty {DUTY:g}, with the camera (EKF fusing vision)")
    return ScenarioResult(NAME, seed, metrics, series, plots, overview=overview)
