"""The timer floor of the benchmarks and the soak, and the CPU hog of the bench's load phase.

``python -m sim.floor floor [--config PATH] [--rate-hz R] --duration-s S``: a bare timerfd
loop in a process of its own, under the same scheduling as racbotd's control loop: the very
code of the control loop's process (:func:`racbotd.realtime.process._scheduling`: mlockall,
CPU affinity, SCHED_FIFO at ``scheduler.realtime_priority``, the PM QoS request), from the
same configuration; then blocking reads on a CLOCK_MONOTONIC timerfd armed on absolute
deadlines, nothing else. Start jitter = wake-up (``time.monotonic_ns`` right after the read)
- the deadline the read reported, as the control loop measures its own (its records'
``time_s - deadline_s``); deadlines that passed while the process was held up are
``overruns`` (the kernel's expiration count - 1, as the control loop's ``missed``). Prints
one JSON line: ``p50``, ``p99``, ``max`` [us] (:mod:`racbotd.stats`' percentiles, linear
interpolation as numpy's default, as the daemon's own statistics), ``overruns``, ``ticks``
(deadlines in the run), ``overrun_fraction``, ``duration_s``, ``rate_hz``, ``scheduling``
(what was obtained or refused, one line each) and ``policy`` (what the process ran under).

``python -m sim.floor hog --duration-s S``: one CPU-bound process on the normal scheduler
(a pure-Python busy loop) that ends by itself after ``S`` seconds: the "one extra
CPU-bound process on the machine" of the bench's load phase.

The benchmark (``racbot-sim bench``) and the soak compare the daemon's control loop with
this floor measured in the same run, under the same load.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from array import array
from types import SimpleNamespace

from racbotd.stats import summarize, table_figures

__all__ = ["floor", "hog", "main"]


def _scheduler(config_path: str | None) -> object:
    from racbotd.config_file import load_config

    return load_config(config_path).scheduler


def floor(rate_hz: float, duration_s: float, config_path: str | None) -> dict[str, object]:
    """Run the floor (module docstring); its figures."""
    from racbotd.realtime.process import _scheduling
    from racbotd.realtime.timerfd import timerfd_api
    from sim.procstat import policy

    sched = _scheduler(config_path)
    rate = rate_hz if rate_hz > 0.0 else float(sched.rate_hz)  # type: ignore[attr-defined]
    period_ns = max(1, round(1e9 / rate))
    n_max = max(1, int(duration_s * 1e9 // period_ns))
    jitter_ns = array("q", bytes(8 * n_max))  # allocated before: no allocation per tick
    lines, qos_fd = _scheduling(SimpleNamespace(scheduler=sched))
    api = timerfd_api()
    fd = api.create(nonblocking=False)
    read, now_ns, byteorder = os.read, time.monotonic_ns, sys.byteorder
    overruns = n = index = 0
    try:
        t0_ns = (now_ns() // period_ns + 1) * period_ns
        api.arm_absolute(fd, t0_ns, period_ns)
        while index < n_max:
            expirations = int.from_bytes(read(fd, 8), byteorder)
            woke = now_ns()
            index += expirations
            overruns += expirations - 1
            jitter_ns[n] = woke - (t0_ns + (index - 1) * period_ns)
            n += 1
    finally:
        os.close(fd)
        ran_under = policy(0)
        if qos_fd is not None:
            os.close(qos_fd)
    return {
        **table_figures(summarize(jitter_ns[:n], 1e-3)),  # ns -> us
        "overruns": overruns,
        "ticks": index,
        "overrun_fraction": overruns / max(1, index),
        "duration_s": duration_s,
        "rate_hz": 1e9 / period_ns,
        "scheduling": lines,
        "policy": ran_under,
    }


def hog(duration_s: float) -> None:
    """Burn one core until ``duration_s`` has passed."""
    end = time.monotonic() + duration_s
    x = 0
    clock = time.monotonic
    while clock() < end:
        for _ in range(10_000):
            x += 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.floor", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("floor", help="the bare timerfd floor (one JSON line)")
    run.add_argument("--config", default=None, help="racbotd TOML file (its [scheduler])")
    run.add_argument("--rate-hz", type=float, default=0.0, help="0: scheduler.rate_hz")
    run.add_argument("--duration-s", type=float, required=True)
    burn = commands.add_parser("hog", help="one CPU-bound process for a bounded time")
    burn.add_argument("--duration-s", type=float, required=True)
    args = parser.parse_args(argv)
    if not 0.0 < args.duration_s <= 3600.0:
        parser.error("--duration-s must be in (0, 3600]")
    if args.command == "hog":
        hog(args.duration_s)
        return 0
    print(json.dumps(floor(args.rate_hz, args.duration_s, args.config)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
