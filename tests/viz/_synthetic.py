"""Synthetic runs for the visualiser's tests: a robot driving a circle, as a recording file
written in the documented format (racbotd/flight/format.py) or as Telemetry messages."""

from __future__ import annotations

import math
from pathlib import Path

import msgpack
import numpy as np

import protocol
from racbotd.control.interfaces import StepMode
from racbotd.flight.format import FORMAT_NAME, FORMAT_VERSION, TICK_FIELDS, TICK_INPUT_FIELDS

CIRCLE_CENTRE_M = (0.5, -0.25)
CIRCLE_RADIUS_M = 0.6
CIRCLE_PERIOD_S = 8.0
TICK_HZ = 200.0


def circle_pose(t_s: float) -> tuple[float, float, float]:
    """The robot on the circle, counter-clockwise, heading along the tangent."""
    phase = 2.0 * math.pi * t_s / CIRCLE_PERIOD_S
    cx, cy = CIRCLE_CENTRE_M
    x = cx + CIRCLE_RADIUS_M * math.cos(phase)
    y = cy + CIRCLE_RADIUS_M * math.sin(phase)
    return x, y, math.remainder(phase + math.pi / 2.0, math.tau)


def _header() -> dict:
    return {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "racbotd_version": "test",
        "robot_id": 0,
        "run_id": "00ff",
        "file_index": 0,
        "created_unix_s": 1.0,
        "config": {},
    }


def _tick(t_s: float, noise: np.ndarray) -> list:
    x, y, h = circle_pose(t_s)
    speed = 2.0 * math.pi * CIRCLE_RADIUS_M / CIRCLE_PERIOD_S
    w = 2.0 * math.pi / CIRCLE_PERIOD_S
    values = dict.fromkeys(TICK_FIELDS, 0.0)
    values.update(
        pwm_word_left=6000,
        pwm_word_right=7000,
        time_s=t_s,
        dt_s=1.0 / TICK_HZ,
        mode=int(StepMode.TRACK),
        x_m=x + float(noise[0]),
        y_m=y + float(noise[1]),
        h_rad=h,
        ref_x_m=x,
        ref_y_m=y,
        ref_h_rad=h,
        ref_v_mps=speed,
        ref_w_radps=w,
        x_e_m=float(noise[0]),
        y_e_m=float(noise[1]),
        v_mps=speed,
        w_radps=w,
        wheel_speed_left_mps=speed - 0.075 * w,
        wheel_speed_right_mps=speed + 0.075 * w,
        mass_kg=1.5 + 0.2 * (1.0 - math.exp(-t_s)),
        inertia_kgm2=0.006,
        actuator_scale=1.0,
        velocity_limited=False,
        saturated=False,
        adaptation_frozen=False,
        fault=False,
    )
    inputs = dict.fromkeys(TICK_INPUT_FIELDS, 0)
    inputs.update(deadline_s=t_s, time_s=t_s, watchdog_tripped=False, outputs_held=False)
    return ["T", *inputs.values(), *(values[name] for name in TICK_FIELDS)]


def write_circle_recording(path: Path, duration_s: float = CIRCLE_PERIOD_S) -> Path:
    """One recording file: ticks, camera frames, truth and a command of a circle run."""
    rng = np.random.default_rng(7)
    with path.open("wb") as handle:
        handle.write(msgpack.packb(_header()))
        handle.write(
            msgpack.packb(
                ["C", 0.0, "brain", {"type": "SetTrajectory", "seq": 1}, "ack", None, None]
            )
        )
        for k in range(int(duration_s * TICK_HZ) + 1):
            t = k / TICK_HZ
            handle.write(msgpack.packb(_tick(t, rng.normal(0.0, 0.002, 2))))
            if k % 4 == 0:
                x, y, h = circle_pose(t)
                handle.write(msgpack.packb(["G", t, x, y, h]))
            if k % 12 == 0:
                x, y, h = circle_pose(t - 0.05)
                obs = {"robot_id": 0, "x_m": x, "y_m": y, "heading_rad": h}
                frame = {
                    "type": "VisionFrame",
                    "seq": k,
                    "frame": k,
                    "capture_time_s": t,
                    "observations": [obs],
                }
                handle.write(msgpack.packb(["V", t, frame]))
    return path


def write_empty_recording(path: Path, header_only: bool = False) -> Path:
    """A recording without a trajectory: the core started and a command was refused, then
    the daemon stopped before its first tick (or, ``header_only``, not even that)."""
    data = msgpack.packb(_header())
    if not header_only:
        data += msgpack.packb(["B", 0.0, 0, 0])
        message = {"type": "SetPoint", "seq": 1, "stamp_s": 0.0, "x_m": 0.0, "y_m": 0.0}
        data += msgpack.packb(["C", 0.0, "brain", message, "refused", "not_localised", None])
    path.write_bytes(data)
    return path


def circle_telemetry(n: int = 40, rate_hz: float = 10.0) -> list[protocol.Telemetry]:
    """Telemetry of the circle run, with every optional field the visualiser draws."""
    out = []
    for k in range(n):
        t = k / rate_hz
        x, y, h = circle_pose(t)
        pose = protocol.Pose(x_m=x, y_m=y, heading_rad=h)
        ahead = [circle_pose(t + 0.1 * j) for j in range(1, 11)]
        out.append(
            protocol.Telemetry(
                seq=k,
                stamp_s=100.0 + t,
                mode="trajectory",
                localised=True,
                pose=pose,
                covariance=[4e-4, 1e-4, 0.0, 2e-4, 0.0, 1e-3],
                v_mps=0.47,
                w_radps=0.78,
                reference=pose,
                tracking_error=protocol.TrackingError(x_m=0.001, y_m=-0.002, heading_rad=0.01),
                mass_kg=1.5,
                inertia_kgm2=0.006,
                pwm=[6000, 7000],
                faults=[],
                links={"brain": "up", "vision": "up", "control": "up"},
                estimator="fused",
                vision_age_s=0.05,
                v_d_mps=0.47,
                w_d_radps=0.78,
                vision_pose=protocol.Pose(x_m=x + 0.004, y_m=y, heading_rad=h),
                virtual_points=[protocol.Point(x_m=px, y_m=py) for px, py, _ in ahead],
                true_pose=protocol.Pose(x_m=x + 0.002, y_m=y, heading_rad=h),
            )
        )
    return out


def _shifted(pose: protocol.Pose | None, dx: float, dy: float) -> protocol.Pose | None:
    if pose is None:
        return None
    return pose.model_copy(update={"x_m": pose.x_m + dx, "y_m": pose.y_m + dy})


def team_offset_m(robot_id: int) -> tuple[float, float]:
    """Where robot ``robot_id``'s circle is moved to: 1.6 m apart, five to a row."""
    return -3.2 + 1.6 * (robot_id % 5), 1.4 - 2.0 * (robot_id // 5)


def team_telemetry(
    robot_id: int, n: int = 40, rate_hz: float = 10.0, start_s: float = 100.0
) -> list[protocol.Telemetry]:
    """Robot ``robot_id`` of a team: the circle run moved by :func:`team_offset_m`, from
    ``start_s`` on its clock, with loop statistics (and a fault on robot 1)."""
    dx, dy = team_offset_m(robot_id)
    loop = protocol.LoopStats(
        rate_hz=200.0,
        ticks=4000,
        overruns=robot_id,
        jitter_p50_us=20.0,
        jitter_p99_us=100.0 + robot_id,
        jitter_max_us=400.0,
    )
    out = []
    for tel in circle_telemetry(n, rate_hz):
        out.append(
            tel.model_copy(
                update={
                    "stamp_s": tel.stamp_s - 100.0 + start_s,
                    "pose": _shifted(tel.pose, dx, dy),
                    "reference": _shifted(tel.reference, dx, dy),
                    "vision_pose": _shifted(tel.vision_pose, dx, dy),
                    "true_pose": _shifted(tel.true_pose, dx, dy),
                    "virtual_points": [
                        protocol.Point(x_m=p.x_m + dx, y_m=p.y_m + dy)
                        for p in tel.virtual_points or []
                    ],
                    "loop": loop,
                    "faults": ["encoder_left: no pulses for 0.5 s"] if robot_id == 1 else [],
                }
            )
        )
    return out
