"""A recorded lock-step run with every kind of input, shared by the recorder's and the
export's tests."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import protocol
from racbotd.config_file import parse_config
from racbotd.control import VisionSample
from racbotd.daemon.core import SoftCore
from racbotd.flight.recorder import LockstepTap, record_lockstep
from racbotd.motion import Accepted, KickPulse, Refused
from sim.lockstep import Lockstep

DT = 0.001
FRAME_EVERY = 16  # ticks between camera frames (~60 Hz)


def config(**sections: Any) -> Any:
    return parse_config({"estimator": {"clock": {"mode": "fixed", "offset_s": 0.0}}, **sections})


class RecordedRun:
    """A lock-step run recorded from its start, with camera frames of the true pose."""

    def __init__(self, max_file_bytes: int = 1 << 40, sink: Any = None, seed: int = 3) -> None:
        self.config = config()
        self.sim = Lockstep(self.config, seed=seed, localised=False)
        self.tap: LockstepTap = record_lockstep(self.sim, max_file_bytes, sink)
        self.seq = 0
        self.frame_offset_m = 0.0  # added to the camera's x (a relocation)
        self.frames = True

    @property
    def soft(self) -> SoftCore:
        return self.sim.soft

    @property
    def t(self) -> float:
        return self.sim.time_s

    def frame(self) -> protocol.VisionFrame:
        x, y, h = self.sim.robot.plant.pose()
        obs = protocol.Observation(
            robot_id=self.config.robot.id,
            x_m=x + self.frame_offset_m,
            y_m=y,
            heading_rad=math.remainder(h, math.tau),
        )
        k = self.sim.tick_index
        return protocol.VisionFrame(seq=k, frame=k, capture_time_s=self.t, observations=[obs])

    def run(self, duration_s: float, repeat: Any = None, every_s: float = 0.1) -> None:
        period = max(round(every_s / DT), 1)
        for i in range(1, round(duration_s / DT) + 1):
            self.sim.tick()
            if self.frames and self.sim.tick_index % FRAME_EVERY == 0:
                self.sim.vision_frame(self.frame())
            if repeat is not None and i % period == 0:
                self.command(repeat())

    def command(self, message: protocol.Command, source: str = "brain") -> Any:
        return self.sim.command(message, source)

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def velocity(self, speed: float = 0.3, angle: float = 0.0) -> protocol.SetVelocity:
        return protocol.SetVelocity(
            seq=self.next_seq(), stamp_s=self.t, angle_rad=angle, speed_mps=speed
        )

    def save(self, directory: Path) -> list[Path]:
        return [Path(p) for p in self.tap.save(str(directory))]


def eventful(run: RecordedRun) -> None:
    """Every kind of input: a setVelocity stream, a long setTrajectory, a kick (and one
    refused), a card fault cleared by a setPoint, camera frames with a relocation, fused
    samples, a Halt from the control socket, a deadman stop."""
    run.run(0.2)
    assert run.soft.localised
    run.run(0.5, repeat=run.velocity)
    waypoints = [
        protocol.Waypoint(x_m=0.3 + 0.04 * k, y_m=0.08 * math.sin(k / 3.0), vx_mps=0.0, vy_mps=0.0)
        for k in range(24)
    ]
    answer = run.command(
        protocol.SetTrajectory(seq=run.next_seq(), stamp_s=run.t, waypoints=waypoints)
    )
    assert isinstance(answer, Accepted)
    run.run(0.6)
    assert isinstance(
        run.command(protocol.Kick(seq=run.next_seq(), stamp_s=run.t, power=0.5)), KickPulse
    )
    run.run(0.03)
    assert isinstance(
        run.command(protocol.Kick(seq=run.next_seq(), stamp_s=run.t, power=0.5)), Refused
    )
    run.sim.robot.card.inject_fault("write", None, 1)  # the next register write raises
    run.run(0.05)
    assert run.soft.mode == "fault"
    point = protocol.SetPoint(seq=run.next_seq(), stamp_s=run.t, x_m=0.6, y_m=0.3, heading_rad=1.0)
    assert isinstance(run.command(point), Accepted)
    run.run(0.3)
    assert run.soft.mode == "point"
    relocations = run.soft.estimator.relocations
    run.frame_offset_m = 0.4  # the robot was "lifted": every frame 0.4 m off
    run.run(0.3)
    assert run.soft.estimator.relocations > relocations
    for _ in range(3):  # camera poses fused directly (the scenario runner's way)
        x, y, h = run.sim.robot.plant.pose()
        run.sim.fuse(VisionSample(run.t, x + 0.4, y, h))
        run.run(0.016)
    assert isinstance(
        run.command(protocol.Halt(seq=run.next_seq(), stamp_s=run.t), "control"), Accepted
    )
    run.run(0.1)
    assert isinstance(run.command(run.velocity(0.2), "control"), Accepted)  # releases the halt
    run.run(0.8)  # no repeat: the control loop's deadman stops it
    assert run.soft.counters.deadman_stops == 1
