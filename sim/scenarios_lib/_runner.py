"""One lock-step run of the daemon's real pieces, recorded for the scenario metrics and plots.

The daemon's own two cores in :class:`~sim.lockstep.Lockstep`: timed protocol commands go
through the soft core (its planner compiles them into plans), the hard core's tick runs at
1 kHz on the real HOSTMOT-4 driver over the simulated card and the full motor plant, and the
soft core's EKF fuses a seeded :class:`~sim.vision_model.VisionModel` and hands the tick its
corrections, exactly as in the daemon. The codec is not in the loop here (the demo and the
protocol tests cover it); the commands are the protocol's typed messages.

``open_loop_duty`` is the filter-test's hook: after each tick the step's PWM words are
overwritten (through the same driver) by a fixed duty, so the robot runs on a constant motor
voltage while the step still does odometry and the EKF still fuses vision.

Every run is also kept as a flight :class:`~racbotd.flight.format.Recording`
(:attr:`Trace.recording`), the same object ``racbotctl viz`` loads from a daemon's files, so a
scenario's overview figure is the recording's figure with every panel filled. Cost: each tick
packs its true pose and its tick record (timing, inputs, :class:`~racbotd.control.StepOutput`)
into one ``struct`` of float64 (~1 us, 528 bytes, no Python objects kept alive for the
garbage collector to walk);
the columns are built with numpy at the end. Float64 holds every field exactly (counts are
32-bit, PWM words 16-bit, the mode and flags small integers).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import protocol
from racbotd import __version__
from racbotd.config import RacbotdConfig
from racbotd.control import Pose
from racbotd.control.interfaces import ORIGIN, StepOutput
from racbotd.flight.format import (
    FORMAT_NAME,
    FORMAT_VERSION,
    TICK_FIELDS,
    TICK_INPUT_FIELDS,
    CommandRecord,
    Recording,
    VisionRecord,
    tick_columns,
)
from racbotd.motion import Accepted, KickPulse, Refused
from racbotd.realtime.records import TickRecord
from sim.disturbances import Disturbance
from sim.lockstep import Lockstep
from sim.plant import PlantState
from sim.plant_config import PlantConfig, plant_config_from_control
from sim.vision_model import VisionModel

__all__ = [
    "ONE_COMMAND_DEADMAN_S",
    "TICK_HZ",
    "CameraSettings",
    "Trace",
    "one_command_config",
    "run_lockstep",
]

TICK_HZ = 1000.0
"""Control rate [Hz]: the daemon's 1 kHz target."""
TRUTH_HZ = 50.0
"""Rate of the recording's true-pose samples [Hz] (the simulated daemon's ``G`` records)."""
ROBOT_ID = 0
"""The recorded robot's id (the camera frames carry this robot's observation only)."""

_TRUE_FIELDS = ("t_s", "x_m", "y_m", "h_rad", "v_mps", "w_radps")
"""Per tick, before the tick record: the tick time and the true state."""
_TICK_ROW = struct.Struct(f"<{len(_TRUE_FIELDS) + len(TICK_INPUT_FIELDS) + len(TICK_FIELDS)}d")
"""One tick as packed during the run: true state, then the tick record laid out as a ``T``
record (TickTiming, TickInputs, StepOutput)."""
_REC = len(_TRUE_FIELDS)
"""Column of the tick record's first field in a packed tick."""


ONE_COMMAND_DEADMAN_S = 60.0
"""safety.command_timeout_s of the scenarios that send one setVelocity per motion, as the
paper's figures do: a brain streams setVelocity and the control loop's deadman (0.5 s by
default) stops an unrepeated one, so these runs lengthen it past their duration."""


def one_command_config(config: RacbotdConfig | None = None) -> RacbotdConfig:
    """``config`` (default: the default) with the deadman of :data:`ONE_COMMAND_DEADMAN_S`."""
    base = config if config is not None else RacbotdConfig()
    safety = base.safety.model_copy(update={"command_timeout_s": ONE_COMMAND_DEADMAN_S})
    return base.model_copy(update={"safety": safety})


@dataclass(frozen=True)
class CameraSettings:
    """The overhead camera of a run (see :class:`~sim.vision_model.VisionModel`)."""

    position_std_m: float = 0.003
    heading_std_rad: float = math.radians(1.5)
    latency_s: float = 0.08
    frame_period_s: float = 1.0 / 60.0
    blackout_s: tuple[float, float] | None = None


@dataclass
class Trace:
    """Every tick of a run as arrays (time [s], true pose, estimate, reference, ...)."""

    t_s: np.ndarray
    x_m: np.ndarray  # true pose
    y_m: np.ndarray
    h_rad: np.ndarray
    v_mps: np.ndarray  # true twist
    w_radps: np.ndarray
    est_x_m: np.ndarray  # the step's estimate (EKF)
    est_y_m: np.ndarray
    est_h_rad: np.ndarray
    ref_x_m: np.ndarray  # the planner's reference (a point target's position in point mode)
    ref_y_m: np.ndarray
    ref_v_mps: np.ndarray
    mass_kg: np.ndarray  # adaptive estimates
    inertia_kgm2: np.ndarray
    vision_t_s: np.ndarray  # capture time of every frame that arrived
    vision_x_m: np.ndarray
    vision_y_m: np.ndarray
    vision_h_rad: np.ndarray
    vision_true_x_m: np.ndarray  # the true pose at each frame's capture
    vision_true_y_m: np.ndarray
    commands_refused: int = 0
    faults: int = 0
    plant: PlantConfig | None = None
    notes: list[str] = field(default_factory=list)
    recording: Recording | None = None
    """The run as a flight recording (every tick's inputs and StepOutput, the camera frames
    that arrived, the true pose at 50 Hz, the commands): what the overview figure draws."""

    def overview(self, title: str) -> Recording:
        """:attr:`recording`, titled ``title`` (which of the scenario's runs it is): what a
        scenario hands to ``ScenarioResult.overview``."""
        if self.recording is None:
            raise ValueError("this trace keeps no recording")
        self.recording.header["title"] = title
        return self.recording


def run_lockstep(
    duration_s: float,
    seed: int,
    *,
    script: Sequence[tuple[float, protocol.Command]] = (),
    start: Pose = ORIGIN,
    config: RacbotdConfig | None = None,
    plant: PlantConfig | None = None,
    schedule: Sequence[Disturbance] = (),
    camera: CameraSettings | None = None,
    open_loop_duty: tuple[float, float] | None = None,
    commander: Callable[[float, StepOutput], protocol.Command | None] | None = None,
    stop_when: Callable[[], bool] | None = None,
) -> Trace:
    """Run ``duration_s`` of simulated time; ``script`` holds (time [s], command) pairs in
    time order; ``camera=None`` means no vision at all (odometry only). ``commander`` is
    asked after every tick (its time and output) for a command to send then (a calibration's
    :class:`~racbotd.calibration.runner.ProgramRunner`); ``stop_when``: the run ends early,
    at a whole half second, once it returns True."""
    config = config if config is not None else RacbotdConfig()
    plant = plant if plant is not None else plant_config_from_control(config.control)
    model: VisionModel | None = None
    if camera is not None:
        model = VisionModel(
            seed,
            position_std_m=camera.position_std_m,
            heading_std_rad=camera.heading_std_rad,
            latency_s=camera.latency_s,
            frame_period_s=camera.frame_period_s,
        )
        model.blackout = camera.blackout_s
    pending = list(script)
    packed: list[bytes] = []  # one _TICK_ROW per tick
    vision: list[tuple[float, float, float, float, float]] = []  # capture, x, y, h, receive
    commands: list[CommandRecord] = []
    refused = 0
    full_scale = config.control.motor.pwm_full_scale_count
    override = (
        None
        if open_loop_duty is None
        else (round(open_loop_duty[0] * full_scale), round(open_loop_duty[1] * full_scale))
    )
    pack = _TICK_ROW.pack

    def on_tick(_tick: int, record: TickRecord, truth: PlantState) -> None:
        nonlocal refused
        inputs, out = record.inputs, record.output
        now = inputs.time_s
        if model is not None:
            sample, frames = model.observe(now, truth.x_m, truth.y_m, truth.h_rad)
            vision.extend((f.capture_time_s, f.x_m, f.y_m, f.h_rad, now) for f in frames)
            if sample is not None:
                sim.fuse(sample)
        while pending and pending[0][0] <= now:
            message = pending.pop(0)[1]
            result = sim.command(message)
            refused += isinstance(result, Refused)
            commands.append(_command_record(now, message, result))
        if commander is not None:
            message = commander(now, out)
            if message is not None:
                result = sim.command(message)
                refused += isinstance(result, Refused)
                commands.append(_command_record(now, message, result))
        if override is not None:
            sim.driver.write_pwm(*override)
        packed.append(
            pack(
                now,
                truth.x_m,
                truth.y_m,
                truth.h_rad,
                truth.v_mps,
                truth.w_radps,
                *record.timing,
                *inputs,
                *out,
            )
        )

    sim = Lockstep(
        config,
        plant=plant,
        schedule=schedule,
        start=start,
        seed=seed,
        on_tick=on_tick,
    )
    if stop_when is None:
        sim.run(duration_s, record=False)
    else:
        chunk_s, run_s = 0.5, 0.0
        while run_s < duration_s - 1e-9 and not stop_when():
            sim.run(min(chunk_s, duration_s - run_s), record=False)
            run_s += chunk_s
    a = np.frombuffer(b"".join(packed), dtype=float).reshape(-1, _TICK_ROW.size // 8)
    packed.clear()  # the bytes are in `a` now
    recording = _recording(a, vision, commands, override, full_scale, config, seed, duration_s)
    ticks = recording.ticks
    vis = np.asarray(vision, dtype=float).reshape(-1, 5)
    # A frame is captured on a tick (the hook runs after the tick), whose true pose is row k-1.
    idx = np.clip(np.rint(vis[:, 0] * TICK_HZ).astype(int) - 1, 0, len(a) - 1)
    return Trace(
        *(a[:, i].copy() for i in range(len(_TRUE_FIELDS))),
        ticks["x_m"],
        ticks["y_m"],
        ticks["h_rad"],
        ticks["ref_x_m"],
        ticks["ref_y_m"],
        ticks["ref_v_mps"],
        ticks["mass_kg"],
        ticks["inertia_kgm2"],
        *(vis[:, i] for i in range(4)),
        a[idx, 1],
        a[idx, 2],
        commands_refused=refused,
        faults=int(np.count_nonzero(ticks["fault"])),
        plant=plant,
        recording=recording,
    )


def _command_record(
    time_s: float, message: protocol.Command, result: Accepted | KickPulse | Refused
) -> CommandRecord:
    """A scripted command as the daemon's recorder keeps it (source: the brain)."""
    if isinstance(result, Refused):
        return CommandRecord(
            time_s, "brain", message.model_dump(exclude_none=True), "refused", result.code
        )
    return CommandRecord(time_s, "brain", message.model_dump(exclude_none=True), "ack", None)


def _recording(
    a: np.ndarray,
    vision: list[tuple[float, float, float, float, float]],
    commands: list[CommandRecord],
    override: tuple[int, int] | None,
    full_scale: int,
    config: RacbotdConfig,
    seed: int,
    duration_s: float,
) -> Recording:
    """The run's :class:`Recording` from its packed ticks ``a`` (see :data:`_TICK_ROW`)."""
    n = len(a)
    # The packed tick record is laid out as a T record after its kind (NaN timing: no loop).
    ticks = tick_columns(a[:, _REC:], first=0)
    note = f"racbot-sim lock-step run, seed {seed}, {duration_s:g} s"
    if override is not None:
        # What the motors got: the step's own words were overwritten on the card each tick.
        for side, word in zip(("left", "right"), override, strict=True):
            ticks[f"pwm_word_{side}"] = np.full(n, word, dtype=np.int64)
            ticks[f"duty_{side}"] = np.full(n, word / full_scale)
        note += f"; open loop, PWM words {override[0]}, {override[1]} (the step's discarded)"
    step = max(1, round(TICK_HZ / TRUTH_HZ))
    keep = np.arange(0, n, step)
    if n and keep[-1] != n - 1:
        keep = np.append(keep, n - 1)
    header: dict[str, Any] = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "racbotd_version": __version__,
        "robot_id": ROBOT_ID,
        "run_id": f"lockstep-seed{seed}",
        "file_index": 0,
        "created_unix_s": 0.0,
        "config": config.model_dump(mode="json"),
        "note": note,  # how it was run; a scenario adds a "title": which of its runs it is
    }
    return Recording(
        header=header,
        files=[],
        ticks=ticks,
        commands=commands,
        vision=[_vision_record(i, frame) for i, frame in enumerate(vision)],
        truth=a[keep, :4].copy(),
    )


def _vision_record(index: int, frame: tuple[float, float, float, float, float]) -> VisionRecord:
    """One arrived camera frame as the daemon records it (this robot's observation only)."""
    capture_s, x_m, y_m, h_rad, receive_s = frame
    wire = {
        "type": "VisionFrame",
        "seq": index,
        "frame": index,
        "capture_time_s": capture_s,
        "observations": [{"robot_id": ROBOT_ID, "x_m": x_m, "y_m": y_m, "heading_rad": h_rad}],
    }
    return VisionRecord(receive_s, wire, (x_m, y_m, h_rad))
