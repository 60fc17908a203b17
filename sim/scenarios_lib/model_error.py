"""model-error: true mass and inertia 50 % off the configured values; MRAC on vs off.

The true robot is 1.5x (heavy) or 0.5x (light) the configured mass and inertia. The brain
sends one ``SetTrajectory``: a slalom of nine waypoints 0.4 m apart along x, alternating
y = +-0.25 m, passing each at 0.4 m/s along +x, ending at rest at (4, 0). The planner turns it
into Hermite segments; the step tracks them with the EKF on the default camera. Each case is
run with adaptation on (the default) and off (``AdaptiveConfig(enabled=False)``: the nominal
model is kept). Tracking error: distance of the true position from the planner's reference
point at the same tick.

The truth an estimate is compared with is what the daemon's model (7)-(9) stands for: the
body's mass and inertia plus the wheels' and rotors' inertia seen at the rims
(:func:`~sim.plant_config.effective_mass_kg`), which the same torques also accelerate: 2.8 %
of the heavy robot's mass, 5.6 % of the light one's.
"""

from __future__ import annotations

import numpy as np

import protocol
from racbotd.config import AdaptiveConfig, ControlConfig, RacbotdConfig
from sim.plant_config import effective_inertia_kgm2, effective_mass_kg, plant_config_from_control
from sim.scenarios_lib._runner import CameraSettings, run_lockstep
from sim.scenarios_lib.types import Goal, Line, MetricSpec, Panel, PlotSpec, ScenarioResult, rms

NAME = "model-error"
CASES = {"heavy": 1.5, "light": 0.5}
"""True mass and inertia factors relative to the configuration."""
DURATION_S = 14.0
COMMAND_S = 0.1
WINDOW_START_S = 5.0
"""Tracking metrics start here (after the adaptation transient) and stop when the reference
slows below 0.05 m/s (the final stop)."""
WAYPOINTS = (
    *(
        protocol.Waypoint(x_m=0.4 * k, y_m=0.25 * (-1) ** k, vx_mps=0.4, vy_mps=0.0)
        for k in range(1, 10)
    ),
    protocol.Waypoint(x_m=4.0, y_m=0.0, vx_mps=0.0, vy_mps=0.0),
)

METRICS = (
    MetricSpec(
        "tracking_rms_adaptive_m",
        "m",
        "RMS, over both cases (heavy, light) pooled, of the distance between the true "
        "position and the reference point, over ticks with t >= 5 s while the reference "
        "moves faster than 0.05 m/s; adaptation on.",
        Goal("<", 0.0019),
        "not reported (the paper claims robustness to m and I errors)",
    ),
    MetricSpec(
        "tracking_rms_fixed_m",
        "m",
        "The same with adaptation off (nominal m and I).",
        None,
    ),
    MetricSpec(
        "adaptive_to_fixed_ratio",
        "-",
        "tracking_rms_adaptive_m / tracking_rms_fixed_m.",
        Goal("<", 0.7),
    ),
    MetricSpec(
        "velocity_error_rms_adaptive_mps",
        "m/s",
        "RMS of (true v - planned v of the reference) over the same window, adaptation on.",
        None,
    ),
    MetricSpec(
        "velocity_error_rms_fixed_mps",
        "m/s",
        "The same with adaptation off.",
        None,
    ),
    *(
        MetricSpec(
            f"{q}_error_{case}",
            "-",
            f"|final adaptive {what} estimate / effective {what} - 1| ({case} case): the model "
            f"parameter's relative error at the end of the run.",
            Goal("<", 0.10),
        )
        for case in CASES
        for q, what in (("mass", "mass"), ("inertia", "inertia"))
    ),
    *(
        MetricSpec(f"{q}_{case}", unit, text.format(case=case), None, "")
        for case in CASES
        for q, unit, text in (
            ("tracking_rms_adaptive_m", "m", "tracking_rms_adaptive_m of the {case} case alone."),
            ("tracking_rms_fixed_m", "m", "tracking_rms_fixed_m of the {case} case alone."),
            ("mass_final_kg", "kg", "Adaptive mass estimate at the end ({case})."),
            ("mass_true_kg", "kg", "True body mass ({case})."),
            ("mass_effective_kg", "kg", "Effective mass ({case}): the body's plus the rims'."),
            ("inertia_final_kgm2", "kg*m^2", "Adaptive inertia estimate at the end ({case})."),
            ("inertia_true_kgm2", "kg*m^2", "True body inertia ({case})."),
            (
                "inertia_effective_kgm2",
                "kg*m^2",
                "Effective yaw inertia ({case}): the body's plus the rims'.",
            ),
        )
    ),
)


def run(seed: int) -> ScenarioResult:
    """Both cases, adaptation on and off; the seed drives the camera noise and counters."""
    script = [
        (COMMAND_S, protocol.SetTrajectory(seq=0, stamp_s=COMMAND_S, waypoints=list(WAYPOINTS)))
    ]
    errors: dict[bool, list[np.ndarray]] = {True: [], False: []}
    v_errors: dict[bool, list[np.ndarray]] = {True: [], False: []}
    metrics: dict[str, float | bool] = {}
    series: dict[str, np.ndarray] = {}
    panels: list[Panel] = []
    refused = 0
    # Overview: the first case (heavy, m and I x1.5) with adaptation on, the daemon's default:
    # the MRAC estimates visibly converging to the true values.
    overview = None
    for i, (case, factor) in enumerate(CASES.items()):
        lines = []
        for adaptive in (True, False):
            config = RacbotdConfig(control=ControlConfig(adaptive=AdaptiveConfig(enabled=adaptive)))
            plant = plant_config_from_control(
                config.control, mass_factor=factor, inertia_factor=factor
            )
            tr = run_lockstep(
                DURATION_S,
                seed * 10 + i,
                script=script,
                config=config,
                plant=plant,
                camera=CameraSettings(),
            )
            refused += tr.commands_refused
            if overview is None and adaptive:
                overview = tr.overview(f"{case} (m, I x{factor:g}), MRAC on")
            error = np.hypot(tr.x_m - tr.ref_x_m, tr.y_m - tr.ref_y_m)
            w = (tr.t_s >= WINDOW_START_S) & (tr.ref_v_mps > 0.05)
            errors[adaptive].append(error[w])
            mode = "adaptive" if adaptive else "fixed"
            metrics[f"tracking_rms_{mode}_m_{case}"] = rms(error[w])
            v_errors[adaptive].append(tr.v_mps[w] - tr.ref_v_mps[w])
            tag = f"{case}_{'adaptive' if adaptive else 'fixed'}"
            series["t_s"] = tr.t_s
            series[f"err_{tag}"] = error
            if adaptive:
                series[f"m_{case}"] = tr.mass_kg
                series[f"i_{case}"] = tr.inertia_kgm2 * 100.0
                series[f"m_true_{case}"] = np.full_like(tr.t_s, effective_mass_kg(plant))
                series[f"i_true_{case}"] = np.full_like(
                    tr.t_s, effective_inertia_kgm2(plant) * 100.0
                )
                metrics[f"mass_final_kg_{case}"] = float(tr.mass_kg[-1])
                metrics[f"inertia_final_kgm2_{case}"] = float(tr.inertia_kgm2[-1])
            metrics[f"mass_true_kg_{case}"] = plant.body.mass_kg
            metrics[f"inertia_true_kgm2_{case}"] = plant.body.inertia_kgm2
            metrics[f"mass_effective_kg_{case}"] = effective_mass_kg(plant)
            metrics[f"inertia_effective_kgm2_{case}"] = effective_inertia_kgm2(plant)
            lines.append(
                Line("t_s", f"err_{tag}", f"{case}, {'adaptive' if adaptive else 'fixed'}")
            )
        panels.append(Panel(f"tracking error [m] ({case}: x{factor:g})", tuple(lines)))
        panels.append(
            Panel(
                "m [kg], I [1e-2 kg m^2]",
                (
                    Line("t_s", f"m_{case}", "m estimate", "-", "tab:blue"),
                    Line("t_s", f"m_true_{case}", "effective m", "--", "tab:blue"),
                    Line("t_s", f"i_{case}", "I estimate x100", "-", "tab:red"),
                    Line("t_s", f"i_true_{case}", "effective I x100", "--", "tab:red"),
                ),
            )
        )
    metrics["tracking_rms_adaptive_m"] = rms(np.concatenate(errors[True]))
    metrics["tracking_rms_fixed_m"] = rms(np.concatenate(errors[False]))
    metrics["adaptive_to_fixed_ratio"] = (
        metrics["tracking_rms_adaptive_m"] / metrics["tracking_rms_fixed_m"]
    )
    metrics["velocity_error_rms_adaptive_mps"] = rms(np.concatenate(v_errors[True]))
    metrics["velocity_error_rms_fixed_mps"] = rms(np.concatenate(v_errors[False]))
    plots = (
        PlotSpec(
            "tracking",
            f"Model error: m and I x1.5 / x0.5, MRAC on vs off, seed {seed}",
            tuple(panels),
        ),
    )
    notes = [f"{refused} command(s) refused"] if refused else []
    for case in CASES:
        for q, final_key, truth_key, unit in (
            ("mass", "mass_final_kg", "mass_effective_kg", "kg"),
            ("inertia", "inertia_final_kgm2", "inertia_effective_kgm2", "kg*m^2"),
        ):
            final, truth = metrics[f"{final_key}_{case}"], metrics[f"{truth_key}_{case}"]
            metrics[f"{q}_error_{case}"] = abs(final / truth - 1.0)
            if metrics[f"{q}_error_{case}"] > 0.10:
                notes.append(
                    f"{case}: the {q} estimate ends at {final:.4g} {unit} for an effective "
                    f"{truth:.4g} {unit} (not converged within 10 %)"
                )
    return ScenarioResult(NAME, seed, metrics, series, plots, notes, overview=overview)
