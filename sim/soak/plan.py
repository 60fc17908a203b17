"""The soak's timing and its seeded fault plan: what a run injects, and when.

Sans-IO: :func:`plan_faults` is a pure function of the duration, the seed and the mean
interval, so the same command line injects the same faults at the same soak times.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from typing import Any

from sim.soak.attacks import HOSTILE_KINDS

__all__ = [
    "FAULT_EVERY_S",
    "FAULT_KINDS",
    "MAX_FAULTS",
    "RATE_HZ",
    "REPLY_TIMEOUT_S",
    "RSS_PERIOD_S",
    "SETTLE_S",
    "STATS_PERIOD_S",
    "Fault",
    "Plan",
    "plan_faults",
    "warmup_s",
]

RATE_HZ = 1000.0
"""The daemon's loop rate (the default, the paper's)."""
STATS_PERIOD_S = 5.0
"""Control StatusRequest period; the daemon's statistics window is this long."""
RSS_PERIOD_S = 2.0
"""Daemon VmRSS sampling period (1 s for runs under a minute)."""
WARMUP_FRACTION = 0.2
WARMUP_MAX_S = 30.0
SETTLE_S = 3.0
"""No fault starts in the last SETTLE_S; the recovery check comes after it."""
MAX_FAULTS = 60
FAULT_EVERY_S = 10.0
"""Default mean interval between faults."""
REPLY_TIMEOUT_S = 5.0
"""A command without a reply after this long is unanswered (brain and control alike)."""
FAULT_KINDS = (
    "vision_restart",
    "vision_freeze",
    "vision_clock_jump",
    "brain_reconnect",
    "hostile_control",
)


@dataclass(frozen=True)
class Fault:
    """One planned fault: when (seconds after the soak's start), what, its parameters."""

    at_s: float
    kind: str
    params: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Plan:
    """The faults of a run (injected one after the other) and the camera's blackout windows
    (soak time; the cameras run them on their own, whatever else is going on)."""

    faults: tuple[Fault, ...]
    blackouts: tuple[tuple[float, float], ...]


def warmup_s(duration_s: float) -> float:
    """The warm-up: the first 20 % of the run or 30 s, whichever is less."""
    return min(WARMUP_FRACTION * duration_s, WARMUP_MAX_S)


def plan_faults(duration_s: float, seed: int, every_s: float = FAULT_EVERY_S) -> Plan:
    """The seeded plan of a run.

    Faults: one per ``every_s`` on average in [warm-up, end - SETTLE_S], one per slot at a
    jittered time (a fault that overruns its slot delays the next), at most MAX_FAULTS;
    kinds cycle through FAULT_KINDS, a vision restart first, the others in a seeded order
    (any five in a row cover them all). Blackouts: one per 3 x ``every_s`` on average,
    0.5-3 s long, after the first fault's slot: the first camera starts before the soak's
    clock, so its service time cannot hold soak times; every later camera gets the windows
    still ahead of it (``--blackout``).
    """
    rng = random.Random(f"{seed}-faults")
    start, end = warmup_s(duration_s), duration_s - SETTLE_S
    if end - start < 1.0 or every_s <= 0.0:
        return Plan((), ())
    count = max(1, min(MAX_FAULTS, round((end - start) / every_s)))
    slot = (end - start) / count
    others = [kind for kind in FAULT_KINDS if kind != "vision_restart"]
    rng.shuffle(others)
    kinds = ["vision_restart", *others]
    hostile = list(HOSTILE_KINDS)
    rng.shuffle(hostile)
    faults = []
    for k in range(count):
        at_s = start + slot * (k + 0.5 + rng.uniform(-0.3, 0.3))
        kind = kinds[k % len(kinds)]
        params: dict[str, Any]
        if kind in ("vision_restart", "brain_reconnect"):
            params = {"down_s": round(rng.uniform(0.2, 2.0), 2)}
        elif kind == "vision_freeze":
            params = {"length_s": round(rng.uniform(0.5, 2.0), 2)}
        elif kind == "vision_clock_jump":
            jump = rng.uniform(0.5, 3.0) * rng.choice((-1.0, 1.0))
            params = {"jump_s": round(jump, 2), "hold_s": round(rng.uniform(2.0, 5.0), 2)}
        else:
            params = {"attack": hostile[(k // len(kinds)) % len(hostile)]}
        faults.append(Fault(round(at_s, 2), kind, params))
    blackouts = []
    region = (start + slot, end)
    n_blackouts = round((region[1] - region[0]) / (3.0 * every_s))
    if region[1] - region[0] > 2.0:
        n_blackouts = max(1, min(MAX_FAULTS, n_blackouts))
        width = (region[1] - region[0]) / n_blackouts
        for k in range(n_blackouts):
            length = round(rng.uniform(0.5, 3.0), 2)
            at_s = region[0] + width * k + rng.uniform(0.0, max(0.0, width - length))
            blackouts.append((round(at_s, 2), length))
    return Plan(tuple(faults), tuple(blackouts))
