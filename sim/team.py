"""``racbot-sim team``: a team of N robots on one simulated field, one vision, one brain.

    racbot-sim team --robots N [--duration S] [--json] [--rate-hz HZ] [--vision MODE]
                    [--viz | --png FILE] [--foxglove PORT] [--keep-logs DIR]

What runs (every process of it on loopback, or inside a network namespace of its own):

1. one field (``racbot-sim field``): N simulated cards (ids 0..N-1) behind their card files,
   their N plants on one field where robots collide with each other and with the walls
   (:mod:`sim.field`), one ground-truth feed with every robot;
2. one fake vision photographing the whole field: multicast to the team's group
   (:data:`sim.netns.GROUP`) when this process can make a network namespace (root), every
   process then started inside it (multicast never leaves it); else UDP unicast on
   loopback, each robot subscribing (``--vision`` forces one);
3. N racbotd daemons (``robot.id`` 0..N-1) on the sim backend, control loop at ``--rate-hz``;
4. the brain: this process, on the brain library (:mod:`racbotd.brain`), authenticated,
   playing :mod:`sim.team_plan`: the robots leave the line-up, drive a formation through
   setTrajectory, swap places with setPoints, and stop on a team Halt. A robot whose
   Telemetry shows a fault gets its stage's command again (a fault holds the outputs off
   until a new motion command, PROTOCOL.md §5).

Progress: one line a second (stage, each robot's mode and estimated position, missed ticks
and collisions so far); at the end a table per robot. ``--json``: one JSON object instead
(:meth:`TeamSummary.as_dict`): per robot ``commands_sent``, ``commands_acked``, ``errors``,
``final_pose_error_m``, ``missed_tick_fraction``, ``faults``, its CPU and memory; for the
team ``collisions`` and the field's, vision's and brain's costs. Exit status 0 when the run
passed (:func:`judge`), 1 when it did not (the failures are listed), 2 on bad usage.

``--foxglove PORT``: a live Foxglove view of the team on ws://127.0.0.1:PORT (this
process, :class:`~racbotd.foxglove.live.LiveView`): robot ``i``'s channels under
``/robot<i>`` from each Telemetry the brain hears once the play starts (no ``/tick``: a
Telemetry does not carry the whole tick). Loopback only, so the team runs on this host's
loopback (``--vision auto`` is unicast then; multicast's namespace is refused).

Missed ticks are never hidden: the control loops' own counters (Status ``ticks`` and
``ticks_missed``) are in the table and the JSON for every robot, and the progress line shows
the team's total as it grows.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

import protocol
from sim import procstat
from sim._procs import (
    LoggedProcess,
    free_port,
    free_udp_port,
    spawn_logged,
    stop_logged,
    stop_process,
)
from sim.netns import (
    BRAIN_PORT,
    GROUP,
    TRUTH_PORT,
    VISION_PORT,
    loopback_namespace,
    namespaces_available,
)
from sim.team_plan import MAX_ROBOTS, Spot, Stage, final_spots, lineup, team_plan

__all__ = [
    "DEFAULT_CARD_RATE_HZ",
    "DEFAULT_RATE_HZ",
    "TeamError",
    "TeamSummary",
    "add_parser",
    "judge",
    "run_team",
]

DEFAULT_RATE_HZ = 250.0
"""Control rate of a team run [Hz] (the robot's own is 1 kHz). ``racbot-sim bench --team``
on this 2-core machine: five robots at 250 Hz take ~137 % of the 200 %, at 500 Hz ~150 %
(one round 198 %), at 1 kHz the machine is saturated and a start can fail (BENCHMARKS.md,
"Team"); 250 Hz keeps the headroom a busy machine needs."""
DEFAULT_CARD_RATE_HZ = 1000.0
"""The field's step rate in a team run [Hz] (one card alone: 2 kHz)."""
START_TIMEOUT_S = 90.0
"""Bound on the start-up (every daemon connected and localised; a loaded 2-core machine)."""
STOP_TIMEOUT_S = 15.0
STAGE_TIMEOUT_S = 30.0
"""A stage's robots must arrive within this [s]; else the run fails and the plan goes on."""
ARRIVE_M = 0.03
ARRIVE_MPS = 0.03
"""A robot has arrived when its estimate is within ARRIVE_M of its goal, slower than
ARRIVE_MPS (the way points of a stage: the next command takes over from there)."""
SETTLED_M = 0.01
SETTLED_MPS = 0.005
"""The last stage waits until each robot is within SETTLED_M of its goal and slower than
SETTLED_MPS (at rest, as the point controller leaves it) before the team Halt."""
RESEND_PERIOD_S = 0.5
"""A robot in fault gets its stage's command again at most this often [s]."""
GOAL_TOLERANCE_M = 0.02
"""A run fails when a robot ends farther than this from its last goal (true pose) [m]."""
HALT_WITHIN_S = 3.0
"""After the team Halt every robot must be halted and at rest this soon [s] (a Halt zeroes
the PWM at once, then the daemon brakes to rest and holds)."""
TOLERATED_ERRORS = frozenset({"fault_active"})
"""Refusals that do not fail a run: a command refused while a fault held the outputs (the
stage's command is re-sent once the fault is cleared)."""


class TeamError(RuntimeError):
    """A piece of the team did not start or stop cleanly (the message says which)."""


@dataclass
class RobotReport:
    """One robot's part of the run."""

    robot_id: int
    commands_sent: int = 0
    commands_acked: int = 0
    errors: int = 0
    error_codes: dict[str, int] = field(default_factory=dict)
    unanswered: int = 0
    final_pose_error_m: float | None = None
    """True position at the end - its last goal [m]."""
    estimate_error_m: float | None = None
    """|EKF estimate - true position| at the end [m]."""
    ticks: int | None = None
    ticks_missed: int | None = None
    missed_tick_fraction: float | None = None
    loop_jitter_p99_us: float | None = None
    faults: list[str] = field(default_factory=list)
    """Distinct faults its Telemetry showed."""
    resent: int = 0
    """Stage commands re-sent after a fault."""
    halted: bool = False
    cpu_percent: float | None = None
    """Daemon + its control loop over the play [% of a core]."""
    pss_mb: float | None = None
    """PSS of the daemon + its control loop at the end [MiB]."""


@dataclass
class TeamSummary:
    """What ``racbot-sim team`` reports; ``--json`` prints :meth:`as_dict`."""

    robots: int
    rate_hz: float
    card_rate_hz: float
    vision: str = ""
    """``multicast`` (in the team's namespace) or ``unicast`` (loopback)."""
    duration_s: float = 0.0
    stages: list[dict[str, Any]] = field(default_factory=list)
    """Per stage: name, duration_s, status (arrived, late, cut by --duration, skipped)."""
    cut_short: bool = False
    """``--duration`` ended the choreography early: no final goals to judge."""
    per_robot: list[RobotReport] = field(default_factory=list)
    collisions: dict[str, Any] = field(default_factory=dict)
    field_cpu_percent: float | None = None
    vision_cpu_percent: float | None = None
    brain_cpu_percent: float | None = None
    total_cpu_percent: float | None = None
    """Every process of the run together [% of a core]."""
    field_late_steps: int | None = None
    steal_ms: float | None = None
    """CPU time the hypervisor took from this machine over the play [ms] (all CPUs): a
    stall of every control loop at once (missed ticks, watchdog trips) often is this."""
    exit_codes: dict[str, int] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)
    logs_dir: str | None = None

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict (``robots`` the per-robot list, ``team_size`` the count)."""
        out = asdict(self)
        out["team_size"] = out.pop("robots")
        out["robots"] = out.pop("per_robot")
        out["passed"] = not self.failures
        return out


# --- configuration -----------------------------------------------------------------------------


@dataclass(frozen=True)
class _Links:
    """Where the team's services listen and how the vision reaches the robots."""

    brain_port: int
    vision_port: int
    truth_port: int
    multicast: bool


def robot_config(
    tmp: Path, robot_id: int, start: Spot, links: _Links, *, rate_hz: float, card_rate_hz: float
) -> dict[str, Any]:
    """racbotd's configuration for robot ``robot_id`` of the team in ``tmp``."""
    home = tmp / f"robot-{robot_id}"
    vision = (
        {"vision_url": f"udp://{GROUP}:{links.vision_port}", "vision_multicast_interface": "lo"}
        if links.multicast
        else {"vision_url": f"udp://127.0.0.1:{links.vision_port}"}
    )
    return {
        "robot": {"id": robot_id},
        "links": {
            "brain_url": f"tcp://127.0.0.1:{links.brain_port}",
            **vision,
            "control_socket_path": str(home / "control.sock"),
            "reconnect_max_s": 0.5,
        },
        "auth": {"key_file": str(tmp / "team.key"), "brain": True, "vision": True},
        "scheduler": {"rate_hz": rate_hz},
        "sim": {
            "card_path": str(home / "card"),
            "card_rate_hz": card_rate_hz,
            "truth_url": f"tcp://127.0.0.1:{links.truth_port}",
            "start_x_m": start.x_m,
            "start_y_m": start.y_m,
            "start_heading_rad": start.heading_rad or 0.0,
            "seed": robot_id + 1,
        },
        "recorder": {"enabled": False, "directory": str(home / "recordings")},
    }


# --- the brain program ------------------------------------------------------------------------


@dataclass
class _RobotState:
    handle: Any
    report: RobotReport
    recovery: protocol.SetPoint | None = None
    """What to send after a fault: a setPoint to the current stage's goal (a trajectory
    re-sent from where the fault stopped the robot is usually no longer feasible)."""
    last_resend_s: float = -math.inf
    last_seq: int | None = None


class _Play:
    """The brain's side of the run: commands, arrival, fault recovery, progress."""

    def __init__(
        self,
        brain: Any,
        robots: int,
        truth: Any,
        on_progress: Callable[[str], None],
        on_telemetry: Callable[[int, protocol.Telemetry], object] | None,
    ) -> None:
        self.brain = brain
        self.robots = robots
        self.truth = truth
        self.on_progress = on_progress
        self.state = {i: _RobotState(brain.robot(i), RobotReport(i)) for i in range(robots)}
        self.on_telemetry = on_telemetry
        self.stage_name = "line-up"
        self.t0 = time.monotonic()
        self.next_line_s = self.t0 + 1.0
        self.resends: set[asyncio.Task[bool]] = set()
        self.playing = False
        """Every robot localised: the choreography runs (Telemetry goes to the view)."""

    # -- telemetry ---------------------------------------------------------------------------
    def _observe(self) -> None:
        """Take the newest Telemetry of every robot: faults, the viz trails, fault recovery."""
        now = time.monotonic()
        for state in self.state.values():
            telemetry = state.handle.telemetry
            if telemetry is None or telemetry.seq == state.last_seq:
                continue
            state.last_seq = telemetry.seq
            if self.on_telemetry is not None and self.playing:
                # From the play on: before its first fixes an estimate sits at the origin.
                self.on_telemetry(state.report.robot_id, telemetry)
            for fault in telemetry.faults:
                if fault not in state.report.faults and len(state.report.faults) < 16:
                    state.report.faults.append(fault)
            if (
                telemetry.mode == "fault"
                and state.recovery is not None
                and now - state.last_resend_s >= RESEND_PERIOD_S
            ):
                state.last_resend_s = now
                state.report.resent += 1
                task = asyncio.get_running_loop().create_task(self._send(state, state.recovery))
                self.resends.add(task)  # a strong reference until it is done
                task.add_done_callback(self.resends.discard)
        if now >= self.next_line_s:
            self.next_line_s += 1.0
            self.on_progress(self._progress_line(now))

    def _progress_line(self, now: float) -> str:
        parts = []
        missed = 0
        for i, state in self.state.items():
            t = state.handle.telemetry
            if t is None:
                parts.append(f"{i}: (none)")
                continue
            parts.append(f"{i}: {t.mode[:5]:5s} ({t.pose.x_m:+.2f},{t.pose.y_m:+.2f})")
            if t.loop is not None:
                missed += t.loop.overruns
        return (
            f"t={now - self.t0:5.1f} s  {self.stage_name:13s} "
            + "  ".join(parts)
            + f"  overruns {missed}  closest {self._closest_m()}"
        )

    def _closest_m(self) -> str:
        """The least distance between two robots' true centres now (a near miss shows)."""
        poses = list(self.truth.latest() or [])
        best = min(
            (
                math.hypot(a.x_m - b.x_m, a.y_m - b.y_m)
                for k, a in enumerate(poses)
                for b in poses[k + 1 :]
            ),
            default=None,
        )
        return "-" if best is None else f"{best:.2f} m"

    async def _send(
        self,
        state: _RobotState,
        message: protocol.SetTrajectory | protocol.SetPoint | protocol.Halt,
    ) -> bool:
        """Send one command; True when it was acked."""
        from racbotd.brain import BrainError, CommandRefused

        try:
            await state.handle.send(message)
        except CommandRefused as exc:
            if exc.code not in TOLERATED_ERRORS:
                self.on_progress(f"robot {state.report.robot_id} refused {message.type}: "
                                 f"{exc.code}: {exc.reason}")  # fmt: skip
            return False
        except BrainError as exc:
            self.on_progress(f"robot {state.report.robot_id}: {message.type} not answered: {exc}")
            return False
        return True

    async def wait_localised(self, timeout_s: float) -> None:
        """Every robot connected and localised by the vision."""
        deadline = time.monotonic() + timeout_s
        while True:
            self._observe()
            missing = [
                i
                for i, s in self.state.items()
                if not (s.handle.connected and s.handle.telemetry and s.handle.telemetry.localised)
            ]
            if not missing:
                self.playing = True
                return
            if time.monotonic() > deadline:
                raise TeamError(f"robots {missing} not connected and localised within "
                                f"{timeout_s:g} s")  # fmt: skip
            await asyncio.sleep(0.05)

    def _arrived(self, robot_id: int, goal: Spot, within_m: float, below_mps: float) -> bool:
        t = self.state[robot_id].handle.telemetry
        if t is None or t.mode == "fault":
            return False
        return goal.distance_m(t.pose.x_m, t.pose.y_m) <= within_m and abs(t.v_mps) <= below_mps

    async def stage(self, stage: Stage, deadline_s: float, *, last: bool) -> dict[str, Any]:
        """Send the stage's commands at once, wait until every robot arrived (bounded)."""
        self.stage_name = stage.name
        for i, goal in stage.goals.items():
            self.state[i].recovery = protocol.SetPoint(
                seq=0, stamp_s=0.0, x_m=goal.x_m, y_m=goal.y_m, heading_rad=goal.heading_rad
            )
        started = time.monotonic()
        await asyncio.gather(
            *(self._send(self.state[i], message) for i, message in stage.commands.items())
        )
        give_up_s = started + STAGE_TIMEOUT_S
        bounds = (SETTLED_M, SETTLED_MPS) if last else (ARRIVE_M, ARRIVE_MPS)
        while True:
            self._observe()
            waiting = [i for i, goal in stage.goals.items() if not self._arrived(i, goal, *bounds)]
            now = time.monotonic()
            if not waiting or now >= give_up_s or now >= deadline_s:
                break
            await asyncio.sleep(0.02)
        status = "arrived" if not waiting else "late" if now >= give_up_s else "cut"
        return {
            "name": stage.name,
            "duration_s": round(now - started, 3),
            "status": status,
            "late_robots": waiting,
        }

    async def team_halt(self) -> list[str]:
        """The team Halt; what failed (a robot not halted and at rest in time)."""
        from racbotd.brain import BrainError

        self.stage_name = "team halt"
        for state in self.state.values():
            state.recovery = None
        answers = await self.brain.halt_all()
        failures = [
            f"robot {i}: team Halt not acked: {answer}"
            for i, answer in answers.items()
            if isinstance(answer, BrainError)
        ]
        deadline = time.monotonic() + HALT_WITHIN_S
        while True:
            self._observe()
            for state in self.state.values():
                t = state.handle.telemetry
                state.report.halted = bool(
                    t is not None and t.mode == "halted" and abs(t.v_mps) < ARRIVE_MPS
                )
            if all(s.report.halted for s in self.state.values()):
                break
            if time.monotonic() > deadline:
                for i, state in self.state.items():
                    if not state.report.halted:
                        t = state.handle.telemetry
                        seen = (
                            "no Telemetry" if t is None else f"mode {t.mode}, v {t.v_mps:+.3f} m/s"
                        )
                        failures.append(
                            f"robot {i}: not halted and at rest {HALT_WITHIN_S:g} s after the "
                            f"team Halt ({seen})"
                        )
                break
            await asyncio.sleep(0.05)
        return failures

    async def finish(self, goals: dict[int, Spot] | None) -> None:
        """Per robot: Status (loop counters), the library's counters, and the true final
        error from ``goals`` (None: the choreography was cut short, no final goal)."""
        from racbotd.brain import BrainError

        poses = {o.robot_id: o for o in (self.truth.latest() or [])}
        for i, state in self.state.items():
            report, handle = state.report, state.handle
            commands_sent = handle.stats.commands_sent  # before our StatusRequest
            try:
                status = await handle.status()
            except BrainError:
                status = None
            if status is not None:
                ticks = status.counters.get("ticks", 0)
                missed = status.counters.get("ticks_missed", 0)
                report.ticks, report.ticks_missed = ticks, missed
                if ticks + missed > 0:
                    report.missed_tick_fraction = missed / (ticks + missed)
                if status.loop is not None:
                    report.loop_jitter_p99_us = status.loop.jitter_p99_us
            stats = handle.stats
            report.commands_sent = commands_sent
            report.commands_acked = stats.acked
            report.error_codes = dict(stats.errors)
            report.errors = sum(report.error_codes.values())
            report.unanswered = stats.unanswered
            true = poses.get(i)
            if true is not None:
                if goals is not None:
                    report.final_pose_error_m = goals[i].distance_m(true.x_m, true.y_m)
                t = handle.telemetry
                if t is not None:
                    report.estimate_error_m = math.hypot(
                        t.pose.x_m - true.x_m, t.pose.y_m - true.y_m
                    )


# --- the run ---------------------------------------------------------------------------------


def judge(summary: TeamSummary) -> list[str]:
    """Why a team run failed (empty: it passed)."""
    failures = list(summary.failures)
    for r in summary.per_robot:
        if r.unanswered:
            failures.append(f"robot {r.robot_id}: {r.unanswered} commands unanswered")
        bad = {k: v for k, v in r.error_codes.items() if k not in TOLERATED_ERRORS}
        if bad:
            failures.append(f"robot {r.robot_id}: commands refused: {bad}")
        if r.final_pose_error_m is None:
            if not summary.cut_short:
                failures.append(f"robot {r.robot_id}: no true pose at the end")
        elif r.final_pose_error_m > GOAL_TOLERANCE_M:
            failures.append(
                f"robot {r.robot_id} ended {r.final_pose_error_m * 100:.1f} cm from its last "
                f"goal (limit {GOAL_TOLERANCE_M * 100:g} cm)"
            )
    for stage in summary.stages:
        if stage["status"] == "late":
            failures.append(
                f"stage {stage['name']!r}: robots {stage['late_robots']} did not arrive within "
                f"{STAGE_TIMEOUT_S:g} s"
            )
    count = summary.collisions.get("robot_robot", 0) + summary.collisions.get("robot_wall", 0)
    if count:
        failures.append(f"{count} collisions: {summary.collisions.get('events', [])[:5]}")
    failed = {name: code for name, code in summary.exit_codes.items() if code != 0}
    if failed:
        failures.append(f"processes did not stop cleanly: {failed}")
    return failures


class _Meter:
    """CPU of the run's processes over the play, PSS at its end (Linux /proc)."""

    def __init__(self) -> None:
        self.meters: dict[str, list[procstat.CpuMeter]] = {}

    def start(self, name: str, pids: list[int]) -> None:
        meters = []
        for pid in pids:
            with contextlib.suppress(OSError):
                meters.append(procstat.CpuMeter(pid).start())
        self.meters[name] = meters

    def percent(self, name: str) -> float | None:
        try:
            return sum(m.percent() for m in self.meters.get(name, []))
        except OSError:
            return None

    def pss(self, name: str) -> float | None:
        try:
            return sum(procstat.pss_mb(m.pid) for m in self.meters.get(name, []))
        except OSError:
            return None


def _daemon_pids(pid: int) -> list[int]:
    loop = procstat.control_loop_pid(pid)
    return [pid] if loop is None else [pid, loop]


async def _run(
    robots: int,
    duration_s: float | None,
    rate_hz: float,
    card_rate_hz: float,
    multicast: bool,
    on_progress: Callable[[str], None],
    keep_logs: Path | None,
    on_telemetry: Callable[[int, protocol.Telemetry], object] | None,
    stages: list[Stage] | None = None,
) -> TeamSummary:
    from protocol import load_key_file, write_key_file
    from racbotd.brain import Brain
    from sim.card import spawn_field
    from sim.truth import TruthSubscriber

    summary = TeamSummary(robots, rate_hz, card_rate_hz, "multicast" if multicast else "unicast")
    tmp = Path(tempfile.mkdtemp(prefix="racbot-team-"))
    if multicast:
        links = _Links(BRAIN_PORT, VISION_PORT, TRUTH_PORT, True)
    else:
        links = _Links(free_port(), free_udp_port(), free_port(), False)
    key_path = tmp / "team.key"
    write_key_file(key_path)
    key = load_key_file(key_path)
    starts = lineup(robots)
    configs = []
    for i in range(robots):
        (tmp / f"robot-{i}").mkdir()
        path = tmp / f"robot-{i}" / "racbotd.toml"
        path.write_text(
            tomli_w.dumps(
                robot_config(tmp, i, starts[i], links, rate_hz=rate_hz, card_rate_hz=card_rate_hz)
            )
        )
        configs.append(str(path))
    procs: list[LoggedProcess] = []
    field_proc: asyncio.subprocess.Process | None = None
    field_log = tmp / "field.log"
    field_summary_path = tmp / "field.json"
    truth = TruthSubscriber("127.0.0.1", links.truth_port, reconnect_s=0.1)
    brain = Brain("127.0.0.1", links.brain_port, auth_key=key, robot_ids=range(robots))
    meter = _Meter()
    me = procstat.CpuMeter(os.getpid())
    failed_run = True
    try:
        try:
            field_proc = await spawn_field(
                configs,
                log_path=str(field_log),
                summary_path=str(field_summary_path),
                timeout_s=START_TIMEOUT_S,
            )
        except Exception as exc:  # SimCardError: the message has the log's tail
            raise TeamError(f"the field did not start: {exc}") from None
        vision_args = [
            "-m", "sim.cli", "vision", "--no-tcp", "--udp-port", str(links.vision_port),
            "--truth", f"tcp://127.0.0.1:{links.truth_port}", "--key-file", str(key_path),
            "--robots", ",".join(str(i) for i in range(robots)),
        ]  # fmt: skip
        if multicast:
            vision_args += ["--multicast", GROUP, "--multicast-interface", "lo"]
        procs.append(await spawn_logged("vision", vision_args, tmp / "vision.log"))
        await brain.start()
        await truth.start()
        for i, config in enumerate(configs):
            procs.append(
                await spawn_logged(
                    f"racbotd-{i}",
                    ["-m", "racbotd.cli", "--config", config],
                    tmp / f"racbotd-{i}.log",
                )
            )
        play = _Play(brain, robots, truth, on_progress, on_telemetry)
        on_progress(
            f"team of {robots}: field, vision ({summary.vision}), {robots} daemons at "
            f"{rate_hz:g} Hz started; waiting for every robot to connect and localise"
        )
        await _watching(procs, play.wait_localised(START_TIMEOUT_S))
        meter.start("field", [field_proc.pid])
        meter.start("vision", [procs[0].process.pid])
        for i in range(robots):
            meter.start(f"robot-{i}", _daemon_pids(procs[1 + i].process.pid))
        me.start()
        steal0_s = _steal_s()
        plan = team_plan(robots) if stages is None else stages
        on_progress(
            f"every robot localised; playing {len(plan)} stages then a team Halt"
            + (f" (at most {duration_s:g} s)" if duration_s is not None else "")
        )
        t0 = time.monotonic()
        deadline = t0 + duration_s if duration_s is not None else math.inf
        for index, stage in enumerate(plan):
            if time.monotonic() >= deadline:
                skipped = {"name": stage.name, "duration_s": 0.0, "status": "skipped"}
                summary.stages.append({**skipped, "late_robots": sorted(stage.goals)})
                continue
            result = await _watching(
                procs, play.stage(stage, deadline, last=index == len(plan) - 1)
            )
            summary.stages.append(result)
            on_progress(
                f"stage {stage.name!r}: "
                + {"arrived": "every robot arrived", "late": f"robots {result['late_robots']} "
                   "late", "cut": "cut short by --duration"}[result["status"]]
                + f" after {result['duration_s']:.1f} s"
            )  # fmt: skip
        summary.failures += await _watching(procs, play.team_halt())
        summary.duration_s = time.monotonic() - t0
        summary.cut_short = any(s["status"] in ("cut", "skipped") for s in summary.stages)
        await play.finish(None if summary.cut_short else final_spots(plan, robots))
        steal1_s = _steal_s()
        if steal0_s is not None and steal1_s is not None:
            summary.steal_ms = (steal1_s - steal0_s) * 1000.0
        summary.brain_cpu_percent = me.percent()
        summary.field_cpu_percent = meter.percent("field")
        summary.vision_cpu_percent = meter.percent("vision")
        for i, state in play.state.items():
            state.report.cpu_percent = meter.percent(f"robot-{i}")
            state.report.pss_mb = meter.pss(f"robot-{i}")
        summary.per_robot = [play.state[i].report for i in range(robots)]
        parts = [
            summary.brain_cpu_percent, summary.field_cpu_percent, summary.vision_cpu_percent,
            *(r.cpu_percent for r in summary.per_robot),
        ]  # fmt: skip
        if all(p is not None for p in parts):
            summary.total_cpu_percent = sum(p for p in parts if p is not None)
        failed_run = False
    finally:
        await truth.stop()
        await brain.stop()
        # The daemons together (each clears its PWM first), then the vision, then the field.
        daemons = [proc for proc in procs if proc.name.startswith("racbotd-")]
        codes = await asyncio.gather(*(stop_logged(proc, STOP_TIMEOUT_S) for proc in daemons))
        summary.exit_codes.update(zip((proc.name for proc in daemons), codes, strict=True))
        for proc in procs:
            if proc not in daemons:
                summary.exit_codes[proc.name] = await stop_logged(proc, STOP_TIMEOUT_S)
        if field_proc is not None:
            code = await stop_process(field_proc, STOP_TIMEOUT_S)
            summary.exit_codes["field"] = -9 if code is None else code
        field_summary = _field_summary(field_summary_path)
        if field_summary is not None:
            summary.collisions = field_summary.get("collisions", {})
            summary.field_late_steps = field_summary.get("late_steps")
        if keep_logs is not None:
            keep_logs.mkdir(parents=True, exist_ok=True)
            for log in tmp.glob("*.log"):
                shutil.copy(log, keep_logs / log.name)
        if failed_run:  # a start-up failure or an interrupt: no verdict, no directory kept
            if isinstance(sys.exc_info()[1], TeamError):
                for proc in procs:
                    tail = proc.log_tail(600).strip()
                    if tail:
                        on_progress(f"--- {proc.name} log tail ---\n{tail}")
            shutil.rmtree(tmp, ignore_errors=True)
    summary.failures = judge(summary)
    if summary.failures and keep_logs is None:
        summary.logs_dir = str(tmp)
        for path in tmp.glob("robot-*/card"):
            with contextlib.suppress(OSError):
                path.unlink()
    else:
        shutil.rmtree(tmp, ignore_errors=True)
    return summary


async def _watching(procs: list[LoggedProcess], work: Any) -> Any:
    """Await ``work`` while every process of the team lives; TeamError when one exits."""
    task = asyncio.ensure_future(work)
    try:
        while not task.done():
            for proc in procs:
                if proc.process.returncode is not None:
                    raise TeamError(
                        f"{proc.name} exited ({proc.process.returncode}):\n{proc.log_tail(1500)}"
                    )
            await asyncio.wait({task}, timeout=0.1)
        return task.result()
    finally:
        if not task.done():
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task


def _field_summary(path: Path) -> dict[str, Any] | None:
    """The field's summary (``racbot-sim field --summary``), None when it wrote none."""
    from racbotd.fpga.simcard import SimCardError
    from sim.card import read_field_summary

    try:
        return read_field_summary(str(path))
    except SimCardError:
        return None


def _steal_s() -> float | None:
    try:
        return procstat.steal_s()
    except OSError:
        return None


def run_team(
    robots: int,
    *,
    duration_s: float | None = None,
    rate_hz: float = DEFAULT_RATE_HZ,
    card_rate_hz: float = DEFAULT_CARD_RATE_HZ,
    multicast: bool = False,
    on_progress: Callable[[str], None] | None = None,
    keep_logs: Path | None = None,
    on_telemetry: Callable[[int, protocol.Telemetry], object] | None = None,
    stages: list[Stage] | None = None,
) -> TeamSummary:
    """Run the team in this process's network namespace (see the module docstring);
    ``multicast`` needs a namespace of its own (``racbot-sim team`` re-runs itself in one:
    :func:`sim.netns.loopback_namespace`). ``on_telemetry(robot_id, telemetry)``: every
    Telemetry the brain hears once every robot is localised (for a view; on the run's thread);
    ``stages``: another choreography than :func:`~sim.team_plan.team_plan` (tests).
    Raises TeamError."""
    from racbotd.eventloop import loop_factory

    factory, _ = loop_factory()
    with asyncio.Runner(loop_factory=factory) as runner:
        return runner.run(
            _run(
                robots, duration_s, rate_hz, card_rate_hz, multicast,
                on_progress or (lambda _line: None), keep_logs, on_telemetry, stages,
            )
        )  # fmt: skip


# --- a namespace of its own ------------------------------------------------------------------


def _vision_mode(requested: str) -> str:
    """``multicast`` or ``unicast`` for ``auto``/the requested mode; TeamError when
    multicast was asked for and no namespace can be made."""
    if requested == "unicast":
        return "unicast"
    reason = namespaces_available()
    if reason is None:
        return "multicast"
    if requested == "multicast":
        raise TeamError(f"--vision multicast needs a network namespace of its own: {reason}")
    return "unicast"


# --- the command ---------------------------------------------------------------------------


def _table(summary: TeamSummary) -> list[str]:
    def num(value: float | None, scale: float = 1.0, digits: int = 1) -> str:
        return "-" if value is None else f"{value * scale:.{digits}f}"

    lines = [
        f"{'robot':>5} {'sent':>5} {'acked':>5} {'errors':>6} {'final cm':>8} {'est. mm':>7} "
        f"{'missed ticks':>14} {'p99 us':>7} {'cpu %':>6} {'pss MiB':>7}  faults"
    ]
    for r in summary.per_robot:
        missed = (
            "-" if r.ticks is None else f"{r.ticks_missed}/{(r.ticks or 0) + (r.ticks_missed or 0)}"
        )
        lines.append(
            f"{r.robot_id:>5} {r.commands_sent:>5} {r.commands_acked:>5} {r.errors:>6} "
            f"{num(r.final_pose_error_m, 100, 2):>8} {num(r.estimate_error_m, 1000):>7} "
            f"{missed:>14} {num(r.loop_jitter_p99_us, 1, 0):>7} {num(r.cpu_percent):>6} "
            f"{num(r.pss_mb):>7}  {_faults(r.faults)}"
        )
    c = summary.collisions
    lines.append(
        f"collisions: {c.get('robot_robot', '?')} robot-robot, {c.get('robot_wall', '?')} "
        f"robot-wall; field late steps {summary.field_late_steps}; hypervisor steal "
        f"{num(summary.steal_ms, 1, 0)} ms"
    )
    lines.append(
        f"CPU [% of a core]: field {num(summary.field_cpu_percent)}, vision "
        f"{num(summary.vision_cpu_percent)}, brain {num(summary.brain_cpu_percent)}, all "
        f"{num(summary.total_cpu_percent)} (of {100 * (os.cpu_count() or 1)})"
    )
    return lines


def _faults(faults: list[str]) -> str:
    """The faults of a table row, each cut at its first colon or parenthesis."""
    if not faults:
        return "-"
    short = [f.split(":")[0].split(" (")[0] for f in faults]
    return "; ".join(short)


def team_command(args: argparse.Namespace) -> int:
    """``racbot-sim team`` (module docstring)."""
    if args.foxglove is not None and not args.inside_namespace:
        if args.vision == "multicast":
            print(
                "racbot-sim team: error: --foxglove serves on this host's loopback, which a "
                "team in a namespace of its own (--vision multicast) does not reach: use "
                "--vision unicast",
                file=sys.stderr,
            )
            return 2
        args.vision = "unicast"
    if args.viz or args.png:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            print("racbot-sim team: error: --viz and --png need matplotlib (pip install "
                  "'racbotd[viz]')", file=sys.stderr)  # fmt: skip
            return 2
    if args.viz:
        from racbotd.viz.team import gui_unavailable

        reason = gui_unavailable()
        if reason is not None:
            print(f"racbot-sim team: error: no window: {reason}; --png FILE saves the view",
                  file=sys.stderr)  # fmt: skip
            return 2
    try:
        mode = "multicast" if args.inside_namespace else _vision_mode(args.vision)
    except TeamError as exc:
        print(f"racbot-sim team: error: {exc}", file=sys.stderr)
        return 2
    if mode == "multicast" and not args.inside_namespace:
        return _reexec_in_namespace()
    say = (lambda _line: None) if args.json else (lambda line: print(line, flush=True))
    view = _TeamFeed(args.robots) if (args.viz or args.png) else None
    bridge: _FoxgloveBridge | None = None
    if args.foxglove is not None:
        from racbotd.foxglove.live import LiveViewError

        try:
            bridge = _FoxgloveBridge(args.foxglove, args.robots)
        except LiveViewError as exc:
            print(f"racbot-sim team: error: --foxglove: {exc}", file=sys.stderr)
            return 2
        last = args.robots - 1
        print(
            f"foxglove: live view on ws://{bridge.view.address} (/robot0 ... /robot{last})",
            file=sys.stderr if args.json else sys.stdout,
            flush=True,
        )
    feeds = [f.offer for f in (view, bridge) if f is not None]
    kwargs = dict(
        duration_s=args.duration,
        rate_hz=args.rate_hz,
        card_rate_hz=args.card_rate_hz,
        multicast=mode == "multicast",
        on_progress=say,
        keep_logs=Path(args.keep_logs) if args.keep_logs else None,
        on_telemetry=_fan_out(feeds),
    )
    try:
        if args.viz:
            assert view is not None
            summary = _with_window(args.robots, kwargs, view)
        else:
            summary = run_team(args.robots, **kwargs)  # type: ignore[arg-type]
    except TeamError as exc:
        print(f"racbot-sim team: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # every process of the team was stopped on the way out
        print("racbot-sim team: interrupted", file=sys.stderr)
        return 130
    finally:
        if bridge is not None:
            bridge.view.stop()
    if args.png and view is not None:
        from racbotd.viz.team import render_team_snapshot

        render_team_snapshot(view.histories(), args.png)
        say(f"team view written to {args.png}")
    if args.json:
        print(json.dumps(summary.as_dict()))
    else:
        for line in _table(summary):
            print(line)
        if summary.failures:
            print("FAILED:\n  " + "\n  ".join(summary.failures))
            if summary.logs_dir:
                print(f"logs kept in {summary.logs_dir}")
        else:
            print("PASSED")
    return 0 if not summary.failures else 1


class _TeamFeed:
    """Telemetry from the run's thread to the view's: :meth:`offer` queues (a bounded deque,
    thread-safe append), :meth:`histories` drains into the trails on the caller's thread,
    so the view never reads a trail while it grows."""

    def __init__(self, robots: int) -> None:
        from racbotd.viz.history import TelemetryHistory

        self._queue: collections.deque[tuple[int, protocol.Telemetry]] = collections.deque(
            maxlen=10_000
        )
        self._histories = {i: TelemetryHistory() for i in range(robots)}

    def offer(self, robot_id: int, telemetry: protocol.Telemetry) -> None:
        self._queue.append((robot_id, telemetry))

    def histories(self) -> dict[int, Any]:
        while self._queue:
            robot_id, telemetry = self._queue.popleft()
            self._histories[robot_id].add(telemetry)
        return self._histories


def _fan_out(
    feeds: list[Callable[[int, protocol.Telemetry], object]],
) -> Callable[[int, protocol.Telemetry], object] | None:
    """One ``on_telemetry`` for every view of the run (None: no view)."""
    if not feeds:
        return None
    if len(feeds) == 1:
        return feeds[0]
    return lambda robot_id, telemetry: [feed(robot_id, telemetry) for feed in feeds]


class _FoxgloveBridge:
    """``--foxglove PORT``: one live Foxglove view on 127.0.0.1 with a ``/robot<id>`` set of
    channels per daemon, filled from each Telemetry the brain hears (on the run's thread;
    nothing is built while no viewer is subscribed). Raises LiveViewError."""

    def __init__(self, port: int, robots: int) -> None:
        from racbotd.foxglove.live import LiveView

        self.view = LiveView("127.0.0.1", port, name=f"racbot team of {robots}")
        self._channels = {i: self.view.add_robot(f"/robot{i}") for i in range(robots)}

    def offer(self, robot_id: int, telemetry: protocol.Telemetry) -> None:
        from racbotd.foxglove.messages import telemetry_messages

        channels, offset = self._channels[robot_id], self.view.clock_offset_s
        self.view.offer(lambda: telemetry_messages(channels, telemetry, offset))


def _with_window(robots: int, kwargs: dict[str, Any], view: _TeamFeed) -> TeamSummary:
    """The run in a thread, the team view's window in this one (GUIs want the main thread);
    the window stays after the run until it is closed."""
    from racbotd.viz.team import run_team_window

    result: dict[str, Any] = {}

    def work() -> None:
        try:
            result["summary"] = run_team(robots, **kwargs)
        except BaseException as exc:  # handed to the main thread
            result["error"] = exc

    thread = threading.Thread(target=work, name="team-run", daemon=True)
    thread.start()
    run_team_window(view.histories, title=f"racbot team of {robots}")
    thread.join()
    if "error" in result:
        raise result["error"]
    return result["summary"]


def _reexec_in_namespace() -> int:
    """Run this very command again inside a fresh namespace (every process of the team is
    started in there, so its multicast never leaves it); its exit status."""
    try:
        with loopback_namespace("team") as name:
            argv = [sys.argv[0] if sys.argv[0].endswith("racbot-sim") else sys.executable]
            if argv[0] == sys.executable:
                argv += ["-m", "sim.cli"]
            command = ["ip", "netns", "exec", name, *argv, *sys.argv[1:], "--inside-namespace"]
            process = subprocess.Popen(command)
            while True:
                try:
                    return process.wait()
                except KeyboardInterrupt:  # the team inside got the same Ctrl-C: it stops
                    continue
    except (OSError, subprocess.SubprocessError) as exc:
        print(f"racbot-sim team: error: cannot make the team's namespace: {exc}", file=sys.stderr)
        return 1


def _bounded(low: float, high: float, unit: str) -> Callable[[str], float]:
    """An argparse type: a number in [low, high] (``low`` excluded when it is 0)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not (low < value if low == 0.0 else low <= value) or not value <= high:
            raise argparse.ArgumentTypeError(f"{value:g} {unit} is outside {low:g}..{high:g}")
        return value

    return parse


def _robots(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if not 1 <= value <= MAX_ROBOTS:
        raise argparse.ArgumentTypeError(f"a team has 1 to {MAX_ROBOTS} robots, not {value}")
    return value


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a TCP port is 0 to 65535, not {value}")
    return value


def add_parser(commands: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``team`` on racbot-sim's subcommands."""
    team = commands.add_parser(
        "team",
        help="a team of N robots on one field: formation, swaps, team Halt",
        description="N racbotd daemons on one simulated field (collisions included), one "
        "vision photographing the whole field (multicast inside a namespace of its own when "
        "run as root, else UDP on loopback), and a brain program on the brain library: the "
        "robots leave a line-up, drive a formation through setTrajectory, swap places with "
        "setPoints and stop on a team Halt. Exit 0 when every robot did its part.",
    )
    team.add_argument("--robots", type=_robots, default=5, help="team size (default 5)")
    team.add_argument(
        "--duration", type=_bounded(0.0, 3600.0, "s"), default=None, metavar="S",
        help="stop the choreography after S seconds (the team Halt still comes)",
    )  # fmt: skip
    team.add_argument("--json", action="store_true", help="one JSON object on stdout")
    team.add_argument(
        "--rate-hz", type=_bounded(100.0, 1000.0, "Hz"), default=DEFAULT_RATE_HZ,
        help=f"the daemons' control rate (default {DEFAULT_RATE_HZ:g} Hz)",
    )  # fmt: skip
    team.add_argument(
        "--card-rate-hz", type=_bounded(500.0, 10000.0, "Hz"), default=DEFAULT_CARD_RATE_HZ,
        help=f"the field's step rate (default {DEFAULT_CARD_RATE_HZ:g} Hz)",
    )  # fmt: skip
    team.add_argument(
        "--vision", choices=("auto", "multicast", "unicast"), default="auto",
        help="how the vision reaches the robots (auto: multicast where a namespace can be made)",
    )  # fmt: skip
    view = team.add_mutually_exclusive_group()
    view.add_argument("--viz", action="store_true", help="show the team in a window")
    view.add_argument("--png", metavar="FILE", help="save the team view at the end")
    team.add_argument(
        "--foxglove",
        type=_port,
        metavar="PORT",
        default=None,
        help="serve a live Foxglove view on ws://127.0.0.1:PORT (0: any free port): each "
        "robot's Telemetry under /robot<id> (pose, odometry, tf, scene, telemetry, true and "
        "camera poses; no /tick: Telemetry does not carry the whole tick); the team then "
        "runs on this host's loopback (vision unicast)",
    )
    team.add_argument("--keep-logs", metavar="DIR", help="copy every process's log here")
    team.add_argument("--inside-namespace", action="store_true", help=argparse.SUPPRESS)
    team.set_defaults(handler=team_command)
    return team
