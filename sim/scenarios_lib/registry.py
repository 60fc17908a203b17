"""The registry of paper-reproduction scenarios: name -> spec (run function, metrics, paper)."""

from __future__ import annotations

import math

from sim.scenarios_lib import (
    SCENARIO_NAMES,
    calibration,
    filter_test,
    gain_tradeoff,
    model_error,
    setpoint,
    setvelocity_disturbed,
    setvelocity_sequence,
)
from sim.scenarios_lib.types import Metric, ScenarioResult, ScenarioSpec

__all__ = ["SCENARIOS", "json_metrics", "run_scenario"]

SCENARIOS: dict[str, ScenarioSpec] = {
    spec.name: spec
    for spec in (
        ScenarioSpec(
            filter_test.NAME,
            "Fig. 5 (III.J)",
            "Open-loop constant duty from the origin; EKF on a noisy camera and odometry "
            "with a 2 % wheel-radius error.",
            filter_test.run,
            filter_test.METRICS,
            "The filter estimates x rising linearly, y and h near zero, and is 'little but "
            "visibly' sensitive to vision noise, less to odometry noise (no numbers).",
        ),
        ScenarioSpec(
            setpoint.NAME,
            "Fig. 6 (III.J, IV)",
            "setPoint to (0, 0, 0) from three start poses, free and with a 0.5 N cable pull.",
            setpoint.run,
            setpoint.METRICS,
            "The robot reaches the setPoint with a y error of 1-2 cm at most, attributed to "
            "the power cable and to the choice of K_y.",
        ),
        ScenarioSpec(
            setvelocity_disturbed.NAME,
            "Fig. 7 (IV)",
            "setVelocity 0.3 m/s at angle 0; the left wheel held twice; a 1 s vision blackout.",
            setvelocity_disturbed.run,
            setvelocity_disturbed.METRICS,
            "Under two left-wheel blocks and a covered marker the robot recovers its course "
            "('robustness is proved'; no numbers).",
        ),
        ScenarioSpec(
            setvelocity_sequence.NAME,
            "Fig. 8 (IV)",
            "setVelocity 0.3 m/s at angles 0, 1.3, -0.3, 1.3 rad, 4 s apart.",
            setvelocity_sequence.run,
            setvelocity_sequence.METRICS,
            "The robot accurately executes the sequence (no numbers).",
        ),
        ScenarioSpec(
            model_error.NAME,
            "III (adaptive block, Fig. 4)",
            "A slalom trajectory with the true m and I at 1.5x and 0.5x the configured "
            "values; adaptation on vs off.",
            model_error.run,
            model_error.METRICS,
            "The adaptive block makes the controller robust to errors in m and I (no numbers).",
        ),
        ScenarioSpec(
            gain_tradeoff.NAME,
            "III.J (K_y discussion)",
            "setVelocity 0.3 m/s with a 3 N push and a 0.5 N persistent pull, over "
            f"K_y = {', '.join(f'{k:g}' for k in gain_tradeoff.K_Y_PER_M2)} 1/m^2.",
            gain_tradeoff.run,
            gain_tradeoff.METRICS,
            "Near-zero error is possible by raising K_y, but the control becomes 'hard' "
            "with a high overshoot under a physical disturbance.",
        ),
        ScenarioSpec(
            calibration.NAME,
            "III (parameters), bring-up",
            "racbotctl calibrate on a robot built unlike its configuration: wheel radii 3 % "
            "apart and the wheelbase 2 % long (UMBmark squares), mass x1.3 and inertia x0.7 "
            "(excitation moves).",
            calibration.run,
            calibration.METRICS,
            "The controller needs 'few parameters representative of the physical structure: "
            "mass, inertia, wheel radius and distance between wheels', and 'measurement errors "
            "can be present in the extracted parameters' (no method given).",
        ),
    )
}

if tuple(SCENARIOS) != SCENARIO_NAMES:  # pragma: no cover - a registration bug
    raise ImportError(f"SCENARIO_NAMES {SCENARIO_NAMES} != registry {tuple(SCENARIOS)}")


def run_scenario(name: str, seed: int) -> ScenarioResult:
    """Run the scenario ``name`` (a key of :data:`SCENARIOS`) with ``seed``.

    Raises:
        KeyError: an unknown name.
    """
    result = SCENARIOS[name].run(seed)
    missing = [m.key for m in SCENARIOS[name].metrics if m.key not in result.metrics]
    if missing:  # a spec and its run function disagree: a bug, not a result
        raise AssertionError(f"{name}: metrics missing from the run: {missing}")
    return result


def json_metrics(metrics: dict[str, Metric]) -> dict[str, float | bool | None]:
    """Metrics as JSON values: numpy scalars to Python, non-finite floats to None."""
    out: dict[str, float | bool | None] = {}
    for key, value in metrics.items():
        if isinstance(value, bool):
            out[key] = value
        else:
            f = float(value)
            out[key] = f if math.isfinite(f) else None
    return out
