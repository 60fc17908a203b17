"""What /proc says about a process: CPU time, RSS, PSS, scheduling policy, its children.

For ``racbot-sim bench`` and ``racbot-sim soak`` (Linux only; each reader raises OSError
when the process is gone):

- :func:`cpu_seconds`: user + system CPU time of the whole process (``/proc/PID/stat``
  fields 14 and 15, in clock ticks: 10 ms resolution at the usual 100 Hz);
  :class:`CpuMeter` turns two readings into a percentage of one core;
- :func:`rss_mb` / :func:`pss_mb`: ``VmRSS`` of ``/proc/PID/status`` and ``Pss`` of
  ``/proc/PID/smaps_rollup`` [MiB] (PSS splits each shared page between the processes that
  map it, so the PSS of several processes adds up to what they cost the machine together);
- :func:`steal_s`: CPU time the hypervisor took from the machine (``/proc/stat``);
- :func:`policy`: the scheduling policy and priority (``SCHED_FIFO 50``);
- :func:`children` / :func:`control_loop_pid`: the children of a process
  (``/proc/PID/task/*/children``), and the one that is racbotd's control loop
  (``python -m racbotd.realtime``).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "CpuMeter",
    "children",
    "control_loop_pid",
    "cpu_seconds",
    "policy",
    "pss_mb",
    "rss_mb",
    "steal_s",
]

_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
CONTROL_LOOP_MODULE = "racbotd.realtime"
"""What the control loop's command line names (racbotd/daemon/hard.py starts it so)."""


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of ``pid`` so far [s] (all its threads)."""
    text = Path(f"/proc/{pid}/stat").read_text()
    # The command name (field 2) is in parentheses and may hold spaces: split after it.
    fields = text[text.rindex(")") + 2 :].split()
    utime, stime = int(fields[11]), int(fields[12])  # fields 14 and 15 of proc(5)
    return (utime + stime) / _CLK_TCK


@dataclass
class CpuMeter:
    """CPU share of a process over an interval: :meth:`start`, then :meth:`percent`."""

    pid: int
    cpu0_s: float = field(default=0.0, init=False)
    wall0_s: float = field(default=0.0, init=False)

    def start(self) -> CpuMeter:
        self.cpu0_s, self.wall0_s = cpu_seconds(self.pid), time.monotonic()
        return self

    def elapsed_s(self) -> float:
        return time.monotonic() - self.wall0_s

    def percent(self) -> float:
        """CPU time since :meth:`start` / wall time since then x 100 [% of one core]."""
        wall = self.elapsed_s()
        used = cpu_seconds(self.pid) - self.cpu0_s
        return 100.0 * used / wall if wall > 0.0 else float("nan")


def steal_s() -> float:
    """CPU time the hypervisor took from this machine's CPUs so far [s], all CPUs summed
    (``/proc/stat``, the ``cpu`` line's steal field): time a VM's processes could not run,
    whatever their priority."""
    with open("/proc/stat") as stat:
        fields = stat.readline().split()
    return int(fields[8]) / _CLK_TCK if len(fields) > 8 else 0.0


def _kib_line(path: str, key: str) -> float:
    for line in Path(path).read_text().splitlines():
        if line.startswith(key):
            return int(line.split()[1]) / 1024.0
    raise OSError(f"no {key} line in {path}")


def rss_mb(pid: int) -> float:
    """VmRSS of ``pid`` [MiB]."""
    return _kib_line(f"/proc/{pid}/status", "VmRSS:")


def pss_mb(pid: int) -> float:
    """Proportional set size of ``pid`` [MiB] (``/proc/PID/smaps_rollup``)."""
    return _kib_line(f"/proc/{pid}/smaps_rollup", "Pss:")


_POLICIES = {0: "SCHED_OTHER", 1: "SCHED_FIFO", 2: "SCHED_RR", 3: "SCHED_BATCH", 5: "SCHED_IDLE"}


def policy(pid: int) -> str:
    """``pid``'s scheduling policy and, for the real-time ones, its priority."""
    name = _POLICIES.get(os.sched_getscheduler(pid), "other")
    if name in ("SCHED_FIFO", "SCHED_RR"):
        return f"{name} {os.sched_getparam(pid).sched_priority}"
    return name


def children(pid: int) -> list[int]:
    """The pids of ``pid``'s children (every thread's)."""
    found: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            found += [int(p) for p in (task / "children").read_text().split()]
        except (OSError, ValueError):
            continue
    return found


def _cmdline(pid: int) -> list[str]:
    return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")


def control_loop_pid(daemon_pid: int) -> int | None:
    """The pid of racbotd's control loop (its child ``python -m racbotd.realtime``)."""
    for child in children(daemon_pid):
        try:
            if CONTROL_LOOP_MODULE in _cmdline(child):
                return child
        except OSError:
            continue
    return None
