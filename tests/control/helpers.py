"""Shared closed-loop harness for the control tests: plant + ControlStep in lock-step."""

from __future__ import annotations

import math
from collections.abc import Callable

from racbotd.config import ControlConfig
from racbotd.control import ControlStep, Pose, Reference, StepOutput
from sim.rigid_body import PlantParameters, PlantState, advance, encoder_counts

TICK_S = 0.001


def run_closed_loop(
    reference: Callable[[float], Reference],
    duration_s: float,
    plant: PlantParameters | None = None,
    config: ControlConfig | None = None,
    start: PlantState | None = None,
    offsets: tuple[int, int] = (2**32 - 7000, 5000),
) -> tuple[PlantState, list[StepOutput], list[PlantState]]:
    """Run ``duration_s`` of 1 kHz control; the estimator starts at the true pose."""
    p = plant or PlantParameters()
    cfg = config or ControlConfig()
    state = start or PlantState()
    ctrl = ControlStep(cfg)
    ctrl.reset(*encoder_counts(p, state, *offsets), 0.0, Pose(state.x_m, state.y_m, state.h_rad))
    outs: list[StepOutput] = []
    states: list[PlantState] = []
    tau_l = tau_r = 0.0
    for k in range(1, round(duration_s / TICK_S) + 1):
        t = k * TICK_S
        state = advance(p, state, tau_l, tau_r, TICK_S)
        out = ctrl.step(*encoder_counts(p, state, *offsets), t, reference(t))
        tau_l, tau_r = out.torque_left_nm, out.torque_right_nm
        outs.append(out)
        states.append(state)
    return state, outs, states


def rms(values: list[float]) -> float:
    """Root mean square."""
    return math.sqrt(sum(v * v for v in values) / len(values))
