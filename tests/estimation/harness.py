"""Lock-step harness: rigid-body plant + ControlStep + EKF + simulated camera."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

from racbotd.config import ControlConfig, EstimatorConfig
from racbotd.control import ControlStep, Pose, Reference, angle_diff
from racbotd.control.interfaces import VisionSample
from racbotd.estimation import EstimatorStatus, OdometryVisionEKF
from sim.rigid_body import PlantParameters, PlantState, advance, encoder_counts
from sim.vision_model import VisionModel

TICK_S = 0.001


@dataclass
class Run:
    """Per-tick records of one run (true pose, estimate, status every 10 ticks)."""

    times: list[float] = field(default_factory=list)
    pos_err: list[float] = field(default_factory=list)
    head_err: list[float] = field(default_factory=list)
    vision_err: list[float] = field(default_factory=list)
    statuses: list[tuple[float, EstimatorStatus]] = field(default_factory=list)
    est_h: list[float] = field(default_factory=list)
    estimator: OdometryVisionEKF | None = None
    final: PlantState | None = None


def run_fused(
    reference: Callable[[float, OdometryVisionEKF], Reference],
    duration_s: float,
    vision: VisionModel,
    est_config: EstimatorConfig | None = None,
    plant: PlantParameters | None = None,
    start: PlantState | None = None,
    start_pose: Pose | None = None,
    compensate: bool = True,
    events: Callable[[float, PlantState], PlantState] | None = None,
    tamper: Callable[[VisionSample], VisionSample] | None = None,
) -> Run:
    """Run ``duration_s``; frames are stamped with capture time (or arrival if not compensate).

    ``events(t, state)`` may return a modified plant state (a robot lifted and put down);
    ``tamper`` may alter a frame before fusion (outliers).
    """
    p = plant or PlantParameters()
    cfg = ControlConfig()
    state = start or PlantState()
    est = OdometryVisionEKF(est_config or EstimatorConfig(), cfg.geometry)
    ctrl = ControlStep(cfg, est)
    ctrl.reset(*encoder_counts(p, state, 2**32 - 5000, 777), 0.0, start_pose)
    out = Run(estimator=est)
    tau_l = tau_r = 0.0
    true_xy: dict[int, tuple[float, float]] = {}
    for k in range(1, round(duration_s / TICK_S) + 1):
        t = k * TICK_S
        state = advance(p, state, tau_l, tau_r, TICK_S)
        if events is not None:
            new = events(t, state)
            if new is not state:  # teleport: wheels do not turn, counts unchanged
                state = new
        vision.capture(t, state.x_m, state.y_m, state.h_rad)
        true_xy[k] = (state.x_m, state.y_m)
        true_xy.pop(k - 2000, None)
        samples = []
        for f in vision.arrived(t):
            tx, ty = true_xy[round(f.capture_time_s / TICK_S)]
            out.vision_err.append(math.hypot(f.x_m - tx, f.y_m - ty))
            stamp = f.capture_time_s if compensate else t
            s = VisionSample(stamp, f.x_m, f.y_m, f.h_rad)
            samples.append(tamper(s) if tamper is not None else s)
        first = samples[0] if samples else None
        o = ctrl.step(
            *encoder_counts(p, state, 2**32 - 5000, 777), t, reference(t, est), vision=first
        )
        for s in samples[1:]:
            est.correct(s)
        tau_l, tau_r = o.torque_left_nm, o.torque_right_nm
        x, y, h = est.pose
        out.times.append(t)
        out.pos_err.append(math.hypot(x - state.x_m, y - state.y_m))
        out.head_err.append(angle_diff(h, state.h_rad))
        out.est_h.append(h)
        if k % 10 == 0:
            out.statuses.append((t, est.status()))
    out.final = state
    return out


def rms(values: list[float]) -> float:
    """Root mean square."""
    return math.sqrt(sum(v * v for v in values) / len(values))


def moved(state: PlantState, dx_m: float, dy_m: float) -> PlantState:
    """The plant picked up and put down ``(dx, dy)`` away."""
    return replace(state, x_m=state.x_m + dx_m, y_m=state.y_m + dy_m)
