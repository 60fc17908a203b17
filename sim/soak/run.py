"""One soak run: the stack up, the two command streams, the faults, the samples, the stop.

:class:`Soak` owns the run's directory and ports, starts the processes
(:mod:`sim.soak.processes`) and the brain (:mod:`sim.soak.brain`), drives the streams
(:mod:`sim.soak.commands`), injects the plan's faults one after the other, samples the
daemon's memory, and hands what it observed to :func:`sim.soak.report.build_report`.
"""

from __future__ import annotations

import asyncio
import contextlib
import random
import shutil
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import tomli_w

import protocol
from sim import procstat
from sim._procs import LoggedProcess, stable_port
from sim.soak.attacks import hostile_connection
from sim.soak.brain import SoakBrain
from sim.soak.commands import Commands, brain_stream, control_stream
from sim.soak.control import ControlSource
from sim.soak.plan import (
    FAULT_EVERY_S,
    RATE_HZ,
    RSS_PERIOD_S,
    STATS_PERIOD_S,
    Fault,
    plan_faults,
)
from sim.soak.processes import HOST, START_TIMEOUT_S, Processes, SoakError, json_event
from sim.soak.report import Observations, build_report

__all__ = ["Soak", "run_soak"]

PROGRESS_PERIOD_S = 10.0
QUIESCE_S = 1.0
"""Before the brain is stopped: no command sent for this long (the replies arrive)."""
FUSED_AGE_S = 0.3
"""Camera frames are fused again once Telemetry's vision_age_s is below this."""
POLL_S = 0.05


class Soak:
    """One soak run (see :mod:`sim.soak`); :meth:`run` returns the report."""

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
        self.on_progress = on_progress
        self.plan = plan_faults(duration_s, seed, fault_every_s)
        self.seen = Observations(
            duration_s, seed, fault_every_s, self.plan, 1.0 if duration_s < 60.0 else RSS_PERIOD_S
        )
        """What the run observes, for the report (the components' counts join it at the end)."""
        self.state = self.seen.daemon
        self.floor_s = min(10.0, max(3.0, 0.05 * duration_s))
        self.keep_logs = keep_logs
        self.tmp = Path(tempfile.mkdtemp(prefix="racbot-soak-", dir="/tmp"))
        # Below the ephemeral range: the brain and the vision restart on their ports.
        ports: set[int] = set()
        while len(ports) < 3:
            ports.add(stable_port())
        self.brain_port, self.vision_port, self.truth_port = sorted(ports)
        self.control_path = str(self.tmp / "control.sock")
        self.card_path = str(self.tmp / "card")
        self.config_path = self.tmp / "racbotd.toml"
        self.t0 = time.monotonic()
        self.procs = Processes(self.tmp, self.now)
        self.control = ControlSource(self.state, self.now)
        self.brain = SoakBrain(
            self.brain_port,
            self.tmp / "brain.log",
            lambda: self.state.link("brain") == "up",
            self.procs.bind_retries,
            self.now,
        )
        self.daemon: LoggedProcess | None = None
        self.vision: LoggedProcess | None = None
        self.hard_pid: int | None = None
        self.vision_startup_s = 1.0
        self.vision_offset_s = 0.0
        self._tasks: list[asyncio.Task[Any]] = []
        rng = random.Random(seed)
        self.brain_cmd = Commands(random.Random(rng.random()), self.state.pose)
        self.control_cmd = Commands(random.Random(rng.random()), self.state.pose)
        self.hostile_rng = random.Random(rng.random())

    def now(self) -> float:
        """Seconds since the soak's start (since the construction during the start-up)."""
        return time.monotonic() - self.t0

    # --- processes ----------------------------------------------------------------------------

    async def _stop(self, child: LoggedProcess | None) -> None:
        """Stop a child; a camera's counters are kept."""
        if not await self.procs.stop(child):
            return
        assert child is not None
        if child.name.startswith("vision") and (stats := json_event(child.stdout_lines, "summary")):
            self.seen.vision_stats.append(stats.get("camera", {}))

    def _check(self) -> None:
        why = self.procs.check()
        if why is not None:
            self.seen.aborted = why
        if self.control.failure is not None and self.seen.aborted is None:
            self.seen.aborted = self.control.failure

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
                self.seen.blackouts_scheduled.add(index)
                args += ["--blackout", f"{max(0.0, start):.2f}:{end:.2f}"]
        spawned = time.monotonic()
        child = await self.procs.spawn_service("vision", args)
        listening = time.monotonic()
        self.vision_startup_s = listening - spawned
        self.vision, self.vision_offset_s = child, offset_s
        return listening

    async def _wait(self, predicate: Callable[[], bool], what: str) -> float:
        """Poll ``predicate`` (bounded); how long it took. SoakError on timeout or a crash."""
        started = time.monotonic()
        while not predicate():
            self._check()
            if self.seen.aborted:
                raise SoakError(self.seen.aborted)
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
            await asyncio.sleep(POLL_S)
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

    def _found_control_loop(self) -> bool:
        if self.daemon is not None and self.hard_pid is None:
            with contextlib.suppress(OSError):
                self.hard_pid = procstat.control_loop_pid(self.daemon.process.pid)
        return self.hard_pid is not None

    async def _start(self) -> None:
        await self._start_vision(blackouts=False)
        self.daemon = await self.procs.spawn(
            "racbotd", ["-m", "racbotd.cli", "--config", str(self.config_path)]
        )
        await self._wait(lambda: Path(self.control_path).exists(), "racbotd's control socket")
        await self._wait(self._found_control_loop, "racbotd's control loop process")
        await self.control.connect(self.control_path)
        self._tasks.append(asyncio.create_task(self.control.watch()))
        await self._wait(
            lambda: self.state.telemetry is not None and self.state.telemetry.localised,
            "racbotd to be localised by vision",
        )
        await self._start_brain()

    async def _start_brain(self) -> float:
        """A brain instance, then the daemon's link to it; opens the gate. How long the link
        took to come up."""
        await self.brain.start()
        waited = await self._wait(
            lambda: self.state.link("brain") == "up" and self.brain.connected,
            "racbotd's brain link",
        )
        self.brain.gate.set()
        return waited

    # --- the streams --------------------------------------------------------------------------

    async def _stats_poll(self) -> None:
        while True:
            await asyncio.sleep(STATS_PERIOD_S)
            self.control.send(self.control_cmd.status(), poll=True)
            self.control.expire()

    async def _quiesce_brain(self) -> None:
        self.brain.gate.clear()
        await asyncio.sleep(QUIESCE_S)

    # --- faults -------------------------------------------------------------------------------

    async def _faults(self) -> None:
        for fault in self.plan.faults:
            await asyncio.sleep(max(0.0, fault.at_s - self.now()))
            started = self.now()
            detail = await self._inject(fault)
            self.seen.fault_log.append(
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
            await self.brain.stop()
            await asyncio.sleep(params["down_s"])
            return {"reconnected_s": round(await self._start_brain(), 2)}
        return await hostile_connection(
            self.control_path, params["attack"], self.hostile_rng, self.seen.hostile
        )

    async def _restart_vision(self, down_s: float, offset_s: float) -> float:
        await self._stop(self.vision)
        await asyncio.sleep(down_s)
        return await self._start_vision(offset_s)

    def _fusing_since(self, since: float) -> bool:
        t = self.state.telemetry
        if t is None or t.vision_age_s is None or self.state.telemetry_s < since + 0.1:
            return False
        return t.vision_age_s < FUSED_AGE_S and self.state.telemetry_s - t.vision_age_s > since

    async def _vision_back(self, since: float) -> float | None:
        """Seconds from ``since`` (monotonic) until the daemon fuses camera frames again
        (Telemetry's ``vision_age_s`` names a frame fused after it); None: not within
        START_TIMEOUT_S."""
        with contextlib.suppress(SoakError):
            await self._wait(lambda: self._fusing_since(since), "camera frames fused again")
            return round(self.state.telemetry_s - since, 2)
        if self.seen.aborted:
            raise SoakError(self.seen.aborted)
        return None

    # --- sampling and progress ----------------------------------------------------------------

    async def _sample_rss(self) -> None:
        assert self.daemon is not None
        while True:
            with contextlib.suppress(OSError, RuntimeError):
                self.seen.rss.append((self.now(), procstat.rss_mb(self.daemon.process.pid)))
            if self.hard_pid is not None:
                with contextlib.suppress(OSError, RuntimeError):
                    self.seen.rss_hard.append((self.now(), procstat.rss_mb(self.hard_pid)))
            await asyncio.sleep(self.seen.rss_period_s)

    def _progress(self) -> str:
        t = self.state.telemetry
        window = self.control.windows[-1] if self.control.windows else None
        loop = (
            f"jitter p99 {window['jitter_p99_us']:.0f} us, tick p99 {window['tick_p99_us']:.0f} "
            f"us, {window['overruns']:.0f} overruns"
            if window
            else "loop -"
        )
        rss = f"{self.seen.rss[-1][1]:.1f} MiB" if self.seen.rss else "-"
        return (
            f"t={self.now():6.1f} s  {t.mode if t else '-':10s} "
            f"{'localised' if t and t.localised else 'NOT localised'}  rss {rss}  {loop}  "
            f"brain written {sum(self.brain.written.values())} (acked by finished brains "
            f"{self.brain.acked_by_finished()})  control {self.control.stats.commands_sent} "
            f"sent/{len(self.control.book)} pending  "
            f"faults {len(self.seen.fault_log)}/{len(self.plan.faults)}"
        )

    # --- the run ------------------------------------------------------------------------------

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
            self.brain.close()
            shutil.rmtree(self.tmp, ignore_errors=True)

    async def _soak(self) -> None:
        """The streams, the faults and the samples for the run's duration, then the stop."""
        workers = (
            brain_stream(self.brain_cmd, self.brain.send),
            control_stream(self.control_cmd, self.control.send),
            self._stats_poll(),
            self._sample_rss(),
            self._faults(),
        )
        self._tasks += [asyncio.create_task(w) for w in workers]
        next_progress = PROGRESS_PERIOD_S
        while self.now() < self.duration_s and not self.seen.aborted:
            await asyncio.sleep(0.1)
            self._check()
            if self.control.closed and not self.seen.aborted:
                self.seen.aborted = "racbotd closed the control connection"
            for task in self._tasks:
                if task.done() and not task.cancelled() and task.exception() is not None:
                    self.seen.aborted = f"soak task failed: {task.exception()!r}"
            if self.now() >= next_progress:
                next_progress += PROGRESS_PERIOD_S
                self.on_progress(self._progress())
        fault_task = self._tasks[-1]
        if not fault_task.done() and not self.seen.aborted:  # let a last fault finish
            with contextlib.suppress(Exception):
                async with asyncio.timeout(START_TIMEOUT_S + 10.0):
                    await asyncio.shield(fault_task)
            failed = fault_task.done() and not fault_task.cancelled()
            if failed and fault_task.exception() is not None:
                self.seen.aborted = f"fault injection failed: {fault_task.exception()}"
        for task in self._tasks[1:]:
            task.cancel()
        self.seen.duration_done_s = self.now()
        await asyncio.gather(*self._tasks[1:], return_exceptions=True)

    async def _run(self) -> dict[str, Any]:
        floors: dict[str, dict[str, float]] = {}
        final_status: protocol.Status | None = None
        procs = self.procs
        try:
            self._write_config()
            await procs.start_card(self.config_path, self.card_path)
            self.on_progress(
                f"timer floor ({self.floor_s:g} s, bare timerfd loop at 1 kHz, SCHED_FIFO as "
                "the control loop, the card running)"
            )
            floors["before"] = await procs.timer_floor(
                "floor-before", self.floor_s, self.config_path
            )
            await self._start()
            procs.card_start = procs.card_info()
            self.t0 = time.monotonic()
            self.on_progress(
                f"stack up and localised; soaking {self.duration_s:g} s, seed {self.seed}, "
                f"{len(self.plan.faults)} faults, warm-up {self.seen.warmup_s:g} s"
            )
            await self._soak()
            self.brain.gate.clear()
            if not self.seen.aborted:
                final_status = await self.control.final_status()
            await asyncio.sleep(QUIESCE_S)
            self.control.give_up()
        finally:
            for task in self._tasks:
                task.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            await self.control.close()
            procs.mark_card_end()  # before the daemon stops
            await self.brain.stop()
            for child in (self.daemon, self.vision):
                await self._stop(child)
            await procs.stop_all()  # anything else still running
            if not self.seen.aborted and procs.card_process is not None:
                with contextlib.suppress(SoakError):  # the floor after, the card still running
                    floors["after"] = await procs.timer_floor(
                        "floor-after", self.floor_s, self.config_path
                    )
            await procs.stop_card()
            if self.keep_logs is not None:
                self._keep_logs(self.keep_logs)
        return build_report(self._observations(), floors, final_status)

    def _keep_logs(self, into: Path) -> None:
        """The logs and the daemon's flight recording (for replay / viz --png) into ``into``."""
        into.mkdir(parents=True, exist_ok=True)
        for log in self.tmp.glob("*.log"):
            shutil.copy(log, into / log.name)
        recordings = self.tmp / "recordings"
        if recordings.is_dir():
            shutil.copytree(recordings, into / "recordings", dirs_exist_ok=True)

    def _observations(self) -> Observations:
        """The run's observations with the components' counts joined."""
        seen, procs, control, brain = self.seen, self.procs, self.control, self.brain
        seen.exit_codes, seen.unexpected_exits = procs.exit_codes, procs.unexpected_exits
        seen.bind_retries = procs.bind_retries
        seen.card_start, seen.card_end = procs.card_start, procs.card_end
        seen.windows, seen.control, seen.control_by_type = (
            control.windows,
            control.stats,
            control.by_type,
        )
        seen.control_pending = len(control.book)
        seen.brain_written, seen.brain_summaries = brain.written, brain.summaries
        seen.brain_instances = brain.instances
        return seen


def run_soak(
    minutes: float,
    seed: int = 1,
    fault_every_s: float = FAULT_EVERY_S,
    on_progress: Callable[[str], None] | None = None,
    keep_logs: Path | None = None,
) -> dict[str, Any]:
    """Run a soak (:mod:`sim.soak`); the report. SoakError when the stack cannot start.
    ``keep_logs``: copy the processes' logs (the brain's included) and the daemon's flight
    recording (``recordings/``) into this directory."""
    if not sys.platform.startswith("linux"):
        raise SoakError("the soak needs Linux (timerfd, /proc, AF_UNIX)")
    from racbotd.eventloop import loop_factory

    factory, _ = loop_factory()
    soak = Soak(minutes * 60.0, seed, fault_every_s, on_progress or (lambda _line: None), keep_logs)
    with asyncio.Runner(loop_factory=factory) as runner:
        return runner.run(soak.run())
