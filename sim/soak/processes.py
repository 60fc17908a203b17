"""The soak's child processes: the simulated card, the services, racbotd, the timer floor.

:class:`Processes` starts each child with its stderr in the run's directory
(:func:`sim._procs.spawn_logged`), names restarts ``vision#2``, ``vision#3``..., retries a
service whose port something outside the run holds for a moment, records every exit code,
and tells an exit it did not ask for (``unexpected_exits``) from one it did.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

from racbotd.fpga.simcard import SimCardError, SimCardFile
from sim import procstat
from sim._procs import LoggedProcess, spawn_logged, stop_logged, stop_process
from sim.card import spawn_card
from sim.soak.plan import RATE_HZ

__all__ = [
    "BIND_RETRY_S",
    "HOST",
    "START_TIMEOUT_S",
    "STOP_TIMEOUT_S",
    "Processes",
    "SoakError",
    "json_event",
]

HOST = "127.0.0.1"
START_TIMEOUT_S = 20.0
STOP_TIMEOUT_S = 10.0
BIND_RETRY_S = 10.0
"""How long a restarted service may retry a port something else holds."""
POLL_S = 0.05


class SoakError(RuntimeError):
    """The soak could not be set up (a process did not start, the daemon was never localised)."""


def json_event(lines: list[str], event: str) -> dict[str, Any] | None:
    """The last ``{"event": EVENT, ...}`` line in ``lines`` (a ``--json`` service's stdout)."""
    for line in reversed(lines):
        if line.startswith("{") and f'"event": "{event}"' in line:
            return dict(json.loads(line))
    return None


class Processes:
    """Every child of one soak run, in the run's directory ``tmp``; ``now()``: soak time."""

    def __init__(self, tmp: Path, now: Callable[[], float]) -> None:
        self.tmp = tmp
        self.now = now
        self.children: list[LoggedProcess] = []
        self.exit_codes: dict[str, int] = {}
        self.unexpected_exits: list[dict[str, Any]] = []
        self.bind_retries: list[dict[str, Any]] = []
        self.instances: Counter[str] = Counter()
        self.card_process: asyncio.subprocess.Process | None = None
        self.card_file: SimCardFile | None = None
        self.card_start: Any = None
        self.card_end: Any = None
        """The card's information page at the soak's start and at the stack's stop."""
        self._starting: set[str] = set()
        """Services waiting for their listening line (the starter watches their exit)."""
        self._stopped: set[str] = set()
        """Children stopped (or given up) by this run: their exit is no crash."""

    async def spawn(self, role: str, args: list[str]) -> LoggedProcess:
        """``python ARGS`` as the next instance of ``role``."""
        self.instances[role] += 1
        name = role if self.instances[role] == 1 else f"{role}#{self.instances[role]}"
        child = await spawn_logged(name, args, self.tmp / f"{name}.log")
        self.children.append(child)
        return child

    async def wait_event(
        self, child: LoggedProcess, event: str, timeout_s: float = START_TIMEOUT_S
    ) -> dict[str, Any]:
        """Wait (bounded) for a JSON event line; SoakError if the child exits first."""
        deadline = time.monotonic() + timeout_s
        while (found := json_event(child.stdout_lines, event)) is None:
            if child.process.returncode is not None:
                code = child.process.returncode
                raise SoakError(f"{child.name} exited ({code}): {child.log_tail(1500)}")
            if time.monotonic() > deadline:
                raise SoakError(f"{child.name} printed no {event} within {timeout_s:g} s")
            await asyncio.sleep(POLL_S)
        return found

    async def spawn_service(self, role: str, args: list[str]) -> LoggedProcess:
        """Spawn a fake service and wait for its listening line. If its port is taken (by
        something outside this run: the ports are below the ephemeral range, but a foreign
        server may sit there for a moment), retry for up to BIND_RETRY_S; such an attempt
        is counted in ``bind_retries``, not as a crash."""
        deadline = time.monotonic() + BIND_RETRY_S
        while True:
            child = await self.spawn(role, args)
            self._starting.add(child.name)
            try:
                await self.wait_event(child, "listening")
            except SoakError:
                in_use = "address already in use" in child.log_tail(1500).lower()
                if child.process.returncode is None or not in_use:
                    raise
                if time.monotonic() > deadline:
                    raise SoakError(f"{child.name}: its port stayed in use") from None
                self._stopped.add(child.name)
                self.bind_retries.append({"name": child.name, "at_s": round(self.now(), 2)})
                await asyncio.sleep(0.5)
                continue
            finally:
                self._starting.discard(child.name)
            return child

    async def stop(self, child: LoggedProcess | None) -> bool:
        """Stop ``child`` and record its exit code; False if it was stopped already."""
        if child is None or child.name in self._stopped:
            return False
        self._stopped.add(child.name)
        self.exit_codes[child.name] = await stop_logged(child, STOP_TIMEOUT_S)
        return True

    async def stop_all(self) -> None:
        """Stop every child still running (the card excepted: :meth:`stop_card`)."""
        for child in self.children:
            await self.stop(child)

    def check(self) -> str | None:
        """Why the run must stop, if a child (or the card) exited without being asked to."""
        why = None
        card = self.card_process
        if card is not None and card.returncode is not None and "card" not in self.exit_codes:
            self.exit_codes["card"] = card.returncode
            self.unexpected_exits.append(
                {"name": "card", "code": card.returncode, "at_s": round(self.now(), 2)}
            )
            why = f"the simulated card exited unexpectedly ({card.returncode})"
        for child in self.children:
            code = child.process.returncode
            expected = child.name in self._stopped or child.name in self._starting
            if code is not None and not expected:
                self._stopped.add(child.name)
                self.exit_codes[child.name] = code
                self.unexpected_exits.append(
                    {"name": child.name, "code": code, "at_s": round(self.now(), 2)}
                )
                why = f"{child.name} exited unexpectedly ({code}): {child.log_tail(600)}"
        return why

    # --- the simulated card ---

    async def start_card(self, config_path: Path, card_path: str) -> None:
        """The simulated card (the daemon maps its file; the vision watches its truth feed)."""
        try:
            self.card_process = await spawn_card(
                str(config_path),
                card_path,
                log_path=str(self.tmp / "card.log"),
                timeout_s=START_TIMEOUT_S,
            )
            self.card_file = SimCardFile(card_path)
        except SimCardError as exc:
            raise SoakError(f"the simulated card did not start: {exc}") from None

    def card_info(self) -> Any:
        """The card's information page now (SimCardError, ValueError when unreadable)."""
        assert self.card_file is not None
        return self.card_file.info()

    def mark_card_end(self) -> None:
        """Read the card's page for the report once (before the daemon stops, if it can)."""
        if self.card_file is not None and self.card_start is not None and self.card_end is None:
            with contextlib.suppress(SimCardError, ValueError):
                self.card_end = self.card_file.info()

    async def stop_card(self) -> None:
        """Close the card file and stop the card (the last child)."""
        if self.card_file is not None:
            if self.card_end is None:
                with contextlib.suppress(SimCardError, ValueError):
                    self.card_end = self.card_file.info()
            self.card_file.close()
            self.card_file = None
        if self.card_process is not None and "card" not in self.exit_codes:
            code = await stop_process(self.card_process, STOP_TIMEOUT_S)
            self.exit_codes["card"] = -9 if code is None else code

    # --- the timer floor ---

    async def timer_floor(self, name: str, duration_s: float, config_path: Path) -> dict[str, Any]:
        """The bare timerfd loop of :mod:`sim.floor` at RATE_HZ for ``duration_s``, in its
        own process ``name`` under the control loop's own scheduling code (SCHED_FIFO at the
        configured priority, mlockall, PM QoS) from the daemon's configuration file."""
        args = [
            "-m", "sim.floor", "floor",
            "--config", str(config_path),
            "--rate-hz", f"{RATE_HZ:g}",
            "--duration-s", f"{duration_s:g}",
        ]  # fmt: skip
        child = await spawn_logged(name, args, self.tmp / f"{name}.log")
        steal0 = procstat.steal_s()
        try:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(duration_s + START_TIMEOUT_S):
                    await child.process.wait()
                    if child.reader is not None:
                        await child.reader
            try:
                figures = dict(json.loads(child.stdout_lines[-1]))
            except (IndexError, json.JSONDecodeError):
                tail = child.log_tail(1500)
                raise SoakError(f"the timer floor printed no figures: {tail}") from None
        finally:
            await stop_logged(child, STOP_TIMEOUT_S)
        figures["steal_ms"] = round((procstat.steal_s() - steal0) * 1000.0)
        figures.pop("scheduling", None)
        return figures
