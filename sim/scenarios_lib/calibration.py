"""calibration: ``racbotctl calibrate``'s two measurements on a robot built unlike its config.

Bring-up of a new or repaired robot: the daemon is configured with the nominal geometry and
dynamics, the true robot differs. Two lock-step runs, each driven by the same
:class:`~racbotd.calibration.runner.ProgramRunner` and computed by the same functions as the
operator's ``racbotctl calibrate odometry`` / ``dynamics`` on the robot:

- **odometry**: the true left wheel is 1 % smaller and the right 2 % larger than
  ``control.geometry.wheel_radius_m`` (3 % apart), the true wheelbase 2 % longer; the robot
  drives UMBmark squares (:func:`~racbotd.calibration.odometry.square_program`) on the EKF
  with the default camera; the fit recovers both radii and the effective wheelbase;
- **dynamics**: the true mass is 1.3x and the yaw inertia 0.7x the configured ones; the robot
  drives the excitation moves (:func:`~racbotd.calibration.dynamics.excitation_program`); the
  least-squares fit recovers m and I. Their truth is what the model's m and I stand for, the
  body's plus the wheels' and rotors' inertia at the rims
  (:func:`~sim.plant_config.effective_mass_kg`), as in model-error.

Errors are relative: |estimate / truth - 1|.
"""

from __future__ import annotations

import numpy as np

from racbotd.calibration.runner import ProgramRunner
from racbotd.config import RacbotdConfig
from racbotd.control.interfaces import StepOutput
from sim.plant_config import (
    PlantConfig,
    effective_inertia_kgm2,
    effective_mass_kg,
    plant_config_from_control,
)
from sim.scenarios_lib._runner import CameraSettings, Trace, run_lockstep
from sim.scenarios_lib.types import Goal, Line, MetricSpec, Panel, PlotSpec, ScenarioResult

NAME = "calibration"
WHEEL_RADIUS_LEFT_FACTOR = 0.99
WHEEL_RADIUS_RIGHT_FACTOR = 1.02
WHEELBASE_FACTOR = 1.02
MASS_FACTOR = 1.3
INERTIA_FACTOR = 0.7
MOVE_BUDGET_S = 12.0
"""Simulated time allowed per move in the run's length (the runner's own timeout fails a
move that takes longer than its criteria allow)."""

METRICS = (
    *(
        MetricSpec(
            key,
            "-",
            f"|calibrated {what} / true {what} - 1| (racbotctl calibrate odometry's fit).",
            Goal("<", 0.003),
            "not reported (the paper warns of parameter measurement errors)",
        )
        for key, what in (
            ("wheel_radius_left_error", "left wheel radius"),
            ("wheel_radius_right_error", "right wheel radius"),
            ("wheelbase_error", "wheelbase"),
        )
    ),
    *(
        MetricSpec(
            key,
            "-",
            f"|calibrated {what} / effective {what} - 1| (racbotctl calibrate dynamics' "
            "least squares).",
            Goal("<", 0.05),
            "not reported",
        )
        for key, what in (("mass_error", "mass"), ("inertia_error", "inertia"))
    ),
    MetricSpec(
        "umbmark_wheel_ratio_error",
        "-",
        "|UMBmark E_d / true D_R/D_L - 1|: the classic method's figure, beside the fit.",
        None,
    ),
    MetricSpec(
        "umbmark_wheelbase_error",
        "-",
        "|UMBmark E_b / (true b/b_nominal over the mean wheel scale) - 1| (a square scaled "
        "as a whole still closes, so UMBmark cannot see the mean radius).",
        None,
    ),
    MetricSpec(
        "adaptive_mass_error",
        "-",
        "|adaptive m at the end of the dynamics run / effective mass - 1| (the cross-check).",
        None,
    ),
    MetricSpec(
        "adaptive_inertia_error",
        "-",
        "|adaptive I at the end of the dynamics run / effective inertia - 1|.",
        None,
    ),
    MetricSpec("odometry_run_s", "s", "Simulated length of the odometry run.", None),
    MetricSpec("dynamics_run_s", "s", "Simulated length of the dynamics run.", None),
)


def run_program(
    moves: list, config: RacbotdConfig, plant: PlantConfig, seed: int
) -> tuple[Trace, ProgramRunner]:
    """Drive ``moves`` with a ProgramRunner fed every tick's estimate, on the default camera;
    the run ends when the program is done (or failed)."""
    runner = ProgramRunner(moves)

    def commander(now_s: float, out: StepOutput):
        return runner.observe(now_s, out.x_m, out.y_m, out.h_rad, out.v_mps, out.w_radps)

    trace = run_lockstep(
        MOVE_BUDGET_S * (len(moves) + 1),
        seed,
        config=config,
        plant=plant,
        camera=CameraSettings(),
        commander=commander,
        stop_when=lambda: runner.done or runner.failed is not None,
    )
    if runner.failed is not None:
        raise RuntimeError(f"calibration scenario, seed {seed}: {runner.failed}")
    if not runner.done:
        raise RuntimeError(f"calibration scenario, seed {seed}: the program did not finish")
    return trace, runner


def run(seed: int) -> ScenarioResult:
    """Both calibrations on their mis-built robots; the seed drives camera noise and counters."""
    from racbotd.calibration.dynamics import calibrate_dynamics, excitation_program
    from racbotd.calibration.odometry import calibrate_odometry, square_program

    config = RacbotdConfig()
    metrics: dict[str, float | bool] = {}
    notes: list[str] = []

    # --- odometry ---
    plant = plant_config_from_control(
        config.control,
        wheelbase_factor=WHEELBASE_FACTOR,
        wheel_radius_left_factor=WHEEL_RADIUS_LEFT_FACTOR,
        wheel_radius_right_factor=WHEEL_RADIUS_RIGHT_FACTOR,
    )
    trace, _ = run_program(square_program(), config, plant, seed * 10)
    odometry = trace.overview("calibrate odometry: UMBmark squares")
    result = calibrate_odometry(odometry, config.control.geometry)
    d = plant.drivetrain
    true_l, true_r, true_b = d.radius_left_m, d.radius_right_m, plant.body.wheelbase_m
    metrics["wheel_radius_left_error"] = abs(result.wheel_radius_left_m / true_l - 1.0)
    metrics["wheel_radius_right_error"] = abs(result.wheel_radius_right_m / true_r - 1.0)
    metrics["wheelbase_error"] = abs(result.wheelbase_m / true_b - 1.0)
    metrics["umbmark_wheel_ratio_error"] = abs(result.umbmark_e_d / (true_r / true_l) - 1.0)
    # A square scaled as a whole still closes: UMBmark's E_b sees the wheelbase relative to
    # the mean wheel scale, not the wheelbase itself.
    g = config.control.geometry
    mean_scale = 0.5 * (true_l / g.radius_left_m + true_r / g.radius_right_m)
    metrics["umbmark_wheelbase_error"] = abs(
        result.umbmark_e_b / (true_b / g.wheelbase_m / mean_scale) - 1.0
    )
    metrics["odometry_run_s"] = float(trace.t_s[-1])
    series: dict[str, np.ndarray] = {
        "odo_t_s": trace.t_s,
        "odo_x_m": trace.x_m,
        "odo_y_m": trace.y_m,
    }

    # --- dynamics ---
    plant = plant_config_from_control(
        config.control, mass_factor=MASS_FACTOR, inertia_factor=INERTIA_FACTOR
    )
    trace, _ = run_program(excitation_program(), config, plant, seed * 10 + 1)
    dynamics = trace.overview("calibrate dynamics: excitation moves")
    fit = calibrate_dynamics(dynamics, config.control)
    m_true, i_true = effective_mass_kg(plant), effective_inertia_kgm2(plant)
    metrics["mass_error"] = abs(fit.mass_kg / m_true - 1.0)
    metrics["inertia_error"] = abs(fit.inertia_kgm2 / i_true - 1.0)
    metrics["adaptive_mass_error"] = abs(float(trace.mass_kg[-1]) / m_true - 1.0)
    metrics["adaptive_inertia_error"] = abs(float(trace.inertia_kgm2[-1]) / i_true - 1.0)
    metrics["dynamics_run_s"] = float(trace.t_s[-1])
    series.update(
        dyn_t_s=trace.t_s,
        dyn_m=trace.mass_kg,
        dyn_m_true=np.full_like(trace.t_s, m_true),
        dyn_m_fit=np.full_like(trace.t_s, fit.mass_kg),
        dyn_i=trace.inertia_kgm2 * 100.0,
        dyn_i_true=np.full_like(trace.t_s, i_true * 100.0),
        dyn_i_fit=np.full_like(trace.t_s, fit.inertia_kgm2 * 100.0),
    )
    for spec in METRICS:
        if spec.goal is not None and not spec.goal.holds(metrics[spec.key]):
            notes.append(f"{spec.key} {metrics[spec.key]:.4f} misses its goal {spec.goal}")
    plots = (
        PlotSpec(
            "calibration",
            f"Calibration on a mis-built robot, seed {seed}",
            (
                Panel(
                    "UMBmark squares: true path [m]",
                    (Line("odo_x_m", "odo_y_m", "true path"),),
                ),
                Panel(
                    "m [kg], I [1e-2 kg m^2] (dynamics run)",
                    (
                        Line("dyn_t_s", "dyn_m", "adaptive m", "-", "tab:blue"),
                        Line("dyn_t_s", "dyn_m_fit", "least-squares m", ":", "tab:blue"),
                        Line("dyn_t_s", "dyn_m_true", "effective m", "--", "tab:blue"),
                        Line("dyn_t_s", "dyn_i", "adaptive I x100", "-", "tab:red"),
                        Line("dyn_t_s", "dyn_i_fit", "least-squares I x100", ":", "tab:red"),
                        Line("dyn_t_s", "dyn_i_true", "effective I x100", "--", "tab:red"),
                    ),
                ),
            ),
        ),
    )
    return ScenarioResult(NAME, seed, metrics, series, plots, notes, odometry)
