"""racbotctl against a real daemon: each subcommand and each error case, as an operator runs it.

The daemon (sim backend, fake vision) runs in the test's event loop (tests/daemon/harness.py);
racbotctl runs as a subprocess on the stack's temporary control socket, under a timeout. The
assertions are what the operator sees (exit status, one line) and what the robot did (the
simulated plant's pose, the daemon's mode, the commands it received). Several calls share one
stack to keep the file's runtime modest.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import pty
import pwd
import signal
import socket
import sys
from dataclasses import dataclass
from typing import Any

import pytest

import protocol
from sim.vision_service import VisionSettings
from tests.daemon.harness import Stack, running_stack, wait_until

pytestmark = pytest.mark.asyncio

RUN_TIMEOUT_S = 60.0
"""Bound on one racbotctl run (start-up alone is 0.3-1 s; the machine is loaded)."""


@dataclass
class Run:
    """A finished racbotctl process."""

    status: int
    stdout: str
    stderr: str

    def one_error_line(self) -> str:
        """The single stderr line of a failure (no traceback, nothing else)."""
        lines = self.stderr.strip().splitlines()
        assert len(lines) == 1, f"expected one stderr line, got: {self.stderr!r}"
        assert lines[0].startswith("racbotctl: "), lines[0]
        return lines[0]


async def _finish(process: asyncio.subprocess.Process, what: Any) -> Run:
    try:
        async with asyncio.timeout(RUN_TIMEOUT_S):
            out, err = await process.communicate()
    except TimeoutError:
        process.kill()
        await process.wait()
        raise AssertionError(f"racbotctl {what} did not end within {RUN_TIMEOUT_S:g} s") from None
    assert process.returncode is not None
    return Run(process.returncode, (out or b"").decode(), (err or b"").decode())


async def start(*args: str, socket_path: str | None = None) -> asyncio.subprocess.Process:
    """Start ``python -m racbotd.ctl [--socket PATH] ARGS`` with its output captured."""
    head = ["--socket", socket_path] if socket_path is not None else []
    return await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "racbotd.ctl",
        *head,
        *args,
        stdin=asyncio.subprocess.DEVNULL,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )


async def racbotctl(*args: str, socket_path: str | None = None) -> Run:
    """Run racbotctl to its end (killed after RUN_TIMEOUT_S)."""
    return await _finish(await start(*args, socket_path=socket_path), args)


def control_commands(stack: Stack) -> list[protocol.Message]:
    """From now on, every command the daemon's core receives from the control socket."""
    seen: list[protocol.Message] = []
    original = stack.core.command

    def command(message: protocol.Command, source: str, now_s: float, **kwargs: Any) -> Any:
        if source == "control":
            seen.append(message)
        return original(message, source, now_s, **kwargs)

    stack.core.command = command
    return seen


def planner_mode(stack: Stack) -> str:
    """What the daemon executes (idle, velocity, trajectory, point, halted).

    Not ``core.mode``: a stall of this loaded machine longer than the card's watchdog (65 ms
    in the harness, the register's maximum) puts the core in ``fault`` at any moment, and
    the next motion command clears it (DAEMON.md, Safety); the planner's mode is unaffected.
    """
    return stack.core.planner.mode


def had_no_fault(stack: Stack) -> bool:
    return stack.core.counters.faults == 0


def speed(stack: Stack) -> float:
    out = stack.core.last_output
    return abs(out.v_mps) if out is not None else 0.0


# --- motion ----------------------------------------------------------------------------------


@pytest.mark.slow
async def test_set_velocity_drives_along_x_then_sends_speed_zero() -> None:
    async with running_stack() as stack:
        await wait_until(lambda: stack.core.localised)
        seen = control_commands(stack)
        x0, y0, _ = stack.plant.pose()

        run = await racbotctl(
            "set-velocity", "0", "0.3", "--for", "1", socket_path=stack.control_path
        )

        assert run.status == 0, run.stderr
        assert "acked setVelocity" in run.stdout and "then speed 0" in run.stdout
        x1, y1, _ = stack.plant.pose()
        assert x1 - x0 > 0.1, f"moved {x1 - x0:.3f} m along x"
        assert abs(y1 - y0) < 0.3 * (x1 - x0)
        speeds = [m.speed_mps for m in seen if isinstance(m, protocol.SetVelocity)]
        assert speeds.count(0.3) >= 5, speeds  # repeated every 0.1 s (10 when not loaded)
        assert speeds[-1] == 0.0 and not any(isinstance(m, protocol.Halt) for m in seen)
        assert planner_mode(stack) == "velocity"  # stopped by speed 0, not by a latching Halt
        await wait_until(lambda: speed(stack) < 0.02)

        # Once, without --for: acked, and the output warns about the deadman.
        once = await racbotctl("set-velocity", "--deg", "90", "0.1", socket_path=stack.control_path)
        assert once.status == 0, once.stderr
        assert "deadman" in once.stdout and "--for" in once.stdout
        assert len(once.stdout.strip().splitlines()) == 1
        assert seen[-1] == protocol.SetVelocity(
            seq=seen[-1].seq, stamp_s=seen[-1].stamp_s, angle_rad=math.pi / 2, speed_mps=0.1
        )

        # Ctrl-C during --for: speed 0 at once, exit 130.
        process = await start(
            "set-velocity", "0", "0.2", "--for", "30", socket_path=stack.control_path
        )
        await wait_until(
            lambda: any(getattr(m, "speed_mps", None) == 0.2 for m in seen), RUN_TIMEOUT_S
        )
        process.send_signal(signal.SIGINT)
        interrupted = await _finish(process, "set-velocity --for 30 (interrupted)")
        assert interrupted.status == 130
        assert "interrupted" in interrupted.one_error_line()
        assert isinstance(seen[-1], protocol.SetVelocity) and seen[-1].speed_mps == 0.0


@pytest.mark.slow
async def test_set_point_and_set_trajectory_from_arguments_and_files(tmp_path) -> None:
    async with running_stack() as stack:
        await wait_until(lambda: stack.core.localised)
        seen = control_commands(stack)

        run = await racbotctl("set-point", "0.4", "0.2", socket_path=stack.control_path)
        assert run.status == 0, run.stderr
        assert "acked setPoint" in run.stdout and planner_mode(stack) == "point"

        def distance() -> float:
            x, y, _ = stack.plant.pose()
            return math.hypot(x - 0.4, y - 0.2)

        async with asyncio.timeout(30.0):
            while distance() > 0.03:
                if stack.core.mode == "fault":  # a watchdog trip of the loaded machine (above)
                    again = await racbotctl(
                        "set-point", "0.4", "0.2", socket_path=stack.control_path
                    )
                    assert again.status == 0, again.stderr
                await asyncio.sleep(0.02)

        args = ("set-trajectory", "0.6,0.2,0.2,0", "0.8,0.4")
        run = await racbotctl(*args, socket_path=stack.control_path)
        assert run.status == 0, run.stderr
        assert "2 waypoint(s)" in run.stdout and planner_mode(stack) == "trajectory"
        assert seen[-1].waypoints == [
            protocol.Waypoint(x_m=0.6, y_m=0.2, vx_mps=0.2, vy_mps=0.0),
            protocol.Waypoint(x_m=0.8, y_m=0.4, vx_mps=0.0, vy_mps=0.0),
        ]

        as_json = tmp_path / "path.json"
        as_json.write_text(
            json.dumps([{"x_m": 0.6, "y_m": 0.4, "vx_mps": -0.1}, {"x_m": 0.4, "y_m": 0.4}])
        )
        as_csv = tmp_path / "path.csv"
        as_csv.write_text("# a path\nx,y,vx,vy\n0.5,0.5,0,0.1\n\n0.4,0.6\n")
        for path, first in ((as_json, (0.6, 0.4, -0.1, 0.0)), (as_csv, (0.5, 0.5, 0.0, 0.1))):
            run = await racbotctl(
                "set-trajectory", "--file", str(path), socket_path=stack.control_path
            )
            assert run.status == 0, (path.name, run.stderr)
            w = seen[-1].waypoints[0]
            assert (w.x_m, w.y_m, w.vx_mps, w.vy_mps) == first and len(seen[-1].waypoints) == 2

        # A trajectory the daemon cannot drive: its Error code, exit 1, nothing changed.
        count = len(seen)
        fast = await racbotctl("set-trajectory", "0.5,0.5,9,0", socket_path=stack.control_path)
        assert fast.status == 1
        line = fast.one_error_line()
        assert line.startswith("racbotctl: racbotd refused setTrajectory: exceeds_limit: "), line
        assert len(seen) == count + 1


@pytest.mark.slow
async def test_halt_kick_and_a_refused_kick() -> None:
    async with running_stack({"kicker": {"recharge_s": 60.0}}) as stack:
        await wait_until(lambda: stack.core.localised)

        kick = await racbotctl("kick", socket_path=stack.control_path)
        assert kick.status == 0, kick.stderr
        assert kick.stdout.strip() == "racbotd acked Kick: power 1.00"
        again = await racbotctl("kick", "0.5", socket_path=stack.control_path)
        assert again.status == 1 and again.stdout == ""
        assert again.one_error_line().startswith(
            "racbotctl: racbotd refused Kick: kicker_recharging: "
        )

        halt = await racbotctl("halt", socket_path=stack.control_path)
        assert halt.status == 0, halt.stderr
        assert "latched" in halt.stdout and len(halt.stdout.strip().splitlines()) == 1
        assert planner_mode(stack) == "halted" and stack.core.operator_halt
        assert stack.core.mode == "halted" or not had_no_fault(stack)


@pytest.mark.slow
async def test_motion_before_localisation_is_refused_with_its_code() -> None:
    blind = VisionSettings(drop_probability=1.0)  # the camera never sees the robot
    async with running_stack(vision_settings=blind) as stack:
        assert not stack.core.localised
        run = await racbotctl("set-point", "0.5", "0", socket_path=stack.control_path)
        assert run.status == 1
        line = run.one_error_line()
        assert line.startswith("racbotctl: racbotd refused setPoint: not_localised: "), line
        status = await racbotctl("status", socket_path=stack.control_path)
        assert status.status == 0, status.stderr
        assert "localised     no" in status.stdout and "not localised" in status.stdout


# --- status and watch ------------------------------------------------------------------------


@pytest.mark.slow
async def test_status_table_json_and_the_socket_from_a_config(tmp_path) -> None:
    async with running_stack() as stack:
        await wait_until(lambda: stack.core.localised)

        table = await racbotctl("status", socket_path=stack.control_path)
        assert table.status == 0, table.stderr
        text = table.stdout
        if had_no_fault(stack):
            assert "mode          idle" in text and "faults        none" in text, text
        for needle in (
            "mode          ",
            "localised     yes",
            "pose std",
            "adaptive      m ",
            "brain up",
            "vision up",
            "control up",
            "Hz,",
            "overruns",
            "faults        ",
            "counters",
            stack.control_path,
        ):
            assert needle in text, (needle, text)

        run = await racbotctl("status", "--json", socket_path=stack.control_path)
        assert run.status == 0, run.stderr
        data = json.loads(run.stdout)
        status = protocol.Status.model_validate(data["status"])
        assert status.mode == ("idle" if had_no_fault(stack) else "fault")
        assert status.localised and status.loop is not None
        assert status.links["control"] == "up"
        telemetry = data["telemetry"]
        assert telemetry is not None and len(telemetry["covariance"]) == 6
        for name in ("pwm", "mass_kg", "inertia_kgm2", "tracking_error", "loop", "pose"):
            assert name in telemetry

        # --config: the socket path from a racbotd configuration file.
        config = tmp_path / "robot.toml"
        config.write_text(f'[links]\ncontrol_socket_path = "{stack.control_path}"\n')
        run = await racbotctl("--config", str(config), "status", "--json")
        assert run.status == 0, run.stderr
        assert json.loads(run.stdout)["status"]["daemon_version"] == status.daemon_version
        config.write_text("[links]\ncontrol_socket_pth = 1\n")
        bad = await racbotctl("--config", str(config), "status")
        assert bad.status == 2 and "control_socket_pth" in bad.one_error_line()


@pytest.mark.slow
async def test_watch_json_text_and_ctrl_c() -> None:
    async with running_stack() as stack:
        run = await racbotctl("watch", "--json", "--count", "3", socket_path=stack.control_path)
        assert run.status == 0, run.stderr
        lines = run.stdout.strip().splitlines()
        assert len(lines) == 3
        for line in lines:
            telemetry = protocol.Telemetry.model_validate(json.loads(line))
            assert telemetry.links is not None and telemetry.links["control"] == "up"

        # Not a terminal: one block per update, no ANSI codes.
        text = await racbotctl("watch", "--count", "2", socket_path=stack.control_path)
        assert text.status == 0, text.stderr
        assert text.stdout.count("racbotd telemetry on") == 2 and "\x1b" not in text.stdout
        assert "pose std" in text.stdout and "pwm" in text.stdout

        timed = await racbotctl(
            "watch", "--json", "--duration", "0.6", socket_path=stack.control_path
        )
        assert timed.status == 0, timed.stderr
        assert 1 <= len(timed.stdout.splitlines()) <= 12

        # On a terminal: cleared once, then each update redrawn from the top left.
        screen = await watch_on_a_terminal(stack.control_path, "--count", "2")
        assert screen.startswith("\x1b[H\x1b[2J") and screen.count("\x1b[H") == 3, screen
        assert screen.count("racbotd telemetry on") == 2 and "Ctrl-C to stop" in screen

        # Ctrl-C is the normal end of a watch: exit 0, nothing on stderr.
        process = await start("watch", "--json", socket_path=stack.control_path)
        assert process.stdout is not None
        async with asyncio.timeout(RUN_TIMEOUT_S):
            first = await process.stdout.readline()
        assert json.loads(first)["type"] == "Telemetry"
        process.send_signal(signal.SIGINT)
        stopped = await _finish(process, "watch (interrupted)")
        assert stopped.status == 0 and stopped.stderr == ""


async def watch_on_a_terminal(socket_path: str, *args: str) -> str:
    """What ``racbotctl watch ARGS`` writes when its stdout is a terminal (a pty)."""
    leader, follower = pty.openpty()
    try:
        process = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "racbotd.ctl",
            "--socket",
            socket_path,
            "watch",
            *args,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=follower,
            stderr=asyncio.subprocess.PIPE,
        )
        os.close(follower)
        follower = -1
        run = await _finish(process, "watch on a pty")
        assert run.status == 0, run.stderr
        chunks = []
        while True:  # the child is gone: what it wrote, then EIO
            try:
                chunk = os.read(leader, 65536)
            except OSError:
                break
            if not chunk:
                break
            chunks.append(chunk)
        return b"".join(chunks).decode()
    finally:
        os.close(leader)
        if follower >= 0:
            os.close(follower)


# --- errors ----------------------------------------------------------------------------------


@pytest.mark.slow
async def test_no_daemon_is_one_line_naming_the_path(tmp_path) -> None:
    missing = str(tmp_path / "nothing.sock")
    stale = str(tmp_path / "stale.sock")
    bound = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    bound.bind(stale)  # a socket file nobody listens on (a daemon that died)
    try:
        for path in (missing, stale):
            run = await racbotctl("status", socket_path=path)
            assert run.status == 1 and run.stdout == ""
            line = run.one_error_line()
            assert f"racbotd is not running at {path}" in line, line
    finally:
        bound.close()


async def test_a_daemon_that_never_answers_times_out(tmp_path) -> None:
    path = str(tmp_path / "mute.sock")
    connections: list[asyncio.StreamWriter] = []

    async def accept(_reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        connections.append(writer)  # accepted, never a Hello

    server = await asyncio.start_unix_server(accept, path)
    try:
        run = await racbotctl("--timeout", "0.5", "status", socket_path=path)
        assert run.status == 1
        assert "timed out after 0.5 s" in run.one_error_line()
        assert connections
    finally:
        for writer in connections:
            writer.close()
        server.close()


DROP_TO_USER = """
import os, pwd, sys
import racbotd.ctl  # imported while root: the interpreter's files are under /root here
user = pwd.getpwnam(sys.argv[1])
os.setgroups([])
os.setgid(user.pw_gid)
os.setuid(user.pw_uid)
sys.exit(racbotd.ctl.main(sys.argv[2:]))
"""
"""racbotctl as another user. Not ``user="nobody"`` in create_subprocess_exec: that user
could not even start this interpreter (it lives under /root, mode 0700); this runs the same
code and the connect() is refused by the kernel all the same."""


@pytest.mark.slow
async def test_permission_denied_is_one_line_naming_the_path() -> None:
    async with running_stack() as stack:
        if os.geteuid() == 0:
            try:
                pwd.getpwnam("nobody")
            except KeyError:
                pytest.skip("running as root and there is no user 'nobody' to be refused")
            process = await asyncio.create_subprocess_exec(
                sys.executable,
                "-c",
                DROP_TO_USER,
                "nobody",
                "--socket",
                stack.control_path,
                "status",
                stdin=asyncio.subprocess.DEVNULL,
                stdout=asyncio.subprocess.PIPE,
                stderr=asyncio.subprocess.PIPE,
            )
            run = await _finish(process, "status as nobody")
        else:
            # Not root: our own socket with its permissions taken away refuses us too.
            os.chmod(stack.control_path, 0)
            try:
                run = await racbotctl("status", socket_path=stack.control_path)
            finally:
                os.chmod(stack.control_path, 0o660)
        assert run.status == 1 and run.stdout == ""
        line = run.one_error_line()
        assert f"permission denied on the control socket {stack.control_path}" in line, line
        assert "group" in line


BAD_ARGUMENTS = [
    # (arguments, what stderr says, checked by racbotctl itself: one line) or argparse's usage
    (["kick", "1.5"], "POWER must be in [0, 1], got 1.5", True),
    (["set-velocity", "0", "nan"], "SPEED [m/s] must be a finite number", True),
    (["set-velocity", "0", "-0.3"], "SPEED [m/s] must be in [0, 10]", True),
    (["set-velocity", "90", "0.3"], "add --deg", True),
    (["set-velocity", "0", "0.3", "--for", "0"], "--for must be in", True),
    (["set-point", "500", "0"], "X [m] must be in [-100, 100]", True),
    (["set-point", "0", "0", "400", "--deg"], "HEADING must be in [-360, 360] deg", True),
    (["set-trajectory"], "no waypoints", True),
    (["set-trajectory", "1,2,3"], "expected X,Y or X,Y,VX,VY", True),
    (["set-trajectory", "--file", "/nonexistent/path.csv"], "cannot read", True),
    (["watch", "--count", "0"], "--count must be at least 1", True),
    (["--timeout", "-1", "status"], "--timeout must be a positive", True),
    (["set-point", "1"], "the following arguments are required: Y", False),
    (["set-velocity", "east", "0.3"], "invalid float value: 'east'", False),
    (["launch"], "invalid choice: 'launch'", False),
]


@pytest.mark.slow
async def test_bad_arguments_exit_2_with_what_and_why(tmp_path) -> None:
    # Checked before connecting: the socket does not need to exist. Run side by side (each
    # is an interpreter start-up), at most four at a time.
    gate = asyncio.Semaphore(4)

    async def check(args: list[str], needle: str, ours: bool) -> str | None:
        async with gate:
            run = await racbotctl(*args, socket_path=str(tmp_path / "unused.sock"))
        if run.status != 2 or needle not in run.stderr or "Traceback" in run.stderr:
            return f"{args}: {run}"
        if ours and len(run.stderr.strip().splitlines()) != 1:
            return f"{args}: not one line: {run.stderr!r}"
        return None

    problems = await asyncio.gather(*(check(*case) for case in BAD_ARGUMENTS))
    assert [p for p in problems if p] == []


@pytest.mark.slow
async def test_bad_waypoint_file_names_the_line(tmp_path) -> None:
    path = tmp_path / "path.csv"
    path.write_text("x,y\n0.5,0\n0.5,zero\n")
    run = await racbotctl("set-trajectory", "--file", str(path), socket_path=str(tmp_path / "s"))
    assert run.status == 2
    assert f"{path} line 3: 'zero' is not a number" in run.one_error_line()
    path.write_text('[{"x_m": 0.5, "y": 0}]')
    run = await racbotctl("set-trajectory", "--file", str(path), socket_path=str(tmp_path / "s"))
    assert run.status == 2 and "unknown key 'y'" in run.one_error_line()
