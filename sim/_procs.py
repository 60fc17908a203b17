"""Child processes on loopback for the demo, the live benchmarks and the process tests."""

from __future__ import annotations

import asyncio
import contextlib
import os
import random
import signal
import socket
import sys
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "LoggedProcess",
    "child_env",
    "free_port",
    "free_udp_port",
    "rss_mb",
    "spawn_logged",
    "stable_port",
    "stop_logged",
    "stop_process",
]

SYSTEMD_VARS = ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID", "JOURNAL_STREAM", "LISTEN_FDS")
"""Not passed to children: a child must not talk to the systemd that started its parent."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` now (bound to 0 and released: a child binds it next)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((host, 0))
        return int(probe.getsockname()[1])


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port free on ``host`` now (a child binds it next)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind((host, 0))
        return int(probe.getsockname()[1])


def stable_port(host: str = "127.0.0.1", rng: random.Random | None = None) -> int:
    """A TCP port free on ``host`` now, *below* the kernel's ephemeral range
    (/proc/sys/net/ipv4/ip_local_port_range): for a service restarted on the same port. A
    port from :func:`free_port` is in that range, so while its service is down any outgoing
    connection on the machine may take it as its source port (the restart then fails with
    EADDRINUSE), and a client reconnecting to it may even connect to itself."""
    rng = rng or random.Random()
    try:
        low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return free_port(host)
    first = max(1024, low - 12_000)
    for _ in range(200):
        port = rng.randrange(first, low)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
            try:
                probe.bind((host, port))
            except OSError:
                continue
        return port
    return free_port(host)


async def stop_process(process: asyncio.subprocess.Process, timeout_s: float) -> int | None:
    """SIGTERM, wait up to ``timeout_s``, then SIGKILL and wait as long again; returns the
    exit code (None only if even SIGKILL did not end it in time)."""
    if process.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            process.send_signal(signal.SIGTERM)
        try:
            async with asyncio.timeout(timeout_s):
                await process.wait()
        except TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                process.kill()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(timeout_s):
                    await process.wait()
    return process.returncode


def child_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of a child: ours without systemd's variables, unbuffered output, one
    BLAS thread, plus ``extra``."""
    from racbotd.cli import SINGLE_THREAD_ENV  # here: racbotd.cli imports the configuration

    env = {k: v for k, v in os.environ.items() if k not in SYSTEMD_VARS}
    env.update({"PYTHONUNBUFFERED": "1", **dict.fromkeys(SINGLE_THREAD_ENV, "1")})
    env.update(extra or {})
    return env


def rss_mb(pid: int) -> float:
    """VmRSS of ``pid`` [MiB] from /proc/PID/status."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS line in /proc/{pid}/status")


@dataclass
class LoggedProcess:
    """A child started by :func:`spawn_logged`: stderr to its log file, stdout lines kept."""

    name: str
    process: asyncio.subprocess.Process
    log_path: Path
    stdout_lines: list[str] = field(default_factory=list)
    reader: asyncio.Task[None] | None = None

    def log_tail(self, characters: int = 2000) -> str:
        """The end of its log (empty when it cannot be read)."""
        try:
            return self.log_path.read_text(errors="replace")[-characters:]
        except OSError:
            return ""


async def spawn_logged(
    name: str, args: list[str], log_path: Path, *, prefix: list[str] | None = None
) -> LoggedProcess:
    """Start ``python ARGS`` (after ``prefix``, e.g. ``ip netns exec NS``) with stderr to
    ``log_path`` and its stdout lines collected (a JSON summary, a ready line)."""
    log_file = open(log_path, "wb")  # noqa: SIM115 (closed with the process)
    try:
        process = await asyncio.create_subprocess_exec(
            *(prefix or []),
            sys.executable,
            *args,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE,
            stderr=log_file,
            env=child_env(),
        )
    finally:
        log_file.close()
    proc = LoggedProcess(name, process, log_path)

    async def read_stdout() -> None:
        assert process.stdout is not None
        while line := await process.stdout.readline():
            proc.stdout_lines.append(line.decode(errors="replace").rstrip())

    proc.reader = asyncio.create_task(read_stdout())
    return proc


async def stop_logged(proc: LoggedProcess, timeout_s: float) -> int:
    """Stop the process (SIGTERM, then SIGKILL) and its stdout reader; the exit code
    (-SIGKILL when even that did not end it in time)."""
    code = await stop_process(proc.process, timeout_s)
    if proc.reader is not None:
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(2.0):
                await proc.reader
    return -signal.SIGKILL if code is None else code
