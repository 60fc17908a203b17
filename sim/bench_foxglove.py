"""What the Foxglove work costs (``racbot-sim bench``; ``python -m sim.bench_foxglove``).

- ``foxglove_publish_us``: the live view's work per Telemetry while a viewer is subscribed
  to everything: the messages of the snapshot and the newest tick
  (:func:`racbotd.foxglove.live.soft_messages`) built and serialized, as the daemon does
  it with each Telemetry. Sampled every 100 ticks of a lock-step run that follows a
  setTrajectory (virtual points in the scene) with 60 Hz camera frames 80 ms late.
- ``export_x``: ``racbotctl export`` on a recording of that run, in robot seconds per wall
  second (Telemetry-derived channels at the default 50 Hz); ``export_floor_x``: the floor,
  the replay of the same recording's soft side alone (what the export is built on). Each is
  the median of its repetitions, interleaved.

Without the ``foxglove`` extra there are no figures, only ``foxglove_skipped``.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import tempfile
import time
from typing import Any

import protocol
from racbotd.control import VisionSample
from racbotd.stats import summarize, table_figures

__all__ = ["main", "measure_foxglove"]

FRAME_PERIOD_S = 1.0 / 60.0
LATENCY_S = 0.08


def _recorded_run(seconds: float, directory: str, on_tick: Any) -> list[str]:
    """A lock-step run of ``seconds`` recorded into ``directory``: a setTrajectory of a
    slow S through the field, camera frames fused ``LATENCY_S`` late; ``on_tick(sim, k)``
    after every tick."""
    from racbotd.flight.recorder import record_lockstep
    from sim.lockstep import Lockstep

    sim = Lockstep(seed=1)
    tap = record_lockstep(sim)
    waypoints = [
        protocol.Waypoint(x_m=0.05 * k, y_m=0.3 * math.sin(k / 6.0), vx_mps=0.0, vy_mps=0.0)
        for k in range(1, 60)
    ]
    sim.command(protocol.SetTrajectory(seq=1, stamp_s=0.0, waypoints=waypoints), "brain")
    history: list[tuple[float, float, float, float]] = []
    next_frame = 0.1
    for k in range(1, round(seconds / sim.dt_s) + 1):
        sim.tick()
        t = sim.time_s
        history.append((t, *sim.robot.plant.pose()))
        if t >= next_frame + LATENCY_S:
            capture = next(h for h in reversed(history) if h[0] <= next_frame)
            sim.fuse(VisionSample(*capture))
            next_frame += FRAME_PERIOD_S
            del history[: max(0, len(history) - 400)]
        on_tick(sim, k)
    return tap.save(directory)


def measure_foxglove(recording_s: float = 20.0, repeats: int = 3) -> dict[str, object]:
    """The figures of the module docstring (``foxglove_skipped`` without the extra)."""
    try:
        from racbotd.flight.replay import replay_recording
        from racbotd.foxglove.export import export_mcap
        from racbotd.foxglove.live import soft_messages
        from racbotd.foxglove.messages import Channels
    except ImportError as exc:
        return {"foxglove_skipped": f"{exc.name} is not installed (racbotd[foxglove])"}
    channels = Channels("/racbot")
    perf = time.perf_counter_ns
    publish_ns: list[int] = []

    def publish(sim: Any, k: int) -> None:
        if k % 100:
            return
        tel = sim.soft.telemetry(k, sim.time_s, None)
        if tel is None:
            return
        t0 = perf()
        for out in soft_messages(channels, sim.soft, tel, 0.0):
            out.message.SerializeToString()
        publish_ns.append(perf() - t0)

    with tempfile.TemporaryDirectory(prefix="racbot-bench-foxglove-") as directory:
        files = _recorded_run(recording_s, directory, publish)
        exports: list[float] = []
        floors: list[float] = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            replay_recording(files, hard=False)
            floors.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            export_mcap(files, f"{directory}/run.mcap")
            exports.append(time.perf_counter() - t0)
    samples = publish_ns[1:]  # the first builds the classes' caches
    return {
        "foxglove_publish_us": table_figures(summarize(samples, 1e-3)),
        "export_x": round(recording_s / statistics.median(exports), 2),
        "export_floor_x": round(recording_s / statistics.median(floors), 2),
    }


def main(argv: list[str] | None = None) -> int:
    """``python -m sim.bench_foxglove [--seconds S] [--repeats N]``: the figures as JSON."""
    parser = argparse.ArgumentParser(prog="python -m sim.bench_foxglove", description=__doc__)
    parser.add_argument("--seconds", type=float, default=20.0, help="recording length [s]")
    parser.add_argument("--repeats", type=int, default=3, help="exports and replays timed")
    args = parser.parse_args(argv)
    print(json.dumps(measure_foxglove(args.seconds, args.repeats)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
