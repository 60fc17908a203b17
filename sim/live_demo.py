"""The README's main job: the simulated card, vision, racbotd and the brain as processes.

``racbot-sim demo`` starts, on free loopback ports and a private temporary directory:

1. the simulated card (``racbot-sim card``): the plant and the HOSTMOT-4 register model
   behind a card file, on its own clock, publishing the true pose on a truth feed;
2. the fake vision (``racbot-sim vision``), photographing that truth feed;
3. ``racbotd`` on the sim backend (it maps the card file like the robot's card; its control
   loop runs in a process of its own), configured by a generated TOML file;
4. once the daemon reports itself localised on its control socket, the fake brain
   (``racbot-sim brain``) with the built-in scenario: streamed setVelocity, setTrajectory,
   Kick, Halt, StatusRequest, and a final setPoint. Like a real brain it re-sends its
   command in force when Telemetry shows a fault.

While it runs, this process watches the daemon's Telemetry on the control socket and the
true pose on the truth feed and prints a line a second. At the end it asks for a Status
(loop statistics), stops the brain, the daemon, the vision and the card with SIGTERM (each
must exit 0), reads the brain's JSON summary and judges the run (:func:`judge`): every
command answered, the Halt stopped the robot, the robot within :data:`GOAL_TOLERANCE_M` of
the final setPoint, no fault still held, no refusal other than a Kick during a fault.
``--repeat N`` runs it N times and summarises all of them.

``--network PROFILE`` (:data:`sim.impair.PROFILES`; default ``none``: the links as above,
direct TCP) puts radio conditions between racbotd and the services: the vision serves UDP
only and racbotd subscribes through a :class:`~sim.impair.UdpImpairProxy`, the brain link
goes through a :class:`~sim.impair.TcpImpairProxy`; both proxies run in this process
(:func:`demo_network`), the generated config points at them (:func:`demo_config`) and the
summary carries their counters (``network_counters``). The judge is the same.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import random
import shutil
import signal
import sys
import tempfile
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

import protocol
from racbotd.control_client import ControlClient, ControlSocketError
from racbotd.fpga.simcard import SimCardError
from sim._procs import (
    LoggedProcess,
    free_port,
    free_udp_port,
    spawn_logged,
    stop_logged,
    stop_process,
)
from sim.card import spawn_card
from sim.impair import NetworkProfile, TcpImpairProxy, UdpImpairProxy, get_profile
from sim.scenario import Scenario, demo_scenario_path, load_scenario
from sim.truth import TruthSubscriber

__all__ = [
    "DemoNetwork",
    "LiveDemoError",
    "LiveDemoSummary",
    "demo_config",
    "demo_network",
    "format_network",
    "run_live_demo",
]

START_TIMEOUT_S = 20.0
"""Bound on each start-up wait (a process listening, the daemon localised)."""
STOP_TIMEOUT_S = 10.0
"""Bound on a process's exit after SIGTERM; then it is killed and the demo fails."""
SETTLE_MIN_S = 5.0
SETTLE_MAX_S = 20.0
"""After the scenario's last command the run goes on at least SETTLE_MIN_S, then ends once
the robot has been at rest (true speed below AT_REST_MPS) for AT_REST_FOR_S, at the latest
after SETTLE_MAX_S (the final setPoint needs a few seconds, more from far away)."""
AT_REST_MPS = 0.005
AT_REST_FOR_S = 1.0
HALT_STOPPED_MPS = 0.02
"""True speed below which the robot counts as stopped after the Halt."""
HALT_STOP_WITHIN_S = 1.5
"""The robot must be below HALT_STOPPED_MPS this soon after the daemon reports "halted"."""
GOAL_TOLERANCE_M = 0.02
"""A run fails when the true robot ends farther than this from the final setPoint [m]."""
TOLERATED_ERRORS = frozenset({"fault_active"})
"""Refusals that do not fail a run: a Kick refused while a fault held the outputs (the brain
then re-sends its command in force, which clears the fault)."""


class LiveDemoError(RuntimeError):
    """A piece of the demo did not start or did not stop cleanly (the message says which)."""


@dataclass
class LiveDemoSummary:
    """What the demo reports; the JSON output is this object."""

    duration_s: float = 0.0
    commands_sent: int = 0
    commands_acked: int = 0
    errors: int = 0
    error_codes: dict[str, int] = field(default_factory=dict)
    unanswered: int = 0
    final_pose_error_m: float | None = None
    final_heading_error_rad: float | None = None
    halt_ok: bool = False
    halt_stop_s: float | None = None
    loop_overruns: int | None = None
    loop_rate_hz: float | None = None
    loop_jitter_p99_us: float | None = None
    telemetry_received: int = 0
    estimate_error_max_m: float = 0.0
    """Largest |EKF estimate - true position| over the Telemetry snapshots."""
    faults: list[str] = field(default_factory=list)
    """Distinct faults the daemon reported in Telemetry (a stall > 20 ms trips the card)."""
    exit_codes: dict[str, int] = field(default_factory=dict)
    fault_held: bool = False
    """The last Telemetry still showed a fault (the outputs held off)."""
    missed_tick_fraction: float | None = None
    """Control-loop deadlines missed over the loop's statistics window."""
    resent: int = 0
    """Commands the brain re-sent because Telemetry showed a fault."""
    failures: list[str] = field(default_factory=list)
    """Why the run failed (empty: it passed), from :func:`judge`."""
    logs_dir: str | None = None
    """Where a failed run's logs and flight recording were kept (without ``--keep-logs``)."""
    network: str = "none"
    """The radio-condition profile of the links (``--network``)."""
    network_counters: dict[str, Any] = field(default_factory=dict)
    """The impairment proxies' counters (``vision_udp``, ``brain_tcp``); empty for ``none``."""


@dataclass
class DemoNetwork:
    """The demo's links: where racbotd connects, how the vision serves, the proxies if any."""

    profile: NetworkProfile
    brain_url: str
    vision_url: str
    vision_args: list[str]
    """The vision service's transport options (``--tcp-port P --no-udp`` or the UDP pair)."""
    udp: UdpImpairProxy | None = None
    tcp: TcpImpairProxy | None = None

    def counters(self) -> dict[str, Any]:
        """The proxies' counters by link (empty without proxies)."""
        out: dict[str, Any] = {}
        if self.udp is not None:
            out["vision_udp"] = self.udp.counters()
        if self.tcp is not None:
            out["brain_tcp"] = self.tcp.counters()
        return out


@contextlib.asynccontextmanager
async def demo_network(
    network: str, brain_port: int, vision_port: int, seed: int | None = None
) -> AsyncIterator[DemoNetwork]:
    """The links of a demo whose brain listens on ``brain_port`` (TCP) and whose vision
    serves on ``vision_port``: direct TCP for ``none``; else the vision on UDP behind a UDP
    proxy and the brain behind a TCP proxy, both with the profile's impairment, stopped on
    exit. Raises ImpairmentError for an unknown profile."""
    profile = get_profile(network)
    if profile.name == "none":
        yield DemoNetwork(
            profile,
            f"tcp://127.0.0.1:{brain_port}",
            f"tcp://127.0.0.1:{vision_port}",
            ["--tcp-port", str(vision_port), "--no-udp"],
        )
        return
    rng = random.Random(seed)
    udp = UdpImpairProxy(("127.0.0.1", vision_port), profile.datagram, seed=rng.getrandbits(64))
    tcp = TcpImpairProxy(("127.0.0.1", brain_port), profile.stream, seed=rng.getrandbits(64))
    async with udp, tcp:
        assert udp.address is not None and tcp.address is not None
        yield DemoNetwork(
            profile,
            f"tcp://{tcp.address[0]}:{tcp.address[1]}",
            f"udp://{udp.address[0]}:{udp.address[1]}",
            ["--udp-port", str(vision_port), "--no-tcp"],
            udp,
            tcp,
        )


def demo_config(tmp: Path, network: DemoNetwork, truth_port: int) -> dict[str, Any]:
    """racbotd's configuration for a demo in ``tmp`` (links as ``network`` says)."""
    return {
        "links": {
            "brain_url": network.brain_url,
            "vision_url": network.vision_url,
            "control_socket_path": str(tmp / "control.sock"),
            "reconnect_max_s": 0.5,
        },
        "sim": {"truth_url": f"tcp://127.0.0.1:{truth_port}", "card_path": str(tmp / "card")},
        "recorder": {"directory": str(tmp / "recordings")},
    }


def format_network(summary: LiveDemoSummary) -> list[str]:
    """Lines describing the proxies' counters (none for ``--network none``)."""
    lines = []
    udp = summary.network_counters.get("vision_udp")
    if udp is not None:
        for label, key in (("robot -> vision", "up"), ("vision -> robot", "down")):
            c = udp[key]
            share = c["lost"] / c["received"] if c["received"] else 0.0
            lines.append(
                f"network {summary.network}: vision (UDP) {label}: {c['received']} datagrams, "
                f"{c['lost']} lost ({share:.1%}), {c['duplicated']} duplicated, "
                f"{c['reordered']} reordered, {c['forwarded']} forwarded"
            )
    tcp = summary.network_counters.get("brain_tcp")
    if tcp is not None:
        up, down = tcp["up"], tcp["down"]
        lines.append(
            f"network {summary.network}: brain (TCP): {tcp['connections_total']} connection(s), "
            f"robot -> brain {up['bytes_out']} B in {up['received']} chunks, brain -> robot "
            f"{down['bytes_out']} B in {down['received']} chunks, "
            f"{up['stalls'] + down['stalls']} stalls"
        )
    return lines


def _last_setpoint(scenario: Scenario) -> protocol.SetPoint | None:
    points = [c.message for c in scenario.commands if isinstance(c.message, protocol.SetPoint)]
    return points[-1] if points else None


async def _wait_for(predicate: Callable[[], bool], what: str, procs: list[LoggedProcess]) -> None:
    try:
        async with asyncio.timeout(START_TIMEOUT_S):
            while not predicate():
                for proc in procs:
                    if proc.process.returncode is not None:
                        raise LiveDemoError(
                            f"{proc.name} exited with {proc.process.returncode} while waiting "
                            f"for {what}"
                        )
                await asyncio.sleep(0.02)
    except TimeoutError:
        raise LiveDemoError(f"timed out after {START_TIMEOUT_S:g} s waiting for {what}") from None


async def _run(
    duration_s: float | None,
    on_progress: Callable[[str], None],
    keep_logs: Path | None,
    network: str = "none",
) -> LiveDemoSummary:
    scenario = load_scenario(demo_scenario_path())
    goal = _last_setpoint(scenario)
    fixed = duration_s is not None
    run_s = duration_s if duration_s is not None else scenario.duration_s + SETTLE_MAX_S
    settle_from_s = scenario.duration_s + SETTLE_MIN_S
    impaired = get_profile(network).name != "none"
    tmp = Path(tempfile.mkdtemp(prefix="racbot-demo-"))
    brain_port = free_port()
    vision_port = free_udp_port() if impaired else free_port()
    truth_port = free_port()
    control_path = str(tmp / "control.sock")
    card_path = str(tmp / "card")
    config_path = tmp / "racbotd.toml"
    links = contextlib.AsyncExitStack()
    summary = LiveDemoSummary(network=network)
    procs: list[LoggedProcess] = []
    truth = TruthSubscriber("127.0.0.1", truth_port, reconnect_s=0.1)
    control: ControlClient | None = None
    watcher: asyncio.Task[None] | None = None
    state: dict[str, Any] = {"mode": None, "localised": False, "halted_at": None}
    speeds: list[tuple[float, float]] = []  # (time, true speed)
    card: asyncio.subprocess.Process | None = None
    net: DemoNetwork | None = None
    try:
        net = await links.enter_async_context(demo_network(network, brain_port, vision_port))
        config_path.write_text(tomli_w.dumps(demo_config(tmp, net, truth_port)))
        try:
            card = await spawn_card(
                str(config_path), card_path, log_path=str(tmp / "card.log"), timeout_s=20.0
            )
        except SimCardError as exc:
            raise LiveDemoError(f"the simulated card did not start: {exc}") from None
        vision = await spawn_logged(
            "vision",
            [
                "-m",
                "sim.cli",
                "vision",
                *net.vision_args,
                "--truth",
                f"tcp://127.0.0.1:{truth_port}",
            ],
            tmp / "vision.log",
        )
        procs.append(vision)
        daemon = await spawn_logged(
            "racbotd", ["-m", "racbotd.cli", "--config", str(config_path)], tmp / "racbotd.log"
        )
        procs.append(daemon)
        await _wait_for(lambda: os.path.exists(control_path), "racbotd's control socket", procs)
        await truth.start()
        for _attempt in range(50):
            try:
                control = await ControlClient.connect(control_path)
                break
            except ControlSocketError:
                await asyncio.sleep(0.1)
        if control is None:
            raise LiveDemoError(f"cannot connect to racbotd's control socket {control_path}")

        async def watch(client: ControlClient) -> None:
            while (message := await client.next()) is not None:
                if isinstance(message, protocol.Telemetry):
                    summary.telemetry_received += 1
                    # The truth when the snapshot arrives (both at most a few ms old): the
                    # estimate's error, not the age difference of two feeds.
                    poses_now = truth.latest()
                    if poses_now:
                        est = message.pose
                        state["estimate_error_m"] = math.hypot(
                            est.x_m - poses_now[0].x_m, est.y_m - poses_now[0].y_m
                        )
                        summary.estimate_error_max_m = max(
                            summary.estimate_error_max_m, state["estimate_error_m"]
                        )
                    if message.mode == "halted" and state["mode"] != "halted":
                        state["halted_at"] = time.monotonic()
                    state["mode"] = message.mode
                    for fault in message.faults:
                        if fault not in summary.faults and len(summary.faults) < 16:
                            summary.faults.append(fault)
                    state["localised"] = message.localised
                    state["telemetry"] = message
                elif isinstance(message, protocol.Status):
                    state["status"] = message

        watcher = asyncio.create_task(watch(control))
        await _wait_for(lambda: state["localised"], "racbotd to be localised by vision", procs)
        on_progress(
            f"racbotd is up and localised; starting the brain ({len(scenario.commands)} "
            f"commands over {scenario.duration_s:g} s), running "
            + (f"{run_s:g} s" if fixed else f"until the robot rests (at most {run_s:g} s)")
        )
        brain = await spawn_logged(
            "brain",
            ["-m", "sim.cli", "brain", "--port", str(brain_port), "--json"],
            tmp / "brain.log",
        )
        procs.append(brain)
        t0 = time.monotonic()
        last_pose: tuple[float, float, float] | None = None
        next_line = t0 + 1.0
        while (now := time.monotonic()) - t0 < run_s:
            await asyncio.sleep(0.05)
            for proc in procs:
                if proc.process.returncode is not None:
                    raise LiveDemoError(f"{proc.name} exited early ({proc.process.returncode})")
            poses = truth.latest()
            if poses:
                pose = (poses[0].x_m, poses[0].y_m, time.monotonic())
                if last_pose is not None and pose[2] > last_pose[2]:
                    speed = math.hypot(pose[0] - last_pose[0], pose[1] - last_pose[1]) / (
                        pose[2] - last_pose[2]
                    )
                    speeds.append((pose[2], speed))
                last_pose = pose
            if now >= next_line:
                next_line += 1.0
                on_progress(_progress_line(now - t0, state, poses))
            if not fixed and now - t0 >= settle_from_s and _at_rest(speeds, now):
                break
        seq = control.send(protocol.StatusRequest(seq=0))
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(5.0):
                while getattr(state.get("status"), "in_reply_to", None) != seq:
                    await asyncio.sleep(0.02)
        summary.duration_s = time.monotonic() - t0
        poses = truth.latest()
        if goal is not None and poses:
            summary.final_pose_error_m = math.hypot(
                poses[0].x_m - goal.x_m, poses[0].y_m - goal.y_m
            )
            if goal.heading_rad is not None:
                summary.final_heading_error_rad = abs(
                    math.remainder(poses[0].heading_rad - goal.heading_rad, math.tau)
                )
        status = state.get("status")
        if isinstance(status, protocol.Status) and status.loop is not None:
            summary.loop_overruns = status.loop.overruns
            summary.loop_rate_hz = status.loop.rate_hz
            summary.loop_jitter_p99_us = status.loop.jitter_p99_us
            ticks = status.counters.get("ticks", 0)
            missed = status.counters.get("ticks_missed", 0)
            if ticks + missed > 0:
                summary.missed_tick_fraction = missed / (ticks + missed)
        last = state.get("telemetry")
        if isinstance(last, protocol.Telemetry):
            summary.fault_held = last.mode == "fault" or bool(last.faults)
        halted_at = state["halted_at"]
        if halted_at is not None:
            stopped = [t for t, v in speeds if t >= halted_at and v < HALT_STOPPED_MPS]
            if stopped and stopped[0] - halted_at <= HALT_STOP_WITHIN_S:
                summary.halt_ok = True
                summary.halt_stop_s = stopped[0] - halted_at
    finally:
        if watcher is not None:
            watcher.cancel()
            await asyncio.gather(watcher, return_exceptions=True)
        if control is not None:
            await control.close()
        await truth.stop()
        for proc in reversed(procs):  # brain, daemon, vision
            summary.exit_codes[proc.name] = await stop_logged(proc, STOP_TIMEOUT_S)
        if card is not None:
            code = await stop_process(card, STOP_TIMEOUT_S)
            summary.exit_codes["card"] = -signal.SIGKILL if code is None else code
        if net is not None:
            summary.network_counters = net.counters()
        await links.aclose()  # the proxies (if any), after every process stopped
        if keep_logs is not None:
            keep_logs.mkdir(parents=True, exist_ok=True)
            for log in tmp.glob("*.log"):
                shutil.copy(log, keep_logs / log.name)
            recordings = tmp / "recordings"
            if recordings.is_dir():  # the daemon's flight recording: replay / viz --png
                shutil.copytree(recordings, keep_logs / "recordings", dirs_exist_ok=True)
        failed = {name: code for name, code in summary.exit_codes.items() if code != 0}
        logs = {p.name: (tmp / f"{p.name}.log").read_text(errors="replace")[-2000:] for p in procs}
        if failed or sys.exc_info()[0] is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    if failed:
        details = "\n".join(f"--- {name} log tail ---\n{logs.get(name, '')}" for name in failed)
        raise LiveDemoError(f"processes did not stop cleanly: {failed}\n{details}")
    try:
        _judge_with_brain(summary, brain)
    finally:
        if summary.failures and keep_logs is None:
            # A failed run keeps its logs and recording for a look (replay, viz --png).
            for path in (card_path, control_path):
                with contextlib.suppress(OSError):
                    os.unlink(path)
            summary.logs_dir = str(tmp)
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    return summary


def _judge_with_brain(summary: LiveDemoSummary, brain: LoggedProcess) -> None:
    """The brain's own summary into ``summary``, then the verdict."""
    brain_summary = next(
        (
            json.loads(line)
            for line in brain.stdout_lines
            if line.startswith("{") and '"summary"' in line
        ),
        None,
    )
    if brain_summary is None:
        raise LiveDemoError("the brain printed no summary")
    summary.commands_sent = brain_summary["commands_sent"]
    summary.commands_acked = brain_summary["acked"]
    summary.error_codes = dict(brain_summary["errors"])
    summary.errors = sum(summary.error_codes.values())
    summary.unanswered = brain_summary["unanswered"]
    summary.resent = brain_summary.get("resent", 0)
    summary.failures = judge(summary)


def judge(summary: LiveDemoSummary) -> list[str]:
    """Why a run failed (empty: it passed); see the module docstring."""
    failures = []
    if summary.unanswered:
        failures.append(f"{summary.unanswered} commands unanswered")
    bad = {k: v for k, v in summary.error_codes.items() if k not in TOLERATED_ERRORS}
    if bad:
        failures.append(f"commands refused: {bad}")
    if not summary.halt_ok:
        failures.append("the Halt did not stop the robot")
    if summary.final_pose_error_m is None:
        failures.append("no final setPoint error (no truth at the end)")
    elif summary.final_pose_error_m > GOAL_TOLERANCE_M:
        failures.append(
            f"the robot ended {summary.final_pose_error_m * 100:.1f} cm from the final setPoint "
            f"(limit {GOAL_TOLERANCE_M * 100:g} cm)"
        )
    if summary.fault_held:
        failures.append(f"a fault was still held at the end: {summary.faults}")
    return failures


def _at_rest(speeds: list[tuple[float, float]], now: float) -> bool:
    """The true speed stayed below AT_REST_MPS over the last AT_REST_FOR_S."""
    recent = [v for t, v in speeds[-200:] if t >= now - AT_REST_FOR_S]
    return len(recent) >= 5 and max(recent) < AT_REST_MPS


def _progress_line(t_s: float, state: dict[str, Any], poses: Any) -> str:
    telemetry = state.get("telemetry")
    true = f"({poses[0].x_m:+.3f}, {poses[0].y_m:+.3f})" if poses else "(no truth)"
    if not isinstance(telemetry, protocol.Telemetry):
        return f"t={t_s:5.1f} s  true={true}"
    error = state.get("estimate_error_m", math.nan) * 1000
    loop = telemetry.loop
    timing = f"  loop p99 {loop.jitter_p99_us:.0f} us" if loop is not None else ""
    return (
        f"t={t_s:5.1f} s  {telemetry.mode:10s} true={true}  est.err={error:4.1f} mm  "
        f"v={telemetry.v_mps:.2f} m/s  m_hat={telemetry.mass_kg:.2f} kg{timing}"
    )


def run_live_demo(
    duration_s: float | None = None,
    on_progress: Callable[[str], None] | None = None,
    keep_logs: Path | None = None,
    network: str = "none",
) -> LiveDemoSummary:
    """Run the demo (see the module docstring) with the links under ``network`` (a
    :data:`sim.impair.PROFILES` name); raises LiveDemoError when a piece fails, ImpairmentError
    for an unknown profile."""
    from racbotd.eventloop import loop_factory

    factory, _ = loop_factory()
    with asyncio.Runner(loop_factory=factory) as runner:
        return runner.run(_run(duration_s, on_progress or (lambda _line: None), keep_logs, network))
