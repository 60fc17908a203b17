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

import math
import platform
import re
import textwrap
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack

import protocol
from racbotd.stats import percentile, summarize, table_figures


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
        "decode_msgs_per_s": percentile(rates, 50.0),
        "decode_msgs_per_s_min": min(rates),
        "unpack_floor_msgs_per_s": percentile(floors, 50.0),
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
    """``{p50, p99, max}`` [us] of wall times [ns] (racbotd.stats: linear interpolation)."""
    return table_figures(summarize(samples_ns, 1e-3))


def run_bench(
    quick: bool = False, progress: Callable[[str], None] | None = None, smoke: bool = False
) -> dict[str, object]:
    """Every figure of ``racbot-sim bench`` in one run (``quick``: shorter, ~100 s;
    ``smoke``: the fewest repetitions, ~30 s, to check that the bench works: its figures
    are too few to report)."""
    from sim.bench_blocks import measure_estimator_us
    from sim.bench_foxglove import measure_foxglove
    from sim.bench_live import measure_live
    from sim.lockstep import measure_sim_speed_x
    from sim.netns import measure_network

    say = progress or (lambda _text: None)

    started = time.monotonic()
    say("in-process: decoder, the daemon's tick (lock-step), EKF, lock-step speed, Foxglove ...")
    # Repetitions (full, quick, smoke): decoder frames and batches, EKF updates, lock-step
    # ticks, lock-step seconds, ticks after a sleep.
    size = 2 if smoke else 1 if quick else 0
    frames, batches = ((20_000, 9), (5_000, 5), (2_000, 3))[size]
    ekf = measure_estimator_us((5_000, 1_000, 300)[size])
    results: dict[str, object] = {
        "machine": _machine(),
        **decode_rate(frames_per_batch=frames, batches=batches),
        **daemon_tick_us((60_000, 10_000, 3_000)[size]),
        "ekf_floor_us": table_figures(ekf["filterpy_floor"]),
        "ekf_predict_us": table_figures(ekf["predict"]),
        "ekf_update_us": table_figures(ekf["update"]),
        "ekf_late_frame_us": table_figures(ekf["frame_latent"]),
        "sim_speed_x": measure_sim_speed_x((10.0, 3.0, 1.0)[size]),
        **tick_after_sleep_us((3000, 1000, 300)[size]),
        **measure_foxglove(*((20.0, 3), (10.0, 2), (2.0, 1))[size]),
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
    "foxglove_publish_us": "live Foxglove view: one Telemetry's messages built and serialized "
    "(a setTrajectory's scene; only while a viewer is subscribed) [us]",
    "export_x": "racbotctl export of a lock-step recording: robot s per wall s [x]",
    "export_floor_x": "floor: the soft side's replay of the same recording alone [x]",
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
        f"`{machine.get('preempt')}`, RT runtime {machine.get('sched_rt_runtime_us')} us/s). "
        "Figures move between runs on a shared, noisy machine; each live one is measured next "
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
            met = "yes" if t.get("met") else "**no**"
            value, limit = (_num(t.get(key)) for key in ("value", "limit"))
            lines.append(
                f"| {name}: {t.get('rule', '')} | {'' if value is None else _fmt(value)} | "
                f"{'' if limit is None else _fmt(limit)} | {met} |"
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
    lines += ["", *_analysis(r)]
    return "\n".join(lines) + "\n"


def _fmt(value: float) -> str:
    """A figure for a table: thousands separated, three significant digits, no exponent."""
    v = float(value)
    if not math.isfinite(v):  # a figure the run could not read (math.nan)
        return "n/a"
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


FLOOR_CHANGE_FACTOR = 1.25
"""The bare floor's p99 after the daemon's phases vs before (or the reverse) beyond which the
analysis says that the machine changed speed during the run."""

TARGET_UNITS: dict[str, str] = {
    "command_ack_netns_p99": " ms",
    "jitter_p99": " us",
    "load_overruns": " ticks",
    "hard_tick_p99": " us",
    "halt_p99": " ms",
    "hard_rss_mb": " MiB",
    "pss_total_mb": " MiB",
    "hard_cpu_percent": " %",
    "startup_s": " s",
    "sim_speed_x": "x",
}
"""The unit a target's value and limit are printed with in the analysis."""

_Parts = list[str | None]
"""The sentences of one paragraph of the analysis; a None (a figure the run lacks) drops."""


def _num(value: object) -> float | None:
    """``value`` as a finite float; None when absent, not a number or NaN."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    number = float(value)
    return number if math.isfinite(number) else None


def _at(node: object, *path: str) -> float | None:
    """The number at ``path`` down the nested dicts of the results, or None."""
    for key in path:
        if not isinstance(node, dict):
            return None
        node = node.get(key)
    return _num(node)


def _says(text: str, *values: float | None) -> str | None:
    """``text`` with ``values`` formatted in (``_fmt``); None when one of them is missing, so
    that no sentence is written with a figure the run did not measure."""
    figures = [_fmt(value) for value in values if value is not None]
    return text.format(*figures) if len(figures) == len(values) else None


def _span(values: list[float], unit: str) -> str:
    """``lo-hi unit`` of some figures (one figure when they are all equal)."""
    lo, hi = min(values), max(values)
    return f"{_fmt(lo)} {unit}" if lo == hi else f"{_fmt(lo)}-{_fmt(hi)} {unit}"


_FIGURE_AND_UNIT = re.compile(r"(\d) (%|ms|us|s|MiB|kHz|Hz|ticks|steps|starts)(?!\w)")
"""A figure and its unit, kept on one line by :func:`_wrap`."""


def _wrap(text: str, first: str = "", rest: str = "") -> list[str]:
    """Prose lines as wide as the rest of BENCHMARKS.md's (a figure stays with its unit)."""
    glued = _FIGURE_AND_UNIT.sub("\\1\u00a0\\2", text)
    lines = textwrap.wrap(
        glued,
        width=92,
        initial_indent=first,
        subsequent_indent=rest,
        break_long_words=False,
        break_on_hyphens=False,
    )
    return [line.replace("\u00a0", " ") for line in lines]


def _paragraph(title: str, parts: _Parts) -> list[str]:
    """A list item of the analysis: its title, then the sentences whose figures exist."""
    return _wrap(" ".join([title, *(part for part in parts if part)]), "- ", "  ")


def _floor_ratio(r: dict[str, object], phase: str = "alone") -> float | None:
    """The bare floor's p99 after the daemon's phases / before them (``floor_runs``)."""
    before = _at(r, "floor_runs", phase, "before", "p99")
    after = _at(r, "floor_runs", phase, "after", "p99")
    if before is None or after is None or before <= 0.0:
        return None
    return after / before


def _floor_changed(ratio: float | None) -> bool:
    """Whether the floor moved by more than FLOOR_CHANGE_FACTOR, either way, during the run."""
    return ratio is not None and not 1.0 / FLOOR_CHANGE_FACTOR < ratio < FLOOR_CHANGE_FACTOR


def _change(ratio: float) -> str:
    """A ratio as a change: "rose by 49 %", "fell by 20 %"."""
    return f"{'rose' if ratio >= 1.0 else 'fell'} by {abs(ratio - 1.0) * 100.0:.0f} %"


def _steals_ms(r: dict[str, object]) -> list[float]:
    """Hypervisor steal [ms] of every phase that measured it (the daemon's and the floors)."""
    found: list[float] = []
    health = r.get("phase_health")
    if isinstance(health, dict):
        found += [v for h in health.values() if (v := _at(h, "steal_ms")) is not None]
    runs = r.get("floor_runs")
    if isinstance(runs, dict):
        for pair in runs.values():
            if isinstance(pair, dict):
                found += [v for f in pair.values() if (v := _at(f, "steal_ms")) is not None]
    return found


def _beside(r: dict[str, object], phase: str) -> str | None:
    """The sentence on the CPU of each process but the control loop in a daemon phase
    (``phase_health``): "soft 25.7 %, card 31 %, ..."; None when the run lacks it."""
    health = r.get("phase_health")
    cpu = health.get(phase, {}) if isinstance(health, dict) else None
    cpu = cpu.get("cpu_percent") if isinstance(cpu, dict) else None
    if not isinstance(cpu, dict):
        return None
    shares = [
        f"{name} {_fmt(share)} %"
        for name, value in cpu.items()
        if name != "hard" and (share := _num(value)) is not None
    ]
    if not shares:
        return None
    listed = ", ".join(shares)
    return f"Beside the control loop in the {phase} phase: {listed} of a core (`phase_health`)."


def _steps_behind(r: dict[str, object]) -> dict[str, Any] | None:
    """The first ingest step whose commands were not all acked (the soft side fell behind)."""
    steps = r.get("ingest_steps")
    for step in steps if isinstance(steps, list) else []:
        if not isinstance(step, dict):
            continue
        sent, acked = _num(step.get("sent")), _num(step.get("acked"))
        if sent is not None and acked is not None and acked < sent:
            return step
    return None


_PREEMPTION = {
    "none": "a SCHED_FIFO task that wakes waits until a busy kernel path of another task ends",
    "voluntary": "a SCHED_FIFO task that wakes waits for the next preemption point of a busy "
    "kernel path of another task",
}
"""What a preemption model means for the control loop's wake-up (the models that delay it)."""

_LEVERS_WAKE = (
    "Levers: on the robot, a core of the control loop's own (isolcpus) and a preemptible "
    "kernel; there the card is the FPGA, not a process beside the control loop."
)


def _machine_paragraph(r: dict[str, object]) -> list[str]:
    """The machine of the run: its cores, kernel, steal, the card, the floor's drift."""
    from racbotd.config import SimBackendConfig

    machine = r.get("machine")
    machine = machine if isinstance(machine, dict) else {}
    cores = _num(machine.get("cores"))
    processes = (
        "the control loop, the soft side, the simulated card, vision, this process as the "
        "brain and, in the load phases, a CPU-bound process"
    )
    parts: _Parts = [
        f"{_fmt(cores)} cores for every process of the bench ({processes})."
        if cores is not None
        else f"Every process of the bench shares the machine ({processes})."
    ]
    steals = _steals_ms(r)
    phase_s = _num(r.get("phase_s"))
    per_phase = f" per {_fmt(phase_s)} s phase" if phase_s is not None else " per phase"
    if steals and max(steals) > 0.0:
        parts.append(
            f"A VM: the hypervisor stole {_span(steals, 'ms')} of CPU time{per_phase} "
            "(`steal_ms` of `phase_health` and `floor_runs`); on a shared VM other people's "
            "processes may run beside the bench too."
        )
    elif steals:
        parts.append("The hypervisor stole no CPU time in any phase (`steal_ms`).")
    preempt = machine.get("preempt")
    if isinstance(preempt, str) and preempt != "unknown":
        meaning = _PREEMPTION.get(preempt)
        parts.append(
            f"Its kernel runs with preemption model `{preempt}`"
            + (f" ({meaning})." if meaning else ".")
        )
    card_cpu = _says(
        " ({} % of a core at {} kHz, `card_cpu_percent`)",
        _num(r.get("card_cpu_percent")),
        SimBackendConfig().card_rate_hz / 1000.0,
    )
    parts.append(
        f"The simulated card is a process here{card_cpu or ''}, SCHED_FIFO like the control "
        "loop; on the robot it is the FPGA."
    )
    parts.append(
        _says(
            "The card stepped later than two of its periods {} times in {} steps, its longest "
            "gap {} ms (`card`).",
            _at(r, "card", "late_steps"),
            _at(r, "card", "steps"),
            _at(r, "card", "max_step_gap_ms"),
        )
    )
    before, after = ("floor_runs", "alone", "before"), ("floor_runs", "alone", "after")
    floor = _says(
        "The bare floor at the control loop's priority missed {} ticks of {} before the "
        "daemon's phases and {} of {} after them, with a p99 of {} and {} us (`floor_runs`)",
        _at(r, *before, "overruns"),
        _at(r, *before, "ticks"),
        _at(r, *after, "overruns"),
        _at(r, *after, "ticks"),
        _at(r, *before, "p99"),
        _at(r, *after, "p99"),
    )
    ratio = _floor_ratio(r)
    if floor is not None and ratio is not None:
        if ratio >= FLOOR_CHANGE_FACTOR:
            floor += f": the machine slowed during this run (the floor's p99 {_change(ratio)})"
        elif ratio <= 1.0 / FLOOR_CHANGE_FACTOR:
            floor += (
                ": the machine was slower at the start of this run (the floor's p99 "
                f"{_change(ratio)})"
            )
        else:
            floor += (
                f": the machine held its pace through this run (the floor's p99 {_change(ratio)})"
            )
    parts.append(floor + "." if floor is not None else None)
    return _paragraph("**This machine.**", parts)


def _hard_tick(r: dict[str, object], t: dict[str, Any]) -> _Parts:
    """``hard_tick_p99``: the control loop's own tick against the machine's state."""
    value = _num(t.get("value"))
    p50 = _at(r, "hard_tick_us", "p50")
    load_p99 = _at(r, "load_hard_tick_us", "p99")
    parts: _Parts = [
        "`hard_tick_us` is the control loop's own work from wake-up to record sent"
        + (f"; its p50 is {_fmt(p50)} us." if p50 is not None else ".")
    ]
    parts.append(
        _says(
            "In process, `HardCore.tick` alone has a p99 of {} us warm (`step_us`) and {} us "
            "right after a sleep (`tick_after_sleep_us`).",
            _at(r, "step_us", "p99"),
            _at(r, "tick_after_sleep_us", "p99"),
        )
    )
    parts.append(
        _says(
            "Beside a CPU-bound process, in the same daemon's load phase, the tick's p99 was "
            "{} us (`load_hard_tick_us`).",
            load_p99,
        )
    )
    ratio = _floor_ratio(r)
    reasons = []
    if ratio is not None and _floor_changed(ratio):
        reasons.append(
            f"the floor's p99 {_change(ratio)} between its runs before and after the daemon's "
            "phases"
        )
    if load_p99 is not None and value is not None and load_p99 < value:
        reasons.append("the tick was quicker beside the CPU-bound process than without it")
    if reasons:
        parts.append(
            "Its p99 follows the machine more than the daemon's load: " + "; ".join(reasons) + "."
        )
    parts.append(
        "Levers: a leaner tick (as for `hard_cpu_percent`); on the robot, a core of the control "
        "loop's own and a preemptible kernel."
    )
    return parts


def _hard_cpu(r: dict[str, object], t: dict[str, Any]) -> _Parts:
    """``hard_cpu_percent``: the control loop's CPU as time per period, and its tick."""
    from sim.bench_live import RATE_HZ

    value, limit = _num(t.get("value")), _num(t.get("limit"))
    period_us = 1e6 / RATE_HZ
    parts: _Parts = []
    if value is not None and limit is not None:
        used_us, budget_us = value / 100.0 * period_us, limit / 100.0 * period_us
        parts.append(
            f"At {_fmt(RATE_HZ / 1000.0)} kHz with no peers that is {_fmt(used_us)} us of CPU "
            f"per {_fmt(period_us)} us period; {_fmt(limit)} % needs the whole period's work "
            f"under {_fmt(budget_us)} us."
        )
    measured = [
        _says("{} us p50 warm in process (`step_us`)", _at(r, "step_us", "p50")),
        _says(
            "{} us right after a sleep (`tick_after_sleep_us`)",
            _at(r, "tick_after_sleep_us", "p50"),
        ),
    ]
    shown = ", ".join(m for m in measured if m)
    parts.append(
        "The tick is `HardCore.tick` in CPython"
        + (f": {shown}" if shown else "")
        + "; the epoll wake-up, the timer read and the send come on top. It runs the control "
        "step (the paper's blocks), the driver's register accesses, the plan sample, odometry "
        "and the record."
    )
    parts.append(
        _says(
            "With vision, the brain and Telemetry flowing it took {} % "
            "(`hard_cpu_loaded_percent`).",
            _num(r.get("hard_cpu_loaded_percent")),
        )
    )
    parts.append("Lever: a leaner step (fewer calls and tuples per tick) or a compiled one.")
    return parts


def _halt(r: dict[str, object], t: dict[str, Any]) -> _Parts:
    """``halt_p99``: where a Halt's time goes, the slow Halts, the soft side's stalls."""
    limit = _num(t.get("limit"))
    soft_p99 = _at(r, "halt_soft_ms", "p99")
    loop_p99 = _at(r, "halt_loop_ms", "p99")
    parts: _Parts = [
        _says("The loopback floor's p99 is {} ms (`loopback_ms`).", _at(r, "loopback_ms", "p99")),
        _says("The Halts' p50 is {} ms (`halt_ms`).", _at(r, "halt_ms", "p50")),
    ]
    legs = [
        _says(
            "the soft side: p50 {} ms, p99 {} ms from the brain's stamp to executing it",
            _at(r, "halt_soft_ms", "p50"),
            soft_p99,
        ),
        _says(
            "then the control loop: p50 {} ms, p99 {} ms to the PWM clear",
            _at(r, "halt_loop_ms", "p50"),
            loop_p99,
        ),
    ]
    shown = "; ".join(leg for leg in legs if leg)
    parts.append(
        "A Halt wakes two processes"
        + (f" ({shown}; `halt_soft_ms`, `halt_loop_ms`)" if shown else "")
        + " where the loopback floor wakes one."
    )
    soft_led = soft_p99 is None or loop_p99 is None or soft_p99 >= loop_p99
    if soft_p99 is not None and loop_p99 is not None:
        parts.append(f"The p99 is the {'soft side' if soft_led else 'control loop'}'s.")
    samples = r.get("halt_samples")
    timed = [
        (ms, _num(s.get("soft_ms")))
        for s in (samples if isinstance(samples, list) else [])
        if isinstance(s, dict) and (ms := _num(s.get("ms"))) is not None
    ]
    slow = sorted(
        ((ms, soft) for ms, soft in timed if limit is not None and ms > limit), reverse=True
    )
    if slow and limit is not None:
        shown = ", ".join(_fmt(ms) for ms, _soft in slow[:5]) + (", ..." if len(slow) > 5 else "")
        by_soft = sum(1 for ms, soft in slow if soft is not None and soft > ms / 2.0)
        text = (
            f"{len(slow)} of the {len(timed)} Halts took longer than {_fmt(limit)} ms "
            f"({shown} ms; `halt_samples`)"
        )
        if by_soft:
            text += f", the soft side's part more than half of it in {by_soft} of them"
        if by_soft * 2 > len(slow):
            text += ": stalls of the soft process, which runs at normal priority"
        parts.append(text + ".")
    waits = [
        _says(
            "`command_delay_ms` p99 {} ms in the loaded phase", _at(r, "command_delay_ms", "p99")
        ),
        _says(
            "`load_command_delay_ms` p99 {} ms beside the CPU-bound process",
            _at(r, "load_command_delay_ms", "p99"),
        ),
    ]
    if any(waits):
        parts.append(
            "The same soft side handles every tick record, vision, the brain's commands and "
            "Telemetry; the commands waited for it too (" + ", ".join(w for w in waits if w) + ")."
        )
    behind = _steps_behind(r)
    if behind is not None:
        parts.append(
            _says(
                "At {} commands a second it acked {} of them a second (`ingest_steps`).",
                _num(behind.get("rate")),
                _num(behind.get("acked_per_s")),
            )
        )
    parts.append(
        "Levers: the soft side at a low SCHED_FIFO priority or a higher CFS weight; a "
        "preemptible kernel on the robot."
        if soft_led
        else "Lever: a preemptible kernel on the robot (the control loop runs at SCHED_FIFO)."
    )
    return parts


def _command_ack(r: dict[str, object], _t: dict[str, Any]) -> _Parts:
    """``command_ack_netns_p99``: the round trip across the namespace pair vs on loopback."""
    runs = r.get("command_ack_runs")
    runs = [run for run in runs if isinstance(run, dict)] if isinstance(runs, list) else []
    p99s = {
        hosts: [
            v
            for run in runs
            if run.get("hosts") == hosts and (v := _num(run.get("p99"))) is not None
        ]
        for hosts in ("loopback", "netns")
    }
    rounds = len(p99s["netns"])
    parts: _Parts = [
        "A setVelocity from the brain to its Ack through the whole daemon, authenticated, "
        "50 Hz"
        + (f", in {rounds} alternating rounds each (`command_ack_runs`)." if rounds else ".")
    ]
    parts.append(
        _says(
            "Across the namespace pair the p50 is {} ms against {} ms on loopback.",
            _at(r, "command_ack_netns_ms", "p50"),
            _at(r, "command_ack_loopback_ms", "p50"),
        )
    )
    loopback, netns = p99s["loopback"], p99s["netns"]
    if loopback and netns:
        parts.append(
            f"Per-round p99s: {_span(loopback, 'ms')} on loopback, {_span(netns, 'ms')} across."
        )
        parts.append(
            "The rounds' p99s overlap: the miss is the machine's noise more than the veth pair's "
            "or the multicast vision's cost."
            if min(netns) <= max(loopback)
            else "Every round across was slower at p99 than every round on loopback: the veth "
            "pair and the multicast vision cost."
        )
    return parts


def _sim_speed(r: dict[str, object], t: dict[str, Any]) -> _Parts:
    """``sim_speed_x``: the lock-step run's wall time per simulated tick, and its parts."""
    from racbotd.config import SchedulerConfig

    rate_hz = SchedulerConfig().rate_hz
    value = _num(t.get("value"))
    parts: _Parts = [
        "Simulated seconds per wall second of the lock-step run: both cores, the driver on "
        f"the register model and the plant in this one process at {_fmt(rate_hz / 1000.0)} kHz"
        + (
            f", {_fmt(1e6 / (rate_hz * value))} us of wall time per simulated tick."
            if value
            else "."
        )
    ]
    step_p50 = _at(r, "step_us", "p50")
    parts.append(
        _says(
            "Of a tick, `HardCore.tick` takes {} us p50 (`step_us`) and `SoftCore.on_tick` {} us "
            "(`soft_tick_us`); the rest is the plant, the register model and the records "
            "between the cores.",
            step_p50,
            _at(r, "soft_tick_us", "p50"),
        )
    )
    if value and step_p50 is not None and step_p50 * rate_hz * value / 1e6 > 0.5:
        parts.append("The hard tick is most of it.")
    parts.append("Levers: the leaner tick of `hard_cpu_percent`; a cheaper plant step.")
    return parts


def _jitter(r: dict[str, object], _t: dict[str, Any]) -> _Parts:
    """``jitter_p99``: the live loop's wake-up lateness against the bare floor's."""
    return [
        "`jitter_us` is the live control loop's wake-up lateness with vision, the brain and "
        "Telemetry flowing; the floor is the bare timerfd loop's under the same scheduling, "
        "the worse of its runs before and after the daemon's phases.",
        _says(
            "Those runs had a p99 of {} and {} us (`floor_runs`).",
            _at(r, "floor_runs", "alone", "before", "p99"),
            _at(r, "floor_runs", "alone", "after", "p99"),
        ),
        _beside(r, "loaded"),
        _says(
            "It missed {} ticks against the floor's {}.",
            _num(r.get("overruns")),
            _num(r.get("timer_floor_overruns")),
        ),
        _LEVERS_WAKE,
    ]


def _load_overruns(r: dict[str, object], _t: dict[str, Any]) -> _Parts:
    """``load_overruns``: missed ticks beside a CPU hog against the floor's beside one."""
    return [
        "Missed ticks of the live loop beside one CPU-bound process, against the bare loop's "
        "beside the same.",
        _says(
            "The floor's runs beside it missed {} and {} ticks, before and after the daemon's "
            "phases (the larger is the floor).",
            _at(r, "floor_runs", "hog", "before", "overruns"),
            _at(r, "floor_runs", "hog", "after", "overruns"),
        ),
        _beside(r, "load"),
        _says(
            "The hypervisor stole {} ms in it (`steal_ms`).",
            _at(r, "phase_health", "load", "steal_ms"),
        ),
        _LEVERS_WAKE,
    ]


def _hard_rss(r: dict[str, object], _t: dict[str, Any]) -> _Parts:
    """``hard_rss_mb``: the control loop's resident memory under mlockall."""
    return [
        "The control loop's VmRSS at the end of the loaded phase; under mlockall every page "
        "it maps is resident, so what it imports is what it holds.",
        _says("Its proportional share is {} MiB (`pss_hard_mb`).", _num(r.get("pss_hard_mb"))),
        "Lever: fewer modules imported in the control-loop process.",
    ]


def _pss_total(r: dict[str, object], _t: dict[str, Any]) -> _Parts:
    """``pss_total_mb``: the two processes' proportional memory."""
    return [
        _says(
            "The soft side's PSS is {} MiB, the control loop's {} MiB (`smaps_rollup`).",
            _num(r.get("pss_soft_mb")),
            _num(r.get("pss_hard_mb")),
        ),
        "Lever: fewer modules imported in each process.",
    ]


_STARTUP_PARTS = {
    "imports_s": "the soft side's imports",
    "soft_start_s": "the control loop's spawn",
    "loop_init_s": "the control loop's own start (imports, mlockall)",
    "first_tick_s": "its first tick",
}
"""What each part of ``startup_parts_s`` is (sim.bench_live.STARTUP_MARKS)."""


def _startup(r: dict[str, object], _t: dict[str, Any]) -> _Parts:
    """``startup_s``: the median start, and where it goes (``startup_parts_s``)."""
    starts = r.get("startup_runs_s")
    starts = [v for s in starts if (v := _num(s)) is not None] if isinstance(starts, list) else []
    found = r.get("startup_parts_s")
    found = found if isinstance(found, dict) else {}
    known = {key: v for key in _STARTUP_PARTS if (v := _num(found.get(key))) is not None}
    parts: _Parts = [
        f"The median of {len(starts)} starts ({_span(starts, 's')}, `startup_runs_s`), Popen "
        "to READY=1 with the card running."
        if starts
        else None
    ]
    if known:
        listed = ", ".join(f"{_STARTUP_PARTS[key]} {_fmt(v)} s" for key, v in known.items())
        largest = max(known, key=lambda key: known[key])
        parts.append(
            f"Its median parts (`startup_parts_s`): {listed}; the largest is "
            f"{_STARTUP_PARTS[largest]}."
        )
    parts.append("Lever: fewer modules imported before READY=1 in each process (lazy imports).")
    return parts


_TARGET_ANALYSES: dict[str, Callable[[dict[str, object], dict[str, Any]], _Parts]] = {
    "command_ack_netns_p99": _command_ack,
    "jitter_p99": _jitter,
    "load_overruns": _load_overruns,
    "hard_tick_p99": _hard_tick,
    "halt_p99": _halt,
    "hard_rss_mb": _hard_rss,
    "pss_total_mb": _pss_total,
    "hard_cpu_percent": _hard_cpu,
    "startup_s": _startup,
    "sim_speed_x": _sim_speed,
}
"""For each target of :func:`check_targets`, the cause and levers of its miss."""


def _target_paragraph(r: dict[str, object], name: str, t: dict[str, Any]) -> list[str]:
    """A missed target's paragraph: measured vs limit, its cause and levers from the run."""
    unit = TARGET_UNITS.get(name, "")
    value, limit = _num(t.get("value")), _num(t.get("limit"))
    bracket = (
        f" [{_fmt(value)}{unit} vs {_fmt(limit)}{unit}]"
        if value is not None and limit is not None
        else ""
    )
    analyse = _TARGET_ANALYSES.get(name)
    if analyse is not None:
        parts = analyse(r, t)
    else:
        parts = [f"{t.get('rule', 'missed')}: missed in this run; no analysis of it is written."]
    first = next((k for k, part in enumerate(parts) if part), None)
    if first is not None:  # the title ends with a colon: the prose goes on in lower case
        text = parts[first]
        assert text is not None
        parts[first] = text[0].lower() + text[1:]
    return _paragraph(f"**`{name}`**{bracket}:", parts)


def _analysis(r: dict[str, object]) -> list[str]:
    """BENCHMARKS.md's last section from the run's own results: the machine, then a paragraph
    per target this run missed, each figure read from ``r`` (a figure the run lacks drops its
    sentence), so that the prose never quotes another run."""
    lines = ["## What holds the missed targets back", ""]
    lines += _wrap(
        "Read with the JSON of the same run (`--json` prints it): `phase_health` (CPU of each "
        "process, hypervisor steal, faults per phase), `floor_runs`, `startup_parts_s`, "
        "`halt_samples` / `halt_soft_ms` / `halt_loop_ms`, `command_delay_ms`, "
        "`command_ack_runs`. Every figure below is this run's, of the command named at the "
        "top; in brackets, a missed target's measured value vs its limit."
    )
    lines += ["", *_machine_paragraph(r)]
    targets = r.get("targets")
    if not isinstance(targets, dict):
        return [*lines, "- No target was checked in this run (`targets` absent)."]
    checked = {name: t for name, t in targets.items() if isinstance(t, dict)}
    met = [name for name, t in checked.items() if t.get("met") is True]
    for name, t in checked.items():
        if t.get("met") is not True:
            lines += _target_paragraph(r, name, t)
    if met and len(met) == len(checked):
        lines.append("- Every target was met in this run.")
    elif met:
        lines += _wrap(
            "Met in this run: " + ", ".join(f"`{name}`" for name in met) + ".", "- ", "  "
        )
    return lines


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
