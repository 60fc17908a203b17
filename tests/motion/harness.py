"""Closed-loop harness of the motion tests: the daemon's cores in Lockstep (full motor plant).

Commands are handed to the soft core at their scripted times, after the tick of that time,
as the daemon does from its receiving callback: the planner compiles them with the EKF's
pose and the tick's measured twist, and the control loop takes the plan at its next tick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from racbotd.config import RacbotdConfig
from racbotd.control import Pose, VisionSample
from racbotd.control.interfaces import ORIGIN
from racbotd.motion import Accepted, KickPulse, MotionPlanner, Refused
from racbotd.realtime.records import TickRecord
from sim.lockstep import Lockstep, LockstepResult
from sim.plant import PlantState
from sim.vision_model import VisionModel


@dataclass
class Run:
    """A finished closed-loop run."""

    result: LockstepResult
    planner: MotionPlanner
    answers: list[tuple[float, Accepted | KickPulse | Refused]] = field(default_factory=list)
    times: dict[float, tuple[float, ...]] = field(default_factory=dict)  # waypoint times


def run_commands(
    script: list[tuple[float, object]],
    duration_s: float,
    start: Pose = ORIGIN,
    ekf: bool = False,
    seed: int = 1,
) -> Run:
    """Run ``script`` ((time, message) pairs) for ``duration_s`` on the lock-step simulator;
    ``ekf``: a noisy, 80 ms late 60 Hz camera for the EKF (else odometry only)."""
    pending = sorted(script, key=lambda c: c[0])
    answers: list[tuple[float, Accepted | KickPulse | Refused]] = []
    times: dict[float, tuple[float, ...]] = {}
    camera = VisionModel(seed, latency_s=0.08) if ekf else None

    def on_tick(_k: int, record: TickRecord, truth: PlantState) -> None:
        now = record.inputs.time_s
        if camera is not None:
            camera.capture(now, truth.x_m, truth.y_m, truth.h_rad)
            frames = camera.arrived(now)
            if frames:
                f = max(frames, key=lambda fr: fr.capture_time_s)
                sim.fuse(VisionSample(f.capture_time_s, f.x_m, f.y_m, f.h_rad))
        while pending and pending[0][0] <= now + 1e-9:
            _, msg = pending.pop(0)
            answers.append((now, sim.command(msg)))  # type: ignore[arg-type]
            times[now] = sim.soft.planner.waypoint_times_s

    # One command per motion, not a brain's stream: no deadman (tested in tests/daemon).
    config = RacbotdConfig.model_validate({"safety": {"command_timeout_s": 60.0}})
    sim = Lockstep(config, start=start, seed=seed, on_tick=on_tick)
    result = sim.run(duration_s)
    return Run(result, sim.soft.planner, answers, times)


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
