"""Benchmarks of the project, each figure measured next to its floor in the same run.

:func:`run_bench` is ``racbot-sim bench``: the in-process figures here (the decoder; the
daemon's own tick, :meth:`HardCore.tick`, and its soft side's per-record and per-frame work
on the in-process card model through :class:`sim.lockstep.Lockstep`; the EKF; lock-step
speed) and the live ones of :mod:`sim.bench_live` (the simulated card, vision, a real
two-process racbotd and the brain on loopback: loop jitter and missed ticks against a bare
timerfd floor at the same SCHED_FIFO priority, alone and beside a CPU hog; the control
loop's tick, Halt latency, ingest, memory, CPU, start-up), with each target of the issue
checked in ``targets``. Benchmarks are not tests: nothing here asserts a speed
(BENCHMARKS.md holds the figures).
"""

from __future__ import annotations

import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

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


def _timed(samples: list[int], fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` wrapped to append its wall time [ns] to ``samples`` at each call."""
    perf = time.perf_counter_ns

    def timed(*args: Any) -> Any:
        t0 = perf()
        result = fn(*args)
        samples.append(perf() - t0)
        return result

    return timed


def daemon_tick_us(ticks: int = 20_000, latency_s: float = 0.08) -> dict[str, dict[str, float]]:
    """The daemon's own per-tick code on the in-process card model [us] (``sim.lockstep``).

    A :class:`~sim.lockstep.Lockstep` run (both cores, the HOSTMOT-4 driver over the
    register model, the plant) follows a setVelocity along a slowly turning direction,
    localised by a 60 Hz camera whose frames are fused ``latency_s`` late. Timed, each call
    on its own (the plant's physics between ticks is not), after the first second:

    - ``step_us``: :meth:`HardCore.tick` (the control loop's tick: take the offers, latch
      and read the counters, the control step, PWM, watchdog) on ticks that take no new
      correction; ``step_vision_us``: the same on the ticks that take a fresh one (the tick
      after a frame was fused);
    - ``soft_tick_us``: :meth:`SoftCore.on_tick` (the soft side's work per tick record: the
      EKF's propagation on the tick's travels);
    - ``soft_frame_us``: :meth:`SoftCore.fuse` of a late frame (the EKF's rewind, update and
      replay of the odometry since the capture; the correction sent);
    - ``recorder_tick_us``: the flight recorder packing one tick record (the soft side pays
      it per record).
    """
    from racbotd.control import VisionSample
    from racbotd.flight.recorder import FlightRecorder
    from sim.lockstep import Lockstep

    sim = Lockstep(seed=1)
    hard, soft = sim.hard, sim.soft
    plain: list[int] = []
    fresh: list[int] = []
    soft_ticks: list[int] = []
    frames: list[int] = []
    records: list[int] = []
    tick_samples: list[int] = []
    hard.tick = _timed(tick_samples, hard.tick)  # type: ignore[method-assign]
    soft.on_tick = _timed(soft_ticks, soft.on_tick)  # type: ignore[method-assign]
    soft.fuse = _timed(frames, soft.fuse)  # type: ignore[method-assign]
    recorder = FlightRecorder({}, 0, 1 << 40, sink=lambda _chunk: None)
    recorder.begin_file(0.0, {"hard": None, "soft": None})
    history: list[tuple[float, float, float, float]] = []
    frame_period, next_frame = 1.0 / 60.0, 0.1
    warm = 1000  # ticks: localisation, the first ramp
    perf = time.perf_counter_ns
    correction_id = hard.correction_id
    for k in range(1, ticks + 1):
        t = k * sim.dt_s
        if k % 500 == 1:
            sim.command(protocol.SetVelocity(seq=k, stamp_s=t, angle_rad=1e-4 * k, speed_mps=0.3))
        record = sim.tick()
        t0 = perf()
        recorder.tick(record)
        records.append(perf() - t0)
        took_correction = hard.correction_id != correction_id
        correction_id = hard.correction_id
        if k > warm:
            (fresh if took_correction else plain).append(tick_samples[-1])
        history.append((t, *sim.robot.plant.pose()))
        if t >= next_frame + latency_s:
            capture = next(h for h in reversed(history) if h[0] <= next_frame)
            sim.fuse(VisionSample(capture[0], capture[1], capture[2], capture[3]))
            next_frame += frame_period
            del history[: max(0, len(history) - 400)]
    return {
        "step_us": _percentiles_us(plain),
        "step_vision_us": _percentiles_us(fresh),
        "soft_tick_us": _percentiles_us(soft_ticks[warm:]),
        "soft_frame_us": _percentiles_us(frames[10:]),
        "recorder_tick_us": _percentiles_us(records[warm:]),
    }


def _percentiles_us(samples_ns: list[int]) -> dict[str, float]:
    ordered = sorted(samples_ns)
    n = len(ordered)
    return {
        "p50": ordered[n // 2] / 1000.0,
        "p99": ordered[min(n - 1, int(0.99 * n))] / 1000.0,
        "max": ordered[-1] / 1000.0,
    }


def run_bench(
    quick: bool = False, progress: Callable[[str], None] | None = None, smoke: bool = False
) -> dict[str, object]:
    """Every figure of ``racbot-sim bench`` in one run (``quick``: shorter, ~100 s;
    ``smoke``: the fewest repetitions, ~30 s, to check that the bench works: its figures
    are too few to report)."""
    from racbotd.estimation._timing import measure_estimator_us
    from sim.bench_live import measure_live
    from sim.lockstep import measure_sim_speed_x
    from sim.netns import measure_network

    say = progress or (lambda _text: None)

    def percentiles(figures: dict[str, float]) -> dict[str, float]:
        return {"p50": figures["median_us"], "p99": figures["p99_us"], "max": figures["max_us"]}

    started = time.monotonic()
    say("in-process: decoder, the daemon's tick (lock-step), EKF, lock-step speed ...")
    # Repetitions (full, quick, smoke): decoder frames and batches, EKF updates, lock-step
    # ticks, lock-step seconds, ticks after a sleep.
    size = 2 if smoke else 1 if quick else 0
    frames, batches = ((20_000, 9), (5_000, 5), (2_000, 3))[size]
    ekf = measure_estimator_us((5_000, 1_000, 300)[size])
    results: dict[str, object] = {
        "machine": _machine(),
        **decode_rate(frames_per_batch=frames, batches=batches),
        **daemon_tick_us((60_000, 10_000, 3_000)[size]),
        "ekf_floor_us": percentiles(ekf["filterpy_floor"]),
        "ekf_predict_us": percentiles(ekf["predict"]),
        "ekf_update_us": percentiles(ekf["update"]),
        "ekf_late_frame_us": percentiles(ekf["frame_latent"]),
        "sim_speed_x": measure_sim_speed_x((10.0, 3.0, 1.0)[size]),
        **tick_after_sleep_us((3000, 1000, 300)[size]),
    }
    results["in_process_s"] = round(time.monotonic() - started, 1)
    if smoke:
        live = measure_live(
            quick=True,
            phase_s=1.0,
            cpu_s=1.0,
            halts=10,
            step_s=1.0,
            rates=(500, 2000),
            extra_starts=0,
            progress=say,
        )
    else:
        live = measure_live(quick=quick, progress=say)
    results.update(live)
    network_s, network_rounds = ((8.0, 3), (4.0, 1), (1.0, 1))[size]
    results.update(
        measure_network(network_s, network_rounds, progress=say, across_namespaces=not smoke)
    )
    results["bench_s"] = round(time.monotonic() - started, 1)
    results["targets"] = check_targets(results)
    return results


def _machine() -> dict[str, object]:
    """What the figures were measured on (the kernel's preemption model matters: with
    ``none``, a SCHED_FIFO task waits for a busy kernel path to end)."""
    return {
        "python": platform.python_version(),
        "cpu": platform.machine(),
        "processor": _cpu_model(),
        "cores": _cores(),
        "kernel": platform.release(),
        "preempt": _preempt_model(),
        "sched_rt_runtime_us": _read_int("/proc/sys/kernel/sched_rt_runtime_us"),
    }


def _preempt_model() -> str:
    """The kernel's preemption model: /sys/kernel/debug/sched/preempt (the one in force,
    in parentheses) or the boot log's ``Dynamic Preempt:`` line; "unknown" otherwise."""
    import re
    import subprocess

    try:
        text = Path("/sys/kernel/debug/sched/preempt").read_text()
        found = re.search(r"\((\w+)\)", text)
        if found:
            return found.group(1)
    except OSError:
        pass
    try:
        log = subprocess.run(["dmesg"], capture_output=True, text=True, timeout=5).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    found = re.search(r"Dynamic Preempt: (\w+)", log)
    return found.group(1) if found else "unknown"


def _read_int(path: str) -> int | None:
    try:
        return int(Path(path).read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


HARD_TICK_P99_LIMIT_US = 250.0
"""The control loop's tick p99 limit (the soak's rule too)."""


def check_targets(r: dict[str, object]) -> dict[str, dict[str, object]]:
    """The issue's targets: each with the measured value, its limit and whether it is met."""

    def p99(key: str) -> float:
        value = r[key]
        assert isinstance(value, dict)
        return float(value["p99"])

    def number(key: str) -> float:
        value = r[key]
        assert isinstance(value, int | float)
        return float(value)

    def target(value: float, limit: float, rule: str, higher_is_better: bool = False) -> dict:
        met = value >= limit if higher_is_better else value <= limit
        return {"value": round(value, 3), "limit": round(limit, 3), "rule": rule, "met": met}

    network: dict[str, dict[str, object]] = {}
    if "command_ack_netns_ms" in r:
        network["command_ack_netns_p99"] = target(
            p99("command_ack_netns_ms"),
            2.0 * p99("command_ack_loopback_ms"),
            "command -> Ack across two network namespaces <= 2 x the same on loopback (p99)",
        )
    return {
        **network,
        "jitter_p99": target(
            p99("jitter_us"),
            1.5 * p99("timer_floor_us"),
            "<= 1.5 x timer floor p99, 1 kHz, vision 60 Hz, brain 100 Hz, Telemetry 50 Hz",
        ),
        "load_overruns": target(
            number("load_overruns"),
            1.5 * number("load_floor_overruns"),
            "missed ticks beside one CPU-bound process <= 1.5 x the floor's in that phase",
        ),
        "hard_tick_p99": target(
            p99("hard_tick_us"), HARD_TICK_P99_LIMIT_US, "control loop's tick p99 <= 250 us"
        ),
        "halt_p99": target(p99("halt_ms"), 2.0 * p99("loopback_ms"), "<= 2 x loopback p99"),
        "hard_rss_mb": target(number("hard_rss_mb"), 40.0, "control loop RSS <= 40 MiB"),
        "pss_total_mb": target(
            number("pss_total_mb"), 121.0, "PSS of soft + control loop <= 121 MiB"
        ),
        "hard_cpu_percent": target(
            number("hard_cpu_percent"), 8.0, "control loop <= 8 % of a core, 1 kHz, no peers"
        ),
        "startup_s": target(number("startup_s"), 1.5, "<= 1.5 s to READY=1, card running"),
        "sim_speed_x": target(number("sim_speed_x"), 20.0, ">= 20", higher_is_better=True),
    }


_NOT_IN_TABLE = frozenset(
    {
        "targets",
        "ingest_steps",
        "floor_runs",
        "phase_health",
        "daemon_log_events",
        "machine",
        "live_parts_s",
        "startup_parts_s",
        "command_ack_runs",
    }
)


def format_bench(r: dict[str, object]) -> str:
    """The human-readable table of a bench run (the JSON is the machine one)."""
    lines = []
    for key, value in r.items():
        if key in _NOT_IN_TABLE:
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
            lines.append(f"  {name:16s} {t['value']:>12} vs {t['limit']:<10} {t['rule']}: {mark}")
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
    "step_us": "HardCore.tick on the in-process card model (lock-step), no new correction [us]",
    "step_vision_us": "the same tick taking a fresh correction (after a camera frame) [us]",
    "soft_tick_us": "SoftCore.on_tick: the soft side per tick record (EKF propagation) [us]",
    "soft_frame_us": "SoftCore.fuse of an 80 ms late frame (EKF rewind/update/replay) [us]",
    "recorder_tick_us": "flight recorder: one tick record packed (soft side, per record) [us]",
    "ekf_floor_us": "floor: bare filterpy predict + update [us]",
    "ekf_late_frame_us": "EKF correct() of an 80 ms late frame (rewind, update, replay) [us]",
    "tick_after_sleep_us": "HardCore.tick right after a 0.8 ms sleep (and a plant step) [us]",
    "tick_after_sleep_pm_qos_us": "the same with /dev/cpu_dma_latency held at 0 [us]",
    "sim_speed_x": "lock-step simulated s per wall s, both cores at 1 kHz [x]",
    "jitter_us": "live control loop at 1 kHz: wake - deadline, vision/brain/Telemetry on [us]",
    "timer_floor_us": "floor: bare timerfd loop, same SCHED_FIFO/mlock/PM QoS, card+vision [us]",
    "overruns": "missed ticks of the live control loop in that phase [ticks]",
    "timer_floor_overruns": "floor: missed ticks of the bare loop, same duration [ticks]",
    "hard_tick_us": "live control loop's own tick: wake -> record packed (Status) [us]",
    "load_jitter_us": "the live loop beside one CPU-bound process [us]",
    "load_floor_us": "floor: the bare loop beside one CPU-bound process [us]",
    "load_overruns": "missed ticks of the live loop beside the CPU hog [ticks]",
    "load_floor_overruns": "floor: missed ticks of the bare loop beside the CPU hog [ticks]",
    "command_delay_ms": "brain stamp -> the soft side executing the command, loaded phase [ms]",
    "load_command_delay_ms": "the same beside the CPU hog [ms]",
    "halt_ms": "brain sends Halt (stamp_s) -> control loop clears the PWM, every Halt [ms]",
    "halt_soft_ms": "part of it: stamp -> the soft side executing the Halt (recording) [ms]",
    "halt_loop_ms": "part of it: soft side -> the control loop's clear (recording) [ms]",
    "halt_card_ms": "stamp -> the card step seeing PWM 0 (0.5 ms sampling; some missed) [ms]",
    "loopback_ms": "floor: one-way TCP latency on loopback, same client [ms]",
    "ingest_msgs_per_s": "commands/s taken in while jitter p99 <= 1.5 x floor [msg/s]",
    "rss_mb": "soft process VmRSS at the end of the loaded phase [MiB]",
    "hard_rss_mb": "control loop VmRSS (mlockall: every mapped page resident) [MiB]",
    "pss_total_mb": "PSS of soft + control loop (smaps_rollup) [MiB]",
    "hard_cpu_percent": "control loop CPU, 1 kHz, no peers (/proc/PID/stat) [% of a core]",
    "hard_cpu_loaded_percent": "control loop CPU in the loaded phase [% of a core]",
    "soft_cpu_percent": "soft process CPU, no peers [% of a core]",
    "card_cpu_percent": "simulated card process CPU at 2 kHz [% of a core]",
    "startup_s": "Popen -> READY=1, card running, median of the run's starts [s]",
    "command_ack_loopback_ms": "brain's setVelocity -> the daemon's Ack, 50 Hz, authenticated, "
    "card, vision, racbotd and brain on loopback [ms]",
    "command_ack_netns_ms": "the same exchange with the brain and vision in one network "
    "namespace, racbotd and its card in another, over a veth pair (multicast vision) [ms]",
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
        f"{machine.get('python')}, Linux {machine.get('kernel')} (preemption model "
        f"`{machine.get('preempt')}`, RT runtime {machine.get('sched_rt_runtime_us')} us/s): a "
        "shared, noisy 2-core VM, so figures move between runs; each live one is measured next "
        "to its floor in the same run, under the same load and scheduling policy.",
        "",
        ARCHITECTURE,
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
    health = r.get("phase_health")
    if isinstance(health, dict):
        lines += [
            "",
            "CPU of each process in the live phases [% of a core], and what the machine did:",
            "",
            "| phase | hard | soft | card | vision | bench | hog | steal [ms] | faults |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for phase, h in health.items():
            cpu = h.get("cpu_percent", {})
            cells = [cpu.get(k, "") for k in ("hard", "soft", "card", "vision", "bench", "hog")]
            lines.append(
                f"| {phase} | {' | '.join(str(c) for c in cells)} | {h.get('steal_ms')} | "
                f"{h.get('faults')} |"
            )
    steps = r.get("ingest_steps")
    if isinstance(steps, list) and steps:
        lines += ["", "Ingest steps (brain command rate against a 1 kHz daemon):", ""]
        lines += [
            "| rate [/s] | acked [/s] | jitter p99 [us] | overruns |",
            "| --- | --- | --- | --- |",
        ]
        for step in steps:
            jitter = step.get("jitter_p99_us")
            lines.append(
                f"| {step.get('rate')} | {step.get('acked_per_s', 0):,.0f} | "
                f"{'-' if jitter is None else format(jitter, ',.0f')} | "
                f"{'-' if step.get('overruns') is None else step.get('overruns')} |"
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


ARCHITECTURE = """What runs: racbotd is two processes, the soft side (asyncio: links, planner, EKF,
Telemetry, recorder) and its control loop (`python -m racbotd.realtime`: one epoll on a
timerfd and the channel, SCHED_FIFO 50, mlockall, PM QoS; the tick is `HardCore.tick`). The
simulated card (`racbot-sim card`, SCHED_FIFO 50, 2 kHz) is a third process here; on the
robot it is the FPGA. The in-process figures run the daemon's own code (`HardCore.tick`,
`SoftCore`) on the in-process card model through `sim.lockstep.Lockstep`; the live figures
come from a real card, vision, racbotd and this process as the brain on loopback
(`sim/bench_live.py` describes each phase), the floors from `sim/floor.py`: a bare timerfd
loop under the control loop's own scheduling code, measured before and after the daemon's
phases (the worse of the two is the floor). Dropped with the split: the in-process plant
`sync` figure and the snapshot taken inside a tick (the card is a process of its own; the
hard side's snapshot is an event between ticks), the 500 Hz phase, the control step without
EKF (the tick has no EKF any more: `step_us` is it)."""


ANALYSIS = """## What holds the missed targets back

Read with the JSON of the same run (`racbot-sim bench --json`): `phase_health` (CPU of each
process, hypervisor steal, faults per phase), `floor_runs`, `startup_parts_s`,
`halt_samples` / `halt_soft_ms` / `halt_loop_ms`, `command_delay_ms`, `command_ack_runs`.
Figures in brackets: the `racbot-sim bench --json` of 2026-12-17 19:30 UTC on this VM, the
one above.

- **This machine.** A shared 2-vCPU VM: its kernel runs with preemption model `none` (a
  SCHED_FIFO task that wakes waits until a busy kernel path of another task ends), the
  hypervisor steals CPU time (`steal_ms`: 60-580 ms per 30 s phase in this run), other
  people's processes run on it, and the simulated card is a process here (~30 % of a core
  at 2 kHz, SCHED_FIFO like the control loop; on the robot it is the FPGA). The bare floor
  at the control loop's priority missed 24 ticks of 30 000 before the daemon's phases and
  237 after them, with a p99 of 216 and 322 us (`floor_runs`): the machine slowed during
  this run, which is why the daemon's own tick p99 missed its 250 us here.
- **`hard_tick_p99`** [376 us vs 250 us]: `hard_tick_us` is the control loop's own work
  from wake-up to record sent; its p50 is 109 us, and the p99
  follows the machine: the floor's p99 rose by half between its runs before and after, and
  the same tick beside a CPU-bound process, a few minutes apart, had a p99 of
  236 us (`load_hard_tick_us`).
- **`hard_cpu_percent`** [13.5 % vs 8 %]: the tick is `HardCore.tick` in CPython: 60 us
  p50 warm in process (`step_us`), 100 us right after a sleep (`tick_after_sleep_us`), and
  the epoll wake-up, the timer read and the send come on top. About 60 % of a tick is
  `ControlStep.step` (the paper's blocks: ~110 Python calls per tick in all, a profile shows
  no single hot spot), the rest the driver's six register accesses, the plan sample,
  odometry and the record. 8 % needs the whole period's work under ~80 us on this machine;
  lever: a leaner step (fewer calls and tuples per tick) or a compiled one.
- **`halt_p99`** [14.4 ms vs 2 x 2.56 ms; p50 1.23 ms]: a Halt wakes two processes (the
  soft side: p50 0.94 ms from the brain's stamp to executing it; then the control loop:
  p50 0.20 ms, p99 1.49 ms to the PWM clear) where the loopback floor wakes one. The p99 is
  the soft side's: 1 of the 40 Halts waited 18 ms and 2 more 7-8 ms for it
  (`halt_samples`), stalls of the soft process at normal priority on this VM. Levers: the
  soft side at a low SCHED_FIFO priority or a higher CFS weight; a preemptible kernel on
  the robot.
- **`command_ack_netns_p99`** [8.9 ms vs 2 x 9.8 ms, met]: a setVelocity from the brain to
  its Ack through the whole daemon, authenticated, 50 Hz, in three alternating rounds each
  (`command_ack_runs`): across the namespace pair the p50 is 2.48 ms against 2.34 ms on
  loopback; the veth and the multicast vision add nothing that the machine's noise does not
  hide (per-round p99s 8.0-12.2 ms on loopback, 8.4-15.9 ms across).
- **The soft side under load.** It handles every tick record (`soft_tick_us`,
  `recorder_tick_us`), vision, commands (~70 us each in process for a setVelocity) and
  Telemetry; short of CPU it falls behind: brain commands wait (`load_command_delay_ms`, p99
  23 ms here), and at 2000 commands a second it acked 1358 of them a second
  (`ingest_steps`). The same limits `ingest_msgs_per_s`.
- **`sim_speed_x`** [9.5 vs 20]: mostly the machine (the pre-split runner made 10-12x on
  it); the split costs ~20 % (both cores, plans and corrections as records). The lock-step
  run is the hard tick (~60 % of it), the plant (~25 %), the soft side (~10 %).
"""


def tick_after_sleep_us(ticks: int = 2000, sleep_s: float = 0.0008) -> dict[str, object]:
    """:meth:`HardCore.tick` (through :class:`~sim.lockstep.Lockstep`, timed alone) right
    after a ``sleep_s`` sleep, as in the control loop: without, then with, a PM QoS request
    on /dev/cpu_dma_latency (``scheduler.cpu_dma_latency_us = 0``, as the control loop
    holds). The second is absent when the device cannot be written (not root)."""
    import os

    from racbotd.realtime.process import hold_cpu_dma_latency
    from sim.lockstep import Lockstep

    def run() -> dict[str, float]:
        sim = Lockstep(seed=2)
        samples: list[int] = []
        sim.hard.tick = _timed(samples, sim.hard.tick)  # type: ignore[method-assign]
        sim.command(protocol.SetVelocity(seq=1, stamp_s=0.0, angle_rad=0.0, speed_mps=0.3))
        for k in range(ticks):
            time.sleep(sleep_s)
            if k % 400 == 399:  # within the deadman
                sim.command(
                    protocol.SetVelocity(seq=k, stamp_s=sim.time_s, angle_rad=0.0, speed_mps=0.3)
                )
            sim.tick()
        return _percentiles_us(samples[100:])

    out: dict[str, object] = {"tick_after_sleep_us": run()}
    fd, _line = hold_cpu_dma_latency(0)
    if fd is not None:
        try:
            out["tick_after_sleep_pm_qos_us"] = run()
        finally:
            os.close(fd)
    return out
