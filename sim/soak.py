"""``racbot-sim soak``: the live stack under a random command stream and injected faults.

Runs, on free loopback ports and a private temporary directory, the processes of
``racbot-sim demo`` (sim/live_demo.py): the simulated card (``racbot-sim card``: the plant
and the register model behind the card file the daemon maps, serving the truth feed; started
first, stopped last), the fake vision photographing the card's truth feed, ``racbotd`` on
the sim backend (its soft process and its control loop; default configuration but for the
ports, the control socket, the card file, a 5 s statistics window, and the flight recorder
writing into the run's directory with a 64 MiB budget, so that a long soak rotates and
deletes its files), and the fake brain
(``racbot-sim brain --stdin`` on an empty scenario: every brain command is a line this
process writes to its stdin, sent only while the daemon reports its brain link up). For
``--minutes`` it drives them with a seeded random stream and seeded faults:

- **brain**: setVelocity streams at 20 Hz for 1-4 s (turned back towards the origin when the
  robot is more than 0.8 m out), setTrajectory, setPoint, Halt, Kick, StatusRequest;
- **control** (a :class:`~racbotd.control_client.ControlClient`): a StatusRequest every
  :data:`STATS_PERIOD_S` (the loop statistics) and, every 1.5-5 s, a StatusRequest,
  setPoint, a short setVelocity burst, a Kick or a Halt (an operator Halt latches: the
  brain's motion commands are refused until a control command releases it, which the stream
  sends 0.5-2 s later);
- **faults**, one after the other from the warm-up to :data:`SETTLE_S` before the end, one
  per ``--fault-every`` seconds on average (at most :data:`MAX_FAULTS`), cycling through
  :data:`FAULT_KINDS`: vision restart (down 0.2-2 s), vision freeze (SIGSTOP 0.5-2 s: no
  frames, the connection open, stale frames after SIGCONT), vision clock jump (the camera
  restarted with ``--clock-offset-s`` 0.5-3 s either way, restored after 2-5 s: the fake
  vision cannot jump within a run), brain disconnect/reconnect (the brain process stopped
  after 1 s without commands, restarted after 0.2-2 s), and a hostile extra connection on
  the control socket (:data:`HOSTILE_KINDS`: garbage, a 4 GiB length prefix, bad Hellos,
  an unknown type, a NaN speed, 1000 waypoints, a truncated frame then silence, silence);
  plus camera **blackouts** (``--blackout``, 0.5-3 s, one per three fault periods), run by
  the cameras on their own schedule (so they may overlap a fault); the first camera starts
  before the soak's clock and has none.

Then the checks (each in the JSON under ``checks`` with its figures; exit status 1 if one
fails, ``passed`` null = not measurable in so short a run):

- ``no_crash``: every process alive until this process stopped it, every exit code 0 (the
  restarted services' too).
- ``rss_drift``: the VmRSS (/proc/PID/status) of the daemon's soft process and of its control
  loop, each, every :data:`RSS_PERIOD_S` (1 s for
  runs under a minute). Warm-up = the first 20 % or 30 s, whichever is less (start-up
  allocations, first reconnections, the estimator's history and the statistics ring
  filling). Drift = median of the last k samples - median of the first k after the
  warm-up, k = a fifth of them (at least 3): the medians ignore a sample taken while a
  fault's burst was being handled, which a fitted slope would not, and a leak still shows
  as a difference of the two ends; the least-squares slope [MiB/h] is reported beside it.
  Limit :data:`RSS_DRIFT_LIMIT_MB` MiB.
- ``loop``: the daemon's 1 kHz control loop against the bench's floor (:mod:`sim.floor`: a
  bare timerfd loop in a process of its own under the control loop's own scheduling code,
  SCHED_FIFO at ``scheduler.realtime_priority``, mlockall, PM QoS) run with the card
  running just before the stack and just after it; the larger of the two floors is the
  reference (the machine's state changes during a long run). From the periodic Status polls
  (the daemon's statistics window is one poll period, windows wholly after the warm-up):
  ``overruns``: missed-tick fraction after the warm-up (Status ``loop.overruns``) <= the
  floor's + 0.1 %; ``tick_p99``: median window ``tick_p99_us`` (the control loop's own tick
  duration, Status counters) <= :data:`TICK_P99_LIMIT_US`. Medians over windows, not the
  worst one: a fault's reconnection may cost a window; the worst window, both floors and
  the median window jitter p99 against 1.5 x the floor p99 (the bench's jitter rule,
  reported only) are beside them.
- ``commands_answered``: per source, every command got its Ack or Error (a Status for a
  StatusRequest) within :data:`REPLY_TIMEOUT_S`: answered == sent, nothing unanswered or
  pending at the end; for the brain also sent == lines written + commands it re-sent because
  Telemetry showed a fault (summed over the brain processes' summaries).
- ``recovered``: after the last fault and :data:`SETTLE_S`, the daemon is localised, both
  links are up and its mode is not ``fault``.

Reported beside the checks: ``card`` (the simulated card over the soak: watchdog trips, each
a control loop silent for ``fpga.watchdog_timeout_us`` so the card cut the PWM, late steps,
its longest step gap), the brain's re-sent commands and the Telemetry that showed a fault.

Everything binds or connects to 127.0.0.1 (and the Unix control socket) only; every child
is stopped on the way out, also on an error or Ctrl-C.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import random
import shutil
import signal
import statistics
import struct
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import tomli_w

import protocol
from racbotd.control_client import ControlClient, ControlSocketError
from racbotd.fpga.simcard import SimCardError, SimCardFile
from sim import procstat
from sim._procs import child_env, stable_port, stop_process
from sim.card import spawn_card

__all__ = ["FAULT_KINDS", "HOSTILE_KINDS", "SoakError", "plan_faults", "run_soak"]

HOST = "127.0.0.1"
RATE_HZ = 1000.0
"""The daemon's loop rate (the default, the paper's)."""
STATS_PERIOD_S = 5.0
"""Control StatusRequest period; the daemon's statistics window is this long."""
RSS_PERIOD_S = 2.0
"""Daemon VmRSS sampling period (1 s for runs under a minute)."""
WARMUP_FRACTION = 0.2
WARMUP_MAX_S = 30.0
RSS_DRIFT_LIMIT_MB = 5.0
"""Drift limit [MiB] (the project's ``rss_mb`` figures are MiB)."""
JITTER_FACTOR = 1.5
"""Daemon jitter p99 <= this x floor p99 (the bench's rule)."""
OVERRUN_SLACK = 0.001
"""Missed-tick fraction <= the floor's + this (0.1 %)."""
TICK_P99_LIMIT_US = 250.0
"""Median window tick_p99 (the control loop's own tick, Status counters) <= this [us]."""
SETTLE_S = 3.0
"""No fault starts in the last SETTLE_S; the recovery check comes after it."""
MAX_FAULTS = 60
FAULT_EVERY_S = 10.0
"""Default mean interval between faults."""
PROGRESS_PERIOD_S = 10.0
START_TIMEOUT_S = 20.0
STOP_TIMEOUT_S = 10.0
REPLY_TIMEOUT_S = 5.0
"""A command without a reply after this long is unanswered (brain and control alike)."""
BIND_RETRY_S = 10.0
"""How long a restarted service may retry a port something else holds."""
QUIESCE_S = 1.0
"""Before the brain is stopped: no line written for this long (the replies arrive)."""
VELOCITY_STREAM_HZ = 20.0
FIELD_M = 0.6
"""setPoints and waypoints within +-FIELD_M of the origin; streams turn home beyond 0.8 m."""
HOME_RADIUS_M = 0.8
FAULT_KINDS = (
    "vision_restart",
    "vision_freeze",
    "vision_clock_jump",
    "brain_reconnect",
    "hostile_control",
)
HOSTILE_KINDS = (
    "garbage",
    "huge_length",
    "bad_version",
    "wrong_role",
    "garbage_after_hello",
    "unknown_type",
    "nan_speed",
    "too_many_waypoints",
    "truncated_then_silence",
    "silent",
)
HOSTILE_HOLD_S = 2.5
"""A hostile connection is closed by us after this long (the daemon's Hello timeout is 2 s)."""


class SoakError(RuntimeError):
    """The soak could not be set up (a process did not start, the daemon was never localised)."""


# --- the plan ---------------------------------------------------------------------------------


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


# --- child processes --------------------------------------------------------------------------


class _Child:
    """A ``python -m ...`` child: stderr to a log file, stdout lines kept, stdin optional."""

    def __init__(self, name: str, process: asyncio.subprocess.Process, log_path: Path) -> None:
        self.name = name
        self.process = process
        self.log_path = log_path
        self.lines: list[str] = []
        self.stopping = False
        self.starting = False
        """Being started by :meth:`_Soak._spawn_service` (which watches its exit itself)."""
        self._new_line = asyncio.Event()
        self.reader = asyncio.create_task(self._read())

    @classmethod
    async def spawn(cls, name: str, args: list[str], tmp: Path, stdin: bool = False) -> _Child:
        log_path = tmp / f"{name}.log"
        with open(log_path, "ab") as log_file:
            process = await asyncio.create_subprocess_exec(
                sys.executable,
                *args,
                stdin=asyncio.subprocess.PIPE if stdin else asyncio.subprocess.DEVNULL,
                stdout=asyncio.subprocess.PIPE,
                stderr=log_file,
                env=child_env(),
            )
        return cls(name, process, log_path)

    async def _read(self) -> None:
        assert self.process.stdout is not None
        while line := await self.process.stdout.readline():
            self.lines.append(line.decode(errors="replace").rstrip())
            self._new_line.set()

    def json_event(self, event: str) -> dict[str, Any] | None:
        """The last ``{"event": EVENT, ...}`` line printed so far (``--json`` services)."""
        for line in reversed(self.lines):
            if line.startswith("{") and f'"event": "{event}"' in line:
                return dict(json.loads(line))
        return None

    async def wait_event(self, event: str, timeout_s: float = START_TIMEOUT_S) -> dict[str, Any]:
        """Wait (bounded) for a JSON event line; SoakError if the child exits first."""
        deadline = time.monotonic() + timeout_s
        while (found := self.json_event(event)) is None:
            if self.process.returncode is not None:
                raise SoakError(f"{self.name} exited ({self.process.returncode}): {self.tail()}")
            if time.monotonic() > deadline:
                raise SoakError(f"{self.name} printed no {event} within {timeout_s:g} s")
            self._new_line.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(0.1):
                    await self._new_line.wait()
        return found

    def write_line(self, text: str) -> None:
        """One line to its stdin."""
        assert self.process.stdin is not None
        self.process.stdin.write(text.encode() + b"\n")

    async def stop(self) -> int:
        """SIGTERM (then SIGKILL, see stop_process) and the rest of its stdout; exit code."""
        self.stopping = True
        if self.process.stdin is not None:
            with contextlib.suppress(OSError):
                self.process.stdin.close()
        code = await stop_process(self.process, STOP_TIMEOUT_S)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(2.0):
                await self.reader
        self.reader.cancel()
        return -9 if code is None else code

    def tail(self, chars: int = 1500) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-chars:]
        except OSError:
            return ""


async def _timer_floor(tmp: Path, duration_s: float, config_path: Path) -> dict[str, Any]:
    """The bare timerfd loop of :mod:`sim.floor` at RATE_HZ for ``duration_s``, in its own
    process under the control loop's own scheduling code (SCHED_FIFO at the configured
    priority, mlockall, PM QoS) from the daemon's configuration file."""
    args = [
        "-m", "sim.floor", "floor",
        "--config", str(config_path),
        "--rate-hz", f"{RATE_HZ:g}",
        "--duration-s", f"{duration_s:g}",
    ]  # fmt: skip
    child = await _Child.spawn("floor", args, tmp)
    steal0 = procstat.steal_s()
    try:
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(duration_s + START_TIMEOUT_S):
                await child.process.wait()
                await child.reader
        try:
            figures = dict(json.loads(child.lines[-1]))
        except (IndexError, json.JSONDecodeError):
            raise SoakError(f"the timer floor printed no figures: {child.tail()}") from None
    finally:
        await child.stop()
    figures["steal_ms"] = round((procstat.steal_s() - steal0) * 1000.0)
    figures.pop("scheduling", None)
    return figures


# --- commands ---------------------------------------------------------------------------------


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float | int):
        return repr(float(value))
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"no TOML for {value!r}")


def operator_line(message: protocol.Message) -> str:
    """``message`` as a ``racbot-sim brain --stdin`` line (seq and stamp are the brain's)."""
    fields = message.model_dump(exclude_none=True, exclude={"seq", "stamp_s"})
    kind = fields.pop("type")
    return ", ".join(
        [f"type = {json.dumps(kind)}"] + [f"{k} = {_toml_value(v)}" for k, v in fields.items()]
    )


class _Commands:
    """Random valid commands, steered by the latest estimated pose."""

    def __init__(self, rng: random.Random, pose: Callable[[], tuple[float, float]]) -> None:
        self.rng = rng
        self.pose = pose

    def _xy(self) -> tuple[float, float]:
        return (
            round(self.rng.uniform(-FIELD_M, FIELD_M), 3),
            round(self.rng.uniform(-FIELD_M, FIELD_M), 3),
        )

    def velocity_heading(self) -> float:
        """A random direction, or towards the origin (+- 0.5 rad) when far out."""
        x, y = self.pose()
        if math.hypot(x, y) > HOME_RADIUS_M:
            angle = math.atan2(-y, -x) + self.rng.uniform(-0.5, 0.5)
        else:
            angle = self.rng.uniform(-math.pi, math.pi)
        return round(math.remainder(angle, math.tau), 4)

    def velocity(self, angle: float, speed: float) -> protocol.SetVelocity:
        return protocol.SetVelocity(
            seq=0, stamp_s=time.monotonic(), angle_rad=angle, speed_mps=speed
        )

    def setpoint(self) -> protocol.SetPoint:
        x, y = self._xy()
        heading = round(self.rng.uniform(-math.pi, math.pi), 4) if self.rng.random() < 0.5 else None
        return protocol.SetPoint(seq=0, stamp_s=time.monotonic(), x_m=x, y_m=y, heading_rad=heading)

    def trajectory(self) -> protocol.SetTrajectory:
        points = []
        count = self.rng.randint(2, 4)
        for k in range(count):
            x, y = self._xy()
            last = k == count - 1
            vx = 0.0 if last else round(self.rng.uniform(-0.2, 0.2), 3)
            vy = 0.0 if last else round(self.rng.uniform(-0.2, 0.2), 3)
            points.append(protocol.Waypoint(x_m=x, y_m=y, vx_mps=vx, vy_mps=vy))
        return protocol.SetTrajectory(seq=0, stamp_s=time.monotonic(), waypoints=points)

    def kick(self) -> protocol.Kick:
        return protocol.Kick(seq=0, stamp_s=time.monotonic(), power=round(self.rng.random(), 3))

    @staticmethod
    def halt() -> protocol.Halt:
        return protocol.Halt(seq=0, stamp_s=time.monotonic())

    @staticmethod
    def status() -> protocol.StatusRequest:
        return protocol.StatusRequest(seq=0)


@dataclass
class _Pending:
    kind: str
    sent_s: float


@dataclass
class _SourceCount:
    """What one command source sent and heard."""

    sent: int = 0
    acked: int = 0
    errors: Counter[str] = field(default_factory=Counter)
    status_replies: int = 0
    unanswered: int = 0
    late_replies: int = 0
    by_type: Counter[str] = field(default_factory=Counter)

    def as_dict(self) -> dict[str, Any]:
        answered = self.acked + sum(self.errors.values()) + self.status_replies
        return {
            "sent": self.sent,
            "answered": answered,
            "acked": self.acked,
            "errors": dict(self.errors),
            "status_replies": self.status_replies,
            "unanswered": self.unanswered,
            "late_replies": self.late_replies,
            "by_type": dict(self.by_type),
        }


# --- the run ----------------------------------------------------------------------------------


@dataclass
class _State:
    """What the soak knows of the daemon, from its Telemetry and Status."""

    telemetry: protocol.Telemetry | None = None
    status: protocol.Status | None = None
    daemon_faults: Counter[str] = field(default_factory=Counter)
    """Telemetry messages that listed each fault (10 Hz: not a count of faults)."""
    fault_mode_telemetry: int = 0
    telemetry_s: float = 0.0
    """When the latest Telemetry arrived (monotonic)."""
    telemetry_count: int = 0
    not_localised_telemetry: int = 0

    def pose(self) -> tuple[float, float]:
        t = self.telemetry
        return (t.pose.x_m, t.pose.y_m) if t is not None else (0.0, 0.0)

    def link(self, name: str) -> str | None:
        t = self.telemetry
        return None if t is None or t.links is None else t.links.get(name)


class _Soak:
    """One soak run (see the module docstring); :meth:`run` returns the report."""

    def __init__(
        self,
        duration_s: float,
        seed: int,
        fault_every_s: float,
        on_progress: Callable[[str], None],
        keep_logs: Path | None = None,
    ) -> None:
        self.duration_s = duration_s
        self.seed = seed
        self.warmup_s = warmup_s(duration_s)
        self.on_progress = on_progress
        self.plan = plan_faults(duration_s, seed, fault_every_s)
        self.faults = self.plan.faults
        self.fault_every_s = fault_every_s
        self.rss_period_s = 1.0 if duration_s < 60.0 else RSS_PERIOD_S
        self.floor_s = min(10.0, max(3.0, 0.05 * duration_s))
        self.keep_logs = keep_logs
        self.tmp = Path(tempfile.mkdtemp(prefix="racbot-soak-", dir="/tmp"))
        # Below the ephemeral range: the brain and the vision restart on their ports.
        ports: set[int] = set()
        while len(ports) < 3:
            ports.add(stable_port())
        self.brain_port, self.vision_port, self.truth_port = sorted(ports)
        self.control_path = str(self.tmp / "control.sock")
        self.state = _State()
        self.children: list[_Child] = []
        self.daemon: _Child | None = None
        self.vision: _Child | None = None
        self.brain: _Child | None = None
        self.control: ControlClient | None = None
        self.exit_codes: dict[str, int] = {}
        self.unexpected_exits: list[dict[str, Any]] = []
        self.bind_retries: list[dict[str, Any]] = []
        self.instances: Counter[str] = Counter()
        self.vision_startup_s = 1.0
        self.blackouts_scheduled: set[int] = set()
        """Blackout windows (plan index) that some camera was given."""
        self.vision_offset_s = 0.0
        self.brain_summaries: list[dict[str, Any]] = []
        self.brain_written = _SourceCount()
        self.brain_gate = asyncio.Event()
        self.control_count = _SourceCount()
        self.control_pending: dict[int, _Pending] = {}
        self.control_closed = False
        self.rss: list[tuple[float, float]] = []
        self.rss_hard: list[tuple[float, float]] = []
        """VmRSS samples of the daemon's soft process and of its control loop."""
        self.hard_pid: int | None = None
        self.card_path = str(self.tmp / "card")
        self.config_path = self.tmp / "racbotd.toml"
        self.card_process: asyncio.subprocess.Process | None = None
        self.card_file: SimCardFile | None = None
        self.card_start: Any = None
        self.card_end: Any = None
        self.windows: list[dict[str, float]] = []
        self.fault_log: list[dict[str, Any]] = []
        self.hostile: dict[str, Any] = {
            "connections": 0,
            "by_attack": Counter(),
            "errors_received": 0,
            "closed_by_daemon": 0,
        }
        self.vision_stats: list[dict[str, Any]] = []
        self.t0 = time.monotonic()
        self._tasks: list[asyncio.Task[Any]] = []
        self.duration_done_s = 0.0
        self.aborted: str | None = None
        rng = random.Random(seed)
        self.brain_cmd = _Commands(random.Random(rng.random()), self.state.pose)
        self.control_cmd = _Commands(random.Random(rng.random()), self.state.pose)
        self.hostile_rng = random.Random(rng.random())

    def now(self) -> float:
        """Seconds since the soak's start (since the construction during the start-up)."""
        return time.monotonic() - self.t0

    # --- processes ----------------------------------------------------------------------------

    async def _spawn(self, role: str, args: list[str], stdin: bool = False) -> _Child:
        self.instances[role] += 1
        name = role if self.instances[role] == 1 else f"{role}#{self.instances[role]}"
        child = await _Child.spawn(name, args, self.tmp, stdin=stdin)
        self.children.append(child)
        return child

    async def _spawn_service(self, role: str, args: list[str], stdin: bool = False) -> _Child:
        """Spawn a fake service and wait for its listening line. If its port is taken (by
        something outside this run: the ports are below the ephemeral range, but a foreign
        server may sit there for a moment), retry for up to BIND_RETRY_S; such an attempt
        is counted in ``bind_retries``, not as a crash."""
        deadline = time.monotonic() + BIND_RETRY_S
        while True:
            child = await self._spawn(role, args, stdin=stdin)
            child.starting = True
            try:
                await child.wait_event("listening")
            except SoakError:
                in_use = "address already in use" in child.tail().lower()
                if child.process.returncode is None or not in_use:
                    raise
                if time.monotonic() > deadline:
                    raise SoakError(f"{child.name}: its port stayed in use") from None
                child.stopping = True
                self.bind_retries.append({"name": child.name, "at_s": round(self.now(), 2)})
                await asyncio.sleep(0.5)
                continue
            finally:
                child.starting = False
            return child

    async def _stop(self, child: _Child | None) -> None:
        if child is None or child.stopping:
            return
        code = await child.stop()
        self.exit_codes[child.name] = code
        if child.name.startswith("vision") and (stats := child.json_event("summary")):
            self.vision_stats.append(stats.get("camera", {}))
        if child.name.startswith("brain"):
            summary = child.json_event("summary")
            if summary is not None:
                self.brain_summaries.append(summary)
            else:
                self.unexpected_exits.append({"name": child.name, "why": "no brain summary"})

    def _check_children(self) -> None:
        card = self.card_process
        if card is not None and card.returncode is not None and "card" not in self.exit_codes:
            self.exit_codes["card"] = card.returncode
            self.unexpected_exits.append(
                {"name": "card", "code": card.returncode, "at_s": round(self.now(), 2)}
            )
            self.aborted = f"the simulated card exited unexpectedly ({card.returncode})"
        for child in self.children:
            code = child.process.returncode
            if code is not None and not child.stopping and not child.starting:
                child.stopping = True
                self.exit_codes[child.name] = code
                self.unexpected_exits.append(
                    {"name": child.name, "code": code, "at_s": round(self.now(), 2)}
                )
                self.aborted = f"{child.name} exited unexpectedly ({code}): {child.tail(600)}"

    async def _start_vision(self, offset_s: float = 0.0, blackouts: bool = True) -> float:
        """A camera on the vision port with the planned blackouts still ahead of it, in its
        service time (which begins about ``vision_startup_s`` after the spawn); returns when
        it was listening (monotonic)."""
        origin = self.now() + self.vision_startup_s
        args = [
            "-m", "sim.cli", "vision",
            "--tcp-port", str(self.vision_port),
            "--no-udp",
            "--truth", f"tcp://{HOST}:{self.truth_port}",
            "--seed", str(self.seed),
            "--clock-offset-s", f"{offset_s:g}",
            "--json",
        ]  # fmt: skip
        for index, (at_s, length_s) in enumerate(self.plan.blackouts):
            start, end = at_s - origin, at_s - origin + length_s
            if blackouts and end > 0.5:
                self.blackouts_scheduled.add(index)
                args += ["--blackout", f"{max(0.0, start):.2f}:{end:.2f}"]
        spawned = time.monotonic()
        child = await self._spawn_service("vision", args)
        listening = time.monotonic()
        self.vision_startup_s = listening - spawned
        self.vision, self.vision_offset_s = child, offset_s
        return listening

    async def _start_brain(self) -> None:
        scenario = self.tmp / "empty.toml"
        if not scenario.exists():
            scenario.write_text('description = "racbot-sim soak: commands come from stdin"\n')
        args = [
            "-m", "sim.cli", "brain",
            "--port", str(self.brain_port),
            "--scenario", str(scenario),
            "--stdin",
            "--reply-timeout", f"{REPLY_TIMEOUT_S:g}",
            "--json",
        ]  # fmt: skip
        self.brain = await self._spawn_service("brain", args, stdin=True)

    async def _wait(self, predicate: Callable[[], bool], what: str) -> float:
        """Poll ``predicate`` (bounded); how long it took. SoakError on timeout or a crash."""
        started = time.monotonic()
        while not predicate():
            self._check_children()
            if self.aborted:
                raise SoakError(self.aborted)
            if time.monotonic() - started > START_TIMEOUT_S:
                t = self.state.telemetry
                seen = (
                    f"last Telemetry {time.monotonic() - self.state.telemetry_s:.1f} s ago: "
                    f"mode {t.mode}, localised {t.localised}, links {t.links}"
                    if t is not None
                    else "no Telemetry yet"
                )
                raise SoakError(
                    f"timed out after {START_TIMEOUT_S:g} s waiting for {what} ({seen})"
                )
            await asyncio.sleep(0.05)
        return time.monotonic() - started

    def _write_config(self) -> None:
        config = {
            "links": {
                "brain_url": f"tcp://{HOST}:{self.brain_port}",
                "vision_url": f"tcp://{HOST}:{self.vision_port}",
                "control_socket_path": self.control_path,
                "reconnect_initial_s": 0.05,
                "reconnect_max_s": 0.5,
            },
            "scheduler": {
                "rate_hz": RATE_HZ,
                "stats_window_ticks": round(STATS_PERIOD_S * RATE_HZ),
            },
            "sim": {"truth_url": f"tcp://{HOST}:{self.truth_port}", "card_path": self.card_path},
            # The flight recorder runs as by default, into the run's directory, with a small
            # budget so that a long soak also rotates and deletes files.
            "recorder": {"directory": str(self.tmp / "recordings"), "max_total_mb": 64.0},
        }
        self.config_path.write_text(tomli_w.dumps(config))

    async def _start_card(self) -> None:
        """The simulated card (the daemon maps its file; the vision watches its truth feed)."""
        try:
            self.card_process = await spawn_card(
                str(self.config_path),
                self.card_path,
                log_path=str(self.tmp / "card.log"),
                timeout_s=START_TIMEOUT_S,
            )
            self.card_file = SimCardFile(self.card_path)
        except SimCardError as exc:
            raise SoakError(f"the simulated card did not start: {exc}") from None

    async def _stop_card(self) -> None:
        if self.card_file is not None:
            if self.card_end is None:
                with contextlib.suppress(SimCardError, ValueError):
                    self.card_end = self.card_file.info()
            self.card_file.close()
            self.card_file = None
        if self.card_process is not None and "card" not in self.exit_codes:
            code = await stop_process(self.card_process, STOP_TIMEOUT_S)
            self.exit_codes["card"] = -9 if code is None else code

    def _found_control_loop(self) -> bool:
        if self.daemon is not None and self.hard_pid is None:
            with contextlib.suppress(OSError):
                self.hard_pid = procstat.control_loop_pid(self.daemon.process.pid)
        return self.hard_pid is not None

    async def _start(self) -> None:
        await self._start_vision(blackouts=False)
        self.daemon = await self._spawn(
            "racbotd", ["-m", "racbotd.cli", "--config", str(self.config_path)]
        )
        await self._wait(lambda: Path(self.control_path).exists(), "racbotd's control socket")
        await self._wait(self._found_control_loop, "racbotd's control loop process")
        for _attempt in range(50):
            try:
                self.control = await ControlClient.connect(self.control_path)
                break
            except ControlSocketError:
                await asyncio.sleep(0.1)
        if self.control is None:
            raise SoakError(f"cannot connect to racbotd's control socket {self.control_path}")
        self._tasks.append(asyncio.create_task(self._watch_control()))
        await self._wait(
            lambda: self.state.telemetry is not None and self.state.telemetry.localised,
            "racbotd to be localised by vision",
        )
        await self._start_brain()
        await self._wait(lambda: self.state.link("brain") == "up", "racbotd's brain link")
        self.brain_gate.set()

    # --- control source ---------------------------------------------------------------------

    async def _watch_control(self) -> None:
        assert self.control is not None
        state, count = self.state, self.control_count
        while True:
            try:
                message = await self.control.next()
            except (protocol.ProtocolError, OSError) as exc:
                self.aborted = f"control connection failed: {exc}"
                message = None
            if message is None:
                self.control_closed = True
                return
            if isinstance(message, protocol.Telemetry):
                state.telemetry, state.telemetry_s = message, time.monotonic()
                state.telemetry_count += 1
                state.not_localised_telemetry += not message.localised
                state.fault_mode_telemetry += message.mode == "fault"
                for fault in message.faults:
                    state.daemon_faults[fault[:200]] += 1
                continue
            reply_to = getattr(message, "in_reply_to", None)
            pending = self.control_pending.pop(reply_to, None) if reply_to is not None else None
            if pending is None:
                count.late_replies += 1
                continue
            if isinstance(message, protocol.Ack):
                count.acked += 1
            elif isinstance(message, protocol.Error):
                count.errors[message.code] += 1
            elif isinstance(message, protocol.Status):
                count.status_replies += 1
                state.status = message
                if pending.kind == "poll":  # one statistics window per poll period
                    self._on_status(message)

    def _control_send(self, message: protocol.Message, kind: str | None = None) -> int | None:
        """Send on the control connection and expect a reply; returns the seq."""
        if self.control is None or self.control_closed:
            return None
        seq = self.control.send(message)
        self.control_pending[seq] = _Pending(kind or message.type, time.monotonic())
        self.control_count.sent += 1
        self.control_count.by_type[message.type] += 1
        return seq

    def _expire_control(self, timeout_s: float = REPLY_TIMEOUT_S) -> None:
        now = time.monotonic()
        for seq, pending in list(self.control_pending.items()):
            if now - pending.sent_s > timeout_s:
                del self.control_pending[seq]
                self.control_count.unanswered += 1

    def _on_status(self, status: protocol.Status) -> None:
        loop = status.loop
        if loop is None:
            return
        self.windows.append(
            {
                "t_s": self.now(),
                "jitter_p50_us": loop.jitter_p50_us,
                "jitter_p99_us": loop.jitter_p99_us,
                "jitter_max_us": loop.jitter_max_us,
                "tick_p99_us": float(status.counters.get("tick_p99_us", math.nan)),
                "ticks": float(loop.ticks),
                "overruns": float(loop.overruns),
            }
        )

    async def _control_stream(self) -> None:
        """Random control commands; a Halt is released by a setPoint 0.5-2 s later."""
        cmd = self.control_cmd
        rng = cmd.rng
        while True:
            await asyncio.sleep(rng.uniform(1.5, 5.0))
            roll = rng.random()
            if roll < 0.35:
                self._control_send(cmd.status())
            elif roll < 0.6:
                self._control_send(cmd.setpoint())
            elif roll < 0.75:
                angle, speed = cmd.velocity_heading(), round(rng.uniform(0.05, 0.3), 3)
                for _ in range(5):
                    self._control_send(cmd.velocity(angle, speed))
                    await asyncio.sleep(1.0 / VELOCITY_STREAM_HZ)
            elif roll < 0.85:
                self._control_send(cmd.kick())
            else:
                self._control_send(cmd.halt())
                await asyncio.sleep(rng.uniform(0.5, 2.0))
                self._control_send(cmd.setpoint())

    async def _stats_poll(self) -> None:
        while True:
            await asyncio.sleep(STATS_PERIOD_S)
            self._control_send(_Commands.status(), kind="poll")
            self._expire_control()

    # --- brain source -----------------------------------------------------------------------

    async def _brain_write(self, message: protocol.Message) -> None:
        while not (self.brain_gate.is_set() and self.state.link("brain") == "up"):
            await asyncio.sleep(0.02)
        assert self.brain is not None
        self.brain.write_line(operator_line(message))
        self.brain_written.sent += 1
        self.brain_written.by_type[message.type] += 1

    async def _brain_stream(self) -> None:
        cmd = self.brain_cmd
        rng = cmd.rng
        while True:
            roll = rng.random()
            if roll < 0.45:
                angle, speed = cmd.velocity_heading(), round(rng.uniform(0.05, 0.4), 3)
                for _ in range(round(rng.uniform(1.0, 4.0) * VELOCITY_STREAM_HZ)):
                    await self._brain_write(cmd.velocity(angle, speed))
                    await asyncio.sleep(1.0 / VELOCITY_STREAM_HZ)
                pause = rng.uniform(0.0, 1.0)
            elif roll < 0.6:
                await self._brain_write(cmd.trajectory())
                pause = rng.uniform(1.0, 4.0)
            elif roll < 0.75:
                await self._brain_write(cmd.setpoint())
                pause = rng.uniform(1.0, 4.0)
            elif roll < 0.85:
                await self._brain_write(cmd.halt())
                pause = rng.uniform(0.3, 1.0)
            elif roll < 0.93:
                await self._brain_write(cmd.kick())
                pause = rng.uniform(0.1, 0.5)
            else:
                await self._brain_write(cmd.status())
                pause = rng.uniform(0.1, 0.5)
            await asyncio.sleep(pause)

    async def _quiesce_brain(self) -> None:
        self.brain_gate.clear()
        await asyncio.sleep(QUIESCE_S)

    # --- faults -----------------------------------------------------------------------------

    async def _faults(self) -> None:
        for fault in self.faults:
            await asyncio.sleep(max(0.0, fault.at_s - self.now()))
            started = self.now()
            detail = await self._inject(fault)
            self.fault_log.append(
                {
                    "at_s": round(started, 2),
                    "kind": fault.kind,
                    **fault.params,
                    **detail,
                    "took_s": round(self.now() - started, 2),
                }
            )

    async def _inject(self, fault: Fault) -> dict[str, Any]:
        params = fault.params
        if fault.kind == "vision_restart":
            back = await self._restart_vision(params["down_s"], self.vision_offset_s)
            return {"vision_back_s": await self._vision_back(back)}
        if fault.kind == "vision_freeze":
            assert self.vision is not None
            process = self.vision.process
            process.send_signal(signal.SIGSTOP)
            try:
                await asyncio.sleep(params["length_s"])
            finally:
                with contextlib.suppress(ProcessLookupError):
                    process.send_signal(signal.SIGCONT)
            return {"vision_back_s": await self._vision_back(time.monotonic())}
        if fault.kind == "vision_clock_jump":
            await self._restart_vision(0.0, params["jump_s"])
            await asyncio.sleep(params["hold_s"])
            t = self.state.telemetry
            during = {
                "vision_age_s_at_end": t.vision_age_s if t is not None else None,
                "estimator_at_end": t.estimator if t is not None else None,
            }
            back = await self._restart_vision(0.0, 0.0)
            return {**during, "vision_back_s": await self._vision_back(back)}
        if fault.kind == "brain_reconnect":
            await self._quiesce_brain()
            await self._stop(self.brain)
            await asyncio.sleep(params["down_s"])
            await self._start_brain()
            waited = await self._wait(lambda: self.state.link("brain") == "up", "brain link")
            self.brain_gate.set()
            return {"reconnected_s": round(waited, 2)}
        return await self._hostile(params["attack"])

    async def _restart_vision(self, down_s: float, offset_s: float) -> float:
        await self._stop(self.vision)
        await asyncio.sleep(down_s)
        return await self._start_vision(offset_s)

    def _fusing_since(self, since: float) -> bool:
        t = self.state.telemetry
        if t is None or t.vision_age_s is None or self.state.telemetry_s < since + 0.1:
            return False
        return t.vision_age_s < 0.3 and self.state.telemetry_s - t.vision_age_s > since

    async def _vision_back(self, since: float) -> float | None:
        """Seconds from ``since`` (monotonic) until the daemon fuses camera frames again
        (Telemetry's ``vision_age_s`` names a frame fused after it); None: not within
        START_TIMEOUT_S."""
        with contextlib.suppress(SoakError):
            await self._wait(lambda: self._fusing_since(since), "camera frames fused again")
            return round(self.state.telemetry_s - since, 2)
        if self.aborted:
            raise SoakError(self.aborted)
        return None

    async def _hostile(self, attack: str) -> dict[str, Any]:
        """One hostile connection on the control socket; what the daemon did about it."""
        stats = self.hostile
        stats["connections"] += 1
        stats["by_attack"][attack] += 1
        hello = protocol.encode_frame(
            protocol.Hello(seq=0, version=protocol.PROTOCOL_VERSION, role="control", robot_id=0)
        )

        def frame(payload: dict[str, Any]) -> bytes:
            body = msgpack.packb(payload, use_bin_type=True)
            return struct.pack(">I", len(body)) + body

        rng = self.hostile_rng
        version = protocol.PROTOCOL_VERSION
        halt = frame({"type": "Halt", "seq": 1, "stamp_s": 0.0})
        velocity = {"type": "SetVelocity", "seq": 1, "stamp_s": 0.0, "angle_rad": 0.0}
        waypoint = {"x_m": 0.0, "y_m": 0.0, "vx_mps": 0.0, "vy_mps": 0.0}
        trajectory = {"type": "SetTrajectory", "seq": 1, "stamp_s": 0.0}
        payloads = {
            "garbage": rng.randbytes(256),
            "huge_length": struct.pack(">I", 0xFFFFFFFF) + rng.randbytes(64),
            "bad_version": frame(
                {"type": "Hello", "seq": 0, "version": 999, "role": "control", "robot_id": 0}
            ),
            "wrong_role": frame(
                {"type": "Hello", "seq": 0, "version": version, "role": "vision", "robot_id": 0}
            ),
            "garbage_after_hello": hello + rng.randbytes(256),
            "unknown_type": hello + frame({"type": "Teleport", "seq": 1, "x_m": 1.0}),
            "nan_speed": hello + frame({**velocity, "speed_mps": math.nan}),
            "too_many_waypoints": hello + frame({**trajectory, "waypoints": [waypoint] * 1000}),
            "truncated_then_silence": hello + halt[: len(halt) // 2],
            "silent": b"",
        }
        errors, closed = 0, False
        reader, writer = await asyncio.open_unix_connection(self.control_path)
        try:
            writer.write(payloads[attack])
            with contextlib.suppress(OSError):
                await writer.drain()
            decoder = protocol.FrameDecoder()
            deadline = time.monotonic() + HOSTILE_HOLD_S
            while (left := deadline - time.monotonic()) > 0:
                try:
                    async with asyncio.timeout(left):
                        data = await reader.read(65536)
                except (TimeoutError, OSError):
                    break
                if not data:
                    closed = True
                    break
                decoder.feed(data)
                with contextlib.suppress(protocol.ProtocolError):
                    while (message := decoder.next_message()) is not None:
                        errors += isinstance(message, protocol.Error)
        finally:
            writer.close()
            with contextlib.suppress(OSError, TimeoutError):
                async with asyncio.timeout(2.0):
                    await writer.wait_closed()
        stats["errors_received"] += errors
        stats["closed_by_daemon"] += closed
        return {"errors_received": errors, "closed_by_daemon": closed}

    # --- sampling and progress --------------------------------------------------------------

    async def _sample_rss(self) -> None:
        assert self.daemon is not None
        while True:
            with contextlib.suppress(OSError, RuntimeError):
                self.rss.append((self.now(), procstat.rss_mb(self.daemon.process.pid)))
            if self.hard_pid is not None:
                with contextlib.suppress(OSError, RuntimeError):
                    self.rss_hard.append((self.now(), procstat.rss_mb(self.hard_pid)))
            await asyncio.sleep(self.rss_period_s)

    def _progress(self) -> str:
        t = self.state.telemetry
        window = self.windows[-1] if self.windows else None
        brain = sum(s.get("acked", 0) for s in self.brain_summaries)
        loop = (
            f"jitter p99 {window['jitter_p99_us']:.0f} us, tick p99 {window['tick_p99_us']:.0f} "
            f"us, {window['overruns']:.0f} overruns"
            if window
            else "loop -"
        )
        rss = f"{self.rss[-1][1]:.1f} MiB" if self.rss else "-"
        return (
            f"t={self.now():6.1f} s  {t.mode if t else '-':10s} "
            f"{'localised' if t and t.localised else 'NOT localised'}  rss {rss}  {loop}  "
            f"brain written {self.brain_written.sent} (acked by finished brains {brain})  "
            f"control {self.control_count.sent} sent/{len(self.control_pending)} pending  "
            f"faults {len(self.fault_log)}/{len(self.faults)}"
        )

    # --- the run ----------------------------------------------------------------------------

    async def run(self) -> dict[str, Any]:
        """Floor, stack, soak, stop, floor again; the report. Every child is stopped, also
        when SIGTERM or Ctrl-C cancels the run (CancelledError / KeyboardInterrupt then)."""
        loop = asyncio.get_running_loop()
        task = asyncio.current_task()
        assert task is not None
        loop.add_signal_handler(signal.SIGTERM, task.cancel)
        try:
            return await self._run()
        finally:
            loop.remove_signal_handler(signal.SIGTERM)
            shutil.rmtree(self.tmp, ignore_errors=True)

    async def _run(self) -> dict[str, Any]:
        floors: dict[str, dict[str, float]] = {}
        final_status: protocol.Status | None = None
        try:
            self._write_config()
            await self._start_card()
            self.on_progress(
                f"timer floor ({self.floor_s:g} s, bare timerfd loop at 1 kHz, SCHED_FIFO as "
                "the control loop, the card running)"
            )
            floors["before"] = await _timer_floor(self.tmp, self.floor_s, self.config_path)
            await self._start()
            assert self.card_file is not None
            self.card_start = self.card_file.info()
            self.t0 = time.monotonic()
            self.on_progress(
                f"stack up and localised; soaking {self.duration_s:g} s, seed {self.seed}, "
                f"{len(self.faults)} faults, warm-up {self.warmup_s:g} s"
            )
            workers = (
                self._brain_stream(),
                self._control_stream(),
                self._stats_poll(),
                self._sample_rss(),
                self._faults(),
            )
            self._tasks += [asyncio.create_task(w) for w in workers]
            next_progress = PROGRESS_PERIOD_S
            while self.now() < self.duration_s and not self.aborted:
                await asyncio.sleep(0.1)
                self._check_children()
                if self.control_closed and not self.aborted:
                    self.aborted = "racbotd closed the control connection"
                for task in self._tasks:
                    if task.done() and not task.cancelled() and task.exception() is not None:
                        self.aborted = f"soak task failed: {task.exception()!r}"
                if self.now() >= next_progress:
                    next_progress += PROGRESS_PERIOD_S
                    self.on_progress(self._progress())
            fault_task = self._tasks[-1]
            if not fault_task.done() and not self.aborted:  # let a last fault finish
                with contextlib.suppress(Exception):
                    async with asyncio.timeout(START_TIMEOUT_S + 10.0):
                        await asyncio.shield(fault_task)
                failed = fault_task.done() and not fault_task.cancelled()
                if failed and fault_task.exception() is not None:
                    self.aborted = f"fault injection failed: {fault_task.exception()}"
            for task in self._tasks[1:]:
                task.cancel()
            self.duration_done_s = self.now()
            await asyncio.gather(*self._tasks[1:], return_exceptions=True)
            self.brain_gate.clear()
            if not self.aborted:
                final_status = await self._final_status()
            await asyncio.sleep(QUIESCE_S)
            self._expire_control(0.0)
        finally:
            for task in self._tasks:
                task.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            if self.control is not None:
                await self.control.close()
            if self.card_file is not None and self.card_start is not None:
                with contextlib.suppress(SimCardError, ValueError):  # before the daemon stops
                    self.card_end = self.card_file.info()
            for child in (self.brain, self.daemon, self.vision):
                await self._stop(child)
            for child in self.children:  # anything else still running
                await self._stop(child)
            if not self.aborted and self.card_process is not None:
                with contextlib.suppress(SoakError):  # the floor after, the card still running
                    floors["after"] = await _timer_floor(self.tmp, self.floor_s, self.config_path)
            await self._stop_card()
            if self.keep_logs is not None:
                self.keep_logs.mkdir(parents=True, exist_ok=True)
                for log in self.tmp.glob("*.log"):
                    shutil.copy(log, self.keep_logs / log.name)
                recordings = self.tmp / "recordings"
                if recordings.is_dir():  # the daemon's flight recording: replay / viz --png
                    shutil.copytree(recordings, self.keep_logs / "recordings", dirs_exist_ok=True)
        return self._report(floors, final_status)

    async def _final_status(self) -> protocol.Status | None:
        """Wait out the control replies, then one last Status (the recovery check)."""
        deadline = time.monotonic() + REPLY_TIMEOUT_S
        while self.control_pending and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        before = self.control_count.status_replies
        self._control_send(_Commands.status())
        deadline = time.monotonic() + REPLY_TIMEOUT_S
        while self.control_count.status_replies == before and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        return self.state.status if self.control_count.status_replies > before else None

    # --- the report -------------------------------------------------------------------------

    def _report(
        self, floors: dict[str, dict[str, float]], final: protocol.Status | None
    ) -> dict[str, Any]:
        checks: dict[str, dict[str, Any]] = {}
        clean = all(code == 0 for code in self.exit_codes.values())
        checks["no_crash"] = {
            "passed": clean and not self.unexpected_exits and not self.aborted,
            "exit_codes": dict(self.exit_codes),
            "unexpected_exits": self.unexpected_exits,
            "bind_retries": self.bind_retries,
            "aborted": self.aborted,
        }
        rss = self._rss_figures(self.rss)
        rss_hard = self._rss_figures(self.rss_hard)
        drifts = [rss["drift_mb"], rss_hard["drift_mb"]]
        checks["rss_drift"] = {
            "passed": None if None in drifts else all(d < RSS_DRIFT_LIMIT_MB for d in drifts),  # type: ignore[operator]
            "value": rss["drift_mb"],
            "hard_value": rss_hard["drift_mb"],
            "limit": RSS_DRIFT_LIMIT_MB,
            "rule": f"for the soft process and the control loop each: median of the last k "
            f"VmRSS samples - median of the first k after the warm-up < "
            f"{RSS_DRIFT_LIMIT_MB:g} MiB (k = a fifth, >= 3)",
        }
        loop, loop_check = self._loop_figures(floors)
        checks["loop"] = loop_check
        brain = self._brain_figures()
        control = self.control_count.as_dict()
        control["pending"] = len(self.control_pending)
        answered_ok = {
            "brain": brain["unanswered"] == 0
            and brain["pending"] == 0
            and brain["answered"] == brain["sent"]
            and brain["written"] + brain["resent"] == brain["sent"],
            "control": control["unanswered"] == 0
            and control["pending"] == 0
            and control["answered"] == control["sent"],
        }
        checks["commands_answered"] = {
            "passed": all(answered_ok.values()) and brain["sent"] > 0 and control["sent"] > 0,
            "by_source": answered_ok,
            "rule": "per source: answered (Ack, Error, Status) == sent, none unanswered or "
            "pending; brain: sent == lines written + commands re-sent after a fault",
        }
        links = dict(final.links) if final is not None else {}
        checks["recovered"] = {
            "passed": final is not None
            and final.localised
            and final.mode != "fault"
            and links.get("brain") == "up"
            and links.get("vision") == "up",
            "mode": final.mode if final is not None else None,
            "localised": final.localised if final is not None else None,
            "links": links,
        }
        failed = [name for name, c in checks.items() if c["passed"] is False]
        by_kind = Counter(entry["kind"] for entry in self.fault_log)
        blacked_out = sum(int(s.get("frames_blacked_out", 0)) for s in self.vision_stats)
        return {
            "passed": not failed,
            "failed": failed,
            "minutes": self.duration_s / 60.0,
            "duration_s": round(self.duration_done_s, 2),
            "seed": self.seed,
            "fault_every_s": self.fault_every_s,
            "warmup_s": self.warmup_s,
            "checks": checks,
            "rss": rss,
            "rss_hard": rss_hard,
            "loop": loop,
            "card": self._card_figures(),
            "commands": {"brain": brain, "control": control},
            "faults": {
                "planned": len(self.faults),
                "done": len(self.fault_log),
                "by_kind": dict(by_kind),
                "blackouts_planned": len(self.plan.blackouts),
                "blackouts_scheduled": len(self.blackouts_scheduled),
                "blackout_windows": [list(b) for b in self.plan.blackouts],
                "vision_frames_blacked_out": blacked_out,
                "log": self.fault_log,
            },
            "hostile": {**self.hostile, "by_attack": dict(self.hostile["by_attack"])},
            "daemon": {
                "faults": final.counters.get("faults") if final is not None else None,
                "faults_in_telemetry": dict(self.state.daemon_faults),
                "telemetry": self.state.telemetry_count,
                "telemetry_in_fault_mode": self.state.fault_mode_telemetry,
                "telemetry_not_localised": self.state.not_localised_telemetry,
                "final_counters": dict(final.counters) if final is not None else None,
            },
        }

    def _card_figures(self) -> dict[str, Any]:
        """The simulated card over the soak (from the soak's start to the stack's stop):
        watchdog trips (each a control loop silent for fpga.watchdog_timeout_us: PWM cut),
        late steps, its longest step gap (the card's own stalls)."""
        start, end = self.card_start, self.card_end
        if start is None or end is None:
            return {"watchdog_trips": None}
        return {
            "watchdog_trips": end.watchdog_trips - start.watchdog_trips,
            "late_steps": end.late_steps - start.late_steps,
            "max_step_gap_ms": round(end.max_step_gap_s * 1000.0, 2),
            "steps": end.steps - start.steps,
        }

    def _rss_figures(self, series: list[tuple[float, float]]) -> dict[str, Any]:
        samples = [mb for t, mb in series if t >= self.warmup_s]
        n = len(samples)
        out: dict[str, Any] = {
            "period_s": self.rss_period_s,
            "samples": len(series),
            "samples_after_warmup": n,
            "first_mb": round(series[0][1], 2) if series else None,
            "max_mb": round(max(mb for _, mb in series), 2) if series else None,
            "last_mb": round(series[-1][1], 2) if series else None,
            "baseline_mb": None,
            "end_mb": None,
            "drift_mb": None,
            "slope_mb_per_h": None,
        }
        if n >= 2:
            k = min(max(3, n // 5), n // 2)
            out["baseline_mb"] = round(statistics.median(samples[:k]), 3)
            out["end_mb"] = round(statistics.median(samples[-k:]), 3)
            out["drift_mb"] = round(out["end_mb"] - out["baseline_mb"], 3)
            times = [t for t, _ in series if t >= self.warmup_s]
            if times[-1] > times[0]:
                slope = statistics.linear_regression(times, samples).slope
                out["slope_mb_per_h"] = round(slope * 3600.0, 3)
        return out

    def _loop_figures(
        self, floors: dict[str, dict[str, float]]
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        # A window counts once it lies wholly after the warm-up.
        windows = [w for w in self.windows if w["t_s"] - STATS_PERIOD_S >= self.warmup_s]
        floor_p99 = max((f["p99"] for f in floors.values()), default=math.nan)
        floor_fraction = max((f["overrun_fraction"] for f in floors.values()), default=math.nan)
        figures: dict[str, Any] = {
            "rate_hz": RATE_HZ,
            "window_s": STATS_PERIOD_S,
            "windows": len(windows),
            "floor": floors,
        }
        parts: dict[str, dict[str, Any]] = {}
        if windows and self.windows:
            first = next(w for w in self.windows if w in windows)
            index = self.windows.index(first)
            base = self.windows[index - 1] if index > 0 else first
            last = windows[-1]
            missed = last["overruns"] - base["overruns"]
            delivered = last["ticks"] - base["ticks"]
            fraction = missed / max(1.0, missed + delivered)
            jitter = [w["jitter_p99_us"] for w in windows]
            ticks = [w["tick_p99_us"] for w in windows if math.isfinite(w["tick_p99_us"])]
            p50s = [w["jitter_p50_us"] for w in windows]
            figures.update(
                {
                    "jitter_p50_us_median": round(statistics.median(p50s), 1),
                    "jitter_p99_us_median": round(statistics.median(jitter), 1),
                    "jitter_p99_us_worst": round(max(jitter), 1),
                    "jitter_max_us_worst": round(max(w["jitter_max_us"] for w in windows), 1),
                    "tick_p99_us_median": round(statistics.median(ticks), 1) if ticks else None,
                    "tick_p99_us_worst": round(max(ticks), 1) if ticks else None,
                    "overruns": int(missed),
                    "ticks": int(delivered),
                    "overrun_fraction": round(fraction, 5),
                    "overruns_total": int(self.windows[-1]["overruns"]),
                    "window_jitter_p99_us": [round(v) for v in jitter],
                    "window_tick_p99_us": [round(v) for v in ticks],
                }
            )

            def part(value: float, limit: float, rule: str) -> dict[str, Any]:
                return {
                    "value": round(value, 5),
                    "limit": round(limit, 5),
                    "rule": rule,
                    "met": bool(value <= limit),
                }

            parts["overruns"] = part(
                fraction,
                floor_fraction + OVERRUN_SLACK,
                "missed-tick fraction after the warm-up <= the floor's (larger of before and "
                "after) + 0.1 %",
            )
            if ticks:
                parts["tick_p99"] = part(
                    statistics.median(ticks),
                    TICK_P99_LIMIT_US,
                    f"median window tick p99 of the control loop <= {TICK_P99_LIMIT_US:g} us",
                )
            # Reported beside the rule, not part of it (the bench's jitter target):
            figures["jitter_p99_vs_floor"] = part(
                statistics.median(jitter),
                JITTER_FACTOR * floor_p99,
                "median window jitter p99 <= 1.5 x timer floor p99 (larger floor), 1 kHz "
                "(reported, not checked)",
            )
        passed = None if not parts or not floors else all(p["met"] for p in parts.values())
        return figures, {"passed": passed, "targets": parts}

    def _brain_figures(self) -> dict[str, Any]:
        total: dict[str, Any] = {
            "written": self.brain_written.sent,
            "written_by_type": dict(self.brain_written.by_type),
            "instances": self.instances["brain"],
            "summaries": len(self.brain_summaries),
        }
        errors: Counter[str] = Counter()
        for key in ("commands_sent", "acked", "status_replies", "unanswered", "pending"):
            total[key] = sum(int(s.get(key, 0)) for s in self.brain_summaries)
        for key in (
            "unmatched_replies",
            "peer_errors",
            "protocol_errors",
            "connections",
            "resent",
            "faults_seen",
        ):
            total[key] = sum(int(s.get(key, 0)) for s in self.brain_summaries)
        for s in self.brain_summaries:
            errors.update(s.get("errors", {}))
        total["sent"] = total.pop("commands_sent")
        total["errors"] = dict(errors)
        total["answered"] = total["acked"] + sum(errors.values()) + total["status_replies"]
        if len(self.brain_summaries) < self.instances["brain"]:
            total["pending"] += 1  # a brain without summary: its counts are unknown
        return total


def format_report(report: dict[str, Any]) -> str:
    """The human-readable summary of a soak report."""
    lines = []
    rss, loop, commands = report["rss"], report["loop"], report["commands"]
    lines.append(
        f"soak {report['duration_s']:.0f} s, seed {report['seed']}: "
        f"{'PASSED' if report['passed'] else 'FAILED ' + ', '.join(report['failed'])}"
    )
    for name, check in report["checks"].items():
        mark = {True: "ok", False: "FAIL", None: "n/a"}[check["passed"]]
        lines.append(f"  {name:18s} {mark}")
    lines.append(
        f"  rss: {rss['first_mb']} -> {rss['last_mb']} MiB (max {rss['max_mb']}); drift "
        f"{rss['drift_mb']} MiB (baseline {rss['baseline_mb']}, end {rss['end_mb']}), slope "
        f"{rss['slope_mb_per_h']} MiB/h, {rss['samples']} samples"
    )
    hard = report["rss_hard"]
    lines.append(
        f"  control loop rss: {hard['first_mb']} -> {hard['last_mb']} MiB (max "
        f"{hard['max_mb']}); drift {hard['drift_mb']} MiB"
    )
    for name, t in report["checks"]["loop"]["targets"].items():
        lines.append(
            f"  loop {name:10s} {t['value']:>10.4g} vs {t['limit']:<10.4g} {t['rule']}: "
            f"{'met' if t['met'] else 'MISSED'}"
        )
    floors = ", ".join(
        f"{when} p50 {f['p50']:.0f} p99 {f['p99']:.0f} us, {f['overruns']} overruns"
        for when, f in loop["floor"].items()
    )
    lines.append(f"  timer floor: {floors}")
    if "jitter_p99_us_worst" in loop:
        lines.append(
            f"  loop worst window: jitter p99 {loop['jitter_p99_us_worst']} us, max "
            f"{loop['jitter_max_us_worst']} us, tick p99 {loop['tick_p99_us_worst']} us; "
            f"{loop['overruns']} overruns in {loop['ticks']} ticks after the warm-up"
        )
    for source, c in commands.items():
        lines.append(
            f"  {source}: sent {c['sent']}, answered {c['answered']} (acked {c['acked']}, "
            f"errors {c['errors']}, status {c['status_replies']}), unanswered "
            f"{c['unanswered']}, pending {c['pending']}"
        )
    faults = report["faults"]
    lines.append(f"  faults: {faults['done']}/{faults['planned']} {faults['by_kind']}")
    card = report["card"]
    lines.append(
        f"  card: {card['watchdog_trips']} watchdog trips, {card.get('late_steps')} late steps "
        f"(longest gap {card.get('max_step_gap_ms')} ms); brain re-sent "
        f"{commands['brain'].get('resent')} commands after a fault"
    )
    hostile = report["hostile"]
    lines.append(
        f"  hostile: {hostile['connections']} connections, {hostile['errors_received']} "
        f"Errors back, {hostile['closed_by_daemon']} closed by the daemon"
    )
    daemon = report["daemon"]
    if daemon["faults"] or daemon["faults_in_telemetry"]:
        lines.append(
            f"  daemon faults: {daemon['faults']} (Status counter); Telemetry messages "
            f"carrying each: {daemon['faults_in_telemetry']}"
        )
    return "\n".join(lines)


def run_soak(
    minutes: float,
    seed: int = 1,
    fault_every_s: float = FAULT_EVERY_S,
    on_progress: Callable[[str], None] | None = None,
    keep_logs: Path | None = None,
) -> dict[str, Any]:
    """Run a soak (module docstring); the report. SoakError when the stack cannot start.
    ``keep_logs``: copy the processes' stderr logs and the daemon's flight recording
    (``recordings/``) into this directory."""
    if not sys.platform.startswith("linux"):
        raise SoakError("the soak needs Linux (timerfd, /proc, AF_UNIX)")
    from racbotd.eventloop import loop_factory

    factory, _ = loop_factory()
    soak = _Soak(
        minutes * 60.0, seed, fault_every_s, on_progress or (lambda _line: None), keep_logs
    )
    with asyncio.Runner(loop_factory=factory) as runner:
        return runner.run(soak.run())
