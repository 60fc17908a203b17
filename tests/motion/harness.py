"""Closed-loop harness of the motion tests: MotionPlanner + LockstepSim (full motor plant).

Commands are handed to the planner at their scripted times with the step's own pose estimate
and measured twist, as the daemon will do from its receiving callback.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from racbotd.config import RacbotdConfig
from racbotd.control import Pose, Reference, StepOutput, VisionSample
from racbotd.control.interfaces import ORIGIN
from racbotd.estimation import OdometryVisionEKF
from racbotd.motion import Accepted, MotionPlanner, Refused
from sim.lockstep import LockstepResult, LockstepSim
from sim.plant import PlantState
from sim.vision_model import VisionModel


@dataclass
class Run:
    """A finished closed-loop run."""

    result: LockstepResult
    planner: MotionPlanner
    answers: list[tuple[float, Accepted | Refused]] = field(default_factory=list)
    times: dict[float, tuple[float, ...]] = field(default_factory=dict)  # waypoint times


class _Scripted:
    def __init__(self, planner: MotionPlanner, script: list[tuple[float, object]], start: Pose):
        self.planner = planner
        self.pending = sorted(script, key=lambda c: c[0])
        self.last: StepOutput | None = None
        self.start = start
        self.run = Run(None, planner)  # type: ignore[arg-type]

    def sample(self, time_s: float) -> Reference:
        while self.pending and self.pending[0][0] <= time_s + 1e-9:
            _, msg = self.pending.pop(0)
            o = self.last
            pose = Pose(o.x_m, o.y_m, o.h_rad) if o is not None else self.start
            vel = (o.v_mps, o.w_radps) if o is not None and math.isfinite(o.v_mps) else (0, 0)
            answer = self.planner.command(msg, pose, time_s, vel)
            self.run.answers.append((time_s, answer))
            self.run.times[time_s] = self.planner.waypoint_times_s
        return self.planner.sample(time_s)

    def on_tick(self, tick: int, out: StepOutput, truth: PlantState) -> None:
        self.last = out


def run_commands(
    script: list[tuple[float, object]],
    duration_s: float,
    start: Pose = ORIGIN,
    ekf: bool = False,
    seed: int = 1,
) -> Run:
    """Run ``script`` ((time, message) pairs) for ``duration_s`` on the lock-step simulator;
    ``ekf``: the EKF with a noisy, 80 ms late 60 Hz camera instead of dead reckoning."""
    cfg = RacbotdConfig()
    planner = MotionPlanner(cfg.motion, cfg.control.kinematic, cfg.control.geometry)
    scripted = _Scripted(planner, script, start)
    estimator = observe = None
    if ekf:
        estimator = OdometryVisionEKF(cfg.estimator, cfg.control.geometry)
        camera = VisionModel(seed, latency_s=0.08)

        def observe(time_s, truth, _step):
            camera.capture(time_s, truth.x_m, truth.y_m, truth.h_rad)
            frames = camera.arrived(time_s)
            if not frames:
                return None
            f = max(frames, key=lambda fr: fr.capture_time_s)
            return VisionSample(f.capture_time_s, f.x_m, f.y_m, f.h_rad)

    sim = LockstepSim(
        scripted,
        control=cfg.control,
        start=start,
        seed=seed,
        estimator=estimator,
        observe=observe,
        on_tick=scripted.on_tick,
    )
    scripted.run.result = sim.run(duration_s)
    return scripted.run


def heading_settle_time_s(
    truth: list[tuple[float, float, float, float]],
    after_s: float,
    heading_rad: float,
    tol_rad: float,
) -> float:
    """Time after ``after_s`` from which the true heading stays within ``tol_rad`` of
    ``heading_rad`` until the end of ``truth`` (inf if it never does)."""
    settle = math.inf
    for t, _, _, h in reversed(truth):
        if t < after_s:
            break
        if abs(math.remainder(h - heading_rad, math.tau)) > tol_rad:
            break
        settle = t - after_s
    return settle
