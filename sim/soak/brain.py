"""The soak's brain: the project's fake brain (:class:`sim.brain_service.BrainService`, on
the brain library) in this process, fed the brain stream's commands.

Each instance is a fresh service on the brain port (a ``brain_reconnect`` fault stops one and
starts the next, as a restarted brain program would be: new connection, new numbering, no
command in force). A command goes out only while the daemon reports its brain link up and
the service has it connected; the service matches every reply, gives up a command after
:data:`~sim.soak.plan.REPLY_TIMEOUT_S` and re-sends the command in force when Telemetry shows
a fault. At its stop an instance's summary (:class:`~sim.brain_service.BrainSummary`) joins
``summaries``; its log (commands, replies, Telemetry) goes to ``brain.log`` in the run's
directory.
"""

from __future__ import annotations

import asyncio
import errno
import logging
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import protocol
from sim.brain_service import BrainService
from sim.scenario import Scenario, ScenarioCommand
from sim.soak.plan import REPLY_TIMEOUT_S
from sim.soak.processes import BIND_RETRY_S, HOST, SoakError

__all__ = ["SoakBrain"]

LOGGERS = ("sim.brain", "racbotd.brain")
"""The service's and the library's loggers: to the run's brain.log, not to our stderr."""
LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"
SEND_POLL_S = 0.02
EMPTY_SCENARIO = Scenario("<soak stream>", (), "racbot-sim soak: commands come from its stream")


class SoakBrain:
    """The brain side of a soak: a :class:`BrainService` at a time on ``port``.

    ``link_up()`` says whether the daemon reports its brain link up (from its Telemetry);
    ``bind_retries`` (shared with the processes) records a start that found the port taken.
    """

    def __init__(
        self,
        port: int,
        log_path: Path,
        link_up: Callable[[], bool],
        bind_retries: list[dict[str, Any]],
        now: Callable[[], float],
    ) -> None:
        self.port = port
        self.link_up = link_up
        self.bind_retries = bind_retries
        self.now = now
        self.service: BrainService | None = None
        self.instances = 0
        self.summaries: list[dict[str, Any]] = []
        self.written: Counter[str] = Counter()
        """Commands of the stream handed to the service and sent, by type."""
        self.gate = asyncio.Event()
        """Set while commands may go out (cleared to quiesce before a stop)."""
        self._handler = logging.FileHandler(log_path)
        self._handler.setFormatter(logging.Formatter(LOG_FORMAT))
        self._saved: list[tuple[logging.Logger, int, bool]] = []
        for name in LOGGERS:
            logger = logging.getLogger(name)
            self._saved.append((logger, logger.level, logger.propagate))
            logger.setLevel(logging.INFO)
            logger.propagate = False
            logger.addHandler(self._handler)

    @property
    def connected(self) -> bool:
        """The service has the daemon connected."""
        return self.service is not None and self.service.connections > 0

    async def start(self) -> None:
        """A new instance on the port; retried for up to BIND_RETRY_S while it is taken."""
        deadline = time.monotonic() + BIND_RETRY_S
        while True:
            service = BrainService(
                EMPTY_SCENARIO, host=HOST, port=self.port, reply_timeout_s=REPLY_TIMEOUT_S
            )
            try:
                await service.start()
            except OSError as exc:
                if exc.errno != errno.EADDRINUSE:
                    raise SoakError(f"the brain cannot listen on port {self.port}: {exc}") from None
                if time.monotonic() > deadline:
                    raise SoakError("brain: its port stayed in use") from None
                name = "brain" if not self.instances else f"brain#{self.instances + 1}"
                self.bind_retries.append({"name": name, "at_s": round(self.now(), 2)})
                await asyncio.sleep(0.5)
                continue
            self.instances += 1
            self.service = service
            return

    async def stop(self) -> None:
        """Stop the instance (its pending commands become unanswered); keep its summary."""
        service, self.service = self.service, None
        if service is None:
            return
        await service.stop()
        self.summaries.append(service.summary().as_dict())

    def close(self) -> None:
        """Give the loggers back as they were (after the last :meth:`stop`)."""
        for logger, level, propagate in self._saved:
            logger.removeHandler(self._handler)
            logger.setLevel(level)
            logger.propagate = propagate
        self._saved.clear()
        self._handler.close()

    async def send(self, message: protocol.Message) -> None:
        """Send one command of the stream, once the gate is open and the link up."""
        while True:
            if self.gate.is_set() and self.link_up() and self.connected:
                assert self.service is not None
                if self.service.inject(ScenarioCommand(0.0, message, 0)):
                    self.written[message.type] += 1
                    return
            await asyncio.sleep(SEND_POLL_S)

    def acked_by_finished(self) -> int:
        """Commands acked, summed over the instances stopped so far (the progress line)."""
        return sum(int(s.get("acked", 0)) for s in self.summaries)
