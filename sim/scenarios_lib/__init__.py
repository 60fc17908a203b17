"""Paper-reproduction scenarios: the paper's experiments in lock-step simulation.

Each scenario is a pure function ``run(seed) -> ScenarioResult`` over the daemon's real
pieces (motion planner, control step, EKF, HOSTMOT-4 driver) on the full simulated robot;
:data:`SCENARIOS` (in :mod:`sim.scenarios_lib.registry`) registers them with their metric
definitions and what the paper reports. ``racbot-sim scenario NAME`` runs one,
``racbot-sim report`` all of them (SIMULATOR.md). The name ``sim/scenarios/`` is taken by the
TOML scenario files of the fake brain.

Importing this package is cheap (the CLI builds its parser from :data:`SCENARIO_NAMES`); the
registry and the simulation are imported on first use of ``SCENARIOS`` or ``run_scenario``.
"""

from __future__ import annotations

from typing import Any

__all__ = ["SCENARIOS", "SCENARIO_NAMES", "run_scenario"]

SCENARIO_NAMES = (
    "filter-test",
    "setpoint",
    "setvelocity-disturbed",
    "setvelocity-sequence",
    "model-error",
    "gain-tradeoff",
    "calibration",
)
"""The registered names, in report order (the registry checks it agrees)."""


def __getattr__(name: str) -> Any:  # lazy module attributes
    if name in ("SCENARIOS", "run_scenario"):
        from sim.scenarios_lib import registry

        return getattr(registry, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
