"""Benchmarks of the project, each figure measured next to its floor in the same run.

:func:`run_bench` is ``racbot-sim bench``: the offline figures here (decoder, control step,
EKF, lock-step speed) and the live ones of :mod:`sim.bench_live` (a real daemon on loopback:
loop jitter, Halt latency, ingest, memory, start-up), with each target of issue 9 checked
in ``targets``. Benchmarks are not tests: nothing here asserts a speed (BENCHMARKS.md holds
the figures).
"""

from __future__ import annotations

import math
import platform
import statistics
import time
from collections.abc import Callable

import msgpack

import protocol


def _velocity_stream(count: int) -> bytes:
    """``count`` distinct SetVelocity frames, as the brain would send them."""
    return b"".join(
        protocol.encode_frame(
            protocol.SetVelocity(
                seq=i, stamp_s=i * 0.01, angle_rad=0.001 * (i % 1000), speed_mps=0.3
            )
        )
        for i in range(count)
    )


def decode_rate(frames_per_batch: int = 20_000, batches: int = 7) -> dict[str, float]:
    """Decode + validate rate of SetVelocity frames through ``FrameDecoder`` [messages/s].

    Each batch feeds one buffer of frames and drains it; the median over batches is the
    figure. ``unpack_floor_msgs_per_s`` is msgpack's bare unpack of the same payloads, the
    floor below which no msgpack-based decoder can go.
    """
    stream = _velocity_stream(frames_per_batch)
    payloads = [
        protocol.encode_payload(
            protocol.SetVelocity(seq=i, stamp_s=0.0, angle_rad=0.0, speed_mps=0.3)
        )
        for i in range(frames_per_batch)
    ]
    rates, floors = [], []
    for _ in range(batches):
        decoder = protocol.FrameDecoder()
        start = time.perf_counter()
        decoder.feed(stream)
        decoded = 0
        while decoder.next_message() is not None:
            decoded += 1
        rates.append(decoded / (time.perf_counter() - start))
        start = time.perf_counter()
        for payload in payloads:
            msgpack.unpackb(payload)
        floors.append(frames_per_batch / (time.perf_counter() - start))
    return {
        "decode_msgs_per_s": statistics.median(rates),
        "decode_msgs_per_s_min": min(rates),
        "unpack_floor_msgs_per_s": statistics.median(floors),
    }


def full_step_us(ticks: int = 20_000, latency_s: float = 0.08) -> dict[str, dict[str, float]]:
    """The daemon's whole per-tick work on the simulated register window [us].

    Per tick, timed: latch and read the counters through the HOSTMOT-4 driver, the control
    step with the EKF (odometry predict, planner reference, Kanayama, MRAC, motor block),
    write the PWM words, reload the watchdog; the plant's physics between ticks is not
    timed. ``step_us``: ticks without a camera frame; ``step_vision_us``: ticks that also fuse
    a frame ``latency_s`` late (60 Hz: the replay of the odometry since its capture). The
    robot follows a setVelocity along a slowly turning direction, localised by the frames.
    """
    from racbotd.config import RacbotdConfig
    from racbotd.control import VisionSample
    from racbotd.estimation import OdometryVisionEKF
    from racbotd.motion import MotionPlanner
    from sim.lockstep import LockstepSim

    config = RacbotdConfig()
    estimator = OdometryVisionEKF(config.estimator, config.control.geometry)
    planner = MotionPlanner(config.motion, config.control.kinematic, config.control.geometry)
    sim = LockstepSim(planner, control=config.control, estimator=estimator, seed=1)
    robot, driver, step = sim.robot, sim.driver, sim.step
    history: list[tuple[float, float, float, float]] = []
    plain: list[int] = []
    vision: list[int] = []
    frame_period, next_frame = 1.0 / 60.0, 0.1
    perf = time.perf_counter_ns
    dt = sim.dt_s
    for k in range(1, ticks + 1):
        t = k * dt
        robot.advance(dt)
        history.append((t, *robot.plant.pose()))
        sample = None
        if t >= next_frame + latency_s:
            capture = next(h for h in reversed(history) if h[0] <= next_frame)
            sample = VisionSample(capture[0], capture[1], capture[2], capture[3])
            next_frame += frame_period
            del history[: max(0, len(history) - 400)]
        if k % 500 == 1:
            pose = estimator.pose
            planner.command(
                protocol.SetVelocity(seq=k, stamp_s=t, angle_rad=1e-4 * k, speed_mps=0.3),
                pose,
                t,
            )
        t0 = perf()
        c_l, c_r = driver.latch_and_read_counts()
        out = step.step(c_l, c_r, t, planner.sample(t), vision=sample)
        driver.write_pwm(out.pwm_word_left, out.pwm_word_right)
        driver.reload_watchdog()
        elapsed = perf() - t0
        if k > 1000:  # after localisation and the first ramp
            (vision if sample is not None else plain).append(elapsed)
    return {"step_us": _percentiles_us(plain), "step_vision_us": _percentiles_us(vision)}


def recorder_us(ticks: int = 20_000, snapshots: int = 30) -> dict[str, dict[str, float]]:
    """What the flight recorder adds to the daemon's tick [us] and costs per new file [us].

    A core on the simulated robot drives for 2 s (so the EKF history and the adaptation are
    warm); then ``recorder_tick_us``: one tick record packed (what every tick pays), and
    ``snapshot_us``: the core's snapshot that opens each new file (once per file, ~90 s).
    """
    from racbotd.config import RacbotdConfig
    from racbotd.daemon.backend import open_backend
    from racbotd.daemon.core import RobotCore
    from racbotd.flight.recorder import FlightRecorder

    config = RacbotdConfig()
    backend = open_backend(config)
    assert backend.robot is not None
    core = RobotCore(config, backend.driver)
    core.start(0.0)
    robot, dt = backend.robot, 0.001
    for k in range(1, 2001):
        t = k * dt
        robot.advance(dt)
        if k % 16 == 0:
            x, y, h = robot.plant.pose()
            obs = protocol.Observation(
                robot_id=0, x_m=x, y_m=y, heading_rad=math.remainder(h, math.tau)
            )
            core.vision_frame(
                protocol.VisionFrame(seq=k, frame=k, capture_time_s=t, observations=[obs]), t
            )
        if k % 100 == 0:
            core.command(
                protocol.SetVelocity(seq=k, stamp_s=t, angle_rad=0.0, speed_mps=0.3), "brain", t
            )
        core.tick(t)
    out = core.last_output
    assert out is not None
    recorder = FlightRecorder(config.model_dump(mode="json"), 0, 1 << 40, sink=lambda _c: None)
    recorder.begin_file(2.0, b"")
    perf = time.perf_counter_ns
    records: list[int] = []
    for k in range(ticks):
        t0 = perf()
        recorder.tick(2.0 + k * dt, 1000 + k, 2000 + k, False, False, out)
        records.append(perf() - t0)
    snaps: list[int] = []
    for _ in range(snapshots):
        t0 = perf()
        core.snapshot()
        snaps.append(perf() - t0)
    return {"recorder_tick_us": _percentiles_us(records), "snapshot_us": _percentiles_us(snaps)}


def _percentiles_us(samples_ns: list[int]) -> dict[str, float]:
    ordered = sorted(samples_ns)
    n = len(ordered)
    return {
        "p50": ordered[n // 2] / 1000.0,
        "p99": ordered[min(n - 1, int(0.99 * n))] / 1000.0,
        "max": ordered[-1] / 1000.0,
    }


def run_bench(
    quick: bool = False, progress: Callable[[str], None] | None = None
) -> dict[str, object]:
    """Every figure of ``racbot-sim bench`` in one run (``quick``: shorter, under 90 s)."""
    from racbotd.control._timing import measure_step_us
    from racbotd.estimation._timing import measure_estimator_us
    from sim.bench_live import measure_live
    from sim.lockstep import measure_sim_speed_x

    say = progress or (lambda _text: None)

    def percentiles(figures: dict[str, float]) -> dict[str, float]:
        return {"p50": figures["median_us"], "p99": figures["p99_us"]}

    say("offline: decoder, control step, EKF, lock-step simulation ...")
    frames, batches = (5_000, 5) if quick else (20_000, 9)
    ekf = measure_estimator_us(1_000 if quick else 5_000)
    results: dict[str, object] = {
        "machine": {
            "python": platform.python_version(),
            "cpu": platform.machine(),
            "processor": _cpu_model(),
            "cores": _cores(),
        },
        **decode_rate(frames_per_batch=frames, batches=batches),
        **full_step_us(10_000 if quick else 60_000),
        **recorder_us(10_000 if quick else 50_000),
        "step_no_ekf_us": percentiles(measure_step_us(20_000 if quick else 100_000)),
        "ekf_floor_us": percentiles(ekf["filterpy_floor"]),
        "ekf_predict_us": percentiles(ekf["predict"]),
        "ekf_update_us": percentiles(ekf["update"]),
        "ekf_late_frame_us": percentiles(ekf["frame_latent"]),
        "sim_speed_x": measure_sim_speed_x(3.0 if quick else 10.0),
        **tick_after_sleep_us(1000 if quick else 3000),
    }
    say("live: racbotd, vision and brain on loopback (jitter, Halt, ingest, memory) ...")
    results.update(measure_live(quick=quick))
    results["targets"] = check_targets(results)
    return results


def check_targets(r: dict[str, object]) -> dict[str, dict[str, object]]:
    """Issue 9's targets: each with the measured value, its limit and whether it is met."""

    def p99(key: str) -> float:
        value = r[key]
        assert isinstance(value, dict)
        return float(value["p99"])

    def target(value: float, limit: float, rule: str, higher_is_better: bool = False) -> dict:
        met = value >= limit if higher_is_better else value <= limit
        return {"value": round(value, 3), "limit": round(limit, 3), "rule": rule, "met": met}

    return {
        "step_p99": target(
            p99("step_us"), 2.0 * p99("ekf_floor_us") + 20.0, "<= 2 x ekf floor p99 + 20 us"
        ),
        "jitter_p99": target(
            p99("jitter_us"), 1.5 * p99("timer_floor_us"), "<= 1.5 x timer floor p99, 1 kHz"
        ),
        "overruns_500": target(float(r["overruns_500"]), 0.0, "zero overruns at 500 Hz"),
        "halt_p99": target(p99("halt_ms"), 2.0 * p99("loopback_ms"), "<= 2 x loopback p99"),
        "sim_speed_x": target(float(r["sim_speed_x"]), 20.0, ">= 20", higher_is_better=True),
        "rss_mb": target(float(r["rss_mb"]), 120.0, "<= 120 MiB"),
        "startup_s": target(float(r["startup_s"]), 2.0, "<= 2 s to READY=1"),
    }


def format_bench(r: dict[str, object]) -> str:
    """The human-readable table of a bench run (the JSON is the machine one)."""
    lines = []
    for key, value in r.items():
        if key == "targets" or key == "ingest_steps":
            continue
        if isinstance(value, dict) and "p50" in value:
            shown = "  ".join(f"{k} {v:,.1f}" for k, v in value.items())
        elif isinstance(value, float):
            shown = f"{value:,.0f}" if abs(value) >= 100.0 else f"{value:.2f}"
        else:
            shown = str(value)
        lines.append(f"{key:26s} {shown}")
    targets = r.get("targets")
    if isinstance(targets, dict):
        lines.append("targets:")
        for name, t in targets.items():
            mark = "met" if t["met"] else "MISSED"
            lines.append(f"  {name:14s} {t['value']:>12} vs {t['limit']:<10} {t['rule']}: {mark}")
    return "\n".join(lines)


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _cores() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 0


FIGURE_NOTES: dict[str, str] = {
    "decode_msgs_per_s": "protocol decode + validate, SetVelocity frames [msg/s]",
    "unpack_floor_msgs_per_s": "floor: msgpack's bare unpack of the same payloads [msg/s]",
    "step_us": "daemon tick without a frame: latch/read, step with EKF, PWM, reload [us]",
    "step_vision_us": "the same tick fusing an 80 ms late camera frame [us]",
    "recorder_tick_us": "flight recorder: one tick record packed, added to every tick [us]",
    "snapshot_us": "flight recorder: the core's snapshot opening each file (~90 s) [us]",
    "step_no_ekf_us": "control step alone, dead reckoning [us]",
    "ekf_floor_us": "floor: bare filterpy predict + update [us]",
    "tick_after_sleep_us": "the same tick (plus plant sync) right after a 0.8 ms sleep [us]",
    "tick_after_sleep_pm_qos_us": "the same with /dev/cpu_dma_latency held at 0 [us]",
    "ekf_late_frame_us": "EKF correct() of an 80 ms late frame (rewind, update, replay) [us]",
    "sim_speed_x": "lock-step simulated s per wall s, full step at 1 kHz [x]",
    "jitter_us": "live daemon, 1 kHz tick start - deadline, with vision/brain/telemetry [us]",
    "timer_floor_us": "floor: bare timerfd loop doing nothing else, 1 kHz [us]",
    "overruns": "missed ticks of the live daemon at 1 kHz [ticks]",
    "tick_us": "live daemon at 1 kHz: wake to end of the tick callback (Status counters) [us]",
    "timer_floor_overruns": "floor: missed ticks of the bare timerfd loop, 1 kHz [ticks]",
    "jitter_500_us": "live daemon at 500 Hz [us]",
    "timer_floor_500_us": "floor: bare timerfd loop at 500 Hz [us]",
    "timer_floor_500_overruns": "floor: its missed ticks at 500 Hz [ticks]",
    "overruns_500": "missed ticks at 500 Hz [ticks]",
    "halt_ms": "brain sends Halt over TCP -> PWM registers zero [ms]",
    "loopback_ms": "floor: one-way TCP latency on loopback, same client [ms]",
    "ingest_msgs_per_s": "commands/s taken in while jitter p99 <= 1.5 x floor [msg/s]",
    "rss_mb": "daemon RSS at the end of the 1 kHz phase [MiB]",
    "startup_s": "process start -> READY=1 [s]",
}
"""What each figure of the Markdown table is (BENCHMARKS.md)."""


def format_markdown(r: dict[str, object], command: str) -> str:
    """BENCHMARKS.md: the figures of one run, the machine, the command, the targets."""
    machine = r.get("machine", {})
    assert isinstance(machine, dict)
    lines = [
        "# Benchmarks",
        "",
        f"Written by `{command}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; "
        "rerun it to refresh this file. Machine: "
        f"{machine.get('processor')}, {machine.get('cores')} cores, Python "
        f"{machine.get('python')} (a shared, noisy 2-core VM: figures move between runs; "
        "each is measured next to its floor in the same run).",
        "",
        "| figure | p50 | p99 | max / value | what |",
        "| --- | --- | --- | --- | --- |",
    ]
    for key, note in FIGURE_NOTES.items():
        value = r.get(key)
        if isinstance(value, dict):
            cells = [_fmt(value[q]) if q in value else "" for q in ("p50", "p99", "max")]
        elif isinstance(value, int | float):
            cells = ["", "", _fmt(value)]
        else:
            continue
        lines.append(f"| `{key}` | {' | '.join(cells)} | {note} |")
    targets = r.get("targets")
    if isinstance(targets, dict):
        lines += ["", "| target | measured | limit | met |", "| --- | --- | --- | --- |"]
        for name, t in targets.items():
            met = "yes" if t["met"] else "**no**"
            lines.append(
                f"| {name}: {t['rule']} | {_fmt(t['value'])} | {_fmt(t['limit'])} | {met} |"
            )
    steps = r.get("ingest_steps")
    if isinstance(steps, list) and steps:
        lines += ["", "Ingest steps (brain command rate against a 1 kHz daemon):", ""]
        lines += [
            "| rate [/s] | acked [/s] | jitter p99 [us] | overruns |",
            "| --- | --- | --- | --- |",
        ]
        for step in steps:
            lines.append(
                f"| {step.get('rate')} | {step.get('acked_per_s', 0):,.0f} | "
                f"{step.get('jitter_p99_us', 0):,.0f} | {step.get('overruns')} |"
            )
    lines += ["", ANALYSIS]
    return "\n".join(lines) + "\n"


def _fmt(value: float) -> str:
    """A figure for a table: thousands separated, three significant digits, no exponent."""
    v = float(value)
    if v == int(v) and abs(v) >= 1.0:
        return f"{int(v):,}"
    if abs(v) >= 100.0:
        return f"{v:,.0f}"
    return f"{v:.3g}"


ANALYSIS = """## What holds the missed targets back

Measured with the commands in DAEMON.md ("The control loop"); the figures there come from
the same machine.

- **This machine is the first limit.** The bare timerfd loop, doing nothing at all, misses
  0.3 % to 6 % of its ticks depending on the minute (noisy neighbours on a shared 2-vCPU
  VM: compare `timer_floor_overruns` between runs), so zero overruns at 500 Hz is out of
  reach here whatever the daemon does. The floor runs under the same PM QoS request as the
  daemon (below), which halves its p99: the jitter target is measured against that lower floor.
- **The daemon's tick costs 3-5x more live than hot.** `step_us` (the work in a tight loop)
  is ~20-30 us p50; right after a sleep, as in the live loop, the same tick takes ~100-120 us
  p50 (`tick_after_sleep_us`; caches and branch predictors are cold), and the live daemon's
  tick callback (`tick_us`, its own Status counters) has a p99 near or above 1 ms, so a long
  tick makes the next one late. The long ticks are the ones that fuse a camera frame (60 a
  second; `step_vision_us`: the EKF's replay of the odometry since the capture, filterpy and
  scipy call overhead on 3x3 matrices) and those that build and send Telemetry (a validated
  pydantic model, encoding, a write per client). Deferring them to ticks with enough slack
  was tried and measured no better (their own cost exceeds the slack), so it was not kept.
- **Fixed along the way:** a PM QoS request on `/dev/cpu_dma_latency` while the daemon runs
  (code right after a sleep ran 3-5x slower than hot: compare `tick_after_sleep_us` with
  `tick_after_sleep_pm_qos_us` and `step_us`); a full garbage collection over the start-up
  objects took
  60-75 ms (3x the card's watchdog: the soak saw watchdog trips) and is now avoided with
  `gc.freeze()`; the frame fusion runs after the PWM write; telemetry, the ground-truth feed
  and the status line run in the slack right after a tick, one per tick, instead of at random
  moments that collide with a deadline; loop statistics (a sort of the window) are cached
  for 0.5 s.
- **The step's p99** sits near its limit and flips with the machine's noise: over the session's
  four full runs, `step_us` p99 was 76-136 us against limits of 99-153 us (the bare filterpy
  floor's own p99 moved between 40 and 66 us); the p50 is steady at 21-30 us.
- **Halt** waits for the tick (or the fusion) in progress: the event loop is single-threaded,
  so the p50 is loopback plus ~0.2 ms and the p99 is loopback plus the longest tick. With 30
  samples the p99 is nearly the maximum.
- **RSS** sits at the 120 MiB line: ~45 MiB of it is scipy.stats, imported by filterpy's EKF
  module (`from filterpy.stats import logpdf`), 42 MiB shared libraries; the `hostmot4`
  backend (no simulated plant, no truth feed) measured 118 MiB.
- **Done for the replay:** the EKF's prediction interval went from 10 to 20 ms
  (ESTIMATION.md): half the predicts per late frame, `step_vision_us` p99 from ~600 to ~400 us.
- **Next levers** (not done): SCHED_FIFO and a CPU of its own for the daemon on the robot
  (`systemd/racbotd.service`, commented); the replay's covariance algebra without filterpy's
  per-call overhead; telemetry encoded without building a validated model per message (the
  values are the daemon's own); a reader thread that clears the PWM on Halt without waiting
  for the loop.
"""


def tick_after_sleep_us(ticks: int = 2000, sleep_s: float = 0.0008) -> dict[str, object]:
    """The daemon's tick (plant sync + RobotCore.tick on the simulated card) right after a
    ``sleep_s`` sleep, as in the live loop: without, then with, a PM QoS request on
    /dev/cpu_dma_latency (``scheduler.cpu_dma_latency_us = 0``). The second is absent when
    the device cannot be written (not root)."""
    from racbotd.config_file import parse_config
    from racbotd.daemon.backend import open_backend
    from racbotd.daemon.core import RobotCore
    from racbotd.daemon.service import _hold_cpu_dma_latency

    def run() -> dict[str, float]:
        config = parse_config({"sim": {"truth_url": ""}, "safety": {"require_localised": False}})
        backend = open_backend(config)
        core = RobotCore(config, backend.driver)
        backend.sync(0.0)
        core.start(0.0)
        samples: list[int] = []
        t = 0.0
        for _ in range(ticks):
            time.sleep(sleep_s)
            t += 0.001
            start = time.perf_counter_ns()
            backend.sync(t)
            core.tick(t)
            samples.append(time.perf_counter_ns() - start)
        return _percentiles_us(samples)

    import os

    out: dict[str, object] = {"tick_after_sleep_us": run()}
    fd = _hold_cpu_dma_latency(0)
    if fd is not None:
        try:
            out["tick_after_sleep_pm_qos_us"] = run()
        finally:
            os.close(fd)
    return out
