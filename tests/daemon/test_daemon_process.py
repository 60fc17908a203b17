"""racbotd and `racbot-sim robot|demo` as real processes: systemd notifications, signals,
the control socket, start-up failures and their exit statuses, log format, the live demo.

Every process is started with ``sys.executable -m ...`` (console scripts may not be on
PATH), waited for with a hard timeout and killed in a ``finally``. Sockets: 127.0.0.1 and
Unix sockets in a short private directory under /tmp (sun_path is limited to 107 bytes).
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import shutil
import signal
import socket
import stat
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import TypeVar

import pytest

import protocol
from racbotd.control_client import ControlClient
from racbotd.fpga.simcard import SimCardFile
from tests.daemon.harness import write_config

pytestmark = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="racbotd's process tests need Linux"
)

REPO_ROOT = Path(__file__).resolve().parents[2]
READY_TIMEOUT_S = 15.0
"""Bound on start -> READY=1 (a loaded 2-core machine)."""
STOP_TIMEOUT_S = 10.0
"""Bound on SIGTERM/SIGINT -> exit."""
FAIL_TIMEOUT_S = 15.0
"""Bound on a process that must refuse to start (imports included)."""
DEMO_TIMEOUT_S = 120.0
WATCHDOG_USEC = 200_000
T = TypeVar("T")
_SYSTEMD_VARS = ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID", "JOURNAL_STREAM", "LISTEN_FDS")
_STAMP = r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}"  # logging's default asctime
_TIMESTAMPED = re.compile(rf"^{_STAMP} INFO racbotd: racbotd .* starting")
_UNSTAMPED = re.compile(r"^INFO racbotd: racbotd .* starting")
_STAMP_FIRST = re.compile(rf"^{_STAMP} (DEBUG|INFO|WARNING|ERROR|CRITICAL) [\w.]+: ")
_LEVEL_FIRST = re.compile(r"^(DEBUG|INFO|WARNING|ERROR|CRITICAL) [\w.]+: ")


# --- helpers ----------------------------------------------------------------------------------
def _env(**extra: str) -> dict[str, str]:
    """The test's environment without any systemd variables, plus ``extra``."""
    env = {k: v for k, v in os.environ.items() if k not in _SYSTEMD_VARS}
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


def start_card(processes: list[Process], workdir: Path, config: Path) -> Process:
    """The simulated card on ``workdir/card`` (the config's), running before this returns."""
    card = Process(
        "card",
        ["sim.cli", "card", "--config", str(config), "--path", str(workdir / "card")],
        workdir,
        _env(),
    )
    processes.append(card)
    deadline = time.monotonic() + READY_TIMEOUT_S
    while not (workdir / "card").exists():
        if card.popen.poll() is not None or time.monotonic() > deadline:
            pytest.fail(f"the simulated card did not start:\n{card.stderr()[-2000:]}")
        time.sleep(0.02)
    with SimCardFile(str(workdir / "card")) as info:
        info.wait_running(READY_TIMEOUT_S)
    return card


class NotifySocket:
    """The fake systemd end of NOTIFY_SOCKET: a bound AF_UNIX datagram socket."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.settimeout(0.2)
        self.sock.bind(self.path)
        self.received: list[tuple[float, list[str]]] = []
        """(arrival time, KEY=VALUE lines) of every datagram so far."""

    def wait_for(
        self,
        predicate: Callable[[list[str]], bool],
        timeout_s: float,
        process: Process | None = None,
    ) -> tuple[float, list[str]]:
        """Receive until a datagram satisfies ``predicate``; fails on timeout or early exit."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                if process is not None and process.popen.poll() is not None:
                    pytest.fail(
                        f"{process.name} exited with {process.popen.returncode} while waiting "
                        f"for a notification; stderr:\n{process.stderr()[-3000:]}"
                    )
                continue
            entry = (time.monotonic(), data.decode().split("\n"))
            self.received.append(entry)
            if predicate(entry[1]):
                return entry
        seen = [lines for _t, lines in self.received][-10:]
        pytest.fail(f"no matching notification within {timeout_s:g} s; last seen: {seen}")

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def notify(workdir: Path) -> Iterator[NotifySocket]:
    sock = NotifySocket(workdir / "notify.sock")
    try:
        yield sock
    finally:
        sock.close()


class Process:
    """A racbotd-like process; stderr goes to a file (a pipe could fill up and block it)."""

    def __init__(self, name: str, args: list[str], workdir: Path, env: dict[str, str]) -> None:
        self.name = name
        self.stderr_path = workdir / f"{name}.stderr"
        with open(self.stderr_path, "wb") as err:
            self.started_s = time.monotonic()
            self.popen = subprocess.Popen(
                [sys.executable, "-m", *args],
                cwd=REPO_ROOT,
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=err,
            )

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def wait(self, timeout_s: float) -> int:
        try:
            return self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            tail = self.stderr()[-3000:]
            pytest.fail(f"{self.name} still running after {timeout_s:g} s:\n{tail}")

    def stop(self, signum: int = signal.SIGTERM, timeout_s: float = STOP_TIMEOUT_S) -> int:
        self.popen.send_signal(signum)
        return self.wait(timeout_s)

    def kill(self) -> None:
        """Kill this process (by its own pid) if it is still running; reap it."""
        if self.popen.poll() is None:
            self.popen.kill()
            self.popen.wait(timeout=STOP_TIMEOUT_S)


@pytest.fixture
def processes() -> Iterator[list[Process]]:
    """Every process a test starts is appended here and killed at the end, whatever happened."""
    started: list[Process] = []
    try:
        yield started
    finally:
        for process in started:
            process.kill()


def racbotd(
    processes: list[Process], workdir: Path, *args: str, name: str = "racbotd", **env: str
) -> Process:
    process = Process(name, ["racbotd.cli", *args], workdir, _env(**env))
    processes.append(process)
    return process


def is_ready(lines: list[str]) -> bool:
    return "READY=1" in lines


def run_async(coro_fn: Callable[[], Awaitable[T]]) -> T:
    """Run an async check of a running daemon with a hard bound."""

    async def bounded() -> T:
        async with asyncio.timeout(READY_TIMEOUT_S):
            return await coro_fn()

    return asyncio.run(bounded())


async def status_of(path: Path) -> protocol.Status:
    """One StatusRequest over the control socket; the reply must be a Status."""
    client = await ControlClient.connect(str(path))
    try:
        seq = client.send(protocol.StatusRequest(seq=0))
        reply = await client.reply(seq, timeout_s=5.0)
    finally:
        await client.close()
    assert isinstance(reply, protocol.Status), reply
    return reply


def assert_ready_watchdog_and_clean_stop(
    process: Process, notify: NotifySocket, control: Path, signum: int
) -> float:
    """READY=1 with STATUS=, then WATCHDOG=1; ``signum`` -> STOPPING=1, exit 0, PWM cleared,
    socket removed. Returns start -> READY [s]."""
    ready_s, lines = notify.wait_for(is_ready, READY_TIMEOUT_S, process)
    start_to_ready = ready_s - process.started_s
    assert any(line.startswith("STATUS=") and len(line) > 7 for line in lines), lines
    notify.wait_for(lambda ls: "WATCHDOG=1" in ls, 5.0, process)
    assert control.exists()
    process.popen.send_signal(signum)
    notify.wait_for(lambda ls: "STOPPING=1" in ls, STOP_TIMEOUT_S)
    status = process.wait(STOP_TIMEOUT_S)
    stderr = process.stderr()
    assert status == 0, stderr[-3000:]
    assert "PWM cleared, outputs disabled" in stderr
    assert not control.exists(), "the control socket was left behind"
    return start_to_ready


# --- the daemon under a fake systemd ------------------------------------------------------------
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
@pytest.mark.slow
def test_ready_watchdog_then_a_clean_stop_on_a_signal(workdir, notify, processes, signum):
    config, control = write_config(workdir)
    start_card(processes, workdir, config)
    process = racbotd(
        processes,
        workdir,
        "--config",
        str(config),
        NOTIFY_SOCKET=notify.path,
        WATCHDOG_USEC=str(WATCHDOG_USEC),
    )
    start_to_ready = assert_ready_watchdog_and_clean_stop(process, notify, control, signum)
    print(f"\nracbotd start -> READY=1: {start_to_ready:.2f} s")
    assert start_to_ready < READY_TIMEOUT_S
    kinds = [line for _t, lines in notify.received for line in lines]
    assert kinds.count("READY=1") == 1 and kinds.count("STOPPING=1") == 1
    ready, stopping = kinds.index("READY=1"), kinds.index("STOPPING=1")
    assert stopping > ready
    assert "WATCHDOG=1" in kinds[ready:stopping]


# --- the control socket -------------------------------------------------------------------------
@pytest.mark.slow
def test_control_socket_mode_status_and_second_daemon_refused(workdir, notify, processes):
    config, control = write_config(workdir)
    start_card(processes, workdir, config)
    first = racbotd(processes, workdir, "--config", str(config), NOTIFY_SOCKET=notify.path)
    notify.wait_for(is_ready, READY_TIMEOUT_S, first)
    info = os.lstat(control)
    assert stat.S_ISSOCK(info.st_mode)
    assert stat.S_IMODE(info.st_mode) == 0o660

    status = run_async(lambda: status_of(control))
    assert status.mode == "idle"
    assert status.links["brain"] != "up" and status.links["vision"] != "up"
    assert status.loop is not None and status.loop.ticks > 0

    # A second daemon on the same control socket refuses to start, leaving the first alone.
    second = racbotd(processes, workdir, "--config", str(config), name="second")
    assert second.wait(FAIL_TIMEOUT_S) == 1, second.stderr()
    stderr = second.stderr()
    assert f"control socket {control} is in use" in stderr, stderr
    assert first.popen.poll() is None
    assert stat.S_ISSOCK(os.lstat(control).st_mode)
    again = run_async(lambda: status_of(control))
    assert again.loop is not None and again.loop.ticks > status.loop.ticks

    # Stopping with a racbotctl client connected: the client sees the end, the daemon exits 0.
    async def stop_while_connected() -> None:
        client = await ControlClient.connect(str(control))
        try:
            first.popen.send_signal(signal.SIGTERM)
            while await client.next(timeout_s=STOP_TIMEOUT_S) is not None:
                pass  # Telemetry until the daemon closes the connection
        finally:
            await client.close()

    run_async(stop_while_connected)
    assert first.wait(STOP_TIMEOUT_S) == 0, first.stderr()[-3000:]
    assert "PWM cleared, outputs disabled" in first.stderr()
    assert not control.exists()


@pytest.mark.slow
def test_stale_control_socket_of_a_killed_daemon_is_taken_over(workdir, notify, processes):
    config, control = write_config(workdir)
    start_card(processes, workdir, config)
    killed = racbotd(processes, workdir, "--config", str(config), NOTIFY_SOCKET=notify.path)
    notify.wait_for(is_ready, READY_TIMEOUT_S, killed)
    killed.kill()  # SIGKILL: no cleanup, the socket file stays with nobody listening
    assert stat.S_ISSOCK(os.lstat(control).st_mode)
    process = racbotd(
        processes, workdir, "--config", str(config), name="next", NOTIFY_SOCKET=notify.path
    )
    notify.wait_for(is_ready, READY_TIMEOUT_S, process)
    status = run_async(lambda: status_of(control))
    assert status.loop is not None and status.loop.ticks > 0
    assert process.stop(signal.SIGTERM) == 0, process.stderr()[-3000:]
    assert not control.exists()


# --- refusing to start --------------------------------------------------------------------------
def test_bad_config_exits_2_naming_each_field(workdir, processes):
    config, control = write_config(workdir, "[scheduler]\nrate_hz = 5000.0\nspeling = 1\n")
    process = racbotd(processes, workdir, "--config", str(config))
    assert process.wait(FAIL_TIMEOUT_S) == 2
    stderr = process.stderr()
    assert "2 configuration error(s)" in stderr, stderr
    assert re.search(r"scheduler\.rate_hz: .*less than or equal to 1000", stderr), stderr
    assert "scheduler.speling: unknown key" in stderr, stderr
    assert not control.exists()
    assert time.monotonic() - process.started_s < FAIL_TIMEOUT_S


def _missing_fpga(workdir: Path) -> tuple[Path, Path, Path]:
    device = workdir / "no-such-resource5"
    config, control = write_config(
        workdir, f'[fpga]\nbackend = "hostmot4"\ndevice_path = "{device}"\n'
    )
    return config, control, device


@pytest.mark.slow
def test_missing_fpga_device_exits_1_before_anything_starts(workdir, processes):
    config, control, device = _missing_fpga(workdir)
    process = racbotd(processes, workdir, "--config", str(config))
    assert process.wait(FAIL_TIMEOUT_S) == 1
    stderr = process.stderr()
    assert "cannot open the FPGA" in stderr, stderr
    assert str(device) in stderr and "missing device" in stderr, stderr
    assert not control.exists()
    assert "Traceback" not in stderr


@pytest.mark.parametrize("journald", [False, True], ids=["terminal", "journald"])
@pytest.mark.slow
def test_log_lines_are_timestamped_except_under_journald(workdir, processes, journald):
    config, _control, _device = _missing_fpga(workdir)  # logs a few lines, exits at once
    env = {"JOURNAL_STREAM": "8:123456"} if journald else {}
    process = racbotd(processes, workdir, "--config", str(config), **env)
    assert process.wait(FAIL_TIMEOUT_S) == 1
    lines = process.stderr().splitlines()
    assert lines, "no log output"
    assert (_UNSTAMPED if journald else _TIMESTAMPED).match(lines[0]), lines[0]
    # Every line (the FPGA error included) has the same format.
    every = _LEVEL_FIRST if journald else _STAMP_FIRST
    assert all(every.match(line) for line in lines), lines


# --- racbot-sim ---------------------------------------------------------------------------------
@pytest.mark.slow
def test_sim_robot_forces_the_sim_backend(workdir, notify, processes):
    config, control, _device = _missing_fpga(workdir)
    process = Process(
        "sim-robot",
        ["sim.cli", "robot", "--config", str(config)],
        workdir,
        _env(NOTIFY_SOCKET=notify.path),
    )
    processes.append(process)
    ready_s, _lines = notify.wait_for(is_ready, READY_TIMEOUT_S, process)
    print(f"\nracbot-sim robot start -> READY=1: {ready_s - process.started_s:.2f} s")
    assert control.exists()
    assert process.stop(signal.SIGTERM) == 0, process.stderr()[-3000:]
    notify.wait_for(lambda ls: "STOPPING=1" in ls, 1.0)
    stderr = process.stderr()
    assert "sim backend forced" in stderr and "card: sim (" in stderr, stderr
    assert "card running on" in stderr  # racbot-sim robot started the card itself
    assert "PWM cleared, outputs disabled" in stderr
    assert not control.exists()


def _demo(*args: str) -> tuple[int, str, str]:
    """``racbot-sim demo ARGS`` as a process of its own group (a hung demo is killed with its
    children); (exit status, stdout, stderr)."""
    popen = subprocess.Popen(
        [sys.executable, "-m", "sim.cli", "demo", *args],
        cwd=REPO_ROOT,
        env=_env(),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = popen.communicate(timeout=DEMO_TIMEOUT_S)
    finally:
        if popen.poll() is None:
            os.killpg(popen.pid, signal.SIGKILL)
            popen.communicate(timeout=STOP_TIMEOUT_S)
    return popen.returncode, out, err


@pytest.mark.slow
def test_live_demo_json(workdir):
    started = time.monotonic()
    code, out, err = _demo("--json")
    print(f"\nracbot-sim demo --json: {time.monotonic() - started:.1f} s")
    assert code == 0, f"stdout:\n{out[-2000:]}\nstderr:\n{err[-3000:]}"
    summary = json.loads(out.strip().splitlines()[-1])
    assert isinstance(summary, dict)
    for key in (
        "commands_sent",
        "commands_acked",
        "errors",
        "final_pose_error_m",
        "loop_overruns",
        "halt_ok",
    ):
        assert key in summary, key
    assert summary["errors"] == 0, summary
    # The scenario's StatusRequest is answered by a Status, which is not an Ack.
    assert summary["commands_acked"] >= summary["commands_sent"] - 1, summary
    assert summary["commands_sent"] > 10, summary
    assert summary["halt_ok"] is True, summary
    assert summary["final_pose_error_m"] is not None, summary
    assert summary["final_pose_error_m"] < 0.02, summary
    assert summary["exit_codes"] == {"brain": 0, "racbotd": 0, "vision": 0, "card": 0}, summary
    assert summary["failures"] == [] and summary["fault_held"] is False, summary
    assert summary["logs_dir"] is None  # a run that passed leaves nothing behind


@pytest.mark.slow
def test_a_failed_demo_run_says_why_exits_1_and_keeps_its_logs(workdir):
    # 5 s: the scenario's final setPoint (at 8 s) is never sent, so the robot ends far off.
    code, out, err = _demo("--duration", "5", "--json")
    summary = json.loads(out.strip().splitlines()[-1])
    kept = Path(summary["logs_dir"]) if summary.get("logs_dir") else None
    try:
        assert code == 1, err[-3000:]
        assert any("from the final setPoint" in f for f in summary["failures"]), summary
        assert kept is not None and (kept / "racbotd.log").is_file(), summary
        assert list((kept / "recordings").glob("*")), "the flight recording is kept"
        assert not (kept / "card").exists() and not (kept / "control.sock").exists()
    finally:
        if kept is not None:
            shutil.rmtree(kept, ignore_errors=True)
